"""TFDS feature specs of the three real RLDS schemas we write, and episode -> example converters.

Owns *what* is written (the writer owns *how*). The specs follow the released builds:
- `bridge_orig` 1.0.0: the BridgeData V2 RLDS build that OpenVLA calls `bridge_orig` (Octo's
  `bridge_dataset`): `steps/observation/{image_0..image_3, state}`, `steps/action` [7] (delta
  xyz, delta rpy, absolute gripper), `language_instruction`, `language_embedding`, `reward`,
  `discount`, `is_first/is_last/is_terminal`, `episode_metadata/{file_path, episode_id,
  has_image_0..3, has_language}`. As in the real data the first action is all zeros and the
  last one is a null action.
- `fractal20220817_data` 0.1.0 (RT-1), feature for feature as the TFDS catalog lists it; the
  gripper action is *relative* (+1 close, -1 open, 0 keep), as OpenVLA's `rel2abs` expects.
- `taco_play` 0.1.0, as the TFDS catalog lists it; gripper commands follow CALVIN (+1 open,
  -1 close: what OpenVLA's clip-to-[0, 1] transform assumes, whatever the catalog text says).
  `robot_obs` = tcp xyz, tcp euler, gripper width (m), 7 joints, gripper action.
Language embeddings are deterministic stand-ins (a unit vector seeded by the text), not USE.
Depth tensors are stored zlib-compressed (TFDS decodes them transparently).

>>> vec = pseudo_language_embedding("put the red block in the blue bowl")
>>> vec.shape, vec.dtype, round(float(vec @ vec), 4)
((512,), dtype('float32'), 1.0)
"""

from __future__ import annotations

import hashlib

import numpy as np
import tensorflow_datasets as tfds

from ecot_jax.sim.expert import Episode
from ecot_jax.sim.cameras import BRIDGE_IMAGE, FRACTAL_IMAGE, TACO_GRIPPER, TACO_STATIC
from ecot_jax.sim.world import WORKSPACE_X, WORKSPACE_Y, rpy_to_quaternion

F = tfds.features
# CALVIN scales relative actions to about [-1, 1] and clips; our steps are larger than CALVIN's
# (0.02 m, 0.05 rad) units, so these divisors keep every synthetic step unclipped.
TACO_REL_POS_SCALE = 0.06
TACO_REL_ORN_SCALE = 0.2


def pseudo_language_embedding(text: str) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")
    vec = np.random.default_rng(seed).standard_normal(512)
    return (vec / np.linalg.norm(vec)).astype(np.float32)


def image_feature(size, doc=""):
    """The TFDS feature every camera frame of the synthetic datasets is stored with: JPEG (TFDS's
    default quality), so training reads each frame back through a JPEG round trip."""
    return F.Image(shape=(*size, 3), dtype=np.uint8, encoding_format="jpeg", doc=doc)


def _vec(n, doc=""):
    return F.Tensor(shape=(n,), dtype=np.float32, doc=doc)


def _rlds_flags():
    return {"is_first": F.Scalar(dtype=np.bool_), "is_last": F.Scalar(dtype=np.bool_),
            "is_terminal": F.Scalar(dtype=np.bool_)}


def bridge_features() -> F.FeaturesDict:
    observation = {f"image_{i}": image_feature(BRIDGE_IMAGE, doc) for i, doc in enumerate(
        ["Main camera RGB observation (fixed position).", "Side camera RGB observation.",
         "Unused camera slot (zeros).", "Unused wrist camera slot (zeros)."])}
    observation["state"] = _vec(7, "Robot end effector state, [3x XYZ, 3x roll-pitch-yaw, 1x gripper]")
    steps = {"observation": F.FeaturesDict(observation),
             "action": _vec(7, "Robot action, [3x XYZ delta, 3x roll-pitch-yaw delta, 1x gripper absolute]."),
             "discount": F.Scalar(dtype=np.float32), "reward": F.Scalar(dtype=np.float32),
             "language_instruction": F.Text(), "language_embedding": _vec(512),
             **_rlds_flags()}
    metadata = {"file_path": F.Text(doc="Path to the original data file."),
                "episode_id": F.Scalar(dtype=np.int32, doc="Index of the episode in its file."),
                **{f"has_image_{i}": F.Scalar(dtype=np.bool_) for i in range(4)},
                "has_language": F.Scalar(dtype=np.bool_)}
    return F.FeaturesDict({"steps": F.Dataset(steps), "episode_metadata": F.FeaturesDict(metadata)})


def bridge_example(episode: Episode, image_0: np.ndarray, image_1: np.ndarray, *,
                   file_path: str, episode_id: int) -> dict:
    """`image_0`, `image_1`: uint8[T, 256, 256, 3]."""
    steps_count = episode.num_steps
    actions = episode.actions.copy()
    actions[0] = 0.0          # real Bridge: the first action is all zeros (dropped by OpenVLA)
    actions[-1] = 0.0         # and a null action is appended at the end
    blank = np.zeros((*BRIDGE_IMAGE, 3), np.uint8)
    embedding = pseudo_language_embedding(episode.instruction)
    steps = [{"observation": {"image_0": image_0[t], "image_1": image_1[t], "image_2": blank,
                              "image_3": blank, "state": episode.states[t]},
              "action": actions[t], "discount": 1.0, "reward": float(t == steps_count - 1),
              "language_instruction": episode.instruction, "language_embedding": embedding,
              "is_first": t == 0, "is_last": t == steps_count - 1,
              "is_terminal": t == steps_count - 1}
             for t in range(steps_count)]
    metadata = {"file_path": file_path, "episode_id": episode_id, "has_image_0": True,
                "has_image_1": True, "has_image_2": False, "has_image_3": False,
                "has_language": True}
    return {"steps": steps, "episode_metadata": metadata}


def fractal_features() -> F.FeaturesDict:
    observation = {
        "base_pose_tool_reached": _vec(7, "end-effector base-relative position+quaternion pose"),
        "gripper_closed": _vec(1), "gripper_closedness_commanded": _vec(1),
        "height_to_bottom": _vec(1), "image": image_feature(FRACTAL_IMAGE),
        "natural_language_embedding": _vec(512), "natural_language_instruction": F.Text(),
        "orientation_box": F.Tensor(shape=(2, 3), dtype=np.float32), "orientation_start": _vec(4),
        "robot_orientation_positions_box": F.Tensor(shape=(3, 3), dtype=np.float32),
        "rotation_delta_to_go": _vec(3), "src_rotation": _vec(4), "vector_to_go": _vec(3),
        "workspace_bounds": F.Tensor(shape=(3, 3), dtype=np.float32)}
    action = {"base_displacement_vector": _vec(2), "base_displacement_vertical_rotation": _vec(1),
              "gripper_closedness_action": _vec(1), "rotation_delta": _vec(3),
              "terminate_episode": F.Tensor(shape=(3,), dtype=np.int32), "world_vector": _vec(3)}
    steps = {"action": F.FeaturesDict(action), "observation": F.FeaturesDict(observation),
             "reward": F.Scalar(dtype=np.float32), **_rlds_flags()}
    aspects = {k: F.Scalar(dtype=np.bool_)
               for k in ("already_success", "feasible", "has_aspects", "success", "undesirable")}
    attributes = {}
    for key in ("collection_mode", "data_type", "env", "location", "objects_family", "task_family"):
        attributes[key] = F.Scalar(dtype=np.int64)
        attributes[f"{key}_name"] = F.Text()
    return F.FeaturesDict({"aspects": F.FeaturesDict(aspects),
                           "attributes": F.FeaturesDict(attributes), "steps": F.Dataset(steps)})


def fractal_instruction(episode: Episode) -> str:
    """RT-1 style: "place red block into blue bowl"."""
    t, c = episode.target, episode.container
    return f"place {t.colour} {t.kind} {'into' if c.kind == 'bowl' else 'onto'} {c.colour} {c.kind}"


def _relative_gripper(commands: np.ndarray) -> np.ndarray:
    """Absolute commands (1 open, 0 close) -> RT-1 relative actions (+1 close, -1 open, 0 keep)."""
    previous = np.concatenate([[1.0], commands[:-1]])
    return np.where(commands < previous, 1.0, np.where(commands > previous, -1.0, 0.0))


def fractal_example(episode: Episode, images: np.ndarray) -> dict:
    """`images`: uint8[T, 256, 320, 3]."""
    count = episode.num_steps
    states = episode.states.astype(np.float64)
    quats = rpy_to_quaternion(states[:, 3:6])
    instruction = fractal_instruction(episode)
    embedding = pseudo_language_embedding(instruction)
    relative = _relative_gripper(episode.actions[:, 6])
    bounds = np.array([[WORKSPACE_X[0], WORKSPACE_Y[0], 0.0], [WORKSPACE_X[1], WORKSPACE_Y[1], 0.3],
                       [0.0, 0.0, 0.0]], np.float32)
    steps = []
    for t in range(count):
        last = t == count - 1
        observation = {
            "base_pose_tool_reached": np.concatenate([states[t, :3], quats[t]]).astype(np.float32),
            "gripper_closed": np.array([1.0 - states[t, 6]], np.float32),
            "gripper_closedness_commanded": np.array([1.0 - episode.actions[t, 6]], np.float32),
            "height_to_bottom": np.array([states[t, 2]], np.float32),
            "image": images[t], "natural_language_embedding": embedding,
            "natural_language_instruction": instruction,
            "orientation_box": np.zeros((2, 3), np.float32),
            "orientation_start": quats[0].astype(np.float32),
            "robot_orientation_positions_box": np.zeros((3, 3), np.float32),
            "rotation_delta_to_go": (states[-1, 3:6] - states[t, 3:6]).astype(np.float32),
            "src_rotation": quats[t].astype(np.float32),
            "vector_to_go": (states[-1, :3] - states[t, :3]).astype(np.float32),
            "workspace_bounds": bounds}
        action = {"base_displacement_vector": np.zeros(2, np.float32),
                  "base_displacement_vertical_rotation": np.zeros(1, np.float32),
                  "gripper_closedness_action": np.array([relative[t]], np.float32),
                  "rotation_delta": episode.actions[t, 3:6],
                  "terminate_episode": np.array([1, 0, 0] if last else [0, 1, 0], np.int32),
                  "world_vector": episode.actions[t, :3]}
        steps.append({"action": action, "observation": observation, "reward": float(last),
                      "is_first": t == 0, "is_last": last, "is_terminal": last})
    aspects = {"already_success": False, "feasible": True, "has_aspects": True, "success": True,
               "undesirable": False}
    attributes = {"collection_mode": 0, "collection_mode_name": "scripted", "data_type": 0,
                  "data_type_name": "synthetic", "env": 0, "env_name": "synthetic_tabletop",
                  "location": 0, "location_name": "simulation", "objects_family": 0,
                  "objects_family_name": "blocks_balls_bowls_plates", "task_family": 0,
                  "task_family_name": "pick_and_place"}
    return {"aspects": aspects, "attributes": attributes, "steps": steps}


def taco_features() -> F.FeaturesDict:
    gripper_doc = "last dimension is the gripper command (+1 open, -1 close)"
    action = {"actions": _vec(7, "absolute target tcp pose (xyz, euler), " + gripper_doc),
              "rel_actions_gripper": _vec(7, "relative actions in the gripper frame, " + gripper_doc),
              "rel_actions_world": _vec(7, "relative actions in the base frame, " + gripper_doc),
              "terminate_episode": F.Scalar(dtype=np.float32)}
    observation = {
        "depth_gripper": F.Tensor(shape=TACO_GRIPPER, dtype=np.float32, encoding=F.Encoding.ZLIB),
        "depth_static": F.Tensor(shape=TACO_STATIC, dtype=np.float32, encoding=F.Encoding.ZLIB),
        "natural_language_embedding": _vec(512), "natural_language_instruction": F.Text(),
        "rgb_gripper": image_feature(TACO_GRIPPER), "rgb_static": image_feature(TACO_STATIC),
        "robot_obs": _vec(15, "EE position (3), EE orientation in euler angles (3), gripper width "
                              "(1), joint positions (7), gripper action (1)"),
        "structured_language_instruction": F.Text()}
    steps = {"action": F.FeaturesDict(action), "observation": F.FeaturesDict(observation),
             "reward": F.Scalar(dtype=np.float32), **_rlds_flags()}
    return F.FeaturesDict({"steps": F.Dataset(steps)})


def _pseudo_joints(state: np.ndarray) -> np.ndarray:
    """A smooth stand-in for the 7 arm joint angles (the world has no arm kinematics)."""
    x, y, z, yaw = state[0], state[1], state[2], state[5]
    return np.array([np.arctan2(y, x), 0.4 - z, 1.2 * x, -y, yaw, 0.3 + x, z], np.float32)


def taco_example(episode: Episode, rgb_static, rgb_gripper, depth_static, depth_gripper) -> dict:
    """Images uint8[T, H, W, 3] and depths f32[T, H, W] of the static and wrist cameras."""
    count = episode.num_steps
    states = episode.states.astype(np.float64)
    target, container = episode.target, episode.container
    preposition = "in" if container.kind == "bowl" else "on"
    structured = f"place_{target.colour}_{target.kind}_{preposition}_{container.colour}_{container.kind}"
    embedding = pseudo_language_embedding(episode.instruction)
    steps = []
    for t in range(count):
        last = t == count - 1
        gripper = 1.0 if episode.actions[t, 6] > 0.5 else -1.0
        nxt = states[min(t + 1, count - 1)]
        delta = nxt[:6] - states[t, :6]
        yaw = states[t, 5]
        local = np.array([np.cos(yaw) * delta[0] + np.sin(yaw) * delta[1],
                          -np.sin(yaw) * delta[0] + np.cos(yaw) * delta[1], delta[2]])
        rotation = np.clip(delta[3:6] / TACO_REL_ORN_SCALE, -1, 1)
        rel_world = np.concatenate([np.clip(delta[:3] / TACO_REL_POS_SCALE, -1, 1), rotation, [gripper]])
        rel_gripper = np.concatenate([np.clip(local / TACO_REL_POS_SCALE, -1, 1), rotation, [gripper]])
        width = 0.008 + 0.06 * states[t, 6]
        robot_obs = np.concatenate([states[t, :6], [width], _pseudo_joints(states[t]), [gripper]])
        observation = {"depth_gripper": depth_gripper[t], "depth_static": depth_static[t],
                       "natural_language_embedding": embedding,
                       "natural_language_instruction": episode.instruction,
                       "rgb_gripper": rgb_gripper[t], "rgb_static": rgb_static[t],
                       "robot_obs": robot_obs.astype(np.float32),
                       "structured_language_instruction": structured}
        action = {"actions": np.concatenate([nxt[:6], [gripper]]).astype(np.float32),
                  "rel_actions_gripper": rel_gripper.astype(np.float32),
                  "rel_actions_world": rel_world.astype(np.float32),
                  "terminate_episode": float(last)}
        steps.append({"action": action, "observation": observation, "reward": float(last),
                      "is_first": t == 0, "is_last": last, "is_terminal": last})
    return {"steps": steps}

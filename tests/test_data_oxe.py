"""Per-dataset standardisations against numpy statements of the reference formulas
(OpenVLA `rlds/oxe/transforms.py`, `rlds/utils/data_utils.py`).

Eleven datasets go through real TFDS builds of their raw schema (ecot_jax/testing/rlds_fixtures.py) and
the whole `make_trajectory_dataset` path (normalisation off); the other magic-soup datasets
go through `restructure_episode` on in-memory raw trajectories.
"""

from __future__ import annotations

import numpy as np
import pytest
import tensorflow as tf
from scipy.spatial.transform import Rotation

from ecot_jax.testing import rlds_fixtures as rf
from ecot_jax.data.oxe import conversions
from ecot_jax.data.oxe.specs import CAMERA_VIEWS, OXE_DATASETS, get_dataset_spec
from ecot_jax.data.rlds import make_trajectory_dataset, restructure_episode

MAGIC_SOUP_PLUS_MINUS = [
    "fractal20220817_data", "kuka", "bridge_orig", "taco_play", "jaco_play", "berkeley_cable_routing", "roboturk",
    "viola", "berkeley_autolab_ur5", "toto", "stanford_hydra_dataset_converted_externally_to_rlds",
    "austin_buds_dataset_converted_externally_to_rlds", "nyu_franka_play_dataset_converted_externally_to_rlds",
    "furniture_bench_dataset_converted_externally_to_rlds", "ucsd_kitchen_dataset_converted_externally_to_rlds",
    "austin_sailor_dataset_converted_externally_to_rlds", "austin_sirius_dataset_converted_externally_to_rlds",
    "dlr_edan_shared_control_converted_externally_to_rlds", "iamlab_cmu_pickup_insert_converted_externally_to_rlds",
    "utaustin_mutex", "berkeley_fanuc_manipulation", "cmu_stretch", "bc_z", "fmb_dataset", "dobbe",
]


# --- numpy statements of the reference conversions --------------------------------------------


def np_binarize(gripper: np.ndarray) -> np.ndarray:
    out, carry = np.empty(len(gripper), np.float32), gripper[-1]
    for i in reversed(range(len(gripper))):
        if gripper[i] > 0.95:
            carry = 1.0
        elif gripper[i] < 0.05:
            carry = 0.0
        out[i] = carry
    return out


def np_rel2abs(relative: np.ndarray) -> np.ndarray:
    direction = np.where(relative < -0.1, 1, np.where(relative > 0.1, -1, 0))
    commands = direction[direction != 0]
    state = -commands[0] if len(commands) else 1
    out = []
    for d in direction:
        state = d if d != 0 else state
        out.append(state / 2 + 0.5)
    return np.asarray(out, np.float32)


def euler(quaternions: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(quaternions).as_euler("xyz").astype(np.float32)


def zeros(t: int) -> np.ndarray:
    return np.zeros((t, 1), np.float32)


def test_conversions_match_numpy_statements():
    rng = np.random.default_rng(0)
    for gripper in [rf.CONTINUOUS_GRIPPER[i] for i in range(3)] + [rng.uniform(0, 1, 20).tolist()]:
        g = np.asarray(gripper, np.float32)
        np.testing.assert_array_equal(conversions.binarize_gripper_actions(tf.constant(g)).numpy(), np_binarize(g))
    for relative in rf.RELATIVE_GRIPPER + [rng.choice([-1.0, 0.0, 1.0], 15).tolist()]:
        r = np.asarray(relative, np.float32)
        np.testing.assert_array_equal(conversions.relative_to_absolute_gripper(tf.constant(r)).numpy(), np_rel2abs(r))
    quaternions = Rotation.random(64, random_state=1).as_quat().astype(np.float32)
    np.testing.assert_allclose(
        conversions.euler_from_quaternion(tf.constant(quaternions)).numpy(), euler(quaternions), atol=2e-5
    )


def test_euler_at_gimbal_lock_follows_tensorflow_graphics():
    # tensorflow_graphics `euler.from_quaternion` (used by the reference for furniture_bench and
    # iamlab): within 1e-6 of |r20| = 1 it returns pitch = -sign(r20) pi/2, yaw = 0 and puts the
    # whole rotation about x into roll. A plain atan2 formula returns noise for roll / yaw there.
    half = np.sqrt(0.5)
    cases = {
        (0.0, half, 0.0, half): (0.0, np.pi / 2, 0.0),  # pitch +90 deg
        (0.0, -half, 0.0, half): (0.0, -np.pi / 2, 0.0),  # pitch -90 deg
    }
    for roll, yaw in [(0.3, 0.0), (0.5, 0.2), (-1.0, 0.4)]:  # pitch +90: only roll - yaw is defined
        q = Rotation.from_euler("xyz", [roll, np.pi / 2, yaw]).as_quat()
        cases[tuple(q)] = (roll - yaw, np.pi / 2, 0.0)
    quaternions = np.array(list(cases), np.float32)
    got = conversions.euler_from_quaternion(tf.constant(quaternions)).numpy()
    np.testing.assert_allclose(got, np.array(list(cases.values()), np.float32), atol=2e-6)
    assert (got[:, 2] == 0.0).all()


def test_bridge_gripper_binarisation_by_hand():
    # in-between values take the next decided value; a trailing undecided run keeps the raw last value
    g = tf.constant([1.0, 0.6, 0.3, 0.01, 0.4, 0.98, 0.5, 0.7])
    np.testing.assert_allclose(conversions.binarize_gripper_actions(g).numpy(), [1, 0, 0, 0, 1, 1, 0.7, 0.7])


def test_relative_gripper_and_bridge_relabelling_by_hand():
    # rel2abs: +1 close / -1 open, |x| <= 0.1 keeps; before the first command the gripper is in the
    # opposite state; no command at all -> open throughout.
    cases = [([0.0, 0.0, 1.0, 0.0, -1.0, 0.05], [1, 1, 0, 0, 1, 1]),
             ([0.0, -1.0, 0.5, -0.05], [0, 1, 0, 0]),  # leading "keep" before an "open": closed
             ([0.0, 0.1, -0.1], [1, 1, 1])]
    for relative, absolute in cases:
        got = conversions.relative_to_absolute_gripper(tf.constant(relative, tf.float32)).numpy()
        np.testing.assert_array_equal(got, absolute)
    # bridge relabelling: movement t = state[t+1, :6] - state[t, :6], gripper command kept, last step dropped
    state = np.array([[0, 0, 0, 0, 0, 0, 9], [1, 2, 3, 4, 5, 6, 9], [1, 1, 1, 1, 1, 1, 9]], np.float32)
    action = np.array([[7, 7, 7, 7, 7, 7, 1], [7, 7, 7, 7, 7, 7, 0], [7, 7, 7, 7, 7, 7, 1]], np.float32)
    out = conversions.relabel_actions_from_states({"observation": {"state": tf.constant(state)},
                                                   "action": tf.constant(action)})
    np.testing.assert_array_equal(out["action"].numpy(), [[1, 2, 3, 4, 5, 6, 1], [0, -1, -2, -3, -4, -5, 0]])
    np.testing.assert_array_equal(out["observation"]["state"].numpy(), state[:2])


def test_registry_covers_bridge_and_the_whole_magic_soup():
    assert set(MAGIC_SOUP_PLUS_MINUS) <= set(OXE_DATASETS)
    for name in MAGIC_SOUP_PLUS_MINUS:
        spec = OXE_DATASETS[name]
        assert callable(spec.standardize) and spec.image_keys["primary"] is not None
        assert spec.action_normalization_mask == (True,) * 6 + (False,)
    with pytest.raises(KeyError, match="Unknown robot dataset 'nope'"):
        get_dataset_spec("nope")


# --- datasets on real TFDS fixtures ----------------------------------------------------------


def _expected(name: str, ep: dict):
    """(action f32[T', 7], proprio f32[T', P], raw_step int[T']) by the reference formulas."""
    s = lambda path: rf.stack(ep, path).astype(np.float32)  # noqa: E731
    t = len(ep["steps"])
    steps = np.arange(t)
    if name == "bridge_orig":
        action, state = s("action")[1:], s("observation/state")[1:]
        gripper = np_binarize(action[:, -1])
        action = np.concatenate([state[1:, :6] - state[:-1, :6], gripper[:-1, None]], 1)
        proprio = np.concatenate([state[:-1, :6], zeros(t - 2), state[:-1, -1:]], 1)
        return action, proprio, steps[1:-1]
    if name in ("fractal20220817_data", "kuka"):
        g = np_rel2abs(s("action/gripper_closedness_action")[:, 0])[:, None]
        action = np.concatenate([s("action/world_vector"), s("action/rotation_delta"), g], 1)
        pose = "base_pose_tool_reached" if name == "fractal20220817_data" else "clip_function_input/base_pose_tool_reached"
        proprio = np.concatenate([s(f"observation/{pose}"), s("observation/gripper_closed")], 1)
    elif name == "taco_play":
        rel, robot = s("action/rel_actions_world"), s("observation/robot_obs")
        action = np.concatenate([rel[:, :6], np.clip(rel[:, -1:], 0, 1)], 1)
        proprio = np.concatenate([robot[:, :6], zeros(t), robot[:, 7:8]], 1)
    elif name == "jaco_play":
        g = np_rel2abs(s("action/gripper_closedness_action")[:, 0])[:, None]
        action = np.concatenate([s("action/world_vector"), np.zeros((t, 3), np.float32), g], 1)
        pos = s("observation/end_effector_cartesian_pos")
        proprio = np.concatenate([pos[:, :6], zeros(t), pos[:, -1:]], 1)
    elif name == "roboturk":
        g = 1 - np.clip(s("action/gripper_closedness_action"), 0, 1)
        action = np.concatenate([s("action/world_vector"), s("action/rotation_delta"), g], 1)
        proprio = np.zeros((t, 8), np.float32)
    elif name == "viola":
        g = 1 - np.clip(s("action/gripper_closedness_action")[:, None], 0, 1)
        action = np.concatenate([s("action/world_vector"), s("action/rotation_delta"), g], 1)
        proprio = np.concatenate([s("observation/joint_states"), s("observation/gripper_states")], 1)
    elif name == "berkeley_autolab_ur5":
        g = np_rel2abs(s("action/gripper_closedness_action"))[:, None]
        action = np.concatenate([s("action/world_vector"), s("action/rotation_delta"), g], 1)
        proprio = s("observation/robot_state")[:, 6:14]
    elif name == "toto":
        g = s("action/open_gripper")[:, None]
        action = np.concatenate([s("action/world_vector"), s("action/rotation_delta"), g], 1)
        proprio = np.concatenate([s("observation/state"), zeros(t)], 1)
    elif name == "bc_z":
        g = 1 - s("action/future/target_close")[:, :1]
        action = np.concatenate([s("action/future/xyz_residual")[:, :3], s("action/future/axis_angle_residual")[:, :3], g], 1)
        proprio = np.concatenate(
            [s("observation/present/xyz"), s("observation/present/axis_angle"), zeros(t), s("observation/present/sensed_close")], 1
        )
    elif name == "dobbe":
        action, proprio = s("action"), s("observation/state")
    else:
        raise AssertionError(name)
    return action, proprio, steps


FIXTURE_DATASETS = list(rf.SCHEMAS)
UNIT_STATISTICS = {
    part: {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [-1.0] * 7, "max": [1.0] * 7, "q01": [-1.0] * 7, "q99": [1.0] * 7}
    for part in ("action", "proprio")
} | {"num_transitions": 1, "num_trajectories": 1}


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tfds")
    return root, {name: rf.write_fixture(name, str(root)) for name in FIXTURE_DATASETS}


def _images_match_frames(encoded: np.ndarray, raw_frames: np.ndarray, raw_step: np.ndarray) -> None:
    """Each encoded image decodes closest to the raw frame its raw_step names (JPEG is lossy)."""
    for image, step in zip(encoded, raw_step):
        decoded = tf.io.decode_image(image, channels=3).numpy().astype(np.float32)
        errors = [np.abs(decoded - frame.astype(np.float32)).mean() for frame in raw_frames]
        assert int(np.argmin(errors)) == step


@pytest.mark.parametrize("name", FIXTURE_DATASETS)
def test_standardisation_on_real_tfds_fixture(fixture_root, name):
    root, all_written = fixture_root
    written = all_written[name]
    spec = OXE_DATASETS[name]
    dataset, _ = make_trajectory_dataset(  # statistics are tested in test_data_rlds.py: skip computing them
        name, str(root), train=True, normalization="none", skip_unlabeled=False, shuffle_files=False,
        camera_views=CAMERA_VIEWS, statistics=UNIT_STATISTICS,
    )
    by_instruction = {ep["steps"][0].get("language_instruction") or ep["steps"][0]["observation"][
        "natural_language_instruction"]: ep for ep in written}
    trajectories = list(dataset.as_numpy_iterator())
    assert len(trajectories) == len(written)
    for traj in trajectories:
        instruction = traj["task"]["language_instruction"][0].decode()
        episode = by_instruction[instruction]
        action, proprio, raw_step = _expected(name, episode)
        length = len(action)
        assert traj["action"].shape == (length, 1, 7) and traj["action"].dtype == np.float32
        np.testing.assert_allclose(traj["action"][:, 0], action, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(traj["observation"]["proprio"], proprio, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(traj["raw_step"], raw_step)
        np.testing.assert_array_equal(traj["observation"]["timestep"], np.arange(length))
        assert traj["action_pad_mask"].all()
        assert set(traj["task"]["language_instruction"]) == {instruction.encode()}
        assert set(traj["dataset_name"]) == {name.encode()}
        metadata = episode.get("episode_metadata", {})
        assert set(traj["file_path"]) == {metadata.get("file_path", "").encode()}
        expected_id = str(metadata["episode_id"]) if "episode_id" in metadata else ""
        assert set(traj["episode_id"]) == {expected_id.encode()}
        for view in CAMERA_VIEWS:
            key = spec.image_keys[view]
            images = traj["observation"][f"image_{view}"]
            if key is None:
                assert set(images) == {b""}
            else:
                _images_match_frames(images, rf.stack(episode, f"observation/{key}"), raw_step)


# --- the other magic-soup datasets on in-memory raw trajectories ------------------------------


def _random(rng, t, width):
    return rng.uniform(-1.5, 1.5, (t, width)).astype(np.float32)


def _in_memory_case(name: str, rng, t: int = 6):
    """(raw observation dict, raw action, expected action, expected proprio)."""
    obs = {"image": np.array([b"jpeg"] * t), "wrist_image": np.array([b"wrist"] * t)}
    state = None
    if name == "berkeley_cable_routing":
        obs |= {"top_image": obs["image"], "wrist45_image": obs["image"], "robot_state": _random(rng, t, 7)}
        raw = {"world_vector": _random(rng, t, 3), "rotation_delta": _random(rng, t, 3)}
        action = np.concatenate([raw["world_vector"], raw["rotation_delta"], zeros(t)], 1)
        proprio = np.concatenate([obs["robot_state"], zeros(t)], 1)
        return obs, raw, action, proprio
    if name == "fmb_dataset":
        obs = {k: obs["image"] for k in ("image_side_1", "image_side_2", "image_wrist_1")}
        obs |= {"eef_pose": _random(rng, t, 7), "state_gripper_pose": _random(rng, t, 1)[:, 0]}
        raw = _random(rng, t, 7)
        return obs, raw, raw, np.concatenate([obs["eef_pose"], obs["state_gripper_pose"][:, None]], 1)
    widths = {  # name -> (state width, action width)
        "stanford_hydra_dataset_converted_externally_to_rlds": (27, 7),
        "austin_buds_dataset_converted_externally_to_rlds": (24, 7),
        "nyu_franka_play_dataset_converted_externally_to_rlds": (13, 15),
        "furniture_bench_dataset_converted_externally_to_rlds": (35, 8),
        "ucsd_kitchen_dataset_converted_externally_to_rlds": (21, 8),
        "austin_sailor_dataset_converted_externally_to_rlds": (8, 7),
        "austin_sirius_dataset_converted_externally_to_rlds": (8, 7),
        "dlr_edan_shared_control_converted_externally_to_rlds": (7, 7),
        "iamlab_cmu_pickup_insert_converted_externally_to_rlds": (20, 8),
        "utaustin_mutex": (24, 7),
        "berkeley_fanuc_manipulation": (13, 6),
        "cmu_stretch": (4, 8),
    }
    state_width, action_width = widths[name]
    state, raw = _random(rng, t, state_width), _random(rng, t, action_width)
    obs["state"] = state
    inverted_clipped = 1 - np.clip(raw[:, -1:], 0, 1)
    if name == "stanford_hydra_dataset_converted_externally_to_rlds":
        action = np.concatenate([raw[:, :6], 1 - raw[:, -1:]], 1)
        proprio = np.concatenate([state[:, :3], state[:, 7:10], zeros(t), state[:, -3:-2]], 1)
    elif name in ("austin_buds_dataset_converted_externally_to_rlds", "utaustin_mutex"):
        action, proprio = np.concatenate([raw[:, :6], inverted_clipped], 1), state[:, :8]
    elif name == "nyu_franka_play_dataset_converted_externally_to_rlds":
        obs |= {"image_additional_view": obs["image"], "depth": rng.integers(0, 9, (t, 4, 4, 1)).astype(np.int32)}
        obs["depth_additional_view"] = obs["depth"]
        action = np.concatenate([raw[:, -8:-2], np.clip(raw[:, -2:-1], 0, 1)], 1)
        proprio = np.concatenate([state[:, -6:], zeros(t), zeros(t)], 1)
    elif name == "furniture_bench_dataset_converted_externally_to_rlds":
        raw[:, 3:7] = Rotation.random(t, random_state=2).as_quat()
        action = np.concatenate([raw[:, :3], euler(raw[:, 3:7]), inverted_clipped], 1)
        proprio = np.concatenate([state[:, :7], state[:, -1:]], 1)
    elif name == "ucsd_kitchen_dataset_converted_externally_to_rlds":
        action, proprio = raw[:, :7], np.concatenate([state[:, :7], zeros(t)], 1)
    elif name in ("austin_sailor_dataset_converted_externally_to_rlds", "austin_sirius_dataset_converted_externally_to_rlds"):
        action, proprio = np.concatenate([raw[:, :6], inverted_clipped], 1), state
    elif name == "dlr_edan_shared_control_converted_externally_to_rlds":
        action = np.concatenate([raw[:, :6], 1 - raw[:, -1:]], 1)
        proprio = np.concatenate([state, zeros(t)], 1)
    elif name == "iamlab_cmu_pickup_insert_converted_externally_to_rlds":
        raw[:, 3:7] = Rotation.random(t, random_state=3).as_quat()
        action = np.concatenate([raw[:, :3], euler(raw[:, 3:7]), raw[:, 7:8]], 1)
        proprio = np.concatenate([state[:, :7], state[:, 7:8]], 1)
    elif name == "berkeley_fanuc_manipulation":
        action = np.concatenate([raw, 1 - state[:, 6:7]], 1)
        proprio = np.concatenate([state[:, :6], zeros(t), state[:, 6:7]], 1)
    elif name == "cmu_stretch":
        action = raw[:, :7]
        proprio = np.concatenate([state[:, :3], np.zeros((t, 3), np.float32), zeros(t), state[:, -1:]], 1)
    else:
        raise AssertionError(name)
    return obs, raw, action, proprio


IN_MEMORY_DATASETS = [n for n in MAGIC_SOUP_PLUS_MINUS if n not in rf.SCHEMAS]


@pytest.mark.parametrize("name", IN_MEMORY_DATASETS)
def test_standardisation_on_in_memory_trajectory(name):
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    observation, raw_action, action, proprio = _in_memory_case(name, rng)
    t = len(action)
    steps = {
        "observation": tf.nest.map_structure(tf.constant, observation),
        "action": tf.nest.map_structure(tf.constant, raw_action),
        "language_instruction": tf.constant([f"{name} task"] * t),
    }
    if name == "berkeley_cable_routing":  # this one keeps the instruction in the observation
        steps["observation"]["natural_language_instruction"] = steps.pop("language_instruction")
    spec = OXE_DATASETS[name]
    out = restructure_episode({"steps": steps}, spec=spec, camera_views=CAMERA_VIEWS)
    np.testing.assert_allclose(out["action"].numpy(), action, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(out["observation"]["proprio"].numpy(), proprio, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(out["raw_step"].numpy(), np.arange(t))
    assert out["task"]["language_instruction"].numpy().tolist() == [f"{name} task".encode()] * t
    for view in CAMERA_VIEWS:
        expected = observation[spec.image_keys[view]] if spec.image_keys[view] else np.array([b""] * t)
        np.testing.assert_array_equal(out["observation"][f"image_{view}"].numpy(), expected)


def test_restructure_names_missing_key():
    spec = OXE_DATASETS["dobbe"]
    steps = {"observation": {"state": tf.zeros((3, 7))}, "action": tf.zeros((3, 7)), "language_instruction": tf.constant(["a"] * 3)}
    with pytest.raises(KeyError, match="dobbe.*'wrist_image'"):
        restructure_episode({"steps": steps}, spec=spec, camera_views=("primary",))

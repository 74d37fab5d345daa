"""The synthetic tabletop world (`ecot_jax.synthetic`): real TFDS builds in the real
schemas, the ECoT reasoning JSON, LLaVA rows, the movement-primitive rule, determinism,
idempotent and atomic generation, and a camera fit that recovers the projection.

One tiny world (3 Bridge episodes, 2 fractal, 2 taco, 60 VLM rows) is generated per session.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ecot_jax.synthetic import MANIFEST, ensure_synthetic, read_manifest
from ecot_jax.primitives import movement_primitives
from ecot_jax.synthetic.layout import resolve_size

import tensorflow_datasets as tfds

SEED = 7
SIZE = resolve_size("small", episodes=3)   # what `--episodes 3` asks for


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "world"
    ensure_synthetic(root, seed=SEED, size=SIZE, progress=False)
    return root


def _builder(root, name):
    version = read_manifest(root)["datasets"][name]["version"]
    return tfds.builder_from_directory(str(root / "tfds" / name / version))


def _episodes(root, name, split="train"):
    return list(tfds.as_numpy(_builder(root, name).as_dataset(split=split)))


def _steps(episode):
    return list(episode["steps"])


def _reasoning(root):
    with open(root / "embodied_features_bridge.json") as f:
        return json.load(f)


# ---------------------------------------------------------------------------------- TFDS builds

def _leaf_specs(features, prefix=""):
    """{"steps/observation/image_0": (shape, dtype name)} for every leaf feature."""
    out = {}
    for key, feature in features.items():
        name = f"{prefix}{key}"
        if isinstance(feature, tfds.features.Dataset):
            out.update(_leaf_specs(feature.feature, name + "/"))
        elif isinstance(feature, tfds.features.FeaturesDict):
            out.update(_leaf_specs(feature, name + "/"))
        else:
            out[name] = (tuple(feature.shape), np.dtype(feature.np_dtype).name)
    return out


BRIDGE_SPEC = {
    **{f"steps/observation/image_{i}": ((256, 256, 3), "uint8") for i in range(4)},
    "steps/observation/state": ((7,), "float32"), "steps/action": ((7,), "float32"),
    "steps/discount": ((), "float32"), "steps/reward": ((), "float32"),
    "steps/is_first": ((), "bool"), "steps/is_last": ((), "bool"), "steps/is_terminal": ((), "bool"),
    "steps/language_instruction": ((), "object"), "steps/language_embedding": ((512,), "float32"),
    "episode_metadata/file_path": ((), "object"), "episode_metadata/episode_id": ((), "int32"),
    **{f"episode_metadata/has_image_{i}": ((), "bool") for i in range(4)},
    "episode_metadata/has_language": ((), "bool"),
}
FRACTAL_SPEC = {
    "steps/observation/image": ((256, 320, 3), "uint8"),
    "steps/observation/base_pose_tool_reached": ((7,), "float32"),
    "steps/observation/gripper_closed": ((1,), "float32"),
    "steps/observation/gripper_closedness_commanded": ((1,), "float32"),
    "steps/observation/height_to_bottom": ((1,), "float32"),
    "steps/observation/natural_language_embedding": ((512,), "float32"),
    "steps/observation/natural_language_instruction": ((), "object"),
    "steps/observation/orientation_box": ((2, 3), "float32"),
    "steps/observation/orientation_start": ((4,), "float32"),
    "steps/observation/robot_orientation_positions_box": ((3, 3), "float32"),
    "steps/observation/rotation_delta_to_go": ((3,), "float32"),
    "steps/observation/src_rotation": ((4,), "float32"),
    "steps/observation/vector_to_go": ((3,), "float32"),
    "steps/observation/workspace_bounds": ((3, 3), "float32"),
    "steps/action/world_vector": ((3,), "float32"), "steps/action/rotation_delta": ((3,), "float32"),
    "steps/action/gripper_closedness_action": ((1,), "float32"),
    "steps/action/terminate_episode": ((3,), "int32"),
    "steps/action/base_displacement_vector": ((2,), "float32"),
    "steps/action/base_displacement_vertical_rotation": ((1,), "float32"),
    "steps/reward": ((), "float32"), "steps/is_first": ((), "bool"), "steps/is_last": ((), "bool"),
    "steps/is_terminal": ((), "bool"),
    **{f"aspects/{k}": ((), "bool") for k in ("already_success", "feasible", "has_aspects", "success", "undesirable")},
    **{f"attributes/{k}": ((), "int64") for k in ("collection_mode", "data_type", "env", "location",
                                                  "objects_family", "task_family")},
    **{f"attributes/{k}_name": ((), "object") for k in ("collection_mode", "data_type", "env", "location",
                                                        "objects_family", "task_family")},
}
TACO_SPEC = {
    "steps/observation/rgb_static": ((150, 200, 3), "uint8"),
    "steps/observation/rgb_gripper": ((84, 84, 3), "uint8"),
    "steps/observation/depth_static": ((150, 200), "float32"),
    "steps/observation/depth_gripper": ((84, 84), "float32"),
    "steps/observation/robot_obs": ((15,), "float32"),
    "steps/observation/natural_language_embedding": ((512,), "float32"),
    "steps/observation/natural_language_instruction": ((), "object"),
    "steps/observation/structured_language_instruction": ((), "object"),
    "steps/action/actions": ((7,), "float32"), "steps/action/rel_actions_world": ((7,), "float32"),
    "steps/action/rel_actions_gripper": ((7,), "float32"),
    "steps/action/terminate_episode": ((), "float32"),
    "steps/reward": ((), "float32"), "steps/is_first": ((), "bool"), "steps/is_last": ((), "bool"),
    "steps/is_terminal": ((), "bool"),
}


@pytest.mark.parametrize("name, spec, splits", [
    ("bridge_orig", BRIDGE_SPEC, {"train": 2, "val": 1}),
    ("fractal20220817_data", FRACTAL_SPEC, {"train": 2}),
    ("taco_play", TACO_SPEC, {"train": 2}),
])
def test_tfds_builds_have_the_real_schema(world, name, spec, splits):
    version_dir = world / "tfds" / name / read_manifest(world)["datasets"][name]["version"]
    assert (version_dir / "dataset_info.json").is_file() and (version_dir / "features.json").is_file()
    builder = _builder(world, name)
    assert _leaf_specs(builder.info.features) == spec
    assert {k: v.num_examples for k, v in builder.info.splits.items()} == splits
    images = [k for k, (shape, _) in spec.items() if len(shape) == 3]
    for key in images:   # images are encoded on disk, not raw tensors
        feature = builder.info.features
        for part in key.split("/"):
            feature = feature.feature[part] if isinstance(feature, tfds.features.Dataset) else feature[part]
        assert isinstance(feature, tfds.features.Image) and feature.encoding_format == "jpeg"
    episode = _episodes(world, name)[0]
    step = _steps(episode)[0]
    for key in images:
        value = step
        for part in key.split("/")[1:]:
            value = value[part]
        assert value.dtype == np.uint8 and value.shape == spec[key][0]
        unused_slot = key.endswith(("image_2", "image_3"))   # has_image_2/3 are False, as in Bridge
        assert (value.max() == 0) if unused_slot else (value.std() > 10), key


def test_bridge_build_opens_by_name_like_openvla(world):
    builder = tfds.builder("bridge_orig", data_dir=str(world / "tfds"))
    assert builder.info.splits["train"].num_examples == 2
    assert len(list(tfds.load("bridge_orig", data_dir=str(world / "tfds"), split="val"))) == 1


def test_bridge_actions_are_state_deltas_with_real_first_and_last_rows(world):
    for split in ("train", "val"):
        for episode in _episodes(world, "bridge_orig", split):
            steps = _steps(episode)
            states = np.stack([s["observation"]["state"] for s in steps])
            actions = np.stack([s["action"] for s in steps])
            assert 20 <= len(steps) <= 40
            np.testing.assert_allclose(actions[1:-1, :6], states[2:, :6] - states[1:-1, :6], atol=1e-6)
            assert not actions[0].any() and not actions[-1].any()   # as in the real Bridge build
            assert set(np.unique(actions[1:-1, 6])) == {0.0, 1.0}
            assert states[0, 6] == 1.0 and states[:, 6].min() < 0.7   # starts open, closes on the object
            assert [bool(s["is_first"]) for s in steps] == [True] + [False] * (len(steps) - 1)
            assert [bool(s["is_last"]) for s in steps] == [False] * (len(steps) - 1) + [True]
            assert len({s["language_instruction"] for s in steps}) == 1
            metadata = episode["episode_metadata"]
            assert metadata["has_image_0"] and metadata["has_image_1"] and not metadata["has_image_2"]


def test_fractal_and_taco_gripper_conventions(world):
    for episode in _episodes(world, "fractal20220817_data"):
        steps = _steps(episode)
        relative = np.array([s["action"]["gripper_closedness_action"][0] for s in steps])
        closed = np.array([s["observation"]["gripper_closed"][0] for s in steps])
        # RT-1 relative gripper: one +1 (close) impulse, then one -1 (open) impulse.
        assert list(relative[relative != 0]) == [1.0, -1.0]
        assert closed[0] == 0.0 and closed.max() > 0.3
        terminate = np.stack([s["action"]["terminate_episode"] for s in steps])
        assert (terminate[:-1] == [0, 1, 0]).all() and (terminate[-1] == [1, 0, 0]).all()
        pose = np.stack([s["observation"]["base_pose_tool_reached"] for s in steps])
        np.testing.assert_allclose(np.linalg.norm(pose[:, 3:], axis=1), 1.0, atol=1e-5)
        np.testing.assert_allclose(np.stack([s["action"]["world_vector"] for s in steps])[:-1],
                                   pose[1:, :3] - pose[:-1, :3], atol=1e-6)
    for episode in _episodes(world, "taco_play"):
        steps = _steps(episode)
        robot_obs = np.stack([s["observation"]["robot_obs"] for s in steps])
        rel = np.stack([s["action"]["rel_actions_world"] for s in steps])
        assert set(np.unique(rel[:, 6])) == {-1.0, 1.0}       # CALVIN: +1 open, -1 close
        np.testing.assert_array_equal(robot_obs[:, 14], rel[:, 6])
        assert np.abs(rel[:, :6]).max() < 1.0                  # never clipped
        depth = steps[0]["observation"]["depth_static"]
        assert depth.dtype == np.float32 and 0.1 < depth.min() < depth.max() <= 3.0
        absolute = np.stack([s["action"]["actions"] for s in steps])
        np.testing.assert_allclose(absolute[:-1, :6], robot_obs[1:, :6], atol=1e-6)


# ------------------------------------------------------------------------------ reasoning JSON

def test_reasoning_json_has_the_released_schema(world):
    records = _reasoning(world)
    bridge = {(e["episode_metadata"]["file_path"].decode(), str(e["episode_metadata"]["episode_id"])): e
              for split in ("train", "val") for e in _episodes(world, "bridge_orig", split)}
    assert {(fp, eid) for fp, eps in records.items() for eid in eps} == set(bridge)
    assert any(len(eps) > 1 for eps in records.values())   # several episodes share a file
    for (file_path, episode_id), episode in bridge.items():
        record = records[file_path][episode_id]
        assert set(record) == {"reasoning", "features", "metadata"}
        steps = _steps(episode)
        count = len(steps)
        assert record["metadata"] == {
            "episode_id": episode_id, "file_path": file_path, "n_steps": count,
            "language_instruction": steps[0]["language_instruction"].decode(),
            "caption": record["metadata"]["caption"]}
        assert list(record["reasoning"]) == [str(t) for t in range(count)]   # raw steps from 0
        for step in record["reasoning"].values():
            assert set(step) == {"task", "plan", "subtask", "subtask_reason", "move", "move_reason"}
            assert all(isinstance(v, str) and v for v in step.values())
        features = record["features"]
        assert {"gripper_position", "bboxes", "move_primitive"} <= set(features)
        assert all(len(features[k]) == count for k in ("gripper_position", "bboxes", "move_primitive"))
        for point in features["gripper_position"]:
            assert len(point) == 2 and all(isinstance(c, int) and 0 <= c < 256 for c in point)
        for detections in features["bboxes"]:
            for score, phrase, box in detections:
                assert 0.0 < score <= 1.0 and phrase.startswith("the ")
                assert all(isinstance(c, int) for c in box) and 0 <= box[0] <= box[2] < 256
                assert 0 <= box[1] <= box[3] < 256
        states = np.stack([s["observation"]["state"] for s in steps])
        assert features["move_primitive"] == movement_primitives(states)
        assert [s["move"] for s in record["reasoning"].values()] == features["move_primitive"]


def test_reasoning_differs_between_neighbouring_raw_steps(world):
    """Lets the join test catch an off-by-one: raw step k and k+1 carry different chains."""
    for episodes in _reasoning(world).values():
        for record in episodes.values():
            points = record["features"]["gripper_position"]
            moving = [t for t in range(len(points) - 1) if points[t] != points[t + 1]]
            assert len(moving) > 0.6 * len(points)


def test_json_boxes_cover_the_object_in_the_decoded_image(world):
    from ecot_jax.sim.world import COLOURS
    episode = _episodes(world, "bridge_orig")[0]
    metadata = episode["episode_metadata"]
    record = _reasoning(world)[metadata["file_path"].decode()][str(metadata["episode_id"])]
    for t, step in enumerate(_steps(episode)):
        image = step["observation"]["image_0"].astype(np.float32)
        for _, phrase, (x0, y0, x1, y1) in record["features"]["bboxes"][t]:
            colour = np.array(COLOURS[phrase.split()[1]], np.float32)
            crop = image[y0:y1 + 1, x0:x1 + 1].reshape(-1, 3)
            # Shaded versions of the colour: the pixel is close to colour * k for some k.
            k = np.clip(crop @ colour / (colour @ colour), 0.3, 1.3)
            close = np.linalg.norm(crop - k[:, None] * colour, axis=1) < 40
            # Not more: a 6 cm ball put in a bowl covers a quarter of the bowl's box.
            assert close.mean() > 0.2, (t, phrase)


def test_renderer_boxes_are_tight_around_visible_pixels():
    from ecot_jax.sim.env import TabletopEnv, episode_cameras
    from ecot_jax.sim.expert import record_episode
    from ecot_jax.sim.render import render_view, visible_boxes
    from ecot_jax.sim.tasks import suite_task

    episode = record_episode(TabletopEnv(render=False), 3, suite_task("clutter", 3))
    camera = episode_cameras(episode.seed)[0]
    seen = 0
    for t in range(0, episode.num_steps, 4):
        objects = episode.objects_at(t)
        view = render_view(camera, objects, episode.gripper_at(t), labels=True)
        boxes = {phrase: box for _, phrase, box in visible_boxes(view.labels, view.silhouette_area, objects)}
        for index, obj in enumerate(objects):
            rows, cols = np.nonzero(view.labels == index + 1)
            if obj.phrase not in boxes:
                assert rows.size < 12
                continue
            x0, y0, x1, y1 = boxes[obj.phrase]
            assert (x0, y0, x1, y1) == (cols.min(), rows.min(), cols.max(), rows.max())
            assert rows.size <= view.silhouette_area[index]
            seen += 1
    assert seen >= 3


def test_camera_fit_recovers_the_projection_from_one_episode(world):
    from ecot_jax.sim.world import fit_projection
    records = _reasoning(world)
    for episode in _episodes(world, "bridge_orig"):
        metadata = episode["episode_metadata"]
        record = records[metadata["file_path"].decode()][str(metadata["episode_id"])]
        xyz = np.stack([s["observation"]["state"][:3] for s in _steps(episode)]).astype(np.float64)
        pixels = np.array(record["features"]["gripper_position"], np.float64)
        projection = fit_projection(xyz, pixels)
        homogeneous = np.c_[xyz, np.ones(len(xyz))] @ projection.T
        error = np.linalg.norm(homogeneous[:, :2] / homogeneous[:, 2:] - pixels, axis=1)
        assert error.max() < 1.0, error.max()
        # A wrong camera (another episode's jittered one) does not fit these points.
        shuffled = pixels[::-1]
        homogeneous = np.c_[xyz, np.ones(len(xyz))] @ fit_projection(xyz, shuffled).T
        assert np.linalg.norm(homogeneous[:, :2] / homogeneous[:, 2:] - shuffled, axis=1).max() > 5.0


# ------------------------------------------------------------------------------- movement rule

def _states(xyz_steps=(0, 0, 0), rpy_steps=(0, 0, 0), gripper=None, count=4):
    states = np.zeros((count, 7))
    states[:, :3] = np.arange(count)[:, None] * np.asarray(xyz_steps, float)
    states[:, 3:6] = np.arange(count)[:, None] * np.asarray(rpy_steps, float)
    states[:, 6] = 1.0 if gripper is None else gripper
    return states


@pytest.mark.parametrize("states, expected", [
    # 2 cm/step forward: windows of 3 steps see 6 cm; the 2-state window at the end sees 2 cm.
    (_states((0.02, 0, 0), count=5), ["move forward"] * 3 + ["stop", "stop"]),
    (_states((-0.02, -0.02, 0)), ["move backward right"] * 2 + ["stop", "stop"]),
    # L1 of (0.15, 0.06, 0) exceeds 0.09: rescaled to (0.064, 0.026, 0) -> y no longer passes.
    (_states((0.05, 0.02, 0)), ["move forward"] * 4),
    # Below the L1 limit nothing is rescaled: (0.009, 0.042, 0.036) -> left and up pass.
    (_states((0.003, 0.014, 0.012)), ["move left up", "stop", "stop", "stop"]),
    # Rotations are divided by 10: 0.4 rad over 3 steps passes, 0.25 does not.
    (_states(rpy_steps=(0, 0, 0.4 / 3)), ["rotate counterclockwise", "stop", "stop", "stop"]),
    (_states(rpy_steps=(0, 0, -0.4 / 3)), ["rotate clockwise", "stop", "stop", "stop"]),
    (_states(rpy_steps=(0, 0, 0.25 / 3)), ["stop"] * 4),
    # Pitch is used when roll gives 0; roll wins when both pass.
    (_states(rpy_steps=(0, -0.5 / 3, 0)), ["tilt down", "tilt down", "stop", "stop"]),
    (_states(rpy_steps=(0.5 / 3, -0.5 / 3, 0)), ["tilt up", "tilt up", "stop", "stop"]),
    (_states(gripper=[1.0, 0.7, 0.5, 0.5]), ["close gripper", "close gripper", "stop", "stop"]),
    # Part order: move, tilt, rotate, gripper. (Three axes can never pass together: after the
    # rescale the xyz L1 is at most 0.09, so at most two components exceed 0.03.)
    (_states((-0.035, -0.035, 0), (0, 0.2, -0.2), gripper=[0.5, 0.5, 0.5, 1.0]),
     ["move backward right, tilt up, rotate clockwise, open gripper"] * 2
     + ["move backward right, open gripper"] * 2),
    (np.zeros((1, 7)), ["stop"]),
])
def test_movement_primitive_rule_on_hand_made_states(states, expected):
    assert movement_primitives(states) == expected


def test_movement_primitives_reject_bad_shapes():
    with pytest.raises(ValueError, match=r"\[T, 7\]"):
        movement_primitives(np.zeros((4, 6)))


# ---------------------------------------------------------------------------------- VLM, text

def test_llava_rows_are_valid_and_answers_match_the_scene(world):
    with open(world / "vlm" / "llava_synthetic.json") as f:
        rows = json.load(f)
    assert len(rows) == SIZE.vlm_rows and len({r["id"] for r in rows}) == len(rows)
    text_only = [r for r in rows if "image" not in r]
    assert 1 <= len(text_only) < len(rows) // 4
    for row in rows:
        turns = row["conversations"]
        assert [t["from"] for t in turns] == ["human", "gpt"] * (len(turns) // 2) and turns
        assert turns[0]["value"].startswith("<image>\n") == ("image" in row)
        assert all("<image>" not in t["value"] for t in turns[1:])
        if "image" in row:
            assert (world / "vlm" / "images" / row["image"]).is_file()
        for question, answer in zip(turns[::2], turns[1::2]):
            if "bounding box" in question["value"]:
                box = json.loads(answer["value"])
                assert len(box) == 4 and 0 <= box[0] <= box[2] < 256 and 0 <= box[1] <= box[3] < 256
    from ecot_jax.data.vlm import load_llava
    source = load_llava(str(world / "vlm" / "llava_synthetic.json"), str(world / "vlm" / "images"))
    assert len(source.examples) == len(rows), source.summary()


def test_tokenizer_is_trained_on_the_world_text(world):
    from ecot_jax.text.tokenizer import load_tokenizer
    tokenizer = load_tokenizer(world / "tokenizer")
    instruction = _reasoning(world)
    instruction = next(iter(next(iter(instruction.values())).values()))["metadata"]["language_instruction"]
    ids = tokenizer(instruction).input_ids
    assert ids[0] == tokenizer.bos_token_id and tokenizer.unk_token_id not in ids
    assert len(ids) < len(instruction.split()) * 2 + 2     # whole words, not bytes
    assert tokenizer.vocab_size == 1024


# --------------------------------------------------------------- determinism and generation

def test_same_seed_gives_identical_world(world, tmp_path):
    from ecot_jax.synthetic import generate_world
    again = tmp_path / "again"
    generate_world(str(again), seed=SEED, size=SIZE, progress=False)
    for name in ("embodied_features_bridge.json", "vlm/llava_synthetic.json", MANIFEST,
                 "tokenizer/tokenizer.json"):
        assert (world / name).read_bytes() == (again / name).read_bytes(), name
    for image in sorted(os.listdir(world / "vlm" / "images"))[:10]:
        assert (world / "vlm" / "images" / image).read_bytes() == (again / "vlm" / "images" / image).read_bytes()
    for name in ("bridge_orig", "fractal20220817_data", "taco_play"):
        for first, second in zip(_episodes(world, name), _episodes(again, name), strict=True):
            for a, b in zip(_steps(first), _steps(second), strict=True):
                leaves_a, leaves_b = _flatten(a), _flatten(b)
                assert leaves_a.keys() == leaves_b.keys()
                for key in leaves_a:
                    np.testing.assert_array_equal(leaves_a[key], leaves_b[key], err_msg=f"{name} {key}")


def _flatten(tree, prefix=""):
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}/"))
        else:
            out[prefix + key] = value
    return out


def test_different_seeds_give_different_scenes():
    from ecot_jax.sim.world import sample_scene
    first = sample_scene(np.random.default_rng(0))
    assert first == sample_scene(np.random.default_rng(0))
    assert first != sample_scene(np.random.default_rng(1))


def test_ensure_synthetic_is_idempotent_and_checks_settings(world):
    stamp = (world / MANIFEST).stat().st_mtime_ns
    assert ensure_synthetic(world, progress=False) == world
    assert ensure_synthetic(world, seed=SEED, size=SIZE, progress=False) == world
    assert (world / MANIFEST).stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="seed=7"):
        ensure_synthetic(world, seed=SEED + 1, progress=False)
    from ecot_jax.synthetic.__main__ import main
    assert main(["--out", str(world), "--episodes", "3", "--seed", str(SEED)]) == 0
    assert (world / MANIFEST).stat().st_mtime_ns == stamp


def test_failed_generation_leaves_nothing_and_stale_partials_are_removed(tmp_path, monkeypatch):
    from ecot_jax.synthetic import generate

    root = tmp_path / "world"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    stale = tmp_path / f".world.partial-{int(dead.stdout)}-deadbeef"
    (stale / "tfds").mkdir(parents=True)      # what a killed run leaves behind
    calls = []
    real_write = generate.write_tfds

    def interrupted(*args, **kwargs):   # Bridge is written, then the run dies
        calls.append(sorted(p.name for p in tmp_path.iterdir()))
        if len(calls) > 1:
            raise KeyboardInterrupt("interrupted while writing fractal20220817_data")
        return real_write(*args, **kwargs)

    monkeypatch.setattr(generate, "write_tfds", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ensure_synthetic(root, seed=1, size=resolve_size("small", episodes=1), progress=False)
    assert stale.name not in calls[0] and len(calls[0]) == 1   # only this run's partial folder
    assert sorted(tmp_path.iterdir()) == []                    # no world, no partial folder

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not a world")
    with pytest.raises(FileExistsError, match="holds no manifest.json"):
        ensure_synthetic(foreign, progress=False)


def _old_world(root, version=1):
    root.mkdir(parents=True)
    (root / "old.txt").write_text("from the previous generator")
    sizes = {"bridge_episodes": 1, "fractal_episodes": 2, "taco_episodes": 2, "vlm_rows": 60}
    (root / MANIFEST).write_text(json.dumps({"generator_version": version, "seed": 1, "sizes": sizes}))


def test_outdated_world_is_replaced_only_once_the_new_one_is_complete(tmp_path, monkeypatch):
    import ecot_jax.synthetic as synthetic
    from ecot_jax.synthetic import generate
    from ecot_jax.synthetic.layout import GENERATOR_VERSION

    root = tmp_path / "world"
    _old_world(root)
    real_write = generate.write_tfds
    writes = []

    def interrupted(*args, **kwargs):
        writes.append(args[0])
        if len(writes) > 1:
            raise KeyboardInterrupt("interrupted")
        return real_write(*args, **kwargs)

    monkeypatch.setattr(generate, "write_tfds", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ensure_synthetic(root, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"]        # no partial left
    assert (root / "old.txt").is_file()                                    # old world intact

    made = []

    def fake_generate(out_dir, *, seed, size, action_noise, progress):
        made.append((seed, size, action_noise))
        os.makedirs(out_dir)
        with open(os.path.join(out_dir, MANIFEST), "w") as f:
            json.dump({"generator_version": GENERATOR_VERSION, "seed": seed,
                       "sizes": size.__dict__}, f)

    monkeypatch.setattr(synthetic, "generate_world", fake_generate)
    ensure_synthetic(root, progress=False)
    assert made == [(1, resolve_size("small", episodes=1), 0.0)]           # its own seed, sizes, options
    assert read_manifest(root)["generator_version"] == GENERATOR_VERSION
    assert sorted(p.name for p in tmp_path.iterdir()) == ["world"] and not (root / "old.txt").exists()


def test_config_asks_for_the_world_with_its_recovery_data(tmp_path, monkeypatch):
    """`config.data.synthetic_action_noise` reaches the generator (a new world holds bridge_noisy
    at that noise); an existing world made with another noise is refused, and 0 (the default)
    accepts whatever recovery data a world holds."""
    import ml_collections

    import ecot_jax.synthetic as synthetic
    from ecot_jax.synthetic import ensure_for_config
    from ecot_jax.synthetic.layout import GENERATOR_VERSION
    from ecot_jax.training.config_defaults import base_config

    made = []

    def fake_generate(out_dir, *, seed, size, action_noise, progress):
        made.append(action_noise)
        os.makedirs(out_dir)
        with open(os.path.join(out_dir, MANIFEST), "w") as f:
            json.dump({"generator_version": GENERATOR_VERSION, "seed": seed, "sizes": size.__dict__,
                       "options": {"action_noise": action_noise}}, f)

    monkeypatch.setattr(synthetic, "generate_world", fake_generate)
    data = ml_collections.ConfigDict(base_config().data.to_dict())
    data.root, data.synthetic_episodes, data.synthetic_action_noise = str(tmp_path / "world"), 3, 0.25
    ensure_for_config(data)
    assert made == [0.25] and read_manifest(data.root)["options"] == {"action_noise": 0.25}
    data.synthetic_action_noise = 0.5
    with pytest.raises(ValueError, match="action_noise=0.25, not the requested 0.5"):
        ensure_for_config(data)
    data.synthetic_action_noise = 0.0
    ensure_for_config(data)
    data.root = str(tmp_path / "clean")
    ensure_for_config(data)
    assert made == [0.25, 0.0]


# ------------------------------------------------------------------------------ split hygiene

def _fractal_pattern():
    import re
    from ecot_jax.sim.world import COLOURS, CONTAINER_KINDS, PICKABLE_KINDS
    colour, pick, cont = "|".join(COLOURS), "|".join(PICKABLE_KINDS), "|".join(CONTAINER_KINDS)
    return re.compile(rf"^place (?:{colour}) (?:{pick}) (?:into|onto) (?:{colour}) (?:{cont})$")


def test_training_data_never_holds_a_held_out_object_phrasing_or_relation(world):
    """Split hygiene over everything the generator wrote: instructions of the three robot
    datasets (every split), the reasoning JSON and the VLM rows."""
    from ecot_jax.sim.splits import (HELD_OUT_RELATIONS, TRAIN_RELATIONS, TRAIN_TEMPLATES,
                                     held_out_mentions, match_instruction, parse_relational)
    manifest = read_manifest(world)
    instructions = []
    for name in ("bridge_orig", "taco_play"):
        for split in manifest["datasets"][name]["splits"]:
            for episode in _episodes(world, name, split):
                key = "language_instruction" if name == "bridge_orig" else "observation"
                step = _steps(episode)[0]
                text = step[key] if name == "bridge_orig" else step[key]["natural_language_instruction"]
                instructions.append(text.decode())
    assert len(instructions) == SIZE.bridge_episodes + SIZE.taco_episodes
    for instruction in instructions:
        matched = match_instruction(instruction)
        assert matched is not None and matched[0] in TRAIN_TEMPLATES, instruction
        relation = parse_relational(matched[1])
        if relation is not None:
            assert relation[1:] in TRAIN_RELATIONS and relation[1:] not in HELD_OUT_RELATIONS
    fractal = [_steps(e)[0]["observation"]["natural_language_instruction"].decode()
               for e in _episodes(world, "fractal20220817_data")]
    assert fractal and all(_fractal_pattern().match(text) for text in fractal), fractal
    texts = instructions + fractal + [(world / "embodied_features_bridge.json").read_text(),
                                      (world / "vlm" / "llava_synthetic.json").read_text()]
    assert [held_out_mentions(text) for text in texts] == [[]] * len(texts)
    # The check itself finds held-out pairs where they are named.
    assert held_out_mentions('{"answer": "The block is purple."}') == ["purple block"]


def test_bridge_episodes_are_expert_recordings_that_replay_in_the_simulator(world):
    """The written Bridge episodes are the simulator's expert episodes: re-recording the same
    stream gives the written states and actions, and the written actions replayed open-loop in
    `TabletopEnv` reproduce the written states (step 0's action is zeroed in Bridge's format,
    so the replay uses the expert's no-motion, gripper-open first step there)."""
    from ecot_jax.synthetic import generate
    from ecot_jax.sim.env import TabletopEnv

    rng = np.random.default_rng(np.random.SeedSequence(SEED).spawn(4)[0])
    recorded = generate._episodes(rng, SIZE.bridge_episodes, SEED, "bridge_orig")
    written = {(e["episode_metadata"]["file_path"].decode(), int(e["episode_metadata"]["episode_id"])): e
               for split in ("train", "val") for e in _episodes(world, "bridge_orig", split)}
    env = TabletopEnv(render=False, end_on_success=False)
    for index, episode in enumerate(recorded):
        steps = _steps(written[(f"/synthetic/bridge/scene_{index // 3:04d}.npy", index % 3)])
        states = np.stack([s["observation"]["state"] for s in steps])
        actions = np.stack([s["action"] for s in steps])
        np.testing.assert_array_equal(states, episode.states)
        np.testing.assert_array_equal(actions[1:-1], episode.actions[1:-1])
        assert steps[0]["language_instruction"].decode() == episode.instruction
        actions[0] = [0, 0, 0, 0, 0, 0, 1]
        env.reset(episode.seed, episode.task)
        replayed = [env.state.proprio]
        for action in actions[:-1]:
            replayed.append(env.step(action)[0].proprio)
        np.testing.assert_array_equal(np.stack(replayed), states)
        assert env.success()


# ------------------------------------------------------------------------------- recovery data

def test_noise_injection_world_records_clean_labels_and_keeps_the_splits(tmp_path):
    """`--action_noise=K`: `bridge_noisy` holds episodes whose states were reached with noise and
    whose actions are the expert's clean labels there; read through the project's RLDS reader the
    labels survive (not relabelled from state differences, as bridge_orig's actions are); the
    manifest records how each dataset was made; the held-out splits hold for it too."""
    from ecot_jax.data.oxe.specs import get_dataset_spec
    from ecot_jax.data.rlds import open_builder, read_trajectories
    from ecot_jax.sim.splits import TRAIN_TEMPLATES, held_out_mentions, match_instruction

    root = tmp_path / "noisy"
    size = resolve_size("small", episodes=3)
    ensure_synthetic(root, seed=SEED, size=size, action_noise=0.25, progress=False)
    manifest = read_manifest(root)
    assert manifest["options"] == {"action_noise": 0.25}
    noisy = manifest["datasets"]["bridge_noisy"]
    assert noisy["made_by"]["action_noise"] == 0.25 and noisy["splits"] == {"train": 2}
    assert manifest["datasets"]["bridge_orig"]["made_by"] == {"policy": "expert", "action_noise": 0.0}
    with pytest.raises(ValueError, match="action_noise"):
        ensure_synthetic(root, action_noise=0.5, progress=False)   # never regenerated behind one's back
    episodes = _episodes(root, "bridge_noisy")
    reasoning = json.loads((root / noisy["reasoning_json"]).read_text())
    for episode in episodes:
        steps = _steps(episode)
        states = np.stack([s["observation"]["state"] for s in steps])
        actions = np.stack([s["action"] for s in steps])
        assert np.abs(actions[1:-1, :6] - (states[2:, :6] - states[1:-1, :6])).max() > 0.005
        instruction = steps[0]["language_instruction"].decode()
        assert match_instruction(instruction)[0] in TRAIN_TEMPLATES and not held_out_mentions(instruction)
        metadata = episode["episode_metadata"]
        record = reasoning[metadata["file_path"].decode()][str(int(metadata["episode_id"]))]
        assert record["metadata"]["n_steps"] == len(steps)
    assert held_out_mentions((root / noisy["reasoning_json"]).read_text()) == []
    spec = get_dataset_spec("bridge_noisy")
    builder = open_builder("bridge_noisy", str(root / "tfds"))
    read = list(read_trajectories(builder, spec, split="train", shuffle_files=False).as_numpy_iterator())
    for trajectory, episode in zip(read, episodes, strict=True):
        written = np.stack([s["action"] for s in _steps(episode)])
        np.testing.assert_allclose(trajectory["action"][:, :6], written[1:-1, :6], atol=1e-7)
    # The clean world's Bridge data is unchanged by the option (same seed, same bytes).
    clean = tmp_path / "clean"
    ensure_synthetic(clean, seed=SEED, size=size, progress=False)
    for first, second in zip(_episodes(clean, "bridge_orig"), _episodes(root, "bridge_orig"), strict=True):
        np.testing.assert_array_equal(np.stack([s["action"] for s in _steps(first)]),
                                      np.stack([s["action"] for s in _steps(second)]))


class _Recording:
    """A `BatchPolicy` wrapper that keeps a copy of every state its policy acts on, by env seed."""

    def __init__(self, inner, envs):
        self.inner, self.envs, self.states = inner, envs, {}

    def reset(self, slots):
        self.inner.reset(slots)

    def act(self, slots, observations):
        import copy
        for slot in slots:
            self.states.setdefault(self.envs[slot].seed, []).append(copy.deepcopy(self.envs[slot].state))
        return self.inner.act(slots, observations)

    def close(self):
        getattr(self.inner, "close", lambda: None)()


class _NoisyExpert:
    """The expert plus Gaussian noise of half its step: a model-free policy that leaves its path."""

    def __init__(self, envs):
        self.envs, self.rng = envs, np.random.default_rng(0)

    def reset(self, slots):
        pass

    def act(self, slots, observations):
        from ecot_jax.client.protocols import PolicyAct
        from ecot_jax.sim.expert import expert_action, noise_scale
        return [PolicyAct(action=expert_action(self.envs[s]) + self.rng.normal(0, 1, 7) * noise_scale(0.5),
                          chain_text="", action_valid=True) for s in slots]


def _assert_expert_labels(episode, moves, states):
    """Every visited state (those the policy acted on, and the final one) carries the expert's label."""
    from ecot_jax.synthetic.reasoning import expert_move
    from ecot_jax.sim.expert import Expert

    expert = Expert(episode.task, episode.seed)
    assert episode.num_steps == len(states) + 1
    for t, state in enumerate(states):
        action, phase = expert.act(state)
        np.testing.assert_array_equal(episode.poses[t], np.concatenate([state.pose, [state.opening]]))
        np.testing.assert_array_equal(episode.actions[t], action)
        assert episode.phases[t] == phase and moves[t] == expert_move(expert, state)


def test_dagger_episodes_keep_their_own_scene_when_a_slot_runs_the_next_one():
    """One env slot runs three episodes in turn (scenes of different object counts): each recorded
    episode holds its own task, seed and objects, and its success, not the slot's later episode's."""
    from ecot_jax.synthetic.dagger import dagger_tasks, roll_out

    tasks = dagger_tasks(5, 3)
    recorders = []

    def noisy(envs):
        recorders.append(_Recording(_NoisyExpert(envs), envs))
        return recorders[-1]

    episodes, moves = roll_out(noisy, tasks, batch=1, max_steps=6)
    assert len({len(task.scene.objects) for _, task in tasks}) > 1  # the slot's scenes really differ
    for (seed, task), episode, episode_moves in zip(tasks, episodes, moves):
        assert (episode.seed, episode.task) == (seed, task)
        assert episode.object_positions.shape == (episode.num_steps, len(task.scene.objects), 3)
        assert len(episode.objects_at(episode.num_steps - 1)) == len(task.scene.objects)
        _assert_expert_labels(episode, episode_moves, recorders[-1].states[seed])


def test_dagger_round_labels_every_visited_state_with_the_expert(world, tmp_path, random_checkpoint_dir):
    """`--dagger=CHECKPOINT`: a random checkpoint's policy drives 2 training episodes (4 steps each);
    every visited state carries the expert's clean action, phase and move; the round is written as
    `bridge_dagger`, read back through the RLDS reader (labels kept) and the mixture's reasoning
    join; the manifest records the checkpoint; the held-out splits hold. A noisy-expert policy
    (no model) checks the labels off the expert's path."""
    import shutil

    from ecot_jax.data.mixtures import get_mixture
    from ecot_jax.data.oxe.specs import get_dataset_spec
    from ecot_jax.data.rlds import open_builder, read_trajectories
    from ecot_jax.data.sources import reasoning_lookups, verify_reasoning_joins
    from ecot_jax.synthetic.dagger import add_dagger_round, checkpoint_policy_factory, dagger_tasks, roll_out
    from ecot_jax.synthetic.generate import episode_seed
    from ecot_jax.synthetic.reasoning import expert_move
    from ecot_jax.sim.expert import Expert
    from ecot_jax.sim.splits import TRAIN_TEMPLATES, held_out_mentions, match_instruction

    recorders = []

    def noisy(envs):
        recorders.append(_Recording(_NoisyExpert(envs), envs))
        return recorders[-1]

    episodes, moves = roll_out(noisy, dagger_tasks(3, 2), batch=2, max_steps=12)
    assert sum(e.num_steps for e in episodes) == 2 * 13
    for episode, episode_moves in zip(episodes, moves):
        _assert_expert_labels(episode, episode_moves, recorders[-1].states[episode.seed])
    assert any(np.abs(e.actions[1:-1, :6] - (e.poses[2:, :6] - e.poses[1:-1, :6])).max() > 0.005 for e in episodes)

    root = tmp_path / "world"
    shutil.copytree(world, root)
    make_policy, source = checkpoint_policy_factory(random_checkpoint_dir, max_new_tokens=12)
    manifest = add_dagger_round(root, lambda envs: recorders.append(_Recording(make_policy(envs), envs)) or recorders[-1],
                                episodes=2, seed=3, source=source, batch=2, max_steps=4)
    made = manifest["datasets"]["bridge_dagger"]
    assert made["splits"] == {"train": 2} and read_manifest(root) == manifest
    assert made["made_by"]["policy"]["checkpoint"] == os.path.abspath(random_checkpoint_dir)
    assert made["made_by"]["policy"]["step"] == 0 and len(made["made_by"]["policy"]["checksums_sha256"]) == 64
    assert (made["made_by"]["episodes"], made["made_by"]["seed"], made["made_by"]["max_steps"]) == (2, 3, 4)
    with pytest.raises(FileExistsError, match="already holds a bridge_dagger round"):
        add_dagger_round(root, make_policy, episodes=1, source=source)

    states = recorders[-1].states
    tasks = dict(dagger_tasks(3, 2))
    spec = get_dataset_spec("bridge_dagger")
    read = list(read_trajectories(open_builder("bridge_dagger", str(root / "tfds")), spec, split="train",
                                  shuffle_files=False).as_numpy_iterator())
    data = _data_config(root, "synthetic_bridge_ecot_dagger")
    mixture = get_mixture("synthetic_bridge_ecot_dagger")
    lookups = reasoning_lookups(mixture, data)
    verify_reasoning_joins(mixture, lookups, str(root / "tfds"))
    assert len(read) == 2
    for trajectory in read:
        file_path, episode_id = trajectory["file_path"][0].decode(), trajectory["episode_id"][0].decode()
        instruction = trajectory["task"]["language_instruction"][0].decode()
        seed = next(s for s, task in tasks.items() if task.instruction == instruction)
        visited, expert = states[seed], Expert(tasks[seed], seed)
        assert len(trajectory["action"]) == len(visited) - 1 == 3        # steps 1..3 of 0..4 (+ the final state)
        for row, raw_step in enumerate(trajectory["raw_step"]):
            label, _ = expert.act(visited[raw_step])
            np.testing.assert_allclose(trajectory["action"][row, :6], label[:6], atol=1e-7)
            assert trajectory["action"][row, 6] == label[6]
            reasoning, features = lookups["bridge_dagger_ecot"].step(file_path, episode_id, int(raw_step))
            assert reasoning["move"] == expert_move(expert, visited[raw_step]) == features["move_primitive"][raw_step]
        assert match_instruction(instruction)[0] in TRAIN_TEMPLATES and not held_out_mentions(instruction)
    assert held_out_mentions((root / made["reasoning_json"]).read_text()) == []
    # Its own seeds: never an evaluation suite's (0, 1, 2, ...), nor a bridge_orig episode's.
    seeds = set(tasks) | {s for s, _ in dagger_tasks(0, 64)}
    assert all(task.suite == "training" for task in tasks.values())
    assert not seeds & set(range(10_000))
    assert not seeds & {episode_seed(s, "bridge_orig", i) for s in (0, 3) for i in range(64)}


def _data_config(root, mixture: str):
    from ecot_jax.training.config_defaults import base_config

    data = base_config().data
    data.root, data.mixture, data.cache_dir = str(root), mixture, str(root / ".cache")
    data.reasoning_json = str(root / "embodied_features_bridge.json")
    return data

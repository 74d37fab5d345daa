"""The vision stage (ecot_jax/training/tower_pretrain.py, tower_targets.py): what each cell is labelled, that the renders
are deterministic training scenes, that training moves the towers and nothing else and learns, and that
a config with tower_pretrain.steps > 0 makes the pretrained init once and reuses it."""

import jax
import numpy as np
import pytest

from ecot_jax.checkpoints import load_checkpoint
from ecot_jax.sim.render import GRIPPER_LABEL
from ecot_jax.sim.world import TableObject
from ecot_jax.training import config_defaults, tower_pretrain, tower_targets
from ecot_jax.training.config_validation import ConfigError, validate_config

SETTINGS = tower_pretrain.StageSettings(steps=40, batch=8, frames=48, learning_rate=3e-3)


def test_cells_name_what_covers_them_and_small_objects_beat_the_table():
    labels = np.zeros((14, 14), np.uint8)
    labels[0:7, 0:7] = 1                      # the ball fills cell (0, 0)
    labels[7:9, 7:14] = 2                     # the bowl covers 2/7 of cell (1, 1): more than 1/(1 + 3)
    labels[7:8, 0:7] = 2                      # 1/7 of cell (1, 0): the table wins there
    labels[0:7, 7:14] = GRIPPER_LABEL
    objects = [TableObject("ball", "red", (0, 0, 0)), TableObject("bowl", "blue", (0, 0, 0))]
    colour, kind = tower_targets.cell_classes(labels, objects, grid=2)
    names = [[tower_targets.COLOUR_CLASSES[c] for c in row] for row in colour]
    kinds = [[tower_targets.KIND_CLASSES[k] for k in row] for row in kind]
    assert names == [["red", "gripper"], ["none", "blue"]]
    assert kinds == [["ball", "gripper"], ["none", "bowl"]]
    with pytest.raises(ValueError, match="multiple of 3"):
        tower_targets.cell_classes(labels, objects, grid=3)


def test_renders_are_deterministic_and_labelled_at_the_model_size():
    images, colours, kinds, tool_points, openings, holding = tower_targets.render_frames(6, seed=3, image_size=56, grid=8)
    again, colours_again, *_ = tower_targets.render_frames(6, seed=3, image_size=56, grid=8)
    other, *_ = tower_targets.render_frames(6, seed=4, image_size=56, grid=8)
    assert images.shape == (6, 56, 56, 3) and images.dtype == np.uint8
    assert colours.shape == kinds.shape == (6, 8, 8)
    np.testing.assert_array_equal(images, again)
    np.testing.assert_array_equal(colours, colours_again)
    assert not np.array_equal(images, other)
    # Every frame shows the gripper or objects somewhere, and a cell's colour and kind agree on
    # whether something is there.
    assert ((colours > 0).reshape(6, -1).any(1)).all()
    np.testing.assert_array_equal(colours > 0, kinds > 0)
    # The tool point is where the gripper is drawn: the gripper's cells lie around it.
    assert tool_points.shape == (6, 2)
    for frame in range(6):
        rows, columns = np.nonzero(colours[frame] == tower_targets.colour_class("gripper"))
        if len(rows):
            nearest = np.hypot(columns * 7 + 3.5 - tool_points[frame, 0], rows * 7 + 3.5 - tool_points[frame, 1]).min()
            assert nearest < 14, (frame, nearest)
    # The gripper's state: an opening in [0, 1]; a held object is drawn in the fingers (the
    # opening a held object leaves is its width, never fully open).
    assert openings.shape == holding.shape == (6,) and ((openings >= 0) & (openings <= 1)).all()
    many = tower_targets.render_frames(30, seed=5, image_size=56, grid=8)
    assert 0 < many.holding.sum() < 30 and (many.openings[many.holding] < 1).all()


def test_the_stage_trains_the_towers_only_and_learns(random_checkpoint_dir):
    params, meta = load_checkpoint(random_checkpoint_dir)
    trained, metrics = tower_pretrain.pretrain_towers(params, meta.model, SETTINGS, progress=False, log=lambda _: None)
    for name in ("dino", "siglip"):
        before, after = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(t[name])])
                         for t in (params, trained))
        assert not np.allclose(before, after)
    for name in set(params) - {"dino", "siglip"}:
        for a, b in zip(jax.tree.leaves(params[name]), jax.tree.leaves(trained[name])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert metrics["final_loss"] < metrics["first_loss"]
    accuracy = metrics["held_out_cell_accuracy"]
    error = accuracy.pop("gripper_offset_error_px")
    assert set(accuracy) == {"colour", "kind", "row", "column", "gripper_offset"} and all(0.0 <= v <= 1.0 for v in accuracy.values())
    assert 0.0 <= error <= 2 * 56      # pixels per axis, on the small model's 56-px frame
    assert metrics["held_out_frames"] == SETTINGS.frames


def _config(init_dir, root, steps):
    config = config_defaults.base_config()
    config.init_checkpoint = str(init_dir)
    config.data.root = str(root)
    config.tower_pretrain.update(steps=steps, batch=SETTINGS.batch, frames=SETTINGS.frames,
                                 learning_rate=SETTINGS.learning_rate)
    return config


def test_a_config_with_stage_steps_starts_from_the_pretrained_init_made_once(random_checkpoint_dir, tmp_path, capsys):
    unchanged = _config(random_checkpoint_dir, tmp_path, steps=0)
    assert tower_pretrain.ensure_pretrained_towers(unchanged) is unchanged

    config = _config(random_checkpoint_dir, tmp_path, steps=SETTINGS.steps)
    resolved = tower_pretrain.ensure_pretrained_towers(config)
    assert "made now" in capsys.readouterr().out
    out = tmp_path / "checkpoints"
    (made,) = list(out.iterdir())
    assert resolved.init_checkpoint == str(made) and config.init_checkpoint == str(random_checkpoint_dir)
    params, meta = load_checkpoint(made)
    _, init_meta = load_checkpoint(random_checkpoint_dir)
    assert meta.model == init_meta.model and (made / "tower_pretrain.json").is_file()
    assert (made / "tokenizer").is_dir()
    stamp = (made / "tower_pretrain.json").stat().st_mtime_ns

    again = tower_pretrain.ensure_pretrained_towers(config)
    assert "cached" in capsys.readouterr().out and again.init_checkpoint == str(made)
    assert (made / "tower_pretrain.json").stat().st_mtime_ns == stamp
    # Other settings are another checkpoint, never a stale one.
    other = tower_pretrain.pretrained_dir(random_checkpoint_dir, tower_pretrain.StageSettings(steps=41), tmp_path)
    assert other != made


def test_bad_stage_values_are_config_errors():
    config = config_defaults.base_config()
    config.tower_pretrain.steps = -1
    config.tower_pretrain.learning_rate = 0.0
    with pytest.raises(ConfigError, match="tower_pretrain.steps.*\n.*tower_pretrain.learning_rate"):
        validate_config(config)
    config = config_defaults.base_config()
    config.init_checkpoint = ""
    config.tower_pretrain.steps = 5
    with pytest.raises(ValueError, match="init_checkpoint"):
        tower_pretrain.ensure_pretrained_towers(config)


def test_with_train_towers_off_only_the_head_learns(random_checkpoint_dir):
    import dataclasses

    params, meta = load_checkpoint(random_checkpoint_dir)
    settings = dataclasses.replace(SETTINGS, steps=10, train_towers=False)
    kept, metrics = tower_pretrain.pretrain_towers(params, meta.model, settings, progress=False, log=lambda _: None)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(kept)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))     # no update, no weight decay
    assert metrics["final_loss"] < metrics["first_loss"]


def test_the_scene_map_marks_the_patches_each_colour_and_kind_covers():
    colour = np.zeros((1, 4, 4), np.uint8)
    kind = np.zeros((1, 4, 4), np.uint8)
    colour[0, 0, 3], kind[0, 0, 3] = tower_targets.colour_class("red"), tower_targets.kind_class("ball")
    for cell in ((2, 0), (2, 1), (3, 0)):
        colour[(0, *cell)], kind[(0, *cell)] = tower_targets.colour_class("blue"), tower_targets.kind_class("bowl")
    scene = tower_targets.scene_map(colour, kind, per_side=2)[0]
    colours = len(tower_targets.COLOUR_CLASSES) - 1

    def plane(name, kind_plane=False):
        index = (tower_targets.kind_class(name) - 1 + colours) if kind_plane else tower_targets.colour_class(name) - 1
        return scene[index].tolist()

    assert scene.shape == (colours + len(tower_targets.KIND_CLASSES) - 1, 4)
    assert plane("red") == [False, True, False, False] and plane("ball", True) == [False, True, False, False]
    assert plane("blue") == [False, False, True, False] and plane("bowl", True) == [False, False, True, False]
    assert not any(plane("gripper")) and int(scene.sum()) == 4


def test_with_scene_summary_every_token_learns_the_scene_map(random_checkpoint_dir):
    import dataclasses

    params, meta = load_checkpoint(random_checkpoint_dir)
    settings = dataclasses.replace(SETTINGS, scene_summary=True)
    _, metrics = tower_pretrain.pretrain_towers(params, meta.model, settings, progress=False, log=lambda _: None)
    accuracy = dict(metrics["held_out_cell_accuracy"])
    accuracy.pop("gripper_offset_error_px")
    assert {"summary_recall", "summary_precision", "gripper_cell"} <= set(accuracy)
    assert all(0.0 <= v <= 1.0 for v in accuracy.values())
    assert metrics["final_loss"] < metrics["first_loss"]
    # It is its own cached init, and a config turns it on.
    config = _config(random_checkpoint_dir, "root", steps=SETTINGS.steps)
    config.tower_pretrain.scene_summary = True
    assert tower_pretrain.settings_from_config(config.tower_pretrain) == settings
    assert tower_pretrain.pretrained_dir(random_checkpoint_dir, settings, "root") != \
        tower_pretrain.pretrained_dir(random_checkpoint_dir, SETTINGS, "root")


def test_gripper_state_and_finer_offsets_train_and_key_their_own_init(random_checkpoint_dir):
    """gripper_state: held-out holding and opening-quarter accuracy over every token, beside the
    share a token that always answers "not holding" gets. offset_unit: as many offset classes as the
    finer unit needs, the same patch offsets as the coarse ones plus where in the patch the gripper
    is. The stage trains with both, and each setting keys its own cached init."""
    import dataclasses

    params, meta = load_checkpoint(random_checkpoint_dir)
    tower = meta.model.dino or meta.model.siglip
    unit, per_side = tower.patch_size // 2, tower.image_size // tower.patch_size
    settings = dataclasses.replace(SETTINGS, gripper_state=True, offset_unit=unit)
    _, metrics = tower_pretrain.pretrain_towers(params, meta.model, settings, progress=False, log=lambda _: None)
    assert metrics["final_loss"] < metrics["first_loss"]
    accuracy = dict(metrics["held_out_cell_accuracy"])
    assert 0.0 <= accuracy.pop("gripper_offset_error_px") <= 2 * tower.image_size
    assert {"holding", "opening_quarter", "holding_share", "gripper_offset"} <= set(accuracy)
    assert all(0.0 <= v <= 1.0 for v in accuracy.values())
    assert 0.0 < accuracy["holding_share"] < 1.0     # the held-out renders hold an object in some frames only
    assert tower_targets.offset_classes(tower.patch_size, per_side, unit) == 2 * (2 * per_side - 1)
    points = np.array([[3.0, 50.0], [30.0, 20.0]])
    fine = tower_targets.gripper_offsets(points, tower.patch_size, per_side, unit)
    coarse = tower_targets.gripper_offsets(points, tower.patch_size, per_side)
    np.testing.assert_array_equal((fine - (per_side - 1) * 2) // 2, coarse - (per_side - 1))
    with pytest.raises(ValueError, match="must divide"):
        tower_targets.gripper_offsets(points, tower.patch_size, per_side, unit=tower.patch_size - 1)
    config = _config(random_checkpoint_dir, "root", steps=SETTINGS.steps)
    config.tower_pretrain.gripper_state, config.tower_pretrain.offset_unit = True, unit
    assert tower_pretrain.settings_from_config(config.tower_pretrain) == settings
    keys = {tower_pretrain.pretrained_dir(random_checkpoint_dir, s, "root")
            for s in (SETTINGS, settings, dataclasses.replace(SETTINGS, gripper_state=True),
                      dataclasses.replace(SETTINGS, offset_unit=unit))}
    assert len(keys) == 4


def test_a_stop_request_ends_the_stage_within_a_step_and_caches_nothing(random_checkpoint_dir, tmp_path):
    asked = []

    def stop_on_third_ask():
        asked.append(1)
        return len(asked) >= 3

    config = _config(random_checkpoint_dir, tmp_path, steps=SETTINGS.steps)
    with pytest.raises(tower_pretrain.StageStopped, match=f"stopped at step 2 of {SETTINGS.steps}"):
        tower_pretrain.ensure_pretrained_towers(config, should_stop=stop_on_third_ask)
    assert len(asked) == 3
    assert not (tmp_path / "checkpoints").exists() or not any((tmp_path / "checkpoints").iterdir())


def test_a_sigterm_during_the_stage_exits_75_at_once(tmp_path):
    """train.py, pre-empted while its vision stage runs: it exits EXIT_PREEMPTED within seconds
    rather than finishing the stage past a pre-emption's grace period, and caches no stage."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    command = [sys.executable, str(root / "train.py"), f"--config={root / 'configs' / 'base_mini.py'}:tiny",
               "--workdir=run", "--config.tower_pretrain.steps=1000000"]
    process = subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               env=dict(os.environ, PYTHONPATH=str(root)))
    seen = b""
    deadline = time.monotonic() + 600
    while b"vision stage:" not in seen and process.poll() is None and time.monotonic() < deadline:
        seen += os.read(process.stdout.fileno(), 4096)
    assert b"vision stage:" in seen, seen[-2000:].decode(errors="replace")
    signalled = time.monotonic()
    process.send_signal(signal.SIGTERM)
    rest, _ = process.communicate(timeout=120)
    output = (seen + rest).decode(errors="replace")
    assert process.returncode == 75, output[-2000:]
    assert time.monotonic() - signalled < 60
    assert "vision stage stopped at step" in output and "rerun the same command" in output
    cached = tmp_path / "data" / "base_world_tiny" / "checkpoints"
    assert not [p for p in cached.iterdir() if "-towers-" in p.name]

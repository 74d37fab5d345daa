"""tools/base_progress.py: its replay gate runs tools/replay_check.py on a checkpoint in its own
process and reads back what that prints; its table shows records made with and without a replay."""

import json


def test_the_replay_gate_reads_the_replay_of_a_real_checkpoint(load_tool, small_synthetic_world,
                                                               random_checkpoint_dir, tmp_path):
    tool = load_tool("base_progress")
    replayed = tool.replay(str(random_checkpoint_dir), 0, small_synthetic_world, 1, str(tmp_path / "replay"))
    on_path = json.loads((tmp_path / "replay" / "on_path.json").read_text())
    assert replayed == {"replay_success": 0, "replay_episodes": 1, "replay_whole_action": on_path["whole_action"]}
    assert on_path["frames"] > 20
    assert tool.replay(str(random_checkpoint_dir), 0, small_synthetic_world, 0, str(tmp_path / "none")) == {}
    assert not (tmp_path / "none").exists()


def test_the_steering_margin_is_read_from_the_direction_tool(load_tool, small_synthetic_world, random_checkpoint_dir):
    tool = load_tool("base_progress")
    steered = tool.steering(str(random_checkpoint_dir), 0, small_synthetic_world, 1)
    assert set(steered) == {"steering_margin", "steering_margin_other_image"}
    assert all(-1.0 <= value <= 1.0 for value in steered.values())
    assert steered["steering_margin"] != steered["steering_margin_other_image"]   # the two images differ
    assert tool.steering(str(random_checkpoint_dir), 0, small_synthetic_world, 0) == {}


def test_the_table_shows_the_replay_where_a_record_has_one(load_tool, tmp_path, capsys):
    tool = load_tool("base_progress")
    run = tmp_path / "run"
    run.mkdir()
    common = {"loss": 0.9, "action_accuracy": 0.7, "action_reliance": 0.01, "action_loss_increase": 0.05,
              "success": 0, "episodes": 10, "wilson_95": [0.0, 0.28]}
    records = [{"step": 1000, **common},
               {"step": 2000, **common, "replay_success": 3, "replay_episodes": 8, "replay_whole_action": 0.9125,
                "steering_margin": 0.1215, "steering_margin_other_image": -0.0134}]
    (run / "progress.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert tool.main(["--run", str(run), "--data_root", "unused", "--steps", "1000,2000"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "replay (whole frames)" in lines[0] and "grounding" in lines[0]
    assert lines[1].startswith("1000") and " - " in lines[1] and "0/10" in lines[1]
    assert lines[2].startswith("2000") and "3/8 (0.912)" in lines[2] and "+0.121 (-0.013)" in lines[2]
    assert "steering" in lines[0] and "+0.121" not in lines[1]


def test_a_step_with_no_checkpoint_is_refused_before_anything_runs(load_tool, tmp_path, capsys):
    import pytest

    tool = load_tool("base_progress")
    run = tmp_path / "run"
    (run / "4000").mkdir(parents=True)
    (run / "12000").mkdir()
    with pytest.raises(SystemExit):
        tool.main(["--run", str(run), "--data_root", "unused", "--steps", "12000,10000"])
    error = capsys.readouterr().err
    assert "--steps 10000: no such checkpoint" in error and "[4000, 12000]" in error
    assert not (run / "progress").exists() and not (run / "progress.jsonl").exists()

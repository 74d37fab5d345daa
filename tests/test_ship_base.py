"""tools/ship_base.py: a run's checkpoint becomes a Hugging Face folder plus a manifest whose sha256s
match, whose import gives back the run's params exactly, and whose curve and checkpoint
measurements are the run's own."""

import json

import jax
import numpy as np
import pytest
from PIL import Image


@pytest.fixture(scope="module")
def run(tmp_path_factory, random_checkpoint_dir):
    """A run folder: the random checkpoint's params saved as step 300, a metrics log that goes on to
    step 500 (the run trained past it) and two measured checkpoints, 300 and 500."""
    from ecot_jax.checkpoints import Checkpointer, load_checkpoint

    root = tmp_path_factory.mktemp("ship")
    run = root / "base_run"
    params, meta = load_checkpoint(random_checkpoint_dir)
    with Checkpointer(run) as checkpointer:
        checkpointer.save(300, params, meta, force=True)
        checkpointer.wait()
        checkpointer.save_tokenizer(random_checkpoint_dir / "tokenizer")
    (run / "logs").mkdir()
    rows = [{"step": s, "loss": 5.0 / s, "action_accuracy": 1 - 1.0 / s, "learning_rate": 1e-3} for s in range(1, 501)]
    (run / "logs" / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "progress.jsonl").write_text("".join(json.dumps({"step": step, "action_reliance": 0.01, "success": 1,
                                                            "episodes": 10, "wilson_95": [0.02, 0.4]}) + "\n"
                                                for step in (300, 500)))
    world = root / "world"
    world.mkdir()
    (world / "manifest.json").write_text(json.dumps({"generator_version": 6, "datasets": {"bridge_orig": 12}}))
    return run, world


def test_shipped_folder_imports_to_the_same_params_and_matches_its_manifest(run, tmp_path, load_tool):
    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.convert.importer import import_hf_checkpoint

    tool = load_tool("ship_base")
    run_dir, world = run
    out = tmp_path / "base"
    manifest = tool.ship(run_dir, world, out, config="configs/base_mini.py", step=None, commit="abc123", max_mb=25)
    assert manifest["step"] == 300 and manifest["commit"] == "abc123"
    assert manifest["world"] == {"generator_version": 6, "datasets": {"bridge_orig": 12}}
    assert manifest["rebuild"][0] == f"python train.py --config=configs/base_mini.py --workdir={run_dir}"
    assert {"config.json", "model.safetensors.index.json", "training_curve.png"} <= set(manifest["files"])
    assert any(name.endswith(".safetensors") for name in manifest["files"])
    assert any(name.startswith("tokenizer") for name in manifest["files"])
    assert json.loads((out / "manifest.json").read_text()) == manifest
    # The curve: up to the shipped step (not the steps the run trained after it), first and last
    # kept, values the run's; the measurements of the shipped step and before only.
    curve = manifest["training_curve"]
    assert curve[0]["step"] == 1 and curve[-1]["step"] == 300 and len(curve) == 300
    assert curve[-1]["loss"] == pytest.approx(5.0 / 300)
    assert [c["step"] for c in manifest["checkpoints"]] == [300]
    assert Image.open(out / "training_curve.png").size == (720, 360)
    assert tool.verify(out) == []

    import_hf_checkpoint(out, tmp_path / "imported", show_progress=False)
    original, _ = load_checkpoint(run_dir)
    back, meta = load_checkpoint(tmp_path / "imported")
    assert jax.tree.structure(original) == jax.tree.structure(back)
    for a, b in zip(jax.tree.leaves(original), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert meta.norm_stats is not None


def test_verify_names_a_changed_a_missing_and_an_extra_file(run, tmp_path, load_tool):
    tool = load_tool("ship_base")
    out = tmp_path / "base"
    tool.ship(*run, out, config="c.py", step=None, commit="x", max_mb=25)
    config = out / "config.json"
    config.write_text(config.read_text().replace("{", "{ ", 1))
    (out / "training_curve.png").unlink()
    (out / "notes.txt").write_text("hi")
    problems = tool.verify(out)
    assert any(p.startswith("config.json: sha256") for p in problems)
    assert "training_curve.png: missing" in problems and "notes.txt: not in the manifest" in problems
    assert tool.main(["--verify", str(out)]) == 1


def test_refuses_an_existing_folder_and_one_over_the_size_limit(run, tmp_path, load_tool):
    tool = load_tool("ship_base")
    (tmp_path / "taken").mkdir()
    with pytest.raises(FileExistsError, match="exists; remove it"):
        tool.ship(*run, tmp_path / "taken", config="c.py", step=None, commit="x", max_mb=25)
    with pytest.raises(ValueError, match="is over --max_mb 0.001"):
        tool.ship(*run, tmp_path / "big", config="c.py", step=None, commit="x", max_mb=0.001)
    assert not (tmp_path / "big").exists()  # nothing half-shipped is left


def test_a_long_curve_is_thinned_evenly_keeping_its_first_and_last_step(run, load_tool):
    curve = load_tool("ship_base").training_curve(run[0], up_to=500, max_points=100)
    steps = [c["step"] for c in curve]
    assert len(steps) <= 101 and steps[0] == 1 and steps[-1] == 500 and steps == sorted(set(steps))
    assert len(set(b - a for a, b in zip(steps[:-2], steps[1:-1]))) == 1  # an even stride


def test_the_shipped_base_in_the_repository_matches_its_manifest_and_imports(tmp_path, load_tool):
    """data/base_mini, the mini-OpenVLA base the repository carries: every file as its manifest
    says, within the size limit, and importable as `python -m ecot_jax.hf import` imports it."""
    from pathlib import Path

    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.convert.importer import import_hf_checkpoint

    tool = load_tool("ship_base")
    shipped = Path(__file__).resolve().parents[1] / "data" / "base_mini"
    assert tool.verify(shipped) == []
    manifest = json.loads((shipped / "manifest.json").read_text())
    assert manifest["total_bytes"] <= 25e6 and manifest["step"] > 0
    assert manifest["rebuild"][0].startswith("python train.py --config=configs/base_mini.py")
    import_hf_checkpoint(shipped, tmp_path / "imported", show_progress=False)
    _, meta = load_checkpoint(tmp_path / "imported")
    assert meta.model.dino.patch_size == 28 and "bridge_orig" in meta.norm_stats

"""Checkpointer: orbax steps (params, opt_state, JSON meta), retention, finalisation, sharded restore,
tokenizer and extras side files."""

import json
import os

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import optax
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ecot_jax.checkpoints import (CheckpointIntegrityError, CheckpointIntegrityWarning, CheckpointMeta, CheckpointMetaError,
                                  CheckpointMismatchError, Checkpointer, CheckpointSource, load_checkpoint)
from ecot_jax.testing.hf_fixtures import tiny_tokenizer_dir


def _params(seed=0):
    rng = np.random.default_rng(seed)
    return {"dense": {"kernel": rng.normal(size=(8, 4)).astype(np.float32), "bias": rng.normal(size=(4,)).astype(np.float32)},
            "embed": rng.normal(size=(16, 8)).astype(ml_dtypes.bfloat16)}


def _assert_tree_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_save_restore_round_trip_with_meta(tmp_path):
    params = _params()
    meta = {"model": {"width": 8}, "prompt_style": "pure", "norm_stats": {"a": {"q01": [0.1, -2.5]}}, "config": None}
    with Checkpointer(tmp_path / "ck") as ckpt:
        assert ckpt.save(3, params, meta)
        step, restored, opt_state, restored_meta = ckpt.restore()
    assert step == 3 and opt_state is None
    _assert_tree_equal(params, restored)  # bit-exact, bfloat16 included
    assert restored_meta == {**meta, "step": 3}
    assert json.loads((tmp_path / "ck" / "3" / "meta" / "metadata").read_text())["prompt_style"] == "pure"


def test_opt_state_restores_into_its_structure_and_sharding(tmp_path):
    mesh = Mesh(np.array(jax.devices()[:8]).reshape(2, 4), ("data", "fsdp"))
    sharding = NamedSharding(mesh, PartitionSpec("fsdp", None))
    params = {"w": jax.device_put(jnp.arange(32.0).reshape(8, 4), sharding)}
    optimizer = optax.adamw(1e-3)
    opt_state = optimizer.update(params, optimizer.init(params), params)[1]
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(10, params, {"config": None}, opt_state=opt_state)
        abstract = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)
        step, p, o, _ = ckpt.restore(params_target=abstract(params), opt_state_target=abstract(opt_state))
    assert step == 10
    assert p["w"].sharding == sharding
    assert jax.tree.structure(o) == jax.tree.structure(opt_state)  # optax named tuples survive
    _assert_tree_equal(jax.device_get(o), jax.device_get(opt_state))


def test_restore_target_casts_dtype(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(0, _params(), {})
        target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.float32), _params())
        _, p, _, _ = ckpt.restore(params_target=target)
    assert p["embed"].dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(p["embed"]), _params()["embed"].astype(np.float32))


def test_max_to_keep_and_keep_every(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=2, keep_every=4) as ckpt:
        for step in range(1, 8):
            ckpt.save(step, _params(step), {})
        ckpt.wait()
        assert ckpt.all_steps() == [4, 6, 7]
        assert ckpt.latest_step() == 7
        _, p, _, _ = ckpt.restore(4)
    _assert_tree_equal(p, _params(4))


def test_half_written_step_is_ignored(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, _params(1), {"note": "complete"})
    # What a kill during the save of step 2 leaves: orbax's temporary directory, never renamed.
    partial = tmp_path / "2.orbax-checkpoint-tmp-1765500000000000"
    (partial / "params").mkdir(parents=True)
    (partial / "params" / "garbage").write_bytes(b"\x00" * 10)
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.all_steps() == [1]
        step, p, _, meta = ckpt.restore()
        with pytest.raises(FileNotFoundError, match="step 2 is not a complete checkpoint"):
            ckpt.restore(2)
    assert step == 1 and meta["note"] == "complete"
    _assert_tree_equal(p, _params(1))


def test_async_save_then_wait(tmp_path):
    with Checkpointer(tmp_path, async_save=True) as ckpt:
        params = jax.tree.map(jnp.asarray, _params())
        assert ckpt.save(5, params, {"a": 1})
        ckpt.wait()
        assert ckpt.all_steps() == [5]
        _, p, _, meta = ckpt.restore(5)
    _assert_tree_equal(jax.device_get(p), jax.device_get(params))
    assert meta == {"a": 1, "step": 5}


def test_errors_name_the_problem(tmp_path):
    with Checkpointer(tmp_path / "empty") as ckpt:
        with pytest.raises(FileNotFoundError, match="no complete checkpoint step"):
            ckpt.restore()
        with pytest.raises(TypeError, match="JSON-serialisable"):
            ckpt.save(0, _params(), {"bad": object()})
        ckpt.save(0, _params(), {})
        with pytest.raises(FileNotFoundError, match="has no opt_state"):
            ckpt.restore(0, opt_state_target={"x": jax.ShapeDtypeStruct((1,), jnp.float32)})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")


def _meta(**changes):
    from ecot_jax.models.configs import get_model_config

    meta = CheckpointMeta(model=get_model_config("tiny"), prompt_style="pure", chain_layout="released",
                          norm_stats={"bridge_orig": {"action": {"q01": [0.0]}}}, source=CheckpointSource.training("test"))
    return meta.replace(**changes)


def test_load_checkpoint_and_read_meta(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(0, _params(0), _meta(prompt_style="vicuna"))
        ckpt.save(9, _params(9), _meta(normalization="normal"))
        assert ckpt.read_meta(0)["prompt_style"] == "vicuna"
        assert ckpt.checkpoint_meta(0).prompt_style == "vicuna"
    params, meta = load_checkpoint(tmp_path)
    assert meta == _meta(normalization="normal", step=9)
    _assert_tree_equal(params, _params(9))
    assert load_checkpoint(tmp_path, step=0)[1].prompt_style == "vicuna"


def test_meta_of_the_old_untyped_dicts_still_loads(tmp_path):
    """Version-1 meta: no normalization, `source` a string (training runs) or a dict (imports)."""
    old_training = {k: v for k, v in _meta().to_dict().items() if k not in ("normalization", "meta_version")}
    old_training.update(source="train.py finetune_oxe (random init (seed 42))",
                        config={"data": {"normalization": "normal"}})
    old_import = dict(old_training, config=None, source={"format": "openvla-hf", "path": "/hf/openvla-7b",
                                                         "config_json": {"a": 1}, "dtype": "bfloat16", "dtype_overrides": {}})
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, _params(), old_training)
        ckpt.save(2, _params(), old_import)
        training, imported = ckpt.checkpoint_meta(1), ckpt.checkpoint_meta(2)
    assert training.source.kind == "training" and training.source.description.startswith("train.py finetune_oxe")
    assert training.normalization == "normal" and training.step == 1 and training.has_reasoning
    assert imported.source.is_import and imported.source.config_json == {"a": 1} and imported.source.dtype == "bfloat16"
    assert imported.normalization == "bounds_q99"
    with pytest.raises(CheckpointMetaError, match=r"meta has no \['prompt_style'\]"):
        CheckpointMeta.from_dict({"model": _meta().model.to_dict(), "chain_layout": "none"}, where="somewhere")


def _largest_file(step_dir):
    """The biggest array data file of a step's params (orbax OCDBT layout)."""
    return max((p for p in (step_dir / "params").rglob("ocdbt.process_*/d/*") if p.is_file()), key=lambda p: p.stat().st_size)


def _big_params(seed):
    return dict(_params(seed), big=np.random.default_rng(seed).normal(size=(64, 32)).astype(np.float32))


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_latest_step_falls_back_to_the_newest_intact_step(tmp_path, damage):
    with Checkpointer(tmp_path) as ckpt:
        for step in (1, 2, 3):
            ckpt.save(step, _big_params(step), _meta())
    victim = _largest_file(tmp_path / "3")
    data = bytearray(victim.read_bytes())
    if damage == "truncate":
        victim.write_bytes(bytes(data[: len(data) // 2]))
    else:
        for i in range(len(data) // 2, len(data) // 2 + 8):
            data[i] ^= 0xFF
        victim.write_bytes(bytes(data))
    with pytest.warns(CheckpointIntegrityWarning, match=r"3.*falling back to step 2"):
        params, meta = load_checkpoint(tmp_path)
    assert meta.step == 2
    _assert_tree_equal(params, _big_params(2))
    with Checkpointer(tmp_path) as ckpt:
        with pytest.raises(CheckpointIntegrityError, match=str(tmp_path / "3")):
            ckpt.restore(3)  # a step asked for by number never falls back
        assert ckpt.quarantine([3]).name == "corrupt"
        assert ckpt.all_steps() == [1, 2]
        ckpt.save(3, _big_params(3), _meta())  # the step number can be written again
        assert ckpt.restore()[0] == 3


def test_no_intact_step_is_one_error_naming_the_directory(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        for step in (1, 2):
            ckpt.save(step, _big_params(step), _meta())
    for step in (1, 2):
        _largest_file(tmp_path / str(step)).write_bytes(b"")
    with pytest.warns(CheckpointIntegrityWarning):
        with pytest.raises(CheckpointIntegrityError, match=f"no intact checkpoint step in {tmp_path}") as error:
            load_checkpoint(tmp_path)
    assert "step" in str(error.value) and str(tmp_path / "1") in str(error.value)


def test_restoring_into_another_model_is_one_clear_error(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(0, _params(), _meta())
        target = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), _params())
        target["dense"]["kernel"] = jax.ShapeDtypeStruct((16, 4), np.float32)
        with pytest.raises(CheckpointMismatchError, match=r"dense/kernel: the model has shape \[16, 4\], the checkpoint \[8, 4\]"):
            ckpt.restore(params_target=target)


def test_sharded_checksums_equal_host_checksums():
    from ecot_jax.checkpoints.integrity import tree_checksums

    mesh = Mesh(np.array(jax.devices()[:8]).reshape(2, 4), ("data", "fsdp"))
    host = _params()
    sharded = {"dense": {"kernel": jax.device_put(host["dense"]["kernel"], NamedSharding(mesh, PartitionSpec("fsdp", "data"))),
                         "bias": jnp.asarray(host["dense"]["bias"])},
               "embed": jax.device_put(host["embed"], NamedSharding(mesh, PartitionSpec(None, "fsdp")))}
    assert tree_checksums(sharded) == tree_checksums(host)


def test_tokenizer_from_directory_and_object(tmp_path):
    from ecot_jax.text.tokenizer import load_tokenizer

    source = tiny_tokenizer_dir(tmp_path)
    with Checkpointer(tmp_path / "ck") as ckpt:
        with pytest.raises(FileNotFoundError, match="no tokenizer"):
            ckpt.save_tokenizer(tmp_path / "ck")
        ckpt.save_tokenizer(source)
        tok = load_tokenizer(ckpt.tokenizer_dir)
        assert (ckpt.tokenizer_dir / "tokenizer.json").read_bytes() == (source / "tokenizer.json").read_bytes()
        ckpt.save_tokenizer(tok)  # replaces the directory atomically
        again = load_tokenizer(ckpt.tokenizer_dir)
    text = "pick up the cup"
    assert again(text).input_ids == tok(text).input_ids
    assert not [p for p in (tmp_path / "ck").iterdir() if p.name.startswith(".tokenizer")]


def test_extras_are_bit_exact_and_written_atomically(tmp_path):
    rng = np.random.default_rng(0)
    extras = {"vision_backbone.featurizer.norm.weight": rng.normal(size=(5,)).astype(ml_dtypes.bfloat16),
              "vision_backbone.fused_featurizer.attn_pool.latent": rng.normal(size=(1, 1, 3)).astype(np.float32),
              "x.f16": rng.normal(size=(2,)).astype(np.float16)}
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.load_extras() == {}
        ckpt.save_extras(extras)
        loaded = ckpt.load_extras()
    assert sorted(loaded) == sorted(extras)
    for key, value in extras.items():
        assert loaded[key].dtype == value.dtype and loaded[key].tobytes() == value.tobytes()
    assert sorted(os.listdir(tmp_path)) == ["extras.npz"]


def _peak_anon_growth_mb(fn) -> float:
    """Peak growth of this process's anonymous (non file-backed) memory while `fn` runs."""
    import threading

    def anon_mb():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("RssAnon")) / 1024

    base, peak, done = anon_mb(), [0.0], threading.Event()

    def poll():
        while not done.is_set():
            peak[0] = max(peak[0], anon_mb() - base)
            done.wait(0.002)

    thread = threading.Thread(target=poll)
    thread.start()
    try:
        fn()
    finally:
        done.set()
        thread.join()
    return peak[0]


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_disk_backed_params_are_saved_without_copying_them_into_ram(tmp_path):
    leaves = {}
    for i in range(4):  # 4 x 32 MB, disk-backed like the importer's stacks
        leaves[f"w{i}"] = np.memmap(tmp_path / f"w{i}.bin", np.float32, "w+", shape=(2048, 4096))
        leaves[f"w{i}"][:] = i
    params = {k: np.asarray(v) for k, v in leaves.items()}
    with Checkpointer(tmp_path / "in_place") as ckpt:
        in_place = _peak_anon_growth_mb(lambda: ckpt.save(0, params, {}, copy_host_arrays=False))
    with Checkpointer(tmp_path / "copied") as ckpt:
        copied = _peak_anon_growth_mb(lambda: ckpt.save(0, params, {}))
        _, restored, _, _ = ckpt.restore(0)
    assert restored["w3"][5, 7] == 3.0
    assert copied > 100, f"orbax's default deep copy should show ({copied:.0f} MB)"  # the check can fail
    assert in_place < 40, f"{in_place:.0f} MB of 128 MB copied"
    with Checkpointer(tmp_path / "async", async_save=True) as ckpt:
        with pytest.raises(ValueError, match="synchronous"):
            ckpt.save(0, params, {}, copy_host_arrays=False)

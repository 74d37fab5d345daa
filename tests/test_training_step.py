"""The sharded train step: FSDP on 8 simulated devices equals one device, gradient accumulation
equals one big batch, frozen towers stay put, and the loss / metrics match independent formulas."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ecot_jax.models import VLA, get_model_config
from ecot_jax.text.actions import ActionTokenizer
from ecot_jax.text.kinds import TokenKind
from ecot_jax.training import config_defaults, mesh as mesh_lib, optimizer, sharding
from ecot_jax.training import train_step as ts
from ecot_jax.training.metrics import MetricAccumulator
from ecot_jax.testing.random_batches import random_batch

VOCAB = 1024
DATASETS = ("a", "b", "c")


def small_model_config(dtype="float32"):
    """The tiny model on 56px images (16 patches): the same code path, a fraction of the compile."""
    cfg = get_model_config("tiny")
    dino = dataclasses.replace(cfg.dino, image_size=56)
    siglip = dataclasses.replace(cfg.siglip, image_size=56)
    return cfg.replace(dino=dino, siglip=siglip, dtype=dtype, remat_policy="none")


def build(devices, *, frozen=(), grad_accum_steps=1, dtype="float32", fsdp_min_elements=256, data=1):
    model = VLA(small_model_config(dtype))
    opt_config = config_defaults.base_config().optimizer
    opt_config.learning_rate = 1e-3
    opt_config.frozen = frozen
    # Adam divides by sqrt(v) + eps: with eps 1e-8 a near-zero gradient (a rare token's embedding
    # row) turns a 1e-7 summation-order difference into a full lr-sized step. A larger eps keeps the
    # comparison about the gradients and the sharding, not about that division.
    opt_config.eps = 1e-4
    mesh = mesh_lib.make_mesh(data, -1, devices)
    pshape = ts.params_shape(model)
    tx, schedule = optimizer.make_optimizer(opt_config, 100, pshape)
    shardings = ts.state_shardings(ts.state_shape(model, tx, pshape), mesh, min_elements=fsdp_min_elements)
    state = ts.init_state(model, tx, jax.random.key(0), shardings)
    step = ts.make_train_step(model, tx, schedule, mesh, shardings, grad_accum_steps=grad_accum_steps,
                              num_datasets=len(DATASETS), action_tokenizer=ActionTokenizer(VOCAB),
                              trainable=optimizer.trainable_mask(pshape, frozen))
    return model, mesh, state, step


def host_batch(seed=0):
    return random_batch(np.random.default_rng(seed), batch_size=8, text_len=40, vocab_size=VOCAB,
                        image_size=56, vlm_rows=2, num_datasets=len(DATASETS))


def run_steps(built, num_steps=2):
    model, mesh, state, step = built
    losses = []
    for i in range(num_steps):
        state, metrics = step(state, sharding.global_batch_from_host(host_batch(i), mesh))
        losses.append(float(metrics["loss"][0] / metrics["loss"][1]))
    return losses, jax.device_get(state.params), state


@pytest.fixture(scope="module")
def single_device():
    """(built, initial params on the host, losses, final params) of the one-device reference run."""
    built = build(jax.devices()[:1])
    initial = jax.device_get(built[2].params)
    losses, params, _ = run_steps((built[0], built[1], jax.tree.map(jnp.copy, built[2]), built[3]))
    return built, initial, losses, params


def test_fsdp_on_8_devices_with_accumulation_equals_one_device(single_device):
    """data 2 x fsdp 4, two micro-batches per step: same losses and params as one device, one batch."""
    _, _, losses_1, params_1 = single_device
    losses_8, params_8, state_8 = run_steps(build(jax.devices()[:8], data=2, grad_accum_steps=2))
    np.testing.assert_allclose(losses_8, losses_1, rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), params_8, params_1)
    # The run really is sharded: the LLM MLP kernels are split over the 4 fsdp devices, and so are
    # their Adam moments.
    kernel = state_8.params["llm"]["layers"]["mlp"]["gate_proj"]["kernel"]
    assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, None, "fsdp")
    assert kernel.addressable_shards[0].data.shape[-1] == kernel.shape[-1] // 4
    mu = state_8.opt_state[1][0].mu["llm"]["layers"]["mlp"]["gate_proj"]["kernel"]
    assert mu.sharding.spec == kernel.sharding.spec


def test_loss_and_metrics_match_independent_formulas(single_device):
    (model, mesh, state, step), initial, _, _ = single_device
    batch = host_batch(0)
    logits = np.asarray(model.apply({"params": initial}, batch["tokens"], batch["images"], batch["has_image"],
                                    batch["token_mask"], method=VLA.text_logits))
    ce = np.asarray(optax.softmax_cross_entropy_with_integer_labels(logits[:, :-1], batch["tokens"][:, 1:]))
    mask = batch["loss_mask"][:, 1:]
    robot = np.broadcast_to(batch["is_robot"][:, None], mask.shape)
    predicted = logits[:, :-1].argmax(-1)
    target = batch["tokens"][:, 1:]
    action = mask & (batch["kinds"][:, 1:] == TokenKind.ACTION)
    actions = ActionTokenizer(VOCAB)
    expected_l1 = np.abs(actions.decode(predicted[action]) - actions.decode(target[action])).mean()

    _, metrics = step(jax.tree.map(jnp.copy, state), sharding.global_batch_from_host(batch, mesh))
    acc = MetricAccumulator()
    acc.add(metrics)
    summary = acc.summary(DATASETS)
    np.testing.assert_allclose(summary["loss"], ce[mask].mean(), rtol=1e-5)
    np.testing.assert_allclose(summary["robot_loss"], ce[mask & robot].mean(), rtol=1e-5)
    np.testing.assert_allclose(summary["vlm_loss"], ce[mask & ~robot].mean(), rtol=1e-5)
    np.testing.assert_allclose(summary["action_accuracy"], (predicted == target)[action].mean(), atol=1e-6)
    np.testing.assert_allclose(summary["action_l1"], expected_l1, rtol=1e-5)
    assert "accuracy/vlm_answer" in summary and "accuracy/action" in summary
    first = batch["dataset_id"] == 0
    np.testing.assert_allclose(summary["a/loss"], ce[mask & first[:, None]].mean(), rtol=1e-5)
    assert summary["learning_rate"] == pytest.approx(1e-3) and summary["grad_norm"] > 0


def test_frozen_towers_do_not_move_and_hold_no_optimizer_state(single_device):
    _, initial, _, _ = single_device
    _, after, state = run_steps(build(jax.devices()[:1], frozen=("dino", "siglip")), num_steps=1)
    for tower in ("dino", "siglip"):
        jax.tree.map(np.testing.assert_array_equal, after[tower], initial[tower])
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: not np.array_equal(a, b), after["llm"], initial["llm"]))
    assert all(moved)
    state_size = sum(x.size for x in jax.tree.leaves(state.opt_state))
    trainable = sum(x.size for k in ("projector", "llm") for x in jax.tree.leaves(after[k]))
    assert state_size < 2 * trainable + 100  # Adam moments only for what trains


def test_fsdp_rule_replicates_small_and_indivisible_arrays():
    mesh = mesh_lib.make_mesh(1, -1, jax.devices()[:8])
    tree = {"llm": {"layers": {"w": jax.ShapeDtypeStruct((8, 64, 96), jnp.float32)}, "norm": jax.ShapeDtypeStruct((64,), jnp.float32)},
            "odd": jax.ShapeDtypeStruct((7, 9), jnp.float32)}
    specs = jax.tree.map(lambda s: s.spec, sharding.fsdp_shardings(tree, mesh, min_elements=32))
    assert specs["llm"]["layers"]["w"] == jax.sharding.PartitionSpec(None, None, "fsdp")  # never the layer axis
    assert specs["llm"]["norm"] == jax.sharding.PartitionSpec("fsdp")
    assert specs["odd"] == jax.sharding.PartitionSpec()
    assert sharding.fsdp_spec((64,), 8, min_elements=1000) == jax.sharding.PartitionSpec()


def test_mesh_sizes_and_errors():
    assert mesh_lib.resolve_axis_sizes(-1, 4, 8) == (2, 4)
    with pytest.raises(ValueError, match="data 3 x fsdp 2"):
        mesh_lib.resolve_axis_sizes(3, 2, 8)
    with pytest.raises(ValueError, match="at most one"):
        mesh_lib.resolve_axis_sizes(-1, -1, 8)

"""The recipes docs/results.md measured, pinned (config values only; no training here).

The README main job (`configs/finetune_oxe.py:tiny`) is pinned to the settings docs/results.md
section 2 measured (time and chain quality); the three rows of the ECoT-vs-baseline table must differ in their answer format
only (same data, same steps, same model, same optimiser).
"""

import importlib.util
import pathlib

import pytest

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"


def load(name: str, variant: str = ""):
    spec = importlib.util.spec_from_file_location(f"configs_{name}", CONFIGS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config(variant)


def test_main_job_tiny_recipe_is_the_measured_one():
    tiny = load("finetune_oxe", "tiny")
    assert tiny.model.size == "mini" and tiny.num_steps == 600 and tiny.data_restart_every == -1
    assert dict(tiny.data.pinned_shares) == {"bridge_ecot": 0.75}
    # ... on the default world it was measured on (data.root = data/synthetic, generated at "small")
    from ecot_jax.synthetic.layout import SIZES
    assert tiny.data.root == "data/synthetic" and tiny.data.synthetic_episodes == 0
    assert SIZES["small"].bridge_episodes == 96
    assert (tiny.data.global_batch_size, tiny.data.robot_fraction, tiny.data.max_tokens) == (8, 0.75, 288)
    o = tiny.optimizer
    assert (o.learning_rate, o.schedule, o.warmup_steps, o.clip_norm) == (3e-3, "cosine", 20, 1.0)
    # the real run keeps the paper's recipe
    real = load("finetune_oxe")
    assert dict(real.data.pinned_shares) == {"bridge_ecot": 0.13} and real.optimizer.learning_rate == 2e-5


@pytest.mark.parametrize("variant", ["tiny", ""])
def test_paper_rows_differ_only_in_the_answer_format(variant):
    ecot, naive, openvla = (load(name, variant) for name in ("bridge_ecot", "naive_cot", "openvla_bridge"))
    layouts = [c.data.chain_layout for c in (ecot, naive, openvla)]
    assert layouts == ["released", "naive", "none"]
    for other in (naive, openvla):
        assert other.model.to_dict() == ecot.model.to_dict()
        assert other.optimizer.to_dict() == ecot.optimizer.to_dict()
        assert other.num_steps == ecot.num_steps and other.seed == ecot.seed
        assert other.data.root == ecot.data.root
        assert other.data.global_batch_size == ecot.data.global_batch_size
        assert other.data.robot_fraction == ecot.data.robot_fraction == 1.0
    # every ECoT row carries reasoning (Bridge-ECoT); the baseline reads the same episodes and
    # writes actions only (tiny: the same synthetic mixture, its chains dropped by layout "none")
    assert ecot.data.mixture.endswith("bridge_ecot") and naive.data.mixture == ecot.data.mixture
    if variant == "tiny":
        assert openvla.data.mixture == ecot.data.mixture
    else:
        assert openvla.data.mixture == "bridge" and openvla.data.reasoning_json == ""


@pytest.mark.parametrize("world", ["", "_recovery"])
def test_closed_loop_recipe_rows_share_world_model_steps_and_optimiser(world):
    rows = {row: load("closed_loop_recipe", row + world) for row in ("ecot", "naive", "baseline")}
    ecot = rows["ecot"]
    assert [rows[r].data.chain_layout for r in rows] == ["released", "naive", "none"]
    assert ecot.model.size == "mini" and ecot.data.synthetic_episodes == 720
    for other in rows.values():
        assert other.model.to_dict() == ecot.model.to_dict()
        assert other.optimizer.to_dict() == ecot.optimizer.to_dict()
        assert (other.num_steps, other.seed, other.data.root, other.tokenizer) == \
               (ecot.num_steps, ecot.seed, ecot.data.root, ecot.tokenizer)
        assert other.data.global_batch_size == ecot.data.global_batch_size
        assert other.data.mixture == ecot.data.mixture  # the same episodes; layout drops chains
    assert rows["baseline"].data.max_tokens < rows["naive"].data.max_tokens < ecot.data.max_tokens
    with pytest.raises(ValueError, match=f"unknown closed-loop recipe row 'cot{world}'"):
        load("closed_loop_recipe", "cot" + world)


def test_closed_loop_recipe_recovery_rows_differ_only_in_their_world():
    for row in ("ecot", "naive", "baseline"):
        clean, recovery = load("closed_loop_recipe", row), load("closed_loop_recipe", row + "_recovery")
        assert (clean.data.root, clean.data.synthetic_action_noise) == ("data/recipe_world", 0.0)
        assert (recovery.data.root, recovery.data.synthetic_action_noise) == ("data/recipe_world_recovery", 0.25)
        assert recovery.data.mixture == "synthetic_bridge_ecot_noisy"  # Bridge-ECoT + bridge_noisy
        assert recovery.tokenizer.startswith("data/recipe_world_recovery/")
        # everything but the world and its paths is the clean row's
        for c in (clean, recovery):
            for key in ("root", "synthetic_action_noise", "mixture", "reasoning_json"):
                c.data[key] = None
            c.tokenizer = c.name = None
        assert recovery.to_dict() == clean.to_dict()

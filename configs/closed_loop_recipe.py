"""The closed-loop evidence recipe (docs/results.md, "ECoT against no reasoning in the closed
loop"): the paper's three rows, ECoT, the naive-CoT ablation and the no-reasoning OpenVLA baseline,
on the same synthetic world, model, steps and optimiser, each sized to train on a 2-core CPU in at
most 45 minutes (measured: ECoT 45 min wall / 60 CPU-min beside an evaluation, the baseline 32 min).

    python train.py --config=configs/closed_loop_recipe.py:ecot     --workdir=runs/recipe_ecot
    python train.py --config=configs/closed_loop_recipe.py:naive    --workdir=runs/recipe_naive
    python train.py --config=configs/closed_loop_recipe.py:baseline --workdir=runs/recipe_baseline
    python eval.py --closed_loop --checkpoint=runs/recipe_ecot --suites=all --view=both \\
        --episodes=50 --out=runs/recipe_ecot/closed_loop

    python train.py --config=configs/closed_loop_recipe.py:ecot_recovery --workdir=runs/recipe_ecot_recovery

The first run generates the world (`data/recipe_world`: 720 Bridge episodes, ~5 CPU-minutes);
the others reuse it. A row named `ROW_recovery` trains on a world with recovery data instead
(`data/recipe_world_recovery`: the same 720 Bridge episodes plus as many `bridge_noisy` episodes
recorded under action noise of 0.25 x the expert's step, each state labelled with the expert's
clean action and chain; mixture `synthetic_bridge_ecot_noisy`), the same model, steps and
optimiser. Each row is the `:tiny` variant of its paper config (`bridge_ecot.py`, `naive_cot.py`,
`openvla_bridge.py`) with the overrides below; only the chain layout and the row length (what
each layout needs) differ between the rows.
"""

import importlib.util
import pathlib

ROWS = {"ecot": "bridge_ecot.py", "naive": "naive_cot.py", "baseline": "openvla_bridge.py"}
WORLD_ROOT = "data/recipe_world"
WORLD_EPISODES = 720
# Longest row each layout needs on this world, prompt + chain + 7 action tokens (measured with
# the digit-level tokenizer: ECoT rows median 233, p95 260, max 275 tokens; naive rows max 108).
# A shorter ECoT row loses its last chain tags (the loader warns): at 272 tokens, 4 of 26,592
# rows did.
MAX_TOKENS = {"ecot": 288, "naive": 144, "baseline": 128}
RECOVERY_SUFFIX = "_recovery"
RECOVERY_WORLD_ROOT = "data/recipe_world_recovery"
# DART-style noise at which the expert still succeeds in every suite (docs/results.md, "The
# scripted expert under action noise"); the same value as the base's world.
RECOVERY_ACTION_NOISE = 0.25


def _paper_config(row: str):
    path = pathlib.Path(__file__).with_name(ROWS[row])
    spec = importlib.util.spec_from_file_location(f"_recipe_{row}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config("tiny")


def get_config(arg: str = "ecot"):
    """`ROW` or `ROW_recovery`, ROW one of `ecot`, `naive`, `baseline`.

    >>> get_config("baseline_recovery").data.mixture, get_config("baseline").data.mixture
    ('synthetic_bridge_ecot_noisy', 'synthetic_bridge_ecot')
    """
    recovery = arg.endswith(RECOVERY_SUFFIX)
    row = arg[: -len(RECOVERY_SUFFIX)] if recovery else arg
    if row not in ROWS:
        choices = sorted(ROWS) + sorted(name + RECOVERY_SUFFIX for name in ROWS)
        raise ValueError(f"unknown closed-loop recipe row {arg!r}; choose one of {choices}")
    root = RECOVERY_WORLD_ROOT if recovery else WORLD_ROOT
    config = _paper_config(row)
    config.name = f"closed_loop_{arg}"
    config.model.size = "mini"
    data = config.data
    data.root = root
    data.synthetic_episodes = WORLD_EPISODES
    if recovery:
        data.synthetic_action_noise = RECOVERY_ACTION_NOISE
        data.mixture = "synthetic_bridge_ecot_noisy"
    config.tokenizer = f"{root}/tokenizer"
    if data.reasoning_json:  # the baseline reads no reasoning
        data.reasoning_json = f"{root}/embodied_features_bridge.json"
    data.max_tokens = MAX_TOKENS[row]
    data.shuffle_buffer = 20_000
    config.num_steps = 1800
    config.optimizer.learning_rate = 3e-3
    config.optimizer.schedule = "cosine"
    config.optimizer.warmup_steps = 50
    config.checkpoint.every = 300
    config.checkpoint.max_to_keep = 2
    config.logging.every = 25
    return config

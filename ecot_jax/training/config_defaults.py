"""The shared training config: one `base_config()` that every file under `configs/` starts from.

Owns the names and defaults of every training setting, the `tiny` / `7b` variant switches and
the check that a real run's files exist. A config file only states what differs from here:

>>> config = base_config()
>>> config.optimizer.learning_rate, config.optimizer.clip_norm, config.mesh.fsdp
(2e-05, 1.0, -1)
>>> tiny = apply_variant(base_config(), "tiny")
>>> tiny.model.size, tiny.data.root, tiny.data.mixture, tiny.init_checkpoint
('tiny', 'data/synthetic', 'synthetic_oxe_ecot', 'generated:openvla')
"""

from __future__ import annotations

import os

import ml_collections

from ecot_jax.training import language_stage, tower_pretrain, word_align
from ecot_jax.training.stage_cache import config_section

SYNTHETIC_ROOT = "data/synthetic"
VARIANTS = ("tiny", "7b")
# `init_checkpoint` value of the `:tiny` variants: a random-init OpenVLA Hugging Face checkpoint of
# `model.size`, generated beside the synthetic world and imported at run start
# (ecot_jax/training/generated_init.py).
GENERATED_INIT = "generated:openvla"


def base_config() -> ml_collections.ConfigDict:
    """The paper's ECoT recipe on the real data (docs/reference.md section 5): lr 2e-5 constant, wd 0, clip 1."""
    c = ml_collections.ConfigDict()
    c.name = "ecot"
    c.seed = 42
    c.num_steps = 20_000
    c.variant = ""  # "", "tiny" or "7b"; set by `apply_variant`

    # Model: a named size from ecot_jax.models.configs; `init_checkpoint` is an ecot-jax checkpoint
    # dir (`python -m ecot_jax.hf import ...`), GENERATED_INIT (a generated OpenVLA checkpoint of
    # `model.size`, imported; synthetic data only) or "" for a random init.
    c.model = ml_collections.ConfigDict()
    c.model.size = "7b"
    c.model.dtype = "bfloat16"  # compute dtype; master params stay float32
    c.model.param_dtype = "float32"
    c.model.remat_policy = "nothing_saveable"
    # LoRA on the LLM's linear layers (ecot_jax/models/lora.py); rank 0 = full fine-tuning.
    c.model.lora = ml_collections.ConfigDict()
    c.model.lora.rank = 0
    c.model.lora.alpha = 16.0
    c.model.lora.dropout = 0.0
    c.model.lora.targets = "all-linear"  # or a comma-separated subset of q_proj,k_proj,...,down_proj
    c.init_checkpoint = "data/checkpoints/openvla-7b"
    c.init_checkpoint_source = "the OpenVLA-7B Hugging Face checkpoint imported with `python -m ecot_jax.hf import`"
    # Tokenizer dir; "" = the `tokenizer/` folder of `init_checkpoint`.
    c.tokenizer = ""
    c.supervise_prompt = False  # True = the reference ECoT behaviour (embodied-CoT issue #32)

    c.data = ml_collections.ConfigDict()
    c.data.root = "data/tensorflow_datasets"
    c.data.mixture = "bridge_ecot"
    c.data.pinned_shares = ml_collections.ConfigDict()  # e.g. {"bridge_ecot": 0.13}
    c.data.reasoning_json = "data/embodied_features_bridge.json"
    c.data.vlm_json = ""  # "" = no vision-language co-training
    c.data.vlm_image_root = ""
    c.data.robot_fraction = 1.0  # 0.75 = robot : vision-language 3:1 in every batch
    c.data.global_batch_size = 256
    c.data.max_tokens = 512
    c.data.shuffle_buffer = 256_000
    c.data.image_augmentation = False
    c.data.num_threads = 16
    c.data.chain_layout = "released"
    c.data.reasoning_dropout = 0.0
    c.data.prompt_style = "pure"
    c.data.action_window = 1
    c.data.future_action_horizon = 0
    # Action normalisation (ecot_jax.data.normalization): OpenVLA's "bounds_q99", "normal"
    # (mean/std) or "none"; stored in each checkpoint so the policy un-normalises the same way.
    c.data.normalization = "bounds_q99"
    # Reasoning lookup key: "raw_step" (the RLDS index, right) or "reference" (the reference
    # implementation's index after dropped frames, an off-by-one kept for comparison).
    c.data.reasoning_join = "raw_step"
    # Synthetic worlds only: Bridge episodes to generate when `root` holds no world yet (0 = the
    # default "small" world); an existing world of another size is an error, never regenerated.
    c.data.synthetic_episodes = 0
    # Synthetic worlds only: noise std (in the expert's full steps) of the world's `bridge_noisy`
    # recovery data, generated with the world (`python -m ecot_jax.synthetic --action_noise`);
    # train on it with the mixture `synthetic_bridge_ecot_noisy`. 0 = none asked (an existing
    # world's are kept); a world made with another value > 0 is an error, never regenerated.
    c.data.synthetic_action_noise = 0.0
    # Synthetic worlds only: the world's vision-language rows (grounding, colours, counts) when it is
    # generated (0 = the size's own: 60 for "small"); an existing world's count must match.
    c.data.synthetic_vlm_rows = 0
    c.data.cache_dir = ""  # "" = DATA_ROOT/.ecot_cache (dataset statistics, reasoning cache)
    c.data.ram_budget_gb = 8.0  # host RAM for in-memory caches of small datasets

    c.optimizer = ml_collections.ConfigDict()
    c.optimizer.learning_rate = 2e-5
    c.optimizer.schedule = "constant"  # "constant" | "cosine" | "linear"
    c.optimizer.warmup_steps = 0
    c.optimizer.weight_decay = 0.0
    c.optimizer.b1 = 0.9
    c.optimizer.b2 = 0.999
    c.optimizer.eps = 1e-8
    c.optimizer.clip_norm = 1.0
    c.optimizer.frozen = ()  # top-level param names kept fixed, e.g. ("dino", "siglip")
    c.optimizer.grad_accum_steps = 1

    # The vision stage (ecot_jax.training.tower_pretrain): steps > 0 first pretrains the init's
    # vision towers on the world's renders (a dense per-patch objective: what is where, and where the
    # gripper is), as OpenVLA's towers come pretrained; the result is cached under
    # data.root/checkpoints/ and is the run's init.
    c.tower_pretrain = config_section(tower_pretrain.StageSettings, steps=0)
    # Then the language stage (ecot_jax.training.language_stage): steps > 0 trains the LLM on text
    # alone, on the world's scenes written out as text and asked its vision-language questions.
    c.language_stage = config_section(language_stage.LanguageSettings, steps=0)
    # Then the word align stage (ecot_jax.training.word_align): steps > 0 trains the projector alone
    # so each patch's token is the LLM's embedding of the words naming what covers it. Each stage's
    # output is cached like the vision stage's and is the next one's init.
    c.word_align = config_section(word_align.AlignSettings, steps=0)

    c.mesh = ml_collections.ConfigDict()
    c.mesh.data = 1
    c.mesh.fsdp = -1  # -1 = all remaining devices
    c.mesh.min_shard_elements = 2**14  # smaller arrays stay replicated

    # The data stream restarts with a seed of (seed, step) at every multiple of this (0 = at every
    # checkpoint, -1 = never); a resume between restarts restores the step's data state, else skips
    # the batches since the last restart on the host (ecot_jax.training.data_stream).
    c.data_restart_every = 0

    c.checkpoint = ml_collections.ConfigDict()
    c.checkpoint.every = 1000
    c.checkpoint.max_to_keep = 3
    c.checkpoint.keep_every = 10_000  # also keep every multiple of this forever (0 = off)
    c.checkpoint.async_save = True
    # Save each process's tf.data iterator state with every step that is not a restart point, so a
    # resume there continues the stream instead of regenerating it (docs/interfaces.md section 5).
    c.checkpoint.data_state = True

    # A short closed-loop check in the tabletop simulator once training ends (train.py; process 0;
    # ecot_jax/eval/closed_loop/after_training.py): `episodes` 0 = off. Meaningful for runs on the synthetic
    # world, whose episodes the simulator replays; the `:tiny` main job turns it on.
    c.final_closed_loop = ml_collections.ConfigDict()
    c.final_closed_loop.episodes = 0
    c.final_closed_loop.suites = "in_distribution"
    c.final_closed_loop.max_steps = 0  # 0 = the env's own time limit
    c.final_closed_loop.gif_episodes = 2

    c.logging = ml_collections.ConfigDict()
    c.logging.every = 50
    c.logging.tensorboard = True
    c.logging.wandb = False
    c.logging.wandb_project = "ecot-jax"
    c.logging.peak_tflops_per_device = 0.0  # 0 = look up the device kind, else measure a matmul
    return c


def bridge_recipe(name: str) -> ml_collections.ConfigDict:
    """The paper's Bridge runs: from the base Prismatic VLM, Bridge only, batch 256, 80k steps."""
    config = base_config()
    config.name = name
    config.num_steps = 80_000
    config.init_checkpoint = "data/checkpoints/prismatic-dinosiglip-224px-7b"
    config.init_checkpoint_source = ("the base Prismatic VLM (dinosiglip-224px + Llama-2-7B) "
                                     "imported with `python -m ecot_jax.hf import`")
    config.data.mixture = "bridge_ecot"
    config.data.global_batch_size = 256
    return config


def apply_variant(config: ml_collections.ConfigDict, variant: str | None, *,
                  tiny_mixture: str = "synthetic_oxe_ecot",
                  tiny_pinned_shares: dict[str, float] | None = None) -> ml_collections.ConfigDict:
    """`tiny`: the tiny model on the synthetic world (minutes on 2 CPU cores); `7b`: OpenVLA-7B size.

    `tiny_mixture` / `tiny_pinned_shares` name the synthetic stand-ins of the real mixture.
    """
    variant = variant or ""
    if variant not in ("",) + VARIANTS:
        raise ValueError(f"unknown config variant {variant!r}; choose one of {VARIANTS} or none for the real run")
    config.variant = variant
    if variant == "7b":
        config.model.size = "7b"
    if variant == "tiny":
        config.model.size = "tiny"
        config.model.remat_policy = "none"
        # The import -> fine-tune path of a real run, on a generated checkpoint of `model.size` (a
        # config that changes the size after this gets that size); "" = random init.
        config.init_checkpoint = GENERATED_INIT
        config.tokenizer = f"{SYNTHETIC_ROOT}/tokenizer"
        config.num_steps = 200
        data = config.data
        data.root = SYNTHETIC_ROOT
        data.mixture = tiny_mixture
        data.pinned_shares = ml_collections.ConfigDict(dict(tiny_pinned_shares or {}))
        data.reasoning_json = f"{SYNTHETIC_ROOT}/embodied_features_bridge.json"
        if data.vlm_json:
            data.vlm_json = f"{SYNTHETIC_ROOT}/vlm/llava_synthetic.json"
            data.vlm_image_root = f"{SYNTHETIC_ROOT}/vlm/images"
        data.global_batch_size = 16
        # The longest ECoT rows of the synthetic worlds (digit-level numbers) are 267-275 tokens. A
        # row past the budget loses its last chain tags in training (GRIPPER POSITION first): at 256,
        # 15.7% of the default world's rows did, and the main job learned to skip that tag.
        data.max_tokens = min(data.max_tokens, 288)
        data.shuffle_buffer = 1000
        data.num_threads = 2
        # A 64-wide model from scratch in 200 steps: a high peak rate, cosine-decayed so the
        # last steps settle (docs/results.md measures the main job with these).
        config.optimizer.learning_rate = 3e-3
        config.optimizer.schedule = "cosine"
        config.optimizer.warmup_steps = 20
        config.checkpoint.every = 100
        config.checkpoint.max_to_keep = 2
        config.checkpoint.keep_every = 0
        config.logging.every = 10
    return config


def uses_synthetic_data(config: ml_collections.ConfigDict) -> bool:
    """True when the mixture reads the generated synthetic world (generated on first use)."""
    from ecot_jax.data.mixtures import get_mixture  # TensorFlow-heavy: only when a run starts
    return get_mixture(config.data.mixture).synthetic


def required_files(config: ml_collections.ConfigDict) -> list[tuple[str, str]]:
    """(path, where it comes from) for every file the run reads before it starts."""
    needed = [(config.data.root, "the RLDS/TFDS builds of the mixture's datasets (Open X-Embodiment, see data/README.md)")]
    if config.data.reasoning_json:
        needed.append((config.data.reasoning_json,
                       "the ECoT reasoning file embodied_features_bridge.json (Embodied-CoT/embodied_features_bridge on Hugging Face)"))
    if config.data.vlm_json:
        needed.append((config.data.vlm_json, "the LLaVA-v1.5 co-training conversations (llava_v1_5_mix665k.json)"))
        needed.append((config.data.vlm_image_root, "the LLaVA-v1.5 co-training images"))
    if config.init_checkpoint and config.init_checkpoint != GENERATED_INIT:  # that one is made at run start
        needed.append((config.init_checkpoint, config.init_checkpoint_source))
    if config.tokenizer:
        needed.append((config.tokenizer, "a Hugging Face tokenizer dir (the `tokenizer/` folder of an imported checkpoint)"))
    return needed


def check_required_files(config: ml_collections.ConfigDict, config_name: str = "the config") -> None:
    """Raise FileNotFoundError naming every missing file, its source and the `:tiny` escape hatch."""
    if uses_synthetic_data(config):
        return  # generated on first use by the trainer
    missing = [(path, source) for path, source in required_files(config) if not os.path.exists(path)]
    if missing:
        lines = "\n".join(f"  - {path}: {source}" for path, source in missing)
        raise FileNotFoundError(
            f"{config_name} is a real run and these files are missing:\n{lines}\n"
            f"Put them there, point the config at them (e.g. --config.data.root=..., "
            f"--config.init_checkpoint=...), or run the `:tiny` variant "
            f"(--config={config_name}:tiny), which needs none of them.")

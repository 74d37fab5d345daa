"""The shipped mini-OpenVLA base: the `mini` VLA trained as OpenVLA was, without reasoning, on the
synthetic world's robot mixture (its Bridge, fractal and taco analogues plus Bridge recovery data
recorded under action noise), co-trained 3:1 with the world's vision-language rows (boxes, gripper
positions, colours, counts). No pretrained towers exist at this size, so a vision stage first
pretrains them on the world's renders (`ecot_jax.training.tower_pretrain`); then they are kept
frozen, as Prismatic keeps its backbone frozen. Before the robot data, a language stage trains the
LLM on the world's scenes written as text, and a word align stage trains the projector to give each
patch the LLM's words for what covers it (`ecot_jax.training.language_stage`, `.word_align`), as
OpenVLA's LLM has read text and its projector is aligned before any robot data. ECoT recipes
fine-tune it, as ECoT fine-tunes OpenVLA-7B.

    python train.py --config=configs/base_mini.py --workdir=runs/base_mini        # CPU-hours, resumable
    python train.py --config=configs/base_mini.py:tiny --workdir=runs/base_smoke  # the same path, minutes
    python train.py --config=configs/base_mini.py:train_towers --workdir=runs/base_mini_tt  # towers trained too

The first run generates the world (`data/base_world`: 480 Bridge episodes and as many recovery
episodes at noise 0.25 x the expert's step, 160 fractal and 160 taco episodes, 12,000
vision-language rows), then the towers' vision stage (5 minutes), the language stage (about 30
minutes) and the word align stage (2 minutes), each cached in the world's checkpoints/. Re-running
the same --workdir resumes from its newest checkpoint.
"""

from ecot_jax.training import config_defaults

WORLD_ROOT = "data/base_world"
WORLD_EPISODES = 480
WORLD_VLM_ROWS = 12_000
# DART-style recovery data: the expert still succeeds in every episode at this noise
# (docs/results.md, "The scripted expert under action noise").
WORLD_ACTION_NOISE = 0.25


def get_config(variant: str = ""):
    if variant not in ("", "tiny", "train_towers"):
        raise ValueError(f"unknown config variant {variant!r} of base_mini; choose 'tiny', 'train_towers' or none")
    config = config_defaults.base_config()
    config.name = "base_mini"
    config.variant = variant
    config.model.size = "mini"
    config.model.remat_policy = "none"
    # From a generated random-init OpenVLA-format checkpoint of the `mini` size, imported as a user
    # imports OpenVLA (the pretrained towers OpenVLA starts from do not exist at this size).
    config.init_checkpoint = config_defaults.GENERATED_INIT
    config.tokenizer = f"{WORLD_ROOT}/tokenizer"
    data = config.data
    data.root = WORLD_ROOT
    data.synthetic_episodes = WORLD_EPISODES
    data.synthetic_vlm_rows = WORLD_VLM_ROWS
    data.synthetic_action_noise = WORLD_ACTION_NOISE
    data.mixture = "synthetic_oxe_recovery"
    data.reasoning_json = ""
    data.chain_layout = "none"
    data.vlm_json = f"{WORLD_ROOT}/vlm/llava_synthetic.json"
    data.vlm_image_root = f"{WORLD_ROOT}/vlm/images"
    data.robot_fraction = 0.75  # robot : vision-language 3:1, as OpenVLA's and ECoT's co-training
    data.global_batch_size = 32
    # Robot rows are ~40 tokens (prompt + 7 actions); the world's vision-language conversations have
    # a median of 75 tokens (p95 146). Every row is padded to this, so it is most of a step's cost:
    # at 96 about three quarters of the conversations fit whole and the rest lose their last turns
    # (Prismatic's truncation), for ~30% less compute per step than 160.
    data.max_tokens = 96
    data.shuffle_buffer = 20_000
    data.num_threads = 2
    config.data_restart_every = -1  # never refill the shuffle buffer mid-run
    config.num_steps = 12_000
    config.optimizer.learning_rate = 2e-3
    config.optimizer.schedule = "cosine"
    config.optimizer.warmup_steps = 300
    config.checkpoint.every = 500
    config.checkpoint.max_to_keep = 3
    config.checkpoint.keep_every = 4000
    config.logging.every = 50
    config.final_closed_loop.episodes = 20
    # The towers stay at their init, as Prismatic keeps its vision backbone frozen while the
    # projector and the LLM learn. Trained from their random init (`:train_towers`), the towers'
    # image tokens lose where the gripper is (a linear probe's R^2 falls from 0.70 to 0.44 by step
    # 1000, tools/perception_probe.py) and the actions do not use the image; frozen, the tokens keep
    # it and the actions start to (docs/results.md, "The mini-OpenVLA base"), and a step costs less.
    if variant != "train_towers":
        config.optimizer.frozen = ("dino", "siglip")
    # First the vision stage: the towers learn to see this world on its own renders (per patch: the
    # colour and kind of each cell, where the patch is and where the gripper is from it;
    # ecot_jax.training.tower_pretrain), as OpenVLA starts from towers that are pretrained. Without
    # it a patch's column is not readable off its token (linear R^2 0.06) and the frozen base steers
    # blind sideways (docs/results.md, "The mini-OpenVLA base").
    config.tower_pretrain.steps = 3000
    config.tower_pretrain.frames = 4000
    # Then the LLM learns to find a named object in the scene written as text (the language stage),
    # and the projector to put each patch into that LLM's own words for what covers it, keeping
    # where the patch and the gripper are (the word align stage). Either alone reads no object off
    # the image; both make the first `mini` model that does (docs/results.md, "The mini-OpenVLA base").
    config.language_stage.steps = 1200
    config.word_align.steps = 1500
    config.word_align.where_weight = 1.0
    if variant == "tiny":
        # The same path on a small world of its own, for a smoke run and the tests.
        data.root = "data/base_world_tiny"
        config.tokenizer = f"{data.root}/tokenizer"
        data.vlm_json = f"{data.root}/vlm/llava_synthetic.json"
        data.vlm_image_root = f"{data.root}/vlm/images"
        data.synthetic_episodes = 12
        data.synthetic_vlm_rows = 200
        data.global_batch_size = 8
        data.shuffle_buffer = 1000
        config.num_steps = 20
        config.optimizer.warmup_steps = 5
        config.checkpoint.every = 10
        config.checkpoint.keep_every = 0
        config.logging.every = 5
        config.final_closed_loop.episodes = 2
        config.final_closed_loop.max_steps = 5
        config.tower_pretrain.steps = 20
        config.tower_pretrain.frames = 64
        config.language_stage.steps = 5
        config.language_stage.rows = 440
        config.language_stage.batch = 4
        config.word_align.steps = 5
        config.word_align.frames = 16
    return config

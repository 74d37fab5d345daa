"""Evaluation metrics on hand-built frames, and eval.py end to end on a random-weight checkpoint
over a small synthetic world (real TFDS builds + reasoning JSON)."""

import dataclasses
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from ecot_jax.eval.offline.episodes import EvalFrame
from ecot_jax.eval.offline.metrics import EvalAccumulator, box_iou, gripper_errors, match_boxes, token_accuracy
from ecot_jax.eval.drawing import render_frame, save_gif
from ecot_jax.inference.generation import Generation
from ecot_jax.text.actions import ActionTokenizer
from ecot_jax.text.chains import parse_chain

CHAIN = ("TASK: t PLAN: p VISIBLE OBJECTS: the cup [10, 10, 20, 20], the bowl [30, 30, 50, 50] SUBTASK REASONING: sr "
         "SUBTASK: s MOVE REASONING: mr MOVE: move left GRIPPER POSITION: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]")
TOKENS = ActionTokenizer(base_vocab_size=1024)


def frame(action=(0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 1.0)):
    return EvalFrame(image=np.zeros((64, 64, 3), np.uint8), model_image=np.zeros((56, 56, 3), np.uint8),
                     instruction="t", normalized_action=np.asarray(action, np.float32), raw_step=1, chain=CHAIN,
                     objects=[("the cup", (10, 10, 20, 20)), ("the bowl", (30, 30, 50, 50))],
                     gripper=[(1, 2), (3, 4), (5, 6), (7, 8), (9, 10)])


def generation(chain, action):
    ids = TOKENS.encode(np.asarray(action))
    text = chain + " ACTION: " + "".join(chr(0xE000) for _ in ids)
    return Generation(forced_prefix="TASK:", text=text, chain_text=chain, parsed=parse_chain(text, "released"),
                      generated_ids=np.arange(20, dtype=np.int32), action_ids=ids,
                      normalized_action=TOKENS.decode(ids), action_valid=True, finished=True, problems=())


def test_geometry_and_token_metrics():
    assert box_iou((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(1 / 3)
    assert box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    assert match_boxes([("a", (0, 0, 10, 10)), ("b", (0, 0, 2, 2))], [("A ", (0, 0, 10, 5))]) == [0.5, 0.0]
    assert gripper_errors([(0, 0), (1, 1)], [(3, 4)]) == [5.0]
    assert token_accuracy([1, 2, 9], [1, 2, 3, 4]) == 0.5 and token_accuracy([], []) == 1.0


def test_accumulator_perfect_and_wrong_predictions():
    truth = frame()
    acc = EvalAccumulator("released", encode=lambda s: [ord(c) for c in s], unnormalize=lambda a: a * 2.0)
    acc.add(truth, generation(CHAIN, truth.normalized_action), TOKENS.encode(truth.normalized_action))
    wrong_chain = CHAIN.replace("move left", "move right").replace("[10, 10, 20, 20]", "[15, 10, 25, 20]").replace(
        "[1, 2, 3,", "[4, 6, 3,")
    wrong_action = truth.normalized_action.copy()
    wrong_action[0] = -0.9
    acc.add(truth, generation(wrong_chain, wrong_action), TOKENS.encode(truth.normalized_action))
    acc.generation_s = 4.0
    m = acc.summary()
    assert m["frames"] == 2 and m["steps_per_s"] == 0.5 and m["tokens_per_step"] == 20
    assert m["action_token_accuracy_per_dim"][0] == 0.5 and m["action_token_accuracy_per_dim"][1] == 1.0
    decoded = TOKENS.decode(TOKENS.encode(np.array([0.1, -0.9])))
    l1_dim0 = (abs(decoded[0] - 0.1) + abs(decoded[1] - 0.1)) / 2
    assert m["action_l1_normalized_per_dim"][0] == pytest.approx(l1_dim0, abs=1e-6)
    assert m["action_l1_real_per_dim"][0] == pytest.approx(2 * l1_dim0, abs=1e-6)  # through `unnormalize`
    assert m["tag_exact_match"]["MOVE:"] == 0.5 and m["tag_exact_match"]["PLAN:"] == 1.0
    assert 0.5 < m["tag_token_accuracy"]["MOVE:"] < 1.0
    # cup IoU 1/3 in the wrong frame; bowl perfect in both; recall@0.5 = 3/4.
    assert m["box_mean_iou"] == pytest.approx((1 + 1 + 1 / 3 + 1) / 4)
    assert m["box_recall@0.5"] == 0.75
    assert m["gripper_px_error_current"] == pytest.approx(np.hypot(3, 4) / 2)
    assert m["chain_parse_failure_rate"] == 0.0
    broken = generation("TASK: t PLAN: p", truth.normalized_action)
    acc.add(truth, broken, TOKENS.encode(truth.normalized_action))
    assert acc.summary()["chain_parse_failure_rate"] == pytest.approx(1 / 3)


def test_first_problems_tell_an_answer_that_stopped_early_from_one_that_ran_out_of_tokens():
    truth = frame()
    acc = EvalAccumulator("released", encode=lambda s: [ord(c) for c in s], unnormalize=lambda a: a)
    stopped = dataclasses.replace(generation("TASK: t PLAN: p", truth.normalized_action), text="TASK: t PLAN: p MOVE: stop",
                                  parsed=parse_chain("TASK: t PLAN: p MOVE: stop", "released"), action_valid=False)
    cut = dataclasses.replace(stopped, finished=False)
    for answer in (stopped, stopped, cut):
        acc.add(truth, answer, TOKENS.encode(truth.normalized_action))
    assert acc.summary()["chain_first_problems"] == {"the answer ended (EOS) before ACTION:": 2,
                                                     "no ACTION: within the token budget (no EOS)": 1}


def test_render_frame_and_gif(tmp_path):
    truth = frame()
    panel = render_frame(np.full((64, 64, 3), 128, np.uint8), generation(CHAIN, truth.normalized_action).parsed,
                         truth.objects, truth.gripper, CHAIN, true_chain=CHAIN, title="t")
    pixels = np.asarray(panel)
    assert panel.size[0] > 128 and (pixels[:128, :128] == (40, 200, 60)).all(-1).any()  # green boxes drawn
    assert (pixels[:128, :128] == (230, 40, 40)).all(-1).any()  # red predictions drawn
    other = render_frame(np.zeros((64, 64, 3), np.uint8), None, [], [], "", title="u")
    path = save_gif([panel, other], tmp_path / "e.gif")
    assert Image.open(path).n_frames == 2


@pytest.fixture(scope="module")
def world_and_checkpoint(tmp_path_factory):
    from ecot_jax.data.oxe.specs import get_dataset_spec
    from ecot_jax.data.rlds import dataset_statistics, open_builder
    from ecot_jax.synthetic import WorldSize, ensure_synthetic
    from ecot_jax.testing.random_checkpoint import save_random_checkpoint, small_vla_config

    root = tmp_path_factory.mktemp("eval")
    world = str(ensure_synthetic(root / "world", size=WorldSize(4, 2, 2, 8), progress=False))
    stats = dataset_statistics(open_builder("bridge_orig", os.path.join(world, "tfds")), get_dataset_spec("bridge_orig"),
                               statistics_dir=str(root / "stats"), num_parallel_reads=1, num_parallel_calls=1)
    checkpoint = save_random_checkpoint(root / "ckpt", small_vla_config(), os.path.join(world, "tokenizer"),
                                        {"bridge_orig": stats})
    return world, str(checkpoint), root


def test_eval_cli_end_to_end_on_a_random_checkpoint(world_and_checkpoint):
    world, checkpoint, root = world_and_checkpoint
    out = root / "out"
    cmd = [sys.executable, "eval.py", f"--checkpoint={checkpoint}", f"--data_root={world}", "--episodes=1",
           f"--out={out}", "--max_new_tokens=12", "--batch_size=16"]
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS="", JAX_PLATFORMS="cpu")
    result = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "frame" in result.stderr  # tqdm progress
    # A short table on stdout (the JSON stays in the file), and none of the libraries' noise.
    lines = result.stdout.strip().splitlines()
    assert len(lines) <= 12 and lines[0].startswith(f"offline eval of {checkpoint}"), result.stdout
    assert "chain parse failures   1.000" in result.stdout and f"{out}/report.json" in lines[-1]
    assert not re.search(r"^[IW]\d{4} |Metadata file does not exist|PyTorch was not found", result.stderr, re.M), \
        result.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    metrics = report["metrics"]
    for key in ("action_token_accuracy", "action_l1_normalized_per_dim", "action_mse_real_per_dim",
                "tag_exact_match", "tag_token_accuracy", "box_mean_iou", "box_recall@0.5",
                "gripper_px_error_current", "chain_parse_failure_rate", "tokens_per_step", "steps_per_s",
                "image_reliance", "action_constrained_rate"):
        assert key in metrics, key
    assert metrics["image_reliance"]["frames"] == metrics["frames"] and "ACTION" in metrics["image_reliance"]["accuracy"]
    # the synthetic world's own vision-language rows are scored too ("auto"), and the table says so
    grounding = metrics["vlm_image_reliance"]
    assert grounding["rows"] >= 2 and grounding["tokens"] > 0 and "  grounding  " in result.stdout
    assert len(metrics["action_l1_real_per_dim"]) == 7 and metrics["tokens_per_step"] <= 12
    assert report["unnorm_key"] == "bridge_orig" and report["per_episode"][0]["frames"] == metrics["frames"] > 5
    assert "MOVE:" in metrics["tag_exact_match"]  # the world's reasoning was joined
    # 12 tokens cannot hold a chain: every frame failed, each counted once by what went wrong first
    assert metrics["chain_parse_failure_rate"] == 1.0
    assert sum(metrics["chain_first_problems"].values()) == metrics["frames"]
    gif = Image.open(out / "episode_000.gif")
    assert gif.n_frames == metrics["frames"]
    pngs = [name for name in report["images"] if name.endswith(".png")]
    assert len(pngs) == 3 and Image.open(out / pngs[0]).size == gif.size


def test_image_reliance_is_zero_when_the_projector_sees_nothing(world_and_checkpoint):
    """The probe scores each row with its own and with another episode's image; a model whose
    patch tokens do not depend on the image (projector zeroed) relies on it by exactly 0, while
    the random model's accuracies come from two different forward passes."""
    import jax

    from ecot_jax.eval.offline.episodes import held_out_episodes
    from ecot_jax.eval.offline.image_reliance import image_reliance
    from ecot_jax.inference.policy import load_generator

    world, checkpoint, _ = world_and_checkpoint
    generator, meta = load_generator(checkpoint, dtype="float32")
    stats = meta.norm_stats["bridge_orig"]
    episodes = list(held_out_episodes(world, stats, dataset="bridge_orig", num_episodes=2,
                                      chain_layout=meta.chain_layout, image_size=generator.image_size))
    frames = [f for e in episodes for f in e.frames][:6]
    batcher = meta.token_batcher(generator.tokenizer, 256)
    result = image_reliance(generator, frames, batcher, batch_size=4)
    assert result["frames"] == 6 and "ACTION" in result["accuracy"]
    for kind, acc in result["accuracy"].items():
        assert 0.0 <= acc <= 1.0
        assert result["image_reliance"][kind] == pytest.approx(acc - result["accuracy_other_image"][kind])
        assert result["loss"][kind] > 0 and result["loss_other_image"][kind] > 0
        assert result["loss_increase"][kind] == pytest.approx(result["loss_other_image"][kind] - result["loss"][kind])
    # the random model's patch tokens depend on the image: the other image changes the loss
    assert any(abs(v) > 1e-6 for v in result["loss_increase"].values())

    params = jax.tree_util.tree_map(lambda x: x, generator.sampler.params)
    params["projector"] = jax.tree_util.tree_map(lambda x: x * 0, params["projector"])
    generator.sampler.params = params
    blind = image_reliance(generator, frames, batcher, batch_size=4)
    assert set(blind["image_reliance"]) == set(result["image_reliance"])
    assert all(value == 0.0 for value in blind["image_reliance"].values())
    assert all(value == 0.0 for value in blind["loss_increase"].values())
    assert image_reliance(generator, frames[:1], batcher)["image_reliance"] == {}


def test_grounding_compares_vision_language_answers_with_another_rows_image(world_and_checkpoint):
    """`vlm_image_reliance` scores the answer tokens of the world's LLaVA rows with their own image
    (read as training reads it) and another row's: the random model's loss moves with the image,
    a model whose projector is zeroed gives exactly the same numbers both ways."""
    import jax

    from ecot_jax.data.vlm import load_llava
    from ecot_jax.eval.offline.image_reliance import vlm_image_reliance
    from ecot_jax.inference.policy import load_generator

    world, checkpoint, _ = world_and_checkpoint
    generator, meta = load_generator(checkpoint, dtype="float32")
    source = load_llava(f"{world}/vlm/llava_synthetic.json", f"{world}/vlm/images")
    batcher = meta.token_batcher(generator.tokenizer, 256)
    result = vlm_image_reliance(generator, source, batcher, rows=4, batch_size=2)
    image_rows = sum(example.image_path is not None for example in source.examples)
    assert result["rows"] == min(4, image_rows) >= 2 and result["tokens"] > 10
    assert result["image_reliance"] == pytest.approx(result["accuracy"] - result["accuracy_other_image"])
    assert result["loss_increase"] == pytest.approx(result["loss_other_image"] - result["loss"])
    assert abs(result["loss_increase"]) > 1e-6

    params = jax.tree_util.tree_map(lambda x: x, generator.sampler.params)
    params["projector"] = jax.tree_util.tree_map(lambda x: x * 0, params["projector"])
    generator.sampler.params = params
    blind = vlm_image_reliance(generator, source, batcher, rows=4, batch_size=2)
    assert blind["image_reliance"] == 0.0 and blind["loss_increase"] == 0.0 and blind["tokens"] == result["tokens"]


def test_which_vision_language_rows_the_grounding_check_scores(world_and_checkpoint, tmp_path):
    from ecot_jax.eval.offline.run import EvalSettings, _vlm_source

    world, checkpoint, _ = world_and_checkpoint
    auto = _vlm_source(EvalSettings(checkpoint=str(checkpoint)), world)
    assert auto.json_path == f"{world}/vlm/llava_synthetic.json" and auto.examples
    assert _vlm_source(EvalSettings(checkpoint=str(checkpoint)), str(tmp_path)) is None    # not a synthetic world
    assert _vlm_source(EvalSettings(checkpoint=str(checkpoint), vlm_json=""), world) is None
    assert _vlm_source(EvalSettings(checkpoint=str(checkpoint), vlm_rows=0), world) is None
    with pytest.raises(FileNotFoundError, match="missing.json"):
        _vlm_source(EvalSettings(checkpoint=str(checkpoint), vlm_json=str(tmp_path / "missing.json")), world)

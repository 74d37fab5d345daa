"""Can the `mini` LLM learn to look things up in its context at all? A language stage on scenes
written out as text, as OpenVLA's LLM comes pretrained on text before it sees an image.

    python tools/language_stage_probe.py --init data/probe_world/checkpoints/openvla-mini-KEY-towers-KEY \\
        --tokenizer data/probe_world/tokenizer --out runs/language_stage --steps 1200

Each row is a fresh training scene of the world, asked the questions its vision-language rows ask
(`ecot_jax.synthetic.vlm.scene_questions`: colours, boxes, counts, left or right, the gripper),
with the scene written out where the image's patch tokens would go, right after BOS:

    <s> Scene: the purple ball [140, 104, 157, 121]; the red plate [72, 132, 120, 171]; the robot gripper [162, 101]. In: What colour is the plate? Out: The plate is red.</s>

The objects are listed in the order their boxes' centres meet the patch grid (row, then column),
as the patches are. Only the LLM trains (text only: no patch slots, no towers). It prints the
held-out loss and answer-token accuracy per kind of question (`grounding_by_question.question_kind`)
and writes the init with its LLM replaced, which `train.py --config.init_checkpoint=OUT
--config.tower_pretrain.steps=0` trains on from there (the towers' pretraining is kept from --init).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))  # grounding_by_question, beside it

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads

HELD_OUT_ROWS = 400


def scene_text(boxes: list, gripper_pixel: tuple[int, int] | None, patch: int = 28) -> str:
    """The scene as text: visible objects with their boxes in patch order, then the gripper.

    >>> scene_text([(1, "the red plate", [72, 132, 120, 171]), (2, "the blue ball", [140, 104, 157, 121])], (162, 101))
    'Scene: the blue ball [140, 104, 157, 121]; the red plate [72, 132, 120, 171]; the robot gripper [162, 101].'
    """
    def patch_order(item):
        _, _, (x0, y0, x1, y1) = item
        return ((y0 + y1) // 2) // patch, ((x0 + x1) // 2) // patch

    parts = [f"{phrase} {list(box)}" for _, phrase, box in sorted(boxes, key=patch_order)]
    if gripper_pixel is not None:
        parts.append(f"the robot gripper {list(gripper_pixel)}")
    return "Scene: " + "; ".join(parts) + "."


def scene_rows(count: int, seed: int) -> list[tuple[str, list[tuple[str, str]]]]:
    """`count` (scene text, 1-3 turn conversation) pairs, drawn as `synthetic.vlm.scene_row` draws
    its image rows (the same scenes, gripper poses, camera and questions), without the JPEG."""
    from ecot_jax.sim.cameras import bridge_main_camera
    from ecot_jax.synthetic.vlm import choose_questions, draw_scene, render_truth, scene_questions

    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(count):
        scene, gripper = draw_scene(rng)
        _, boxes, gripper_pixel = render_truth(bridge_main_camera(rng), scene, gripper)
        pairs = choose_questions(rng, scene_questions(rng, scene, boxes, gripper_pixel))
        turns = [turn for question, answer in pairs for turn in (("human", question), ("gpt", answer))]
        rows.append((scene_text(boxes, gripper_pixel), turns))
    return rows


def token_rows(batcher, tokenizer, rows, max_len: int) -> dict[str, np.ndarray]:
    """`{"tokens", "token_mask", "loss_mask"}` [N, max_len]: each conversation as `TokenBatcher.vlm`
    formats it, with its scene's tokens spliced in after BOS (prompt tokens: never a target)."""
    conversations = [turns for _, turns in rows]
    batch = batcher.vlm(conversations)
    scene_ids = tokenizer([text for text, _ in rows], add_special_tokens=False)["input_ids"]
    out = {"tokens": np.full((len(rows), max_len), tokenizer.pad_token_id, np.int32),
           "token_mask": np.zeros((len(rows), max_len), bool), "loss_mask": np.zeros((len(rows), max_len), bool)}
    for r, ids in enumerate(scene_ids):
        n = int(batch.token_mask[r].sum())
        row = np.concatenate([batch.tokens[r, :1], ids, batch.tokens[r, 1:n]])[:max_len]
        targets = np.concatenate([[False], np.zeros(len(ids), bool), batch.loss_mask[r, 1:n]])[:max_len]
        out["tokens"][r, :len(row)], out["token_mask"][r, :len(row)], out["loss_mask"][r, :len(row)] = row, True, targets
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--init", required=True, help="an init checkpoint (e.g. the vision stage's)")
    parser.add_argument("--tokenizer", required=True, help="the world's tokenizer directory")
    parser.add_argument("--out", required=True, help="where the init with the trained LLM goes (must not exist)")
    parser.add_argument("--rows", type=int, default=12_000)
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--learning_rate", type=float, default=2e-3)
    parser.add_argument("--max_len", type=int, default=256, help="tokens per row (the scene text is ~90)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    if Path(args.out).exists():
        parser.error(f"--out {args.out} exists; pick a new directory")
    if args.rows <= HELD_OUT_ROWS:
        parser.error(f"--rows must exceed the {HELD_OUT_ROWS} held-out rows")

    import jax
    import jax.numpy as jnp
    import optax

    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.models.vla import VLA
    from ecot_jax.text.tokenizer import load_tokenizer
    from ecot_jax.training.tower_pretrain import write_checkpoint
    from grounding_by_question import question_kind

    params, meta = load_checkpoint(args.init)
    tokenizer = load_tokenizer(args.tokenizer)
    batcher = meta.token_batcher(tokenizer, args.max_len)
    began = time.perf_counter()
    rows = scene_rows(args.rows, args.seed)
    train_rows, held_rows = rows[:-HELD_OUT_ROWS], rows[-HELD_OUT_ROWS:]
    data = token_rows(batcher, tokenizer, train_rows, args.max_len)
    print(f"{len(rows)} rows in {time.perf_counter() - began:.0f} s; tokens per row (median, max) "
          f"{np.median(data['token_mask'].sum(1)):.0f}, {data['token_mask'].sum(1).max()}; e.g. {rows[0]}", flush=True)
    model = VLA(meta.model.replace(dtype="float32"))

    def text_logits(module, tokens, mask):
        positions = jnp.maximum(jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        hidden, _ = module.llm.hidden_states(module.llm.embed(tokens), positions, mask)
        return module.llm.lm_logits(hidden)

    def loss_and_accuracy(llm, batch):
        logits = model.apply({"params": {**params, "llm": llm}}, batch["tokens"], batch["token_mask"],
                             method=text_logits)[:, :-1]
        targets, weight = batch["tokens"][:, 1:], batch["loss_mask"][:, 1:]
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
        count = jnp.maximum(weight.sum(), 1)
        return (ce * weight).sum() / count, ((logits.argmax(-1) == targets) * weight).sum() / count

    schedule = optax.warmup_cosine_decay_schedule(0.0, args.learning_rate, min(200, args.steps // 10 + 1), args.steps)
    optimizer = optax.adamw(schedule, weight_decay=0.01)
    llm = params["llm"]
    opt_state = optimizer.init(llm)

    @jax.jit
    def step(llm, opt_state, batch):
        (loss, accuracy), grads = jax.value_and_grad(loss_and_accuracy, has_aux=True)(llm, batch)
        updates, opt_state = optimizer.update(grads, opt_state, llm)
        return optax.apply_updates(llm, updates), opt_state, loss, accuracy

    evaluate = jax.jit(loss_and_accuracy)
    held = token_rows(batcher, tokenizer, held_rows, args.max_len)
    rng = np.random.default_rng([args.seed, 7])
    began = time.perf_counter()
    for index in range(args.steps):
        pick = rng.integers(0, len(train_rows), args.batch)
        llm, opt_state, loss, accuracy = step(llm, opt_state, {k: v[pick] for k, v in data.items()})
        if index % 250 == 0 or index == args.steps - 1:
            held_loss, held_accuracy = evaluate(llm, held)
            rate = (index + 1) / (time.perf_counter() - began)
            print(f"step {index + 1}/{args.steps}: loss {float(loss):.3f}, answer accuracy {float(accuracy):.3f}; held out "
                  f"{float(held_loss):.3f}, {float(held_accuracy):.3f}; {rate:.2f} steps/s, "
                  f"ETA {(args.steps - index - 1) / rate / 60:.0f} min", flush=True)
    by_kind: dict[str, list] = {}
    for text, turns in held_rows:
        by_kind.setdefault(question_kind(turns[0][1]), []).append((text, turns[:2]))
    report = {"steps": args.steps, "rows": args.rows, "kinds": {}}
    print(f"{'question':<13} {'turns':>5} {'loss':>6} {'accuracy':>9}   (held out, first turn of each row)")
    for kind, items in sorted(by_kind.items()):
        loss, accuracy = evaluate(llm, token_rows(batcher, tokenizer, items, args.max_len))
        report["kinds"][kind] = {"turns": len(items), "loss": float(loss), "accuracy": float(accuracy)}
        print(f"{kind:<13} {len(items):>5} {float(loss):>6.3f} {float(accuracy):>9.3f}")
    write_checkpoint(args.out, {**params, "llm": jax.device_get(llm)}, meta, args.init,
                     {"language_stage": vars(args), **report}, record="language_stage.json")
    print(f"wrote {args.out}: {args.init} with its LLM trained on the scenes as text; train on with "
          f"--config.init_checkpoint={args.out} --config.tower_pretrain.steps=0")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

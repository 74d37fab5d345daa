"""The language stage: the LLM trained, on text alone, to answer the world's vision-language
questions about scenes written out as text, as OpenVLA's LLM has read text long before it sees an
image.

Each row is a fresh training scene of the world, asked the questions its vision-language rows ask
(`synthetic.vlm.scene_questions`: colours, boxes, counts, left or right, the gripper), with the
scene written out where the image's patch tokens go, right after BOS:

    <s> Scene: the purple ball [140, 104, 157, 121]; the red plate [72, 132, 120, 171]; the robot gripper [162, 101]. In: What colour is the plate? Out: The plate is red.</s>

The objects are listed in the order their boxes' centres meet the patch grid (row, then column),
as the patches are. Only the LLM trains. With the word align stage after it
(`training.word_align`), the lookup the LLM learns here ("the plate" in the question meets `plate`
in the scene) is what lets it read objects off image tokens (docs/results.md, "The mini-OpenVLA
base"). A config with `config.language_stage.steps > 0` runs it at start (`ensure_language_stage`),
cached under `DATA_ROOT/checkpoints/`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ecot_jax.training.stage_cache import StageStopped, cached_stage, config_tokenizer

VERSION = 1                     # bump when the rows or the objective change (new cache keys)
HELD_OUT_ROWS = 400
EVAL_CHUNK = 64                 # rows per held-out evaluation call


@dataclasses.dataclass(frozen=True)
class LanguageSettings:
    """What the stage does; everything here goes into the cache key."""

    steps: int = 1200
    rows: int = 12_000          # scenes drawn once (the last HELD_OUT_ROWS held out), sampled with replacement
    batch: int = 32
    learning_rate: float = 2e-3
    max_len: int = 256          # tokens per row (the scene text is ~90)
    seed: int = 1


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
    batch = batcher.vlm([turns for _, turns in rows])
    scene_ids = tokenizer([text for text, _ in rows], add_special_tokens=False)["input_ids"]
    return splice_after_bos(batch, scene_ids, max_len, tokenizer.pad_token_id)


def splice_after_bos(batch, prefix_ids, max_len: int, pad_id: int) -> dict[str, np.ndarray]:
    """A `TokenBatch`'s rows with `prefix_ids[r]` inserted right after BOS, never a target, each row
    cut at `max_len`: `{"tokens", "token_mask", "loss_mask"}` [N, max_len].

    >>> from ecot_jax.text.batches import TokenBatch
    >>> batch = TokenBatch(np.array([[1, 7, 8, 0]]), np.array([[1, 1, 1, 0]], bool),
    ...                    np.array([[0, 0, 1, 0]], bool), np.zeros((1, 4), np.int8))
    >>> out = splice_after_bos(batch, [[5, 6]], max_len=6, pad_id=0)
    >>> out["tokens"].tolist(), out["loss_mask"].astype(int).tolist()
    ([[1, 5, 6, 7, 8, 0]], [[0, 0, 0, 0, 1, 0]])
    """
    count = len(prefix_ids)
    out = {"tokens": np.full((count, max_len), pad_id, np.int32),
           "token_mask": np.zeros((count, max_len), bool), "loss_mask": np.zeros((count, max_len), bool)}
    for r, ids in enumerate(prefix_ids):
        n = int(batch.token_mask[r].sum())
        row = np.concatenate([batch.tokens[r, :1], ids, batch.tokens[r, 1:n]])[:max_len]
        targets = np.concatenate([[False], np.zeros(len(ids), bool), batch.loss_mask[r, 1:n]])[:max_len]
        out["tokens"][r, :len(row)], out["token_mask"][r, :len(row)], out["loss_mask"][r, :len(row)] = row, True, targets
    return out


def train_language_stage(params: dict, meta, tokenizer, settings: LanguageSettings, log=print,
                         should_stop=lambda: False) -> tuple[dict, dict]:
    """`(params with the LLM trained, report)`; everything else in `params` is returned as is.
    `report`: the held-out loss and answer-token accuracy per kind of question
    (`synthetic.vlm.question_kind`, the first turn of each held-out row). Raises `StageStopped` at
    the first step after `should_stop()` turns true."""
    import jax
    import jax.numpy as jnp
    import optax

    from ecot_jax.models.vla import VLA
    from ecot_jax.synthetic.vlm import question_kind

    if settings.rows <= HELD_OUT_ROWS:
        raise ValueError(f"language stage: rows={settings.rows} must exceed the {HELD_OUT_ROWS} held-out rows")
    batcher = meta.token_batcher(tokenizer, settings.max_len)
    began = time.perf_counter()
    rows = scene_rows(settings.rows, settings.seed)
    train_rows, held_rows = rows[:-HELD_OUT_ROWS], rows[-HELD_OUT_ROWS:]
    data = token_rows(batcher, tokenizer, train_rows, settings.max_len)
    log(f"language stage: {len(rows)} rows in {time.perf_counter() - began:.0f} s; tokens per row (median, max) "
        f"{np.median(data['token_mask'].sum(1)):.0f}, {data['token_mask'].sum(1).max()}; e.g. {rows[0]}")
    model = VLA(meta.model.replace(dtype="float32"))

    def text_logits(module, tokens, mask):
        positions = jnp.maximum(jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        hidden, _ = module.llm.hidden_states(module.llm.embed(tokens), positions, mask)
        return module.llm.lm_logits(hidden)

    def sums(llm, batch):
        """(summed cross-entropy, right answer tokens, answer tokens) over the batch's targets."""
        logits = model.apply({"params": {**params, "llm": llm}}, batch["tokens"], batch["token_mask"],
                             method=text_logits)[:, :-1]
        targets, weight = batch["tokens"][:, 1:], batch["loss_mask"][:, 1:]
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
        return (ce * weight).sum(), ((logits.argmax(-1) == targets) * weight).sum(), weight.sum()

    def loss_and_accuracy(llm, batch):
        ce, hits, count = sums(llm, batch)
        count = jnp.maximum(count, 1)
        return ce / count, hits / count

    sums_of_chunk = jax.jit(sums)

    def evaluate(llm, rows: dict[str, np.ndarray]) -> tuple[float, float]:
        """Held-out loss and accuracy per answer token, in chunks of EVAL_CHUNK rows (the last one
        padded with copies of its first row that have no target), so any number of rows runs one
        compiled program."""
        total = np.zeros(3)
        for start in range(0, len(rows["tokens"]), EVAL_CHUNK):
            chunk = {k: v[start:start + EVAL_CHUNK] for k, v in rows.items()}
            pad = EVAL_CHUNK - len(chunk["tokens"])
            chunk = {k: np.concatenate([v, np.repeat(v[:1] if k != "loss_mask" else np.zeros_like(v[:1]), pad, 0)])
                     for k, v in chunk.items()}
            total += np.array([float(x) for x in sums_of_chunk(llm, chunk)])
        return total[0] / max(total[2], 1), total[1] / max(total[2], 1)

    schedule = optax.warmup_cosine_decay_schedule(0.0, settings.learning_rate, min(200, settings.steps // 10 + 1),
                                                  settings.steps)
    optimizer = optax.adamw(schedule, weight_decay=0.01)
    llm = params["llm"]
    opt_state = optimizer.init(llm)

    @jax.jit
    def step(llm, opt_state, batch):
        (loss, accuracy), grads = jax.value_and_grad(loss_and_accuracy, has_aux=True)(llm, batch)
        updates, opt_state = optimizer.update(grads, opt_state, llm)
        return optax.apply_updates(llm, updates), opt_state, loss, accuracy

    held = token_rows(batcher, tokenizer, held_rows, settings.max_len)
    rng = np.random.default_rng([settings.seed, 7])
    began = time.perf_counter()
    for index in range(settings.steps):
        if should_stop():
            raise StageStopped(f"language stage stopped at step {index} of {settings.steps}")
        pick = rng.integers(0, len(train_rows), settings.batch)
        llm, opt_state, loss, accuracy = step(llm, opt_state, {k: v[pick] for k, v in data.items()})
        if index % 250 == 0 or index == settings.steps - 1:
            held_loss, held_accuracy = evaluate(llm, held)
            rate = (index + 1) / (time.perf_counter() - began)
            log(f"language stage step {index + 1}/{settings.steps}: loss {float(loss):.3f}, answer accuracy "
                f"{float(accuracy):.3f}; held out {float(held_loss):.3f}, {float(held_accuracy):.3f}; "
                f"{rate:.2f} steps/s, ETA {(settings.steps - index - 1) / rate / 60:.0f} min")
    by_kind: dict[str, list] = {}
    for text, turns in held_rows:
        by_kind.setdefault(question_kind(turns[0][1]), []).append((text, turns[:2]))
    report = {"steps": settings.steps, "rows": settings.rows, "kinds": {}}
    lines = [f"{'question':<13} {'turns':>5} {'loss':>6} {'accuracy':>9}   (held out, first turn of each row)"]
    for kind, items in sorted(by_kind.items()):
        loss, accuracy = evaluate(llm, token_rows(batcher, tokenizer, items, settings.max_len))
        report["kinds"][kind] = {"turns": len(items), "loss": float(loss), "accuracy": float(accuracy)}
        lines.append(f"{kind:<13} {len(items):>5} {float(loss):>6.3f} {float(accuracy):>9.3f}")
    log("\n".join(lines))
    return {**params, "llm": jax.device_get(llm)}, report


def ensure_language_stage(config, should_stop=lambda: False):
    """`config` itself when `config.language_stage.steps` is 0; else a copy whose init_checkpoint is
    the init with its LLM through the language stage (made now if it is not cached), on the world's
    tokenizer (`config.tokenizer`)."""
    def make(params, meta, settings):
        return train_language_stage(params, meta, config_tokenizer(config, "language_stage"), settings, should_stop=should_stop)

    return cached_stage(config, "language_stage", "language", LanguageSettings, VERSION, make,
                        what="its LLM through the language stage (the scenes as text), ecot_jax.training.language_stage")

"""Does a policy look at its image? Teacher-forced token accuracy with each frame's own image
against the same rows shown another episode's image.

A VLA trained from scratch can reach a low loss while ignoring the image: actions and most of a
chain are predictable from the instruction and the text already written (the marginal of a
phase, the usual box of an object). Generation metrics alone do not show this; this probe
does. For every frame the training row (prompt, ground-truth chain, action tokens) is scored
twice, once with its image and once with the image of a frame `len(frames) // 2` places away
(another episode when frames come episode by episode). `image_reliance[kind]` is the drop in
accuracy for that token kind: about 0 for a model that does not use the image, large for one
whose boxes, gripper points or actions come from what it sees. Accuracy counts every token of a
kind, and most tokens of a box or a gripper point (brackets, commas, a hundreds digit) follow
from the text; `loss_increase[kind]` (nats per token: cross-entropy with the other image minus
with its own) also moves when the image only sharpens the model's belief, so it shows the first
signs of grounding before any argmax changes.

The same comparison on vision-language rows (`vlm_image_reliance`: LLaVA conversations scored on
their answer tokens) asks whether the model reads its image at all: a colour or a box is in the
image only, so a model that grounds what it sees answers them worse with another row's image.

>>> reliance = {"ACTION": 0.31, "GRIPPER_POSITION": 0.0}
>>> sorted(k for k, v in reliance.items() if v > 0.05)
['ACTION']
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ecot_jax.text.kinds import TokenKind


def teacher_forced_hits(text_logits, params, batch, images: np.ndarray) -> dict[str, tuple[int, int, float]]:
    """`{kind name: (correct, scored, summed cross-entropy)}` of greedy next-token predictions at
    the supervised slots of `batch` (a `TokenBatch`) with `images` uint8[B, H, W, 3];
    `text_logits(params, tokens, images, token_mask) -> f32[B, T, V]` (`jitted_text_logits`)."""
    from ecot_jax.training.loss import shifted_targets

    logits = text_logits(params, batch.tokens, images, batch.token_mask)
    targets = shifted_targets(logits, batch.tokens, batch.loss_mask)
    correct, scored, ce = np.asarray(targets.correct), np.asarray(targets.mask), np.asarray(targets.ce, np.float64)
    kinds = batch.kinds[:, 1:]
    hits = {}
    for kind in np.unique(kinds[scored]):
        where = scored & (kinds == kind)
        hits[TokenKind(int(kind)).name] = (int(correct[where].sum()), int(where.sum()), float(ce[where].sum()))
    return hits


def jitted_text_logits(model):
    """`model`'s teacher-forced text logits as one compiled function of (params, tokens, images,
    token_mask), every row with its image."""
    import jax
    import jax.numpy as jnp

    from ecot_jax.models.vla import VLA

    def text_logits(params, tokens, images, token_mask):
        return model.apply({"params": params}, tokens, images, jnp.ones((images.shape[0],), bool), token_mask,
                           method=VLA.text_logits)

    return jax.jit(text_logits)


METRICS = ("accuracy", "accuracy_other_image", "image_reliance", "loss", "loss_other_image", "loss_increase")


def own_and_other_image(generator, batches, images: np.ndarray) -> dict[str, dict[str, float]]:
    """`{metric: {kind: value}}` (`METRICS`, and "tokens": the scored tokens per kind) of
    teacher-forced next-token predictions over `batches` (`TokenBatch`es, consecutive rows of
    `images` uint8[N, H, W, 3]), each row scored with its own image and with the image `N // 2`
    rows away."""
    text_logits, params = jitted_text_logits(generator.sampler.model), generator.sampler.params
    others = np.roll(images, len(images) // 2, axis=0)
    totals: dict[str, dict[str, list[float]]] = {"own": {}, "other": {}}
    start = 0
    for batch in batches:
        rows = batch.tokens.shape[0]
        for name, pictures in (("own", images), ("other", others)):
            for kind, counts in teacher_forced_hits(text_logits, params, batch, pictures[start:start + rows]).items():
                total = totals[name].setdefault(kind, [0, 0, 0.0])
                for i, count in enumerate(counts):
                    total[i] += count
        start += rows
    result = {metric: {} for metric in (*METRICS, "tokens")}
    for kind, (correct, scored, ce) in totals["own"].items():
        result["tokens"][kind] = scored
        other_correct, other_scored, other_ce = totals["other"][kind]
        result["accuracy"][kind] = correct / scored
        result["accuracy_other_image"][kind] = other_correct / other_scored
        result["image_reliance"][kind] = correct / scored - other_correct / other_scored
        result["loss"][kind] = ce / scored
        result["loss_other_image"][kind] = other_ce / other_scored
        result["loss_increase"][kind] = other_ce / other_scored - ce / scored
    return result


def image_reliance(generator, frames: Sequence, batcher, *, batch_size: int = 8) -> dict:
    """Teacher-forced accuracy per token kind with own and with other frames' images.

    `generator`: a `ChainGenerator` (its sampler's model and params); `frames`: `EvalFrame`s
    (model_image, instruction, chain, normalized_action); `batcher`: the checkpoint's
    `TokenBatcher` at the training row length (`CheckpointMeta.token_batcher`; longer chains lose
    tags from the end, as in training). Returns `{"frames", "accuracy": {kind: acc},
    "accuracy_other_image": {kind: acc}, "image_reliance": {kind: acc - acc_other}, "loss": {kind:
    nats/token}, "loss_other_image", "loss_increase": {kind: loss_other - loss}}`; empty dicts for
    fewer than two frames.
    """
    frames = list(frames)
    if len(frames) < 2:
        return {"frames": len(frames), **{metric: {} for metric in METRICS}}

    def batches():
        for start in range(0, len(frames), batch_size):
            chunk = frames[start:start + batch_size]
            action_ids = np.stack([batcher.action_tokenizer.encode(f.normalized_action) for f in chunk])
            yield batcher.robot([f.instruction for f in chunk], [f.chain or "" for f in chunk], action_ids)

    result = own_and_other_image(generator, batches(), np.stack([f.model_image for f in frames]))
    return {"frames": len(frames), **{metric: result[metric] for metric in METRICS}}


def read_vlm_images(source, wanted: Sequence[int], image_size: int) -> dict[int, np.ndarray]:
    """`{row index: uint8[S, S, 3]}` for the rows `wanted` of `source` (a `data.vlm.VLMSource`), read
    and resized as training reads them; a row whose image cannot be read is an error naming it."""
    images, wanted_set = {}, set(wanted)
    # In file order, read as training reads them (a file that fails to decode is skipped there too).
    for element in source.dataset(seed=0, train=False, image_size=image_size).as_numpy_iterator():
        if int(element["index"]) in wanted_set:
            images[int(element["index"])] = element["image"]
            if len(images) == len(wanted_set):
                break
    missing = [source.examples[i].image_path for i in wanted if i not in images]
    if missing:
        raise ValueError(f"{source.json_path}: the images of {len(missing)} rows could not be read, e.g. {missing[0]}")
    return images


def vlm_image_reliance(generator, source, batcher, *, rows: int = 64, batch_size: int = 8) -> dict:
    """Teacher-forced accuracy and loss of the answer tokens of `source`'s first `rows` image rows
    (a `data.vlm.VLMSource`; images read as training reads them), with each row's own image and
    with the image of the row `rows // 2` places away.

    Returns `{"rows", "tokens", "accuracy", "accuracy_other_image", "image_reliance", "loss",
    "loss_other_image", "loss_increase"}` over the VLM_ANSWER tokens (nats per token); `{"rows": n}`
    alone for fewer than two image rows.
    """
    wanted = [i for i, example in enumerate(source.examples) if example.image_path][:rows]
    if len(wanted) < 2:
        return {"rows": len(wanted)}
    images = read_vlm_images(source, wanted, generator.image_size)
    batches = (batcher.vlm([list(source.examples[i].turns) for i in wanted[start:start + batch_size]])
               for start in range(0, len(wanted), batch_size))
    result = own_and_other_image(generator, batches, np.stack([images[i] for i in wanted]))
    if "VLM_ANSWER" not in result["tokens"]:
        return {"rows": len(wanted), "tokens": 0}
    return {"rows": len(wanted), "tokens": result["tokens"]["VLM_ANSWER"],
            **{metric: result[metric]["VLM_ANSWER"] for metric in METRICS}}


def action_token_probabilities(generator, batcher, instructions: Sequence[str], chains: Sequence[str],
                               normalized_actions: np.ndarray, images: np.ndarray, *,
                               batch_size: int = 16) -> np.ndarray:
    """f64[N, D, n_bins]: teacher-forced, each action token's distribution over the action ids
    (`generator.action_tokenizer.first_id` .. `last_id`, renormalised over them), for rows of
    `instructions`, `chains` ("" for a checkpoint without reasoning), the true
    `normalized_actions: f[N, D]` (the tokens before each one) and `images: uint8[N, S, S, 3]`;
    `batcher` as for `image_reliance`. A row whose action tokens do not fit is an error."""
    tokens = generator.action_tokenizer
    text_logits, params = jitted_text_logits(generator.sampler.model), generator.sampler.params
    action_ids = tokens.encode(np.asarray(normalized_actions))
    out = []
    for start in range(0, len(instructions), batch_size):
        stop = min(start + batch_size, len(instructions))
        batch = batcher.robot(list(instructions[start:stop]), list(chains[start:stop]), action_ids[start:stop])
        # float64: a sharp model's unlikely bins would underflow to 0 in float32
        logits = np.asarray(text_logits(params, batch.tokens, images[start:stop], batch.token_mask), np.float64)
        # logits[:, t] predict token t + 1 (as `training.loss.shifted_targets` scores them)
        slots = (np.asarray(batch.kinds)[:, 1:] == TokenKind.ACTION) & np.asarray(batch.loss_mask, bool)[:, 1:]
        for row in range(stop - start):
            where = np.flatnonzero(slots[row])
            if len(where) != action_ids.shape[1]:
                raise ValueError(f"row {start + row}: {len(where)} action tokens scored, expected "
                                 f"{action_ids.shape[1]} (a chain too long for the batcher's rows?)")
            picked = logits[row, where, tokens.first_id:tokens.last_id + 1]
            picked = np.exp(picked - picked.max(axis=-1, keepdims=True))
            out.append(picked / picked.sum(axis=-1, keepdims=True))
    return np.stack(out)

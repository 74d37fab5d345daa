"""The word align stage: the projector alone (towers and LLM frozen) trained so that each patch's
token is the LLM's own input embedding of the words that name what covers it, as OpenVLA's
projector is first aligned to its LLM (Prismatic's align stage) on image-text pairs.

On the vision stage's renders (`training.tower_targets.render_frames`) each patch's target is

    mean over the patch's occupied 7-px cells of (E[colour word] + E[kind word]) / 2

(`E`: the LLM's input embeddings; the gripper's cells give E["gripper"], a patch with nothing on it
E["table"]). So a patch the purple ball covers enters the LLM as half "purple", half "ball", and
after the language stage (`training.language_stage`), whose LLM has learned to find "the ball" in a
scene written as text, the question's `ball` meets an image token it already knows. With
`where_weight > 0` a linear head must also read off each projected token where its patch is and
where the gripper is from it (the vision stage's "where" targets), so the tokens keep what a policy
needs to move the gripper. With `gripper_state` the gripper's cells are half `gripper`, half
`open` or `close`, and the head also reads off the gripper's own tokens whether it holds an object
and how open it is: a one-frame policy tells descending to an object from lifting it only by that.
A config with `config.word_align.steps > 0` runs it at start (`ensure_word_align`), cached under
`DATA_ROOT/checkpoints/`.

Measured on the probe world (docs/results.md, "The mini-OpenVLA base"): after both stages and 500
steps on image rows the model reads the plate's colour off its image (+0.37 nats per answer token
against another scene's image); with either stage alone it reads no object.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ecot_jax.training.stage_cache import StageStopped, cached_stage, config_tokenizer

VERSION = 2                     # bump when the renders, targets or the objective change (new cache keys)


@dataclasses.dataclass(frozen=True)
class AlignSettings:
    """What the stage does; everything here goes into the cache key."""

    steps: int = 1500           # 0: the (fresh) projector untrained, a control for the alignment
    frames: int = 3000          # rendered once (plus a tenth held out), sampled with replacement
    batch: int = 32
    learning_rate: float = 1e-3
    seed: int = 3
    where_weight: float = 1.0   # 0: words only
    fresh_projector: bool = True
    # The gripper's state in the tokens: its cells' words become half "gripper", half "open" (open
    # and empty) or "close", and the `where` head also reads off the gripper's own tokens whether
    # it holds an object and its opening (in quarters).
    gripper_state: bool = False
    # The `where` head's gripper offsets in steps of this many pixels (0: whole patches), as the
    # vision stage's `offset_unit` (keep the two the same).
    offset_unit: int = 0


BACKGROUND_WORD = "table"
GRIPPER_STATE_WORDS = ("open", "close")
OPEN_AT = 0.9                   # an empty gripper at least this open is "open" (the expert approaches fully open)


def word_ids(tokenizer, words) -> np.ndarray:
    """int32[len(words)]: each word's one token id (with the leading-space marker, as in a sentence).
    Raises ValueError naming a word the tokenizer splits: it has no single embedding to aim at."""
    ids = []
    for word in words:
        pieces = tokenizer(" " + word, add_special_tokens=False)["input_ids"]
        if len(pieces) != 1:
            raise ValueError(f"word {word!r} is {len(pieces)} tokens in this tokenizer "
                             f"({tokenizer.convert_ids_to_tokens(pieces)}); the align stage needs one token per word")
        ids.append(pieces[0])
    return np.asarray(ids, np.int32)


def patch_word_weights(colour_cells: np.ndarray, kind_cells: np.ndarray, colour_words: np.ndarray,
                       kind_words: np.ndarray, background_word: int, vocab: int) -> np.ndarray:
    """Cell classes int[N, P, C] (`tower_targets.patch_cells`, class 0 = nothing) -> f32[N, P, vocab]:
    each patch's target as weights over the vocabulary (target embedding = weights @ E). Each
    occupied cell gives half its weight to its colour word and half to its kind word; a patch with
    no occupied cell is all `background_word`.

    >>> colour = np.array([[[2, 0]]]); kind = np.array([[[3, 0]]])   # one patch, two cells, one occupied
    >>> w = patch_word_weights(colour, kind, np.arange(8), np.arange(10, 16), background_word=20, vocab=21)
    >>> w[0, 0, [2, 13, 20]].tolist()
    [0.5, 0.5, 0.0]
    """
    occupied = (colour_cells > 0) | (kind_cells > 0)                        # [N, P, C]
    weights = np.zeros(colour_cells.shape[:2] + (vocab,), np.float32)
    count = np.maximum(occupied.sum(-1, keepdims=True), 1)                   # [N, P, 1]
    n, p = np.indices(colour_cells.shape[:2])
    for cell in range(colour_cells.shape[-1]):
        share = (occupied[..., cell] / count[..., 0] / 2).astype(np.float32)
        np.add.at(weights, (n, p, colour_words[colour_cells[..., cell]]), share)
        np.add.at(weights, (n, p, kind_words[kind_cells[..., cell]]), share)
    empty = ~occupied.any(-1)
    weights[empty] = 0.0
    weights[empty, background_word] = 1.0
    return weights


def majority(classes: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """int[..., C] cell classes and bool[..., C] -> int[...]: the most common class among the masked
    cells (ties to the lower class; 0 where none is masked).

    >>> majority(np.array([[3, 5, 5, 2]]), np.array([[True, True, True, False]])).tolist()
    [5]
    """
    one_hot = (classes[..., None] == np.arange(int(classes.max()) + 1)) & mask[..., None]
    counts = one_hot.sum(-2)
    counts[..., 0] = 0
    return np.where(counts.max(-1) > 0, counts.argmax(-1), 0)


def gripper_state_classes(colours: np.ndarray, openings: np.ndarray, holding: np.ndarray) -> np.ndarray:
    """Cell colour classes uint8[N, G, G] -> the same with the gripper's cells given its state's
    class: `len(COLOUR_CLASSES)` ("open": at least OPEN_AT open and empty) or one more ("close").

    >>> from ecot_jax.training.tower_targets import COLOUR_CLASSES
    >>> cells = np.array([[[1, 3]], [[1, 0]], [[1, 1]]], np.uint8)          # class 1: the gripper
    >>> out = gripper_state_classes(cells, np.array([1.0, 0.5, 1.0]), np.array([False, False, True]))
    >>> len(COLOUR_CLASSES), out.tolist()   # frame 0 open, 1 half closed, 2 holding; other cells kept
    (8, [[[8, 3]], [[9, 0]], [[9, 9]]])
    """
    from ecot_jax.training.tower_targets import COLOUR_CLASSES, colour_class

    is_open = (np.asarray(openings) >= OPEN_AT) & ~np.asarray(holding, bool)
    state = np.where(is_open, len(COLOUR_CLASSES), len(COLOUR_CLASSES) + 1)[:, None, None]
    return np.where(colours == colour_class("gripper"), state, colours).astype(np.uint8)


def fresh_projector(model_config, features: np.ndarray, seed: int) -> dict:
    """A new projector for `features` f32[B, P, Dv]: Flax's init with its first layer divided by the
    features' rms (the towers' tokens are ~100 in norm) and its last by sqrt(width), so its tokens
    start near the embeddings' unit norm. From the init's own projector (tokens 43x the embeddings'
    norm) Adam did not reach the words in 1,500 steps: held-out colour-word accuracy 0.16 against
    0.93 from this one (3,000 frames, the probe world, words only)."""
    import jax

    from ecot_jax.models.projector import Projector

    projector = Projector(model_config.llm.width, fused=len(model_config.towers) == 2)
    fresh = jax.device_get(projector.init(jax.random.PRNGKey(seed), features)["params"])
    last = sorted(fresh)[-1]
    fresh["fc1"]["kernel"] = fresh["fc1"]["kernel"] / float(np.sqrt(np.mean(features ** 2)))
    fresh[last]["kernel"] = fresh[last]["kernel"] / float(np.sqrt(fresh[last]["kernel"].shape[0]))
    return fresh


def align_projector(params: dict, meta, tokenizer, settings: AlignSettings, log=print,
                    should_stop=lambda: False) -> tuple[dict, dict]:
    """`(params with the projector aligned, report)`; everything else in `params` is returned as is.
    `report`: "before" and "after" held out (`held_out_report` below). Raises `StageStopped` at the
    first step after `should_stop()` turns true."""
    import jax
    import jax.numpy as jnp
    import optax

    from ecot_jax.models.vla import VLA
    from ecot_jax.training.tower_pretrain import tower_tokens
    from ecot_jax.training.tower_targets import (CELL_PIXELS, COLOUR_CLASSES, KIND_CLASSES, OPENING_BINS,
                                                 gripper_offsets, gripper_state_targets, offset_classes, patch_cells,
                                                 render_frames)

    cfg = meta.model.replace(dtype="float32")
    tower = cfg.dino or cfg.siglip
    size, per_side = tower.image_size, tower.image_size // tower.patch_size
    # Class 0 ("none") maps to the background word; the cells it marks carry no weight anyway.
    state_words = list(GRIPPER_STATE_WORDS) if settings.gripper_state else []
    colour_words = word_ids(tokenizer, [BACKGROUND_WORD, "gripper"] + list(COLOUR_CLASSES[2:]) + state_words)
    kind_words = word_ids(tokenizer, [BACKGROUND_WORD, "gripper"] + list(KIND_CLASSES[2:]))
    background = int(word_ids(tokenizer, [BACKGROUND_WORD])[0])

    held_out = max(min(256, settings.frames), settings.frames // 10)
    began = time.perf_counter()
    renders = render_frames(settings.frames + held_out, settings.seed, size, size // CELL_PIXELS)
    images, colours, kinds, tool_points = renders.images, renders.colours, renders.kinds, renders.tool_points
    if settings.gripper_state:
        colours = gripper_state_classes(colours, renders.openings, renders.holding)
    colours, kinds = patch_cells(colours, per_side), patch_cells(kinds, per_side)
    # Where each patch is and where the gripper is from it, as the vision stage's head reads them
    # off the towers' tokens (`where` below keeps them readable off the projected tokens too).
    where = [np.broadcast_to(np.indices((per_side, per_side)).reshape(2, -1).T[None], (len(images), per_side ** 2, 2)),
             gripper_offsets(tool_points, tower.patch_size, per_side, settings.offset_unit)]
    reach = offset_classes(tower.patch_size, per_side, settings.offset_unit)
    where_classes = (per_side, per_side, reach, reach)                           # row, column, offset u, offset v
    if settings.gripper_state:
        # Read off the gripper's own patches only (-1 elsewhere: no loss): the projector maps each
        # patch on its own, so a patch away from the gripper cannot know what it holds.
        on_gripper = (kinds == KIND_CLASSES.index("gripper")).any(-1)[..., None]   # [N, P, 1]
        state = np.broadcast_to(gripper_state_targets(renders.openings, renders.holding)[:, None],
                                (len(images), per_side ** 2, 2))
        where.append(np.where(on_gripper, state, -1))
        where_classes += (2, OPENING_BINS)                                       # holding, opening quarter
    where = np.concatenate(where, -1).astype(np.int32)                           # [N, P, len(where_classes)]
    model = VLA(cfg)
    features = jax.jit(lambda p, x: model.apply({"params": p}, x, method=tower_tokens))
    tokens_in = np.concatenate([np.asarray(features(params, images[i:i + 64])) for i in range(0, len(images), 64)])
    embeddings = np.asarray(params["llm"]["embed_tokens"]["embedding"], np.float32)   # [V, D]
    vocab = embeddings.shape[0]
    log(f"word align: {len(images)} frames rendered and through the towers in {time.perf_counter() - began:.0f} s; "
        f"embedding norm (median) {np.median(np.linalg.norm(embeddings, axis=1)):.2f}")

    def targets_of(index):
        return patch_word_weights(colours[index], kinds[index], colour_words, kind_words, background, vocab) @ embeddings

    project = lambda projector, x: model.apply({"params": {**params, "projector": projector}}, x,  # noqa: E731
                                               method=lambda m, f: m.projector(f))
    scale = float(np.mean(np.sum(embeddings ** 2, -1)))

    bounds = np.cumsum((0,) + where_classes)

    def where_logits(train, tokens):
        out = tokens @ train["where"]["kernel"] + train["where"]["bias"]
        return [out[..., bounds[i]:bounds[i + 1]] for i in range(len(where_classes))]

    def losses(train, x, target, where_target):
        tokens = project(train["projector"], x)
        word = jnp.mean(jnp.sum((tokens - target) ** 2, -1)) / scale
        ce = optax.softmax_cross_entropy_with_integer_labels

        def mean_ce(logits, labels):          # over the patches with a label (>= 0)
            known = labels >= 0
            return jnp.sum(ce(logits, jnp.maximum(labels, 0)) * known) / jnp.maximum(jnp.sum(known), 1)

        place = sum(mean_ce(logits, where_target[..., i]) for i, logits in enumerate(where_logits(train, tokens)))
        return word, place / len(where_classes)

    def loss_fn(train, x, target, where_target):
        word, place = losses(train, x, target, where_target)
        return word + settings.where_weight * place

    warmup = min(100, settings.steps // 10 + 1)
    schedule = optax.warmup_cosine_decay_schedule(0.0, settings.learning_rate, warmup, max(settings.steps, warmup + 1))
    optimizer = optax.adamw(schedule, weight_decay=1e-4)
    width = cfg.llm.width
    train = {"projector": fresh_projector(cfg, tokens_in[:64], settings.seed) if settings.fresh_projector else params["projector"],
             "where": {"kernel": np.random.default_rng(settings.seed).normal(0, width ** -0.5, (width, int(bounds[-1])))
                       .astype(np.float32), "bias": np.zeros(int(bounds[-1]), np.float32)}}
    opt_state = optimizer.init(train)

    @jax.jit
    def step(train, opt_state, x, target, where_target):
        loss, grads = jax.value_and_grad(loss_fn)(train, x, target, where_target)
        updates, opt_state = optimizer.update(grads, opt_state, train)
        return optax.apply_updates(train, updates), opt_state, loss

    held = np.arange(settings.frames, settings.frames + held_out)

    def held_out_report(train) -> dict:
        """Held out: the losses, the share of object patches whose nearest colour and kind words are
        right, and how often row, column and the gripper's offset (both axes) read right."""
        tokens = jax.jit(project)(train["projector"], tokens_in[held])             # [H, P, D]
        out = np.asarray(tokens)
        colour_scores = out @ embeddings[colour_words[2:len(COLOUR_CLASSES)]].T   # object colours only
        kind_scores = out @ embeddings[kind_words[2:]].T
        occupied = (colours[held] > 1) & (kinds[held] > 1)                        # object cells, not the gripper
        has_object = occupied.any(-1)                                              # [H, P]
        colour_major, kind_major = majority(colours[held], occupied), majority(kinds[held], occupied)
        word, place = losses(train, tokens_in[held], targets_of(held), where[held])
        guess = np.stack([np.asarray(logits.argmax(-1)) for logits in where_logits(train, tokens)], -1)
        right = guess == where[held]
        return {"word_loss": float(word), "where_loss": float(place), "object_patches": int(has_object.sum()),
                "colour_word_accuracy": float((colour_scores.argmax(-1) + 2 == colour_major)[has_object].mean()),
                "kind_word_accuracy": float((kind_scores.argmax(-1) + 2 == kind_major)[has_object].mean()),
                "row": float(right[..., 0].mean()), "column": float(right[..., 1].mean()),
                "gripper_offset": float((right[..., 2] & right[..., 3]).mean()),
                **({"holding": float(right[..., 4][where[held][..., 4] >= 0].mean()),
                    "opening_quarter": float(right[..., 5][where[held][..., 5] >= 0].mean()),
                    "holding_share": float(where[held][..., 4][where[held][..., 4] >= 0].mean())}
                   if settings.gripper_state else {})}

    before = held_out_report(train)
    log(f"word align, before: {before}")
    rng = np.random.default_rng([settings.seed, 5])
    began = time.perf_counter()
    for index in range(settings.steps):
        if should_stop():
            raise StageStopped(f"word align stage stopped at step {index} of {settings.steps}")
        pick = rng.integers(0, settings.frames, settings.batch)
        train, opt_state, loss = step(train, opt_state, tokens_in[pick], targets_of(pick), where[pick])
        if index % 250 == 0 or index == settings.steps - 1:
            rate = (index + 1) / (time.perf_counter() - began)
            log(f"word align step {index + 1}/{settings.steps}: loss {float(loss):.4f}; {rate:.1f} steps/s, "
                f"ETA {(settings.steps - index - 1) / rate / 60:.1f} min")
    after = held_out_report(train)
    log(f"word align, after: {after}")
    return {**params, "projector": jax.device_get(train["projector"])}, {"before": before, "after": after}


def ensure_word_align(config, should_stop=lambda: False):
    """`config` itself when `config.word_align.steps` is 0; else a copy whose init_checkpoint is the
    init with its projector aligned (made now if it is not cached) to the words of the world's
    tokenizer (`config.tokenizer`)."""
    def make(params, meta, settings):
        return align_projector(params, meta, config_tokenizer(config, "word_align"), settings, should_stop=should_stop)

    return cached_stage(config, "word_align", "words", AlignSettings, VERSION, make,
                        what="its projector aligned to the LLM's words, ecot_jax.training.word_align")

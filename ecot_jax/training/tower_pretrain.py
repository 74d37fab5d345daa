"""The vision stage: pretrain the vision towers on the world's own renders, as OpenVLA's towers
come pretrained (DINOv2, SigLIP) before any robot data.

No pretrained towers exist at the `mini` size, and trained from their random init by the action
loss alone the towers throw away where things are (docs/results.md, "The mini-OpenVLA base"). So
the base's towers are first taught to see this world: a dense, per-patch objective on rendered
training scenes (`training.tower_targets`). A linear head on each patch's two tower tokens
(DINOv2's and SigLIP's channels, as the projector sees them) names what covers each 7-px cell of
the patch (its colour, or the gripper, or nothing; its kind), which row and column of the image
the patch is in, and how many patches away the gripper's tool point is along each image axis. A
token that answers this knows which colours and kinds are in its patch, where inside the patch
they are, where the patch is and where the gripper is from there: what a policy needs to move the
gripper onto an object. (Position matters on its own: at the random init a patch's column is not
readable off its token, a linear R^2 of 0.06, and the LLM's rotary positions shape its attention,
not the values it reads.)

    python -m ecot_jax.training.tower_pretrain --init=data/base_world/checkpoints/openvla-mini-KEY \\
        --out=runs/towers --steps=3000

`ensure_pretrained_towers` is what a config with `config.tower_pretrain.steps > 0` runs at start:
the init checkpoint with its towers pretrained, written once to `DATA_ROOT/checkpoints/` under a
key of the init and the stage's settings, and reused after.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from ecot_jax.training import stage_cache
from ecot_jax.training.stage_cache import StageStopped, cached_stage, stage_dir, write_checkpoint  # noqa: F401 (re-exported)
from ecot_jax.training.tower_targets import (CELL_PIXELS, COLOUR_CLASSES, KIND_CLASSES, OPENING_BINS, gripper_offsets,
                                             gripper_state_targets, offset_classes, patch_cells, render_frames, scene_map)

# Cells with something in them weigh this much more in the loss: most of a frame is table.
OBJECT_WEIGHT = 4.0
VERSION = 3                     # bump when the renders or the objective change (new cache keys)


@dataclasses.dataclass(frozen=True)
class StageSettings:
    """What the stage does; everything here goes into the cache key."""

    steps: int = 3000
    batch: int = 32
    frames: int = 6000          # rendered once, then sampled with replacement
    learning_rate: float = 1e-3
    seed: int = 0
    train_towers: bool = True   # False: the head alone learns (what a linear read of the init's tokens gets)
    # True: every patch token also answers for the whole scene (`tower_targets.scene_map`: which
    # patches each colour and kind covers, and the gripper's cell), so the LLM can read where the
    # named object is from any token instead of first learning to find its patch.
    scene_summary: bool = False
    # True: every patch token also answers whether the gripper holds an object and which quarter of
    # its range it is open. One frame tells descending from lifting, and lowering into a container
    # from retreating, only by that state; without this target the trained towers keep it at a
    # linear R^2 of 0.31-0.35 (tools/gripper_state_probe.py). Every token answers, not only the
    # gripper's: the towers attend across patches, and the LLM need not first find the gripper.
    gripper_state: bool = False
    # The gripper's offset from each patch in steps of this many pixels (0: whole patches). A move
    # of the expert's is 1-3 cm and a patch spans about 7.6 cm at the target, so whole patches leave
    # the last steps to an object unreadable; with perfect perception the mini LLM acts once each
    # object's token says where the gripper is from it (tools/state_text_policy.py).
    offset_unit: int = 0


# --------------------------------------------------------------------------------- training
def tower_tokens(model, images):
    """f32[B, P, D_dino + D_siglip]: the towers' patch tokens, as the projector receives them."""
    import jax.numpy as jnp

    features = [tower(images) for tower in (getattr(model, "dino", None), getattr(model, "siglip", None)) if tower]
    return jnp.concatenate(features, axis=-1)


def pretrain_towers(params: dict, model_config, settings: StageSettings, progress: bool = True,
                    log=print, should_stop=lambda: False) -> tuple[dict, dict]:
    """`(params with trained "dino"/"siglip", metrics)`; everything else in `params` is returned as is.
    `metrics`: the first and last logged loss and the held-out accuracy of each part of the head
    (`accuracy` below) on renders the stage never trained on. Raises `StageStopped` at the first
    step after `should_stop()` turns true (a pre-emption notice: minutes of stage are not worth
    outliving its grace period; the stage is deterministic, so a rerun makes the same towers)."""
    import jax
    import jax.numpy as jnp
    import optax
    from tqdm import tqdm

    from ecot_jax.models.vla import VLA

    cfg = model_config.replace(dtype="float32")
    towers = [name for name in ("dino", "siglip") if getattr(cfg, name) is not None]
    if not towers:
        raise ValueError("tower_pretrain: the model has no vision towers")
    patch = (cfg.dino or cfg.siglip).patch_size
    size = (cfg.dino or cfg.siglip).image_size
    if size % patch or patch % CELL_PIXELS:
        raise ValueError(f"tower_pretrain: patch size {patch} must split into {CELL_PIXELS}-px cells")
    per_side, cells = size // patch, (patch // CELL_PIXELS) ** 2
    held_out = max(min(256, settings.frames), settings.frames // 10)
    with tqdm(total=settings.frames + held_out, desc="render", unit="frame", disable=not progress) as bar:
        images, colours, kinds, tool_points, openings, holding = render_frames(
            settings.frames + held_out, settings.seed, size, size // CELL_PIXELS, progress=lambda: bar.update(1))
    state = gripper_state_targets(openings, holding)                          # int32[N, 2]: holding, quarter
    grid = size // CELL_PIXELS
    summary = scene_map(colours, kinds, per_side)                             # bool[N, M, P]
    gripper_cell = np.clip(np.floor(tool_points / CELL_PIXELS), 0, grid - 1).astype(np.int32)  # [N, 2] (u, v)
    colours, kinds = patch_cells(colours, per_side), patch_cells(kinds, per_side)
    offsets = gripper_offsets(tool_points, patch, per_side, settings.offset_unit)  # int32[N, P, 2]
    rows, columns = (np.indices((per_side, per_side)).reshape(2, -1))

    model = VLA(cfg)
    width = sum(getattr(cfg, name).width for name in towers)
    classes = len(COLOUR_CLASSES) + len(KIND_CLASSES)
    reach = offset_classes(patch, per_side, settings.offset_unit)              # gripper offset classes per axis
    parts = {"cells": cells * classes, "row": per_side, "column": per_side, "offset_u": reach, "offset_v": reach}
    if settings.scene_summary:
        parts.update(summary=summary.shape[1] * summary.shape[2], gripper_u=grid, gripper_v=grid)
    if settings.gripper_state:
        parts.update(holding=2, opening=OPENING_BINS)
    bounds = np.cumsum([0] + list(parts.values()))
    key = jax.random.PRNGKey(settings.seed)
    head = {"kernel": jax.random.normal(key, (width, int(bounds[-1])), jnp.float32) * width ** -0.5,
            "bias": jnp.zeros((int(bounds[-1]),), jnp.float32)}
    # With train_towers False the towers are not optimised at all (no update, no weight decay).
    tower_params = {name: params[name] for name in towers}
    trainable = {"towers": tower_params, "head": head} if settings.train_towers else {"head": head}
    fixed = {k: v for k, v in params.items() if k not in towers}

    def logits_of(train, batch_images) -> dict:
        tokens = model.apply({"params": {**fixed, **train.get("towers", tower_params)}}, batch_images,
                             method=tower_tokens)
        out = tokens @ train["head"]["kernel"] + train["head"]["bias"]
        named = {name: out[..., bounds[i]:bounds[i + 1]] for i, name in enumerate(parts)}
        cell_logits = named.pop("cells").reshape(*tokens.shape[:2], cells, classes)
        named["colour"], named["kind"] = cell_logits[..., :len(COLOUR_CLASSES)], cell_logits[..., len(COLOUR_CLASSES):]
        return named

    def loss_fn(train, batch_images, targets):
        colour, kind, offset = targets["colour"], targets["kind"], targets["offset"]
        logits = logits_of(train, batch_images)
        weight = jnp.where((colour > 0) | (kind > 0), OBJECT_WEIGHT, 1.0)
        ce = optax.softmax_cross_entropy_with_integer_labels
        what = ce(logits["colour"], colour) + ce(logits["kind"], kind)
        # Where the patch is and where the gripper is from it: a policy's direction to an object
        # needs both in the object's own token (the LLM's rotary positions shape its attention,
        # not the values it reads).
        shape = logits["row"].shape[:2]
        where = (ce(logits["row"], jnp.broadcast_to(rows, shape)) + ce(logits["column"], jnp.broadcast_to(columns, shape))
                 + ce(logits["offset_u"], offset[..., 0]) + ce(logits["offset_v"], offset[..., 1]))
        loss = (what * weight).sum() / weight.sum() + where.mean()
        if settings.scene_summary:
            # The same scene-wide answer from every token: a binary map per class (summed over its
            # patches, so each class's map weighs like one of the classifications above) and the
            # gripper's cell along each axis.
            map_logits = logits["summary"].reshape(*shape, *summary.shape[1:])
            bce = optax.sigmoid_binary_cross_entropy(map_logits, targets["summary"][:, None].astype(jnp.float32))
            cell = targets["gripper_cell"][:, None]
            loss += (bce.sum((-2, -1)) / summary.shape[2]).mean() + (
                ce(logits["gripper_u"], jnp.broadcast_to(cell[..., 0], shape))
                + ce(logits["gripper_v"], jnp.broadcast_to(cell[..., 1], shape))).mean()
        if settings.gripper_state:
            frame_state = targets["state"][:, None]                                  # [B, 1, 2]
            loss += (ce(logits["holding"], jnp.broadcast_to(frame_state[..., 0], shape))
                     + ce(logits["opening"], jnp.broadcast_to(frame_state[..., 1], shape))).mean()
        return loss

    schedule = optax.warmup_cosine_decay_schedule(0.0, settings.learning_rate, min(200, settings.steps // 10 + 1),
                                                  settings.steps)
    optimizer = optax.adamw(schedule, weight_decay=1e-4)
    opt_state = optimizer.init(trainable)

    @jax.jit
    def step(train, opt_state, batch_images, targets):
        loss, grads = jax.value_and_grad(loss_fn)(train, batch_images, targets)
        updates, opt_state = optimizer.update(grads, opt_state, train)
        return optax.apply_updates(train, updates), opt_state, loss

    @jax.jit
    def predict(train, batch_images):
        named = logits_of(train, batch_images)
        guess = {name: value.argmax(-1) for name, value in named.items() if name != "summary"}
        if "summary" in named:
            guess["summary"] = named["summary"].reshape(*named["summary"].shape[:2], *summary.shape[1:]) > 0
        return guess

    def accuracy(train) -> dict:
        """Held-out accuracy: colour and kind over cells with something in them; row, column and
        the gripper offset (both axes right) over every patch; with `scene_summary` also the map's
        recall and precision (over every token's map) and the gripper's cell (both axes right);
        `gripper_offset_error_px`: the offset's mean error per axis in pixels; with
        `gripper_state` also holding and the opening's quarter (over every token) and the share of
        held-out frames that hold an object (what always answering "not holding" gets)."""
        hits = dict.fromkeys(("colour", "kind", "row", "column", "gripper_offset"), 0)
        occupied_cells = patches = 0
        offset_error = 0.0
        found = marked = present = 0
        for start in range(settings.frames, settings.frames + held_out, 64):
            stop = min(start + 64, settings.frames + held_out)
            guess = {k: np.asarray(v) for k, v in predict(train, images[start:stop]).items()}
            occupied = (colours[start:stop] > 0) | (kinds[start:stop] > 0)
            hits["colour"] += int(((guess["colour"] == colours[start:stop]) & occupied).sum())
            hits["kind"] += int(((guess["kind"] == kinds[start:stop]) & occupied).sum())
            hits["row"] += int((guess["row"] == rows).sum())
            hits["column"] += int((guess["column"] == columns).sum())
            hits["gripper_offset"] += int(((guess["offset_u"] == offsets[start:stop, :, 0])
                                           & (guess["offset_v"] == offsets[start:stop, :, 1])).sum())
            offset_error += float(np.abs(np.stack([guess["offset_u"], guess["offset_v"]], -1) - offsets[start:stop]).sum())
            occupied_cells += int(occupied.sum())
            patches += guess["row"].size
            if settings.scene_summary:
                truth = np.broadcast_to(summary[start:stop, None], guess["summary"].shape)
                found += int((guess["summary"] & truth).sum())
                marked += int(guess["summary"].sum())
                present += int(truth.sum())
                hits.setdefault("gripper_cell", 0)
                hits["gripper_cell"] += int(((guess["gripper_u"] == gripper_cell[start:stop, None, 0])
                                             & (guess["gripper_v"] == gripper_cell[start:stop, None, 1])).sum())
            if settings.gripper_state:
                truth = state[start:stop, None]
                for name, column in (("holding", 0), ("opening_quarter", 1)):
                    hits.setdefault(name, 0)
                    hits[name] += int((guess["holding" if column == 0 else "opening"] == truth[..., column]).sum())
        result = {name: hits[name] / max(occupied_cells if name in ("colour", "kind") else patches, 1) for name in hits}
        result["gripper_offset_error_px"] = offset_error / max(2 * patches, 1) * (settings.offset_unit or patch)
        if settings.gripper_state:
            result["holding_share"] = float(state[settings.frames:, 0].mean())
        if settings.scene_summary:
            result.update(summary_recall=found / max(present, 1), summary_precision=found / max(marked, 1))
        return result

    rng = np.random.default_rng([settings.seed, 12])
    began = time.perf_counter()
    losses = []
    with tqdm(total=settings.steps, desc="vision stage", unit="step", disable=not progress) as bar:
        for index in range(settings.steps):
            if should_stop():
                raise StageStopped(f"vision stage stopped at step {index} of {settings.steps}")
            pick = rng.integers(0, settings.frames, settings.batch)
            targets = {"colour": colours[pick], "kind": kinds[pick], "offset": offsets[pick]}
            if settings.scene_summary:
                targets.update(summary=summary[pick], gripper_cell=gripper_cell[pick])
            if settings.gripper_state:
                targets["state"] = state[pick]
            trainable, opt_state, loss = step(trainable, opt_state, images[pick], targets)
            if index % 50 == 0 or index == settings.steps - 1:
                losses.append(float(loss))
                bar.set_postfix(loss=f"{losses[-1]:.3f}")
            bar.update(1)
    after = accuracy(trainable)
    metrics = {"steps": settings.steps, "frames": settings.frames, "held_out_frames": held_out,
               "first_loss": losses[0], "final_loss": losses[-1], "held_out_cell_accuracy": after, "seconds": time.perf_counter() - began}
    log(f"vision stage: held-out cell accuracy colour {after['colour']:.3f}, kind {after['kind']:.3f} "
        f"(cells with something in them); patch row {after['row']:.3f}, column {after['column']:.3f}, "
        f"gripper offset {after['gripper_offset']:.3f} (off by {after['gripper_offset_error_px']:.1f} px per axis)"
        + (f"; scene map recall {after['summary_recall']:.3f}, precision {after['summary_precision']:.3f}, "
           f"gripper cell {after['gripper_cell']:.3f}" if settings.scene_summary else "")
        + (f"; holding {after['holding']:.3f} (always not: {1 - after['holding_share']:.3f}), opening quarter "
           f"{after['opening_quarter']:.3f}" if settings.gripper_state else "")
        + f"; loss {losses[-1]:.3f}, {metrics['seconds']:.0f} s")
    out = dict(params)
    out.update({name: jax.device_get(trainable.get("towers", tower_params)[name]) for name in towers})
    return out, metrics


# ------------------------------------------------------------------------------ the checkpoint
def pretrained_dir(init_dir: str | Path, settings: StageSettings, data_root: str | Path) -> Path:
    """`DATA_ROOT/checkpoints/INIT-towers-KEY`: KEY hashes the init's name, the stage's settings and VERSION."""
    return stage_dir(init_dir, "towers", settings, VERSION, data_root)


def settings_from_config(stage) -> StageSettings:
    """`config.tower_pretrain` (ConfigDict) -> StageSettings (`train_towers` is not a config field)."""
    return stage_cache.settings_from_config(StageSettings, stage)


def ensure_pretrained_towers(config, should_stop=lambda: False):
    """`config` itself when `config.tower_pretrain.steps` is 0; else a copy whose init_checkpoint is
    the init with its towers pretrained (made now if it is not cached), after printing one line.
    `should_stop`: as in `pretrain_towers` (StageStopped, nothing cached)."""
    return cached_stage(config, "tower_pretrain", "towers", StageSettings, VERSION,
                        lambda params, meta, settings: pretrain_towers(params, meta.model, settings, should_stop=should_stop),
                        what="its vision towers pretrained on the world's renders, ecot_jax.training.tower_pretrain")


def main(argv=None) -> int:
    from ecot_jax import quiet

    parser = stage_cache.stage_parser(__doc__.split("\n\n")[0], StageSettings,
                                      init_help="an init checkpoint directory (e.g. an imported OpenVLA-format one)",
                                      out_help="where the checkpoint with pretrained towers goes")
    args, settings = stage_cache.parse_stage_args(parser, StageSettings, argv)
    quiet.configure(args.verbose)
    from ecot_jax.checkpoints import load_checkpoint

    params, meta = load_checkpoint(args.init)
    params, metrics = pretrain_towers(params, meta.model, settings)
    stage_cache.write_stage_output(args, params, meta, settings, metrics, record="tower_pretrain.json")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

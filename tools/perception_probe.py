"""Do a checkpoint's image tokens hold where things are? A linear probe on held-out frames.

A policy acts on the scene only if two things hold: its image tokens (the projector's output, what
the LLM sees) encode where the gripper and the objects are, and the LLM reads them. This probe
measures the first: ridge regression from a frame's image tokens to the gripper's pixel position
and each object's box centre, fitted on two thirds of the held-out episodes and scored on the
rest (R^2 and the mean error in pixels of the stored frame), beside two references: the mean
position (R^2 0) and the same regression on the raw image shrunk to 16 x 16 pixels.

    python tools/perception_probe.py --checkpoints runs/base_mini,data/base_world/checkpoints/openvla-mini-KEY \\
        --data_root data/base_world --episodes 24

High R^2 for every checkpoint, the random init's included, means the image tokens already say
where things are and the LLM has not learnt to read them; low R^2 means the towers themselves
lose the positions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads

RIDGE = (1e-3, 1e-2, 1e-1, 1.0, 10.0)  # tried on a split of the fit episodes


def frame_points(frame) -> dict[str, tuple[float, float] | None]:
    """The pixel positions a frame's ground truth gives: the gripper, each object's box centre, and
    the objects in the order the instruction names them (`target` first, then `container`)."""
    points = {"gripper": tuple(frame.gripper[0]) if frame.gripper else None}
    named = []
    for phrase, box in frame.objects:
        centre = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
        points[phrase] = centre
        where = frame.instruction.lower().find(phrase.lower().removeprefix("the "))
        if where >= 0:
            named.append((where, centre))
    named.sort()
    points["target"] = named[0][1] if named else None
    points["container"] = named[1][1] if len(named) > 1 else None
    return points


def frames_and_targets(data_root: str, statistics: dict, episodes: int):
    """(model images uint8[N, S, S, 3], episode index [N], targets {name: f32[N, 2], NaN where unknown})."""
    from ecot_jax.eval.offline.episodes import held_out_episodes

    images, episode_index, points = [], [], []
    for e, episode in enumerate(held_out_episodes(data_root, statistics, num_episodes=episodes)):
        for frame in episode.frames:
            images.append(frame.model_image)
            episode_index.append(e)
            points.append(frame_points(frame))
    names = dict.fromkeys(name for row in points for name in row)
    targets = {name: np.array([row.get(name) or (np.nan, np.nan) for row in points], np.float32) for name in names}
    return np.stack(images), np.array(episode_index), targets


def image_tokens(checkpoint: str, images: np.ndarray, batch: int = 32, step: int | None = None,
                 layer: str = "projector") -> np.ndarray:
    """f32[N, P * D]: each image's tokens, flattened: the projector's output (what the LLM sees) or
    the towers' (`layer="towers"`, before the projector)."""
    from ecot_jax.checkpoints import load_checkpoint

    params, meta = load_checkpoint(checkpoint, step)
    return loaded_image_tokens(params, meta, images, batch=batch, layer=layer)


def loaded_image_tokens(params: dict, meta, images: np.ndarray, batch: int = 32, layer: str = "projector") -> np.ndarray:
    """`image_tokens` of an already loaded checkpoint (`load_checkpoint`'s params and meta)."""
    import jax

    from ecot_jax.models.vla import VLA
    from ecot_jax.training.tower_pretrain import tower_tokens

    model = VLA(meta.model.replace(dtype="float32"))
    method = VLA.patch_embeddings if layer == "projector" else tower_tokens
    embed = jax.jit(lambda p, x: model.apply({"params": p}, x, method=method))
    out = [np.asarray(embed(params, images[i:i + batch])) for i in range(0, len(images), batch)]
    return np.concatenate(out).reshape(len(images), -1)


def shrunk_pixels(images: np.ndarray, size: int = 16) -> np.ndarray:
    from PIL import Image

    return np.stack([np.asarray(Image.fromarray(im).resize((size, size), Image.BILINEAR), np.float32).ravel() / 255
                     for im in images])


def ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ridge on centred features (one scale for all of them, so a near-constant feature is not blown
    up into noise); `alpha` is relative to the mean squared feature norm. Returns what
    `ridge_predict` needs."""
    mean = x.mean(0)
    scale = float(np.sqrt(((x - mean) ** 2).sum(1).mean())) + 1e-12
    z = (x - mean) / scale
    y_mean = y.mean(0)
    gram = z @ z.T  # the dual form: fewer frames than features
    coef = z.T @ np.linalg.solve(gram + alpha * np.eye(len(z)), y - y_mean)
    return coef, (mean, scale), y_mean


def ridge_predict(model, x: np.ndarray) -> np.ndarray:
    coef, (mean, scale), y_mean = model
    return ((x - mean) / scale) @ coef + y_mean


def whitened(features: np.ndarray, episode: np.ndarray, components: int) -> np.ndarray:
    """The features' top principal components, each scaled to unit variance, fitted on the episodes
    `probe` fits on: a read that does not favour the directions the model made large."""
    fit = np.isin(episode, _split(np.unique(episode))[0])
    mean = features[fit].mean(0)
    _, singular, basis = np.linalg.svd(features[fit] - mean, full_matrices=False)
    k = min(components, len(singular))
    return (features - mean) @ basis[:k].T / (singular[:k] / np.sqrt(fit.sum()) + 1e-12)


def _split(episodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(fit episodes, test episodes): the first two thirds and the rest."""
    return episodes[: 2 * len(episodes) // 3], episodes[2 * len(episodes) // 3:]


def probe(features: np.ndarray, target: np.ndarray, episode: np.ndarray) -> dict | None:
    """R^2 and mean pixel error on the last third of the episodes, alpha chosen inside the first two."""
    known = ~np.isnan(target).any(1)
    episodes = np.unique(episode[known])
    if len(episodes) < 6:
        return None
    fit_eps, test_eps = _split(episodes)
    fit, test = known & np.isin(episode, fit_eps), known & np.isin(episode, test_eps)
    inner_fit = fit & np.isin(episode, fit_eps[: 2 * len(fit_eps) // 3])
    inner_val = fit & ~inner_fit
    alpha = min(RIDGE, key=lambda a: np.mean((ridge_predict(ridge_fit(features[inner_fit], target[inner_fit], a),
                                                            features[inner_val]) - target[inner_val]) ** 2))
    predicted = ridge_predict(ridge_fit(features[fit], target[fit], alpha), features[test])
    truth = target[test]
    residual = ((predicted - truth) ** 2).sum()
    total = ((truth - target[fit].mean(0)) ** 2).sum()
    return {"r2": float(1 - residual / total), "px_error": float(np.linalg.norm(predicted - truth, axis=1).mean()),
            "mean_px_error": float(np.linalg.norm(truth - target[fit].mean(0), axis=1).mean()),
            "frames": int(test.sum()), "alpha": alpha}


def patch_position(tokens: np.ndarray, episode: np.ndarray, patches: int) -> dict:
    """Does each image token hold where its own patch is? Ridge from one token f[D] to its patch's
    (row, column) in the square grid, fitted on the fit episodes' tokens and scored on the rest:
    R^2 per axis. A policy reads an object's position off the object's own token, since the LLM's
    rotary positions shape its attention, not the values it reads.

    >>> rng = np.random.default_rng(0); code = rng.normal(size=(4, 8))     # a token = its patch's code + noise
    >>> tokens = np.tile(code, (12, 1, 1)) + 0.01 * rng.normal(size=(12, 4, 8))
    >>> {k: round(v, 2) for k, v in patch_position(tokens.reshape(12, -1), np.arange(12), 4).items()}
    {'row': 1.0, 'column': 1.0}
    """
    side = int(round(patches ** 0.5))
    x = tokens.reshape(len(tokens), patches, -1)
    where = np.stack(np.indices((side, side)).reshape(2, -1), -1).astype(np.float64)     # [P, 2] (row, col)
    fit_eps, _ = _split(np.unique(episode))
    fit = np.isin(episode, fit_eps)
    train, test = x[fit].reshape(-1, x.shape[-1]), x[~fit].reshape(-1, x.shape[-1])
    y_train, y_test = np.tile(where, (int(fit.sum()), 1)), np.tile(where, (int((~fit).sum()), 1))
    mean, scale = train.mean(0), train.std(0) + 1e-9
    z = (train - mean) / scale
    coef = np.linalg.solve(z.T @ z + 1.0 * np.eye(z.shape[1]), z.T @ (y_train - y_train.mean(0)))
    predicted = ((test - mean) / scale) @ coef + y_train.mean(0)
    r2 = 1 - ((predicted - y_test) ** 2).sum(0) / ((y_test - y_test.mean(0)) ** 2).sum(0)
    return {"row": float(r2[0]), "column": float(r2[1])}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", required=True, help="comma-separated checkpoint directories (DIR@STEP for "
                                                             "a step other than the newest)")
    parser.add_argument("--data_root", required=True, help="the world whose held-out episodes are probed")
    parser.add_argument("--episodes", type=int, default=24, help="held-out episodes (at least 6)")
    parser.add_argument("--targets", default="gripper,target,container",
                        help="comma-separated: gripper, target (the object the instruction names first), container "
                             "(second) and/or object phrases; 'all' for every one")
    parser.add_argument("--whiten", type=int, default=0, metavar="K",
                        help="probe the top K principal components, each at unit variance (0: the raw tokens)")
    parser.add_argument("--layer", choices=("projector", "towers"), default="projector",
                        help="the image tokens the LLM sees, or the towers' output before the projector")
    parser.add_argument("--patch_position", action="store_true",
                        help="also probe whether each token holds its own patch's row and column")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(quiet.VERBOSE_FLAG, action="store_true", help=quiet.VERBOSE_HELP)
    args = parser.parse_args(argv)
    from ecot_jax.checkpoints import load_checkpoint

    checkpoints = [c for c in args.checkpoints.split(",") if c]
    _, meta = load_checkpoint(checkpoints[0].partition("@")[0])
    images, episode, targets = frames_and_targets(args.data_root, meta.norm_stats["bridge_orig"], args.episodes)
    names = list(targets) if args.targets == "all" else args.targets.split(",")
    missing = [n for n in names if n not in targets]
    if missing:
        print(f"error: --targets {missing} are not in the frames; they hold {sorted(targets)}", file=sys.stderr)
        return 2
    sides = {"pixels 16x16": shrunk_pixels(images)}
    for spec in checkpoints:
        path, _, step = spec.partition("@")
        sides[spec] = image_tokens(path, images, step=int(step) if step else None, layer=args.layer)
    if args.whiten:
        sides = {side: whitened(x, episode, args.whiten) for side, x in sides.items()}
    results = {side: {name: probe(x, targets[name], episode) for name in names} for side, x in sides.items()}
    positions = {}
    if args.patch_position:
        tower = meta.model.dino or meta.model.siglip
        patches = (tower.image_size // tower.patch_size) ** 2
        positions = {side: patch_position(x, episode, patches) for side, x in sides.items()
                     if side != "pixels 16x16" and not args.whiten}
    if args.json:
        print(json.dumps({"frames": len(images), "episodes": int(episode.max() + 1), "results": results,
                          "patch_position": positions}, indent=1))
        return 0
    print(f"{len(images)} held-out frames of {episode.max() + 1} episodes; R^2 / mean error in px "
          "(the mean position's error in brackets)")
    for side, rows in results.items():
        cells = [f"{name}: " + ("-" if r is None else f"R^2 {r['r2']:+.2f}, {r['px_error']:.1f} px "
                                f"[{r['mean_px_error']:.1f}]") for name, r in rows.items()]
        print(f"  {side}: " + "; ".join(cells))
    for side, r2 in positions.items():
        print(f"  {side}: each token's own patch: row R^2 {r2['row']:+.2f}, column R^2 {r2['column']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

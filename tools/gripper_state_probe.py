"""Do a checkpoint's image tokens say whether the gripper is open and whether it holds something?

A policy that sees one frame tells descending to an object from lifting it, and lowering into a
container from retreating, only by the gripper's state: open and empty, or closed on an object.
On a world's own recorded training episodes (the expert driving, as in `tools/replay_check.py`)
this fits a ridge regression from the token of the patch the gripper's tool point is in to the
gripper's opening (0 closed .. 1 open) and to whether it holds an object (0 or 1), fitted on two
thirds of the episodes and scored on the rest (R^2, `tools/perception_probe.probe`), read off
three layers: the raw pixels of that patch, the towers' token and the projector's (what the LLM
sees).

    python tools/gripper_state_probe.py --checkpoint runs/base_mini --step 4000 --data_root data/base_world
    python tools/gripper_state_probe.py ... --episodes 24 --json

R^2 near 0 on the projector's token but not on the towers' means the projector drops the state
the towers hold. Writes nothing; `--json` prints the results as one JSON line.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

STATES = ("opening", "holding")


def patch_index(tool_point_uv: np.ndarray, image_size: int, patch: int) -> np.ndarray:
    """int[N]: the row-major index of the patch each tool point (u = column, v = row, in the
    model image's pixels) falls in, clipped to the grid.

    >>> patch_index(np.array([[40.0, 10.0], [500.0, -3.0], [0.0, 60.0]]), image_size=56, patch=28).tolist()
    [1, 1, 2]
    """
    per_side = image_size // patch
    cell = np.clip(np.floor(np.asarray(tool_point_uv) / patch), 0, per_side - 1).astype(np.int64)
    return cell[:, 1] * per_side + cell[:, 0]


def recorded_states(data_root: str, episodes: int, image_size: int):
    """(model images uint8[N, S, S, 3], the gripper's tool point f64[N, 2] in those pixels,
    opening f64[N], holding f64[N] (1 when it holds an object), episode index int[N]) of every
    frame the world's first `episodes` recorded training episodes show the expert's policy (the
    first and "done" frames left out, as training leaves them out)."""
    from replay_check import expert_driven, training_episode_specs

    from ecot_jax.image_resize import resize_frames

    images, points, opening, holding, episode = [], [], [], [], []
    for e, env, _, observation, _, _ in expert_driven(training_episode_specs(data_root, episodes)):
        frame = observation.image_0
        scale = np.array([image_size / frame.shape[1], image_size / frame.shape[0]])
        images.append(resize_frames(frame, image_size))
        points.append(env.cameras[0].project(env.state.pose[:3])[0] * scale)
        opening.append(float(env.state.opening))
        holding.append(float(env.state.held is not None))
        episode.append(e)
    return (np.stack(images), np.stack(points), np.array(opening), np.array(holding), np.array(episode))


def gripper_patch_features(params: dict, meta, images: np.ndarray, patches: np.ndarray,
                           patch: int) -> dict[str, np.ndarray]:
    """{layer: f32[N, D]}: each frame's gripper patch as raw pixels, as the towers' token and as the
    projector's (of the checkpoint `load_checkpoint` gave as `params`, `meta`)."""
    from perception_probe import loaded_image_tokens

    per_side = images.shape[1] // patch
    rows, columns = patches // per_side, patches % per_side
    pixels = np.stack([image[r * patch:(r + 1) * patch, c * patch:(c + 1) * patch].ravel()
                       for image, r, c in zip(images, rows, columns)]).astype(np.float32) / 255
    features = {"pixels": pixels}
    for layer in ("towers", "projector"):
        tokens = loaded_image_tokens(params, meta, images, layer=layer)
        tokens = tokens.reshape(len(images), per_side * per_side, -1)
        features[layer] = tokens[np.arange(len(images)), patches]
    return features


def measure(checkpoint: str, data_root: str, *, episodes: int = 24, step: int | None = None) -> dict:
    """{"frames", "episodes", "r2": {layer: {state: R^2}}, "holding_share"}."""
    from perception_probe import probe

    from ecot_jax.checkpoints import load_checkpoint

    params, meta = load_checkpoint(checkpoint, step)
    tower = meta.model.dino or meta.model.siglip
    images, points, opening, holding, episode = recorded_states(data_root, episodes, tower.image_size)
    if len(np.unique(episode)) < 6:
        raise ValueError(f"--episodes={episodes}: the probe fits on two thirds of the episodes and scores on "
                         "the rest; it needs at least 6")
    features = gripper_patch_features(params, meta, images, patch_index(points, tower.image_size, tower.patch_size),
                                      tower.patch_size)
    targets = {"opening": opening[:, None], "holding": holding[:, None]}
    r2 = {layer: {state: round(probe(x, targets[state], episode)["r2"], 4) for state in STATES}
          for layer, x in features.items()}
    return {"frames": len(images), "episodes": int(episode.max() + 1), "r2": r2,
            "holding_share": round(float(holding.mean()), 4)}


def main(argv=None) -> int:
    from action_direction import recorded_frames_parser

    args = recorded_frames_parser(__doc__, episodes=24).parse_args(argv)
    result = measure(args.checkpoint, args.data_root, episodes=args.episodes, step=args.step)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{result['frames']} recorded training frames of {result['episodes']} episodes "
          f"(holding in {result['holding_share']:.2f} of them); R^2 of a ridge read off the gripper's patch:")
    for layer, cells in result["r2"].items():
        print(f"  {layer:<10} " + "  ".join(f"{state} {value:+.2f}" for state, value in cells.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())

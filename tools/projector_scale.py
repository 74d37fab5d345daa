"""How large are the image tokens the LLM sees, beside its text embeddings? And a copy of a
checkpoint whose projector output is scaled, to test whether that scale slows grounding.

The LLM is pre-norm (Llama's RMSNorm before each attention and MLP), so a token's scale does not
change what a layer reads from it; it changes how much a layer's output can move it. An image
token far larger than the text embeddings keeps its residual stream at the projector's output
through every layer, and, since RMSNorm makes the loss blind to its scale, Adam's updates to the
projector's last layer grow its weights and shrink its relative step.

    python tools/projector_scale.py --checkpoints runs/base_mini,data/base_world/checkpoints/openvla-mini-KEY-towers-KEY \\
        --images data/base_world/vlm/images
    python tools/projector_scale.py --checkpoints INIT --images data/base_world/vlm/images \\
        --rescale 0.01 --out runs/init_scaled      # the projector's last layer (weights and bias) x 0.01

Per checkpoint, on the first --frames scenes of --images (a world's vision-language renders): the mean L2 norm of an image token and of a text embedding row, and the image
tokens' norm split three ways: the mean over all frames and patches, each patch's mean around it
(what a patch's place adds) and each frame's deviation from its patch's mean (what the scene adds).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))  # perception_probe, beside it

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads


def token_scale(tokens: np.ndarray, text_embeddings: np.ndarray) -> dict[str, float]:
    """`tokens` f32[N, P, D] (N frames' image tokens), `text_embeddings` f32[V, D].

    >>> place = np.array([[3.0, 0.0], [0.0, 3.0]])                      # two patches, each its own offset
    >>> scene = np.array([[[1.0, 0.0], [0.0, 0.0]], [[-1.0, 0.0], [0.0, 0.0]]])
    >>> s = token_scale(10.0 + place + scene, np.full((5, 2), 0.1))     # + 10 everywhere
    >>> {k: round(v, 2) for k, v in s.items()}  # doctest: +NORMALIZE_WHITESPACE
    {'image_token_norm': 16.41, 'text_embedding_norm': 0.14, 'ratio': 116.01,
     'mean_norm': 16.26, 'place_rms': 2.12, 'scene_rms': 0.71}
    """
    image_norm = float(np.linalg.norm(tokens, axis=-1).mean())
    text_norm = float(np.linalg.norm(text_embeddings, axis=-1).mean())
    grand = tokens.mean((0, 1))
    per_patch = tokens.mean(0)
    return {"image_token_norm": image_norm, "text_embedding_norm": text_norm, "ratio": image_norm / text_norm,
            "mean_norm": float(np.linalg.norm(grand)),
            "place_rms": float(np.sqrt(((per_patch - grand) ** 2).sum(-1).mean())),
            "scene_rms": float(np.sqrt(((tokens - per_patch) ** 2).sum(-1).mean()))}


def measure(checkpoint: str, images: np.ndarray) -> dict[str, float]:
    """`token_scale` of a checkpoint (DIR or DIR@STEP) on `images` uint8[N, S, S, 3]."""
    from perception_probe import image_tokens

    from ecot_jax.checkpoints import load_checkpoint

    directory, _, step = checkpoint.partition("@")
    step = int(step) if step else None
    params, meta = load_checkpoint(directory, step)
    patches = image_tokens(directory, images, step=step).reshape(len(images), -1, meta.model.llm.width)
    vocab = meta.model.base_vocab_size or params["llm"]["embed_tokens"]["embedding"].shape[0]
    return token_scale(patches, np.asarray(params["llm"]["embed_tokens"]["embedding"])[:vocab])


def scenes(folder: str, count: int, checkpoint: str) -> np.ndarray:
    """uint8[N, S, S, 3]: the first `count` images of `folder` by name, resized to the checkpoint's
    image size as the policy resizes camera frames."""
    from PIL import Image

    from ecot_jax.checkpoints import Checkpointer
    from ecot_jax.image_resize import resize_frames

    paths = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[:count]
    if not paths:
        raise FileNotFoundError(f"{folder} holds no .jpg/.png images; pass a world's vlm/images folder as --images")
    with Checkpointer(checkpoint) as ckpt:
        size = ckpt.checkpoint_meta().model.dino.image_size
    return np.stack([resize_frames(np.asarray(Image.open(p).convert("RGB")), size) for p in paths])


def rescaled_copy(checkpoint: str, factor: float, out: str) -> str:
    """`checkpoint` (DIR or DIR@STEP) written to `out` (atomically) with the projector's last layer x
    `factor`: every image token is then `factor` times what it was."""
    import jax

    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.training.stage_cache import write_checkpoint

    directory, _, step = checkpoint.partition("@")
    params, meta = load_checkpoint(directory, int(step) if step else None)
    params = jax.tree_util.tree_map(np.asarray, params)
    projector = params["projector"]
    last = max(projector, key=lambda name: int(name.removeprefix("fc")))
    projector[last] = {name: value * factor for name, value in projector[last].items()}
    write_checkpoint(out, params, meta, directory, {"layer": last, "factor": factor, "source": str(checkpoint)},
                     record="projector_scale.json")
    return last


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", required=True, help="comma-separated checkpoint directories (DIR@STEP for "
                                                             "a step other than the newest)")
    parser.add_argument("--images", required=True, help="a folder of scene images (e.g. a world's vlm/images)")
    parser.add_argument("--frames", type=int, default=200, help="how many of them (in name order)")
    parser.add_argument("--rescale", type=float, default=None, metavar="FACTOR",
                        help="write a copy of the (one) checkpoint with its projector's last layer x FACTOR to --out")
    parser.add_argument("--out", default="", help="where --rescale writes its copy")
    parser.add_argument("--json", action="store_true")
    parser.add_argument(quiet.VERBOSE_FLAG, action="store_true", help=quiet.VERBOSE_HELP)
    args = parser.parse_args(argv)
    checkpoints = [c for c in args.checkpoints.split(",") if c]
    if args.rescale is not None:
        if len(checkpoints) != 1 or not args.out:
            print("error: --rescale copies one checkpoint; give one --checkpoints and an --out", file=sys.stderr)
            return 2
        layer = rescaled_copy(checkpoints[0], args.rescale, args.out)
        print(f"wrote {args.out}: {checkpoints[0]} with projector/{layer} x {args.rescale}")
        checkpoints.append(args.out)
    images = scenes(args.images, args.frames, checkpoints[0].partition("@")[0])
    results = {c: measure(c, images) for c in checkpoints}
    if args.json:
        print(json.dumps({"frames": len(images), "checkpoints": results}, indent=1))
        return 0
    print(f"{len(images)} scenes of {args.images}")
    print("checkpoint | image token norm | text embedding norm | ratio | mean | place (rms) | scene (rms)")
    for name, r in results.items():
        print(f"{name} | {r['image_token_norm']:.2f} | {r['text_embedding_norm']:.3f} | {r['ratio']:.3g} | "
              f"{r['mean_norm']:.2f} | {r['place_rms']:.2f} | {r['scene_rms']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Offline evaluation of a checkpoint on held-out episodes: metrics JSON, frame images, episode GIFs.

The work behind `python eval.py --checkpoint=DIR`: with a trained checkpoint,
`evaluate(EvalSettings(checkpoint="ckpt/run", data_root="data/synthetic", episodes=2, out="eval_out"))`
returns the report (also written as `eval_out/report.json`) whose `metrics` hold e.g.
`action_token_accuracy`, and writes `episode_000.gif` and `episode_000_frame_000.png` ... beside it.
The generated text is untrusted: metrics and drawings validate it (see `frame_panel`).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ecot_jax.eval.offline.episodes import held_out_episodes
from ecot_jax.eval.offline.metrics import EvalAccumulator
from ecot_jax.eval.drawing import render_frame, save_gif
from ecot_jax.inference.batch import BatchRunner
from ecot_jax.inference.policy import load_policy


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    checkpoint: str
    data_root: str = "data/synthetic"
    out: str = "eval_out"
    dataset: str = "bridge_orig"
    unnorm_key: str | None = None  # default: `dataset` when the checkpoint has its statistics
    episodes: int | None = 4
    batch_size: int = 8
    max_new_tokens: int | None = None
    # The policy as the closed loop and the server run it: once ` ACTION:` is out, only action
    # tokens (ActionStop.constrain); `action_constrained_rate` counts the frames it changed.
    constrain_actions: bool = True
    dtype: str | None = "auto"  # float32 on CPU (inference.policy.resolve_compute_dtype)
    step: int | None = None
    gif_episodes: int = 4  # GIFs (and frame PNGs) for the first episodes only
    pngs_per_episode: int = 3
    progress: bool = True
    # Vision-language rows scored with their own and another row's image (`vlm_image_reliance`):
    # "auto" is a synthetic world's own LLaVA JSON, "" none, else a LLaVA JSON with its images beside
    # it in `vlm_image_root` (default: the JSON's folder + "/images").
    vlm_json: str = "auto"
    vlm_image_root: str | None = None
    vlm_rows: int = 64


def _vlm_source(settings: EvalSettings, data_root: str):
    """The vision-language rows `settings` asks to score, or None."""
    from ecot_jax.data.vlm import load_llava
    from ecot_jax.synthetic import MANIFEST

    path = settings.vlm_json
    if path == "auto":
        if not (Path(data_root) / MANIFEST).is_file():
            return None
        path = str(Path(data_root) / "vlm" / "llava_synthetic.json")
        if not Path(path).is_file():
            return None
    if not path or settings.vlm_rows <= 0:
        return None
    return load_llava(path, settings.vlm_image_root or str(Path(path).parent / "images"))


def _resolve_data_root(data_root: str, progress: bool) -> str:
    """A synthetic world (generated on first use) or a real TFDS directory."""
    from ecot_jax.synthetic import MANIFEST, ensure_synthetic

    path = Path(data_root)
    if not path.exists() or (path / MANIFEST).is_file():
        return str(ensure_synthetic(data_root, progress=progress))
    return data_root


def evaluate(settings: EvalSettings) -> dict:
    from ecot_jax.error_boundary import check_output_dir

    check_output_dir(settings.out, "--out")  # a file or read-only --out fails now, not after the episodes
    policy = load_policy(settings.checkpoint, unnorm_key=settings.unnorm_key, dataset=settings.dataset,
                         step=settings.step, max_new_tokens=settings.max_new_tokens, dtype=settings.dtype,
                         constrain_actions=settings.constrain_actions)
    generator, meta, unnorm_key, stats = policy.generator, policy.meta, policy.unnorm_key, policy.action_stats
    data_root = _resolve_data_root(settings.data_root, settings.progress)
    out_dir = Path(settings.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    from ecot_jax.data.normalization import unnormalize_actions
    from ecot_jax.eval.offline.image_reliance import image_reliance, vlm_image_reliance

    layout = meta.chain_layout
    episodes = list(held_out_episodes(data_root, stats, dataset=settings.dataset, num_episodes=settings.episodes,
                                      chain_layout=layout, image_size=generator.image_size))
    if not episodes:
        raise ValueError(f"no held-out episodes of {settings.dataset} under {data_root}")
    tokenizer = generator.tokenizer
    accumulator = EvalAccumulator(layout, encode=lambda text: tokenizer.encode(text, add_special_tokens=False),
                                  unnormalize=lambda a: unnormalize_actions(a, stats, normalization=meta.normalization))
    runner = BatchRunner(generator, settings.batch_size)
    total = sum(len(e.frames) for e in episodes)
    bar = tqdm(total=total, unit="frame", desc="eval", disable=not settings.progress, dynamic_ncols=True)
    per_episode, images = [], []
    started = time.perf_counter()
    for index, episode in enumerate(episodes):
        generations = runner.run([f.model_image for f in episode.frames], [f.instruction for f in episode.frames],
                                 on_batch=bar.update)
        frame_metrics = []
        panels = []
        for t, (frame, generation) in enumerate(zip(episode.frames, generations)):
            true_ids = generator.action_tokenizer.encode(frame.normalized_action)
            numbers = accumulator.add(frame, generation, true_ids)
            frame_metrics.append(numbers)
            if index < settings.gif_episodes:
                panels.append(frame_panel(frame, generation, numbers))
        if panels:
            gif = save_gif(panels, out_dir / f"episode_{index:03d}.gif")
            images.append(gif.name)
            for t in np.linspace(0, len(panels) - 1, min(settings.pngs_per_episode, len(panels))).astype(int):
                name = f"episode_{index:03d}_frame_{t:03d}.png"
                panels[t].save(out_dir / name)
                images.append(name)
        per_episode.append({"file_path": episode.file_path, "episode_id": episode.episode_id,
                            "frames": len(episode.frames),
                            "action_token_accuracy": float(np.mean([m["action_token_accuracy"] for m in frame_metrics]))})
        bar.set_postfix(episodes=index + 1, frames_per_s=f"{bar.n / max(time.perf_counter() - started, 1e-9):.2f}")
    bar.close()
    accumulator.generation_s = runner.generation_s
    metrics = accumulator.summary()
    batcher = meta.token_batcher(tokenizer, meta.training_row_tokens or 512)
    metrics["image_reliance"] = image_reliance(generator, [f for e in episodes for f in e.frames], batcher)
    vlm_source = _vlm_source(settings, data_root)
    if vlm_source is not None:
        metrics["vlm_image_reliance"] = vlm_image_reliance(generator, vlm_source, batcher, rows=settings.vlm_rows)
    report = {
        "checkpoint": str(settings.checkpoint), "source": meta.source.description, "step": meta.step,
        "data_root": str(data_root), "dataset": settings.dataset, "unnorm_key": unnorm_key, "chain_layout": layout,
        "settings": dataclasses.asdict(settings), "metrics": metrics, "per_episode": per_episode,
        "images": images, "wall_s": time.perf_counter() - started,
    }
    with open(out_dir / "report.json", "w") as f:
        json.dump(report, f, indent=1)
    return report


def frame_panel(frame, generation, numbers: dict):
    """The picture of one evaluated frame: `EvalFrame`, its `Generation`, its `EvalAccumulator.add` numbers."""
    footer = (f"action acc {numbers['action_token_accuracy']:.2f}  tokens {generation.num_tokens}  "
              f"true move: {_true_move(frame.chain)}")
    return render_frame(frame.image, generation.parsed, frame.objects, frame.gripper, generation.chain_text,
                        true_chain=frame.chain, title=f"{frame.instruction}  (step {frame.raw_step})", footer=footer)


def _true_move(chain: str) -> str:
    from ecot_jax.text.chains import parse_chain

    return parse_chain(chain).move or "-" if chain else "-"

"""Offline evaluation of a checkpoint on a held-out split (synthetic or real Bridge data).

    python eval.py --checkpoint=runs/tiny/checkpoints [--data_root=data/synthetic] [--episodes=4] [--out=eval_out]
    python eval.py --checkpoint=ckpt/ecot-bridge --data_root=data/tensorflow_datasets --unnorm_key=bridge_orig

Writes OUT/report.json (action token accuracy, action L1/MSE per dim in normalised and real units,
per-tag exact match and token accuracy, box IoU/recall, gripper pixel error, chain parse failure
rate, tokens per step, steps/s) and OUT/episode_*.gif / *.png (boxes, predicted vs true gripper
points, the chain beside each frame). A missing synthetic --data_root is generated first.
"""

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TensorFlow only reads RLDS here

from absl import app, flags, logging

flags.DEFINE_string("checkpoint", None, "Checkpoint directory (a training run's or an imported one).")
flags.DEFINE_string("data_root", "data/synthetic", "Synthetic world (generated if missing) or a TFDS directory.")
flags.DEFINE_string("out", "eval_out", "Output directory for report.json and the images.")
flags.DEFINE_string("dataset", "bridge_orig", "TFDS dataset to evaluate on (its held-out split).")
flags.DEFINE_string("unnorm_key", None, "Statistics to un-normalise actions with (default: --dataset).")
flags.DEFINE_integer("episodes", 4, "Held-out episodes to evaluate (0 = all).")
flags.DEFINE_integer("batch_size", 8, "Frames per generation batch.")
flags.DEFINE_integer("max_new_tokens", None, "Token budget per frame (default 1024 with reasoning, 8 without).")
flags.DEFINE_string("dtype", None, "Compute dtype override, e.g. float32 on CPU.")
flags.DEFINE_integer("step", None, "Checkpoint step (default: latest).")
flags.DEFINE_integer("gif_episodes", 4, "Episodes to draw (GIF + PNGs).")
flags.mark_flags_as_required(["checkpoint"])
FLAGS = flags.FLAGS


def main(argv):
    del argv
    if not FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)
    from ecot_jax.eval.run import EvalSettings, evaluate

    settings = EvalSettings(checkpoint=FLAGS.checkpoint, data_root=FLAGS.data_root, out=FLAGS.out,
                            dataset=FLAGS.dataset, unnorm_key=FLAGS.unnorm_key, episodes=FLAGS.episodes or None,
                            batch_size=FLAGS.batch_size, max_new_tokens=FLAGS.max_new_tokens, dtype=FLAGS.dtype,
                            step=FLAGS.step, gif_episodes=FLAGS.gif_episodes)
    report = evaluate(settings)  # user errors become one `error:` paragraph in ecot_jax.cli
    print(json.dumps(report["metrics"], indent=1))
    print(f"report: {os.path.join(settings.out, 'report.json')}  images: {len(report['images'])}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    from ecot_jax import cli

    sys.exit(cli.run(cli.absl_main(main), prog="eval.py"))

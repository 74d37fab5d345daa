"""The word align stage (`ecot_jax.training.word_align`) on one init checkpoint, outside a config:
the projector alone trained to turn each patch into the LLM's embedding of the words naming what
covers it.

    python tools/word_align_probe.py --init runs/language_stage --out runs/word_align --steps 1500 [--where_weight 1]
    python tools/word_align_probe.py --init runs/language_stage --out runs/fresh_projector --steps 0   # the control

It prints the held-out share of object patches whose nearest colour and kind words are right (and,
with --where_weight, how often each token's patch row, column and gripper offset read right), and
writes the init with its projector replaced, for `train.py --config.init_checkpoint=OUT
--config.tower_pretrain.steps=0` and `tools/grounding_by_question.py --checkpoint OUT`. With
`--steps 0` it writes the fresh (or the init's) projector untrained, the control for the alignment.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads


def main(argv=None) -> int:
    from ecot_jax.training.stage_cache import add_settings_arguments
    from ecot_jax.training.word_align import AlignSettings

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--init", required=True, help="an init checkpoint (e.g. the language stage's)")
    parser.add_argument("--tokenizer", default=None, help="the tokenizer whose words the tokens take (default: the init's)")
    parser.add_argument("--out", required=True, help="where the init with the aligned projector goes (must not exist)")
    add_settings_arguments(parser, AlignSettings)
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)
    if Path(args.out).exists():
        parser.error(f"--out {args.out} exists; pick a new directory")

    from ecot_jax.checkpoints import Checkpointer, load_checkpoint
    from ecot_jax.text.tokenizer import load_tokenizer
    from ecot_jax.training.stage_cache import settings_from_args, write_checkpoint
    from ecot_jax.training.word_align import align_projector

    settings = settings_from_args(AlignSettings, args)
    params, meta = load_checkpoint(args.init)
    with Checkpointer(args.init) as source:
        tokenizer = load_tokenizer(args.tokenizer or source.tokenizer_dir)
    params, report = align_projector(params, meta, tokenizer, settings)
    write_checkpoint(args.out, params, meta, args.init, {"settings": dataclasses.asdict(settings), **report},
                     record="word_align.json")
    what = "aligned to the LLM's words" if settings.steps else "untrained (the control)"
    print(f"wrote {args.out}: {args.init} with its projector {what}; train on with "
          f"--config.init_checkpoint={args.out} --config.tower_pretrain.steps=0")
    print(json.dumps(report["after"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

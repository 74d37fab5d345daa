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

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads


def main(argv=None) -> int:
    from ecot_jax.training.stage_cache import parse_stage_args, stage_parser, write_stage_output
    from ecot_jax.training.word_align import AlignSettings

    parser = stage_parser(__doc__.split("\n\n")[0], AlignSettings, init_help="an init checkpoint (e.g. the language stage's)",
                          out_help="where the init with the aligned projector goes")
    parser.add_argument("--tokenizer", default=None, help="the tokenizer whose words the tokens take (default: the init's)")
    args, settings = parse_stage_args(parser, AlignSettings, argv)

    from ecot_jax.checkpoints import Checkpointer, load_checkpoint
    from ecot_jax.text.tokenizer import load_tokenizer
    from ecot_jax.training.word_align import align_projector

    params, meta = load_checkpoint(args.init)
    with Checkpointer(args.init) as source:
        tokenizer = load_tokenizer(args.tokenizer or source.tokenizer_dir)
    params, report = align_projector(params, meta, tokenizer, settings)
    write_stage_output(args, params, meta, settings, report, record="word_align.json")
    what = "aligned to the LLM's words" if settings.steps else "untrained (the control)"
    print(f"wrote {args.out}: {args.init} with its projector {what}; train on with "
          f"--config.init_checkpoint={args.out} --config.tower_pretrain.steps=0")
    print(json.dumps(report["after"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

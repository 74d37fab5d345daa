"""The language stage (`ecot_jax.training.language_stage`) on one init checkpoint, outside a
config: the LLM trained on text alone to answer the world's vision-language questions about scenes
written out as text.

    python tools/language_stage_probe.py --init data/probe_world/checkpoints/openvla-mini-KEY-towers-KEY \\
        --tokenizer data/probe_world/tokenizer --out runs/language_stage --steps 1200

It prints the held-out loss and answer-token accuracy per kind of question and writes the init with
its LLM replaced, which `train.py --config.init_checkpoint=OUT --config.tower_pretrain.steps=0`
trains on from there (the towers' pretraining is kept from --init), or `tools/word_align_probe.py`
aligns the projector to.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ecot_jax import quiet  # noqa: E402

quiet.configure(quiet.verbose_requested(sys.argv))  # before TensorFlow loads


def main(argv=None) -> int:
    from ecot_jax.training.language_stage import HELD_OUT_ROWS, LanguageSettings
    from ecot_jax.training.stage_cache import parse_stage_args, stage_parser, write_stage_output

    parser = stage_parser(__doc__.split("\n\n")[0], LanguageSettings, init_help="an init checkpoint (e.g. the vision stage's)",
                          out_help="where the init with the trained LLM goes")
    parser.add_argument("--tokenizer", required=True, help="the world's tokenizer directory")
    args, settings = parse_stage_args(parser, LanguageSettings, argv)
    if settings.rows <= HELD_OUT_ROWS:
        parser.error(f"--rows must exceed the {HELD_OUT_ROWS} held-out rows")

    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.text.tokenizer import load_tokenizer
    from ecot_jax.training.language_stage import train_language_stage

    params, meta = load_checkpoint(args.init)
    params, report = train_language_stage(params, meta, load_tokenizer(args.tokenizer), settings)
    write_stage_output(args, params, meta, settings, report, record="language_stage.json")
    print(f"wrote {args.out}: {args.init} with its LLM trained on the scenes as text; train on with "
          f"--config.init_checkpoint={args.out} --config.tower_pretrain.steps=0")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

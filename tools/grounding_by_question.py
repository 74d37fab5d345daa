"""Which vision-language questions does a checkpoint answer from its image? Grounding per question
kind, where `eval.py`'s `vlm_image_reliance` gives one number over every answer token.

    python tools/grounding_by_question.py --checkpoint runs/base_mini --step 1000 \\
        --data_root data/base_world --rows 512 [--json]

Each turn of the world's first --rows image conversations is scored on its own (one question, one
answer, the row's image), teacher-forced, with the row's own image and with the image of the row
half the list away (`image_reliance.own_and_other_image`), grouped by what the question asks
(`question_kind`). A kind whose answer the image alone decides (a colour, a box) but whose loss
does not rise with another scene's image is one the model answers from the text alone.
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

from ecot_jax.synthetic.vlm import question_kind  # noqa: E402  (the world's wording; the tests reach it here too)


def single_turns(examples, images: dict[int, np.ndarray]) -> dict[str, tuple[list, list]]:
    """`{kind: (conversations, images)}`: every (question, answer) turn of `examples` (VLMExamples,
    by index into `images`) as a one-turn conversation with its row's image."""
    grouped: dict[str, tuple[list, list]] = {}
    for index, image in images.items():
        turns = examples[index].turns
        for (_, question), (_, answer) in zip(turns[0::2], turns[1::2]):
            conversations, pictures = grouped.setdefault(question_kind(question), ([], []))
            conversations.append([("human", question), ("gpt", answer)])
            pictures.append(image)
    return grouped


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument("--data_root", required=True, help="the synthetic world (its vlm/llava_synthetic.json)")
    parser.add_argument("--rows", type=int, default=512, help="image conversations to score, from the JSON's start")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--json", action="store_true", help="print one JSON document instead of the table")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)

    from ecot_jax.data.sources import vlm_source
    from ecot_jax.eval.offline.image_reliance import own_and_other_image, read_vlm_images
    from ecot_jax.inference.policy import load_generator

    vlm_json = Path(args.data_root) / "vlm" / "llava_synthetic.json"
    if not vlm_json.is_file():
        parser.error(f"--data_root {args.data_root}: no vlm/llava_synthetic.json; pass a synthetic world")
    generator, meta = load_generator(args.checkpoint, step=args.step, dtype="auto")
    batcher = meta.token_batcher(generator.tokenizer, meta.training_row_tokens or 512)
    source = vlm_source(str(vlm_json), str(vlm_json.parent / "images"))
    wanted = [i for i, example in enumerate(source.examples) if example.image_path][:args.rows]
    images = read_vlm_images(source, wanted, generator.image_size)
    report = {"checkpoint": args.checkpoint, "step": meta.step, "rows": len(images), "kinds": {}}
    for kind, (conversations, pictures) in sorted(single_turns(source.examples, images).items()):
        if len(conversations) < 2:
            continue
        batches = (batcher.vlm(conversations[start:start + args.batch])
                   for start in range(0, len(conversations), args.batch))
        result = own_and_other_image(generator, batches, np.stack(pictures))
        if "VLM_ANSWER" not in result["tokens"]:
            continue
        report["kinds"][kind] = {"turns": len(conversations),
                                 **{metric: result[metric]["VLM_ANSWER"] for metric in result}}
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"{args.checkpoint} step {meta.step}: {len(images)} image conversations, each turn on its own")
    print(f"{'question':<10} {'turns':>6} {'tokens':>7} {'acc own':>8} {'acc other':>10} {'loss own':>9} {'loss increase':>14}")
    for kind, m in report["kinds"].items():
        print(f"{kind:<10} {m['turns']:>6} {m['tokens']:>7} {m['accuracy']:>8.3f} {m['accuracy_other_image']:>10.3f} "
              f"{m['loss']:>9.3f} {m['loss_increase']:>+14.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

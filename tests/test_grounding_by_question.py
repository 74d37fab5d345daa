"""tools/grounding_by_question.py: every question of a synthetic world gets a kind, each turn of a
conversation is scored on its own with its row's image, and the report counts every turn once."""

import doctest
import json
from pathlib import Path

import numpy as np


def test_every_turn_is_scored_once_under_its_question_kind(load_tool, random_checkpoint_dir, small_synthetic_world,
                                                            capsys):
    tool = load_tool("grounding_by_question")
    assert doctest.testmod(tool, verbose=False).failed == 0
    rows = json.loads((Path(small_synthetic_world) / "vlm" / "llava_synthetic.json").read_text())
    image_rows = [row for row in rows if "image" in row][:8]
    questions = [turn["value"].replace("<image>", "").strip() for row in image_rows
                 for turn in row["conversations"] if turn["from"] == "human"]
    # The tool's wording table knows every question the generator asks.
    assert all(tool.question_kind(q) != "other" for row in rows if "image" in row
               for q in (t["value"] for t in row["conversations"] if t["from"] == "human"))

    assert tool.main(["--checkpoint", str(random_checkpoint_dir), "--data_root", str(small_synthetic_world),
                      "--rows", "8", "--batch", "4", "--json"]) == 0
    printed = capsys.readouterr().out
    report = json.loads(printed[printed.index("{"):])
    assert report["rows"] == len(image_rows) >= 4
    expected = {}
    for q in questions:
        expected[tool.question_kind(q)] = expected.get(tool.question_kind(q), 0) + 1
    assert {kind: m["turns"] for kind, m in report["kinds"].items()} == {k: n for k, n in expected.items() if n >= 2}
    for m in report["kinds"].values():
        assert m["tokens"] > 0 and 0 <= m["accuracy"] <= 1 and np.isfinite(m["loss_increase"])
        assert np.isclose(m["loss_increase"], m["loss_other_image"] - m["loss"])


def test_a_multi_turn_row_becomes_one_conversation_per_turn_with_its_image(load_tool):
    tool = load_tool("grounding_by_question")

    class Row:
        turns = (("human", "What colour is the ball?"), ("gpt", "The ball is red."),
                 ("human", "How many objects are on the table?"), ("gpt", "There are two objects on the table."))

    image = np.full((4, 4, 3), 7, np.uint8)
    grouped = tool.single_turns([Row()], {0: image})
    assert sorted(grouped) == ["colour:ball", "count"]
    conversations, pictures = grouped["count"]
    assert conversations == [[("human", "How many objects are on the table?"),
                              ("gpt", "There are two objects on the table.")]]
    assert pictures[0] is image

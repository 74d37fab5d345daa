"""Reasoning chains: the `released` layout is byte-identical to the reference construction
(embodied-CoT `prismatic/vla/datasets/rlds/dataset.py` + `reasoning_dropout` in `datasets.py`),
checked against hand-written strings and against a literal re-statement of the reference
algorithm; parse(build(x)) == x for every layout; the parser never raises."""

import string

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ecot_jax.text.chains import LAYOUTS, Tag, build_chain, parse_chain, sample_dropped_tags

RECORD = {
    "task": "Put the spoon on the towel.",
    "plan": "Grab the spoon, move it to the towel, release.",
    "subtask": "Grab the spoon.",
    "subtask_reason": "The spoon must be held first.",
    "move": "move left down",
    "move_reason": "The spoon is left of and below the gripper.",
}
FEATURES = {
    "gripper_position": [[100, 120], [98, 118], [95, 115], [93, 110]],
    "bboxes": [[[0.8, "a towel", [10, 20, 60, 80]], [0.5, "the spoon", [70, 75, 90, 95]]], []],
    "move_primitive": ["move left down"] * 4,
}
HEAD = "TASK: Put the spoon on the towel. PLAN: Grab the spoon, move it to the towel, release."
REASONS = ("SUBTASK REASONING: The spoon must be held first. SUBTASK: Grab the spoon. "
           "MOVE REASONING: The spoon is left of and below the gripper. MOVE: move left down")
OBJECTS = "a towel [10, 20, 60, 80], the spoon [70, 75, 90, 95]"


def test_released_full_record_with_gripper_padding_past_the_end():
    assert build_chain(RECORD, FEATURES, 0) == (
        f"{HEAD} VISIBLE OBJECTS: {OBJECTS} {REASONS} GRIPPER POSITION: [100, 120, 98, 118, 95, 115, 93, 110, 93, 110]")
    assert build_chain(RECORD, FEATURES, 2) == (
        f"{HEAD} VISIBLE OBJECTS:  {REASONS} GRIPPER POSITION: [95, 115, 93, 110, 93, 110, 93, 110, 93, 110]")


def test_released_missing_boxes_and_gripper_keep_empty_tags_like_the_reference():
    # step 1: empty box list; no gripper_position key at all -> trailing "GRIPPER POSITION: ".
    no_gripper = {"bboxes": FEATURES["bboxes"]}
    assert build_chain(RECORD, no_gripper, 1) == f"{HEAD} VISIBLE OBJECTS:  {REASONS} GRIPPER POSITION: "
    # gripper_position null, bboxes null, and a step past the gripper track.
    assert build_chain(RECORD, {"gripper_position": None, "bboxes": None}, 0) == \
        f"{HEAD} VISIBLE OBJECTS:  {REASONS} GRIPPER POSITION: "
    assert build_chain(RECORD, FEATURES, 4) == f"{HEAD} VISIBLE OBJECTS:  {REASONS} GRIPPER POSITION: "
    assert build_chain(RECORD, None, 0) == f"{HEAD} VISIBLE OBJECTS:  {REASONS} GRIPPER POSITION: "


def test_numpy_features_print_like_json_values():
    as_numpy = {"gripper_position": np.array(FEATURES["gripper_position"]),
                "bboxes": [[(np.float32(0.8), "a towel", np.array([10, 20, 60, 80])),
                            (0.5, "the spoon", [np.int64(70), 75, 90, 95])]]}
    assert build_chain(RECORD, as_numpy, 0) == build_chain(RECORD, FEATURES, 0)


def test_strict_leaves_empty_tags_out():
    assert build_chain(RECORD, {"bboxes": FEATURES["bboxes"]}, 1, strict=True) == f"{HEAD} {REASONS}"
    assert build_chain(dict(RECORD, plan=None), FEATURES, 0, strict=True).startswith(
        "TASK: Put the spoon on the towel. VISIBLE OBJECTS: ")
    record = dict(RECORD, plan="  ")
    del record["move_reason"]
    assert build_chain(record, FEATURES, 0, strict=True) == (
        f"TASK: Put the spoon on the towel. VISIBLE OBJECTS: {OBJECTS} SUBTASK REASONING: The spoon must be held "
        "first. SUBTASK: Grab the spoon. MOVE: move left down GRIPPER POSITION: [100, 120, 98, 118, 95, 115, 93, 110, "
        "93, 110]")


def test_paper_and_naive_layouts():
    assert build_chain(RECORD, FEATURES, 0, layout="paper") == (
        f"{HEAD} {REASONS} GRIPPER POSITION: [100, 120] VISIBLE OBJECTS: {OBJECTS}")
    assert build_chain(RECORD, FEATURES, 3, layout="paper") == (
        f"{HEAD} {REASONS} GRIPPER POSITION: [93, 110] VISIBLE OBJECTS: ")
    assert build_chain(RECORD, FEATURES, 0, layout="naive") == (
        f"{HEAD} SUBTASK REASONING: The spoon must be held first. SUBTASK: Grab the spoon.")
    assert build_chain(RECORD, FEATURES, 0, layout="none") == ""
    assert build_chain(None, FEATURES, 0) == ""


def test_drop_tags_remove_whole_tags():
    chain = build_chain(RECORD, FEATURES, 0, drop_tags={Tag.VISIBLE_OBJECTS, "GRIPPER POSITION:", Tag.TASK})
    assert chain == f"PLAN: Grab the spoon, move it to the towel, release. {REASONS}"


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="'move'.*strict=True"):
        build_chain({k: v for k, v in RECORD.items() if k != "move"}, FEATURES, 0)
    with pytest.raises(ValueError, match="layout 'fancy'|Unknown chain layout 'fancy'"):
        build_chain(RECORD, FEATURES, 0, layout="fancy")
    with pytest.raises(ValueError, match="Unknown chain tag"):
        build_chain(RECORD, FEATURES, 0, drop_tags={"OBJECTS:"})
    for bad in (None, 5, ["a", "b"]):  # never `PLAN: None` / `PLAN: ['a', 'b']` training text
        with pytest.raises(ValueError, match=r"step 0: 'plan' must be a string, got"):
            build_chain(dict(RECORD, plan=bad), FEATURES, 0)
    with pytest.raises(ValueError, match=r"gripper_position'\]\[1\]"):
        build_chain(RECORD, {"gripper_position": [[1, 2], [3]]}, 0)


# --- the reference algorithm, re-stated literally (its "@" join/split, f-strings and str(list)) ----
REF_TAGS = ["TASK:", "PLAN:", "VISIBLE OBJECTS:", "SUBTASK REASONING:", "SUBTASK:", "MOVE REASONING:", "MOVE:",
            "GRIPPER POSITION:"]
REF_KEYS = {"TASK:": "task", "PLAN:": "plan", "VISIBLE OBJECTS:": "bboxes", "SUBTASK REASONING:": "subtask_reason",
            "SUBTASK:": "subtask", "MOVE REASONING:": "move_reason", "MOVE:": "move", "GRIPPER POSITION:": "gripper"}


def reference_reasoning(record, features, i, excluded=()):
    d = dict(record)
    d["gripper"] = ""
    if "gripper_position" in features and features["gripper_position"] is not None:
        if 0 <= i < len(features["gripper_position"]):
            future = []
            for j in range(5):
                if i + j < len(features["gripper_position"]):
                    future += features["gripper_position"][i + j]
                else:
                    future += future[-2:]
            d["gripper"] = str(future)
    d["bboxes"] = ""
    if "bboxes" in features and features["bboxes"] is not None:
        if 0 <= i < len(features["bboxes"]) and len(features["bboxes"][i]) > 0:
            d["bboxes"] = ", ".join([f"{name} {box!s}" for prob, name, box in features["bboxes"][i]])
    joined = "@".join(f"{tag}@{d[REF_KEYS[tag]]}" for tag in REF_TAGS)
    parts = joined.split("@")
    pairs = [(parts[k], parts[k + 1]) for k in range(0, len(parts), 2)]
    return " ".join(f"{t} {c}" for t, c in pairs if t not in excluded)


TEXT = st.text(alphabet=string.ascii_letters + string.digits + " .,'-!?", max_size=25)
COORD = st.integers(min_value=-5, max_value=300)
BOX = st.tuples(st.floats(0, 1), TEXT, st.lists(COORD, min_size=4, max_size=4))
RECORDS = st.fixed_dictionaries({k: TEXT for k in ("task", "plan", "subtask", "subtask_reason", "move", "move_reason")})
FEATURE_RECORDS = st.fixed_dictionaries({}, optional={
    "gripper_position": st.none() | st.lists(st.lists(COORD, min_size=2, max_size=2), max_size=7),
    "bboxes": st.none() | st.lists(st.lists(BOX.map(list), max_size=3), max_size=7),
})


@settings(max_examples=150, deadline=None)
@given(RECORDS, FEATURE_RECORDS, st.integers(-1, 8), st.sets(st.sampled_from(REF_TAGS)))
def test_released_equals_reference_restatement(record, features, step, excluded):
    assert build_chain(record, features, step, drop_tags=excluded) == reference_reasoning(record, features, step, excluded)


def expected_content(record, features, step, layout, strict):
    tags = LAYOUTS[layout].tags
    out = {}
    for key, tag in (("task", Tag.TASK), ("plan", Tag.PLAN), ("subtask_reason", Tag.SUBTASK_REASONING),
                     ("subtask", Tag.SUBTASK), ("move_reason", Tag.MOVE_REASONING), ("move", Tag.MOVE)):
        keep = tag in tags and not (strict and not record[key].strip())
        out[key] = record[key] if keep else None
    boxes = features.get("bboxes")
    objects = [(n, tuple(b)) for _, n, b in boxes[step]] if boxes and 0 <= step < len(boxes) else []
    out["objects"] = None if Tag.VISIBLE_OBJECTS not in tags or (strict and not objects) else objects
    track = features.get("gripper_position")
    points = []
    if track and 0 <= step < len(track):
        n = LAYOUTS[layout].gripper_points
        points = [tuple(track[min(step + j, len(track) - 1)]) for j in range(n)]
    out["gripper"] = None if Tag.GRIPPER_POSITION not in tags or (strict and not points) else points
    return out


@settings(max_examples=150, deadline=None)
@given(RECORDS, FEATURE_RECORDS, st.integers(-1, 8), st.sampled_from(sorted(LAYOUTS)), st.booleans())
def test_parse_inverts_build_for_every_layout(record, features, step, layout, strict):
    chain = build_chain(record, features, step, layout=layout, strict=strict)
    answer = f"{chain} ACTION: \ue000\ue001" if chain else "ACTION: \ue000\ue001"
    parsed = parse_chain(answer)
    assert parsed.content() == expected_content(record, features, step, layout, strict)
    assert parsed.action_text == "\ue000\ue001" and answer[slice(*parsed.action_span)] == "\ue000\ue001"
    if not strict:
        assert parsed.problems == [] and parse_chain(answer, layout=layout).problems == []


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=80) | st.text(alphabet="TASK:PLNVIBEORGMP[]0123, ", max_size=80))
def test_parser_never_raises_on_garbage(text):
    parsed = parse_chain(text)
    assert isinstance(parsed.problems, list)


def test_parser_on_truncated_and_malformed_output():
    full = build_chain(RECORD, FEATURES, 0) + " ACTION: \ue000\ue001"
    for cut in range(len(full)):
        parsed = parse_chain(full[:cut])
        if cut < full.index("ACTION:") + len("ACTION:"):
            assert any("ACTION" in p for p in parsed.problems) or not parsed.tags
    parsed = parse_chain(full[:full.index(" MOVE REASONING:")])
    assert parsed.subtask == "Grab the spoon." and parsed.objects == [("a towel", (10, 20, 60, 80)), ("the spoon", (70, 75, 90, 95))]
    assert parsed.move is None and "no ACTION: tag" in parsed.problems

    bad = parse_chain("junk TASK: a TASK: b VISIBLE OBJECTS: cup [1, 2, 3] GRIPPER POSITION: [1, 2, 3] PLAN: p ACTION: x")
    assert bad.task == "a" and bad.plan == "p" and bad.gripper == [(1, 2)] and bad.objects == []
    text = " | ".join(bad.problems)
    for needle in ("text before the first tag", "duplicate tag TASK:", "VISIBLE OBJECTS: cannot read", "odd number"):
        assert needle in text
    assert any("out of order" in p for p in parse_chain("PLAN: p TASK: t ACTION: x", layout="released").problems)
    assert parse_chain("SUBTASK: s ACTION: x").task is None  # "TASK:" inside "SUBTASK:" is not a tag


def test_dropout_is_seeded_per_example_and_has_the_right_rate():
    a = [sample_dropped_tags(0.5, seed=7, example_key=("ep", k)) for k in range(2000)]
    assert a == [sample_dropped_tags(0.5, seed=7, example_key=("ep", k)) for k in range(2000)]
    assert a != [sample_dropped_tags(0.5, seed=8, example_key=("ep", k)) for k in range(2000)]
    rate = np.mean([len(d) for d in a]) / len(LAYOUTS["released"].tags)
    assert abs(rate - 0.5) < 0.03
    assert sample_dropped_tags(0.0, 1, "x") == frozenset()
    assert sample_dropped_tags(1.0, 1, "x") == frozenset(LAYOUTS["released"].tags)
    assert sample_dropped_tags(0.3, 1, "x", layout="naive") <= frozenset(LAYOUTS["naive"].tags)
    with pytest.raises(ValueError, match="dropout probability"):
        sample_dropped_tags(1.5, 1, "x")

"""The held-out splits of the generalisation suites, decided once, here.

Everything the training data may contain is defined against these sets, and every generator of
training data (the synthetic Bridge / fractal / taco episodes, the VLM rows) draws its scenes and
instructions through `ecot_jax.sim.tasks`, which respects them. The suites (after the ECoT
paper's evaluation categories) then test exactly what training never showed:

- `unseen_objects`: colour x kind combinations that never occur in training, not even as a
  distractor or in a VLM question (`HELD_OUT_OBJECTS`). Every colour and every kind alone does
  occur in training, with other partners.
- `unseen_instructions`: phrasing templates never used in training (`HELD_OUT_TEMPLATES`); the
  objects are named as in training.
- `clutter`: more objects on the table than training ever had (`CLUTTER_OBJECTS` vs
  `TRAIN_OBJECTS`).
- `spatial`: the target is named only by a relation, "the block left of the bowl", "the ball
  nearest the plate". Learnable in principle: training contains relational instructions too
  (about a third of the episodes), with every relation and every anchor kind, but only in the
  relation x anchor pairs of `TRAIN_RELATIONS`; the suite uses the other pairs
  (`HELD_OUT_RELATIONS`) on new scenes. So the suite asks for a new composition of known words
  and known geometry, not for a word never seen.
- `view="ood"`: the main camera at a pose no training episode used (`VIEWS["ood"]`, far outside
  the per-episode jitter of `VIEWS["train"]`).

Relations are in the robot frame (x forward, y left): "left of A" = larger y than A.

>>> ("purple", "block") in HELD_OUT_OBJECTS, ("purple", "ball") in HELD_OUT_OBJECTS
(True, False)
>>> match_instruction("put the red block in the blue bowl")
('put {t} {p} {c}', 'the red block', 'the blue bowl')
>>> match_instruction("can you put the red block in the blue bowl?")[0] in HELD_OUT_TEMPLATES
True
>>> parse_relational("the ball nearest the plate")
('ball', 'nearest', 'plate')
"""

from __future__ import annotations

import dataclasses
import re

from ecot_jax.sim.world import COLOURS, CONTAINER_KINDS, PICKABLE_KINDS

# ----------------------------------------------------------------------------- objects
# One held-out partner per kind and at most one per colour: a pickable and a container each
# for the two halves of the suite (unseen target, unseen destination).
HELD_OUT_OBJECTS = frozenset({("purple", "block"), ("orange", "ball"),
                              ("green", "bowl"), ("yellow", "plate")})
ALL_OBJECTS = frozenset((c, k) for c in COLOURS for k in PICKABLE_KINDS + CONTAINER_KINDS)
TRAIN_OBJECTS_SET = ALL_OBJECTS - HELD_OUT_OBJECTS

# ----------------------------------------------------------------------------- clutter
TRAIN_OBJECTS = (3, 5)         # objects per training scene (min, max)
CLUTTER_OBJECTS = (6, 7)       # the clutter suite: always more than training's maximum

# ------------------------------------------------------------------------ instructions
# {t} target phrase, {c} container phrase, {p} "in" (bowl) / "on" (plate).
TRAIN_TEMPLATES = ("put {t} {p} {c}", "place {t} {p} {c}", "move {t} to {c}",
                   "pick up {t} and put it {p} {c}")
HELD_OUT_TEMPLATES = ("can you put {t} {p} {c}?", "grab {t} and drop it {p} {c}",
                      "{t} goes {p} {c}", "transfer {t} to {c}")
# RT-1 style instruction of the synthetic fractal data (no articles): a training phrasing too.
FRACTAL_TEMPLATE = "place {t} {p} {c}"      # with "into"/"onto" and bare "red block" phrases

# --------------------------------------------------------------------------- relations
RELATIONS = ("left of", "right of", "nearest", "farthest from")
ANCHOR_KINDS = CONTAINER_KINDS
TRAIN_RELATIONS = frozenset({("left of", "bowl"), ("right of", "plate"),
                             ("nearest", "bowl"), ("farthest from", "plate")})
HELD_OUT_RELATIONS = frozenset((r, a) for r in RELATIONS for a in ANCHOR_KINDS) - TRAIN_RELATIONS
RELATIONAL_SHARE = 0.35        # share of training episodes with a relational target phrase


# ------------------------------------------------------------------------------ views
@dataclasses.dataclass(frozen=True)
class CameraPose:
    """Nominal pose of the main (image_0) camera; episodes jitter it (`cameras.py`)."""

    eye: tuple[float, float, float]
    target: tuple[float, float, float]
    focal: float


VIEWS = {
    "train": CameraPose(eye=(-0.05, 0.0, 0.45), target=(0.36, 0.0, 0.05), focal=250.0),
    # 24 cm to the robot's left and lower, looking across the table: 8x the jitter away.
    "ood": CameraPose(eye=(0.02, 0.24, 0.40), target=(0.36, -0.02, 0.03), focal=250.0),
}


def check_view(view: str) -> str:
    if view not in VIEWS:
        raise ValueError(f"unknown camera view {view!r}; choose one of {sorted(VIEWS)}")
    return view


# ------------------------------------------------------------------------------ parsing
_COLOUR = "|".join(COLOURS)
_KIND = "|".join(PICKABLE_KINDS + CONTAINER_KINDS)
_PLAIN = rf"the (?:{_COLOUR}) (?:{_KIND})"
_RELATIONAL = (rf"the (?P<kind>{'|'.join(PICKABLE_KINDS)}) (?P<rel>{'|'.join(RELATIONS)}) "
               rf"the (?P<anchor>{'|'.join(ANCHOR_KINDS)})")
_TARGET = rf"(?:{_PLAIN}|the (?:{'|'.join(PICKABLE_KINDS)}) (?:{'|'.join(RELATIONS)}) the (?:{'|'.join(ANCHOR_KINDS)}))"


def _template_regex(template: str) -> re.Pattern:
    pattern = re.escape(template)
    pattern = pattern.replace(re.escape("{t}"), f"(?P<t>{_TARGET})")
    pattern = pattern.replace(re.escape("{c}"), f"(?P<c>{_PLAIN})")
    pattern = pattern.replace(re.escape("{p}"), "(?:in|on)")
    return re.compile(f"^{pattern}$")


_REGEXES = {t: _template_regex(t) for t in TRAIN_TEMPLATES + HELD_OUT_TEMPLATES}


def match_instruction(instruction: str) -> tuple[str, str, str] | None:
    """(template, target phrase, container phrase) of an instruction the task samplers write,
    or None when no known template matches it."""
    for template, regex in _REGEXES.items():
        found = regex.match(instruction)
        if found:
            return template, found["t"], found["c"]
    return None


def parse_relational(target_phrase: str) -> tuple[str, str, str] | None:
    """(kind, relation, anchor kind) of a relational target phrase, else None."""
    found = re.fullmatch(_RELATIONAL, target_phrase)
    return None if found is None else (found["kind"], found["rel"], found["anchor"])


def held_out_mentions(text: str) -> list[str]:
    """Held-out colour x kind pairs that `text` names ("purple block", "the block is purple")."""
    lowered = text.lower()
    found = []
    for colour, kind in sorted(HELD_OUT_OBJECTS):
        if re.search(rf"\b{colour} {kind}", lowered) or re.search(rf"\b{kind} is {colour}\b", lowered):
            found.append(f"{colour} {kind}")
    return found

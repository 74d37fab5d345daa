"""Tasks (a scene, which object goes where, the instruction) and the suites that sample them.

Owns what an episode asks for; `splits.py` owns what is held out. `sample_task(rng, "training")`
is the training-data distribution (`in_distribution` draws from the same one on other seeds);
every other suite changes exactly one thing. `make_suite(name, view)` gives the deterministic
`(seed, task)` list of a suite; seeds of a suite never produce a training episode's stream.

>>> task = sample_task(np.random.default_rng(0), "spatial")
>>> parse_relational(match_instruction(task.instruction)[1]) is not None
True
>>> [s for s, _ in make_suite("clutter", "ood", episodes=3)]
[0, 1, 2]
>>> len(make_suite("clutter", episodes=1)[0][1].scene.objects) >= 6
True
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ecot_jax.sim import splits
from ecot_jax.sim.splits import (CLUTTER_OBJECTS, HELD_OUT_OBJECTS, HELD_OUT_RELATIONS,
                                 HELD_OUT_TEMPLATES, RELATIONAL_SHARE, TRAIN_OBJECTS,
                                 TRAIN_RELATIONS, TRAIN_TEMPLATES, match_instruction,
                                 parse_relational)
from ecot_jax.sim.world import (CONTAINER_KINDS, PICKABLE_KINDS, Scene, TableObject,
                                assign_colours, compose_scene, sample_scene)

SUITES = ("in_distribution", "unseen_objects", "unseen_instructions", "clutter", "spatial")
DISTRIBUTIONS = ("training",) + SUITES
_SUITE_CODES = {name: 100 + i for i, name in enumerate(SUITES)}
RELATION_MARGIN = 0.03     # m: a relation must hold (and fail for the others) by this much


@dataclasses.dataclass(frozen=True)
class Task:
    """What one episode asks: move `scene.objects[target_index]` in/on `[container_index]`."""

    scene: Scene
    target_index: int
    container_index: int
    instruction: str
    suite: str = "training"

    @property
    def target(self) -> TableObject:
        return self.scene.objects[self.target_index]

    @property
    def container(self) -> TableObject:
        return self.scene.objects[self.container_index]


def preposition(container: TableObject) -> str:
    return "in" if container.kind == "bowl" else "on"


def _instruct(rng, templates, target_phrase: str, container: TableObject) -> str:
    template = templates[int(rng.integers(len(templates)))]
    return template.format(t=target_phrase, c=container.phrase, p=preposition(container))


def resolve_relation(objects, kind: str, relation: str, anchor: TableObject) -> int | None:
    """Index of the one `kind` object that `relation` to `anchor` names, with RELATION_MARGIN
    to spare against every other `kind` object; None when the relation is ambiguous."""
    candidates = [i for i, o in enumerate(objects) if o.kind == kind and o is not anchor]
    if len(candidates) < 2:
        return None      # with a single candidate the kind alone would name it
    ax, ay = anchor.position[0], anchor.position[1]
    if relation in ("left of", "right of"):
        sign = 1.0 if relation == "left of" else -1.0
        offsets = {i: sign * (objects[i].position[1] - ay) for i in candidates}
        inside = [i for i in candidates if offsets[i] > RELATION_MARGIN]
        outside = [i for i in candidates if offsets[i] < -RELATION_MARGIN]
        return inside[0] if len(inside) == 1 and len(outside) == len(candidates) - 1 else None
    distances = sorted((float(np.hypot(objects[i].position[0] - ax, objects[i].position[1] - ay)), i)
                       for i in candidates)
    if relation == "farthest from":
        distances = distances[::-1]
    (first, index), (second, _) = distances[0], distances[1]
    return index if abs(first - second) > RELATION_MARGIN else None


def _plain_task(rng, scene: Scene, templates, suite: str, target_filter=None) -> Task:
    pickables = [i for i, o in enumerate(scene.objects) if not o.is_container
                 and (target_filter is None or target_filter(o))]
    containers = [i for i, o in enumerate(scene.objects) if o.is_container]
    target = pickables[int(rng.integers(len(pickables)))]
    container = containers[int(rng.integers(len(containers)))]
    instruction = _instruct(rng, templates, scene.objects[target].phrase, scene.objects[container])
    return Task(scene, target, container, instruction, suite)


def _relational_task(rng, pairs, suite: str, max_tries: int = 200) -> Task:
    """A scene with two or more objects of the target kind and exactly one of the anchor kind,
    the target named only by its relation to the anchor."""
    pairs = sorted(pairs)
    relation, anchor_kind = pairs[int(rng.integers(len(pairs)))]   # uniform over the pairs
    kind = str(rng.choice(PICKABLE_KINDS))
    for _ in range(max_tries):
        other_container = [k for k in CONTAINER_KINDS if k != anchor_kind]
        kinds = [kind, kind, anchor_kind]
        if rng.uniform() < 0.5:
            kinds.append(str(rng.choice(other_container)))
        while len(kinds) < int(rng.integers(TRAIN_OBJECTS[0] + 1, TRAIN_OBJECTS[1] + 1)):
            kinds.append(str(rng.choice(PICKABLE_KINDS + tuple(other_container))))
        scene = compose_scene(rng, kinds, assign_colours(rng, kinds, HELD_OUT_OBJECTS))
        anchor = next(o for o in scene.objects if o.kind == anchor_kind)
        target = resolve_relation(scene.objects, kind, relation, anchor)
        if target is None:
            continue
        containers = [i for i, o in enumerate(scene.objects) if o.is_container]
        container = containers[int(rng.integers(len(containers)))]
        phrase = f"the {kind} {relation} the {anchor_kind}"
        instruction = _instruct(rng, TRAIN_TEMPLATES, phrase, scene.objects[container])
        return Task(scene, target, container, instruction, suite)
    raise RuntimeError(f"no unambiguous scene for {kind!r} {relation!r} {anchor_kind!r} in {max_tries} tries")


def _unseen_object_task(rng) -> Task:
    """The target (and half the time the destination) is a held-out colour x kind pair."""
    held_pickables = sorted(p for p in HELD_OUT_OBJECTS if p[1] in PICKABLE_KINDS)
    held_containers = sorted(p for p in HELD_OUT_OBJECTS if p[1] in CONTAINER_KINDS)
    t_colour, t_kind = held_pickables[int(rng.integers(len(held_pickables)))]
    if rng.uniform() < 0.5:
        c_colour, c_kind = held_containers[int(rng.integers(len(held_containers)))]
        fixed = {0: t_colour, 1: c_colour}
    else:
        c_kind = str(rng.choice(CONTAINER_KINDS))
        fixed = {0: t_colour}
    count = int(rng.integers(TRAIN_OBJECTS[0], TRAIN_OBJECTS[1] + 1))
    kinds = [t_kind, c_kind] + [str(rng.choice(PICKABLE_KINDS + CONTAINER_KINDS))
                                for _ in range(count - 2)]
    # Distractors are training pairs: only the named objects are new.
    exclude = HELD_OUT_OBJECTS - {(t_colour, t_kind), (fixed.get(1), c_kind)}
    colours = assign_colours(rng, kinds, exclude, fixed=fixed)
    target_obj = TableObject(t_kind, t_colour, (0.0, 0.0, 0.0))
    container_obj = TableObject(c_kind, colours[1], (0.0, 0.0, 0.0))
    scene = compose_scene(rng, kinds, colours)
    target = next(i for i, o in enumerate(scene.objects) if (o.colour, o.kind) == (t_colour, t_kind))
    container = next(i for i, o in enumerate(scene.objects)
                     if (o.colour, o.kind) == (container_obj.colour, container_obj.kind))
    instruction = _instruct(rng, TRAIN_TEMPLATES, target_obj.phrase, scene.objects[container])
    return Task(scene, target, container, instruction, "unseen_objects")


def _clutter_scene(rng) -> Scene:
    count = int(rng.integers(CLUTTER_OBJECTS[0], CLUTTER_OBJECTS[1] + 1))
    while True:
        kinds = [str(rng.choice(PICKABLE_KINDS)), str(rng.choice(CONTAINER_KINDS))]
        # Clutter is mostly small things: a table full of bowls would leave no room to place.
        kinds += [str(rng.choice(PICKABLE_KINDS + CONTAINER_KINDS, p=[0.4, 0.4, 0.1, 0.1]))
                  for _ in range(count - 2)]
        if max(kinds.count(k) for k in kinds) <= 4:    # 5 training colours per kind
            break
    colours = assign_colours(rng, kinds, HELD_OUT_OBJECTS, distinct=count <= 6)
    return compose_scene(rng, kinds, colours, max_tries=400)


def training_scene(rng: np.random.Generator) -> Scene:
    """A scene as training data has them (no held-out pairs; for VLM rows and plain tasks)."""
    return sample_scene(rng, *TRAIN_OBJECTS, exclude=HELD_OUT_OBJECTS)


def sample_task(rng: np.random.Generator, distribution: str = "training") -> Task:
    """One task of `distribution` ("training" or a suite name)."""
    if distribution in ("training", "in_distribution"):
        if rng.uniform() < RELATIONAL_SHARE:
            return _relational_task(rng, TRAIN_RELATIONS, distribution)
        return _plain_task(rng, training_scene(rng), TRAIN_TEMPLATES, distribution)
    if distribution == "unseen_instructions":
        return _plain_task(rng, training_scene(rng), HELD_OUT_TEMPLATES, distribution)
    if distribution == "spatial":
        return _relational_task(rng, HELD_OUT_RELATIONS, distribution)
    if distribution == "unseen_objects":
        return _unseen_object_task(rng)
    if distribution == "clutter":
        return _plain_task(rng, _clutter_scene(rng), TRAIN_TEMPLATES, distribution)
    raise ValueError(f"unknown task distribution {distribution!r}; choose one of {DISTRIBUTIONS}")


def suite_task(suite: str, seed: int) -> Task:
    """The task of `suite` at `seed` (its own stream: never a training episode's)."""
    if suite not in _SUITE_CODES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {SUITES}")
    return sample_task(np.random.default_rng([_SUITE_CODES[suite], int(seed)]), suite)


def make_suite(name: str, view: str = "train", episodes: int = 50,
               first_seed: int = 0) -> list[tuple[int, Task]]:
    """The `(seed, task)` pairs of one suite; run them in `TabletopEnv(view=view)` with
    `env.reset(seed, task)`. Deterministic: the same arguments give the same tasks."""
    splits.check_view(view)
    return [(seed, suite_task(name, seed)) for seed in range(first_seed, first_seed + episodes)]


def describe_split(task: Task) -> dict:
    """What a task's instruction is made of (template, target phrase, relation), for checks."""
    matched = match_instruction(task.instruction)
    if matched is None:
        raise ValueError(f"instruction {task.instruction!r} matches no known template")
    template, target_phrase, container_phrase = matched
    return {"template": template, "target": target_phrase, "container": container_phrase,
            "relation": parse_relational(target_phrase)}

"""Task samplers and suites (`ecot_jax.sim.tasks`) against the held-out splits (`splits.py`):
the training distribution never draws a held-out object, template or relation, and each suite
changes exactly the one thing it is named after."""

from __future__ import annotations

import numpy as np
import pytest

from ecot_jax.sim import splits
from ecot_jax.sim.tasks import (SUITES, describe_split, make_suite, resolve_relation,
                                sample_task, suite_task)


def _pairs(task):
    return {(o.colour, o.kind) for o in task.scene.objects}


def _check_task(task):
    """A task names its target and container unambiguously and its target is pickable."""
    split = describe_split(task)
    assert not task.target.is_container and task.container.is_container
    assert split["container"] == task.container.phrase
    names = [o.phrase for o in task.scene.objects]
    assert len(set(names)) == len(names)                       # every object has its own name
    if split["relation"] is None:
        assert split["target"] == task.target.phrase
    else:
        kind, relation, anchor_kind = split["relation"]
        anchors = [o for o in task.scene.objects if o.kind == anchor_kind]
        assert len(anchors) == 1 and kind == task.target.kind
        assert resolve_relation(task.scene.objects, kind, relation, anchors[0]) == task.target_index
    return split


def test_training_distribution_respects_every_split():
    relations, templates, counts = set(), set(), set()
    for index in range(1500):
        task = sample_task(np.random.default_rng([9, index]), "training")
        split = _check_task(task)
        assert not _pairs(task) & splits.HELD_OUT_OBJECTS
        assert split["template"] in splits.TRAIN_TEMPLATES
        if split["relation"] is not None:
            relations.add(split["relation"][1:])
        templates.add(split["template"])
        counts.add(len(task.scene.objects))
    assert relations == set(splits.TRAIN_RELATIONS)              # every training relation occurs
    assert templates == set(splits.TRAIN_TEMPLATES)
    assert counts == set(range(splits.TRAIN_OBJECTS[0], splits.TRAIN_OBJECTS[1] + 1))
    # Every colour and every kind alone does occur in training.
    seen = set().union(*(_pairs(sample_task(np.random.default_rng([9, i]))) for i in range(300)))
    assert seen == splits.TRAIN_OBJECTS_SET


@pytest.mark.parametrize("suite", SUITES)
def test_each_suite_changes_only_its_own_factor(suite):
    for seed, task in make_suite(suite, episodes=60):
        split = _check_task(task)
        held = _pairs(task) & splits.HELD_OUT_OBJECTS
        count = len(task.scene.objects)
        if suite == "unseen_objects":
            assert (task.target.colour, task.target.kind) in splits.HELD_OUT_OBJECTS
            assert held <= {(task.target.colour, task.target.kind),
                            (task.container.colour, task.container.kind)}
        else:
            assert not held
        in_training_template = split["template"] in splits.TRAIN_TEMPLATES
        assert in_training_template == (suite != "unseen_instructions")
        assert (count > splits.TRAIN_OBJECTS[1]) == (suite == "clutter")
        if suite == "spatial":
            assert split["relation"][1:] in splits.HELD_OUT_RELATIONS
        elif suite != "in_distribution":
            assert split["relation"] is None


def test_suites_are_deterministic_per_seed_and_apart_from_training():
    first = make_suite("spatial", "ood", episodes=5, first_seed=10)
    assert first == make_suite("spatial", "train", episodes=5, first_seed=10)
    assert [s for s, _ in first] == list(range(10, 15))
    assert suite_task("in_distribution", 3) != suite_task("in_distribution", 4)
    assert suite_task("in_distribution", 3) != sample_task(np.random.default_rng(3))
    with pytest.raises(ValueError, match="unknown suite 'nope'"):
        suite_task("nope", 0)
    with pytest.raises(ValueError, match="unknown camera view 'side'"):
        make_suite("clutter", "side")

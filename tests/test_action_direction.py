"""tools/action_direction.py: which way a policy's action tokens move, teacher-forced, on a world's
own recorded training states. Its frames must be the training frames with the expert's labels
and phases; a policy that knows the way must score +1 and one that does not 0; on a checkpoint
the distributions must be those the model gives its action tokens."""

import doctest

import numpy as np

from ecot_jax.sim.env import TabletopEnv
from ecot_jax.sim.expert import record_episode


def test_the_frames_are_the_recorded_training_frames_with_the_experts_labels_and_phases(load_tool,
                                                                                     small_synthetic_world):
    replay, tool = load_tool("replay_check"), load_tool("action_direction")
    specs = replay.training_episode_specs(small_synthetic_world, 2)
    frames = tool.recorded_frames(specs)
    recorded = [record_episode(TabletopEnv(render=False), s.seed, s.task) for s in specs]
    # the frames training reads: each episode but its first ("wait") and last ("done") step
    labels = np.concatenate([episode.actions[1:-1] for episode in recorded])
    assert len(frames) == len(labels)
    assert np.allclose(np.stack([f.label for f in frames]), labels)
    assert frames[0].phase == "approach" and {"descend", "grasp", "carry", "release"} <= {f.phase for f in frames}
    assert all(f.chain == "" for f in frames) and frames[0].instruction == recorded[0].instruction
    first = TabletopEnv().reset(specs[0].seed, specs[0].task)
    # the recorded "wait" step does not move, so the first scored frame shows the start; the next one moved
    assert np.array_equal(frames[0].image, first.image_0) and not np.array_equal(frames[1].image, first.image_0)
    with_chains = tool.recorded_frames(specs[:1], chain_layout="released")
    assert all(f.chain.startswith("TASK:") and "MOVE:" in f.chain for f in with_chains)


def test_a_policy_that_knows_the_way_scores_one_and_a_blind_one_zero(load_tool):
    tool = load_tool("action_direction")
    values = np.linspace(-1.0, 1.0, 9)                           # bin values; 0.0 is the zero action
    labels = np.array([[1.0, -0.5, 0.0], [-1.0, 0.0, 0.5], [0.0, 0.0, -1.0]])
    phases = np.array(["approach", "carry", "descend"])

    def summary(probabilities):       # f[N, 3, 9]
        toward, away = {}, {}
        for which in ("own", "other"):
            masses = [tool.way_mass(probabilities[:, k], values, 0.0, labels[:, k]) for k in range(3)]
            toward[which] = np.stack([m[0] for m in masses], 1)
            away[which] = np.stack([m[1] for m in masses], 1)
        return tool.summarise(phases, toward, away)

    knowing = (values[None, None] == labels[..., None]).astype(float)
    blind = np.full((3, 3, 9), 1 / 9)
    assert summary(knowing)["steering"] == {"frames": 3, "margin": 1.0, "margin_other_image": 1.0}
    assert summary(blind)["steering"]["margin"] == 0.0
    wrong_way = (values[None, None] == -labels[..., None]).astype(float)
    assert summary(wrong_way)["steering"]["margin"] == -1.0
    cells = summary(knowing)["per_phase"]
    assert set(cells["approach"]) == {"x", "y"} and set(cells["descend"]) == {"z"}   # only moving labels count
    assert cells["descend"]["z"]["toward"] == 1.0 and cells["descend"]["z"]["away"] == 0.0


def test_a_checkpoint_is_scored_with_its_own_action_token_distributions(load_tool, small_synthetic_world,
                                                                         random_checkpoint_dir):
    from ecot_jax.eval.closed_loop.evaluate import WORLD_DATASET
    from ecot_jax.eval.offline.image_reliance import (action_token_probabilities, jitted_text_logits,
                                                      teacher_forced_hits)
    from ecot_jax.inference.generation import prepare_images
    from ecot_jax.inference.policy import load_policy

    replay, tool = load_tool("replay_check"), load_tool("action_direction")
    summary = tool.measure(str(random_checkpoint_dir), small_synthetic_world, episodes=1)
    frames = tool.recorded_frames(replay.training_episode_specs(small_synthetic_world, 1), chain_layout="released")
    assert summary["frames"] == len(frames) and summary["episodes"] == 1
    for cells in summary["per_phase"].values():
        for c in cells.values():
            assert 0.0 <= c["toward"] + c["away"] <= 1.0 + 1e-5
    assert -1.0 <= summary["steering"]["margin"] <= 1.0 and summary["steering"]["frames"] > 0

    policy = load_policy(str(random_checkpoint_dir), dataset=WORLD_DATASET)
    generator, meta = policy.generator, policy.meta
    rows = frames[:4]
    from ecot_jax.data.normalization import normalize_actions

    actions = normalize_actions(np.stack([f.label for f in rows]), policy.action_stats)
    images = prepare_images([f.image for f in rows], generator.image_size)
    batcher = meta.token_batcher(generator.tokenizer, meta.training_row_tokens or 512)
    probabilities = action_token_probabilities(generator, batcher, [f.instruction for f in rows],
                                               [f.chain for f in rows], actions, images)
    assert probabilities.shape == (4, 7, generator.action_tokenizer.n_bins)
    assert np.allclose(probabilities.sum(-1), 1.0, atol=1e-5)
    # against the teacher-forced cross-entropy over the whole vocabulary at the same slots: the
    # label's probability among the action ids alone is at least its probability among all ids
    ids = generator.action_tokenizer.encode(actions)
    batch = batcher.robot([f.instruction for f in rows], [f.chain for f in rows], ids)
    _, scored, ce = teacher_forced_hits(jitted_text_logits(generator.sampler.model), generator.sampler.params,
                                        batch, images)["ACTION"]
    label_p = np.take_along_axis(probabilities, (ids - generator.action_tokenizer.first_id)[..., None], -1)[..., 0]
    assert scored == ids.size and -np.log(label_p).sum() <= ce + 1e-3


def test_the_tool_examples_pass(load_tool):
    result = doctest.testmod(load_tool("action_direction"))
    assert result.attempted >= 2 and result.failed == 0

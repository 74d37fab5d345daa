"""The stop-at-action rule: a row ends at its seventh action token after ` ACTION:`, EOS or not.

The model here never emits EOS (its EOS logit is removed by the sampling rule), so without the
rule every row runs to the token budget; with it, every decoding strategy (one token a step,
speculative, a forced whole chain) stops exactly at the action, with the same tokens up to there
as plain greedy decoding of the memorised demo model.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from ecot_jax.inference.action_stop import ActionStop
from ecot_jax.inference.generation import ChainGenerator, prepare_images
from ecot_jax.inference.sampler import Sampler
from ecot_jax.inference.samplers import Greedy
from ecot_jax.testing.random_checkpoint import demo_checkpoint

BUDGET = 160


@dataclasses.dataclass(frozen=True)
class GreedyNeverEos:
    """Greedy over every token but EOS: a model that never ends its answer by itself."""

    eos_id: int

    def __call__(self, logits, rng):
        return Greedy()(logits.at[..., self.eos_id].set(-jnp.inf), rng)

    def probs(self, logits):
        return Greedy().probs(logits.at[..., self.eos_id].set(-jnp.inf))


@pytest.mark.parametrize("marker", [(7, 8), (7, 7, 8), (7, 8, 7), (9,), ()])
def test_the_traced_automaton_is_the_host_one(marker):
    stop = ActionStop(marker=marker, first_id=100, last_id=103, dims=3)
    rng = np.random.default_rng(len(marker))
    ids = rng.choice([7, 8, 9, 5, 100, 101, 103, 104], size=(6, 40))
    for row in range(0, 6, 2):  # half the rows hold the whole marker (after a partial one in row 0)
        ids[row, 3 + row:3 + row + len(marker)] = marker
    ids[0, 1:1 + max(len(marker) - 1, 0)] = marker[:-1]
    host = np.array([stop.run(row) for row in ids])
    state, traced = jnp.zeros(6, jnp.int32), []
    for column in ids.T:
        state = stop.advance(state, jnp.asarray(column, jnp.int32))
        traced.append(state)
    np.testing.assert_array_equal(np.stack(traced, 1), host)
    assert host.max() == stop.final  # the sequences reach the end, so the test covers it
    # KMP: an interrupted match restarts where the text allows ([7, 7, 8] inside 7 7 7 8).
    if marker == (7, 7, 8):
        assert stop.run([7, 7, 7, 8])[-1] == 3 and stop.start([5, 7, 7, 8]) == 3


@pytest.fixture(scope="module")
def generators(demo_base_policy):
    greedy = demo_base_policy.generator
    sampler = Sampler(greedy.sampler.model, greedy.sampler.params, max_new_tokens=BUDGET,
                      rule=GreedyNeverEos(greedy.sampler.eos_id))
    never_eos = ChainGenerator(sampler, greedy.tokenizer, prompt_style=greedy.batcher.prompt_style,
                               chain_layout=greedy.chain_layout)
    return greedy, never_eos


def ends_at_the_action(generator, generation) -> bool:
    """The answer's stop state reaches `final` at its last token and not before."""
    prefix_ids = generator.batcher.inference_prompt("x", generation.forced_prefix)[
        len(generator.batcher.inference_prompt("x", "")):]
    states = generator.stop.run(generation.generated_ids, generator.stop.start(prefix_ids))
    return states[-1] == generator.stop.final and (len(states) < 2 or states[-2] < generator.stop.final)


def test_a_model_that_never_emits_eos_yields_exactly_seven_action_tokens(generators):
    greedy, never_eos = generators
    _, examples = demo_checkpoint()
    images = np.stack([e.image for e in examples])
    instructions = [e.instruction for e in examples]
    prefixes = [never_eos.full_prefix] * len(examples)
    eos = never_eos.sampler.eos_id

    # Without the rule this model decodes to the budget: the rule is what ends its rows.
    prompts = never_eos.prompt_ids(instructions, prefixes)
    unstopped = never_eos.sampler(prompts, prepare_images(images, never_eos.image_size))
    assert (unstopped.lengths == BUDGET).all() and not unstopped.finished.any()

    reference = greedy.generate(images, instructions, prefixes)
    plain = never_eos.generate(images, instructions, prefixes)
    drafted = never_eos.generate(images, instructions, prefixes, drafts=[list(g.generated_ids) for g in reference],
                                 draft_chunk=16)
    for example, want, *gots in zip(examples, reference, plain, drafted):
        for got in gots:
            assert got.chain_text == example.chain and got.action_valid and got.finished
            assert eos not in got.generated_ids.tolist() and ends_at_the_action(never_eos, got)
            # Identical greedy tokens up to the action: the rule only cuts what follows it.
            np.testing.assert_array_equal(got.generated_ids, want.generated_ids)
        assert len(gots[0].generated_ids) < BUDGET

    # A whole-chain correction: the forced prefix already ends in " ACTION:", so the answer is
    # its seven action tokens (after the spacer), in one-token and in speculative decoding.
    edited = examples[0].chain.replace("move left", "move right") + " ACTION:"
    [forced] = never_eos.generate(images[:1], instructions[:1], [edited])
    [forced_drafted] = never_eos.generate(images[:1], instructions[:1], [edited],
                                          drafts=[list(reference[0].generated_ids)], draft_chunk=16)
    for got in (forced, forced_drafted):
        assert got.action_valid and ends_at_the_action(never_eos, got) and len(got.generated_ids) < BUDGET
        assert got.chain_text == edited.removesuffix(" ACTION:")


def test_timings_count_the_tokens_decoded(demo_base_policy):
    policy = demo_base_policy.with_options()
    _, examples = demo_checkpoint()
    out = policy.step(examples[0].image, examples[0].instruction)
    assert out.timings["tokens"] == len(out.generation.generated_ids) == policy.generator.last_sample.lengths[0]
    assert out.generation.generated_ids[-1] != policy.generator.sampler.eos_id


@dataclasses.dataclass(frozen=True)
class GreedyPreferringEos:
    """Greedy with EOS made the choice wherever it is allowed: a model that ends its answer at once."""

    eos_id: int

    def __call__(self, logits, rng):
        return Greedy()(logits.at[..., self.eos_id].add(1e4), rng)

    def probs(self, logits):
        return Greedy().probs(logits.at[..., self.eos_id].add(1e4))


def test_constrained_decoding_finishes_the_action_the_model_would_end_early(demo_base_policy):
    greedy = demo_base_policy.generator
    sampler = Sampler(greedy.sampler.model, greedy.sampler.params, max_new_tokens=BUDGET,
                      rule=GreedyPreferringEos(greedy.sampler.eos_id))
    make = lambda constrained: ChainGenerator(sampler, greedy.tokenizer, prompt_style=greedy.batcher.prompt_style,  # noqa: E731
                                              chain_layout=greedy.chain_layout, constrain_actions=constrained)
    free, constrained = make(False), make(True)
    _, examples = demo_checkpoint()
    image, instruction = examples[0].image[None], [examples[0].instruction]
    prefix = [examples[0].chain + " ACTION:"]
    [early] = free.generate(image, instruction, prefix)
    assert not early.action_valid and early.generated_ids.tolist() == [greedy.sampler.eos_id]
    [want] = greedy.generate(image, instruction, prefix)        # the model's own greedy action
    [got] = constrained.generate(image, instruction, prefix)
    [got_drafted] = constrained.generate(image, instruction, prefix, drafts=[list(want.generated_ids)], draft_chunk=4)
    for answer in (got, got_drafted):
        assert answer.action_valid and ends_at_the_action(constrained, answer)
        np.testing.assert_array_equal(answer.generated_ids, want.generated_ids)
    assert got.overruled == 0          # EOS was the rule's choice, never the model's own
    # Before the marker nothing is constrained: the rule's EOS ends a fresh answer at once.
    [fresh] = constrained.generate(image, instruction, [constrained.full_prefix])
    assert fresh.generated_ids.tolist() == [greedy.sampler.eos_id] and not fresh.action_valid


def test_constrained_decoding_counts_the_tokens_it_chose_over_the_models_own(random_checkpoint_dir):
    from ecot_jax.inference.policy import load_generator

    free, _ = load_generator(random_checkpoint_dir, max_new_tokens=24)
    constrained, _ = load_generator(random_checkpoint_dir, max_new_tokens=24, constrain_actions=True)
    images = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    instructions, prefixes = ["pick up the ball", "open the drawer"], ["TASK: x. ACTION:"] * 2
    garbage = free.generate(images, instructions, prefixes)
    answers = constrained.generate(images, instructions, prefixes)
    tokens = constrained.action_tokenizer
    for before, after in zip(garbage, answers):
        ids = after.generated_ids.tolist()
        assert after.action_valid and after.finished and len(ids) in (7, 8)
        assert all(tokens.first_id <= i <= tokens.last_id for i in ids[-7:])
        assert ids[:-7] in ([], [constrained.batcher.space_id])
        # the random model's own tokens are mostly not actions: each one overruled is counted
        own_non_actions = sum(not tokens.first_id <= i <= tokens.last_id for i in before.generated_ids[:len(ids)])
        assert after.overruled >= 1 and not before.action_valid and own_non_actions >= 1
    assert constrained.last_sample.overruled.tolist() == [a.overruled for a in answers]

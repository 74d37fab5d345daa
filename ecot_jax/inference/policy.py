"""`ECoTPolicy`: image + instruction -> reasoning chain, parsed fields and the real-units action.

Owns loading a policy from a checkpoint directory (our training runs and imported OpenVLA/ECoT
checkpoints share one layout), choosing the dataset statistics (`unnorm_key`), per-env episode
state for many envs stepped in lockstep (`step_batch`), the reasoning-reuse modes (`EveryStep`,
`Freeze`, `Async`, `Speculative`, carried out by their planners in `decoding/reuse.py`) and human correction of the chain.

    policy = ECoTPolicy.from_checkpoint("ckpt/ecot-bridge", unnorm_key="bridge_orig", reuse=Freeze(5))
    out = policy.step(image, "put the carrot on the plate")       # image: uint8[H, W, 3]
    out.chain_text[:40], out.action.shape, out.source
    # -> ('TASK: put the carrot on the plate PLAN: ', (7,), 'full')
    if out.action is None: ...                                    # no valid action written: do not move

An answer whose text holds no valid action (`action_valid` False) has `action` and
`normalized_action` None, never a made-up vector: an invalid answer must not move a robot, and
the caller decides what to do instead (hold still, retry, stop).
    policy.correct("TASK: put the carrot on the plate PLAN: grasp carrot, move to plate", hold_steps=3,
                   scope="high_level")                            # the next 3 steps force this plan
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import TYPE_CHECKING, Sequence

import jax
import numpy as np

from ecot_jax.data.normalization import unnormalize_actions
from ecot_jax.inference.generation import ChainGenerator, Generation, high_level_prefix
from ecot_jax.inference.decoding import ReuseMode
from ecot_jax.inference.decoding.reuse import BackgroundReasoner, EveryStep, Plan
from ecot_jax.inference.sampler import Sampler
from ecot_jax.inference.shapes import padded_batch
from ecot_jax.inference.sampling_rules import Greedy, SamplingRule
from ecot_jax.text.chains import ParsedChain, Tag

if TYPE_CHECKING:  # imported where used: checkpoints pull in orbax
    from ecot_jax.checkpoints import CheckpointMeta

CORRECTION_SCOPES = ("chain", "high_level")


@dataclasses.dataclass(frozen=True)
class PolicyOutput:
    chain_text: str  # reasoning before " ACTION:" ("" for action-only checkpoints)
    parsed: ParsedChain
    action: np.ndarray | None  # f32[7] in the dataset's real units (unnorm_key statistics); None if not action_valid
    normalized_action: np.ndarray | None  # f32[7] in [-1, 1]; None if not action_valid
    action_ids: np.ndarray  # int32[7]: the generated ids, valid or not (for diagnosis)
    action_valid: bool  # False: the text holds no valid action, and `action` is None
    source: str  # "full" | "frozen" | "async" | "corrected": where the forced prefix came from
    forced_prefix: str
    timings: dict[str, float]  # prefill_s, decode_s, total_s, tokens (generated this step)
    generation: Generation


def select_norm_stats(norm_stats: dict | None, unnorm_key: str | None, where: str,
                      dataset: str | None = None) -> tuple[str, dict]:
    """The statistics to un-normalise actions with, by the one rule every command follows:

    1. `unnorm_key` when given (an error names the available keys if it is not there);
    2. else `dataset`, the dataset whose units the caller acts in (offline eval: `--dataset`;
       the closed loop: the world's, `bridge_orig` for the tabletop and WidowX worlds), when the
       checkpoint has its statistics;
    3. else the checkpoint's only dataset (as OpenVLA does);
    4. else an error listing the keys to choose from.

    >>> stats = {"bridge_orig": "B", "fractal20220817_data": "F"}
    >>> select_norm_stats(stats, None, "ck", dataset="bridge_orig"), select_norm_stats({"x": "X"}, None, "ck")
    (('bridge_orig', 'B'), ('x', 'X'))
    """
    if not norm_stats:
        raise ValueError(f"{where} has no norm_stats, so actions cannot be un-normalised; "
                         "train or import it with dataset statistics")
    available = sorted(norm_stats)
    if unnorm_key is None and dataset in norm_stats:
        unnorm_key = dataset
    if unnorm_key is None:
        if len(available) == 1:
            return available[0], norm_stats[available[0]]
        raise ValueError(f"{where} has statistics for {len(available)} datasets: pass unnorm_key= one of {available}")
    if unnorm_key not in norm_stats:
        raise ValueError(f"unnorm_key {unnorm_key!r} is not in the norm_stats of {where}; available keys: {available}")
    return unnorm_key, norm_stats[unnorm_key]


@dataclasses.dataclass
class _Slot:
    """One env's episode state (the reuse mode's memory is the planner's, keyed by the same slot)."""

    step_index: int = 0
    correction: tuple[str, int] | None = None  # (forced prefix, steps left)
    last_output: PolicyOutput | None = None
    last_instruction: str | None = None


class ECoTPolicy:
    """A stateful robot policy for one episode at a time (`reset()` between episodes), or for many
    envs in lockstep: `step_batch(slots, images, instructions)` advances every slot's episode with
    one batched sampler call; `step(image, instruction)` is the same path with one slot (slot 0).
    Each slot has its own step counter, correction and reuse memory (frozen chain, background chain).
    """

    def __init__(self, generator: ChainGenerator, norm_stats: dict, *, reuse: ReuseMode = EveryStep(),
                 unnorm_key: str | None = None, normalization: str = "bounds_q99", where: str = "the policy",
                 meta=None):
        self.generator = generator
        self.meta = meta  # the checkpoint's `CheckpointMeta` (`load_policy`), None when built by hand
        self.norm_stats, self.where = norm_stats, where
        self.unnorm_key, self.action_stats = select_norm_stats(norm_stats, unnorm_key, where)
        self.normalization = normalization
        self.reuse = reuse
        self._planner = reuse.planner(generator)
        if self._planner.requires_reasoning and not generator.reasoning:
            self._planner.close()
            raise ValueError(f"reuse mode {reuse} needs a reasoning checkpoint; {where} has chain_layout 'none'")
        self._slots: dict[int, _Slot] = {}
        self.reset()

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, directory: str | os.PathLike, *, unnorm_key: str | None = None, step: int | None = None,
                        reuse: ReuseMode = EveryStep(), rule: SamplingRule = Greedy(),
                        max_new_tokens: int | None = None, dtype: str | None = None,
                        eos_in_action: bool = False) -> "ECoTPolicy":
        """`load_policy` (the one way to build a policy from a checkpoint), with no `dataset`."""
        return load_policy(directory, unnorm_key=unnorm_key, step=step, reuse=reuse, rule=rule,
                           max_new_tokens=max_new_tokens, dtype=dtype, eos_in_action=eos_in_action)

    def with_options(self, *, reuse: ReuseMode | None = None, unnorm_key: str | None = None) -> "ECoTPolicy":
        """A new policy (fresh episode state) on the same model and compiled programs."""
        reuse = self.reuse if reuse is None else reuse
        return ECoTPolicy(self.generator, self.norm_stats, reuse=reuse, unnorm_key=unnorm_key or self.unnorm_key,
                          normalization=self.normalization, where=self.where, meta=self.meta)

    # -- episode state --------------------------------------------------------------------------
    def reset(self, slots: Sequence[int] | None = None) -> None:
        """Forget the episode of each slot in `slots` (default: every slot): step counter, frozen
        chain, corrections, background chains."""
        for slot in list(self._slots) if slots is None else slots:
            self._slots.pop(slot, None)
            self._planner.reset(slot)

    def close(self) -> None:
        self._planner.close()

    def _slot(self, slot: int) -> _Slot:
        return self._slots.setdefault(slot, _Slot())

    @property
    def step_index(self) -> int:
        """Steps taken in slot 0's episode (the single-env view)."""
        return self._slot(0).step_index

    @property
    def last_output(self) -> PolicyOutput | None:
        return self._slot(0).last_output

    @property
    def last_instruction(self) -> str | None:
        return self._slot(0).last_instruction

    @property
    def background(self) -> BackgroundReasoner | None:
        return self._planner.background

    def correct(self, text: str, *, hold_steps: int, scope: str = "chain", slot: int = 0) -> None:
        """Human correction: force `text` for the next `hold_steps` steps of `slot`.

        `scope="chain"`: `text` is a whole chain (`TASK: ... GRIPPER POSITION: [...]`); only the
        action is generated. `scope="high_level"`: `text` is (or starts with) the high-level part;
        everything after it (move reasoning onwards) is generated.
        """
        if scope not in CORRECTION_SCOPES:
            raise ValueError(f"correct: scope {scope!r} is not one of {CORRECTION_SCOPES}")
        if hold_steps < 1:
            raise ValueError(f"correct: hold_steps must be >= 1, got {hold_steps}")
        text = text.strip()
        if not text.startswith(Tag.TASK.value):
            raise ValueError(f"correct: a chain starts with {Tag.TASK.value!r}, got {text[:40]!r}")
        if not self.generator.reasoning:
            raise ValueError("correct: this checkpoint generates no reasoning (chain_layout 'none')")
        if scope == "chain":
            prefix = f"{text} {Tag.ACTION.value}"
        else:
            prefix = high_level_prefix(text) or f"{text} {Tag.MOVE_REASONING.value}"
        self._slot(slot).correction = (prefix, int(hold_steps))

    # -- acting ---------------------------------------------------------------------------------
    def _plan(self, slot: int, image: np.ndarray, instruction: str) -> Plan:
        state = self._slot(slot)
        plan = self._planner.plan(slot, state.step_index, image, instruction, self.generator.full_prefix)
        if state.correction is not None:
            prefix, left = state.correction
            state.correction = (prefix, left - 1) if left > 1 else None
            return Plan(prefix, "corrected")
        return plan

    def step(self, image: np.ndarray, instruction: str, *, rng: jax.Array | None = None, slot: int = 0) -> PolicyOutput:
        """One control step: `image: uint8[H, W, 3]` (resized to the model's size if needed)."""
        [output] = self.step_batch([slot], [image], [instruction], rng=rng)
        return output

    def step_batch(self, slots: Sequence[int], images: Sequence[np.ndarray], instructions: Sequence[str], *,
                   rng: jax.Array | None = None) -> list[PolicyOutput]:
        """One control step of each slot's episode, all through one batched sampler call.

        The batch is padded (repeating the last row) to a power of two so that a shrinking set of
        live episodes reuses a few compiled programs. The default `rng` folds the first slot's step
        index into key 0 (only sampling rules other than greedy read it).
        """
        if not len(slots) == len(images) == len(instructions):
            raise ValueError(f"step_batch: {len(slots)} slots, {len(images)} images and {len(instructions)} "
                             "instructions; they must match")
        if len(set(slots)) != len(slots):
            raise ValueError(f"step_batch: slots must be distinct, got {list(slots)}")
        if not slots:
            return []
        start = time.perf_counter()
        # Before any state changes: a bad or too-long instruction is the caller's ValueError.
        self.generator.checked_prompt_ids(list(instructions), [self.generator.full_prefix] * len(instructions))
        plans = [self._plan(slot, image, instruction) for slot, image, instruction in zip(slots, images, instructions)]
        if rng is None:
            rng = jax.random.fold_in(jax.random.key(0), self._slot(slots[0]).step_index)
        rows = list(range(len(slots)))
        rows += [rows[-1]] * (padded_batch(len(rows)) - len(rows))
        generations = self._planner.generate(self.generator, [images[i] for i in rows], [instructions[i] for i in rows],
                                             [plans[i] for i in rows], rng=rng)
        return [self.end_step(generation, plan.source, instruction, start, slot=slot)
                for slot, instruction, plan, generation in zip(slots, instructions, plans, generations)]

    def end_step(self, generation: Generation, source: str, instruction: str, start: float, *,
                 slot: int = 0) -> PolicyOutput:
        """Record `generation` (made with the prefix `_plan` chose, from `source`) as `slot`'s step."""
        self._planner.record(slot, instruction, Plan(generation.forced_prefix, source), generation)
        output = self._output(generation, source, start)
        state = self._slot(slot)
        state.step_index += 1
        state.last_output, state.last_instruction = output, instruction
        return output

    def _output(self, generation: Generation, source: str, start: float) -> PolicyOutput:
        sample = self.generator.last_sample
        valid = bool(generation.action_valid)
        action = (unnormalize_actions(generation.normalized_action, self.action_stats, normalization=self.normalization)
                  if valid else None)  # an invalid answer has no action: it must not move a robot
        return PolicyOutput(
            chain_text=generation.chain_text, parsed=generation.parsed, action=action,
            normalized_action=generation.normalized_action if valid else None, action_ids=generation.action_ids,
            action_valid=generation.action_valid, source=source, forced_prefix=generation.forced_prefix,
            # Times are the whole batched call's, shared by its rows.
            timings={"prefill_s": sample.prefill_s, "decode_s": sample.decode_s,
                     "total_s": time.perf_counter() - start, "tokens": float(generation.num_tokens),
                     # A strategy's counts (speculative decoding: model calls of the whole batch, draft
                     # tokens it accepted), where it reports them.
                     **({} if sample.passes is None else {"passes": float(sample.passes)}),
                     # Constrained action decoding: the tokens it chose over the model's own.
                     **({"overruled": float(generation.overruled)} if self.generator.constrain_actions else {}),
                     **({} if sample.draft_accepted is None else
                        {"draft_accepted": float(sample.draft_accepted.sum())})},
            generation=generation,
        )

    def unnormalize(self, normalized_actions: np.ndarray) -> np.ndarray:
        """f[..., 7] in [-1, 1] -> real units with this policy's statistics."""
        return unnormalize_actions(normalized_actions, self.action_stats, normalization=self.normalization)


def resolve_compute_dtype(dtype: str | None) -> str | None:
    """`"auto"`: float32 on a CPU backend (XLA's CPU matmuls in bfloat16 are slower, not
    faster, and round a tiny model's logits enough to flip greedy tokens), else the
    checkpoint's own dtype (None). Any other value is returned as given."""
    if dtype == "auto":
        return "float32" if jax.default_backend() == "cpu" else None
    return dtype


def load_generator(directory, *, step=None, rule: SamplingRule = Greedy(), max_new_tokens: int | None = None,
                   dtype: str | None = None, eos_in_action: bool = False,
                   constrain_actions: bool = False) -> tuple[ChainGenerator, CheckpointMeta]:
    """A `ChainGenerator` (model, params on device, tokenizer, prompt style, layout) and the typed meta
    of the newest intact step (or `step`). `dtype`: a compute dtype override, "auto"
    (`resolve_compute_dtype`) or None (the checkpoint's); `max_new_tokens` None:
    `meta.default_max_new_tokens`."""
    from ecot_jax.checkpoints import TOKENIZER_DIRNAME, CheckpointMeta, load_checkpoint  # noqa: F401
    from ecot_jax.models.vla import VLA
    from ecot_jax.text.tokenizer import load_tokenizer

    params, meta = load_checkpoint(directory, step=step)
    dtype = resolve_compute_dtype(dtype)
    config = meta.model if dtype is None else meta.model.replace(dtype=dtype)
    tokenizer = load_tokenizer(os.path.join(os.fspath(directory), TOKENIZER_DIRNAME))
    if max_new_tokens is None:
        max_new_tokens = meta.default_max_new_tokens
    params = jax.device_put(params)
    sampler = Sampler(VLA(config), params, max_new_tokens=max_new_tokens, rule=rule)
    generator = ChainGenerator(sampler, tokenizer, prompt_style=meta.prompt_style,
                               chain_layout=meta.chain_layout, eos_in_action=eos_in_action,
                               constrain_actions=constrain_actions)
    return generator, meta


def load_policy(directory: str | os.PathLike, *, unnorm_key: str | None = None, dataset: str | None = None,
                reuse: ReuseMode | str = EveryStep(), step: int | None = None, rule: SamplingRule = Greedy(),
                max_new_tokens: int | None = None, dtype: str | None = None,
                eos_in_action: bool = False, constrain_actions: bool = False) -> ECoTPolicy:
    """The one way to build an `ECoTPolicy` from a checkpoint directory (ours or an imported
    OpenVLA/ECoT one): the server, the offline evaluation and the closed loop all call it.

    `unnorm_key` / `dataset`: which statistics un-normalise actions, by `select_norm_stats`'s rule
    (the key if given; else `dataset`, the dataset the caller acts in, when the checkpoint has it;
    else its only dataset; else an error listing the keys), checked before anything runs.
    `reuse`: a mode, or its name in `decoding.REUSE_MODES`. `dtype`: a compute dtype, "auto"
    (float32 on CPU) or None (the checkpoint's); `max_new_tokens` None: the checkpoint's default
    (the training row length with reasoning, 8 = 7 actions + EOS without). `constrain_actions`:
    once its ` ACTION:` is out, the answer can only continue with action tokens until all seven
    are (`ActionStop.constrain`; the reference does not constrain). The checkpoint's
    `CheckpointMeta` is `policy.meta`.

        policy = load_policy("ckpt/ecot-bridge", dataset="bridge_orig", reuse="freeze", dtype="auto")
    """
    if isinstance(reuse, str):
        from ecot_jax.inference.decoding import reuse_mode

        reuse = reuse_mode(reuse)
    generator, meta = load_generator(directory, step=step, rule=rule, max_new_tokens=max_new_tokens,
                                     dtype=dtype, eos_in_action=eos_in_action,
                                     constrain_actions=constrain_actions)
    where = f"checkpoint {directory}"
    key, _ = select_norm_stats(meta.norm_stats or {}, unnorm_key, where, dataset=dataset)
    return ECoTPolicy(generator, meta.norm_stats, reuse=reuse, unnorm_key=key, normalization=meta.normalization,
                      where=where, meta=meta)

"""`ECoTPolicy`: image + instruction -> reasoning chain, parsed fields and the real-units action.

Owns loading a policy from a checkpoint directory (our training runs and imported OpenVLA/ECoT
checkpoints share one layout), choosing the dataset statistics (`unnorm_key`), the reasoning-reuse
modes (`EveryStep`, `Freeze`, `Async`, `Speculative`) and human correction of the chain.

>>> policy = ECoTPolicy.from_checkpoint("ckpt/ecot-bridge", unnorm_key="bridge_orig", reuse=Freeze(5))
>>> out = policy.step(image, "put the carrot on the plate")       # image: uint8[H, W, 3]
>>> out.chain_text[:40], out.action.shape, out.source
('TASK: put the carrot on the plate PLAN: ', (7,), 'full')
>>> policy.correct("TASK: put the carrot on the plate PLAN: grasp carrot, move to plate", hold_steps=3,
...                scope="high_level")                            # the next 3 steps force this plan
"""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

import jax
import numpy as np

from ecot_jax.data.normalization import unnormalize_actions
from ecot_jax.inference.generation import ChainGenerator, Generation, high_level_prefix
from ecot_jax.inference.reuse import Async, BackgroundReasoner, EveryStep, Freeze, ReuseMode, Speculative
from ecot_jax.inference.sampler import Sampler
from ecot_jax.inference.samplers import Greedy, SamplingRule
from ecot_jax.text.chains import ParsedChain, Tag

CORRECTION_SCOPES = ("chain", "high_level")


@dataclasses.dataclass(frozen=True)
class PolicyOutput:
    chain_text: str  # reasoning before " ACTION:" ("" for action-only checkpoints)
    parsed: ParsedChain
    action: np.ndarray  # f32[7] in the dataset's real units (unnorm_key statistics)
    normalized_action: np.ndarray  # f32[7] in [-1, 1]
    action_ids: np.ndarray  # int32[7]
    action_valid: bool
    source: str  # "full" | "frozen" | "async" | "corrected": where the forced prefix came from
    forced_prefix: str
    timings: dict[str, float]  # prefill_s, decode_s, total_s, tokens (generated this step)
    generation: Generation


def select_norm_stats(norm_stats: dict | None, unnorm_key: str | None, where: str) -> tuple[str, dict]:
    """The statistics for `unnorm_key`. Without a key, a checkpoint with exactly one dataset uses it
    (as OpenVLA does); otherwise the error lists the keys to choose from."""
    if not norm_stats:
        raise ValueError(f"{where} has no norm_stats, so actions cannot be un-normalised; "
                         "train or import it with dataset statistics")
    available = sorted(norm_stats)
    if unnorm_key is None:
        if len(available) == 1:
            return available[0], norm_stats[available[0]]
        raise ValueError(f"{where} has statistics for {len(available)} datasets: pass unnorm_key= one of {available}")
    if unnorm_key not in norm_stats:
        raise ValueError(f"unnorm_key {unnorm_key!r} is not in the norm_stats of {where}; available keys: {available}")
    return unnorm_key, norm_stats[unnorm_key]


class ECoTPolicy:
    """A stateful robot policy for one episode at a time (`reset()` between episodes)."""

    def __init__(self, generator: ChainGenerator, norm_stats: dict, *, reuse: ReuseMode = EveryStep(),
                 unnorm_key: str | None = None, normalization: str = "bounds_q99",
                 async_generator: ChainGenerator | None = None, where: str = "the policy"):
        self.generator = generator
        self.norm_stats, self.where = norm_stats, where
        self.unnorm_key, self.action_stats = select_norm_stats(norm_stats, unnorm_key, where)
        self.normalization = normalization
        self.reuse = reuse
        if isinstance(reuse, (Freeze, Async)) and not generator.reasoning:
            raise ValueError(f"reuse mode {reuse} needs a reasoning checkpoint; {where} has chain_layout 'none'")
        if isinstance(reuse, Async) and async_generator is None:
            raise ValueError("reuse=Async() needs async_generator= (a second ChainGenerator); from_checkpoint builds one")
        self._async_generator = async_generator
        self._background: BackgroundReasoner | None = None
        self.reset()

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, directory: str | os.PathLike, *, unnorm_key: str | None = None, step: int | None = None,
                        reuse: ReuseMode = EveryStep(), rule: SamplingRule = Greedy(),
                        max_new_tokens: int | None = None, dtype: str | None = None,
                        eos_in_action: bool = False) -> "ECoTPolicy":
        """Load params, tokenizer, prompt style, chain layout and norm_stats from a checkpoint dir.

        `dtype` overrides the compute dtype (e.g. "float32" on CPU); `max_new_tokens` defaults to
        1024 with reasoning (the reference) and 8 (7 actions + EOS) for action-only checkpoints.
        """
        generator, meta = load_generator(directory, step=step, rule=rule, max_new_tokens=max_new_tokens,
                                         dtype=dtype, eos_in_action=eos_in_action)
        second = generator.second_instance() if isinstance(reuse, Async) else None
        return cls(generator, meta.get("norm_stats"), reuse=reuse, unnorm_key=unnorm_key, async_generator=second,
                   where=f"checkpoint {directory}")

    def with_options(self, *, reuse: ReuseMode | None = None, unnorm_key: str | None = None) -> "ECoTPolicy":
        """A new policy (fresh episode state) on the same model and compiled programs."""
        reuse = self.reuse if reuse is None else reuse
        second = self.generator.second_instance() if isinstance(reuse, Async) else None
        return ECoTPolicy(self.generator, self.norm_stats, reuse=reuse, unnorm_key=unnorm_key or self.unnorm_key,
                          normalization=self.normalization, async_generator=second, where=self.where)

    # -- episode state --------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the episode: step counter, frozen chain, corrections, background chains."""
        self.step_index = 0
        self._frozen_prefix: str | None = None
        self._correction: tuple[str, int] | None = None  # (forced prefix, steps left)
        self.last_output: PolicyOutput | None = None
        self.last_instruction: str | None = None
        if self._background is not None:
            self._background.close()
            self._background = None
        if isinstance(self.reuse, Async):
            self._background = BackgroundReasoner(self._async_generator)

    def close(self) -> None:
        if self._background is not None:
            self._background.close()
            self._background = None

    @property
    def background(self) -> BackgroundReasoner | None:
        return self._background

    def correct(self, text: str, *, hold_steps: int, scope: str = "chain") -> None:
        """Human correction: force `text` for the next `hold_steps` steps.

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
        self._correction = (prefix, int(hold_steps))

    # -- acting ---------------------------------------------------------------------------------
    def _choose_prefix(self, image: np.ndarray, instruction: str) -> tuple[str, str]:
        full = self.generator.full_prefix
        if isinstance(self.reuse, Async):
            self._background.observe(image, instruction)  # also while a correction is held
        if self._correction is not None:
            prefix, left = self._correction
            self._correction = (prefix, left - 1) if left > 1 else None
            return prefix, "corrected"
        if isinstance(self.reuse, Freeze):
            if self._frozen_prefix is None or self.reuse.regenerate(self.step_index):
                return full, "full"
            return self._frozen_prefix, "frozen"
        if isinstance(self.reuse, Async):
            latest = self._background.latest(instruction)
            prefix = None if latest is None else high_level_prefix(latest.chain_text)
            return (full, "full") if prefix is None else (prefix, "async")
        return full, "full"

    def step(self, image: np.ndarray, instruction: str, *, rng: jax.Array | None = None) -> PolicyOutput:
        """One control step: `image: uint8[H, W, 3]` (resized to the model's size if needed)."""
        start = time.perf_counter()
        prefix, source = self._choose_prefix(image, instruction)
        if rng is None:
            rng = jax.random.fold_in(jax.random.key(0), self.step_index)
        [generation] = self.generator.generate(np.asarray(image)[None], [instruction], [prefix], rng=rng,
                                               **self._speculative_draft(instruction))
        if isinstance(self.reuse, Freeze) and source in ("full", "corrected"):
            # A correction also becomes the chain that later frozen steps reuse.
            self._frozen_prefix = high_level_prefix(generation.chain_text)
        elif isinstance(self.reuse, Async) and source == "full":
            self._background.offer(instruction, generation)
        output = self._output(generation, source, start)
        self.step_index += 1
        self.last_output, self.last_instruction = output, instruction
        return output

    def _speculative_draft(self, instruction: str) -> dict:
        """Speculative mode: the previous answer for the same instruction is the draft (none at first)."""
        if not isinstance(self.reuse, Speculative):
            return {}
        same = self.last_output is not None and self.last_instruction == instruction
        draft = self.last_output.generation.generated_ids.tolist() if same else []
        return {"drafts": [draft], **self.reuse.sampler_options()}

    def _output(self, generation: Generation, source: str, start: float) -> PolicyOutput:
        sample = self.generator.last_sample
        action = unnormalize_actions(generation.normalized_action, self.action_stats, normalization=self.normalization)
        return PolicyOutput(
            chain_text=generation.chain_text, parsed=generation.parsed, action=action,
            normalized_action=generation.normalized_action, action_ids=generation.action_ids,
            action_valid=generation.action_valid, source=source, forced_prefix=generation.forced_prefix,
            timings={"prefill_s": sample.prefill_s, "decode_s": sample.decode_s,
                     "total_s": time.perf_counter() - start, "tokens": float(generation.num_tokens),
                     **({} if sample.passes is None else {"passes": float(sample.passes),
                                                         "draft_accepted": float(sample.draft_accepted.sum())})},
            generation=generation,
        )

    def unnormalize(self, normalized_actions: np.ndarray) -> np.ndarray:
        """f[..., 7] in [-1, 1] -> real units with this policy's statistics."""
        return unnormalize_actions(normalized_actions, self.action_stats, normalization=self.normalization)


def load_generator(directory, *, step=None, rule: SamplingRule = Greedy(), max_new_tokens: int | None = None,
                   dtype: str | None = None, eos_in_action: bool = False) -> tuple[ChainGenerator, dict[str, Any]]:
    """A `ChainGenerator` (model, params on device, tokenizer, prompt style, layout) and the meta."""
    from ecot_jax.checkpoints import TOKENIZER_DIRNAME, load_checkpoint
    from ecot_jax.models.configs import VLAConfig
    from ecot_jax.models.vla import VLA
    from ecot_jax.text.tokenizer import load_tokenizer

    params, meta = load_checkpoint(directory, step=step)
    for key in ("model", "prompt_style", "chain_layout"):
        if meta.get(key) is None:
            raise ValueError(f"checkpoint {directory} meta has no {key!r} (keys: {sorted(meta)}); "
                             "re-save it with ecot_jax.checkpoints or re-import it with python -m ecot_jax.hf")
    config = VLAConfig.from_dict(meta["model"])
    if dtype is not None:
        config = config.replace(dtype=dtype)
    tokenizer = load_tokenizer(os.path.join(os.fspath(directory), TOKENIZER_DIRNAME))
    if max_new_tokens is None:
        max_new_tokens = 8 if meta["chain_layout"] == "none" else 1024
    params = jax.device_put(params)
    sampler = Sampler(VLA(config), params, max_new_tokens=max_new_tokens, rule=rule)
    generator = ChainGenerator(sampler, tokenizer, prompt_style=meta["prompt_style"],
                               chain_layout=meta["chain_layout"], eos_in_action=eos_in_action)
    return generator, meta

"""The KV-cache sampler: one jitted prefill, then a jitted `lax.while_loop` decode.

Owns prompt padding and bucketing, the immutable sampling state, per-row EOS handling and the
token budget. Forced prefixes (`TASK:`, or a frozen high-level chain) are simply the end of the
prompt: the caller tokenizes `prompt + prefix` and the loop continues from there.

Example (a sketch, not run)::

    sampler = Sampler(VLA(config), params, max_new_tokens=64)
    out = sampler([prompt_ids_a, prompt_ids_b], images)      # ragged prompts, uint8[2, 224, 224, 3]
    out.row(0)        # generated ids of row 0, up to and including EOS
    # -> [312, 77, ..., 2]
    out.lengths, out.finished
    # -> (array([40, 64]), array([ True, False]))      # row 1 ran out of budget

Prompt lengths are padded up to a bucket (`bucket_length`), so all prompts of lengths 17..32 share
one compiled program; `Sampler.num_compiles` counts the traces.

Given `stop` (an `ActionStop`), a row also ends once its ` ACTION:` tag and its seven action
tokens are out, EOS or not: what `ChainGenerator` always asks for, as OpenVLA's
`predict_action` generates exactly the action's tokens.

The loop after the prefill is a strategy the call is handed (`ecot_jax.inference.decoding`):
`OneToken()` by default; `Speculate(drafts)` (or `drafts=` for short: one list of ids per row, e.g.
the previous step's answer) runs lossless speculative decoding instead: the same tokens for
greedy, the same distribution when sampling, fewer model calls where the draft holds.

    out = sampler([prompt_ids_a], images[:1], drafts=[previous.row(0)])
    out.passes, out.draft_accepted    # e.g. (10, array([150])): model calls, draft tokens emitted
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import jax
import numpy as np

from ecot_jax.inference.action_stop import ActionStop
from ecot_jax.inference.decoding.base import DecodeStrategy, ModelCalls
from ecot_jax.inference.decoding.one_token import OneToken
from ecot_jax.inference.decoding.speculative import DraftVerifier, Speculate
from ecot_jax.inference.sampling_rules import Greedy, SamplingRule
from ecot_jax.inference.shapes import bucket_length
from ecot_jax.models.llama import unstack_layers


def attention_windows(first_slot: int, cache_size: int, minimum: int = 128) -> tuple[int, ...]:
    """The attention windows a decode loop grows through: it runs while its writes stay below the
    first window, then the next, ... up to the whole cache. Doubling from the first multiple of
    `minimum` past `first_slot` (the prompt's slots), so an answer of n tokens pays attention over
    at most ~2 (first_slot + n) slots per token instead of the cache's `prompt + budget`.

    A window near the cache's size (over 3/4 of it) is left out: one more compiled loop for little.

    >>> attention_windows(96, 1152), attention_windows(40, 100), attention_windows(200, 400)
    ((128, 256, 512, 1152), (100,), (256, 400))
    """
    window = minimum
    while window <= first_slot:
        window *= 2
    windows = []
    while window * 4 <= cache_size * 3:
        windows.append(window)
        window *= 2
    return tuple(windows) + (cache_size,)


def pad_prompts(prompts: Sequence[Sequence[int]], length: int, pad_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Left-pad ragged prompts to `length`, so every row's last prompt token sits at `length - 1`.

    The model splices the patches in after each row's first real token (its BOS) and numbers
    positions `cumsum(valid) - 1`, so the pads shift neither positions nor attention.

    >>> pad_prompts([[1, 5, 6], [1, 7]], 4, pad_id=0)
    (array([[0, 1, 5, 6],
           [0, 0, 1, 7]], dtype=int32), array([[False,  True,  True,  True],
           [False, False,  True,  True]]))
    """
    tokens = np.full((len(prompts), length), pad_id, dtype=np.int32)
    mask = np.zeros((len(prompts), length), dtype=bool)
    for row, prompt in enumerate(prompts):
        prompt = list(prompt)
        if not prompt:
            raise ValueError(f"pad_prompts: prompt {row} is empty; it needs at least the BOS token")
        if len(prompt) > length:
            raise ValueError(f"pad_prompts: prompt {row} has {len(prompt)} tokens, more than the padded length {length}")
        tokens[row, length - len(prompt):] = prompt
        mask[row, length - len(prompt):] = True
    return tokens, mask


@dataclasses.dataclass(frozen=True)
class SampleOutput:
    """Host-side result of one `Sampler` call."""

    tokens: np.ndarray  # int32[B, N]
    logprobs: np.ndarray  # f32[B, N]
    lengths: np.ndarray  # int32[B]: generated tokens incl. EOS
    # bool[B]: True where the row ended: with EOS, or with its action's last token under the call's
    # `ActionStop`; False where the budget ran out
    finished: np.ndarray
    prompt_length: int  # padded (bucketed) prompt length used
    prefill_s: float
    decode_s: float
    passes: int | None = None  # model calls of a speculative decode (None: one per token)
    draft_accepted: np.ndarray | None = None  # int32[B]: draft tokens accepted (speculative decode)
    draft_proposed: np.ndarray | None = None  # int32[B]: draft tokens proposed (speculative decode)
    # int32[B]: tokens where a constrained `ActionStop` excluded the model's own most likely token
    # (None: the strategy does not count them)
    overruled: np.ndarray | None = None

    def row(self, index: int) -> list[int]:
        return self.tokens[index, : self.lengths[index]].tolist()


class Sampler:
    """Generates continuations of ragged prompts from a `VLA` with a fixed-size KV cache.

    `model` is a `ecot_jax.models.vla.VLA` (anything with its `prefill`/`decode_step` methods and a
    `config` with `eos_token_id`, `pad_token_id`, `num_patches`).

    `split_layers`: the decode loop reads per-layer copies of the stacked layer weights, made once
    per call (a temporary second copy of them), because XLA on CPU copies a layer's slice out of
    `[L, ...]` before every matmul of every token. Default: on when the params live on CPU.

    `draft_chunk`, `draft_ngram`: the speculative decode's tokens per verify pass and re-alignment
    n-gram (`DraftVerifier`); used only by calls with `drafts`.

    `min_window`: the first attention window of the decode loops (`attention_windows`; None: every
    step attends to the whole cache, prompt + budget slots, as before). Windows change no token:
    the slots beyond them are masked, exact zeros in the softmax.
    """

    def __init__(self, model, params, *, max_new_tokens: int = 1024, rule: SamplingRule = Greedy(),
                 min_bucket: int = 16, bucket_step: int = 64, split_layers: bool | None = None,
                 draft_chunk: int = 16, draft_ngram: int = 3, min_window: int | None = 128):
        if max_new_tokens < 1:
            raise ValueError(f"Sampler: max_new_tokens must be >= 1, got {max_new_tokens}")
        self.model = model
        self.params = params
        self.max_new_tokens = max_new_tokens
        self.rule = rule
        self.min_bucket, self.bucket_step = min_bucket, bucket_step
        if split_layers is None:
            platforms = {device.platform for leaf in jax.tree.leaves(params) if isinstance(leaf, jax.Array)
                         for device in leaf.devices()} or {jax.default_backend()}
            split_layers = platforms == {"cpu"}
        self.split_layers = bool(split_layers)
        self.eos_id = int(model.config.eos_token_id)
        self.pad_id = int(model.config.pad_token_id)
        self.num_patches = int(model.config.num_patches)
        if min_window is not None and min_window < 1:
            raise ValueError(f"Sampler: min_window must be >= 1 (or None for no windows), got {min_window}")
        self.min_window = min_window
        self.num_compiles = 0  # traces of the prefill (one per bucket, batch size, budget and text-only or not)
        self._prefill = jax.jit(self._prefill_impl, static_argnames=("cache_size",))
        self._decode = jax.jit(self._decode_impl, static_argnames=("rule", "max_new_tokens", "windows", "stop"))
        self.draft_chunk, self.draft_ngram = int(draft_chunk), int(draft_ngram)
        DraftVerifier(None, self.eos_id, self.pad_id, self.draft_chunk, self.draft_ngram)  # checks the options

    # -- traced programs ------------------------------------------------------------------------
    def _prefill_impl(self, params, tokens, token_mask, images, has_image, *, cache_size):
        self.num_compiles += 1  # runs only while tracing
        return self.model.apply({"params": params}, tokens, images, has_image, token_mask,
                                cache_size=cache_size, method=type(self.model).prefill)

    def _decode_impl(self, params, logits, cache, rng, stop_states, strategy: DecodeStrategy, *, rule,
                     max_new_tokens, windows=None, stop: ActionStop | None = None):
        # Split the stacked layer weights and the cache per layer once, before the loop: slicing a
        # layer out of [L, ...] inside the loop makes XLA copy it every token (see models/llama.py).
        layer_params = unstack_layers(params["llm"]) if self.split_layers else None
        cache = cache.unstacked() if self.split_layers else cache

        def step(token, cache, window=None):
            return self.model.apply({"params": params}, token, cache, layer_params, window,
                                    method=type(self.model).decode_step)

        def chunk(tokens, cache, window=None):
            return self.model.apply({"params": params}, tokens, cache, layer_params, window,
                                    method=type(self.model).decode_chunk)

        model = ModelCalls(step=step, chunk=chunk, eos_id=self.eos_id, pad_id=self.pad_id)
        return strategy.decode(model, logits, cache, rng, stop_states, rule=rule, max_new_tokens=max_new_tokens,
                               windows=windows, stop=stop)

    # -- host API -------------------------------------------------------------------------------
    def prompt_bucket(self, longest_prompt: int) -> int:
        return bucket_length(longest_prompt, self.min_bucket, self.bucket_step)

    def __call__(self, prompts: Sequence[Sequence[int]], images: np.ndarray, has_image: np.ndarray | None = None,
                 *, rng: jax.Array | None = None, max_new_tokens: int | None = None,
                 rule: SamplingRule | None = None, drafts: Sequence[Sequence[int]] | None = None,
                 draft_chunk: int | None = None, draft_ngram: int | None = None,
                 stop: ActionStop | None = None, stop_states: Sequence[int] | None = None,
                 strategy: DecodeStrategy | None = None) -> SampleOutput:
        """Continue each prompt (a list of ids starting with BOS) until EOS, the end of the action
        (with `stop`) or the token budget.

        `images: uint8[B, 224, 224, 3]`; `has_image: bool[B]` (default all True); `strategy`: the
        decode loop (`ecot_jax.inference.decoding`; default `OneToken()`); `drafts`: short for
        `strategy=Speculate(drafts, chunk=draft_chunk, ngram=draft_ngram)` (defaults: the
        sampler's), one guess of the continuation per row (may be empty); `stop`: end each row once
        its action is out (`ActionStop`), from each row's `stop_states` (`stop.start(forced
        prefix)`; default 0: nothing of the marker forced).
        """
        if drafts is not None:
            if strategy is not None:
                raise ValueError("Sampler: pass drafts= or strategy=, not both (drafts= is Speculate(drafts))")
            strategy = Speculate(drafts, chunk=self.draft_chunk if draft_chunk is None else int(draft_chunk),
                                 ngram=self.draft_ngram if draft_ngram is None else int(draft_ngram))
        strategy = OneToken() if strategy is None else strategy
        budget = self.max_new_tokens if max_new_tokens is None else int(max_new_tokens)
        rule = self.rule if rule is None else rule
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[0] != len(prompts):
            raise ValueError(f"Sampler: images must be uint8[B, H, W, 3] with B = {len(prompts)} prompts, "
                             f"got shape {images.shape}")
        has_image = np.ones(len(prompts), bool) if has_image is None else np.asarray(has_image, bool)
        length = self.prompt_bucket(max(len(p) for p in prompts))
        tokens, mask = pad_prompts(prompts, length, self.pad_id)
        # A batch without any image skips the towers and the patch slots (VLA.prefill, images=None):
        # the same tokens, without P masked slots in every decode step's attention.
        text_only = not has_image.any()
        prompt_slots = length + (0 if text_only else self.num_patches)
        strategy = strategy.prepared(len(prompts), budget, self.pad_id)
        cache_size = prompt_slots + budget + strategy.extra_slots()
        rng = jax.random.key(0) if rng is None else rng
        stop_states = np.zeros(len(prompts), np.int32) if stop_states is None else \
            np.asarray(stop_states, np.int32).reshape(len(prompts))
        windows = (cache_size,) if self.min_window is None else \
            attention_windows(prompt_slots, cache_size, self.min_window)

        start = time.perf_counter()
        # The prompt fills a cache of the first window's size; the decode loops grow it (`KVCache.resized`).
        vision = (None, None) if text_only else (images, has_image)
        logits, cache = self._prefill(self.params, tokens, mask, *vision, cache_size=windows[0])
        jax.block_until_ready(logits)
        prefilled = time.perf_counter()
        out = self._decode(self.params, logits, cache, rng, stop_states, strategy, rule=rule, max_new_tokens=budget,
                           windows=windows, stop=stop)
        out_tokens, logprobs, lengths, done, stats = jax.device_get(out)
        finished = time.perf_counter()
        return SampleOutput(tokens=np.asarray(out_tokens), logprobs=np.asarray(logprobs),
                            lengths=np.asarray(lengths), finished=np.asarray(done), prompt_length=length,
                            prefill_s=prefilled - start, decode_s=finished - prefilled,
                            **strategy.output_fields(stats))

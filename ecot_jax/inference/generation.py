"""From images + instructions + forced prefixes to decoded chains and action ids (batched).

Owns the text side of generation: prompt ids (through `TokenBatcher.inference_prompts`), decoding
the generated ids back to chain text, splitting off the action, and image preparation. The model
side is `Sampler`; the reuse logic (freeze, async, correction) is `ECoTPolicy`'s.

A generated robot answer is `<reasoning> ACTION: ▁ a1 .. a7`: the decode ends each row at its
seventh action token (`ActionStop`), as OpenVLA's `predict_action` generates exactly the action's
tokens, or at an EOS the model writes before that. The action is the last 7 ids (before EOS, if
the answer ends with one). (The reference HF `predict_action` of ECoT took the last 7 ids
*including* EOS, losing one action dimension; `eos_in_action=True` reproduces that, for
comparisons only, and then decodes on to EOS.)

With a `Sampler` and the checkpoint's tokenizer,
`ChainGenerator(sampler, tokenizer, prompt_style="vicuna", chain_layout="released")` and
`[g] = generator.generate(images, ["put the cup away"], ["TASK:"])` give a `Generation` with
`g.chain_text` like "TASK: put the cup away PLAN: ...", `g.action_ids` int32[7] and
`g.action_valid`. Generated ids are untrusted: `decode_generation` turns any ids into a
`Generation` with `problems`, never an exception; instructions that are not text, empty, or too
long for the model's context are a ValueError (`checked_prompt_ids`).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ecot_jax.inference.action_stop import ActionStop
from ecot_jax.inference.sampler import Sampler
from ecot_jax.text.actions import ActionTokenizer
from ecot_jax.text.batches import TokenBatcher
from ecot_jax.text.chains import ParsedChain, Tag, parse_chain, tag_spans

ACTION_DIM = 7
# Prismatic / OpenVLA's Llama context (`model_max_length` of their tokenizer): used when the
# tokenizer states none.
DEFAULT_CONTEXT_TOKENS = 2048


def check_instruction(instruction) -> str:
    """A robot instruction must be non-empty text; anything else is the caller's error.

    >>> check_instruction(5)
    Traceback (most recent call last):
    ...
    ValueError: instruction must be a string (the task in words), got int 5
    """
    if not isinstance(instruction, str):
        raise ValueError(f"instruction must be a string (the task in words), got "
                         f"{type(instruction).__name__} {instruction!r:.60}")
    if not instruction.strip():
        raise ValueError(f"instruction is empty ({instruction!r}); pass the task in words, "
                         "e.g. 'put the carrot on the plate'")
    return instruction


def check_image(image: np.ndarray) -> np.ndarray:
    """`image` as an array, after refusing anything but `uint8[H, W, 3]`."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be uint8[H, W, 3] (RGB), got {image.dtype}{list(image.shape)}; "
                         "convert floats with (x * 255).astype(np.uint8)")
    return image


def prepare_image(image: np.ndarray, size: int) -> np.ndarray:
    """Checks `image: uint8[H, W, 3]` and resizes it to `uint8[size, size, 3]` if needed.

    The resize is the training pipeline's own (`ecot_jax.image_resize`: TF
    lanczos3 + antialias), so a robot camera frame reaches the model exactly as the training
    frames did (PIL's Lanczos differs on a quarter of the pixels of a noisy 256x320 frame).
    """
    image = check_image(image)
    if image.shape[:2] != (size, size):
        from ecot_jax.image_resize import resize_frames  # TensorFlow: only when a resize is needed

        image = resize_frames(image, size)
    return image


def prepare_images(images: Sequence[np.ndarray], size: int) -> np.ndarray:
    """`prepare_image` for a batch -> `uint8[B, size, size, 3]`, resizing all frames of one shape
    in one TF call (the same pixels as one by one; a per-frame call costs ~10 ms of host time,
    which grew a batched step's cost with its rows)."""
    checked = [check_image(image) for image in images]
    out = np.empty((len(checked), size, size, 3), np.uint8)
    by_shape: dict[tuple, list[int]] = {}
    for row, image in enumerate(checked):
        if image.shape[:2] == (size, size):
            out[row] = image
        else:
            by_shape.setdefault(image.shape, []).append(row)
    if by_shape:
        from ecot_jax.image_resize import resize_frames

        for rows in by_shape.values():
            out[rows] = resize_frames(np.stack([checked[r] for r in rows]), size)
    return out


@dataclasses.dataclass(frozen=True)
class Generation:
    """One decoded answer."""

    forced_prefix: str  # answer text that was forced (part of the prompt)
    text: str  # forced prefix + generated text up to EOS (action tokens decoded as characters)
    chain_text: str  # the reasoning: `text` before " ACTION:" ("" for action-only layouts)
    parsed: ParsedChain
    generated_ids: np.ndarray  # int32[n]: generated ids, up to the action's last or to EOS
    action_ids: np.ndarray  # int32[7]
    normalized_action: np.ndarray  # f32[7] bin centres in [-1, 1]
    action_valid: bool  # 7 action ids end the answer (before its EOS, if any)
    finished: bool  # the answer ended within the token budget: its action is complete, or EOS came
    problems: tuple[str, ...]  # why the action is invalid, plus the chain parser's problems
    # tokens where constrained action decoding excluded the model's own most likely token (0
    # unconstrained, or where the decode strategy does not count them)
    overruled: int = 0

    @property
    def num_tokens(self) -> int:
        return int(len(self.generated_ids))


def split_action(generated: Sequence[int], eos_id: int, finished: bool, action_tokenizer: ActionTokenizer,
                 eos_in_action: bool = False) -> tuple[np.ndarray, bool, list[str]]:
    """The 7 action ids of one generation, whether they are valid, and what is wrong otherwise.

    >>> split_action([5, 9, 1000, 1001, 1002, 1003, 1004, 1005, 1006, 2], 2, True, ActionTokenizer(1024))[:2]
    (array([1000, 1001, 1002, 1003, 1004, 1005, 1006], dtype=int32), True)
    >>> split_action([5, 9, 1000, 1001, 1002, 1003, 1004, 1005, 1006], 2, True, ActionTokenizer(1024))[1]
    True
    """
    generated = list(generated)
    problems = []
    ends_with_eos = bool(generated) and generated[-1] == eos_id
    if finished:
        # Index of EOS (or one past it); an answer stopped at its action has no EOS.
        end = len(generated) - 1 if ends_with_eos and not eos_in_action else len(generated)
    else:
        end = len(generated)
        problems.append(f"no EOS within the token budget ({len(generated)} tokens); action read from the last {ACTION_DIM}")
    ids = np.asarray(generated[max(0, end - ACTION_DIM):end], dtype=np.int32)
    if len(ids) < ACTION_DIM:
        problems.append(f"only {len(ids)} tokens before EOS, need {ACTION_DIM} action tokens")
        ids = np.concatenate([np.full(ACTION_DIM - len(ids), action_tokenizer.last_id, np.int32), ids])
    not_action = ~action_tokenizer.is_action(ids)
    if not_action.any():
        problems.append(f"action dims {np.flatnonzero(not_action).tolist()} are not action tokens (ids {ids.tolist()})")
    return ids, not problems, problems


class ChainGenerator:
    """Batched generation of robot answers with a `Sampler` and the checkpoint's tokenizer."""

    def __init__(self, sampler: Sampler, tokenizer, *, prompt_style: str, chain_layout: str,
                 eos_in_action: bool = False, constrain_actions: bool = False):
        self.sampler = sampler
        self.tokenizer = tokenizer
        self.action_tokenizer = ActionTokenizer.for_tokenizer(tokenizer)
        self.chain_layout = chain_layout
        self.reasoning = chain_layout != "none"
        # max_len only bounds training rows; inference prompts are not cut.
        self.batcher = TokenBatcher(tokenizer, max_len=1 << 20, prompt_style=prompt_style,
                                    action_tokenizer=self.action_tokenizer, action_tag=self.reasoning)
        self.eos_in_action = eos_in_action
        if eos_in_action and constrain_actions:
            raise ValueError("ChainGenerator: constrain_actions needs the stop-at-action rule, which the reference's "
                             "EOS-in-action reading (eos_in_action=True) turns off")
        self.constrain_actions = constrain_actions
        # The reference's EOS-in-action reading needs the EOS, so it decodes past the action.
        self.stop = None if eos_in_action else ActionStop(
            marker=self.batcher.action_marker_ids(), first_id=self.action_tokenizer.first_id,
            last_id=self.action_tokenizer.last_id, dims=ACTION_DIM, constrained=constrain_actions,
            spacer=self.batcher.space_id)
        self.image_size = int(sampler.model.config.image_size)

    def second_instance(self) -> "ChainGenerator":
        """Another generator on the same `Sampler` (its compiled programs are thread-safe), for the
        async mode's background thread; per-call state (`last_sample`) is its own."""
        return ChainGenerator(self.sampler, self.tokenizer, prompt_style=self.batcher.prompt_style,
                              chain_layout=self.chain_layout, eos_in_action=self.eos_in_action,
                              constrain_actions=self.constrain_actions)

    @property
    def full_prefix(self) -> str:
        """The prefix that starts a fresh answer: `TASK:` with reasoning, nothing without."""
        return Tag.TASK.value if self.reasoning else ""

    @property
    def context_tokens(self) -> int:
        """The model's context: the tokenizer's `model_max_length`, else DEFAULT_CONTEXT_TOKENS."""
        limit = getattr(self.tokenizer, "model_max_length", None)
        return int(limit) if isinstance(limit, int) and 0 < limit < 1 << 24 else DEFAULT_CONTEXT_TOKENS

    def checked_prompt_ids(self, instructions: Sequence[str], prefixes: Sequence[str],
                           max_new_tokens: int | None = None) -> list[list[int]]:
        """`prompt_ids`, after refusing (ValueError) an instruction that is not text or is empty,
        and a prompt that leaves no room in the context for the image patches and the token
        budget: a model is never run past its context."""
        for instruction in instructions:
            check_instruction(instruction)
        prompts = self.prompt_ids(instructions, prefixes)
        budget = self.sampler.max_new_tokens if max_new_tokens is None else int(max_new_tokens)
        room = self.context_tokens - int(self.sampler.num_patches) - budget
        for instruction, prompt in zip(instructions, prompts):
            if len(prompt) > room:
                raise ValueError(
                    f"instruction {instruction[:60]!r}{'...' if len(instruction) > 60 else ''} makes a "
                    f"{len(prompt)}-token prompt; with {self.sampler.num_patches} image patches and "
                    f"{budget} new tokens that passes the model's {self.context_tokens}-token context. "
                    f"Shorten it (prompts of up to {max(room, 0)} tokens fit) or lower max_new_tokens")
        return prompts

    def prompt_ids(self, instructions: Sequence[str], prefixes: Sequence[str]) -> list[list[int]]:
        if not self.reasoning and any(prefixes):
            raise ValueError(f"chain_layout 'none' (action-only checkpoint) cannot force reasoning prefixes, got {list(prefixes)}")
        return self.batcher.inference_prompts(list(instructions), list(prefixes))

    def generate(self, images: np.ndarray, instructions: Sequence[str], prefixes: Sequence[str], *,
                 rng=None, max_new_tokens: int | None = None, strategy=None, drafts=None,
                 **draft_options) -> list[Generation]:
        """`images: uint8[B, H, W, 3]`, one instruction and one forced answer prefix per row;
        `strategy`: the sampler's decode loop (`ecot_jax.inference.decoding`; default one token a
        call); `drafts` (one id list per row) and `draft_chunk` / `draft_ngram`: short for
        `strategy=Speculate(...)`, as in `Sampler.__call__`."""
        if not len(images) == len(instructions) == len(prefixes):
            raise ValueError(f"generate: {len(images)} images, {len(instructions)} instructions and "
                             f"{len(prefixes)} prefixes; they must match")
        prompts = self.checked_prompt_ids(instructions, prefixes, max_new_tokens)
        images = prepare_images(images, self.image_size)
        bare = self.prompt_ids(instructions, [""] * len(instructions)) if self.reasoning else prompts
        forced = [prompt[len(bare_prompt):] for prompt, bare_prompt in zip(prompts, bare)]
        stop_states = None if self.stop is None else [self.stop.start(ids) for ids in forced]
        out = self.sampler(prompts, images, rng=rng, max_new_tokens=max_new_tokens, strategy=strategy,
                           drafts=drafts, stop=self.stop, stop_states=stop_states, **draft_options)
        self.last_sample = out
        results = []
        for row, (prefix_ids, prefix) in enumerate(zip(forced, prefixes)):
            generation = self.decode_generation(prefix, prefix_ids, out.row(row), bool(out.finished[row]))
            if out.overruled is not None and out.overruled[row]:
                generation = dataclasses.replace(generation, overruled=int(out.overruled[row]))
            results.append(generation)
        return results

    def decode_generation(self, prefix: str, prefix_ids: Sequence[int], generated: Sequence[int],
                          finished: bool) -> Generation:
        return decode_generation(self.tokenizer, self.action_tokenizer, chain_layout=self.chain_layout,
                                 eos_id=self.sampler.eos_id, prefix=prefix, prefix_ids=prefix_ids,
                                 generated=generated, finished=finished, eos_in_action=self.eos_in_action)


def decode_generation(tokenizer, action_tokenizer: ActionTokenizer, *, chain_layout: str, eos_id: int, prefix: str,
                      prefix_ids: Sequence[int], generated: Sequence[int], finished: bool,
                      eos_in_action: bool = False) -> Generation:
    """One row's generated ids -> its `Generation`. The ids are untrusted (any ids, in any order,
    out-of-vocabulary ones included): the text, parse and action come back with `problems`,
    never an exception."""
    reasoning = chain_layout != "none"
    generated = [int(i) for i in generated]
    body = generated[:-1] if generated and generated[-1] == eos_id else generated  # without EOS
    text = prefix + _decode_answer(tokenizer, list(prefix_ids), body) if reasoning else ""
    action_ids, valid, problems = split_action(generated, eos_id, finished, action_tokenizer, eos_in_action)
    parsed = parse_chain(text, chain_layout) if reasoning else ParsedChain()
    return Generation(
        forced_prefix=prefix, text=text, chain_text=chain_before_action(text), parsed=parsed,
        generated_ids=np.asarray(generated, np.int32), action_ids=action_ids,
        normalized_action=action_tokenizer.decode(action_ids), action_valid=valid,
        finished=finished, problems=tuple(problems + (parsed.problems if reasoning else [])),
    )


def _decode_answer(tokenizer, prefix_ids: list[int], generated: list[int]) -> str:
    # Decode prefix + generation together (tokenizers treat a leading "▁" specially) and keep
    # the part after the prefix's own decoding.
    head = tokenizer.decode(prefix_ids, skip_special_tokens=False)
    both = tokenizer.decode(prefix_ids + generated, skip_special_tokens=False)
    return both[len(head):] if both.startswith(head) else both


def chain_before_action(text: str) -> str:
    """The reasoning part of an answer: everything before the `ACTION:` tag, right-stripped.

    >>> chain_before_action("TASK: t PLAN: p ACTION: xyz")
    'TASK: t PLAN: p'
    """
    for tag, start, _ in tag_spans(text):
        if tag is Tag.ACTION:
            return text[:start].rstrip()
    return text.rstrip()


def high_level_prefix(chain_text: str) -> str | None:
    """The chain up to the first low-level tag (MOVE REASONING, MOVE, GRIPPER POSITION, ACTION),
    that tag included (` MOVE REASONING:` for the released layout): the forced prefix of a frozen step. None when the chain has
    no TASK: or no low-level tag to cut at (then the next step regenerates from `TASK:`).

    >>> high_level_prefix("TASK: t PLAN: p SUBTASK: s MOVE REASONING: mr MOVE: left")
    'TASK: t PLAN: p SUBTASK: s MOVE REASONING:'
    """
    low_level = (Tag.MOVE_REASONING, Tag.MOVE, Tag.GRIPPER_POSITION, Tag.ACTION)
    spans = tag_spans(chain_text)
    if not spans or spans[0][0] is not Tag.TASK or spans[0][1] != 0:
        return None
    for tag, start, _ in spans:
        if tag in low_level:
            head = chain_text[:start].rstrip()
            return f"{head} {tag.value}" if head else None
    return None

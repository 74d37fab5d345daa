"""From images + instructions + forced prefixes to decoded chains and action ids (batched).

Owns the text side of generation: prompt ids (through `TokenBatcher.inference_prompts`), decoding
the generated ids back to chain text, splitting off the action, and image preparation. The model
side is `Sampler`; the reuse logic (freeze, async, correction) is `ECoTPolicy`'s.

A generated robot answer is `<reasoning> ACTION: ▁ a1 .. a7 </s>`; the action is the last 7 ids
before EOS. (The reference HF `predict_action` took the last 7 ids *including* EOS, losing one
action dimension; `eos_in_action=True` reproduces that, for comparisons only.)

>>> generator = ChainGenerator(sampler, tokenizer, prompt_style="vicuna", chain_layout="released")
>>> [g] = generator.generate(images, ["put the cup away"], ["TASK:"])
>>> g.chain_text[:30], g.action_ids.shape, g.action_valid
('TASK: put the cup away PLAN: ', (7,), True)
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ecot_jax.inference.sampler import Sampler
from ecot_jax.text.actions import ActionTokenizer
from ecot_jax.text.batches import TokenBatcher
from ecot_jax.text.chains import ParsedChain, Tag, parse_chain, tag_spans

ACTION_DIM = 7


def prepare_image(image: np.ndarray, size: int) -> np.ndarray:
    """Checks `image: uint8[H, W, 3]` and resizes it to `uint8[size, size, 3]` if needed.

    The resize is the training pipeline's own (`ecot_jax.data.transforms.resize_image`: TF
    lanczos3 + antialias), so a robot camera frame reaches the model exactly as the training
    frames did (PIL's Lanczos differs on a quarter of the pixels of a noisy 256x320 frame).
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"image must be uint8[H, W, 3] (RGB), got {image.dtype}{list(image.shape)}; "
                         "convert floats with (x * 255).astype(np.uint8)")
    if image.shape[:2] != (size, size):
        from ecot_jax.data.transforms import resize_image  # TensorFlow: only when a resize is needed

        image = resize_image(image, size).numpy()
    return image


@dataclasses.dataclass(frozen=True)
class Generation:
    """One decoded answer."""

    forced_prefix: str  # answer text that was forced (part of the prompt)
    text: str  # forced prefix + generated text up to EOS (action tokens decoded as characters)
    chain_text: str  # the reasoning: `text` before " ACTION:" ("" for action-only layouts)
    parsed: ParsedChain
    generated_ids: np.ndarray  # int32[n]: generated ids up to and including EOS
    action_ids: np.ndarray  # int32[7]
    normalized_action: np.ndarray  # f32[7] bin centres in [-1, 1]
    action_valid: bool  # 7 action ids found right before EOS
    finished: bool  # EOS was generated within the token budget
    problems: tuple[str, ...]  # why the action is invalid, plus the chain parser's problems

    @property
    def num_tokens(self) -> int:
        return int(len(self.generated_ids))


def split_action(generated: Sequence[int], eos_id: int, finished: bool, action_tokenizer: ActionTokenizer,
                 eos_in_action: bool = False) -> tuple[np.ndarray, bool, list[str]]:
    """The 7 action ids of one generation, whether they are valid, and what is wrong otherwise.

    >>> split_action([5, 9, 1000, 1001, 1002, 1003, 1004, 1005, 1006, 2], 2, True, ActionTokenizer(1024))[:2]
    (array([1000, 1001, 1002, 1003, 1004, 1005, 1006], dtype=int32), True)
    """
    generated = list(generated)
    problems = []
    if finished:
        end = len(generated) if eos_in_action else len(generated) - 1  # index of EOS (or one past it)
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
                 eos_in_action: bool = False):
        self.sampler = sampler
        self.tokenizer = tokenizer
        self.action_tokenizer = ActionTokenizer.for_tokenizer(tokenizer)
        self.chain_layout = chain_layout
        self.reasoning = chain_layout != "none"
        # max_len only bounds training rows; inference prompts are not cut.
        self.batcher = TokenBatcher(tokenizer, max_len=1 << 20, prompt_style=prompt_style,
                                    action_tokenizer=self.action_tokenizer, action_tag=self.reasoning)
        self.eos_in_action = eos_in_action
        self.image_size = int(sampler.model.config.image_size)

    def second_instance(self) -> "ChainGenerator":
        """Another generator on the same `Sampler` (its compiled programs are thread-safe), for the
        async mode's background thread; per-call state (`last_sample`) is its own."""
        return ChainGenerator(self.sampler, self.tokenizer, prompt_style=self.batcher.prompt_style,
                              chain_layout=self.chain_layout, eos_in_action=self.eos_in_action)

    @property
    def full_prefix(self) -> str:
        """The prefix that starts a fresh answer: `TASK:` with reasoning, nothing without."""
        return Tag.TASK.value if self.reasoning else ""

    def prompt_ids(self, instructions: Sequence[str], prefixes: Sequence[str]) -> list[list[int]]:
        if not self.reasoning and any(prefixes):
            raise ValueError(f"chain_layout 'none' (action-only checkpoint) cannot force reasoning prefixes, got {list(prefixes)}")
        return self.batcher.inference_prompts(list(instructions), list(prefixes))

    def _decode_answer(self, prefix_ids: list[int], generated: list[int]) -> str:
        # Decode prefix + generation together (tokenizers treat a leading "▁" specially) and keep
        # the part after the prefix's own decoding.
        head = self.tokenizer.decode(prefix_ids, skip_special_tokens=False)
        both = self.tokenizer.decode(prefix_ids + generated, skip_special_tokens=False)
        return both[len(head):] if both.startswith(head) else both

    def generate(self, images: np.ndarray, instructions: Sequence[str], prefixes: Sequence[str], *,
                 rng=None, max_new_tokens: int | None = None, drafts=None, **draft_options) -> list[Generation]:
        """`images: uint8[B, H, W, 3]`, one instruction and one forced answer prefix per row;
        `drafts` (one id list per row) and `draft_options` go to the sampler's speculative decode."""
        if not len(images) == len(instructions) == len(prefixes):
            raise ValueError(f"generate: {len(images)} images, {len(instructions)} instructions and "
                             f"{len(prefixes)} prefixes; they must match")
        images = np.stack([prepare_image(im, self.image_size) for im in images])
        prompts = self.prompt_ids(instructions, prefixes)
        bare = self.prompt_ids(instructions, [""] * len(instructions)) if self.reasoning else prompts
        out = self.sampler(prompts, images, rng=rng, max_new_tokens=max_new_tokens, drafts=drafts, **draft_options)
        self.last_sample = out
        results = []
        for row, (prompt, prefix) in enumerate(zip(prompts, prefixes)):
            generated = out.row(row)
            finished = bool(out.finished[row])
            prefix_ids = prompt[len(bare[row]):] if self.reasoning else []
            body = generated[:-1] if finished else generated  # without EOS
            text = prefix + self._decode_answer(prefix_ids, body) if self.reasoning else ""
            action_ids, valid, problems = split_action(generated, self.sampler.eos_id, finished,
                                                       self.action_tokenizer, self.eos_in_action)
            parsed = parse_chain(text, self.chain_layout) if self.reasoning else ParsedChain()
            results.append(Generation(
                forced_prefix=prefix, text=text, chain_text=chain_before_action(text), parsed=parsed,
                generated_ids=np.asarray(generated, np.int32), action_ids=action_ids,
                normalized_action=self.action_tokenizer.decode(action_ids), action_valid=valid,
                finished=finished, problems=tuple(problems + (parsed.problems if self.reasoning else [])),
            ))
        return results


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

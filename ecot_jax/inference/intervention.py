"""Language corrections of the robot's reasoning through an LLM (the ECoT paper's interventions).

A person watching the robot says what is wrong ("the cup is on the right, not the left"); an LLM
rewrites the current chain accordingly; the policy then forces the rewritten chain (or its
high-level part) for a few steps. The LLM is any `client: Callable[[str], str]` (prompt -> reply),
so no service is tied in (and none is called in tests).

Example (a sketch, not run)::

    corrector = LLMCorrector(client=my_chat_model)                  # e.g. a wrapper around an API
    corrector.apply(policy, "the cup is on the right", hold_steps=5)  # uses policy.last_output
    # -> 'TASK: put the cup in the bowl PLAN: ... MOVE: move right ...'
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from ecot_jax.text.chains import Tag, parse_chain, tag_spans


def intervention_prompt(instruction: str, chain: str, feedback: str) -> str:
    """The prompt asking an LLM to rewrite `chain` so that it follows a person's `feedback`."""
    tags = [tag.value for tag, _, _ in tag_spans(chain)] or [t.value for t in Tag if t is not Tag.ACTION]
    return (
        "You are correcting the step-by-step reasoning of a robot arm controlled by a vision-language-action model.\n"
        f"The robot's task: {instruction.strip()}\n"
        f"The robot's current reasoning:\n{chain.strip()}\n"
        f"A person watching the robot gives this feedback: {feedback.strip()}\n"
        "Rewrite the reasoning so that the robot acts on the feedback. Keep the same tags in the same order "
        f"({', '.join(tags)}), keep the format of every field (object boxes as 'name [x0, y0, x1, y1]', gripper "
        "positions as a list of integers), and change only what the feedback requires.\n"
        "Answer with the corrected reasoning on a single line that starts with 'TASK:' and nothing else."
    )


def extract_chain(reply: str) -> str:
    """The chain in an LLM reply: from the first `TASK:` to the end of that line, code fences removed.

    Example (a sketch, not run)::

        extract_chain("Sure! Here it is:\\n```\\nTASK: t PLAN: p\\n```")
        # -> 'TASK: t PLAN: p'
    """
    for line in reply.replace("```", "\n").splitlines():
        start = line.find(Tag.TASK.value)
        if start >= 0:
            return line[start:].strip()
    raise ValueError(f"the LLM reply holds no chain starting with {Tag.TASK.value!r}: {reply[:200]!r}")


@dataclasses.dataclass(frozen=True)
class LLMCorrector:
    """Turns language feedback into a corrected chain with `client(prompt) -> reply`."""

    client: Callable[[str], str]

    def propose(self, instruction: str, chain: str, feedback: str) -> str:
        """The corrected chain (raises ValueError when the reply holds none or it does not parse)."""
        corrected = extract_chain(self.client(intervention_prompt(instruction, chain, feedback)))
        parsed = parse_chain(corrected)
        if parsed.task is None:
            raise ValueError(f"the corrected chain has no TASK: field: {corrected[:200]!r}")
        return corrected

    def apply(self, policy, feedback: str, *, hold_steps: int, scope: str = "high_level") -> str:
        """Correct the policy's latest chain and hold the correction for `hold_steps` steps."""
        if policy.last_output is None or not policy.last_output.chain_text:
            raise ValueError("LLMCorrector.apply: the policy has no chain yet; call policy.step(...) first")
        corrected = self.propose(policy.last_instruction, policy.last_output.chain_text, feedback)
        policy.correct(corrected, hold_steps=hold_steps, scope=scope)
        return corrected

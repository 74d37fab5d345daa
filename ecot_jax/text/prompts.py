"""Prompt templates of the reference models: Prismatic's "pure" and "vicuna" (v1.5) builders.

The strings are those OpenVLA / ECoT train and prompt with (`prismatic/models/backbones/llm/
prompting/`). The style is a config value stored with checkpoints, so inference uses the
template the model was trained with.

>>> b = PromptBuilder("pure")
>>> b.add_turn("human", robot_question("Pick up the Cup"))
'In: What action should the robot take to pick up the cup?\\nOut: '
>>> b.add_turn("gpt", "TASK: t ACTION: x")
'TASK: t ACTION: x</s>'
>>> PromptBuilder("vicuna").potential_prompt("hi")
"A chat between a curious user and an artificial intelligence assistant. The assistant gives helpful, detailed, and polite answers to the user's questions. USER: hi ASSISTANT:"
"""

from __future__ import annotations

PROMPT_STYLES = ("pure", "vicuna")

# Vicuna v1.5 / LLaVA system prompt (the same for Prismatic VLM data and OpenVLA robot data).
VICUNA_SYSTEM_PROMPT = (
    "A chat between a curious user and an artificial intelligence assistant. "
    "The assistant gives helpful, detailed, and polite answers to the user's questions."
)

BOS_TEXT, EOS_TEXT = "<s>", "</s>"
ROLES = ("human", "gpt")


def robot_question(instruction: str) -> str:
    """The robot query of OpenVLA / ECoT; the instruction is lower-cased like the reference.

    >>> robot_question("Put the SPOON on the towel")
    'What action should the robot take to put the spoon on the towel?'
    """
    return f"What action should the robot take to {instruction.lower()}?"


def clean_message(message: str) -> str:
    """What the reference does to every turn's text before templating: drop `<image>`, strip."""
    return message.replace("<image>", "").strip()


class PromptBuilder:
    """Multi-turn prompt in one of `PROMPT_STYLES`; turns alternate human, gpt, human, ...

    `add_turn` returns the exact string the turn adds to the context (the VLM batcher tokenizes
    these one by one, like Prismatic's finetune dataset); `prompt` is the whole context without a
    leading BOS text and right-stripped (the tokenizer inserts BOS).
    """

    def __init__(self, style: str, system_prompt: str | None = None):
        if style not in PROMPT_STYLES:
            raise ValueError(f"Unknown prompt style {style!r}; choose one of {PROMPT_STYLES}.")
        if style == "pure" and system_prompt is not None:
            raise ValueError("The 'pure' prompt style has no system prompt; use style='vicuna'.")
        self.style = style
        self.system_prompt = None
        if style == "vicuna":
            self.system_prompt = (VICUNA_SYSTEM_PROMPT if system_prompt is None else system_prompt).strip() + " "
        self._text = ""
        self.num_turns = 0

    def _wrap_human(self, message: str) -> str:
        if self.style == "pure":
            return f"In: {message}\nOut: "
        wrapped = f"USER: {message} ASSISTANT: "
        # The system prompt opens the first human turn only.
        return self.system_prompt + wrapped if self.num_turns == 0 else wrapped

    @staticmethod
    def _wrap_gpt(message: str) -> str:
        # An empty answer becomes a single space (reference behaviour), then EOS text.
        return f"{message or ' '}{EOS_TEXT}"

    def add_turn(self, role: str, message: str) -> str:
        expected = ROLES[self.num_turns % 2]
        if role != expected:
            raise ValueError(f"Turn {self.num_turns} must be from {expected!r} (turns alternate human/gpt), got {role!r}.")
        message = clean_message(message)
        wrapped = self._wrap_human(message) if role == "human" else self._wrap_gpt(message)
        self._text += wrapped
        self.num_turns += 1
        return wrapped

    @property
    def prompt(self) -> str:
        return self._text.removeprefix(BOS_TEXT).rstrip()

    def get_prompt(self) -> str:
        return self.prompt

    def potential_prompt(self, message: str) -> str:
        """The prompt if `message` were added as the next (human) turn; the builder is unchanged.

        Like the reference's `get_potential_prompt`, `message` is used as given (no `<image>`
        removal or strip, unlike `add_turn`)."""
        if self.num_turns % 2 != 0:
            raise ValueError("potential_prompt needs the human's turn; the last turn was human.")
        return (self._text + self._wrap_human(message)).removeprefix(BOS_TEXT).rstrip()

"""A tiny Llama-style tokenizer trained on ECoT-like text, for tests and benches.

`build_tiny_tokenizer(out_dir)` trains it (about a second); tests get it once per session through
the `tiny_tokenizer_dir` / `tiny_tokenizer` fixtures in tests/conftest.py.
"""

from __future__ import annotations

import itertools

from ecot_jax.text.tokenizer import train_tiny_tokenizer

_INSTRUCTIONS = ["pick up the red cup", "put the spoon on the towel", "open the drawer", "move the pot to the left",
                 "place the carrot in the bowl", "close the microwave", "wipe the table with the sponge"]
_OBJECTS = ["a red cup", "the spoon", "a blue towel", "the drawer", "a silver pot", "an orange carrot", "the bowl"]
_MOVES = ["move left", "move right down", "move forward", "tilt up", "rotate clockwise", "close gripper", "stop"]


def tiny_corpus() -> list[str]:
    """Deterministic ECoT-like text: prompts of both styles, chains, numbers, a little prose."""
    system = ("A chat between a curious user and an artificial intelligence assistant. The assistant gives helpful, "
              "detailed, and polite answers to the user's questions.")
    texts = []
    for i, (instr, obj, move) in enumerate(itertools.product(_INSTRUCTIONS, _OBJECTS, _MOVES)):
        if i % 3:
            continue
        box = [(7 * i) % 256, (11 * i) % 256, (13 * i) % 256, (17 * i) % 256]
        grip = [(3 * i + k) % 256 for k in range(10)]
        chain = (f"TASK: {instr.capitalize()}. PLAN: Locate {obj}, reach it, {instr}. VISIBLE OBJECTS: {obj} {box} "
                 f"SUBTASK REASONING: The robot must first reach {obj}. SUBTASK: Reach {obj}. MOVE REASONING: "
                 f"{obj.capitalize()} is to the left of the gripper. MOVE: {move} GRIPPER POSITION: {grip} ACTION:")
        texts.append(f"{system} USER: What action should the robot take to {instr}? ASSISTANT: {chain}")
        texts.append(f"In: What action should the robot take to {instr}?\nOut: {chain}")
        texts.append(f"What is in the image? There is {obj} next to {_OBJECTS[i % len(_OBJECTS)]}, {i} items.")
    return texts


def build_tiny_tokenizer(out_dir, vocab_size: int = 1024):
    return train_tiny_tokenizer(tiny_corpus(), out_dir, vocab_size=vocab_size)

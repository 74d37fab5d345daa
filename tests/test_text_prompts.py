"""Prompt strings equal the reference builders' (Prismatic `base_prompter.py`, `vicuna_v15_prompter.py`),
written out literally here."""

import pytest

from ecot_jax.text.prompts import PromptBuilder, robot_question

SYSTEM = ("A chat between a curious user and an artificial intelligence assistant. The assistant gives helpful, "
          "detailed, and polite answers to the user's questions.")


def test_robot_question_lowercases_instruction():
    assert robot_question("Put The SPOON on the towel") == "What action should the robot take to put the spoon on the towel?"


def test_pure_single_turn_prompt_and_answer():
    b = PromptBuilder("pure")
    assert b.add_turn("human", "What action should the robot take to open the drawer?") == \
        "In: What action should the robot take to open the drawer?\nOut: "
    assert b.prompt == "In: What action should the robot take to open the drawer?\nOut:"
    assert b.add_turn("gpt", "TASK: t ACTION: xy") == "TASK: t ACTION: xy</s>"
    assert b.prompt == "In: What action should the robot take to open the drawer?\nOut: TASK: t ACTION: xy</s>"


def test_vicuna_multi_turn_with_image_tag_and_empty_answer():
    b = PromptBuilder("vicuna")
    assert b.add_turn("human", "<image>\nWhat is this? ") == f"{SYSTEM} USER: What is this? ASSISTANT: "
    assert b.add_turn("gpt", "") == " </s>"
    assert b.add_turn("human", "And that?") == "USER: And that? ASSISTANT: "
    assert b.add_turn("gpt", " A cup. ") == "A cup.</s>"
    assert b.prompt == f"{SYSTEM} USER: What is this? ASSISTANT:  </s>USER: And that? ASSISTANT: A cup.</s>"


def test_pure_multi_turn_and_potential_prompt():
    b = PromptBuilder("pure")
    b.add_turn("human", "q1")
    b.add_turn("gpt", "a1")
    assert b.potential_prompt("q2") == "In: q1\nOut: a1</s>In: q2\nOut:"
    assert b.prompt == "In: q1\nOut: a1</s>"
    assert PromptBuilder("vicuna").potential_prompt("hi") == f"{SYSTEM} USER: hi ASSISTANT:"
    # the reference's get_potential_prompt does not clean the message (add_turn does)
    assert PromptBuilder("pure").potential_prompt("<image>\n q ") == "In: <image>\n q \nOut:"


def test_custom_system_prompt_is_stripped_and_spaced():
    b = PromptBuilder("vicuna", system_prompt="  Be brief.  ")
    assert b.add_turn("human", "q") == "Be brief. USER: q ASSISTANT: "


@pytest.mark.parametrize("style", ["pure", "vicuna"])
def test_turn_order_is_enforced(style):
    b = PromptBuilder(style)
    with pytest.raises(ValueError, match="must be from 'human'"):
        b.add_turn("gpt", "x")
    b.add_turn("human", "x")
    with pytest.raises(ValueError, match="must be from 'gpt'"):
        b.add_turn("human", "y")


def test_unknown_style_names_choices():
    with pytest.raises(ValueError, match="llama2"):
        PromptBuilder("llama2")

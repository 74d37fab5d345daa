"""Token batches equal the reference's string-based construction (ECoT `RLDSBatchTransform`,
OpenVLA's, Prismatic's `FinetuneDataset`), re-stated literally here, wherever decoding the action
ids to text and re-tokenizing round-trips (always, for the tiny tokenizer's reserved tokens)."""

import numpy as np
import pytest

from ecot_jax.text.actions import ActionTokenizer
from ecot_jax.text.batches import TokenBatch, TokenBatcher
from ecot_jax.text.chains import build_chain
from ecot_jax.text.kinds import TokenKind as K
from ecot_jax.text.tokenizer import metaspace_id
from test_text_chains import FEATURES, RECORD

SYSTEM = ("A chat between a curious user and an artificial intelligence assistant. The assistant gives helpful, "
          "detailed, and polite answers to the user's questions.")
IGNORE = -100


def human_turn(style, instruction):
    question = f"What action should the robot take to {instruction.lower()}?"
    return f"In: {question}\nOut: " if style == "pure" else f"{SYSTEM} USER: {question} ASSISTANT: "


def reference_ecot(tok, style, instruction, chain, action_ids):
    """ECoT: whole prompt tokenized with BOS; labels = input_ids (everything supervised)."""
    gpt = f"{chain} ACTION: {tok.decode(list(action_ids))}".replace("<image>", "").strip() + "</s>"
    ids = tok((human_turn(style, instruction) + gpt).rstrip(), add_special_tokens=True).input_ids
    return ids, list(ids)


def reference_openvla(tok, style, instruction, action_ids):
    """OpenVLA: the answer is the action string; only the actions + EOS are labelled."""
    gpt = tok.decode(list(action_ids)).strip() + "</s>"
    ids = tok((human_turn(style, instruction) + gpt).rstrip(), add_special_tokens=True).input_ids
    labels = list(ids)
    labels[: -(len(action_ids) + 1)] = [IGNORE] * (len(ids) - len(action_ids) - 1)
    return ids, labels


def targets(labels):
    """Reference labels -> our loss_mask convention (token t is a target; BOS never is)."""
    return [t > 0 and label != IGNORE for t, label in enumerate(labels)]


@pytest.fixture(scope="module")
def acts(tiny_tokenizer):
    return ActionTokenizer.for_tokenizer(tiny_tokenizer)


def action_ids(acts, seed):
    return acts.encode(np.random.default_rng(seed).uniform(-1, 1, (7,)).astype(np.float32))


INSTRUCTIONS = ["Put the spoon on the towel", "open the drawer", "wipe the table with the sponge"]
CHAINS = [build_chain(RECORD, FEATURES, 0), build_chain(RECORD, {"bboxes": FEATURES["bboxes"]}, 1), ""]


@pytest.mark.parametrize("style", ["vicuna", "pure"])
@pytest.mark.parametrize("supervise_prompt", [False, True])
@pytest.mark.parametrize("reference_action_text", [False, True])
def test_robot_rows_equal_reference_construction(tiny_tokenizer, acts, style, supervise_prompt, reference_action_text):
    tok = tiny_tokenizer
    ids = np.stack([action_ids(acts, s) for s in range(3)])
    batcher = TokenBatcher(tok, 224, style, acts, supervise_prompt=supervise_prompt,
                           reference_action_text=reference_action_text)
    batch = batcher.robot(INSTRUCTIONS, CHAINS, ids)
    assert batch.tokens.shape == (3, 224) and batch.tokens.dtype == np.int32 and batch.kinds.dtype == np.int8
    for b in range(3):
        ref_ids, ref_labels = reference_ecot(tok, style, INSTRUCTIONS[b], CHAINS[b], ids[b])
        n = len(ref_ids)
        assert batch.tokens[b, :n].tolist() == ref_ids
        assert batch.token_mask[b].tolist() == [True] * n + [False] * (224 - n)
        assert (batch.tokens[b, n:] == tok.pad_token_id).all() and (batch.kinds[b, n:] == K.PAD).all()
        if supervise_prompt:  # the reference (embodied-CoT issue #32): every token after BOS
            assert batch.loss_mask[b, :n].tolist() == targets(ref_labels)
        else:  # answer only: from the first chain token (or ACTION:) to EOS
            gpt = f"{CHAINS[b]} ACTION: {tok.decode(list(ids[b]))}".strip() + "</s>"
            assert tok.decode(batch.tokens[b][batch.loss_mask[b]]) == gpt
            assert batch.kinds[b][batch.loss_mask[b]].min() >= K.TASK
        assert not batch.loss_mask[b, n:].any()
        # the row ends "ACTION:" "▁" a1..a7 EOS
        assert batch.tokens[b, n - 9] == metaspace_id(tok) and batch.kinds[b, n - 9] == K.ACTION_TAG
        assert batch.tokens[b, n - 8:n - 1].tolist() == ids[b].tolist() and (batch.kinds[b, n - 8:n - 1] == K.ACTION).all()
        assert batch.kinds[b, n - 1] == K.EOS and batch.tokens[b, n - 1] == tok.eos_token_id
    assert batch.num_truncated_chains == 0 and batch.num_dropped == 0


@pytest.mark.parametrize("reference_action_text", [False, True])
def test_plain_openvla_rows_equal_reference(tiny_tokenizer, acts, reference_action_text):
    tok = tiny_tokenizer
    ids = np.stack([action_ids(acts, s) for s in range(2)])
    batcher = TokenBatcher(tok, 64, "pure", acts, action_tag=False, reference_action_text=reference_action_text)
    batch = batcher.robot(INSTRUCTIONS[:2], ["", ""], ids)
    for b in range(2):
        ref_ids, ref_labels = reference_openvla(tok, "pure", INSTRUCTIONS[b], ids[b])
        n = len(ref_ids)
        assert batch.tokens[b, :n].tolist() == ref_ids
        assert batch.loss_mask[b, :n].tolist() == targets(ref_labels)  # actions + EOS; the "▁" is prompt
        assert batch.kinds[b, n - 9] == K.PROMPT and batch.tokens[b, n - 9] == metaspace_id(tok)
        # OpenVLA inference: tokens("In: ...\nOut:") + [29871]; training rows start with exactly that.
        prompt = tok(human_turn("pure", INSTRUCTIONS[b]).rstrip()).input_ids + [metaspace_id(tok)]
        assert batcher.inference_prompt(INSTRUCTIONS[b], forced_prefix="") == prompt == ref_ids[:n - 8]
    with pytest.raises(ValueError, match="empty chains"):
        batcher.robot(["x"], ["TASK: t"], ids[:1])


@pytest.mark.parametrize("reference_action_text", [False, True])
def test_token_kinds_cover_each_tag_span(tiny_tokenizer, acts, reference_action_text):
    tok = tiny_tokenizer
    batcher = TokenBatcher(tok, 224, "vicuna", acts, reference_action_text=reference_action_text)
    batch = batcher.robot(INSTRUCTIONS[:1], CHAINS[:1], action_ids(acts, 0)[None])
    kinds, tokens = batch.kinds[0], batch.tokens[0]
    expected = {
        K.TASK: "TASK: Put the spoon on the towel.",
        K.PLAN: "PLAN: Grab the spoon, move it to the towel, release.",
        K.VISIBLE_OBJECTS: "VISIBLE OBJECTS: a towel [10, 20, 60, 80], the spoon [70, 75, 90, 95]",
        K.SUBTASK_REASONING: "SUBTASK REASONING: The spoon must be held first.",
        K.SUBTASK: "SUBTASK: Grab the spoon.",
        K.MOVE_REASONING: "MOVE REASONING: The spoon is left of and below the gripper.",
        K.MOVE: "MOVE: move left down",
        K.GRIPPER_POSITION: "GRIPPER POSITION: [100, 120, 98, 118, 95, 115, 93, 110, 93, 110]",
        K.ACTION_TAG: "ACTION:",
    }
    for kind, text in expected.items():
        span = np.flatnonzero(kinds == kind)
        assert (np.diff(span) == 1).all(), kind  # one contiguous span per tag
        assert tok.decode(tokens[span]).strip() == text
    prompt = np.flatnonzero(kinds == K.PROMPT)
    assert prompt.tolist() == list(range(len(prompt)))
    assert tok.decode(tokens[prompt], skip_special_tokens=True) == human_turn("vicuna", INSTRUCTIONS[0]).rstrip()


def test_inference_prompt_matches_reference_and_training_prefix(tiny_tokenizer, acts):
    tok = tiny_tokenizer
    batcher = TokenBatcher(tok, 160, "vicuna", acts)
    # Reference predict_action: tokens(prompt) then tokens("TASK:")[1:] (its BOS dropped).
    ref = tok(human_turn("vicuna", INSTRUCTIONS[0]).rstrip()).input_ids + tok("TASK:").input_ids[1:]
    assert batcher.inference_prompt(INSTRUCTIONS[0]) == ref
    row = batcher.robot(INSTRUCTIONS[:1], CHAINS[:1], action_ids(acts, 0)[None]).tokens[0]
    assert row[:len(ref)].tolist() == ref
    frozen = CHAINS[0].split(" MOVE REASONING: ")[0]
    ids = batcher.inference_prompt(INSTRUCTIONS[0], forced_prefix=frozen)
    assert row[:len(ids)].tolist() == ids
    assert batcher.inference_prompts(INSTRUCTIONS[:2], ["TASK:", ""])[1] == \
        tok(human_turn("vicuna", INSTRUCTIONS[1]).rstrip()).input_ids


def test_long_chains_lose_their_tail_tags_then_the_example(tiny_tokenizer, acts):
    tok = tiny_tokenizer
    ids = action_ids(acts, 3)
    pieces = ["TASK: Put the spoon on the towel.", "PLAN: Grab the spoon, move it to the towel, release.",
              "VISIBLE OBJECTS: a towel [10, 20, 60, 80], the spoon [70, 75, 90, 95]",
              "SUBTASK REASONING: The spoon must be held first.", "SUBTASK: Grab the spoon.",
              "MOVE REASONING: The spoon is left of and below the gripper.", "MOVE: move left down",
              "GRIPPER POSITION: [100, 120, 98, 118, 95, 115, 93, 110, 93, 110]"]
    assert " ".join(pieces) == CHAINS[0]
    lengths = [len(reference_ecot(tok, "pure", INSTRUCTIONS[0], " ".join(pieces[:k]), ids)[0]) for k in range(9)]
    for max_len, reference_text in [(lengths[8] - 1, False), (lengths[5], True), (lengths[5] + 1, False),
                                    (lengths[1], False), (lengths[0], True)]:
        batcher = TokenBatcher(tok, max_len, "pure", acts, reference_action_text=reference_text)
        batch = batcher.robot(INSTRUCTIONS[:1], CHAINS[:1], ids[None])
        k = max(k for k in range(9) if lengths[k] <= max_len)
        ref_ids, _ = reference_ecot(tok, "pure", INSTRUCTIONS[0], " ".join(pieces[:k]), ids)
        assert batch.tokens[0, :len(ref_ids)].tolist() == ref_ids
        assert batch.num_truncated_chains == 1 and batch.num_dropped == 0
    batch = TokenBatcher(tok, lengths[0] - 1, "pure", acts).robot(INSTRUCTIONS[:1], CHAINS[:1], ids[None])
    assert batch.num_dropped == 1 and batch.dropped.tolist() == [True]
    assert batch.token_mask[0].sum() == 1 and batch.tokens[0, 0] == tok.bos_token_id and not batch.loss_mask.any()


def reference_conversation(tok, style, conversation):
    """Prismatic FinetuneDataset: each turn's wrapped text, rstripped, tokenized alone (BOS on turn 0)."""
    ids, labels = [], []
    for t, (role, text) in enumerate(conversation):
        text = text.replace("<image>", "").strip()
        if role == "human":
            msg = f"In: {text}\nOut: " if style == "pure" else f"USER: {text} ASSISTANT: "
            msg = f"{SYSTEM} {msg}" if style == "vicuna" and t == 0 else msg
        else:
            msg = f"{text if text != '' else ' '}</s>"
        turn = tok(msg.rstrip(), add_special_tokens=t == 0).input_ids
        ids += turn
        labels += [IGNORE] * len(turn) if role == "human" else turn
    return ids, labels


@pytest.mark.parametrize("style", ["vicuna", "pure"])
def test_vlm_conversations_equal_reference(tiny_tokenizer, acts, style):
    tok = tiny_tokenizer
    conversations = [
        [("human", "<image>\nWhat is on the table?"), ("gpt", "A red cup and a spoon."),
         ("human", "Where is the cup?"), ("gpt", "Left of the spoon.")],
        [("human", "Say nothing."), ("gpt", "")],
    ]
    batch = TokenBatcher(tok, 96, style, acts, supervise_prompt=True).vlm(conversations)
    for b, conversation in enumerate(conversations):
        ref_ids, ref_labels = reference_conversation(tok, style, conversation)
        n = len(ref_ids)
        assert batch.tokens[b, :n].tolist() == ref_ids and batch.token_mask[b].sum() == n
        assert batch.loss_mask[b, :n].tolist() == targets(ref_labels) and not batch.loss_mask[b, n:].any()
        assert set(batch.kinds[b][batch.loss_mask[b]].tolist()) == {K.VLM_ANSWER, K.EOS}
    assert (batch.kinds[0] == K.EOS).sum() == 2
    cut = TokenBatcher(tok, 20, style, acts).vlm(conversations[:1])
    assert cut.num_truncated_conversations == 1 and cut.tokens[0].tolist() == reference_conversation(tok, style, conversations[0])[0][:20]
    with pytest.raises(ValueError, match="Conversation 0, turn 1"):
        TokenBatcher(tok, 20, style, acts).vlm([[("human", "a"), ("human", "b")]])


def test_concat_and_input_errors(tiny_tokenizer, acts):
    batcher = TokenBatcher(tiny_tokenizer, 128, "vicuna", acts)
    robot = batcher.robot(INSTRUCTIONS[:1], CHAINS[:1], action_ids(acts, 0)[None])
    both = TokenBatch.concat([robot, batcher.vlm([[("human", "hi"), ("gpt", "hello")]])])
    assert both.tokens.shape == (2, 128) and both.dropped.shape == (2,)
    with pytest.raises(ValueError, match="non-action ids"):
        batcher.robot(["x"], [""], np.array([[5, 6, 7]]))
    with pytest.raises(ValueError, match="B instructions"):
        batcher.robot(["x", "y"], [""], action_ids(acts, 0)[None])
    with pytest.raises(ValueError, match="for_tokenizer"):
        TokenBatcher(tiny_tokenizer, 128, "vicuna", ActionTokenizer())


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from ecot_jax.text.chains import LAYOUTS, tag_spans  # noqa: E402
from test_text_chains import FEATURE_RECORDS, RECORDS  # noqa: E402

KIND_OF_TAG = {"TASK:": K.TASK, "PLAN:": K.PLAN, "VISIBLE OBJECTS:": K.VISIBLE_OBJECTS,
               "SUBTASK REASONING:": K.SUBTASK_REASONING, "SUBTASK:": K.SUBTASK, "MOVE REASONING:": K.MOVE_REASONING,
               "MOVE:": K.MOVE, "GRIPPER POSITION:": K.GRIPPER_POSITION}


@settings(max_examples=40, deadline=None)
@given(RECORDS, FEATURE_RECORDS, st.integers(0, 6), st.sampled_from(sorted(LAYOUTS)), st.booleans(),
       st.sampled_from(["vicuna", "pure"]), st.text(alphabet="abcdef XYZ", min_size=1, max_size=20), st.booleans())
def test_random_chains_equal_reference_and_kinds_follow_tags(tiny_tokenizer, acts, record, features, step, layout,
                                                             strict, style, instruction, reference_text):
    tok = tiny_tokenizer
    chain = build_chain(record, features, step, layout=layout, strict=strict)
    ids = action_ids(acts, step)
    batcher = TokenBatcher(tok, 400, style, acts, reference_action_text=reference_text)
    batch = batcher.robot([instruction], [chain], ids[None])
    ref_ids, _ = reference_ecot(tok, style, instruction, chain, ids)
    assert batch.tokens[0, :len(ref_ids)].tolist() == ref_ids
    for tag, start, end in tag_spans(chain):
        span = batch.tokens[0][batch.kinds[0] == KIND_OF_TAG[tag.value]]
        assert tok.decode(span).strip() == chain[start:end].strip()
    assert batch.tokens[0][batch.kinds[0] == K.ACTION].tolist() == ids.tolist()

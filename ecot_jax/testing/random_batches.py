"""Random section-3 batches (docs/interfaces.md) for benchmarks and tests of the train step.

Rows look like real ones: BOS, a prompt, a reasoning span, 7 action-bin ids and EOS, right
padding; a `vlm_rows` share are text-only vision-language rows (`has_image` False, id -1).

>>> b = random_batch(np.random.default_rng(0), batch_size=4, text_len=32, vocab_size=1024)
>>> b["tokens"].shape, b["kinds"].dtype.name, int(b["dataset_id"].min()) >= -1
((4, 32), 'int8', True)
"""

from __future__ import annotations

import numpy as np

from ecot_jax.text.kinds import TokenKind


def random_batch(rng: np.random.Generator, *, batch_size: int, text_len: int, vocab_size: int,
                 image_size: int = 224, num_datasets: int = 3, vlm_rows: int = 0, action_window: int = 1) -> dict[str, np.ndarray]:
    """`vocab_size` is the base vocabulary (action ids are its last 256)."""
    tokens = np.zeros((batch_size, text_len), np.int32)
    kinds = np.zeros((batch_size, text_len), np.int8)
    loss_mask = np.zeros((batch_size, text_len), bool)
    token_mask = np.zeros((batch_size, text_len), bool)
    is_robot = np.arange(batch_size) >= vlm_rows
    for b in range(batch_size):
        length = int(rng.integers(text_len // 2, text_len + 1))
        prompt = max(2, length // 3)
        row = rng.integers(3, vocab_size - 256, size=length)
        row[0] = 1
        row_kinds = np.full(length, int(TokenKind.PROMPT), np.int8)
        if is_robot[b]:
            row[length - 8:length - 1] = rng.integers(vocab_size - 256, vocab_size, size=7)
            row_kinds[prompt:length - 8] = rng.integers(int(TokenKind.TASK), int(TokenKind.ACTION_TAG) + 1)
            row_kinds[length - 8:length - 1] = int(TokenKind.ACTION)
        else:
            row_kinds[prompt:length - 1] = int(TokenKind.VLM_ANSWER)
        row[length - 1] = 2
        row_kinds[length - 1] = int(TokenKind.EOS)
        tokens[b, :length], kinds[b, :length] = row, row_kinds
        token_mask[b, :length] = True
        loss_mask[b, prompt:length] = True
    return {
        "images": rng.integers(0, 256, size=(batch_size, image_size, image_size, 3), dtype=np.uint8),
        "has_image": is_robot.copy(),
        "tokens": tokens, "token_mask": token_mask, "loss_mask": loss_mask, "kinds": kinds,
        "actions": rng.uniform(-1, 1, size=(batch_size, action_window, 7)).astype(np.float32) * is_robot[:, None, None],
        "is_robot": is_robot,
        "dataset_id": np.where(is_robot, rng.integers(0, num_datasets, size=batch_size), -1).astype(np.int32),
    }

"""Token kinds: what each position of a token batch holds, for masks and per-tag metrics.

`TokenBatch.kinds[b, t]` says which part of the example token t belongs to:

>>> TokenKind.MOVE.name, int(TokenKind.MOVE)
('MOVE', 8)
>>> bool(is_reasoning(TokenKind.PLAN)), bool(is_reasoning(TokenKind.ACTION))
(True, False)
"""

from __future__ import annotations

import enum

import numpy as np


class TokenKind(enum.IntEnum):
    PAD = 0
    PROMPT = 1
    TASK = 2
    PLAN = 3
    VISIBLE_OBJECTS = 4
    SUBTASK_REASONING = 5
    SUBTASK = 6
    MOVE_REASONING = 7
    MOVE = 8
    GRIPPER_POSITION = 9
    ACTION_TAG = 10
    ACTION = 11
    EOS = 12
    VLM_ANSWER = 13


# "Reasoning tokens" for metrics: every tag span of the chain, including the `ACTION:` tag itself.
REASONING_KINDS: tuple[TokenKind, ...] = tuple(TokenKind(k) for k in range(TokenKind.TASK, TokenKind.ACTION_TAG + 1))


def is_reasoning(kinds):
    """True where a kind (int, TokenKind or integer array) is a reasoning kind (2..10)."""
    kinds = np.asarray(kinds)
    return (kinds >= TokenKind.TASK) & (kinds <= TokenKind.ACTION_TAG)

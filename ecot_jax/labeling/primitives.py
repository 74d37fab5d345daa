"""ECoT movement primitives: the rule that turns an end-effector state sequence into labels
such as "move forward left up, tilt down, close gripper" (REFERENCE section 7).

The rule (ECoT `scripts/generate_embodied_data/primitive_movements.py`), for each step t < T-1:
take the window of states t..t+3 (shorter at the end of the episode), `diff = last - first`;
if the L1 norm of the xyz part exceeds 3 * 0.03, rescale the xyz part to exactly that norm;
divide the three rotation components by 10; each of the 7 components gives +1 above 0.03,
-1 below -0.03, else 0. The last step repeats the label of the one before it.

Words: x forward(+)/backward(-), y left(+)/right(-), z up(+)/down(-) joined after "move";
roll, or pitch when roll gives 0: "tilt up"(+)/"tilt down"(-); yaw "rotate counterclockwise"(+)/
"rotate clockwise"(-); gripper "open gripper"(+)/"close gripper"(-); parts joined by ", ";
"stop" when no component passes.

>>> import numpy as np
>>> s = np.zeros((5, 7)); s[:, 0] = [0.0, 0.02, 0.04, 0.06, 0.08]   # 2 cm forward per step
>>> movement_primitives(s)
['move forward', 'move forward', 'move forward', 'stop', 'stop']
"""

from __future__ import annotations

import numpy as np

THRESHOLD = 0.03
WINDOW = 4

_AXIS_WORDS = ({1: "forward", -1: "backward"}, {1: "left", -1: "right"}, {1: "up", -1: "down"})
_TILT = {1: "tilt up", -1: "tilt down"}
_ROTATE = {1: "rotate counterclockwise", -1: "rotate clockwise"}
_GRIPPER = {1: "open gripper", -1: "close gripper"}


def primitive_vectors(states) -> np.ndarray:
    """int8[T, 7] sign vectors of the rule for states f[T, 7] (xyz, rpy, gripper)."""
    states = np.asarray(states, np.float64)
    if states.ndim != 2 or states.shape[1] != 7:
        raise ValueError(f"states must be [T, 7] (xyz, roll, pitch, yaw, gripper); got {states.shape}")
    count = states.shape[0]
    if count == 0:
        return np.zeros((0, 7), np.int8)
    vectors = np.zeros((count, 7), np.int8)
    for t in range(count - 1):
        window = states[t:t + WINDOW]
        diff = window[-1] - window[0]
        l1 = np.abs(diff[:3]).sum()
        if l1 > 3 * THRESHOLD:
            diff[:3] *= 3 * THRESHOLD / l1
        diff[3:6] /= 10.0
        vectors[t] = (diff > THRESHOLD).astype(np.int8) - (diff < -THRESHOLD).astype(np.int8)
    # The final step has no future: it repeats the previous label (a single state: "stop").
    vectors[count - 1] = vectors[count - 2] if count > 1 else 0
    return vectors


def describe_primitive(vector) -> str:
    """Words for one sign vector int[7]."""
    vector = [int(v) for v in vector]
    parts = []
    words = [_AXIS_WORDS[i][vector[i]] for i in range(3) if vector[i] != 0]
    if words:
        parts.append("move " + " ".join(words))
    tilt = vector[3] if vector[3] != 0 else vector[4]
    if tilt != 0:
        parts.append(_TILT[tilt])
    if vector[5] != 0:
        parts.append(_ROTATE[vector[5]])
    if vector[6] != 0:
        parts.append(_GRIPPER[vector[6]])
    return ", ".join(parts) if parts else "stop"


def movement_primitives(states) -> list[str]:
    """One label per state of f[T, 7] (xyz, rpy, gripper opening with 1 = open)."""
    return [describe_primitive(v) for v in primitive_vectors(states)]

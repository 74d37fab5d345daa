"""A tiny numpy-only `Env` (and a scripted `BatchPolicy` for it), standing in for the tabletop
simulator in tests of the closed-loop machinery (runtime, remote policy) that need an env whose
frames change with the actions, not a physically meaningful one.

`PointReachEnv`: a gripper point and a target on a seeded noise background, drawn into
`uint8[size, size, 3]`; an action's `dx, dy` (metres, Bridge units) move the point by
`pixels_per_metre`; the episode succeeds when the point is within `tolerance_px` of the target
and times out after `max_steps`.

>>> env = PointReachEnv(size=16, max_steps=3)
>>> obs = env.reset(seed=0)
>>> obs.image_0.shape, obs.instruction
((16, 16, 3), 'put the cup in the bowl')
>>> _, _, done, info = env.step(np.zeros(7, np.float32)); done, info["success"]
(False, False)
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ecot_jax.client.protocols import Observation, PolicyAct

GRIPPER_RGB = (255, 255, 255)
TARGET_RGB = (255, 0, 0)


class PointReachEnv:
    def __init__(self, size: int = 56, max_steps: int = 10, instruction: str = "put the cup in the bowl",
                 pixels_per_metre: float = 200.0, tolerance_px: float = 1.5):
        self.size, self.max_steps, self.instruction = size, max_steps, instruction
        self.pixels_per_metre, self.tolerance_px = pixels_per_metre, tolerance_px

    def reset(self, seed: int, task=None) -> Observation:
        rng = np.random.default_rng(seed)
        self._background = rng.integers(0, 200, (self.size, self.size, 3), dtype=np.uint8)
        low, high = 2, self.size - 3
        self._target = rng.integers(low, high, 2).astype(np.float64)
        self._point = rng.integers(low, high, 2).astype(np.float64)
        self._steps = 0
        self._instruction = self.instruction if task is None else str(task)
        return self._observe()

    def _observe(self) -> Observation:
        image = self._background.copy()
        for (x, y), rgb in ((self._target, TARGET_RGB), (self._point, GRIPPER_RGB)):
            col, row = int(round(x)), int(round(y))
            image[max(0, row - 1):row + 2, max(0, col - 1):col + 2] = rgb
        return Observation(image_0=image, instruction=self._instruction)

    def step(self, action: np.ndarray):
        action = np.asarray(action, np.float64)
        if action.shape != (7,) or not np.all(np.isfinite(action)):
            raise ValueError(f"PointReachEnv.step: action must be finite f32[7], got {action!r:.80}")
        self._point = np.clip(self._point + action[:2] * self.pixels_per_metre, 0, self.size - 1)
        self._steps += 1
        distance = float(np.linalg.norm(self._point - self._target))
        success = distance <= self.tolerance_px
        done = success or self._steps >= self.max_steps
        info = {"success": success, "distance_px": distance}
        if done:
            info["reason"] = "success" if success else "timeout"
        return self._observe(), -distance, done, info


def _find(image: np.ndarray, rgb) -> np.ndarray:
    rows, cols = np.nonzero(np.all(image == np.asarray(rgb, np.uint8), axis=-1))
    return np.array([cols.mean(), rows.mean()]) if len(rows) else np.zeros(2)


class ScriptedReacher:
    """A `BatchPolicy` for `PointReachEnv` that reads the point and the target off the frame."""

    def __init__(self, pixels_per_metre: float = 200.0, max_step_m: float = 0.05):
        self.pixels_per_metre, self.max_step_m = pixels_per_metre, max_step_m

    def reset(self, slots: Sequence[int]) -> None:
        pass

    def act(self, slots: Sequence[int], observations: Sequence[Observation]) -> list[PolicyAct]:
        acts = []
        for observation in observations:
            delta = (_find(observation.image_0, TARGET_RGB) - _find(observation.image_0, GRIPPER_RGB))
            move = np.clip(delta / self.pixels_per_metre, -self.max_step_m, self.max_step_m)
            action = np.zeros(7, np.float32)
            action[:2], action[6] = move, 1.0
            acts.append(PolicyAct(action=action, chain_text="", action_valid=True))
        return acts

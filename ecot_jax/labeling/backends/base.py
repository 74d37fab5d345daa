"""What the stages ask of a model: four small protocols and the records they return.

- `ObjectDetector.detect(image, phrases, context) -> [Detection]`: open-vocabulary boxes.
- `GripperLocator.locate(image, context) -> (u, v) | None`: the gripper's pixel in one frame.
- `SceneDescriber.describe(image, prompt, context) -> str`: a VLM's answer about one image.
- `ChatModel.chat(messages) -> str`: one assistant turn for `[{"role", "content"}, ...]`.

`context` (`FrameContext`) names the frame; real models ignore it, the synthetic-world test
backends use it to look up the renderer's ground truth. Pixel coordinates are (u = column,
v = row) of the image as given.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np


@dataclasses.dataclass(frozen=True)
class FrameContext:
    dataset: str
    file_path: str
    episode_id: str
    raw_step: int


@dataclasses.dataclass(frozen=True)
class Detection:
    """One box: `score` in [0, 1], the `phrase` it answers, `box` (x0, y0, x1, y1) pixels."""

    score: float
    phrase: str
    box: tuple[float, float, float, float]

    def as_json(self) -> list:
        """The released file's entry `[score, phrase, [x0, y0, x1, y1]]` (ints, score 5 dp)."""
        return [round(float(self.score), 5), self.phrase, [int(round(float(v))) for v in self.box]]


class ObjectDetector(Protocol):
    def detect(self, image: np.ndarray, phrases: Sequence[str],
               context: FrameContext) -> list[Detection]: ...


class GripperLocator(Protocol):
    def locate(self, image: np.ndarray, context: FrameContext) -> tuple[float, float] | None: ...


class SceneDescriber(Protocol):
    def describe(self, image: np.ndarray, prompt: str, context: FrameContext) -> str: ...


class ChatModel(Protocol):
    def chat(self, messages: list[dict]) -> str: ...


GRIPPER_QUERY = "the black robotic gripper"   # the reference's OWL-ViT query


@dataclasses.dataclass
class BoxGripperLocator:
    """A gripper locator from any open-vocabulary detector: the best box for `query` above
    `threshold`, reduced to a point by the reference's rule, applied to the box instead of a
    SAM mask: the box's bottom-right corner (the pixel maximising u + v) shifted by
    (-W/16, -H/24). The reference's query and threshold (OWL-ViT, 0.01) are the defaults."""

    detector: ObjectDetector
    query: str = GRIPPER_QUERY
    threshold: float = 0.01

    def locate(self, image: np.ndarray, context: FrameContext) -> tuple[float, float] | None:
        found = [d for d in self.detector.detect(image, [self.query], context) if d.score >= self.threshold]
        if not found:
            return None
        x0, y0, x1, y1 = max(found, key=lambda d: d.score).box
        height, width = image.shape[:2]
        return float(x1 - width / 16), float(y1 - height / 24)

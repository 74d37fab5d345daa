"""Stage 4, the scene: a VLM describes the episode's first frame (the reference's prompt), the
description's noun phrases become the queries of an open-vocabulary detector, and every frame
gets its boxes in the released file's form `[score, phrase, [x0, y0, x1, y1]]`.

>>> scene_prompt("Put the spoon on the towel.")
"The robot task is: 'Put the spoon on the towel.' Briefly describe the things in this scene and their spatial relations to each other."
>>> noun_phrases("There is a red block, a blue bowl and the green ball on a wooden table. "
...              "The red block is to the left of the blue bowl.")
['a red block', 'a blue bowl', 'the green ball', 'a wooden table']
"""

from __future__ import annotations

import re
from typing import Sequence

from ecot_jax.labeling.backends.base import Detection, FrameContext, ObjectDetector, SceneDescriber

BASE_PROMPT = "Briefly describe the things in this scene and their spatial relations to each other."
MAX_PHRASES = 12
_DETERMINERS = {"a", "an", "the", "some", "two", "three", "several", "another"}
# Words that end a noun phrase: prepositions, verbs, conjunctions, pronouns, adverbs.
_STOP = set("""is are was were be being been sits sit sitting lies lie lying rests rest resting
placed located positioned stands standing appears appear seems seem can could will would has have
and or but with without on in into onto at of to from by near next beside behind between above
below under over under inside outside left right front back top bottom towards toward which that
who while where it its they them there this these those also just very slightly""".split())
_NOT_OBJECTS = {"image", "scene", "picture", "photo", "view", "robot task", "task", "background"}


def scene_prompt(instruction: str) -> str:
    """The reference's scene question; the task sentence is added only for an instruction of
    more than one word, with its final period normalised."""
    instruction = instruction.strip()
    if instruction.endswith("."):
        instruction = instruction[:-1]
    if instruction and " " in instruction:
        return f"The robot task is: '{instruction}.' {BASE_PROMPT}"
    return BASE_PROMPT


def noun_phrases(description: str, limit: int = MAX_PHRASES) -> list[str]:
    """Determiner-led noun phrases in order of first mention, each object once (compared
    without its determiner), at most `limit`."""
    phrases, seen = [], set()
    for clause in re.split(r"[.,;:!?()\n]+", description.lower()):
        words = re.findall(r"[a-z][a-z'-]*", clause)
        i = 0
        while i < len(words):
            if words[i] in _DETERMINERS:
                j = i + 1
                while j < len(words) and words[j] not in _STOP and words[j] not in _DETERMINERS and j - i <= 4:
                    j += 1
                body = " ".join(words[i + 1:j])
                if body and body not in seen and body not in _NOT_OBJECTS:
                    seen.add(body)
                    phrases.append(" ".join(words[i:j]))
                i = max(j, i + 1)
            else:
                i += 1
    return phrases[:limit]


def describe_scene(episode, describer: SceneDescriber) -> str:
    """One description per episode, of its first kept frame (as the reference does)."""
    context = FrameContext(episode.dataset, episode.file_path, episode.episode_id, int(episode.raw_steps[0]))
    reply = describer.describe(episode.images[0], scene_prompt(episode.instruction), context)
    if not isinstance(reply, str):
        raise TypeError(f"the scene describer returned {type(reply).__name__}, expected str")
    return " ".join(reply.split())


def best_per_phrase(detections: Sequence[Detection]) -> list[Detection]:
    """One box per phrase (its best score), best first."""
    best: dict[str, Detection] = {}
    for detection in detections:
        if detection.phrase not in best or detection.score > best[detection.phrase].score:
            best[detection.phrase] = detection
    return sorted(best.values(), key=lambda d: -d.score)


def detect_objects(episode, phrases: Sequence[str], detector: ObjectDetector) -> list[list]:
    """Per kept frame, the released file's box list (empty where nothing was found)."""
    height, width = episode.images.shape[1:3]
    per_step = []
    for t in range(episode.num_steps):
        if not phrases:
            per_step.append([])
            continue
        context = FrameContext(episode.dataset, episode.file_path, episode.episode_id, int(episode.raw_steps[t]))
        found = []
        for d in detector.detect(episode.images[t], list(phrases), context):
            x0, y0, x1, y1 = (min(max(float(v), 0.0), float(limit - 1))
                              for v, limit in zip(d.box, (width, height, width, height)))
            if x1 >= x0 and y1 >= y0:
                found.append(Detection(float(d.score), str(d.phrase), (x0, y0, x1, y1)))
        per_step.append([d.as_json() for d in best_per_phrase(found)])
    return per_step

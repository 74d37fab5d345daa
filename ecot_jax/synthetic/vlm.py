"""Vision-language rows about rendered scenes, in the LLaVA v1.5 format (docs/reference.md section 6).

Owns `vlm/llava_synthetic.json` + `vlm/images/*.jpg`. Rows are
`{"id", "image": file name relative to vlm/images (absent for text-only rows),
"conversations": [{"from": "human", "value": "<image>\\n..."}, {"from": "gpt", "value": ...}, ...]}`,
asking about colours, counts, left/right relations, boxes ([x0, y0, x1, y1], inclusive pixels
of the 256x256 image) and the gripper's position; every answer is read off the renderer's
ground truth. A few rows are text-only.

>>> rng = np.random.default_rng(0)
>>> rows = text_only_rows(rng, 2)
>>> sorted(rows[0]), rows[0]["conversations"][0]["from"]
(['conversations', 'id'], 'human')
"""

from __future__ import annotations

import os
from typing import Callable

import numpy as np
from PIL import Image

from ecot_jax.sim.render import GRIPPER_LABEL, GripperPose, render_view, visible_boxes
from ecot_jax.sim.tasks import training_scene
from ecot_jax.sim.world import Camera, Scene

_NUMBER_WORDS = ["zero", "one", "two", "three", "four", "five", "six"]
_TEXT_ONLY = [
    ("What colour do you get by mixing blue and yellow?", "Mixing blue and yellow gives green."),
    ("How many faces does a cube have?", "A cube has six faces."),
    ("What is a bowl used for?", "A bowl holds food or small objects; things can be put in it."),
    ("Which is larger, a plate or a small block?", "A plate is usually larger than a small block."),
    ("What does a robot gripper do?", "A gripper opens and closes its fingers to pick up and release objects."),
    ("Name three colours.", "Red, green and blue."),
]


# (kind, a phrase only that kind's questions hold), in the wording of `scene_questions`.
KINDS = (("count", "how many"), ("colour", "what colour"), ("side", "to the left or to the right"),
         ("box", "bounding box"), ("gripper", "robot gripper"), ("describe", "describe the scene"))


def question_kind(question: str) -> str:
    """What a question asks, by its wording; a colour question also names the kind it asks about
    (a ball covers a quarter of a bowl's pixels):

    >>> question_kind("What colour is the ball?"), question_kind("Give the bounding box of the red ball.")
    ('colour:ball', 'box')
    >>> question_kind("What is this?")
    'other'
    """
    lowered = question.lower()
    kind = next((kind for kind, phrase in KINDS if phrase in lowered), "other")
    if kind == "colour":
        kind += ":" + lowered.rstrip("?").split()[-1]
    return kind


def _turn(human: str, gpt: str, first: bool) -> list[dict]:
    return [{"from": "human", "value": ("<image>\n" + human) if first else human},
            {"from": "gpt", "value": gpt}]


def scene_questions(rng: np.random.Generator, scene: Scene, boxes: list[list],
                    gripper_pixel: tuple[int, int] | None) -> list[tuple[str, str]]:
    """(question, answer) pairs about one rendered scene; `boxes` are its visible detections."""
    by_phrase = {phrase: box for _, phrase, box in boxes}
    visible = [o for o in scene.objects if o.phrase in by_phrase]
    pairs = [("How many objects are on the table?",
              f"There are {_NUMBER_WORDS[len(scene.objects)]} objects on the table.")]
    kinds = [o.kind for o in scene.objects]
    for obj in scene.objects:
        if kinds.count(obj.kind) == 1:
            pairs.append((f"What colour is the {obj.kind}?", f"The {obj.kind} is {obj.colour}."))
    if len(visible) >= 2:
        a, b = (visible[i] for i in rng.choice(len(visible), 2, replace=False))
        centre_a = (by_phrase[a.phrase][0] + by_phrase[a.phrase][2]) / 2
        centre_b = (by_phrase[b.phrase][0] + by_phrase[b.phrase][2]) / 2
        if abs(centre_a - centre_b) >= 4:
            side = "left" if centre_a < centre_b else "right"
            pairs.append((f"In the image, is {a.phrase} to the left or to the right of {b.phrase}?",
                          f"{a.phrase.capitalize()} is to the {side} of {b.phrase}."))
    for obj in visible:
        pairs.append((f"Give the bounding box of {obj.phrase} as [x0, y0, x1, y1].",
                      str(by_phrase[obj.phrase])))
    if gripper_pixel is not None:
        pairs.append(("Where is the robot gripper in the image? Answer with [x, y].",
                      str(list(gripper_pixel))))
    pairs.append(("Describe the scene.", scene.describe()))
    return pairs


def draw_scene(rng: np.random.Generator) -> tuple[Scene, GripperPose | None]:
    """A training scene and, 7 times in 10, a gripper pose somewhere over the workspace."""
    scene = training_scene(rng)
    gripper = None
    if rng.uniform() < 0.7:
        gripper = GripperPose((rng.uniform(0.26, 0.42), rng.uniform(-0.12, 0.12), rng.uniform(0.06, 0.16)),
                              float(rng.uniform(-0.4, 0.4)), float(rng.uniform(0.5, 1.0)))
    return scene, gripper


def render_truth(camera: Camera, scene: Scene, gripper: GripperPose | None):
    """`(view, boxes, gripper_pixel)`: the render and what the questions are answered from (the
    visible objects' boxes; the gripper's pixel, None when it is absent or out of view)."""
    view = render_view(camera, scene.objects, gripper, labels=True)
    boxes = visible_boxes(view.labels, view.silhouette_area, scene.objects)
    gripper_pixel = None
    if gripper is not None and np.any(view.labels == GRIPPER_LABEL):
        u, v = camera.project([gripper.position])[0]
        gripper_pixel = (int(round(u)), int(round(v)))
    return view, boxes, gripper_pixel


def choose_questions(rng: np.random.Generator, pairs: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """1-3 of a scene's (question, answer) pairs, distinct, in a random order: one conversation."""
    chosen = rng.choice(len(pairs), size=min(len(pairs), int(rng.integers(1, 4))), replace=False)
    return [pairs[j] for j in chosen]


def scene_row(rng: np.random.Generator, index: int, camera: Camera, images_dir: str) -> dict:
    """Render a fresh scene, save its JPEG and return a 1-3 turn conversation about it."""
    scene, gripper = draw_scene(rng)
    view, boxes, gripper_pixel = render_truth(camera, scene, gripper)
    conversations = []
    for k, pair in enumerate(choose_questions(rng, scene_questions(rng, scene, boxes, gripper_pixel))):
        conversations += _turn(*pair, first=k == 0)
    name = f"scene_{index:06d}.jpg"
    Image.fromarray(view.image).save(os.path.join(images_dir, name), quality=95)
    return {"id": f"synthetic_{index:06d}", "image": name, "conversations": conversations}


def text_only_rows(rng: np.random.Generator, count: int, start: int = 0) -> list[dict]:
    rows = []
    for k in range(count):
        question, answer = _TEXT_ONLY[int(rng.integers(len(_TEXT_ONLY)))]
        rows.append({"id": f"synthetic_text_{start + k:06d}",
                     "conversations": [{"from": "human", "value": question},
                                       {"from": "gpt", "value": answer}]})
    return rows


def vlm_rows(rng: np.random.Generator, count: int, camera_for: Callable[[int], Camera],
             images_dir: str, on_row: Callable[[], None] = lambda: None) -> list[dict]:
    """`count` rows, about 1 in 12 text-only (at least one when count >= 2)."""
    os.makedirs(images_dir, exist_ok=True)
    text_count = max(1, count // 12) if count >= 2 else 0
    rows = []
    for index in range(count - text_count):
        rows.append(scene_row(rng, index, camera_for(index), images_dir))
        on_row()
    rows += text_only_rows(rng, text_count)
    order = rng.permutation(len(rows))
    return [rows[i] for i in order]


def row_texts(rows: list[dict]) -> list[str]:
    return [turn["value"].replace("<image>\n", "") for row in rows for turn in row["conversations"]]

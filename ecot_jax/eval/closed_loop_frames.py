"""Frames of closed-loop episodes: the camera image with the boxes and gripper points the policy
wrote in its chain, and the chain text beside it; GIFs of them.

The chain is generated text, hence untrusted: boxes and points are read with the lenient
`parse_chain`, and every number is checked here (non-finite ones dropped, corners sorted,
everything clipped to the frame) and text is reduced to printable characters, so no chain can
make drawing fail.

>>> import numpy as np
>>> frame = draw_step(np.zeros((64, 64, 3), np.uint8), "TASK: t VISIBLE OBJECTS: a cup [90, 1e999, -5, 3]",
...                   instruction="t", step=0, action=np.zeros(7), action_valid=False)
>>> frame.size
(384, 200)
>>> sanitize_box((30, 40, 10, 1e999), width=64, height=64)
>>> sanitize_box((30, 40, 10, 20), width=64, height=64)
(10.0, 20.0, 30.0, 40.0)
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ecot_jax.eval import visualize
from ecot_jax.text.chains import parse_chain

BOX_COLOR = (230, 40, 40)
POINT_COLOR = (255, 200, 0)
TEXT_COLOR = (20, 20, 20)
PANEL_WIDTH = 320
MAX_CHAIN_CHARS = 900


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def printable(text: object, limit: int = MAX_CHAIN_CHARS) -> str:
    """`text` as printable ASCII (other characters become '?'), at most `limit` characters."""
    text = str(text)
    out = "".join(c if 32 <= ord(c) < 127 else "?" for c in text[:limit])
    return out + ("..." if len(text) > limit else "")


def _finite(values, count: int) -> list[float] | None:
    try:
        numbers = [float(v) for v in values]
    except (TypeError, ValueError, OverflowError):
        return None
    if len(numbers) != count or not all(math.isfinite(v) for v in numbers):
        return None
    return numbers


def sanitize_box(box, *, width: int, height: int) -> tuple[float, float, float, float] | None:
    """A drawable `(x0, y0, x1, y1)` inside the frame from any 4 numbers, or None."""
    numbers = _finite(box, 4) if isinstance(box, (tuple, list)) else None
    if numbers is None:
        return None
    x0, x1 = sorted((numbers[0], numbers[2]))
    y0, y1 = sorted((numbers[1], numbers[3]))
    x0, x1 = (min(max(v, 0.0), width - 1.0) for v in (x0, x1))
    y0, y1 = (min(max(v, 0.0), height - 1.0) for v in (y0, y1))
    return x0, y0, x1, y1


def sanitize_points(points, *, width: int, height: int) -> list[tuple[float, float]]:
    """The finite `(x, y)` points of `points`, clipped to the frame (at most 32)."""
    out = []
    for point in (points or [])[:32]:
        numbers = _finite(point[:2], 2) if isinstance(point, (tuple, list)) else None
        if numbers is not None:
            out.append((min(max(numbers[0], 0.0), width - 1.0), min(max(numbers[1], 0.0), height - 1.0)))
    return out


def draw_step(image: np.ndarray, chain_text: str, *, instruction: str, step: int, action: np.ndarray,
              action_valid: bool, title: str = "") -> Image.Image:
    """One frame: `image: uint8[H, W, 3]` annotated from `chain_text`, with a text panel on the right."""
    base = Image.fromarray(np.asarray(image, np.uint8)).convert("RGB")
    parsed = parse_chain(chain_text) if chain_text else None
    draw = ImageDraw.Draw(base)
    small = _font(11)
    width, height = base.size
    for entry in (parsed.objects or [])[:16] if parsed else []:
        name, box = (entry[0], entry[1]) if isinstance(entry, (tuple, list)) and len(entry) == 2 else ("?", None)
        box = sanitize_box(box, width=width, height=height)
        if box is None:
            continue
        draw.rectangle(box, outline=BOX_COLOR, width=1)
        draw.text((box[0] + 1, max(0.0, box[1] - 12)), printable(name, 20), fill=BOX_COLOR, font=small)
    points = sanitize_points(parsed.gripper if parsed else None, width=width, height=height)
    if len(points) > 1:
        draw.line(points, fill=POINT_COLOR, width=1)
    for i, (x, y) in enumerate(points):
        r = 4 if i == 0 else 2
        draw.ellipse([x - r, y - r, x + r, y + r], outline=POINT_COLOR, width=2)

    panel = Image.new("RGB", (width + PANEL_WIDTH, max(height, 200)), (250, 250, 250))
    panel.paste(base, (0, 0))
    text = ImageDraw.Draw(panel)
    x, y = width + 8, 6
    action = np.asarray(action, np.float64).reshape(-1)
    numbers = " ".join(f"{v:+.3f}" if math.isfinite(v) else "nan" for v in action[:7])
    lines = [(printable(title, 60), (40, 40, 120))] if title else []
    lines += [(printable(instruction, 60), (40, 40, 120)), (f"step {step}", TEXT_COLOR),
             (f"action {numbers}" if action_valid else "action INVALID -> no motion",
              TEXT_COLOR if action_valid else BOX_COLOR)]
    for line, color in lines:
        text.text((x, y), line, fill=color, font=small)
        y += 14
    y += 4
    for line in textwrap.wrap(printable(chain_text) or "(no chain)", width=52):
        if y > panel.height - 14:
            text.text((x, y), "...", fill=TEXT_COLOR, font=small)
            break
        text.text((x, y), line, fill=TEXT_COLOR, font=small)
        y += 13
    return panel


def save_gif(frames: Sequence[Image.Image], path: str | Path, *, frame_ms: int = 250) -> Path:
    """An episode's GIF: `visualize.save_gif` with the last frame (the outcome) held 4x longer."""
    return visualize.save_gif(frames, path, frame_ms=frame_ms, hold_last=4)

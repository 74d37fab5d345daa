"""Pictures of evaluated frames: boxes, predicted vs true gripper points, chain text beside the frame.

Ground truth is green, predictions are red. Coordinates are pixels of the stored image (256x256
`image_0` for Bridge), drawn on it scaled up by `scale`. Whatever the model wrote is drawn or left
out, never raised on (a box with swapped corners is drawn with its corners ordered):

>>> import numpy as np
>>> from ecot_jax.text.chains import parse_chain
>>> parsed = parse_chain("VISIBLE OBJECTS: a cup [40, 40, 10, 10] GRIPPER POSITION: [5, 6] ACTION: x")
>>> panel = render_frame(np.zeros((64, 64, 3), np.uint8), parsed, [("a cup", (10, 10, 40, 40))], [(5, 6)],
...                      "VISIBLE OBJECTS: a cup [40, 40, 10, 10]", title="step 3")
>>> panel.size                      # the 2x frame and the 560-pixel text panel
(688, 200)

In eval: `panel.save("frame.png")`, `save_gif([panel, ...], "episode.gif")`.
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ecot_jax.text.chains import ParsedChain

TRUE_COLOR = (40, 200, 60)
PRED_COLOR = (230, 40, 40)
TEXT_COLOR = (20, 20, 20)
PANEL_WIDTH = 560


def _font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def _on_canvas(values, size: tuple[int, int], scale: float) -> list[float]:
    """Scaled coordinates clipped to just outside the canvas: a model's box may lie anywhere
    (`parse_chain` bounds it to +-COORDINATE_LIMIT), and only the visible part is drawn."""
    width, height = size
    limits = [width, height] * (len(values) // 2)
    return [min(max(float(v) * scale, -8.0), limit + 8.0) for v, limit in zip(values, limits)]


def _boxes(draw: ImageDraw.ImageDraw, objects, color, scale: float, font, label_below: bool) -> None:
    for name, box in objects or []:
        if len(box) != 4:
            continue
        x0, y0, x1, y1 = _on_canvas(box, draw.im.size, scale)
        # PIL needs x0 <= x1 and y0 <= y1; a generated box may have its corners swapped.
        x0, x1 = sorted((x0, x1))
        y0, y1 = sorted((y0, y1))
        draw.rectangle([x0, y0, x1, y1], outline=color, width=2)
        position = (x0 + 2, y1 + 1 if label_below else y0 - 14)
        label = str(name)[:24]
        draw.rectangle(draw.textbbox(position, label, font=font), fill=(255, 255, 255))
        draw.text(position, label, fill=color, font=font)


def _points(draw: ImageDraw.ImageDraw, points, color, scale: float, cross: bool) -> None:
    points = [tuple(_on_canvas(p[:2], draw.im.size, scale)) for p in points or [] if len(p) >= 2]
    if len(points) > 1:
        draw.line(points, fill=color, width=1)
    for i, (x, y) in enumerate(points):
        r = 5 if i == 0 else 3
        if cross:
            draw.line([x - r, y - r, x + r, y + r], fill=color, width=2)
            draw.line([x - r, y + r, x + r, y - r], fill=color, width=2)
        else:
            draw.ellipse([x - r, y - r, x + r, y + r], outline=color, width=2)


def render_frame(image: np.ndarray, parsed: ParsedChain | None, true_objects: Sequence, true_gripper: Sequence,
                 chain_text: str, *, true_chain: str = "", title: str = "", footer: str = "",
                 scale: float = 2.0) -> Image.Image:
    """`image: uint8[H, W, 3]` with annotations, and a text panel with the predicted `chain_text`
    (and, below it in green, the `true_chain`) on the right."""
    base = Image.fromarray(np.asarray(image, np.uint8)).convert("RGB")
    base = base.resize((int(base.width * scale), int(base.height * scale)), Image.NEAREST)
    draw = ImageDraw.Draw(base)
    small = _font(12)
    _boxes(draw, true_objects, TRUE_COLOR, scale, small, label_below=True)
    _boxes(draw, parsed.objects if parsed else None, PRED_COLOR, scale, small, label_below=False)
    _points(draw, true_gripper, TRUE_COLOR, scale, cross=False)
    _points(draw, parsed.gripper if parsed else None, PRED_COLOR, scale, cross=True)

    panel = Image.new("RGB", (base.width + PANEL_WIDTH, max(base.height, 200)), (250, 250, 250))
    panel.paste(base, (0, 0))
    text = ImageDraw.Draw(panel)
    font = _font(14)
    x, y = base.width + 10, 8
    if title:
        text.text((x, y), title, fill=TEXT_COLOR, font=_font(16))
        y += 22
    text.text((x, y), "green: ground truth   red: prediction", fill=(90, 90, 90), font=small)
    y += 18
    sections = [("prediction", chain_text or "(no chain)", PRED_COLOR)]
    if true_chain:
        sections.append(("ground truth", true_chain, TRUE_COLOR))
    bottom = panel.height - 36
    for number, (heading, body, color) in enumerate(sections):
        # Each section gets its share of the panel so the ground truth is never pushed off.
        limit = y + (bottom - y) // (len(sections) - number)
        text.text((x, y), heading, fill=color, font=small)
        y += 15
        for line in textwrap.wrap(body, width=68):
            if y > limit - 17:
                text.text((x, y), "...", fill=TEXT_COLOR, font=font)
                y += 17
                break
            text.text((x, y), line, fill=TEXT_COLOR, font=font)
            y += 17
        y += 6
    if footer:
        for i, line in enumerate(textwrap.wrap(footer, width=72)[:2]):
            text.text((x, panel.height - 34 + 15 * i), line, fill=(60, 60, 160), font=small)
    return panel


def save_gif(frames: Sequence[Image.Image], path: str | Path, *, frame_ms: int = 400, hold_last: int = 1) -> Path:
    """An animated, looping GIF of `frames`; the last frame is shown `hold_last` times as long."""
    if not frames:
        raise ValueError(f"save_gif: no frames for {path}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    durations = [frame_ms] * (len(frames) - 1) + [frame_ms * hold_last]
    frames[0].save(path, save_all=True, append_images=list(frames[1:]), duration=durations, loop=0)
    return path

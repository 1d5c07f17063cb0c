"""Contact sheets: several labelled views tiled into one PNG, for people to judge geometry by eye."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.render.camera import Camera
from app.render.renderer import Renderer, Scene


@dataclass
class Panel:
    scene: Scene
    camera: Camera
    label: str = ""


def render_sheet(panels: list[Panel], tile: tuple[int, int] = (360, 480), cols: int | None = None,
                 renderer: Renderer | None = None, title: str = "") -> np.ndarray:
    """Render ``panels`` into a grid; returns (H, W, 3) uint8 with labels drawn on each tile."""
    from PIL import Image, ImageDraw

    r = renderer or Renderer()
    cols = cols or len(panels)
    rows = (len(panels) + cols - 1) // cols
    top = 28 if title else 0
    sheet = Image.new("RGB", (cols * tile[0], rows * tile[1] + top), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for k, p in enumerate(panels):
        img = Image.fromarray(r.render(p.scene, p.camera, tile))
        x, y = (k % cols) * tile[0], (k // cols) * tile[1] + top
        sheet.paste(img, (x, y))
        if p.label:
            draw.text((x + 8, y + 6), p.label, fill=(30, 30, 30))
    if title:
        draw.text((8, 8), title, fill=(0, 0, 0))
    if renderer is None:
        r.release()
    return np.asarray(sheet)


def save_png(image: np.ndarray, path: str | Path) -> Path:
    from PIL import Image
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path)
    return path

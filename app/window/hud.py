"""On-screen text (the HUD, the help overlay): lines of text drawn by Pillow into an RGBA image
that the renderer lays over the frame."""
from __future__ import annotations

from functools import lru_cache

import numpy as np


@lru_cache(maxsize=4)
def _font(size: int):
    from PIL import ImageFont
    try:
        return ImageFont.load_default(size=size)  # Pillow >= 10.1: a scalable built-in font
    except TypeError:  # older Pillow: the fixed bitmap font
        return ImageFont.load_default()


def text_panel(lines: list, scale: int = 1, size: int = 14, pad: int = 8,
               fg=(245, 245, 245, 255), bg=(20, 22, 26, 170)) -> np.ndarray:
    """(H, W, 4) uint8: ``lines`` in white on a translucent dark panel. A line may be a tuple of
    cells, drawn in aligned columns (a key table)."""
    from PIL import Image, ImageDraw
    font = _font(size * scale)
    rows = [tuple(str(c) for c in x) if isinstance(x, tuple) else (str(x),) for x in lines] or [("",)]
    probe = ImageDraw.Draw(Image.new("RGBA", (1, 1)))
    width_of = lambda t: probe.textbbox((0, 0), t or " ", font=font)[2]  # noqa: E731
    line_h = max(probe.textbbox((0, 0), "Ag|", font=font)[3], 1) + 4 * scale
    ncol = max(len(r) for r in rows)
    tabular = [r for r in rows if len(r) > 1]
    cols = [max((width_of(r[c]) for r in tabular if len(r) > c), default=0) + 14 * scale for c in range(ncol)]
    width = max(max((sum(cols[:len(r) - 1]) + width_of(r[-1]) for r in rows)), 1) + 2 * pad
    img = Image.new("RGBA", (int(width), int(line_h * len(rows) + 2 * pad)), bg)
    d = ImageDraw.Draw(img)
    for k, r in enumerate(rows):
        x = pad
        for c, cell in enumerate(r):
            d.text((x, pad + k * line_h), cell, font=font, fill=fg)
            x += cols[c] if len(r) > 1 else 0
    return np.asarray(img, dtype=np.uint8)

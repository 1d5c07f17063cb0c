"""Helpers shared by the verbs: JSON output, error reporting and bounded numeric arguments."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np


class UsageError(ValueError):
    """What the user asked for cannot be done as asked (an option out of place, an output in the way):
    ``ngif`` prints ``ngif VERB: error: MESSAGE`` and exits 2, as argparse does for a bad option."""


def to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def emit(result: dict, as_json: bool, text: str) -> None:
    """Print ``result`` as JSON (machines) or ``text`` (people)."""
    if as_json:
        json.dump(to_jsonable(result), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(text)


FIELD_THREADS_HELP = "CPU threads the field uses (0: one per core)"
FIELD_WORKERS_HELP = ("threads running graph calls side by side on shares of the points, each operator on one thread "
                      "(0: as many as --threads; 1: one caller on onnxruntime's thread pool)")
"""Help of the ``--threads`` and ``--workers`` flags of every verb that runs a field (``FieldConfig``)."""


def add_json_flag(p) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")


def bounded(kind: type = float, low: float | None = None, high: float | None = None, above: bool = False):
    """An argparse ``type`` for a finite number of ``kind`` from ``low`` (``above``: greater than
    it) to ``high``: a value outside is refused as ``argument --X: expected ..., got ...`` (exit 2)
    before any work starts, never a traceback or a hang later."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            v = None
        if v is None or not math.isfinite(v) or (low is not None and (v <= low if above else v < low)) \
                or (high is not None and v > high):
            what = "an integer" if kind is int else "a number"
            if low is None:
                rng = f" of at most {_num(high)}" if high is not None else ""
            elif above:
                rng = f" above {_num(low)}" + (f" and at most {_num(high)}" if high is not None else "")
            else:
                rng = f" from {_num(low)} to {_num(high)}" if high is not None else f" of {_num(low)} or more"
            raise argparse.ArgumentTypeError(f"expected {what}{rng}, got {text!r}")
        return v
    parse.__name__ = kind.__name__  # argparse names the type in some messages
    return parse


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp")
"""What a preview (``--preview``) may be named: the image formats it is written in (``app.render.sheet.save_png``)."""
PLOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".svg", ".pdf")
"""What a plot (``--plot``) may be named: formats matplotlib writes."""


def image_path(suffixes: tuple[str, ...] = IMAGE_SUFFIXES):
    """An argparse ``type`` for a preview or plot file: refused before any work (exit 2) unless its
    name ends in one of ``suffixes``. An image replaces whatever file has its name, so a motion or a
    profile named by mistake (``--preview walk.bvh``) was overwritten with a PNG."""
    def parse(text: str) -> Path:
        path = Path(text)
        if path.suffix.lower() not in suffixes:
            raise argparse.ArgumentTypeError(
                f"{text}: expected an image file name ending in {', '.join(suffixes)} (it is written there, "
                "replacing any file of that name)")
        return path
    parse.__name__ = "image"
    return parse


def int_list(low: int, high: int):
    """An argparse ``type`` for a comma-separated list of integers from ``low`` to ``high`` (at least
    one; ``128,256``), refused like :func:`bounded` (exit 2) before any work starts."""
    one = bounded(int, low, high)

    def parse(text: str) -> list[int]:
        parts = [t.strip() for t in str(text).split(",") if t.strip()]
        if not parts:
            raise argparse.ArgumentTypeError(f"expected integers from {_num(low)} to {_num(high)} like 128,256, got {text!r}")
        try:
            return [one(t) for t in parts]
        except argparse.ArgumentTypeError as e:
            if len(parts) == 1:
                raise
            raise argparse.ArgumentTypeError(f"{e} in {text!r}") from None
    parse.__name__ = "list"
    return parse


def _num(x: float) -> str:
    return f"{int(x):,}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"

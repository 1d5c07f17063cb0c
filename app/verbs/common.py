"""Helpers shared by the verbs: JSON output and error reporting."""
from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np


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

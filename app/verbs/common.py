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


def add_json_flag(p) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")

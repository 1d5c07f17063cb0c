"""GLSL shaders, kept as ``.glsl`` files beside this module and loaded by name.

``load("mesh.vert", defines={"TWO_SIDED": 1})`` returns the source with ``#define`` lines put
after its ``#version`` line; results are cached per (name, defines).
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

SHADER_DIR = Path(__file__).resolve().parent


def available() -> list[str]:
    return sorted(p.name for p in SHADER_DIR.glob("*.glsl"))


def load(name: str, defines: dict[str, object] | None = None) -> str:
    """Source of ``shaders/<name>.glsl`` with ``defines`` inserted."""
    return _load(name, tuple(sorted((defines or {}).items())))


@lru_cache(maxsize=None)
def _load(name: str, defines: tuple[tuple[str, object], ...]) -> str:
    path = SHADER_DIR / f"{name}.glsl"
    if not path.exists():
        raise FileNotFoundError(f"no shader {name!r} in {SHADER_DIR} (have: {', '.join(available())})")
    lines = path.read_text().splitlines()
    if not lines or not lines[0].startswith("#version"):
        raise ValueError(f"{path}: the first line must be #version")
    extra = [f"#define {k} {v}" for k, v in defines]
    return "\n".join([lines[0], *extra, *lines[1:]]) + "\n"

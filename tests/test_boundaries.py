"""The package boundaries of DESIGN.md: imports run app -> training -> runtime, never back.

``runtime`` imports neither torch nor ``app`` nor ``training``; ``training`` never imports
``app``. Checked twice: statically (every import statement under the package, function-level
ones included) and by importing every module in a fresh interpreter and looking at sys.modules.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BANNED = {"runtime": {"torch", "app", "training"}, "training": {"app"}}
"""Package -> top-level modules it must never import."""


def imported_modules(source: str) -> set[str]:
    """Absolute module names of every import statement in ``source`` (relative imports are skipped)."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def boundary_violations(root: Path, package: str, banned: set[str]) -> list[str]:
    """``file: module`` for each import under ``root/package`` of a module in ``banned`` (or below one)."""
    found = []
    for py in sorted((root / package).rglob("*.py")):
        for mod in sorted(imported_modules(py.read_text(encoding="utf-8"))):
            if mod.split(".")[0] in banned:
                found.append(f"{py.relative_to(root)}: {mod}")
    return found


@pytest.mark.parametrize("package", sorted(BANNED))
def test_no_import_statement_crosses_a_boundary(package):
    assert boundary_violations(REPO, package, BANNED[package]) == []


def test_the_check_catches_training_importing_app(tmp_path):
    (tmp_path / "training" / "data").mkdir(parents=True)
    (tmp_path / "training" / "data" / "fine.py").write_text("import numpy\nfrom runtime.body import pose_body\n")
    (tmp_path / "training" / "data" / "bad.py").write_text(
        "def sheet():\n    from app.render.sheet import render_sheet\n    import app\n")
    assert boundary_violations(tmp_path, "training", BANNED["training"]) == [
        "training/data/bad.py: app", "training/data/bad.py: app.render.sheet"]


_IMPORT_ALL = """
import importlib, json, pkgutil, sys
pkg = importlib.import_module(sys.argv[1])
for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
    importlib.import_module(m.name)
print(json.dumps(sorted({name.split(".")[0] for name in sys.modules})))
"""


@pytest.mark.parametrize("package", sorted(BANNED))
def test_importing_every_module_loads_nothing_across_a_boundary(package):
    out = subprocess.run([sys.executable, "-c", _IMPORT_ALL, package], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    loaded = set(json.loads(out.splitlines()[-1]))
    assert loaded & BANNED[package] == set()

"""The bundled assets by name, in one place: ``default`` names the bundled body (and motion)
wherever a file is asked for, as ``--subject default`` names the default subject."""
from __future__ import annotations

from pathlib import Path

from runtime import ASSETS

BODIES: dict[str, Path] = {"default": ASSETS / "default_body.npz"}
"""Bundled SMPL-format bodies by name (see ``runtime/assets/default_body.PROVENANCE.md``)."""
MOTIONS: dict[str, Path] = {"default": ASSETS / "cmu_12_01_walk.bvh", "cmu_12_01_walk": ASSETS / "cmu_12_01_walk.bvh"}
"""Bundled motions by name (see ``runtime/assets/cmu_12_01_walk.SOURCE.txt``)."""
PROFILES: dict[str, Path] = {"default": ASSETS / "default_profile.ngif", "residual": ASSETS / "residual_profile.ngif",
                             "contact": ASSETS / "contact_profile.ngif"}
"""Bundled subject profiles by name, each trained by the command in its metadata: ``default`` is the
default subject (the paper's model); ``residual`` the same subject with f_w refining the nearest
body vertex's weights (``--config residual-skinning``), also trained on poses over the joints' whole
ranges: more accurate on held-out poses, the most on poses beyond the default's range (dance,
sport), slower at run time (see ``runtime/assets/residual_profile.PROVENANCE.md``); ``contact`` that with a second
skinning where an arm touches the body or the clothes (``--config residual-contact``), trained on
twice the random poses: the most accurate (it meets issue 8's accuracy bars), and the slowest
(``runtime/assets/contact_profile.PROVENANCE.md``)."""


def resolve(registry: dict[str, Path], name_or_path: str | Path | None) -> Path:
    """The file ``name_or_path`` means: None and bundled names map to the bundled file; a name
    that is also an existing file stays that file."""
    if name_or_path is None:
        return registry["default"]
    path = Path(name_or_path)
    if str(name_or_path) in registry and not path.exists():
        return registry[str(name_or_path)]
    return path


def names(registry: dict[str, Path]) -> str:
    """The registry's names for messages: ``default, cmu_12_01_walk``."""
    return ", ".join(registry)

"""Pose sources. Every one yields PoseFrames (SMPL pose 72, trans 3, Y up, metres).

Files are opened by :func:`open_motion`, which picks the reader by extension from
:data:`FILE_READERS`; live sources (socket, VMC) are in their own modules.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

from runtime import bundled
from runtime.body.model import BodyModel, load_body_model
from runtime.poses.frame import PoseFrame, PoseSequence, PoseSourceError


def _read_bvh(path: Path, body: BodyModel | None, fps: float | None = None,
              joint_map: str | Path | None = None, up: str = "auto", torso: str = "rest") -> PoseSequence:
    from runtime.poses.bvh import load_bvh
    from runtime.poses.retarget import retarget_with_map_file
    seq = retarget_with_map_file(load_bvh(path), body if body is not None else load_body_model(), joint_map, up=up,
                                 torso=torso)
    return seq.resample(fps) if fps else seq


def _read_amass(path: Path, body: BodyModel | None, fps: float | None = None,
                joint_map: str | Path | None = None, up: str = "auto", **_: object) -> PoseSequence:
    from runtime.poses.amass import load_amass
    if joint_map is not None:  # it was ignored: the user would think it applied
        raise PoseSourceError(f"{path}: a joint map ({joint_map}) applies to BVH files only; an AMASS-style "
                              ".npz holds SMPL's own joints")
    return load_amass(path, fps=fps, body=body, up=up)


def _read_pickle(path: Path, body: BodyModel | None, fps: float | None = None,
                 joint_map: str | Path | None = None, up: str = "auto", **_: object) -> PoseSequence:
    from runtime.poses.amass import load_motion_pickle
    if joint_map is not None:
        raise PoseSourceError(f"{path}: a joint map ({joint_map}) applies to BVH files only; a motion pickle "
                              "holds SMPL's own joints")
    return load_motion_pickle(path, fps=fps, body=body, up=up)


FILE_READERS: dict[str, Callable[..., PoseSequence]] = {".bvh": _read_bvh, ".npz": _read_amass, ".pkl": _read_pickle}
"""File extension -> reader(path, body, fps=None, **options)."""


def open_motion(path: str | Path, body: BodyModel | None = None, fps: float | None = None,
                **options: object) -> PoseSequence:
    """Read any supported motion file (or a bundled motion by name, ``"default"``) into a
    PoseSequence on ``body`` (default body if None)."""
    path = bundled.resolve(bundled.MOTIONS, path)
    if path.is_dir():
        raise PoseSourceError(f"{path}: a folder, not a motion file (.bvh, .npz or .pkl)")
    reader = FILE_READERS.get(path.suffix.lower())
    if reader is None and not path.suffix and not path.exists():  # a name, mistyped ("walkk")
        raise PoseSourceError(f"{path}: no such motion file (nor a bundled motion: {bundled.names(bundled.MOTIONS)})")
    if reader is None:
        raise PoseSourceError(f"{path}: unknown motion format {path.suffix!r} "
                              f"(supported: {', '.join(sorted(FILE_READERS))})")
    if not path.exists():
        raise PoseSourceError(f"{path}: no such file")
    return reader(path, body, fps=fps, **options)


__all__ = ["FILE_READERS", "PoseFrame", "PoseSequence", "PoseSourceError", "open_motion"]

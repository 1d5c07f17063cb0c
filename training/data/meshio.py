"""Mesh files (trimesh does the I/O) as plain arrays.

Before trimesh sees a file, a PLY header's element counts are checked against the bytes after
the header, and text formats are made valid UTF-8 (a stray Latin-1 byte in a comment would
otherwise send trimesh looking for an optional charset detector); after, every face index is
checked against the vertices.
"""
from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

from runtime.fileio import atomic_write, why

MAX_COORDINATE = 1e12
"""Largest vertex coordinate read (file units: a scan in micrometres is still far below it)."""
MAX_PLY_HEADER = 64 * 1024
"""Bytes searched for a PLY's ``end_header``."""
_PLY_TYPE_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
                   "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
                   "double": 8, "float64": 8}


class MeshFileError(ValueError):
    """A mesh file cannot be read or holds no triangles; the message names the file."""


def check_ply_header(raw: bytes, where: str) -> None:
    """Refuse a PLY whose header promises more elements than the bytes after it can hold.

    Each element needs at least its fixed-size properties (binary) or two characters per
    property (ASCII: a digit and a separator); a list property needs at least its count.
    """
    end = raw.find(b"end_header", 0, MAX_PLY_HEADER)
    if not raw.startswith(b"ply") or end < 0:
        raise MeshFileError(f"{where}: not a PLY file (no 'ply' ... 'end_header' in its first "
                            f"{MAX_PLY_HEADER // 1024} kB)")
    nl = raw.find(b"\n", end)
    held = len(raw) - (len(raw) if nl < 0 else nl + 1)
    fmt, elements = None, []  # [name, count, least bytes per element]
    for n, line in enumerate(raw[:end].decode("ascii", "replace").splitlines()[1:], start=2):
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        try:
            if t[0] == "format":
                fmt = t[1]
            elif t[0] == "element":
                elements.append([t[1], int(t[2]), 0])
                if elements[-1][1] < 0:
                    raise ValueError("negative count")
            elif t[0] == "property":
                size = _PLY_TYPE_SIZES[t[2] if t[1] == "list" else t[1]]
                elements[-1][2] += size if fmt != "ascii" else 2
            else:
                raise ValueError(f"unknown keyword {t[0][:20]!r}")
        except (IndexError, KeyError, ValueError) as e:
            raise MeshFileError(f"{where}: header line {n}: {line[:60]!r} ({why(e)})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"{where}: header: unknown format {fmt!r}")
    need = sum(count * max(least, 1) for _, count, least in elements)  # an element of no properties: 1 byte
    if need > held + (fmt == "ascii"):  # the last ASCII value may lack its newline
        counts = ", ".join(f"{count} {name}" for name, count, _ in elements)
        raise MeshFileError(f"{where}: the header promises {counts} (at least {need} bytes) but the file "
                            f"holds {held} bytes after it")


def _valid_utf8(raw: bytes) -> bytes:
    try:
        raw.decode("utf-8")
        return raw
    except UnicodeDecodeError:
        return raw.decode("utf-8", "replace").encode("utf-8")


def _is_binary_stl(raw: bytes) -> bool:
    return len(raw) >= 84 and len(raw) == 84 + 50 * struct.unpack("<I", raw[80:84])[0]


def load_mesh(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices (times ``scale``) and (F, 3) int64 triangles of an .obj/.ply/.off/.stl."""
    import trimesh
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MeshFileError(f"{path}: cannot read ({e.strerror})") from None
    if kind == "ply":
        check_ply_header(raw, str(path))
    elif kind in ("obj", "off") or (kind == "stl" and not _is_binary_stl(raw)):
        raw = _valid_utf8(raw)
    try:
        m = trimesh.load(io.BytesIO(raw), file_type=kind, force="mesh", process=False)
    except Exception as e:  # trimesh's parsers raise whatever they meet on a damaged file
        raise MeshFileError(f"{path}: cannot read mesh ({why(e)})") from None
    if not isinstance(m, trimesh.Trimesh):
        raise MeshFileError(f"{path}: no triangles (read a {type(m).__name__})")
    v = np.asarray(m.vertices, dtype=np.float64) * scale
    f = np.asarray(m.faces, dtype=np.int64)
    if f.ndim != 2 or len(f) == 0 or f.shape[1] != 3:
        raise MeshFileError(f"{path}: no triangles")
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.abs(v) <= MAX_COORDINATE):  # also NaN
        raise MeshFileError(f"{path}: NaN/inf vertex coordinates, or beyond +-{MAX_COORDINATE:g}")
    if f.min() < 0 or f.max() >= len(v):
        raise MeshFileError(f"{path}: face indices outside the {len(v)} vertices")
    return v, f


def save_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> Path:
    """Write a mesh in the format of ``path``'s suffix, atomically."""
    import trimesh
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, process=False)
    with atomic_write(path) as f:
        m.export(f, file_type=path.suffix.lstrip(".").lower())
    return path

"""Mesh files (trimesh does the I/O) as plain arrays.

Before trimesh sees a file, a PLY header's element counts are checked against the bytes (binary)
or lines (ASCII) after the header, a byte-order mark is dropped, and text is made valid UTF-8 (a
stray Latin-1 byte, in a comment or a PLY header, would otherwise send trimesh looking for an
optional charset detector). Binary PLYs trimesh's reader refuses (triangles mixed with n-gons,
bytes after the data) are read element by element here. After, every face index is checked
against the vertices and vertices no face uses are dropped.
"""
from __future__ import annotations

import io
import re
import struct
from pathlib import Path

import numpy as np

from runtime.fileio import atomic_write, why

MAX_COORDINATE = 1e12
"""Largest vertex coordinate read (file units: a scan in micrometres is still far below it)."""
MAX_PLY_HEADER = 64 * 1024
"""Bytes searched for a PLY's ``end_header``."""
_PLY_TYPES = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2",
              "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_BOM = b"\xef\xbb\xbf"


class MeshFileError(ValueError):
    """A mesh file cannot be read or holds no triangles; the message names the file."""


def _ply_header(raw: bytes, where: str) -> tuple[str, list[tuple[str, int, list[tuple]]], int]:
    """A PLY's format, its elements ``(name, count, properties)`` with each property ``(name, type)``
    or ``(name, "list", count type, item type)``, and where the data starts."""
    end = raw.find(b"end_header", 0, MAX_PLY_HEADER)
    if not raw.startswith(b"ply") or end < 0:
        raise MeshFileError(f"{where}: not a PLY file (no 'ply' ... 'end_header' in its first "
                            f"{MAX_PLY_HEADER // 1024} kB)")
    nl = raw.find(b"\n", end)
    fmt, elements = None, []
    for n, line in enumerate(raw[:end].decode("ascii", "replace").splitlines()[1:], start=2):
        t = line.split()
        if not t or t[0] in ("comment", "obj_info"):
            continue
        try:
            if t[0] == "format":
                fmt = t[1]
            elif t[0] == "element":
                elements.append((t[1], int(t[2]), []))
                if elements[-1][1] < 0:
                    raise ValueError("negative count")
            elif t[0] == "property":
                if t[1] == "list":
                    _PLY_TYPES[t[2]], _PLY_TYPES[t[3]]  # noqa: B018 (a KeyError names an unknown type)
                    elements[-1][2].append((t[4], "list", t[2], t[3]))
                else:
                    _PLY_TYPES[t[1]]  # noqa: B018
                    elements[-1][2].append((t[2], t[1]))
            else:
                raise ValueError(f"unknown keyword {t[0][:20]!r}")
        except (IndexError, KeyError, ValueError) as e:
            raise MeshFileError(f"{where}: header line {n}: {line[:60]!r} ({why(e)})") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshFileError(f"{where}: header: unknown format {fmt!r}")
    return fmt, elements, len(raw) if nl < 0 else nl + 1


def _counts(elements) -> str:
    return ", ".join(f"{count} {name}" for name, count, _ in elements)


def check_ply_header(raw: bytes, where: str) -> None:
    """Refuse a PLY whose header promises more elements than the data after it holds.

    Binary: each element needs at least its fixed-size properties, a list property at least its
    count. ASCII: one line per element (every writer's layout), the last one whole (a file cut
    short loses faces silently otherwise).
    """
    fmt, elements, start = _ply_header(raw, where)
    held = len(raw) - start
    least = [sum(2 if fmt == "ascii" else _ply_size(p[2] if p[1] == "list" else p[1]) for p in props)
             for _, _, props in elements]
    need = sum(count * max(b, 1) for (_, count, _), b in zip(elements, least))  # no properties: 1 byte
    if need > held + (fmt == "ascii"):  # the last ASCII value may lack its newline
        raise MeshFileError(f"{where}: the header promises {_counts(elements)} (at least {need} bytes) but the file "
                            f"holds {held} bytes after it")
    if fmt != "ascii":
        return
    lines = [ln for ln in raw[start:].splitlines() if ln.strip()]
    promised = sum(count for _, count, _ in elements)
    last = next(((props, count) for _, count, props in reversed(elements) if count), None)
    if len(lines) < promised or (last is not None and len(lines) == promised and not _whole_line(lines[-1], last[0])):
        raise MeshFileError(f"{where}: the header promises {_counts(elements)} ({promised} lines) but the file holds "
                            f"{len(lines)}{' and its last is cut short' if len(lines) == promised else ''} "
                            "(a truncated copy?)")


def _ply_size(kind: str) -> int:
    return np.dtype(_PLY_TYPES[kind]).itemsize


def _whole_line(line: bytes, props: list[tuple]) -> bool:
    """Whether an ASCII PLY line holds every value its element's properties ask for."""
    t, i = line.split(), 0
    for p in props:
        if p[1] == "list":
            try:
                i += 1 + int(float(t[i]))
            except (IndexError, ValueError):
                return False
        else:
            i += 1
    return i <= len(t)


def _binary_ply(raw: bytes, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) triangles (n-gons fanned, as trimesh does) of a binary PLY, read
    element by element: for what trimesh's reader refuses (lists of mixed lengths, bytes after the
    data)."""
    fmt, elements, pos = _ply_header(raw, where)
    e = "<" if fmt == "binary_little_endian" else ">"
    verts = faces = None
    for name, count, props in elements:
        if not any(p[1] == "list" for p in props):
            dt = np.dtype([(p[0] or f"_{k}", e + _PLY_TYPES[p[1]]) for k, p in enumerate(props)])
            if pos + count * dt.itemsize > len(raw):
                raise MeshFileError(f"{where}: {name}: {count} elements of {dt.itemsize} bytes run past the file's end")
            data = np.frombuffer(raw, dt, count, pos)
            pos += count * dt.itemsize
            if name == "vertex":
                try:
                    verts = np.stack([data[c].astype(np.float64) for c in "xyz"], axis=1)
                except (KeyError, ValueError):
                    raise MeshFileError(f"{where}: vertex: expected properties x, y, z") from None
            continue
        polys, pos = _ply_lists(raw, pos, e, name, count, props, where)
        if name == "face":
            faces = polys
    if verts is None or faces is None:
        raise MeshFileError(f"{where}: no triangles (no vertex or face element)")
    tris = [np.stack([np.full(n - 2, p[0]), p[1:-1], p[2:]], axis=1) for p in faces if (n := len(p)) >= 3]
    return verts, (np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64))


def _ply_lists(raw: bytes, pos: int, e: str, name: str, count: int, props: list[tuple],
               where: str) -> tuple[list[np.ndarray], int]:
    """The face lists (``vertex_indices``/``vertex_index``, else the first list) of an element with
    list properties, one instance at a time; and where the element ends."""
    lists = [k for k, p in enumerate(props) if p[1] == "list"]
    pick = next((k for k in lists if props[k][0] in ("vertex_indices", "vertex_index")), lists[0])
    out = []
    try:
        for _ in range(count):
            for k, p in enumerate(props):
                if p[1] != "list":
                    pos += _ply_size(p[1])
                    continue
                n = int(np.frombuffer(raw, e + _PLY_TYPES[p[2]], 1, pos)[0])
                pos += _ply_size(p[2])
                size = _ply_size(p[3])
                if n < 0 or pos + n * size > len(raw):
                    raise ValueError
                if k == pick:
                    out.append(np.frombuffer(raw, e + _PLY_TYPES[p[3]], n, pos).astype(np.int64))
                pos += n * size
    except ValueError:  # also a count read past the end
        raise MeshFileError(f"{where}: {name}: element {len(out)} of {count} runs past the file's end "
                            "(a truncated copy?)") from None
    return out, pos


def _ascii_header(raw: bytes) -> bytes:
    """A PLY whose header's non-ASCII bytes (a Latin-1 comment) are '?': the same length, so the
    binary data after it stays where it was."""
    end = raw.find(b"end_header", 0, MAX_PLY_HEADER)
    head = raw[:end]
    if end < 0 or head.isascii():
        return raw
    return bytes(b if b < 128 else 63 for b in head) + raw[end:]


def _valid_utf8(raw: bytes) -> bytes:
    try:
        raw.decode("utf-8")
        return raw
    except UnicodeDecodeError:
        return raw.decode("utf-8", "replace").encode("utf-8")


_OBJ_NEGATIVE = re.compile(rb"^[ ]*f[ ].*?[ ]-\d", re.M)
_OBJ_CORNERS = re.compile(rb"^[ ]*f[ ][^\n]*/", re.M)
_OBJ_PARTS = re.compile(rb"^[ ]*[og][ ]", re.M)
"""An OBJ's object and group statements: several repeat the vertices where the parts meet."""


def _absolute_obj_indices(raw: bytes) -> bytes:
    """An OBJ's relative (negative) face indices made absolute: ``f -3 -2 -1`` names the last three
    vertices read so far (the OBJ specification; trimesh took every such face for the file's last
    three vertices). Texture and normal indices likewise; files without them pass unchanged."""
    if not _OBJ_NEGATIVE.search(raw):
        return raw
    seen = {b"v": 0, b"vt": 0, b"vn": 0}
    kinds = (b"v", b"vt", b"vn")
    out = []
    for line in raw.split(b"\n"):
        t = line.split()
        if t and t[0] in seen:
            seen[t[0]] += 1
        elif t and t[0] in (b"f", b"l") and b"-" in line:
            refs = []
            for ref in t[1:]:
                parts = ref.split(b"/")
                for k, x in enumerate(parts[:3]):
                    if x.startswith(b"-") and x[1:].isdigit():
                        parts[k] = str(seen[kinds[k]] + 1 + int(x)).encode()
                refs.append(b"/".join(parts))
            line = b" ".join([t[0], *refs])
        out.append(line)
    return b"\n".join(out)


def _is_binary_stl(raw: bytes) -> bool:
    return len(raw) >= 84 and len(raw) == 84 + 50 * struct.unpack("<I", raw[80:84])[0]


READER_VERSIONS = {".stl": 2, ".obj": 2}
"""Formats whose reading changed (2026-12-25: STL soups and OBJs of several objects welded), in the
sample cache's keys so their samples are made again; PLY's keys are as before."""
WELD_SHARE = 0.01
"""The share of a mesh's vertices repeated at the same point past which it is welded (a soup; an OBJ of
several objects): marching cubes leaves a pinch or two of two vertices at one point, which welding
would make non-manifold."""


def _repeated_share(vertices) -> float:
    """The share of ``vertices`` that repeat an earlier one exactly. Each row is compared as its bytes
    (+0.0 first, so -0.0 is 0.0 as np.unique's rows take it): a quarter of a scan's reading went to
    np.unique(axis=0)'s row sort."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64) + 0.0)
    if len(v) < 2:
        return 0.0
    rows = v.view(np.dtype((np.void, v.dtype.itemsize * v.shape[1]))).ravel()
    return 1.0 - len(np.unique(rows)) / len(v)


def load_mesh(path: str | Path, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices (times ``scale``; those no face uses dropped) and (F, 3) int64
    triangles of an .obj/.ply/.off/.stl."""
    import trimesh
    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MeshFileError(f"{path}: cannot read ({e.strerror})") from None
    binary_stl = kind == "stl" and _is_binary_stl(raw)
    if raw.startswith(_BOM) and not binary_stl:  # Windows tools' text files
        raw = raw[len(_BOM):]
    if kind == "ply":
        raw = _ascii_header(raw)
        check_ply_header(raw, str(path))
    elif kind in ("obj", "off") or (kind == "stl" and not binary_stl):
        raw = _valid_utf8(raw).replace(b"\t", b" ")  # tabs separate values as spaces do
        if kind == "obj":
            raw = _absolute_obj_indices(raw)
    try:
        # no materials: a texture named in the file is not looked for (trimesh printed a traceback
        # for each PLY whose TextureFile it could not open) and the geometry is the same
        m = trimesh.load(io.BytesIO(raw), file_type=kind, force="mesh", process=False, skip_materials=True)
    except Exception as e:  # trimesh's parsers raise whatever they meet on a damaged file
        if kind != "ply" or raw.find(b"format ascii", 0, MAX_PLY_HEADER) >= 0:
            raise MeshFileError(f"{path}: cannot read mesh ({why(e)})") from None
        m = trimesh.Trimesh(*_binary_ply(raw, str(path)), process=False)
    if not isinstance(m, trimesh.Trimesh):
        raise MeshFileError(f"{path}: no triangles (read a {type(m).__name__})")
    f = np.asarray(m.faces, dtype=np.int64)
    if f.ndim != 2 or len(f) == 0 or f.shape[1] != 3:
        raise MeshFileError(f"{path}: no triangles")
    if f.min() < 0 or f.max() >= len(m.vertices):
        raise MeshFileError(f"{path}: face indices outside the {len(m.vertices)} vertices")
    if kind == "stl" or (kind == "obj" and (_OBJ_CORNERS.search(raw) or len(_OBJ_PARTS.findall(raw)) > 1)) or \
            (kind == "ply" and b"texcoord" in raw[:MAX_PLY_HEADER]) or _repeated_share(m.vertices) > WELD_SHARE:
        # texture coordinates (or normals) per face corner: the reader splits each vertex where its
        # corners differ (every texture seam), which one-sided vertex normals along each seam would
        # show (the normal targets, and ngif eval's truth normals); an STL is a soup of triangles, each
        # its own three vertices, and an OBJ of several objects repeats the vertices where they meet:
        # the winding check (faces wound both ways) saw no neighbours there. Welded, by position.
        m.merge_vertices(merge_tex=True, merge_norm=True)
        f = np.asarray(m.faces, dtype=np.int64)
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        if not keep.all():  # a triangle with two corners at one point: no area, and no neighbour on that edge
            m.update_faces(keep)
            f = np.asarray(m.faces, dtype=np.int64)
    used = np.zeros(len(m.vertices), dtype=bool)
    used[f] = True
    if not used.all():  # left by deleting faces: they would widen the sampling box and the scale check
        m.remove_unreferenced_vertices()
        f = np.asarray(m.faces, dtype=np.int64)
    v = np.asarray(m.vertices, dtype=np.float64) * scale
    if v.ndim != 2 or v.shape[1] != 3 or not np.all(np.abs(v) <= MAX_COORDINATE):  # also NaN
        raise MeshFileError(f"{path}: NaN/inf vertex coordinates, or beyond +-{MAX_COORDINATE:g}")
    tri = v[f]
    if not np.any(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])):
        raise MeshFileError(f"{path}: all {len(f)} triangles have zero area (no surface to sample)")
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

"""Files read and written safely: every write lands atomically, every ``.npz`` read is bounded.

Writers go through :func:`atomic_write`, whose temporary is ``.NAME.XXXX.part`` beside the
target, so no reader or glob of finished files (``*.npz``, ``s__*.npz``) can see a half-written
one. Readers of ``.npz`` go through :func:`read_npz`, which checks each array's header against
what the archive holds before allocating anything, so no file can make a reader exhaust memory.
"""
from __future__ import annotations

import errno
import io
import json
import lzma
import math
import os
import struct
import tempfile
import zipfile
import zlib
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

import numpy as np

PART_SUFFIX = ".part"
"""Suffix of a file being written; its name also starts with a dot."""

MAX_ARRAY_BYTES = 2 << 30
"""Largest array read from an ``.npz`` (2 GiB); an SMPL-X model's biggest array is about 120 MB."""
EXPANSION_FLOOR = 64 << 20
"""An archive may always expand to this many bytes (64 MiB), whatever its compression ratio."""
MAX_EXPANSION = 100
"""Beyond the floor, an archive may expand to at most this many times its size (zip bombs)."""
MAX_HEADER = 10_000
"""Longest npy header read, as numpy's own limit."""

ZIP_ERRORS: tuple[type[BaseException], ...] = (
    zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, lzma.LZMAError, EOFError, OSError,
    NotImplementedError, struct.error, UnicodeDecodeError, ValueError, TypeError, OverflowError, MemoryError)
"""What zipfile and numpy's npy format raise on a malformed archive (CRC, compression, header)."""


def why(e: BaseException) -> str:
    """A low-level exception in a few words, for a one-line error message."""
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text[:160]}" if text else type(e).__name__


# ---------------------------------------------------------------------------------------- writing

def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once, at import: os.umask can only be read by setting it
_FILE_MODE = 0o666 & ~_UMASK


@contextmanager
def atomic_write(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open ``path`` for writing through a temporary that replaces it only when the block succeeds.

    The temporary is ``.NAME.XXXX.part`` in the same folder (a rename never crosses file
    systems); on any failure it is removed and ``path`` is left as it was.
    """
    path = _writable_target(Path(path))
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=PART_SUFFIX)
    except OSError as e:  # name the file asked for, not the hidden temporary
        raise type(e)(e.errno, e.strerror, str(path)) from None
    try:
        try:
            with os.fdopen(fd, mode) as f:
                yield f
            os.chmod(tmp, _FILE_MODE)  # mkstemp makes it 0600; a finished file gets open()'s mode
            os.replace(tmp, path)
        except OSError as e:
            if e.filename is not None or e.errno is None:
                raise
            # a write that failed (a full disk): name the file asked for, not the hidden temporary
            raise type(e)(e.errno, e.strerror, str(path)) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _writable_target(path: Path) -> Path:
    """The regular file a write to ``path`` replaces: a symbolic link is written through (the link
    stays, its target gets the new file); a folder, a device, a pipe or a socket there, or a
    missing folder above, is refused naming ``path`` (a rename over a device would replace it)."""
    if path.is_symlink():
        path = Path(os.path.realpath(path))
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    if path.exists() and not path.is_file():
        raise OSError(errno.EINVAL, "not a regular file (a device, a pipe or a socket): not replaced", str(path))
    parent = path.parent
    if not parent.exists():
        raise FileNotFoundError(errno.ENOENT, f"no folder {parent} to write it in", str(path))
    if not parent.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{parent} is a file, not a folder", str(path))
    return path


def check_writable(path: str | Path, make_folder: bool = False) -> Path:
    """Before long work whose result goes to ``path``: refuse now what writing it afterwards would
    (what :func:`atomic_write` refuses, and a folder that takes no new file), naming ``path``, so
    no work is lost to a bad output path. ``make_folder``: the folders missing above ``path`` will
    be made when it is written; check that they can be (the nearest existing one is a folder that
    takes new entries) and make none now, so a run refused later leaves nothing behind.
    Returns the file that will be written (a symbolic link's target)."""
    import tempfile
    path = Path(path)
    where = None
    if make_folder and not path.parent.exists():
        where = path.parent
        while not where.exists() and where != where.parent:
            where = where.parent
        if not where.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, f"{where} is a file, not a folder", str(path))
        target = path
    else:
        target = _writable_target(path)
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".probe", dir=where or target.parent)
    except OSError as e:
        what = f"cannot make the folder {path.parent}" if where is not None else f"cannot write in {target.parent}"
        raise OSError(e.errno, f"{what} ({e.strerror})", str(path)) from None
    os.close(fd)
    os.unlink(probe)
    return target


def remove_partials(folder: str | Path, older_than: float = 0.0) -> int:
    """Delete the temporaries a killed writer left in ``folder``; returns how many. ``older_than``
    (seconds) spares younger ones: other processes writing into the same folder now."""
    import time
    n = 0
    now = time.time()
    for p in Path(folder).glob(f".*{PART_SUFFIX}"):
        try:
            if older_than and now - p.stat().st_mtime < older_than:
                continue
        except FileNotFoundError:  # its writer just finished
            continue
        p.unlink(missing_ok=True)
        n += 1
    return n


def save_npz(path: str | Path, compressed: bool = False, **arrays: Any) -> Path:
    """``np.savez`` (or ``savez_compressed``) to ``path``, atomically; the name is kept as given."""
    path = Path(path)
    with atomic_write(path) as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
    return path


def save_json(path: str | Path, data: Any) -> Path:
    """``data`` as indented JSON at ``path``, atomically."""
    path = Path(path)
    with atomic_write(path, "w") as f:
        json.dump(data, f, indent=1)
    return path


# ---------------------------------------------------------------------------------------- reading

def _npy_header(f: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran order, dtype, header length) of the npy member open in ``f``."""
    fmt = np.lib.format
    version = fmt.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = fmt.read_array_header_1_0(f, max_header_size=MAX_HEADER)
    elif version == (2, 0):
        shape, fortran, dtype = fmt.read_array_header_2_0(f, max_header_size=MAX_HEADER)
    else:
        raise ValueError(f"npy format version {version} is not supported")
    return tuple(shape), bool(fortran), dtype, f.tell()


def _check_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, where: str, error: type[Exception]) -> None:
    """Refuse a member whose header claims more (or other) data than the member holds."""
    if info.file_size > MAX_ARRAY_BYTES:
        raise error(f"{where}: {info.file_size} bytes, over the {MAX_ARRAY_BYTES >> 20} MiB limit of one array")
    with zf.open(info) as f:
        shape, _, dtype, offset = _npy_header(f)
    if dtype.hasobject:
        raise error(f"{where}: an object array (pickled Python objects are never loaded)")
    if any(d < 0 for d in shape):
        raise error(f"{where}: negative dimension in shape {shape}")
    count = math.prod(shape)
    if dtype.itemsize == 0 and count:
        raise error(f"{where}: {count} elements of zero size ({dtype})")
    held = info.file_size - offset
    if count * dtype.itemsize != held:
        raise error(f"{where}: the header says shape {shape} of {dtype} ({count * dtype.itemsize} bytes) "
                    f"but the archive holds {held} bytes")


def read_npz(path: str | Path | bytes, error: type[Exception], keys: Iterable[str] | None = None,
             name: str | None = None, skip_objects: Iterable[str] = ()) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` (all, or those of ``keys`` that it has) as ``{key: array}``.
    ``skip_objects``: keys left out, instead of refused, when they hold an object array (metadata
    some writers pickle, such as AMASS's ``gender``).

    ``path`` may also be the archive's bytes (an ``.npz`` inside another file), named ``name`` in messages.

    Before anything is allocated: the archive may expand to at most max(64 MiB, 100x its size),
    no array may exceed 2 GiB, and each npy header's shape x itemsize must equal the bytes the
    member holds. Object arrays are refused (nothing is unpickled). Every failure (a damaged
    zip, a bad header, a CRC error) raises ``error`` with a message naming the file and key.
    """
    raw = path if isinstance(path, (bytes, bytearray)) else None
    path = Path(name or "<bytes>") if raw is not None else Path(path)
    wanted = None if keys is None else set(keys)
    skip = set(skip_objects)
    try:
        size = len(raw) if raw is not None else path.stat().st_size
        zf = zipfile.ZipFile(io.BytesIO(raw) if raw is not None else path)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except ZIP_ERRORS as e:
        raise error(f"{path}: not a readable .npz ({why(e)})") from None
    with zf:
        members = {}
        for info in zf.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else None
            if key is not None and (wanted is None or key in wanted):
                members[key] = info
        total = sum(i.file_size for i in members.values())
        budget = max(EXPANSION_FLOOR, MAX_EXPANSION * size)
        if total > budget:
            raise error(f"{path}: its arrays would expand to {total} bytes from a {size}-byte file "
                        f"(over {budget}); not inflating a zip bomb (a genuine file that compresses this "
                        "well, such as a long motion that barely moves, reads when saved uncompressed: "
                        "numpy's savez instead of savez_compressed)")
        out = {}
        for key, info in members.items():
            where = f"{path}: {key}"
            try:
                if key in skip:
                    with zf.open(info) as f:
                        if _npy_header(f)[2].hasobject:
                            continue
                _check_member(zf, info, where, error)
                with zf.open(info) as f:
                    out[key] = np.lib.format.read_array(f, allow_pickle=False, max_header_size=MAX_HEADER)
            except error:
                raise
            except (*ZIP_ERRORS, RuntimeError) as e:  # RuntimeError: an encrypted member
                raise error(f"{where}: unreadable array ({why(e)})") from None
    return out


def float_array(value: Any, where: str, error: type[Exception], ndim: int | None = None,
                finite: bool = True, max_abs: float | None = None) -> np.ndarray:
    """``value`` as a float64 array, or ``error`` naming ``where`` (not numeric, complex, NaN,
    ndim, a magnitude over ``max_abs``)."""
    try:
        if np.iscomplexobj(value):
            raise TypeError("complex values")
        dtype = getattr(value, "dtype", None)  # arrays and numpy scalars
        if dtype is not None and (dtype.kind in "mMV" or (dtype.kind == "O" and isinstance(value, np.ndarray))):
            # dates and durations (a frame rate of 2020-01-01 read as 18262), records, object arrays
            raise TypeError(f"{dtype} values")
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError, RecursionError) as e:
        raise error(f"{where}: not numeric ({why(e)})") from None
    if ndim is not None and a.ndim != ndim:
        raise error(f"{where}: expected {ndim} dimensions, got shape {a.shape}")
    if finite and not np.all(np.isfinite(a)):
        raise error(f"{where}: contains {np.count_nonzero(~np.isfinite(a))} NaN/inf values")
    if max_abs is not None and np.any(np.abs(a) > max_abs):
        raise error(f"{where}: values beyond +-{max_abs:g}")
    return a


def is_number(x: Any) -> bool:
    """A Python int or float and not a bool (JSON ``true`` is no number; nor is a string)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def one_value(value: Any, where: str, error: type[Exception]) -> Any:
    """The one element of a one-element array, list or scalar as a Python value (bytes decoded)."""
    try:
        a = np.asarray(value)
    except (TypeError, ValueError, OverflowError, RecursionError) as e:
        raise error(f"{where}: not a value ({why(e)})") from None
    if a.size != 1:
        raise error(f"{where}: expected one value, got shape {a.shape}")
    x = a.reshape(-1)[0]
    x = x.item() if isinstance(x, np.generic) else x  # an object array (from JSON or a pickle) holds it as is
    return x.decode("utf-8", "replace") if isinstance(x, bytes) else x

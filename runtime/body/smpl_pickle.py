"""A restricted unpickler for the official SMPL ``.pkl`` model files.

Those files (v1.0 / v1.1) were written by Python 2 and pickle chumpy ``Ch`` objects and
scipy sparse matrices. We load them without chumpy or scipy and without running arbitrary
pickled code: only the handful of classes these files use are admitted, each replaced by a
plain stand-in that keeps its state, and anything else (``os.system``, ``eval``, ...) is
refused with an error that names it.
"""
from __future__ import annotations

import io
import math
import pickle
import pickletools
from pathlib import Path
from typing import Any

import numpy as np

from runtime.fileio import why

MAX_NESTING = 100
"""Containers and chumpy objects may nest this deep (SMPL files nest three or four levels)."""
DENSE_FLOOR = 64 << 20
"""A sparse matrix may always densify to this many bytes; beyond it, to at most 4x the file's size."""


class SmplPickleError(ValueError):
    """A ``.pkl`` is not a readable SMPL model file; the message names the file and the key."""


class UnsafePickleError(SmplPickleError, pickle.UnpicklingError):
    """The file asked for a class or function outside the allow-list."""


class ChumpyStandIn:
    """What a chumpy object becomes: its pickled state, kept as a dict.

    Pickles may build objects with ``cls.__new__`` (no ``__init__``), so defaults are class
    attributes.
    """

    state: dict = {}
    qualname = "chumpy.?"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[1], dict):
            state = {**(state[0] or {}), **state[1]}
        self.state = dict(state) if isinstance(state, dict) else {"_state": state}

    def to_array(self, key: str, max_bytes: int = DENSE_FLOOR) -> np.ndarray:
        # A terminal Ch keeps its value in ``x``; derived ops (rarely pickled) have no value.
        ch, seen = self, set()
        while id(ch) not in seen:  # a chain of Ch objects, which a crafted file may loop
            seen.add(id(ch))
            for name in ("x", "a"):
                v = ch.state.get(name) if isinstance(ch.state, dict) else None
                if isinstance(v, np.ndarray):
                    return v
                if isinstance(v, ChumpyStandIn):
                    ch = v
                    break
            else:
                break
        raise SmplPickleError(f"{key}: chumpy object {self.qualname} holds no array value "
                              f"(state keys {sorted(map(str, self.state))[:8]})")


class SparseStandIn:
    """What a scipy CSC/CSR matrix becomes; ``to_array`` densifies it with numpy alone."""

    state: dict = {}
    fmt = "csc"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state = {}

    def __setstate__(self, state: Any) -> None:
        self.state = dict(state) if isinstance(state, dict) else {}

    def to_array(self, key: str, max_bytes: int = DENSE_FLOOR) -> np.ndarray:
        """The dense (rows, cols) float64 matrix, every index checked first."""
        s = self.state

        def fail(msg: str) -> SmplPickleError:
            return SmplPickleError(f"{key}: sparse matrix: {msg}")

        try:
            data = np.asarray(s["data"], dtype=np.float64).reshape(-1)
            indices, indptr = (np.asarray(s[k]).reshape(-1) for k in ("indices", "indptr"))
            shape = s.get("_shape", s.get("shape"))
            rows, cols = (int(n) for n in shape)
        except KeyError as e:
            raise fail(f"no {e.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError) as e:
            raise fail(f"unreadable data, indices or shape ({why(e)})") from None
        for name, a in (("indices", indices), ("indptr", indptr)):
            if a.size and not np.issubdtype(a.dtype, np.integer):
                raise fail(f"{name} are {a.dtype}, not integers")
        major, minor = (cols, rows) if self.fmt == "csc" else (rows, cols)
        if rows < 0 or cols < 0 or rows * cols * 8 > max_bytes:
            raise fail(f"shape ({rows}, {cols}) is negative or densifies to over {max_bytes} bytes")
        if len(indptr) != major + 1 or len(indices) != len(data):
            raise fail(f"inconsistent (indptr {len(indptr)}, indices {len(indices)}, data {len(data)}, "
                       f"shape ({rows}, {cols}))")
        counts = np.diff(indptr)
        if indptr[0] != 0 or indptr[-1] != len(data) or np.any(counts < 0):
            raise fail("indptr does not run from 0 to len(data) without decreasing")
        if indices.size and (indices.min() < 0 or indices.max() >= minor):
            raise fail(f"indices outside [0, {minor})")
        if not np.all(np.isfinite(data)):
            raise fail("NaN/inf values")
        out = np.zeros((rows, cols), dtype=np.float64)
        major_idx = np.repeat(np.arange(major), counts)
        if self.fmt == "csc":
            out[indices, major_idx] = data
        else:
            out[major_idx, indices] = data
        return out


def _make_sparse(fmt: str):
    return type(f"{fmt}_matrix", (SparseStandIn,), {"fmt": fmt})


_CSC, _CSR = _make_sparse("csc"), _make_sparse("csr")
_STANDINS = (ChumpyStandIn, SparseStandIn)


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    # copyreg._reconstructor(cls, object, None) is how protocol-2 pickles build plain objects.
    if isinstance(cls, type) and issubclass(cls, _STANDINS):
        return cls()
    raise UnsafePickleError(f"refusing to reconstruct {cls!r}: not an SMPL model class")


def _numpy_reconstruct():
    try:
        from numpy._core.multiarray import _reconstruct, scalar
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct, scalar  # type: ignore
    return _reconstruct, scalar


_np_reconstruct, _scalar = _numpy_reconstruct()


class _NdarrayName:
    """What the file gets for ``numpy.ndarray``: the subtype argument of ``_reconstruct``, never a
    constructor (``ndarray(shape)`` would allocate whatever shape the file states)."""

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        raise UnsafePickleError("refusing to call numpy.ndarray directly (an array is _reconstruct + its state)")


_NDARRAY = _NdarrayName()


def _reconstruct(subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    # numpy pickles an array as an empty (0,) shell filled by __setstate__; a shell of any other
    # shape would be allocated here, before the data says anything.
    if subtype is not _NDARRAY or not isinstance(shape, tuple) or math.prod(shape) > 1:
        raise UnsafePickleError(f"refusing numpy _reconstruct of {subtype!r} with shape {str(shape)[:40]}")
    return _np_reconstruct(np.ndarray, shape, dtype)


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    # Protocol-2 pickles written by Python 3 wrap array bytes as _codecs.encode(str, "latin1").
    if encoding.lower().replace("-", "") != "latin1" or not isinstance(text, str):
        raise UnsafePickleError(f"refusing _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
    # Protocol 5 (Python 3.14's default, and pickle.HIGHEST_PROTOCOL before it) pickles an array
    # as numpy.core.numeric._frombuffer(its bytes, dtype, shape, order): the bytes are in the file.
    if isinstance(buf, pickle.PickleBuffer):
        buf = bytes(buf.raw())
    if not isinstance(buf, (bytes, bytearray)) or not isinstance(dtype, np.dtype) or dtype.hasobject \
            or not isinstance(shape, tuple) or not all(isinstance(n, int) and n >= 0 for n in shape) \
            or order not in ("C", "F") or math.prod(shape) * dtype.itemsize != len(buf):
        raise UnsafePickleError(f"refusing numpy _frombuffer of {type(buf).__name__} as {dtype!r} {str(shape)[:40]}")
    return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order).copy()


_ALLOWED: dict[tuple[str, str], Any] = {
    # chumpy's pickled state holds a set (_dirty_vars): rebuilt from values already read, no code run
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "frozenset"): frozenset,
    ("numpy.core.numeric", "_frombuffer"): _frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _frombuffer,
    ("copy_reg", "_reconstructor"): _safe_reconstructor,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
    ("numpy.core.multiarray", "scalar"): _scalar,
    ("numpy._core.multiarray", "scalar"): _scalar,
}
for _mod in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.csc_matrix"):
    _ALLOWED[(_mod, "csc_matrix")] = _CSC
for _mod in ("scipy.sparse.csr", "scipy.sparse._csr"):
    _ALLOWED[(_mod, "csr_matrix")] = _CSR


class SMPLUnpickler(pickle.Unpickler):
    """Admits numpy arrays, scipy CSC/CSR matrices and chumpy objects; refuses the rest."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (ChumpyStandIn,), {"qualname": f"{module}.{name}"})
        raise UnsafePickleError(
            f"refusing to load {module}.{name}: only numpy arrays, numbers, strings, lists, dicts, scipy "
            "sparse matrices and chumpy objects are read from a pickle")


def to_plain(value: Any, key: str, max_bytes: int = DENSE_FLOOR) -> Any:
    """Turn a stand-in into a numpy array; leave arrays, strings and numbers as they are."""
    if isinstance(value, _STANDINS):
        return value.to_array(key, max_bytes)
    return value


def _check_contents(data: Any) -> None:
    """Refuse what would blow up later: arrays of zero-size elements, nesting deeper than MAX_NESTING."""
    stack, seen = [(data, 0)], set()
    while stack:
        x, depth = stack.pop()
        if id(x) in seen:
            continue
        seen.add(id(x))
        if depth > MAX_NESTING:
            raise SmplPickleError(f"containers nested over {MAX_NESTING} levels deep")
        if isinstance(x, np.ndarray):
            if x.dtype.itemsize == 0 and x.size:
                raise SmplPickleError(f"an array of {x.size} zero-size elements ({x.dtype})")
            if x.dtype.hasobject:
                stack.extend((v, depth + 1) for v in x.flat)
        elif isinstance(x, dict):
            stack.extend((v, depth + 1) for v in (*x.keys(), *x.values()))
        elif isinstance(x, (list, tuple, set, frozenset)):
            stack.extend((v, depth + 1) for v in x)
        elif isinstance(x, _STANDINS):
            stack.append((x.state, depth + 1))


def _prescan(raw: bytes) -> None:
    """Read every opcode once (``pickletools`` reads no more than the file holds, where the C
    unpickler would allocate a stated length first) and refuse memo slots past the file's size:
    the unpickler's memo is an array, so ``LONG_BINPUT 2**31`` alone would allocate 16 GiB."""
    for op, arg, _ in pickletools.genops(raw):
        if op.name in ("PUT", "LONG_BINPUT") and isinstance(arg, int) and not 0 <= arg <= len(raw):
            raise SmplPickleError(f"memo slot {arg} in a {len(raw)}-byte pickle")


def load_smpl_pickle(path: str | Path, what: str = "SMPL") -> dict[str, Any]:
    """Read an SMPL ``.pkl`` into a dict of plain numpy arrays (and strings), safely.

    Before unpickling, every opcode is read once (:func:`_prescan`), so a length or memo slot the
    file states but cannot fill is refused instead of allocated; afterwards, what came out is checked.
    Errors are :class:`SmplPickleError` (:class:`UnsafePickleError` for a refused class) naming
    the file, and the key where there is one.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise SmplPickleError(f"{path}: cannot read ({e.strerror})") from None
    try:
        _prescan(raw)
        data = SMPLUnpickler(io.BytesIO(raw), encoding="latin1").load()
        _check_contents(data)
    except UnsafePickleError as e:
        raise UnsafePickleError(f"{path}: {e}") from None
    except SmplPickleError as e:
        raise SmplPickleError(f"{path}: not a readable {what} pickle ({e})") from None
    except Exception as e:  # truncated, not a pickle at all, bad state for a stand-in
        raise SmplPickleError(f"{path}: not a readable {what} pickle ({why(e)})") from None
    if not isinstance(data, dict):
        raise SmplPickleError(f"{path}: expected a dict of {'model' if what == 'SMPL' else what} arrays, "
                              f"got {type(data).__name__}")
    max_bytes = max(DENSE_FLOOR, 4 * len(raw))
    try:
        return {str(k): to_plain(v, str(k), max_bytes) for k, v in data.items()}
    except SmplPickleError as e:
        raise SmplPickleError(f"{path}: {e}") from None

"""A restricted unpickler for the official SMPL ``.pkl`` model files.

Those files (v1.0 / v1.1) were written by Python 2 and pickle chumpy ``Ch`` objects and
scipy sparse matrices. We load them without chumpy or scipy and without running arbitrary
pickled code: only the handful of classes these files use are admitted, each replaced by a
plain stand-in that keeps its state, and anything else (``os.system``, ``eval``, ...) is
refused with an error that names it.
"""
from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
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

    def to_array(self, key: str) -> np.ndarray:
        # A terminal Ch keeps its value in ``x``; derived ops (rarely pickled) have no value.
        for name in ("x", "a"):
            v = self.state.get(name)
            if isinstance(v, np.ndarray):
                return v
            if isinstance(v, ChumpyStandIn):
                return v.to_array(key)
        raise ValueError(f"{key}: chumpy object {self.qualname} holds no array value "
                         f"(state keys {sorted(self.state)})")


class SparseStandIn:
    """What a scipy CSC/CSR matrix becomes; ``to_array`` densifies it with numpy alone."""

    state: dict = {}
    fmt = "csc"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state = {}

    def __setstate__(self, state: Any) -> None:
        self.state = dict(state) if isinstance(state, dict) else {}

    def to_array(self, key: str) -> np.ndarray:
        s = self.state
        try:
            data, indices, indptr = (np.asarray(s[k]) for k in ("data", "indices", "indptr"))
        except KeyError as e:
            raise ValueError(f"{key}: sparse matrix without {e.args[0]!r}") from None
        shape = s.get("_shape", s.get("shape"))
        if shape is None or len(shape) != 2:
            raise ValueError(f"{key}: sparse matrix without a 2-D shape")
        rows, cols = int(shape[0]), int(shape[1])
        major = cols if self.fmt == "csc" else rows
        if len(indptr) != major + 1 or len(indices) != len(data):
            raise ValueError(f"{key}: inconsistent sparse matrix (indptr {len(indptr)}, shape {shape})")
        out = np.zeros((rows, cols), dtype=np.float64)
        counts = np.diff(indptr)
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


_reconstruct, _scalar = _numpy_reconstruct()


def _latin1_encode(text: str, encoding: str = "latin1") -> bytes:
    # Protocol-2 pickles written by Python 3 wrap array bytes as _codecs.encode(str, "latin1").
    if encoding.lower().replace("-", "") != "latin1" or not isinstance(text, str):
        raise UnsafePickleError(f"refusing _codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


_ALLOWED: dict[tuple[str, str], Any] = {
    ("copy_reg", "_reconstructor"): _safe_reconstructor,
    ("copyreg", "_reconstructor"): _safe_reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("_codecs", "encode"): _latin1_encode,
    ("numpy", "ndarray"): np.ndarray,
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
            f"refusing to load {module}.{name}: an SMPL model file holds only numpy arrays, "
            "scipy sparse matrices and chumpy objects")


def to_plain(value: Any, key: str) -> Any:
    """Turn a stand-in into a numpy array; leave arrays, strings and numbers as they are."""
    if isinstance(value, _STANDINS):
        return value.to_array(key)
    return value


def load_smpl_pickle(path: str | Path) -> dict[str, Any]:
    """Read an SMPL ``.pkl`` into a dict of plain numpy arrays (and strings), safely."""
    raw = Path(path).read_bytes()
    try:
        data = SMPLUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except UnsafePickleError as e:
        raise UnsafePickleError(f"{path}: {e}") from None
    except Exception as e:  # truncated or not a pickle at all
        raise ValueError(f"{path}: not a readable SMPL pickle ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a dict of model arrays, got {type(data).__name__}")
    return {str(k): to_plain(v, str(k)) for k, v in data.items()}

"""Small SMPL-format models and SMPL-layout pickles, built by the tests themselves."""
from __future__ import annotations

import pickle
import sys
import types

import numpy as np

from app.fuzz.seeds import tiny_body_arrays


def tiny_smpl_arrays(rng, V: int = 120, betas: int = 4, posedirs: bool = True) -> dict:
    """A random but valid SMPL-layout model: V vertices, 24 joints, SMPL's tree."""
    return tiny_body_arrays(rng, V=V, betas=betas, posedirs=posedirs)


def install_fake_chumpy():
    """Register importable chumpy-like classes so pickle can write references to them."""
    ch = types.ModuleType("chumpy.ch")
    pkg = types.ModuleType("chumpy")

    class Ch:  # what an SMPL file pickles: a terminal chumpy value with its array in ``x``
        def __init__(self, x):
            self.x = x

        def __reduce_ex__(self, proto):
            import copyreg
            # chumpy's own __getstate__ keeps _dirty_vars, a set: the official files carry it
            return copyreg._reconstructor, (Ch, object, None), {"x": self.x, "_cache": {}, "_dirty_vars": set()}

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch.Ch = Ch
    pkg.ch = ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, ch
    return Ch


def uninstall_fake_chumpy():
    sys.modules.pop("chumpy", None)
    sys.modules.pop("chumpy.ch", None)


def write_smpl_pickle(path, arrays: dict) -> None:
    """Write ``arrays`` the way SMPL v1.x does: chumpy for dense arrays, scipy CSC for J_regressor."""
    import scipy.sparse
    Ch = install_fake_chumpy()
    try:
        data = {}
        for k, v in arrays.items():
            if k == "J_regressor":
                data[k] = scipy.sparse.csc_matrix(v)
            elif k in ("v_template", "shapedirs", "posedirs", "weights"):
                data[k] = Ch(np.asarray(v))
            else:
                data[k] = v
        data["bs_style"] = "lbs"
        with open(path, "wb") as f:
            pickle.dump(data, f, protocol=2)
    finally:
        uninstall_fake_chumpy()

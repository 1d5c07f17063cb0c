"""Small SMPL-format models and SMPL-layout pickles, built by the tests themselves."""
from __future__ import annotations

import pickle
import sys
import types

import numpy as np

from runtime.skeleton import NUM_JOINTS, PARENTS


def tiny_smpl_arrays(rng, V: int = 120, betas: int = 4, posedirs: bool = True) -> dict:
    """A random but valid SMPL-layout model: V vertices, 24 joints, SMPL's tree."""
    v = rng.normal(scale=0.3, size=(V, 3))
    w = rng.uniform(size=(V, NUM_JOINTS)) ** 4
    w /= w.sum(1, keepdims=True)
    J = rng.uniform(size=(NUM_JOINTS, V))
    J /= J.sum(1, keepdims=True)
    out = dict(v_template=v, shapedirs=rng.normal(scale=0.01, size=(V, 3, betas)), J_regressor=J, weights=w,
               kintree_table=np.stack([np.array(PARENTS) % 4294967296, np.arange(NUM_JOINTS)]),
               f=rng.integers(0, V, size=(2 * V, 3)))
    if posedirs:
        out["posedirs"] = rng.normal(scale=0.01, size=(V, 3, 207))
    return out


def install_fake_chumpy():
    """Register importable chumpy-like classes so pickle can write references to them."""
    ch = types.ModuleType("chumpy.ch")
    pkg = types.ModuleType("chumpy")

    class Ch:  # what an SMPL file pickles: a terminal chumpy value with its array in ``x``
        def __init__(self, x):
            self.x = x

        def __reduce_ex__(self, proto):
            import copyreg
            return copyreg._reconstructor, (Ch, object, None), {"x": self.x, "_cache": {}}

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

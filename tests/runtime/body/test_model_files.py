"""Loading SMPL-format files: the restricted unpickler, the npz layout, and clear errors."""
import os
import pickle

import numpy as np
import pytest

from runtime.body import BodyModelError, body_model_from_arrays, load_body_model, pose_body, save_body_model
from runtime.body.smpl_pickle import UnsafePickleError, load_smpl_pickle
from tests.runtime.body.smpl_fixtures import tiny_smpl_arrays, write_smpl_pickle


def test_smpl_pickle_with_chumpy_and_sparse_loads(tmp_path, rng):
    a = tiny_smpl_arrays(rng)
    path = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    write_smpl_pickle(path, a)
    raw = path.read_bytes()
    assert b"chumpy.ch" in raw and b"csc_matrix" in raw  # the pickle really references them
    data = load_smpl_pickle(path)
    for k in ("v_template", "shapedirs", "posedirs", "weights", "J_regressor"):
        np.testing.assert_array_equal(data[k], a[k])
    m = load_body_model(path)
    assert m.has_posedirs and m.num_betas == 4


def test_smpl_pickle_states_hold_chumpys_set(tmp_path, rng):
    """chumpy pickles a Ch with its _dirty_vars set (Python 2 writes __builtin__.set): the
    official SMPL files were refused for it before."""
    path = tmp_path / "basicModel_f_lbs_10_207_0_v1.0.0.pkl"
    write_smpl_pickle(path, tiny_smpl_arrays(rng))
    assert b"__builtin__\nset" in path.read_bytes()
    assert load_body_model(path).has_posedirs


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_a_chumpy_free_pickle_at_any_protocol_loads(tmp_path, rng, protocol):
    """smplx's tools/clean_ch.py writes plain arrays with pickle.dump's default protocol, 5 from
    Python 3.14 on (numpy's arrays then go through numpy.core.numeric._frombuffer)."""
    a = tiny_smpl_arrays(rng)
    path = tmp_path / "clean.pkl"
    path.write_bytes(pickle.dumps({**a, "bs_style": "lbs"}, protocol=protocol))
    m = load_body_model(path)
    np.testing.assert_array_equal(m.v_template, a["v_template"])
    assert m.has_posedirs
    np.testing.assert_array_equal(m.posedirs.reshape(a["posedirs"].shape), a["posedirs"])


def test_a_pickle_calling_ndarray_itself_is_refused_before_allocating(tmp_path):
    """numpy.ndarray may be named (it is _reconstruct's subtype), never called: ndarray((2**36,))
    would allocate what the file says."""
    # protocol 2: GLOBAL numpy.ndarray, the long 2**36, a 1-tuple, REDUCE
    raw = b"\x80\x02cnumpy\nndarray\nq\x00\x8a\x05\x00\x00\x00\x00\x10\x85q\x01Rq\x02."
    path = tmp_path / "huge.pkl"
    path.write_bytes(raw)
    with pytest.raises(UnsafePickleError, match="refusing to call numpy.ndarray directly"):
        load_smpl_pickle(path)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def test_pickle_calling_os_system_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(UnsafePickleError, match=r"refusing to load (posix|os|nt)\.system"):
        load_body_model(path)


def test_pickle_with_builtins_eval_is_refused(tmp_path):
    path = tmp_path / "evil2.pkl"
    path.write_bytes(pickle.dumps({"x": _EvalEvil()}, protocol=2))
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        load_smpl_pickle(path)


class _EvalEvil:
    def __reduce__(self):
        return (eval, ("1+1",))


def test_npz_and_pkl_pose_identically(tmp_path, rng, default_body):
    """The default body and the same arrays as an SMPL pickle pose through one code path."""
    arrays = dict(v_template=default_body.v_template, shapedirs=default_body.shapedirs,
                  J_regressor=default_body.J_regressor, weights=default_body.weights,
                  kintree_table=np.stack([default_body.parents, np.arange(24)]), f=default_body.faces)
    pkl = tmp_path / "as_smpl.pkl"
    write_smpl_pickle(pkl, arrays)
    npz = tmp_path / "as_smplx.npz"
    save_body_model(default_body, npz)
    a, b, c = load_body_model(pkl), load_body_model(npz), default_body
    pose = rng.normal(scale=0.4, size=(4, 72))
    betas = rng.normal(size=(4, 10))
    va = pose_body(a, pose, betas).vertices
    np.testing.assert_allclose(va, pose_body(c, pose, betas).vertices, atol=1e-12)
    np.testing.assert_allclose(pose_body(b, pose, betas).vertices, va, atol=1e-5)  # npz is float32


def _arrays(rng):
    return tiny_smpl_arrays(rng)


@pytest.mark.parametrize("key", ["v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f"])
def test_missing_key_is_named(rng, key):
    a = _arrays(rng)
    del a[key]
    with pytest.raises(BodyModelError, match=f"{key}: missing"):
        body_model_from_arrays(a, source="m.npz")


@pytest.mark.parametrize("key,bad,msg", [
    ("v_template", lambda a: a["v_template"][:, :2], "v_template: expected shape"),
    ("shapedirs", lambda a: a["shapedirs"][:-1], "shapedirs: expected shape"),
    ("weights", lambda a: a["weights"][:, :23], "weights: expected shape"),
    ("f", lambda a: a["f"].astype(float), "f: expected integer"),
    ("posedirs", lambda a: a["posedirs"][:, :, :200], "posedirs: expected shape"),
])
def test_wrong_shape_is_named(rng, key, bad, msg):
    a = _arrays(rng)
    a[key] = bad(a)
    with pytest.raises(BodyModelError, match=msg):
        body_model_from_arrays(a, source="m.npz")


def test_nan_is_named(rng):
    a = _arrays(rng)
    a["shapedirs"][3, 1, 0] = np.nan
    with pytest.raises(BodyModelError, match="shapedirs: contains 1 NaN"):
        body_model_from_arrays(a, source="m.npz")


def test_23_joints_is_named(rng):
    a = _arrays(rng)
    a["J_regressor"] = a["J_regressor"][:23]
    with pytest.raises(BodyModelError, match="J_regressor: has 23 joints; an SMPL body has 24"):
        body_model_from_arrays(a, source="m.npz")
    a = _arrays(rng)
    a["kintree_table"] = a["kintree_table"][:, :23]
    with pytest.raises(BodyModelError, match="kintree_table"):
        body_model_from_arrays(a, source="m.npz")


@pytest.mark.parametrize("key,bad,msg", [
    ("kintree_table", lambda a: np.full((2, 24), "root"), "kintree_table: not numeric"),
    ("kintree_table", lambda a: a["kintree_table"] + 0.5, "kintree_table: expected integers"),
    ("f", lambda a: [[0, 1], [2]], "f: not an array"),
    ("meta_json", lambda a: "[1, 2]", "meta_json: is not a JSON object"),
    ("meta_json", lambda a: "[" * 100000, "meta_json: is not a JSON object"),
])
def test_mistyped_arrays_are_named(rng, key, bad, msg):
    a = _arrays(rng)
    a[key] = bad(a)
    with pytest.raises(BodyModelError, match=msg):
        body_model_from_arrays(a, source="m.npz")


def test_weights_not_summing_to_one(rng):
    a = _arrays(rng)
    a["weights"][5] *= 2
    with pytest.raises(BodyModelError, match="weights: 1 rows do not sum to 1"):
        body_model_from_arrays(a, source="m.npz")


def test_unreadable_files(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(BodyModelError, match="x.npz: not a readable"):
        load_body_model(tmp_path / "x.npz")
    (tmp_path / "t.pkl").write_bytes(pickle.dumps({"a": 1})[:-3])
    with pytest.raises(ValueError, match="t.pkl: not a readable SMPL pickle"):
        load_body_model(tmp_path / "t.pkl")
    with pytest.raises(BodyModelError, match="no such body model"):
        load_body_model(tmp_path / "missing.npz")


def test_pickled_lengths_the_file_does_not_hold_are_refused_before_allocating(tmp_path):
    import struct
    from runtime.body.smpl_pickle import SmplPickleError
    huge_bytes = b"\x80\x03B" + struct.pack("<I", 2 ** 31) + b"abc."  # BINBYTES of 2 GiB, 3 bytes there
    (tmp_path / "huge.pkl").write_bytes(huge_bytes)
    with pytest.raises(SmplPickleError, match="huge.pkl: not a readable SMPL pickle"):
        load_body_model(tmp_path / "huge.pkl")
    # numpy's _reconstruct asked for a 2**30-element shell instead of the (0,) numpy pickles use
    shell = (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nJ" + struct.pack("<i", 2 ** 30)
             + b"\x85U\x01b\x87R.")
    (tmp_path / "shell.pkl").write_bytes(shell)
    with pytest.raises(UnsafePickleError, match=r"shell.pkl: refusing numpy _reconstruct .* shape \(1073741824,\)"):
        load_smpl_pickle(tmp_path / "shell.pkl")


@pytest.mark.parametrize("damage,msg", [
    (lambda m: m.indices.__setitem__(0, 10 ** 6), "J_regressor: sparse matrix: indices outside"),
    (lambda m: setattr(m, "_shape", (10 ** 6, 10 ** 6)), "J_regressor: sparse matrix: shape .* densifies to over"),
    (lambda m: m.indptr.__setitem__(1, -5), "J_regressor: sparse matrix: indptr does not run"),
])
def test_a_damaged_sparse_regressor_is_named(tmp_path, rng, damage, msg):
    import scipy.sparse
    from runtime.body.smpl_pickle import SmplPickleError
    from tests.runtime.body.smpl_fixtures import install_fake_chumpy, uninstall_fake_chumpy
    a = _arrays(rng)
    m = scipy.sparse.csc_matrix(a["J_regressor"])
    damage(m)
    Ch = install_fake_chumpy()
    try:
        looped = Ch(None)
        looped.x = looped  # a chumpy chain that loops
        with open(tmp_path / "m.pkl", "wb") as f:
            pickle.dump({**a, "J_regressor": m}, f, protocol=2)
        with open(tmp_path / "loop.pkl", "wb") as f:
            pickle.dump({**a, "v_template": looped}, f, protocol=2)
    finally:
        uninstall_fake_chumpy()
    with pytest.raises(SmplPickleError, match=f"m.pkl: {msg}"):
        load_body_model(tmp_path / "m.pkl")
    with pytest.raises(SmplPickleError, match="loop.pkl: v_template: chumpy object .* holds no array value"):
        load_body_model(tmp_path / "loop.pkl")


def test_a_far_memo_slot_is_refused_before_the_unpickler_sizes_its_memo(tmp_path):
    """Found by the fuzz harness: LONG_BINPUT 2**31 - 1 made the C unpickler allocate its memo array."""
    import resource
    import subprocess
    import sys
    (tmp_path / "memo.pkl").write_bytes(b"\x80\x02}r\xff\xff\xff\x7f.")
    code = ("import sys; from runtime.body.smpl_pickle import load_smpl_pickle\n"
            "try:\n    load_smpl_pickle(sys.argv[1])\nexcept ValueError as e:\n    print(e)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "memo.pkl")], capture_output=True, text=True,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)))
    assert "memo.pkl: not a readable SMPL pickle (memo slot 2147483647 in a 9-byte pickle)" in r.stdout, \
        r.stdout + r.stderr

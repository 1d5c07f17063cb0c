"""The field's graph calls split across worker threads: the pieces cover each call exactly, and the
results are the single caller's, point for point, errors included."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.field import FieldConfig, SubjectField, split_points
from runtime.profile import ProfileError, load_profile


@settings(max_examples=300, deadline=None)
@given(n=st.integers(0, 200_000), chunk=st.integers(1, 20_000), workers=st.integers(1, 16),
       min_split=st.integers(1, 5000))
def test_pieces_cover_a_call_once_in_order_and_respect_the_chunk(n, chunk, workers, min_split):
    b = split_points(n, chunk, workers, min_split)
    if n == 0:
        assert b == []
        return
    assert [lo for lo, _ in b] == [0] + [hi for _, hi in b[:-1]]
    assert b[-1][1] == n
    assert all(0 < hi - lo <= chunk for lo, hi in b)
    # more pieces than the chunk needs only to share among workers, and then none below min_split
    if len(b) > -(-n // chunk):
        assert workers > 1 and all(hi - lo >= min_split for lo, hi in b[:-1])
    # equal pieces, the last one the remainder
    assert len({hi - lo for lo, hi in b[:-1]}) <= 1 and b[-1][1] - b[-1][0] <= b[0][1] - b[0][0]


def test_a_call_is_split_evenly_over_the_workers():
    assert split_points(25_000, 8192, 2, 512) == [(0, 6250), (6250, 12500), (12500, 18750), (18750, 25000)]
    assert split_points(3000, 8192, 2, 512) == [(0, 1500), (1500, 3000)]
    assert split_points(700, 8192, 2, 512) == [(0, 700)]  # two pieces of 350 are not worth a second thread
    assert split_points(3000, 8192, 1, 512) == [(0, 3000)]


@pytest.fixture(scope="module")
def frame(walk_seq):
    prof = load_profile("default")
    rng = np.random.default_rng(3)
    return prof, walk_seq.poses[60], walk_seq.trans[60], rng


def test_workers_give_the_single_callers_values(frame):
    prof, pose, trans, rng = frame
    one = SubjectField(prof, FieldConfig(workers=1, chunk=4096))
    two = SubjectField(prof, FieldConfig(workers=3, chunk=4096, min_split=100))
    assert two.workers == 3 and one.workers == 1
    for f in (one, two):
        f.set_frame(pose, trans)
    lo, hi = one.posed_bounds()
    pts = (lo + rng.random((9001, 3)) * (hi - lo)).astype(np.float32)
    s1, f1 = one.sdf_features(pts)
    s2, f2 = two.sdf_features(pts)
    np.testing.assert_allclose(s2, s1, atol=1e-6)
    np.testing.assert_allclose(f2, f1, atol=1e-6)
    np.testing.assert_allclose(two.head_normals(pts[:700], f1[:700]), one.head_normals(pts[:700], f1[:700]), atol=1e-6)
    assert one.queries == two.queries == 9001 + 700
    two.close()


def test_a_piece_that_fails_raises_in_the_caller(frame):
    prof, pose, trans, _ = frame
    f = SubjectField(prof, FieldConfig(workers=2, min_split=10))
    f.set_frame(pose, trans)
    real, calls = f.sessions["sdf"], []

    class Flaky:  # the second piece's run fails as onnxruntime's do
        def run(self, names, feeds):
            calls.append(len(feeds["points"]))
            if len(calls) == 2:
                raise RuntimeError("[ONNXRuntimeError] : 6 : RUNTIME_EXCEPTION : broken on purpose")
            return real.run(names, feeds)
    f.sessions["sdf"] = Flaky()
    with pytest.raises(ProfileError, match="graphs.sdf: fails to run.*broken on purpose"):
        f.sdf(np.zeros((100, 3), np.float32))
    assert sorted(calls) == [50, 50]
    f.close()


def test_blend_weights_from_outside_are_computed_once_per_call_for_all_workers(frame):
    """An ablation profile's weights_fn (a nearest-vertex search that may use every core itself)
    runs once in the caller, not once per worker's share."""
    prof, pose, trans, rng = frame
    one = SubjectField(prof, FieldConfig(workers=1))
    one.set_frame(pose, trans)
    lo, hi = one.posed_bounds()
    pts = (lo + rng.random((3000, 3)) * (hi - lo)).astype(np.float32)
    weights = one.sdf_features(pts)[1][:, :24]  # f_w's own weights stand in for the body's
    calls = []

    def weights_fn(p):
        calls.append(len(p))
        return weights[:len(p)]

    class Ablation:  # the bundled profile's graphs, with the head fed weights from outside
        def __getattr__(self, k):
            return getattr(prof, k)
        needs_point_weights = True
    f = SubjectField(Ablation(), FieldConfig(workers=2, min_split=100), weights_fn=weights_fn)
    f.set_frame(pose, trans)
    assert "point_weights" in f.profile.inputs["normal_head"]
    feats = np.concatenate([weights, np.zeros((len(pts), 3), np.float32)], axis=1)
    a = one.head_normals(pts, feats)
    b = f._run("normal_head", pts, {"normals": 3}, {"offsets": feats[:, 24:]})[0]
    np.testing.assert_allclose(b, a, atol=1e-6)
    assert calls == [3000]
    f.close()


@pytest.mark.parametrize("name", ["default", "contact"])
def test_a_subject_far_from_the_worlds_origin_gets_the_same_field(frame, name):
    """The graphs see positions relative to the posed pelvis: 90 km away (float32 steps of 8 mm
    there), the field and its nearest-body-vertex weights are those at the origin."""
    _, pose, trans, rng = frame
    prof = load_profile(name)
    near, far = SubjectField(prof, FieldConfig(workers=1)), SubjectField(prof, FieldConfig(workers=1))
    shift = np.array([9e4, 0.0, -9e4])
    near.set_frame(pose, trans)
    far.set_frame(pose, trans + shift)
    lo, hi = near.posed_bounds()
    pts = lo + rng.random((4000, 3)) * (hi - lo)  # float64, as the grid makes them
    np.testing.assert_allclose(far.sdf(pts + shift), near.sdf(pts), atol=2e-5)
    np.testing.assert_allclose(far.normals(pts[:500] + shift), near.normals(pts[:500]), atol=1e-4)
    if prof.takes_body_weights:
        np.testing.assert_array_equal(far.body_weights(pts + shift), near.body_weights(pts))
    near.close()
    far.close()


def test_a_single_subject_profile_refuses_other_body_shapes(frame):
    _, pose, trans, _ = frame
    prof = load_profile("default")
    assert not prof.takes_betas
    f = SubjectField(prof, FieldConfig(workers=1))
    f.set_frame(pose, trans, prof.betas)  # its own shape is fine
    with pytest.raises(ValueError, match="betas: .*single-subject profile"):
        f.set_frame(pose, trans, np.full(10, 3.0))  # once a silently reshaped skeleton: 56 faces at +10
    f.close()


def test_bad_worker_counts_are_refused():
    prof = load_profile("default")
    with pytest.raises(ValueError, match="workers"):
        SubjectField(prof, FieldConfig(workers=-1))


def test_a_missing_provider_is_refused_with_what_it_needs():
    import onnxruntime as ort

    from runtime.field import ProviderError
    prof = load_profile("default")
    with pytest.raises(ProviderError, match="NoSuchExecutionProvider is available"):
        SubjectField(prof, FieldConfig(providers=("NoSuchExecutionProvider",)))
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ProviderError, match="onnxruntime-gpu"):
            SubjectField(prof, FieldConfig(providers=("CUDAExecutionProvider",)))
    # a provider that is missing beside one that is there: the one that is there
    f = SubjectField(prof, FieldConfig(providers=("NoSuchExecutionProvider", "CPUExecutionProvider")))
    try:
        assert f.providers[0] == "CPUExecutionProvider"
    finally:
        f.close()


def test_close_stops_the_workers_and_a_later_call_starts_them_again(frame):
    import threading
    prof, pose, trans, _ = frame
    f = SubjectField(prof, FieldConfig(workers=2))
    f.set_frame(pose, trans)

    def workers():
        return {t for t in threading.enumerate() if t.name.startswith("ngif-field-worker")}
    before = workers()  # other tests' fields may have workers of their own

    def ours():
        return workers() - before
    a = f.sdf(np.zeros((4000, 3), np.float32))
    assert len(ours()) == 2
    f.close()
    assert ours() == set()
    np.testing.assert_array_equal(f.sdf(np.zeros((4000, 3), np.float32)), a)
    f.close()
    assert ours() == set()

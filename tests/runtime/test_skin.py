"""Profiles whose graphs take the nearest posed body vertex's weights (residual f_w, the nearest-body
ablation): the runtime poses the profile's body and finds them itself, as training did."""
import io
import zipfile
from dataclasses import replace

import numpy as np
import pytest
import torch

from runtime.body import pose_body
from runtime.field import SubjectField
from runtime.profile import ProfileError, load_profile
from training.model.config import MLPConfig, ModelConfig
from training.model.networks import Frames, NeuralGIF

SMALL = ModelConfig(weights_net=MLPConfig(width=32, depth=2), deform_net=MLPConfig(width=32, depth=2),
                    sdf_net=MLPConfig(width=32, depth=3, skips=(1,)), normal_net=MLPConfig(width=16, depth=2))
META = {"name": "t", "bounds": {"margin": 0.3, "bone_radii": [0.4] * 24}}


def _export(tmp_path, cfg, name, perturb=True):
    from training.export.profile import export_profile
    from runtime.body import load_body_model
    torch.manual_seed(0)
    model = NeuralGIF(cfg).eval()
    if perturb and model.f_w is not None:  # a residual f_w starts at zero; make it matter
        with torch.no_grad():
            model.f_w.out.weight.normal_(std=0.5)
    body = load_body_model()
    export_profile(model, tmp_path / name, body, None, {**META, "name": name})
    return model, load_profile(tmp_path / name)


@pytest.fixture(scope="module")
def residual(tmp_path_factory):
    return _export(tmp_path_factory.mktemp("skin"), replace(SMALL, skinning="residual"), "res.ngif")


def _brute_nearest_weights(default_body, pose, trans, pts):
    v = pose_body(default_body, pose, trans=trans).vertices[0]
    idx = np.argmin(((pts[:, None] - v[None]) ** 2).sum(-1), axis=1)
    return default_body.weights[idx]


def test_residual_f_w_starts_at_the_body_prior(default_body, rng):
    model = NeuralGIF(replace(SMALL, skinning="residual")).eval()
    pose = rng.normal(scale=0.3, size=72)
    pb = pose_body(default_body, pose, with_vertices=True)
    f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    frames = Frames(f(pb.transforms), f(pb.joints), f(pb.rest_joints), f(pose.reshape(1, 24, 3)))
    prior = f(default_body.weights[None, :500])
    with torch.no_grad():
        w = model.blend_weights(f(pb.vertices[:, :500]), frames, prior)
    floor = model.cfg.prior_floor
    np.testing.assert_allclose(w.numpy(), ((prior + floor) / (1 + 24 * floor)).numpy(), atol=1e-6)
    with pytest.raises(RuntimeError, match="pass prior"):
        model.blend_weights(f(pb.vertices[:, :5]), frames)


def test_the_profile_holds_the_body_and_the_runtime_finds_the_weights_training_used(residual, default_body, rng):
    """The field poses the profile's body itself: its weights are the nearest posed vertex's (brute
    force here), and its SDF is the torch model's with that prior."""
    model, prof = residual
    assert "body_weights" in prof.inputs["sdf"] and "body_weights" in prof.inputs["normal"]
    assert "body_weights" not in prof.inputs["normal_head"]
    assert prof.skin_vertices.shape == (default_body.num_vertices, 3) and prof.skin_shapedirs is None
    fld = SubjectField(prof)
    for k in range(2):
        pose, trans = rng.normal(scale=0.3, size=72), rng.normal(scale=0.3, size=3)
        fld.set_frame(pose, trans)
        # the body is posed relative to the frame's origin (the posed pelvis), as the graphs' inputs are
        np.testing.assert_allclose(fld._skin.vertices + fld.frame.origin, pose_body(default_body, pose, trans=trans).vertices[0],
                                   atol=1e-6)
        pts = fld.frame.joints[rng.integers(0, 24, 3000)] + rng.normal(scale=0.08, size=(3000, 3))
        prior = _brute_nearest_weights(default_body, pose, trans, pts.astype(np.float32).astype(np.float64))
        np.testing.assert_array_equal(fld.body_weights(pts), prior.astype(np.float32))
        s, feats = fld.sdf_features(pts)
        fr = fld.frame
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        frames = Frames(t(fr.transforms)[None], t(fr.joints)[None], t(fr.rest_joints)[None], t(fr.pose).reshape(1, 24, 3))
        with torch.no_grad():
            ref = model(t(pts)[None], frames, prior=t(prior)[None], bounded=True)
        np.testing.assert_allclose(s, ref["sdf"][0].numpy(), atol=2e-5)
        np.testing.assert_allclose(feats[:, :24], ref["weights"][0].numpy(), atol=2e-5)
        assert np.abs(feats[:, :24] - prior).max() > 0.05  # f_w moved away from the prior somewhere


def test_the_nearest_body_ablation_streams_from_its_own_body(tmp_path, default_body, rng):
    _, prof = _export(tmp_path, replace(SMALL, skinning="nearest_body", displacement=False), "near.ngif")
    assert prof.needs_point_weights and prof.has_skin
    fld = SubjectField(prof)  # no weights_fn needed any more
    pose = rng.normal(scale=0.3, size=72)
    fld.set_frame(pose)
    pts = fld.frame.joints[rng.integers(0, 24, 500)] + rng.normal(scale=0.05, size=(500, 3))
    _, feats = fld.sdf_features(pts)
    want = _brute_nearest_weights(default_body, pose, None, pts.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(feats[:, :24], want, atol=1e-6)


def _with_body(src, dst, change):
    from tests.training.test_evaluate import _rewrite
    with zipfile.ZipFile(src) as z:
        arrays = dict(np.load(io.BytesIO(z.read("body.npz"))))
    change(arrays)
    return _rewrite(src, dst, body=arrays)


@pytest.mark.parametrize("change, message", [
    (lambda a: [a.pop("skin_vertices"), a.pop("skin_weights")], "skin_vertices: missing .graphs.sdf takes body_weights"),
    (lambda a: a.pop("skin_weights"), "skin_vertices without skin_weights"),
    (lambda a: a.update(skin_weights=a["skin_weights"][:-1]), r"skin_weights: shape \(13717, 24\), expected \(13718, 24\)"),
    (lambda a: a.update(skin_weights=a["skin_weights"] * 2), "skin_weights: expected non-negative rows summing to 1"),
    (lambda a: a.update(skin_vertices=np.full_like(a["skin_vertices"], np.nan)), "skin_vertices: NaN/inf"),
    (lambda a: a.update(skin_shapedirs=np.zeros((5, 3, 10), np.float32)), r"skin_shapedirs: shape \(5, 3, 10\)"),
    # finite but far too large: 1e300 rest joints made the grid's cell counts overflow (a traceback),
    # 1e20 gave garbage frames and numpy's warnings
    (lambda a: a.update(rest_joints=np.full((24, 3), 1e300)),
     r"rest_joints: values up to 1e\+300, expected within \+-10 m"),
    (lambda a: a.update(rest_joints=a["rest_joints"] * 1e19), r"rest_joints: values up to .*e\+1\d, expected within"),
    (lambda a: a.update(betas=np.full_like(a["betas"], 1e300)), r"betas: values up to 1e\+300, expected within \+-10"),
    (lambda a: a.update(skin_vertices=a["skin_vertices"] * 100),
     r"skin_vertices: values up to .*, expected within \+-10"),
])
def test_a_profile_with_a_bad_body_is_refused_naming_the_array(residual, tmp_path, change, message):
    _, prof = residual
    with pytest.raises(ProfileError, match=message):
        load_profile(_with_body(prof.path, tmp_path / "bad.ngif", change))


def test_float64_vertices_that_overflow_float32_are_refused(residual, tmp_path):
    _, prof = residual
    bad = _with_body(prof.path, tmp_path / "big.ngif",
                     lambda a: a.update(skin_vertices=np.full(a["skin_vertices"].shape, 1e300)))
    with pytest.raises(ProfileError, match=r"skin_vertices: NaN/inf \(as float32\)"):
        load_profile(bad)
    with pytest.raises(ProfileError, match=r"skin_vertices: shape \(\), expected \(V, 3\)"):
        load_profile(_with_body(prof.path, tmp_path / "0d.ngif", lambda a: a.update(skin_vertices=np.float32(1.0))))


def test_reexport_refuses_a_body_other_than_the_one_the_profile_names(residual, tmp_path):
    """``ngif export`` writes the body into the profile again: it must be the body the run trained on."""
    from tests.training.test_evaluate import _rewrite
    from training.export.profile import ExportError, reexport_profile
    _, prof = residual
    other = _rewrite(prof.path, tmp_path / "smpl.ngif",
                     edit_json=lambda m: m["body"].update(source="SMPL_NEUTRAL.npz", vertices=6890, sha256="0" * 64))
    with pytest.raises(ExportError, match=r"trained on the body SMPL_NEUTRAL.npz \(6890 vertices\), not default"):
        reexport_profile(tmp_path / "no-run", other, tmp_path / "out.ngif")


def test_onnxruntimes_own_errors_are_named_as_the_graph_failing(residual):
    """onnxruntime raises classes of its own (not RuntimeError) when a call's inputs do not fit."""
    _, prof = residual
    fld = SubjectField(prof, weights_fn=lambda x: np.full((len(x), 48), 1 / 48, np.float32))
    fld.set_frame(np.zeros(72))
    with pytest.raises(ProfileError, match=r"graphs.sdf: fails to run .*body_weights"):
        fld.sdf(np.zeros((100, 3), np.float32))


@pytest.mark.parametrize("kind", ["pykdtree", "scipy"])
def test_every_tree_finds_the_exact_nearest_vertex(kind, default_body, rng):
    """Both k-d trees give the brute-force nearest posed vertex, on points near the body and far off it."""
    from runtime.skin import NearestVertex
    if kind == "pykdtree":
        pytest.importorskip("pykdtree")
    v = pose_body(default_body, rng.normal(scale=0.3, size=72)).vertices[0]
    pts = np.concatenate([v[rng.integers(0, len(v), 4000)] + rng.normal(scale=0.03, size=(4000, 3)),
                          rng.uniform(-3, 3, size=(500, 3)), [[1e200, 0, 0], [0, -1e200, 3]]])
    tree = NearestVertex(v, kind)
    assert tree.kind == kind
    got = np.concatenate([tree.query(pts[:2100], workers=2), tree.query(pts[2100:]), tree.query(pts[:0])])
    want = np.argmin(((pts[:-2, None] - v[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(got[:-2], want)
    assert got.dtype == np.int64 and set(got[-2:]) <= set(range(len(v)))  # past float64's squares: still a vertex
    with pytest.raises(ValueError, match=r"points: expected finite coordinates, got \[nan, 0.0, 0.0\] at row 1"):
        tree.query(np.array([[0.0, 0, 0], [np.nan, 0, 0]]))


def test_a_tree_is_refused_bad_vertices_or_an_unknown_kind(default_body):
    from runtime.field import FieldConfig
    from runtime.skin import NearestVertex
    with pytest.raises(ValueError, match="kind: expected one of auto, pykdtree, scipy, got 'octree'"):
        NearestVertex(np.zeros((3, 3)), "octree")
    with pytest.raises(ValueError, match="vertices: expected finite"):
        NearestVertex(np.array([[0.0, np.inf, 0]]))
    with pytest.raises(ValueError, match="vertices: expected finite"):
        NearestVertex(np.zeros((0, 3)))
    prof = load_profile("default")
    with pytest.raises(ValueError, match="tree: expected one of auto, pykdtree, scipy, got 'octree'"):
        SubjectField(prof, FieldConfig(tree="octree"))


@pytest.mark.parametrize("margin", [0.0, 0.03], ids=["radius", "radius+margin"])
def test_points_in_contact_keep_the_smaller_distance_of_their_two_skinnings(tmp_path, default_body, rng, margin):
    """``model.contact_radius``: the field skins a point whose nearest body vertex is on an arm, near a
    vertex off the arms, both ways (brute force here) and keeps the torch model's smaller distance,
    with that skinning's features; the normal path takes the same skinning. ``contact_margin``: also
    where the vertex off the arms is at most the margin farther than the nearest one."""
    from runtime.skin import arm_vertices
    model, prof = _export(tmp_path, replace(SMALL, skinning="residual", contact_radius=0.05, contact_margin=margin),
                          "contact.ngif")
    assert prof.contact_radius == 0.05 and prof.contact_margin == margin
    fld = SubjectField(prof)
    pose = rng.normal(scale=0.3, size=72)
    fld.set_frame(pose)
    v = pose_body(default_body, pose).vertices[0]
    pts = (v[rng.integers(0, len(v), 6000)] + rng.normal(scale=0.03, size=(6000, 3))).astype(np.float32)
    p64 = pts.astype(np.float64)
    arm = arm_vertices(default_body.weights)
    d = ((p64[:, None] - v[None]) ** 2).sum(-1)
    first = d.argmin(1)
    others = np.flatnonzero(~arm)
    second = others[d[:, others].argmin(1)]
    near = np.sqrt(d[np.arange(len(p64)), first])
    contact = arm[first] & (np.sqrt(d[np.arange(len(p64)), second]) < np.maximum(0.05, near + margin))
    assert 50 < contact.sum() < len(pts) / 2
    fr = fld.frame
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
    frames = Frames(t(fr.transforms)[None], t(fr.joints)[None], t(fr.rest_joints)[None], t(fr.pose).reshape(1, 24, 3))
    W = default_body.weights
    with torch.no_grad():
        a = model(t(pts)[None], frames, prior=t(W[first])[None], bounded=True, with_normals=True)
        b = model(t(pts)[None], frames, prior=t(W[second])[None], bounded=True, with_normals=True)
    took = contact & (b["sdf"][0] < a["sdf"][0]).numpy()
    assert took.sum() > 10
    q0 = fld.contact_queries
    s, feats = fld.sdf_features(pts)
    assert fld.contact_queries - q0 == contact.sum()
    np.testing.assert_allclose(s, np.where(took, b["sdf"][0], a["sdf"][0]), atol=2e-5)
    np.testing.assert_allclose(feats[:, :24], np.where(took[:, None], b["weights"][0], a["weights"][0]), atol=2e-5)
    n = fld.normals(pts)
    want = np.where(took[:, None], b["normals"][0], a["normals"][0])
    ok = np.abs(s) > 1e-4  # a near-tie between the two skinnings may go either way in float32
    np.testing.assert_allclose(n[ok], want[ok], atol=2e-4)


def test_a_bad_contact_radius_is_refused_naming_the_field(residual, tmp_path):
    from tests.training.test_evaluate import _rewrite
    _, prof = residual
    for field in ("contact_radius", "contact_margin"):
        for bad in (-0.1, float("nan"), "5cm", True):
            path = _rewrite(prof.path, tmp_path / "bad.ngif",
                            edit_json=lambda m: m.setdefault("model", {}).update({field: bad}))
            with pytest.raises(ProfileError, match=rf"model.{field}: expected metres in \[0, 0.5\]"):
                load_profile(path)
    from training.model.networks import NeuralGIF
    with pytest.raises(ValueError, match="model.contact_margin: needs model.contact_radius above 0"):
        NeuralGIF(replace(SMALL, skinning="residual", contact_margin=0.05))


def test_a_contact_margin_reaches_inside_the_chest_where_the_radius_ends(default_body, rng):
    """``contact_alternatives`` with ``margin``: the points whose nearest vertex is on an arm and whose
    nearest vertex off the arms lies within the radius, or at most ``margin`` farther than the nearest
    vertex, brute force over points in and around the body; the margin adds points beyond the radius
    inside the body (the bundled contact profile's seam, where the radius ends) and none far from
    every vertex that is much nearer an arm."""
    from runtime.skin import NearestVertex, contact_alternatives, contact_vertices
    from training.evaluate.metrics import inside
    pytest.importorskip("igl")
    v = pose_body(default_body, np.zeros(72)).vertices[0].astype(np.float64)  # the T-pose, arms out
    arm, others = contact_vertices(default_body.weights)
    lo, hi = v.min(0) - 0.3, v.max(0) + 0.3
    pts = lo + rng.random((20000, 3)) * (hi - lo)
    d = np.sqrt(((pts[:, None] - v[None]) ** 2).sum(-1))
    near = d.argmin(1)
    d_near = d[np.arange(len(pts)), near]
    d_off = d[:, others].min(1)
    tree = NearestVertex(v[others])
    r, m = 0.05, 0.03
    got0 = set(contact_alternatives(pts, near, arm, tree, others, r)[0])
    rows, alt = contact_alternatives(pts, near, arm, tree, others, r, margin=m, vertices=v)
    assert got0 == set(np.flatnonzero(arm[near] & (d_off <= r)))
    assert set(rows) == set(np.flatnonzero(arm[near] & (d_off <= np.maximum(r, d_near + m))))
    np.testing.assert_allclose(np.linalg.norm(v[alt] - pts[rows], axis=1), d_off[rows])  # the nearest off the arms
    added = np.array(sorted(set(rows) - got0))
    assert (d_off[added] > r).all() and inside(pts[added], v, np.asarray(default_body.faces)).sum() >= 1
    far = np.flatnonzero(arm[near] & (d_off > r) & (d_off - d_near > m))  # far out beside an arm
    assert len(far) > 100 and not set(far) & set(rows)  # still one skinning
    with pytest.raises(ValueError, match="margin: needs the posed body vertices"):
        contact_alternatives(pts, near, arm, tree, others, r, margin=m)


def test_the_bundled_contact_profile_counts_its_second_runs_per_frame(walk_seq):
    """``--profile contact``: a walk frame (hands beside the skirt) runs some points twice, and the
    frame's counters say how many; the residual profile runs none."""
    from runtime.surface import SurfaceConfig, SurfaceExtractor
    seen = {}
    for name in ("contact", "residual"):
        fld = SubjectField(load_profile(name))
        fld.set_frame(walk_seq.poses[100], walk_seq.trans[100])
        s = SurfaceExtractor(fld, SurfaceConfig(resolution=64)).extract()
        assert s.counters["contact_queries"] == fld.contact_queries
        seen[name] = (s.counters["contact_queries"], s.counters["queries"])
    assert 0 < seen["contact"][0] < 0.5 * seen["contact"][1] and seen["residual"][0] == 0


def test_the_frame_body_is_posed_as_skin_points_poses_it(rng):
    """FrameSkin poses the profile's body with float64 weights made once (twice as fast as float32
    beside float64 transforms): the vertices must be those of skin_points on the stored weights, to
    the bit, so every point finds the nearest vertex it found before."""
    from runtime.body.lbs import skin_points
    from runtime.field import frame_constants
    from runtime.skin import FrameSkin
    prof = load_profile("contact")
    assert prof.skin_weights64.dtype == np.float64 and np.array_equal(prof.skin_weights64, prof.skin_weights)
    assert prof.skin_weights64 is prof.skin_weights64  # made once
    T = frame_constants(prof, rng.normal(scale=0.3, size=72)).transforms
    want = skin_points(prof.skin_rest_vertices(None).astype(np.float64)[None], prof.skin_weights,
                       np.asarray(T, np.float64)[None], blas=False)[0]
    assert np.array_equal(FrameSkin(prof, T).vertices, want)


def test_a_graph_that_gives_nan_distances_is_refused_not_meshed_empty(residual, tmp_path):
    """A profile whose SDF graph gives NaN made an empty mesh every frame: a blank video and exit 0,
    and ``ngif eval`` wrote Infinity into its JSON."""
    import onnx
    from onnx import helper, numpy_helper
    _, prof = residual
    model = onnx.load_from_string(prof.graphs["sdf"])
    g = model.graph
    out = next(o for o in g.output if o.name == "sdf")
    g.initializer.append(numpy_helper.from_array(np.array(np.nan, np.float32), "nan_k"))
    for node in g.node:  # the node that made the output now makes a value multiplied by NaN
        node.output[:] = ["sdf_raw" if o == "sdf" else o for o in node.output]
    g.node.append(helper.make_node("Mul", ["sdf_raw", "nan_k"], [out.name]))
    with zipfile.ZipFile(prof.path) as z:
        name = next(n for n in z.namelist() if n.endswith(".onnx") and "sdf" in n and "normal" not in n)
    bad = tmp_path / "nan.ngif"
    with zipfile.ZipFile(prof.path) as z:
        items = {n: z.read(n) for n in z.namelist()}
    items[name] = model.SerializeToString()
    with zipfile.ZipFile(bad, "w") as z:
        for n, b in items.items():
            z.writestr(n, b)
    fld = SubjectField(load_profile(bad))
    fld.set_frame(np.zeros(72))
    with pytest.raises(ProfileError, match=r"graphs.sdf: gave NaN/inf signed distances at 100 of 100 points"):
        fld.sdf(np.zeros((100, 3), np.float32))
    fld.close()


def test_a_graph_that_loops_is_refused_when_the_profile_loads(residual, tmp_path):
    """A Loop of 10^12 iterations in a profile's SDF graph hung ``ngif record`` past SIGTERM: no
    exported graph loops or branches, so the profile is refused when it loads, naming the graph."""
    import onnx
    from onnx import TensorProto, helper

    from runtime.profile import onnx_operators
    _, prof = residual
    model = onnx.load_from_string(prof.graphs["sdf"])
    body = helper.make_graph([helper.make_node("Identity", ["cond"], ["cond_out"])], "body",
                             [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                              helper.make_tensor_value_info("cond", TensorProto.BOOL, [])],
                             [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, [])])
    model.graph.initializer.extend([helper.make_tensor("trips", TensorProto.INT64, [], [10 ** 12]),
                                    helper.make_tensor("yes", TensorProto.BOOL, [], [True])])
    model.graph.node.append(helper.make_node("Loop", ["trips", "yes"], [], body=body))
    blob = model.SerializeToString()
    assert "Loop" in onnx_operators(blob)[0] and onnx_operators(prof.graphs["sdf"]) == (
        {n.op_type for n in onnx.load_from_string(prof.graphs["sdf"]).graph.node}, False)
    with zipfile.ZipFile(prof.path) as z:
        items = {n: z.read(n) for n in z.namelist()}
    name = next(n for n in items if n.endswith(".onnx") and "sdf" in n and "normal" not in n)
    items[name] = blob
    with zipfile.ZipFile(tmp_path / "loop.ngif", "w") as z:
        for n, b in items.items():
            z.writestr(n, b)
    with pytest.raises(ProfileError, match=r"loop.ngif: graphs.sdf: uses Loop, which a profile may not"):
        load_profile(tmp_path / "loop.ngif")

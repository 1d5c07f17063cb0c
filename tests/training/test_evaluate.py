"""``ngif eval`` on a profile with a known answer, and profile validation."""
import json
import zipfile

import numpy as np
import pytest
import torch
from torch import nn

from app.cli import main
from runtime.profile import ProfileError, load_profile, write_profile

R_TRUTH, R_PRED = 0.30, 0.295


class Sphere(nn.Module):
    """A stand-in "model" with a known field: a sphere of radius ``r`` about the pelvis joint."""

    def __init__(self, r: float) -> None:
        super().__init__()
        self.r = r

    def forward(self, points, frames, point_weights=None, with_sdf=True, with_normals=False, bounded=False):
        d = points - frames.joints[:, None, 0]
        n = torch.sqrt((d * d).sum(-1) + 1e-12)
        return {"sdf": n - self.r, "normals": d / n[..., None]}


def sphere_profile(path, default_body, margin=0.45, training_poses=()):
    from training.export.profile import body_arrays, export_graph
    arrays = body_arrays(default_body, None)
    graphs, specs = {}, {}
    for g, out in (("sdf", {"sdf": ["N"]}), ("normal", {"normals": ["N", 3]})):
        blob, spec, worst = export_graph(Sphere(R_PRED), g, arrays["rest_joints"], check_points=512)
        graphs[g], specs[g] = blob, {"inputs": spec, "outputs": out}
    return write_profile(path, {"name": "sphere", "bounds": {"margin": margin}, "graphs": specs,
                                "training_poses": list(training_poses)}, graphs, arrays)


def sphere_dataset(root, default_body, poses):
    import trimesh
    from runtime.body import pose_body
    from training.data.meshio import save_mesh
    (root / "scans").mkdir(parents=True)
    (root / "gt").mkdir()
    for k, pose in enumerate(poses):
        trans = np.array([0.1 * k, 0.0, 0.0])
        c = pose_body(default_body, pose, trans=trans, with_vertices=False).joints[0, 0]
        s = trimesh.creation.icosphere(subdivisions=5, radius=R_TRUTH)
        # The scan (with a body-sized extent, so the scale check passes) is not what is compared.
        body = pose_body(default_body, pose, trans=trans).vertices[0]
        save_mesh(root / "scans" / f"{k:06d}.ply", body, default_body.faces)
        save_mesh(root / "gt" / f"{k:06d}.ply", s.vertices + c, s.faces)
        np.savez(root / "scans" / f"{k:06d}.npz", pose=pose, trans=trans, betas=np.zeros(10), sequence=np.str_("s"),
                 frame=np.int64(k))


def test_eval_of_a_sphere_gives_the_known_figures(tmp_path, default_body, rng, capsys):
    prof = sphere_profile(tmp_path / "sphere.ngif", default_body)
    poses = rng.normal(scale=0.2, size=(2, 72))
    sphere_dataset(tmp_path / "data", default_body, poses)
    out = tmp_path / "report.json"
    assert main(["eval", "--profile", str(prof), "--data", str(tmp_path / "data"), "--resolution", "160",
                 "--samples", "40000", "--json", "--out", str(out), "--preview", str(tmp_path / "p.png"),
                 "--mesh-dir", str(tmp_path / "meshes")]) == 0
    res = json.loads(out.read_text())
    m = res["mean"]
    gap_mm = 1000 * (R_TRUTH - R_PRED)
    assert m["p2s_mm"] == pytest.approx(gap_mm, abs=0.4) and m["s2p_mm"] == pytest.approx(gap_mm, abs=0.4)
    assert m["chamfer_mm"] == pytest.approx(gap_mm, abs=0.4)
    assert m["fscore"] == pytest.approx(1.0)  # every point within 1 cm
    vol_ratio = (R_PRED / R_TRUTH) ** 3
    assert m["iou"] == pytest.approx(vol_ratio, abs=0.01)
    assert m["normal_error_deg"] < 1.0
    assert res["frames"] == 2 and len(list((tmp_path / "meshes").glob("*.ply"))) == 2
    assert (tmp_path / "p.png").stat().st_size > 1000


def test_eval_mesh_dir_refuses_an_earlier_runs_meshes_without_force(tmp_path, default_body, rng, capsys):
    prof = sphere_profile(tmp_path / "sphere.ngif", default_body)
    sphere_dataset(tmp_path / "data", default_body, rng.normal(scale=0.2, size=(2, 72)))
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    # what no evaluation wrote stays, however it is named: a user's scan, ngif record's frames
    mine = [meshes / "notes.ply", meshes / "my_scan_000042.ply", meshes / "frame_000000.ply"]
    for p in mine:
        p.write_text("not an evaluation's")
    base = ["eval", "--profile", str(prof), "--data", str(tmp_path / "data"), "--resolution", "48", "--samples", "2000",
            "--mesh-dir", str(meshes), "--json"]
    assert main(base) == 0  # nothing of an evaluation's there
    capsys.readouterr()
    assert sorted(json.loads((meshes / "ngif-eval-meshes.json").read_text())["meshes"]) == ["s_000000.ply", "s_000001.ply"]
    (meshes / "s_000001.ply").rename(meshes / "s_000099.ply")  # as if an earlier run had a frame this one lacks
    index = json.loads((meshes / "ngif-eval-meshes.json").read_text())
    index["meshes"] = ["s_000000.ply", "s_000099.ply"]
    (meshes / "ngif-eval-meshes.json").write_text(json.dumps(index))
    assert main(base) == 2
    assert "already holds 2 meshes of an earlier evaluation (--force to replace them)" in capsys.readouterr().err
    assert (meshes / "s_000099.ply").exists()
    assert main(base + ["--force"]) == 0
    capsys.readouterr()
    assert not (meshes / "s_000099.ply").exists() and all(p.exists() for p in mine)
    assert sorted(p.name for p in meshes.glob("s_*.ply")) == ["s_000000.ply", "s_000001.ply"]
    # an earlier report or preview is not replaced without --force either, and nothing is evaluated
    for flag, name in (("--out", "report.json"), ("--preview", "p.png")):
        earlier = tmp_path / name
        earlier.write_text("an earlier evaluation's")
        assert main(base[:-3] + [flag, str(earlier)]) == 2
        assert f"{flag} {earlier} exists (--force to overwrite, or {flag} elsewhere)" in capsys.readouterr().err
        assert earlier.read_text() == "an earlier evaluation's"
    assert main(base[:-3] + ["--out", str(tmp_path / "report.json"), "--force"]) == 0
    assert json.loads((tmp_path / "report.json").read_text())["frames"] == 2


def test_eval_refuses_frames_the_profile_trained_on(tmp_path, default_body, rng, capsys):
    from training.export.profile import pose_identity
    poses = rng.normal(scale=0.2, size=(1, 72))
    prof = sphere_profile(tmp_path / "s.ngif", default_body, training_poses=[pose_identity(poses[0])])
    sphere_dataset(tmp_path / "data", default_body, poses)
    assert main(["eval", "--profile", str(prof), "--data", str(tmp_path / "data"), "--resolution", "64"]) == 2
    err = capsys.readouterr().err
    assert "no frames to evaluate (1 skipped: the profile trained on their poses)" in err


def _rewrite(src, dst, edit_json=None, drop=None, body=None):
    with zipfile.ZipFile(src) as z:
        items = {n: z.read(n) for n in z.namelist()}
    if edit_json:
        meta = json.loads(items["profile.json"])
        edit_json(meta)
        items["profile.json"] = json.dumps(meta).encode()
    if drop:
        items.pop(drop)
    if body is not None:
        import io
        buf = io.BytesIO()
        np.savez(buf, **body)
        items["body.npz"] = buf.getvalue()
    with zipfile.ZipFile(dst, "w") as z:
        for n, b in items.items():
            z.writestr(n, b)
    return dst


@pytest.fixture(scope="module")
def good_profile(tmp_path_factory, default_body):
    return sphere_profile(tmp_path_factory.mktemp("prof") / "good.ngif", default_body)


def test_a_good_profile_loads(good_profile):
    p = load_profile(good_profile)
    assert p.margin == 0.45 and p.rest_joints.shape == (24, 3) and set(p.graphs) == {"sdf", "normal"}


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(version=99), "version: 99 is newer"),
    (lambda m: m.update(format="zip"), "format: expected 'ngif-profile'"),
    (lambda m: m["graphs"]["sdf"]["inputs"].pop("points"), "graphs.sdf.inputs.points: missing"),
    (lambda m: m["graphs"]["sdf"]["inputs"].update(angles=[3]), "graphs.sdf.inputs.angles: unknown input"),
    (lambda m: m["graphs"]["normal"]["inputs"].update(joints=[23, 3]), "graphs.normal.inputs.joints: shape [23, 3]"),
    (lambda m: m["graphs"]["sdf"].update(outputs={"distance": ["N"]}), "graphs.sdf.outputs"),
    (lambda m: m["bounds"].update(margin=-1), "bounds.margin"),
    (lambda m: m["graphs"]["sdf"]["inputs"].update(betas=["B"]), "graphs.sdf: the ONNX graph takes"),
])
def test_a_bad_profile_is_refused_naming_the_field(good_profile, tmp_path, edit, message):
    bad = _rewrite(good_profile, tmp_path / "bad.ngif", edit_json=edit)
    with pytest.raises(ProfileError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_profile(bad)


def test_a_version_1_profile_without_a_normal_head_loads_and_runs(good_profile):
    """The sphere profile has the two graphs of version 1 and no normal head: the runtime gives it the
    exact normal path."""
    from runtime.field import SubjectField
    from runtime.surface import SurfaceConfig, frame_surface
    p = load_profile(_rewrite(good_profile, good_profile.with_name("v1.ngif"), edit_json=lambda m: m.update(version=1)))
    assert p.meta["version"] == 1 and not p.has_normal_head
    fld = SubjectField(p)
    fld.set_frame(np.zeros(72))
    mesh, _ = frame_surface(fld, SurfaceConfig(resolution=48))
    d = mesh.vertices - fld.frame.joints[0]
    np.testing.assert_allclose(mesh.normals, d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-5)
    with pytest.raises(ProfileError, match="has no normal head"):
        fld.sdf_features(mesh.vertices[:3])


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["graphs"]["sdf"]["outputs"].pop("weights"), "graphs.sdf.outputs: expected"),
    (lambda m: [m["graphs"]["sdf"]["outputs"].pop(k) for k in ("weights", "offsets")],
     "graphs.normal_head: needs the sdf graph's outputs"),
    (lambda m: m["graphs"]["normal_head"]["inputs"].pop("offsets"), "graphs.normal_head.inputs: missing offsets"),
    (lambda m: m["graphs"]["normal_head"].update(file="head.onnx"), "graphs.normal_head.file: 'head.onnx' is not"),
])
def test_a_bad_normal_head_is_refused_naming_the_field(tmp_path, edit, message):
    from runtime.profile import resolve_profile_path
    bad = _rewrite(resolve_profile_path("default"), tmp_path / "bad.ngif", edit_json=edit)
    with pytest.raises(ProfileError, match=message):
        load_profile(bad)


@pytest.mark.parametrize("edit, message", [
    (lambda m: m["bounds"].update(margin=True), r"bounds.margin: expected metres in \(0, 2\), got True"),
    (lambda m: m.update(version=True), "version: expected an integer, got True"),
    (lambda m: m["bounds"].update(bone_radii="abc"), "bounds.bone_radii: expected 24 radii"),
    (lambda m: m["bounds"].update(bone_radii=[0.1] * 5), "bounds.bone_radii: expected 24 radii"),
    (lambda m: m.update(body="x"), "body: expected an object"),
])
def test_a_profile_header_of_the_wrong_kinds_is_refused(tmp_path, edit, message):
    """JSON true passed as a 1 m margin (the evaluation's figures moved with it) and as version 1;
    bone radii and a body reference of the wrong kind crashed ``ngif export --like``."""
    from runtime.profile import resolve_profile_path
    bad = _rewrite(resolve_profile_path("default"), tmp_path / "bad.ngif", edit_json=edit)
    with pytest.raises(ProfileError, match=message):
        load_profile(bad)


def test_damaged_profiles_are_refused(good_profile, tmp_path):
    raw = good_profile.read_bytes()
    (tmp_path / "cut.ngif").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ProfileError, match="cut.ngif: not a profile"):
        load_profile(tmp_path / "cut.ngif")
    with pytest.raises(ProfileError, match="body.npz: missing"):
        load_profile(_rewrite(good_profile, tmp_path / "nobody.ngif", drop="body.npz"))
    with pytest.raises(ProfileError, match=r"body.npz: rest_joints: shape \(23, 3\)"):
        load_profile(_rewrite(good_profile, tmp_path / "b.ngif", body={
            "rest_joints": np.zeros((23, 3)), "parents": np.zeros(24), "betas": np.zeros(10),
            "joint_template": np.zeros((24, 3)), "joint_shapedirs": np.zeros((24, 3, 10))}))
    with pytest.raises(ProfileError, match="no such profile"):
        load_profile(tmp_path / "absent.ngif")


def _icosphere(r, centre=(0.0, 0.0, 0.0), sub=4):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.faces)


def test_point2surface_is_split_by_the_truths_distance_from_the_body():
    """A "body" sphere; the truth is a layer 5 mm over it (within 1 cm of the body) and a ball far from
    it (past 2.5 cm); the prediction is 3 mm off on the layer and exact on the ball."""
    from training.evaluate.metrics import MetricsConfig, body_band_keys, frame_metrics
    body = _icosphere(0.30)
    near_v, near_f = _icosphere(0.305)
    far_v, far_f = _icosphere(0.20, centre=(1.0, 0.0, 0.0))
    truth = np.concatenate([near_v, far_v]), np.concatenate([near_f, far_f + len(near_v)])
    pred_near, _ = _icosphere(0.308)
    pred = np.concatenate([pred_near, far_v]), truth[1]
    cfg = MetricsConfig(surface_samples=20000, iou_samples=2000, normal_samples=0)
    m = frame_metrics(*truth, *pred, lambda p: np.linalg.norm(p, axis=1) - 0.308, cfg, body=body)
    assert [k for _, _, k in body_band_keys(cfg.body_bands)] == ["0_10mm", "10_25mm", "25mm_up"]
    assert m["p2s_body_0_10mm_mm"] == pytest.approx(3.0, abs=0.3)
    assert m["p2s_body_25mm_up_mm"] < 0.05  # the same mesh
    assert "p2s_body_10_25mm_mm" not in m  # no truth there
    share = (0.305 ** 2) / (0.305 ** 2 + 0.20 ** 2)  # by area
    assert m["share_body_0_10mm"] == pytest.approx(share, abs=0.02)
    assert m["share_body_25mm_up"] == pytest.approx(1 - share, abs=0.02)
    assert "p2s_body_0_10mm_mm" not in frame_metrics(*truth, *pred, lambda p: p[:, 0], cfg)  # no body, no split
    with pytest.raises(ValueError, match="body_bands"):
        body_band_keys((0.02, 0.01))


def test_eval_refuses_bad_body_bands(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", "--data", str(tmp_path), "--body-bands", "25,10"])
    assert e.value.code == 2 and "--body-bands" in capsys.readouterr().err


def test_a_ground_truth_far_from_its_body_is_refused(tmp_path, default_body, rng, capsys):
    """A gt/ mesh 100 km from where its scan's parameters put the body (one triangle there scored
    IoU 1.0 and F-score 0): refused before the evaluation, naming the file."""
    from training.data.meshio import load_mesh, save_mesh
    prof = sphere_profile(tmp_path / "sphere.ngif", default_body)
    sphere_dataset(tmp_path / "data", default_body, rng.normal(scale=0.2, size=(2, 72)))
    v, f = load_mesh(tmp_path / "data" / "gt" / "000001.ply")
    save_mesh(tmp_path / "data" / "gt" / "000001.ply", v + [1e5, 0.0, 0.0], f)
    assert main(["eval", "--profile", str(prof), "--data", str(tmp_path / "data"), "--resolution", "48",
                 "--samples", "2000", "--json"]) == 2
    assert "gt/000001.ply: the ground truth's centre is 1e+05 m from its SMPL body's" in capsys.readouterr().err

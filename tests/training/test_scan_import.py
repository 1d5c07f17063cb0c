"""Importing real scan datasets: alignment with the SMPL body, parameter shapes, mesh files as tools
write them, winding, dataset names in the cache, frame numbers."""
import json
import struct
import warnings

import numpy as np
import pytest

from runtime.body import pose_body
from training.data.meshio import MeshFileError, load_mesh, save_mesh
from training.data.scans import DatasetError, ScanScaleError, check_scan_alignment, open_dataset, read_scan_folder

# a unit cube: its quads outward, and as triangles
CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
CUBE_Q = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]])
CUBE_T = np.concatenate([CUBE_Q[:, [0, 1, 2]], CUBE_Q[:, [0, 2, 3]]])


def _volume(v, f):
    t = v[f]
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])).sum() / 6)


def _scan(root, name, body, pose, trans=(0.0, 0.0, 0.0), vertices=None, **params):
    """A body-shaped scan ``name``.ply with its parameters (``trans`` and ``betas`` unless given None)."""
    v = pose_body(body, pose, trans=np.asarray(trans or np.zeros(3))).vertices[0] if vertices is None else vertices
    save_mesh(root / f"{name}.ply", v, body.faces)
    p = {"pose": pose, "trans": None if trans is None else np.asarray(trans), "betas": np.zeros(10), **params}
    np.savez(root / f"{name}.npz", **{k: x for k, x in p.items() if x is not None})
    return v


@pytest.fixture
def posed(default_body, rng):
    pose = rng.normal(scale=0.25, size=72)
    pose[:3] = 0.0
    return pose, pose_body(default_body, pose).vertices[0]


# -- 1. the scan must cover its body ---------------------------------------------------------------

def _turn(v, R):
    c = v.mean(0)
    return (v - c) @ np.asarray(R, float).T + c


@pytest.mark.parametrize("mistake, message", [
    (lambda v: v + [0.2, 0, 0], "sits 0.2. m from where its parameters put the body"),
    (lambda v: v + [0, 0.45, 0], "sits 0.4. m from where its parameters put the body"),
    (lambda v: _turn(v, [[1, 0, 0], [0, 0, -1], [0, 1, 0]]), "looks Z-up"),
    (lambda v: v @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).T, "looks Z-up"),
    (lambda v: _turn(v, np.diag([1, -1, -1])), "looks upside down"),
    (lambda v: _turn(v, np.diag([-1, 1, -1])), "facing backwards"),
])
def test_a_misplaced_or_turned_scan_is_refused_saying_how(tmp_path, default_body, posed, mistake, message):
    pose, v = posed
    f = default_body.faces
    rec = read_scan_folder(_dataset(tmp_path, default_body, pose))[0]
    assert check_scan_alignment(rec, v, default_body, f) == pytest.approx(1, abs=1e-3)
    with pytest.raises(ScanScaleError, match=rf"s.ply: only \d+% of its SMPL body lies inside .*{message}.*--scale"):
        check_scan_alignment(rec, mistake(v), default_body, f)


def _dataset(root, body, pose):
    _scan(root, "s", body, pose)
    return root


def test_a_scan_whose_arms_are_posed_otherwise_is_refused_by_its_arm(tmp_path, default_body):
    """An A-pose scan fitted in a T-pose: 86 % of the whole body covered passed; an arm 31 %."""
    from runtime.skeleton import JOINT_INDEX
    t_pose = np.zeros(72)
    a_pose = t_pose.copy()
    a_pose[3 * JOINT_INDEX["left_shoulder"] + 2] = -np.deg2rad(45)
    a_pose[3 * JOINT_INDEX["right_shoulder"] + 2] = np.deg2rad(45)
    v = pose_body(default_body, a_pose).vertices[0]
    rec = read_scan_folder(_dataset(tmp_path, default_body, t_pose))[0]
    with pytest.raises(ScanScaleError, match=r"s.ply: only \d+% of its SMPL body's (left|right) arm lies inside"):
        check_scan_alignment(rec, v, default_body, default_body.faces)
    (tmp_path / "a").mkdir()
    a_fit = read_scan_folder(_dataset(tmp_path / "a", default_body, a_pose))[0]
    check_scan_alignment(a_fit, v, default_body, default_body.faces)  # fitted as it stands: fine


def test_loose_clothing_covers_its_body(tmp_path, default_body, posed):
    """Clothes 8 cm off the body everywhere (the legs in a skirt): the body is inside, far from the surface."""
    from runtime.mesh import vertex_normals
    pose, v = posed
    rec = read_scan_folder(_dataset(tmp_path, default_body, pose))[0]
    loose = v + 0.08 * vertex_normals(v, default_body.faces)
    check_scan_alignment(rec, loose, default_body, default_body.faces)


def test_a_fit_with_a_scale_of_its_own_is_refused(tmp_path, default_body, posed):
    """THuman's fits scale their SMPL body, and the scan is the scaled body's size: the key was not read,
    and a scan 1.12 times its body trained without a word (the coverage test asks only that the body lie
    inside the scan or near it). A scale of 1 is no scale."""
    pose, _ = posed
    for k, refused in ((1.12, True), (1.0, False)):
        (tmp_path / str(k)).mkdir()
        for name in ("s_3", "s_7"):
            _scan(tmp_path / str(k), name, default_body, pose, scale=np.array([k]))
        if refused:
            with pytest.raises(DatasetError, match=r"s_3.npz: scale 1.12: the fit scales its SMPL body \(THuman's"):
                read_scan_folder(tmp_path / str(k))
        else:  # and the frames are still the names' (the check's variable took the frame's place once: 1.0 each)
            assert [r.frame for r in read_scan_folder(tmp_path / str(k))] == [3, 7]


def test_fits_of_another_gender_than_the_smpl_model_are_said(tmp_path, default_body, smpl_body, posed):
    """A gender in the parameters (CAPE's and ClothSeq's fits are gendered SMPL) was never read: a female
    fit's betas on SMPL's male model pose another shape, centimetres off. Said where the model's file name
    tells its gender; the default body (no SMPL model) and a matching gender say nothing."""
    import warnings
    from dataclasses import replace
    from training.data.scans import DatasetWarning, body_gender
    pose, _ = posed
    for k, g in enumerate((np.str_("female"), np.bytes_(b"f"))):
        _scan(tmp_path, f"s{k}", default_body, pose, gender=g)
    male = replace(smpl_body, source="models/SMPL_MALE.pkl")
    assert body_gender(default_body) is None
    for source, gender in (("basicModel_f_lbs_10_207_0_v1.0.0.pkl", "female"), ("smplh/male/model.npz", "male"),
                           ("/home/kamalesh/smpl/SMPL_NEUTRAL.pkl", "neutral"),  # a folder further up says nothing
                           ("/data/female_scans/SMPL_MALE.pkl", "male"), ("C:\\smpl\\SMPL_FEMALE.pkl", "female")):
        assert body_gender(replace(smpl_body, source=source)) == gender, source
    with pytest.warns(DatasetWarning, match=r"2 of its 2 scans' SMPL fits are female \(s0.ply, ...\), the body "
                                            r"models/SMPL_MALE.pkl is SMPL's male model"):
        recs = open_dataset(tmp_path, male)
    assert [r.gender for r in recs] == ["female", "female"]
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        open_dataset(tmp_path, replace(smpl_body, source="SMPL_FEMALE.pkl"))
        open_dataset(tmp_path, default_body)
    # ClothSeq's registrations say it once for the take
    cs = tmp_path / "cs"
    (cs / "scans").mkdir(parents=True)
    (cs / "scans" / "000001.obj").write_bytes(b"")  # (not read: the parameters are)
    np.savez(cs / "smpl_registrations.npz", thetas=pose[None], trans=np.zeros((1, 3)), gender=np.str_("female"))
    with pytest.warns(DatasetWarning, match=r"1 of its 1 scans' SMPL fits are female"):
        assert open_dataset(cs, male)[0].gender == "female"


def test_a_z_up_dataset_is_refused_by_the_cache_before_training(tmp_path, default_body, posed):
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    pose, v = posed
    (tmp_path / "d").mkdir()
    _scan(tmp_path / "d", "000", default_body, pose, vertices=v @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).T)
    with pytest.raises(ScanScaleError, match="000.ply: .*looks Z-up"):
        build_cache(open_dataset(tmp_path / "d"), tmp_path / "c", SamplingConfig(surface=300, per_sigma=300),
                    workers=1, progress=False)


def test_missing_trans_warns_once_and_the_refusal_says_so(tmp_path, default_body, posed):
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    from training.data.scans import DatasetWarning
    pose, v = posed
    for k in range(3):
        _scan(tmp_path, f"{k}", default_body, pose, trans=None)
    recs = open_dataset(tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        build_cache(recs, tmp_path / "c", SamplingConfig(surface=200, per_sigma=200, uniform=200), workers=1,
                    progress=False)
    said = [str(w.message) for w in caught if issubclass(w.category, DatasetWarning)]
    assert len(said) == 1 and "3 of 3 scans' SMPL parameters have no trans (taken as zero)" in said[0]
    with pytest.raises(ScanScaleError, match="only .* its parameters have no trans"):
        check_scan_alignment(recs[0], v + [0.3, 0, 0], default_body, default_body.faces)


def test_a_scale_of_zero_or_below_is_refused(tmp_path, default_body, posed, capsys):
    from app.cli import main
    _dataset(tmp_path, default_body, posed[0])
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(DatasetError, match="scale .*: expected a positive number"):
            open_dataset(tmp_path, scale=bad)
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "p.ngif"), "--scale", "-1"])
    assert "argument --scale: expected a number above 0" in capsys.readouterr().err


# -- 2. datasets of the same name ------------------------------------------------------------------

def test_two_folders_of_one_name_get_their_own_cache_and_sequences(tmp_path, default_body, rng):
    from training.train.run import cache_root, open_datasets
    roots = []
    for top in ("s1", "s2"):
        (tmp_path / top / "subj").mkdir(parents=True)
        _scan(tmp_path / top / "subj", "000000", default_body, rng.normal(scale=0.1, size=72),
              sequence=np.str_("walk"), frame=0)
        roots.append(tmp_path / top / "subj")
    a, b = open_datasets(roots, default_body)
    assert a.sequences != b.sequences and a.sequences[0].startswith("subj-") and a.sequences[0].endswith("/walk")
    assert cache_root(a.root, tmp_path / "C", a.name) != cache_root(b.root, tmp_path / "C", b.name)
    # one folder, or folders of other names: the cache keeps its old place
    (one,) = open_datasets(roots[:1], default_body)
    assert cache_root(one.root, tmp_path / "C", one.name) == tmp_path / "C" / "subj" and one.sequences == ["walk"]
    with pytest.raises(DatasetError, match="given twice"):
        open_datasets([roots[0], roots[0]], default_body)


# -- 3. pose arrays of other shapes ----------------------------------------------------------------

def _pose_of(tmp_path, **params):
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    np.savez(tmp_path / "m.npz", trans=np.zeros(3), betas=np.zeros(10), **params)
    return read_scan_folder(tmp_path)[0].pose


def test_pose_arrays_of_every_shape_tools_write(tmp_path, rng):
    from runtime.body.rotations import axis_angle_to_matrix
    pose = rng.normal(scale=0.3, size=72)
    for kw in ({"pose": pose}, {"poses": pose[None]}, {"pose": pose.reshape(24, 3)}, {"thetas": pose.reshape(1, 24, 3)},
               {"poses": axis_angle_to_matrix(pose.reshape(24, 3))},
               {"global_orient": pose[:3], "body_pose": pose[3:]},
               {"global_orient": axis_angle_to_matrix(pose[:3]), "body_pose": axis_angle_to_matrix(pose[3:].reshape(23, 3))}):
        np.testing.assert_allclose(_pose_of(tmp_path, **kw), pose, atol=1e-9, err_msg=str(list(kw)))
    smplx = np.concatenate([pose[:66], np.zeros(6)])  # SMPL-X's 21 body joints: SMPL's hands are zero
    np.testing.assert_allclose(_pose_of(tmp_path, global_orient=pose[:3], body_pose=pose[3:66]), smplx)
    np.testing.assert_allclose(_pose_of(tmp_path, poses=np.concatenate([pose[:66], np.ones(99)])), smplx)


@pytest.mark.parametrize("params, message", [
    ({"poses": np.zeros((5, 72))}, r"poses: shape \(5, 72\) holds 5 poses"),
    ({"pose": np.zeros(69)}, r"pose: shape \(69,\): expected 72 .*body_pose without global_orient"),
    ({"pose": np.zeros(100)}, r"pose: shape \(100,\): expected 72"),
    ({"pose": np.full((24, 3, 3), 0.5)}, r"pose: shape \(24, 3, 3\): expected \(J, 3, 3\) rotation matrices"),
    ({"global_orient": np.zeros(3), "body_pose": np.zeros(60)}, r"body_pose: shape \(60,\): expected 69"),
    ({"global_orient": np.array([0, 0, 90.0]), "body_pose": np.zeros(69)}, r"global_orient: joint 0 \(pelvis\) turns 90.0"),
    # in degrees: the body posed in a tangle, then refused as "check its units: --scale"
    ({"pose": np.r_[np.zeros(48), 0, 0, -60, np.zeros(21)]}, r"pose: joint 16 \(left_shoulder\) turns 60.0 radians \(3438 degrees\): "
                                                              r"SMPL's pose is axis-angle in radians; is it in degrees"),
])
def test_other_pose_shapes_are_refused_naming_the_field_and_shape(tmp_path, params, message):
    with pytest.raises(DatasetError, match=r"m.npz: " + message):
        _pose_of(tmp_path, **params)


# -- 4. winding ------------------------------------------------------------------------------------

def _sphere():
    import trimesh
    s = trimesh.creation.icosphere(4, 0.5)
    return np.asarray(s.vertices, float), np.asarray(s.faces)


def test_normal_targets_point_out_whichever_way_the_faces_wind(default_body):
    from training.data.sampling import SamplingConfig, sample_scan
    v, f = _sphere()
    cfg = SamplingConfig(surface=1000, per_sigma=1000, uniform=500)
    for faces in (f, f[:, ::-1]):
        out = sample_scan(v, faces, np.zeros(72), None, np.zeros(3), default_body, cfg)
        p = out["near0_points"]
        assert np.mean(np.sum(out["near0_normals"] * p / np.linalg.norm(p, axis=1)[:, None], 1)) > 0.99
        assert np.mean(np.sum(out["surface_normals"] * out["surface_points"] / 0.5, 1)) > 0.99
        assert np.mean((out["near1_sdf"] < 0) == (np.linalg.norm(out["near1_points"], axis=1) < 0.5)) > 0.97


def test_faces_wound_both_ways_are_refused_naming_the_file(tmp_path, default_body):
    from training.data.cache import _work
    from training.data.sampling import SamplingConfig, SurfaceError, sample_scan
    v, f = _sphere()
    alternate = f.copy()
    alternate[::2] = alternate[::2, ::-1]
    half = f.copy()
    half[v[f].mean(1)[:, 0] > 0] = half[v[f].mean(1)[:, 0] > 0][:, ::-1]
    cfg = SamplingConfig(surface=500, per_sigma=1000, uniform=500)
    for vv, ff in ((v, alternate), (v, half)):
        with pytest.raises(SurfaceError, match="faces wind both ways"):
            sample_scan(vv, ff, np.zeros(72), None, np.zeros(3), default_body, cfg)
    # double-sided, each face also reversed (on its own vertices, or on the same ones): the winding
    # number is 0 everywhere, which read as wound inward (normals turned, every sign "outside")
    for vv, ff in ((np.concatenate([v, v]), np.concatenate([f, f[:, ::-1] + len(v)])),
                   (v, np.concatenate([f, f[:, ::-1]]))):
        with pytest.raises(SurfaceError, match="nothing is inside it: 0% .*double-sided|duplicated back faces"):
            sample_scan(vv, ff, np.zeros(72), None, np.zeros(3), default_body, cfg)
    # A double-sided scan whose vertex normals cancel to zero (a tight-clothed one did) and whose
    # winding number is 0 everywhere: every sample outside, none on a face's front; it read as wound
    # inward throughout (normals turned, 45 % of the signs wrong)
    from training.data.sampling import check_winding
    rng = np.random.default_rng(0)
    p = rng.normal(size=(2000, 3))
    c = p * 0.99
    with pytest.raises(SurfaceError, match="nothing is inside it: 0%"):
        check_winding(p, np.full(2000, 0.01), c, np.zeros((2000, 3)), np.full((2000, 3), 1 / 3))
    u = p / np.linalg.norm(p, axis=1, keepdims=True)  # a closed sphere wound inward: half the samples in
    out = np.arange(2000) % 2 == 0
    assert check_winding(np.where(out[:, None], 1.01, 0.99) * u, np.where(out, 0.01, -0.01), u, -u,
                         np.full((2000, 3), 1 / 3))
    # through the cache: one line naming the file (a scan double-sided, each face also reversed)
    pose = np.zeros(72)
    bv = pose_body(default_body, pose).vertices[0]
    save_mesh(tmp_path / "h.ply", bv, np.concatenate([default_body.faces, default_body.faces[:, ::-1]]))
    np.savez(tmp_path / "h.npz", pose=pose, trans=np.zeros(3), betas=np.zeros(10))
    (rec,) = open_dataset(tmp_path)
    with pytest.raises(MeshFileError, match="h.ply: nothing is inside it"):
        _work((rec, cfg, None, "k", tmp_path / "out.npz", 0))
    assert not (tmp_path / "out.npz").exists()


def _sampled_good_and_bad(tmp_path, vertices, good, bad, cfg):
    """The sample caches (and build_cache's results) of a scan at rest wound right (``good`` faces) and
    wound both ways (``bad``), the second warned of as re-wound. Both are sampled with one seed (each
    scan's own comes from its key, its file's hash among it, which their faces make differ), so
    their samples compare."""
    from unittest import mock
    from training.data.cache import build_cache
    from training.data.scans import DatasetWarning
    caches, results = {}, {}
    rewound = r"s.ply: its faces wound both ways: [\d.]+% of them re-wound"
    for name, faces in (("good", good), ("bad", bad)):
        save_mesh(tmp_path / name / "s.ply", vertices, faces)
        np.savez(tmp_path / name / "s.npz", pose=np.zeros(72), trans=np.zeros(3), betas=np.zeros(10))
        recs = open_dataset(tmp_path / name)
        with mock.patch("training.data.cache.sample_seed", lambda key: 0):
            if name == "bad":
                with pytest.warns(DatasetWarning, match=rewound):
                    res = build_cache(recs, tmp_path / name / "cache", cfg, workers=1, progress=False)
                # a later run reads the samples from the cache and says it again (it was said only once)
                with pytest.warns(DatasetWarning, match=rewound):
                    again = build_cache(recs, tmp_path / name / "cache", cfg, workers=1, progress=False)
                assert again["up_to_date"] == 1 and again["computed"] == 0 and again["rewound"] == 1
            else:
                res = build_cache(recs, tmp_path / name / "cache", cfg, workers=1, progress=False)
        caches[name], results[name] = np.load(res["files"][0]), res
    return caches, results


def test_a_scan_with_a_patch_of_faces_flipped_is_rewound_and_sampled_as_the_whole_one(tmp_path, default_body):
    """A body-shaped scan with half its faces wound inward (a patch flipped in an edit) was refused
    ("its faces wind both ways"): its faces are wound as their neighbours, outward, with a warning,
    and its samples are those of the scan wound right."""
    from training.data.sampling import SamplingConfig
    cfg = SamplingConfig(surface=500, per_sigma=1000, uniform=500)
    bv = pose_body(default_body, np.zeros(72)).vertices[0]
    good, bad = default_body.faces.copy(), default_body.faces.copy()
    left = bv[bad].mean(1)[:, 0] > 0
    bad[left] = bad[left][:, ::-1]
    caches, results = _sampled_good_and_bad(tmp_path, bv, good, bad, cfg)
    for name, res in results.items():
        assert res["computed"] == 1 and res["rewound"] == (name == "bad")
    for k in ("surface_points", "surface_normals", "near0_sdf", "near1_sdf", "uniform_sdf", "near0_normals"):
        np.testing.assert_allclose(caches["bad"][k], caches["good"][k], atol=1e-5, err_msg=k)


# -- 5-10. mesh files as tools write them -----------------------------------------------------------

def _ply_ascii(faces, vertices=CUBE_V):
    head = ["ply", "format ascii 1.0", f"element vertex {len(vertices)}", "property float x", "property float y",
            "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join(map(repr, map(float, p))) for p in vertices] + [" ".join(map(str, [len(q), *q])) for q in faces]
    return ("\n".join(head + rows) + "\n").encode()


def _ply_binary(faces, vertices=CUBE_V, comment=b""):
    head = (b"ply\nformat binary_little_endian 1.0\n" + comment + f"element vertex {len(vertices)}\n".encode()
            + b"property float x\nproperty float y\nproperty float z\n" + f"element face {len(faces)}\n".encode()
            + b"property list uchar int vertex_indices\nend_header\n")
    data = b"".join(struct.pack("<3f", *p) for p in vertices)
    data += b"".join(struct.pack(f"<B{len(q)}i", len(q), *map(int, q)) for q in faces)
    return head + data


def test_a_truncated_ascii_ply_is_refused(tmp_path):
    import trimesh
    s = trimesh.creation.icosphere(3, 0.5)
    raw = _ply_ascii(s.faces, s.vertices)
    for cut in (0.8, 0.99):
        (tmp_path / "cut.ply").write_bytes(raw[:int(len(raw) * cut)])
        with pytest.raises(MeshFileError, match=r"cut.ply: the header promises .*1280 face .* truncated"):
            load_mesh(tmp_path / "cut.ply")
    (tmp_path / "whole.ply").write_bytes(raw.rstrip(b"\n"))  # the last line without its newline is whole
    assert load_mesh(tmp_path / "whole.ply")[1].shape == (1280, 3)


def test_binary_plys_trimesh_refuses_are_read(tmp_path):
    mixed = list(CUBE_Q[:3]) + list(CUBE_T[3:6]) + list(CUBE_T[9:12])  # 3 quads and 6 triangles
    cases = {"mixed.ply": _ply_binary(mixed), "trailing.ply": _ply_binary(CUBE_T) + b"\n",
             "latin1.ply": _ply_binary(CUBE_T, comment="comment Scann\xe9 par Jos\xe9\n".encode("latin-1"))}
    for name, raw in cases.items():
        (tmp_path / name).write_bytes(raw)
        v, f = load_mesh(tmp_path / name)
        assert len(f) == 12 and _volume(v, f) == pytest.approx(1.0), name
    (tmp_path / "short.ply").write_bytes(_ply_binary(mixed)[:-10])
    with pytest.raises(MeshFileError, match="short.ply: face: element 8 of 9 runs past the file's end"):
        load_mesh(tmp_path / "short.ply")


def test_text_meshes_with_a_bom_or_tabs(tmp_path):
    obj = "".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_V) + "".join(
        "f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_Q)
    (tmp_path / "bom.obj").write_bytes(b"\xef\xbb\xbf" + obj.encode())
    (tmp_path / "tabs.obj").write_text(obj.replace(" ", "\t"))
    (tmp_path / "bom.ply").write_bytes(b"\xef\xbb\xbf" + _ply_ascii(CUBE_T))
    for name in ("bom.obj", "tabs.obj", "bom.ply"):
        v, f = load_mesh(tmp_path / name)
        assert len(v) == 8 and len(f) == 12 and _volume(v, f) == pytest.approx(1.0), name


def test_unreferenced_vertices_are_dropped(tmp_path):
    """Left by deleting faces (a turntable) without removing their vertices: they would widen the
    sampling box and the scale check, and a NaN among them would refuse the mesh."""
    stray = np.array([[9.0, 9.0, 9.0], [np.nan, 0.0, 0.0]])
    (tmp_path / "m.ply").write_bytes(_ply_ascii(CUBE_T + 1, np.concatenate([stray[:1], CUBE_V, stray[1:]])))
    (tmp_path / "m.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in np.concatenate([CUBE_V, stray]))
                                    + "".join("f " + " ".join(str(i + 1) for i in q) + "\n" for q in CUBE_T))
    for name in ("m.ply", "m.obj"):
        v, f = load_mesh(tmp_path / name)
        assert np.array_equal(v, CUBE_V) and np.array_equal(f, CUBE_T), name
    save_mesh(tmp_path / "ok.ply", CUBE_V, CUBE_T)  # a mesh without any: the same arrays as ever
    v, f = load_mesh(tmp_path / "ok.ply")
    assert np.array_equal(v, CUBE_V.astype(np.float32)) and np.array_equal(f, CUBE_T)


def test_a_mesh_of_zero_area_is_refused_naming_the_file(tmp_path, default_body):
    from training.data.sampling import SurfaceError, face_probabilities
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\nf 1 3 2\n")
    with pytest.raises(MeshFileError, match="flat.obj: all 2 triangles have zero area"):
        load_mesh(tmp_path / "flat.obj")
    with pytest.raises(SurfaceError, match="zero area"):
        face_probabilities(CUBE_V, np.array([[0, 1, 1]]))


# -- 11, 12. folders ---------------------------------------------------------------------------------

def test_a_folders_frames_follow_the_numbers_in_the_names(tmp_path, default_body, rng):
    for name in ("take_8", "take_9", "take_10"):
        _scan(tmp_path, name, default_body, rng.normal(scale=0.1, size=72))
    recs = open_dataset(tmp_path)
    assert [(r.scan.stem, r.frame) for r in recs] == [("take_8", 8), ("take_9", 9), ("take_10", 10)]


def test_one_scan_in_two_formats_is_refused(tmp_path, default_body, rng):
    _scan(tmp_path, "a", default_body, rng.normal(scale=0.1, size=72))
    (tmp_path / "a.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(DatasetError, match="a.obj and a.ply are two scans with the same parameters"):
        open_dataset(tmp_path)


# -- eval and bench take the dataset options train takes -------------------------------------------

def test_eval_reads_and_checks_the_data_as_train_does(tmp_path, default_body, rng, capsys):
    from app.cli import main
    from tests.training.test_evaluate import sphere_profile
    prof = sphere_profile(tmp_path / "s.ngif", default_body)
    pose = rng.normal(scale=0.2, size=72)
    (tmp_path / "mm").mkdir()
    v = pose_body(default_body, pose).vertices[0]
    _scan(tmp_path / "mm", "s", default_body, pose, vertices=1000 * v)
    args = ["eval", "--profile", str(prof), "--data", str(tmp_path / "mm"), "--resolution", "32", "--samples", "2000",
            "--body-bands", "none", "--json"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "s.ply: the scan is " in err and "looks like millimetres" in err
    assert main(args + ["--scale", "0.001"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 1


def test_bench_sampling_takes_the_dataset_options(tmp_path, default_body, rng, capsys):
    from app.cli import main
    pose = rng.normal(scale=0.2, size=72)
    _scan(tmp_path, "s", default_body, pose, vertices=1000 * pose_body(default_body, pose).vertices[0])
    args = ["bench", "sampling", str(tmp_path), "--points", "200", "--workers", "1", "--json"]
    assert main(args) == 2 and "looks like millimetres" in capsys.readouterr().err
    assert main(args + ["--scale", "0.001", "--body", str(default_body.source)]) == 0


def test_one_sequence_trains_with_a_warning_that_nothing_is_held_out(tmp_path, default_body, rng, monkeypatch):
    import training.train.run as run
    from training.data.scans import DatasetWarning
    from training.train.config import TrainConfig
    for k in range(2):
        _scan(tmp_path, f"{k}", default_body, rng.normal(scale=0.1, size=72))

    def stop(*a, **k):
        raise RuntimeError("stop here")
    monkeypatch.setattr(run, "cache_sets", stop)
    with pytest.warns(DatasetWarning, match="all 2 scans are in one sequence .*nothing is held out.*--data"), \
            pytest.raises(RuntimeError, match="stop here"):
        run.train_profile([tmp_path], tmp_path / "p.ngif", TrainConfig(device="cpu"), progress=False)


def test_a_small_flipped_patch_and_an_open_part_wound_inward_are_mended(tmp_path, default_body):
    """A quarter of the faces around the head flipped agreed with the samples' signs for 98 % (the
    winding number is wrong there too): no error, and 2.7 % of the near-surface signs wrong. Faces
    running along a shared edge the same way now tell, whatever the share. A separate open part (a
    hat above the head, open at its rim) wound inward was turned by fix_inversion only if closed:
    each part now faces where the winding number says outside is."""
    import trimesh
    from training.data.sampling import SamplingConfig, winding_consistent
    cfg = SamplingConfig(surface=500, per_sigma=2000, uniform=500)
    bv = pose_body(default_body, np.zeros(72)).vertices[0]
    top = bv[:, 1].max()
    hat = trimesh.creation.icosphere(subdivisions=3, radius=0.12)
    keep = hat.vertices[hat.faces].mean(1)[:, 1] > 0.02  # a dome, open at its rim
    hv = hat.vertices + [0, top + 0.15, 0]
    hf = hat.faces[keep] + len(bv)
    good = np.concatenate([default_body.faces, hf])
    head = np.flatnonzero(bv[default_body.faces].mean(1)[:, 1] > top - 0.08)
    bad = good.copy()
    bad[head] = bad[head][:, ::-1]  # the head's faces
    bad[len(default_body.faces):] = bad[len(default_body.faces):][:, ::-1]  # and the hat, inward
    assert winding_consistent(good) and not winding_consistent(bad)
    caches, _ = _sampled_good_and_bad(tmp_path, np.concatenate([bv, hv]), good, bad, cfg)
    for k in ("near0_sdf", "near1_sdf", "uniform_sdf"):
        assert np.mean(np.sign(caches["bad"][k]) == np.sign(caches["good"][k])) > 0.999, k
    np.testing.assert_allclose(caches["bad"]["near0_normals"], caches["good"]["near0_normals"], atol=1e-4)

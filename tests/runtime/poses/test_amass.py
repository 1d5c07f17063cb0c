"""AMASS files in each published layout, written here, read back exactly."""
import numpy as np
import pytest

from runtime.body import pose_body, shape_body
from runtime.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from runtime.poses import PoseSourceError, open_motion
from runtime.poses.amass import Z_UP_TO_Y_UP, load_amass, save_amass


def _expected_y_up(body_pose66, trans, body, betas):
    """What the reader must give: Z-up world turned to Y-up about the pelvis, hands zero."""
    J0 = shape_body(body, betas)[1][0, 0]
    R = Z_UP_TO_Y_UP
    root = matrix_to_axis_angle(R @ axis_angle_to_matrix(body_pose66[:, :3]))
    pose = np.zeros((len(trans), 72))
    pose[:, :66] = body_pose66
    pose[:, :3] = root
    return pose, (trans + J0) @ R.T - J0


@pytest.fixture
def motion(rng):
    N = 25
    return dict(N=N, body=rng.normal(scale=0.3, size=(N, 66)), fingers=rng.normal(size=(N, 90)),
                trans=rng.normal(size=(N, 3)), betas=rng.normal(size=16))


def test_smplh_layout(tmp_path, motion, smpl_body):
    m = motion
    poses = np.concatenate([m["body"], m["fingers"]], axis=1)  # (N, 156)
    path = tmp_path / "smplh.npz"
    np.savez(path, poses=poses, trans=m["trans"], betas=m["betas"], gender=np.bytes_(b"female"),
             mocap_framerate=np.array(120.0), dmpls=np.zeros((m["N"], 8)))
    smplh = smpl_body
    seq = load_amass(path, body=smplh)
    pose, trans = _expected_y_up(m["body"], m["trans"], smplh, m["betas"])
    np.testing.assert_allclose(seq.poses, pose, atol=1e-10)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-10)
    assert np.all(seq.poses[:, 66:] == 0)  # SMPL's hands zero, never finger joints
    assert seq.meta["layout"] == "smplh" and seq.meta["gender"] == "female" and seq.fps == 120.0
    np.testing.assert_array_equal(seq.betas, m["betas"])
    # written out again (ngif motion convert), the gender goes with the betas it belongs to
    save_amass(seq, tmp_path / "again.npz", body=smplh)
    again = load_amass(tmp_path / "again.npz", body=smplh)
    assert again.meta["gender"] == "female"
    np.testing.assert_array_equal(again.betas, m["betas"])


def test_smplh_betas_are_not_applied_to_a_body_whose_shape_space_is_its_own(tmp_path, motion, default_body):
    """AMASS's betas are SMPL+H's: on the default body (its shape directions a PCA of MakeHuman's
    phenotypes) betas[0] = +2 stood the played body 22 cm below the floor and -2 24 cm above it (the
    turn to Y up pivoted about that shape's pelvis), and a profile that takes betas drew a 2.1 m
    person. Not applied, said, and written back as they came by ngif motion convert."""
    from runtime.poses.frame import PoseSourceWarning
    m = motion
    N = m["N"]
    poses = np.concatenate([m["body"], m["fingers"]], axis=1)
    lowest = {}
    for b0 in (-2.0, 0.0, 2.0):
        betas = np.zeros(16)
        betas[0] = b0
        path = tmp_path / f"b{b0}.npz"
        np.savez(path, poses=poses, trans=m["trans"], betas=betas, mocap_framerate=np.array(60.0),
                 gender=np.str_("male"), dmpls=np.zeros((N, 8)))
        if b0:
            with pytest.warns(PoseSourceWarning, match="its betas are SMPL\\+H's shape space, which the default body"):
                seq = load_amass(path, body=default_body)
        else:
            seq = load_amass(path, body=default_body)
        assert seq.betas is None
        np.testing.assert_array_equal(seq.meta["betas_smplh"], betas)
        lowest[b0] = pose_body(default_body, seq.poses[:1], trans=seq.trans[:1]).vertices[0, :, 1].min()
        if b0 == 2.0:
            save_amass(seq, tmp_path / "out.npz", body=default_body)
            out = np.load(tmp_path / "out.npz")
            np.testing.assert_array_equal(out["betas"], betas)  # the source's shape, for AMASS's tools
            assert int(out["num_betas"]) == 16 and "betas_body" not in out
            np.testing.assert_allclose(out["trans"], m["trans"], atol=1e-10)
    # the same pose and trans stand the drawn body in the same place whatever the file's shape
    assert lowest[-2.0] == pytest.approx(lowest[0.0], abs=1e-9) and lowest[2.0] == pytest.approx(lowest[0.0], abs=1e-9)


def test_the_default_bodys_own_betas_go_apart_from_amass_betas(tmp_path, walk_seq, default_body, smpl_body):
    """A motion with the default body's own shape (a recorded stream's) is written with the mean
    shape in AMASS's betas and its own in betas_body: read back on the default body it has them, on
    an SMPL-format body they are not applied."""
    from dataclasses import replace
    from runtime.poses.frame import PoseSourceWarning
    betas = np.linspace(-1, 1, 10)
    save_amass(replace(walk_seq, betas=betas), tmp_path / "own.npz", body=default_body)
    z = np.load(tmp_path / "own.npz")
    assert not z["betas"].any() and int(z["num_betas"]) == 0 and str(z["betas_body_space"]) == default_body.shape_space
    assert default_body.shape_space.startswith("ngif-default-body@")  # each bake's directions its own
    np.testing.assert_array_equal(load_amass(tmp_path / "own.npz", body=default_body).betas, betas)
    with pytest.warns(PoseSourceWarning, match="betas_body are the shape space of 'ngif-default-body@"):
        other = load_amass(tmp_path / "own.npz", body=smpl_body)
    assert other.betas is None
    # another bake of the default body (its own directions) does not take them either
    rebake = replace(default_body, shapedirs=default_body.shapedirs[:, :, ::-1].copy())
    with pytest.warns(PoseSourceWarning, match="betas_body are the shape space of"):
        assert load_amass(tmp_path / "own.npz", body=rebake).betas is None


def test_smplx_layout_with_split_arrays(tmp_path, motion, default_body):
    m = motion
    N = m["N"]
    poses = np.concatenate([m["body"], np.zeros((N, 9)), m["fingers"]], axis=1)  # (N, 165)
    path = tmp_path / "smplx.npz"
    np.savez(path, poses=poses, root_orient=m["body"][:, :3], pose_body=m["body"][:, 3:],
             pose_hand=m["fingers"], pose_jaw=np.zeros((N, 3)), trans=m["trans"], betas=m["betas"],
             gender=np.str_("male"), mocap_frame_rate=np.array(60.0), surface_model_type=np.str_("smplx"))
    from runtime.poses.frame import PoseSourceWarning
    with pytest.warns(PoseSourceWarning, match="its betas are SMPL-X's"):
        seq = load_amass(path, body=default_body)
    # SMPL-X's betas are not the SMPL-format body's shape: not applied, kept apart (the turn to Y up
    # pivots about the body's own pelvis)
    pose, trans = _expected_y_up(m["body"], m["trans"], default_body, None)
    np.testing.assert_allclose(seq.poses, pose, atol=1e-10)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-10)
    assert seq.meta["layout"] == "smplx" and seq.meta["gender"] == "male" and seq.fps == 60.0
    assert seq.betas is None and np.array_equal(seq.meta["betas_smplx"], m["betas"])


@pytest.mark.parametrize("extra, layout", [({}, "smplh"), ({"surface_model_type": np.str_("smplh")}, "smplh"),
                                           ({"pose_jaw": np.zeros((25, 3))}, "smplx"),
                                           ({"surface_model_type": np.str_("smplx")}, "smplx")])
def test_split_arrays_without_poses_are_smplh_unless_the_file_says_smplx(tmp_path, motion, default_body, smpl_body, extra,
                                                                        layout):
    """AMASS's SMPL+H data split into root_orient + pose_body (HuMoR's processing writes it so, with
    fps and no poses) was labelled SMPL-X, and ngif motion convert then moved its SMPL+H shape out of
    betas. ``surface_model_type`` says which, else a jaw or eyes mean SMPL-X."""
    import warnings
    m = motion
    np.savez(tmp_path / "split.npz", root_orient=m["body"][:, :3], pose_body=m["body"][:, 3:], trans=m["trans"],
             betas=m["betas"], fps=30.0, **extra)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = load_amass(tmp_path / "split.npz", body=smpl_body)  # SMPL+H's betas apply to it
    assert seq.meta["layout"] == layout
    assert (seq.betas is None) == (layout == "smplx")
    np.savez(tmp_path / "bad.npz", root_orient=m["body"][:, :3], pose_body=m["body"][:, 3:], trans=m["trans"],
             fps=30.0, surface_model_type=np.str_("mano"))
    with pytest.raises(PoseSourceError, match="bad.npz: surface_model_type: expected one of smpl, smplh, smplx, "
                                              "got 'mano'"):
        load_amass(tmp_path / "bad.npz", body=default_body)


def test_body_joints_alone_joint_arrays_and_transl_read(tmp_path, motion, default_body):
    """(N, 66) the body joints without hands, (N, J, 3) axis-angle, and SMPL-X's ``transl``: read as
    the same motion; a file without any translation lists its arrays."""
    m = motion
    want = load_amass(_save(tmp_path / "ref.npz", poses=np.concatenate([m["body"], m["fingers"]], axis=1),
                            trans=m["trans"], fps=30.0), body=default_body)
    for name, poses, tkey in (("body66", m["body"], "trans"), ("joints", m["body"].reshape(-1, 22, 3), "trans"),
                              ("transl", m["body"], "transl")):
        path = _save(tmp_path / f"{name}.npz", poses=poses, fps=30.0, **{tkey: m["trans"]})
        seq = load_amass(path, body=default_body)
        np.testing.assert_allclose(seq.poses, want.poses, atol=1e-12)
        np.testing.assert_allclose(seq.trans, want.trans, atol=1e-12)
    assert seq.meta["layout"] == "body"
    with pytest.raises(PoseSourceError, match=r"none.npz: missing 'trans' .*arrays: fps, poses, smpl_trans"):
        load_amass(_save(tmp_path / "none.npz", poses=m["body"], smpl_trans=m["trans"], fps=30.0), body=default_body)


def _save(path, **arrays):
    np.savez(path, **arrays)
    return path


def test_plain_smpl_layout_keeps_its_hands_and_fps_key(tmp_path, rng, default_body):
    poses = rng.normal(scale=0.3, size=(10, 72))
    trans = rng.normal(size=(10, 3))
    path = tmp_path / "smpl.npz"
    np.savez(path, poses=poses, trans=trans, fps=np.array(30))
    seq = load_amass(path, body=default_body)
    np.testing.assert_allclose(seq.poses[:, 3:], poses[:, 3:], atol=1e-12)
    assert seq.meta["layout"] == "smpl" and seq.fps == 30


def test_write_then_read_is_identity(tmp_path, walk_seq, default_body):
    path = tmp_path / "rt.npz"
    save_amass(walk_seq, path, body=default_body)
    back = load_amass(path, body=default_body)
    np.testing.assert_allclose(back.poses, walk_seq.poses, atol=1e-10)
    np.testing.assert_allclose(back.trans, walk_seq.trans, atol=1e-10)
    # the posed bodies agree as well (the world turn is about the same pelvis)
    a = pose_body(default_body, walk_seq.poses[::100], trans=walk_seq.trans[::100], with_vertices=False)
    b = pose_body(default_body, back.poses[::100], trans=back.trans[::100], with_vertices=False)
    np.testing.assert_allclose(a.joints, b.joints, atol=1e-9)


def test_z_up_becomes_y_up(tmp_path, default_body):
    """A standing AMASS body (root turned +90 deg about X, as AMASS files have it) stands up in Y."""
    N = 2
    poses = np.zeros((N, 156))
    poses[:, 0] = np.pi / 2
    path = tmp_path / "stand.npz"
    np.savez(path, poses=poses, trans=np.zeros((N, 3)), mocap_framerate=30.0)
    seq = load_amass(path, body=default_body)
    J = pose_body(default_body, seq.poses, trans=seq.trans, with_vertices=False).joints[0]
    head, pelvis = J[15], J[0]
    assert head[1] - pelvis[1] > 0.5 and abs(head[0] - pelvis[0]) < 1e-6


def test_a_y_up_file_without_an_up_key_is_read_as_told(tmp_path, rng, default_body):
    N = 3
    poses, trans = rng.normal(scale=0.2, size=(N, 72)), rng.normal(size=(N, 3))
    path = tmp_path / "yup.npz"
    np.savez(path, poses=poses, trans=trans, mocap_framerate=30.0)
    seq = open_motion(path, body=default_body, up="y")  # ngif motion/record/preview --up y
    np.testing.assert_allclose(seq.poses, poses, atol=1e-12)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-12)
    assert seq.meta["up_in_file"] == "y" and seq.meta["up_from"] == "given"
    assert load_amass(path, body=default_body).meta["up_in_file"] == "z"  # AMASS's, as before
    with pytest.raises(PoseSourceError, match="up axis"):
        load_amass(path, body=default_body, up="x")


def test_resample(walk_seq):
    r = walk_seq.resample(walk_seq.fps / 4)
    np.testing.assert_allclose(r.poses, walk_seq.poses[::4][:r.num_frames], atol=1e-9)
    np.testing.assert_allclose(r.trans, walk_seq.trans[::4][:r.num_frames], atol=1e-9)
    up = walk_seq.slice(0, 10).resample(walk_seq.fps * 2)
    assert up.num_frames == 19
    np.testing.assert_allclose(up.trans[1], (walk_seq.trans[0] + walk_seq.trans[1]) / 2, atol=1e-12)
    # a BVH's six-digit Frame Time (0.033333: 30.00003 fps): to 30, 60 and 90 fps the last frame was lost
    # (3 frames of 4, 6 of 7, 9 of 10), the span 2.999997 frames floored to 2
    from dataclasses import replace
    four = replace(walk_seq.slice(0, 4), fps=1 / 0.0333333)
    assert [four.resample(f).num_frames for f in (30.0, 60.0, 90.0)] == [4, 7, 10]
    assert four.resample(30.0).num_frames == 4 and four.resample(15.0).num_frames == 2


@pytest.mark.parametrize("arrays,msg", [
    (dict(trans=np.zeros((3, 3)), mocap_framerate=30.0), "missing 'poses'"),
    (dict(poses=np.zeros((3, 70)), trans=np.zeros((3, 3)), mocap_framerate=30.0),
     r"poses: expected axis-angle \(N, 66\), \(N, 72\), .* got \(3, 70\)"),
    (dict(poses=np.zeros((3, 72)), mocap_framerate=30.0), "missing 'trans'"),
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((4, 3)), mocap_framerate=30.0), r"trans: expected \(3, 3\)"),
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((3, 3))), "no frame rate"),
    (dict(poses=np.full((3, 72), np.nan), trans=np.zeros((3, 3)), fps=30.0), "poses: NaN/inf at frame 0"),
    (dict(poses=np.full((3, 72), "x"), trans=np.zeros((3, 3)), fps=30.0), "poses: not numeric"),
    # a date as the frame rate was read as 18262 frames a second
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), mocap_framerate=np.datetime64("2020-01-01")),
     r"mocap_framerate: not numeric \(TypeError: datetime64\[D\] values\)"),
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), fps=np.array([30.0, 60.0])), "fps: expected one number"),
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), fps=30.0, gender=np.array(["a", "b"])),
     "gender: expected one value"),
    (dict(poses=np.zeros((3, 165)), root_orient=np.zeros((3, 3)), pose_body=np.zeros((2, 63)), trans=np.zeros((3, 3)),
          fps=30.0), "root_orient/pose_body: expected"),
    (dict(poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), fps=30.0, betas=np.array([np.inf])), "betas: contains 1 NaN"),
])
def test_malformed_npz_names_the_key(tmp_path, arrays, msg):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(PoseSourceError, match=msg) as e:
        open_motion(path)
    assert "bad.npz" in str(e.value)


@pytest.mark.parametrize("axis", ["-y", "-z"])
def test_a_head_down_file_stands_up(tmp_path, rng, default_body, axis):
    """A Y-up motion turned into a world whose up is -Y or -Z (given by --up, or by the file's
    ``up`` key) reads back as it was."""
    from runtime.poses.frame import TO_Y_UP, rotate_world
    N = 3
    poses, trans = rng.normal(scale=0.2, size=(N, 72)), rng.normal(size=(N, 3))
    J0 = shape_body(default_body, None)[1][0, 0]
    fposes, ftrans = rotate_world(poses, trans, TO_Y_UP[axis].T, J0)
    for key in (False, True):
        path = tmp_path / f"down{key}.npz"
        np.savez(path, poses=fposes, trans=ftrans, mocap_framerate=30.0, **({"up": np.str_(axis)} if key else {}))
        seq = load_amass(path, body=default_body, up="auto" if key else axis)
        assert seq.meta["up_in_file"] == axis
        np.testing.assert_allclose(seq.poses, poses, atol=1e-9)
        np.testing.assert_allclose(seq.trans, trans, atol=1e-9)


def test_a_written_file_is_read_by_amass_tools_as_amass(tmp_path, walk_seq, default_body, smpl_body):
    """AMASS's readers take poses (N, 156) SMPL+H, betas[:16] and dmpls: they failed on the (N, 72)
    file with no betas written before. Read as they do (poses[:, :66], Z up), the body's joints are
    the source's but for SMPL's two hand joints, which SMPL+H has fingers in place of; our reader
    gets the SMPL pose whole from poses_smpl, and a shape of 10 betas back as 10."""
    from dataclasses import replace
    path = tmp_path / "walk.npz"
    save_amass(walk_seq, path, body=default_body)
    z = np.load(path)
    assert z["poses"].shape == (walk_seq.num_frames, 156) and z["betas"].shape == (16,)
    assert z["dmpls"].shape == (walk_seq.num_frames, 8) and str(z["gender"]) == "neutral"
    pose, trans = _expected_y_up(z["poses"][::50, :66], z["trans"][::50], default_body, None)
    theirs = pose_body(default_body, pose, trans=trans, with_vertices=False).joints
    ours = pose_body(default_body, walk_seq.poses[::50], trans=walk_seq.trans[::50], with_vertices=False).joints
    np.testing.assert_allclose(theirs[:, :22], ours[:, :22], atol=1e-9)
    np.testing.assert_allclose(load_amass(path, body=default_body).poses, walk_seq.poses, atol=1e-10)
    betas = np.linspace(-1, 1, 10)
    save_amass(replace(walk_seq, betas=betas), path, body=smpl_body)
    np.testing.assert_allclose(load_amass(path, body=smpl_body).betas, betas)


def test_a_plain_smpl_file_of_another_tool_is_read_as_amass_with_a_warning(tmp_path, rng, default_body):
    """AIST++-like (N, 72) poses standing along the file's Y, translations in centimetres: read as
    AMASS's Z-up metres as documented, but said (it came out lying down 83 m away, silently)."""
    from runtime.poses.frame import PoseSourceWarning
    poses = rng.normal(scale=0.05, size=(20, 72))  # the root's turn small: the body stands along +Y
    path = tmp_path / "aist.npz"
    np.savez(path, poses=poses, trans=np.tile([0.0, 90.0, 8000.0], (20, 1)), fps=60.0)
    with pytest.warns(PoseSourceWarning) as w:
        seq = load_amass(path, body=default_body)
    said = " ".join(str(x.message) for x in w)
    assert "--up y" in said and "not metres" in said and seq.meta["up_in_file"] == "z"
    # read with --up y as the warning says, the centimetres are still said (they were not)
    with pytest.warns(PoseSourceWarning, match="not metres"):
        load_amass(path, body=default_body, up="y")
    # the wider layouts, a Y-up tool's output under AMASS's names: said too (they lay down silently)
    for width in (156, 165):
        wide = np.zeros((20, width))
        wide[:, :66] = poses[:, :66]
        np.savez(tmp_path / f"y{width}.npz", poses=wide, trans=np.zeros((20, 3)), fps=60.0)
        with pytest.warns(PoseSourceWarning, match="stands along the file's \\+Y"):
            load_amass(tmp_path / f"y{width}.npz", body=default_body)
    # AMASS's own layout, a body standing along Z: nothing to say
    up_z = poses.copy()
    up_z[:, :3] = matrix_to_axis_angle(Z_UP_TO_Y_UP.T @ axis_angle_to_matrix(poses[:, :3]))
    smplh = np.zeros((20, 156))
    smplh[:, :66] = up_z[:, :66]
    np.savez(tmp_path / "amass.npz", poses=smplh, trans=rng.normal(size=(20, 3)), mocap_framerate=120.0)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_amass(tmp_path / "amass.npz", body=default_body)
        np.savez(tmp_path / "plain_z.npz", poses=up_z, trans=np.zeros((20, 3)), fps=30.0)
        load_amass(tmp_path / "plain_z.npz", body=default_body)


def test_a_frame_rate_missing_or_boolean_says_what_to_do(tmp_path):
    np.savez(tmp_path / "a.npz", poses=np.zeros((3, 72)), trans=np.zeros((3, 3)))
    with pytest.raises(PoseSourceError, match=r"a.npz: no frame rate .*mocap_framerate'\] = 30"):
        open_motion(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), mocap_framerate=np.array(True))
    with pytest.raises(PoseSourceError, match="b.npz: mocap_framerate: expected frames a second, got a boolean"):
        open_motion(tmp_path / "b.npz")  # read as 1 fps before


def test_converting_smplx_keeps_its_betas_apart_from_smplhs(tmp_path, motion, default_body):
    from runtime.poses.frame import PoseSourceWarning
    N = 5
    root, body = np.zeros((N, 3)), np.zeros((N, 63))
    np.savez(tmp_path / "x.npz", poses=np.zeros((N, 165)), root_orient=root, pose_body=body, trans=np.zeros((N, 3)),
             betas=np.linspace(-1, 1, 300), mocap_frame_rate=60.0)
    with pytest.warns(PoseSourceWarning, match="SMPL-X's"):
        seq = load_amass(tmp_path / "x.npz", body=default_body)
    with pytest.warns(PoseSourceWarning, match="SMPL-X's"):
        save_amass(seq, tmp_path / "out.npz", body=default_body)
    out = np.load(tmp_path / "out.npz")
    assert not out["betas"].any() and out["betas_smplx"].shape == (300,) and int(out["num_betas"]) == 0
    # converted again, the SMPL-X shape is still kept
    with pytest.warns(PoseSourceWarning, match="SMPL-X's"):
        save_amass(load_amass(tmp_path / "out.npz", body=default_body), tmp_path / "again.npz", body=default_body)
    np.testing.assert_array_equal(np.load(tmp_path / "again.npz")["betas_smplx"], out["betas_smplx"])


def _pickle(path, obj):
    import pickle
    path.write_bytes(pickle.dumps(obj, protocol=4))
    return path


def test_aist_plus_plus_and_amass_named_pickles_read(tmp_path, motion, default_body):
    """AIST++'s dance motions are pickles (smpl_poses, smpl_trans in its units, smpl_scaling; 60 fps,
    Y up, no key saying so): read through the restricted unpickler of SMPL's model files, the
    translation in metres and the up axis the body stands along. A dict with AMASS's names reads as
    the .npz does."""
    m = motion
    pose = np.zeros((m["N"], 72))
    pose[:, 3:66] = m["body"][:, 3:]  # the root unturned: the body stands along the file's +Y
    trans = np.cumsum(np.full((m["N"], 3), 0.01), axis=0)
    path = _pickle(tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl",
                   {"smpl_loss": 1.5, "smpl_poses": pose.astype(np.float32), "smpl_scaling": np.array([93.6]),
                    "smpl_trans": (trans * 93.6).astype(np.float32)})
    seq = open_motion(path, body=default_body)
    assert seq.fps == 60.0 and seq.meta["up_in_file"] == "y"
    np.testing.assert_allclose(seq.poses, pose, atol=1e-6)
    np.testing.assert_allclose(seq.trans, trans, atol=1e-5)
    # AMASS's names in a pickle, Z up as AMASS (the body stands along Z): as the .npz reads
    poses = np.concatenate([m["body"], m["fingers"]], axis=1)
    poses[:, :3] = matrix_to_axis_angle(Z_UP_TO_Y_UP.T @ axis_angle_to_matrix(m["body"][:, :3] * 0.1))
    np.savez(tmp_path / "a.npz", poses=poses, trans=m["trans"], mocap_framerate=120.0)
    a = load_amass(tmp_path / "a.npz", body=default_body)
    b = open_motion(_pickle(tmp_path / "a.pkl", {"poses": poses, "trans": m["trans"], "mocap_framerate": 120.0}),
                    body=default_body)
    assert b.meta["up_in_file"] == "z"
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-12)
    np.testing.assert_allclose(b.trans, a.trans, atol=1e-12)


def test_a_motion_pickle_that_is_no_motion_or_runs_code_is_refused(tmp_path, default_body):
    import os
    import pickle

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch " + str(tmp_path / "PWNED"),))
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"poses": Evil()}))
    with pytest.raises(PoseSourceError, match=r"evil.pkl: .*refusing to load (posix|os|nt)\.system"):
        open_motion(tmp_path / "evil.pkl", body=default_body)
    assert not (tmp_path / "PWNED").exists()
    with pytest.raises(PoseSourceError, match=r"shape.pkl: not a motion pickle: .*keys: betas, gender"):
        open_motion(_pickle(tmp_path / "shape.pkl", {"betas": np.zeros(10), "gender": "female"}), body=default_body)
    with pytest.raises(PoseSourceError, match=r"s.pkl: smpl_scaling: expected one positive number"):
        open_motion(_pickle(tmp_path / "s.pkl", {"smpl_poses": np.zeros((3, 72)), "smpl_trans": np.zeros((3, 3)),
                                                 "smpl_scaling": np.array([0.0])}), body=default_body)
    # an AIST++ file's wrong shapes and NaN are said with its own names (they read poses / trans)
    for name, poses, trans, says in (("w.pkl", np.zeros((3, 69)), np.zeros((3, 3)), r"w.pkl: smpl_poses: expected axis-angle"),
                                     ("t.pkl", np.zeros((3, 72)), np.zeros((2, 3)), r"t.pkl: smpl_trans: expected \(3, 3\)"),
                                     ("n.pkl", np.full((3, 72), np.nan), np.zeros((3, 3)), r"n.pkl: smpl_poses: NaN")):
        with pytest.raises(PoseSourceError, match=says):
            open_motion(_pickle(tmp_path / name, {"smpl_poses": poses, "smpl_trans": trans}), body=default_body)
    (tmp_path / "cut.pkl").write_bytes(pickle.dumps({"poses": np.zeros((3, 72))})[:-9])
    with pytest.raises(PoseSourceError, match=r"cut.pkl: not a readable motion pickle"):
        open_motion(tmp_path / "cut.pkl", body=default_body)
    # two actors of different lengths in one list: a traceback before
    ragged = {"poses": [np.zeros((3, 72)), np.zeros((5, 72))], "trans": np.zeros((3, 3)), "fps": 30.0}
    with pytest.raises(PoseSourceError, match=r"ragged.pkl: poses: not an array"):
        open_motion(_pickle(tmp_path / "ragged.pkl", ragged), body=default_body)
    # what is missing is said with the pickle's own keys, and how to add a frame rate to a pickle
    with pytest.raises(PoseSourceError, match=r"nt.pkl: missing 'trans' .*arrays: fps, poses"):
        open_motion(_pickle(tmp_path / "nt.pkl", {"poses": np.zeros((3, 72)), "fps": 30.0}), body=default_body)
    with pytest.raises(PoseSourceError, match=r"nf.pkl: no frame rate .*pickle.dump"):
        open_motion(_pickle(tmp_path / "nf.pkl", {"poses": np.zeros((3, 72)), "trans": np.zeros((3, 3))}),
                    body=default_body)
    with pytest.raises(PoseSourceError, match=r"list.pkl: expected a dict of motion arrays, got list"):
        open_motion(_pickle(tmp_path / "list.pkl", [np.zeros((3, 72))]), body=default_body)


def test_a_gender_is_printable_and_short(tmp_path, default_body):
    """Metadata printed by ``motion inspect`` and written back by ``convert``: a newline, a terminal
    escape and a megabyte of it were taken as they were."""
    np.savez(tmp_path / "g.npz", poses=np.zeros((3, 72)), trans=np.zeros((3, 3)), fps=30.0,
             gender=np.str_("male\n\x1b[31m" + "x" * 10 ** 6))
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        g = load_amass(tmp_path / "g.npz", body=default_body).meta["gender"]
    assert g.startswith("male") and g.isprintable() and len(g) <= 40

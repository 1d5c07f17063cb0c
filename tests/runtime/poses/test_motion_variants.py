"""Motion files as other tools write them: the bundled walk rewritten (namespaces, byte-order marks,
glued header numbers, a wrong frame count, an axis fix on an extra root, finger joints of one
rig's table under another's names) and AMASS archives with their metadata, each read the way
the same motion reads, or refused by name."""
import re
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from runtime.body import pose_body
from runtime.body.rotations import euler_to_matrix
from runtime.poses import open_motion
from runtime.poses.bvh import BvhCountWarning, load_bvh
from runtime.poses.frame import PoseSourceError, PoseSourceWarning
from runtime.poses.model_assets import DEFAULT_MOTION_PATH as WALK_BVH


def _rename(text: str, fn) -> str:
    return re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + fn(m.group(2)), text, flags=re.M)


def _joints(seq, body, n=60):
    return pose_body(body, seq.poses[:n], None, seq.trans[:n], with_vertices=False).joints


@pytest.fixture(scope="module")
def walk_text():
    return WALK_BVH.read_text()


def _same_motion(a, b, body, atol=1e-6):
    assert a.num_frames == b.num_frames
    np.testing.assert_allclose(_joints(a, body), _joints(b, body), atol=atol)


# Mixamo's names on the CMU walk's skeleton (its LowerBack/Spine/Spine1 become Spine/Spine1/Spine2)
MIXAMO = {"LowerBack": "Spine", "Spine": "Spine1", "Spine1": "Spine2", "LeftHandIndex1": "LeftHandMiddle1",
          "RightHandIndex1": "RightHandMiddle1"}


def test_a_namespace_with_an_underscore_is_cut_like_one_with_a_colon(walk_text, tmp_path, default_body):
    colon, under = tmp_path / "colon.bvh", tmp_path / "under.bvh"
    colon.write_text(_rename(walk_text, lambda n: "Character1:" + MIXAMO.get(n, n)))
    under.write_text(_rename(walk_text, lambda n: "Character1_" + MIXAMO.get(n, n)))
    a, b = open_motion(colon), open_motion(under)
    assert a.meta["convention"] == b.meta["convention"] == "mixamo"
    _same_motion(a, b, default_body)


def test_a_rig_without_legs_or_head_names_what_it_mapped(walk_text, tmp_path):
    """The walk with its legs and head renamed so no rule knows them: refused before 2026-12-25
    ("cannot scale the motion", the legs unmapped); the skeleton's shape maps them now. A joint map
    file that maps no legs either is still refused, naming what it mapped."""
    bad = tmp_path / "odd.bvh"
    legless = {"LeftUpLeg": "Qa", "LeftLeg": "Qb", "RightUpLeg": "Qc", "RightLeg": "Qd", "Head": "Qe", "Neck1": "Qf",
               "LeftFoot": "Qg", "RightFoot": "Qh"}
    bad.write_text(_rename(walk_text, lambda n: legless.get(n, n)))
    with pytest.warns(PoseSourceWarning, match=r"odd.bvh: the joint names map only \d+ of SMPL's joints; the rest "
                                               r"were read from the skeleton's shape"):
        seq = open_motion(bad)
    jm = seq.meta["joint_map"]
    assert seq.meta["convention"] == "cmu_mb + tree"
    assert [jm[q] for q in ("Qa", "Qb", "Qg", "Qc", "Qd", "Qh", "Qe")] == [
        "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle", "head"]
    # a joint map that leaves the legs unmapped: the hint is to add them to it, not to write one
    jm = tmp_path / "map.json"
    jm.write_text('{"Hips": "pelvis", "Spine": "spine2", "Qa": null, "Qb": null, "Qc": null, "Qd": null, "Qe": null}')
    with pytest.raises(PoseSourceError, match=r"cannot scale the motion: .*add entries to the joint map file") as e:
        open_motion(bad, joint_map=jm)
    assert "write a joint map" not in str(e.value)


def test_latin1_joint_names_keep_their_letters(walk_text, tmp_path, default_body, walk_seq):
    """Older Windows exporters write joint names in Windows-1252: read them as written, so a joint
    map can name them, and the motion reads as the walk does."""
    path = tmp_path / "latin1.bvh"
    path.write_bytes(_rename(walk_text, lambda n: {"LeftUpLeg": "CuisseGauche\u00e9"}.get(n, n)).encode("cp1252"))
    assert "CuisseGauche\u00e9" in load_bvh(path).names
    jm = tmp_path / "map.json"
    jm.write_text('{"CuisseGauche\u00e9": "left_hip"}', encoding="utf-8")
    _same_motion(open_motion(path, joint_map=jm), walk_seq, default_body)


def test_finger_joints_do_not_outvote_the_spine(walk_text, tmp_path, default_body):
    """Mixamo-style names whose hands have only an Index1 (CMU's table has that one): still Mixamo's
    spine (Spine, Spine1, Spine2), not CMU's with the chest folded away."""
    names = dict(MIXAMO, LeftHandIndex1="LeftHandIndex1", RightHandIndex1="RightHandIndex1")
    path = tmp_path / "humanik.bvh"
    path.write_text(_rename(walk_text, lambda n: names.get(n, n)))
    seq = open_motion(path)
    assert seq.meta["convention"] == "mixamo"
    assert seq.meta["joint_map"]["Spine2"] == "spine3" and "spine1" not in seq.meta["missing_smpl_joints"]


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16", "utf-16-le", "utf-16-be"])
def test_byte_order_marks(walk_text, tmp_path, default_body, encoding, walk_seq):
    """With a byte-order mark (the first two) or UTF-16 without one (refused before, as 'expected
    HIERARCHY, found H\\x00I\\x00...')."""
    path = tmp_path / "bom.bvh"
    path.write_bytes(walk_text.encode(encoding))
    _same_motion(open_motion(path), walk_seq, default_body)


@pytest.mark.parametrize("old,new", [("Frames: 524", "Frames:524"), ("Frame Time: .0083333", "Frame Time:.0083333"),
                                     ("Frame Time: .0083333", "FrameTime: 0,0083333"), ("Frames: 524", "Frames: 524.0")])
def test_header_numbers_glued_to_their_colon(walk_text, tmp_path, old, new, walk_seq):
    assert old in walk_text
    path = tmp_path / "glued.bvh"
    path.write_text(walk_text.replace(old, new))
    seq = open_motion(path)
    assert seq.num_frames == 524 and abs(seq.fps - walk_seq.fps) < 1e-6


def test_frame_rows_beyond_the_count_are_read_and_told(walk_text, tmp_path, walk_seq, default_body):
    path = tmp_path / "short_count.bvh"
    path.write_text(walk_text.replace("Frames: 524", "Frames: 10") + "\nsome trailing text\n")
    with pytest.warns(BvhCountWarning, match=r"short_count.bvh:\d+: 'Frames: 10' but 514 more frame rows follow"):
        seq = open_motion(path)
    _same_motion(seq, walk_seq, default_body)
    with pytest.warns(BvhCountWarning):
        assert load_bvh(tmp_path / "short_count.bvh").num_frames == 524
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the walk itself warns of nothing
        load_bvh(WALK_BVH)


def _upright_by_an_extra_root(text: str) -> str:
    """The walk with its rest pose and motion turned Z-up, under a new root whose constant rotation
    (-90 degrees about X) stands it upright again in every frame: what some exporters write."""
    m = load_bvh(WALK_BVH)
    C = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # Y-up -> Z-up
    lines = ["HIERARCHY", "ROOT Reference", "{", "OFFSET 0 0 0", "CHANNELS 3 Zrotation Yrotation Xrotation"]
    cols = [np.tile([0.0, 0.0, -90.0], (m.num_frames, 1))]
    children: dict[int, list[int]] = {}
    for k, j in enumerate(m.joints):
        children.setdefault(j.parent, []).append(k)

    def emit(k: int) -> None:
        j = m.joints[k]
        o = C @ j.offset
        lines.extend([f"JOINT {j.name}", "{", f"OFFSET {o[0]:.8f} {o[1]:.8f} {o[2]:.8f}",
                      f"CHANNELS {len(j.channels)} {' '.join(j.channels)}"])
        vals = m.frames[:, j.channel_start:j.channel_start + len(j.channels)]
        rot = [i for i, c in enumerate(j.channels) if c.endswith("rotation")]
        pos = [i for i, c in enumerate(j.channels) if c.endswith("position")]
        out = vals.copy()
        if rot:
            order = j.rotation_order
            L = C @ euler_to_matrix(vals[:, rot], order) @ C.T
            out[:, rot] = Rotation.from_matrix(L).as_euler(order.upper(), degrees=True)
            np.testing.assert_allclose(euler_to_matrix(out[:, rot], order), L, atol=1e-9)  # the writer itself
        if pos:
            assert [j.channels[i][0] for i in pos] == ["X", "Y", "Z"]
            out[:, pos] = vals[:, pos] @ C.T
        cols.append(out)
        for c in children.get(k, []):
            emit(c)
        if j.end_site is not None:
            e = C @ j.end_site
            lines.extend(["End Site", "{", f"OFFSET {e[0]:.8f} {e[1]:.8f} {e[2]:.8f}", "}"])
        lines.append("}")

    emit(0)
    lines.append("}")
    frames = np.concatenate(cols, axis=1)
    lines += ["MOTION", f"Frames: {m.num_frames}", f"Frame Time: {m.frame_time:.7f}"]
    lines += [" ".join(f"{v:.8f}" for v in row) for row in frames]
    return "\n".join(lines) + "\n"


def test_an_axis_fix_on_an_extra_root_reads_with_up_y(walk_text, tmp_path, walk_seq, default_body):
    """Rest pose Z-up, the motion stood upright by its root: --up y names the motion's axis and the
    rest pose keeps its own, so the walk comes out as the walk; left to itself the reader trusts
    the rest pose (a dance on the floor must not overrule it) and says what to pass."""
    path = tmp_path / "upright.bvh"
    path.write_text(_upright_by_an_extra_root(walk_text))
    m, w = load_bvh(path), load_bvh(WALK_BVH)
    _, p = m.global_transforms(m.frames[:5])
    _, q = w.global_transforms(w.frames[:5])
    np.testing.assert_allclose(p[:, 1:], q, atol=1e-4)  # the same world motion
    seq = open_motion(path, up="y")
    assert (seq.meta["up"], seq.meta["rest_up"]) == ("y", "z")
    np.testing.assert_allclose(_joints(seq, default_body), _joints(walk_seq, default_body), atol=1e-5)
    with pytest.warns(PoseSourceWarning, match=r"upright.bvh: the rest pose stands along \+Z but the motion along \+Y"
                                               r".*--up y"):
        lying = open_motion(path)
    assert lying.meta["up"] == "z"


def _amass(path, n=10, **extra):
    arrays = dict(poses=np.zeros((n, 165)), root_orient=np.zeros((n, 3)), pose_body=np.zeros((n, 63)),
                  pose_hand=np.zeros((n, 90)), pose_jaw=np.zeros((n, 3)), pose_eye=np.zeros((n, 6)),
                  trans=np.zeros((n, 3)), betas=np.zeros(16), num_betas=np.array(16), gender=np.array("female"),
                  surface_model_type=np.array("smplx"), mocap_frame_rate=np.array(120.0),
                  markers_latent=np.zeros((53, 3)), latent_labels=np.array([f"M{i}" for i in range(53)]))
    arrays.update(extra)
    np.savez(path, **arrays)
    return path


def test_an_amass_smplx_archive_with_pickled_metadata_reads(tmp_path):
    """AMASS's SMPL-X (stage II) archives hold markers_latent_vids, a dict: never unpickled, never needed."""
    seq = open_motion(_amass(tmp_path / "stageii.npz", markers_latent_vids=np.array({"M0": 0}, dtype=object)))
    assert seq.num_frames == 10 and seq.meta["layout"] == "smplx" and seq.meta["gender"] == "female"
    seq = open_motion(_amass(tmp_path / "g.npz", gender=np.array({"g": "female"}, dtype=object)))
    assert seq.meta["gender"] is None  # metadata it will not unpickle: left out, the motion read
    with pytest.raises(PoseSourceError, match="trans: an object array"):  # what the motion needs is refused
        open_motion(_amass(tmp_path / "t.npz", trans=np.array([None] * 10, dtype=object)))


@pytest.mark.parametrize("extra,message", [
    (dict(n=0, poses=np.zeros((0, 165)), root_orient=np.zeros((0, 3)), pose_body=np.zeros((0, 63)),
          trans=np.zeros((0, 3))), "no frames"),
    (dict(mocap_frame_rate=np.array(1e9)), "frame rate: expected"),
    (dict(mocap_frame_rate=np.array(1e-300)), "frame rate: expected"),
    (dict(betas=np.arange(100.0).reshape(10, 10) / 100), r"betas: a shape per frame \(\(10, 10\)\) that changes"),
    (dict(betas=np.zeros((2, 3, 4))), r"betas: expected one body shape \(n,\)"),
])
def test_amass_archives_refused_by_name(tmp_path, extra, message):
    n = extra.pop("n", 10)
    with pytest.raises(PoseSourceError, match=message) as e:
        open_motion(_amass(tmp_path / "bad.npz", n=n, **extra))
    assert "bad.npz" in str(e.value) and len(str(e.value)) < 300


def test_one_shape_repeated_per_frame_is_one_shape(tmp_path, smpl_body):
    seq = open_motion(_amass(tmp_path / "b.npz", betas=np.tile(np.arange(10.0) / 10, (10, 1)),
                             poses=np.zeros((10, 156)), surface_model_type=np.array("smplh")), body=smpl_body)
    np.testing.assert_allclose(seq.betas, np.arange(10.0) / 10)

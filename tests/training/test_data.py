"""Pose sets and splits, dataset layouts, scale checks and the sample cache."""
import json

import numpy as np
import pytest

from runtime.body import pose_body
from training.data.poses import JOINT_LIMITS_DEG, default_collection, random_poses
from training.data.scans import DatasetError, ScanScaleError, check_scan_alignment, open_dataset


def test_split_shares_no_sequence(walk_seq):
    col = default_collection(walk_seq, random_sequences=6, seed=3)
    train, test = col.split(test_fraction=0.3, seed=1)
    assert set(train).isdisjoint(test) and set(train) | set(test) == set(col.sequences)
    assert len(test) >= 1
    tr, te = col.split(test=["cmu_12_01_walk"])
    assert te == ["cmu_12_01_walk"] and "cmu_12_01_walk" not in tr
    with pytest.raises(KeyError, match="unknown test sequences"):
        col.split(test=["nope"])


def test_random_poses_respect_limits(rng):
    from runtime.body.rotations import axis_angle_to_matrix
    from runtime.skeleton import JOINT_INDEX
    p = random_poses(200, rng, spread=1.0).reshape(200, 24, 3)
    assert np.all(np.isfinite(p))
    knee = axis_angle_to_matrix(p[:, JOINT_INDEX["left_knee"]])
    flex = np.degrees(np.arctan2(knee[:, 2, 1], knee[:, 1, 1]))
    lo, hi = JOINT_LIMITS_DEG["left_knee"][0]
    assert flex.min() >= lo - 6 and flex.max() <= hi + 6


def test_the_spread_of_random_sequences_reaches_the_sequences():
    from runtime.body.rotations import axis_angle_to_matrix
    from runtime.skeleton import JOINT_INDEX
    from training.data.poses import default_collection

    def knee_flex(spread):
        col = default_collection(None, random_sequences=6, seed=3, spread=spread)
        assert all(q.meta["spread"] == spread for q in col.sequences.values())
        p = np.concatenate([q.poses for q in col.sequences.values()]).reshape(-1, 24, 3)
        R = axis_angle_to_matrix(p[:, JOINT_INDEX["left_knee"]])
        return np.degrees(np.arctan2(R[:, 2, 1], R[:, 1, 1])).max()
    # the knee's range is 0-120 degrees: 0.6 of it reaches 72 at most, the whole range further
    assert knee_flex(0.6) <= 72 + 1 < knee_flex(1.0)


def _write_body_scan(path, body, pose, trans, scale=1.0):
    from training.data.meshio import save_mesh
    v = pose_body(body, pose, trans=trans).vertices[0]
    save_mesh(path, v * scale, body.faces)


def test_folder_layout_with_json_params(tmp_path, default_body, rng):
    pose = rng.normal(scale=0.2, size=72)
    _write_body_scan(tmp_path / "a.obj", default_body, pose, [0, 0.1, 0])
    (tmp_path / "a.json").write_text(json.dumps({"global_orient": pose[:3].tolist(), "body_pose": pose[3:].tolist(),
                                                 "transl": [0, 0.1, 0], "betas": [0.0] * 10}))
    recs = open_dataset(tmp_path)
    assert len(recs) == 1 and recs[0].pose == pytest.approx(pose)
    v, f = recs[0].load()
    assert check_scan_alignment(recs[0], v, default_body) == pytest.approx(1.0, abs=1e-3)
    (tmp_path / "b.obj").write_text((tmp_path / "a.obj").read_text())
    with pytest.raises(DatasetError, match="b.obj: no SMPL parameters"):
        open_dataset(tmp_path)
    # a scan or parameters linked to nothing: said so (it read as "no SMPL parameters beside it")
    (tmp_path / "b.obj").unlink()
    (tmp_path / "b.obj").symlink_to(tmp_path / "gone.obj")
    with pytest.raises(DatasetError, match=r"b.obj: a symbolic link to .*gone.obj, which does not exist"):
        open_dataset(tmp_path)
    (tmp_path / "b.obj").unlink()
    # parameters with no scan beside them: said, the rest read
    from training.data.scans import DatasetWarning
    (tmp_path / "c.json").write_text((tmp_path / "a.json").read_text())
    with pytest.warns(DatasetWarning, match=r"1 parameter file\(s\) with no scan beside them are not read \(c.json"):
        assert len(open_dataset(tmp_path)) == 1
    (tmp_path / "c.json").unlink()
    # scans beside a scans/ folder were left out without a word (a review's finding): said
    (tmp_path / "scans").mkdir()
    for name in ("a.obj", "a.json"):
        (tmp_path / "scans" / name).write_text((tmp_path / name).read_text())
    from training.data.scans import DatasetWarning
    with pytest.warns(DatasetWarning, match=r"1 scan file\(s\) beside scans/ \(a.obj\) are not read"):
        assert len(open_dataset(tmp_path)) == 1
    (tmp_path / "a.obj").unlink()
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        assert len(open_dataset(tmp_path)) == 1  # scans/ alone: nothing to say


def test_clothseq_layout(tmp_path, default_body, smpl_body, rng):
    (tmp_path / "scans").mkdir()
    thetas = rng.normal(scale=0.2, size=(3, 72))
    trans = rng.normal(scale=0.1, size=(3, 3))
    for k in range(3):
        _write_body_scan(tmp_path / "scans" / f"frame_{k:04d}.obj", default_body, thetas[k], trans[k])
    np.savez(tmp_path / "smpl_registrations.npz", betas=np.zeros(10), thetas=thetas, trans=trans)
    recs = open_dataset(tmp_path)
    assert [r.frame for r in recs] == [0, 1, 2]
    np.testing.assert_allclose(recs[2].pose, thetas[2])
    for r in recs:
        check_scan_alignment(r, r.load()[0], default_body)
    np.savez(tmp_path / "smpl_registrations.npz", betas=np.zeros(10), thetas=thetas[:2], trans=trans[:2])
    with pytest.raises(DatasetError, match="do not match 3 scans"):
        open_dataset(tmp_path)
    betas = np.random.default_rng(0).normal(scale=0.3, size=(3, 10))
    for saved, want in ((betas[:, None], betas), (betas[:1], np.repeat(betas[:1], 3, 0))):  # (N, 1, 10); (1, 10)
        np.savez(tmp_path / "smpl_registrations.npz", betas=saved, thetas=thetas, trans=trans)
        np.testing.assert_allclose([r.betas for r in open_dataset(tmp_path, smpl_body)], want)  # (N, 1, 10) was flattened

    np.savez(tmp_path / "smpl_registrations.npz", betas=betas[None], thetas=thetas, trans=trans)
    with pytest.raises(DatasetError, match=r"betas \(1, 3, 10\): expected one row per registration"):
        open_dataset(tmp_path)
    np.savez(tmp_path / "smpl_registrations.npz", thetas=np.float64(0.5), trans=trans)  # a scalar: a TypeError before
    with pytest.raises(DatasetError, match=r"thetas \(\) / trans \(3, 3\): expected \(N, 72\)"):
        open_dataset(tmp_path)


def test_clothseq_pairs_scans_by_their_frames(tmp_path, default_body, rng):
    """ClothSeq's ``frames`` names each registration's scan: unpadded names (8.obj ... 11.obj, which
    sort as 10, 11, 8, 9) and a scan without a registration (left out, with a warning) each get
    their own parameters; without ``frames`` the scans take the registrations in natural order."""
    (tmp_path / "scans").mkdir()
    ids = [8, 9, 10, 11]
    thetas = rng.normal(scale=0.2, size=(4, 72))
    trans = rng.normal(scale=0.3, size=(4, 3))
    for k, i in enumerate(ids):
        _write_body_scan(tmp_path / "scans" / f"{i}.obj", default_body, thetas[k], trans[k])
    _write_body_scan(tmp_path / "scans" / "12.obj", default_body, np.zeros(72), np.zeros(3))
    order = [2, 0, 3, 1]  # the registrations in another order than the scans
    np.savez(tmp_path / "smpl_registrations.npz", betas=np.zeros(10), thetas=thetas[order], trans=trans[order],
             frames=np.array(ids)[order], vh=np.zeros((4, 5, 3)))
    from training.data.scans import DatasetWarning
    with pytest.warns(DatasetWarning, match="1 of 5 scans have no registration.*12.obj"):
        recs = open_dataset(tmp_path)
    assert [r.scan.name for r in recs] == ["8.obj", "9.obj", "10.obj", "11.obj"] and [r.frame for r in recs] == ids
    for k, r in enumerate(recs):
        np.testing.assert_allclose(r.pose, thetas[k])
        check_scan_alignment(r, r.load()[0], default_body)
    (tmp_path / "scans" / "12.obj").unlink()
    np.savez(tmp_path / "smpl_registrations.npz", betas=np.zeros(10), thetas=thetas, trans=trans)  # no frames
    recs = open_dataset(tmp_path)
    assert [r.scan.name for r in recs] == ["8.obj", "9.obj", "10.obj", "11.obj"]
    np.testing.assert_allclose(recs[2].pose, thetas[2])
    np.savez(tmp_path / "smpl_registrations.npz", thetas=thetas, trans=trans, frames=np.array([1, 2, 3, 4]))
    with pytest.raises(DatasetError, match="no scan in .* is named by its frames"):
        open_dataset(tmp_path)
    # frames as names or as whole floats pair alike; frames pickled as objects are never loaded: the
    # natural order pairs them, and a warning says so (silent before)
    import warnings
    for frames in (np.array(["8", "9", "10", "11"]), np.array([8.0, 9.0, 10.0, 11.0]),
                   np.array(["8.obj", "9.obj", "10.OBJ", "11.obj"]), np.array(["8", "9", "10", "11"], dtype=object)):
        np.savez(tmp_path / "smpl_registrations.npz", thetas=thetas, trans=trans, frames=frames)
        with warnings.catch_warnings(record=True) as said:
            warnings.simplefilter("always")
            np.testing.assert_allclose([r.pose for r in open_dataset(tmp_path)], thetas)
        assert any("frames is a pickled object array, which is never loaded: the registrations are paired with the "
                   "scans in their natural order" in str(w.message) for w in said) == (frames.dtype == object)
    # frames counted from 0 beside scans named from 1 (8..11 here, frames 7..10): each scan would take
    # the next frame's registration, and a smooth take passes every alignment check: refused
    np.savez(tmp_path / "smpl_registrations.npz", thetas=thetas, trans=trans, frames=np.array([7, 8, 9, 10]))
    with pytest.raises(DatasetError, match=r"frames run 7..10 and the scans 8..11: frame k would pair with scan k, "
                                           r"yet every scan has a frame at k \+1"):
        open_dataset(tmp_path)
    # registrations that name no scan beside scans that all have one: said
    np.savez(tmp_path / "smpl_registrations.npz", thetas=np.concatenate([thetas, thetas[:1]]),
             trans=np.concatenate([trans, trans[:1]]), frames=np.array(ids + [40]))
    with pytest.warns(DatasetWarning, match=r"1 of its 5 registrations name no scan \(frames 40\)"):
        assert len(open_dataset(tmp_path)) == 4
    # a scan of another format among the .obj ones: said, not read
    (tmp_path / "scans" / "13.ply").write_text("ply")
    with pytest.warns(DatasetWarning, match=r"1 scan\(s\) not .obj are not read \(13.ply\): ClothSeq's scans are .obj"):
        open_dataset(tmp_path)
    (tmp_path / "scans" / "13.ply").unlink()
    # the registrations' file by the name a published ClothSeq loader reads (smpl_registration.npz)
    (tmp_path / "smpl_registrations.npz").rename(tmp_path / "smpl_registration.npz")
    np.testing.assert_allclose([r.pose for r in open_dataset(tmp_path)], thetas)
    (tmp_path / "smpl_registration.npz").rename(tmp_path / "smpl_registrations.npz")
    # one registration named by two scans is refused, not given to both
    (tmp_path / "scans" / "8.obj").rename(tmp_path / "scans" / "a_8.obj")
    (tmp_path / "scans" / "9.obj").rename(tmp_path / "scans" / "b_8.obj")
    np.savez(tmp_path / "smpl_registrations.npz", thetas=thetas, trans=trans, frames=np.array(ids))
    with pytest.raises(DatasetError, match=r"frames\[0\] \(8\) names two scans, a_8.obj and b_8.obj"):
        open_dataset(tmp_path)


def test_clothseq_reads_any_case_of_obj_and_leaves_dot_files_out(tmp_path, default_body, rng):
    """macOS's AppleDouble ``._000100.obj`` beside each scan (a zip made on a Mac) was taken as a
    scan ("frames[0] names two scans", or a count mismatch), and ``.OBJ`` scans were not read."""
    (tmp_path / "scans").mkdir()
    thetas, trans = rng.normal(scale=0.2, size=(3, 72)), rng.normal(scale=0.1, size=(3, 3))
    for k in range(3):
        _write_body_scan(tmp_path / "scans" / f"{100 + k:06d}.{'OBJ' if k == 1 else 'obj'}", default_body,
                         thetas[k], trans[k])
        (tmp_path / "scans" / f"._{100 + k:06d}.obj").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    for frames in (np.array(["000100", "000101", "000102"]), None):
        np.savez(tmp_path / "smpl_registrations.npz", betas=np.zeros(10), thetas=thetas, trans=trans,
                 **({} if frames is None else {"frames": frames}))
        recs = open_dataset(tmp_path)
        assert [r.scan.name for r in recs] == ["000100.obj", "000101.OBJ", "000102.obj"]
        np.testing.assert_allclose([r.pose for r in recs], thetas)


def test_per_frame_betas_of_one_subject_train_one_model_with_their_mean(tmp_path, default_body, smpl_body, rng):
    """ClothSeq fits SMPL to each frame on its own, so its betas differ a little frame to frame: a
    single-subject run refused every published style ("betas differ ... --config multi-subject").
    Shapes whose rest joints lie within 1 cm of their mean's are one subject (the mean, with a
    warning); shapes farther apart are refused as before, the message saying how far."""
    import warnings
    from training.data.scans import DatasetWarning
    from training.train.run import common_betas
    (tmp_path / "scans").mkdir()
    thetas, trans = rng.normal(scale=0.2, size=(3, 72)), rng.normal(scale=0.1, size=(3, 3))
    for k in range(3):
        _write_body_scan(tmp_path / "scans" / f"{k}.obj", default_body, thetas[k], trans[k])
    base = rng.normal(scale=0.5, size=10)
    for jitter, one in ((0.02, True), (1.5, False)):
        betas = base + rng.normal(scale=jitter, size=(3, 10))
        np.savez(tmp_path / "smpl_registrations.npz", betas=betas, thetas=thetas, trans=trans)
        recs = open_dataset(tmp_path, smpl_body)
        if one:
            with pytest.warns(DatasetWarning, match=r"per-frame fits of one subject: 3 shapes .* within [\d.]+ mm"):
                got = common_betas(recs, default_body)
            np.testing.assert_allclose(got, betas.mean(0))
        else:
            with pytest.raises(DatasetError, match=r"1.obj: betas differ .*rest joints lie up to [\d.]+ cm from their mean shape's"):
                with warnings.catch_warnings():
                    warnings.simplefilter("error", DatasetWarning)
                    common_betas(recs, default_body)
    np.savez(tmp_path / "smpl_registrations.npz", betas=np.tile(base, (3, 1)), thetas=thetas, trans=trans)
    np.testing.assert_allclose(common_betas(open_dataset(tmp_path, smpl_body), default_body), base)  # one shape: no warning
    # the same shape stored with 16 betas, zero past the tenth, is the same shape (it was warned of
    # as "1 shapes whose rest joints lie within 0.0 mm of their mean's")
    from dataclasses import replace
    recs = open_dataset(tmp_path, smpl_body)
    recs[1] = replace(recs[1], betas=np.pad(base, (0, 6)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)
        np.testing.assert_allclose(common_betas(recs, default_body), base)


def test_a_folder_of_clothseq_styles_or_a_cape_release_says_what_to_pass(tmp_path, default_body, rng):
    for style in ("JacketPants", "ShrugsPants"):
        (tmp_path / "cs" / style / "scans").mkdir(parents=True)
        np.savez(tmp_path / "cs" / style / "smpl_registrations.npz", thetas=np.zeros((1, 72)), trans=np.zeros((1, 3)))
    with pytest.raises(DatasetError, match=r"ClothSeq styles \(JacketPants, ShrugsPants\); a profile learns one"):
        open_dataset(tmp_path / "cs")
    (tmp_path / "cape" / "sequences" / "00032").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"a CAPE release.*sequences/SUBJECT \(00032\)"):
        open_dataset(tmp_path / "cape", body=default_body)
    # CAPE's sequences/ itself (it said only "no scans")
    seq = tmp_path / "cape" / "sequences" / "00032" / "longshort_hips"
    seq.mkdir()
    np.savez(seq / "longshort_hips.000001.npz", v_posed=np.zeros((default_body.num_vertices, 3)), pose=np.zeros(72),
             transl=np.zeros(3))
    with pytest.raises(DatasetError, match=r"sequences: CAPE's sequences folder \(00032\); a profile learns one subject "
                                           r"in one outfit: pass --data .*sequences/00032"):
        open_dataset(tmp_path / "cape" / "sequences", body=default_body)


def test_cape_subject_folder_of_one_outfit(tmp_path, default_body, rng):
    """A subject's folder of CAPE sequences reads as its sequences (frame numbers from the file
    names); sequences in two outfits are refused, since a profile learns one."""
    subject = tmp_path / "00032"
    poses = {}
    for seq in ("longshort_ATUsquat", "longshort_hips"):
        (subject / seq).mkdir(parents=True)
        for n in (1, 2, 10):
            pose = rng.normal(scale=0.2, size=72)
            v = pose_body(default_body, pose).vertices[0]
            np.savez(subject / seq / f"{seq}.{n:06d}.npz", v_posed=v, pose=pose, transl=np.zeros(3))
            poses[seq, n] = pose
    recs = open_dataset(subject, body=default_body)
    assert [(r.sequence, r.frame) for r in recs] == [(q, n) for q in ("longshort_ATUsquat", "longshort_hips")
                                                       for n in (1, 2, 10)]
    for r in recs:
        np.testing.assert_allclose(r.pose, poses[r.sequence, r.frame])
    (subject / "shortlong_hips").mkdir()
    np.savez(subject / "shortlong_hips" / "shortlong_hips.000001.npz", v_posed=v, pose=pose, transl=np.zeros(3))
    with pytest.raises(DatasetError, match="CAPE sequences in 2 outfits .*longshort: 2.*shortlong: 1"):
        open_dataset(subject, body=default_body)


def test_cape_layout(tmp_path, default_body, rng):
    pose = rng.normal(scale=0.2, size=72)
    v = pose_body(default_body, pose, trans=[0.0, 0.0, 0.1]).vertices[0]
    np.savez(tmp_path / "longshort_ATUsquat.000001.npz", v_posed=v, pose=pose, transl=np.array([0.0, 0.0, 0.1]))
    recs = open_dataset(tmp_path, body=default_body)
    vv, ff = recs[0].load(default_body)
    assert ff is default_body.faces and check_scan_alignment(recs[0], vv, default_body) == pytest.approx(1, abs=1e-3)
    np.savez(tmp_path / "longshort_ATUsquat.000001.npz", v_posed=v[:100], pose=pose, transl=np.zeros(3))
    with pytest.raises(DatasetError, match="needs the SMPL body with 100 vertices .*pass --body"):
        open_dataset(tmp_path, body=default_body)


def test_millimetre_scan_is_caught(tmp_path, default_body):
    _write_body_scan(tmp_path / "s.ply", default_body, np.zeros(72), np.zeros(3), scale=1000.0)
    np.savez(tmp_path / "s.npz", pose=np.zeros(72), trans=np.zeros(3))
    rec = open_dataset(tmp_path)[0]
    with pytest.raises(ScanScaleError, match=r"s.ply: .*1e\+03x \(looks like millimetres: pass scale=0.001\)"):
        check_scan_alignment(rec, rec.load()[0], default_body)
    rec = open_dataset(tmp_path, scale=0.001)[0]
    assert check_scan_alignment(rec, rec.load()[0], default_body) == pytest.approx(1, abs=1e-3)


def _posed_scans(folder, default_body, rng, n):
    """``n`` scans of the bare body in random poses, one sequence "s", frames 0 .. n-1."""
    for k in range(n):
        pose = rng.normal(scale=0.15, size=72)
        _write_body_scan(folder / f"{k:03d}.ply", default_body, pose, np.zeros(3))
        np.savez(folder / f"{k:03d}.npz", pose=pose, trans=np.zeros(3), sequence=np.str_("s"), frame=k)


def test_cache_is_resumable_and_invalidated_by_inputs(tmp_path, default_body, rng):
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    _posed_scans(tmp_path / "scans", default_body, rng, 3)
    cfg = SamplingConfig(surface=500, per_sigma=500)
    recs = open_dataset(tmp_path)
    cache = tmp_path / "cache"
    r = build_cache(recs, cache, cfg, workers=2, progress=False)
    assert r["computed"] == 3
    z = np.load(r["files"][0])
    assert z["near0_points"].shape == (500, 3) and z["near1_sdf"].shape == (500,)
    assert z["surface_body_index"].max() < default_body.num_vertices
    # nothing changed: nothing recomputed; a killed run's leftovers are cleaned
    (cache / ".s__000001__001.npz.x1y2.part").write_bytes(b"partial")
    assert build_cache(recs, cache, cfg, workers=2, progress=False)["computed"] == 0
    assert not list(cache.glob("*.part"))
    # one scan changes, one cache file is lost, the settings change: exactly what is stale is redone
    _write_body_scan(tmp_path / "scans" / "001.ply", default_body, np.zeros(72), np.zeros(3))
    np.savez(tmp_path / "scans" / "001.npz", pose=np.zeros(72), trans=np.zeros(3), sequence=np.str_("s"), frame=1)
    r["files"][2].unlink()
    assert build_cache(open_dataset(tmp_path), cache, cfg, workers=1, progress=False)["computed"] == 2
    assert build_cache(open_dataset(tmp_path), cache, SamplingConfig(surface=400, per_sigma=400),
                       workers=1, progress=False)["computed"] == 3
    # where the cache cannot be made (a read-only dataset; here a file in its place): said with --cache
    (tmp_path / "blocked").write_text("")
    with pytest.raises(DatasetError, match=r"blocked/c: the samples cannot be cached there \(.*\); pass --cache DIR"):
        build_cache(recs, tmp_path / "blocked" / "c", cfg, workers=1, progress=False)


def test_a_scans_samples_do_not_depend_on_what_else_is_cached_with_it(tmp_path, default_body, rng):
    """Samples were seeded by the scan's place in the list being cached, which its key did not hold:
    a cache made in shards (``ngif train --shard``), or before a scan was added or removed, held
    other samples under the same keys, and one seed trained differently from one cache to the next
    (a review's finding). Each scan's seed comes from its own key now."""
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    _posed_scans(tmp_path / "scans", default_body, rng, 3)
    cfg = SamplingConfig(surface=300, per_sigma=300, uniform=200)
    recs = open_dataset(tmp_path)
    whole = build_cache(recs, tmp_path / "whole", cfg, workers=1, progress=False)["files"]
    for part in (recs[1:], recs[2:], recs[::2]):  # a scan removed, a shard of every other one
        parted = build_cache(part, tmp_path / "part", cfg, workers=1, progress=False)["files"]
        for p in parted:
            a, b = np.load(p), np.load(next(w for w in whole if w.name == p.name))
            assert str(a["key"]) == str(b["key"])
            for name in ("surface_points", "near0_points", "near1_sdf", "uniform_points"):
                np.testing.assert_array_equal(a[name], b[name], err_msg=f"{p.name} {name}")
        import shutil
        shutil.rmtree(tmp_path / "part")


def test_pool_workers_on_one_thread_sample_what_one_process_on_all_cores_samples(tmp_path, default_body, rng):
    """build_cache's pool runs each process on one thread (sampling.one_thread: igl, scipy, BLAS);
    the samples are those of a single process using every core, to the bit."""
    from training.data.cache import build_cache
    from training.data.sampling import SamplingConfig
    _posed_scans(tmp_path / "scans", default_body, rng, 2)
    cfg = SamplingConfig(surface=600, per_sigma=3000, uniform=3000)
    recs = open_dataset(tmp_path)
    pooled = build_cache(recs, tmp_path / "pooled", cfg, workers=2, progress=False)["files"]
    alone = build_cache(recs, tmp_path / "alone", cfg, workers=1, progress=False)["files"]
    for a, b in zip(pooled, alone):
        za, zb = np.load(a), np.load(b)
        assert sorted(za.files) == sorted(zb.files)
        for key in za.files:
            np.testing.assert_array_equal(za[key], zb[key], err_msg=f"{a.name}: {key}")


def test_cache_survives_a_killed_run(tmp_path, default_body, rng):
    """Kill a sampling run mid-way (SIGKILL); the next run computes only what is missing."""
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    from training.data.cache import build_cache, stored_key
    from training.data.sampling import SamplingConfig
    n = 6
    for k in range(n):
        pose = rng.normal(scale=0.15, size=72)
        _write_body_scan(tmp_path / "scans" / f"{k:03d}.ply", default_body, pose, np.zeros(3))
        np.savez(tmp_path / "scans" / f"{k:03d}.npz", pose=pose, trans=np.zeros(3), sequence=np.str_("s"), frame=k)
    cache = tmp_path / "cache"
    code = ("from pathlib import Path; from training.data.cache import build_cache; "
            "from training.data.sampling import SamplingConfig; from training.data.scans import open_dataset; "
            f"build_cache(open_dataset(Path({str(tmp_path)!r})), Path({str(cache)!r}), "
            "SamplingConfig(surface=30000, per_sigma=30000), workers=1, progress=False)")
    repo = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=repo)

    def finished() -> list[Path]:  # whole, readable cache files: what the next run may trust
        return [p for p in cache.glob("s__*.npz") if stored_key(p)]

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(finished()) < 2 and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = finished()
    assert all(p.name.startswith("s__") for p in cache.glob("*.npz"))  # no temporary looks finished
    assert 2 <= len(done_before) < n, "the run finished before it could be killed"
    r = build_cache(open_dataset(tmp_path), cache, SamplingConfig(surface=30000, per_sigma=30000),
                    workers=1, progress=False)
    assert r["computed"] == n - len(done_before) and r["up_to_date"] == len(done_before)
    assert all(stored_key(p) for p in r["files"]) and not list(cache.glob(".*.part"))


def test_pool_workers_take_the_systems_default_signals():
    """``ngif`` handles SIGTERM in Python (a recording keeps what it made); a forked pool worker
    inherited that handler, which runs only when the interpreter gets control, so a worker held in C
    code ignored the pool's terminate() and ``ngif synth``'s pool exit hung to the test's timeout
    (CI, twice in a day). The synthesis and sampling pools' workers start with the default."""
    import signal
    from multiprocessing import get_context

    from training.data.cache import _worker_start
    from training.workers import default_signals
    previous = signal.signal(signal.SIGTERM, lambda *a: None)
    try:
        # (without the initializer a worker has the parent's handler, which is not picklable back, and
        # ignores the pool's terminate(): such a pool left a worker that hung this process's exit)
        for start in (default_signals, _worker_start):
            with get_context("fork").Pool(1, initializer=start) as pool:
                assert pool.apply(signal.getsignal, (signal.SIGTERM,)) == signal.SIG_DFL
                assert pool.apply(signal.getsignal, (signal.SIGHUP,)) == signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, previous)

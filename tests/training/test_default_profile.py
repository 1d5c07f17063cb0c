"""The bundled default profile: it loads under ``--profile default``, says how it was made, and
models the default subject on a walk frame it never trained on."""
import json

import pytest

from app.cli import main
from runtime.bundled import PROFILES
from runtime.profile import load_profile


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_the_bundled_profile_says_how_it_was_made(name):
    prof = load_profile(name)
    meta = prof.meta
    assert PROFILES[name].stat().st_size < 5 * 2 ** 20  # a few MB at most
    assert meta["command"].startswith("ngif train ") and meta["subject"]["name"] == "default"
    assert (PROFILES[name].parent / f"{PROFILES[name].stem}.PROVENANCE.md").exists()
    assert all(c.startswith("ngif synth --subject default") for c in meta["data"]["made_by"].values())
    assert set(meta["data"]["made_by"]) == set(meta["data"]["folders"])
    ev = meta["evaluation"]
    assert ev["command"].startswith("ngif eval ") and ev["frames"] > 0 and ev["mean"]["p2s_mm"] > 0


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_the_bundled_profile_models_an_unseen_walk_frame(name, tmp_path, capsys):
    data = tmp_path / "walk"
    assert main(["synth", "--subject", "default", "--motion", "default", "--start", "500", "--frames", "1",
                 "--workers", "1", "--out", str(data), "--json"]) == 0
    capsys.readouterr()
    assert main(["eval", "--profile", name, "--data", str(data), "--resolution", "128",
                 "--samples", "20000", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 1 and res["skipped_trained_frames"] == 0
    # Generous against the shipped figures (about 2 mm and 0.95 on the walk at 256 cells): this
    # catches a profile that no longer matches the runtime or the body, not a small regression.
    assert res["mean"]["p2s_mm"] < 6.0 and res["mean"]["iou"] > 0.88, res["mean"]


def test_bench_field_times_the_bundled_profile_and_untrained_sizes(capsys):
    assert main(["bench", "field", "--points", "4096", "--chunk", "2048", "--repeat", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["profile"].endswith("default_profile.ngif") and res["sdf_points_per_s"] > 0
    assert main(["bench", "field", "--set", "model.sdf_net.width=48", "--set", "model.deform_net.depth=2",
                 "--points", "4096", "--chunk", "2048", "--repeat", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["profile"] == "untrained" and res["settings"] == ["--set model.sdf_net.width=48",
                                                                  "--set model.deform_net.depth=2"]
    assert res["sdf_points_per_s"] > 0 and res["normal_points_per_s"] > 0
    assert main(["bench", "field", "--set", "model.sdf_net.widht=48"]) == 2
    assert "widht" in capsys.readouterr().err


def test_the_bundled_profiles_normal_head_gives_its_normal_path(walk_seq):
    """On a walk frame, f_norm on the SDF pass's blend weights and offsets interpolated at each vertex
    (the runtime's default) agrees with the whole normal path run at the vertex: f_norm's own
    sensitivity makes a few vertices differ, not most (features swapped or misread would)."""
    import numpy as np

    from runtime.field import SubjectField
    from runtime.surface import SurfaceConfig, frame_surface
    prof = load_profile("default")
    assert prof.has_normal_head
    fld = SubjectField(prof)
    fld.set_frame(walk_seq.poses[300], walk_seq.trans[300])
    mesh, _ = frame_surface(fld, SurfaceConfig(resolution=128))
    exact = fld.normals(mesh.vertices)
    angle = np.degrees(np.arccos(np.clip((exact * mesh.normals).sum(1), -1.0, 1.0)))
    # (0.13 deg median, 3.7 deg at the 95th percentile here)
    assert len(angle) > 10000 and np.median(angle) < 0.5 and np.percentile(angle, 95) < 6.0, \
        (np.median(angle), np.percentile(angle, 95))

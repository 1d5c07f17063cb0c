"""The bundled default profile: it loads under ``--profile default``, says how it was made, and
models the default subject on a walk frame it never trained on."""
import json

from app.cli import main
from runtime.bundled import PROFILES
from runtime.profile import load_profile


def test_the_bundled_profile_says_how_it_was_made():
    prof = load_profile(PROFILES["default"])
    meta = prof.meta
    assert PROFILES["default"].stat().st_size < 5 * 2 ** 20  # a few MB at most
    assert meta["command"].startswith("ngif train ") and meta["subject"]["name"] == "default"
    assert all(c.startswith("ngif synth --subject default") for c in meta["data"]["made_by"].values())
    assert set(meta["data"]["made_by"]) == set(meta["data"]["folders"])
    ev = meta["evaluation"]
    assert ev["command"].startswith("ngif eval ") and ev["frames"] > 0 and ev["mean"]["p2s_mm"] > 0


def test_the_bundled_profile_models_an_unseen_walk_frame(tmp_path, capsys):
    data = tmp_path / "walk"
    assert main(["synth", "--subject", "default", "--motion", "default", "--start", "500", "--frames", "1",
                 "--workers", "1", "--out", str(data), "--json"]) == 0
    capsys.readouterr()
    assert main(["eval", "--profile", "default", "--data", str(data), "--resolution", "128",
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

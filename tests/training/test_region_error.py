"""scripts/region_error.py: splits a prediction's error between the synthetic skirt and the rest."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "region_error.py"), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)


def test_region_error_finds_an_error_put_on_the_skirt(tmp_path, capsys):
    """The truth itself as the prediction is 0 mm everywhere; the same mesh with its skirt pushed
    out by 2 cm is wrong on the skirt only, and every sample beyond 1 cm is the skirt's."""
    from app.cli import main
    from runtime.body import load_body_model
    from training.data.meshio import load_mesh, save_mesh
    from training.data.synth.clothed import ClothedSubject
    from training.data.synth.subjects import get_subject
    data = tmp_path / "one"
    assert main(["synth", "--subject", "default", "--motion", "default", "--start", "40", "--frames", "1",
                 "--workers", "1", "--out", str(data), "--json"]) == 0
    capsys.readouterr()
    z = np.load(data / "scans" / "000000.npz")
    v, f = load_mesh(data / "gt" / "000000.ply")
    name = f"{z['sequence']}_{int(z['frame']):06d}.ply"
    same, moved = tmp_path / "same", tmp_path / "moved"
    save_mesh(same / name, v, f)
    posed = ClothedSubject(get_subject("default"), load_body_model()).pose(z["pose"], z["trans"])
    on_skirt = np.abs(posed.skirt_sdf(v)) < 0.001
    assert 0.05 < on_skirt.mean() < 0.6
    centre = v[on_skirt].mean(0)
    out = v.copy()
    radial = v[on_skirt] - centre
    radial[:, 1] = 0.0
    out[on_skirt] += 0.02 * radial / np.linalg.norm(radial, axis=1, keepdims=True)
    save_mesh(moved / name, out, f)
    a = _run("--meshes", same, "--data", data, "--samples", 20000, "--json")
    assert a.returncode == 0, a.stderr[-2000:]
    ra = json.loads(a.stdout)
    assert ra["frames"] == 1 and ra["skirt_mm"] < 0.05 and ra["rest_mm"] < 0.05 and ra["far_fraction"] == 0.0
    b = _run("--meshes", moved, "--data", data, "--samples", 20000, "--json")
    assert b.returncode == 0, b.stderr[-2000:]
    rb = json.loads(b.stdout)
    assert rb["skirt_mm"] > 5.0 and rb["rest_mm"] < 2.0 and rb["far_share_on_skirt"] > 0.9, rb
    bad = _run("--meshes", tmp_path / "none", "--data", data)
    assert bad.returncode != 0 and "no .ply meshes" in bad.stderr
    bad = _run("--meshes", same, "--data", tmp_path)  # not a synth folder
    assert bad.returncode == 2 and "no subject.json" in bad.stderr and "Traceback" not in bad.stderr
    # a band that labels nothing the skirt's: no figure for the skirt, not a crash
    c = _run("--meshes", same, "--data", data, "--samples", 5000, "--skirt-band", 0)
    assert c.returncode == 0 and " - " in c.stdout, c.stderr[-2000:]

"""scripts/capacity_probe.py: fits one frame and scores it by the evaluation protocol."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_capacity_probe_fits_one_frame_and_scores_it(tmp_path, capsys):
    from app.cli import main
    assert main(["synth", "--subject", "default", "--motion", "default", "--frames", "1", "--workers", "1",
                 "--out", str(tmp_path / "one"), "--json"]) == 0
    capsys.readouterr()
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "capacity_probe.py"), "--data", str(tmp_path / "one"),
                          "--steps", "150", "--points", "20000", "--samples", "5000", "--resolution", "96",
                          "--width", "32", "--json"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    res = json.loads(run.stdout.strip().splitlines()[-1])
    assert res["width"] == 32 and res["steps"] == 150
    assert 0.0 < res["p2s_mm"] < 100.0 and 0.0 <= res["iou"] <= 1.0 and 0.0 <= res["fscore"] <= 1.0
    bad = subprocess.run([sys.executable, str(ROOT / "scripts" / "capacity_probe.py"), "--data", str(tmp_path / "one"),
                          "--frame", "5"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert bad.returncode != 0 and "--frame: 5 is not one of the 1 meshes" in bad.stderr

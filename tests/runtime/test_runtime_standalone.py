"""The runtime package on its own: no torch (or training, or app) imported, and a frame of the bundled
profile meshed through the frame loop's producer, in a fresh interpreter where importing torch fails."""
import json
import subprocess
import sys

SCRIPT = r'''
import builtins, json, sys
real_import = builtins.__import__
def guarded(name, *a, **k):
    if name.split(".")[0] in ("torch", "training", "app"):
        raise ImportError(f"blocked for this test: {name}")
    return real_import(name, *a, **k)
builtins.__import__ = guarded
from runtime.field import SubjectField
from runtime.poses import open_motion
from runtime.poses.model_assets import DEFAULT_MOTION_PATH
from runtime.profile import load_profile
from runtime.stream import run_sequence, surface_producer
from runtime.surface import SurfaceConfig, SurfaceExtractor
fld = SubjectField(load_profile("default"))
seq = open_motion(DEFAULT_MOTION_PATH)
ex = SurfaceExtractor(fld, SurfaceConfig(resolution=48, levels=3))
out = [dict(v=len(r.mesh.vertices), f=len(r.mesh.faces), q=r.queries, t=sorted(r.timings))
       for r in run_sequence(seq, surface_producer(ex), [0, 4])]
print(json.dumps({"frames": out, "torch": "torch" in sys.modules}))
'''


def test_runtime_runs_a_frame_without_torch():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["torch"] is False
    for fr in res["frames"]:
        assert fr["f"] > 1000 and fr["v"] > 500 and fr["q"] > 0
        assert fr["t"] == ["field", "grid", "mesh", "normals", "pose"]

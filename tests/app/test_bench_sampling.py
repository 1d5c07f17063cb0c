"""``ngif bench sampling`` on a scan folder: ``--scans`` takes an evenly spaced share of its scans."""
import json

import numpy as np

from app.cli import main
from runtime.body import pose_body
from training.data.meshio import save_mesh


def test_bench_sampling_times_an_even_share_of_a_folder(tmp_path, capsys, default_body, walk_seq):
    root = tmp_path / "scans"
    for k, i in enumerate((0, 100, 200)):
        pb = pose_body(default_body, walk_seq.poses[i], None, walk_seq.trans[i])
        save_mesh(root / f"{k:03d}.ply", pb.vertices[0], default_body.faces)
        np.savez(root / f"{k:03d}.npz", pose=walk_seq.poses[i], trans=walk_seq.trans[i])
    assert main(["bench", "sampling", str(root), "--scans", "2", "--points", "300", "--workers", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["scans"] == 2 and res["computed"] == 2
    assert res["points_per_scan"] == 300 * 3 + 10000  # surface, two sigmas, and the uniform set
    assert res["scans_per_second"] > 0 and res["points_per_second"] > 0

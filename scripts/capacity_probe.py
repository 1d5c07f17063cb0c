"""How well can an f_CSDF-sized network fit ONE static frame? A capacity probe for issue 8.

The network of the profile's canonical SDF (positional encoding, width x depth, DeepSDF skip,
LeakyReLU), with no pose input and no un-posing, is fitted to the signed distance of one ground-
truth mesh in posed space, then scored by the protocol of ``ngif eval`` (Point2Surface, IoU,
F-score at 1 cm) on the same frame. What it reaches is an upper bound for the whole model at that
size: Neural-GIF must in addition represent every pose through the same network.

    .venv/bin/python scripts/capacity_probe.py --data data/test-walk --frame 0 --width 128
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[-1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="a folder ngif synth wrote (its gt/ meshes)")
    ap.add_argument("--frame", type=int, default=0, help="which gt mesh (sorted order; default: %(default)s)")
    ap.add_argument("--width", type=int, default=128, help="units per hidden layer (default: %(default)s)")
    ap.add_argument("--depth", type=int, default=4, help="hidden layers (default: %(default)s)")
    ap.add_argument("--freqs", type=int, default=8, help="positional-encoding frequencies (default: %(default)s)")
    ap.add_argument("--steps", type=int, default=6000, help="Adam steps (default: %(default)s)")
    ap.add_argument("--batch", type=int, default=16384, help="points per step (default: %(default)s)")
    ap.add_argument("--points", type=int, default=400_000,
                    help="training points per kind (near at 3 mm, 1 cm, 10 cm; on the surface; half as many "
                         "uniform) (default: %(default)s)")
    ap.add_argument("--resolution", type=int, default=256, help="mesh cells along the longest side (default: %(default)s)")
    ap.add_argument("--samples", type=int, default=100_000, help="evaluation samples (default: %(default)s)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from training.data.meshio import load_mesh
    from training.data.sampling import sample_surface, signed_distance
    from training.evaluate.metrics import MetricsConfig, frame_metrics
    from training.model.config import MLPConfig
    from training.model.networks import MLP, encoding_dim, positional_encoding
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    meshes = sorted((a.data / "gt").glob("*.ply"))
    if not meshes:
        raise SystemExit(f"{a.data}/gt: no meshes (expected a folder ngif synth wrote)")
    if not 0 <= a.frame < len(meshes):
        raise SystemExit(f"--frame: {a.frame} is not one of the {len(meshes)} meshes in {a.data}/gt")
    v, f = load_mesh(meshes[a.frame])[:2]
    rng = np.random.default_rng(0)
    # samples like training's (near the surface at 1 cm and 10 cm, uniform in the padded box), more of them
    n = a.points
    near = [sample_surface(v, f, n, rng)[0] + rng.normal(scale=s, size=(n, 3)) for s in (0.003, 0.01, 0.1)]
    lo, hi = v.min(0) - 0.1, v.max(0) + 0.1
    P = np.concatenate([*near, rng.uniform(lo, hi, size=(n // 2, 3))])
    S = signed_distance(P, v, f)[0]
    surf = sample_surface(v, f, n, rng)[0]
    centre = v.mean(0)
    Pt = torch.as_tensor(P - centre, dtype=torch.float32)
    St = torch.as_tensor(S, dtype=torch.float32)
    Ut = torch.as_tensor(surf - centre, dtype=torch.float32)
    net = MLP(encoding_dim(a.freqs), 1, MLPConfig(width=a.width, depth=a.depth, skips=(a.depth // 2,)))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, a.steps, eta_min=1e-5)
    t0 = time.perf_counter()
    bar = tqdm(range(a.steps), desc="fit", unit="step", mininterval=1.0)
    for _ in bar:
        i = torch.randint(0, len(Pt), (a.batch,))
        j = torch.randint(0, len(Ut), (a.batch // 4,))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            d = net(positional_encoding(Pt[i], a.freqs))[:, 0].float()
            z = net(positional_encoding(Ut[j], a.freqs))[:, 0].float()
        loss = (d - St[i]).clamp(-0.1, 0.1).abs().mean() + z.abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{float(loss):.5f}", refresh=False)
    fit_s = time.perf_counter() - t0

    @torch.no_grad()
    def sdf(p: np.ndarray) -> np.ndarray:
        out = [net(positional_encoding(torch.as_tensor(p[k:k + 65536] - centre, dtype=torch.float32), a.freqs))[:, 0]
               for k in range(0, len(p), 65536)]
        return torch.cat(out).numpy()

    from skimage.measure import marching_cubes
    h = float((hi - lo).max()) / a.resolution
    axes = [np.arange(lo[c], hi[c] + h, h) for c in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    vol = sdf(grid).reshape(len(axes[0]), len(axes[1]), len(axes[2]))
    mv, mf, _, _ = marching_cubes(vol, 0.0, spacing=(h, h, h))
    m = frame_metrics(v, f, mv + lo, mf, sdf, MetricsConfig(surface_samples=a.samples, iou_samples=a.samples,
                                                            normal_samples=0))
    res = {"mesh": str(meshes[a.frame]), "width": a.width, "depth": a.depth, "freqs": a.freqs, "steps": a.steps,
           "fit_seconds": round(fit_s, 1), "cell_mm": round(1000 * h, 2),
           **{k: round(float(m[k]), 4) for k in ("p2s_mm", "chamfer_mm", "iou", "iou_near", "fscore")}}
    print(json.dumps(res) if a.json else
          f"{res['mesh']}: {a.depth}x{a.width}, PE{a.freqs}, {a.steps} steps ({res['fit_seconds']} s): P2S "
          f"{res['p2s_mm']} mm, Chamfer {res['chamfer_mm']} mm, IoU {res['iou']} (near {res['iou_near']}), "
          f"F@1cm {100 * res['fscore']:.1f} % (mesh at {res['cell_mm']} mm cells)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

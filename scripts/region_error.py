"""Where is a profile wrong? The distance from the truth's surface to the predicted mesh, split
between the synthetic subject's skirt and the rest of its surface.

Reads the meshes ``ngif eval --mesh-dir DIR`` wrote (``SEQUENCE_FRAME.ply``) and the ground truth
of the ``ngif synth`` folder they came from. Each truth sample is on the skirt when the subject's
analytic skirt surface passes within ``--skirt-band`` of it (``PosedSubject.skirt_sdf``). Per
frame and over all frames: the share of the truth's area on the skirt, the mean distance there and
elsewhere, and how much of the truth lies farther than 1 cm from the prediction (F-score's recall
side) on the skirt and elsewhere. Per frame ``*_far_share`` counts a part's far samples against
all the frame's samples; over all frames ``*_far_of_part`` counts them against the part's own,
``far_fraction`` all far samples against all samples and ``far_share_on_skirt`` the skirt's share
of the far samples.

    .venv/bin/ngif eval --profile default --data data/default-walk --frames 4 --include-trained --mesh-dir out/m
    .venv/bin/python scripts/region_error.py --meshes out/m --data data/default-walk
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 2)[-1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=Path, required=True, help="the --mesh-dir of an ngif eval run")
    ap.add_argument("--data", type=Path, required=True, help="the ngif synth folder those frames came from")
    ap.add_argument("--samples", type=int, default=100_000, help="truth samples per frame (default: %(default)s)")
    ap.add_argument("--skirt-band", type=float, default=0.003,
                    help="metres: a sample is the skirt's when the skirt surface is this near (default: %(default)s)")
    ap.add_argument("--tau", type=float, default=0.01, help="the F-score threshold, metres (default: %(default)s)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args(argv)

    import igl

    from runtime.body import load_body_model
    from training.data.meshio import load_mesh
    from training.data.sampling import sample_surface
    from training.data.synth.clothed import ClothedSubject
    from training.data.synth.subjects import get_subject

    meshes = sorted(a.meshes.glob("*.ply"))
    if not meshes:
        ap.error(f"{a.meshes}: no .ply meshes (run ngif eval with --mesh-dir)")
    if a.samples <= 0:
        ap.error(f"--samples: expected a positive count, got {a.samples}")
    if not (a.data / "subject.json").is_file():
        ap.error(f"{a.data}: no subject.json (expected a folder ngif synth wrote)")
    meta = json.loads((a.data / "subject.json").read_text())
    name = meta["subject"]["name"]
    try:
        subject = get_subject(name)
    except (KeyError, ValueError) as e:
        ap.error(f"{a.data}/subject.json: {e}")
    if json.loads(json.dumps(subject.to_dict())) != meta["subject"]:
        ap.error(f"{a.data}/subject.json: subject {name!r} differs from today's definition of it")
    if subject.skirt is None:
        ap.error(f"subject {name!r} has no skirt")
    clothed = ClothedSubject(subject, load_body_model())
    scans = {}
    for npz in sorted((a.data / "scans").glob("*.npz")):
        z = np.load(npz)
        key = f"{z['sequence']}_{int(z['frame']):06d}"
        # ngif eval names a mesh SEQUENCE_FRAME, or FOLDER_SEQUENCE_FRAME when given several --data
        scans[key] = scans[f"{a.data.name}_{key}"] = (npz.stem, z["pose"], z["trans"])
    rng = np.random.default_rng(0)
    rows, acc = [], {"skirt": [], "rest": []}
    for ply in meshes:
        if ply.stem not in scans:
            ap.error(f"{ply}: no scan of {a.data} has this sequence and frame")
        stem, pose, trans = scans[ply.stem]
        if not (a.data / "gt" / f"{stem}.ply").is_file():
            ap.error(f"{a.data}/gt/{stem}.ply: missing (the clean truth of scan {stem})")
        gv, gf = load_mesh(a.data / "gt" / f"{stem}.ply")
        pv, pf = load_mesh(ply)
        pts, _, _ = sample_surface(gv, gf, a.samples, rng)
        d = np.sqrt(igl.point_mesh_squared_distance(pts, pv.astype(np.float64), pf.astype(np.int64))[0])
        skirt = np.abs(clothed.pose(pose, trans).skirt_sdf(pts)) < a.skirt_band
        row = {"frame": ply.stem, "skirt_area_share": float(skirt.mean())}
        for part, m in (("skirt", skirt), ("rest", ~skirt)):
            acc[part].append(d[m])
            row[f"{part}_mm"] = float(d[m].mean() * 1e3) if m.any() else None
            row[f"{part}_far_share"] = float((d[m] > a.tau).sum() / len(d))  # of all the frame's samples
        rows.append(row)
    d_part = {p: np.concatenate(v) for p, v in acc.items()}
    mean_mm = {p: float(v.mean() * 1e3) if len(v) else None for p, v in d_part.items()}
    far = {p: float(np.mean(v > a.tau)) if len(v) else None for p, v in d_part.items()}
    total_far = sum(float((v > a.tau).sum()) for v in d_part.values())
    n_all = sum(len(v) for v in d_part.values())
    summary = {"frames": len(rows), "skirt_area_share": float(np.mean([r["skirt_area_share"] for r in rows])),
               "skirt_mm": mean_mm["skirt"], "rest_mm": mean_mm["rest"],
               "skirt_far_of_part": far["skirt"], "rest_far_of_part": far["rest"],
               "far_share_on_skirt": float((d_part["skirt"] > a.tau).sum() / max(total_far, 1)),
               "far_fraction": total_far / n_all, "tau_m": a.tau, "per_frame": rows}
    if a.json:
        print(json.dumps(summary, indent=1))
        return 0
    print(f"{'frame':28s} {'skirt area':>10s} {'skirt mm':>9s} {'rest mm':>8s} {'>tau skirt':>11s} {'>tau rest':>10s}")
    mm = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731  (a part with no samples)
    for r in rows:
        print(f"{r['frame']:28s} {r['skirt_area_share']:10.1%} {mm(r['skirt_mm']):>9s} {mm(r['rest_mm']):>8s} "
              f"{r['skirt_far_share']:11.2%} {r['rest_far_share']:10.2%}")
    print(f"all {len(rows)} frames: the skirt is {summary['skirt_area_share']:.1%} of the truth's area, "
          f"{mm(summary['skirt_mm'])} mm from the prediction there against {mm(summary['rest_mm'])} elsewhere; "
          f"{summary['far_fraction']:.2%} of the truth is farther than {a.tau * 100:g} cm, "
          f"{summary['far_share_on_skirt']:.0%} of that on the skirt")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

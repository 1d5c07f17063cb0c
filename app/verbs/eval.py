"""``ngif eval``: a profile against datasets with ground truth (Point2Surface, Chamfer, IoU, F-score)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.verbs.common import UsageError, add_json_flag, bounded, emit, image_path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "eval", help="evaluate a profile on held-out scans (Point2Surface, Chamfer, IoU, F-score)",
        description="Evaluate a subject profile through onnxruntime (the graphs the runtime runs) on datasets with "
                    "ground truth: the surface is extracted with the coarse-to-fine grid, then compared with the "
                    "truth (Point2Surface, Chamfer, IoU, F-score at 1 cm: README, \"Evaluation\"). Frames whose pose the profile trained on are skipped.")
    p.add_argument("--profile", default="default", help="profile file or bundled name (default: %(default)s)")
    p.add_argument("--data", type=Path, action="append", required=True, metavar="DIR",
                   help="dataset folder (ngif synth output keeps the clean truth in gt/); repeat for several")
    p.add_argument("--resolution", type=bounded(int, 16, 2048), default=256,
                   help="grid cells along the longest axis of the posed bounds (default: %(default)s)")
    p.add_argument("--frames", type=bounded(int, 0), default=0, help="at most N frames per dataset, evenly spaced (0: all)")
    p.add_argument("--samples", type=bounded(int, 1, 10_000_000), default=100_000, help="surface and IoU samples per frame (default: %(default)s)")
    p.add_argument("--mesh-dir", type=Path, default=None,
                   help="also write each predicted mesh (PLY with normals) as SEQUENCE_FRAME.ply; a folder holding "
                        "an earlier evaluation's meshes is refused without --force")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --out report and --preview image, and the meshes of an earlier "
                        "evaluation in --mesh-dir (removed when the first new one is written)")
    p.add_argument("--preview", type=image_path(), default=None, metavar="PNG",
                   help="predicted meshes coloured by distance to the truth, beside the truth, front and side")
    p.add_argument("--include-trained", action="store_true",
                   help="also evaluate frames the profile trained on (not for reporting)")
    p.add_argument("--body", type=Path, default=None, help="SMPL-format body (CAPE data, nearest-body profiles)")
    p.add_argument("--layout", choices=("folder", "clothseq", "cape"), default=None,
                   help="dataset layout, as ngif train takes it (default: detected)")
    p.add_argument("--scale", type=bounded(float, 0, above=True), default=1.0,
                   help="multiply scan vertices by this, as ngif train does (e.g. 0.001 for mm)")
    p.add_argument("--body-bands", type=_bands, default=(0.01, 0.025), metavar="MM,MM|none",
                   help="also split Point2Surface by how far the truth lies from the posed body: band edges "
                        "in mm, increasing (default: 10,25, so 0-10, 10-25 and past 25 mm: where the clothes "
                        "follow the body and where they leave it); none: no split")
    p.add_argument("--write-profile", action="store_true",
                   help="store the mean figures in the profile's metadata (evaluation)")
    p.add_argument("--out", type=Path, default=None, metavar="JSON",
                   help="write the full report (every frame) here; an existing file is refused without --force")
    add_json_flag(p)
    p.set_defaults(func=run)


def _bands(text: str) -> tuple[float, ...]:
    """``--body-bands``: ``10,25`` (mm) -> (0.01, 0.025) metres; ``none`` -> ()."""
    from training.evaluate.metrics import body_band_keys
    if str(text).strip().lower() == "none":
        return ()
    try:
        bands = tuple(float(t) / 1000 for t in str(text).split(",") if t.strip())
        if not bands:
            raise ValueError("no edges")
        body_band_keys(bands)  # the one check of the edges
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected increasing positive millimetres like 10,25 (or none), got {text!r}") from None
    return bands


def run(args: argparse.Namespace) -> int:
    from runtime.surface import SurfaceConfig
    from training.evaluate.metrics import MetricsConfig, body_band_keys
    from training.evaluate.run import HEADLINE, MESH_INDEX, EvalConfig, evaluate
    from runtime.fileio import check_writable, save_json
    # before the evaluation, so a bad path loses none of it
    for flag, path in (("--out", args.out), ("--preview", args.preview)):
        if path is None:
            continue
        if path.exists() and not path.is_dir() and not args.force:  # an earlier report took minutes to make
            raise UsageError(f"{flag} {path} exists (--force to overwrite, or {flag} elsewhere)")
        check_writable(path, make_folder=True)
    if args.mesh_dir is not None:
        check_writable(args.mesh_dir / "mesh.ply", make_folder=True)
    cfg = EvalConfig(surface=SurfaceConfig(resolution=args.resolution),
                     metrics=MetricsConfig(surface_samples=args.samples, iou_samples=args.samples,
                                           body_bands=args.body_bands),
                     max_frames=args.frames, include_trained=args.include_trained,
                     preview_frames=4 if args.preview else 0)
    res = evaluate(args.profile, args.data, cfg, mesh_dir=args.mesh_dir, body_path=args.body, progress=not args.json,
                   layout=args.layout, scale=args.scale, replace_meshes=args.force)
    preview = res.pop("preview")
    res["command"] = args.command_line
    if args.preview:
        res["preview_png"] = str(render_preview(preview, args.preview, res))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)  # check_writable made sure it can be
        save_json(args.out, res)
    if args.write_profile:
        from runtime.profile import update_profile_meta
        update_profile_meta(res["profile"], {"evaluation": {
            "data": res["data"], "frames": res["frames"], "resolution": res["resolution"],
            "mean": {k: round(res["mean"][k], 5) for k in HEADLINE if k in res["mean"]},
            "sequences": {s: {k: round(v[k], 5) for k in ("frames",) + HEADLINE if k in v}
                          for s, v in res["sequences"].items()},
            "command": args.command_line}})
    m = res["mean"]
    lines = [f"{res['profile']} on {res['frames']} frames at {res['resolution']} cells "
             f"({res['mean_grid_spacing_mm']} mm); {res['skipped_trained_frames']} training frames skipped",
             f"  {'sequence':28s} {'frames':>6s} {'P2S mm':>8s} {'Chamfer':>8s} {'IoU':>7s} {'IoU near':>8s} "
             f"{'F@1cm':>7s} {'normal':>7s}"]
    rows = list(res["sequences"].items()) + [("mean", {"frames": res["frames"], **m})]
    for name, v in rows:
        lines.append(f"  {name:28s} {v['frames']:6d} {v['p2s_mm']:8.2f} {v['chamfer_mm']:8.2f} {v['iou']:7.4f} "
                     f"{v['iou_near']:8.4f} {100 * v['fscore']:6.2f}% {v.get('normal_error_deg', float('nan')):6.1f}°")
    bands = [(f"{1000 * lo:g}-{1000 * hi:g} mm" if np.isfinite(hi) else f"past {1000 * lo:g} mm",
              m[f"p2s_body_{name}_mm"], m[f"share_body_{name}"])
             for lo, hi, name in body_band_keys(args.body_bands) if f"p2s_body_{name}_mm" in m]
    if bands:
        lines.append("  Point2Surface by the truth's distance from the body (share of the area): "
                     + "; ".join(f"{label} {v:.2f} mm ({100 * sh:.0f} %)" for label, v, sh in bands))
    if "preview_png" in res:
        lines.append(f"  preview: {res['preview_png']}")
    if args.mesh_dir is not None:
        lines.append(f"  meshes: {args.mesh_dir} ({res['frames']} PLY, listed in {args.mesh_dir / MESH_INDEX})")
    if args.out:
        lines.append(f"  report: {args.out}")
    emit(res, args.json, "\n".join(lines))
    return 0


def error_colors(err_mm: np.ndarray, top_mm: float = 10.0) -> np.ndarray:
    """(V,) mm -> (V, 3): grey-blue at 0, through yellow, to red at ``top_mm`` and beyond."""
    t = np.clip(err_mm / top_mm, 0, 1)[:, None]
    a, b, c = np.array([0.62, 0.68, 0.80]), np.array([0.95, 0.80, 0.25]), np.array([0.85, 0.15, 0.10])
    return np.where(t < 0.5, a + (b - a) * (2 * t), b + (c - b) * (2 * t - 1))


def render_preview(frames, png: Path, res: dict) -> Path:
    from app.render.camera import facing_yaw, frame_box
    from app.render.renderer import MeshItem, Scene
    from app.render.sheet import Panel, render_sheet, save_png
    panels = []
    for fr in frames:
        gv, gf = fr.truth
        pred = Scene(meshes=[MeshItem(fr.mesh.vertices, fr.mesh.faces, fr.mesh.normals,
                                      colors=error_colors(fr.vertex_error_mm))])
        truth = Scene(meshes=[MeshItem(gv, gf, color=(0.7, 0.7, 0.7))])
        lo, hi = np.minimum(gv.min(0), fr.mesh.vertices.min(0)), np.maximum(gv.max(0), fr.mesh.vertices.max(0))
        yaw = facing_yaw(fr.pose) if fr.pose is not None else 0.0  # as ngif synth's sheet: the body's front
        for view, az in (("front", yaw), ("side", yaw + 90)):
            cam = frame_box(lo, hi, az, aspect=0.75)
            panels.append(Panel(pred, cam, f"{fr.id} {view}: P2S {fr.metrics['p2s_mm']:.1f} mm"))
            panels.append(Panel(truth, cam, f"truth {view}"))
    img = render_sheet(panels, tile=(240, 320), cols=4,
                       title=f"{Path(res['profile']).name}: predicted (colour = distance to truth, red >= 10 mm) "
                             f"and truth; mean P2S {res['mean']['p2s_mm']:.2f} mm, IoU {res['mean']['iou']:.4f}")
    return save_png(img, png)

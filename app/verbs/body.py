"""``ngif body``: inspect a body model (and render it), or re-bake the default body."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from app.verbs.common import UsageError, add_json_flag, emit, image_path
from runtime import bundled
from runtime.body.model import DEFAULT_BODY_PATH


def add_parser(sub) -> None:
    p = sub.add_parser("body", help="inspect body models; re-bake the default body",
                       description="Inspect SMPL-format body models (.pkl/.npz) or re-bake the default body.")
    bsub = p.add_subparsers(dest="body_cmd", required=True, metavar="{inspect,bake-default}")
    ip = bsub.add_parser("inspect", help="counts, joints, bone lengths, height; --preview renders it",
                         description="Print a body model's vertex/joint counts, joint names, bone lengths, "
                                     "height and whether it has posedirs/shapedirs.")
    ip.add_argument("file", nargs="?", default=None, metavar="FILE|NAME",
                    help="SMPL-format .pkl or .npz, or a bundled body by name: "
                         f"{bundled.names(bundled.BODIES)} (default: default, {DEFAULT_BODY_PATH.name})")
    ip.add_argument("--preview", type=image_path(), metavar="PNG",
                    help="render front and side views, rest pose and a pose from the bundled walk, with the skeleton")
    ip.add_argument("--motion", type=Path, default=None,
                    help="motion file for the posed views of --preview (default: the bundled CMU walk)")
    ip.add_argument("--frame", type=int, default=None, help="frame of --motion to show (default: widest stride)")
    add_json_flag(ip)
    ip.set_defaults(func=run_inspect)
    bp = bsub.add_parser("bake-default", help="regenerate the default body from anny (needs the [bake] extra)",
                         description="Bake the license-free default body from anny's CC0 MakeHuman data.")
    bp.add_argument("--out", type=Path, default=DEFAULT_BODY_PATH,
                    help="output .npz (default: %(default)s, the body the bundled profiles were trained on: "
                         "replacing it needs --force)")
    bp.add_argument("--force", action="store_true", help="replace an existing --out")
    bp.add_argument("--samples", type=int, default=200, help="phenotype samples for the shape PCA")
    bp.add_argument("--betas", type=int, default=10, help="shape directions kept")
    bp.set_defaults(func=run_bake)


def run_inspect(args: argparse.Namespace) -> int:
    from runtime.body.inspect import describe_body
    from runtime.body.model import load_body_model
    model = load_body_model(args.file)
    info = describe_body(model)
    if args.preview:
        info["preview"] = str(render_body_preview(model, args.preview, args.motion, args.frame))
    lines = [f"{info['source']}",
             f"  vertices {info['vertices']}  faces {info['faces']}  joints {info['joints']}",
             f"  height {info['height_m']:.3f} m   shapedirs: {info['num_betas'] if info['has_shapedirs'] else 'no'}"
             f"   posedirs: {'yes' if info['has_posedirs'] else 'no'}",
             "  joints: " + ", ".join(info["joint_names"]),
             "  bones (m): " + ", ".join(f"{k} {v:.3f}" for k, v in info["bone_lengths_m"].items())]
    if "preview" in info:
        lines.append(f"  preview: {info['preview']}")
    emit(info, args.json, "\n".join(lines))
    return 0


def run_bake(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.force:
        raise UsageError(f"{args.out} exists" + (" (the shipped default body, which the bundled profiles were trained "
                                                   "on)" if args.out.resolve() == DEFAULT_BODY_PATH.resolve() else "")
                         + ": --force to replace it, or --out elsewhere")
    try:
        from training.bodies.anny_default import BakeConfig, bake_default_body
        import anny  # noqa: F401
    except ImportError as e:
        raise UsageError(f"needs the bake extra: scripts/setup.sh --bake, or pip install -e '.[bake]' ({e})") from None
    bake_default_body(BakeConfig(samples=args.samples, num_betas=args.betas), out=args.out)
    print(f"wrote {args.out} and {args.out.with_suffix('.PROVENANCE.md')}")
    return 0


def render_body_preview(model, out: Path, motion: Path | None = None, frame: int | None = None) -> Path:
    """Front and side views of the rest pose and a walk pose, skeleton drawn over the body."""
    from app.render.camera import frame_box
    from app.render.renderer import MeshItem, Scene, SkeletonItem
    from app.render.sheet import Panel, render_sheet, save_png
    from runtime.body.lbs import pose_body
    from runtime.poses import open_motion
    from runtime.poses.model_assets import DEFAULT_MOTION_PATH

    seq = open_motion(motion or DEFAULT_MOTION_PATH, body=model)
    posed_all = pose_body(model, seq.poses, with_vertices=False)
    if frame is None:  # the frame with the widest stride shows the most
        la, ra = posed_all.joints[:, 7], posed_all.joints[:, 8]
        frame = int(np.argmax(np.linalg.norm(la - ra, axis=1)))
    if not 0 <= frame < seq.num_frames:  # it was clamped without a word
        raise UsageError(f"--frame {frame}: {seq.source} has frames 0 to {seq.num_frames - 1}")
    rest = pose_body(model, np.zeros(72))
    pose = seq.poses[frame].copy()
    pose[:3] = 0.0  # face the camera: drop the root orientation for the picture
    posed = pose_body(model, pose)
    tile = (360, 480)
    panels = []
    for name, pb in (("rest", rest), (f"{Path(seq.source).stem} frame {frame}", posed)):
        scene = Scene(meshes=[MeshItem(pb.vertices[0], model.faces)],
                      skeletons=[SkeletonItem(pb.joints[0], model.parents)])
        lo, hi = scene.bounds()
        for view in ("front", "side"):
            panels.append(Panel(scene, frame_box(lo, hi, view, aspect=tile[0] / tile[1]), f"{name} - {view}"))
    img = render_sheet(panels, tile=tile, cols=4, title=f"{Path(model.source).name}: "
                       f"{model.num_vertices} vertices, {len(model.faces)} faces")
    return save_png(img, out)

"""Offscreen recording: a subject animated from a motion file (or held in one pose), optionally on a
turntable, rendered headless (EGL) and encoded to H.264 yuv420p; PNG and PLY sequences besides.

:class:`app.video.VideoWriter` is the video half on its own (the preview window records the screen
with it).

:func:`record` is ``ngif record``'s loop, callable from Python (``ngif demo``): it returns the
summary the verb prints (:func:`summary_text`).
"""
from __future__ import annotations

import math
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from app.video import VIDEO_SUFFIXES, X264_PRESETS, RecordError, VideoWriter, _unlink, partial_path  # noqa: F401
from runtime.fileio import atomic_write, check_writable
from runtime.stream import STAGES as SURFACE_STAGES

FRAME_STAGES = ("render", "encode", "write", "frame")
"""Timed once per video frame: the render, the hand-over to ffmpeg, the PNG/PLY files, and the whole
frame (its mesh included when one was made for it)."""


# ----------------------------------------------------------------------------------------------
# Sequences of files


def save_frame_png(path: str | Path, rgb: np.ndarray) -> Path:
    """(H, W, 3) uint8 -> PNG at ``path``, atomically (a reader never sees half a file), compressed
    lightly: one frame of a sequence (:func:`app.render.sheet.save_png` with the path first, as
    :func:`save_ply` takes it; named apart, as the two orders were easy to mix up)."""
    from app.render.sheet import save_png as save_image
    return save_image(np.ascontiguousarray(rgb), path, compress_level=3)


def save_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None,
             comment: str = "") -> Path:
    """Binary little-endian PLY with per-vertex normals (x y z nx ny nz float32, then the triangles),
    atomically. Normals come from the faces when ``normals`` is None."""
    from runtime.mesh import vertex_normals
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    if normals is None:
        normals = vertex_normals(v, f) if len(f) else np.zeros_like(v)
    n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    if len(n) != len(v):
        raise ValueError(f"{len(n)} normals for {len(v)} vertices")
    header = ["ply", "format binary_little_endian 1.0"]
    header += [f"comment {c}" for c in comment.splitlines() if c.strip()]
    header += [f"element vertex {len(v)}"] + [f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz")]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.hstack([v, n]).astype("<f4")
    tri = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    tri["n"], tri["i"] = 3, f
    with atomic_write(path) as fh:
        # PLY headers are ASCII: a comment naming a file under /home/josé/ is escaped, not an error
        fh.write(("\n".join(header) + "\n").encode("ascii", "backslashreplace"))
        fh.write(vert.tobytes())
        fh.write(tri.tobytes())
    return path


def _frame_files(folder: Path, suffix: str) -> list[Path]:
    """ngif's numbered frames in ``folder`` (frame_NNNNNN.png), not other files named frame_*."""
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob(f"frame_*{suffix}") if re.fullmatch(r"frame_\d{6,}" + re.escape(suffix), p.name))


PARTIAL_FRAMES = "partial"
"""The sub-folder a ``--force`` recording writes its frames into while a frame folder still holds an
earlier recording's: they replace those when the recording ends, and a stopped one leaves both."""


def _check_dir(folder: Path, suffix: str, force: bool, flag: str) -> list[Path]:
    """Refuse a frame folder that is a file, or that holds a sequence without ``force``; returns
    the sequence it holds (before the work starts, and again when the folder is prepared)."""
    if folder.exists() and not folder.is_dir():
        raise RecordError(f"{flag} {folder}: not a folder")
    old = _frame_files(folder, suffix)
    if old and not force:
        raise RecordError(f"{flag} {folder} already holds {len(old)} frame{suffix} files (--force to replace them)")
    return old


def _prepare_dir(folder: Path | None, suffix: str, force: bool, flag: str) -> Path | None:
    """A folder for a frame sequence: refuses one holding a sequence unless ``force``. Returns where
    this recording writes its frames: ``folder`` itself, or with an earlier sequence there its
    :data:`PARTIAL_FRAMES` sub-folder (cleared of an earlier stopped run's frames), so the earlier
    frames stay until the new sequence is whole (:func:`_finish_dir`)."""
    if folder is None:
        return None
    old = _check_dir(folder, suffix, force, flag)
    folder.mkdir(parents=True, exist_ok=True)
    if not old:
        return folder
    stage = folder / PARTIAL_FRAMES
    if stage.exists() and not stage.is_dir():
        raise RecordError(f"{flag} {folder}: {stage} is in the way (a folder for the new frames was wanted there)")
    stage.mkdir(exist_ok=True)
    for p in _frame_files(stage, suffix):
        _unlink(p)
    return stage


def _finish_dir(folder: Path, written: Path, suffix: str) -> None:
    """A whole sequence written into ``written`` replaces the earlier one in ``folder``: the new frames
    are moved in (over the earlier frames of the same number), the earlier frames past the new
    sequence's end removed, and the empty staging folder with them."""
    new = _frame_files(written, suffix)
    names = {p.name for p in new}
    stop = None
    for p in new:  # a Ctrl-C here would leave the folder half one run, half the other: finished first
        try:
            os.replace(p, folder / p.name)
        except KeyboardInterrupt as e:
            stop = e
            if p.exists():
                os.replace(p, folder / p.name)
    for p in _frame_files(folder, suffix):
        if p.name not in names:
            _unlink(p)
    try:
        written.rmdir()
    except OSError:  # something else of the user's is in it (or the other sequence's frames, the same folder)
        pass
    if stop is not None:
        raise stop


def frame_name(k: int, suffix: str) -> str:
    return f"frame_{k:06d}{suffix}"


# ----------------------------------------------------------------------------------------------
# Time and camera


def parse_size(text: str | Sequence[int], even: bool = True) -> tuple[int, int]:
    """``"1280x720"`` (or a (w, h) pair) -> (1280, 720); ``even``: both must be even (yuv420p)."""
    if isinstance(text, str):
        parts = text.lower().replace("*", "x").split("x")
        try:
            w, h = (int(p) for p in parts)
        except ValueError:
            raise RecordError(f"size {text!r}: expected WIDTHxHEIGHT in pixels, like 1280x720") from None
    else:
        w, h = (int(x) for x in text)
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise RecordError(f"size {w}x{h}: width and height must be 16 to 8192 pixels")
    if even and (w % 2 or h % 2):
        raise RecordError(f"size {w}x{h}: width and height must be even for H.264 yuv420p "
                          f"(try {w + w % 2}x{h + h % 2})")
    return w, h


def motion_indices(n_video: int, fps: float, motion_fps: float, motion_frames: int, speed: float = 1.0,
                   hold: int | None = None, start: int = 0) -> np.ndarray:
    """The motion frame of each video frame: video frame k at time k / fps plays motion frame
    start + round(k / fps * speed * motion_fps), looping over frames start to the last; every one
    is ``hold`` when given."""
    if hold is not None:
        return np.full(n_video, int(hold), dtype=np.int64)
    if not 0 <= start < motion_frames:
        raise ValueError(f"start frame {start}: the motion has frames 0 to {motion_frames - 1}")
    t = np.arange(n_video, dtype=np.float64) / fps * speed
    return start + np.rint(t * motion_fps + 1e-9).astype(np.int64) % (int(motion_frames) - start)


def azimuths(n_video: int, start_deg: float = 0.0, turntable: bool = False, turns: float = 1.0) -> np.ndarray:
    """Camera azimuth of each video frame, degrees about +Y (0: the subject's front): ``turns`` full
    turns over the video (the last frame one step short of the first, so the video loops)."""
    k = np.arange(n_video, dtype=np.float64)
    return start_deg + (360.0 * turns * k / max(n_video, 1) if turntable else 0.0 * k)


def facing_deg(pose: np.ndarray) -> float:
    """Degrees about +Y from +Z (the rest body's front) to where the pelvis of SMPL pose ``pose``
    (72,) faces: the camera azimuth that sees its front. 0 when the pelvis faces straight up or down."""
    from runtime.body.rotations import axis_angle_to_matrix
    f = axis_angle_to_matrix(np.asarray(pose, dtype=np.float64).reshape(-1)[:3]) @ np.array([0.0, 0.0, 1.0])
    return float(np.degrees(np.arctan2(f[0], f[2]))) if np.hypot(f[0], f[2]) > 1e-6 else 0.0


def view_azimuth(view: str | float) -> float:
    """A named view (``front``, ``left``, ``back``, ``right``, ``side``) or degrees."""
    from app.render.camera import VIEWS
    if isinstance(view, str) and view in VIEWS:
        return VIEWS[view]
    try:
        deg = float(view)
    except ValueError:
        deg = math.nan
    if not math.isfinite(deg):
        raise RecordError(f"view {view!r}: expected {', '.join(VIEWS)} or degrees")
    return deg


def orbit_camera(lo_rel: np.ndarray, hi_rel: np.ndarray, centre_xz: np.ndarray, azimuth_deg: float, aspect: float,
                 elevation_deg: float = 8.0, fov_deg: float = 30.0, margin: float = 1.02):
    """A camera on a circle about the vertical axis through ``centre_xz`` that sees the box
    [lo_rel, hi_rel] (x and z relative to that axis, y absolute) whole from every azimuth, at the same
    distance from all of them (the box is taken as its circumscribed vertical cylinder)."""
    from app.render.camera import Camera
    lo_rel, hi_rel = np.asarray(lo_rel, float), np.asarray(hi_rel, float)
    corners_xz = np.array([[x, z] for x in (lo_rel[0], hi_rel[0]) for z in (lo_rel[2], hi_rel[2])])
    r = float(np.linalg.norm(corners_xz, axis=1).max())
    half_y = (hi_rel[1] - lo_rel[1]) / 2
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    up = half_y * np.cos(el) + r * np.sin(el)
    tv = np.tan(np.radians(fov_deg) / 2)
    dist = margin * max(up / tv, r / (tv * aspect)) + r
    target = np.array([centre_xz[0], (lo_rel[1] + hi_rel[1]) / 2, centre_xz[1]])
    d = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    return Camera(eye=target + dist * d, target=target, fov_deg=fov_deg, near=dist / 20, far=dist * 4)


def fixed_camera(lo_rel: np.ndarray, hi_rel: np.ndarray, centre_xz: np.ndarray, azimuth_deg: float, aspect: float,
                 elevation_deg: float = 8.0, fov_deg: float = 30.0, margin: float = 1.02):
    """The tighter camera of a single view: :func:`app.render.camera.frame_box` of the box moved to
    ``centre_xz``."""
    from app.render.camera import frame_box
    shift = np.array([centre_xz[0], 0.0, centre_xz[1]])
    return frame_box(np.asarray(lo_rel) + shift, np.asarray(hi_rel) + shift, float(azimuth_deg), fov_deg=fov_deg,
                     aspect=aspect, margin=margin, elevation_deg=elevation_deg)


FLOOR_FRAMES = 1000
"""Motion frames (evenly spaced) posed to find a motion's floor (:func:`motion_floor`)."""
FLOOR_PERCENTILE = 10.0
"""The floor is this percentile of the body's lowest vertex over the motion's frames: where the feet
stand, even in a motion that is in the air nine frames in ten (a bounce, a trampoline; at the 25th
percentile the floor of a continuous bounce hung 18 cm up and the ground stepped 20 cm between
frames), and not a stray frame's foot through the floor."""
CONTACT = 0.15
"""Metres: a mesh this far above the floor or more shows its full gap (a jump); nearer, the ground
comes up towards it (:func:`ground_under`), so the few centimetres a retargeted walk's feet rise
and fall do not show as a gap."""


def motion_floor(prof, seq, betas=None) -> float | None:
    """The height of the ground for a motion known ahead (a file): :data:`FLOOR_PERCENTILE` of the
    lowest vertex of the subject's body over the whole motion (every frame, not only those a
    recording shows: a pose held in mid-air stays in mid-air), in the body shape shown (``betas``,
    else the profile's); None where the profile's body is not the bundled one, which a profile does
    not carry (the ground then stays under each frame's lowest vertex, as for a live source)."""
    from runtime.body import load_body_model, pose_body
    from runtime.body.lbs import shape_body
    ref = prof.meta.get("body") or {}
    if ref.get("source") != "default":
        return None
    body = load_body_model("default")
    if ref.get("vertices", body.num_vertices) != body.num_vertices:
        return None
    shape = prof.betas if betas is None else np.asarray(betas, dtype=float)
    shape = shape[:body.num_betas] if body.num_betas and len(shape) else None
    pick = np.unique(np.linspace(0, seq.num_frames - 1, min(seq.num_frames, FLOOR_FRAMES)).round().astype(int))
    # the bones' transforms of every frame at once, then only the height of each skinned vertex:
    # the second row of sum_i w_i B_i applied to the shaped rest vertices (no pose correctives:
    # millimetres at the soles), a third of the time of posing the whole body (the walk's 524
    # frames: 0.75-1.0 s, against 2.3-3.6, with the machine busy)
    rows = pose_body(body, seq.poses[pick], shape, seq.trans[pick], with_vertices=False).transforms[:, :, 1, :]
    rest = np.append(shape_body(body, shape)[0][0], np.ones((body.num_vertices, 1)), axis=1)  # (V, 4)
    lowest = np.concatenate([np.einsum("bvk,vk->bv", np.matmul(body.weights, rows[k]), rest).min(-1)
                             for k in np.array_split(np.arange(len(pick)), max(1, len(pick) // 64))])
    return float(np.percentile(lowest, FLOOR_PERCENTILE))


def ground_under(floor: float | None, lowest: float) -> float | None:
    """The ground's height under a mesh whose lowest vertex is at ``lowest``, for a motion whose
    floor is ``floor`` (None: the renderer's own, under the mesh). Below the floor, under the mesh;
    up to :data:`CONTACT` above it, the ground rises part of the way (all of it at the floor, none
    at CONTACT), so feet that stand a little high still touch it and a jump leaves it."""
    if floor is None:
        return None
    h = lowest - floor
    if h <= 0:
        return lowest
    return floor + h * max(0.0, 1.0 - h / CONTACT)


def framing(field, seq, indices: np.ndarray, follow: bool = True, betas=None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One framing for the whole recording, from the posed bounds (joints plus the garment margin) of
    every motion frame in ``indices``: the box relative to the camera's vertical axis, and that axis
    per motion frame (``follow``: through the pelvis, so a walk stays in the middle of the picture;
    else fixed at the centre of all the bounds), in the body shape shown (``betas``, a multi-subject
    profile's; else the motion's). -> (lo_rel (3,), hi_rel (3,), centre_xz {index: (2,)})."""
    uniq = np.unique(indices)
    los, his, pelvis = [], [], []
    if not field.profile.takes_betas:
        betas = None
    elif betas is None:
        betas = seq.betas
    for i in uniq:
        fr = seq.frame(int(i))
        consts = field.set_frame(fr.pose, fr.trans, betas)
        lo, hi = field.posed_bounds()
        los.append(lo)
        his.append(hi)
        pelvis.append(consts.joints[0][[0, 2]])
    los, his, pelvis = np.asarray(los, float), np.asarray(his, float), np.asarray(pelvis, float)
    if follow:
        axis = pelvis
    else:
        mid = (los.min(0) + his.max(0)) / 2
        axis = np.broadcast_to(mid[[0, 2]], pelvis.shape)
    shift = np.zeros_like(los)
    shift[:, [0, 2]] = axis
    lo_rel, hi_rel = (los - shift).min(0), (his - shift).max(0)
    return lo_rel, hi_rel, {int(i): axis[k].copy() for k, i in enumerate(uniq)}


# ----------------------------------------------------------------------------------------------
# The recording loop


@dataclass(frozen=True)
class RecordedFrame:
    """What :func:`record` hands ``on_frame`` after each frame is written."""

    index: int
    """Video frame, from 0."""
    motion_index: int
    """The motion frame shown."""
    azimuth_deg: float
    """The camera's azimuth, degrees about +Y from +Z (the world's; the subject's front is at the
    result's ``subject_facing_deg``)."""
    camera: Any
    """The :class:`app.render.camera.Camera` it was rendered with."""
    image: np.ndarray
    """(H, W, 3) uint8, as rendered (before encoding)."""
    mesh: Any
    """The :class:`runtime.mesh.Mesh` drawn."""
    timings: dict[str, float]
    """Milliseconds of this frame's stages (surface stages only when a mesh was made for it)."""


def _mesh_scene(mesh, scene_options: dict[str, Any] | None = None):
    """The scene of one frame: the mesh with its predicted normals; ``scene_options`` are further
    :class:`app.render.renderer.Scene` fields (the others keep their defaults, so what the renderer
    adds to scenes applies here too)."""
    from app.render.renderer import MeshItem, Scene
    meshes = [] if mesh is None or len(mesh.faces) == 0 else [MeshItem(mesh.vertices, mesh.faces, mesh.normals)]
    return Scene(meshes=meshes, **(scene_options or {}))


def _frame_image(renderer, mesh, camera, size: tuple[int, int], scene_options: dict[str, Any] | None = None) -> np.ndarray:
    """The rendered frame, (H, W, 3) uint8."""
    return renderer.render(_mesh_scene(mesh, scene_options), camera, size)


def _gl_name(renderer) -> str | None:
    """The OpenGL renderer's name (llvmpipe, a GPU...), asked with its context current."""
    try:
        with renderer.ctx:
            return renderer.ctx.info.get("GL_RENDERER") or None
    except Exception:  # noqa: BLE001 - only for the summary
        return None


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def record(*, profile: str | Path = "default", motion: str | Path | None = "default", out: str | Path | None = None,
           seconds: float | None = None, fps: float = 30.0, size: str | Sequence[int] = (1280, 720),
           resolution: int = 256, turntable: bool = False, turns: float = 1.0, view: str | float = "front",
           elevation: float = 8.0, follow: bool = True, frame: int | None = None, speed: float = 1.0,
           png_dir: str | Path | None = None, mesh_dir: str | Path | None = None, force: bool = False,
           crf: int = 18, preset: str = "medium", threads: int = 0, renderer=None,
           scene_options: dict[str, Any] | None = None, progress: bool = True, betas: Sequence[float] | None = None,
           zoom: float = 1.0, motion_options: dict[str, Any] | None = None, keep_calibration: bool = False,
           on_frame: Callable[[RecordedFrame], None] | None = None, command: str = "") -> dict[str, Any]:
    """Record ``profile`` playing ``motion`` (or holding its frame ``frame``) for ``seconds`` of video
    at ``fps``: an H.264 video at ``out``, PNGs in ``png_dir``, one PLY (with the predicted normals)
    per video frame in ``mesh_dir`` (at least one of the three).

    Video frame k shows motion frame round(k / fps * speed * motion fps), looping; ``seconds`` defaults
    to the motion once through (6 s for a held pose). The camera is framed once from the posed bounds
    of every frame recorded; ``turntable`` orbits it ``turns`` times about the vertical axis through
    the subject (``follow``: the pelvis, else the centre of all the bounds), from azimuth ``view``, at
    ``elevation`` degrees; otherwise it stays at ``view``. ``motion_options``: how the motion file
    is read (``joint_map``, ``up`` for a BVH; see :func:`runtime.poses.open_motion`). A motion that
    opens with a calibration pose (the rig's T-pose for a frame, then a jump into the motion:
    :func:`runtime.poses.frame.calibration_frames`) is played from the frame after it, unless
    ``keep_calibration``; a held ``frame`` is any frame of the file.

    ``renderer``: a :class:`app.render.renderer.Renderer` to draw with (default: a headless one, made
    and released here); ``scene_options``: further ``Scene`` fields for every frame; ``on_frame``: called
    with a :class:`RecordedFrame` after each frame is written; ``progress``: a tqdm bar on stderr.

    A Ctrl-C stops the recording with what was done so far kept (the summary says ``interrupted`` and
    ``partial``); another exception keeps it too and is raised. Returns the summary: frames, size, fps,
    resolution, seconds, wall time, mean milliseconds per stage, outputs, partial.
    """
    from runtime import bundled
    from runtime.field import FieldConfig, SubjectField
    from runtime.poses import open_motion
    from runtime.poses.frame import calibration_frames
    from runtime.profile import load_profile
    from runtime.stream import run_sequence, surface_producer
    from runtime.surface import SurfaceConfig, SurfaceExtractor

    t_start = time.perf_counter()
    # -- the options, checked before anything slow ----------------------------------------------
    if out is None and png_dir is None and mesh_dir is None:
        raise RecordError("nothing to write: give an output video, a PNG folder or a mesh folder")
    w, h = parse_size(size, even=out is not None)
    if not (math.isfinite(fps) and 0 < fps <= 240):
        raise RecordError(f"fps {fps}: expected a rate in (0, 240]")
    if not (math.isfinite(speed) and speed > 0):
        raise RecordError(f"speed {speed}: expected a positive factor")
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise RecordError(f"seconds {seconds}: expected a positive duration")
    if not 16 <= int(resolution) <= 1024:
        raise RecordError(f"resolution {resolution}: expected 16 to 1024 cells")
    if not (math.isfinite(turns) and turns != 0):
        raise RecordError(f"turns {turns}: expected a non-zero number of turns")
    if not (math.isfinite(zoom) and 0.2 <= zoom <= 5):
        raise RecordError(f"zoom {zoom}: expected 0.2 to 5 (1: the posed bounds with the garment margin fill the frame)")
    if not -89 <= elevation <= 89:
        raise RecordError(f"elevation {elevation}: expected -89 to 89 degrees")
    start_az = view_azimuth(view)
    out_path = Path(out) if out is not None else None
    png_dir = Path(png_dir) if png_dir is not None else None
    mesh_dir = Path(mesh_dir) if mesh_dir is not None else None
    if out_path is not None:
        if out_path.suffix.lower() not in VIDEO_SUFFIXES:
            raise RecordError(f"{out_path}: the video needs one of the suffixes {', '.join(VIDEO_SUFFIXES)}")
        if out_path.is_dir():
            raise RecordError(f"{out_path}: a folder, not a video file")
        if out_path.exists() and not force:
            raise RecordError(f"{out_path} exists (--force to overwrite, or --out elsewhere)")
    for folder, suffix, flag in ((png_dir, ".png", "--png-dir"), (mesh_dir, ".ply", "--mesh-dir")):
        if folder is not None:
            _check_dir(folder, suffix, force, flag)
    # every output writable now, before the profile, the motion and the framing (seconds on a long file)
    for target in (out_path, png_dir and png_dir / frame_name(0, ".png"), mesh_dir and mesh_dir / frame_name(0, ".ply")):
        if target is not None:
            check_writable(target, make_folder=True)

    # -- the subject and the motion -------------------------------------------------------------
    prof = load_profile(profile)
    if betas is not None and not prof.takes_betas:
        raise RecordError(f"--betas: {prof.path} is a single-subject profile (its body shape is fixed)")
    prof.require_skin()  # before any frame is made
    seq = open_motion(bundled.resolve(bundled.MOTIONS, motion), **(motion_options or {}))
    if frame is not None and not 0 <= int(frame) < seq.num_frames:
        raise RecordError(f"frame {frame}: {seq.source} has frames 0 to {seq.num_frames - 1}")
    skipped = 0 if frame is not None or keep_calibration else calibration_frames(seq)
    if seconds is None:
        seconds = 6.0 if frame is not None else (seq.num_frames - skipped) / seq.fps / speed
    n = max(1, int(round(seconds * fps)))
    mot = motion_indices(n, fps, seq.fps, seq.num_frames, speed, frame, start=skipped)
    # azimuth 0 is the subject's front: where its pelvis faces in the first frame recorded (a rig
    # facing -Z or +X showed its back or its side to the "front" camera)
    facing = facing_deg(seq.poses[int(mot[0])])
    az = azimuths(n, start_az + facing, turntable, turns)
    from app.render.renderer import STAGE
    # the ground where the body's soles stand over the motion (not under each frame's lowest
    # vertex: a jump carried it up with the feet), unless told (:func:`ground_under`)
    shown = betas if betas is not None else (seq.betas if prof.takes_betas else None)  # the shape the field poses
    floor = None if "ground" in (scene_options or {}) else motion_floor(prof, seq, shown)
    scene_options = {**STAGE, **(scene_options or {})}  # the app's look unless told otherwise
    field = SubjectField(prof, FieldConfig(threads=threads))
    extractor = SurfaceExtractor(field, SurfaceConfig(resolution=int(resolution)))
    lo_rel, hi_rel, axis = framing(field, seq, mot, follow=follow, betas=shown)
    aspect = w / h
    make_camera = orbit_camera if turntable else fixed_camera
    # consecutive video frames showing the same motion frame share its mesh
    runs: list[tuple[int, int]] = []  # (motion index, video frames)
    for m in mot.tolist():
        if runs and runs[-1][0] == m:
            runs[-1] = (m, runs[-1][1] + 1)
        else:
            runs.append((m, 1))

    own_renderer = renderer is None
    if own_renderer:  # before anything is written: no OpenGL leaves no empty folder behind
        from app.render.renderer import Renderer
        renderer = Renderer()
    try:
        writer = VideoWriter(out_path, fps, force=force, crf=crf, preset=preset) if out_path is not None else None
        png_to = _prepare_dir(png_dir, ".png", force, "--png-dir")
        mesh_to = _prepare_dir(mesh_dir, ".ply", force, "--mesh-dir")
    except BaseException:
        if own_renderer:
            renderer.release()
        raise
    gl_name = _gl_name(renderer)

    surface_ms: dict[str, list[float]] = {k: [] for k in SURFACE_STAGES}
    frame_ms: dict[str, list[float]] = {k: [] for k in FRAME_STAGES}
    counters: dict[str, list[float]] = {}
    done, meshes, empty = 0, 0, 0
    interrupted, error = False, None
    setup_s = time.perf_counter() - t_start
    t_loop = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, unit="frame", desc="record", file=sys.stderr, dynamic_ncols=True, leave=True)
    try:
        produce = surface_producer(extractor)
        if betas is not None:  # a multi-subject profile in the body shape asked for
            from runtime.poses.frame import PoseFrame
            shape, inner = np.asarray(betas, dtype=float), produce
            produce = lambda fr: inner(PoseFrame(pose=fr.pose, trans=fr.trans, t=fr.t, betas=shape))  # noqa: E731
        results = run_sequence(seq, produce, [m for m, _ in runs])
        for (m, count), res in zip(runs, results):
            meshes += 1
            for k_ in SURFACE_STAGES:
                if k_ in res.timings:
                    surface_ms[k_].append(float(res.timings[k_]))
            for k_, v in res.counters.items():
                counters.setdefault(k_, []).append(float(v))
            mesh = res.mesh
            empty += int(len(mesh.faces) == 0)
            for rep in range(count):
                k = done
                t0 = time.perf_counter()
                cam = make_camera(lo_rel, hi_rel, axis[m], float(az[k]), aspect, elevation_deg=elevation,
                                  margin=1.02 / zoom)
                opts = scene_options if floor is None or not len(mesh.faces) else \
                    {**scene_options, "ground": ground_under(floor, float(mesh.vertices[:, 1].min()))}
                img = _frame_image(renderer, mesh, cam, (w, h), opts)
                t1 = time.perf_counter()
                if writer is not None:
                    writer.append(img)
                t2 = time.perf_counter()
                if png_to is not None:
                    save_frame_png(png_to / frame_name(k, ".png"), img)
                if mesh_to is not None:
                    save_ply(mesh_to / frame_name(k, ".ply"), mesh.vertices, mesh.faces, mesh.normals,
                             comment=f"ngif record: video frame {k}, motion frame {m} of {seq.source}")
                t3 = time.perf_counter()
                timings = {"render": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3, "write": (t3 - t2) * 1e3}
                total = (t3 - t0) * 1e3 + (res.compute_ms if rep == 0 else 0.0)
                timings["frame"] = total
                for k_, v in timings.items():
                    frame_ms[k_].append(v)
                done += 1
                if bar is not None:
                    bar.update(1)
                if on_frame is not None:
                    on_frame(RecordedFrame(index=k, motion_index=m, azimuth_deg=float(az[k]), camera=cam, image=img,
                                           mesh=mesh, timings={**(res.timings if rep == 0 else {}), **timings}))
    except KeyboardInterrupt:
        interrupted = True
    except BaseException as e:
        error = e
        raise
    finally:
        if bar is not None:
            bar.close()
        loop_s = time.perf_counter() - t_loop
        stopped = interrupted or error is not None
        written = None
        try:
            if writer is not None:
                written = writer.close(partial=stopped and done < n)  # stopped after its last frame: whole
        finally:
            field.close()
            if own_renderer:
                renderer.release()
        if error is not None and written is not None:
            print(f"ngif record: kept the partial recording {written} ({writer.frames} of {n} frames)", file=sys.stderr)
        for folder, to, suffix in ((png_dir, png_to, ".png"), (mesh_dir, mesh_to, ".ply")):
            if to is None or to == folder:
                continue
            if done == n:  # the whole sequence (a stop after its last frame too): it replaces the earlier one
                try:
                    _finish_dir(folder, to, suffix)
                except KeyboardInterrupt:  # said in the summary; the frames were all moved in first
                    interrupted = True
            elif error is not None:  # the earlier sequence stays whole; this run's frames wait beside it
                print(f"ngif record: kept the earlier frames in {folder}; this run's {done} frames are in {to}",
                      file=sys.stderr)

    stages = {k: _mean(v) for k, v in surface_ms.items()}
    stages.update({k: _mean(v) for k, v in frame_ms.items()})
    wall_s = time.perf_counter() - t_start
    return {
        "out": str(written) if written is not None else None,
        "partial": done < n,
        "interrupted": interrupted,
        "frames": done,
        "planned_frames": n,
        "size": [w, h],
        "fps": fps,
        "seconds": done / fps,
        "planned_seconds": n / fps,
        "resolution": int(resolution),
        "profile": str(prof.path),
        "motion": str(seq.source),
        "motion_fps": round(float(seq.fps), 3),
        "motion_frames": seq.num_frames,
        "hold_frame": None if frame is None else int(frame),
        "calibration_frames_skipped": skipped,
        "floor_m": None if floor is None else round(floor, 4),
        "speed": float(speed),
        "turntable": bool(turntable),
        "turns": float(turns) if turntable else 0.0,
        "view_deg": start_az,
        "subject_facing_deg": round(facing, 3),
        "elevation_deg": float(elevation),
        "camera": "follow" if follow else "fixed",
        "meshes": meshes,
        "empty_meshes": empty,
        "png_dir": str(png_dir) if png_dir is not None else None,
        "mesh_dir": str(mesh_dir) if mesh_dir is not None else None,
        # a stopped --force recording's frames, beside the earlier recording's that they did not replace
        "partial_frames": list(dict.fromkeys(str(t) for d, t in ((png_dir, png_to), (mesh_dir, mesh_to))
                                             if t is not None and t != d and done < n)),
        "wall_s": wall_s,
        "setup_s": setup_s,
        "loop_s": loop_s,
        "frames_per_s": done / loop_s if loop_s > 0 else None,
        "finalize_ms": writer.finalize_ms if writer is not None else 0.0,
        "stages_ms": stages,
        "counters": {k: float(np.mean(v)) for k, v in counters.items()},
        "gl_renderer": gl_name,
        "providers": list(field.providers),
        "command": command,
    }


def summary_text(res: dict[str, Any]) -> str:
    """The summary of :func:`record` for people."""
    w, h = res["size"]
    what = ("turntable" + (f" x{res['turns']:g}" if res["turns"] not in (1.0, -1.0) else "")) if res["turntable"] \
        else f"fixed view {res['view_deg']:g} deg"
    pose = f"holding frame {res['hold_frame']}" if res["hold_frame"] is not None else \
        f"{res['motion_frames']} frames at {res['motion_fps']:g} fps" + (f", speed {res['speed']:g}" if res["speed"] != 1 else "") \
        + (f", from frame {res['calibration_frames_skipped']} (the calibration pose before it skipped: "
           "--keep-calibration plays it)" if res.get("calibration_frames_skipped") else "")
    outs = list(dict.fromkeys(p for p in (res["out"], res["png_dir"], res["mesh_dir"]) if p))
    head = (f"{'PARTIAL ' if res['partial'] else ''}{res['frames']} frames {w}x{h} at {res['fps']:g} fps "
            f"({res['seconds']:.2f} s of video"
            + (f" of {res['planned_seconds']:.2f} s" if res["partial"] else "") + f"), grid {res['resolution']}, {what}")
    lines = [head,
             f"  subject {Path(res['profile']).name}, motion {Path(res['motion']).name} ({pose}); "
             f"{res['meshes']} meshes made" + (f", {res['empty_meshes']} empty" if res["empty_meshes"] else "")]
    st = res["stages_ms"]
    parts = [f"{k} {st[k]:.1f}" for k in SURFACE_STAGES + FRAME_STAGES if st.get(k) is not None
             and not (k == "write" and not (res["png_dir"] or res["mesh_dir"]))
             and not (k == "encode" and not res["out"])]
    lines.append("  mean ms: " + "  ".join(parts) + "  (surface stages per mesh, the rest per video frame)")
    fps_s = f"{res['frames_per_s']:.1f} frames/s" if res["frames_per_s"] else "-"
    lines.append(f"  wall {res['wall_s']:.1f} s (setup {res['setup_s']:.1f} s, frames {res['loop_s']:.1f} s, "
                 f"{fps_s}, finishing the video {res['finalize_ms'] / 1e3:.1f} s); GL {res['gl_renderer']}")
    staged = res.get("partial_frames") or []
    if staged:  # a stopped --force run: the earlier frames were kept, the new ones wait beside them
        outs = [p for p in outs if p not in (res["png_dir"], res["mesh_dir"])] + staged
    if outs:
        lines.append("  wrote " + ", ".join(outs) + (" (partial: interrupted)" if res["interrupted"] and res["partial"]
                                                     else " (partial)" if res["partial"] else ""))
    else:
        lines.append("  nothing written (interrupted before the first frame)")
    if staged:
        kept = list(dict.fromkeys(d for d in (res["png_dir"], res["mesh_dir"])
                                  if d and any(Path(t).parent == Path(d) for t in staged)))
        lines.append("  kept the earlier recording's frames in " + ", ".join(kept)
                     + " (run it again to replace them)")
    return "\n".join(lines)

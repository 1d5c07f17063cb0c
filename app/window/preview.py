"""The live preview: a glfw window drawing the newest mesh of the runtime's frame loop.

The frame loop (``runtime.stream.FrameLoop``) makes meshes on its own thread from whatever pose
source it is given; this window draws the newest finished one every refresh, so it stays
responsive while the next mesh is computed. Keys are one table (:data:`KEYS`) that binds them and
draws the help overlay.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from app.render.camera import Camera
from app.render.renderer import STAGE, MeshItem, OverlayItem, Renderer, Scene, SkeletonItem
from app.video import VideoWriteError
from app.window.hud import text_panel


@dataclass(frozen=True)
class PreviewConfig:
    """How the window starts."""

    size: tuple[int, int] = (1280, 720)
    """Window size, pixels."""
    resolution: int = 128
    """Grid resolution (cells along the subject's height); keys 1/2/3 switch to 64/128/256."""
    skeleton: bool = False
    """Draw the posed skeleton over the mesh."""
    predicted_normals: bool = True
    """Shade with f_norm's normals (key N switches to the mesh's geometric normals)."""
    follow: bool = True
    """The camera follows the subject as it walks (key F)."""
    lost_after: float = 2.0
    """Seconds without a new pose from a live source before the HUD says it is lost."""
    screenshot_dir: Path = Path(".")
    """Where key P writes PNGs and key R writes mp4 recordings."""
    title: str = "ngif preview"
    vsync: bool = True
    max_fps: float = 30.0
    """Redraws per second at most: on a software renderer (llvmpipe) every redraw takes CPU from the
    field, so drawing faster than meshes come buys nothing (0: no limit)."""
    idle_redraw: float = 0.5
    """Seconds between redraws when nothing changed (the HUD's figures)."""
    hud: str = "auto"
    """The figures panel: ``full``, ``compact`` (the rates and the source on two lines), ``off``, or
    ``auto``: full in a window at least :data:`FULL_HUD_WIDTH` pixels wide, compact (a third as wide)
    in a smaller one, where the full panel covered the subject's head (key I cycles them)."""


HUD_MODES = ("full", "compact", "off")
FULL_HUD_WIDTH = 1100
"""Framebuffer width (pixels) from which ``hud="auto"`` shows the full panel."""


@dataclass(frozen=True)
class Binding:
    """One key: what it is called in the help, the glfw key names, and the action."""

    label: str
    keys: tuple[str, ...]
    """glfw key names without ``KEY_`` (``SPACE``, ``W``, ``RIGHT``...)."""
    help: str
    action: str
    """Method name on :class:`PreviewApp` (``action_<name>``)."""


KEYS: tuple[Binding, ...] = (
    Binding("Space", ("SPACE",), "play / pause", "pause"),
    Binding("Right / Left", ("RIGHT",), "step one frame (pauses)", "step_forward"),
    Binding("", ("LEFT",), "", "step_back"),
    Binding("+ / -", ("EQUAL", "KP_ADD"), "playback speed x2 / /2", "faster"),
    Binding("", ("MINUS", "KP_SUBTRACT"), "", "slower"),
    Binding("1 / 2 / 3", ("1",), "grid resolution 64 / 128 / 256", "res_64"),
    Binding("", ("2",), "", "res_128"),
    Binding("", ("3",), "", "res_256"),
    Binding("N", ("N",), "predicted (f_norm) / geometric normals", "normals"),
    Binding("W", ("W",), "wireframe", "wireframe"),
    Binding("K", ("K",), "skeleton overlay", "skeleton"),
    Binding("F", ("F",), "camera follows the subject", "follow"),
    Binding("B / Z / X", ("B",), "body shape (multi-subject profiles): next beta / less / more", "beta_next"),
    Binding("", ("Z",), "", "beta_down"),
    Binding("", ("X",), "", "beta_up"),
    Binding("C", ("C",), "reset the camera", "reset_camera"),
    Binding("P", ("P",), "screenshot (PNG)", "screenshot"),
    Binding("R", ("R",), "start / stop recording (mp4)", "record"),
    Binding("I", ("I",), "figures: full / compact / hidden (compact in a small window)", "hud"),
    Binding("H / F1", ("H", "F1"), "this help", "help"),
    Binding("Esc / Q", ("ESCAPE", "Q"), "quit", "quit"),
)
"""The key table: binds the keys and draws the help (rows with an empty label continue the one above)."""
MOUSE_HELP = (("left drag", "orbit"), ("right drag / shift + left", "pan"), ("wheel", "zoom"))


FOLLOW_SECONDS = 0.15
"""Time constant of the follow camera: its target closes 1 - exp(-dt / this) of the way to the
subject in ``dt`` seconds, so a subject walking at 3 m/s trails the view's centre by about 0.45 m
however often the window redraws."""


def follow_target(target: np.ndarray, centre: np.ndarray, dt: float) -> np.ndarray:
    """The follow camera's target ``dt`` seconds on, smoothed towards the subject's ``centre`` (the
    view does not jitter with the mesh) by elapsed time: a fifth of the way each redraw, as before
    2026-12-25, trailed a subject at 3 m/s by 2.2 m at 6-8 redraws a second (at 128 cells), and it
    left the window."""
    a = 1.0 - float(np.exp(-max(dt, 0.0) / FOLLOW_SECONDS))
    return target + a * (centre - target)


@dataclass
class Orbit:
    """The orbit camera: azimuth/elevation (degrees) and distance about a target."""

    target: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.9, 0.0]))
    azimuth: float = 20.0
    elevation: float = 8.0
    distance: float = 4.0
    pan: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def camera(self) -> Camera:
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        d = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        tgt = self.target + self.pan
        return Camera(eye=tgt + self.distance * d, target=tgt, fov_deg=30.0,
                      near=self.distance / 50, far=self.distance * 20)


class PreviewApp:
    """The window, the frame loop under it, and the keys.

    ``source`` is any pose source (``runtime.stream.SequencePlayer`` for files, a socket or VMC
    source); the app owns it and closes it. ``make_producer(resolution)`` builds the frame loop's
    producer for a grid resolution (called again when the resolution changes); its ``close()``,
    if it has one, is called when the app closes (the field's worker threads).
    """

    def __init__(self, source, make_producer: Callable[[int], Callable], cfg: PreviewConfig = PreviewConfig(),
                 parents: np.ndarray | None = None, source_label: str = "") -> None:
        import glfw
        import moderngl

        from runtime.stream import FrameLoop
        self.glfw, self.cfg, self.source, self.source_label = glfw, cfg, source, source_label
        self.parents = parents
        self.resolution = cfg.resolution
        self.predicted = cfg.predicted_normals
        self.wire = False
        self.show_skeleton = cfg.skeleton
        self.follow = cfg.follow
        self.show_help = False
        if cfg.hud not in (*HUD_MODES, "auto"):
            raise ValueError(f"hud {cfg.hud!r}: expected auto, {', '.join(HUD_MODES)}")
        self.hud_mode: str | None = None if cfg.hud == "auto" else cfg.hud
        """The panel's mode, None while it follows the window's width (``hud="auto"``)."""
        self._hud_width = 0
        self.closed = False
        self.messages: list[tuple[float, str]] = []
        self._make_producer = make_producer
        self._producer = make_producer(self.resolution)
        self._orbit = Orbit()
        self._framed = False
        self._drag: tuple[str, float, float] | None = None
        self._last_result = None
        self._geo_normals: tuple[int, np.ndarray] | None = None
        self._hud: tuple[float, np.ndarray, str] | None = None  # (when, panel, its mode)
        self._draw_times: list[float] = []
        self._recorder = None
        self._dirty, self._last_draw, self._last_draw_s = True, 0.0, 0.0
        self._record_t0, self._recorded = 0.0, 0
        self._run_draws, self._run_draw_s = 0, 0.0  # redraws made by run(), and their time
        self.always_redraw = False  # redraw at every refresh (``ngif preview --max-fps 0``: the render's own rate)
        self.ground: float | None = None  # the ground's height for a file's motion; None: under each mesh
        self.betas_holder = None  # the body shape keys B/Z/X change (multi-subject profiles: enable_betas)
        self.beta_index = 0
        import warnings
        with warnings.catch_warnings(record=True) as said:  # glfw warns of its errors: said once, in our line
            warnings.simplefilter("always")
            ok = glfw.init()
        if not ok:
            why = next((str(w.message).strip() for w in said), "")
            raise RuntimeError("glfw could not initialise (no display? set DISPLAY, or use ngif record)"
                               + (f": {why[:160]}" if why else ""))
        try:
            glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, 3)
            glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, 3)
            glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
            glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
            self.window = glfw.create_window(cfg.size[0], cfg.size[1], cfg.title, None, None)
            if not self.window:
                raise RuntimeError("glfw could not open a window with OpenGL 3.3 core")
            glfw.make_context_current(self.window)
            glfw.swap_interval(1 if cfg.vsync else 0)
            self.ctx = moderngl.create_context(require=330)
            self.renderer = Renderer(self.ctx)
        except Exception:
            glfw.terminate()
            raise
        self._bind_keys()
        glfw.set_mouse_button_callback(self.window, self._on_mouse_button)
        glfw.set_cursor_pos_callback(self.window, self._on_cursor)
        glfw.set_scroll_callback(self.window, self._on_scroll)
        self.loop = FrameLoop(source, self._produce).start()

    # -- the frame loop's side -------------------------------------------------------------------
    def _produce(self, frame):
        return self._producer(frame)  # the current resolution's producer (swapped by keys 1/2/3)

    # -- keys and mouse --------------------------------------------------------------------------
    def _bind_keys(self) -> None:
        g = self.glfw
        self._keymap: dict[int, str] = {}
        for b in KEYS:
            for name in b.keys:
                self._keymap[getattr(g, f"KEY_{name}")] = b.action
        g.set_key_callback(self.window, self._on_key)

    def _on_key(self, window, key, scancode, action, mods) -> None:
        if action not in (self.glfw.PRESS, self.glfw.REPEAT):
            return
        name = self._keymap.get(key)
        if name is not None:
            getattr(self, f"action_{name}")()
            self._dirty = True

    def press(self, key_name: str) -> None:
        """Act as if ``key_name`` (a glfw key name: ``W``, ``SPACE``...) was pressed (scripts, tests)."""
        self._on_key(self.window, getattr(self.glfw, f"KEY_{key_name}"), 0, self.glfw.PRESS, 0)

    def _say(self, text: str) -> None:
        self.messages = [*self.messages[-3:], (time.monotonic(), text)]
        self._hud = None
        self._dirty = True

    def _player(self):
        return self.source if hasattr(self.source, "toggle") else None

    def _file_player(self, what: str):
        """The file player, or None with a word in the HUD: a live source plays at its sender's pace."""
        p = self._player()
        if p is None:
            self._say(f"{what}: a live source plays as it is sent")
        return p

    def action_pause(self) -> None:
        if (p := self._file_player("pause")) is not None:
            p.toggle()
            self._say("playing" if p.playing else "paused")

    def action_step_forward(self) -> None:
        if (p := self._file_player("step")) is not None:
            p.step(1)

    def action_step_back(self) -> None:
        if (p := self._file_player("step")) is not None:
            p.step(-1)

    # the keys go x2 / /2 within 1/16 .. 16, and never the other way from a --speed beyond those
    def action_faster(self) -> None:
        if (p := self._file_player("speed")) is not None:
            p.set_speed(max(min(p.speed * 2, 16.0), p.speed))
            self._say(f"speed x{p.speed:g}" + (" (the keys go to x16)" if p.speed >= 16 else ""))

    def action_slower(self) -> None:
        if (p := self._file_player("speed")) is not None:
            p.set_speed(min(max(p.speed / 2, 1 / 16), p.speed))
            self._say(f"speed x{p.speed:g}" + (" (the keys go to x1/16)" if p.speed <= 1 / 16 else ""))

    def _set_resolution(self, res: int) -> None:
        if res != self.resolution:
            self.resolution = res
            self._producer = self._make_producer(res)
            self._say(f"grid {res}")

    def action_res_64(self) -> None:
        self._set_resolution(64)

    def action_res_128(self) -> None:
        self._set_resolution(128)

    def action_res_256(self) -> None:
        self._set_resolution(256)

    def action_normals(self) -> None:
        self.predicted = not self.predicted
        self._say("normals: f_norm" if self.predicted else "normals: geometric")

    def action_wireframe(self) -> None:
        self.wire = not self.wire

    def action_skeleton(self) -> None:
        self.show_skeleton = not self.show_skeleton

    def action_follow(self) -> None:
        self.follow = not self.follow
        self._say("camera follows" if self.follow else "camera fixed")

    def action_reset_camera(self) -> None:
        self._orbit = Orbit()
        self._framed = False

    def action_help(self) -> None:
        self.show_help = not self.show_help
        self._hud = None

    @property
    def hud_shown(self) -> str:
        """The panel's mode now: ``hud_mode``, or for ``auto`` full or compact by the window's width."""
        if self.hud_mode is not None:
            return self.hud_mode
        return "full" if self._hud_width >= FULL_HUD_WIDTH else "compact"

    def action_hud(self) -> None:
        self.hud_mode = HUD_MODES[(HUD_MODES.index(self.hud_shown) + 1) % len(HUD_MODES)]
        self._hud = None

    # -- body shape (multi-subject profiles) ------------------------------------------------------
    def enable_betas(self, holder, default) -> None:
        """Let keys B/Z/X change ``holder.betas`` (starting from ``default`` when it holds none)."""
        self.betas_holder = holder
        if holder.betas is None:
            holder.betas = np.array(default, dtype=float)

    def _beta(self, delta: float) -> None:
        h = self.betas_holder
        if h is None:
            self._say("this profile has one body shape")
            return
        b = np.array(h.betas, dtype=float)
        if self.beta_index >= len(b):
            b = np.pad(b, (0, self.beta_index + 1 - len(b)))
        b[self.beta_index] = float(np.clip(b[self.beta_index] + delta, -3.0, 3.0))
        h.betas = b  # the producer reads it for the next mesh
        self._say(f"beta {self.beta_index} = {b[self.beta_index]:+.1f}")

    def action_beta_next(self) -> None:
        if self.betas_holder is not None:
            self.beta_index = (self.beta_index + 1) % max(len(self.betas_holder.betas), 1)
        self._beta(0.0)

    def action_beta_down(self) -> None:
        self._beta(-0.5)

    def action_beta_up(self) -> None:
        self._beta(+0.5)

    def action_quit(self) -> None:
        self.glfw.set_window_should_close(self.window, True)

    RECORD_FPS = 30
    """Frames per second of a recording (R): each redraw covers the video frames its time on screen
    does, so a window redrawing 10 times a second records at the speed it played."""

    def action_screenshot(self) -> Path | None:
        from app.render.sheet import save_png
        w, h = self.glfw.get_framebuffer_size(self.window)
        if w == 0 or h == 0:  # minimised: nothing to read (PIL refused the empty image with a traceback)
            self._say("screenshot failed: the window is minimised")
            return None
        try:
            path = self._out_path("png")
            save_png(self.read_pixels(), path)  # atomically: a full disk leaves no truncated PNG
        except OSError as e:  # a folder that went away, a full disk: said in the HUD, the preview goes on
            self._say(f"screenshot failed: {e.strerror or e}")
            return None
        self._say(f"saved {path}")
        return path

    def action_record(self) -> None:
        if self._recorder is None:
            from app.record import VideoWriter
            from app.video import RecordError
            try:
                path = self._out_path("mp4")
                self._recorder = VideoWriter(path, fps=self.RECORD_FPS, preset="veryfast")
            except (OSError, RecordError) as e:
                self._say(f"recording failed: {getattr(e, 'strerror', None) or e}")
                return
            self._record_t0, self._recorded = time.monotonic(), 0
            self._say(f"recording {path}")
        else:
            rec, self._recorder = self._recorder, None
            try:
                rec.close()
            except (OSError, VideoWriteError) as e:  # its folder removed, a full disk: said, the preview goes on
                self._say(f"recording failed: {getattr(e, 'strerror', None) or e}")
                return
            self._say(f"saved {rec.path} ({rec.frames} frames)")

    def _out_path(self, ext: str) -> Path:
        d = Path(self.cfg.screenshot_dir)
        d.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        k = 0
        while (p := d / f"ngif-{stamp}{'-' + str(k) if k else ''}.{ext}").exists():
            k += 1
        return p

    def _on_mouse_button(self, window, button, action, mods) -> None:
        g = self.glfw
        if action == g.PRESS:
            x, y = g.get_cursor_pos(window)
            pan = button == g.MOUSE_BUTTON_RIGHT or (button == g.MOUSE_BUTTON_LEFT and mods & g.MOD_SHIFT)
            self._drag = ("pan" if pan else "orbit", x, y)
        elif action == g.RELEASE:
            self._drag = None

    def _on_cursor(self, window, x, y) -> None:
        if self._drag is None:
            return
        self._dirty = True
        mode, x0, y0 = self._drag
        dx, dy = x - x0, y - y0
        self._drag = (mode, x, y)
        o = self._orbit
        if mode == "orbit":
            o.azimuth -= dx * 0.4
            o.elevation = float(np.clip(o.elevation + dy * 0.3, -80, 85))
        else:
            cam = o.camera()
            fwd = cam.target - cam.eye
            right = np.cross(fwd, [0, 1, 0])
            right /= max(np.linalg.norm(right), 1e-9)
            up = np.cross(right, fwd / np.linalg.norm(fwd))
            k = o.distance * 0.0015
            o.pan = o.pan - right * dx * k + up * dy * k

    def _on_scroll(self, window, dx, dy) -> None:
        self._dirty = True
        self._orbit.distance = float(np.clip(self._orbit.distance * (0.9 ** dy), 0.3, 50.0))

    # -- drawing ---------------------------------------------------------------------------------
    def read_pixels(self) -> np.ndarray:
        """(H, W, 3) uint8 of the window's framebuffer (the last frame drawn), top row first."""
        w, h = self.glfw.get_framebuffer_size(self.window)
        data = self.ctx.screen.read(viewport=(0, 0, w, h), components=3, alignment=1)
        return np.frombuffer(data, np.uint8).reshape(h, w, 3)[::-1].copy()

    def _scene(self, result) -> Scene:
        sc = Scene(**STAGE, wireframe=self.wire)
        if result is not None and len(result.mesh.faces):
            m = result.mesh
            if self.ground is not None:  # a file's motion: the ground stays where its feet stand
                from app.record import ground_under
                sc.ground = ground_under(self.ground, float(m.vertices[:, 1].min()))
            normals = m.normals
            if not self.predicted or normals is None:
                if self._geo_normals is None or self._geo_normals[0] != result.index:
                    from runtime.mesh import vertex_normals
                    self._geo_normals = (result.index, vertex_normals(m.vertices, m.faces).astype(np.float32))
                normals = self._geo_normals[1]
            sc.meshes.append(MeshItem(m.vertices, m.faces, normals, color=(0.66, 0.66, 0.68),
                                      key=(result.index, self.predicted)))
            if self.show_skeleton and self.parents is not None:
                from runtime.body.lbs import pose_joints
                fr = result.frame
                rest = getattr(self, "rest_joints", None)
                if rest is not None:
                    joints, _ = pose_joints(rest, fr.pose, fr.trans, self.parents)
                    sc.skeletons.append(SkeletonItem(joints[0], self.parents, color=(0.85, 0.25, 0.2)))
        return sc

    def _update_camera(self, result, dt: float) -> None:
        if result is None or not len(result.mesh.vertices):
            return
        lo, hi = result.mesh.vertices.min(0), result.mesh.vertices.max(0)
        centre = (lo + hi) / 2
        o = self._orbit
        if not self._framed:
            o.target = centre.astype(float)
            o.distance = float(max(hi[1] - lo[1], 1.0) * 2.4)
            self._framed = True
        elif self.follow:
            o.target = follow_target(o.target, centre, dt)

    def _hud_image(self, now: float) -> np.ndarray:
        mode = self.hud_shown
        if self._hud is not None and now - self._hud[0] < 0.25 and self._hud[2] == mode:
            return self._hud[1]
        st = self.loop.stats()
        if mode != "full":  # the mesh rate, the source and the keys that say more; what was just done
            status = self._source_status(st, short=True)
            lines = [f"meshes {st.get('fps') or 0:4.1f}/s  grid {self.resolution}",
                     status if len(status) <= 30 else status[:29] + "…", "H: help  I: figures"]
            lines += [m for t, m in self.messages if now - t < 3.0]
            img = text_panel(lines, size=12)
            self._hud = (now, img, mode)
            return img
        lines = [f"render {self._render_fps():5.1f} fps   meshes {st.get('fps') or 0:5.1f}/s   grid {self.resolution}"]
        r = self._last_result
        if r is not None:
            q = r.counters.get("queries", 0)
            stages = "  ".join(f"{k} {r.timings.get(k, 0):.0f}" for k in ("pose", "field", "grid", "mesh", "normals"))
            lines.append(f"{q:,} queries   {len(r.mesh.vertices):,} vertices   ms: {stages}")
            lines.append(f"pose-to-mesh {r.latency_ms:.0f} ms   skipped poses {st.get('skipped', 0)}")
        lines.append(self._source_status(st))
        if self.betas_holder is not None and self.betas_holder.betas is not None:
            b = self.betas_holder.betas
            lines.append("betas " + " ".join(("[%+.1f]" if k == self.beta_index else "%+.1f") % v for k, v in enumerate(b)))
        lines.append(("normals: f_norm" if self.predicted else "normals: geometric")
                     + ("   wireframe" if self.wire else "") + ("   recording" if self._recorder else "")
                     + "   H: help   I: fewer figures")
        lines += [m for t, m in self.messages if now - t < 3.0]
        img = text_panel(lines)
        self._hud = (now, img, mode)
        return img

    def _source_status(self, st: dict[str, Any], short: bool = False) -> str:
        """The source's line of the panel; ``short``: without the file's name or the stream's
        address, the state first (the compact panel's 30 characters cut a long address's state)."""
        src = st.get("source") or {}
        p = self._player()
        if p is not None:
            idx = p.index if p.index is not None else 0
            state = "playing" if p.playing else ("ended" if p.ended else "paused")
            return ("" if short else f"{self.source_label or 'file'}: ") + \
                f"frame {idx}/{p.seq.num_frames} {state} x{p.speed:g}"
        latest = self.source.latest_arrival() if hasattr(self.source, "latest_arrival") else None
        dropped = src.get("dropped", 0)
        label = "" if short else f"{self.source_label}: "
        if latest is None:
            return f"{label}waiting for poses" + ("" if short else f"   dropped {dropped}")
        age = time.monotonic() - latest.at
        if age > self.cfg.lost_after:
            return f"{label}LOST (no pose for {age:.0f} s)" + (f" {dropped} dropped" if short else f"   dropped {dropped}")
        senders = src.get("senders", 0)
        if short:
            return f"live: {src.get('received', 0)} in, {dropped} dropped" + (f", {senders} senders!" if senders > 1 else "")
        err = src.get("last_error") or ""
        return f"{self.source_label}: live, {src.get('received', 0)} received, dropped {dropped}" + \
            (f" ({err[:60]})" if dropped and err else "") + \
            (f"   {senders} senders at once: send from one" if senders > 1 else "")

    def _render_fps(self) -> float:
        t = self._draw_times
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0

    def _help_image(self) -> np.ndarray:
        rows = [(b.label, b.help) for b in KEYS if b.label] + [(k, v) for k, v in MOUSE_HELP]
        return text_panel(["keys and mouse", *rows])

    def step(self) -> bool:
        """One refresh: events, the newest mesh, draw, swap; False once the window should close."""
        g = self.glfw
        if self.closed:
            return False
        g.poll_events()
        if g.window_should_close(self.window):
            return False
        r = self.loop.latest_result()  # raises what the frame loop raised (a bug, a broken profile)
        now = time.monotonic()
        if r is not None and r is not self._last_result:
            self._last_result = r
            self._dirty = True
        # Redraw for a new mesh, input, or the HUD's clock; otherwise wait for events: on a software
        # renderer an idle redraw takes CPU from the field.
        if self.always_redraw:
            self._dirty = True
        if not self._dirty and now - self._last_draw < self.cfg.idle_redraw and self._recorder is None:
            g.wait_events_timeout(1.0 / self.cfg.max_fps if self.cfg.max_fps > 0 else 0.001)
            return True
        self._dirty = False
        dt, self._last_draw = now - self._last_draw, now
        self._update_camera(self._last_result, dt)
        w, h = g.get_framebuffer_size(self.window)
        if w == 0 or h == 0:  # minimised
            return True
        sc = self._scene(self._last_result)
        self._hud_width = w
        hud = self._hud_image(now)
        if self.hud_shown != "off":
            sc.overlays.append(OverlayItem(hud, 10, 10))
        if self.show_help:
            img = self._help_image()
            x = max(10, w - img.shape[1] - 10)
            below = self.hud_shown != "off" and x <= hud.shape[1] + 20
            sc.overlays.append(OverlayItem(img, x, hud.shape[0] + 20 if below else 10))
        with self.ctx:
            self.ctx.screen.use()
            self.renderer.draw(sc, self._orbit.camera(), (w, h))
        if self._recorder is not None:
            img = self.read_pixels()[: h - h % 2, : w - w % 2]
            size = self._recorder.size
            if size is not None and (img.shape[1], img.shape[0]) != size:  # the window was resized
                from PIL import Image
                img = np.asarray(Image.fromarray(img).resize(size))
            # as many video frames as the time since the recording began has room for: repeated when
            # the window redraws slower than the video's rate, none when faster (the first always)
            due = max(0, int((time.monotonic() - self._record_t0) * self.RECORD_FPS) + 1 - self._recorded)
            try:
                for _ in range(due):
                    self._recorder.append(img)
                self._recorded += due
            except (OSError, VideoWriteError) as e:  # the recording stops; the preview goes on
                rec, self._recorder = self._recorder, None
                try:
                    rec.close(partial=True)
                except (OSError, VideoWriteError):
                    pass
                self._say(f"recording stopped: {getattr(e, 'strerror', None) or e}")
        g.swap_buffers(self.window)
        self._draw_times = [*self._draw_times[-59:], now]
        self._last_draw_s = time.monotonic() - now  # the draw itself, before the frame-rate wait
        if self.cfg.max_fps > 0:
            rest = 1.0 / self.cfg.max_fps - (time.monotonic() - now)
            if rest > 0:
                g.wait_events_timeout(rest)  # still wakes for input at once
        return True

    def run(self, seconds: float | None = None) -> dict[str, Any]:
        """Refresh until the window closes (or ``seconds`` pass); returns :meth:`stats` of the run."""
        t0 = time.monotonic()
        self._run_draws, self._run_draw_s = 0, 0.0
        try:
            while True:
                d0 = self._last_draw
                if not self.step():
                    break
                if self._last_draw != d0:
                    self._run_draws += 1
                    self._run_draw_s += self._last_draw_s
                if seconds is not None and time.monotonic() - t0 >= seconds:
                    break
            st = self.stats(time.monotonic() - t0)
        finally:
            self.close()
        return st

    def stats(self, seconds: float) -> dict[str, Any]:
        """Rates of the run so far: redraws (the render thread) and meshes (the frame loop's field)."""
        loop = self.loop.stats()
        draws = self._run_draws
        return {"seconds": round(seconds, 2), "resolution": self.resolution,
                "size": list(self.glfw.get_framebuffer_size(self.window)),
                "draws_per_s": round(draws / seconds, 2) if seconds > 0 else 0.0,
                "draw_ms_mean": round(1000 * self._run_draw_s / draws, 1) if draws else None,
                "meshes_per_s": round(loop.get("fps") or 0.0, 2), "meshes": loop.get("frames"),
                "skipped_poses": loop.get("skipped"), "latency_ms": loop.get("latency_ms"),
                "compute_ms": loop.get("compute_ms"), "stages_ms": loop.get("stages_ms"),
                "gl_renderer": self.ctx.info.get("GL_RENDERER")}

    def close(self) -> None:
        """Stop the frame loop, the source and any recording; release GL and the window. Idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            self.loop.close()
            release = getattr(self._make_producer, "close", None)
            if release is not None:
                release()
        finally:
            try:
                self.source.close()
            finally:
                if self._recorder is not None:
                    rec, self._recorder = self._recorder, None
                    try:
                        rec.close()
                    except (OSError, VideoWriteError) as e:
                        print(f"ngif preview: the recording {rec.final_path} was not finished: {e}", file=sys.stderr)
                    else:  # the window that would say so is closing: said on the terminal
                        print(f"ngif preview: saved {rec.path} ({rec.frames} frames)", file=sys.stderr)
                self.renderer.release()
                self.ctx.release()
                self.glfw.destroy_window(self.window)
                self.glfw.terminate()

"""The OpenGL renderer (moderngl): lit meshes with per-vertex normals, and skeleton overlays.

Draws into an offscreen framebuffer (EGL, no screen needed) or a window's framebuffer; the
same scene types serve the body preview, the synthetic-data contact sheets and the app.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import shaders
from app.render.camera import Camera
from runtime.mesh import vertex_normals


@dataclass
class MeshItem:
    vertices: np.ndarray
    """(V, 3) world positions."""
    faces: np.ndarray
    """(F, 3) vertex indices."""
    normals: np.ndarray | None = None
    """(V, 3) unit normals; computed from the faces when None."""
    color: tuple[float, float, float] = (0.75, 0.72, 0.68)
    colors: np.ndarray | None = None
    """(V, 3) per-vertex colours in [0, 1] (an error map, say); ``color`` everywhere when None."""
    key: object = None
    """Anything that identifies this mesh's contents: drawn again with the same key, its GPU buffers
    are reused instead of uploaded (a window redrawing the same frame at 60 Hz)."""


@dataclass
class OverlayItem:
    """An RGBA image drawn over the frame (HUD text, the help), in pixels from the top left."""

    image: np.ndarray
    """(H, W, 4) uint8, straight alpha, top row first."""
    x: int = 0
    y: int = 0


@dataclass
class SkeletonItem:
    joints: np.ndarray
    """(J, 3) joint positions."""
    parents: np.ndarray
    """(J,) parent index, -1 for the root."""
    color: tuple[float, float, float] = (0.9, 0.2, 0.15)
    width: float = 2.5
    """Line width, pixels."""


@dataclass
class Scene:
    meshes: list[MeshItem] = field(default_factory=list)
    skeletons: list[SkeletonItem] = field(default_factory=list)
    background: tuple[float, float, float] = (0.96, 0.96, 0.97)
    style: str = "sheet"
    """``sheet``: two lights and a rim, for judging geometry (contact sheets, previews); ``stage``:
    three-point lighting, the ground with a soft contact shadow (the app's window and videos)."""
    ground: float | None = None
    """Height of the ground under a ``stage`` (default: the lowest mesh vertex)."""
    wireframe: bool = False
    """Draw the meshes' edges instead of their faces."""
    contact_shadow: float = 1.0
    """Strength of the ground's contact shadow under a ``stage`` (0: none)."""
    overlays: list[OverlayItem] = field(default_factory=list)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = [m.vertices for m in self.meshes] + [s.joints for s in self.skeletons]
        allp = np.concatenate([p.reshape(-1, 3) for p in pts]) if pts else np.zeros((1, 3))
        return allp.min(0), allp.max(0)


STAGE = {"style": "stage", "background": (0.84, 0.85, 0.87)}
"""The look of the app's window and videos (``Scene(**STAGE)``): three-point light, the ground."""


def _uniforms(prog, **values) -> None:
    """Set the uniforms ``prog`` has (the GLSL compiler drops the ones a variant does not use)."""
    for k, v in values.items():
        if k in prog:
            prog[k].value = v


def create_headless_context():
    """A standalone OpenGL 3.3+ context through EGL (Mesa llvmpipe where there is no GPU)."""
    import moderngl
    try:
        return moderngl.create_standalone_context(require=330, backend="egl")
    except Exception as e:
        from app.render import HeadlessGLError
        raise HeadlessGLError(
            "no headless OpenGL: EGL context creation failed "
            f"({e}). On Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1") from e


class Renderer:
    """Owns the GL programs; ``render`` gives an image, ``draw`` draws into the bound framebuffer."""

    def __init__(self, ctx=None) -> None:
        import moderngl
        self._owns_ctx = ctx is None
        self.ctx = ctx if ctx is not None else create_headless_context()
        self._mgl = moderngl
        # Every GL call runs with this context current: another context made meanwhile (a second
        # Renderer, a preview from the CLI) must not receive our draws under clashing GL names.
        with self.ctx:
            self._make_programs()
        self._fbo = None
        self._fbo_size = (0, 0)

    def _make_programs(self) -> None:
        self.mesh_prog = self.ctx.program(vertex_shader=shaders.load("mesh.vert"),
                                          fragment_shader=shaders.load("mesh.frag"))
        self.stage_prog = self.ctx.program(vertex_shader=shaders.load("mesh.vert"),
                                           fragment_shader=shaders.load("mesh.frag", {"THREE_POINT": 1}))
        self.shadow_prog = self.ctx.program(vertex_shader=shaders.load("shadow.vert"),
                                            fragment_shader=shaders.load("shadow.frag"))
        self.ground_prog = self.ctx.program(vertex_shader=shaders.load("ground.vert"),
                                            fragment_shader=shaders.load("ground.frag"))
        self.hud_prog = self.ctx.program(vertex_shader=shaders.load("hud.vert"),
                                         fragment_shader=shaders.load("hud.frag"))
        quad = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]], "f4")
        self._quad = self.ctx.buffer(quad.tobytes())
        self._ground_vao = self.ctx.vertex_array(self.ground_prog, [(self._quad, "2f", "in_corner")])
        self._unit = self.ctx.buffer(((quad + 1) / 2).astype("f4").tobytes())
        self._hud_vao = self.ctx.vertex_array(self.hud_prog, [(self._unit, "2f", "in_corner")])
        self._shadow_tex = self.ctx.texture((256, 256), 4)  # RGBA8: blending float targets is not everywhere
        self._shadow_tex.filter = (self._mgl.LINEAR, self._mgl.LINEAR)
        self._shadow_tex.repeat_x = self._shadow_tex.repeat_y = False
        self._shadow_fbo = self.ctx.framebuffer(color_attachments=[self._shadow_tex])
        self._cache: dict[int, dict] = {}
        """Mesh slot -> its GPU buffers (``vbo``, ``ibo``), one vertex array per program (``vaos``),
        and what they hold (``key``; ``item`` and ``draw`` for meshes without a key)."""
        self._draws = 0
        self.line_prog = self.ctx.program(vertex_shader=shaders.load("lines.vert"),
                                          geometry_shader=shaders.load("lines.geom"),
                                          fragment_shader=shaders.load("lines.frag"))

    @property
    def gl_info(self) -> dict:
        with self.ctx:  # outside its context, GL answers for whichever context is current (or none)
            return {k: self.ctx.info.get(k) for k in ("GL_RENDERER", "GL_VERSION")}

    def _framebuffer(self, size: tuple[int, int]):
        if self._fbo is None or self._fbo_size != size:
            if self._fbo is not None:
                self._fbo.release()
            self._fbo = self.ctx.framebuffer(color_attachments=[self.ctx.renderbuffer(size, samples=0)],
                                             depth_attachment=self.ctx.depth_renderbuffer(size))
            self._fbo_size = size
        return self._fbo

    def render(self, scene: Scene, camera: Camera, size: tuple[int, int] = (640, 480)) -> np.ndarray:
        """Draw offscreen; returns (H, W, 3) uint8, top row first."""
        with self.ctx:
            fbo = self._framebuffer(size)
            fbo.use()
            self.draw(scene, camera, size)
            data = fbo.read(components=3, alignment=1)
        return np.frombuffer(data, dtype=np.uint8).reshape(size[1], size[0], 3)[::-1].copy()

    def _mesh_vao(self, prog, slot: int, m: MeshItem):
        """The vertex array of mesh slot ``slot`` for ``prog``. The mesh is uploaded once per draw
        (the shadow pass and the lit pass share its buffers), and kept across draws while ``m.key``
        stays the same."""
        e = self._cache.get(slot)
        same = e is not None and ((m.key is not None and e["key"] == m.key)
                                  or (e["item"] is m and e["draw"] == self._draws))
        if not same:
            self._release_slot(slot)
            n = m.normals if m.normals is not None else vertex_normals(m.vertices, m.faces)
            c = m.colors if m.colors is not None else np.broadcast_to(np.asarray(m.color, float), m.vertices.shape)
            e = {"key": m.key, "item": m, "draw": self._draws, "vaos": {},
                 "vbo": self.ctx.buffer(np.hstack([m.vertices, n, c]).astype("f4").tobytes()),
                 "ibo": self.ctx.buffer(np.asarray(m.faces, dtype="i4").tobytes())}
            self._cache[slot] = e
        vao = e["vaos"].get(id(prog))
        if vao is None:
            names = [k for k in ("in_position", "in_normal", "in_color") if k in prog]
            fmt = " ".join("3f" if k in names else "12x" for k in ("in_position", "in_normal", "in_color"))
            vao = e["vaos"][id(prog)] = self.ctx.vertex_array(prog, [(e["vbo"], fmt, *names)], e["ibo"])
        return vao

    def _release_slot(self, slot: int) -> None:
        e = self._cache.pop(slot, None)
        if e is not None:
            for vao in e["vaos"].values():
                vao.release()
            e["vbo"].release()
            e["ibo"].release()

    def _drop_cache(self, keep: int) -> None:
        """Release the slots from ``keep`` on (meshes the scene no longer has)."""
        for slot in [k for k in self._cache if k >= keep]:
            self._release_slot(slot)

    @staticmethod
    def _ground_square(scene: Scene) -> tuple[float, float, float, float]:
        """(cx, cz, half size, height) of the ground under the scene's meshes."""
        lo, hi = scene.bounds()
        g = float(lo[1]) if scene.ground is None else float(scene.ground)
        half = float(max(hi[0] - lo[0], hi[2] - lo[2], 0.6 * (hi[1] - g)) * 0.9 + 0.3)
        return float((lo[0] + hi[0]) / 2), float((lo[2] + hi[2]) / 2), half, g

    def _shadow_pass(self, scene: Scene, square) -> None:
        ctx = self.ctx
        cx, cz, half, g = square
        self._shadow_fbo.use()
        self._shadow_fbo.viewport = (0, 0, 256, 256)
        self._shadow_fbo.clear(0.0, 0.0, 0.0, 0.0)
        ctx.disable(self._mgl.DEPTH_TEST)
        ctx.enable(self._mgl.BLEND)
        ctx.blend_equation = self._mgl.MAX
        p = self.shadow_prog
        p["u_center"].value = (cx, cz)
        p["u_half"].value = half
        p["u_ground"].value = g
        for k, m in enumerate(scene.meshes):
            self._mesh_vao(p, k, m).render(self._mgl.TRIANGLES)
        ctx.blend_equation = self._mgl.FUNC_ADD
        ctx.disable(self._mgl.BLEND)

    def draw(self, scene: Scene, camera: Camera, size: tuple[int, int]) -> None:
        ctx = self.ctx
        self._draws += 1
        stage = scene.style == "stage"
        if scene.style not in ("sheet", "stage"):
            raise ValueError(f"scene.style: expected 'sheet' or 'stage', got {scene.style!r}")
        target = ctx.fbo  # the framebuffer the caller bound (a window's, or ours)
        square = self._ground_square(scene) if stage and scene.meshes else None
        if square is not None and float(camera.eye[1]) < square[3]:
            square = None  # seen from under the ground (a negative elevation): it would hide the subject
        if square is not None:
            self._shadow_pass(scene, square)
            target.use()
        ctx.viewport = (0, 0, *size)
        ctx.clear(*scene.background, 1.0, depth=1.0)
        vp = camera.view_proj(size[0] / size[1]).astype("f4")
        ctx.enable(self._mgl.DEPTH_TEST)
        if square is not None:
            cx, cz, half, g = square
            gp = self.ground_prog
            gp["u_view_proj"].write(vp.T.tobytes())
            self._shadow_tex.use(0)
            _uniforms(gp, u_center=(cx, cz), u_half=half,
                      u_ground=g - 1e-3,  # just under the soles: no z-fighting with them
                      u_color=(0.62, 0.62, 0.63), u_background=tuple(scene.background), u_texel=1.0 / 256,
                      u_shadow=0, u_strength=float(scene.contact_shadow))
            self._ground_vao.render(self._mgl.TRIANGLE_STRIP)
        prog = self.stage_prog if stage else self.mesh_prog
        prog["u_view_proj"].write(vp.T.tobytes())
        prog["u_model"].write(np.eye(4, dtype="f4").tobytes())
        prog["u_eye"].value = tuple(float(x) for x in camera.eye)
        if stage:
            # lights placed relative to the camera, so the subject is lit from the viewer's side as it turns
            fwd = np.asarray(camera.target, float) - np.asarray(camera.eye, float)
            fwd[1] = 0.0
            fwd /= max(np.linalg.norm(fwd), 1e-9)
            right = np.cross(fwd, [0.0, 1.0, 0.0])
            back = -fwd
            prog["u_key_dir"].value = tuple(float(x) for x in back * 0.8 + right * 0.6 + np.array([0, 0.9, 0]))
            prog["u_fill_dir"].value = tuple(float(x) for x in back * 0.7 - right * 0.8 + np.array([0, 0.2, 0]))
            prog["u_rim_dir"].value = tuple(float(x) for x in -back * 0.9 + np.array([0, 0.5, 0]))
        ctx.wireframe = bool(scene.wireframe)
        try:
            for k, m in enumerate(scene.meshes):
                self._mesh_vao(prog, k, m).render(self._mgl.TRIANGLES)
        finally:
            ctx.wireframe = False
        self._drop_cache(len(scene.meshes))
        # Skeletons sit inside the mesh: draw them over it, without depth test.
        ctx.disable(self._mgl.DEPTH_TEST)
        self.line_prog["u_view_proj"].write(vp.T.tobytes())
        self.line_prog["u_viewport"].value = (size[0] / 2.0, size[1] / 2.0)
        for s in scene.skeletons:
            seg = [(i, p) for i, p in enumerate(s.parents) if p >= 0]
            if not seg:
                continue
            pts = np.asarray([[s.joints[p], s.joints[i]] for i, p in seg]).reshape(-1, 3).astype("f4")
            vbo = ctx.buffer(pts.tobytes())
            vao = ctx.vertex_array(self.line_prog, [(vbo, "3f", "in_position")])
            self.line_prog["u_width"].value = float(s.width) / 2.0  # the quad spans +-u_width
            self.line_prog["u_color"].value = tuple(s.color)
            vao.render(self._mgl.LINES)
            vao.release(); vbo.release()
        if scene.overlays:
            self._draw_overlays(scene.overlays, size)

    def _draw_overlays(self, overlays: list[OverlayItem], size: tuple[int, int]) -> None:
        ctx = self.ctx
        ctx.enable(self._mgl.BLEND)
        ctx.blend_func = self._mgl.SRC_ALPHA, self._mgl.ONE_MINUS_SRC_ALPHA
        self.hud_prog["u_viewport"].value = (float(size[0]), float(size[1]))
        for o in overlays:
            img = np.ascontiguousarray(o.image, dtype=np.uint8)
            if img.ndim != 3 or img.shape[2] != 4:
                raise ValueError(f"overlay image: expected (H, W, 4) uint8, got {img.shape}")
            h, w = img.shape[:2]
            tex = ctx.texture((w, h), 4, img.tobytes())
            tex.filter = (self._mgl.NEAREST, self._mgl.NEAREST)
            tex.use(0)
            self.hud_prog["u_image"].value = 0
            self.hud_prog["u_rect"].value = (float(o.x), float(o.y), float(w), float(h))
            self._hud_vao.render(self._mgl.TRIANGLE_STRIP)
            tex.release()
        ctx.disable(self._mgl.BLEND)

    def release(self) -> None:
        with self.ctx:
            self._drop_cache(0)
            if self._fbo is not None:
                self._fbo.release()
                self._fbo = None
            for obj in (self._ground_vao, self._hud_vao, self._quad, self._unit, self._shadow_fbo, self._shadow_tex,
                        self.mesh_prog, self.stage_prog, self.shadow_prog, self.ground_prog, self.hud_prog,
                        self.line_prog):
                obj.release()
        if self._owns_ctx:
            self.ctx.release()

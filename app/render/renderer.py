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

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        pts = [m.vertices for m in self.meshes] + [s.joints for s in self.skeletons]
        allp = np.concatenate([p.reshape(-1, 3) for p in pts]) if pts else np.zeros((1, 3))
        return allp.min(0), allp.max(0)


def create_headless_context():
    """A standalone OpenGL 3.3+ context through EGL (Mesa llvmpipe where there is no GPU)."""
    import moderngl
    try:
        return moderngl.create_standalone_context(require=330, backend="egl")
    except Exception as e:
        raise RuntimeError(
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
        self.line_prog = self.ctx.program(vertex_shader=shaders.load("lines.vert"),
                                          geometry_shader=shaders.load("lines.geom"),
                                          fragment_shader=shaders.load("lines.frag"))

    @property
    def gl_info(self) -> dict:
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

    def draw(self, scene: Scene, camera: Camera, size: tuple[int, int]) -> None:
        ctx = self.ctx
        ctx.viewport = (0, 0, *size)
        ctx.clear(*scene.background, 1.0, depth=1.0)
        vp = camera.view_proj(size[0] / size[1]).astype("f4")
        ctx.enable(self._mgl.DEPTH_TEST)
        self.mesh_prog["u_view_proj"].write(vp.T.tobytes())
        self.mesh_prog["u_model"].write(np.eye(4, dtype="f4").tobytes())
        self.mesh_prog["u_eye"].value = tuple(float(x) for x in camera.eye)
        for m in scene.meshes:
            n = m.normals if m.normals is not None else vertex_normals(m.vertices, m.faces)
            c = m.colors if m.colors is not None else np.broadcast_to(np.asarray(m.color, float), m.vertices.shape)
            vbo = ctx.buffer(np.hstack([m.vertices, n, c]).astype("f4").tobytes())
            ibo = ctx.buffer(np.asarray(m.faces, dtype="i4").tobytes())
            vao = ctx.vertex_array(self.mesh_prog, [(vbo, "3f 3f 3f", "in_position", "in_normal", "in_color")], ibo)
            vao.render(self._mgl.TRIANGLES)
            vao.release(); vbo.release(); ibo.release()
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

    def release(self) -> None:
        with self.ctx:
            if self._fbo is not None:
                self._fbo.release()
                self._fbo = None
            self.mesh_prog.release()
            self.line_prog.release()
        if self._owns_ctx:
            self.ctx.release()

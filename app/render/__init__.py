"""Rendering: cameras, the moderngl renderer, contact sheets. Shared by previews, recorder and window."""


class HeadlessGLError(RuntimeError):
    """No OpenGL context could be made without a display (EGL missing or broken): what to install."""

"""Rendering: cameras, the moderngl renderer, contact sheets. Shared by previews, recorder and window."""

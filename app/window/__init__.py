"""The app's window: the live preview (glfw + moderngl) and its on-screen text."""

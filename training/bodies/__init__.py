"""Body models made by the project itself (the license-free default body)."""

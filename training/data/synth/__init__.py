"""Synthetic clothed subjects: a body plus garments whose shape depends on pose, scanned into
meshes with no correspondence to the body. The project's default training data."""

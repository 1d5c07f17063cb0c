"""What a frame needs: body, pose sources, grid, mesh (numpy + onnxruntime, never torch)."""
from pathlib import Path

ASSETS = Path(__file__).resolve().parent / "assets"
"""Bundled data: the default body and the demo motion, each with its provenance file."""

"""Mesh files: header counts checked before trimesh reads, face indices checked after."""
import numpy as np
import pytest

from training.data.meshio import MeshFileError, load_mesh, save_mesh

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
F = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl"])
def test_round_trip(tmp_path, suffix):
    v, f = load_mesh(save_mesh(tmp_path / f"m{suffix}", V, F))
    assert len(f) == 4 and np.allclose(np.unique(v, axis=0), np.unique(V, axis=0))  # STL repeats vertices


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_overstated_ply_counts_are_refused_before_reading(tmp_path, encoding):
    import trimesh
    raw = trimesh.Trimesh(V, F, process=False).export(file_type="ply", encoding=encoding)
    for old, new in ((b"element vertex 4", b"element vertex 999999999"), (b"element face 4", b"element face 99999999")):
        (tmp_path / "m.ply").write_bytes(raw.replace(old, new))
        with pytest.raises(MeshFileError, match=r"m.ply: the header promises .*99999999 .* but the file holds"):
            load_mesh(tmp_path / "m.ply")
    (tmp_path / "m.ply").write_bytes(raw.replace(b"property float x", b"property quaternion x"))
    with pytest.raises(MeshFileError, match="m.ply: header line 5"):
        load_mesh(tmp_path / "m.ply")


def test_out_of_range_faces_and_stray_bytes(tmp_path):
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(MeshFileError, match="bad.obj"):
        load_mesh(tmp_path / "bad.obj")
    (tmp_path / "latin1.obj").write_bytes(b"# caf\xe9\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert load_mesh(tmp_path / "latin1.obj")[1].shape == (1, 3)
    (tmp_path / "points.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                          b"property float y\nproperty float z\nend_header\n0 0 0\n")
    with pytest.raises(MeshFileError, match="points.ply: no triangles"):
        load_mesh(tmp_path / "points.ply")

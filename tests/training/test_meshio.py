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


def _sphere():
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=2)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_obj_relative_indices_name_the_vertices_read_so_far(tmp_path):
    """``f -3 -2 -1`` (the OBJ specification's relative indices) named the file's last three
    vertices for every face, and the scan was refused as being in the wrong units."""
    v, f = _sphere()
    lines = []
    for t in f:  # each face's three vertices written just before it, then named relatively
        lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v[t]] + ["vt 0.5 0.5", "f -3/-1 -2/-1 -1/-1"]
    (tmp_path / "rel.obj").write_text("\n".join(lines) + "\n")
    rv, rf = load_mesh(tmp_path / "rel.obj")
    np.testing.assert_allclose(np.sort(rv[rf].reshape(-1, 9), axis=0), np.sort(v[f].reshape(-1, 9), axis=0), atol=1e-6)
    assert len(rv) == len(v)  # welded by position, as the corners' texture coordinates split them


def test_texture_seams_are_welded(tmp_path):
    """A textured scan's vertices split at every seam of its atlas (each corner its own texture
    coordinate): the vertex normals, the normal targets and ngif eval's truth normals, were one-sided
    along the seams."""
    v, f = _sphere()
    uv = np.random.default_rng(0).random((3 * len(f), 2))  # every corner its own: every edge a seam
    lines = ["mtllib scan.mtl"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v] + \
        [f"vt {a:.5f} {b:.5f}" for a, b in uv] + ["usemtl skin"] + \
        [f"f {t[0] + 1}/{3 * k + 1} {t[1] + 1}/{3 * k + 2} {t[2] + 1}/{3 * k + 3}" for k, t in enumerate(f)]
    (tmp_path / "tex.obj").write_text("\n".join(lines) + "\n")
    tv, tf = load_mesh(tmp_path / "tex.obj")
    assert len(tv) == len(v) and len(tf) == len(f)
    np.testing.assert_allclose(np.sort(tv[tf].reshape(-1, 9), axis=0), np.sort(v[f].reshape(-1, 9), axis=0), atol=1e-6)


@pytest.mark.parametrize("suffix", [".stl", ".obj"])
def test_a_soup_of_triangles_is_welded_so_faces_wound_the_other_way_are_seen(tmp_path, suffix):
    """An STL holds each triangle's own three vertices, and an OBJ of several objects repeats the
    vertices where they meet: the winding check saw no neighbours, and a patch of faces wound the other
    way trained with wrong signs and inward normal targets, where the same mesh as a PLY was re-wound."""
    import trimesh
    from training.data.sampling import rewound
    v, f = _sphere()
    f = f.copy()
    f[: len(f) // 12] = f[: len(f) // 12, ::-1]  # a patch wound the other way
    path = tmp_path / f"soup{suffix}"
    if suffix == ".stl":
        trimesh.Trimesh(v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3), process=False).export(path)
    else:  # two objects, each with its own copy of the vertices
        half = len(f) // 2
        lines = []
        for k, part in enumerate((f[:half], f[half:])):
            lines += [f"o part{k}"] + [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
            lines += [f"f {a + 1 + k * len(v)} {b + 1 + k * len(v)} {c + 1 + k * len(v)}" for a, b, c in part]
        path.write_text("\n".join(lines) + "\n")
    sv, sf = load_mesh(path)
    assert len(sv) == len(v) and len(sf) == len(f)
    fixed = rewound(sv, sf)
    assert fixed is not None and trimesh.Trimesh(sv, fixed, process=False).is_winding_consistent


def test_an_obj_of_two_objects_with_a_short_seam_is_welded_and_its_cache_key_is_new(tmp_path):
    """Two objects meeting along a seam of 0.5 % of the vertices (a body and its head): under the 1 %
    that welds any mesh, but an OBJ of several parts is welded whatever its seam; the sample cache's key
    of an STL or OBJ changed with it (their samples made before are made again), a PLY's did not."""
    import trimesh
    from training.data.cache import record_key
    from training.data.sampling import SamplingConfig
    from training.data.scans import ScanRecord
    m = trimesh.creation.icosphere(subdivisions=6)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    top = v[f].mean(1)[:, 1] > 0.95  # a cap of the sphere as its own object
    cap = np.unique(f[top])
    index = {int(i): len(v) + k for k, i in enumerate(cap)}
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v] + ["o body"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[~top]]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v[cap]] + ["o head"]
    lines += [f"f {index[a] + 1} {index[b] + 1} {index[c] + 1}" for a, b, c in f[top]]
    (tmp_path / "two.obj").write_text("\n".join(lines) + "\n")
    tv, tf = load_mesh(tmp_path / "two.obj")
    assert len(tv) == len(v) and len(tf) == len(f)
    assert trimesh.Trimesh(tv, tf, process=False).is_watertight
    keys = {}
    for suffix in (".obj", ".stl", ".ply"):
        rec = ScanRecord(scan=tmp_path / f"k{suffix}", pose=np.zeros(72), trans=np.zeros(3))
        rec.scan.write_bytes(b"same bytes")
        keys[suffix] = record_key(rec, SamplingConfig(), "default")
    from training.data.meshio import READER_VERSIONS
    assert keys[".obj"] == keys[".stl"] != keys[".ply"] and ".ply" not in READER_VERSIONS  # (the same bytes each)


def test_a_pinch_of_two_vertices_at_one_point_is_left_as_it_is(tmp_path):
    """Marching cubes leaves a pinch or two (two vertices at one point, as ngif synth's ground truth
    has): welding every repeated vertex left two triangles of no area there and the winding check
    called a well wound mesh "wound both ways". A mesh with under 1 % of its vertices repeated is read
    as it is; a soup's triangles of no area after welding are dropped."""
    import trimesh
    v, f = _sphere()
    touch = np.vstack([v, 2 * v[0] - v])  # two spheres touching at one point, each its own vertex there
    save_mesh(tmp_path / "pinch.ply", touch, np.vstack([f, f[:, ::-1] + len(v)]))
    pv, pf = load_mesh(tmp_path / "pinch.ply")
    assert len(pv) == 2 * len(v) and len(pf) == 2 * len(f)
    tri = np.vstack([v[f], [[v[1], v[1], v[2]]]])  # a soup, one of its triangles with two corners at one point
    trimesh.Trimesh(tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3), process=False).export(tmp_path / "s.stl")
    sv, sf = load_mesh(tmp_path / "s.stl")
    assert len(sv) == len(v) and len(sf) == len(f)


def test_a_ply_naming_a_texture_is_read_without_looking_for_it(tmp_path, caplog):
    """A PLY as MeshLab and scanners save it (``comment TextureFile scan.jpg``, a texcoord list per
    face) logged trimesh's traceback ("unable to load image!") for each scan read."""
    import logging
    v, f = _sphere()
    head = ["ply", "format binary_little_endian 1.0", "comment TextureFile scan.jpg", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z", f"element face {len(f)}",
            "property list uchar int vertex_indices", "property list uchar float texcoord", "end_header"]
    fd = np.dtype([("n", "u1"), ("i", "<i4", (3,)), ("m", "u1"), ("uv", "<f4", (6,))])
    fa = np.zeros(len(f), fd)
    fa["n"], fa["i"], fa["m"], fa["uv"] = 3, f, 6, np.random.default_rng(1).random((len(f), 6))
    (tmp_path / "scan.ply").write_bytes(("\n".join(head) + "\n").encode() + v.astype("<f4").tobytes() + fa.tobytes())
    with caplog.at_level(logging.DEBUG, logger="trimesh"):
        pv, pf = load_mesh(tmp_path / "scan.ply")
    assert len(pf) == len(f) and len(pv) == len(v)
    assert not [r for r in caplog.records if r.exc_info or r.levelno >= logging.WARNING], caplog.text

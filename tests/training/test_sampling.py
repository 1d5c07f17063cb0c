"""Sampled signed distances against analytic and brute-force references; holes don't flip signs."""
import numpy as np

from runtime.body import pose_body
from training.data.sampling import SamplingConfig, sample_scan, signed_distance


def icosphere(r=0.4, sub=5):
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def test_sphere_sdf_matches_analytic(default_body):
    v, f = icosphere()
    s = sample_scan(v, f, np.zeros(72), None, np.zeros(3), default_body,
                    SamplingConfig(surface=2000, per_sigma=3000, sigmas=(0.01, 0.1)))
    for k in range(2):
        p, sdf = s[f"near{k}_points"], s[f"near{k}_sdf"]
        exact = np.linalg.norm(p, axis=1) - 0.4
        # the mesh's chord error at 5 subdivisions is ~0.1 mm
        np.testing.assert_allclose(sdf, exact, atol=5e-4)
        n = s[f"near{k}_normals"]
        np.testing.assert_allclose(np.sum(n * p / np.linalg.norm(p, axis=1, keepdims=True), 1), 1, atol=2e-3)
    assert np.abs(np.linalg.norm(s["surface_points"], axis=1) - 0.4).max() < 5e-4
    assert s["body_vertices"].shape == (default_body.num_vertices, 3)


def _point_triangle_distance(p, tri):
    """Exact distance from each point (P, 3) to each triangle (T, 3, 3), brute force: (P, T)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    nn = n / np.linalg.norm(n, axis=1, keepdims=True)
    d = []
    for q in p:
        # distance to the plane if the projection falls inside, else to the three edges
        h = np.sum((q - a) * nn, axis=1)
        proj = q - h[:, None] * nn
        def inside(u, v, w):
            return np.sum(np.cross(v - u, proj - u) * n, axis=1) >= 0
        ins = inside(a, b, c) & inside(b, c, a) & inside(c, a, b)
        def seg(u, v):
            t = np.clip(np.sum((q - u) * (v - u), 1) / np.sum((v - u) ** 2, 1), 0, 1)
            return np.linalg.norm(q - (u + t[:, None] * (v - u)), axis=1)
        e = np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(c, a))
        d.append(np.where(ins, np.abs(h), e).min())
    return np.array(d)


def _winding_number(p, v, f):
    """Generalized winding number by summing solid angles (Van Oosterom & Strackee)."""
    out = []
    for q in p:
        a, b, c = v[f[:, 0]] - q, v[f[:, 1]] - q, v[f[:, 2]] - q
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la \
            + np.einsum("ij,ij->i", c, a) * lb
        out.append(np.sum(2 * np.arctan2(num, den)) / (4 * np.pi))
    return np.array(out)


def test_posed_body_sdf_matches_brute_force(default_body, walk_seq, rng):
    pb = pose_body(default_body, walk_seq.poses[200])
    v, f = pb.vertices[0], default_body.faces
    surf = v[rng.choice(len(v), 60)]
    p = surf + rng.normal(scale=0.03, size=surf.shape)
    S, _, _ = signed_distance(p, v, f)
    ref = _point_triangle_distance(p, v[f]) * np.where(_winding_number(p, v, f) > 0.5, -1, 1)
    np.testing.assert_allclose(S, ref, atol=1e-7)


def test_scan_with_a_hole_keeps_inside_outside_far_from_it(rng):
    v, f = icosphere(0.4, 4)
    centroid = v[f].mean(1)
    keep = ~((centroid[:, 2] > 0.3) & (np.linalg.norm(centroid[:, :2], axis=1) < 0.2))  # a 0.2-radius hole on top
    f = f[keep]
    p = rng.uniform(-0.6, 0.6, size=(4000, 3))
    r = np.linalg.norm(p, axis=1)
    far = (np.abs(r - 0.4) > 0.03) & (p[:, 2] < 0.2)  # away from the surface and from the hole
    S, _, _ = signed_distance(p[far], v, f)
    assert np.array_equal(S < 0, r[far] < 0.4)


def test_spatial_order_is_a_local_permutation(rng):
    from training.data.sampling import spatial_order
    p = rng.uniform(-1, 1, size=(5000, 3))
    o = spatial_order(p)
    assert np.array_equal(np.sort(o), np.arange(len(p)))
    step = lambda q: np.linalg.norm(np.diff(q, axis=0), axis=1).mean()  # noqa: E731
    assert step(p[o]) < 0.25 * step(p)  # neighbours in the order are neighbours in space
    assert len(spatial_order(np.zeros((0, 3)))) == 0
    assert np.array_equal(spatial_order(np.ones((4, 3))), np.arange(4))  # no extent: kept in order
    q = p[:6].copy()
    q[2, 1] = np.nan
    q[4, 0] = np.inf
    assert list(spatial_order(q)[-2:]) == [2, 4]


def test_in_spatial_order_answers_in_the_callers_order(rng):
    """Every returned array comes back row for row; the answers equal the unordered query's."""
    import igl
    from training.data.sampling import in_spatial_order
    p = rng.uniform(-1, 1, size=(300, 3))
    seen = []

    def query(q):
        seen.append(q)
        return q * 2.0, np.arange(len(q))
    doubled, rank = in_spatial_order(query, p)
    np.testing.assert_array_equal(doubled, p * 2.0)
    assert not np.array_equal(seen[0], p)  # the query did see another order
    np.testing.assert_array_equal(seen[0][rank], p)
    v, f = icosphere(0.4, 3)
    d = in_spatial_order(lambda q: igl.point_mesh_squared_distance(q, v, f)[0], p)
    np.testing.assert_array_equal(d, igl.point_mesh_squared_distance(p, v, f)[0])

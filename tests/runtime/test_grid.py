"""Coarse-to-fine grid evaluation and marching cubes against dense references."""
import numpy as np
import pytest

from runtime.grid import GridSpec, evaluate_dense, evaluate_sparse
from runtime.mesh import extract_surface


def sphere(p):
    return np.linalg.norm(p - [0.1, 0.0, -0.05], axis=1) - 0.3


def box(p):
    q = np.abs(p) - [0.25, 0.4, 0.15]
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


@pytest.mark.parametrize("f", [sphere, box])
def test_sparse_matches_dense_where_the_surface_is(f):
    spec = GridSpec.around([-0.5] * 3, [0.5] * 3, 0.02, levels=3)
    g = evaluate_sparse(f, spec)
    d = evaluate_dense(f, spec)
    assert g.values.shape == d.shape == spec.shape
    np.testing.assert_allclose(g.values[g.mask], d[g.mask], atol=1e-6)
    assert np.array_equal(np.sign(g.values), np.sign(d))  # the right side everywhere
    # every fine cell the surface crosses is in the mask
    s = np.sign(d)
    crossed = np.zeros(d.shape, bool)
    for ax in range(3):
        a, b = [slice(None)] * 3, [slice(None)] * 3
        a[ax], b[ax] = slice(0, -1), slice(1, None)
        ch = s[tuple(a)] != s[tuple(b)]
        crossed[tuple(a)] |= ch
        crossed[tuple(b)] |= ch
    assert not (crossed & ~g.mask).any()
    assert g.queries < 0.5 * d.size


def test_marching_cubes_outward_and_on_the_surface():
    spec = GridSpec.around([-0.5] * 3, [0.5] * 3, 0.01, levels=3)
    m = extract_surface(evaluate_sparse(sphere, spec))
    c = np.array([0.1, 0.0, -0.05])
    r = np.linalg.norm(m.vertices - c, axis=1)
    assert np.abs(r - 0.3).max() < 2e-3
    assert np.mean(np.sum(m.normals * (m.vertices - c), axis=1) > 0) > 0.999
    tri = m.vertices[m.faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    big = np.linalg.norm(fn, axis=1) > 1e-8
    assert np.mean((np.sum(fn * (tri.mean(1) - c), axis=1) > 0)[big]) > 0.999


def test_empty_and_bad_grid():
    spec = GridSpec.around([-0.5] * 3, [0.5] * 3, 0.05, levels=2)
    m = extract_surface(evaluate_sparse(lambda p: np.ones(len(p)), spec))
    assert len(m.faces) == 0
    with pytest.raises(ValueError, match="whole coarse cells"):
        evaluate_sparse(sphere, GridSpec(np.zeros(3), np.ones(3) * 0.33, 0.01, levels=3))


def test_unique_indices_match_numpy_across_calls_and_threads():
    """runtime.grid._unique keeps a scratch array between calls (per thread): stale entries from
    a larger grid, a smaller grid after it, and two threads at once must not change the answer."""
    import threading

    from runtime.grid import _unique
    rng = np.random.default_rng(1)
    for size in (5000, 2_000_000, 70_000, 2_000_000, 300):
        for n in (0, 10, 1500, 40_000, 600_000):
            flat = rng.integers(0, size, n)
            np.testing.assert_array_equal(_unique(flat, size), np.unique(flat))
    errors = []

    def worker(seed):
        r = np.random.default_rng(seed)
        for _ in range(20):
            flat = r.integers(0, 100_000, 30_000)
            if not np.array_equal(_unique(flat, 100_000), np.unique(flat)):
                errors.append(seed)
    threads = [threading.Thread(target=worker, args=(s,)) for s in (2, 3)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert not errors

"""Metrics of shape under clothing (shellfit.fitting.scans.metrics)."""
import numpy as np
import pytest
import trimesh

from shellfit.fitting.scans import point_surface_distance, segmentation_accuracy, surface_error


def _plane(n, size=1.0, z=0.0):
    g = np.linspace(0, size, n)
    X, Y = np.meshgrid(g, g, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.full(n * n, z)]
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = np.concatenate([np.c_[a, a + n, a + 1], np.c_[a + 1, a + n, a + n + 1]])
    return V, F


def test_zero_for_identical_meshes_in_any_vertex_order():
    s = trimesh.creation.icosphere(3)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    perm = np.random.default_rng(0).permutation(len(V))
    inv = np.argsort(perm)
    err = surface_error(V, F, V[perm], inv[F])
    assert err.rms == 0.0 and err.mean == 0.0 and err.max == 0.0


def test_symmetric():
    a = trimesh.creation.icosphere(3, radius=1.0)
    b = trimesh.creation.capsule(height=0.8, radius=0.7)
    e1 = surface_error(a.vertices, a.faces, b.vertices, b.faces)
    e2 = surface_error(b.vertices, b.faces, a.vertices, a.faces)
    assert e1.rms == pytest.approx(e2.rms, rel=1e-12) and e1.mean == pytest.approx(e2.mean, rel=1e-12)
    assert e1.rms_a_to_b == pytest.approx(e2.rms_b_to_a, rel=1e-12)
    assert e1.rms > 0.05


def test_parallel_planes_closed_form_at_any_resolution():
    h = 0.037
    Va, Fa = _plane(7)
    Vb, Fb = _plane(23, z=h)                         # another resolution and connectivity
    for weighted in (True, False):
        err = surface_error(Va, Fa, Vb, Fb, area_weighted=weighted)
        assert err.rms == pytest.approx(h, rel=1e-12) and err.mean == pytest.approx(h, rel=1e-12)
        assert err.max == pytest.approx(h, rel=1e-12)


def test_concentric_spheres_closed_form():
    r1, r2 = 1.0, 1.05
    a = trimesh.creation.icosphere(5, radius=r1)
    b = trimesh.creation.icosphere(4, radius=r2)
    err = surface_error(a.vertices, a.faces, b.vertices, b.faces)
    sag = r2 * (1 - np.cos(np.max(b.edges_unique_length) / r2))   # chord error of the coarse sphere
    assert abs(err.rms - (r2 - r1)) < sag and abs(err.mean - (r2 - r1)) < sag


def test_one_sided_error_misses_what_two_sided_sees():
    # a hemisphere patch (A) against the full sphere (B): A -> B is 0, B -> A is not
    s = trimesh.creation.icosphere(3)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    keep = V[F].mean(1)[:, 2] > 0
    err = surface_error(V, F[keep], V, F)
    assert err.rms_a_to_b == 0.0 and err.rms_b_to_a > 0.3 and err.rms == pytest.approx(err.rms_b_to_a / np.sqrt(2))


def test_per_part_errors():
    h = 0.02
    Va, Fa = _plane(9)
    Vb, Fb = _plane(9, z=h)
    Vb[Vb[:, 0] > 0.5, 2] = h                                   # unchanged: all at h
    pa = (Va[:, 0] > 0.5).astype(int)
    pb = (Vb[:, 0] > 0.5).astype(int)
    err = surface_error(Va, Fa, Vb, Fb, pa, pb, part_names={0: "left", 1: "right"})
    assert set(err.parts) == {"left", "right"}
    for p in err.parts.values():
        assert p["rms"] == pytest.approx(h, rel=1e-9)
    with pytest.raises(ValueError, match="parts_a, parts_b"):
        surface_error(Va, Fa, Vb, Fb, pa, None)
    with pytest.raises(ValueError, match="parts_a, parts_b"):
        surface_error(Va, Fa, Vb, Fb, pa[:3], pb)


def test_point_surface_distance_against_a_naive_loop():
    rng = np.random.default_rng(1)
    V = rng.normal(size=(3, 3))
    P = rng.normal(size=(50, 3))
    d = point_surface_distance(P, V, [[0, 1, 2]])
    # naive: minimise over a fine barycentric grid
    t = np.linspace(0, 1, 401)
    A, B = np.meshgrid(t, t, indexing="ij")
    ok = A + B <= 1
    X = V[0] + A[ok][:, None] * (V[1] - V[0]) + B[ok][:, None] * (V[2] - V[0])
    naive = np.linalg.norm(P[:, None] - X[None], axis=2).min(1)
    assert np.all(d <= naive + 1e-12) and np.allclose(d, naive, atol=5e-3)


def test_validation():
    V, F = _plane(3)
    with pytest.raises(ValueError, match="verts_a"):
        surface_error(np.zeros((0, 3)), F, V, F)
    with pytest.raises(ValueError, match="faces_b"):
        surface_error(V, F, V, F + 100)
    with pytest.raises(ValueError, match="verts_b"):
        surface_error(V, F, np.full_like(V, np.nan), F)


def test_segmentation_accuracy():
    y = np.array([0, 0, 0, 1, 1])
    s = segmentation_accuracy(np.array([1.0, 1.0, 0.0, 0.0, 1.0]), y)
    assert s.accuracy == pytest.approx(0.6) and s.skin_recall == pytest.approx(2 / 3) and s.cloth_recall == 0.5
    assert segmentation_accuracy(1.0 - y, y).accuracy == 1.0
    assert np.isnan(segmentation_accuracy(np.ones(3), np.zeros(3, int)).cloth_recall)
    with pytest.raises(ValueError, match="labels"):
        segmentation_accuracy(np.ones(3), np.array([0, 2, 1]))
    with pytest.raises(ValueError, match="labels"):
        segmentation_accuracy(np.ones(3), np.zeros(4, int))
    with pytest.raises(ValueError, match="skin_probability"):
        segmentation_accuracy(np.array([0.5, 1.5]), np.array([0, 1]))

"""Orientation checks of point maps (mirrored parts), the orientation-aware per-shape selection, the
selection at an intermediate size (k_select) and the rest-pose ground truth of the generated family."""
from dataclasses import replace

import numpy as np
import pytest

from shellfit.correspondence import MatchConfig, laplace_beltrami_basis, match_shapes
from shellfit.correspondence.selection import orientation_signs, reversed_fraction, vertex_normals
from shellfit.mesh import grid, icosphere


def _basis(v, f, k=8):
    return laplace_beltrami_basis(np.asarray(v, dtype=np.float64), np.asarray(f), k=k, cache=False)


def _plane(n=9):
    v, f = grid(n, n, size=(n - 1.0, n - 1.0))  # unit spacing, normals +z
    v = v.numpy() - (n - 1) / 2.0  # centred: a quarter turn maps vertices onto vertices
    return v, f.numpy()


def _interior(v, n=9):
    return np.flatnonzero((np.abs(v[:, 0]) < (n - 1) / 2.0 - 1.5) & (np.abs(v[:, 1]) < (n - 1) / 2.0 - 1.5))


def _perm_of(v, w):
    """Index ``p`` with ``w[p[a]] == v[a]`` (exact positions)."""
    from scipy.spatial import cKDTree

    d, p = cKDTree(w).query(v)
    assert d.max() < 1e-9
    return p


def test_vertex_normals_closed_form():
    v, f = _plane(4)
    assert np.allclose(vertex_normals(v, f), [0.0, 0.0, 1.0])
    assert np.allclose(vertex_normals(v, f[:, ::-1]), [0.0, 0.0, -1.0])


def test_orientation_signs_closed_form_on_a_plane():
    v, f = _plane()
    b = _basis(v, f)
    rows = _interior(v)
    ident = np.arange(len(v))
    s = orientation_signs(b, b, ident, delta=1.0, rows=rows)
    assert np.allclose(s, 1.0)
    # a quarter turn keeps the orientation: +1
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    p = _perm_of(v @ R.T, v)
    assert np.allclose(orientation_signs(b, b, p, delta=1.0, rows=rows), 1.0)
    # the mirror x -> -x reverses it: -1
    p = _perm_of(v * np.array([-1.0, 1.0, 1.0]), v)
    assert np.allclose(orientation_signs(b, b, p, delta=1.0, rows=rows), -1.0)
    # a shear of the target, x' = x + t y: the sine of the image angle is 1 / sqrt(1 + t^2)
    t = 0.7
    w = v.copy()
    w[:, 0] += t * v[:, 1]
    bw = _basis(w, f)
    assert np.allclose(orientation_signs(b, bw, ident, delta=1.0, rows=rows), 1.0 / np.sqrt(1.0 + t * t))
    with pytest.raises(ValueError, match="p2p_ij"):
        orientation_signs(b, b, ident[:-1])
    with pytest.raises(ValueError, match="delta"):
        orientation_signs(b, b, ident, delta=0.0)


def _ellipsoid(subdiv=3):
    v, f = icosphere(subdiv)
    v = v.numpy() * np.array([1.0, 1.6, 0.8])  # mirror-symmetric about x = 0 (icosphere is symmetric)
    return v, f.numpy()


def test_reversed_fraction_identity_mirror_and_mirrored_half():
    v, f = _ellipsoid()
    b = _basis(v, f, k=40)
    ident = np.arange(len(v))
    sym = _perm_of(v * np.array([-1.0, 1.0, 1.0]), v)  # mirror partner of every vertex
    assert reversed_fraction(b, b, ident) == 0.0
    assert reversed_fraction(b, b, sym) == pytest.approx(1.0)
    # mirrored on the lower half only (like a pair of swapped legs): about half the area reversed
    half = np.where(v[:, 2] < 0, sym, ident)
    r = reversed_fraction(b, b, half)
    assert 0.35 < r < 0.65
    signs = orientation_signs(b, b, half)
    assert np.median(signs[v[:, 2] < -0.3]) < -0.5 and np.median(signs[v[:, 2] > 0.3]) > 0.5


def test_orientation_invariance_rigid_motion_vertex_order_and_reflection():
    v, f = _ellipsoid(2)
    rng = np.random.default_rng(0)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))  # a rotation
    b = _basis(v, f)
    # target moved rigidly and its vertices shuffled: the true map has the same values, exactly
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    w = (v @ Q.T + np.array([0.3, -2.0, 1.0]))[perm]
    bw = _basis(w, inv[f])
    d = 0.3  # above the edge length of this coarse sphere (0.03 sqrt(area) is below it: degenerate, 0)
    assert np.allclose(orientation_signs(b, b, np.arange(len(v))), 0.0)
    s0 = orientation_signs(b, b, np.arange(len(v)), delta=d)
    s1 = orientation_signs(b, bw, inv, delta=d)
    assert np.allclose(s0, s1, atol=1e-12) and (s0 > 0.5).mean() > 0.95
    # source moved rigidly (its tangent frames turn with it, up to the choice of the first axis)
    bq = _basis(v @ Q.T, f)
    assert np.array_equal(np.sign(orientation_signs(bq, b, np.arange(len(v)), delta=d)), np.sign(s0))
    # the target reflected (winding reversed so that its normals stay outward): the sign flips
    M = np.diag([1.0, 1.0, -1.0])
    br = _basis(v @ M, f[:, ::-1])
    assert np.allclose(orientation_signs(b, br, np.arange(len(v)), delta=d), -s0, atol=1e-12)
    assert reversed_fraction(b, br, np.arange(len(v)), delta=d) == pytest.approx(1.0)


def test_match_k_select_continuation_and_alternatives():
    from tests.test_correspondence import SMALL, bumpy_sphere, shuffled

    v, f = bumpy_sphere(2)
    meshes = [(v, f)] + [shuffled(v, f, seed=s)[:2] for s in (3, 4)]
    perms = [None] + [shuffled(v, f, seed=s)[2] for s in (3, 4)]
    V, F = [m[0] for m in meshes], [m[1] for m in meshes]
    cfg = replace(SMALL, k_start=10, step=4, k_final=26, k_alternatives=(8,), alt_trigger=1e9, alt_abs=1e9)
    # alternatives skipped: stopping at k_select = 18 (on the size schedule 14, 18, 22, 26) and continuing
    # gives the maps of the straight refinement
    a = match_shapes(V, F, replace(cfg, k_select=18))
    b = match_shapes(V, F, replace(cfg, k_select=None))
    assert not a.diagnostics["alternatives_run"] and a.network.k == b.network.k == 26
    assert np.abs(a.network.Y - b.network.Y).max() < 1e-10
    # alternatives run and mixed at k_select, with the orientation check: full size, right maps
    c = match_shapes(V, F, replace(cfg, k_select=18, alt_trigger=0, select_orient=10.0))
    assert c.diagnostics["alternatives_run"] and c.network.k == 26 and set(c.choice) <= {8, 12}
    p = c.network.all_p2p()
    for i in (1, 2):
        assert (p[(0, i)] == np.argsort(perms[i])).mean() > 0.99
    assert MatchConfig().select_orient > 0 and 40 in MatchConfig().k_alternatives


def test_family_anchors_located_in_the_rest_pose():
    """Two parallel squares, far apart at rest, touching when posed (like a hand on a thigh): the posed
    nearest remeshed vertex of an anchor can lie on the other square; located in the rest pose, never."""
    from data_tools.correspondence_family import Family, anchor_vertices
    from shellfit.correspondence import farthest_point_sampling
    from shellfit.correspondence.remesh import TestCollection

    v, f = _plane(5)
    rest = np.concatenate([v, v + np.array([0.0, 0.0, 5.0])])
    faces = np.concatenate([f, f + len(v)])
    posed = np.concatenate([v, v + np.array([-2.0 / 3.0, -1.0 / 3.0, 0.01])])  # the second square on the first
    nf = len(faces)
    lf, lb = np.arange(nf), np.full((nf, 3), 1.0 / 3.0)  # "remeshed": one vertex at each face centroid
    pv, rv = posed[faces].mean(1), rest[faces].mean(1)
    tri = np.arange(nf).reshape(-1, 1)[: nf // 3 * 3].reshape(-1, 3)  # faces of the remesh (unused here)
    tc = TestCollection([pv, pv], [tri, tri], np.stack([posed, posed]), faces, [lf, lf], [lb, lb], ["a", "b"],
                        [pv, pv])
    fields = (tc, 0, "other", np.zeros((2, 6)), ["a_pose"] * 2, np.zeros(2, bool), np.zeros(2, bool),
              np.arange(len(rest)))
    a = farthest_point_sampling(posed, 20, seed=0)
    side = (a >= len(v)).astype(int)  # which square each anchor is on
    A, _ = anchor_vertices(Family(*fields, [rv, rv], np.stack([rest, rest])), n_anchors=20)
    assert np.array_equal((A >= len(f)).astype(int), np.stack([side, side]))
    A_posed, _ = anchor_vertices(Family(*fields), n_anchors=20)  # without rest positions: the old behaviour
    assert ((A_posed[0] >= len(f)).astype(int) != side).any()


def test_nearest_neighbor_chunking_gives_the_same_maps():
    """The default chunk (about 2M distances per product) and any explicit one give the exact nearest
    neighbours of a naive loop; a non-positive chunk is refused by name."""
    from shellfit.correspondence.p2p import _chunk_rows, nearest_neighbors, nearest_neighbors_both

    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((700, 12)), rng.standard_normal((500, 12))
    naive_ab = np.array([np.argmin(((b - x) ** 2).sum(1)) for x in a])
    naive_ba = np.array([np.argmin(((a - y) ** 2).sum(1)) for y in b])
    for chunk in (None, 1, 37, 10_000):
        ab, ba = nearest_neighbors_both(a, b, chunk=chunk)
        assert np.array_equal(ab, naive_ab) and np.array_equal(ba, naive_ba)
        assert np.array_equal(nearest_neighbors(a, b, method="brute", chunk=chunk), naive_ab)
    assert _chunk_rows(None, 10_000) == 209 and _chunk_rows(None, 10) == 4096 and _chunk_rows(None, 10**7) == 64
    for bad in (0, -3):
        with pytest.raises(ValueError, match="chunk"):
            nearest_neighbors_both(a, b, chunk=bad)


def test_nearest_neighbors_both_one_product_path_equals_a_naive_loop():
    """From 48 dimensions on one product serves both directions (column maxima merged over the chunks): the
    maps equal a naive loop for every chunk size, on both paths (just below and at the switch); with duplicated
    rows (exact ties) each match is one of the tied copies (a product may round equal rows apart)."""
    from shellfit.correspondence.p2p import _ONE_PRODUCT_MIN_DIM, nearest_neighbors_both

    rng = np.random.default_rng(3)
    for d in (_ONE_PRODUCT_MIN_DIM - 1, _ONE_PRODUCT_MIN_DIM, 150):
        a = rng.standard_normal((230, d))
        b = np.concatenate([a[rng.permutation(230)[:120]] + 0.3 * rng.standard_normal((120, d)),
                            rng.standard_normal((60, d))])
        naive_ab = np.array([np.argmin(((b - x) ** 2).sum(1)) for x in a])
        naive_ba = np.array([np.argmin(((a - y) ** 2).sum(1)) for y in b])
        for chunk in (None, 1, 7, 64, 10_000):
            ab, ba = nearest_neighbors_both(a, b, chunk=chunk)
            assert np.array_equal(ab, naive_ab) and np.array_equal(ba, naive_ba), (d, chunk)
        ba_t, ab_t = nearest_neighbors_both(b, a)  # swapping the arguments swaps the maps
        assert np.array_equal(ab_t, naive_ab) and np.array_equal(ba_t, naive_ba)
        a[200:], b[150:] = a[0], b[3]  # exact duplicates: ties in both directions
        ab, ba = nearest_neighbors_both(a, b, chunk=7)
        dab = ((a - b[ab]) ** 2).sum(1) - np.array([((b - x) ** 2).sum(1).min() for x in a])
        dba = ((b - a[ba]) ** 2).sum(1) - np.array([((a - y) ** 2).sum(1).min() for y in b])
        assert np.abs(dab).max() < 1e-9 and np.abs(dba).max() < 1e-9, d
    for empty in ((np.zeros((0, 60)), np.ones((5, 60))), (np.ones((5, 60)), np.zeros((0, 60)))):
        with pytest.raises(ValueError, match="at least one row"):
            nearest_neighbors_both(*empty)


def test_pair_score_with_cached_frames_is_unchanged():
    """The orientation check with the per-shape frames cached (as in the selection) gives the value of
    the uncached :func:`reversed_fraction` formula, call after call."""
    from shellfit.correspondence.selection import _pair_score, dirichlet_ratio

    v, f = icosphere(2)
    v = v.numpy() * np.array([1.0, 0.8, 0.6])
    f = f.numpy()
    b = _basis(v, f, k=12)
    M = np.diag([-1.0, 1.0, 1.0])
    bm = _basis(v @ M, f[:, ::-1], k=12)  # the mirror image, outward normals
    bases = [b, bm]
    rng = np.random.default_rng(1)
    Ei, Ej = b.evecs[:, :6], bm.evecs[:, :6] * rng.choice([-1.0, 1.0], 6)
    from shellfit.correspondence.p2p import nearest_neighbors_both

    t_ij, t_ji = nearest_neighbors_both(Ei, Ej)
    dr = 0.5 * (dirichlet_ratio(b, bm, t_ij) + dirichlet_ratio(bm, b, t_ji))
    r = 0.5 * (reversed_fraction(b, bm, t_ij) + reversed_fraction(bm, b, t_ji))
    frames = {}
    for _ in range(2):
        assert _pair_score(bases, 0, 1, Ei, Ej, 10.0, frames) == pytest.approx(dr * (1 + 10.0 * r), rel=1e-12)
    assert set(frames) == {0, 1}
    assert _pair_score(bases, 0, 1, Ei, Ej, 0.0) == pytest.approx(dr, rel=1e-12)


def test_runs_agree_and_third_size_skipped():
    """`_runs_agree`: identical networks agree, one shape's block changed by a sign flip of a column does not;
    in match_shapes the third initial size is run only while the first two disagree somewhere."""
    from shellfit.correspondence.groupwise import FunctionalMapNetwork
    from shellfit.correspondence.pipeline import _runs_agree
    from tests.test_correspondence import SMALL, bumpy_sphere, shuffled

    rng = np.random.default_rng(0)
    Y = np.stack([np.eye(6)] + [np.linalg.qr(rng.standard_normal((6, 6)))[0] for _ in range(2)])
    a = FunctionalMapNetwork([None] * 3, Y, 0)
    Y2 = Y.copy()
    Y2[2][:, 3] *= -1  # one latent function flipped on one shape: block differs by 2/sqrt(6) relative
    assert _runs_agree([a, FunctionalMapNetwork([None] * 3, Y.copy(), 0)], 6, 1e-9)
    assert not _runs_agree([a, FunctionalMapNetwork([None] * 3, Y2, 0)], 6, 0.5)
    assert _runs_agree([a, FunctionalMapNetwork([None] * 3, Y2, 0)], 6, 2 / np.sqrt(6) + 1e-9)
    assert _runs_agree([a, FunctionalMapNetwork([None] * 3, Y2, 0)], 3, 1e-9)  # leading 3 x 3 only

    v, f = bumpy_sphere(2)
    meshes = [(v, f)] + [shuffled(v, f, seed=s)[:2] for s in (3, 4)]
    V, F = [m[0] for m in meshes], [m[1] for m in meshes]
    cfg = replace(SMALL, k_start=10, step=4, k_final=26, k_alternatives=(8, 14), alt_trigger=0)
    # a clean collection: sizes 12 and 8 fall into the same basin, so 14 is skipped at any usual tolerance
    skip = match_shapes(V, F, replace(cfg, agree_tol=0.5))
    assert skip.diagnostics["alternatives_skipped"] == [14] and set(skip.choice) <= {8, 12}
    full = match_shapes(V, F, replace(cfg, agree_tol=0.0))
    assert "alternatives_skipped" not in full.diagnostics
    two = match_shapes(V, F, replace(cfg, k_alternatives=(8,)))  # the same runs without the third size
    assert np.abs(skip.network.Y - two.network.Y).max() < 1e-10 and skip.choice == two.choice
    with pytest.raises(ValueError, match="agree_tol"):
        match_shapes(V, F, replace(cfg, agree_tol=-1.0))


def test_refinement_samples_are_computed_once_per_array_and_dropped_with_it(monkeypatch):
    """The refinement's farthest-point samples are cached per (vertex array, n, seed): the same indices as the
    sampler, one computation for repeated calls, a fresh one for another array or seed, and the entry goes when
    its array is freed."""
    import gc

    from shellfit.correspondence import refine

    calls = []
    real = refine.farthest_point_sampling
    monkeypatch.setattr(refine, "farthest_point_sampling", lambda v, n, seed=0: calls.append(seed) or real(v, n, seed))
    v = np.random.default_rng(0).standard_normal((400, 3))
    a = refine._cached_samples(v, 50, 2)
    assert np.array_equal(a, real(v, 50, seed=2)) and calls == [2]
    a[:] = -1  # a copy: the cached indices are not changed through it
    assert np.array_equal(refine._cached_samples(v, 50, 2), real(v, 50, seed=2)) and calls == [2]
    refine._cached_samples(v, 50, 3)
    w = v.copy()
    refine._cached_samples(w, 50, 2)
    assert calls == [2, 3, 2]
    key = id(w)
    assert key in refine._SAMPLES
    del w
    gc.collect()
    assert key not in refine._SAMPLES

"""Linear (non-orthogonal) refinement of a consistent network: :func:`linear_latent_solve` against a naive
least-squares solve, a known non-orthogonal map recovered, rigid-motion invariance, and on a non-isometric
pair (a stretched bumpy sphere, known map) a lower error than the orthogonal network it starts from."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from shellfit.correspondence import (
    FunctionalMapNetwork,
    MatchConfig,
    consistent_zoomout,
    fmap_cycle_residual,
    geodesic_errors,
    laplace_beltrami_basis,
    linear_latent_solve,
    linear_refinement,
    match_shapes,
)
from shellfit.correspondence.refine import _pair_blocks, pair_graph
from .test_correspondence import SMALL, bumpy_sphere, shuffled


def _random_problem(n=3, k=4, s=(40, 50, 45), seed=0):
    rng = np.random.default_rng(seed)
    P = [rng.standard_normal((m, k)) for m in s[:n]]
    Y = np.stack([np.eye(k)] + [rng.standard_normal((k, k)) for _ in range(n - 1)])
    return P, Y


def _naive_solve(P, t, pairs, reference, k):
    """Dense least squares of sum_(i,j) (|P_i Y_i - P_j[t_ij] Y_j|^2 + |P_i[t_ji] Y_i - P_j Y_j|^2) / (S_i + S_j)
    with Y_ref = I, one column of the Y_i at a time (the columns decouple)."""
    n = len(P)
    free = [i for i in range(n) if i != reference]
    col = {i: a * k for a, i in enumerate(free)}
    rows_A, rows_b = [], []
    for i, j in pairs:
        w = 1.0 / np.sqrt(len(P[i]) + len(P[j]))
        for Li, Lj in ((P[i], P[j][t[(i, j)]]), (P[i][t[(j, i)]], P[j])):
            A = np.zeros((len(Li), len(free) * k))
            b = np.zeros((len(Li), k))
            for a, L, sgn in ((i, Li, 1.0), (j, Lj, -1.0)):
                if a == reference:
                    b -= sgn * w * L  # the known term moves to the right-hand side
                else:
                    A[:, col[a]:col[a] + k] += sgn * w * L
            rows_A.append(A)
            rows_b.append(b)
    sol = np.linalg.lstsq(np.vstack(rows_A), np.vstack(rows_b), rcond=None)[0]
    Y = np.tile(np.eye(k), (n, 1, 1))
    for i in free:
        Y[i] = sol[col[i]:col[i] + k]
    return Y


def test_linear_latent_solve_matches_naive_least_squares():
    for reference in (0, 2):
        P, Y = _random_problem()
        pairs = pair_graph(3)
        E = [P[i] @ Y[i] for i in range(3)]
        K, G = _pair_blocks(P, E, pairs, gram=True)
        # the point maps _pair_blocks used, recomputed naively (nearest neighbours of the embeddings)
        t = {}
        for i, j in pairs:
            t[(i, j)] = ((E[i][:, None] - E[j][None]) ** 2).sum(-1).argmin(1)
            t[(j, i)] = ((E[j][:, None] - E[i][None]) ** 2).sum(-1).argmin(1)
        Ys = linear_latent_solve(K, G, 3, reference)
        np.testing.assert_allclose(Ys, _naive_solve(P, t, pairs, reference, 4), atol=1e-9)
        assert np.abs(Ys[reference] - np.eye(4)).max() == 0.0
        # the K blocks are the ones the orthogonal synchronisation uses (unchanged by the gram option)
        K0 = _pair_blocks(P, E, pairs)[0]
        assert all(np.array_equal(K0[p], K[p]) for p in pairs)


def test_cached_self_gram_gives_the_same_blocks():
    """The Gram blocks from a cached P_i^T P_i (of a larger size; its leading block is used) and from the counts of
    the nearest-neighbour indices equal the naive gathered products P_i^T P_i + P_i[t]^T P_i[t]."""
    P, Y = _random_problem()
    pairs = pair_graph(3)
    E = [P[i] @ Y[i] for i in range(3)]
    K, G = _pair_blocks(P, E, pairs, gram=True)
    rng = np.random.default_rng(5)
    big = [np.hstack([p, rng.standard_normal((len(p), 3))]) for p in P]  # k' = k + 3: only the leading block counts
    Kc, Gc = _pair_blocks(P, E, pairs, gram=True, self_gram=[b.T @ b for b in big])
    for i, j in pairs:
        t_ij = ((E[i][:, None] - E[j][None]) ** 2).sum(-1).argmin(1)
        t_ji = ((E[j][:, None] - E[i][None]) ** 2).sum(-1).argmin(1)
        w = len(P[i]) + len(P[j])
        naive_i = (P[i].T @ P[i] + P[i][t_ji].T @ P[i][t_ji]) / w
        naive_j = (P[j][t_ij].T @ P[j][t_ij] + P[j].T @ P[j]) / w
        for GG in (G, Gc):
            np.testing.assert_allclose(GG[(i, j)], naive_i, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(GG[(j, i)], naive_j, rtol=1e-12, atol=1e-14)
        assert np.array_equal(K[(i, j)], Kc[(i, j)])


def test_linear_latent_solve_recovers_a_known_non_orthogonal_map():
    """Shape 1's samples are a permutation of shape 0's with the functions mixed by an invertible, non-orthogonal
    A (P_1 A = P_0[perm]): the objective is zero at Y_1 = A, and that is its unique minimiser."""
    rng = np.random.default_rng(1)
    k, m = 5, 60
    P0 = rng.standard_normal((m, k))
    A = np.eye(k) + 0.4 * rng.standard_normal((k, k))
    assert np.abs(A.T @ A - np.eye(k)).max() > 0.1
    perm = rng.permutation(m)
    P1 = P0[perm] @ np.linalg.inv(A)
    Y_start = A + 1e-3 * rng.standard_normal((k, k))  # close enough for the nearest neighbours to be exact
    K, G = _pair_blocks([P0, P1], [P0, P1 @ Y_start], [(0, 1)], gram=True)
    Y = linear_latent_solve(K, G, 2, 0)
    np.testing.assert_allclose(Y[1], A, atol=1e-10)
    np.testing.assert_allclose(Y[0], np.eye(k))


def test_linear_latent_solve_validation():
    P, Y = _random_problem()
    K, G = _pair_blocks(P, [P[i] @ Y[i] for i in range(3)], [(0, 1)], gram=True)
    with pytest.raises(ValueError, match="K: every shape"):
        linear_latent_solve(K, G, 3, 0)  # shape 2 in no pair
    with pytest.raises(ValueError, match="K: expected"):
        linear_latent_solve({}, {}, 3, 0)


def test_linear_refinement_rigid_motion_invariance_and_validation():
    v, f = bumpy_sphere(3)
    w = v * np.array([1.0, 1.0, 1.15])
    net = match_shapes([v, w], [f, f], replace(SMALL, linear_iter=0)).network
    out = linear_refinement(net, 3, subsample=300)
    assert not out.orthogonal and out.k == net.k
    assert np.abs(out.Y[net.reference] - np.eye(net.k)).max() == 0.0
    # a rigid motion of the meshes changes neither the bases' functions nor the farthest-point samples
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0], [0.0, 0.0, 1.0]])
    moved = [replace(b, verts=b.verts @ R.T + np.array([0.3, -1.0, 2.0])) for b in net.bases]
    out2 = linear_refinement(FunctionalMapNetwork(moved, net.Y, net.reference), 3, subsample=300)
    np.testing.assert_allclose(out2.Y, out.Y, atol=1e-10)
    assert linear_refinement(net, 0) is net
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="n_iter"):
            linear_refinement(net, bad)
    with pytest.raises(ValueError, match="linear_iter"):
        match_shapes([v, w], [f, f], replace(SMALL, linear_iter=-2))


def test_linear_refinement_lowers_the_error_of_a_non_isometric_pair():
    """A bumpy sphere against a copy whose upper half is stretched along z (not an isometry: the true map does
    not preserve area), shuffled; the known map is the vertex permutation. The orthogonal network slides to
    preserve area; the linear refinement reduces the geodesic error in both directions, and its maps stay
    cycle-consistent (``C_ij = Y_j Y_i^{-1}``)."""
    v, f = bumpy_sphere(3)
    w = v.copy()
    z = w[:, 2]
    w[:, 2] = z * (1 + 0.3 * (z > 0) * z / z.max())
    w2, f2, perm = shuffled(w, f, seed=3)
    inv = np.argsort(perm)
    errs = {}
    for rp, li in ((None, 0), (None, 12), (10, 12)):
        net = match_shapes([v, w2], [f, f2], replace(SMALL, repass_k=rp, linear_iter=li)).network
        errs[(rp, li)] = np.array([geodesic_errors(net.p2p(0, 1), inv, w2, f2).mean(),
                                   geodesic_errors(net.p2p(1, 0), perm, v, f).mean()])
        assert net.orthogonal == (li == 0 and rp is None)
    # the linear refinement alone, then with the non-orthogonal second ZoomOut pass before it
    assert (errs[(None, 12)] < 0.85 * errs[(None, 0)]).all(), errs
    assert (errs[(10, 12)] < 0.85 * errs[(None, 12)]).all(), errs
    # three shapes: exact cycle consistency of the non-orthogonal maps
    w3, f3, _ = shuffled(w, f, seed=4)
    net = match_shapes([v, w2, w3], [f, f2, f3], replace(SMALL, repass_k=10, linear_iter=4)).network
    assert not net.orthogonal and net.orthonormality_error() > 1e-6
    assert fmap_cycle_residual(net.fmaps()) < 1e-10
    C01, C12, C02 = net.fmap(0, 1), net.fmap(1, 2), net.fmap(0, 2)
    np.testing.assert_allclose(C12 @ C01, C02, atol=1e-10)
    np.testing.assert_allclose(net.fmap(1, 0) @ C01, np.eye(net.k), atol=1e-10)
    assert MatchConfig().linear_iter > 0 and MatchConfig().repass_k is not None


def test_non_orthogonal_zoomout_recovers_a_permutation_and_validation():
    """The non-orthogonal consistent ZoomOut on a shuffled copy (an isometry): the known permutation is recovered,
    the maps stay exactly cycle-consistent; ``repass_k`` is validated."""
    v, f = bumpy_sphere(3)
    v2, f2, perm = shuffled(v, f, seed=5)
    inv = np.argsort(perm)
    res = match_shapes([v, v2], [f, f2], replace(SMALL, refine="none"))
    net = consistent_zoomout(res.network, 24, step=4, k_start=8, latent_ratio=0.8, orthogonal=False)
    assert net.k == 24 and not net.orthogonal
    assert np.abs(net.Y[net.reference] - np.eye(24)).max() == 0.0
    assert (net.p2p(0, 1) == inv).mean() > 0.99 and (net.p2p(1, 0) == perm).mean() > 0.99
    np.testing.assert_allclose(net.fmap(1, 0) @ net.fmap(0, 1), np.eye(24), atol=1e-10)
    orth = consistent_zoomout(res.network, 24, step=4, k_start=8, latent_ratio=0.8)
    assert orth.orthogonal and orth.orthonormality_error() < 1e-10
    for bad in (1, 2.5, True):
        with pytest.raises(ValueError, match="repass_k"):
            match_shapes([v, v2], [f, f2], replace(SMALL, repass_k=bad))


def test_second_pass_after_selection_at_k_select_skips_the_orthogonal_continuation():
    """With ``k_select`` and the second pass, the runs stop at ``k_select`` and the selected mix goes straight into the
    non-orthogonal ZoomOut from its leading ``repass_k`` block: the result equals that ZoomOut applied to the mix of a
    collection matched to ``k_final = k_select`` (the same runs and choice), and recovers the permutations."""
    from tests.test_correspondence import shuffled

    v, f = bumpy_sphere(2)
    meshes = [(v, f)] + [shuffled(v, f, seed=s) for s in (3, 4)]
    V, F = [m[0] for m in meshes], [m[1] for m in meshes]
    cfg = replace(SMALL, k_start=10, step=4, k_final=26, k_alternatives=(8,), alt_trigger=0, repass_k=10,
                  linear_iter=0, k_select=18)
    a = match_shapes(V, F, cfg)
    b = match_shapes(V, F, replace(cfg, k_final=18, k_select=None, repass_k=None))
    assert a.diagnostics["alternatives_run"] and a.choice == b.choice and b.network.k == 18
    ref = consistent_zoomout(b.network, 26, cfg.step, cfg.subsample, cfg.max_neighbors, k_start=10,
                             latent_ratio=cfg.latent_ratio, step_high=cfg.step_high, orthogonal=False)
    assert a.network.k == 26 and not a.network.orthogonal and "repass" in a.timings
    np.testing.assert_allclose(a.network.Y, ref.Y, atol=1e-10)
    p = a.network.all_p2p()
    for i in (1, 2):
        assert (p[(0, i)] == np.argsort(meshes[i][2])).mean() > 0.99


def _permuted_basis(b, perm):
    """The basis of the same mesh with its vertices renumbered: new vertex ``a`` is old vertex ``perm[a]``."""
    from shellfit.correspondence import LBBasis

    inv = np.argsort(perm)
    P = np.eye(len(perm))[perm]  # (P x)[a] = x[perm[a]]
    import scipy.sparse as sp

    Ps = sp.csr_matrix(P)
    return LBBasis(b.verts[perm], inv[b.faces], b.evals, b.evecs[perm], Ps @ b.mass @ Ps.T, Ps @ b.stiff @ Ps.T,
                   b.scale)


def test_repass_select_keeps_the_orthogonal_maps_on_isometric_copies_and_is_numbering_invariant():
    """``repass_select`` on shuffled copies (an isometry, both networks recover the permutation): every shape keeps its
    orthogonal map, so the result equals the pipeline without the second pass. The per-shape choice between an
    orthogonal and a non-orthogonal network does not depend on the vertex numbering of a mesh."""
    from shellfit.correspondence.groupwise import FunctionalMapNetwork
    from shellfit.correspondence.selection import select_per_shape

    v, f = bumpy_sphere(3)
    meshes = [(v, f)] + [shuffled(v, f, seed=s) for s in (3, 4)]
    V, F = [m[0] for m in meshes], [m[1] for m in meshes]
    a = match_shapes(V, F, replace(SMALL, repass_k=10, linear_iter=2, repass_select=True))
    b = match_shapes(V, F, replace(SMALL, repass_k=None, linear_iter=0))
    assert a.diagnostics["repass_choice"] == ["orthogonal"] * 3 and "repass_select" in a.timings
    assert a.network.orthogonal and np.array_equal(a.network.Y, b.network.Y)
    # a stretched shape: orthogonal and non-orthogonal networks differ; renumber the vertices of shape 1
    w = v.copy()
    z = w[:, 2]
    w[:, 2] = z * (1 + 0.3 * (z > 0) * z / z.max())
    w2, f2, _ = shuffled(w, f, seed=3)
    V2, F2 = [v, w2, meshes[2][0]], [f, f2, meshes[2][1]]
    O = match_shapes(V2, F2, replace(SMALL, repass_k=None, linear_iter=0)).network
    L = match_shapes(V2, F2, replace(SMALL, repass_k=10, linear_iter=2)).network
    assert not L.orthogonal and np.abs(L.Y - O.Y).max() > 1e-3
    net, pick = select_per_shape([O, L], w_orient=10.0, same_tol=0.0)
    assert net.orthogonal == (pick.tolist().count(1) == 0)
    frames = {}  # shared frames (as match_shapes passes to both selections): filled once, reused, same choice
    _, pick_f = select_per_shape([O, L], w_orient=10.0, same_tol=0.0, frames=frames)
    assert sorted(frames) == [0, 1, 2] and np.array_equal(pick_f, pick)
    kept = {k: id(v) for k, v in frames.items()}
    net_f, pick_f = select_per_shape([O, L], w_orient=10.0, same_tol=0.0, frames=frames)
    assert {k: id(v) for k, v in frames.items()} == kept and np.array_equal(pick_f, pick)
    assert np.array_equal(net_f.Y, net.Y)
    perm = np.random.default_rng(7).permutation(len(w2))
    bases = list(O.bases)
    bases[1] = _permuted_basis(bases[1], perm)
    Op, Lp = (FunctionalMapNetwork(bases, m.Y, m.reference, orthogonal=m.orthogonal) for m in (O, L))
    net_p, pick_p = select_per_shape([Op, Lp], w_orient=10.0, same_tol=0.0)
    assert pick.tolist() == [0, 1, 0] or pick.tolist() == [0, 1, 1]  # the stretched shape takes the non-orthogonal map
    assert np.array_equal(pick, pick_p) and np.array_equal(net.Y, net_p.Y)
    assert MatchConfig().repass_select
    with pytest.raises(ValueError, match="repass_select"):
        match_shapes(V, F, replace(SMALL, repass_select=2))

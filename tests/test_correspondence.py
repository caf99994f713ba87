"""Tests of shellfit.correspondence on tiny procedural meshes (fast, CPU)."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from shellfit.correspondence import (
    FMapConfig,
    consistent_zoomout,
    dirichlet_ratio,
    MatchConfig,
    cumulative_curve,
    fit_fmap,
    fmap_cycle_residual,
    fmap_energy,
    geodesic_errors,
    heat_kernel_signature,
    landmark_heat_kernel,
    landmark_wave_kernel,
    laplace_beltrami_basis,
    make_test_collection,
    match_shapes,
    minimize_stiefel,
    multiplication_operator,
    nearest_neighbors,
    nearest_neighbors_both,
    orientation_operator,
    p2p_cycle_residual,
    polar,
    project_functions,
    qr_retraction,
    reflection_symmetry,
    segment_indicators,
    select_per_shape,
    spectral_shape,
    texture_consistency,
    transfer_colors,
    wave_kernel_signature,
)
from shellfit.correspondence.groupwise import GroupwiseConfig, _stack_ops, groupwise_energy, groupwise_energy_grad
from shellfit.correspondence.laplacian import _available_backend
from shellfit.correspondence.pipeline import collection_descriptors
from shellfit.mesh import grid, icosphere


def bumpy_sphere(subdiv=3):
    """An icosphere with three bumps of different sizes: no intrinsic symmetry."""
    v, f = icosphere(subdiv)
    v = v.numpy()
    bumps = [(np.array([0.6, 0.5, 0.62]), 0.5, 0.15), (np.array([-0.7, 0.1, -0.7]), 0.35, 0.05),
             (np.array([0.0, -0.9, 0.4]), 0.2, 0.08)]
    r = np.ones(len(v))
    for c, h, w in bumps:
        c = c / np.linalg.norm(c)
        r += h * np.exp(-((v - c) ** 2).sum(1) / w)
    v = v * r[:, None] * np.array([1.0, 1.3, 0.8])
    return v, f.numpy()


def shuffled(v, f, seed=0):
    perm = np.random.default_rng(seed).permutation(len(v))
    inv = np.argsort(perm)
    return v[perm], inv[f], perm  # new vertex a is old vertex perm[a]


# --------------------------------------------------------------------- Laplace-Beltrami basis
def test_sphere_eigenvalues_closed_form():
    v, f = icosphere(3)
    b = laplace_beltrami_basis(v, f, k=16, normalize_area=False)
    expected = np.concatenate([[l * (l + 1)] * (2 * l + 1) for l in range(4)])  # 1 + 3 + 5 + 7 = 16
    assert abs(b.evals[0]) < 1e-8
    np.testing.assert_allclose(b.evals[1:], expected[1:], rtol=0.02)
    # multiplicity 2l + 1: the gap inside a cluster is much smaller than between clusters
    assert np.ptp(b.evals[9:16]) < 0.05 * (b.evals[9] - b.evals[8])


def test_rectangle_neumann_eigenvalues():
    a, c = 2.0, 1.0
    v, f = grid(41, 21, size=(a, c))
    b = laplace_beltrami_basis(v, f, k=8, normalize_area=False)
    ex = sorted((math.pi * m / a) ** 2 + (math.pi * n / c) ** 2 for m in range(6) for n in range(4))[:8]
    assert abs(b.evals[0]) < 1e-8
    np.testing.assert_allclose(b.evals[1:], ex[1:], rtol=0.01)


def test_basis_mass_orthonormal_and_cached():
    v, f = bumpy_sphere(2)
    b = laplace_beltrami_basis(v, f, k=20)
    G = b.evecs.T @ (b.mass @ b.evecs)
    assert np.abs(G - np.eye(20)).max() < 1e-10
    assert laplace_beltrami_basis(v, f, k=20) is b
    assert abs(b.area - 1.0) < 1e-10  # area-normalised


@pytest.mark.parametrize("backend", ["splu", "cholespy", "cholmod"])
def test_basis_backends_agree(backend):
    pytest.importorskip({"splu": "scipy", "cholespy": "cholespy", "cholmod": "sksparse.cholmod"}[backend])
    v, f = bumpy_sphere(2)
    ref = laplace_beltrami_basis(v, f, k=12, backend="splu", cache=False)
    b = laplace_beltrami_basis(v, f, k=12, backend=backend, cache=False)
    np.testing.assert_allclose(b.evals, ref.evals, rtol=1e-8, atol=1e-10)
    # eigenvectors agree up to sign (fixed deterministically) where eigenvalues are simple
    gap = np.diff(ref.evals)
    simple = np.flatnonzero((np.r_[np.inf, gap] > 1e-3 * ref.evals[-1]) & (np.r_[gap, np.inf] > 1e-3 * ref.evals[-1]))
    np.testing.assert_allclose(b.evecs[:, simple], ref.evecs[:, simple], atol=1e-6)
    with pytest.raises(ValueError, match="backend"):
        laplace_beltrami_basis(v, f, k=5, backend="bogus", cache=False)
    assert _available_backend() in ("cholmod", "cholespy", "splu")


def test_basis_validation():
    v, f = icosphere(1)
    with pytest.raises(ValueError, match="k"):
        laplace_beltrami_basis(v, f, k=len(v))
    bad = torch.cat([f, f[:1]])  # duplicated face -> non-manifold edge
    with pytest.raises(ValueError, match="faces"):
        laplace_beltrami_basis(v, bad, k=5)


def test_two_components_have_two_zero_eigenvalues():
    v, f = icosphere(2)
    v2 = torch.cat([v, v + 3.0])
    f2 = torch.cat([f, f + len(v)])
    b = laplace_beltrami_basis(v2, f2, k=4, normalize_area=False)
    assert np.abs(b.evals[:2]).max() < 1e-8 and b.evals[2] > 1.0


# ------------------------------------------------------------------------------- descriptors
def test_descriptors_invariant_to_vertex_order():
    v, f = bumpy_sphere(2)
    v2, f2, perm = shuffled(v, f)
    b1 = laplace_beltrami_basis(v, f, k=30)
    b2 = laplace_beltrami_basis(v2, f2, k=30)
    t = np.geomspace(1e-3, 1e-1, 5)
    np.testing.assert_allclose(heat_kernel_signature(b1, t)[perm], heat_kernel_signature(b2, t), atol=1e-8)
    e, s = np.linspace(3, 6, 6), 0.5
    np.testing.assert_allclose(wave_kernel_signature(b1, e, s)[perm], wave_kernel_signature(b2, e, s), atol=1e-8)
    lm = np.array([3, 17])
    lm2 = np.argsort(perm)[lm]
    np.testing.assert_allclose(landmark_heat_kernel(b1, lm, t)[perm], landmark_heat_kernel(b2, lm2, t), atol=1e-7)
    np.testing.assert_allclose(landmark_wave_kernel(b1, lm, e, s)[perm], landmark_wave_kernel(b2, lm2, e, s),
                               atol=1e-7)


def test_hks_closed_form_on_sphere():
    # on the unit sphere sum_k phi_k(x)^2 over an eigenspace is (2l + 1) / (4 pi), independent of x
    v, f = icosphere(3)
    b = laplace_beltrami_basis(v, f, k=9, normalize_area=False)
    t = np.array([0.3])
    hks = heat_kernel_signature(b, t, scaled=False)[:, 0]
    exact = sum((2 * l + 1) / (4 * math.pi) * math.exp(-l * (l + 1) * 0.3) for l in (1, 2))
    np.testing.assert_allclose(hks, exact, rtol=0.05)


def test_spectral_operators_match_naive_loops():
    v, f = bumpy_sphere(1)
    b = laplace_beltrami_basis(v, f, k=8)
    rng = np.random.default_rng(0)
    fn = rng.standard_normal((b.num_verts, 3))
    D = multiplication_operator(b, fn, 6)
    phi, m = b.evecs[:, :6], b.mass.diagonal()
    for q in range(3):  # Phi^T M diag(f_q) Phi
        np.testing.assert_allclose(D[q], phi.T @ (m[:, None] * fn[:, q:q + 1] * phi), atol=1e-12)
    O = orientation_operator(b, fn, 6)
    # naive loop over faces: area * mean_face(phi_k) * <n x grad f_q / rms_q, grad phi_l>
    import igl

    G = igl.grad(b.verts, b.faces).toarray()
    F = len(b.faces)
    tri = b.verts[b.faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    areas = 0.5 * np.linalg.norm(nrm, axis=1)
    grads_f = np.stack([G[[t, F + t, 2 * F + t]] @ fn for t in range(F)])  # (F, 3, q)
    rms = np.sqrt((areas[:, None] * (grads_f**2).sum(1)).sum(0) / areas.sum())  # (q,)
    naive = np.zeros((3, 6, 6))
    for t in range(F):
        gphi = G[[t, F + t, 2 * F + t]] @ phi  # (3, k)
        n_t = nrm[t] / np.linalg.norm(nrm[t])
        for q in range(3):
            s_l = np.cross(n_t, grads_f[t, :, q] / rms[q]) @ gphi  # (k,)
            naive[q] += areas[t] * np.outer(phi[b.faces[t]].mean(0), s_l)
    np.testing.assert_allclose(O, naive, atol=1e-10)
    np.testing.assert_allclose(orientation_operator(b, fn, 6, reversing=True), -O, atol=1e-14)


def test_segment_indicators_and_projection():
    lab = np.array([0, 2, 1, 2])
    S = segment_indicators(lab)
    assert S.shape == (4, 3) and np.array_equal(S.argmax(1), lab)
    with pytest.raises(ValueError, match="labels"):
        segment_indicators(np.array([0.5, 1.0]))
    v, f = bumpy_sphere(2)
    b = laplace_beltrami_basis(v, f, k=20)
    c = project_functions(b, b.evecs[:, 3], normalize=False)  # an eigenfunction projects to e_3
    np.testing.assert_allclose(c[:, 0], np.eye(20)[3], atol=1e-10)
    with pytest.raises(ValueError, match="funcs"):
        project_functions(b, np.ones(5))


# ---------------------------------------------------------------------------- functional maps
def test_fmap_energy_gradient_finite_difference():
    v, f = bumpy_sphere(2)
    b = laplace_beltrami_basis(v, f, k=20)
    d = collection_descriptors([b], 8)[0]
    s = spectral_shape(b, d, 10, n_ops=3)
    rng = np.random.default_rng(1)
    C, dC = rng.standard_normal((10, 10)), rng.standard_normal((10, 10))
    _, g = fmap_energy(C, s, s)
    h = 1e-6
    fd = (fmap_energy(C + h * dC, s, s)[0] - fmap_energy(C - h * dC, s, s)[0]) / (2 * h)
    assert abs(fd - (g * dC).sum()) < 1e-6 * max(1.0, abs(fd))
    C_fit = fit_fmap(s, s, FMapConfig())
    assert np.abs(C_fit - np.eye(10)).max() < 1e-2  # a shape with itself: identity (L-BFGS tolerance)


def test_stiefel_optimiser_closed_form():
    torch.manual_seed(0)
    A = torch.randn(3, 6, 6, dtype=torch.float64)
    X0 = torch.linalg.qr(torch.randn(3, 6, 6, dtype=torch.float64))[0]
    # retractions stay in one connected component of O(n): start with the determinant of the answer
    flip = torch.sign(torch.linalg.det(X0) * torch.linalg.det(polar(A)))
    X0[:, :, 0] *= flip[:, None]
    res = minimize_stiefel(lambda X: ((X - A) ** 2).sum(), X0, max_iter=500, gtol=1e-10, rtol=0)
    # the closest orthogonal matrix to a non-singular A is its polar factor
    assert torch.allclose(res.x, polar(A), atol=1e-6)
    assert res.history[-1] <= res.history[0]
    eye = torch.eye(6, dtype=torch.float64)
    assert (res.x.transpose(1, 2) @ res.x - eye).abs().max() < 1e-10
    X = qr_retraction(res.x, 0.3 * torch.randn(3, 6, 6, dtype=torch.float64))
    assert (X.transpose(1, 2) @ X - eye).abs().max() < 1e-12
    with pytest.raises(ValueError, match="x0"):
        minimize_stiefel(lambda X: X.sum(), torch.zeros(2, 3, 5))


def test_groupwise_closed_form_gradient_matches_autograd():
    torch.manual_seed(0)
    N, k, p, q = 4, 6, 5, 3
    data = (torch.randn(N, k, p, dtype=torch.float64), torch.randn(N, 2, k, k, dtype=torch.float64),
            torch.randn(N, q, k, k, dtype=torch.float64), torch.randn(N, q, k, k, dtype=torch.float64))
    cfg = GroupwiseConfig(w_descr=0.7, w_lap=0.3, w_dcomm=0.2, w_orient=0.1)
    Y = torch.linalg.qr(torch.randn(N, k, k, dtype=torch.float64))[0].requires_grad_(True)
    e = groupwise_energy(Y, data, cfg)
    (g,) = torch.autograd.grad(e, Y)
    e2, g2 = groupwise_energy_grad(Y.detach(), _stack_ops(data, cfg))
    assert abs(float(e.detach()) - float(e2)) < 1e-10 * float(e.detach())
    assert (g - g2).abs().max() < 1e-10 * g.abs().max()
    assert groupwise_energy_grad(Y.detach(), _stack_ops(data, cfg), need_grad=False)[1] is None
    # identical latent quantities for all shapes: zero energy
    Yi = torch.eye(k, dtype=torch.float64).expand(N, k, k)
    same = tuple(t[:1].expand_as(t) for t in data)
    assert float(groupwise_energy_grad(Yi, _stack_ops(same, cfg))[0]) < 1e-20


def test_nearest_neighbors_both_directions():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((300, 12)), rng.standard_normal((250, 12))
    ab, ba = nearest_neighbors_both(a, b, chunk=64)
    d = ((a[:, None] - b[None]) ** 2).sum(-1)
    assert (ab == d.argmin(1)).mean() > 0.99 and (ba == d.argmin(0)).mean() > 0.99  # float32 ties aside
    assert np.array_equal(ab, nearest_neighbors(a, b, method="brute"))
    d3 = ((a[:, None, :3] - b[None, :, :3]) ** 2).sum(-1)
    assert np.array_equal(nearest_neighbors(a[:, :3], b[:, :3], method="kdtree"), d3.argmin(1))
    with pytest.raises(ValueError, match="a, b"):
        nearest_neighbors_both(a, b[:, :5])


# --------------------------------------------------------------------- groupwise and p2p maps
SMALL = MatchConfig(k=12, k_final=24, n_eigs=30, n_wks=16, n_ops=8, k_start=10, step=4, subsample=2000,
                    k_alternatives=())


def test_identity_map_for_shape_with_itself():
    v, f = bumpy_sphere(3)
    res = match_shapes([v, v], [f, f], SMALL)
    p = res.network.all_p2p()
    assert (p[(0, 1)] == np.arange(len(v))).mean() > 0.99
    assert (p[(1, 0)] == np.arange(len(v))).mean() > 0.99


def test_known_permutation_recovered_and_cycle_consistency():
    v, f = bumpy_sphere(3)
    v2, f2, perm = shuffled(v, f, seed=3)
    v3, f3, perm3 = shuffled(v, f, seed=4)
    res = match_shapes([v, v2, v3], [f, f2, f3], SMALL)
    net = res.network
    p = net.all_p2p()
    inv = np.argsort(perm)  # old vertex -> new vertex
    assert (p[(0, 1)] == inv).mean() > 0.99
    assert (p[(1, 0)] == perm).mean() > 0.99
    err = geodesic_errors(p[(0, 1)], inv, v2, f2)
    assert err.mean() < 1e-3
    # cycle consistency holds exactly (round-off) by construction
    assert fmap_cycle_residual(net.fmaps()) < 1e-12
    assert fmap_cycle_residual(res.initial.fmaps()) < 1e-12
    assert net.orthonormality_error() < 1e-10
    C01, C12, C02 = net.fmap(0, 1), net.fmap(1, 2), net.fmap(0, 2)
    assert np.abs(C12 @ C01 - C02).max() < 1e-12
    assert np.abs(net.fmap(1, 0) - C01.T).max() < 1e-14
    assert p2p_cycle_residual(p, [v, v2, v3]) < 1e-2


def test_remeshed_collection_ground_truth_and_matching():
    pytest.importorskip("fast_simplification")
    v, f = bumpy_sphere(3)
    V = np.stack([v, v * np.array([1.0, 1.05, 0.97])])
    tc = make_test_collection(V, f, [500, 560], seed=2)
    assert (tc.gt_p2p(0, 0) == np.arange(len(tc.verts[0]))).all()
    assert len(tc.verts[0]) != len(tc.verts[1])
    res = match_shapes(tc.verts, tc.faces, SMALL)
    p = res.network.p2p(0, 1)
    err = geodesic_errors(p, tc.gt_p2p(0, 1), tc.verts[1], tc.faces[1])
    assert err.mean() < 0.03


def test_consistent_zoomout_latent_ratio():
    v, f = bumpy_sphere(3)
    v2, f2, perm = shuffled(v, f, seed=5)
    res = match_shapes([v, v2], [f, f2], replace(SMALL, refine="none"))
    inv = np.argsort(perm)
    for ratio in (1.0, 0.7):
        net = consistent_zoomout(res.network, 24, step=4, latent_ratio=ratio)
        assert net.k == 24 and net.orthonormality_error() < 1e-10
        assert (net.p2p(0, 1) == inv).mean() > 0.99
    with pytest.raises(ValueError, match="latent_ratio"):
        consistent_zoomout(res.network, 24, latent_ratio=0.0)


def test_consistent_zoomout_step_high_schedule(monkeypatch):
    import shellfit.correspondence.refine as refine_mod

    v, f = bumpy_sphere(3)
    v2, f2, perm = shuffled(v, f, seed=5)
    res = match_shapes([v, v2], [f, f2], replace(SMALL, refine="none"))
    net = consistent_zoomout(res.network, 28, step=2, step_high=(16, 6))
    assert net.k == 28 and (net.p2p(0, 1) == np.argsort(perm)).mean() > 0.99
    seen = []
    real = refine_mod._groupwise
    monkeypatch.setattr(refine_mod, "_groupwise", lambda n, sizes, *a, **k: seen.append(list(sizes)) or real(n, sizes, *a, **k))
    consistent_zoomout(res.network, 28, step=2, step_high=(16, 6))
    consistent_zoomout(res.network, 28, step=2)
    assert seen == [[14, 16, 22, 28], list(range(14, 29, 2))]  # from k = 12: steps of 2 up to 16, then of 6
    with pytest.raises(ValueError, match="step_high"):
        consistent_zoomout(res.network, 28, step=2, step_high=(16, 0))


def test_dirichlet_ratio_identity_invariance_and_tears():
    v, f = bumpy_sphere(2)
    b = laplace_beltrami_basis(v, f, k=10)
    assert abs(dirichlet_ratio(b, b, np.arange(len(v))) - 1.0) < 1e-12
    # a rotated, scaled, vertex-shuffled copy: the true map still scores 1
    Q = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    v2, f2, perm = shuffled(2.5 * v @ Q.T, f, seed=1)
    b2 = laplace_beltrami_basis(v2, f2, k=10)
    assert abs(dirichlet_ratio(b, b2, np.argsort(perm)) - 1.0) < 1e-9
    assert abs(dirichlet_ratio(b2, b, perm) - 1.0) < 1e-9
    # a map that tears the surface scores far above 1
    assert dirichlet_ratio(b, b2, np.random.default_rng(2).permutation(len(v))) > 5.0
    with pytest.raises(ValueError, match="p2p_ij"):
        dirichlet_ratio(b, b2, np.arange(3))


def test_select_per_shape_repairs_shapes_and_k_alternatives():
    v, f = bumpy_sphere(2)
    meshes = [(v, f)] + [shuffled(v, f, seed=s)[:2] for s in (3, 4)]
    perms = [None] + [shuffled(v, f, seed=s)[2] for s in (3, 4)]
    res = match_shapes([m[0] for m in meshes], [m[1] for m in meshes], SMALL)
    good, ref = res.network, res.network.reference
    bad = [i for i in range(3) if i != ref]

    def corrupt(i):  # mix the non-constant latent functions of shape i: a wrong but orthogonal map
        Y = good.Y.copy()
        R = np.eye(good.k)
        R[1:, 1:] = np.linalg.qr(np.random.default_rng(i).normal(size=(good.k - 1, good.k - 1)))[0]
        Y[i] = Y[i] @ R
        return type(good)(good.bases, Y, ref)

    nets = [corrupt(bad[0]), corrupt(bad[1])]
    mixed, choice = select_per_shape(nets)
    assert choice[bad[0]] == 1 and choice[bad[1]] == 0
    # scoring only a sparse graph (each shape with the reference) finds the same choice
    _, choice_sparse = select_per_shape(nets, pairs=[(min(b, ref), max(b, ref)) for b in bad])
    assert np.array_equal(choice_sparse, choice)
    assert np.abs(mixed.Y - good.Y).max() < 1e-14
    assert fmap_cycle_residual(mixed.fmaps()) < 1e-12
    same, choice = select_per_shape([good, good])
    assert (choice == 0).all() and np.abs(same.Y - good.Y).max() == 0
    with pytest.raises(ValueError, match="nets"):
        select_per_shape([good, consistent_zoomout(good, good.k + 4, step=4)])
    # the pipeline with an alternative initial size: a choice per shape, exact consistency, right maps
    res2 = match_shapes([m[0] for m in meshes], [m[1] for m in meshes],
                        replace(SMALL, k_alternatives=(8,), alt_trigger=0))  # always run the alternative
    assert len(res2.choice) == 3 and set(res2.choice) <= {8, 12} and "select" in res2.timings
    assert res2.diagnostics["alternatives_run"]
    # by default the alternative is skipped when the first run's maps are clean (isometric copies here)
    res3 = match_shapes([m[0] for m in meshes], [m[1] for m in meshes], replace(SMALL, k_alternatives=(8,)))
    assert not res3.diagnostics["alternatives_run"] and res3.choice == (12, 12, 12)
    assert max(res3.diagnostics["reference_dirichlet_ratios"]) < 1.01
    assert fmap_cycle_residual(res2.network.fmaps()) < 1e-12
    p = res2.network.all_p2p()
    for i in (1, 2):
        assert (p[(0, i)] == np.argsort(perms[i])).mean() > 0.99
    with pytest.raises(ValueError, match="k_alternatives"):
        match_shapes([v, v], [f, f], replace(SMALL, k_alternatives=(1,)))


def test_match_validation():
    v, f = bumpy_sphere(1)
    with pytest.raises(ValueError, match="verts"):
        match_shapes([v], [f])
    with pytest.raises(ValueError, match="refine"):
        match_shapes([v, v], [f, f], MatchConfig(refine="bogus"))
    with pytest.raises(ValueError, match="k"):
        match_shapes([v, v], [f, f], MatchConfig(k=30, k_final=80))  # 42 vertices only


# ---------------------------------------------------------------------------------- evaluation
def test_geodesic_error_hand_made():
    v, f = grid(3, 3, size=(2.0, 2.0))  # unit spacing, area 4
    v = v.numpy()
    gt = np.arange(9)
    pred = gt.copy()
    pred[0] = 2  # (0,0) -> (0,2): two edges along the boundary, distance 2
    pred[4] = 5  # centre -> neighbour at distance 1
    err = geodesic_errors(pred, gt, v, f.numpy())
    expected = np.zeros(9)
    expected[0], expected[4] = 2 / 2.0, 1 / 2.0  # divided by sqrt(area) = 2
    np.testing.assert_allclose(err, expected, atol=1e-12)
    t, frac = cumulative_curve(err, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(frac, [7 / 9, 8 / 9, 1.0])


def test_texture_consistency_and_colour_transfer():
    rng = np.random.default_rng(0)
    c = rng.integers(0, 255, (10, 3)).astype(np.uint8)
    ident = np.arange(10)
    assert texture_consistency([c, c, c], [ident] * 3) == 0.0
    assert texture_consistency([c, c[::-1]], [ident, ident]) > 0.0
    p = rng.integers(0, 10, 7)
    assert np.array_equal(transfer_colors(c, p), c[p])


def test_reflection_symmetry_of_mirror_symmetric_shape():
    v, f = icosphere(2)  # the icosphere's vertex set is symmetric under x -> -x
    v = v.numpy()
    r = 1 + 0.4 * np.exp(-((np.abs(v) - np.array([0.6, 0.0, 0.0])) ** 2).sum(1) / 0.1) \
        + 0.3 * np.exp(-((v - np.array([0.0, 0.6, 0.6])) ** 2).sum(1) / 0.1)
    v = v * r[:, None] * np.array([1.0, 1.4, 0.8]) + np.array([0.3, -0.2, 0.1])
    sym, (n, o) = reflection_symmetry(v)
    assert abs(abs(n[0]) - 1) < 1e-8 and abs(o * np.sign(n[0]) - 0.3) < 1e-8
    expected = v.copy()
    expected[:, 0] = 0.6 - v[:, 0]
    np.testing.assert_allclose(v[sym], expected, atol=1e-8)
    assert np.array_equal(sym[sym], np.arange(len(v)))


# ----------------------------------------------------------------------------------------- CLI
def test_cli_match_writes_all_pairs(tmp_path):
    from shellfit.cli import main
    from shellfit.mesh import save_mesh

    v, f = bumpy_sphere(2)
    v2, f2, perm = shuffled(v, f, seed=1)
    save_mesh(tmp_path / "a.ply", v, f)
    save_mesh(tmp_path / "b.ply", v2, f2)
    out = tmp_path / "maps"
    rc = main(["match", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--out", str(out), "--k", "10",
               "--k-final", "20", "--k-alternatives", "none", "--json"])
    assert rc == 0
    for name in ["p2p_0_1.npy", "p2p_1_0.npy", "fmap_0_1.npy", "fmap_1_0.npy", "summary.json", "latent.npz"]:
        assert (out / name).is_file()
    p = np.load(out / "p2p_1_0.npy")
    assert p.shape == (len(v2),) and (p == perm).mean() > 0.95
    assert main(["match", str(tmp_path / "a.ply"), str(tmp_path / "missing.ply"), "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
    assert main(["match", str(tmp_path / "a.ply"), str(tmp_path / "b.ply"), "--out", str(tmp_path / "y"),
                 "--k-alternatives", "8,x"]) == 2


def test_cli_match_k_final_default_is_the_library_default(monkeypatch, tmp_path):
    """``shellfit match`` without --k-final uses MatchConfig's k_final (no copy of the number in the CLI)."""
    import shellfit.correspondence.pipeline as pipeline_mod
    from shellfit.cli.main import build_parser, main
    from shellfit.mesh import icosphere, save_mesh

    assert build_parser().parse_args(["match", "a.ply", "b.ply", "--out", "o"]).k_final is None
    seen = []

    def fake(verts, faces, cfg, strict=False):
        seen.append(cfg)
        raise ValueError("mesh 0: stop here")

    monkeypatch.setattr(pipeline_mod, "match_shapes", fake)
    v, f = icosphere(1)
    paths = [str(save_mesh(tmp_path / f"{i}.ply", v, f)) for i in range(2)]
    assert main(["match", *paths, "--out", str(tmp_path / "o"), "-q"]) == 2
    assert main(["match", *paths, "--out", str(tmp_path / "o"), "-q", "--k-final", "40"]) == 2
    assert [c.k_final for c in seen] == [MatchConfig().k_final, 40]

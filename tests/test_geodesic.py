import math

import numpy as np
import pytest
import torch

from shellfit.geodesic import (
    NewtonSettings,
    elastic_average,
    elastic_average_diff,
    exp_step,
    exponential,
    geodesic,
    geodesic_diff,
    geodesic_mean,
    log_map,
    path_energy,
    path_network,
    reflect,
)
from shellfit.mesh import apply_rigid, bend_cylinder, cylinder, edge_lengths, procrustes
from shellfit.shell import DiscreteShell

from .test_mesh import random_rotation


@pytest.fixture(scope="module")
def tube():
    v, f = cylinder(8, 6, radius=0.3, length=1.5)
    return v, f, DiscreteShell(f, eta=1e-2)


def rigid_dist(x, y):
    R, t, _ = procrustes(x, y)
    return float((apply_rigid(x, R, t) - y).abs().max())


def test_geodesic_to_itself_is_constant(tube):
    v, f, sh = tube
    g = geodesic(sh, v, v, 3)
    assert g.converged and g.energy < 1e-13
    assert (g.path - v).abs().max() < 1e-12


def test_geodesic_converges_quadratically_and_monotonically(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 1.2)
    g = geodesic(sh, v, b, 4, init="linear")  # far start: several Newton steps to watch
    assert g.converged and g.grad_norm <= 1e-8
    energies = [h[0] for h in g.history]
    assert all(e1 <= e0 + 1e-15 for e0, e1 in zip(energies, energies[1:]))
    gn = [h[1] for h in g.history if h[1] > 1e-12]
    # quadratic convergence: the last reductions are much faster than linear
    assert len(gn) >= 3 and gn[-1] < gn[-2] ** 1.5
    # the inner shapes satisfy the Euler-Lagrange equations (zero gradient of the path energy)
    _, grad = path_network(sh, v, b, 4).energy_grad(g.path[1:-1])
    assert float(grad.norm()) < 1e-8
    gh = geodesic(sh, v, b, 4, init="hierarchical")
    assert gh.energy == pytest.approx(g.energy, rel=1e-9)
    gm = geodesic(sh, v, b, 4)  # default: multilevel from the NRIC midpoint
    assert gm.converged and gm.energy == pytest.approx(g.energy, rel=1e-9)
    assert gm.iterations < g.iterations


def test_geodesic_of_rigidly_moved_copy_is_rigid(tube):
    v, f, sh = tube
    R, t = random_rotation(2), torch.tensor([0.4, 0.1, -0.3], dtype=torch.float64)
    b = apply_rigid(v, R, t)
    g = geodesic(sh, v, b, 3)
    assert g.energy < 1e-13
    for s in g.path:
        assert rigid_dist(s, v) < 1e-8


def test_exp_reproduces_geodesic_and_log_inverse(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 1.0)
    g = geodesic(sh, v, b, 4)
    st = exp_step(sh, g.path[0], g.path[1])
    assert st.converged and rigid_dist(st.x, g.path[2]) < 1e-8
    bk = exp_step(sh, g.path[2], g.path[1], direction="backward")
    assert bk.converged and rigid_dist(bk.x, g.path[0]) < 1e-8
    vlog = log_map(sh, v, b, 4)
    assert torch.allclose(vlog, 4 * (g.path[1] - v), atol=1e-10)
    path = exponential(sh, v, vlog, 4)
    for k in range(5):
        assert rigid_dist(path[k], g.path[k]) < 1e-7


def test_reflection(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 0.6)
    mid = geodesic(sh, v, b, 2).path[1]
    r = reflect(sh, mid, b)
    assert rigid_dist(r, v) < 1e-8  # reflecting the end through the midpoint gives the start
    fw = exp_step(sh, r, mid)  # and shooting forward from (r, mid) returns the shape
    assert rigid_dist(fw.x, b) < 1e-8
    rr = reflect(sh, mid, r)  # twice: identity up to the asymmetry of W (third order)
    assert rigid_dist(rr, b) < 1e-3


def test_elastic_average_identical_shapes_and_weights(tube):
    v, f, sh = tube
    ea = elastic_average(sh, torch.stack([v, v, v]))
    assert ea.converged and (ea.x - v).abs().max() < 1e-12
    b = bend_cylinder(v, 0.8)
    one = elastic_average(sh, torch.stack([v, b]), weights=[0.0, 1.0])
    assert rigid_dist(one.x, b) < 1e-7
    with pytest.raises(ValueError, match="weights"):
        elastic_average(sh, torch.stack([v, b]), weights=[-1.0, 1.0])
    with pytest.raises(ValueError, match="shapes"):
        elastic_average(sh, v)


def test_mean_invariant_to_rigid_motion_of_inputs(tube):
    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5)])
    m1 = geodesic_mean(sh, shapes, 2)
    moved = shapes.clone()
    moved[1] = apply_rigid(moved[1], random_rotation(7), torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    m2 = geodesic_mean(sh, moved, 2)
    assert m1.converged and m2.converged
    assert m2.energy == pytest.approx(m1.energy, rel=1e-8)
    assert rigid_dist(m2.mean, m1.mean) < 1e-7
    a1 = elastic_average(sh, shapes)
    a2 = elastic_average(sh, moved, init=a1.x)
    assert a2.energy == pytest.approx(a1.energy, rel=1e-9)


def test_implicit_gradients_of_elastic_average(tube):
    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5)])
    tight = NewtonSettings(tol=1e-12)
    edges = sh.topology.edges

    def loss(x):  # rigid-invariant: independent of the gauge of the average
        return (edge_lengths(x, edges) ** 2).sum()

    w = torch.tensor([1.0, 0.7, 0.4], dtype=torch.float64, requires_grad=True)
    s = shapes.clone().requires_grad_(True)
    L = loss(elastic_average_diff(sh, s, w, settings=tight))
    gs, gw = torch.autograd.grad(L, (s, w))
    x0 = elastic_average(sh, shapes, w.detach(), settings=tight).x  # warm start: same local branch
    h = 1e-5
    for i in range(3):
        dw = torch.zeros(3, dtype=torch.float64)
        dw[i] = h
        lp = loss(elastic_average(sh, shapes, (w + dw).detach(), init=x0, settings=tight).x)
        lm = loss(elastic_average(sh, shapes, (w - dw).detach(), init=x0, settings=tight).x)
        assert float(gw[i]) == pytest.approx(float(lp - lm) / (2 * h), rel=1e-5, abs=1e-9)
    d = torch.randn_like(shapes)
    lp = loss(elastic_average(sh, shapes + h * d, w.detach(), init=x0, settings=tight).x)
    lm = loss(elastic_average(sh, shapes - h * d, w.detach(), init=x0, settings=tight).x)
    assert float((gs * d).sum()) == pytest.approx(float(lp - lm) / (2 * h), rel=1e-5, abs=1e-9)


def test_convergence_in_K():
    """The symmetrised path energy of the discrete geodesics converges at second order in K;
    the plain path energy at first order (W is not symmetric: W[a, b] - W[b, a] = O(|b - a|^3))."""
    v, f = cylinder(8, 9, radius=0.2, length=2.0)
    sh = DiscreteShell(f, eta=1e-2)
    b = bend_cylinder(v, 1.0)
    E, S = {}, {}
    for K in (2, 4, 8):
        p = geodesic(sh, v, b, K, init="hierarchical").path
        E[K] = float(K * sh(p[:-1], p[1:]).sum())
        S[K] = float(K * 0.5 * (sh(p[:-1], p[1:]).sum() + sh(p[1:], p[:-1]).sum()))
    assert 3.8 < (S[2] - S[4]) / (S[4] - S[8]) < 4.2
    assert 1.3 < (E[2] - E[4]) / (E[4] - E[8]) < 2.2
    assert E[2] < E[4] < E[8]


def test_fixed_vertex_mode_gives_same_energy(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 1.0)
    g1 = geodesic(sh, v, b, 3)
    g2 = geodesic(sh, v, b, 3, settings=NewtonSettings(constraint="fixed"))
    assert g2.converged and g2.energy == pytest.approx(g1.energy, rel=1e-10)


def test_implicit_gradients_of_geodesic(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 0.9)
    tight = NewtonSettings(tol=1e-12)
    edges = sh.topology.edges

    def loss(path):  # rigid-invariant function of the inner shapes
        return (edge_lengths(path[1:-1], edges) ** 3).sum()

    a_ = v.clone().requires_grad_(True)
    b_ = b.clone().requires_grad_(True)
    ga, gb = torch.autograd.grad(loss(geodesic_diff(sh, a_, b_, 3, settings=tight)), (a_, b_))
    p0 = geodesic(sh, v, b, 3, settings=tight).path
    h = 1e-5
    g = torch.Generator().manual_seed(4)
    for which, grad in (("a", ga), ("b", gb)):
        d = torch.randn(v.shape, generator=g, dtype=torch.float64)
        if which == "a":
            lp = loss(geodesic(sh, v + h * d, b, 3, init=p0, settings=tight).path)
            lm = loss(geodesic(sh, v - h * d, b, 3, init=p0, settings=tight).path)
        else:
            lp = loss(geodesic(sh, v, b + h * d, 3, init=p0, settings=tight).path)
            lm = loss(geodesic(sh, v, b - h * d, 3, init=p0, settings=tight).path)
        assert float((grad * d).sum()) == pytest.approx(float(lp - lm) / (2 * h), rel=1e-5, abs=1e-9)


def _old_network_hessian(net, x):
    """Reference assembly: one element-Hessian call and one scipy block per edge and block type."""
    import scipy.sparse as sp

    y = net.shapes(x)
    nf, n = net.num_free, 3 * net.nv
    blocks = [[None] * nf for _ in range(nf)]

    def add(i, j, m):
        blocks[i][j] = m if blocks[i][j] is None else blocks[i][j] + m

    for e in net.edges:
        a, b, w = e.ref, e.deformed, e.weight
        if a < nf:
            add(a, a, w * net.shell.hessian(y[a], y[b], "rr"))
        if b < nf:
            add(b, b, w * net.shell.hessian(y[a], y[b], "dd"))
        if a < nf and b < nf:
            hm = w * net.shell.hessian(y[a], y[b], "rd")
            add(a, b, hm)
            add(b, a, hm.T.tocsr())
    for i in range(nf):
        if blocks[i][i] is None:
            blocks[i][i] = sp.csr_matrix((n, n))
    return sp.bmat(blocks, format="csr")


def test_batched_network_hessian_matches_per_edge_assembly(tube):
    from shellfit.geodesic import ShellNetwork, spider_network

    v, f, sh = tube
    g = torch.Generator().manual_seed(3)
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5)])
    nets = [path_network(sh, shapes[0], shapes[1], 4), spider_network(sh, shapes, 3, [1.0, 0.5, 2.0]),
            ShellNetwork(sh, shapes, 1, [(1, 0, 0.3), (2, 0, 0.7), (0, 3, 1.1)]),
            # both orders of a free pair and a repeated edge
            ShellNetwork(sh, shapes[:1], 3, [(0, 1, 1.0), (1, 0, 2.0), (1, 2, 0.5), (1, 2, 0.25), (3, 2, 1.5)])]
    for net in nets:
        x = shapes[torch.arange(net.num_free) % 3] + 0.01 * torch.randn(net.num_free, *v.shape, generator=g,
                                                                        dtype=torch.float64)
        A, B = net.hessian(x), _old_network_hessian(net, x)
        assert A.shape == B.shape
        assert abs(A - B).max() <= 1e-12 * abs(B).max()
        assert abs(A - A.T).max() <= 1e-12 * abs(A).max()


def test_newton_spider_matches_alternating_sweeps(tube):
    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5), bend_cylinder(v, 0.3)])
    st = NewtonSettings(tol=1e-9)
    a = geodesic_mean(sh, shapes, 4, settings=st, method="newton")
    b = geodesic_mean(sh, shapes, 4, settings=st, method="alternating")
    assert a.converged and b.converged and a.grad_norm <= 1e-9
    assert a.energy == pytest.approx(b.energy, rel=1e-10)
    assert rigid_dist(a.mean, b.mean) < 1e-7
    # every path of the spider is itself a converged geodesic from the mean
    for i in range(shapes.shape[0]):
        _, grad = path_network(sh, a.mean, shapes[i], 4).energy_grad(a.paths[i, 1:-1])
        assert float(grad.norm()) < 1e-8
    with pytest.raises(ValueError, match="method"):
        geodesic_mean(sh, shapes, 2, method="sweeps")


def test_spider_path_blocks_in_worker_processes_give_identical_iterates(tube):
    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5)])
    st = NewtonSettings(tol=1e-7)
    a = geodesic_mean(sh, shapes, 4, settings=st)
    b = geodesic_mean(sh, shapes, 4, settings=st, workers=2)
    assert a.converged and b.converged
    assert torch.equal(a.mean, b.mean) and torch.equal(a.paths, b.paths)
    assert [h[0] for h in a.history] == [h[0] for h in b.history]
    with pytest.raises(ValueError, match="workers"):
        geodesic_mean(sh, shapes, 2, workers=0)



def test_settle_selection_picks_the_paths_that_stand_out():
    from shellfit.geodesic.means import _settle_selection

    # the cactus refined paths: the path to the tangled input has ~800 times the others' gradient
    assert _settle_selection([0.030, 0.030, 0.052, 0.030, 22.9, 0.031]) == [4]
    assert _settle_selection([0.0139, 0.0023, 0.0102, 0.0475, 0.0469, 0.0072]) == []  # FAUST-like spread
    assert _settle_selection([1.0, 10.0]) == [1] and _settle_selection([1.0, 9.9]) == []
    assert _settle_selection([1.0, 9.9], outlier=0.0) == [0, 1]  # outlier 0: every path (the old rule)
    assert _settle_selection([3.0]) == [0] and _settle_selection([0.0, 0.0, 1e-3]) == [2]


def test_settle_paths_solves_only_the_outlier_and_keeps_the_others(tube, monkeypatch):
    import shellfit.geodesic.means as means

    v, f, sh = tube
    st = NewtonSettings(tol=1e-9)
    ends = [bend_cylinder(v, 0.8), bend_cylinder(v, -0.5), bend_cylinder(v, 0.3)]
    fine = torch.stack([geodesic(sh, v, e, 4, settings=NewtonSettings(tol=1e-4)).path for e in ends])
    g = torch.Generator().manual_seed(0)
    fine[1, 1:-1] += 0.02 * torch.randn(fine[1, 1:-1].shape, generator=g, dtype=torch.float64)  # knocked off
    calls = []
    real = means.geodesic
    monkeypatch.setattr(means, "geodesic", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    out = means._settle_paths(sh, fine, 4, st, None)
    assert len(calls) == 1  # only path 1 was solved
    assert torch.equal(out[0], fine[0]) and torch.equal(out[2], fine[2])
    _, grad = path_network(sh, v, ends[1], 4).energy_grad(out[1, 1:-1])
    assert float(grad.norm()) < 1e-8 and float(path_energy(sh, out[1])) < float(path_energy(sh, fine[1]))
    calls.clear()
    means._settle_paths(sh, fine, 4, st, None, outlier=0.0)  # the old rule: every path
    assert len(calls) == 3


def test_spider_mean_is_the_same_with_every_path_settled(tube, monkeypatch):
    import shellfit.geodesic.means as means

    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5), bend_cylinder(v, 0.3)])
    st = NewtonSettings(tol=1e-9)
    a = geodesic_mean(sh, shapes, 4, settings=st)
    monkeypatch.setattr(means, "_SETTLE_OUTLIER", 0.0)
    b = geodesic_mean(sh, shapes, 4, settings=st)
    assert a.converged and b.converged
    assert a.energy == pytest.approx(b.energy, rel=1e-10)
    assert rigid_dist(a.mean, b.mean) < 1e-7


def test_spider_trust_radius_growth_changes_the_path_not_the_mean(tube, monkeypatch):
    import shellfit.geodesic.spider as spider

    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 1.2), bend_cylinder(v, -0.9), bend_cylinder(v, 0.5)])
    st = NewtonSettings(tol=1e-9)
    assert spider._TR_EXPAND == 4.0
    a = geodesic_mean(sh, shapes, 4, settings=st)
    monkeypatch.setattr(spider, "_TR_EXPAND", 2.0)  # the previous growth
    b = geodesic_mean(sh, shapes, 4, settings=st)
    assert a.converged and b.converged
    assert a.energy == pytest.approx(b.energy, rel=1e-10)
    assert rigid_dist(a.mean, b.mean) < 1e-7
    assert a.iterations <= b.iterations + 1

def test_spider_zero_weight_path_is_a_geodesic_from_the_mean(tube):
    v, f, sh = tube
    shapes = torch.stack([v, bend_cylinder(v, 0.8), bend_cylinder(v, -0.5)])
    m = geodesic_mean(sh, shapes, 2, weights=[1.0, 1.0, 0.0], settings=NewtonSettings(tol=1e-9))
    m2 = geodesic_mean(sh, shapes[:2], 2, settings=NewtonSettings(tol=1e-9))
    assert m.energy == pytest.approx(m2.energy, rel=1e-9)
    _, grad = path_network(sh, m.mean, shapes[2], 2).energy_grad(m.paths[2, 1:-1])
    assert float(grad.norm()) < 1e-8


def test_refine_path_inserts_geodesic_midpoints(tube):
    from shellfit.geodesic import refine_path

    v, f, sh = tube
    b = bend_cylinder(v, 1.0)
    coarse = geodesic(sh, v, b, 2, settings=NewtonSettings(tol=1e-10))
    fine = refine_path(sh, coarse.path, NewtonSettings(tol=1e-10))
    assert fine.shape == (5, *v.shape)
    assert torch.equal(fine[::2], coarse.path)
    for k in range(2):  # each inserted shape is the 2-step geodesic midpoint of its neighbours
        _, grad = path_network(sh, fine[2 * k], fine[2 * k + 2], 2).energy_grad(fine[2 * k + 1][None])
        assert float(grad.norm()) < 1e-9
    from shellfit.geodesic import resample_path

    st = NewtonSettings(tol=1e-10)
    g4 = geodesic(sh, v, b, 4, init=fine, settings=st)
    g4r = geodesic(sh, v, b, 4, init=resample_path(coarse.path, 4), settings=st)
    assert g4.converged and g4.energy == pytest.approx(g4r.energy, rel=1e-10)
    # a much closer initial guess than linear resampling (initial energy gap)
    assert g4.history[0][0] - g4.energy < 1e-3 * (g4r.history[0][0] - g4.energy)
    f3 = refine_path(sh, coarse.path, NewtonSettings(tol=1e-10), factor=3)  # 3-step segment geodesics
    assert f3.shape == (7, *v.shape) and torch.equal(f3[::3], coarse.path)
    g6 = geodesic(sh, v, b, 6, init=f3, settings=st)
    assert g6.converged and g6.history[0][0] - g6.energy < 1e-2 * (g6.history[0][0] + g6.energy)
    assert torch.equal(refine_path(sh, coarse.path, factor=1), coarse.path)
    with pytest.raises(ValueError, match="factor"):
        refine_path(sh, coarse.path, factor=0)
    # segments whose solve fails keep their initialisation: linear interpolation or the rotation blend
    lin = refine_path(sh, coarse.path, NewtonSettings(max_iter=0), init="linear")
    assert torch.allclose(lin, resample_path(coarse.path, 4), atol=1e-14)
    from shellfit.geodesic.paths import rotation_blend

    bl = refine_path(sh, coarse.path, NewtonSettings(max_iter=0))
    for k in range(2):
        ref = rotation_blend(sh.topology.edges, coarse.path[k], coarse.path[k + 1], 0.5)
        assert torch.allclose(bl[2 * k + 1], ref, atol=1e-14)


def _lengths(x, e):
    return (x[e[:, 1]] - x[e[:, 0]]).norm(dim=1)


def test_rotation_blend_ends_and_rigid_motion(tube):
    from shellfit.geodesic.paths import rotation_blend

    v, f, sh = tube
    e = sh.topology.edges
    b = bend_cylinder(v, 1.5)
    x = rotation_blend(e, v, b, [0.0, 1.0])
    assert (x[0] - v).abs().max() < 1e-10 and (x[1] - b).abs().max() < 1e-10
    # a rigid motion by 120 degrees: the blend stays congruent (the vertex average shrinks)
    R = torch.tensor([[-0.5, -0.75 ** 0.5, 0.0], [0.75 ** 0.5, -0.5, 0.0], [0.0, 0.0, 1.0]], dtype=v.dtype)
    w = v @ R.T + torch.tensor([0.3, -0.2, 0.1], dtype=v.dtype)
    m = rotation_blend(e, v, w, 0.5)
    assert rigid_dist(m, v) < 1e-8
    assert rigid_dist(0.5 * (v + w), v) > 0.1
    with pytest.raises(ValueError, match="start, end"):
        rotation_blend(e, v, w[:-1], 0.5)


def test_refine_path_bent_tube_midpoint_from_rotation_blend():
    """Strongly bent tube: the linear midpoint collapses the tube's length (a buckled start), the
    rotation blend keeps edge lengths and its midpoint solve converges to the same geodesic
    midpoint in fewer Newton iterations."""
    from shellfit.geodesic.paths import refine_path, rotation_blend

    v, f = cylinder(12, 12, radius=0.15, length=2.0)
    sh = DiscreteShell(f, eta=1e-2)
    e = sh.topology.edges
    b = bend_cylinder(v, 0.8 * np.pi)
    l0 = _lengths(v, e)
    lin, blend = 0.5 * (v + b), rotation_blend(e, v, b, 0.5)
    assert float((_lengths(lin, e) / l0 - 1).abs().max()) > 0.5
    assert float((_lengths(blend, e) / l0 - 1).abs().max()) < 0.15
    st = NewtonSettings(tol=1e-8, raise_on_failure=False)
    g_lin = geodesic(sh, v, b, 2, "linear", st)
    g_bl = geodesic(sh, v, b, 2, torch.stack([v, blend, b]), st)
    assert g_lin.converged and g_bl.converged
    assert g_bl.iterations < g_lin.iterations
    assert abs(g_bl.energy - g_lin.energy) < 1e-8 * g_lin.energy
    assert rigid_dist(g_bl.path[1], g_lin.path[1]) < 1e-5
    p = refine_path(sh, torch.stack([v, b]), st)
    assert p.shape == (3, *v.shape)
    assert rigid_dist(p[1], g_lin.path[1]) < 1e-5
    with pytest.raises(ValueError, match="init"):
        refine_path(sh, torch.stack([v, b]), st, init="nope")


def test_settle_paths_solves_refined_paths_as_geodesics():
    from shellfit.geodesic.means import _settle_paths
    from shellfit.geodesic.paths import path_energy, resample_path

    v, f = cylinder(12, 12, radius=0.15, length=2.0)
    sh = DiscreteShell(f, eta=1e-2)
    b = bend_cylinder(v, 0.8 * np.pi)
    st = NewtonSettings(tol=1e-8, raise_on_failure=False)
    coarse = geodesic(sh, v, b, 2, settings=st).path
    good = geodesic(sh, v, b, 4, settings=st).path
    bad = resample_path(coarse, 4)  # linear midpoints: the bent tube buckles
    assert float(path_energy(sh, bad)) > 1.25 * float(path_energy(sh, coarse))
    out = _settle_paths(sh, torch.stack([good, bad]), 4, st, None)
    for p in out:  # both are (the same) geodesic: ends kept, energy of the direct 4-step solve
        assert torch.equal(p[0], v) and torch.equal(p[-1], b)
        assert float(path_energy(sh, p)) == pytest.approx(float(path_energy(sh, good)), rel=1e-8)
    assert torch.allclose(out[0], good, atol=1e-9)  # an already converged path does not move


def test_trust_region_pcg_boundary_and_negative_curvature():
    from shellfit.geodesic.spider import _pcg

    N = np.diag([2.0, 1.0, 0.5])
    b = np.array([1.0, -2.0, 0.5])
    S = np.diag([4.0, 1.0, 3.0])
    exact = np.linalg.solve(S, b)
    prec = lambda r: np.linalg.solve(N, r)  # noqa: E731
    x, _, status = _pcg(lambda v: S @ v, prec, b, 1e-14, N, radius=10.0)
    assert status == "converged" and np.allclose(x, exact, atol=1e-12)
    r = 0.5 * math.sqrt(exact @ N @ exact)  # the Newton step leaves a region of half its size
    x, _, status = _pcg(lambda v: S @ v, prec, b, 1e-14, N, radius=r)
    assert status == "boundary" and math.isclose(math.sqrt(x @ N @ x), r, rel_tol=1e-12) and b @ x > 0
    Sneg = np.diag([4.0, -1.0, 3.0])  # indefinite: CG stops on the boundary, still along b
    x, _, status = _pcg(lambda v: Sneg @ v, prec, b, 1e-14, N, radius=0.7)
    assert status == "negative curvature" and math.isclose(math.sqrt(x @ N @ x), 0.7, rel_tol=1e-12) and b @ x > 0

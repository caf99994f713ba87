"""Projected Hessians, matrix-free Newton-CG and Newton robustness on a near-degenerate mesh."""
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from shellfit.geodesic import NewtonSettings, ShellNetwork, elastic_average, geodesic, path_network
from shellfit.geodesic.newton_cg import ElementHessianOperator, newton_cg
from shellfit.mesh import icosphere
from shellfit.shell import DiscreteShell


@pytest.fixture(scope="module")
def pair():
    v, f = icosphere(2)
    sh = DiscreteShell(f, eta=1e-2)
    z = v[:, 2]
    end = v.clone()
    end[:, 0] = v[:, 0] * torch.cos(0.8 * z) + 0.4 * z * z
    end[:, 2] = 1.2 * v[:, 2]
    return v, f, sh, end


@pytest.fixture(scope="module")
def small():
    v, f = icosphere(1)  # 42 vertices: the matrix-free solver is slow on the CPU
    sh = DiscreteShell(f, eta=1e-2)
    z = v[:, 2]
    end = v.clone()
    end[:, 0] = v[:, 0] * torch.cos(0.6 * z) + 0.3 * z * z
    end[:, 2] = 1.15 * v[:, 2]
    return v, f, sh, end


def _linear(a, b, K):
    t = torch.linspace(0, 1, K + 1, dtype=a.dtype)[1:-1, None, None]
    return (1 - t) * a + t * b


def test_projected_hessian_is_psd_symmetric_and_exact_where_elements_are_convex(pair):
    v, f, sh, _ = pair
    g = torch.Generator().manual_seed(0)
    end = v + 0.15 * torch.randn(v.shape, generator=g, dtype=v.dtype)  # crumpled: indefinite element Hessians
    net = path_network(sh, v, end, 3)
    x = _linear(v, end, 3)
    Hp = net.hessian(x, projection="clamp")
    assert abs(Hp - Hp.T).max() < 1e-10 * abs(Hp).max()
    lo = np.linalg.eigvalsh(Hp.toarray())[0]
    assert lo > -1e-10 * abs(Hp).max()
    lo_exact = np.linalg.eigvalsh(net.hessian(x).toarray())[0]
    assert lo_exact < -1e-3 * abs(Hp).max()  # the exact Hessian of the linear path is indefinite here
    # translations of each shape stay in the null space (rotations are not null directions of
    # the element Hessians away from a critical point, projected or not)
    d = torch.zeros_like(x)
    d[1] = torch.tensor([0.3, -0.2, 0.5], dtype=x.dtype)
    assert np.linalg.norm(Hp @ d.reshape(-1).numpy()) < 1e-8 * abs(Hp).max() * np.linalg.norm(d.reshape(-1).numpy())
    # at the identity every element Hessian is PSD: the projection changes nothing
    net0 = path_network(sh, v, v, 3)
    x0 = v.expand(2, -1, -1).clone()
    A, B = net0.hessian(x0), net0.hessian(x0, projection="abs")
    assert abs(A - B).max() < 1e-9 * abs(A).max()
    with pytest.raises(ValueError, match="projection"):
        net.hessian(x, projection="bogus")


def test_element_operator_matches_assembled_hessian(pair):
    v, f, sh, end = pair
    nets = [path_network(sh, v, end, 4),
            ShellNetwork(sh, torch.stack([v, end]), 2, [(2, 0, 1.0), (0, 1, 2.0), (1, 3, 0.5), (1, 0, 0.7)])]
    g = torch.Generator().manual_seed(0)
    for net in nets:
        x = _linear(v, end, net.num_free + 1)
        H = net.hessian(x)
        op = ElementHessianOperator(net, x)
        u = torch.randn(x.shape, generator=g, dtype=x.dtype)
        np.testing.assert_allclose(op(u).reshape(-1).numpy(), H @ u.reshape(-1).numpy(), rtol=1e-9,
                                   atol=1e-10 * abs(H).max())
        np.testing.assert_allclose(op.diagonal.reshape(-1).numpy(), H.diagonal(), rtol=1e-10, atol=1e-12)


def test_newton_cg_reaches_the_direct_solvers_energy(small):
    v, f, sh, end = small
    for constraint in ("rigid", "fixed"):
        st = NewtonSettings(tol=1e-9, constraint=constraint)
        a = geodesic(sh, v, end, 3, settings=st)
        b = geodesic(sh, v, end, 3, settings=replace(st, linear_solver="cg"))
        assert a.converged and b.converged and b.grad_norm <= 1e-9
        assert b.energy == pytest.approx(a.energy, rel=1e-10)
    shapes = torch.stack([v, end, 1.1 * end])
    a = elastic_average(sh, shapes, settings=NewtonSettings(tol=1e-9))
    b = elastic_average(sh, shapes, settings=NewtonSettings(tol=1e-9, linear_solver="cg"))
    assert b.converged and b.energy == pytest.approx(a.energy, rel=1e-10)
    ca, cb = a.x - a.x.mean(0), b.x - b.x.mean(0)  # the gauges may drift by a tiny translation
    assert float((ca - cb).abs().max()) < 1e-6


def test_newton_cg_keeps_the_device_and_dtype(small):
    v, f, sh, end = small
    net = ShellNetwork(sh, torch.stack([v, end]), 1, [(1, 0, 1.0), (2, 0, 1.0)])
    r = newton_cg(net, v[None], NewtonSettings(tol=1e-8))
    assert r.converged and r.x.device == v.device and r.x.dtype == torch.float64
    assert r.cg_iterations >= r.iterations


def test_settings_are_validated(small):
    v, f, sh, end = small
    for kw, name in (({"linear_solver": "lu"}, "linear_solver"), ({"hessian": "x"}, "hessian"),
                     ({"damping": "x"}, "damping")):
        with pytest.raises(ValueError, match=name):
            geodesic(sh, v, end, 2, settings=NewtonSettings(**kw))


def _squeezed(v, f, count, seed=0):
    """``v`` with ``count`` vertices pushed almost onto the opposite edge of one of their faces
    (nearly degenerate triangles, as in real scans)."""
    g = torch.Generator().manual_seed(seed)
    out = v.clone()
    faces = f[torch.randperm(f.shape[0], generator=g)[:count]]
    for a, b, c in faces.tolist():
        m = 0.5 * (out[b] + out[c])
        out[a] = m + 0.02 * (out[a] - m)
    return out


def test_iterations_on_a_near_degenerate_mesh():
    """Geodesic between a shape with nearly degenerate triangles and a bent copy: the Newton
    solver converges in few iterations (counted) to the same energy with either damping."""
    v, f = icosphere(2)
    sh = DiscreteShell(f, eta=1e-3)
    a = _squeezed(v, f, 6)
    z = a[:, 2]
    b = a.clone()
    b[:, 0] = a[:, 0] * torch.cos(1.0 * z) + 0.5 * z * z
    runs = {}
    for damping in ("gain", "legacy"):
        r = geodesic(sh, a, b, 3, settings=NewtonSettings(tol=1e-8, damping=damping))
        assert r.converged
        runs[damping] = r
    assert runs["gain"].energy == pytest.approx(runs["legacy"].energy, rel=1e-10)
    assert runs["gain"].iterations <= ITERATION_BOUND
    assert runs["gain"].iterations <= runs["legacy"].iterations


ITERATION_BOUND = 30


@pytest.mark.parametrize("kw", [dict(tol=0.0), dict(tol=float("nan")), dict(max_iter=-1), dict(max_backtracks=0),
                                dict(armijo=1.0), dict(reg_init=0.0), dict(constraint="none"),
                                dict(hessian="bfgs"), dict(damping="fast"), dict(linear_solver="gmres")])
def test_newton_settings_reject_bad_values(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=f"NewtonSettings.{name}"):
        NewtonSettings(**kw)

"""Lagged factorisations in Newton: CG preconditioned by an earlier factorisation, and the
round-off line search."""
import logging
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from shellfit.geodesic import NewtonSettings, geodesic, path_network
from shellfit.geodesic._step import lagged_direction, lumped_mass, rigid_system
from shellfit.linalg import KKTSolver
from shellfit.mesh import bend_cylinder, cylinder


@pytest.fixture(scope="module")
def system():
    """A K = 3 path system of a bent tube near its geodesic: H, g, C, pivots."""
    from shellfit.shell import DiscreteShell

    v, f = cylinder(8, 6, radius=0.3, length=1.5)
    sh = DiscreteShell(f, eta=1e-2)
    b = bend_cylinder(v, 1.0)
    g = geodesic(sh, v, b, 3, settings=NewtonSettings(tol=1e-4))
    net = path_network(sh, v, b, 3)
    x = g.path[1:-1]
    H = net.hessian(x)
    _, grad = net.energy_grad(x)
    C, piv = rigid_system(x, lumped_mass(net, x))
    return sh, v, b, H, grad.reshape(-1).numpy(), C, piv


def test_lagged_direction_with_the_exact_factorisation_is_the_newton_step(system):
    _, _, _, H, g, C, piv = system
    kkt = KKTSolver(H, C, piv)
    d, it = lagged_direction(H, g, kkt, 1e-12)
    exact = -kkt.solve(g)[0]
    assert it == 1  # the preconditioner is the inverse: one CG step
    assert np.linalg.norm(d - exact) <= 1e-9 * np.linalg.norm(exact)


def test_lagged_direction_with_an_older_factorisation_converges_to_the_newton_step(system):
    _, _, _, H, g, C, piv = system
    rng = np.random.default_rng(0)
    n = H.shape[0]
    E = sp.diags(rng.uniform(0.0, 0.3, n) * np.abs(H.diagonal()))  # an "older" Hessian: SPD perturbation
    old = KKTSolver((H + E).tocsr(), C, piv)
    d, it = lagged_direction(H, g, old, 1e-10, max_iter=200)
    exact = -KKTSolver(H, C, piv).solve(g)[0]
    assert d is not None and 1 < it < 200
    assert np.linalg.norm(d - exact) <= 1e-6 * np.linalg.norm(exact)
    assert abs(C @ d).max() <= 1e-12 * np.abs(d).max()  # stays in ker C of the factorised system


def test_lagged_direction_refuses_negative_curvature_and_slow_convergence(system):
    _, _, _, H, g, C, piv = system
    old = KKTSolver(H, C, piv)
    Hneg = (H - sp.diags(2.0 * np.abs(H.diagonal()))).tocsr()  # negative definite
    assert lagged_direction(Hneg, g, old, 1e-8)[0] is None
    far = KKTSolver((H + sp.diags(1e3 * np.abs(H.diagonal()))).tocsr(), C, piv)  # a poor preconditioner
    d, it = lagged_direction(H, g, far, 1e-10, max_iter=3)
    assert d is None and it == 3


def test_newton_with_lagged_factorisations_reaches_the_same_geodesic(system, caplog):
    sh, v, _, *_ = system
    b = bend_cylinder(v, 0.6)  # no shift needed from the linear path: every step is in the quadratic phase
    st = NewtonSettings(tol=1e-10)
    with caplog.at_level(logging.DEBUG, logger="shellfit.geodesic.newton"):
        lag = geodesic(sh, v, b, 4, init="linear", settings=st)
    used = sum("lagged factorisation" in r.message and "(used)" in r.message for r in caplog.records)
    plain = geodesic(sh, v, b, 4, init="linear", settings=replace(st, lagged=False))
    assert lag.converged and plain.converged
    assert lag.energy == pytest.approx(plain.energy, rel=1e-10)
    assert lag.iterations <= plain.iterations + 1
    assert used >= 2  # counted here: 3 of 4 Newton systems solved with an earlier factorisation
    with pytest.raises(ValueError, match="lagged"):
        NewtonSettings(lagged=1)

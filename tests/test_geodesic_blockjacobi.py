"""Block-Jacobi CG in Newton: per-shape factorisations precondition the coupled multi-shape system."""
import importlib
import logging
from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from shellfit.geodesic import NewtonSettings, geodesic, path_network
from shellfit.geodesic._step import BlockJacobiSolver, lagged_direction, lumped_mass, rigid_system
from shellfit.linalg import KKTSolver, NotPositiveDefiniteError
from shellfit.mesh import bend_cylinder, cylinder, rigid_nullspace

newton_mod = importlib.import_module("shellfit.geodesic.newton")  # the module (the package exports the function)


@pytest.fixture(scope="module")
def tube():
    from shellfit.shell import DiscreteShell

    v, f = cylinder(8, 6, radius=0.3, length=1.5)
    return DiscreteShell(f, eta=1e-2), v


@pytest.fixture(scope="module")
def system(tube):
    """The K = 4 path system of the tube bent by 0.6 rad at the linear path: H, g, x, mass, C, pivots."""
    sh, v = tube
    b = bend_cylinder(v, 0.6)
    net = path_network(sh, v, b, 4)
    t = torch.linspace(0, 1, 5, dtype=torch.float64)[1:-1, None, None]
    x = (1 - t) * v + t * b  # (3, V, 3)
    H = net.hessian(x)
    _, grad = net.energy_grad(x)
    m = lumped_mass(net, x)
    C, piv = rigid_system(x, m)
    return H, grad.reshape(-1).numpy(), x, m, C, piv


def test_block_solver_inverts_a_block_diagonal_system_exactly(system):
    H, g, x, m, C, piv = system
    nb = H.shape[0] // 3
    mask = sp.block_diag([np.ones((nb, nb))] * 3, format="csr")
    Hd = H.multiply(mask).tocsr()  # the couplings between shapes removed
    bj = BlockJacobiSolver(Hd, x, m)
    exact = KKTSolver(Hd, C, piv).solve(g)[0]  # closed form: the coupled KKT of a block-diagonal matrix
    y, lam = bj.solve(g)
    assert lam is None
    assert np.linalg.norm(y - exact) <= 1e-10 * np.linalg.norm(exact)
    # a CG preconditioned with the exact inverse takes one step
    d, it = lagged_direction(Hd, g, bj, 1e-12)
    assert it == 1 and np.linalg.norm(d + exact) <= 1e-9 * np.linalg.norm(exact)


def test_block_solver_is_symmetric_maps_into_ker_c_and_is_rigidly_equivariant(system):
    H, g, x, m, C, piv = system
    bj = BlockJacobiSolver(H, x, m)
    rng = np.random.default_rng(1)
    u, v = rng.standard_normal(H.shape[0]), rng.standard_normal(H.shape[0])
    pu, pv = bj.solve(u)[0], bj.solve(v)[0]
    assert abs(u @ pv - v @ pu) <= 1e-8 * abs(u @ pv)  # symmetric
    assert u @ pu > 0 and v @ pv > 0  # positive on ker C
    assert np.abs(C @ pu).max() <= 1e-12 * np.abs(pu).max()
    # rigid motions of each shape are annihilated in the input (rhs orthogonal to ker C is mapped to 0)
    nv = x.shape[1]
    N = np.zeros((H.shape[0], 18))
    for i in range(3):
        N[3 * nv * i:3 * nv * (i + 1), 6 * i:6 * (i + 1)] = rigid_nullspace(x[i].numpy())
    w = N @ rng.standard_normal(18)
    pw = bj.solve(C.T @ rng.standard_normal(18))[0]  # range of C^T: the multipliers' part
    assert np.abs(pw).max() <= 1e-8 * np.abs(bj.solve(w)[0]).max() + 1e-12
    # rotating all shapes rotates the block solves
    R = torch.as_tensor(np.linalg.qr(rng.standard_normal((3, 3)))[0], dtype=torch.float64)
    Rb = sp.block_diag([R.numpy()] * (H.shape[0] // 3), format="csr")
    bj_r = BlockJacobiSolver((Rb @ H @ Rb.T).tocsr(), x @ R.T, m)
    assert np.linalg.norm(bj_r.solve(Rb @ u)[0] - Rb @ pu) <= 1e-8 * np.linalg.norm(pu)


def test_block_jacobi_cg_converges_to_the_coupled_newton_step_in_few_iterations(system):
    H, g, x, m, C, piv = system
    bj = BlockJacobiSolver(H, x, m)
    d, it = lagged_direction(H, g, bj, 1e-10, max_iter=100)
    exact = -KKTSolver(H, C, piv).solve(g)[0]
    assert d is not None
    assert np.linalg.norm(d - exact) <= 1e-7 * np.linalg.norm(exact)
    assert it <= 30  # counted: 3 coupled shapes along a path (measured 15 here)


def test_block_solver_validates_and_reports_indefinite_blocks(system):
    H, g, x, m, C, piv = system
    with pytest.raises(ValueError, match="H"):
        BlockJacobiSolver(H[:-3, :-3], x, m)
    with pytest.raises(NotPositiveDefiniteError):
        BlockJacobiSolver((H - sp.diags(2.0 * np.abs(H.diagonal()))).tocsr(), x, m, backend="cholmod")


def test_newton_with_block_jacobi_reaches_the_same_geodesic(tube, caplog):
    sh, v = tube
    b = bend_cylinder(v, 0.6)
    st = NewtonSettings(tol=1e-10, block_jacobi=1)  # forced on the small system
    with caplog.at_level(logging.DEBUG, logger="shellfit.geodesic.newton"):
        bjr = geodesic(sh, v, b, 4, init="linear", settings=st)
    msgs = [r.message for r in caplog.records]
    used = sum("block-Jacobi CG" in s and "(used)" in s for s in msgs)
    its = [int(s.split("CG, ")[1].split()[0]) for s in msgs if "block-Jacobi CG" in s]
    plain = geodesic(sh, v, b, 4, init="linear", settings=replace(st, block_jacobi=0))
    assert bjr.converged and plain.converged
    assert bjr.energy == pytest.approx(plain.energy, rel=1e-10)
    assert float((bjr.path - plain.path).abs().max()) <= 1e-6
    assert bjr.iterations <= plain.iterations + 1
    assert used == 1 and its[0] <= 10  # the first system (measured 3); later ones reuse the blocks (lagged)
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="shellfit.geodesic.newton"):
        geodesic(sh, v, b, 4, init="linear", settings=replace(st, block_jacobi=10 ** 6))
    assert not any("block-Jacobi" in r.message for r in caplog.records)  # below the size threshold


def test_newton_falls_back_to_the_coupled_factorisation(tube, monkeypatch, caplog):
    sh, v = tube
    b = bend_cylinder(v, 0.6)
    st = NewtonSettings(tol=1e-10, block_jacobi=1)
    calls = []

    class Failing:
        def __init__(self, *a, **k):
            calls.append(1)
            raise NotPositiveDefiniteError("test")

    monkeypatch.setattr(newton_mod, "BlockJacobiSolver", Failing)
    with caplog.at_level(logging.DEBUG, logger="shellfit.geodesic.newton"):
        r = geodesic(sh, v, b, 4, init="linear", settings=st)
    plain = geodesic(sh, v, b, 4, init="linear", settings=replace(st, block_jacobi=0))
    assert r.converged and r.energy == pytest.approx(plain.energy, rel=1e-12)
    assert len(calls) == 1  # tried once, then the coupled factorisation for the rest of the solve
    assert any("coupled factorisation from now on" in rec.message for rec in caplog.records)


def test_block_jacobi_setting_is_validated():
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="block_jacobi"):
            NewtonSettings(block_jacobi=bad)

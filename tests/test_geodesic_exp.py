"""Exponential step: the rigid-exact preconditioner, its reuse, and the inexact-Newton stopping rule."""
import numpy as np
import pytest
import torch

from shellfit.geodesic import ExpPreconditioner, NewtonSettings, exp_step, geodesic
from shellfit.mesh import bend_cylinder, cylinder, rigid_constraints
from shellfit.mesh.geometry import vertex_areas
from shellfit.shell import DiscreteShell

from .test_geodesic import rigid_dist
from .test_mesh import random_rotation


@pytest.fixture(scope="module")
def bent_path():
    v, f = cylinder(8, 6, radius=0.3, length=1.5)
    sh = DiscreteShell(f, eta=1e-2)
    g = geodesic(sh, v, bend_cylinder(v, 1.0), 4, settings=NewtonSettings(tol=1e-11))
    return sh, g.path


def _bordered_jacobian_at_base(sh, cur):
    """``J + N C`` at ``x = cur``, where ``J = d2W/dS dS~[cur, cur] = -d2W/dS~2[cur, cur]``."""
    J = sh.hessian_mixed(cur, cur)
    C = rigid_constraints(cur.numpy(), vertex_areas(cur, sh.faces).numpy()).toarray()
    return J, C


def test_preconditioner_inverts_the_bordered_jacobian_at_the_base(bent_path):
    sh, path = bent_path
    cur = path[1]
    P = ExpPreconditioner(sh, cur)
    J, C = _bordered_jacobian_at_base(sh, cur)
    rng = np.random.default_rng(0)
    for x in (rng.standard_normal(cur.numel()), P.nullspace @ rng.standard_normal(6)):  # generic, pure rigid
        w = J @ x + P.nullspace @ (C @ x)
        y = P.apply(w)
        # exact up to the 1e-6 mass shift; a plain Cholesky of H + eps M would amplify the rigid part by 1/eps
        assert np.linalg.norm(y - x) < 1e-4 * np.linalg.norm(x)
    assert np.allclose(J.toarray(), -sh.hessian_deformed(cur, cur).toarray(), atol=1e-9)  # the closed form used


def test_preconditioner_is_rigidly_equivariant(bent_path):
    sh, path = bent_path
    cur = path[1]
    R = random_rotation(3)
    Rn = R.numpy()
    t = torch.tensor([0.2, -0.1, 0.5], dtype=torch.float64)
    P, Pr = ExpPreconditioner(sh, cur), ExpPreconditioner(sh, cur @ R.T + t)
    v = np.random.default_rng(1).standard_normal(cur.shape)
    a = P.apply(v.reshape(-1)).reshape(-1, 3)
    b = Pr.apply((v @ Rn.T).reshape(-1)).reshape(-1, 3)
    assert np.abs(b - a @ Rn.T).max() < 1e-8 * np.abs(a).max()


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_exp_step_same_solution_few_iterations(bent_path, direction):
    sh, path = bent_path
    prev, want = (path[0], path[2]) if direction == "forward" else (path[2], path[0])
    tight = exp_step(sh, prev, path[1], direction=direction, settings=NewtonSettings(tol=1e-12))
    r = exp_step(sh, prev, path[1], direction=direction)
    assert r.converged and r.grad_norm <= 1e-8 and tight.grad_norm <= 1e-12
    assert rigid_dist(r.x, tight.x) < 1e-8  # the same shape to the solver tolerance
    assert rigid_dist(tight.x, want) < 1e-9  # and it is the geodesic's next shape
    # counted on this bent tube: 3 Newton steps and 12 / 12 GMRES iterations (one preconditioner solve each;
    # 12 / 13 with the last-step tolerance 0.3 tol / |F| instead of 0.6 tol / |F|)
    assert r.iterations <= 3 and r.linear_iterations <= 12
    assert tight.iterations >= r.iterations  # the stopping rule spends nothing beyond tol


def test_exp_step_reuses_a_given_preconditioner(bent_path):
    sh, path = bent_path
    P = ExpPreconditioner(sh, path[1])
    a = exp_step(sh, path[0], path[1])
    b = exp_step(sh, path[0], path[1], preconditioner=P)
    c = exp_step(sh, path[2], path[1], direction="backward", preconditioner=P)  # one base, both directions
    assert torch.equal(a.x, b.x) and a.linear_iterations == b.linear_iterations
    assert c.converged and rigid_dist(c.x, path[0]) < 1e-7
    with pytest.raises(ValueError, match="preconditioner"):
        exp_step(sh, path[1], path[2], preconditioner=P)


def test_right_preconditioned_gmres_closed_forms_and_true_residual_stop():
    from shellfit.geodesic.exp import _right_gmres

    rng = np.random.default_rng(3)
    n = 40
    A = np.eye(n) * 4 + rng.standard_normal((n, n))  # non-symmetric, well conditioned
    b = rng.standard_normal(n)
    Ainv = np.linalg.inv(A)
    d, k, ok = _right_gmres(A, lambda v: Ainv @ v, b, 1e-12)
    assert ok and k == 1  # the exact inverse as preconditioner: one iteration
    assert np.linalg.norm(d - Ainv @ b) <= 1e-10 * np.linalg.norm(Ainv @ b)
    for rtol in (1e-2, 1e-8):
        d, k, ok = _right_gmres(A, lambda v: v, b, rtol)
        assert ok and 1 < k <= n
        assert np.linalg.norm(b - A @ d) <= rtol * np.linalg.norm(b) * (1 + 1e-6)  # the true residual
    # a diagonal preconditioner of a matrix with 3 distinct eigenvalues after scaling: 3 iterations
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    S = np.diag(rng.uniform(1, 2, n))
    B = S @ (Q @ np.diag(np.repeat([1.0, 2.0, 5.0], [10, 10, 20])) @ Q.T)
    d, k, ok = _right_gmres(B, lambda v: np.linalg.solve(S, v), b, 1e-10)
    assert ok and k == 3 and np.allclose(B @ d, b, atol=1e-8)
    d, k, ok = _right_gmres(A, lambda v: v, np.zeros(n), 1e-8)
    assert ok and k == 0 and not d.any()
    d, k, ok = _right_gmres(A, lambda v: v, b, 1e-12, max_iter=3)
    assert not ok and k == 3  # not converged within the cap
    # A given as a callable (what exp_step passes): the same iterates as the matrix
    d1, k1, _ = _right_gmres(A, lambda v: 0.5 * v, b, 1e-8)
    d2, k2, _ = _right_gmres(lambda v: A @ v, lambda v: 0.5 * v, b, 1e-8)
    assert k1 == k2 and np.array_equal(d1, d2)


def test_preconditioner_solves_stay_in_the_constraint_space(bent_path):
    sh, path = bent_path
    cur = path[1]
    P = ExpPreconditioner(sh, cur)
    C = rigid_constraints(cur.numpy(), vertex_areas(cur, sh.faces).numpy()).toarray()
    rng = np.random.default_rng(4)
    v = rng.standard_normal(cur.numel())
    v -= P.nullspace @ np.linalg.lstsq(P.nullspace, v, rcond=None)[0]  # no rigid part
    y = P.apply(v)
    assert np.abs(C @ y).max() <= 1e-10 * np.abs(y).max()
    # and it solves H_k y = -v there (H_k + eps M, eps = 1e-6 of the scale)
    H = sh.hessian_deformed(cur, cur)
    assert np.linalg.norm(H @ y + v) <= 1e-4 * np.linalg.norm(v)


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_exp_step_evaluates_the_fixed_residual_term_once(bent_path, direction, monkeypatch):
    """The x-independent half of F (d2 W[prev, cur] forward, d1 W[cur, next] backward) is evaluated
    once per step, not once per residual; the step is the same as with the full residual."""
    import shellfit.geodesic.exp as E

    sh, path = bent_path
    prev = path[0] if direction == "forward" else path[2]
    fixed_name = "grad_deformed" if direction == "forward" else "grad_ref"
    calls = []
    real = getattr(DiscreteShell, fixed_name)

    def counting(self, a, b):
        if torch.equal(a, prev if direction == "forward" else path[1]) and \
                torch.equal(b, path[1] if direction == "forward" else prev):
            calls.append(1)
        return real(self, a, b)

    monkeypatch.setattr(DiscreteShell, fixed_name, counting)
    r = exp_step(sh, prev, path[1], direction=direction)
    assert r.converged and r.iterations >= 2 and len(calls) == 1
    # against the full residual (evaluated as the old code did) at the returned shape
    F = E._residual(sh, prev, path[1], r.x, direction).reshape(-1)
    assert abs(float(F.norm()) - r.grad_norm) <= 1e-12 * max(1.0, r.grad_norm) + 1e-14

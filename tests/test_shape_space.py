"""Shape-space applications on the fitting engine: the one PGA submanifold, the engine's fits over
its weights (editing handles, projection), bounds + equality constraints, recorded solver names."""
import math

import numpy as np
import pytest
import torch

from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, SOLVER_NAME, solve_least_squares
from shellfit.fitting.shape_space import (ModelEditor, PGAMocapConfig, PGAMocapFitter, SubmanifoldSpace,
                                          shell_anchor_solve)
from shellfit.fitting.shape_space.space import FIT_STAGE, PROJECT_STAGE
from shellfit.mesh import apply_rigid, bend_cylinder, cylinder
from shellfit.stats import ShellPGA, ShellPGALayer, Submanifold

DT = torch.float64


@pytest.fixture(scope="module")
def pga():
    v, f = cylinder(n_around=8, n_along=6, radius=0.25, length=1.5)
    shapes = torch.stack([bend_cylinder(v, a, length=1.5) for a in (0.8, 0.3, -0.2, -0.6)])
    return ShellPGA(eta=1e-3, steps=2).fit(shapes, f)


def _rot(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=DT)


# ----------------------------------------------------------------- one submanifold


def test_pga_submanifold_implementations_agree(pga):
    """ShellPGALayer, ShellPGA.submanifold_point and SubmanifoldSpace.point are one code path
    (stats.Submanifold) and give the same point; the layer's gradient is the implicit Jacobian."""
    w = torch.tensor([0.6, 0.3, 0.1], dtype=DT)
    layer = ShellPGALayer(pga, n_modes=1)
    space = SubmanifoldSpace(pga, n_modes=1, tol=1e-11)
    assert isinstance(layer.submanifold, Submanifold) and isinstance(space.submanifold, Submanifold)
    wr = w.clone().requires_grad_(True)
    x_layer = layer(wr)
    x_model = pga.submanifold_point(w)
    x_space = space.point(w.numpy())
    assert float((x_layer.detach() - x_space).abs().max()) < 1e-6
    assert float((x_model - x_space).abs().max()) < 1e-6
    # gradient of a gauge-invariant loss (an edge length) through the layer = J^T dL/dx
    i, j = 0, 17
    loss = (x_layer[i] - x_layer[j]).norm()
    g_layer = torch.autograd.grad(loss, wr)[0].numpy()
    J = space.jacobian(w.numpy(), x_space)                                    # (3V, N)
    d = (x_space[i] - x_space[j]) / (x_space[i] - x_space[j]).norm()
    dl = torch.zeros_like(x_space)
    dl[i], dl[j] = d, -d
    g_jac = J.T @ dl.reshape(-1).numpy()
    np.testing.assert_allclose(g_layer, g_jac, rtol=1e-4, atol=1e-8)


def test_submanifold_validation(pga):
    sub = pga.submanifold(1)
    with pytest.raises(ValueError, match="weights"):
        sub.validate([1.0, -1.0, 0.5])
    with pytest.raises(ValueError, match="anchors"):
        Submanifold(pga.shell, pga.mean)
    assert torch.equal(sub.point(np.array([0.0, 1.0, 0.0])), sub.anchors[1])   # a vertex: the anchor


# ----------------------------------------------------------------- engine: bounds + equality constraints


def test_engine_simplex_least_squares_equals_brute_force():
    """min |A w - b|^2 over the simplex (box w >= 0 + KKT sum constraint) = the best feasible
    stationary point over every support (the closed form of each face)."""
    rng = np.random.default_rng(4)
    for trial in range(6):
        A = torch.as_tensor(rng.normal(size=(8, 5)))
        b = torch.as_tensor(rng.normal(size=8)) * 2
        prob = Problem({"w": Block(torch.full((5,), 0.2, dtype=DT), lower=0.0)},
                       {"r": Residual(lambda p: (A @ p["w"] - b)[:, None], "shared")})
        res = solve_least_squares(prob, config=LMConfig(iterations=100, gtol=1e-14, ftol=0.0),
                                  constraints=(torch.ones(1, 5, dtype=DT), torch.ones(1, dtype=DT)))
        w = res.values["w"]
        assert abs(float(w.sum()) - 1) < 1e-12 and float(w.min()) >= 0
        best = np.inf
        for mask in range(1, 2 ** 5):
            sup = np.array([(mask >> i) & 1 for i in range(5)], dtype=bool)
            k = int(sup.sum())
            As = A.numpy()[:, sup]
            K = np.zeros((k + 1, k + 1))
            K[:k, :k], K[:k, k], K[k, :k] = As.T @ As, 1.0, 1.0
            x = np.linalg.lstsq(K, np.concatenate([As.T @ b.numpy(), [1.0]]), rcond=None)[0][:k]
            if (x >= -1e-12).all():
                best = min(best, float(((As @ np.maximum(x, 0) - b.numpy()) ** 2).sum()))
        assert res.cost <= best + 1e-10, trial


def test_engine_normal_form_equals_residual_form():
    """A shared residual given as its Gauss-Newton model (r = sqrt(F), "normal") takes the same
    steps as the same residual with its Jacobian."""
    g = torch.Generator().manual_seed(3)
    A = torch.randn(7, 3, generator=g, dtype=DT)
    b = torch.randn(7, generator=g, dtype=DT)

    def fn(p):
        return (torch.tanh(A @ p["x"]) - b)[:, None]

    def jac(p):
        u = A @ p["x"]
        return fn(p), {"x": (1 - torch.tanh(u) ** 2)[:, None] * A}

    def normal(p):
        r, J = jac(p)
        J = J["x"]
        return fn(p).norm().reshape(1, 1), {"normal": (J.T @ J, J.T @ r[:, 0])}

    out = []
    for j in (jac, normal):
        prob = Problem({"x": Block(torch.zeros(3, dtype=DT))}, {"r": Residual(fn if j is jac else
                                                                              (lambda p: fn(p).norm().reshape(1, 1)),
                                                                              "shared", jacobian=j)})
        out.append(solve_least_squares(prob, config=LMConfig(iterations=6, gtol=0.0, ftol=0.0)))
    np.testing.assert_allclose(out[0].history, out[1].history, rtol=1e-10)
    torch.testing.assert_close(out[0].values["x"], out[1].values["x"])


# ----------------------------------------------------------------- fits over the weights


def test_fit_points_recovers_known_weights_and_rigid_motion(pga):
    """Handles on a rigidly moved submanifold point: the engine finds the weights (closed-form
    answer known) and the motion, residual ~ 0."""
    space = SubmanifoldSpace(pga, n_modes=1, tol=1e-11)
    w_true = np.array([0.55, 0.45, 0.0])
    x = space.point(w_true)
    R, t = _rot(0.4), torch.tensor([0.1, -0.2, 0.3], dtype=DT)
    idx = torch.arange(0, x.shape[0], 3)
    y = apply_rigid(x, R, t)[idx]
    w, xf, Rf, tf, rss = space.fit_points(idx, y, iters=20)
    assert rss < 1e-14
    np.testing.assert_allclose(w, w_true, atol=1e-5)
    assert float((apply_rigid(xf, Rf, tf) - apply_rigid(x, R, t)).abs().max()) < 1e-5
    assert space.last_result.solver == SOLVER_NAME


def test_projection_is_a_minimum_over_the_simplex(pga):
    """The engine's projection: no simplex direction lowers W[s, x(w)] (first-order check)."""
    space = SubmanifoldSpace(pga, n_modes=1, tol=1e-11)
    s = bend_cylinder(pga.mean, 0.35, length=1.5)
    w, x, f = space.project(s, iters=20)
    assert f <= float(pga.shell.energy_parts(s, pga.mean)["total"])
    J = space.jacobian(w, x)
    grad = J.T @ pga.shell.grad_deformed(s, x).reshape(-1).numpy()          # dE/dw
    act = w > 1e-9
    assert np.ptp(grad[act]) < 1e-6 * max(1.0, np.abs(grad).max())           # equal on the support
    assert (grad[~act] >= grad[act].mean() - 1e-8).all()                      # not lower off it


# ----------------------------------------------------------------- editing


def test_engine_edit_equals_the_closed_form_on_a_model_shape(pga):
    """Handles taken from a rigidly moved model shape: the model-space fit on the engine finds it,
    the hard edit returns it and meets the handles to 1e-8."""
    space = SubmanifoldSpace(pga)
    w = np.zeros(space.num_weights)
    w[0], w[1] = 0.6, 0.4
    x = space.point(w)
    target = apply_rigid(x, _rot(-0.3), torch.tensor([0.0, 0.2, 0.1], dtype=DT))
    idx = list(range(0, x.shape[0], 5))
    res = ModelEditor(pga, fit_iters=10).edit(idx, target[idx])
    assert res.handle_error <= 1e-8
    assert float((res.verts - target).abs().max()) < 1e-4
    assert [s for s, _ in res.stages] == [FIT_STAGE, "elastic-correction"]
    assert res.stages[0][1] == SOLVER_NAME and res.summary()["solver"] == SOLVER_NAME


def test_hard_edit_meets_handles_to_1e8(pga):
    idx = [0, 20, 41]
    y = pga.mean[idx].clone()
    y[1] += torch.tensor([0.05, 0.02, -0.03], dtype=DT)
    res = ModelEditor(pga).edit(idx, y)
    assert float((res.verts[idx] - y).abs().max()) <= 1e-8
    assert res.model_handle_error > 1e-3


# ----------------------------------------------------------------- mocap


def test_mocap_records_solver_and_stages_and_preconditioner_agrees(pga):
    space = SubmanifoldSpace(pga)
    w = np.zeros(space.num_weights)
    w[0], w[2] = 0.7, 0.3
    x = space.point(w)
    vid = np.arange(0, x.shape[0], 3)
    names = [f"M{i}" for i in range(len(vid))]
    pts = torch.stack([apply_rigid(x, _rot(0.1 * k), torch.zeros(3, dtype=DT))[vid] for k in range(3)]).numpy()
    fits = [PGAMocapFitter(pga, names, vid, PGAMocapConfig(gamma=1e3, newton_tol=1e-9, newton_preconditioner=p))
            .fit(pts, names) for p in (True, False)]
    s = fits[0].summary()
    assert s["solver"] == SOLVER_NAME and [st for st, _ in s["stages"]] == [PROJECT_STAGE, "frame-shape"]
    assert float((fits[0].verts - fits[1].verts).abs().max()) < 1e-6
    assert s["rms_mm"] < 1.0
    with pytest.raises(ValueError, match="jacobian_reuse"):
        PGAMocapConfig(jacobian_reuse=-1.0)


def test_preconditioned_anchor_solve_equals_direct(pga):
    prior = pga.log_shells[1]
    idx = torch.tensor([0, 7, 20, 33, 47])
    target = apply_rigid(prior, _rot(0.2), torch.tensor([0.1, 0.0, 0.0], dtype=DT))[idx] + 0.01
    coef = torch.full((5,), 50.0, dtype=DT)
    store: dict = {}
    direct = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target, coef, tol=1e-8, max_iter=60)
    shell_anchor_solve(pga.shell, prior, pga.mean, idx, target, coef, tol=1e-8, max_iter=60, preconditioner=store)
    again = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target + 1e-3, coef, tol=1e-8, max_iter=60,
                               preconditioner=store)
    ref = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target + 1e-3, coef, tol=1e-8, max_iter=60)
    assert direct.converged and again.converged and store.get("cg_steps", 0) > 0
    assert float((again.x - ref.x).abs().max()) < 1e-7


# ----------------------------------------------------------------- submanifold points by chord steps


def _interior(space):
    w = np.zeros(space.num_weights)
    w[0], w[1], w[2] = 0.6, 0.25, 0.15
    return w


def test_chord_corrected_point_is_the_elastic_average(pga):
    """x(w) from the first-order prediction by chord steps with the Jacobian's KKT factor is the
    full Newton solve's average to the tolerance, a stationary point of sum_a w_a W[A_a, x]; a
    prediction too far for the stale matrix falls back to the full solve (same point)."""
    space = SubmanifoldSpace(pga, n_modes=1, tol=1e-10)
    w0 = _interior(space)
    x0 = space.point(w0)
    J, F = space.linearisation(w0, x0)
    assert F is space.submanifold.last_factor and np.allclose(J, space.jacobian(w0, x0))
    for dw, chord in ((np.array([0.0, 0.0, 0.0]), True), (np.array([-0.03, 0.02, 0.01]), True),
                      (np.array([-0.55, -0.25, 0.8]), False)):
        w1 = w0 + dw
        pred = space.predict(x0, J, dw)
        before = space.corrections
        x_chord = space.point(w1, pred, factor=F)
        assert (space.corrections == before + 1) is chord
        x_full = space.submanifold.point(w1, pred)
        assert _gauge_gap(x_chord, x_full) < 1e-8  # the same average up to its rigid gauge
        A = space.anchors
        g = (torch.as_tensor(w1)[:, None, None] * pga.shell.grad_deformed(A, x_chord.expand_as(A))).sum(0)
        assert float(g.norm()) <= 1e-10
    space.correction_steps = 0  # disabled: the full solve
    before = space.corrections
    x_off = space.point(w1, space.predict(x0, J, w1 - w0), factor=F)
    assert space.corrections == before and _gauge_gap(x_off, x_chord) < 1e-8


def _gauge_gap(x, y):
    """Largest vertex distance between ``x`` and ``y`` after the best rigid alignment."""
    from shellfit.mesh import procrustes

    R, t, _ = procrustes(x, y)
    return float((apply_rigid(x, R.to(DT), t.to(DT)) - y).norm(dim=-1).max())


def _moving_markers(pga, frames=5):
    """Markers of model shapes x(w_k) moving inside the simplex, under a rigid motion."""
    space = SubmanifoldSpace(pga, tol=1e-10)
    vid = np.arange(0, pga.mean.shape[0], 2)
    seq = []
    for k in range(frames):
        w = np.zeros(space.num_weights)
        w[0], w[1], w[3] = 0.7 - 0.05 * k, 0.2 + 0.03 * k, 0.1 + 0.02 * k
        x = space.point(w)
        seq.append(apply_rigid(x, _rot(0.2 + 0.03 * k), torch.tensor([0.1 * k, 0.0, 0.3], dtype=DT))[vid])
    return [f"M{i}" for i in range(len(vid))], vid, torch.stack(seq).numpy()


def test_mocap_fit_with_chord_points_equals_full_solves(pga):
    """The default (submanifold points by chord steps) gives the previous path's fit: the same
    meshes and weights to the solver tolerance, and the chord steps are used."""
    names, vid, pts = _moving_markers(pga)
    fits, fitters = [], []
    for steps in (10, 0):
        f = PGAMocapFitter(pga, names, vid, PGAMocapConfig(gamma=1e3, newton_tol=1e-9, correction_steps=steps))
        fits.append(f.fit(pts, names))
        fitters.append(f)
    assert fitters[0].space.corrections > 0 and fitters[1].space.corrections == 0
    assert fitters[0].space.evaluations < fitters[1].space.evaluations
    assert float((fits[0].verts - fits[1].verts).abs().max()) < 1e-6
    # the averages agree to their Newton tolerance (1e-7 in the gradient), the weights to ~1e-6
    np.testing.assert_allclose(fits[0].weights, fits[1].weights, atol=1e-5)
    np.testing.assert_allclose(fits[0].residuals, fits[1].residuals, atol=1e-7)
    assert (fits[0].weights > 0).sum(1).max() > 1  # the projections left the simplex vertex
    with pytest.raises(ValueError, match="correction_steps"):
        PGAMocapConfig(correction_steps=-1)


def test_mocap_fit_is_invariant_to_a_rigid_motion_of_the_markers(pga):
    """Markers moved by (R, t): the fitted meshes move by (R, t), weights and residuals unchanged."""
    names, vid, pts = _moving_markers(pga, frames=3)
    R, t = _rot(0.7) @ torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]], dtype=DT), torch.tensor([0.5, -1.0, 2.0], dtype=DT)
    moved = (torch.as_tensor(pts) @ R.T + t).numpy()
    cfg = PGAMocapConfig(gamma=1e3, newton_tol=1e-9)
    a = PGAMocapFitter(pga, names, vid, cfg).fit(pts, names)
    b = PGAMocapFitter(pga, names, vid, cfg).fit(moved, names)
    assert float((a.verts @ R.T + t - b.verts).abs().max()) < 1e-6
    np.testing.assert_allclose(a.weights, b.weights, atol=1e-6)
    np.testing.assert_allclose(a.residuals, b.residuals, atol=1e-7)


def test_refreshed_preconditioner_factorises_once_per_solve_and_equals_direct(pga):
    """store["refresh"]: each solve factorises its first Newton system (one factorisation per solve
    when CG then converges), later systems by CG with that factor; the same minimiser as Newton with
    a Cholesky per iteration."""
    prior = pga.log_shells[1]
    idx = torch.tensor([0, 7, 20, 33, 47])
    target = apply_rigid(prior, _rot(0.2), torch.tensor([0.1, 0.0, 0.0], dtype=DT))[idx] + 0.01
    coef = torch.full((5,), 50.0, dtype=DT)
    store: dict = {"refresh": True}
    cg = 0
    for k, shift in enumerate((0.0, 1e-3, 2e-3)):
        res = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target + shift, coef, tol=1e-8, max_iter=60,
                                 preconditioner=store)
        ref = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target + shift, coef, tol=1e-8, max_iter=60)
        assert res.converged and float((res.x - ref.x).abs().max()) < 1e-7
        cg += res.iterations - 1
        assert store["factorisations"] == k + 1 and store["cg_steps"] == cg  # one factorisation, then CG
    assert cg > 0

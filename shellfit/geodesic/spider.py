"""Joint Newton solver of the geodesic spider (the discrete Fréchet mean), by block elimination.

The spider energy over the mean ``m`` and the inner shapes ``P_i = (p_i1, ..., p_i,K-1)`` of the
``N`` paths to the inputs ``s_i``,

.. math:: E(m, P) = \\sum_i a_i K \\sum_{k=1}^{K} W[p_{i,k-1}, p_{ik}], \\qquad p_{i0} = m,\\ p_{iK} = s_i,

has a Hessian made of one block-tridiagonal block ``A_i`` per path, the mean block ``H_mm`` and
couplings ``B_i`` between ``m`` and ``p_i1`` only. A Newton step (every shape under its own six
rigid constraints) is computed without forming the joint matrix:

.. math:: S\\, \\delta m = -g_m + \\sum_i B_i^T A_i^{+} g_i, \\qquad S = H_{mm} - \\sum_i B_i^T A_i^{+} B_i,
          \\qquad \\delta P_i = -A_i^{+} (g_i + B_i \\delta m),

with one sparse (rigid-KKT) Cholesky factorisation per path and the reduced system for the mean
solved by projected preconditioned conjugate gradients (each iteration one solve per path). The
preconditioner is the metric ``sum_i a_i d2W/dS~2[m, m]`` (positive semi-definite), the exact
reduced Hessian in a flat space (where ``E = sum_i a_i |s_i - m|^2``). Indefinite path blocks
are regularised (``+ tau M``) as in :func:`~shellfit.geodesic.newton.newton`, and all path blocks
are damped the same way after a step the line search had to cut below 1/4 (Levenberg--Marquardt: ``tau`` x 10, at least 1e-4;
divided by 10 after every full step). A geodesic can be very sensitive to its end point (an input
with folded-over triangles to unfold): then an undamped Newton step moves that path far for a
small move of the mean, the line search cuts it to a tiny fraction, and the gradient spikes.
The mean step is a truncated (Steihaug--Toint) CG step in a trust region measured in
the metric norm ``|dm|_N^2 = dm^T N dm`` with ``N`` the preconditioner: negative curvature of
``S`` or an iterate leaving the region stops CG on its boundary; the radius starts at
``sqrt(E)`` (about the distance of the mean to the inputs), shrinks to the accepted step after a
backtracked line search and grows 4x after a full step that was truncated (accepted in full:
the model held up to the boundary; with 2x, FAUST's K = 2 level spent 7 of its 15 iterations
growing the radius back after its first backtracked steps). Every CG iterate
(and boundary point) ``dm`` has ``b . dm > 0``, so ``(dm, dP(dm))`` descends:
``g . d = -b . dm - sum_i g_i A_i^+ g_i``. Armijo backtracking on the spider energy.

Every Newton iteration thus costs about one Newton iteration of each path, instead of a full
re-solve of all paths after every move of the mean (the alternating "sweeps"). Two things make
it cheaper still. (1) Lagged path Hessians: after a full step that reduced the gradient norm by at least
``reuse`` (default 1/2), a path whose own gradient did so too keeps its factorisation for the
next step (new right-hand side and coupling ``B_i``); it is a chord step for the paths that converge
anyway, an exact Newton step for the others, and every factorisation (the dominant cost: 1.2 s
for a 3 x 5261-vertex cactus path) that is skipped saves its Hessian too. (2) Before every
iteration the few vertices where the gradient concentrates (a nearly degenerate triangle of an
input) are relaxed by local Newton solves (:mod:`shellfit.geodesic.local`), which stops the
global iteration from creeping. The path blocks can live in worker processes
(:class:`~shellfit.geodesic._blocks.ProcessPathBlocks`, identical iterates).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from ._blocks import PathBlocks
from ._step import SYMBOLIC, NewtonSettings, lumped_mass, regularised_solver, rigid_system, validate_weights
from .local import relax_concentrated
from .network import ShellNetwork
from .newton import newton

__all__ = ["spider_newton", "spider_network", "SpiderState"]

log = logging.getLogger(__name__)

_DAMP_MIN = 1e-4  # path regularisation (relative to the Hessian/mass scale) after a short step
_TR_EXPAND = 4.0  # trust-radius growth after a full step that CG truncated on the boundary


@dataclass
class SpiderState:
    """Result of :func:`spider_newton`: ``mean (V, 3)``, ``inner (N, K - 1, V, 3)``."""

    mean: torch.Tensor
    inner: torch.Tensor
    energy: float
    grad_norm: float
    iterations: int
    converged: bool
    history: list
    factorisations: int = 0  # path-block factorisations (the dominant cost)


def spider_network(shell: DiscreteShell, shapes: torch.Tensor, steps: int, weights=None) -> ShellNetwork:
    """The joint spider energy over ``1 + N (K - 1)`` free shapes: the mean (index 0) and the inner
    shapes of path ``i`` at indices ``1 + i (K - 1) + (k - 1)``, inputs fixed.

    Examples
    --------
    The geodesic mean is a stationary point of this energy, and its energy is the network's:

    >>> import torch
    >>> from shellfit.geodesic import geodesic_mean, spider_network
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> shapes = torch.stack([verts, end])
    >>> net = spider_network(shell, shapes, steps=2)
    >>> net.num_free  # the mean and 1 inner shape per path
    3
    >>> m = geodesic_mean(shell, shapes, steps=2)
    >>> e, g = net.energy_grad(torch.cat([m.mean[None], m.paths[:, 1:-1].reshape(-1, 42, 3)]))
    >>> abs(e - m.energy) < 1e-12, float(g.norm()) < 1e-8
    (True, True)
    """
    N, K = shapes.shape[0], steps
    w = validate_weights(weights, N)
    nfree = 1 + N * (K - 1)
    edges = []
    for i in range(N):
        chain = [0] + [1 + i * (K - 1) + k for k in range(K - 1)] + [nfree + i]
        edges += [(chain[k], chain[k + 1], float(w[i]) * K) for k in range(K)]
    return ShellNetwork(shell, shapes.to(torch.float64), nfree, edges)


def _pcg(apply_S, prec, b, rtol, norm_op, radius, max_iter=60):
    """Projected PCG for ``S x = b`` inside the trust region ``|x|_N <= radius`` (Steihaug--Toint:
    on negative curvature or when an iterate leaves the region, stop on its boundary along the
    current search direction); ``prec`` maps into the constraint space, ``norm_op`` is the
    positive semi-definite matrix ``N`` of the norm. Returns ``(x, iterations, status)`` with status
    ``"converged"``, ``"negative curvature"``, ``"boundary"`` or ``"max_iter"``."""

    def to_boundary(x, p):
        Np, Nx = norm_op @ p, norm_op @ x
        a, bb, c = float(p @ Np), 2 * float(x @ Np), float(x @ Nx) - radius * radius
        if a <= 0:
            return x
        return x + ((-bb + math.sqrt(max(bb * bb - 4 * a * c, 0.0))) / (2 * a)) * p

    x = np.zeros_like(b)
    r = b.copy()
    z = prec(r)
    p = z.copy()
    rz = float(r @ z)
    if rz <= 0:
        return x, 0, "converged"
    rz0 = rz
    for it in range(1, max_iter + 1):
        q = apply_S(p)
        pq = float(p @ q)
        if pq <= 0:
            return to_boundary(x, p), it, "negative curvature"
        alpha = rz / pq
        xn = x + alpha * p
        if float(xn @ (norm_op @ xn)) >= radius * radius:
            return to_boundary(x, p), it, "boundary"
        x = xn
        r -= alpha * q
        z = prec(r)
        rz_new = float(r @ z)
        if rz_new <= rtol * rtol * rz0:
            return x, it, "converged"
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter, "max_iter"


def spider_newton(shell, shapes: torch.Tensor, weights: torch.Tensor, steps: int, mean: torch.Tensor,
                  inner: torch.Tensor, settings: NewtonSettings, max_iter: int = 50, blocks=None,
                  reuse: float = 0.5) -> SpiderState:
    """Minimise the spider energy jointly over ``mean (V, 3)`` and ``inner (N, K - 1, V, 3)``.

    Parameters
    ----------
    shell : DiscreteShell
    shapes : (N, V, 3) float64 tensor, the inputs (fixed path ends)
    weights : (N,) non-negative float64 tensor
    steps : int, ``K >= 2``
    mean, inner : initial mean and inner path shapes
    settings : NewtonSettings (``tol`` on the Euclidean norm of the full spider gradient)
    max_iter : int, Newton iterations
    blocks : PathBlocks or ProcessPathBlocks, optional
        Where the path factorisations live (:mod:`shellfit.geodesic._blocks`; default: this
        process). Worker processes give the same iterates.
    reuse : float in [0, 1)
        Lagged path Hessians: after a full step that reduced the gradient norm at least by this
        factor, a path whose own gradient did too keeps its factorisation (new right-hand side
        and coupling, same factor) -- a chord step for the paths that converge anyway, an exact
        Newton step for the others. 0 refactorises every path at every iteration.

    Returns
    -------
    SpiderState
    """
    K = int(steps)
    N, nv = shapes.shape[0], shapes.shape[1]
    n = 3 * nv
    w = [float(a) for a in weights]
    act = [i for i in range(N) if w[i] > 0]
    mean, inner = mean.clone(), inner.clone()
    net = spider_network(shell, shapes, K, weights)  # for energies and the full gradient
    if blocks is None:
        blocks = PathBlocks(shell, shapes, w)
    sym_m = SYMBOLIC  # symbolic analyses shared with every other solve (exact-pattern keys)
    taus = {i: 0.0 for i in act}
    tau_m = 0.0
    radius = None  # trust region of the mean step in the metric norm (set at the first iteration)

    def pack(m, P):
        return torch.cat([m[None], P.reshape(-1, nv, 3)])

    energy, g = net.energy_grad(pack(mean, inner))
    gn = float(g.norm())
    history = [(energy, gn)]
    if not 0.0 <= reuse < 1.0:
        raise ValueError(f"reuse: expected a factor in [0, 1), got {reuse}")
    it, step, prev, factorisations = 0, 0.0, None, 0
    while gn > settings.tol and it < max_iter:
        it += 1
        if settings.relax_rounds > 0:  # stiff spots (nearly degenerate triangles) by local Newton solves
            x, energy, g, nloc = relax_concentrated(net, pack(mean, inner), energy, g, settings,
                                                    settings.relax_rounds, solver=newton)
            if nloc:
                mean, inner = x[0], x[1:].reshape(inner.shape)
                gn = float(g.norm())
                if gn <= settings.tol:
                    break
        gm = g[0].reshape(-1).cpu().numpy()
        gp = g[1:].reshape(N, K - 1, n).cpu().numpy()
        gpn = np.linalg.norm(gp.reshape(N, -1), axis=1)
        keep = ()
        if reuse > 0 and step == 1.0 and gn <= reuse * prev[0]:
            keep = [i for i in act if gpn[i] <= reuse * prev[1][i]]
        prev = (gn, gpn)
        # ---- path blocks: factorise A_i (rigid KKT, regularised when indefinite), u_i = A_i^+ g_i
        taus, bu, fresh = blocks.factor(mean, inner, gp.reshape(N, -1), taus, K, settings, keep)
        factorisations += len(fresh)
        # ---- mean block and couplings
        firsts = inner[:, 0]
        mnet = ShellNetwork(shell, firsts[act], 1, [(0, 1 + j, w[i] * K) for j, i in enumerate(act)])
        Hmm = mnet.hessian(mean[None])
        mass_m = lumped_mass(mnet, mean[None])
        Cm, pivm = rigid_system(mean[None], mass_m)
        # preconditioner: the metric Hessian sum_i a_i d2W/dS~2[m, m] (positive semi-definite, rigid
        # null space only), the exact reduced Hessian in a flat space; H_mm itself (d2W/dS2 at the
        # far end of the first segment) is often indefinite far from the mean
        Mg = shell.hessian(mean, mean, "dd") * sum(w[i] for i in act)
        msolv, _, tau_m = regularised_solver(Mg, gm, mass_m, tau_m, settings, C=Cm, pivots=pivm,
                                             symbolic_cache=sym_m)
        if msolv is None:
            raise RuntimeError("spider: mean block not positive definite on any regularisation")

        def apply_S(v):
            terms = blocks.schur(v)
            out = Hmm @ v
            for i in act:  # summed in path order: the same iterates for every block layout
                out -= terms[i]
            return out

        def prec(r):
            return msolv.solve(r)[0]

        def path_steps(dm):
            steps = blocks.steps(dm)
            dP = np.zeros((N, (K - 1) * n))
            for i in act:
                dP[i] = steps[i]
            return dP

        b = -gm
        for i in act:
            b = b + bu[i]
        rtol = max(1e-12, min(0.1, math.sqrt(gn)))
        if radius is None:  # about the distance of the mean to the inputs (|dm|_N^2 ~ 2 sum_i a_i W[m, m + dm])
            radius = math.sqrt(max(energy, 1e-300))
        dm, cg_it, cg_status = _pcg(apply_S, prec, b, rtol, Mg, radius)
        dP = path_steps(dm)
        slope = float(gm @ dm + (gp.reshape(N, -1) * dP).sum())
        if not slope < 0:  # only by round-off: b . dm > 0 for every CG iterate, which makes d descend
            dm = prec(b)
            dP = path_steps(dm)
            slope = float(gm @ dm + (gp.reshape(N, -1) * dP).sum())
            log.debug("spider it %d: no descent, preconditioned reduced gradient step", it)
        dmt = torch.as_tensor(dm.reshape(nv, 3), dtype=mean.dtype)
        dPt = torch.as_tensor(dP.reshape(N, K - 1, nv, 3), dtype=mean.dtype)
        step, accepted = 1.0, False
        if abs(slope) <= 1e-12 * max(abs(energy), 1e-300):
            # round-off regime: energy differences below machine precision, so Armijo decides by
            # rounding (a lucky or unlucky backtrack); the full step is taken if it reduces the
            # gradient norm (as newton() does), else the line search below decides
            cm, cP = mean + dmt, inner + dPt
            ce, cg = net.energy_grad(pack(cm, cP))
            accepted = math.isfinite(ce) and float(cg.norm()) < gn
        for _ in range(0 if accepted else settings.max_backtracks):
            cm, cP = mean + step * dmt, inner + step * dPt
            ce = net.energy(pack(cm, cP))
            if math.isfinite(ce) and ce <= energy + settings.armijo * step * slope:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            log.warning("spider: line search failed at iteration %d (E=%.6g, |g|=%.3g)", it, energy, gn)
            break
        mean, inner = cm, cP
        energy, g = net.energy_grad(pack(mean, inner))
        gn = float(g.norm())
        history.append((energy, gn))
        dm_norm = math.sqrt(max(float(dm @ (Mg @ dm)), 0.0))
        if step < 1.0:
            radius = max(step * dm_norm, 1e-12 * radius)
        elif cg_status in ("boundary", "negative curvature"):
            radius *= _TR_EXPAND
        if step == 1.0:
            for i in act:
                taus[i] = 0.0 if taus[i] <= settings.reg_init else taus[i] / 10
            tau_m = 0.0 if tau_m <= settings.reg_init else tau_m / 10
        elif step < 0.25:  # the quadratic model was far off: damp the path blocks (Levenberg-Marquardt)
            for i in act:
                taus[i] = max(10 * taus[i], _DAMP_MIN)
        log.info("spider newton %d: E=%.12g |grad|=%.3e step=%.3g cg=%d refactorised=%d", it, energy, gn, step,
                 cg_it, len(fresh))
        log.debug("spider newton %d: path taus %s, mean tau %.1e, |dm|=%.3e max|dP|=%.3e, CG %s, radius %.3g",
                  it, [f"{taus[i]:.0e}" for i in act], tau_m, float(np.abs(dm).max()), float(np.abs(dP).max()),
                  cg_status, radius)
    return SpiderState(mean, inner, energy, gn, it, gn <= settings.tol, history, factorisations)

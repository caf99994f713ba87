"""Newton's method for shell-space energies, with rigid-body constraints or fixed vertices.

Each free shape is invariant to rigid motion, so the Hessian is singular along six directions
per shape. Two ways to make the Newton system well posed:

* ``constraint="rigid"`` (default): the step ``d`` of every free shape satisfies the six linear
  constraints ``C d = 0`` (no mass-weighted translation, no linearised rotation about the current
  shape, :func:`shellfit.mesh.rigid.rigid_constraints`), solved as a KKT system
  (:class:`shellfit.linalg.KKTSolver`);
* ``constraint="fixed"``: a vertex mask; the masked coordinates keep their values.

Globalisation: if the Hessian is indefinite (Cholesky fails or the step is not a descent
direction) it is regularised, ``H + tau M`` with the lumped mass ``M`` and ``tau`` raised by 10x
until it is; Armijo backtracking line search; ``tau`` is relaxed again (divided by 10) after full
steps, so the iteration is quadratically convergent near a minimiser. Stops when the Euclidean
norm of the gradient is below ``tol``. The symbolic Cholesky analysis (fill-reducing ordering) is
computed once per sparsity pattern and shared by all solves of the process.

Lagged factorisations: in the quadratic phase (no shift, last step full and the gradient at
least halved) the next Newton system is solved by conjugate gradients preconditioned with the
previous factorisation (:func:`~shellfit.geodesic._step.lagged_direction`) instead of a new one,
to the relative tolerance ``min(1e-2, |g|)`` (inexact Newton with quadratic convergence: the
iterates end as close to the minimiser as exact Newton's, which implicit derivatives such as
``J w = 0`` of the shape space rely on); a curvature failure or slow CG falls back to a new
factorisation. ``NewtonSettings(lagged=False)`` factorises every iteration.

Block-Jacobi CG: a large system (``NewtonSettings.block_jacobi`` unknowns, default 20000) of two
or more free shapes, while unshifted, is solved by the same CG preconditioned with the
factorisations of its per-shape diagonal blocks (:class:`~shellfit.geodesic._step.BlockJacobiSolver`)
instead of one factorisation of the coupled system: along a path the coupled factor holds about
``(K - 1)^2`` times one shape's fill, the blocks ``K - 1`` times. For the path energy the
preconditioned matrix is close to ``I`` plus the time-Laplacian coupling, whose few distinct
eigenvalues CG resolves in a few iterations (cactus K = 4, 47k unknowns: 5). Non-positive
curvature or slow CG switches to the coupled factorisation for the rest of the solve.
"""
from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

from ..linalg import NotPositiveDefiniteError
from ._step import (SYMBOLIC, armijo_backtracking, BlockJacobiSolver, ConvergenceError, NewtonSettings, SolverResult,
                    lagged_direction, lumped_mass, regularised_solver, rigid_system)
from .local import relax_concentrated
from .network import ShellNetwork
from .newton_cg import newton_cg

__all__ = ["NewtonSettings", "SolverResult", "ConvergenceError", "newton"]

log = logging.getLogger(__name__)

_REG_DECREASE = 10.0  # tau /= this after a full step (fewer failed factorisations than /100)


def newton(net: ShellNetwork, x0: torch.Tensor, settings: NewtonSettings | None = None,
           fixed_mask: torch.Tensor | None = None) -> SolverResult:
    """Minimise ``net``'s energy over its free shapes.

    Parameters
    ----------
    net : ShellNetwork
    x0 : (num_free, V, 3) float tensor
        Initial free shapes.
    settings : NewtonSettings
    fixed_mask : (num_free, V) or (V,) bool tensor, optional
        Vertices kept fixed (``constraint="fixed"``); defaults to the rigid pivot vertices.

    Returns
    -------
    SolverResult

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import ShellNetwork, newton
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> net = ShellNetwork(shell, torch.stack([verts, end]), 1, [(1, 0, 1.0), (2, 0, 1.0)])  # W[a, x] + W[b, x]
    >>> r = newton(net, verts[None])
    >>> r.converged, r.grad_norm < 1e-8
    (True, True)
    """
    s = settings or NewtonSettings()
    if s.linear_solver == "cg":
        return newton_cg(net, x0, s, fixed_mask=fixed_mask)
    if s.linear_solver != "direct":
        raise ValueError(f"linear_solver: expected 'direct' or 'cg', got {s.linear_solver!r}")
    if s.hessian not in ("exact", "auto", "clamp", "abs"):
        raise ValueError(f"hessian: expected 'exact', 'auto', 'clamp' or 'abs', got {s.hessian!r}")
    if s.damping not in ("gain", "legacy"):
        raise ValueError(f"damping: expected 'gain' or 'legacy', got {s.damping!r}")
    t0 = time.perf_counter()
    x = x0.detach().clone().to(torch.float64) if x0.dtype != torch.float64 else x0.detach().clone()
    shape = x.shape
    n = x.numel()
    energy, g = net.energy_grad(x)
    gflat = g.reshape(-1).cpu().numpy()
    free = None
    if s.constraint == "fixed":
        if fixed_mask is None:
            C, piv = rigid_system(x, lumped_mass(net, x))
            free = np.ones(n, dtype=bool)
            free[piv] = False
        else:
            fm = torch.as_tensor(fixed_mask, dtype=torch.bool).expand(shape[:2]).reshape(-1).cpu().numpy()
            free = ~np.repeat(fm, 3)
    elif s.constraint != "rigid":
        raise ValueError(f"constraint: expected 'rigid' or 'fixed', got {s.constraint!r}")

    def gnorm(gv):
        return float(np.linalg.norm(gv if free is None else gv[free]))

    gn = gnorm(gflat)
    history = [(energy, gn)]
    tau = 0.0
    it = 0
    skip = fails = 0
    tau_mem = 0.0
    H = None
    lagged, lag_ok = None, False  # last unshifted factorisation; whether the last step allows its reuse
    # per-shape (block-Jacobi) factorisations instead of the coupled one, until that fails once
    blocks_ok = (s.block_jacobi > 0 and free is None and s.hessian == "exact" and net.num_free >= 2
                 and n >= s.block_jacobi)
    symbolic = SYMBOLIC  # symbolic analyses shared by all solves (keyed by the exact pattern)
    bar = None
    if s.progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=s.max_iter, desc="newton", leave=False)
    frozen = None if free is None else torch.as_tensor(~free.reshape(shape)[..., 0], device=x.device)
    while gn > s.tol and it < s.max_iter:
        it += 1
        if s.relax_rounds > 0:
            gt = torch.as_tensor(gflat.reshape(shape), dtype=x.dtype, device=x.device)
            x, energy, gt, nloc = relax_concentrated(net, x, energy, gt, s, s.relax_rounds, frozen, solver=newton)
            if nloc:
                gflat = gt.reshape(-1).cpu().numpy()
                gn = gnorm(gflat)
                if gn <= s.tol:
                    break
        m = lumped_mass(net, x)
        C = piv = None
        if free is None:
            C, piv = rigid_system(x, m)
        if s.hessian == "exact":
            H = net.hessian(x)
            d = None
            if s.lagged and lagged is not None and tau == 0 and lag_ok:  # quadratic phase: reuse the last factorisation
                d, cg_it = lagged_direction(H, gflat, lagged, max(1e-12, min(1e-2, gn)))
                log.debug("newton it %d: lagged factorisation, %d CG iterations (%s)", it, cg_it,
                          "used" if d is not None else "refactorising")
            if d is None and blocks_ok and tau == 0:  # large multi-shape system: per-shape factorisations + CG
                try:
                    bj = BlockJacobiSolver(H, x, m, backend=s.backend, symbolic_cache=symbolic)
                    d, cg_it = lagged_direction(H, gflat, bj, max(1e-12, min(1e-2, gn)))
                except NotPositiveDefiniteError:
                    bj, d, cg_it = None, None, 0
                log.debug("newton it %d: block-Jacobi CG, %d iterations (%s)", it, cg_it,
                          "used" if d is not None else "coupled factorisation from now on")
                if d is None:
                    blocks_ok = False
                else:
                    lagged = bj
            if d is None:
                lagged, d, tau = regularised_solver(H, gflat, m, tau, s, C=C, pivots=piv, free=free,
                                                    symbolic_cache=symbolic,
                                                    restart=tau_mem / 10 if s.damping == "gain" else 0.0)
                if tau > 0:
                    tau_mem = tau
                    lagged = None  # only an unshifted factorisation preconditions later systems
        else:
            d = None
            if s.hessian == "auto" and skip == 0:  # the exact Hessian, if it is positive definite as it is
                _, d, _ = regularised_solver(net.hessian(x), gflat, m, 0.0, s, C=C, pivots=piv, free=free,
                                             symbolic_cache=symbolic, max_tries=1)
                if d is None:
                    fails += 1
                    skip = 2 ** fails
                else:
                    fails = 0
            elif skip > 0:
                skip -= 1
            if d is None:  # element-wise projected (positive semi-definite) Hessian
                Hp = net.hessian(x, "abs" if s.hessian == "abs" else "clamp")
                _, d, tau = regularised_solver(Hp, gflat, m, 0.0, s, C=C, pivots=piv, free=free,
                                               symbolic_cache=symbolic)
        slope = float(gflat @ d) if d is not None else 0.0
        if d is None:
            log.warning("newton: could not find a descent direction")
            break
        # Armijo backtracking; NaN/inf energies (inverted triangles) count as rejections
        dt = torch.as_tensor(d.reshape(shape), dtype=x.dtype, device=x.device)
        roundoff = abs(slope) <= 1e-12 * max(abs(energy), 1e-300)
        accepted = False
        if not roundoff:
            xn, en, step, accepted = armijo_backtracking(net, x, dt, energy, slope, s)
        if roundoff:
            # round-off regime: energy differences are below machine precision, so Armijo decides
            # by rounding (it accepts some short step by chance and the iteration creeps); take
            # the full Newton step if it reduces the gradient norm, else backtrack as usual
            xn = x + dt
            en, gnew = net.energy_grad(xn)
            gnew_flat = gnew.reshape(-1).cpu().numpy()
            if math.isfinite(en) and gnorm(gnew_flat) < gn:
                x, energy, gflat, gn = xn, en, gnew_flat, gnorm(gnew_flat)
                history.append((energy, gn))
                continue
            xn, en, step, accepted = armijo_backtracking(net, x, dt, energy, slope, s)
        if not accepted:
            log.warning("newton: line search failed at iteration %d (energy %.6g, |g| %.3g)", it, energy, gn)
            break
        x = xn
        energy_prev = energy
        energy, g = net.energy_grad(x)
        gflat = g.reshape(-1).cpu().numpy()
        gn_prev, gn = gn, gnorm(gflat)
        lag_ok = step == 1.0 and gn <= 0.5 * gn_prev
        history.append((energy, gn))
        if s.damping == "gain" and H is not None and s.hessian == "exact":
            # gain ratio of the step against the exact quadratic model (Levenberg-Marquardt control)
            pred = -(step * slope + 0.5 * step * step * float(d @ (H @ d)))
            rho = (energy_prev - energy) / pred if pred > 0 else 0.0
            if step == 1.0 and rho > 0.75:
                tau = 0.0 if tau <= s.reg_init else tau / _REG_DECREASE
            elif step < 1.0 or rho < 0.25:
                tau = max(4.0 * tau, s.reg_init) if tau > 0 or step < 1.0 else tau
        elif step == 1.0 and tau > 0:
            tau = 0.0 if tau <= s.reg_init else tau / _REG_DECREASE
        log.debug("newton it %d: E=%.12g |g|=%.3e step=%.3g tau=%.1e", it, energy, gn, step, tau)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(E=f"{energy:.6g}", g=f"{gn:.2e}")
    if bar is not None:
        bar.close()
    converged = gn <= s.tol
    res = SolverResult(x=x, energy=energy, grad_norm=gn, iterations=it, converged=converged,
                       seconds=time.perf_counter() - t0, history=history)
    if not converged and s.raise_on_failure:
        raise ConvergenceError(f"Newton did not converge: |grad| = {gn:.3e} > tol {s.tol:.1e} after {it} iterations")
    return res

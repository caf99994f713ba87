r"""Newton's method for a shell energy with point anchors: the per-frame mocap shape and the
elastic correction of an edit.

:func:`shell_anchor_solve` minimises

.. math:: E(s) = W_\text{order}(s, P) + \sum_l c_l \, \| X_l(s) - y_l \|^2, \qquad
          X_l(s) = \sum_k w_{lk} s_{v_{lk}}

over a full shape ``s (V, 3)``, with ``W_order(s, P) = W[s, P]`` (``order="frame"``: the unknown is
the stress-free reference, as in the thesis's per-frame mocap energy) or ``W[P, s]``
(``order="model"``: the model shape is the reference, the natural choice for editing), quadratic
point anchors on vertices or linear combinations of vertices (surface points: a triangle and
barycentric weights) and optionally fixed (eliminated) vertices -- the null-space form of the
KKT system of hard handle constraints ``s_h = y_h``. ``W`` is invariant to rigid motions of
``s``; the anchors or the fixed vertices fix them.

This is an energy minimisation with the exact sparse shell Hessian (``3V`` unknowns), not a
least-squares fit: the fits over model parameters (weights, rigid motions) run on the fitting
engine (:mod:`shellfit.fitting.shape_space.space`).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from shellfit.linalg import NotPositiveDefiniteError, SparseSPDSolver
from shellfit.mesh import vertex_areas

__all__ = ["AnchorSolveResult", "shell_anchor_solve", "anchor_energy", "anchor_weights", "NEWTON_SOLVER"]

NEWTON_SOLVER = "shape_space.shell_anchor_solve (Newton, exact sparse Hessian)"

log = logging.getLogger(__name__)

ROUNDOFF = 1e-14  # Newton decrement, relative to |E|, below which a step cannot change E measurably

_SYMBOLIC: dict = {}  # symbolic Cholesky analyses shared by all solves (keyed by the exact pattern)


@dataclass
class AnchorSolveResult:
    """Outcome of :func:`shell_anchor_solve`: ``x (V, 3)``, final energy, gradient norm (free
    dofs), iterations, whether it converged (the gradient tolerance met, or the round-off floor
    reached: ``roundoff``)."""

    x: torch.Tensor
    energy: float
    grad_norm: float
    iterations: int
    converged: bool
    roundoff: bool = False  # stopped because the Newton decrement fell below the energy's round-off



def _validate_order(order: str) -> str:
    if order not in ("frame", "model"):
        raise ValueError(f"order: expected 'frame' (W[s, P]) or 'model' (W[P, s]), got {order!r}")
    return order


def anchor_energy(shell, prior, x, idx, targets, coef, order: str = "frame", hessian: bool = False,
                  weights=None):
    """Energy, gradient ``(V, 3)`` and optionally the exact Hessian ``(3V, 3V)`` of
    ``W_order(x, prior) + sum_l coef_l |X_l(x) - targets_l|^2``, ``X_l(x) = sum_k w_lk x[idx_lk]``.

    An anchor is a vertex (``idx (L,)``, ``X_l = x[idx_l]``) or a linear combination of vertices
    (``idx (L, K)`` with ``weights (L, K)``, e.g. a surface point: a triangle and its barycentric
    coordinates). ``X_l`` is linear in ``x``, so the anchor term's Hessian ``2 B^T C B`` (``B (L, V)``
    the weights, ``C = diag(coef)``, times the 3x3 identity) is exact and constant.

    Parameters
    ----------
    shell : DiscreteShell
    prior : (V, 3) float64 tensor, the model shape ``P``
    x : (V, 3) float64 tensor
    idx : (L,) or (L, K) long tensor, anchored vertices (repeats allowed)
    targets : (L, 3) float64 tensor (rows with ``coef == 0`` are ignored, may be NaN)
    coef : (L,) float64 tensor, non-negative weights (0 masks a missing marker)
    order : {"frame", "model"}
    weights : (L, K) float64 tensor, optional, with ``idx (L, K)``: ``X_l = sum_k w_lk x[idx_lk]``
        (default: all ones, i.e. ``K = 1`` is the vertex anchor)
    """
    order = _validate_order(order)
    idx, weights = anchor_weights(idx, weights)
    if order == "frame":
        e, g = shell.energy_and_grad(x, prior, "ref")
    else:
        e, g = shell.energy_and_grad(prior, x, "deformed")
    r = torch.einsum("lk,lkd->ld", weights, x[idx]) - torch.nan_to_num(targets)  # (L, 3)
    cr = coef[:, None] * r
    e = float(e) + float((cr * r).sum())
    g = g.clone().index_add_(0, idx.reshape(-1), (2.0 * weights[:, :, None] * cr[:, None, :]).reshape(-1, 3))
    if not hessian:
        return e, g
    return e, g, (_shell_hessian(shell, prior, x, order) + _marker_hessian(idx, weights, coef, x.shape[0])).tocsr()


def _shell_hessian(shell, prior, x, order):
    return shell.hessian(x, prior, "rr") if order == "frame" else shell.hessian(prior, x, "dd")


def _marker_hessian(idx, weights, coef, nv: int):
    """The constant anchor Hessian ``2 B^T C B (x) I_3`` as a ``(3V, 3V)`` CSR matrix."""
    L, K = idx.shape
    B = sp.csr_matrix((weights.numpy().reshape(-1), (np.repeat(np.arange(L), K), idx.numpy().reshape(-1))),
                      shape=(L, nv))
    M = (B.T @ sp.diags(2.0 * coef.numpy()) @ B).tocoo()  # (V, V); duplicates are summed
    rows = (3 * M.row[:, None] + np.arange(3)[None]).reshape(-1)
    cols = (3 * M.col[:, None] + np.arange(3)[None]).reshape(-1)
    return sp.csr_matrix((np.repeat(M.data, 3), (rows, cols)), shape=(3 * nv, 3 * nv))


def anchor_weights(idx, weights=None):
    """Normalise anchors to ``idx (L, K)`` long and ``weights (L, K)`` float64 tensors.

    Parameters
    ----------
    idx : (L,) or (L, K) int array or tensor
    weights : (L, K) float array or tensor, optional (required shape ``idx``'s; default ones)

    Raises
    ------
    ValueError
        ``weights`` given with a different shape from ``idx``, or not finite.
    """
    idx = torch.as_tensor(idx, dtype=torch.long)
    if idx.ndim == 1:
        idx = idx[:, None]
    if idx.ndim != 2:
        raise ValueError(f"idx: expected (L,) or (L, K) vertex indices, got shape {tuple(idx.shape)}")
    if weights is None:
        return idx, torch.ones(idx.shape, dtype=torch.float64)
    weights = torch.as_tensor(weights, dtype=torch.float64)
    if weights.ndim == 1 and idx.shape[1] == 1:
        weights = weights[:, None]
    if tuple(weights.shape) != tuple(idx.shape):
        raise ValueError(f"weights: expected shape {tuple(idx.shape)} (that of idx), got {tuple(weights.shape)}")
    if not bool(torch.isfinite(weights).all()):
        raise ValueError("weights: must be finite")
    return idx, weights


def shell_anchor_solve(shell, prior, x0, idx=None, targets=None, coef=None, order: str = "frame",
                       fixed=None, tol: float = 1e-8, max_iter: int = 30, reg_init: float = 1e-8,
                       backend: str = "auto", weights=None, preconditioner: dict | None = None) -> AnchorSolveResult:
    """Minimise ``W_order(x, prior) + sum_l coef_l |X_l(x) - targets_l|^2`` by Newton's method
    (``X_l = x[idx_l]``, or ``sum_k w_lk x[idx_lk]`` with ``weights``, see :func:`anchor_energy`).

    The exact shell Hessian plus the (constant) anchor Hessian is factorised with a sparse
    Cholesky; when it is not positive definite on the free unknowns (away from the minimiser, or
    rigid motions not fixed by the anchors) it is regularised with ``tau`` times the lumped mass,
    ``tau`` raised tenfold until the factorisation succeeds and relaxed after full steps; Armijo
    backtracking (non-finite energies, i.e. inverted triangles, are rejected).

    Parameters
    ----------
    shell : DiscreteShell
    prior : (V, 3) float64 tensor
    x0 : (V, 3) float64 tensor, initial guess; the ``fixed`` vertices keep their ``x0`` values
    idx, targets, coef, weights : see :func:`anchor_energy` (optional: no anchors)
    order : {"frame", "model"}
    fixed : (V,) bool tensor, optional, vertices held at ``x0`` (hard constraints)
    tol : float, stop when the gradient norm over the free unknowns is below ``tol``, or when the
        Newton decrement ``-g.d / 2`` falls below the round-off of the energy
        (``ROUNDOFF * |E|``): a gradient tolerance under the round-off floor of ``E`` cannot be met,
        and the steps there do not change ``E`` (``roundoff=True`` in the result)
    max_iter : int
    preconditioner : dict, optional
        A store kept by the caller across solves of similar systems (consecutive mocap frames):
        each Newton system is first solved by conjugate gradients preconditioned with the last
        Cholesky factor kept there (inexact Newton, relative residual ``min(0.1, |g|)``, the
        forcing term of quadratic convergence); a fresh factorisation is made (and kept) when that
        fails to converge in 25 iterations or gives no descent direction, and, with
        ``store["refresh"] = True``, at the first iteration of every solve (one factorisation per
        solve, then preconditioned steps with a current factor).

    Returns
    -------
    AnchorSolveResult
    """
    nv = x0.shape[0]
    order = _validate_order(order)
    x = x0.detach().to(torch.float64).clone()
    if idx is None:
        idx = torch.zeros(0, dtype=torch.long)
        targets = torch.zeros(0, 3, dtype=torch.float64)
        coef = torch.zeros(0, dtype=torch.float64)
    idx, weights = anchor_weights(idx, weights)
    Hm = _marker_hessian(idx, weights, coef, nv)  # constant over the iterations
    if preconditioner is not None and preconditioner.get("refresh", False):
        preconditioner.pop("factor", None)  # the first iteration factorises the current system
    fi = None  # free unknowns (None: all)
    if fixed is not None:
        fi = np.flatnonzero(~np.repeat(torch.as_tensor(fixed, dtype=torch.bool).numpy(), 3))

    def free(v):
        return v if fi is None else v[fi]

    def energy_grad(y):
        return anchor_energy(shell, prior, y, idx, targets, coef, order, weights=weights)

    energy, g = energy_grad(x)
    gn = float(np.linalg.norm(free(g.reshape(-1).numpy())))
    tau, it, symbolic, roundoff = 0.0, 0, _SYMBOLIC, False
    n_free = 3 * nv if fi is None else fi.size
    while gn > tol and it < max_iter and n_free:
        it += 1
        H = (_shell_hessian(shell, prior, x, order) + Hm).tocsr()
        gf = free(g.reshape(-1).numpy())
        Hf = H if fi is None else H[fi][:, fi]
        d = None
        if preconditioner is not None and tau == 0:
            d = _preconditioned_step(Hf, gf, preconditioner, gn)
        if d is None:
            d, tau = _damped_newton_step(Hf, gf, tau, reg_init, lambda: free(np.repeat(
                vertex_areas(x, shell.faces).numpy(), 3)), backend, symbolic, preconditioner)
        if d is None:
            log.warning("shell_anchor_solve: no descent direction at iteration %d", it)
            break
        full = d if fi is None else np.zeros(3 * nv)
        if fi is not None:
            full[fi] = d
        slope = float(gf @ d)
        if -0.5 * slope <= ROUNDOFF * abs(energy):
            roundoff = True
            log.debug("shell_anchor_solve: round-off floor at iteration %d (|g| %.3g, decrement %.3g)", it, gn,
                      -0.5 * slope)
            break
        step = _line_search(energy_grad, x, torch.as_tensor(full.reshape(nv, 3)), energy, slope, gn, free)
        if step is None:
            log.debug("shell_anchor_solve: line search failed at iteration %d (|g| %.3g)", it, gn)
            break
        a, x, energy, g = step
        gn = float(np.linalg.norm(free(g.reshape(-1).numpy())))
        if a == 1.0 and tau > 0:
            tau = 0.0 if tau <= reg_init else tau / 100
    return AnchorSolveResult(x=x, energy=energy, grad_norm=gn, iterations=it, converged=gn <= tol or roundoff,
                             roundoff=roundoff)


def _preconditioned_step(Hf, gf, store: dict, gn: float):
    """Inexact Newton direction by CG preconditioned with ``store["factor"]`` (None if it fails)."""
    from scipy.sparse.linalg import LinearOperator, cg

    fac = store.get("factor")
    if fac is None or fac.n != gf.shape[0]:
        return None
    M = LinearOperator(Hf.shape, matvec=fac.solve, dtype=np.float64)
    d, info = cg(Hf, -gf, rtol=min(0.1, gn), maxiter=25, M=M)
    if info != 0 or not np.all(np.isfinite(d)) or float(gf @ d) >= 0:
        return None
    store["cg_steps"] = store.get("cg_steps", 0) + 1
    return d


def _damped_newton_step(Hf, gf, tau, reg_init, mass_fn, backend, symbolic, store=None):
    """Newton direction of ``Hf d = -gf``, with ``Hf + tau scale M`` (lumped mass ``M``, ``tau``
    raised 10x from ``reg_init``) until the factorisation succeeds and ``d`` is a descent direction.
    Returns ``(d or None, tau)``."""
    scale_mass = None
    for _ in range(40):
        if tau == 0:
            A = Hf
        else:
            if scale_mass is None:
                mass = mass_fn()
                scale_mass = float(np.abs(Hf.diagonal()).mean() / mass.mean()) * mass
            A = (Hf + sp.diags(tau * scale_mass)).tocsr()
        try:
            fac = SparseSPDSolver(A, backend=backend, symbolic_cache=symbolic)
            d = fac.solve(-gf)
            if np.all(np.isfinite(d)) and float(gf @ d) < 0:
                if store is not None and tau == 0:
                    store["factor"] = fac
                    store["factorisations"] = store.get("factorisations", 0) + 1
                return d, tau
        except NotPositiveDefiniteError:
            pass
        tau = reg_init if tau == 0 else 10 * tau
    return None, tau


def _line_search(energy_grad, x, dt, energy, slope, gn, free):
    """Armijo backtracking from the full step; in the round-off regime a full step that lowers the
    gradient norm is accepted. Returns ``(step, x, energy, grad)`` or None."""
    step = 1.0
    for _ in range(40):
        xn = x + step * dt
        en, gnew = energy_grad(xn)
        if math.isfinite(en) and en <= energy + 1e-4 * step * slope:
            return step, xn, en, gnew
        step *= 0.5
    xn = x + dt
    en, gnew = energy_grad(xn)
    if math.isfinite(en) and float(np.linalg.norm(free(gnew.reshape(-1).numpy()))) < gn:
        return 1.0, xn, en, gnew
    return None

r"""Levenberg-Marquardt on a :class:`~shellfit.fitting.engine.problem.Problem` (the one damping policy).

Each iteration linearises the problem (IRLS weights of the robust losses, Gauss-Newton matrix
``H = J^T W J`` and half-gradient ``g = J^T W r``), solves the damped system

.. math:: (H + \lambda \operatorname{diag}(H))\, \delta = -g

through the Schur complement of the shared block (:func:`~shellfit.fitting.engine.linear.solve_block_arrow`),
applies the step (retractions, box projections; unknowns at a bound whose gradient pushes out
of the box are held for the step, the active set of a projected Newton method) and compares the actual decrease of the objective
``F`` with the decrease predicted by the quadratic model, the gain ratio

.. math:: \varrho = \frac{(F(x) - F(x + \delta)) / 2}{-(g^\top \delta + \tfrac12 \delta^\top H \delta)} .

The damping follows Nielsen's rule (Nielsen 1999; Madsen, Nielsen & Tingleff 2004, "Methods for
non-linear least squares problems", Alg. 3.16): a step with ``rho > 0`` is accepted and
``lambda *= max(1/3, 1 - (2 rho - 1)^3)``, ``nu = 2``; otherwise ``lambda *= nu``, ``nu *= 2``.
When the frames are independent (no free shared block, no temporal pair residual) every frame
has its own ``lambda`` and its own acceptance, batched. Hard linear equality constraints on an
all-shared problem are met exactly at every step (KKT system, :func:`~shellfit.fitting.engine.linear.solve_kkt`).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import torch

from shellfit.fitting.engine.linear import NotPositiveDefinite, solve_block_arrow, solve_kkt
from shellfit.fitting.engine.problem import Linearization, Problem

__all__ = ["LMConfig", "LMResult", "solve_least_squares", "SOLVER_NAME"]

log = logging.getLogger(__name__)

SOLVER_NAME = "engine.levenberg_marquardt"


@dataclass(frozen=True)
class LMConfig:
    """Settings of :func:`solve_least_squares`.

    Attributes
    ----------
    iterations : int
        Maximum number of linearisations (>= 0).
    lam : float
        Initial damping (relative to ``diag(H)``), > 0.
    gtol : float
        Stop when the largest entry of the gradient is below it.
    ftol : float
        Stop when an accepted step lowers ``F`` by less than ``ftol * F``.
    min_diag : float
        Floor of the damping diagonal, relative to its largest entry.
    """

    iterations: int = 50
    lam: float = 1e-3
    gtol: float = 1e-10
    ftol: float = 1e-12
    min_diag: float = 1e-9

    def __post_init__(self):
        if int(self.iterations) < 0:
            raise ValueError(f"iterations: expected >= 0, got {self.iterations}")
        if not self.lam > 0:
            raise ValueError(f"lam: expected > 0, got {self.lam}")


@dataclass
class LMResult:
    """Outcome of :func:`solve_least_squares`.

    Attributes
    ----------
    values : dict str -> tensor
        Final block values.
    cost : float
        Final objective ``F``.
    terms : dict str -> float
        Final value of every residual block.
    iterations, evaluations : int
        Linearisations and objective evaluations.
    converged : bool
    history : list of float
        ``F`` after every iteration.
    solver : str
    """

    values: dict
    cost: float
    terms: dict
    iterations: int = 0
    evaluations: int = 0
    converged: bool = False
    history: list = field(default_factory=list)
    solver: str = SOLVER_NAME
    seconds: float = 0.0


def _damped(lin: Linearization, lam: torch.Tensor, min_diag: float):
    """Copies of the diagonal blocks with ``lam * diag`` added (``lam``: (T,) or (1,))."""
    Hff = Hss = None
    if lin.Hff is not None:
        d = torch.diagonal(lin.Hff, dim1=1, dim2=2)
        d = torch.maximum(d, min_diag * d.amax(-1, keepdim=True).clamp_min(1e-300))
        Hff = lin.Hff + torch.diag_embed(lam[:, None] * d)
    if lin.Hss is not None:
        d = torch.diagonal(lin.Hss)
        d = torch.maximum(d, min_diag * d.max().clamp_min(1e-300))
        Hss = lin.Hss + torch.diag(lam[0] * d)
    return Hff, Hss


def _hold(lin: Linearization, mf, ms) -> Linearization:
    """The system with the unknowns of masks ``mf (T, nf)`` / ``ms (ns,)`` held (zero step): their
    rows and columns removed (identity on the diagonal, zero gradient)."""
    if (mf is None or not bool(mf.any())) and (ms is None or not bool(ms.any())):
        return lin
    kf = None if mf is None else (~mf).to(lin.gf.dtype)
    ks = None if ms is None else (~ms).to(lin.gs.dtype)
    Hff = Hoff = Hfs = Hss = gf = gs = None
    if lin.Hff is not None:
        Hff = lin.Hff * kf[:, :, None] * kf[:, None, :] + torch.diag_embed(1.0 - kf)
        gf = lin.gf * kf
        if lin.Hoff is not None:
            Hoff = lin.Hoff * kf[1:, :, None] * kf[:-1, None, :]
    if lin.Hss is not None:
        Hss = lin.Hss * ks[:, None] * ks[None, :] + torch.diag(1.0 - ks)
        gs = lin.gs * ks
    if lin.Hfs is not None:
        Hfs = lin.Hfs * kf[:, :, None] * ks[None, None, :]
    return Linearization(lin.cost, lin.terms, Hff, Hoff, Hfs, Hss, gf, gs)


def _constrained_step(problem: Problem, values: dict, fs, Hss, gs, constraints, held):
    """Step ``x`` of the damped quadratic model under ``C (x_now + x) = d`` and the box: a primal
    active-set method (Nocedal & Wright, Alg. 16.3) on the bounds, started from the unknowns held at
    a bound (``held``). A free unknown the step would carry across its bound is pinned there and
    the step solved again; once the step is feasible, a pinned unknown whose multiplier says the
    model decreases into the box is released. Pinned unknowns are set exactly."""
    C, d = constraints
    xs_now = torch.cat([values[k].reshape(-1) for k in fs])
    lo, hi = problem.flat_bounds(values, fs)
    ns, nc = xs_now.shape[0], C.shape[0]
    pinned = torch.zeros(ns, dtype=torch.bool) if held is None else held.clone()
    target = torch.zeros_like(xs_now)                   # step of the pinned unknowns
    eye = torch.eye(ns, dtype=C.dtype)
    xs = None
    for _ in range(2 * ns + 2):
        Ca, ra = torch.cat([C, eye[pinned]]), torch.cat([d - C @ xs_now, target[pinned]])
        try:
            step, nu = solve_kkt(Hss, -gs, Ca, ra)
        except ValueError:                                # pinned rows dependent on C: keep the last step
            break
        xs = torch.where(pinned, target, step)
        new = xs_now + xs
        below, above = (~pinned) & (new < lo), (~pinned) & (new > hi)
        if bool((below | above).any()):
            target = torch.where(below, lo - xs_now, torch.where(above, hi - xs_now, target))
            pinned = pinned | below | above
            continue
        mult = torch.zeros(ns, dtype=C.dtype)
        mult[pinned] = nu[nc:]                              # H x + C^T nu + e_i mult_i = -g
        at_lo = pinned & (new <= lo)
        wrong = torch.where(at_lo, mult, -mult)             # > 0: the model decreases into the box
        wrong = torch.where(pinned, wrong, torch.zeros_like(wrong))
        j = int(torch.argmax(wrong))
        if float(wrong[j]) <= 1e-12 * (1.0 + float(gs.abs().max())):
            break
        pinned[j] = False
    if xs is None:
        raise NotPositiveDefinite("constrained step: no solvable KKT system")
    return xs


def _quad(lin: Linearization, xf, xs):
    """``g^T x + x^T H x / 2`` (per frame when there is no shared block)."""
    out = 0.0
    if xf is not None:
        Hx = (lin.Hff @ xf[..., None])[..., 0]
        if lin.Hoff is not None:
            Hx[1:] += (lin.Hoff @ xf[:-1, :, None])[..., 0]
            Hx[:-1] += (lin.Hoff.transpose(1, 2) @ xf[1:, :, None])[..., 0]
        out = (lin.gf * xf).sum(-1) + 0.5 * (xf * Hx).sum(-1)
        if xs is not None:
            out = out.sum() + (xf[..., None] * lin.Hfs * xs).sum()
    if xs is not None:
        out = out + lin.gs @ xs + 0.5 * xs @ (lin.Hss @ xs)
    return out


def _gmax(lin: Linearization) -> float:
    return max(float(lin.gf.abs().max()) if lin.gf is not None else 0.0,
               float(lin.gs.abs().max()) if lin.gs is not None else 0.0)


def solve_least_squares(problem: Problem, free=None, config: LMConfig = LMConfig(), constraints=None,
                        callback=None) -> LMResult:
    """Minimise the problem's objective over the ``free`` blocks by Levenberg-Marquardt.

    Parameters
    ----------
    problem : Problem
    free : sequence of str or None
        Blocks to optimise (None: all); the others stay fixed.
    config : LMConfig
    constraints : (C (c, ns) tensor, d (c,) tensor) or None
        Hard linear equality constraints ``C x = d`` on the concatenated free shared blocks
        (problems without free per-frame blocks); the start need not satisfy them.
    callback : callable(iteration, cost float, values dict) or None

    Returns
    -------
    LMResult
        ``values`` are also written into ``problem.blocks[k].value``.
    """
    t0 = time.perf_counter()
    ff, fs = problem.split(free)
    if constraints is not None and ff:
        raise ValueError("constraints: only for problems without free per-frame blocks")
    sep = problem.separable(free) and problem.num_frames > 0 and bool(ff)
    values = problem.values()
    lin = problem.linearize(values, free, per_frame=sep)
    cost = lin.cost
    B = problem.num_frames if sep else 1
    dt = cost.dtype
    lam = torch.full((B,), float(config.lam), dtype=dt)
    nu = torch.full((B,), 2.0, dtype=dt)
    res = LMResult(values, float(cost.sum()), lin.terms, solver=SOLVER_NAME)
    evals, converged, it = 1, False, 0
    for it in range(int(config.iterations)):
        if _gmax(lin) < config.gtol:
            converged = True
            break
        held = problem.active_bounds(values, free, lin.gf, lin.gs)
        sys_ = lin if constraints is not None else _hold(lin, *held)   # constrained: held by pinning
        Hff, Hss = _damped(sys_, lam, config.min_diag)
        try:
            if constraints is not None:
                xs, xf = _constrained_step(problem, values, fs, Hss, lin.gs, constraints, held[1]), None
            else:
                xf, xs = solve_block_arrow(Hff, None if sys_.gf is None else -sys_.gf, sys_.Hfs, Hss,
                                           None if sys_.gs is None else -sys_.gs, sys_.Hoff)
        except NotPositiveDefinite:
            lam, nu = lam * nu, nu * 2
            continue
        new = problem.step(values, free, xf, xs)
        xf_eff, xs_eff = problem.flat_delta(values, new, free, xf, xs)
        pred = -_quad(lin, xf_eff, xs_eff)
        new_cost, _ = problem.cost(new, per_frame=sep)
        evals += 1
        actual = 0.5 * (cost - new_cost)
        rho = actual / torch.as_tensor(pred, dtype=dt).clamp_min(1e-300)
        ok = (actual > 0) & torch.isfinite(new_cost)
        if constraints is not None and it == 0:         # a first step that restores feasibility is taken
            C, d = constraints
            xs_now = torch.cat([values[k].reshape(-1) for k in fs])
            ok = ok | ((C @ xs_now - d).abs().max() > 1e-12 * (1.0 + d.abs().max()))
        ok = ok.reshape(-1).expand(B) if ok.numel() == 1 else ok
        rho = rho.reshape(-1).expand(B) if rho.numel() == 1 else rho
        if not bool(ok.any()):
            lam, nu = lam * nu, nu * 2
            res.history.append(float(cost.sum()))
            if float(lam.min()) > 1e16:
                converged = True
                break
            continue
        r = rho.clamp(max=1.0)
        lam = torch.where(ok, lam * torch.clamp(1 - (2 * r - 1) ** 3, min=1.0 / 3.0), lam * nu)
        nu = torch.where(ok, torch.full_like(nu, 2.0), nu * 2)
        if sep and not bool(ok.all()):
            new = {k: (torch.where(ok.reshape(-1, *[1] * (v.dim() - 1)), v, values[k])
                       if problem.blocks[k].per_frame else v) for k, v in new.items()}
        small = float(torch.where(ok, actual, torch.zeros_like(actual)).sum()) <= config.ftol * float(cost.sum())
        values = new
        if it + 1 == int(config.iterations):      # last iteration: the objective only, no Jacobian
            cost, terms = problem.cost(values, per_frame=sep)
            lin = Linearization(cost, terms)
        else:
            lin = problem.linearize(values, free, per_frame=sep)
            cost = lin.cost
        res.history.append(float(cost.sum()))
        if callback is not None:
            callback(it, float(cost.sum()), values)
        if small:
            converged = True
            break
    for k, v in values.items():
        problem.blocks[k].value = v
    res.values, res.cost, res.terms = values, float(cost.sum()), lin.terms
    res.iterations, res.evaluations, res.converged = it + 1 if config.iterations else 0, evals, converged
    res.seconds = time.perf_counter() - t0
    return res

"""Elastic average and geodesic (Fréchet) mean in shell space.

* Elastic average (Rumpf & Wirth 2009; Zhang et al. ICCV 2015):
  ``argmin_s sum_i a_i W[s_i, s]`` -- the inputs are the references, the average is deformed.
* Geodesic mean by the "geodesic spider" (Heeren et al. 2018):
  ``argmin_{m, paths} sum_i a_i K sum_k W[p_{i,k-1}, p_{i,k}]`` with ``p_{i,0} = m`` and
  ``p_{i,K} = s_i``: the mean and the inner shapes of all ``K``-step paths to the inputs are
  optimised together, alternating between the paths (one geodesic per input, independent) and the
  mean (``argmin_m sum_i a_i K W[m, p_{i,1}]``), optionally finished by a joint Newton solve.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..shell import DiscreteShell
from ._blocks import path_blocks
from ._step import NewtonSettings, SolveRecord, SolverResult, descent_direction, lumped_mass, rigid_system, validate_weights
from .network import ShellNetwork
from .newton import newton
from .paths import geodesic, path_energy, path_network, refine_path, resample_path
from .spider import spider_network, spider_newton

__all__ = ["elastic_average", "geodesic_mean", "MeanResult", "spider_network", "validate_weights"]

log = logging.getLogger(__name__)


def _validate_shapes(shell: DiscreteShell, shapes: torch.Tensor, name: str = "shapes"):
    if shapes.dim() != 3 or shapes.shape[1:] != (shell.num_verts, 3):
        raise ValueError(f"{name}: expected shape (N, {shell.num_verts}, 3), got {tuple(shapes.shape)}")
    if shapes.shape[0] < 1:
        raise ValueError(f"{name}: expected at least one shape")
    if not torch.isfinite(shapes).all():
        raise ValueError(f"{name}: contains NaN or Inf")


def elastic_average(shell: DiscreteShell, shapes: torch.Tensor, weights=None, init: torch.Tensor | None = None,
                    settings: NewtonSettings | None = None) -> SolverResult:
    """Elastic average ``argmin_s sum_i a_i W[s_i, s]``.

    Parameters
    ----------
    shell : DiscreteShell
    shapes : (N, V, 3) float tensor
    weights : (N,) non-negative, optional (default equal weights; not normalised)
    init : (V, 3) tensor, optional (default the weighted vertex average)
    settings : NewtonSettings

    Returns
    -------
    SolverResult with ``x (V, 3)`` and ``energy = sum_i a_i W[s_i, x]``.

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import elastic_average
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> r = elastic_average(shell, torch.stack([verts, end]))
    >>> r.converged, tuple(r.x.shape)
    (True, (42, 3))
    >>> h = float(r.x[:, 2].max() - r.x[:, 2].min())  # between the two heights
    >>> bool(float(verts[:, 2].max() - verts[:, 2].min()) < h < float(end[:, 2].max() - end[:, 2].min()))
    True
    """
    _validate_shapes(shell, shapes)
    shapes = shapes.to(torch.float64)
    w = validate_weights(weights, shapes.shape[0])
    if init is None:
        init = (w[:, None, None].to(shapes) * shapes).sum(0) / w.sum()
    edges = [(1 + i, 0, float(w[i])) for i in range(shapes.shape[0]) if w[i] > 0]
    net = ShellNetwork(shell, shapes, 1, edges)
    res = newton(net, init[None].to(torch.float64), settings)
    res.x = res.x[0]
    return res


def _reverse_average(shell, targets, w, init, settings):
    """``argmin_m sum_i w_i W[m, t_i]`` (the mean update of the spider)."""
    edges = [(0, 1 + i, float(w[i])) for i in range(targets.shape[0]) if w[i] > 0]
    net = ShellNetwork(shell, targets, 1, edges)
    res = newton(net, init[None], settings)
    res.x = res.x[0]
    return res


@dataclass(kw_only=True)
class MeanResult(SolveRecord):
    """Geodesic mean ``mean (V, 3)`` and the paths ``(N, K + 1, V, 3)`` from it to the inputs."""

    mean: torch.Tensor
    paths: torch.Tensor


def _pack(mean, paths):
    return torch.cat([mean[None], paths[:, 1:-1].reshape(-1, *mean.shape)])


def _mean_step(shell, firsts, w, mean, K, backend):
    """Newton direction of the reduced spider energy ``F(m) = sum_i w_i E_K(m, s_i)`` at ``m``.

    With the paths fixed, ``grad F = K sum_i w_i d1 W[m, p_i1]`` (envelope theorem); its Hessian
    is approximated by that of ``sum_i w_i W[m, p_i1]``, which is exact in a flat space, where
    ``E_K(m, s) = |s - m|^2`` -- so the step is ``K`` times the Newton step of the plain
    alternating update and the sweeps converge fast instead of at the rate ``1 - 1/K``.
    """
    net = ShellNetwork(shell, firsts, 1, [(0, 1 + i, float(w[i])) for i in range(firsts.shape[0]) if w[i] > 0])
    _, g = net.energy_grad(mean[None])
    m = lumped_mass(net, mean[None])
    C, piv = rigid_system(mean[None], m)
    d, _ = descent_direction(net.hessian(mean[None]), g.reshape(-1).cpu().numpy(), m, 0.0,
                             NewtonSettings(backend=backend), C=C, pivots=piv)
    if d is None:
        return torch.zeros_like(mean)
    return torch.as_tensor(d.reshape(mean.shape), dtype=mean.dtype, device=mean.device)


def geodesic_mean(shell: DiscreteShell, shapes: torch.Tensor, steps: int, weights=None,
                  settings: NewtonSettings | None = None, max_outer: int = 60, joint: bool | str = "auto",
                  init: torch.Tensor | None = None, executor=None, method: str = "newton",
                  workers: int = 1) -> MeanResult:
    """Geodesic (Fréchet) mean by the geodesic spider.

    ``method="newton"`` (default): coarse to fine in ``K`` (``K -> K/2 -> ...`` while even), the
    coarsest level started from individually solved paths (independent geodesics from the
    elastic average, optionally in parallel), every level solved by the joint Newton method of
    :func:`shellfit.geodesic.spider.spider_newton` (block elimination, at most one factorisation
    per path and iteration, lagged for the paths that converge anyway), the finer level started from the coarse paths refined by 2-step
    geodesic midpoints (:func:`~shellfit.geodesic.paths.refine_path`, each midpoint solve started
    from the rotation-aware blend of its neighbours); the refined paths whose gradient stands out
    (at least 10 times the others' median: a path to a tangled input) are first settled as
    independent ``K``-step geodesics between their ends (cheap single-path solves, see
    :func:`_settle_paths`) before the joint step.

    ``method="alternating"``: each sweep solves the ``N`` paths from the current mean (independent geodesics, warm started,
    optionally in parallel) and then moves the mean by a Newton step of the reduced energy
    ``F(m) = sum_i a_i E_K(m, s_i)`` (see :func:`_mean_step`), halved while the spider energy does
    not decrease.

    Parameters
    ----------
    shell : DiscreteShell
    shapes : (N, V, 3) float tensor
    steps : int
        ``K``, steps of every path from the mean to an input.
    weights : (N,), optional
    settings : NewtonSettings
        ``tol`` is applied to the gradient of the full spider energy.
    max_outer : int
        Cap on sweeps (alternating) or on the joint Newton iterations of each level (newton).
    joint : bool or "auto"
        Finish with a joint Newton solve over the mean and all inner shapes (quadratic
        convergence; vertex-pinning gauge). "auto": only when the joint system has at most
        60 000 unknowns.
    init : (V, 3), optional
        Initial mean (default: the elastic average of the inputs).
    executor : concurrent.futures.Executor, optional
        Runs the independent path solves in parallel (results identical to serial).
    method : {"newton", "alternating"}
        Joint Newton by block elimination (default), or the alternating sweeps (``max_outer``,
        ``joint`` apply to these).
    workers : int
        Processes holding the path factorisations of the joint Newton solve (``method="newton"``;
        :class:`~shellfit.geodesic._blocks.ProcessPathBlocks`); 1 keeps them in this process.
        The iterates are the same.

    Returns
    -------
    MeanResult
        The mean, the paths ``(N, K + 1, V, 3)`` from it to the inputs, the energy and the iteration record.

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import geodesic_mean
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> m = geodesic_mean(shell, torch.stack([verts, end]), steps=2)
    >>> m.converged, tuple(m.paths.shape)
    (True, (2, 3, 42, 3))
    """
    _validate_shapes(shell, shapes)
    t0 = time.perf_counter()
    s = settings or NewtonSettings()
    shapes = shapes.to(torch.float64)
    N, K = shapes.shape[0], steps
    w = validate_weights(weights, N)
    if K < 1:
        raise ValueError(f"steps: expected K >= 1, got {K}")
    if init is None:  # a starting point only: the Newton spider needs no tight elastic average
        st0 = replace(s, tol=max(s.tol, 1e-4)) if method == "newton" and K > 1 else s
        mean = elastic_average(shell, shapes, w, settings=st0).x
    else:
        mean = init.to(torch.float64)
    if K == 1:
        r = _reverse_average(shell, shapes, w, mean, s)
        paths = torch.stack([torch.stack([r.x, shapes[i]]) for i in range(N)])
        return MeanResult(mean=r.x, paths=paths, energy=r.energy, iterations=r.iterations, grad_norm=r.grad_norm,
                          converged=r.converged, seconds=time.perf_counter() - t0, history=r.history)
    if method == "newton":
        if workers is None or int(workers) < 1:
            raise ValueError(f"workers: expected a positive number of processes, got {workers}")
        return _newton_mean(shell, shapes, K, w, s, mean, executor, t0, max_outer, int(workers))
    if method != "alternating":
        raise ValueError(f"method: expected 'newton' or 'alternating', got {method!r}")
    net = spider_network(shell, shapes, K, w)
    if joint == "auto":
        joint = net.num_dofs <= 60000
    sub = replace(s, tol=s.tol * 0.1, raise_on_failure=False, progress=False)

    def solve_paths(m, previous, tol):
        # first sweep: coarse-to-fine initialisation; later sweeps: warm start from the last paths.
        # Inexact inner solves: paths are solved to a tolerance tied to the current spider gradient.
        inits = ["multilevel"] * N if previous is None else [torch.cat([m[None], previous[i, 1:]]) for i in range(N)]
        st = replace(sub, tol=tol)
        jobs = [(shell, m, shapes[i], K, inits[i], st) for i in range(N)]
        geos = [geodesic(*j) for j in jobs] if executor is None else list(executor.map(_geodesic_job, jobs))
        return torch.stack([g.path for g in geos])

    paths = solve_paths(mean, None, max(sub.tol, 1e-4))
    energy, g = net.energy_grad(_pack(mean, paths))
    gn = float(g.norm())
    history = [(energy, gn)]
    it = 0
    while gn > s.tol and it < max_outer:
        it += 1
        d = _mean_step(shell, paths[:, 1], w, mean, K, s.backend)
        step = float(K)
        for _ in range(12):
            cand = mean + step * d
            cpaths = solve_paths(cand, paths, max(sub.tol, min(1e-4, 1e-2 * gn)))
            ce, cg = net.energy_grad(_pack(cand, cpaths))
            if ce <= energy:
                break
            step *= 0.5
        mean, paths, energy, gn = cand, cpaths, ce, float(cg.norm())
        history.append((energy, gn))
        log.info("spider sweep %d: E=%.12g |grad|=%.3e step=%.3g", it, energy, gn, step)
        if joint and len(history) >= 3 and history[-2][0] - energy < 1e-6 * abs(energy):
            break
    if gn > s.tol and joint:
        res = newton(net, _pack(mean, paths), replace(s, constraint="fixed"))
        mean = res.x[0]
        inner = res.x[1:].reshape(N, K - 1, *mean.shape)
        paths = torch.cat([mean.expand(N, 1, *mean.shape), inner, shapes[:, None]], 1)
        energy, gn = res.energy, res.grad_norm
        history += res.history
        it += res.iterations
    return MeanResult(mean=mean, paths=paths, energy=energy, iterations=it, grad_norm=gn, converged=gn <= s.tol,
                      seconds=time.perf_counter() - t0, history=history)


def _initial_paths(shell, mean, shapes, K, settings, executor):
    """Independent geodesics ``(N, K + 1, V, 3)`` from ``mean`` (coarse-to-fine initialised)."""
    jobs = [(shell, mean, shapes[i], K, "multilevel", settings) for i in range(shapes.shape[0])]
    geos = [geodesic(*j) for j in jobs] if executor is None else list(executor.map(_geodesic_job, jobs))
    return torch.stack([g.path for g in geos])


def _newton_mean(shell, shapes, K, w, s, mean, executor, t0, max_iter, workers=1):
    with path_blocks(shell, shapes, w, workers) as blocks:
        return _newton_levels(shell, shapes, K, w, s, mean, executor, t0, max_iter, blocks)


def _newton_levels(shell, shapes, K, w, s, mean, executor, t0, max_iter, blocks):
    levels = [K]
    while levels[-1] % 2 == 0 and levels[-1] > 2:
        levels.append(levels[-1] // 2)
    levels = levels[::-1]  # coarse to fine
    coarse_tol = max(s.tol, 1e-4)
    sub = replace(s, raise_on_failure=False, progress=False)
    paths = _initial_paths(shell, mean, shapes, levels[0], replace(sub, tol=coarse_tol), executor)
    history, iters = [], 0
    for lev, k in enumerate(levels):
        if lev > 0:  # insert 2-step geodesic midpoints (a few small independent solves per path)
            mid = replace(sub, tol=coarse_tol)
            fine = torch.stack([refine_path(shell, p, mid, executor) if k == 2 * (p.shape[0] - 1)
                                else resample_path(p, k) for p in paths])
            paths = _settle_paths(shell, fine, k, mid, executor)
        st = replace(sub, tol=s.tol if k == K else coarse_tol)
        r = spider_newton(shell, shapes, w, k, paths[0, 0], paths[:, 1:-1], st,
                          max_iter=max_iter, blocks=blocks)
        mean = r.mean
        paths = torch.cat([mean.expand(shapes.shape[0], 1, *mean.shape), r.inner, shapes[:, None]], 1)
        history += r.history
        iters += r.iterations
        log.info("spider level K=%d: %d Newton iterations, E=%.12g |grad|=%.3e", k, r.iterations, r.energy, r.grad_norm)
    zero = [i for i in range(shapes.shape[0]) if w[i] == 0]
    if zero:  # paths that do not enter the energy: geodesics from the final mean
        paths[zero] = _initial_paths(shell, mean, shapes[zero], K, replace(sub, tol=s.tol * 0.1), executor)
    return MeanResult(mean=mean, paths=paths, energy=r.energy, iterations=iters, grad_norm=r.grad_norm,
                      converged=r.grad_norm <= s.tol, seconds=time.perf_counter() - t0, history=history)


_SETTLE_OUTLIER = 10.0  # settle a refined path whose gradient is this many times the others' median


def _settle_selection(grad_norms, outlier: float | None = None):
    """Indices of the refined paths to settle: those with a non-zero gradient norm at least
    ``outlier`` (default ``_SETTLE_OUTLIER``) times the median of the other paths' (every path
    with a non-zero gradient when there is no other path)."""
    outlier = _SETTLE_OUTLIER if outlier is None else float(outlier)
    g = [float(a) for a in grad_norms]
    if len(g) < 2:
        return [i for i in range(len(g)) if g[i] > 0]
    return [i for i in range(len(g)) if g[i] > 0 and g[i] >= outlier * float(np.median(g[:i] + g[i + 1:]))]


def _settle_paths(shell, fine, K, settings, executor, outlier: float | None = None):
    """Solve the refined paths ``(N, K + 1, V, 3)`` that stand out (:func:`_settle_selection`:
    gradient norm at least ``outlier`` times the median of the others') as independent
    ``K``-step geodesics between their fixed ends, warm started from the refinement
    (independent, ``executor.map`` when given).

    A refined midpoint far from the finer geodesic (e.g. where an input has folded-over
    triangles to unfold: the cactus path to its tangled input, whose refined gradient is ~800
    times the others') would otherwise hold back every step of the joint solve, in which each
    iteration factorises all ``N`` paths; alone it takes many cheap single-path Newton
    iterations. The paths that are already close to geodesics (gradient norms within a few
    times of each other: all nine FAUST paths, the other nine cactus paths) go to the joint
    solve as they are: settling them would cost one factorisation each for a change the joint
    step makes anyway. A settled path replaces the refined one when its energy is lower."""
    grads = []
    for p in fine:
        _, g = path_network(shell, p[0], p[-1], K).energy_grad(p[1:-1])
        grads.append(float(g.norm()))
    todo = _settle_selection(grads, outlier)
    log.info("spider level K=%d: settling paths %s (gradient norms %s)", K, todo, [f"{a:.2e}" for a in grads])
    jobs = [(shell, fine[i][0], fine[i][-1], K, fine[i], settings) for i in todo]
    geos = [geodesic(*j) for j in jobs] if executor is None else list(executor.map(_geodesic_job, jobs))
    out = fine.clone()
    for i, g in zip(todo, geos):
        e0 = float(path_energy(shell, fine[i]))
        log.info("spider level K=%d: path %d settled in %d iterations: E %.6g -> %.6g, converged %s", K, i,
                 g.iterations, e0, g.energy, g.converged)
        if g.energy < e0:
            out[i] = g.path
    return out


def _geodesic_job(args):
    return geodesic(*args)

"""Time-discrete geodesics and the discrete logarithm in shell space.

A discrete geodesic of ``K`` steps between shells ``S_A`` and ``S_B`` minimises the discrete
path energy (Rumpf & Wirth 2015; Heeren et al. 2012)

.. math:: E_K[s_0, \\dots, s_K] = K \\sum_{k=1}^{K} W[s_{k-1}, s_k], \\qquad s_0 = S_A,\\ s_K = S_B,

over the ``K - 1`` inner shapes; its Hessian is block tridiagonal. The discrete logarithm is
``log_{S_A}(S_B) = K (s_1 - s_0)``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import torch

from ..shell import DiscreteShell
from .network import ShellNetwork
from .newton import NewtonSettings, SolverResult, newton

log = logging.getLogger(__name__)

__all__ = ["GeodesicResult", "geodesic", "path_energy", "path_network", "log_map", "resample_path", "refine_path"]


@dataclass
class GeodesicResult:
    """A discrete geodesic ``path (K + 1, V, 3)`` with ``path[0] = start``, ``path[K] = end``."""

    path: torch.Tensor
    energy: float
    iterations: int
    grad_norm: float
    converged: bool
    seconds: float
    history: list

    @property
    def steps(self) -> int:
        return self.path.shape[0] - 1

    def summary(self) -> dict:
        return {"steps": self.steps, "energy": self.energy, "iterations": self.iterations,
                "grad_norm": self.grad_norm, "converged": self.converged, "seconds": self.seconds}


def _check_pair(shell: DiscreteShell, a: torch.Tensor, b: torch.Tensor):
    for name, x in (("start", a), ("end", b)):
        if x.dim() != 2 or x.shape != (shell.num_verts, 3):
            raise ValueError(f"{name}: expected shape ({shell.num_verts}, 3), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains NaN or Inf")


def path_network(shell: DiscreteShell, start: torch.Tensor, end: torch.Tensor, steps: int) -> ShellNetwork:
    """The path energy as a :class:`ShellNetwork` over the ``steps - 1`` inner shapes."""
    K = steps
    fixed = torch.stack([start, end]).to(torch.float64)
    ia, ib = K - 1, K  # indices of start and end among free-then-fixed shapes
    chain = [ia] + list(range(K - 1)) + [ib]
    edges = [(chain[k], chain[k + 1], float(K)) for k in range(K)]
    return ShellNetwork(shell, fixed, K - 1, edges)


def path_energy(shell: DiscreteShell, path: torch.Tensor) -> torch.Tensor:
    """Discrete path energy ``K sum_k W[s_{k-1}, s_k]`` of ``path (K + 1, V, 3)`` (differentiable)."""
    K = path.shape[0] - 1
    return K * shell(path[:-1], path[1:]).sum()


def resample_path(path: torch.Tensor, steps: int) -> torch.Tensor:
    """Piecewise-linear resampling of ``path (K + 1, V, 3)`` to ``steps + 1`` shapes
    (uniform in the path parameter)."""
    K = path.shape[0] - 1
    t = torch.linspace(0, K, steps + 1, dtype=torch.float64)
    i0 = t.floor().long().clamp(max=K - 1)
    w = (t - i0).to(path.dtype)[:, None, None]
    return (1 - w) * path[i0] + w * path[i0 + 1]


def refine_path(shell: DiscreteShell, path: torch.Tensor, settings: NewtonSettings | None = None,
                executor=None, factor: int = 2) -> torch.Tensor:
    """Multiply the steps of a discrete path ``(K + 1, V, 3)`` by ``factor``: between every two
    consecutive shapes insert the inner shapes of their ``factor``-step geodesic (from the linear
    interpolation; for ``factor=2`` the 2-step geodesic midpoint ``argmin_x W[s_k, x] + W[x,
    s_{k+1}]``). Returns ``(factor K + 1, V, 3)``; a far better initial guess for the
    ``factor K``-step geodesic than linear resampling, which shortens articulated limbs. The
    ``K`` segment problems are small and independent (``executor.map`` when given)."""
    K, r = path.shape[0] - 1, int(factor)
    if r < 1:
        raise ValueError(f"factor: expected a positive integer, got {factor!r}")
    if r == 1:
        return path.clone()
    jobs = [(shell, path[k], path[k + 1], r, "linear", settings) for k in range(K)]
    segs = [geodesic(*j) for j in jobs] if executor is None else list(executor.map(_geodesic_job, jobs))
    out = [path[0]]
    for k in range(K):
        if segs[k].converged:
            out += list(segs[k].path[1:-1])
        else:  # a failed segment solve may end in a bad (buckled) state: linear interpolation instead
            log.warning("refine_path: segment %d did not converge (|g| = %.3g), using linear interpolation",
                        k, segs[k].grad_norm)
            t = torch.arange(1, r, dtype=path.dtype)[:, None, None] / r
            out += list((1 - t) * path[k] + t * path[k + 1])
        out.append(path[k + 1])
    return torch.stack(out)


def _geodesic_job(args):
    return geodesic(*args)


def geodesic(shell: DiscreteShell, start: torch.Tensor, end: torch.Tensor, steps: int,
             init: str | torch.Tensor = "linear", settings: NewtonSettings | None = None) -> GeodesicResult:
    """Discrete geodesic between two shells.

    Parameters
    ----------
    shell : DiscreteShell
    start, end : (V, 3) float tensors
    steps : int
        ``K >= 1``; ``K - 1`` inner shapes are optimised.
    init : {"linear", "hierarchical"} or (K + 1, V, 3) tensor
        Linear interpolation of the end points; "hierarchical" solves the ``K // 2`` geodesic
        first (recursively) and refines it by geodesic midpoints (:func:`refine_path`; linear
        resampling for odd ``K``); or a given initial path.
    settings : NewtonSettings

    Returns
    -------
    GeodesicResult
    """
    _check_pair(shell, start, end)
    if steps < 1:
        raise ValueError(f"steps: expected K >= 1, got {steps}")
    start, end = start.to(torch.float64), end.to(torch.float64)
    K = steps
    if K == 1:
        e = float(shell(start, end))
        return GeodesicResult(torch.stack([start, end]), e, 0, 0.0, True, 0.0, [])
    if isinstance(init, torch.Tensor):
        if init.shape != (K + 1, shell.num_verts, 3):
            raise ValueError(f"init: expected shape {(K + 1, shell.num_verts, 3)}, got {tuple(init.shape)}")
        p0 = init.to(torch.float64)
    elif init == "linear":
        t = torch.linspace(0, 1, K + 1, dtype=torch.float64)[:, None, None]
        p0 = (1 - t) * start + t * end
    elif init == "hierarchical":
        coarse = geodesic(shell, start, end, max(K // 2, 1), init="hierarchical", settings=settings)
        if K == 2 * coarse.steps:  # insert 2-step geodesic midpoints (small independent solves)
            st = settings or NewtonSettings()
            p0 = refine_path(shell, coarse.path, replace(st, tol=max(st.tol, 1e-4), raise_on_failure=False))
        else:
            p0 = resample_path(coarse.path, K)
    else:
        raise ValueError(f"init: expected 'linear', 'hierarchical' or a tensor, got {init!r}")
    net = path_network(shell, start, end, K)
    res: SolverResult = newton(net, p0[1:-1], settings)
    path = torch.cat([start[None], res.x, end[None]])
    return GeodesicResult(path, res.energy, res.iterations, res.grad_norm, res.converged, res.seconds, res.history)


def log_map(shell: DiscreteShell, base: torch.Tensor, target: torch.Tensor, steps: int,
            settings: NewtonSettings | None = None, return_path: bool = False):
    """Discrete logarithm ``log_base(target) = K (s_1 - base)`` from the ``K``-step geodesic.

    Returns ``(V, 3)`` displacement (and the :class:`GeodesicResult` when ``return_path``).
    """
    g = geodesic(shell, base, target, steps, settings=settings)
    v = steps * (g.path[1] - g.path[0])
    return (v, g) if return_path else v

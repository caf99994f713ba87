"""Time-discrete geodesics and the discrete logarithm in shell space.

A discrete geodesic of ``K`` steps between shells ``S_A`` and ``S_B`` minimises the discrete
path energy (Rumpf & Wirth 2015; Heeren et al. 2012)

.. math:: E_K[s_0, \\dots, s_K] = K \\sum_{k=1}^{K} W[s_{k-1}, s_k], \\qquad s_0 = S_A,\\ s_K = S_B,

over the ``K - 1`` inner shapes; its Hessian is block tridiagonal. The discrete logarithm is
``log_{S_A}(S_B) = K (s_1 - s_0)``.
"""
from __future__ import annotations

import logging
import math
import operator
import time
from dataclasses import dataclass, replace

import torch

from ..shell import DiscreteShell
from .network import ShellNetwork
from ._step import NewtonSettings, SolveRecord, SolverResult
from .newton import newton
from .nric import nric_path

log = logging.getLogger(__name__)

__all__ = ["GeodesicResult", "geodesic", "path_energy", "path_network", "log_map", "resample_path", "refine_path",
           "rotation_blend"]


@dataclass(kw_only=True)
class GeodesicResult(SolveRecord):
    """A discrete geodesic ``path (K + 1, V, 3)`` with ``path[0] = start``, ``path[K] = end``."""

    path: torch.Tensor
    init_iterations: int = 0  # Newton iterations spent on the initial path (coarse levels, midpoints)

    @property
    def steps(self) -> int:
        return self.path.shape[0] - 1

    def summary(self) -> dict:
        return {"steps": self.steps, **super().summary(), "init_iterations": self.init_iterations}


def _check_pair(shell: DiscreteShell, a: torch.Tensor, b: torch.Tensor):
    for name, x in (("start", a), ("end", b)):
        if x.dim() != 2 or x.shape != (shell.num_verts, 3):
            raise ValueError(f"{name}: expected shape ({shell.num_verts}, 3), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains NaN or Inf")


def path_network(shell: DiscreteShell, start: torch.Tensor, end: torch.Tensor, steps: int,
                 weight: float = 1.0) -> ShellNetwork:
    """The path energy ``weight K sum_k W[s_{k-1}, s_k]`` as a :class:`ShellNetwork` over the
    ``steps - 1`` inner shapes (free indices ``0 .. K - 2``; ``start`` and ``end`` fixed).

    Examples
    --------
    >>> from shellfit.geodesic import path_network
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> net = path_network(shell, verts, end, steps=3)  # two free inner shapes
    >>> net.num_free, net.num_dofs, len(net.edges)
    (2, 252, 3)
    """
    K = steps
    fixed = torch.stack([start, end]).to(torch.float64)
    ia, ib = K - 1, K  # indices of start and end among free-then-fixed shapes
    chain = [ia] + list(range(K - 1)) + [ib]
    edges = [(chain[k], chain[k + 1], float(weight) * K) for k in range(K)]
    return ShellNetwork(shell, fixed, K - 1, edges)


def path_energy(shell: DiscreteShell, path: torch.Tensor) -> torch.Tensor:
    """Discrete path energy ``K sum_k W[s_{k-1}, s_k]`` of ``path (K + 1, V, 3)`` (differentiable).

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import path_energy
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> t = torch.linspace(0, 1, 3, dtype=verts.dtype)[:, None, None]
    >>> e = path_energy(shell, (1 - t) * verts + t * end)  # K = 2 linear path
    >>> bool(e > 0), float(path_energy(shell, torch.stack([verts, verts])))
    (True, 0.0)
    """
    K = path.shape[0] - 1
    return K * shell(path[:-1], path[1:]).sum()


def resample_path(path: torch.Tensor, steps: int) -> torch.Tensor:
    """Piecewise-linear resampling of ``path (K + 1, V, 3)`` to ``steps + 1`` shapes
    (uniform in the path parameter).

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import resample_path
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> p = resample_path(torch.stack([verts, end]), 4)
    >>> tuple(p.shape), bool(torch.allclose(p[2], 0.5 * (verts + end)))
    ((5, 42, 3), True)
    """
    K = path.shape[0] - 1
    t = torch.linspace(0, K, steps + 1, dtype=torch.float64)
    i0 = t.floor().long().clamp(max=K - 1)
    w = (t - i0).to(path.dtype)[:, None, None]
    return (1 - w) * path[i0] + w * path[i0 + 1]


def _validate_fraction(t):
    t = torch.as_tensor(t, dtype=torch.float64).reshape(-1)
    if not torch.isfinite(t).all():
        raise ValueError(f"t: expected finite values, got {t.tolist()}")
    return t


def rotation_blend(edges: torch.Tensor, start: torch.Tensor, end: torch.Tensor, t) -> torch.Tensor:
    """Rotation-aware interpolation of two shells of one topology (an initial guess for midpoints).

    Per vertex ``v`` the rotation ``R_v`` best mapping the one-ring edge vectors of ``start`` onto
    those of ``end`` (Kabsch) is split as ``R_v(t) = exp(t log R_v)``; every edge ``(i, j)`` gets the
    target ``mean_{v in {i, j}} R_v(t) ((1 - t) e^A_ij + t R_v^T e^B_ij)`` and the vertices solve
    the least-squares (graph-Laplacian) fit to these targets, centred at the linear interpolation's
    centroid. Unlike the vertex average ``(1 - t) A + t B``, which shortens a limb that bends between
    the two shapes (and starts a Newton solve in a buckled state), this keeps edge lengths: at
    ``t = 0, 1`` it returns the end points up to round-off (a rigid motion of a shape is blended
    exactly along the rotation).

    Parameters
    ----------
    edges : (E, 2) long tensor, unique undirected edges (``MeshTopology.edges``)
    start, end : (V, 3) float tensors
    t : float or sequence of T floats, the interpolation parameters

    Returns
    -------
    (V, 3) tensor for a scalar ``t``, else ``(T, V, 3)``; dtype of ``start``.

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import rotation_blend
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> mid = rotation_blend(shell.topology.edges, verts, end, 0.5)
    >>> tuple(mid.shape), bool(torch.allclose(rotation_blend(shell.topology.edges, verts, end, 0.0), verts, atol=1e-8))
    ((42, 3), True)
    """
    import numpy as np
    import scipy.sparse as sp
    from scipy.sparse.linalg import factorized
    from scipy.spatial.transform import Rotation

    if start.dim() != 2 or start.shape[1] != 3 or end.shape != start.shape:
        raise ValueError(f"start, end: expected two (V, 3) tensors, got {tuple(start.shape)} and {tuple(end.shape)}")
    e = torch.as_tensor(edges).long().cpu().numpy()
    if e.ndim != 2 or e.shape[1] != 2 or e.size == 0 or e.min() < 0 or e.max() >= start.shape[0]:
        raise ValueError(f"edges: expected (E, 2) vertex indices below {start.shape[0]}")
    scalar = torch.as_tensor(t).dim() == 0
    ts = _validate_fraction(t).numpy()
    a = start.detach().cpu().numpy().astype(np.float64)
    b = end.detach().cpu().numpy().astype(np.float64)
    nv, ne = a.shape[0], e.shape[0]
    ea, eb = a[e[:, 1]] - a[e[:, 0]], b[e[:, 1]] - b[e[:, 0]]
    cov = np.einsum("ei,ej->eij", eb, ea)  # sum over the one ring of e_B e_A^T
    M = np.zeros((nv, 3, 3))
    np.add.at(M, e[:, 0], cov)
    np.add.at(M, e[:, 1], cov)
    U, _, Vt = np.linalg.svd(M)
    dt = np.sign(np.linalg.det(U @ Vt))
    dt[dt == 0] = 1.0
    U[:, :, 2] *= dt[:, None]
    R = U @ Vt  # (V, 3, 3), R_v e_A ~ e_B
    rv = Rotation.from_matrix(R).as_rotvec()
    D = sp.csr_matrix((np.r_[-np.ones(ne), np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)], np.r_[e[:, 0], e[:, 1]])),
                      shape=(ne, nv))
    L = (D.T @ D).tocsc()
    eps = 1e-8 * float(L.diagonal().mean())  # fixes the translation (and separate components)
    solve = factorized((L + eps * sp.identity(nv, format="csc")).tocsc())
    out = []
    for tk in ts:
        Rt = Rotation.from_rotvec(tk * rv).as_matrix()
        tgt = np.zeros((ne, 3))
        for side in (0, 1):
            v = e[:, side]
            u = (1 - tk) * ea + tk * np.einsum("eji,ej->ei", R[v], eb)  # R_v^T e_B
            tgt += 0.5 * np.einsum("eij,ej->ei", Rt[v], u)
        lin = (1 - tk) * a + tk * b
        x = np.stack([solve(D.T @ tgt[:, c] + eps * lin[:, c]) for c in range(3)], 1)
        out.append(x - x.mean(0) + lin.mean(0))
    res = torch.as_tensor(np.stack(out), dtype=start.dtype)
    return res[0] if scalar else res


def refine_path(shell: DiscreteShell, path: torch.Tensor, settings: NewtonSettings | None = None,
                executor=None, factor: int = 2, init: str = "blend") -> torch.Tensor:
    """Multiply the steps of a discrete path ``(K + 1, V, 3)`` by ``factor``: between every two
    consecutive shapes insert the inner shapes of their ``factor``-step geodesic (for ``factor=2``
    the 2-step geodesic midpoint ``argmin_x W[s_k, x] + W[x, s_{k+1}]``). Returns
    ``(factor K + 1, V, 3)``; a far better initial guess for the ``factor K``-step geodesic than
    linear resampling, which shortens articulated limbs. The ``K`` segment problems are small and
    independent (``executor.map`` when given).

    ``init="blend"`` (default) starts every segment solve from :func:`rotation_blend` of its two
    shapes and retries a segment that does not converge from the linear interpolation;
    ``init="linear"`` starts from (and retries from) the linear interpolation only. A segment that
    converges from no start keeps the rotation blend (a failed solve may end buckled).

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import refine_path
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> fine = refine_path(shell, torch.stack([verts, end]))  # insert the 2-step geodesic midpoint
    >>> tuple(fine.shape)
    (3, 42, 3)
    """
    return _refine(shell, path, settings, executor, factor, init)[0]


def _refine(shell, path, settings, executor, factor, init):
    """:func:`refine_path` and the Newton iterations of its segment solves."""
    K, r = path.shape[0] - 1, int(factor)
    if r < 1:
        raise ValueError(f"factor: expected a positive integer, got {factor!r}")
    if init not in ("blend", "linear"):
        raise ValueError(f"init: expected 'blend' or 'linear', got {init!r}")
    if r == 1:
        return path.clone(), 0
    ts = [j / r for j in range(1, r)]
    blends = [torch.cat([path[k][None], rotation_blend(shell.topology.edges, path[k], path[k + 1], ts),
                         path[k + 1][None]]) for k in range(K)] if init == "blend" else [None] * K
    starts = [["linear"] if b is None else [b, "linear"] for b in blends]
    segs = [None] * K
    its = 0
    for attempt in range(2):
        todo = [k for k in range(K) if (segs[k] is None or not segs[k].converged) and attempt < len(starts[k])]
        if not todo:
            break
        jobs = [(shell, path[k], path[k + 1], r, starts[k][attempt], settings) for k in todo]
        res = [geodesic(*j) for j in jobs] if executor is None else list(executor.map(_geodesic_job, jobs))
        for k, g in zip(todo, res):
            its += g.iterations + g.init_iterations
            if attempt > 0:
                log.info("refine_path: segment %d retried from the linear interpolation: converged %s (|g| = %.3g)",
                         k, g.converged, g.grad_norm)
            if segs[k] is None or g.converged:
                segs[k] = g
    out = [path[0]]
    for k in range(K):
        if segs[k].converged:
            out += list(segs[k].path[1:-1])
        else:  # a failed segment solve may end in a bad (buckled) state
            log.warning("refine_path: segment %d did not converge (|g| = %.3g), using its %s initialisation",
                        k, segs[k].grad_norm, init)
            if blends[k] is not None:
                out += list(blends[k][1:-1])
            else:
                t = torch.tensor(ts, dtype=path.dtype)[:, None, None]
                out += list((1 - t) * path[k] + t * path[k + 1])
        out.append(path[k + 1])
    return torch.stack(out), its


def _geodesic_job(args):
    return geodesic(*args)


def geodesic(shell: DiscreteShell, start: torch.Tensor, end: torch.Tensor, steps: int,
             init: str | torch.Tensor = "multilevel", settings: NewtonSettings | None = None) -> GeodesicResult:
    """Discrete geodesic between two shells.

    Parameters
    ----------
    shell : DiscreteShell
    start, end : (V, 3) float tensors
    steps : int
        ``K >= 1``; ``K - 1`` inner shapes are optimised.
    init : {"multilevel", "nric", "hierarchical", "linear"} or (K + 1, V, 3) tensor
        The initial path of the Newton solve.

        * "multilevel" (default): the linear path when it is already close (the vertex average
          of the end points keeps the blended edge lengths ``(l_A + l_B) / 2`` to 2% on 99% of the
          edges: small, non-articulated deformations such as the cactus pair), else cascadic in
          time. ``K = 2``: the midpoint of the rotation blend (:func:`rotation_blend`) where it keeps
          the blended edge lengths to 20% on 99% of the edges, else the midpoint of the NRIC blend
          (:func:`shellfit.geodesic.nric.nric_path`, edge lengths and dihedral angles blended
          linearly and reconstructed; it follows large articulations the rotation blend folds, at the
          cost of a reconstruction); even ``K``: the ``K / 2`` geodesic ("multilevel",
          tolerance ``max(tol, 1e-6)``) refined by 2-step geodesic midpoints
          (:func:`refine_path`, tolerance ``max(tol, 1e-4)``); odd ``K > 1``: the NRIC path.
          Rigid-motion invariant, follows articulations (no limb shortening), and the fine
          level starts next to its minimiser: on FAUST 502-vertex bodies K = 4 takes 3-4 final
          Newton iterations instead of 22-86 from the linear path
          (``experiments/results/bench_core.json``).
        * "nric": the NRIC path at ``t = k / K``.
        * "hierarchical": the ``K // 2`` geodesic (recursively, from the rotation blend at
          ``K = 2``) refined by geodesic midpoints (linear resampling for odd ``K``).
        * "linear": ``(1 - t) S_A + t S_B``.

        Any generated path whose energy is not finite (inverted triangles) is replaced by the
        linear one.
    settings : NewtonSettings

    Returns
    -------
    GeodesicResult
        ``iterations`` counts the Newton iterations of the final solve, ``init_iterations``
        those spent on the initial path (coarse levels and midpoint solves).

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import geodesic
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> g = geodesic(shell, verts, end, steps=3)
    >>> g.converged, tuple(g.path.shape)
    (True, (4, 42, 3))
    >>> bool(torch.equal(g.path[0], verts)) and g.energy > 0
    True
    """
    _check_pair(shell, start, end)
    try:
        steps = operator.index(steps)
    except TypeError:
        raise ValueError(f"steps: expected an integer K >= 1, got {steps!r}") from None
    if steps < 1:
        raise ValueError(f"steps: expected K >= 1, got {steps}")
    if not isinstance(init, torch.Tensor) and init not in ("multilevel", "nric", "hierarchical", "linear"):
        raise ValueError(f"init: expected 'multilevel', 'nric', 'hierarchical', 'linear' or a tensor, got {init!r}")
    start, end = start.to(torch.float64), end.to(torch.float64)
    K = steps
    if K == 1:
        e = float(shell(start, end))
        return GeodesicResult(path=torch.stack([start, end]), energy=e, iterations=0, grad_norm=0.0, converged=True,
                              seconds=0.0)
    st = settings or NewtonSettings()
    t0 = time.perf_counter()
    its0 = 0
    if isinstance(init, torch.Tensor):
        if init.shape != (K + 1, shell.num_verts, 3):
            raise ValueError(f"init: expected shape {(K + 1, shell.num_verts, 3)}, got {tuple(init.shape)}")
        p0 = init.to(torch.float64)
    elif init == "linear" or (init == "multilevel" and _linear_is_close(shell, start, end)):
        p0 = _linear(start, end, K)
    elif init == "nric" or (init == "multilevel" and K % 2 == 1):
        p0 = nric_path(shell, start, end, K)
    elif init == "multilevel" and K == 2:
        mid = rotation_blend(shell.topology.edges.to(start.device), start, end, 0.5)
        if _midpoint_strain(shell, start, end, mid) >= _BLEND_STRAIN:   # the blend bends limbs: NRIC
            mid = nric_path(shell, start, end, 2, times=[0.5])[0]
        p0 = torch.stack([start, mid, end])
    elif init == "multilevel":
        coarse = geodesic(shell, start, end, K // 2, init="multilevel",
                          settings=replace(st, tol=max(st.tol, 1e-6), raise_on_failure=False))
        p0, its = _refine(shell, coarse.path, replace(st, tol=max(st.tol, 1e-4), raise_on_failure=False),
                          None, 2, "blend")
        its0 = coarse.iterations + coarse.init_iterations + its
    else:  # hierarchical
        coarse = geodesic(shell, start, end, max(K // 2, 1), init="hierarchical", settings=settings)
        its0 = coarse.iterations + coarse.init_iterations
        if K == 2 * coarse.steps:  # insert 2-step geodesic midpoints (small independent solves)
            p0, its = _refine(shell, coarse.path, replace(st, tol=max(st.tol, 1e-4), raise_on_failure=False), None, 2,
                              "blend")
            its0 += its
        else:
            p0 = resample_path(coarse.path, K)
    net = path_network(shell, start, end, K)
    if not isinstance(init, torch.Tensor) and init != "linear" and not math.isfinite(net.energy(p0[1:-1])):
        log.info("geodesic: the %s initial path has a non-finite energy; starting from the linear path", init)
        p0 = _linear(start, end, K)
    res: SolverResult = newton(net, p0[1:-1], settings)
    path = torch.cat([start[None], res.x, end[None]])
    return GeodesicResult(path=path, energy=res.energy, iterations=res.iterations, grad_norm=res.grad_norm,
                          converged=res.converged, seconds=time.perf_counter() - t0, history=res.history,
                          init_iterations=its0)


_LINEAR_STRAIN = 0.02  # "multilevel" keeps the linear path below this 99th-percentile midpoint strain
_BLEND_STRAIN = 0.2    # "multilevel", K = 2: the rotation blend's midpoint below it, else the NRIC midpoint


def _midpoint_strain(shell, start, end, mid) -> float:
    """The 99th percentile over the edges of ``|l_mid / ((l_A + l_B) / 2) - 1|``: how far a candidate
    midpoint is from keeping the blended edge lengths."""
    e = shell.topology.edges.to(start.device)

    def lengths(x):
        return (x[e[:, 1]] - x[e[:, 0]]).norm(dim=-1)

    strain = (lengths(mid) / (0.5 * (lengths(start) + lengths(end))) - 1).abs()
    return float(torch.quantile(strain, 0.99))


def _linear_is_close(shell, start, end) -> bool:
    """Whether the vertex average ``(S_A + S_B) / 2`` keeps the blended edge lengths
    ``(l_A + l_B) / 2`` to 2% on 99% of the edges (no articulation it would shorten)."""
    return _midpoint_strain(shell, start, end, 0.5 * (start + end)) < _LINEAR_STRAIN


def _linear(start, end, K):
    t = torch.linspace(0, 1, K + 1, dtype=torch.float64)[:, None, None]
    return (1 - t) * start + t * end


def log_map(shell: DiscreteShell, base: torch.Tensor, target: torch.Tensor, steps: int,
            settings: NewtonSettings | None = None, return_path: bool = False):
    """Discrete logarithm ``log_base(target) = K (s_1 - base)`` from the ``K``-step geodesic.

    Returns ``(V, 3)`` displacement (and the :class:`GeodesicResult` when ``return_path``).

    Examples
    --------
    >>> from shellfit.geodesic import log_map
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> v = log_map(shell, verts, end, steps=2)  # K (s_1 - s_0), about end - verts
    >>> tuple(v.shape), bool(((v - (end - verts)).norm() < 0.5 * (end - verts).norm()))
    ((42, 3), True)
    """
    g = geodesic(shell, base, target, steps, settings=settings)
    v = steps * (g.path[1] - g.path[0])
    return (v, g) if return_path else v

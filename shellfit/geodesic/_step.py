"""Settings, results and step helpers shared by the Newton-type solvers of :mod:`shellfit.geodesic`.

Everything here depends only on :mod:`shellfit.linalg`, :mod:`shellfit.mesh` and the network
(no solver imports another solver's privates): the settings and result records, the lumped mass
and rigid constraints of the free shapes, the process-wide cache of symbolic factorisations
(:data:`SYMBOLIC`) and the regularised Newton direction ``-(H + tau M)^{-1} g``.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch

from ..linalg import KKTSolver, NotPositiveDefiniteError, SparseSPDSolver
from ..mesh.geometry import vertex_areas
from ..mesh.rigid import rigid_constraints, rigid_pivots

__all__ = ["NewtonSettings", "SolverResult", "ConvergenceError", "SYMBOLIC", "lumped_mass", "rigid_system",
           "regularised_solver", "descent_direction", "lagged_direction", "BlockJacobiSolver", "validate_weights"]

log = logging.getLogger(__name__)

SYMBOLIC: dict = {}  # symbolic Cholesky analyses shared by every solve of the process (exact-pattern keys)


def validate_weights(weights, n: int, dtype=torch.float64) -> torch.Tensor:
    """Non-negative weights of length ``n`` with a positive sum (default all ones)."""
    if weights is None:
        return torch.ones(n, dtype=dtype)
    w = torch.as_tensor(weights, dtype=dtype).detach().reshape(-1)
    if w.shape[0] != n:
        raise ValueError(f"weights: expected {n} values, got {w.shape[0]}")
    if not torch.isfinite(w).all() or (w < 0).any() or float(w.sum()) <= 0:
        raise ValueError(f"weights: expected finite non-negative values with a positive sum, got {w.tolist()}")
    return w


class ConvergenceError(RuntimeError):
    """A solver stopped without reaching its tolerance (raised only when asked to)."""


@dataclass(frozen=True)
class NewtonSettings:
    """Settings of the Newton solvers.

    Attributes
    ----------
    tol : float
        Stop when the gradient norm is below this value.
    max_iter : int
        Iteration cap.
    constraint : {"rigid", "fixed"}
        Gauge fixing of every free shape (see module docstring).
    backend : str
        Sparse backend of :mod:`shellfit.linalg`.
    armijo : float
        Sufficient-decrease constant of the line search.
    max_backtracks : int
    reg_init : float
        First regularisation weight (relative to the Hessian/mass scale) once one is needed.
    raise_on_failure : bool
        Raise :class:`ConvergenceError` instead of returning ``converged=False``.
    progress : bool
        Show a tqdm progress bar.
    relax_rounds : int
        Before every iteration, up to this many local Newton solves on the few vertices where the
        gradient concentrates (:func:`shellfit.geodesic.local.relax_concentrated`: nearly
        degenerate triangles, meshes of at least 2000 vertices); 0 disables them.
    hessian : {"exact", "auto", "clamp", "abs"}
        "exact" (default): the exact Hessian, shifted by ``tau M`` while it is indefinite.
        "auto": the exact Hessian where it is positive definite as it is, else the element-wise
        projected one (:meth:`~shellfit.geodesic.network.ShellNetwork.hessian`, ``projection``);
        "clamp"/"abs": always the projected Hessian (projected Newton).
    damping : {"legacy", "gain"}
        Control of the shift ``tau``: "legacy" (default) divides it by 10 after every full step
        and restarts a failed factorisation from ``reg_init``; "gain" divides it by 10 after a
        full step whose energy decrease matches the quadratic model (gain ratio > 3/4),
        multiplies it by 4 after a poor or backtracked step, and restarts from a tenth of the
        last working shift (fewer failed factorisations, but on FAUST low_reg_000 -> 007 it ends
        in another local minimum, 0.4574 instead of 0.3576).
    linear_solver : {"direct", "cg"}
        "direct" (default): sparse Cholesky (:mod:`shellfit.linalg`, CPU). "cg": matrix-free
        Newton-CG on the device of the shapes (:func:`shellfit.geodesic.newton_cg.newton_cg`).
    lagged : bool
        Direct solver, exact Hessian: in the quadratic phase (no shift, last step full and the
        gradient at least halved) solve the next Newton system by CG preconditioned with the
        last factorisation instead of factorising again (:func:`lagged_direction`). Default True.
    block_jacobi : int
        Direct solver, exact Hessian, rigid constraints: Newton systems of at least this many
        unknowns and two or more free shapes are first solved, while unshifted, by CG
        preconditioned with the factorisations of their per-shape diagonal blocks
        (:class:`BlockJacobiSolver`; :func:`lagged_direction`, tolerance ``min(1e-2, |g|)``)
        instead of one factorisation of the coupled system, whose fill grows with the square of
        the number of coupled shapes; non-positive curvature or slow CG falls back to the coupled
        factorisation for the rest of the solve. 0 disables it. Default 20000 (the cactus K = 4
        path, 47k unknowns, uses it; the 4.5k-unknown FAUST paths, whose coupled factorisation
        costs ~0.07 s, do not).
    """

    tol: float = 1e-8
    max_iter: int = 100
    constraint: str = "rigid"
    backend: str = "auto"
    armijo: float = 1e-4
    max_backtracks: int = 40
    reg_init: float = 1e-6
    raise_on_failure: bool = False
    progress: bool = False
    relax_rounds: int = 5
    hessian: str = "exact"
    damping: str = "legacy"
    linear_solver: str = "direct"
    lagged: bool = True
    block_jacobi: int = 20000

    def __post_init__(self):
        def bad(name, want):
            raise ValueError(f"NewtonSettings.{name}: expected {want}, got {getattr(self, name)!r}")
        if not (isinstance(self.tol, (int, float)) and math.isfinite(self.tol) and self.tol > 0):
            bad("tol", "a finite number > 0")
        if not 0 < self.armijo < 1:
            bad("armijo", "a number in (0, 1)")
        if not (math.isfinite(self.reg_init) and self.reg_init > 0):
            bad("reg_init", "a finite number > 0")
        for name, low in (("max_iter", 0), ("max_backtracks", 1), ("relax_rounds", 0), ("block_jacobi", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                bad(name, f"an integer >= {low}")
        if not isinstance(self.lagged, bool):
            bad("lagged", "True or False")
        for name, allowed in (("constraint", ("rigid", "fixed")), ("hessian", ("exact", "auto", "clamp", "abs")),
                              ("damping", ("legacy", "gain")), ("linear_solver", ("direct", "cg"))):
            if getattr(self, name) not in allowed:
                bad(name, " or ".join(repr(a) for a in allowed))


@dataclass(kw_only=True)
class SolveRecord:
    """Convergence record shared by the solver results: final energy and gradient norm, Newton
    iterations, convergence flag, wall seconds and ``history`` (energy, gradient norm) per step."""

    energy: float
    iterations: int
    grad_norm: float
    converged: bool
    seconds: float
    history: list = field(default_factory=list)

    def summary(self) -> dict:
        return {"energy": self.energy, "iterations": self.iterations, "grad_norm": self.grad_norm,
                "converged": self.converged, "seconds": self.seconds}


@dataclass(kw_only=True)
class SolverResult(SolveRecord):
    """Outcome of a solve: the free shapes ``x (num_free, V, 3)`` and the convergence record;
    ``linear_iterations``: the inner iterative solver's iterations where a solver counts them
    (:func:`~shellfit.geodesic.exp.exp_step`: GMRES), else ``None``."""

    x: torch.Tensor
    linear_iterations: int | None = None


def armijo_backtracking(net, x: torch.Tensor, direction: torch.Tensor, energy: float, slope: float,
                        settings: NewtonSettings):
    """Halve the step from 1 until ``E(x + t d) <= E(x) + armijo t slope`` (at most ``max_backtracks``
    tries; NaN/inf energies, e.g. from inverted triangles, count as rejections).

    Returns ``(x + t d, E(x + t d), t, accepted)`` for the last step ``t`` tried.
    """
    for k in range(settings.max_backtracks):
        step = 0.5 ** k
        xn = x + step * direction
        en = net.energy(xn)
        if math.isfinite(en) and en <= energy + settings.armijo * step * slope:
            return xn, en, step, True
    return xn, en, step, False


def lumped_mass(net, x: torch.Tensor) -> np.ndarray:
    """Lumped vertex areas of the free shapes ``x (num_free, V, 3)``, one per degree of freedom."""
    faces = net.shell.faces.to(x.device)
    m = vertex_areas(x, faces)  # (nf, V)
    return np.repeat(m.detach().cpu().numpy().reshape(-1), 3)


def rigid_system(x: torch.Tensor, m: np.ndarray):
    """Block-diagonal rigid constraints and pivots of all free shapes."""
    nf, nv = x.shape[0], x.shape[1]
    xs = x.detach().cpu().numpy()
    mm = m.reshape(nf, nv, 3)[:, :, 0]
    C = sp.block_diag([rigid_constraints(xs[i], mm[i]) for i in range(nf)], format="csr")
    piv = np.concatenate([rigid_pivots(xs[i]) + 3 * nv * i for i in range(nf)])
    return C, piv


def regularised_solver(H, g: np.ndarray, mass: np.ndarray, tau: float, settings: NewtonSettings,
                       C=None, pivots=None, free=None, symbolic_cache=None, max_tries: int = 30,
                       restart: float = 0.0):
    """Factorise ``H + tau M`` (``M`` the lumped mass, scaled to the Hessian) under rigid
    constraints (``C``, ``pivots``: a :class:`~shellfit.linalg.KKTSolver`, CHOLMOD mode chosen per
    pattern, ``mode="auto"``, when a ``symbolic_cache`` is given) or on the ``free``
    unknowns, raising ``tau`` (10x from ``settings.reg_init``) until the factorisation succeeds and
    ``-(H + tau M)^{-1} g`` descends. Returns ``(solver or None, direction or None, tau)``; the
    solver's ``solve(rhs)`` returns ``(x, multipliers)`` (multipliers ``None`` with ``free``)."""
    n = g.shape[0]
    gn = float(np.linalg.norm(g if free is None else g[free]))
    scale = float(np.abs(H.diagonal()).mean() / mass.mean())
    for _ in range(max_tries):
        Hr = H if tau == 0 else (H + sp.diags(tau * scale * mass)).tocsr()
        try:
            if free is None:
                solver = KKTSolver(Hr, C, pivots, backend=settings.backend, symbolic_cache=symbolic_cache,
                                   mode="auto")
            else:
                solver = _FreeSolver(Hr, free, settings.backend)
            d = -solver.solve(g)[0]
            if np.all(np.isfinite(d)) and float(g @ d) < -1e-14 * gn * np.linalg.norm(d):
                return solver, d, tau
        except NotPositiveDefiniteError:
            pass
        tau = max(settings.reg_init, restart) if tau == 0 else 10 * tau
    return None, None, tau


class _FreeSolver:
    """``H`` restricted to the ``free`` unknowns (the others fixed at zero)."""

    def __init__(self, H, free, backend):
        self.n = H.shape[0]
        self.idx = np.flatnonzero(free)
        self.fact = SparseSPDSolver(H[self.idx][:, self.idx], backend=backend)

    def solve(self, rhs):
        x = np.zeros(self.n)
        x[self.idx] = self.fact.solve(np.asarray(rhs)[self.idx])
        return x, None


def descent_direction(H, g: np.ndarray, mass: np.ndarray, tau: float, settings: NewtonSettings,
                      C=None, pivots=None, free=None, symbolic_cache=None):
    """Newton direction ``-(H + tau M)^{-1} g`` under rigid constraints (``C``, ``pivots``) or on
    the ``free`` unknowns, raising ``tau`` (10x from ``settings.reg_init``) until the
    factorisation succeeds and the direction descends. Returns ``(d or None, tau)``."""
    _, d, tau = regularised_solver(H, g, mass, tau, settings, C=C, pivots=pivots, free=free,
                                   symbolic_cache=symbolic_cache)
    return d, tau


def lagged_direction(H, g: np.ndarray, solver, rtol: float, max_iter: int = 40):
    """Newton direction ``-H^{-1} g`` by conjugate gradients preconditioned with the
    factorisation of an earlier Hessian (``solver`` from :func:`regularised_solver`).

    The iterates stay in the space the solver maps to (``ker C`` of its rigid constraints, or the
    free unknowns), on which the constrained Newton step is unique: the gauge of each shape (its
    rigid motion) is the earlier one, which leaves the energy and the gradient unchanged. Stops
    when the preconditioned residual norm ``sqrt(r . z)`` has fallen by ``rtol``.

    Returns ``(d, iterations)``, or ``(None, iterations)`` when ``H`` shows non-positive curvature
    on the solver's space or CG does not reach ``rtol`` in ``max_iter`` iterations (refactorise).
    """
    r = -np.asarray(g, dtype=np.float64)
    d = np.zeros_like(r)
    z = solver.solve(r)[0]
    rz = float(r @ z)
    if not (np.isfinite(rz) and rz > 0):
        return None, 0
    stop = (rtol * rtol) * rz
    p = z
    for it in range(1, max_iter + 1):
        q = H @ p
        pq = float(p @ q)
        if not (np.isfinite(pq) and pq > 0):
            return None, it
        a = rz / pq
        d += a * p
        r -= a * q
        z = solver.solve(r)[0]
        rz_new = float(r @ z)
        if not np.isfinite(rz_new):
            return None, it
        if rz_new <= stop:
            return d, it
        p = z + (rz_new / rz) * p
        rz = rz_new
    return None, max_iter


class BlockJacobiSolver:
    """The block-diagonal part of a multi-shape Newton system, factorised per free shape.

    Every free shape ``i`` gets the rigid-KKT factorisation (:class:`~shellfit.linalg.KKTSolver`)
    of its diagonal Hessian block ``H_ii`` under its own six rigid constraints at ``x_i``, the
    same constraints :func:`rigid_system` puts into the coupled system. ``solve`` applies
    ``blockdiag(Z_i (Z_i^T H_ii Z_i)^{-1} Z_i^T)`` (``Z_i`` a basis of ``ker C_i``): a symmetric
    positive semi-definite preconditioner with range ``ker C`` for :func:`lagged_direction`. The
    blocks share one sparsity pattern, hence one symbolic analysis; their fill is that of one
    shape each, while the coupled system's (shapes interleaved per vertex by the ordering) grows
    with the square of the number of shapes along a path.

    Parameters
    ----------
    H : (3 V nf, 3 V nf) scipy sparse, the Newton matrix (dof order: shape, vertex, coordinate)
    x : (nf, V, 3) float tensor, the free shapes
    mass : (3 V nf,) array, the lumped mass (:func:`lumped_mass`)
    backend : str
    symbolic_cache : dict, optional

    Raises
    ------
    NotPositiveDefiniteError
        When a diagonal block is not positive definite on its constraint space.
    """

    def __init__(self, H, x: torch.Tensor, mass: np.ndarray, backend: str = "auto", symbolic_cache=None):
        nf, nv = x.shape[0], x.shape[1]
        nb = 3 * nv
        if H.shape != (nf * nb, nf * nb):
            raise ValueError(f"H: expected shape {(nf * nb, nf * nb)}, got {H.shape}")
        H = sp.csr_matrix(H)
        xs = x.detach().cpu().numpy()
        mm = np.asarray(mass).reshape(nf, nv, 3)[:, :, 0]
        self.nb, self.n = nb, nf * nb
        self.blocks = [KKTSolver(H[i * nb:(i + 1) * nb, i * nb:(i + 1) * nb], rigid_constraints(xs[i], mm[i]),
                                 rigid_pivots(xs[i]), backend=backend, symbolic_cache=symbolic_cache, mode="auto")
                       for i in range(nf)]

    def solve(self, rhs: np.ndarray):
        """``(x, None)``: the block solves of ``rhs (3 V nf,)``, ``x`` in ``ker C``."""
        r = np.asarray(rhs, dtype=np.float64)
        nb = self.nb
        return np.concatenate([b.solve(r[i * nb:(i + 1) * nb])[0] for i, b in enumerate(self.blocks)]), None

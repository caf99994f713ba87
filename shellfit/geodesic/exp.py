"""Discrete exponential map (geodesic shooting) and geodesic reflection.

Given consecutive shapes ``s_{k-1}, s_k`` of a discrete geodesic, the next one ``s_{k+1}`` solves
the Euler--Lagrange equation of the path energy at ``s_k``:

.. math:: \\partial_2 W[s_{k-1}, s_k] + \\partial_1 W[s_k, s_{k+1}] = 0 .

The backward step solves the same equation for ``s_{k-1}`` given ``s_k, s_{k+1}``. Both are
nonlinear systems with a six-dimensional symmetry (rigid motion of the unknown); Newton's method
solves them with the bordered Jacobian

.. math:: \\begin{pmatrix} J & N_k \\\\ C & 0 \\end{pmatrix}

where ``J`` is the mixed Hessian (``d2W/dS dS~`` or its transpose), ``N_k`` the infinitesimal rigid
motions of ``s_k`` (the left null space of ``J``) and ``C`` the rigid constraints of the unknown.
It is solved in the equivalent form ``(J + N_k C) d = -F`` by right-preconditioned GMRES (one
preconditioner solve per iteration, stopping on the true residual): for nearby
shapes ``J ~ -H_k`` with ``H_k = d2W/dS~2[s_k, s_k]``, so one factorisation of ``H_k`` per step
(:class:`ExpPreconditioner`) preconditions all Newton iterations; a sparse LU of the bordered
matrix is the fallback. The preconditioner inverts ``-H_k + N_k C`` exactly in the rigid
directions: ``J`` and ``H_k`` share the left null space ``N_k``, so ``(-H_k + N_k C) d = v`` splits
into ``C d = (N_k^T N_k)^{-1} N_k^T v`` and ``H_k d = -(I - P_k) v`` (``P_k`` the projection onto
``N_k``), one sparse Cholesky solve with ``H_k`` (whose null space is ``N_k``, so the solve stays
in ``ker C`` without constraint elimination). The GMRES tolerance
is the inexact-Newton forcing term ``min(1e-3, 0.1 |F|)``, relaxed on the last step to what
reaches ``tol`` (``0.6 tol / |F|``, leaving ``0.4 tol`` for the nonlinear and chord remainder):
no iteration is spent beyond the requested accuracy. A full
step that took ``|F|`` below 1 % of its previous value and below ``100 tol`` keeps its Jacobian for
the (last) next step (chord step).
``Exp^K_{s_0}(v)`` shoots ``K`` steps from ``s_1 = s_0 + v / K``.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from ..linalg import NotPositiveDefiniteError, SparseSPDSolver
from ..mesh.geometry import vertex_areas
from ..mesh.rigid import rigid_constraints, rigid_nullspace
from ..shell import DiscreteShell
from ._step import SYMBOLIC, ConvergenceError, NewtonSettings, SolverResult

__all__ = ["ExpPreconditioner", "exp_step", "exp_map", "exponential", "reflect"]

log = logging.getLogger(__name__)


def _residual(shell, prev, cur, x, direction, fixed=None):
    """Euler--Lagrange residual; ``fixed`` is its ``x``-independent term if already evaluated."""
    if direction == "forward":  # F(x) = d2 W[prev, cur] + d1 W[cur, x]
        return (shell.grad_deformed(prev, cur) if fixed is None else fixed) + shell.grad_ref(cur, x)
    # backward: F(x) = d2 W[x, cur] + d1 W[cur, nxt]  (here ``prev`` is s_{k+1})
    return shell.grad_deformed(x, cur) + (shell.grad_ref(cur, prev) if fixed is None else fixed)


class ExpPreconditioner:
    """Factorised preconditioner of the exponential step at the base shape ``s_k``.

    Approximates ``(J + N_k C)^{-1}`` (the bordered Jacobian of :func:`exp_step`) by
    ``(-H_k + N_k C)^{-1}`` with ``H_k = d2W/dS~2[s_k, s_k] + eps M`` (``eps`` = 1e-6 of the
    Hessian/mass scale, ``M`` the lumped mass): the rigid part exactly (``C d = (N_k^T N_k)^{-1}
    N_k^T v``), the rest by one saddle-point solve with ``H_k`` under the rigid constraints at
    ``s_k``. That saddle-point solve needs no constraint elimination: ``H_k`` annihilates the
    rigid motions ``N_k`` of its own base (``W[s_k, .]`` is rigid-invariant and stationary at
    ``s_k``), so for a right-hand side ``u`` orthogonal to ``N_k`` the solution ``y`` of
    ``H_k y = u`` has ``eps N_k^T M y = N_k^T u = 0``, i.e. ``C y = 0``: one plain sparse
    Cholesky of ``H_k`` (:class:`~shellfit.linalg.SparseSPDSolver`) gives the constrained solve
    exactly (the rigid round-off of ``y`` is projected out). Build it once per base shape and
    pass it to every step from that base (e.g. reflections through one mean); it depends only
    on ``s_k``.

    Parameters
    ----------
    shell : DiscreteShell
    cur : (V, 3) float tensor
        The base shape ``s_k``.
    backend : see :class:`~shellfit.linalg.SparseSPDSolver`.

    Raises
    ------
    NotPositiveDefiniteError
        When ``H_k`` is not positive definite off the rigid motions.

    Examples
    --------
    >>> from shellfit.geodesic import ExpPreconditioner
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()
    >>> P = ExpPreconditioner(shell, verts)
    >>> P.apply(np.zeros(3 * verts.shape[0])).shape
    (126,)
    """

    def __init__(self, shell: DiscreteShell, cur: torch.Tensor, backend: str = "auto"):
        cur = cur.detach().to(torch.float64)
        self._base = cur.clone()
        xs = cur.cpu().numpy()
        h0 = shell.hessian_deformed(cur, cur)
        areas = vertex_areas(cur, shell.faces.to(cur.device)).cpu().numpy()
        mass = np.repeat(areas, 3)
        eps = 1e-6 * float(np.abs(h0.diagonal()).mean() / mass.mean())
        self.nullspace = N = rigid_nullspace(xs)  # (n, 6)
        self._ntn_inv = np.linalg.inv(N.T @ N)
        C = rigid_constraints(xs, areas).toarray()  # (6, n)
        self._C = C
        self._cn_inv = np.linalg.inv(C @ N)  # (6, 6): N (C N)^{-1} c has C d = c
        h0 = h0.tocsr()  # the native pattern stores every diagonal entry: add eps M in place
        rows = np.repeat(np.arange(h0.shape[0]), np.diff(h0.indptr))
        on_diag = h0.indices == rows
        if int(on_diag.sum()) == h0.shape[0]:
            h0.data[on_diag] += eps * mass[rows[on_diag]]
        else:  # a pattern without some diagonal entry
            h0 = (h0 + sp.diags(eps * mass)).tocsr()
        # the transpose's CSC arrays are the CSR arrays (no conversion): H_k is symmetric to rounding,
        # and the factor is only a preconditioner; CHOLMOD mode chosen per pattern (simplicial for thin factors)
        self._fact = SparseSPDSolver(h0.T, backend=backend, symbolic_cache=SYMBOLIC, mode="auto")

    def matches(self, cur: torch.Tensor) -> bool:
        """Whether this preconditioner was built at ``cur``."""
        c = cur.detach().to(torch.float64)
        return c.shape == self._base.shape and bool(torch.equal(c.to(self._base.device), self._base))

    def apply(self, v: np.ndarray) -> np.ndarray:
        """``(-H_k + N_k C)^{-1} v`` for ``v`` of shape ``(3V,)``."""
        N = self.nullspace
        c = self._ntn_inv @ (N.T @ v)  # (6,) rigid part: C d = c
        y = self._fact.solve(N @ c - v)  # H_k y = N c - v, orthogonal to N: y in ker C (see class docstring)
        # remove the round-off rigid part of y and add the rigid part with C d = c, in one product
        return y + N @ (self._cn_inv @ (c - self._C @ y))


def _right_gmres(A, prec, b: np.ndarray, rtol: float, max_iter: int = 200):
    """GMRES with right preconditioning for ``A d = b``: the Krylov space of ``A P`` (``P = prec``)
    with the preconditioned basis kept (flexible form), so every iteration costs one ``A`` and one
    ``prec`` application and the solution ``d = Z y`` none more. ``A`` is a matrix or a callable
    ``v -> A v``. Stops when the residual norm
    ``|b - A d|`` (the Hessenberg least-squares estimate, exact in exact arithmetic) is at most
    ``rtol |b|``. Returns ``(d, iterations, converged)``."""
    n = b.shape[0]
    matvec = A if callable(A) else A.__matmul__
    beta = float(np.linalg.norm(b))
    if beta == 0.0:
        return np.zeros(n), 0, True
    V, Z = [b / beta], []  # Krylov basis and its preconditioned images, grown as needed
    Hh = np.zeros((max_iter + 1, max_iter))
    cs, sn = np.zeros(max_iter), np.zeros(max_iter)
    e = np.zeros(max_iter + 1)
    e[0] = beta
    k, res = 0, beta
    while k < max_iter and res > rtol * beta:
        Z.append(prec(V[k]))
        w = matvec(Z[k])
        for i in range(k + 1):  # modified Gram-Schmidt
            Hh[i, k] = float(w @ V[i])
            w -= Hh[i, k] * V[i]
        Hh[k + 1, k] = float(np.linalg.norm(w))
        V.append(w / Hh[k + 1, k] if Hh[k + 1, k] > 0 else w)
        for i in range(k):  # earlier Givens rotations on the new column
            t = cs[i] * Hh[i, k] + sn[i] * Hh[i + 1, k]
            Hh[i + 1, k] = -sn[i] * Hh[i, k] + cs[i] * Hh[i + 1, k]
            Hh[i, k] = t
        r = float(np.hypot(Hh[k, k], Hh[k + 1, k]))
        cs[k], sn[k] = (1.0, 0.0) if r == 0 else (Hh[k, k] / r, Hh[k + 1, k] / r)
        Hh[k, k], Hh[k + 1, k] = r, 0.0
        e[k + 1] = -sn[k] * e[k]
        e[k] = cs[k] * e[k]
        res = abs(e[k + 1])
        k += 1
        if r == 0:  # A P v_k = 0: breakdown without progress (singular operator)
            break
    if k == 0:
        return np.zeros(n), 0, False
    y = np.linalg.solve(np.triu(Hh[:k, :k]), e[:k]) if np.all(np.diag(Hh[:k, :k]) != 0) else \
        np.linalg.lstsq(np.triu(Hh[:k, :k]), e[:k], rcond=None)[0]
    return np.asarray(Z).T @ y, k, bool(res <= rtol * beta)


def exp_step(shell: DiscreteShell, prev: torch.Tensor, cur: torch.Tensor, direction: str = "forward",
             init: torch.Tensor | None = None, settings: NewtonSettings | None = None,
             preconditioner: ExpPreconditioner | None = None) -> SolverResult:
    """One step of the discrete exponential map.

    Parameters
    ----------
    shell : DiscreteShell
    prev, cur : (V, 3) float tensors
        ``forward``: ``s_{k-1}, s_k`` -> returns ``s_{k+1}``;
        ``backward``: ``s_{k+1}, s_k`` -> returns ``s_{k-1}``.
    direction : {"forward", "backward"}
    init : (V, 3) tensor, optional
        Initial guess (default the linear extrapolation ``2 s_k - prev``).
    settings : NewtonSettings
        ``tol`` applies to the norm of the Euler--Lagrange residual.
    preconditioner : ExpPreconditioner, optional
        Built at ``cur`` (default: built here); pass one to reuse it across steps from one base.

    Returns
    -------
    SolverResult with ``x (V, 3)``; ``energy`` is ``|F|^2 / 2``; ``linear_iterations`` counts
    the GMRES iterations (one preconditioner solve each).

    Examples
    --------
    >>> from shellfit.geodesic import NewtonSettings
    >>> from shellfit.geodesic import exp_step, geodesic
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> g = geodesic(shell, verts, end, steps=2, settings=NewtonSettings(tol=1e-10))
    >>> r = exp_step(shell, g.path[0], g.path[1])  # shoots the last shape back
    >>> r.converged, bool((r.x - end).abs().max() < 1e-6)
    (True, True)
    """
    if direction not in ("forward", "backward"):
        raise ValueError(f"direction: expected 'forward' or 'backward', got {direction!r}")
    s = settings or NewtonSettings()
    t0 = time.perf_counter()
    prev, cur = prev.to(torch.float64), cur.to(torch.float64)
    if preconditioner is not None and not preconditioner.matches(cur):
        raise ValueError("preconditioner: built for another base shape than cur")
    x = (2 * cur - prev) if init is None else init.to(torch.float64).clone()
    n = x.numel()
    faces = shell.faces.to(x.device)
    prec = preconditioner
    if prec is None:
        try:
            prec = ExpPreconditioner(shell, cur, backend=s.backend)
        except NotPositiveDefiniteError:
            log.debug("exp_step: no Cholesky preconditioner, using sparse LU")
    nk = prec.nullspace if prec is not None else rigid_nullspace(cur.cpu().numpy())  # (n, 6)
    # the part of F that does not depend on x, evaluated once
    fixed = shell.grad_deformed(prev, cur) if direction == "forward" else shell.grad_ref(cur, prev)
    F = _residual(shell, prev, cur, x, direction, fixed).reshape(-1).cpu().numpy()
    fn = float(np.linalg.norm(F))
    hist = [(0.5 * fn * fn, fn)]
    it, linear_it, J, keep_jacobian = 0, 0, None, False
    while fn > s.tol and it < s.max_iter:
        it += 1
        if J is None or not keep_jacobian:
            if direction == "forward":
                J = shell.hessian_mixed(cur, x)  # [i, j] = d2W/dcur_i dx_j = dF_i/dx_j
            else:
                J = shell.hessian_mixed(x, cur).T  # dF_i/dx_j = d2W/dx_j dcur_i (CSC view, no conversion)
            Cd = rigid_constraints(x.cpu().numpy(), vertex_areas(x, faces).cpu().numpy()).toarray()
        sol = None
        if prec is not None:
            def op(v, J=J, Cd=Cd):  # (J + N_k C) v, no LinearOperator overhead
                return J @ v + nk @ (Cd @ v)

            # inexact Newton forcing term (keeps quadratic convergence), relaxed to what reaches tol
            rtol = max(1e-10, min(1e-3, 0.1 * fn), min(0.5, 0.6 * s.tol / fn))
            dv, k, ok = _right_gmres(op, prec.apply, -F, rtol, max_iter=200)
            linear_it += k
            if ok and np.all(np.isfinite(dv)):
                sol = dv
        if sol is None:
            A = sp.bmat([[J, sp.csr_matrix(nk)], [sp.csr_matrix(Cd), None]], format="csc")
            try:
                sol = spla.splu(A, permc_spec="COLAMD").solve(np.concatenate([-F, np.zeros(6)]))[:n]
            except RuntimeError as exc:  # exactly singular
                log.warning("exp_step: singular Jacobian (%s)", exc)
                break
        d = torch.as_tensor(sol.reshape(x.shape), dtype=x.dtype, device=x.device)
        # backtracking on the residual norm
        step, ok = 1.0, False
        for _ in range(s.max_backtracks):
            xn = x + step * d
            Fn = _residual(shell, prev, cur, xn, direction, fixed).reshape(-1).cpu().numpy()
            fnn = float(np.linalg.norm(Fn))
            if np.isfinite(fnn) and fnn < (1 - 1e-4 * step) * fn:
                ok = True
                break
            step *= 0.5
        if not ok:
            if keep_jacobian:  # the lagged Jacobian failed: retry with the exact one
                keep_jacobian, it = False, it - 1
                continue
            log.warning("exp_step: line search failed at iteration %d (|F| = %.3e)", it, fn)
            break
        # chord step next when the next step should be the last (J barely changes over it)
        keep_jacobian = step == 1.0 and fnn < 1e-2 * fn and fnn < 100 * s.tol
        x, F, fn = xn, Fn, fnn
        hist.append((0.5 * fn * fn, fn))
    converged = fn <= s.tol
    if not converged and s.raise_on_failure:
        raise ConvergenceError(f"exp_step did not converge: |F| = {fn:.3e} after {it} iterations")
    return SolverResult(x=x, energy=0.5 * fn * fn, grad_norm=fn, iterations=it, converged=converged,
                        seconds=time.perf_counter() - t0, history=hist, linear_iterations=linear_it)


def exp_map(shell: DiscreteShell, s0: torch.Tensor, s1: torch.Tensor, steps: int,
            direction: str = "forward", settings: NewtonSettings | None = None) -> torch.Tensor:
    """Shoot a discrete geodesic from its first two shapes.

    Returns ``(steps + 1, V, 3)``: ``s0, s1, s2, ...`` (``steps >= 1``). With
    ``direction="backward"`` the arguments are ``s_K, s_{K-1}`` and shapes are generated towards
    the start.

    Examples
    --------
    >>> from shellfit.geodesic import exp_map
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> s1 = verts + 0.05 * (end - verts)
    >>> tuple(exp_map(shell, verts, s1, steps=3).shape)
    (4, 42, 3)
    """
    if steps < 1:
        raise ValueError(f"steps: expected >= 1, got {steps}")
    out = [s0.to(torch.float64), s1.to(torch.float64)]
    for _ in range(steps - 1):
        r = exp_step(shell, out[-2], out[-1], direction=direction, settings=settings)
        if not r.converged:
            raise ConvergenceError(f"exponential map: step {len(out)} did not converge (|F| = {r.grad_norm:.3e})")
        out.append(r.x)
    return torch.stack(out)


def exponential(shell: DiscreteShell, base: torch.Tensor, v: torch.Tensor, steps: int,
                settings: NewtonSettings | None = None) -> torch.Tensor:
    """``Exp^K_base(v)``: shoot ``K`` steps from ``s_1 = base + v / K``; returns the path
    ``(K + 1, V, 3)`` (its last shape is the exponential). Inverse of
    :func:`shellfit.geodesic.paths.log_map` with the same ``K``.

    Examples
    --------
    >>> from shellfit.geodesic import exponential
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> path = exponential(shell, verts, 0.1 * (end - verts), steps=2)
    >>> tuple(path.shape)
    (3, 42, 3)
    """
    return exp_map(shell, base, base + v / steps, steps, settings=settings)


def reflect(shell: DiscreteShell, base: torch.Tensor, shape: torch.Tensor,
            settings: NewtonSettings | None = None) -> torch.Tensor:
    """Geodesic reflection of ``shape`` through ``base``: the ``r`` for which ``(r, base, shape)``
    is a 2-step discrete geodesic (one backward exponential step). Used by Shell PGA for the
    negative eigenvector entries. Since ``W`` is not symmetric, reflecting twice returns
    ``shape`` up to third order in ``|shape - base|``; the forward step from ``(r, base)``
    returns ``shape`` exactly.

    Examples
    --------
    >>> from shellfit.geodesic import reflect
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> r = reflect(shell, verts, end)  # (r, verts, end) is a 2-step geodesic
    >>> tuple(r.shape), bool(r[:, 2].abs().max() < verts[:, 2].abs().max())  # compressed along z
    ((42, 3), True)
    """
    r = exp_step(shell, shape, base, direction="backward", settings=settings)
    if not r.converged:
        raise ConvergenceError(f"reflection did not converge (|F| = {r.grad_norm:.3e})")
    return r.x

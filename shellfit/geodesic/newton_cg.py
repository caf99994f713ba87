"""Matrix-free Newton-CG for shell-space energies: every operation on the tensors' device.

The direct solver (:func:`shellfit.geodesic.newton.newton`) assembles the sparse Hessian and
factorises it on the CPU. This one never assembles a global matrix: per Newton iteration the
element Hessians of all energy terms are evaluated once (batched kernels, on the device of ``x``)
and applied by gather / einsum / scatter,

.. math:: (H v)_a = \\sum_{e=(a,b,w)} w \\left( \\partial^2_{11} W_e v_a + \\partial^2_{12} W_e v_b \\right),
          \\quad (H v)_b = \\sum_e w \\left( \\partial^2_{22} W_e v_b + \\partial^2_{21} W_e v_a \\right),

summed over the terms ``w W[y_a, y_b]`` with free ``a`` / ``b``. The Newton step solves
``(H + tau M) d = -g`` on the rigid-constraint space (``C d = 0`` for every free shape, by the
orthogonal projector onto ``ker C``) or on the free vertices (``constraint="fixed"``), with
Jacobi-preconditioned truncated conjugate gradients (Steihaug: stop on negative curvature; the
first iteration then gives the preconditioned steepest descent), an inexact-Newton forcing term
``min(0.5, sqrt(|g|)) |g|`` (superlinear convergence) and the Armijo line search and
shift control of the direct solver. The same minimiser as the direct solver is reached; the
iterates differ because the linear solves are inexact.
"""
from __future__ import annotations

import logging
import math
import time

import torch

from ..mesh.geometry import vertex_areas
from ._step import ConvergenceError, armijo_backtracking, NewtonSettings, SolverResult, lumped_mass, rigid_system
from .network import ShellNetwork

__all__ = ["ElementHessianOperator", "newton_cg"]

log = logging.getLogger(__name__)


class ElementHessianOperator:
    """``v -> H v`` for the Hessian of ``net``'s energy at ``x``, from element Hessians (no assembly).

    Parameters
    ----------
    net : ShellNetwork
    x : (num_free, V, 3) float tensor (any device)

    Attributes
    ----------
    diagonal : (num_free, V, 3) tensor, the diagonal of ``H`` (for Jacobi preconditioning)
    """

    def __init__(self, net: ShellNetwork, x: torch.Tensor):
        from ..shell.discrete_shell import batched_element_hessians

        self.net, self.shape = net, x.shape
        y = net.shapes(x)
        dev = y.device
        nf = net.num_free
        ia, ib = net._ia.to(dev), net._ib.to(dev)
        w = net._w.to(device=dev, dtype=y.dtype)
        ft, ht = net.shell._idx(dev)
        self.idx = (ft, ht)
        self.terms = []  # (rows: shape indices, cols: shape indices, stencil, H (3,3,k,k,E,N), transpose?)
        diag = torch.zeros_like(y)
        ka = [k for k, e in enumerate(net.edges) if e.ref < nf]
        kb = [k for k, e in enumerate(net.edges) if e.deformed < nf]
        kab = [k for k in ka if net.edges[k].deformed < nf]
        for ks, blk in ((ka, "rr"), (kb, "dd"), (kab, "rd")):
            if not ks:
                continue
            kt = torch.tensor(ks, dtype=torch.long, device=dev)
            for s, h in batched_element_hessians(net.shell, y[ia[kt]], y[ib[kt]], blk):
                h = h * w[kt].reshape(1, 1, 1, 1, -1, 1)
                rows = ia[kt] if blk in ("rr", "rd") else ib[kt]
                cols = ib[kt] if blk in ("dd", "rd") else ia[kt]
                self.terms.append((rows, cols, s, h, False))
                if blk == "rd":  # the symmetric counterpart d2W/dS~ dS: rows b, columns a
                    self.terms.append((cols, rows, s, h, True))
                else:
                    idx = self.idx[s]
                    d = torch.diagonal(torch.diagonal(h, dim1=0, dim2=1), dim1=0, dim2=1)  # (E, N, 3, k)
                    dg = d.permute(2, 3, 0, 1)  # (3, k, E, N) component-major corner values
                    from ..shell.discrete_shell import scatter_stencils

                    diag.index_add_(0, rows, scatter_stencils(dg, idx, net.nv))
        self.diagonal = diag[:nf]

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """``H v`` for ``v (num_free, V, 3)``."""
        from ..shell.discrete_shell import gather_stencils, scatter_stencils

        nf = self.net.num_free
        vv = torch.zeros((nf + (0 if self.net.fixed is None else self.net.fixed.shape[0]),) + tuple(v.shape[1:]),
                         dtype=v.dtype, device=v.device)
        vv[:nf] = v
        out = torch.zeros_like(vv)
        for rows, cols, s, h, tr in self.terms:
            idx = self.idx[s]
            ve = gather_stencils(vv[cols], idx)  # (3, k, E, N)
            hv = torch.einsum("cdabEn,caEn->dbEn", h, ve) if tr else torch.einsum("cdabEn,dbEn->caEn", h, ve)
            out.index_add_(0, rows, scatter_stencils(hv, idx, self.net.nv))
        return out[:nf]


def _rigid_basis(x: torch.Tensor, mass: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis ``(num_free, 6, V, 3)`` of the mass-weighted rigid constraint rows of every
    free shape: translations and linearised rotations about the mass-weighted centroid."""
    nf, V, _ = x.shape
    c = (mass[..., None] * x).sum(1, keepdim=True) / mass.sum(1)[:, None, None]
    r = x - c
    rows = []
    for i in range(3):
        t = torch.zeros_like(x)
        t[..., i] = 1.0
        rows.append(t * mass[..., None])
    for i in range(3):
        axis = torch.zeros(3, dtype=x.dtype, device=x.device)
        axis[i] = 1.0
        rows.append(torch.linalg.cross(axis.expand_as(r), r) * mass[..., None])
    B = torch.stack(rows, 1).reshape(nf, 6, -1)  # (nf, 6, 3V)
    Q, _ = torch.linalg.qr(B.transpose(1, 2))  # (nf, 3V, 6)
    return Q.transpose(1, 2).reshape(nf, 6, V, 3)


def _truncated_cg(apply_A, b, prec, project, rtol, max_iter):
    """Steihaug truncated CG for ``A d = b`` in the projected space; returns ``(d, iterations, status)``."""
    d = torch.zeros_like(b)
    r = project(b)
    z = project(prec(r))
    p = z.clone()
    rz = float((r * z).sum())
    if rz <= 0:
        return d, 0, "converged"
    bnorm = math.sqrt(float((r * r).sum()))
    for it in range(1, max_iter + 1):
        q = project(apply_A(p))
        pq = float((p * q).sum())
        if pq <= 0:
            return (z if it == 1 else d), it, "negative curvature"
        alpha = rz / pq
        d = d + alpha * p
        r = r - alpha * q
        if math.sqrt(float((r * r).sum())) <= rtol * bnorm:
            return d, it, "converged"
        z = project(prec(r))
        rz_new = float((r * z).sum())
        p = z + (rz_new / rz) * p
        rz = rz_new
    return d, max_iter, "max_iter"


def newton_cg(net: ShellNetwork, x0: torch.Tensor, settings: NewtonSettings | None = None,
              fixed_mask: torch.Tensor | None = None, max_cg: int = 500) -> SolverResult:
    """Minimise ``net``'s energy over its free shapes by matrix-free Newton-CG (see module docstring).

    Parameters
    ----------
    net : ShellNetwork
    x0 : (num_free, V, 3) float tensor, on the device to compute on
    settings : NewtonSettings (``tol``, ``max_iter``, ``constraint``, ``armijo``, ``max_backtracks``,
        ``reg_init``, ``raise_on_failure`` apply)
    fixed_mask : (num_free, V) or (V,) bool tensor, optional; with ``constraint="fixed"``, the
        vertices kept fixed (default: the rigid pivot coordinates, as :func:`~shellfit.geodesic.newton.newton`)
    max_cg : int, CG iterations per Newton step

    Returns
    -------
    SolverResult
        As :func:`~shellfit.geodesic.newton.newton` returns (``history``: energy and gradient norm per Newton step).

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import ShellNetwork
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> net = ShellNetwork(shell, torch.stack([verts, end]), 1, [(1, 0, 1.0), (2, 0, 1.0)])
    >>> r = newton_cg(net, verts[None])
    >>> r.converged
    True
    """
    s = settings or NewtonSettings()
    t0 = time.perf_counter()
    x = x0.detach().clone().to(torch.float64) if x0.dtype != torch.float64 else x0.detach().clone()
    if s.constraint not in ("rigid", "fixed"):
        raise ValueError(f"constraint: expected 'rigid' or 'fixed', got {s.constraint!r}")
    nf, V = x.shape[0], x.shape[1]
    faces = net.shell.faces.to(x.device)
    free = None
    if s.constraint == "fixed":
        if fixed_mask is None:  # the rigid pivot coordinates, as the direct solver
            _, piv = rigid_system(x, lumped_mass(net, x))
            fc = torch.ones(nf * V * 3, dtype=x.dtype)
            fc[torch.as_tensor(piv, dtype=torch.long)] = 0.0
            free = fc.reshape(nf, V, 3).to(x.device)
        else:
            fm = torch.as_tensor(fixed_mask, dtype=torch.bool, device=x.device).expand(nf, V)
            free = (~fm)[..., None].to(x.dtype)
    energy, g = net.energy_grad(x)

    def gnorm(gv):
        return float((gv if free is None else gv * free).norm())

    gn = gnorm(g)
    history = [(energy, gn)]
    tau, it, cg_total = 0.0, 0, 0
    while gn > s.tol and it < s.max_iter:
        it += 1
        op = ElementHessianOperator(net, x)
        mass = vertex_areas(x, faces)  # (nf, V)
        if free is None:
            Q = _rigid_basis(x, mass)

            def project(v, Q=Q):
                return v - torch.einsum("fk,fkvc->fvc", torch.einsum("fkvc,fvc->fk", Q, v), Q)
        else:
            def project(v):
                return v * free
        scale = float(op.diagonal.abs().mean() / mass.mean())
        mdiag = mass[..., None].expand_as(x)
        direction = None
        for _ in range(12):
            shift = tau * scale

            def apply_A(v, shift=shift):
                return op(v) + shift * mdiag * v
            dj = (op.diagonal + shift * mdiag).abs().clamp_min(1e-12 * max(scale, 1e-300))

            def prec(r, dj=dj):
                return r / dj
            rtol = min(0.5, math.sqrt(gn))
            d, cg_it, status = _truncated_cg(apply_A, -g, prec, project, rtol, max_cg)
            cg_total += cg_it
            slope = float((g * d).sum())
            if status == "negative curvature" and cg_it == 1 or not slope < 0 or not torch.isfinite(d).all():
                tau = s.reg_init if tau == 0 else 10 * tau  # regularise and retry
                continue
            direction = d
            break
        if direction is None:
            log.warning("newton_cg: no descent direction at iteration %d", it)
            break
        xn, en, step, accepted = armijo_backtracking(net, x, direction, energy, slope, s)
        if not accepted:
            xn = x + direction  # round-off regime: accept when the gradient norm drops
            en, gnew = net.energy_grad(xn)
            if math.isfinite(en) and gnorm(gnew) < gn and abs(slope) <= 1e-12 * max(abs(energy), 1e-300):
                x, energy, g, gn = xn, en, gnew, gnorm(gnew)
                history.append((energy, gn))
                continue
            log.warning("newton_cg: line search failed at iteration %d (energy %.6g, |g| %.3g)", it, energy, gn)
            break
        x = xn
        energy, g = net.energy_grad(x)
        gn = gnorm(g)
        history.append((energy, gn))
        if step == 1.0 and tau > 0:
            tau = 0.0 if tau <= s.reg_init else tau / 10
        elif step < 0.25:
            tau = max(10 * tau, s.reg_init)
        log.debug("newton_cg it %d: E=%.12g |g|=%.3e step=%.3g tau=%.1e cg=%d (%s)", it, energy, gn, step, tau,
                  cg_it, status)
    converged = gn <= s.tol
    res = SolverResult(x=x, energy=energy, grad_norm=gn, iterations=it, converged=converged,
                       seconds=time.perf_counter() - t0, history=history)
    res.cg_iterations = cg_total
    if not converged and s.raise_on_failure:
        raise ConvergenceError(f"Newton-CG did not converge: |grad| = {gn:.3e} > tol {s.tol:.1e} after {it} iterations")
    return res

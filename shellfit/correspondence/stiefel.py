"""Riemannian optimisation on a product of Stiefel manifolds ``St(n, p)^B`` in torch.

Points are ``X (B, n, p)`` with ``X_b^T X_b = I``. The Riemannian gradient (embedded metric) is
the tangent projection of the Euclidean gradient,
:math:`\\operatorname{grad} f = G - X \\operatorname{sym}(X^\\top G)`; steps are retracted with the
QR retraction :math:`R_X(\\xi) = \\operatorname{qf}(X + \\xi)` (signs fixed so that ``R`` has a positive
diagonal); the previous direction is moved by projection onto the new tangent space (vector
transport). Directions are Riemannian conjugate gradients (Polak–Ribière+, restarted when not a
descent direction) with an Armijo backtracking line search (Absil, Mahony & Sepulchre 2008,
"Optimization Algorithms on Matrix Manifolds", Ch. 4 and 8).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

__all__ = ["StiefelResult", "project_tangent", "qr_retraction", "polar", "minimize_stiefel"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StiefelResult:
    """Result of :func:`minimize_stiefel`.

    Attributes
    ----------
    x : (B, n, p) tensor, the final point (orthonormal columns)
    value : float, final objective
    grad_norm : float, final Riemannian gradient norm
    iterations : int
    history : list of float, objective per iteration
    """

    x: torch.Tensor
    value: float
    grad_norm: float
    iterations: int
    history: list


def _sym(A: torch.Tensor) -> torch.Tensor:
    return 0.5 * (A + A.transpose(-1, -2))


def project_tangent(X: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """Orthogonal projection of ``G (B, n, p)`` onto the tangent space of the Stiefel manifold at ``X``."""
    return G - X @ _sym(X.transpose(-1, -2) @ G)


def qr_retraction(X: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """QR retraction ``qf(X + xi)`` with positive diagonal of ``R`` (so that ``R_X(0) = X``)."""
    Q, R = torch.linalg.qr(X + xi)
    d = torch.sign(torch.diagonal(R, dim1=-2, dim2=-1))
    d = torch.where(d == 0, torch.ones_like(d), d)
    return Q * d[..., None, :]


def polar(A: torch.Tensor) -> torch.Tensor:
    """Closest matrix with orthonormal columns (polar factor ``U V^T`` of the SVD) of ``A (..., n, p)``."""
    U, _, Vh = torch.linalg.svd(A, full_matrices=False)
    return U @ Vh


def minimize_stiefel(fun, x0: torch.Tensor, max_iter: int = 200, gtol: float = 1e-6, rtol: float = 1e-10,
                     step0: float = 1.0, num_threads: int | None = 1, fun_grad=None) -> StiefelResult:
    """Minimise ``fun(X) -> scalar tensor`` over ``X (B, n, p)`` on ``St(n, p)^B``.

    Parameters
    ----------
    fun : callable
        Torch function of the point returning a scalar (differentiable when ``fun_grad`` is None:
        gradients then come from autograd).
    fun_grad : callable, optional
        ``fun_grad(X) -> (value, euclidean_gradient (B, n, p))``, a closed-form gradient used
        instead of autograd (``fun`` is still used for the line-search trial values).
    x0 : (B, n, p) float tensor
        Starting point; re-orthonormalised with :func:`polar` first.
    max_iter : int
    gtol : float
        Stop when the Riemannian gradient norm is below ``gtol`` times its initial value.
    rtol : float
        Stop when the relative decrease of one iteration is below ``rtol``.
    step0 : float
        First trial step length (later ones start from twice the last accepted step).
    num_threads : int or None
        torch intra-op threads during the solve (restored afterwards). The problems here are many
        tiny tensor operations, for which thread synchronisation costs far more than it saves
        (about 50x slower with 2 busy threads); ``None`` keeps the current setting.

    Returns
    -------
    StiefelResult
    """
    if x0.ndim != 3 or x0.shape[-2] < x0.shape[-1]:
        raise ValueError(f"x0: expected (B, n, p) with n >= p, got shape {tuple(x0.shape)}")
    old = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        return _minimize(fun, x0, max_iter, gtol, rtol, step0, fun_grad)
    finally:
        torch.set_num_threads(old)


def _minimize(fun, x0, max_iter, gtol, rtol, step0, fun_grad=None) -> StiefelResult:
    X = polar(x0.detach())

    def value_grad(Y):
        if fun_grad is not None:
            f, g = fun_grad(Y.detach())
            return float(f), project_tangent(Y.detach(), g)
        Y = Y.detach().requires_grad_(True)
        f = fun(Y)
        (g,) = torch.autograd.grad(f, Y)
        return float(f.detach()), project_tangent(Y.detach(), g)

    f, g = value_grad(X)
    g0 = float(torch.linalg.norm(g))
    d = -g
    t = step0
    hist = [f]
    it = 0
    for it in range(1, max_iter + 1):
        slope = float((g * d).sum())
        if slope >= 0:  # restart with steepest descent
            d, slope = -g, -float((g * g).sum())
        t = min(2.0 * t, 1e3)
        accepted = False
        for _ in range(30):
            Xn = qr_retraction(X, t * d)
            with torch.no_grad():
                fn = float(fun(Xn))
            if fn <= f + 1e-4 * t * slope:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        fn, gn = value_grad(Xn)
        dn = project_tangent(Xn, d)  # vector transport by projection
        gt = project_tangent(Xn, g)
        beta = max(0.0, float((gn * (gn - gt)).sum()) / max(float((g * g).sum()), 1e-300))
        d = -gn + beta * dn
        decrease = f - fn
        X, f, g = Xn, fn, gn
        hist.append(f)
        gn_norm = float(torch.linalg.norm(g))
        if gn_norm <= gtol * max(g0, 1e-300) or decrease <= rtol * max(abs(f), 1e-300):
            break
    log.debug("stiefel: %d iterations, f=%.6g, |grad|=%.3g", it, f, float(torch.linalg.norm(g)))
    return StiefelResult(x=X, value=f, grad_norm=float(torch.linalg.norm(g)), iterations=it, history=hist)

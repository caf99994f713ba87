"""Element gradients and exact element Hessians of the shell energy, vectorised over elements.

All functions take component-major stencils ``xr, xd : (3, k, ...)`` (see
:mod:`shellfit.shell.elements`) and return component-major results:

* gradients ``(3, k, ...)`` (xyz, corner, elements),
* Hessians ``(3, 3, k, k, ...)`` indexed ``[c, d, a, b]`` = d2 E / d x_a[c] d x_b[d].

The derivatives come from the closed forms of :mod:`shellfit.shell._derivatives` in edge
variables, mapped back to corner coordinates with the constant linear map
``x_0 -> -(sum of the edges)``, ``x_m -> edge m`` (for hinges the edges are ``e = x_j - x_i``,
``a = x_k - x_i``, ``b = x_l - x_i``; for triangles ``x_1 - x_0`` and ``x_2 - x_0``).

Bending energy per hinge ``E = eta w(S) (theta(S) - theta(S~))^2`` gives, with
``d = theta - theta~``:

.. math::
    \\partial_{\\tilde x} E = -2 \\eta w d \\nabla\\tilde\\theta, \\quad
    \\partial_{\\tilde x}^2 E = 2\\eta w(\\nabla\\tilde\\theta\\nabla\\tilde\\theta^T - d\\nabla^2\\tilde\\theta),

    \\partial_x \\partial_{\\tilde x} E = -2\\eta (d \\nabla w + w\\nabla\\theta)\\nabla\\tilde\\theta^T,

    \\partial_x^2 E = \\eta\\big(d^2\\nabla^2 w + 2d(\\nabla w\\nabla\\theta^T + \\nabla\\theta\\nabla w^T)
        + 2w\\nabla\\theta\\nabla\\theta^T + 2wd\\nabla^2\\theta\\big).
"""
from __future__ import annotations

import torch

from . import _derivatives as D

__all__ = [
    "bending_grad",
    "bending_hessian",
    "membrane_grad",
    "membrane_hessian",
]


# ----------------------------------------------------------------------------- edge variables

def _edge_vars(x: torch.Tensor, k: int) -> list[torch.Tensor]:
    """Components of the edges ``x_m - x_0`` (m = 1..k-1), flattened ``[m][c]``."""
    return [x[c, m] - x[c, 0] for m in range(1, k) for c in range(3)]


def _vec_to_corners(g: list[torch.Tensor], k: int) -> torch.Tensor:
    """Edge-variable gradient ``[(m, c)]`` (m = 1..k-1) -> corner gradient ``(3, k, ...)``."""
    ge = torch.stack(g).reshape(k - 1, 3, *g[0].shape).transpose(0, 1)  # (3, k-1, ...)
    return torch.cat([-ge.sum(1, keepdim=True), ge], dim=1)


def _sym_from_upper(u: list[torch.Tensor], n: int) -> torch.Tensor:
    """Symmetric ``(n, n, ...)`` tensor from its row-major upper triangle."""
    idx = {}
    it = iter(range(len(u)))
    for i in range(n):
        for j in range(i, n):
            idx[(i, j)] = idx[(j, i)] = next(it)
    return torch.stack([u[idx[(i, j)]] for i in range(n) for j in range(n)]).reshape(n, n, *u[0].shape)


def _mat_to_corners(h: torch.Tensor, k: int) -> torch.Tensor:
    """Edge-variable Hessian ``(3(k-1), 3(k-1), ...)`` ordered ``(m, c)`` -> corner Hessian
    ``(3, 3, k, k, ...)``."""
    m = k - 1
    rest = h.shape[2:]
    h = h.reshape(m, 3, m, 3, *rest).permute(1, 3, 0, 2, *range(4, 4 + len(rest)))  # (3, 3, m, m, ...)
    col = -h.sum(2, keepdim=True)  # (3, 3, 1, m, ...): row x_0
    top = torch.cat([-col.sum(3, keepdim=True), col], dim=3)  # (3, 3, 1, k, ...)
    body = torch.cat([-h.sum(3, keepdim=True), h], dim=3)  # (3, 3, m, k, ...)
    return torch.cat([top, body], dim=2)


def _outer(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Outer product of corner gradients ``(3, k, ...)`` -> ``(3, 3, k, k, ...)``."""
    return u[:, None, :, None] * v[None, :, None, :]


# ----------------------------------------------------------------------------- bending

def bending_grad(xr: torch.Tensor, xd: torch.Tensor, eta: float, wrt: str = "deformed"):
    """Bending energy and its gradient per hinge.

    Parameters
    ----------
    xr, xd : (3, 4, ...) float tensors (component-major hinges)
    eta : float
    wrt : {"deformed", "ref", "both"}

    Returns
    -------
    energy : (...) tensor
    grads : (3, 4, ...) tensor, or a tuple ``(grad_ref, grad_deformed)`` for ``"both"``.
    """
    td = D.theta_grad(*_edge_vars(xd, 4))
    if wrt == "deformed":
        w = D.weight_grad(*_edge_vars(xr, 4))[0]
        tr = D.theta_grad(*_edge_vars(xr, 4))[0]
        d = tr - td[0]
        return eta * w * d * d, _vec_to_corners([(-2 * eta) * w * d * g for g in td[1:]], 4)
    vr = _edge_vars(xr, 4)
    tr, wr = D.theta_grad(*vr), D.weight_grad(*vr)
    d = tr[0] - td[0]
    w = wr[0]
    energy = eta * w * d * d
    g_ref = _vec_to_corners([eta * d * (d * gw + 2 * w * gt) for gw, gt in zip(wr[1:], tr[1:])], 4)
    if wrt == "ref":
        return energy, g_ref
    g_def = _vec_to_corners([(-2 * eta) * w * d * g for g in td[1:]], 4)
    return energy, (g_ref, g_def)


def bending_hessian(xr: torch.Tensor, xd: torch.Tensor, eta: float, block: str = "dd") -> torch.Tensor:
    """Exact element Hessian of the bending energy of hinges.

    Parameters
    ----------
    xr, xd : (3, 4, ...) float tensors
    eta : float
    block : {"dd", "rr", "rd"}
        d2/dS~2 (deformed-deformed), d2/dS2 (reference-reference) or d2/dS dS~ (rows reference).

    Returns
    -------
    (3, 3, 4, 4, ...) float tensor
    """
    vr, vd = _edge_vars(xr, 4), _edge_vars(xd, 4)
    if block == "dd":
        td = D.theta_hess(*vd)
        wr = D.weight_grad(*vr)[0]
        d = D.theta_grad(*vr)[0] - td[0]
        g = torch.stack(td[1:10])  # (9, ...)
        h = _sym_from_upper(td[10:], 9)
        he = (2 * eta) * wr * (g[:, None] * g[None, :] - d * h)
        return _mat_to_corners(he, 4)
    if block == "rd":
        td = D.theta_grad(*vd)
        tr, wr = D.theta_grad(*vr), D.weight_grad(*vr)
        d = tr[0] - td[0]
        left = _vec_to_corners([d * gw + wr[0] * gt for gw, gt in zip(wr[1:], tr[1:])], 4)
        right = _vec_to_corners(list(td[1:]), 4)
        return (-2 * eta) * _outer(left, right)
    if block == "rr":
        tr, wr = D.theta_hess(*vr), D.weight_hess(*vr)
        d = tr[0] - D.theta_grad(*vd)[0]
        w = wr[0]
        gt, gw = torch.stack(tr[1:10]), torch.stack(wr[1:10])
        ht, hw = _sym_from_upper(tr[10:], 9), _sym_from_upper(wr[10:], 9)
        cross = gw[:, None] * gt[None, :]
        he = eta * (d * d * hw + 2 * d * (cross + cross.transpose(0, 1))
                    + 2 * w * (gt[:, None] * gt[None, :] + d * ht))
        return _mat_to_corners(he, 4)
    raise ValueError(f"block: expected 'dd', 'rr' or 'rd', got {block!r}")


# ----------------------------------------------------------------------------- membrane

def _mem_args(xr, xd, mu, lam):
    return _edge_vars(xr, 3) + _edge_vars(xd, 3) + [mu, lam]


def membrane_grad(xr: torch.Tensor, xd: torch.Tensor, mu: float = 1.0, lam: float = 1.0,
                  wrt: str = "deformed"):
    """Membrane energy and its gradient per triangle (``xr, xd : (3, 3, ...)``); returns
    ``(energy (...), grad (3, 3, ...))`` or ``(energy, (grad_ref, grad_deformed))`` for ``"both"``."""
    out = D.membrane_grad(*_mem_args(xr, xd, mu, lam))
    energy = out[0]
    if wrt == "deformed":
        return energy, _vec_to_corners(out[7:13], 3)
    if wrt == "ref":
        return energy, _vec_to_corners(out[1:7], 3)
    return energy, (_vec_to_corners(out[1:7], 3), _vec_to_corners(out[7:13], 3))


def membrane_hessian(xr: torch.Tensor, xd: torch.Tensor, mu: float = 1.0, lam: float = 1.0,
                     block: str = "dd") -> torch.Tensor:
    """Exact element Hessian of the membrane energy of triangles; ``(3, 3, 3, 3, ...)``
    indexed ``[c, d, a, b]`` (see :func:`bending_hessian` for ``block``)."""
    args = _mem_args(xr, xd, mu, lam)
    if block == "dd":
        return _mat_to_corners(_sym_from_upper(D.membrane_hess_dd(*args), 6), 3)
    if block == "rr":
        return _mat_to_corners(_sym_from_upper(D.membrane_hess_rr(*args), 6), 3)
    if block == "rd":
        out = D.membrane_hess_rd(*args)
        return _mat_to_corners(torch.stack(out).reshape(6, 6, *out[0].shape), 3)
    raise ValueError(f"block: expected 'dd', 'rr' or 'rd', got {block!r}")

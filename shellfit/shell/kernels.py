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
``d = theta - theta~`` (wrapped to ``[-pi, pi)``, see
:func:`shellfit.shell.elements.angle_difference`; the wrap is locally a constant shift):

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
from .elements import angle_difference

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


def _upper_index(n: int) -> dict:
    idx, it = {}, 0
    for i in range(n):
        for j in range(i, n):
            idx[(i, j)] = idx[(j, i)] = it
            it += 1
    return idx


_UP9, _UP6 = _upper_index(9), _upper_index(6)


def _corners(get, k: int, symmetric: bool, like: torch.Tensor) -> torch.Tensor:
    """Corner Hessian ``(3, 3, k, k, ...)`` from edge-variable entries.

    ``get(m, c, n, d)`` returns d2E / d(edge m)[c] d(edge n)[d] (m, n = 0..k-2). Corner 0 enters
    every edge with a minus sign, corner ``a >= 1`` is edge ``a - 1``; blocks are built from lists
    of element vectors and stacked once.
    """
    m = k - 1
    H = {}
    for a in range(1, k):
        for b in range(1, k):
            for c in range(3):
                for d in range(3):
                    H[a, b, c, d] = get(a - 1, c, b - 1, d)
    for b in range(1, k):
        for c in range(3):
            for d in range(3):
                acc = H[1, b, c, d]
                for a in range(2, k):
                    acc = acc + H[a, b, c, d]
                H[0, b, c, d] = -acc
    for a in range(1, k):
        for c in range(3):
            for d in range(3):
                if symmetric:
                    H[a, 0, c, d] = H[0, a, d, c]
                else:
                    acc = H[a, 1, c, d]
                    for b in range(2, k):
                        acc = acc + H[a, b, c, d]
                    H[a, 0, c, d] = -acc
    for c in range(3):
        for d in range(3):
            acc = H[0, 1, c, d]
            for b in range(2, k):
                acc = acc + H[0, b, c, d]
            H[0, 0, c, d] = -acc
    del m
    out = torch.stack([H[a, b, c, d] for c in range(3) for d in range(3) for a in range(k) for b in range(k)])
    return out.reshape(3, 3, k, k, *like.shape)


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
        d = angle_difference(tr, td[0])
        return eta * w * d * d, _vec_to_corners([(-2 * eta) * w * d * g for g in td[1:]], 4)
    vr = _edge_vars(xr, 4)
    tr, wr = D.theta_grad(*vr), D.weight_grad(*vr)
    d = angle_difference(tr[0], td[0])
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
        d = angle_difference(D.theta_grad(*vr)[0], td[0])
        c = (2 * eta) * wr
        cd = c * d
        g = td[1:10]
        cg = [c * gi for gi in g]
        h = td[10:]
        up = [cg[i] * g[j] - cd * h[_UP9[i, j]] for i in range(9) for j in range(i, 9)]
        return _corners(lambda m_, c_, n_, d_: up[_UP9[3 * m_ + c_, 3 * n_ + d_]], 4, True, td[0])
    if block == "rd":
        td = D.theta_grad(*vd)
        tr, wr = D.theta_grad(*vr), D.weight_grad(*vr)
        d = angle_difference(tr[0], td[0])
        left = _vec_to_corners([d * gw + wr[0] * gt for gw, gt in zip(wr[1:], tr[1:])], 4)
        right = _vec_to_corners(list(td[1:]), 4)
        return (-2 * eta) * _outer(left, right)
    if block == "rr":
        tr, wr = D.theta_hess(*vr), D.weight_hess(*vr)
        d = angle_difference(tr[0], D.theta_grad(*vd)[0])
        w = wr[0]
        gt, gw = tr[1:10], wr[1:10]
        ht, hw = tr[10:], wr[10:]
        dd, ed = eta * d * d, 2 * eta * d
        ew, ewd = 2 * eta * w, 2 * eta * w * d
        up = [dd * hw[_UP9[i, j]] + ed * (gw[i] * gt[j] + gt[i] * gw[j]) + ew * gt[i] * gt[j] + ewd * ht[_UP9[i, j]]
              for i in range(9) for j in range(i, 9)]
        return _corners(lambda m_, c_, n_, d_: up[_UP9[3 * m_ + c_, 3 * n_ + d_]], 4, True, tr[0])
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
    if block in ("dd", "rr"):
        up = D.membrane_hess_dd(*args) if block == "dd" else D.membrane_hess_rr(*args)
        return _corners(lambda m_, c_, n_, d_: up[_UP6[3 * m_ + c_, 3 * n_ + d_]], 3, True, up[0])
    if block == "rd":
        out = D.membrane_hess_rd(*args)
        return _corners(lambda m_, c_, n_, d_: out[6 * (3 * m_ + c_) + 3 * n_ + d_], 3, False, out[0])
    raise ValueError(f"block: expected 'dd', 'rr' or 'rd', got {block!r}")

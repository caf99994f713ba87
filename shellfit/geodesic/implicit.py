"""Implicit differentiation of shell-space solutions (adjoint method).

The elastic average ``x*(S, a) = argmin_x sum_i a_i W[S_i, x]`` satisfies
``G = sum_i a_i d2W[S_i, x*] = 0``. For a loss ``L(x*)`` with gradient ``g = dL/dx*``, the
adjoint ``p`` solves ``H p = g`` with ``H = sum_i a_i d2^2 W[S_i, x*]`` under the rigid
constraints of ``x*`` (derivatives are taken in the gauge where the average does not move
rigidly); then

.. math:: \\frac{dL}{dS_i} = -a_i \\, \\partial_1\\partial_2 W[S_i, x^*]\\, p, \\qquad
          \\frac{dL}{da_i} = -\\partial_2 W[S_i, x^*] \\cdot p .

The same construction for the discrete geodesic gives the derivatives of the inner shapes with
respect to the end points.
"""
from __future__ import annotations

import numpy as np
import torch

from ..linalg import KKTSolver
from ..mesh.geometry import vertex_areas
from ..mesh.rigid import rigid_constraints, rigid_pivots
from ..shell import DiscreteShell
from ._step import NewtonSettings, validate_weights
from .means import elastic_average
from .network import ShellNetwork
from .paths import geodesic, path_network

__all__ = ["elastic_average_diff", "geodesic_diff", "adjoint_solve"]


def adjoint_solve(net: ShellNetwork, x: torch.Tensor, rhs: torch.Tensor, backend: str = "auto") -> torch.Tensor:
    """Solve ``H p = rhs`` for the Hessian of ``net`` at its minimiser ``x (num_free, V, 3)``,
    with ``p`` free of rigid motion for every free shape (KKT). Returns ``p`` shaped like ``x``.

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import adjoint_solve, geodesic, path_network
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> x = geodesic(shell, verts, end, steps=2).path[1:-1]  # the minimiser (1, 42, 3)
    >>> p = adjoint_solve(path_network(shell, verts, end, steps=2), x, torch.ones_like(x))
    >>> tuple(p.shape), bool(torch.isfinite(p).all())
    ((1, 42, 3), True)
    """
    import scipy.sparse as sp

    H = net.hessian(x)
    xs = x.detach().cpu().numpy()
    nv = x.shape[1]
    faces = net.shell.faces
    Cs, piv = [], []
    for i in range(x.shape[0]):
        m = vertex_areas(x[i], faces).cpu().numpy()
        Cs.append(rigid_constraints(xs[i], m))
        piv.append(rigid_pivots(xs[i]) + 3 * nv * i)
    C = sp.block_diag(Cs, format="csr")
    p, _ = KKTSolver(H, C, np.concatenate(piv), backend=backend).solve(rhs.detach().reshape(-1).cpu().numpy())
    return torch.as_tensor(p.reshape(x.shape), dtype=x.dtype, device=x.device)


class _ElasticAverageFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, shapes, weights, shell, settings, init):
        res = elastic_average(shell, shapes.detach(), weights.detach(), init=init, settings=settings)
        ctx.shell = shell
        ctx.save_for_backward(shapes, weights, res.x)
        return res.x.to(shapes.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        shapes, weights, x = ctx.saved_tensors
        shell = ctx.shell
        w = weights.detach().to(torch.float64)
        sh = shapes.detach().to(torch.float64)
        net = ShellNetwork(shell, sh, 1, [(1 + i, 0, float(w[i])) for i in range(sh.shape[0])])
        p = adjoint_solve(net, x[None], grad_out.to(torch.float64)[None])[0]
        gs = gw = None
        if ctx.needs_input_grad[0]:
            gs = torch.stack([-w[i] * shell.hvp(sh[i], x, p, block="rd") for i in range(sh.shape[0])])
            gs = gs.to(shapes.dtype)
        if ctx.needs_input_grad[1]:
            g2 = shell.grad_deformed(sh, x.expand_as(sh))  # (N, V, 3)
            gw = -(g2 * p).sum((-1, -2)).to(weights.dtype)
        return gs, gw, None, None, None


def elastic_average_diff(shell: DiscreteShell, shapes: torch.Tensor, weights: torch.Tensor | None = None,
                         settings: NewtonSettings | None = None, init: torch.Tensor | None = None) -> torch.Tensor:
    """Elastic average as a differentiable function of the inputs and the weights.

    Parameters
    ----------
    shell : DiscreteShell
    shapes : (N, V, 3) float tensor (may require grad)
    weights : (N,) float tensor (may require grad), default ones
    settings : NewtonSettings (the forward solve; tighten ``tol`` for accurate gradients)
    init : (V, 3), optional initial guess

    Returns
    -------
    (V, 3) tensor; ``backward`` uses one adjoint KKT solve.

    Examples
    --------
    >>> import torch
    >>> from shellfit.geodesic import elastic_average_diff
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> shapes = torch.stack([verts, end]).requires_grad_(True)
    >>> x = elastic_average_diff(shell, shapes)
    >>> x[:, 2].pow(2).sum().backward()
    >>> tuple(shapes.grad.shape), bool(shapes.grad.abs().sum() > 0)
    ((2, 42, 3), True)
    """
    if weights is None:
        weights = torch.ones(shapes.shape[0], dtype=shapes.dtype, device=shapes.device)
    validate_weights(weights, shapes.shape[0])
    return _ElasticAverageFn.apply(shapes, weights, shell, settings, init)


class _GeodesicFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, start, end, shell, steps, settings, init):
        res = geodesic(shell, start.detach(), end.detach(), steps, init=init, settings=settings)
        ctx.shell, ctx.steps = shell, steps
        ctx.save_for_backward(res.path)
        return res.path.to(start.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        (path,) = ctx.saved_tensors
        shell, K = ctx.shell, ctx.steps
        go = grad_out.to(torch.float64)
        ga, gb = go[0].clone(), go[K].clone()
        if K > 1:
            net = path_network(shell, path[0], path[K], K)
            p = adjoint_solve(net, path[1:-1], go[1:-1])  # (K-1, V, 3)
            # G_1 depends on the start through K d2W[start, s_1]; G_{K-1} on the end through K d1W[s_{K-1}, end]
            ga = ga - K * shell.hvp(path[0], path[1], p[0], block="rd")
            gb = gb - K * shell.hvp(path[K - 1], path[K], p[-1], block="dr")
        return ga.to(grad_out.dtype), gb.to(grad_out.dtype), None, None, None, None


def geodesic_diff(shell: DiscreteShell, start: torch.Tensor, end: torch.Tensor, steps: int,
                  settings: NewtonSettings | None = None, init="linear") -> torch.Tensor:
    """Discrete geodesic path ``(K + 1, V, 3)`` as a differentiable function of its end points.

    The inner shapes satisfy ``grad E_K = 0``; ``backward`` solves one adjoint KKT system with the
    block-tridiagonal path Hessian and maps it to the end points through the mixed Hessians
    ``d1 d2 W[start, s_1]`` and ``d1 d2 W[s_{K-1}, end]`` (gauge: no rigid motion of the inner shapes).

    Examples
    --------
    >>> from shellfit.geodesic import geodesic_diff, path_energy
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> end = end.requires_grad_()
    >>> path = geodesic_diff(shell, verts, end, steps=2)  # (3, 42, 3), differentiable in the ends
    >>> path_energy(shell, path).backward()
    >>> tuple(path.shape), tuple(end.grad.shape), bool(end.grad.abs().sum() > 0)
    ((3, 42, 3), (42, 3), True)
    """
    return _GeodesicFn.apply(start, end, shell, steps, settings, init)

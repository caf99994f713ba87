r"""The Shell PGA submanifold ``M_J`` as a function of its weights: the one implementation.

``M_J`` is the set of weighted elastic averages of the anchors ``A = {mean, p_+1, p_-1, ...,
p_+J, p_-J}`` of a fitted :class:`~shellfit.stats.ShellPGA` (Heeren, Zhang, Rumpf, Smith 2018),

.. math:: x(w) = \operatorname{argmin}_x \sum_a w_a W[A_a, x], \qquad w \in \Delta^{2J} .

:class:`Submanifold` evaluates ``x(w)`` (:meth:`~Submanifold.point`, Newton warm started from a
guess), its weight Jacobian by implicit differentiation (:meth:`~Submanifold.jacobian`),

.. math:: H \, \frac{\partial x}{\partial w_a} = -\partial_2 W[A_a, x], \qquad
          H = \sum_a w_a \partial_2^2 W[A_a, x],

solved under the six rigid-motion constraints of ``x`` (one sparse KKT factorisation for all
``2J + 1`` columns; cached at the vertices of the simplex, e.g. the mean), and a differentiable
version for autograd (:meth:`~Submanifold.differentiable`, the implicit adjoint of
:func:`shellfit.geodesic.elastic_average_diff`). ``x(c w) = x(w)`` for ``c > 0``, so
``(dx/dw) w = 0``.

:class:`~shellfit.stats.ShellPGALayer`, :meth:`ShellPGA.submanifold_point
<shellfit.stats.ShellPGA.submanifold_point>`, the projection of :meth:`ShellPGA.project
<shellfit.stats.ShellPGA.project>` and the shape-space fits of :mod:`shellfit.fitting.shape_space`
all evaluate ``M_J`` through this class.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["Submanifold"]


class Submanifold:
    """``w (N,) -> x(w) (V, 3)`` for anchors ``(N, V, 3)`` (see the module docstring).

    Parameters
    ----------
    shell : DiscreteShell, the model's energy ``W``
    anchors : (N, V, 3) float64 tensor
    settings : NewtonSettings, optional, of the elastic averages

    Examples
    --------
    >>> import torch
    >>> from shellfit.mesh import bend_cylinder, cylinder
    >>> from shellfit.stats import ShellPGA
    >>> pipe, faces = cylinder(6, 4, length=1.0)
    >>> model = ShellPGA(eta=1e-2, steps=2).fit(torch.stack([bend_cylinder(pipe, a) for a in (-0.5, 0.1, 0.5)]), faces)
    >>> sub = model.submanifold(1)  # anchors (mean, p+1, p-1)
    >>> x = sub.point([0.5, 0.5, 0.0])
    >>> J = sub.jacobian([0.5, 0.5, 0.0], x)  # dx/dw, (3V, 3)
    >>> tuple(x.shape), J.shape, bool(abs(J @ [0.5, 0.5, 0.0]).max() < 1e-8)  # x(c w) = x(w)
    ((24, 3), (72, 3), True)
    """

    def __init__(self, shell, anchors: torch.Tensor, settings=None):
        from shellfit.geodesic import NewtonSettings

        anchors = torch.as_tensor(anchors, dtype=torch.float64)
        if anchors.dim() != 3 or anchors.shape[-1] != 3:
            raise ValueError(f"anchors: expected (N, V, 3), got shape {tuple(anchors.shape)}")
        self.shell = shell
        self.anchors = anchors.detach()
        self.settings = NewtonSettings(tol=1e-7, max_iter=30) if settings is None else settings
        self.evaluations = 0
        self._vertex_jacobians: dict = {}  # simplex vertex a -> (dx/dw (3V, N), KKT factor) at x = anchor a
        self.last_factor = None  # the KKT factorisation of the last jacobian() (see there)

    @property
    def num_weights(self) -> int:
        return int(self.anchors.shape[0])

    def validate(self, w, name: str = "weights") -> np.ndarray:
        """``w`` as non-negative weights ``(N,)`` summing to one; ValueError naming ``name`` otherwise."""
        w = np.asarray(w, dtype=np.float64).reshape(-1)
        if w.shape[0] != self.num_weights or not np.all(np.isfinite(w)) or (w < -1e-12).any() or w.sum() <= 0:
            raise ValueError(f"{name}: expected {self.num_weights} non-negative finite weights, got {w.tolist()}")
        return np.maximum(w, 0.0) / w.sum()

    def linear_guess(self, w) -> torch.Tensor:
        """``A_0 + sum_a w_a (A_a - A_0)``, the linear start of an average, ``(V, 3)``."""
        w = torch.as_tensor(np.asarray(w, dtype=np.float64))
        return self.anchors[0] + torch.einsum("a,avk->vk", w / w.sum(), self.anchors - self.anchors[0])

    def point(self, w, init: torch.Tensor | None = None) -> torch.Tensor:
        """``x(w) (V, 3)``, warm started from ``init`` (default :meth:`linear_guess`)."""
        from shellfit.geodesic import elastic_average

        w = np.asarray(w, dtype=np.float64)
        if int((w > 0).sum()) == 1:  # a vertex of the simplex: the average is that anchor itself
            return self.anchors[int(w.argmax())].clone()
        if init is None:
            init = self.linear_guess(w)
        self.evaluations += 1
        return elastic_average(self.shell, self.anchors, torch.as_tensor(w), init=init,
                               settings=self.settings).x.detach()

    def differentiable(self, w: torch.Tensor, init: torch.Tensor | None = None) -> torch.Tensor:
        """``x(w)`` carrying gradients with respect to ``w (N,)`` (implicit adjoint), ``(V, 3)``."""
        from shellfit.geodesic import elastic_average_diff

        self.evaluations += 1
        return elastic_average_diff(self.shell, self.anchors, w, settings=self.settings, init=init)

    def jacobian(self, w, x: torch.Tensor) -> np.ndarray:
        """``dx/dw (3V, N)`` at ``x = x(w)`` (rigid-free gauge), one sparse KKT factorisation.

        At a vertex of the simplex (``x`` is that anchor) the result depends on the model only and
        is cached: every fit started from the mean reuses it. The factorised KKT system (the
        averages' Newton matrix at ``x``, a :class:`~shellfit.linalg.KKTSolver`) is kept as
        ``last_factor`` for callers that correct nearby points with it."""
        w = np.asarray(w, dtype=np.float64)
        active = np.flatnonzero(w > 0)
        if active.size == 1:
            a = int(active[0])
            if a not in self._vertex_jacobians:
                self._vertex_jacobians[a] = (self._jacobian(w, self.anchors[a]), self.last_factor)
            J, self.last_factor = self._vertex_jacobians[a]
            return J
        return self._jacobian(w, x)

    def _jacobian(self, w: np.ndarray, x: torch.Tensor) -> np.ndarray:
        from shellfit.linalg import KKTSolver
        from shellfit.mesh import rigid_constraints, rigid_pivots, vertex_areas

        active = np.flatnonzero(w > 0)
        H = None
        for a in active:  # sum_a w_a d2^2 W[A_a, x], one native assembly per active anchor
            Ha = self.shell.hessian(self.anchors[a], x, "dd")
            H = float(w[a]) * Ha if H is None else H + float(w[a]) * Ha
        xs = x.numpy()
        C = rigid_constraints(xs, vertex_areas(x, self.shell.faces).numpy())
        kkt = KKTSolver(H, C, rigid_pivots(xs))
        self.last_factor = kkt
        B = self.shell.grad_deformed(self.anchors, x.expand_as(self.anchors)).reshape(self.num_weights, -1)
        return np.stack([kkt.solve(-B[a].numpy())[0] for a in range(self.num_weights)], 1)

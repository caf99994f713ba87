"""``torch.nn.Module`` views of fitted models: model coordinates -> vertices, differentiable.

Each layer holds the model's arrays as buffers and takes every variable in ``forward`` (the
``SMPLLayer`` pattern): use them inside optimisation loops (fitting to data, model-constrained
editing) where gradients with respect to the coordinates are needed.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from shellfit.geodesic import NewtonSettings

from .submanifold import Submanifold

__all__ = ["LinearShapeLayer", "ShellPGALayer", "model_layer"]


class LinearShapeLayer(nn.Module):
    """``z (..., J) -> mean + sum_j z_j sqrt(lambda_j) m_j``, ``(..., V, 3)`` for
    :class:`~shellfit.stats.EuclideanPCA` and :class:`~shellfit.stats.ShellPCA` (linear, exact
    gradients). ``z`` is in standard deviations; ``J`` may be smaller than the stored modes.

    Examples
    --------
    >>> from shellfit.mesh import grid
    >>> from shellfit.stats import EuclideanPCA, LinearShapeLayer
    >>> sheet, faces = grid(3, 4)
    >>> wave = torch.zeros_like(sheet); wave[:, 2] = torch.sin(3.0 * sheet[:, 0])
    >>> model = EuclideanPCA(align=False).fit(torch.stack([sheet + a * wave for a in (0.0, 0.2, 0.5)]), faces)
    >>> layer = LinearShapeLayer(model)
    >>> z = torch.tensor([0.5], dtype=torch.float64, requires_grad=True)
    >>> out = layer(z)
    >>> bool(torch.allclose(out, model.shape(z.detach()))), tuple(torch.autograd.grad(out.sum(), z)[0].shape)
    (True, (1,))
    """

    def __init__(self, model, n_modes: int | None = None):
        super().__init__()
        j = model.n_modes if n_modes is None else int(n_modes)
        if not 0 <= j <= model.modes.shape[0]:
            raise ValueError(f"n_modes: expected 0 <= n_modes <= {model.modes.shape[0]}, got {j}")
        self.register_buffer("mean", model.mean.detach().clone())
        sd = torch.sqrt(torch.as_tensor(np.asarray(model.eigenvalues[:j]), dtype=torch.float64))
        self.register_buffer("basis", model.modes[:j].detach() * sd[:, None, None])  # (J, V, 3)
        self.register_buffer("faces", model.faces.clone())

    @property
    def n_modes(self) -> int:
        return int(self.basis.shape[0])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if z.shape[-1] != self.n_modes:
            raise ValueError(f"z: expected last dimension {self.n_modes}, got shape {tuple(z.shape)}")
        return self.mean.to(z.dtype) + torch.einsum("...j,jvk->...vk", z, self.basis.to(z.dtype))


class ShellPGALayer(nn.Module):
    """``weights (2J + 1,) -> point of the submanifold M_J`` of a :class:`~shellfit.stats.ShellPGA`.

    The output is the weighted elastic average of the anchors ``{mean, p_+1, p_-1, ...}``;
    gradients with respect to the weights come from the implicit adjoint of the elastic average
    (:meth:`shellfit.stats.submanifold.Submanifold.differentiable`, the one implementation of
    ``M_J``). Pass ``softmax=True`` to feed unconstrained logits instead of simplex weights.

    Examples
    --------
    >>> from shellfit.mesh import bend_cylinder, cylinder
    >>> from shellfit.stats import ShellPGA, ShellPGALayer
    >>> pipe, faces = cylinder(6, 4, length=1.0)
    >>> model = ShellPGA(eta=1e-2, steps=2).fit(torch.stack([bend_cylinder(pipe, a) for a in (-0.5, 0.1, 0.5)]), faces)
    >>> layer = ShellPGALayer(model, n_modes=1)  # weights of the anchors (mean, p+1, p-1)
    >>> w = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    >>> layer.n_weights, bool(torch.allclose(layer(w), model.mean, atol=1e-6))
    (3, True)
    """

    def __init__(self, model, n_modes: int | None = None, softmax: bool = False):
        super().__init__()
        j = model.n_modes if n_modes is None else int(n_modes)
        self.register_buffer("anchors", model.anchors(j).detach().clone())  # (2J+1, V, 3)
        self.register_buffer("faces", model.faces.clone())
        self.shell = model.shell
        self.softmax = bool(softmax)
        self.submanifold = Submanifold(self.shell, self.anchors, NewtonSettings())

    @property
    def n_weights(self) -> int:
        return int(self.anchors.shape[0])

    def forward(self, weights: torch.Tensor) -> torch.Tensor:
        if weights.shape != (self.n_weights,):
            raise ValueError(f"weights: expected shape ({self.n_weights},), got {tuple(weights.shape)}")
        w = torch.softmax(weights, 0) if self.softmax else weights
        self.submanifold.anchors = self.anchors.detach()  # the buffer (moved with the module)
        return self.submanifold.differentiable(w)


def model_layer(model, n_modes: int | None = None, **kwargs) -> nn.Module:
    """The ``nn.Module`` view of any fitted model (:class:`LinearShapeLayer` or :class:`ShellPGALayer`).

    Examples
    --------
    >>> from shellfit.mesh import grid
    >>> from shellfit.stats import EuclideanPCA, model_layer
    >>> plate, faces = grid(3, 3)
    >>> model = EuclideanPCA().fit(torch.stack([plate, 1.2 * plate, 1.5 * plate]), faces)
    >>> type(model_layer(model)).__name__
    'LinearShapeLayer'
    """
    if model.kind == "pga":
        return ShellPGALayer(model, n_modes, **kwargs)
    return LinearShapeLayer(model, n_modes)

r"""Robust losses for least squares, as functions of the squared residual norm, with IRLS weights.

A residual block returns groups ``r_g`` (e.g. one 3-vector per marker); the objective of the block
is ``sum_g rho(s_g)`` with ``s_g = |r_g|^2``. Iteratively reweighted least squares (IRLS) replaces
``rho`` at the current point by the quadratic with the same slope,

.. math:: w_g = \rho'(s_g), \qquad \nabla_x \sum_g \rho(s_g) = 2 \sum_g w_g J_g^\top r_g,

so that the Gauss-Newton matrix of the block is ``2 sum_g w_g J_g^T J_g``. For Geman-McClure
``rho`` is concave in ``s``, so the IRLS quadratic majorises it and a step that lowers the quadratic
lowers the robust objective (Black & Rangarajan 1996). The values are those of
:mod:`shellfit.fitting.losses` (``geman_mcclure`` in its three scalings, ``huber``):

=================  ===========================================  =====================================
kind, scale        ``rho(s)``                                   ``w(s) = rho'(s)``
=================  ===========================================  =====================================
squared            ``s``                                        ``1``
gm, "sigma2"       ``sigma^2 s / (s + sigma^2)``                ``sigma^4 / (s + sigma^2)^2``
gm, "unit"         ``s / (s + sigma^2)``                        ``sigma^2 / (s + sigma^2)^2``
gm, "barron"       ``2 x / (x + 4)``, ``x = s / sigma^2``       ``8 / (sigma^2 (x + 4)^2)``
huber              ``s/2`` if ``sqrt(s) <= delta`` else         ``1/2`` or ``delta / (2 sqrt s)``
                   ``delta (sqrt(s) - delta/2)``
signed_gm          ``s`` if ``r < 0``, else gm (``scale``)      ``1``, else as gm
=================  ===========================================  =====================================

``signed_gm`` is the one kind that depends on the sign of a scalar residual ``r`` (groups of size 1,
``s = r^2``): quadratic for ``r < 0`` and Geman-McClure for ``r >= 0`` (the clothing term of shape
under clothing: a scan point may not lie inside the body, and is not pulled in from outside). It is
C1 at ``r = 0`` for the "sigma2" scaling (both branches ``~ s``). Its ``rho`` and ``weight`` take the
signed residual as ``sign``; the engine passes it for this kind (:attr:`Robust.signed`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from shellfit.fitting.losses import geman_mcclure, huber

__all__ = ["Robust", "SQUARED"]

_KINDS = ("squared", "gm", "huber", "signed_gm")
_SCALES = ("sigma2", "unit", "barron")


@dataclass(frozen=True)
class Robust:
    """A robust loss of the squared residual norm.

    Attributes
    ----------
    kind : {"squared", "gm", "huber", "signed_gm"}
    sigma : float
        Geman-McClure scale or Huber threshold ``delta`` (> 0; unused for ``"squared"``), in the
        units of the residual.
    scale : {"sigma2", "unit", "barron"}
        Geman-McClure scaling (:func:`shellfit.fitting.losses.geman_mcclure`).
    """

    kind: str = "squared"
    sigma: float = 1.0
    scale: str = "sigma2"

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ValueError(f"kind: expected one of {_KINDS}, got {self.kind!r}")
        if self.scale not in _SCALES:
            raise ValueError(f"scale: expected one of {_SCALES}, got {self.scale!r}")
        if not float(self.sigma) > 0:
            raise ValueError(f"sigma: expected a positive number, got {self.sigma!r}")

    @property
    def signed(self) -> bool:
        """Whether the loss depends on the sign of a scalar residual (``signed_gm``)."""
        return self.kind == "signed_gm"

    def _inside(self, s: torch.Tensor, sign):
        if sign is None or sign.shape != s.shape:
            raise ValueError(f"sign: expected the signed residuals of shape {tuple(s.shape)} for kind "
                             f"'signed_gm', got {None if sign is None else tuple(sign.shape)}")
        return sign < 0

    def rho(self, s: torch.Tensor, sign: torch.Tensor | None = None) -> torch.Tensor:
        """Loss of squared norms ``s (...)`` (non-negative); ``sign (...)``: the signed scalar
        residuals, needed by (and only used for) ``signed_gm``."""
        if self.kind == "squared":
            return s
        r = torch.sqrt(s.clamp_min(0))
        if self.kind == "signed_gm":
            return torch.where(self._inside(s, sign), s, geman_mcclure(r, self.sigma, self.scale))
        if self.kind == "gm":
            return geman_mcclure(r, self.sigma, self.scale)
        return huber(r, self.sigma)

    def weight(self, s: torch.Tensor, sign: torch.Tensor | None = None) -> torch.Tensor:
        """IRLS weight ``rho'(s)`` of squared norms ``s (...)`` (``sign`` as in :meth:`rho`)."""
        sg2 = float(self.sigma) ** 2
        if self.kind == "squared":
            return torch.ones_like(s)
        if self.kind == "signed_gm":
            inside = self._inside(s, sign)
            return torch.where(inside, torch.ones_like(s), Robust("gm", self.sigma, self.scale).weight(s))
        if self.kind == "gm":
            if self.scale == "sigma2":
                return sg2 * sg2 / (s + sg2) ** 2
            if self.scale == "unit":
                return sg2 / (s + sg2) ** 2
            return 8.0 / (sg2 * (s / sg2 + 4.0) ** 2)
        d = float(self.sigma)
        r = torch.sqrt(s.clamp_min(0))
        return torch.where(r <= d, torch.full_like(s, 0.5), d / (2.0 * r.clamp_min(1e-300)))


SQUARED = Robust()

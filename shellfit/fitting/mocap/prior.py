r"""A Gaussian pose prior learned from fitted motion (stage II of the motion-capture fit).

The local joint rotations (axis-angles of the non-root joints) of the frames of other fits are summarised
by their mean :math:`\mu` and covariance :math:`\Sigma` (MoSh's pose prior is a mixture of such Gaussians
learned from CMU fits, Loper et al. 2014, Sec. 4). A joint that the markers of one frame hold only loosely
(a thigh's twist with its one marker held out, the hand's flexion with one of its three markers out) is
then pulled to what it usually is *given the other joints*, not to zero:

.. math:: E(\theta) = (\theta - \mu)^\top (\Sigma + s^2 I)^{-1} (\theta - \mu) = |W(\theta - \mu)|^2,
          \qquad W^\top W = (\Sigma + s^2 I)^{-1},

with ``s`` (``min_std``) a floor on every direction's spread (the folded joints, never turned in the
fits, and directions the training frames did not explore). Only local rotations of non-root joints enter,
so the prior is invariant to the body's global rotation and translation. A prior over a subset of the
joints (the reduced tree of a :class:`~shellfit.fitting.mocap.body.MarkerBody`) is the Gaussian's
marginal: the sub-blocks of :math:`\mu` and :math:`\Sigma` (:meth:`GaussianPosePrior.restrict`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

__all__ = ["GaussianPosePrior", "combine_gaussians", "learn_pose_prior"]


@dataclass(frozen=True)
class GaussianPosePrior:
    """Mean and covariance of local joint axis-angles (radians).

    Attributes
    ----------
    joint_names : tuple of str, length J
    mean : (J, 3) float64 array
    cov : (3 J, 3 J) float64 array
        Covariance of the flattened axis-angles (joint-major).
    frames : int
        Training frames.
    """

    joint_names: tuple
    mean: np.ndarray
    cov: np.ndarray
    frames: int

    def restrict(self, joint_names, min_std: float = 0.05, dtype=torch.float64):
        """Mean and whitening factor of the marginal over ``joint_names``.

        Parameters
        ----------
        joint_names : sequence of str, length K
            Each one of :attr:`joint_names` (ValueError naming the missing ones).
        min_std : float
            Floor ``s > 0`` (radians) added as ``s^2 I`` to the covariance.

        Returns
        -------
        mean : (3 K,) float tensor
        factor : (3 K, 3 K) float tensor
            Upper-triangular ``W`` with ``W^T W = (Sigma_K + s^2 I)^{-1}``.
        """
        if not min_std > 0:
            raise ValueError(f"min_std: expected a positive number, got {min_std!r}")
        names = list(self.joint_names)
        missing = [n for n in joint_names if n not in names]
        if missing:
            raise ValueError(f"joint_names: {missing} are not in the prior's {len(names)} joints")
        idx = np.array([3 * names.index(n) + k for n in joint_names for k in range(3)], dtype=np.int64)
        cov = torch.as_tensor(self.cov[np.ix_(idx, idx)], dtype=torch.float64)
        cov = cov + float(min_std) ** 2 * torch.eye(len(idx), dtype=torch.float64)
        L = torch.linalg.cholesky(torch.cholesky_inverse(torch.linalg.cholesky(cov)))   # P = L L^T
        mean = torch.as_tensor(self.mean.reshape(-1)[idx], dtype=torch.float64)
        return mean.to(dtype), L.T.contiguous().to(dtype)

    def energy(self, pose: torch.Tensor, joint_names, min_std: float = 0.05) -> torch.Tensor:
        """``|W (theta - mu)|^2`` of poses ``(..., K, 3)`` over ``joint_names`` (:meth:`restrict`): ``(...)``."""
        mean, W = self.restrict(joint_names, min_std, pose.dtype)
        x = pose.reshape(*pose.shape[:-2], -1) - mean
        return ((x @ W.T) ** 2).sum(-1)

    def save(self, path) -> None:
        """Write an ``.npz`` (``joint_names``, ``mean``, ``cov``, ``frames``)."""
        np.savez(Path(path), joint_names=np.array(self.joint_names), mean=self.mean, cov=self.cov,
                 frames=np.int64(self.frames))

    @classmethod
    def load(cls, path) -> "GaussianPosePrior":
        """Read a file written by :meth:`save`."""
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"path: no pose prior file {p}")
        z = np.load(p)
        return cls(tuple(str(n) for n in z["joint_names"]), z["mean"], z["cov"], int(z["frames"]))


def learn_pose_prior(poses, joint_names) -> GaussianPosePrior:
    """Mean and covariance of fitted poses.

    Parameters
    ----------
    poses : (N, J, 3) float array/tensor, or a sequence of them (stacked along the frames)
        Local axis-angles (e.g. :attr:`MocapFit.pose` of fits of *other* sequences than the one the prior
        will be used on).
    joint_names : sequence of str, length J

    Returns
    -------
    GaussianPosePrior
    """
    parts = poses if isinstance(poses, (list, tuple)) else [poses]
    x = np.concatenate([np.asarray(p.detach().cpu() if isinstance(p, torch.Tensor) else p, dtype=np.float64)
                        for p in parts], 0)
    names = tuple(str(n) for n in joint_names)
    if x.ndim != 3 or x.shape[1:] != (len(names), 3) or x.shape[0] < 2:
        raise ValueError(f"poses: expected shape (N >= 2, {len(names)}, 3), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("poses: expected finite values")
    flat = x.reshape(x.shape[0], -1)
    mean = flat.mean(0)
    cov = np.cov(flat, rowvar=False)
    return GaussianPosePrior(names, mean.reshape(-1, 3), 0.5 * (cov + cov.T), int(x.shape[0]))


def combine_gaussians(parts) -> tuple | None:
    r"""One Gaussian energy for a weighted sum of them (a product of Gaussians):

    .. math:: \sum_i w_i |W_i (\theta - \mu_i)|^2 = |W (\theta - \mu)|^2 + c, \qquad
              W^\top W = H = \sum_i w_i W_i^\top W_i, \quad \mu = H^{-1} \sum_i w_i W_i^\top W_i \mu_i .

    Parameters
    ----------
    parts : sequence of (mean (n,) float tensor, factor (n, n) float tensor, weight float)
        Terms ``w_i |W_i (theta - mu_i)|^2`` (:meth:`GaussianPosePrior.restrict`); terms of weight 0 are dropped.

    Returns
    -------
    (mean (n,) float tensor, factor (n, n) float tensor) or None
        ``mu`` and an upper-triangular ``W`` (the constant ``c`` is dropped); None when no term has a positive
        weight. ValueError (naming ``parts``) for mismatched shapes or a negative weight.
    """
    parts = [(torch.as_tensor(m), torch.as_tensor(W), float(w)) for m, W, w in parts]
    if any(not w >= 0 for _, _, w in parts):
        raise ValueError(f"parts: expected non-negative weights, got {[w for _, _, w in parts]}")
    parts = [p for p in parts if p[2] > 0]
    if not parts:
        return None
    n = parts[0][0].shape[0]
    if any(m.shape != (n,) or W.shape != (n, n) for m, W, _ in parts):
        raise ValueError(f"parts: expected means ({n},) and factors ({n}, {n}), got "
                         f"{[(tuple(m.shape), tuple(W.shape)) for m, W, _ in parts]}")
    if len(parts) == 1:
        m, W, w = parts[0]
        return m, W * w ** 0.5
    H = sum(w * W.T @ W for _, W, w in parts)
    b = sum(w * W.T @ (W @ m) for m, W, w in parts)
    L = torch.linalg.cholesky(0.5 * (H + H.T))
    mean = torch.cholesky_solve(b[:, None], L)[:, 0]
    return mean, L.T.contiguous()

"""Rotation parameterisations used by the body layer, in torch.

Conventions: rotation matrices act on column vectors (``x' = R x``); axis-angle vectors are
``theta * axis`` with ``theta`` in radians, right-handed; the 6D representation is the first two
*columns* of the matrix (Zhou et al., "On the Continuity of Rotation Representations in Neural
Networks", CVPR 2019), flattened as ``(c1x, c1y, c1z, c2x, c2y, c2z)``. Quaternions are ``(x, y, z, w)``.
"""
from __future__ import annotations

import torch

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "quaternion_multiply",
    "special_procrustes",
    "to_rotation_matrix",
    "skew",
    "left_jacobian",
    "right_jacobian_inverse",
]

_SMALL = 1e-6


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    r"""Rodrigues' formula, smooth (and twice differentiable) at the zero rotation.

    .. math:: R = I + \frac{\sin\theta}{\theta} K + \frac{1 - \cos\theta}{\theta^2} K^2,
              \quad K = [a]_\times,\ \theta = |a|

    The two coefficients switch to their Taylor series below ``theta^2 = 1e-6``.

    Parameters
    ----------
    aa : (..., 3) float tensor
        Axis-angle vectors (radians).

    Returns
    -------
    (..., 3, 3) float tensor

    Examples
    --------
    >>> import math
    >>> R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    >>> [round(x, 6) + 0.0 for x in (R @ torch.tensor([1.0, 0.0, 0.0])).tolist()]
    [0.0, 1.0, 0.0]
    """
    if aa.shape[-1] != 3:
        raise ValueError(f"aa: expected shape (..., 3), got {tuple(aa.shape)}")
    t2 = (aa * aa).sum(-1)                                   # (...)
    small = t2 < _SMALL
    t2_safe = torch.where(small, torch.ones_like(t2), t2)
    t = t2_safe.sqrt()
    a = torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - torch.cos(t)) / t2_safe)
    K = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def skew(v: torch.Tensor) -> torch.Tensor:
    """The cross-product matrices ``[v]_x (..., 3, 3)`` of vectors ``v (..., 3)``: ``[v]_x w = v x w``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(v.shape + (3,))


def left_jacobian(aa: torch.Tensor) -> torch.Tensor:
    r"""Left Jacobian of SO(3), ``exp(a + delta) ~ exp([J_l(a) delta]_x) exp(a)``.

    .. math:: J_l(a) = I + \frac{1 - \cos t}{t^2} K + \frac{t - \sin t}{t^3} K^2, \quad K = [a]_\times,\ t = |a|

    The coefficients switch to their Taylor series below ``t^2 = 1e-6`` (``J_l(0) = I``).

    Parameters
    ----------
    aa : (..., 3) float tensor
        Axis-angle vectors ``a = t * axis`` (radians), as :func:`~shellfit.body.rotations.axis_angle_to_matrix`.

    Returns
    -------
    (..., 3, 3) float tensor
        ``J_l(a)``: maps a change ``delta`` of the axis-angle to the world-frame rotation increment it
        causes (the rotation rate, as the marker body's skinning Jacobian uses it).
    """
    t2 = (aa * aa).sum(-1)
    small = t2 < 1e-6
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = t2s.sqrt()
    a = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t2s * t))
    K = skew(aa)
    return torch.eye(3, dtype=aa.dtype, device=aa.device) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def right_jacobian_inverse(v: torch.Tensor) -> torch.Tensor:
    r"""Inverse right Jacobian of SO(3) at axis-angle vectors ``v (..., 3)``: the derivative of
    the local retraction ``log(exp(v) exp(d)) = v + Jr^{-1}(v) d + O(|d|^2)``,

    .. math::
        J_r^{-1}(v) = I + \tfrac12 [v]_\times + \Big(\frac{1}{\theta^2} - \frac{1 + \cos\theta}
        {2 \theta \sin\theta}\Big) [v]_\times^2, \qquad \theta = |v| < \pi

    (the bracket ``-> 1/12`` as ``theta -> 0``, series below ``1e-3``). Returns ``(..., 3, 3)``.
    """
    th = v.norm(dim=-1)
    small = th < 1e-3
    ts = torch.where(small, torch.ones_like(th), th)
    c = torch.where(small, 1.0 / 12.0 + th * th / 720.0,
                    1.0 / (ts * ts) - (1.0 + torch.cos(ts)) / (2.0 * ts * torch.sin(ts)))
    K = skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    return eye + 0.5 * K + c[..., None, None] * (K @ K)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``(x, y, z, w)`` of rotation matrices (Shepperd's branch on the largest term).

    Parameters
    ----------
    R : (..., 3, 3) float tensor
        Rotation matrices (orthonormal, det +1; not checked).

    Returns
    -------
    (..., 4) float tensor, ``w >= 0`` is not enforced (sign is arbitrary).
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cand = torch.stack([
        torch.stack([1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 1, 0] + m[..., 0, 1],
                     m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
        torch.stack([m[..., 1, 0] + m[..., 0, 1], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                     m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1], 1 + tr], -1),
    ], -2)                                                   # (..., 4, 4), row k has 4 q_k q
    diag = torch.stack([cand[..., 0, 0], cand[..., 1, 1], cand[..., 2, 2], cand[..., 3, 3]], -1)
    k = diag.argmax(-1)                                      # (...)
    q = torch.gather(cand, -2, k[..., None, None].expand(k.shape + (1, 4))).squeeze(-2)
    return q / q.norm(dim=-1, keepdim=True)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of (not necessarily unit) quaternions ``(x, y, z, w)``.

    Parameters
    ----------
    q : (..., 4) float tensor
        Quaternions, scalar last; any nonzero length (normalised first).

    Returns
    -------
    (..., 3, 3) float tensor
    """
    q = q / q.norm(dim=-1, keepdim=True)
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def quaternion_multiply(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``p q`` of quaternions ``(x, y, z, w)``, shapes ``(..., 4)`` broadcast."""
    px, py, pz, pw = p.unbind(-1)
    qx, qy, qz, qw = q.unbind(-1)
    return torch.stack([
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
        pw * qw - px * qx - py * qy - pz * qz,
    ], -1)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (angle in [0, pi]) of rotation matrices, via the quaternion.

    Parameters
    ----------
    R : (..., 3, 3) float tensor
        Rotation matrices.

    Returns
    -------
    (..., 3) float tensor
        Rotation axis times angle (radians); the zero vector for the identity.

    Examples
    --------
    >>> aa = torch.tensor([0.1, -0.2, 0.3])
    >>> bool(torch.allclose(matrix_to_axis_angle(axis_angle_to_matrix(aa)), aa, atol=1e-6))
    True
    """
    q = matrix_to_quaternion(R)
    q = torch.where(q[..., 3:] < 0, -q, q)
    s = q[..., :3].norm(dim=-1)
    angle = 2.0 * torch.atan2(s, q[..., 3])
    scale = torch.where(s < 1e-12, 2.0 * torch.ones_like(s), angle / s.clamp_min(1e-12))
    return q[..., :3] * scale[..., None]


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from the 6D representation by Gram-Schmidt (Zhou et al. 2019).

    Parameters
    ----------
    d6 : (..., 6) float tensor
        Two 3-vectors, the (unnormalised) first and second columns.

    Returns
    -------
    (..., 3, 3) float tensor whose columns are ``b1, b2, b1 x b2``.

    Examples
    --------
    >>> rot6d_to_matrix(torch.tensor([2.0, 0, 0, 1, 1, 0])).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    if d6.shape[-1] != 6:
        raise ValueError(f"d6: expected shape (..., 6), got {tuple(d6.shape)}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], -1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """The 6D representation (first two columns) of ``(..., 3, 3)`` matrices, shape ``(..., 6)``.
    Examples
    --------
    >>> matrix_to_rot6d(torch.eye(3)).tolist()
    [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    """
    return torch.cat([R[..., :, 0], R[..., :, 1]], -1)


def special_procrustes(M: torch.Tensor) -> torch.Tensor:
    r"""The rotation nearest to ``M`` in Frobenius norm (Schönemann 1966), by SVD.

    .. math:: M = U \Sigma V^T,\quad R = U \operatorname{diag}(1, 1, \det(U V^T)) V^T

    Parameters
    ----------
    M : (..., 3, 3) float tensor
        Any matrices (e.g. a rotation perturbed by noise or by a linear update).

    Returns
    -------
    (..., 3, 3) float tensor
        Rotations, ``det R = +1``.

    Examples
    --------
    >>> R = special_procrustes(2.0 * torch.eye(3))
    >>> bool(torch.allclose(R, torch.eye(3)))
    True
    """
    U, _, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)                                    # (...)
    ones = torch.ones_like(d)
    D = torch.diag_embed(torch.stack([ones, ones, d], -1))
    return U @ D @ Vh


def to_rotation_matrix(rot: torch.Tensor, repr: str = "auto", name: str = "pose") -> torch.Tensor:
    """Convert axis-angle ``(..., 3)``, 6D ``(..., 6)`` or matrices ``(..., 3, 3)`` to matrices.

    Parameters
    ----------
    rot : float tensor
    repr : {"auto", "axis_angle", "rot6d", "matrix"}
        ``"auto"`` reads the trailing shape: ``(..., 3, 3)`` -> matrix, ``(..., 6)`` -> 6D,
        ``(..., 3)`` -> axis-angle.
    name : str
        Argument name used in error messages.

    Returns
    -------
    (..., 3, 3) float tensor

    Examples
    --------
    >>> to_rotation_matrix(torch.zeros(2, 3), "axis_angle").shape
    torch.Size([2, 3, 3])
    """
    if repr == "auto":
        if rot.dim() >= 2 and rot.shape[-2:] == (3, 3):
            repr = "matrix"
        elif rot.shape[-1] == 6:
            repr = "rot6d"
        elif rot.shape[-1] == 3:
            repr = "axis_angle"
        else:
            raise ValueError(f"{name}: cannot infer the rotation representation from shape "
                             f"{tuple(rot.shape)}; expected (..., 3), (..., 6) or (..., 3, 3)")
    if repr == "matrix":
        if rot.dim() < 2 or rot.shape[-2:] != (3, 3):
            raise ValueError(f"{name}: expected (..., 3, 3) matrices, got {tuple(rot.shape)}")
        return rot
    if repr == "rot6d":
        return rot6d_to_matrix(rot)
    if repr == "axis_angle":
        return axis_angle_to_matrix(rot)
    raise ValueError(f"repr: expected 'auto', 'axis_angle', 'rot6d' or 'matrix', got {repr!r}")

r"""Robust penalties, data terms and priors for fitting.

Robust penalties act elementwise on residual *magnitudes* ``r`` (any shape):

- :func:`squared`: ``rho(r) = r^2``.
- :func:`geman_mcclure` (Geman & McClure 1987), in three scalings found in the literature:

  ``"unit"`` (Zhang et al. CVPR 2017, Black & Rangarajan 1996), bounded by 1:

  .. math:: \rho(r) = \frac{r^2}{r^2 + \sigma^2}

  ``"sigma2"`` (MoSh, Loper et al. 2014; SMPLify), quadratic ``r^2`` near 0, bounded by ``sigma^2``:

  .. math:: \rho(r) = \frac{\sigma^2 r^2}{r^2 + \sigma^2}

  ``"barron"`` (Barron, CVPR 2019, the ``alpha = -2`` member of the general loss):

  .. math:: \rho(r) = \frac{2 (r/\sigma)^2}{(r/\sigma)^2 + 4}

- :func:`huber`: ``r^2 / 2`` for ``|r| <= delta``, ``delta (|r| - delta / 2)`` beyond.

Data terms return per-point *squared* distances or distances (not reduced) so that any penalty
can be applied; point-to-surface and signed distances find correspondences with libigl
(``igl.point_mesh_squared_distance``, ``igl.signed_distance``) without gradient and then measure
a differentiable distance to the found closest points (barycentric points of the found faces), which
is exact to first order (the closest-point map is stationary) and differentiable in both the
points and the mesh vertices.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "squared",
    "geman_mcclure",
    "huber",
    "robust",
    "point_to_point",
    "closest_points",
    "point_to_surface",
    "signed_distance",
    "marker_residuals",
    "marker_loss",
    "l2_prior",
    "angle_limit_prior",
    "temporal_smoothness",
]

_GM_SCALES = ("unit", "sigma2", "barron")


def _validate_positive(value, name: str) -> float:
    v = float(value)
    if not v > 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def _validate_points(x, name: str, last: int = 3) -> torch.Tensor:
    if not isinstance(x, torch.Tensor) or not x.is_floating_point():
        raise ValueError(f"{name}: expected a float tensor, got {type(x).__name__}")
    if x.dim() < 1 or x.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {tuple(x.shape)}")
    return x


def squared(r: torch.Tensor) -> torch.Tensor:
    """``r^2`` elementwise.

    Parameters
    ----------
    r : (...) float tensor

    Returns
    -------
    (...) float tensor
    """
    return r * r


def geman_mcclure(r: torch.Tensor, sigma: float, scale: str = "unit") -> torch.Tensor:
    r"""Geman–McClure robust penalty, elementwise (see the module docstring for the scalings).

    Parameters
    ----------
    r : (...) float tensor
        Residuals (signed or magnitudes; only ``r^2`` is used).
    sigma : float
        Scale (> 0), in the units of ``r``: residuals well above ``sigma`` stop pulling.
    scale : {"unit", "sigma2", "barron"}
        ``"unit"``: ``r^2/(r^2+sigma^2)``; ``"sigma2"``: ``sigma^2 r^2/(r^2+sigma^2)``;
        ``"barron"``: ``2 (r/sigma)^2 / ((r/sigma)^2 + 4)``.

    Returns
    -------
    (...) float tensor
    """
    s = _validate_positive(sigma, "sigma")
    if scale not in _GM_SCALES:
        raise ValueError(f"scale: expected one of {_GM_SCALES}, got {scale!r}")
    r2 = r * r
    if scale == "unit":
        return r2 / (r2 + s * s)
    if scale == "sigma2":
        return (s * s) * r2 / (r2 + s * s)
    x2 = r2 / (s * s)
    return 2.0 * x2 / (x2 + 4.0)


def huber(r: torch.Tensor, delta: float) -> torch.Tensor:
    r"""Huber penalty: ``r^2/2`` for ``|r| <= delta``, ``delta (|r| - delta/2)`` beyond (C1).

    Parameters
    ----------
    r : (...) float tensor
    delta : float
        Threshold (> 0).

    Returns
    -------
    (...) float tensor
    """
    d = _validate_positive(delta, "delta")
    a = r.abs()
    return torch.where(a <= d, 0.5 * r * r, d * (a - 0.5 * d))


def robust(r: torch.Tensor, kind: str = "squared", sigma: float = 1.0, scale: str = "sigma2") -> torch.Tensor:
    """Apply a named penalty: ``"squared"``, ``"gm"`` (Geman–McClure with ``scale``) or ``"huber"``
    (``delta = sigma``).

    Parameters
    ----------
    r : (...) float tensor
    kind : {"squared", "gm", "huber"}
    sigma : float
    scale : str
        Geman–McClure scaling (see :func:`geman_mcclure`).

    Returns
    -------
    (...) float tensor
    """
    if kind == "squared":
        return squared(r)
    if kind == "gm":
        return geman_mcclure(r, sigma, scale)
    if kind == "huber":
        return huber(r, sigma)
    raise ValueError(f"kind: expected 'squared', 'gm' or 'huber', got {kind!r}")


def point_to_point(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared distances ``|x_i - y_i|^2`` with missing targets (NaN in ``y``) giving 0.

    Parameters
    ----------
    x : (..., N, 3) float tensor
    y : (..., N, 3) float tensor
        NaN rows are missing.

    Returns
    -------
    (..., N) float tensor
    """
    _validate_points(x, "x")
    _validate_points(y, "y")
    if x.shape[-2:] != y.shape[-2:]:
        raise ValueError(f"y: expected (..., {x.shape[-2]}, 3) like x, got {tuple(y.shape)}")
    ok = ~torch.isnan(y).any(-1)
    d = torch.where(ok[..., None], x - torch.nan_to_num(y), torch.zeros_like(x))
    return (d * d).sum(-1)


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(x, dtype=np.float64)


def closest_points(points, verts, faces):
    """Closest points on a triangle mesh (libigl AABB tree), as faces and barycentric coordinates.

    Parameters
    ----------
    points : (N, 3) float array/tensor
    verts : (V, 3) float array/tensor
    faces : (F, 3) int array/tensor

    Returns
    -------
    face : (N,) long tensor
    bary : (N, 3) float64 tensor
        Barycentric coordinates (non-negative, summing to 1) of the closest points.
    sqr_dist : (N,) float64 tensor
    """
    import igl
    P, V = _np(points), _np(verts)
    F = np.ascontiguousarray(faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else faces,
                             dtype=np.int64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {P.shape}")
    d2, tri, c = igl.point_mesh_squared_distance(P, V, F)
    tri = np.asarray(tri, dtype=np.int64).reshape(-1)
    return (torch.from_numpy(tri),) + _bary(c, V, F, tri) + (torch.from_numpy(np.asarray(d2, dtype=np.float64)),)


def _bary(c, V, F, tri):
    import igl
    if len(tri) == 0:
        return (torch.zeros(0, 3, dtype=torch.float64),)
    a, b, d = (np.ascontiguousarray(V[F[tri, k]]) for k in range(3))
    bary = np.asarray(igl.barycentric_coordinates(np.ascontiguousarray(c, dtype=np.float64), a, b, d),
                      dtype=np.float64).reshape(-1, 3)
    bary = np.nan_to_num(bary, nan=1.0 / 3.0).clip(0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-300)
    return (torch.from_numpy(bary),)


def _surface_point(verts: torch.Tensor, faces: torch.Tensor, face: torch.Tensor, bary: torch.Tensor):
    tri = faces.to(verts.device)[face.to(verts.device)]      # (N, 3)
    return (verts[tri] * bary.to(verts)[:, :, None]).sum(1)  # (N, 3)


def point_to_surface(points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor,
                     squared_distance: bool = True) -> torch.Tensor:
    r"""Distance of points to a triangle mesh, differentiable in ``points`` and ``verts``.

    Correspondences (closest face and barycentric point, libigl) are found without gradient; the
    returned value is ``|p - c(verts)|^2`` (or its square root) with ``c = sum_k b_k v_{f_k}``.

    Parameters
    ----------
    points : (N, 3) float tensor
        Query points, in the mesh's units.
    verts : (V, 3) float tensor
        Mesh vertices.
    faces : (F, 3) long tensor
    squared_distance : bool
        Return squared distances (smooth everywhere) rather than distances.

    Returns
    -------
    (N,) float tensor
        Squared or plain distance of each point to its closest point on the mesh.
    """
    _validate_points(points, "points")
    _validate_points(verts, "verts")
    face, bary, _ = closest_points(points, verts, faces)
    c = _surface_point(verts, torch.as_tensor(faces), face, bary)
    d2 = ((points - c) ** 2).sum(-1)
    return d2 if squared_distance else d2.clamp_min(1e-30).sqrt()


def signed_distance(points: torch.Tensor, verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    r"""Signed distance of points to a closed body surface, negative inside.

    The sign comes from the generalised winding number (``igl.signed_distance``, robust to small
    holes), the magnitude ``|p - c(verts)|`` from the closest point as in :func:`point_to_surface`;
    both points and vertices receive gradients (the sign is piecewise constant).

    Parameters
    ----------
    points : (N, 3) float tensor
    verts : (V, 3) float tensor
        A closed (or nearly closed), outward-oriented mesh.
    faces : (F, 3) long tensor

    Returns
    -------
    (N,) float tensor
    """
    import igl
    _validate_points(points, "points")
    _validate_points(verts, "verts")
    P, V = _np(points), _np(verts)
    F = np.ascontiguousarray(torch.as_tensor(faces).cpu().numpy(), dtype=np.int64)
    out = igl.signed_distance(P, V, F)
    s, tri, c = out[0], np.asarray(out[1], dtype=np.int64).reshape(-1), out[2]
    (bary,) = _bary(c, V, F, tri)
    cp = _surface_point(verts, torch.as_tensor(faces), torch.from_numpy(tri), bary)
    mag = ((points - cp) ** 2).sum(-1).clamp_min(1e-30).sqrt()
    sign = torch.from_numpy(np.where(np.asarray(s) < 0, -1.0, 1.0)).to(mag)
    return sign * mag


def marker_residuals(pred: torch.Tensor, obs: torch.Tensor):
    """Marker distances with missing markers masked.

    Parameters
    ----------
    pred : (..., M, 3) float tensor
        Model markers.
    obs : (..., M, 3) float tensor
        Observed markers, NaN where missing.

    Returns
    -------
    dist : (..., M) float tensor
        ``|pred - obs|`` (0 where missing; the gradient there is 0).
    visible : (..., M) bool tensor
    """
    visible = ~torch.isnan(obs).any(-1)
    d2 = point_to_point(pred, obs)
    # sqrt with a safe gradient at 0
    dist = torch.where(d2 > 0, d2.clamp_min(1e-30).sqrt(), torch.zeros_like(d2))
    return dist, visible


def marker_loss(pred: torch.Tensor, obs: torch.Tensor, kind: str = "gm", sigma: float = 0.05,
                scale: str = "sigma2", weights: torch.Tensor | None = None, reduction: str = "sum") -> torch.Tensor:
    r"""Robust marker data term ``sum_{visible} w_m rho(|pred_m - obs_m|)``; NaN markers are skipped.

    Parameters
    ----------
    pred, obs : (..., M, 3) float tensors
        ``obs`` has NaN for missing markers.
    kind : {"gm", "squared", "huber"}
    sigma : float
        Robust scale (data units; 5 cm by default with the ``"sigma2"`` scaling, so that the
        term is ``r^2`` for small residuals and a swapped label costs at most ``sigma^2``).
    scale : str
    weights : (M,) float tensor or None
    reduction : {"sum", "mean"}
        ``"mean"`` divides by the number of visible markers.

    Returns
    -------
    () float tensor
    """
    dist, vis = marker_residuals(pred, obs)
    rho = robust(dist, kind, sigma, scale) * vis
    if weights is not None:
        rho = rho * weights.to(rho)
    if reduction == "sum":
        return rho.sum()
    if reduction == "mean":
        return rho.sum() / vis.sum().clamp_min(1)
    raise ValueError(f"reduction: expected 'sum' or 'mean', got {reduction!r}")


def l2_prior(x: torch.Tensor, mean: torch.Tensor | float = 0.0, std: torch.Tensor | float = 1.0) -> torch.Tensor:
    r"""Diagonal Gaussian prior ``sum ((x - mean) / std)^2``.

    Parameters
    ----------
    x : (...) float tensor
    mean, std : broadcastable tensors or floats

    Returns
    -------
    () float tensor
    """
    return (((x - mean) / std) ** 2).sum()


def angle_limit_prior(pose: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    r"""Quadratic penalty outside joint-angle limits, ``sum relu(x - hi)^2 + relu(lo - x)^2``.

    Parameters
    ----------
    pose : (..., J, 3) float tensor
        Axis-angle components (radians).
    lower, upper : (J, 3) float tensors
        Limits (``-inf``/``inf`` for none).

    Returns
    -------
    () float tensor
    """
    lo, hi = lower.to(pose), upper.to(pose)
    return (torch.relu(pose - hi) ** 2 + torch.relu(lo - pose) ** 2).sum()


def temporal_smoothness(x: torch.Tensor, order: int = 1, previous: torch.Tensor | None = None) -> torch.Tensor:
    r"""Finite-difference smoothness over the leading (time) axis.

    ``order=1``: ``sum_t |x_t - x_{t-1}|^2``; ``order=2``: ``sum_t |x_{t+1} - 2 x_t + x_{t-1}|^2``.

    Parameters
    ----------
    x : (T, ...) float tensor
    order : {1, 2}
    previous : (P, ...) float tensor or None
        Frames preceding ``x`` (fixed, e.g. the last fitted frames of the previous window),
        prepended before differencing.

    Returns
    -------
    () float tensor
    """
    if order not in (1, 2):
        raise ValueError(f"order: expected 1 or 2, got {order!r}")
    if previous is not None:
        x = torch.cat([previous.to(x), x], 0)
    if x.shape[0] <= order:
        return x.sum() * 0.0
    d = x[1:] - x[:-1]
    if order == 2:
        d = d[1:] - d[:-1]
    return (d * d).sum()

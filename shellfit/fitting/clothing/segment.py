r"""The default skin/cloth segmentation hook of shape under clothing (used when no labels are given).

A *segment* hook has the signature

.. code-block:: python

    segment(points (N, 3) ndarray, body_vertices (V, 3) ndarray, body_faces (F, 3) ndarray) -> (N,) ndarray

and returns the skin probability of every scan point in [0, 1], given the current estimate of the
naked body in that frame's pose. :class:`~shellfit.fitting.clothing.pipeline.ShapeUnderClothing`
calls it after the alignment and after every round of the template stage (or of the per-frame
scheme) when ``labels=None``; the probabilities are stored in the
:class:`~shellfit.fitting.clothing.state.SequenceState` and thresholded at 0.5 for the terms.

:func:`residual_segment` (the default) is deliberately simple: skin lies *on* the body, cloth off
it. A point is skin when its unsigned distance to the body is below ``threshold`` and the local
normal of the scan (from its ``k`` nearest scan points, PCA) agrees with the body normal at the
closest point (``|cos| >= min_cos``; the scan's normals are not oriented). The probability is
``exp(-(d / threshold)^2 / 2)`` damped by the normal agreement, so the 0.5 level sits at
``d ~ 1.18 threshold`` for aligned normals. No smoothness prior: a better hook (graph cut over the
scan's neighbourhood graph) can be passed instead.
"""
from __future__ import annotations

import numpy as np

__all__ = ["residual_segment", "scan_normals"]


def scan_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unoriented unit normals ``(N, 3)`` of a point set (smallest principal axis of the ``k`` nearest points)."""
    from scipy.spatial import cKDTree
    k = int(min(max(k, 3), len(points)))
    _, j = cKDTree(points).query(points, k=k)
    nb = points[j] - points[j].mean(1, keepdims=True)                     # (N, k, 3)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vec[:, :, 0]


def residual_segment(points, body_vertices, body_faces, threshold: float = 0.006, min_cos: float = 0.7,
                     k: int = 12) -> np.ndarray:
    """Skin probability of scan points from their distance to the body and the normal agreement.

    Parameters
    ----------
    points : (N, 3) float array
    body_vertices : (V, 3) float array
        The naked body posed in the frame.
    body_faces : (F, 3) int array
    threshold : float
        Distance scale (metres; skin scans lie within noise of the body, cloth some millimetres
        to centimetres off it).
    min_cos : float
        Normal agreement below which a point counts as cloth (wrinkles, folds).
    k : int
        Neighbours of the scan normal estimate.

    Returns
    -------
    (N,) float array in [0, 1]
    """
    from shellfit.fitting.clothing.body import surface_query
    points = np.ascontiguousarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points: expected shape (N > 0, 3), got {points.shape}")
    if not threshold > 0:
        raise ValueError(f"threshold: expected > 0, got {threshold}")
    v = np.ascontiguousarray(body_vertices, dtype=np.float64)
    f = np.ascontiguousarray(body_faces, dtype=np.int64)
    s, face, _, _ = surface_query(points, v, f)
    tri = v[f[face]]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    cos = np.abs((scan_normals(points, k) * fn).sum(1))
    prob = np.exp(-0.5 * (s / threshold) ** 2)
    return np.where(cos >= min_cos, prob, prob * 0.25).clip(0.0, 1.0)

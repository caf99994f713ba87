"""Markers on a model mesh: carried from another topology (nearest vertex or closest surface
point, optionally spread over a neighbourhood) and evaluated as linear combinations of vertices,
``X_l = sum_k w_lk s[v_lk]``; and the test whether a file is a statistical model archive."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .anchors import anchor_weights

__all__ = ["is_stats_model_file", "carry_marker_vertices", "carry_marker_points", "marker_positions"]


def is_stats_model_file(path) -> bool:
    """True if ``path`` is a shellfit statistical model archive (``metadata`` with
    ``"format": "shellfit-model"``), False for anything else (e.g. a body model ``.npz``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "metadata" not in z.files:
                return False
            meta = json.loads(str(z["metadata"]))
    except Exception:  # not an npz / no readable metadata: not a stats model
        return False
    return isinstance(meta, dict) and meta.get("format") == "shellfit-model"


def _layout_points(layout: dict, src_verts):
    """Marker names and their source positions (M, 3) for a ``name -> vertex`` layout, validated."""
    src = np.asarray(src_verts, dtype=np.float64)
    names = tuple(layout)
    ids = np.asarray([layout[n] for n in names], dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= src.shape[0]):
        raise ValueError(f"layout: vertex indices must lie in [0, {src.shape[0]}), got [{ids.min()}, {ids.max()}]")
    return names, src[ids]


def carry_marker_vertices(layout: dict, src_verts, dst_verts):
    """Carry ``name -> vertex`` markers from one topology to another by nearest vertex.

    The two meshes must show the same body in the same pose and frame (e.g. FAUST
    ``tr_reg_000`` with 6890 vertices and ``low_reg_000`` with 502).

    Parameters
    ----------
    layout : dict name -> int, vertices of ``src_verts``
    src_verts : (Vs, 3) array or tensor
    dst_verts : (Vd, 3) array or tensor

    Returns
    -------
    names : tuple of str; vertices : (M,) int64 array on ``dst``; distance : (M,) float64 array
        (the carried distance, in the meshes' units)
    """
    from scipy.spatial import cKDTree

    names, q = _layout_points(layout, src_verts)
    dist, idx = cKDTree(np.asarray(dst_verts, dtype=np.float64)).query(q)
    return names, idx.astype(np.int64), dist.astype(np.float64)


def marker_positions(verts, vertices, weights=None) -> torch.Tensor:
    """Marker positions ``X_l = sum_k w_lk verts[v_lk]``.

    Parameters
    ----------
    verts : (V, 3) tensor or array
    vertices : (M,) or (M, K) int array or tensor
    weights : (M, K) float array or tensor, optional (default ones: vertex markers)

    Returns
    -------
    (M, 3) float64 tensor
    """
    idx, w = anchor_weights(vertices, weights)
    v = torch.as_tensor(verts, dtype=torch.float64)
    return torch.einsum("mk,mkd->md", w, v[idx])


def _barycentric(p, tri):
    """Barycentric coordinates ``(M, 3)`` of points ``p (M, 3)`` in triangles ``tri (M, 3, 3)``
    (clipped to the triangle and normalised: the points are closest points on it)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 ** 2
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack([1 - v - w, v, w], 1), 0.0, None)
    return out / out.sum(1, keepdims=True)


def carry_marker_points(layout: dict, src_verts, dst_verts, dst_faces, spread: float = 0.0):
    """Carry ``name -> vertex`` markers from one topology to the closest surface point of another.

    Each marker (a vertex of ``src_verts``) becomes the closest point of the ``dst`` triangle mesh:
    a triangle and its barycentric coordinates, ``X = sum_k w_k dst[f_k]``. With ``spread > 0`` the
    weights spread over the triangle's vertices and their 1-rings: the weights nearest (least
    squares) to the Gaussian ``g_j ~ exp(-|dst_j - p|^2 / (2 sigma^2))`` (``sigma = spread`` times
    the mean edge length, normalised) subject to ``sum w = 1`` and ``sum w_j dst_j = p``, so the
    marker is still the closest point ``p`` on ``dst`` (and on its affine images); some weights may
    be negative.

    Parameters
    ----------
    layout : dict name -> int, vertices of ``src_verts``
    src_verts : (Vs, 3) array or tensor
    dst_verts : (Vd, 3) array or tensor; dst_faces : (F, 3) int array or tensor
    spread : float, non-negative (0: barycentric coordinates of the closest point)

    Returns
    -------
    names : tuple of str; vertices : (M, K) int64 array on ``dst`` (K = 3 for ``spread = 0``,
    padded with weight 0 otherwise); weights : (M, K) float64 array (rows sum to 1; with ``spread``
    they reproduce ``p`` and may be negative); distance : (M,)
    float64 array, distance from the marker's source vertex to the closest point (mesh units)
    """
    if not (np.isfinite(spread) and spread >= 0):
        raise ValueError(f"spread: expected a non-negative number, got {spread}")
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - libigl is a core dependency here
        raise ImportError("carry_marker_points needs libigl: pip install libigl") from exc
    dst = np.asarray(dst_verts, dtype=np.float64)
    faces = np.asarray(dst_faces, dtype=np.int64)
    names, q = _layout_points(layout, src_verts)
    d2, tri, p = igl.point_mesh_squared_distance(q, dst, faces)[:3]
    tri = np.asarray(tri, dtype=np.int64).reshape(-1)
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    bary = _barycentric(p, dst[faces[tri]])
    dist = np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64).reshape(-1), 0.0))
    if spread == 0:
        return names, faces[tri], bary, dist
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    sigma = spread * float(np.linalg.norm(dst[e[:, 0]] - dst[e[:, 1]], axis=1).mean())
    nbr = [set() for _ in range(dst.shape[0])]
    for a, b in e:
        nbr[a].add(int(b))
        nbr[b].add(int(a))
    rows = []
    for j in range(len(names)):
        hood = set(int(v) for v in faces[tri[j]])
        for v in list(hood):
            hood.update(nbr[v])
        hood = np.asarray(sorted(hood))
        w = np.exp(-((dst[hood] - p[j]) ** 2).sum(1) / (2 * sigma ** 2))
        w = w / w.sum()
        # nearest weights (least squares) that reproduce the point: sum w = 1, sum w_k dst_k = p
        A = np.vstack([np.ones(hood.size), (dst[hood] - p[j]).T])  # (4, K)
        lam = np.linalg.lstsq(A @ A.T, np.array([1.0, 0.0, 0.0, 0.0]) - A @ w, rcond=1e-12)[0]
        rows.append((hood, w + A.T @ lam))
    K = max(len(h) for h, _ in rows)
    idx = np.zeros((len(rows), K), dtype=np.int64)
    wts = np.zeros((len(rows), K))
    for j, (h, w) in enumerate(rows):
        idx[j, :len(h)], idx[j, len(h):], wts[j, :len(h)] = h, h[0], w
    return names, idx, wts, np.asarray(dist, dtype=np.float64)

r"""Normals of raw scan points: PCA over the k nearest neighbours, oriented consistently.

The normal of point :math:`p_i` is the eigenvector of the smallest eigenvalue of the covariance of
its ``k`` nearest neighbours :math:`N_i` (the point included),

.. math:: C_i = \frac{1}{k} \sum_{j \in N_i} (p_j - \bar p_i)(p_j - \bar p_i)^\top ,

defined up to sign. The signs are made consistent as in Hoppe et al., "Surface reconstruction
from unorganized points" (SIGGRAPH 1992): over a minimum spanning tree of the symmetrised k-NN
graph with edge cost :math:`(1.01 - |n_i \cdot n_j|)\, |p_i - p_j| / \bar d` (neighbours with
parallel normals and short edges first, so the tree rarely jumps across a thin gap between two
facing surfaces), every child takes the sign that agrees with its parent. The sign of each
connected component of the graph is then chosen *outward*: :math:`\sum_i n_i \cdot (p_i - c) > 0`
with :math:`c` the centroid of all points, or, where reference normals are given for some points
(a mesh's vertex normals), the sign that agrees with most of them.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ._validate import as_points

__all__ = ["pca_normals", "orient_normals", "estimate_normals"]


def _validate_points(points, name: str = "points") -> np.ndarray:
    return as_points(points, name, min_points=3)


def _knn(p: np.ndarray, k: int):
    from scipy.spatial import cKDTree

    k = int(min(k, len(p)))
    d, idx = cKDTree(p).query(p, k=k)  # (N, k), the point itself first
    return d, idx


def pca_normals(points, k: int = 12) -> np.ndarray:
    """Unoriented unit normals from the covariance of each point's ``k`` nearest neighbours.

    Parameters
    ----------
    points : (N, 3) float array, N >= 3
    k : int
        Neighbours per point (the point included), at least 3.

    Returns
    -------
    (N, 3) float64 array of unit normals, signs arbitrary.

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import pca_normals
    >>> xy = np.random.default_rng(0).uniform(-1, 1, (200, 2))
    >>> n = pca_normals(np.c_[xy, np.zeros(200)])
    >>> bool(np.allclose(np.abs(n[:, 2]), 1.0))  # a plane z = 0
    True
    """
    p = _validate_points(points)
    if k < 3:
        raise ValueError(f"k: expected at least 3 neighbours, got {k}")
    _, idx = _knn(p, k)
    nb = p[idx]                                                   # (N, k, 3)
    x = nb - nb.mean(1, keepdims=True)
    C = np.einsum("nki,nkj->nij", x, x)                           # (N, 3, 3)
    _, vec = np.linalg.eigh(C)
    return np.ascontiguousarray(vec[:, :, 0])                     # smallest eigenvalue


def orient_normals(points, normals, k: int = 8, reference=None) -> np.ndarray:
    """Consistent, outward signs for unoriented normals (module docstring: Hoppe's spanning tree).

    Parameters
    ----------
    points : (N, 3) float array
    normals : (N, 3) float array, unit, signs arbitrary
    k : int
        Neighbours of the graph the tree is built on.
    reference : (N, 3) float array or None
        Trusted normals, NaN rows where unknown: a component's sign agrees with most of them
        (weighted by ``|n . reference|``); components without any are oriented outward.

    Returns
    -------
    (N, 3) float64 array, ``normals`` with flipped signs where needed.

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import orient_normals
    >>> u = np.random.default_rng(1).normal(size=(300, 3))
    >>> u /= np.linalg.norm(u, axis=1, keepdims=True)            # points on the unit sphere
    >>> signs = np.where(np.arange(300) % 2 == 0, 1.0, -1.0)[:, None]
    >>> n = orient_normals(u, u * signs)
    >>> bool(np.allclose(n, u))                                    # all outward again
    True
    """
    from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

    p = _validate_points(points)
    n = np.array(normals, dtype=np.float64)
    if n.shape != p.shape:
        raise ValueError(f"normals: expected shape {p.shape} like points, got {n.shape}")
    N = len(p)
    d, idx = _knn(p, k + 1)
    rows = np.repeat(np.arange(N), idx.shape[1] - 1)
    cols = idx[:, 1:].ravel()
    dist = d[:, 1:].ravel()
    keep = cols != rows
    rows, cols, dist = rows[keep], cols[keep], dist[keep]
    mean_d = float(dist.mean()) if len(dist) else 1.0
    cost = (1.01 - np.abs(np.einsum("ij,ij->i", n[rows], n[cols]))) * (dist / max(mean_d, 1e-300)) + 1e-12
    G = sp.coo_matrix((cost, (rows, cols)), shape=(N, N)).tocsr()
    G = G.maximum(G.T)
    T = minimum_spanning_tree(G)
    T = T + T.T
    n_comp, lab = connected_components(T, directed=False)
    sign = np.ones(N)
    for c in range(n_comp):                                        # one tree per component
        root = int(np.flatnonzero(lab == c)[0])
        order, pred = breadth_first_order(T, root, directed=False, return_predecessors=True)
        s = sign.tolist()
        dots = np.einsum("ij,ij->i", n[order[1:]], n[pred[order[1:]]]) if len(order) > 1 else []
        for child, parent, dt in zip(order[1:].tolist(), pred[order[1:]].tolist(), list(dots)):
            s[child] = s[parent] * (1.0 if dt >= 0 else -1.0)     # parents first (sequential by nature)
        sign = np.asarray(s)
    n = n * sign[:, None]
    centre = p.mean(0)
    ref = None if reference is None else np.asarray(reference, dtype=np.float64)
    if ref is not None and ref.shape != p.shape:
        raise ValueError(f"reference: expected shape {p.shape} like points, got {ref.shape}")
    for c in range(n_comp):
        m = lab == c
        score = None
        if ref is not None:
            r = ref[m]
            ok = np.isfinite(r).all(1)
            if ok.any():
                score = float(np.einsum("ij,ij->i", n[m][ok], r[ok]).sum())
        if score is None:
            score = float(np.einsum("ij,ij->i", n[m], p[m] - centre).sum())
        if score < 0:
            n[m] = -n[m]
    return n


def estimate_normals(points, k: int = 12, reference=None) -> np.ndarray:
    """PCA normals (:func:`pca_normals`) oriented by :func:`orient_normals`.

    Parameters
    ----------
    points : (N, 3) float array
    k : int
        Neighbours of the PCA; the orientation graph uses ``min(k, 8)``.
    reference : (N, 3) float array or None
        See :func:`orient_normals`.

    Returns
    -------
    (N, 3) float64 array of unit normals.

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import estimate_normals
    >>> u = np.random.default_rng(2).normal(size=(500, 3))
    >>> u /= np.linalg.norm(u, axis=1, keepdims=True)
    >>> bool((np.einsum("ij,ij->i", estimate_normals(2.0 * u), u) > 0.9).all())  # outward on a sphere
    True
    """
    n = pca_normals(points, k=k)
    return orient_normals(points, n, k=min(k, 8), reference=reference)

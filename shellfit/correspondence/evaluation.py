"""Evaluation of correspondences: geodesic error (Kim, Lipman & Funkhouser 2011 protocol),
cumulative error curves, cycle-consistency residuals, texture consistency, and detection of
left/right-flipped maps.

Geodesic distances are shortest paths on the mesh's edge graph (Dijkstra,
:func:`scipy.sparse.csgraph.dijkstra`); on the meshes used here this overestimates the
smooth geodesic distance by a few per cent, uniformly for all methods compared. Errors are
divided by the square root of the target mesh's area.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = [
    "edge_graph",
    "geodesic_distances",
    "GeodesicErrors",
    "geodesic_errors",
    "cumulative_curve",
    "fmap_cycle_residual",
    "p2p_cycle_residual",
    "texture_consistency",
    "reflection_symmetry",
    "is_flipped",
]


def edge_graph(verts, faces) -> sp.csr_matrix:
    """Symmetric sparse ``(V, V)`` matrix of edge lengths of the mesh."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    G = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(v), len(v))).tocsr()
    return G.maximum(G.T).tocsr()


def geodesic_distances(verts, faces, sources) -> np.ndarray:
    """Edge-graph geodesic distances ``(S, V)`` from the vertices ``sources (S,)``."""
    from scipy.sparse.csgraph import dijkstra

    return dijkstra(edge_graph(verts, faces), directed=False, indices=np.asarray(sources, dtype=np.int64))


class GeodesicErrors:
    """Normalised geodesic errors on one target mesh, with cached Dijkstra rows.

    Parameters
    ----------
    verts : (V, 3) float array
    faces : (F, 3) int array
    """

    def __init__(self, verts, faces):
        self.verts = np.asarray(verts, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.graph = edge_graph(self.verts, self.faces)
        tri = self.verts[self.faces]
        self.area = float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())
        self._rows: dict[int, np.ndarray] = {}

    def rows(self, sources: np.ndarray) -> np.ndarray:
        """Distances ``(S, V)`` from ``sources``, computed once per source."""
        from scipy.sparse.csgraph import dijkstra

        src = np.asarray(sources, dtype=np.int64)
        new = np.unique(src[[int(s) not in self._rows for s in src]]) if src.size else src
        if new.size:
            D = dijkstra(self.graph, directed=False, indices=new).astype(np.float32)
            for s, row in zip(new.tolist(), D):
                self._rows[s] = row
        return np.stack([self._rows[int(s)] for s in src]) if src.size else np.zeros((0, len(self.verts)))

    def __call__(self, pred, gt) -> np.ndarray:
        """Per-query errors ``d(pred, gt) / sqrt(area)`` for vertex indices ``pred, gt (n,)`` on this mesh."""
        pred = np.asarray(pred, dtype=np.int64)
        gt = np.asarray(gt, dtype=np.int64)
        if pred.shape != gt.shape:
            raise ValueError(f"pred, gt: expected equal shapes, got {pred.shape} and {gt.shape}")
        ug, inv = np.unique(gt, return_inverse=True)
        D = self.rows(ug)  # (U, V)
        return D[inv, pred].astype(np.float64) / np.sqrt(self.area)


def geodesic_errors(pred, gt, verts, faces) -> np.ndarray:
    """One-shot :class:`GeodesicErrors`: errors ``(n,)`` of predicted vertex indices ``pred`` against
    ground-truth indices ``gt`` on the target mesh ``(verts, faces)``, divided by ``sqrt(area)``."""
    return GeodesicErrors(verts, faces)(pred, gt)


def cumulative_curve(errors, thresholds=None):
    """Fraction of correspondences with error ``<= t`` for each threshold -> ``(thresholds (T,), fraction (T,))``.
    Default thresholds: 0 to 0.25 in steps of 0.005 (Kim et al. 2011)."""
    e = np.sort(np.asarray(errors, dtype=np.float64).ravel())
    t = np.linspace(0.0, 0.25, 51) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    return t, np.searchsorted(e, t, side="right") / max(e.size, 1)


def fmap_cycle_residual(fmaps: dict) -> float:
    """Largest relative 2- and 3-cycle residual of a dictionary ``{(i, j): C_ij}`` of functional maps:
    :math:`\\max \\|C_{jk} C_{ij} - C_{ik}\\|_F / \\|C_{ik}\\|_F` over triples and
    :math:`\\max \\|C_{ji} C_{ij} - I\\|_F / \\sqrt{k}` over pairs."""
    idx = sorted({i for i, _ in fmaps} | {j for _, j in fmaps})
    worst = 0.0
    for i in idx:
        for j in idx:
            if i == j or (i, j) not in fmaps:
                continue
            if (j, i) in fmaps:
                P = fmaps[(j, i)] @ fmaps[(i, j)]
                worst = max(worst, float(np.linalg.norm(P - np.eye(P.shape[0])) / np.sqrt(P.shape[0])))
            for k in idx:
                if k in (i, j) or (j, k) not in fmaps or (i, k) not in fmaps:
                    continue
                Cik = fmaps[(i, k)]
                worst = max(worst, float(np.linalg.norm(fmaps[(j, k)] @ fmaps[(i, j)] - Cik) / np.linalg.norm(Cik)))
    return worst


def p2p_cycle_residual(p2p: dict, verts: list, areas: list | None = None) -> float:
    """Mean Euclidean distance ``|x - p2p_ki(p2p_jk(p2p_ij(x)))|`` over all vertices and all 3-cycles
    (2-cycles when only two shapes), divided by ``sqrt(area_i)``."""
    n = len(verts)
    vs = [np.asarray(v, dtype=np.float64) for v in verts]
    if areas is None:
        areas = [1.0] * n
    tot, cnt = 0.0, 0
    for i in range(n):
        for j in range(n):
            if j == i:
                continue
            ks = [k for k in range(n) if k not in (i, j)] or [None]
            for k in ks:
                x = np.arange(len(vs[i]))
                y = p2p[(j, i)][p2p[(i, j)][x]] if k is None else p2p[(k, i)][p2p[(j, k)][p2p[(i, j)][x]]]
                tot += float(np.linalg.norm(vs[i][y] - vs[i][x], axis=1).mean() / np.sqrt(areas[i]))
                cnt += 1
    return tot / max(cnt, 1)


def texture_consistency(colors: list, p2p_to_ref: list) -> float:
    """Mean over reference vertices of the per-vertex variance (summed over channels) of the colours
    of all shapes transferred to the reference along ``p2p_to_ref[i] (V_ref,)`` (ref vertex -> vertex of i).

    0 for perfectly consistent maps of a shared texture."""
    if len(colors) != len(p2p_to_ref):
        raise ValueError(f"colors, p2p_to_ref: expected equal lengths, got {len(colors)} and {len(p2p_to_ref)}")
    stack = np.stack([np.asarray(c, dtype=np.float64)[np.asarray(p)] for c, p in zip(colors, p2p_to_ref)])
    return float(stack.var(0).sum(-1).mean())


def reflection_symmetry(verts, n_iter: int = 10):
    """Intrinsic left/right symmetry of a (nearly) mirror-symmetric shape: reflect across the best of
    the three principal planes through the centroid, match by nearest vertex, refit the plane to the
    matched pairs and repeat.

    Returns
    -------
    sym : (V,) int array, the symmetric vertex of each vertex
    plane : (normal (3,), offset float), the plane ``n . x = offset``
    """
    from scipy.spatial import cKDTree

    v = np.asarray(verts, dtype=np.float64)
    tree = cKDTree(v)
    c = v.mean(0)
    _, _, Vt = np.linalg.svd(v - c, full_matrices=False)

    def reflect(n, o):
        return v - 2.0 * ((v @ n) - o)[:, None] * n[None]

    best = None
    for n in Vt:
        d, s = tree.query(reflect(n, float(c @ n)))
        if best is None or d.mean() < best[0]:
            best = (d.mean(), n, float(c @ n), s)
    _, n, o, s = best
    for _ in range(n_iter):
        diff = v - v[s]
        big = np.linalg.norm(diff, axis=1) > 1e-12
        if big.sum() < 3:
            break
        _, _, W = np.linalg.svd(diff[big], full_matrices=False)
        n = W[0] * np.sign(W[0] @ n or 1.0)
        o = float((0.5 * (v + v[s]) @ n).mean())
        s_new = tree.query(reflect(n, o))[1]
        if np.array_equal(s_new, s):
            break
        s = s_new
    return s.astype(np.int64), (n, o)


def is_flipped(err_map: float, err_sym: float, ratio: float = 1.0) -> bool:
    """Flip criterion: a map is left/right flipped when its mean geodesic error is larger than
    ``ratio`` times the mean error of the same map composed with the target's intrinsic symmetry
    (i.e. it is closer to the mirrored correspondence than to the true one)."""
    return bool(err_map > ratio * err_sym)

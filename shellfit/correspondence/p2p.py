"""Point-to-point maps from functional maps, functional maps from point-to-point maps, and
colour transfer.

Convention: a functional map ``C_ij (k_j, k_i)`` takes spectral coefficients of a function on
shape ``i`` to coefficients on shape ``j``; a point-to-point map ``p2p_ij (V_i,)`` gives, for every
vertex of shape ``i``, the index of its match on shape ``j``. They are related by
:math:`\\Phi_i C_{ji} \\approx \\Pi_{ij} \\Phi_j` (pull-back of functions along ``p2p_ij``), so
``p2p_ij`` is recovered by nearest neighbours between the rows of ``Phi_i C_ji`` and ``Phi_j``
(Ovsjanikov et al. 2012, "Functional maps", Sec. 6.1).
"""
from __future__ import annotations

import numpy as np

from .laplacian import LBBasis

__all__ = ["nearest_neighbors", "nearest_neighbors_both", "p2p_from_fmap", "fmap_from_p2p", "transfer_functions", "transfer_colors"]


_CHUNK_ENTRIES = 1 << 21  # distance entries per chunk (8 MB of float32): the chunk stays in cache


def _chunk_rows(chunk: int | None, n: int) -> int:
    """Rows per chunk of a ``(rows, n)`` distance block: ``chunk``, or by default about 2M entries (an 80 MB
    block of 2048 x 10k entries spills the caches and makes the reduction ~3x slower)."""
    if chunk is None:
        return int(np.clip(_CHUNK_ENTRIES // max(n, 1), 64, 4096))
    if int(chunk) < 1:
        raise ValueError(f"chunk: expected a positive number of rows, got {chunk}")
    return int(chunk)


def nearest_neighbors(query, ref, method: str = "auto", chunk: int | None = None) -> np.ndarray:
    """Index of the nearest row of ``ref (n, d)`` for each row of ``query (m, d)`` -> ``(m,) int64``.

    ``method='kdtree'`` uses :class:`scipy.spatial.cKDTree` (exact, fast in low dimension);
    ``method='brute'`` uses chunked float32 matrix products (exact up to float32 rounding of the
    distances; much faster than a KD-tree above roughly 10 dimensions, where trees degenerate);
    ``'auto'`` picks by dimension. ``chunk``: query rows per product (default: about 2M distances per chunk).
    """
    q = np.ascontiguousarray(query, dtype=np.float64)
    r = np.ascontiguousarray(ref, dtype=np.float64)
    if q.ndim != 2 or r.ndim != 2 or q.shape[1] != r.shape[1]:
        raise ValueError(f"query, ref: expected (m, d) and (n, d) with the same d, got {q.shape} and {r.shape}")
    if method == "auto":
        method = "kdtree" if q.shape[1] <= 8 else "brute"
    if method == "kdtree":
        from scipy.spatial import cKDTree

        return cKDTree(r).query(q, k=1)[1].astype(np.int64)
    if method != "brute":
        raise ValueError(f"method: expected 'auto', 'kdtree' or 'brute', got {method!r}")
    q32, r32 = q.astype(np.float32), r.astype(np.float32)
    rn = np.einsum("nd,nd->n", r32, r32)
    r32t = np.ascontiguousarray(r32.T)  # (d, n): faster products than the transposed view
    out = np.empty(q.shape[0], dtype=np.int64)
    chunk = _chunk_rows(chunk, r.shape[0])
    for s in range(0, q.shape[0], chunk):
        out[s:s + chunk] = (rn[None, :] - 2.0 * (q32[s:s + chunk] @ r32t)).argmin(1)
    return out


_ONE_PRODUCT_MIN_DIM = 48  # from this dimension on, one product serves both directions (faster; below, two are)


def nearest_neighbors_both(a, b, chunk: int | None = None) -> tuple:
    """Nearest neighbours in both directions, ``(a -> b (m,), b -> a (n,))`` for ``a (m, d)``, ``b (n, d)``.

    Brute force in float32, through ``argmin_v |a_u - b_v|^2 = argmax_v (a_u . b_v - |b_v|^2 / 2)``: for a
    chunk of rows of ``a`` the block ``S = [a, 1] [b, -|b|^2/2]^T`` is maximised along its rows (``a -> b``).
    From ``d = 48`` on the same block also gives ``b -> a``: ``S_uv - |a_u|^2/2`` differs from
    ``a_u . b_v - |a_u|^2/2`` by a constant per column, so its column maxima, merged with the best rows of the
    earlier chunks (a column's best row is looked up only where the chunk improves on it), are the nearest rows
    of ``a`` (one product instead of two, about 2x faster at ``d = 150``). Below, the second direction has its
    own product (the extra passes over the block cost more than a product in few dimensions). Ties go to the
    lowest index, as in :func:`numpy.argmin`. The right factors are transposed once into contiguous arrays
    (faster products than transposed views). ``chunk``: rows per product (default: about 2M distances per
    chunk, see :func:`nearest_neighbors`).
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"a, b: expected (m, d) and (n, d) with the same d, got {a.shape} and {b.shape}")
    (m, d), n = a.shape, b.shape[0]
    if m == 0 or n == 0:
        raise ValueError(f"a, b: expected at least one row each, got {a.shape} and {b.shape}")
    half_a = 0.5 * np.einsum("md,md->m", a, a)  # (m,)
    half_b = 0.5 * np.einsum("nd,nd->n", b, b)  # (n,)
    a1 = np.empty((m, d + 1), dtype=np.float32)
    a1[:, :d], a1[:, d] = a, 1.0
    b1t = np.empty((d + 1, n), dtype=np.float32)  # contiguous [b, -|b|^2/2]^T
    b1t[:d], b1t[d] = b.T, -half_b
    ab = np.empty(m, dtype=np.int64)
    ba = np.zeros(n, dtype=np.int64)
    step = _chunk_rows(chunk, n)
    if d < _ONE_PRODUCT_MIN_DIM:
        for s in range(0, m, step):
            ab[s:s + step] = (a1[s:s + step] @ b1t).argmax(1)
        b1 = np.empty((n, d + 1), dtype=np.float32)
        b1[:, :d], b1[:, d] = b, 1.0
        a1t = np.empty((d + 1, m), dtype=np.float32)  # contiguous [a, -|a|^2/2]^T
        a1t[:d], a1t[d] = a.T, -half_a
        step = _chunk_rows(chunk, m)
        for s in range(0, n, step):
            ba[s:s + step] = (b1[s:s + step] @ a1t).argmax(1)
        return ab, ba
    best = np.full(n, -np.inf, dtype=np.float32)  # per column v: the best S_uv - |a_u|^2/2 so far
    for s in range(0, m, step):
        S = a1[s:s + step] @ b1t  # (rows, n)
        ab[s:s + step] = S.argmax(1)
        S -= half_a[s:s + step, None]
        top = S.max(0)  # (n,)
        upd = np.flatnonzero(top > best)  # strict: ties keep the earlier (lower) row
        if upd.size:
            ba[upd] = s + S[:, upd].argmax(0)
            best[upd] = top[upd]
    return ab, ba


def p2p_from_fmap(C_ji, basis_i: LBBasis, basis_j: LBBasis, method: str = "auto") -> np.ndarray:
    """Point-to-point map ``p2p_ij (V_i,)`` (vertex of ``i`` -> vertex of ``j``) from the
    functional map ``C_ji (k_i, k_j)`` taking functions on ``j`` to functions on ``i``.

    Nearest neighbour of the rows of ``Phi_i C_ji`` among the rows of ``Phi_j``.
    """
    C = np.asarray(C_ji, dtype=np.float64)
    ki, kj = C.shape
    if ki > basis_i.k or kj > basis_j.k:
        raise ValueError(f"C_ji: shape {C.shape} needs more eigenpairs than the bases have ({basis_i.k}, {basis_j.k})")
    return nearest_neighbors(basis_i.evecs[:, :ki] @ C, basis_j.evecs[:, :kj], method=method)


def fmap_from_p2p(p2p_ij, basis_i: LBBasis, basis_j: LBBasis, k_i: int | None = None, k_j: int | None = None) -> np.ndarray:
    """Functional map ``C_ji (k_i, k_j)`` (functions on ``j`` -> functions on ``i``) induced by the
    vertex map ``p2p_ij (V_i,)``: :math:`C_{ji} = \\Phi_i^\\top M_i \\Phi_j[p2p_{ij}]`.
    """
    p = np.asarray(p2p_ij, dtype=np.int64)
    if p.shape != (basis_i.num_verts,):
        raise ValueError(f"p2p_ij: expected shape ({basis_i.num_verts},), got {p.shape}")
    if p.min() < 0 or p.max() >= basis_j.num_verts:
        raise ValueError(f"p2p_ij: indices must lie in [0, {basis_j.num_verts})")
    ki = basis_i.k if k_i is None else k_i
    kj = basis_j.k if k_j is None else k_j
    Pi = basis_i.evecs[:, :ki]
    Pj = basis_j.evecs[:, :kj]
    return Pi.T @ (basis_i.mass @ Pj[p])


def transfer_functions(funcs_j, p2p_ij) -> np.ndarray:
    """Pull functions on shape ``j`` ``(V_j, ...)`` back to shape ``i`` along ``p2p_ij (V_i,)`` -> ``(V_i, ...)``."""
    f = np.asarray(funcs_j)
    p = np.asarray(p2p_ij, dtype=np.int64)
    if p.ndim != 1 or (p.size and (p.min() < 0 or p.max() >= f.shape[0])):
        raise ValueError(f"p2p_ij: expected 1-D indices into {f.shape[0]} rows of funcs_j")
    return f[p]


def transfer_colors(colors_j, p2p_ij, basis_i: LBBasis | None = None, smooth_k: int | None = None) -> np.ndarray:
    """Transfer per-vertex colours of shape ``j`` ``(V_j, C)`` to shape ``i`` along ``p2p_ij``.

    With ``basis_i`` and ``smooth_k`` the result is low-pass filtered by projecting each channel on
    the first ``smooth_k`` eigenfunctions of ``i`` (removes nearest-neighbour speckle), then clipped
    to the input range.
    """
    c = np.asarray(colors_j)
    is_int = np.issubdtype(c.dtype, np.integer)
    out = transfer_functions(c.astype(np.float64), p2p_ij)
    if basis_i is not None and smooth_k is not None:
        out = basis_i.decode(basis_i.project(out, smooth_k))
        out = np.clip(out, c.min(), c.max())
    return np.round(out).astype(c.dtype) if is_int else out


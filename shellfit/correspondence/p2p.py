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
    out = np.empty(q.shape[0], dtype=np.int64)
    chunk = _chunk_rows(chunk, r.shape[0])
    for s in range(0, q.shape[0], chunk):
        out[s:s + chunk] = (rn[None, :] - 2.0 * (q32[s:s + chunk] @ r32.T)).argmin(1)
    return out


def nearest_neighbors_both(a, b, chunk: int | None = None) -> tuple:
    """Nearest neighbours in both directions, ``(a -> b (m,), b -> a (n,))`` for ``a (m, d)``, ``b (n, d)``.

    Brute force in float32: for each direction one chunked product of the points with one appended
    column (``[a, 1] [b, -|b|^2/2]^T``), maximised along its rows. ``chunk``: rows per product (default:
    about 2M distances per chunk, see :func:`nearest_neighbors`).
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"a, b: expected (m, d) and (n, d) with the same d, got {a.shape} and {b.shape}")
    # argmin_j |a_i - b_j|^2 = argmax_j (a_i . b_j - |b_j|^2 / 2): one product with an appended column per
    # direction, reduced along contiguous rows (a column-wise argmin of one shared product is several
    # times slower in numpy than a second product)
    ones_a = np.ones((a.shape[0], 1), dtype=np.float32)
    ones_b = np.ones((b.shape[0], 1), dtype=np.float32)
    a1 = np.hstack([a, ones_a])
    b1 = np.hstack([b, -0.5 * np.einsum("nd,nd->n", b, b)[:, None]])
    a2 = np.hstack([a, -0.5 * np.einsum("md,md->m", a, a)[:, None]])
    b2 = np.hstack([b, ones_b])
    ab = np.empty(a.shape[0], dtype=np.int64)
    ba = np.empty(b.shape[0], dtype=np.int64)
    ca, cb = _chunk_rows(chunk, b.shape[0]), _chunk_rows(chunk, a.shape[0])
    for s in range(0, a.shape[0], ca):
        ab[s:s + ca] = (a1[s:s + ca] @ b1.T).argmax(1)
    for s in range(0, b.shape[0], cb):
        ba[s:s + cb] = (b2[s:s + cb] @ a2.T).argmax(1)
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


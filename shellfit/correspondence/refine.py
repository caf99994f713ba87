"""Refinement of functional maps: consistent groupwise ZoomOut and spectral ICP on the
reference-based parametrisation ``C_ij = Y_j Y_i^T``.

*ZoomOut* (Melzi, Ren, Rodolà, Sharma, Wonka & Ovsjanikov 2019) alternates point-to-point maps
from the current ``k x k`` map with the map they induce at size ``k + step``.
*Spectral ICP* (Ovsjanikov et al. 2012) alternates nearest neighbours with the closest orthogonal map.

The groupwise versions alternate

1. point-to-point maps between all selected pairs by nearest neighbours in the aligned
   embeddings ``E_i = Phi_i Y_i`` (on a farthest-point subsample), and
2. the orthogonal synchronisation problem

   .. math::  \\max_{Y_i \\in O(k')} \\sum_{(i, j)} \\operatorname{tr}(Y_i^\\top K_{ij} Y_j), \\qquad
              K_{ij} = \\tfrac{1}{|s_i| + |s_j|} \\big(\\Phi_i[s_i]^\\top \\Phi_j[s_j[T_{ij}]]
                       + \\Phi_i[s_i[T_{ji}]]^\\top \\Phi_j[s_j]\\big)

   i.e. :math:`\\min \\sum \\|\\Phi_i Y_i - \\Pi_{ij} \\Phi_j Y_j\\|^2`, solved by block-coordinate
   Procrustes updates :math:`Y_i \\leftarrow \\operatorname{polar}(\\sum_j (K_{ij} + K_{ji}^\\top) Y_j)`
   (each update cannot decrease the objective), then re-gauged so that ``Y_ref = I``,

with ``k' = k`` (ICP) or ``k' = k + step`` (consistent ZoomOut, new columns initialised with the
identity). All maps stay exactly cycle-consistent throughout.

Orthogonal ``Y_i`` make every map area-preserving (``C^T C = I`` for area-normalised bases). With
``orthogonal=False`` (:func:`consistent_zoomout`, :func:`linear_refinement`) step 2 is instead the exact
least-squares minimiser of the same objective over unconstrained ``Y_i`` with ``Y_ref = I``
(:func:`linear_latent_solve`), and ``C_ij = Y_j Y_i^{-1}``: maps between shapes of different proportions
need not preserve area. This plays the role of Consistent
ZoomOut (Huang, Ren & Ovsjanikov 2020) without the latent-basis eigenproblem.
"""
from __future__ import annotations

import logging
import weakref

import numpy as np

from .groupwise import FunctionalMapNetwork
from .laplacian import LBBasis
from .p2p import nearest_neighbors, nearest_neighbors_both

__all__ = ["farthest_point_sampling", "synchronize", "consistent_zoomout", "groupwise_icp", "pair_graph",
           "linear_latent_solve", "linear_refinement"]

log = logging.getLogger(__name__)


def farthest_point_sampling(verts, n: int, seed: int = 0) -> np.ndarray:
    """``n`` vertex indices spread over the shape (greedy Euclidean farthest-point sampling)."""
    v = np.asarray(verts, dtype=np.float64)
    if n >= len(v):
        return np.arange(len(v))
    idx = np.empty(n, dtype=np.int64)
    idx[0] = np.random.default_rng(seed).integers(len(v))
    x = np.ascontiguousarray(v.T)  # (3, V): contiguous coordinate rows
    d = np.full(len(v), np.inf)
    tmp = np.empty(len(v))
    for t in range(n):  # greedy: each sample depends on the previous ones
        if t:
            idx[t] = int(d.argmax())
        c = v[idx[t]]
        np.subtract(x[0], c[0], out=tmp)
        sq = tmp * tmp
        for a in (1, 2):
            np.subtract(x[a], c[a], out=tmp)
            sq += tmp * tmp
        np.minimum(d, sq, out=d)
    return idx


_SAMPLES: dict = {}  # id(verts) -> {(n, seed): indices}; an entry goes when its vertex array is freed


def _cached_samples(verts: np.ndarray, n: int, seed: int) -> np.ndarray:
    """:func:`farthest_point_sampling` of a basis's vertex array, computed once per ``(array, n, seed)``: every
    refinement call samples the same shapes with the same seeds (the greedy loop is ~0.3 s per 10k-vertex shape).
    Keyed by the array's identity and dropped when the array is freed (``weakref.finalize``); a copy is returned."""
    key = id(verts)
    entry = _SAMPLES.get(key)
    if entry is None:
        entry = _SAMPLES[key] = {}
        weakref.finalize(verts, _SAMPLES.pop, key, None)
    if (n, seed) not in entry:
        entry[(n, seed)] = farthest_point_sampling(verts, n, seed=seed)
    return entry[(n, seed)].copy()


def pair_graph(n: int, max_neighbors: int | None = None, reference: int = 0, seed: int = 0) -> list:
    """Unordered pairs used by the groupwise refinement: all pairs, or, with ``max_neighbors``, every
    shape with the reference, its ring neighbours and random others up to about that degree."""
    if max_neighbors is None or max_neighbors >= n - 1:
        return [(i, j) for i in range(n) for j in range(i + 1, n)]
    rng = np.random.default_rng(seed)
    pairs = set()
    for i in range(n):
        if i != reference:
            pairs.add(tuple(sorted((i, reference))))
        pairs.add(tuple(sorted((i, (i + 1) % n))))
    for i in range(n):
        deg = sum(i in p for p in pairs)
        cand = [j for j in rng.permutation(n) if j != i and tuple(sorted((i, j))) not in pairs]
        for j in cand[: max(0, max_neighbors - deg)]:
            pairs.add(tuple(sorted((i, int(j)))))
    return sorted(p for p in pairs if p[0] != p[1])


def synchronize(K: dict, Y0: np.ndarray, reference: int = 0, n_iter: int = 10, tol: float = 1e-10) -> np.ndarray:
    """Block-coordinate ascent of ``sum_{(i,j) in K} tr(Y_i^T K_ij Y_j)`` over orthogonal ``Y_i``.

    Parameters
    ----------
    K : dict ``{(i, j): (k, k) array}`` over unordered pairs ``i < j``
    Y0 : (N, k, k) starting point
    reference : int, gauge: the result has ``Y[reference] = I``

    Returns
    -------
    Y : (N, k, k) orthogonal matrices
    """
    Y = np.array(Y0, dtype=np.float64)
    n = Y.shape[0]
    nbrs = {i: [] for i in range(n)}
    for (i, j), Kij in K.items():
        nbrs[i].append((j, Kij))
        nbrs[j].append((i, Kij.T))
    prev = -np.inf
    for _ in range(n_iter):
        for i in range(n):
            if not nbrs[i]:
                continue
            G = sum(Kij @ Y[j] for j, Kij in nbrs[i])
            U, _, Vt = np.linalg.svd(G)
            Y[i] = U @ Vt
        obj = sum(np.trace(Y[i].T @ Kij @ Y[j]) for (i, j), Kij in K.items())
        if obj - prev <= tol * max(abs(obj), 1.0):
            break
        prev = obj
    g = Y[reference].T.copy()
    return Y @ g[None]


def _pair_blocks(P: list, E: list, pairs: list, gram: bool = False, self_gram: list | None = None) -> tuple:
    """Point maps between the samples of every pair by nearest neighbours of the embeddings ``E[i] (S_i, m)``,
    and the blocks of the refinement objective in the sampled basis functions ``P[i] (S_i, k)``: for each pair
    ``K_ij = (P_i^T P_j[t_ij] + P_i[t_ji]^T P_j) / (S_i + S_j)`` and, with ``gram``, the Gram blocks
    ``G_ij = (P_i^T P_i + P_i[t_ji]^T P_i[t_ji]) / (S_i + S_j)`` (of ``i``) and
    ``G_ji = (P_j[t_ij]^T P_j[t_ij] + P_j^T P_j) / (S_i + S_j)`` (of ``j``) -> ``(K, G)`` dicts over the pairs.

    ``self_gram``: optional list of the map-independent ``P_i^T P_i`` (``(k', k')`` with ``k' >= k``, the
    leading ``k x k`` block is used), computed once per shape by the caller instead of once per pair and step;
    ``P_i[t]^T P_i[t] = P_i^T diag(c) P_i`` with ``c`` the counts of the indices ``t``."""
    K, G = {}, {}
    for i, j in pairs:
        Pi, Pj = P[i], P[j]
        if E[i].shape[1] > 8:
            t_ij, t_ji = nearest_neighbors_both(E[i], E[j])  # sample of i -> sample of j, and back
        else:
            t_ij, t_ji = nearest_neighbors(E[i], E[j]), nearest_neighbors(E[j], E[i])
        w = len(Pi) + len(Pj)
        K[(i, j)] = (Pi.T @ Pj[t_ij] + Pi[t_ji].T @ Pj) / w
        if gram:
            k = Pi.shape[1]
            Gi = Pi.T @ Pi if self_gram is None else self_gram[i][:k, :k]
            Gj = Pj.T @ Pj if self_gram is None else self_gram[j][:k, :k]
            ci = np.bincount(t_ji, minlength=len(Pi)).astype(Pi.dtype)
            cj = np.bincount(t_ij, minlength=len(Pj)).astype(Pj.dtype)
            G[(i, j)] = (Gi + (Pi * ci[:, None]).T @ Pi) / w
            G[(j, i)] = ((Pj * cj[:, None]).T @ Pj + Gj) / w
    return K, G


def _groupwise(net: FunctionalMapNetwork, sizes: list, subsample: int, max_neighbors, n_sync: int,
               seed: int, latent_ratio: float = 1.0, orthogonal: bool = True) -> FunctionalMapNetwork:
    if not 0.0 < latent_ratio <= 1.0:
        raise ValueError(f"latent_ratio: expected a value in (0, 1], got {latent_ratio}")
    bases = net.bases
    n = net.n
    kmax = min(b.k for b in bases)
    if max(sizes) > kmax:
        raise ValueError(f"k_final: {max(sizes)} exceeds the {kmax} eigenpairs available on every shape")
    subs = [_cached_samples(b.verts, subsample, seed + i) for i, b in enumerate(bases)]
    pairs = pair_graph(n, max_neighbors, net.reference, seed)
    Y = net.Y.copy()
    self_gram = None
    if not orthogonal:  # P_i^T P_i does not depend on the maps: once per shape at the largest size
        kg = max(sizes)
        self_gram = [bases[i].evecs[subs[i], :kg].T @ bases[i].evecs[subs[i], :kg] for i in range(n)]
    for k_new in sizes:
        k = Y.shape[-1]
        m = max(1, int(np.ceil(latent_ratio * k)))  # leading latent functions used for the point maps
        E = [bases[i].evecs[subs[i], :k] @ Y[i][:, :m] for i in range(n)]
        K, G = _pair_blocks([bases[i].evecs[subs[i], :k_new] for i in range(n)], E, pairs, gram=not orthogonal,
                            self_gram=self_gram)
        if orthogonal:
            Yp = np.tile(np.eye(k_new), (n, 1, 1))
            Yp[:, :k, :k] = Y
            Y = synchronize(K, Yp, net.reference, n_iter=n_sync)
        else:
            Y = linear_latent_solve(K, G, n, net.reference)
        log.debug("groupwise refinement at k=%d", k_new)
    return FunctionalMapNetwork(bases, Y, net.reference, orthogonal=orthogonal)


def consistent_zoomout(net: FunctionalMapNetwork, k_final: int, step: int = 5, subsample: int = 1000,
                       max_neighbors: int | None = None, n_sync: int = 5, seed: int = 0,
                       k_start: int | None = None, latent_ratio: float = 1.0,
                       step_high: tuple | None = None, orthogonal: bool = True) -> FunctionalMapNetwork:
    """Consistent groupwise ZoomOut from ``net.k`` to ``k_final`` in steps of ``step`` (see module docstring).

    Parameters
    ----------
    net : FunctionalMapNetwork
    k_final : int
    step : int
    subsample : int, farthest-point samples per shape used for the nearest-neighbour steps
    max_neighbors : int, optional, limit the pairs (see :func:`pair_graph`) for large collections
    n_sync : int, block-coordinate sweeps per size
    k_start : int, optional, first truncate the maps to their leading ``k_start x k_start`` block
        (projected back to orthogonal matrices): low frequencies are the most reliable part of the
        initial maps, so zooming out from a smaller size repairs more of their errors
    latent_ratio : float, the point maps of each step use only the leading ``ceil(latent_ratio * k)``
        latent functions (columns of ``Y_i``, i.e. the reference's lowest frequencies), which are
        more reliable than the newest ones (as the truncated canonical latent basis of Huang et al. 2020)
    step_high : ``(k_switch, step2)`` or None, steps of ``step2`` instead of ``step`` once the size exceeds
        ``k_switch`` (the high frequencies move little per step, so larger steps there save time)
    orthogonal : bool, False: each size's ``Y_i`` is the unconstrained least-squares minimiser of the same
        objective (:func:`linear_latent_solve`, as in :func:`linear_refinement`) instead of the orthogonal
        synchronisation; the result has ``orthogonal=False``
    """
    if k_start is not None and k_start < net.k:
        Yt = np.stack([_polar(y[:k_start, :k_start]) for y in net.Y])
        net = FunctionalMapNetwork(net.bases, Yt @ Yt[net.reference].T[None], net.reference)
    if step < 1:
        raise ValueError(f"step: expected >= 1, got {step}")
    if k_final < net.k:
        raise ValueError(f"k_final: expected >= the current size {net.k}, got {k_final}")
    sizes = []
    k = net.k
    while k < k_final:
        big = step_high is not None and k >= int(step_high[0])
        if big and int(step_high[1]) < 1:
            raise ValueError(f"step_high: expected a step >= 1, got {step_high[1]}")
        k = min(k + (int(step_high[1]) if big else step), k_final)
        sizes.append(k)
    return _groupwise(net, sizes, subsample, max_neighbors, n_sync, seed, latent_ratio, orthogonal)


def _polar(A: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(A)
    return U @ Vt


def groupwise_icp(net: FunctionalMapNetwork, n_iter: int = 10, subsample: int = 1000,
                  max_neighbors: int | None = None, n_sync: int = 5, seed: int = 0) -> FunctionalMapNetwork:
    """Groupwise spectral ICP at fixed size ``net.k`` (``n_iter`` alternations)."""
    return _groupwise(net, [net.k] * n_iter, subsample, max_neighbors, n_sync, seed)


def linear_latent_solve(K: dict, G: dict, n: int, reference: int = 0) -> np.ndarray:
    """Minimiser of the refinement objective over unconstrained latent maps, ``Y_ref = I`` fixed.

    .. math::  \\min_{Y_i,\\, i \\ne r} \\sum_{(i, j)} \\operatorname{tr}(Y_i^\\top G_{ij} Y_i)
               - 2 \\operatorname{tr}(Y_i^\\top K_{ij} Y_j) + \\operatorname{tr}(Y_j^\\top G_{ji} Y_j),
               \\qquad Y_r = I

    i.e. :math:`\\sum \\|\\Phi_i Y_i - \\Pi_{ij} \\Phi_j Y_j\\|^2` over the sampled point maps of both directions
    (:func:`_pair_blocks`), a linear least-squares problem: the block normal equations ``H_FF Y_F = -H_Fr``
    (``F`` the shapes other than the reference; ``H`` has ``sum_j G_ij`` on its diagonal blocks and ``-K_ij``
    off the diagonal, non-zero only for the pairs, so sparse) are solved by one sparse Cholesky
    factorisation (:func:`shellfit.linalg.solve_spd`) with ``k`` right-hand sides.

    Parameters
    ----------
    K : dict ``{(i, j): (k, k) array}`` over unordered pairs ``i < j``
    G : dict ``{(i, j): (k, k) array}``, the Gram block of ``i`` in pair ``{i, j}``, for both orders
    n : int, number of shapes; the pairs must connect them all (else ``H_FF`` is singular)
    reference : int

    Returns
    -------
    Y : (n, k, k) float array, ``Y[reference] = I``
    """
    import scipy.sparse as sp

    from shellfit.linalg import NotPositiveDefiniteError, solve_spd

    if not K:
        raise ValueError("K: expected at least one pair")
    k = next(iter(K.values())).shape[0]
    free = [i for i in range(n) if i != reference]
    pos = {i: a for a, i in enumerate(free)}
    blocks = [[None] * len(free) for _ in free]
    rhs = np.zeros((len(free) * k, k))
    for (i, j), Kij in K.items():
        for a, b, Kab in ((i, j, Kij), (j, i, Kij.T)):
            if a == reference:
                continue
            pa = pos[a]
            blocks[pa][pa] = G[(a, b)] if blocks[pa][pa] is None else blocks[pa][pa] + G[(a, b)]
            if b == reference:
                rhs[pa * k:(pa + 1) * k] += Kab  # -H_ar Y_r with Y_r = I
            else:
                blocks[pa][pos[b]] = -Kab if blocks[pa][pos[b]] is None else blocks[pa][pos[b]] - Kab
    if any(blocks[a][a] is None for a in range(len(free))):
        raise ValueError("K: every shape needs at least one pair")
    H = sp.bmat([[None if B is None else sp.coo_matrix(B) for B in row] for row in blocks], format="csc")
    H = 0.5 * (H + H.T)  # exact symmetry for the Cholesky backends
    try:
        sol = solve_spd(H, rhs)
    except NotPositiveDefiniteError as exc:
        raise ValueError(f"K: the pairs do not determine the maps (singular normal equations: {exc})") from None
    Y = np.tile(np.eye(k), (n, 1, 1))
    for a, i in enumerate(free):
        Y[i] = sol[a * k:(a + 1) * k]
    return Y


def linear_refinement(net: FunctionalMapNetwork, n_iter: int = 12, subsample: int = 2000,
                      max_neighbors: int | None = None, seed: int = 0) -> FunctionalMapNetwork:
    """Refinement of a consistent network without the orthogonality constraint, at fixed size ``net.k``.

    Alternates (``n_iter`` times) point maps between the samples of every pair (nearest neighbours of the
    embeddings ``Phi_i Y_i``) with the exact minimiser of the same objective as the consistent ZoomOut,
    :math:`\\sum_{(i,j)} \\|\\Phi_i Y_i - \\Pi_{ij} \\Phi_j Y_j\\|^2` (both directions, sampled), over invertible
    rather than orthogonal ``Y_i`` (:func:`linear_latent_solve`, ``Y_ref = I``). An orthogonal ``Y_i`` makes
    the map area-preserving in the spectral sense (``C^T C = I`` for area-normalised bases); between bodies of
    different proportions (a child's head and an adult's) the true map is not, and the orthogonal optimum
    slides along the surface to preserve area. The maps stay exactly cycle-consistent,
    ``C_ij = Y_j Y_i^{-1}`` (``FunctionalMapNetwork(orthogonal=False)``). The latent least squares of
    Consistent ZoomOut (Huang, Ren & Ovsjanikov 2020) also leaves the per-shape maps unconstrained; it fixes
    the scale by ``sum_i Y_i^T Y_i = I`` where this fixes the reference's gauge.

    Parameters
    ----------
    net : FunctionalMapNetwork, e.g. the result of :func:`consistent_zoomout`
    n_iter : int >= 0, alternations
    subsample : int, farthest-point samples per shape
    max_neighbors : int, optional, limit the pairs (see :func:`pair_graph`)
    seed : int, seeds the sampling and the pair graph

    Returns
    -------
    FunctionalMapNetwork with ``orthogonal=False`` (``net`` itself when ``n_iter == 0``)
    """
    if int(n_iter) != n_iter or n_iter < 0:
        raise ValueError(f"n_iter: expected an integer >= 0, got {n_iter}")
    if n_iter == 0:
        return net
    return _groupwise(net, [net.k] * int(n_iter), subsample, max_neighbors, 0, seed, 1.0, orthogonal=False)

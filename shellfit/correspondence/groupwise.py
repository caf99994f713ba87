"""Groupwise functional maps on a product of Stiefel manifolds (Zhang, Smith, Dessein, Pears &
Dai 2016, "Functional Faces").

The unknowns are the ``N - 1`` maps from a reference shape ``r``; we store them as orthogonal
matrices ``Y_i (k, k)`` (``Y_r = I``) and define every map by composition,

.. math::  C_{ij} = Y_j Y_i^\\top \\quad (\\text{functions on } i \\to \\text{functions on } j),

so ``C_ji = C_ij^T = C_ij^{-1}`` and ``C_jk C_ij = C_ik``: every cycle is consistent by
construction (the refinement can relax the orthogonality afterwards, :func:`.refine.linear_refinement`:
then ``C_ij = Y_j Y_i^{-1}``, still consistent). Because the ``Y_i`` are orthogonal, each term of the pairwise energy summed over
all ordered pairs becomes a comparison of "latent" quantities,

.. math::
    \\sum_{i \\ne j} \\|C_{ij} A_i - A_j\\|^2 = \\sum_{i \\ne j} \\|Y_i^\\top A_i - Y_j^\\top A_j\\|^2, \\qquad
    \\sum_{i \\ne j} \\|C_{ij} X_i - X_j C_{ij}\\|^2 = \\sum_{i \\ne j} \\|Y_i^\\top X_i Y_i - Y_j^\\top X_j Y_j\\|^2

for ``X`` the eigenvalue, descriptor-multiplication and orientation operators; the sums over
pairs are evaluated in ``O(N)`` as ``2 N sum_i ||Z_i - mean(Z)||^2``. The energy is minimised by
Riemannian conjugate gradients on ``O(k)^{N-1}`` (:mod:`.stiefel`), started from the pairwise maps
``C_ri`` projected to the orthogonal group.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .fmap import _ops, term_scales
from .p2p import nearest_neighbors, nearest_neighbors_both
from .stiefel import StiefelResult, minimize_stiefel

__all__ = ["GroupwiseConfig", "FunctionalMapNetwork", "groupwise_data", "groupwise_energy", "groupwise_energy_grad",
           "optimize_groupwise", "choose_reference"]


@dataclass(frozen=True)
class GroupwiseConfig:
    """Weights of the groupwise energy (per ordered pair, as in :class:`FMapConfig`) and solver settings
    (Riemannian CG iterations, relative gradient tolerance ``gtol`` and relative decrease tolerance ``rtol``)."""

    w_descr: float = 1.0
    w_lap: float = 1e-2
    w_dcomm: float = 1e-1
    w_orient: float = 1e-1
    max_iter: int = 300
    gtol: float = 1e-3
    rtol: float = 1e-7


@dataclass(frozen=True)
class FunctionalMapNetwork:
    """Cycle-consistent maps of a collection: ``C_ij = Y_j Y_i^{-1}`` (``= Y_j Y_i^T`` for orthogonal ``Y_i``).

    Attributes
    ----------
    bases : list of N LBBasis
    Y : (N, K, K) float array, invertible, ``Y[reference] = I``
    reference : int
    orthogonal : bool, whether the ``Y_i`` are orthogonal (the groupwise solve, the consistent ZoomOut);
        False after :func:`.refine.linear_refinement`, whose maps need not preserve area
    """

    bases: list
    Y: np.ndarray
    reference: int
    orthogonal: bool = True

    @property
    def n(self) -> int:
        return len(self.bases)

    @property
    def k(self) -> int:
        return int(self.Y.shape[-1])

    def fmap(self, i: int, j: int) -> np.ndarray:
        """Functional map ``C_ij (K, K)`` taking coefficients on shape ``i`` to shape ``j``."""
        if self.orthogonal:
            return self.Y[j] @ self.Y[i].T
        return np.linalg.solve(self.Y[i].T, self.Y[j].T).T  # Y_j Y_i^{-1}

    def fmaps(self) -> dict:
        """All ordered-pair maps ``{(i, j): C_ij}``."""
        return {(i, j): self.fmap(i, j) for i in range(self.n) for j in range(self.n) if i != j}

    def embedding(self, i: int, rows=None) -> np.ndarray:
        """Aligned spectral embedding ``Phi_i Y_i (V_i, K)`` (optionally only the given rows)."""
        phi = self.bases[i].evecs[:, : self.k]
        return (phi if rows is None else phi[rows]) @ self.Y[i]

    def p2p(self, i: int, j: int, method: str = "auto") -> np.ndarray:
        """Point-to-point map ``(V_i,)``: each vertex of ``i`` to its nearest neighbour on ``j`` in the
        aligned embedding (equivalent to nearest neighbours of ``Phi_i C_ji`` in ``Phi_j``)."""
        return nearest_neighbors(self.embedding(i), self.embedding(j), method=method)

    def all_p2p(self, method: str = "auto") -> dict:
        """``{(i, j): p2p_ij}`` for every ordered pair (embeddings computed once)."""
        E = [self.embedding(i) for i in range(self.n)]
        if method not in ("auto", "brute") or self.k <= 8:
            return {(i, j): nearest_neighbors(E[i], E[j], method=method)
                    for i in range(self.n) for j in range(self.n) if i != j}
        out = {}
        for i in range(self.n):
            for j in range(i + 1, self.n):
                out[(i, j)], out[(j, i)] = nearest_neighbors_both(E[i], E[j])
        return dict(sorted(out.items()))

    def orthonormality_error(self) -> float:
        """``max_i ||Y_i^T Y_i - I||_max``."""
        eye = np.eye(self.k)
        return float(max(np.abs(y.T @ y - eye).max() for y in self.Y))


def groupwise_data(shapes: list, dtype=torch.float64):
    """Stacked operators of the shapes, each family scaled by ``1 / sqrt(tau)`` with ``tau`` the mean over
    ordered pairs of the random-orthogonal-map expectation of its term (:func:`.fmap.term_scales`)."""
    n = len(shapes)
    ops = [_ops(s) for s in shapes]
    fams = [np.stack([s.descr for s in shapes])] + [np.stack([o[c] for o in ops]) for c in range(3)]
    taus = np.zeros(4)
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j] or [(0, 0)]
    for i, j in pairs:
        taus += np.asarray(term_scales(shapes[i], shapes[j]))
    taus /= len(pairs)
    return tuple(torch.as_tensor(f / np.sqrt(t), dtype=dtype) for f, t in zip(fams, taus))


def _spread(Z: torch.Tensor) -> torch.Tensor:
    """``sum_{i != j} ||Z_i - Z_j||^2 = 2 N sum_i ||Z_i - mean Z||^2`` for ``Z (N, ...)``."""
    n = Z.shape[0]
    return 2 * n * ((Z - Z.mean(0, keepdim=True)) ** 2).sum()


def _conj(Y: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """``Y_i^T X_iq Y_i`` for ``Y (N, k, k)``, ``X (N, q, k, k)`` -> ``(N, q, k, k)`` (explicit expand:
    broadcasting batched matmul is much slower on CPU)."""
    n, q, k, _ = X.shape
    Ye = Y[:, None].expand(n, q, k, k).reshape(n * q, k, k)
    Xr = X.reshape(n * q, k, k)
    return torch.bmm(torch.bmm(Ye.transpose(1, 2), Xr), Ye).reshape(n, q, k, k)


def groupwise_energy(Y: torch.Tensor, data, cfg: GroupwiseConfig = GroupwiseConfig()) -> torch.Tensor:
    """Groupwise energy summed over all ordered pairs (see module docstring).

    Parameters
    ----------
    Y : (N, k, k) tensor of orthogonal matrices
    data : tuple ``(descr (N, k, p), lap (N, 2, k, k), dcomm (N, q, k, k), orient (N, q, k, k))``,
        each term already divided by its normaliser (see :func:`groupwise_data`)
    """
    A, L, D, O = data
    Yt = Y.transpose(-1, -2)
    w = cfg.w_descr, cfg.w_lap, cfg.w_dcomm, cfg.w_orient
    e = w[0] * _spread(Yt @ A)
    for wt, X in zip(w[1:], (L, D, O)):
        if wt:
            e = e + wt * _spread(_conj(Y, X))
    return e


def _stack_ops(data, cfg: GroupwiseConfig):
    """Weighted descriptor coefficients ``(N, k, p)`` and all commutativity operators stacked ``(N, Q, k, k)``."""
    A, L, D, O = data
    w = cfg.w_lap, cfg.w_dcomm, cfg.w_orient
    X = torch.cat([float(wt) ** 0.5 * T for wt, T in zip(w, (L, D, O)) if wt], 1) if any(w) else L[:, :0]
    return float(cfg.w_descr) ** 0.5 * A, X


def groupwise_energy_grad(Y: torch.Tensor, stacked, need_grad: bool = True) -> tuple:
    """Energy of :func:`groupwise_energy` and its closed-form Euclidean gradient ``(N, k, k)``.

    With :math:`Z_i = Y_i^\\top X_i Y_i` and :math:`S(Z) = 2N \\sum_i \\|Z_i - \\bar Z\\|^2`,
    :math:`\\partial S / \\partial Z_i = G_i = 4N (Z_i - \\bar Z)` and
    :math:`\\partial / \\partial Y_i = \\sum_q X_{iq} Y_i G_{iq}^\\top + X_{iq}^\\top Y_i G_{iq}`
    (and :math:`A_i G_i^\\top` for the descriptor term :math:`Z_i = Y_i^\\top A_i`).

    The ``Q`` operators of a shape are handled as one ``(Q k, k)`` block, so every product is one
    batched matrix product over the ``N`` shapes with an inner dimension ``Q k``.

    Parameters
    ----------
    Y : (N, k, k) tensor
    stacked : ``(A (N, k, p), X (N, Q, k, k))`` from :func:`_stack_ops`
    need_grad : bool
        When False only the energy is computed (the gradient returned is None).
    """
    A, X = stacked
    n, q, k, _ = X.shape
    Yt = Y.transpose(-1, -2)
    Za = Yt @ A  # (N, k, p)
    Ra = Za - Za.mean(0, keepdim=True)
    e = 2 * n * (Ra**2).sum()
    g = 4 * n * (A @ Ra.transpose(-1, -2)) if need_grad else None  # (N, k, k)
    if q:
        XY = torch.bmm(X.reshape(n, q * k, k), Y)  # rows (q, a): X_q Y
        XYr = XY.reshape(n, q, k, k).permute(0, 2, 1, 3).reshape(n, k, q * k)  # (a, (q, d))
        Z = torch.bmm(Yt, XYr).reshape(n, k, q, k).permute(0, 2, 1, 3)  # (N, q, k, k): Y^T X_q Y
        R = Z - Z.mean(0, keepdim=True)
        e = e + 2 * n * (R**2).sum()
        if not need_grad:
            return e, None
        R = (4 * n) * R
        # sum_q X_q Y R_q^T: [a, c] = sum_{q, d} XY[q, a, d] R[q, c, d]
        g = g + torch.bmm(XYr, R.permute(0, 1, 3, 2).reshape(n, q * k, k))
        # sum_q X_q^T Y R_q: [a, c] = sum_{q, b} X[q, b, a] (Y R_q)[b, c]
        YR = torch.bmm(Y, R.permute(0, 2, 1, 3).reshape(n, k, q * k))  # (b, (q, c))
        YR = YR.reshape(n, k, q, k).permute(0, 2, 1, 3).reshape(n, q * k, k)  # ((q, b), c)
        Xt = X.permute(0, 3, 1, 2).reshape(n, k, q * k)  # (a, (q, b))
        g = g + torch.bmm(Xt, YR)
    return e, g


def optimize_groupwise(shapes: list, Y0: np.ndarray, reference: int = 0,
                       cfg: GroupwiseConfig = GroupwiseConfig()) -> tuple[np.ndarray, StiefelResult]:
    """Minimise :func:`groupwise_energy` over the ``N - 1`` non-reference ``Y_i`` on ``O(k)^{N-1}``.

    Parameters
    ----------
    shapes : list of N SpectralShape (same ``k`` and descriptor count)
    Y0 : (N, k, k) float array, initial maps ``C_ri`` (projected to orthogonal matrices first)
    reference : int

    Returns
    -------
    Y : (N, k, k) float array with ``Y[reference] = I``
    result : StiefelResult of the non-reference blocks
    """
    n = len(shapes)
    if not 0 <= reference < n:
        raise ValueError(f"reference: expected an index in [0, {n}), got {reference}")
    ks = {s.k for s in shapes}
    if len(ks) != 1:
        raise ValueError(f"shapes: expected one map size k for all shapes, got {sorted(ks)}")
    k = ks.pop()
    if Y0.shape != (n, k, k):
        raise ValueError(f"Y0: expected shape ({n}, {k}, {k}), got {Y0.shape}")
    data = groupwise_data(shapes)
    others = [i for i in range(n) if i != reference]
    eye = torch.eye(k, dtype=torch.float64)

    def full(X):
        parts = list(X.unbind(0))
        parts.insert(reference, eye)
        return torch.stack(parts)

    stacked = _stack_ops(data, cfg)
    norm = 1.0 / max(n * (n - 1), 1)
    keep = torch.as_tensor(others, dtype=torch.long)

    def fun(X):
        return groupwise_energy_grad(full(X), stacked, need_grad=False)[0] * norm

    def fun_grad(X):
        e, g = groupwise_energy_grad(full(X), stacked)
        return e * norm, g[keep] * norm

    X0 = torch.as_tensor(Y0[others], dtype=torch.float64)
    if n == 1:
        return np.eye(k)[None], StiefelResult(X0, 0.0, 0.0, 0, [])
    res = minimize_stiefel(fun, X0, max_iter=cfg.max_iter, gtol=cfg.gtol, rtol=cfg.rtol, fun_grad=fun_grad)
    return full(res.x).numpy(), res


def choose_reference(bases: list, k: int) -> int:
    """Spectral medoid: the shape whose first ``k`` eigenvalues are closest (sum of squared
    relative differences) to those of all others."""
    lam = np.stack([b.evals[1:k] for b in bases])  # (N, k-1), area-normalised spectra
    rel = (lam[:, None] - lam[None]) / (0.5 * (lam[:, None] + lam[None]) + 1e-12)
    return int(((rel**2).sum(-1)).sum(1).argmin())

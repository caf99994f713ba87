"""Laplace–Beltrami eigenbasis of a triangle mesh (cotangent stiffness, lumped mass).

The generalized eigenproblem

.. math::  W \\phi_k = \\lambda_k M \\phi_k, \\qquad \\phi_k^\\top M \\phi_l = \\delta_{kl},

with ``W`` the (positive semi-definite) cotangent stiffness matrix and ``M`` the lumped
(Voronoi) mass matrix, both from libigl, is solved for the ``k`` smallest eigenpairs with
ARPACK in shift-invert mode; the inverse operator ``(W - \\sigma M)^{-1}`` is a sparse
Cholesky factorisation (CHOLMOD from scikit-sparse when installed, else cholespy, else SuperLU).
Eigenvectors are re-orthonormalised in the mass inner product (Cholesky of the Gram matrix)
so that ``Phi^T M Phi = I`` holds to round-off.

Reference: Pinkall & Polthier 1993 (cotangent formula); Meyer et al. 2003 (Voronoi areas);
Vallet & Lévy 2008 (shift-invert spectral geometry processing).
"""
from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as sla

from shellfit.mesh.validation import as_numpy, validate_faces, validate_manifold, validate_verts

__all__ = ["LBBasis", "cotangent_laplacian", "laplace_beltrami_basis", "clear_basis_cache"]

log = logging.getLogger(__name__)

_CACHE: "OrderedDict[str, LBBasis]" = OrderedDict()
_CACHE_SIZE = 64


@dataclass(frozen=True)
class LBBasis:
    """Truncated Laplace–Beltrami eigenbasis of one mesh (numpy, float64).

    Attributes
    ----------
    verts : (V, 3) float array
        Vertex positions the basis was computed on (after optional area normalisation).
    faces : (F, 3) int array
    evals : (k,) float array
        Eigenvalues in ascending order (``evals[0] ~ 0`` for each connected component).
    evecs : (V, k) float array
        Eigenvectors, ``evecs.T @ mass @ evecs = I``.
    mass : (V, V) sparse diagonal matrix
        Lumped (Voronoi) vertex areas.
    stiff : (V, V) sparse matrix
        Positive semi-definite cotangent stiffness ``W = -cotmatrix``.
    scale : float
        Factor the input vertices were multiplied with (``1/sqrt(area)`` when area-normalised, else 1).
    """

    verts: np.ndarray  # (V, 3), times scale
    faces: np.ndarray  # (F, 3)
    evals: np.ndarray  # (k,) ascending
    evecs: np.ndarray  # (V, k) mass-orthonormal
    mass: sp.spmatrix  # (V, V) lumped areas
    stiff: sp.spmatrix  # (V, V) cotangent, PSD
    scale: float  # 1/sqrt(area) or 1

    @property
    def k(self) -> int:
        """Size of the basis: the number of eigenpairs kept (``evals``, the columns of
        ``evecs``)."""
        return int(self.evals.shape[0])

    @property
    def num_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def area(self) -> float:
        """Surface area of :attr:`verts` (so 1 when area-normalised): the sum of the lumped
        vertex areas."""
        return float(self.mass.diagonal().sum())

    def project(self, funcs: np.ndarray, k: int | None = None) -> np.ndarray:
        """Spectral coefficients ``Phi[:, :k]^T M f`` of functions ``funcs (V,) or (V, p)`` -> ``(k,) or (k, p)``."""
        k = self.k if k is None else k
        f = np.asarray(funcs, dtype=np.float64)
        if f.shape[0] != self.num_verts:
            raise ValueError(f"funcs: expected {self.num_verts} rows (one per vertex), got shape {f.shape}")
        return self.evecs[:, :k].T @ (self.mass @ f)

    def decode(self, coeffs: np.ndarray) -> np.ndarray:
        """Functions ``Phi[:, :k] @ coeffs`` from coefficients ``(k,) or (k, p)``."""
        c = np.asarray(coeffs, dtype=np.float64)
        return self.evecs[:, : c.shape[0]] @ c

    def truncate(self, k: int) -> "LBBasis":
        """The first ``k`` eigenpairs as a new basis."""
        if not 1 <= k <= self.k:
            raise ValueError(f"k: expected 1 <= k <= {self.k}, got {k}")
        return LBBasis(self.verts, self.faces, self.evals[:k], self.evecs[:, :k], self.mass, self.stiff, self.scale)


def cotangent_laplacian(verts, faces):
    """Cotangent stiffness ``W (V, V)`` (PSD, ``W = -igl.cotmatrix``) and lumped Voronoi mass ``M (V, V)``.

    Parameters
    ----------
    verts : (V, 3) float array or tensor
    faces : (F, 3) integer array or tensor

    Returns
    -------
    stiff, mass : scipy.sparse csc matrices, float64
    """
    import igl

    v = np.ascontiguousarray(as_numpy(verts), dtype=np.float64)
    f = np.ascontiguousarray(as_numpy(faces), dtype=np.int64)
    W = -sp.csc_matrix(igl.cotmatrix(v, f))
    M = sp.csc_matrix(igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI))
    d = M.diagonal()
    if (d <= 0).any():
        bad = int(np.flatnonzero(d <= 0)[0])
        raise ValueError(f"verts: vertex {bad} has zero area (isolated or degenerate); remove unreferenced vertices")
    return W, M


def _cache_key(v: np.ndarray, f: np.ndarray, k: int, normalize_area: bool, backend: str) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(v).tobytes())
    h.update(np.ascontiguousarray(f).tobytes())
    h.update(f"{v.shape}{f.shape}{k}{normalize_area}{backend}".encode())
    return h.hexdigest()


def _available_backend() -> str:
    """The fastest usable factorisation: ``'cholmod'`` > ``'cholespy'`` > ``'splu'`` (usable by what
    it can do, not by import success: :func:`shellfit.linalg.backend_problem`)."""
    from shellfit.linalg import backend_problem

    for name in ("cholmod", "cholespy"):
        if backend_problem(name) is None:
            return name
    return "splu"


def _inverse_operator(A: sp.spmatrix, backend: str):
    """A LinearOperator applying ``A^{-1}`` (``A`` symmetric positive definite) through a sparse factorisation."""
    n = A.shape[0]
    if backend == "auto":
        backend = _available_backend()
    if backend == "cholmod":
        try:
            from sksparse.cholmod import cholesky
        except ImportError as exc:  # pragma: no cover - optional
            raise ImportError("backend='cholmod' needs scikit-sparse: pip install scikit-sparse "
                              "(with libsuitesparse-dev)") from exc
        mv = cholesky(sp.csc_matrix(A))
    elif backend == "cholespy":
        try:
            import torch
            from cholespy import CholeskySolverD, MatrixType
        except ImportError as exc:  # pragma: no cover - optional
            raise ImportError("backend='cholespy' needs cholespy: pip install 'shellfit[fast]'") from exc
        A = sp.coo_matrix(A)
        solver = CholeskySolverD(n, torch.as_tensor(A.row, dtype=torch.int32), torch.as_tensor(A.col, dtype=torch.int32),
                                 torch.as_tensor(A.data, dtype=torch.float64), MatrixType.COO)

        def mv(b):
            b = torch.as_tensor(np.asarray(b, dtype=np.float64).reshape(n, -1).copy())
            x = torch.zeros_like(b)
            solver.solve(b, x)
            return x.numpy().reshape(np.shape(b)[0], -1).squeeze()
    elif backend == "splu":
        lu = sla.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A")
        mv = lu.solve
    else:
        raise ValueError(f"backend: expected 'auto', 'cholmod', 'cholespy' or 'splu', got {backend!r}")
    return sla.LinearOperator((n, n), matvec=mv, dtype=np.float64)


def laplace_beltrami_basis(verts, faces=None, k: int = 100, normalize_area: bool = True, backend: str = "auto",
                           cache: bool = True) -> LBBasis:
    """The ``k`` smallest Laplace–Beltrami eigenpairs of a mesh (cached per mesh).

    Parameters
    ----------
    verts : (V, 3) float array or tensor, or a mesh object with ``.vertices`` and ``.faces``
        (e.g. ``trimesh.Trimesh``) when ``faces`` is None
    faces : (F, 3) integer array or tensor, or None
        A manifold, consistently oriented triangle mesh; boundaries (Neumann condition) and
        several connected components are allowed (raw meshes: see :func:`.repair.repair_mesh`).
    k : int
        Number of eigenpairs, ``1 <= k < V``.
    normalize_area : bool
        Scale the mesh to unit total area first (eigenvalues then are scale-free; this is the
        usual choice for matching shapes of different sizes). The factor is stored in ``scale``.
    backend : {'auto', 'cholmod', 'cholespy', 'splu'}
        Sparse factorisation used as the shift-invert operator (``'auto'``: the fastest installed;
        all give the same eigenpairs to round-off).
    cache : bool
        Reuse a basis computed for the same vertices, faces and options.

    Returns
    -------
    LBBasis

    Raises
    ------
    ValueError
        Bad shapes, non-manifold or inconsistently oriented faces, ``k`` out of range.
    """
    if faces is None:
        if not (hasattr(verts, "vertices") and hasattr(verts, "faces")):
            raise ValueError(f"faces: expected an (F, 3) array, or verts to be a mesh object with .vertices and "
                             f".faces, got faces=None and verts of type {type(verts).__name__}")
        verts, faces = verts.vertices, verts.faces
    v = np.ascontiguousarray(as_numpy(verts), dtype=np.float64)
    f = np.ascontiguousarray(as_numpy(faces), dtype=np.int64)
    validate_verts(v)
    if v.ndim != 2:
        raise ValueError(f"verts: expected a single mesh (V, 3), got shape {v.shape}")
    validate_faces(f, v.shape[0])
    try:
        validate_manifold(f)
    except ValueError as exc:
        raise ValueError(f"{exc}; shellfit.correspondence.repair_mesh repairs raw meshes") from None
    n = v.shape[0]
    if not isinstance(k, (int, np.integer)) or not 1 <= k < n:
        raise ValueError(f"k: expected an integer in [1, {n - 1}] for a mesh with {n} vertices, got {k}")
    backend = _available_backend() if backend == "auto" else backend
    key = _cache_key(v, f, int(k), normalize_area, backend)
    if cache and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    scale = 1.0
    if normalize_area:
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
        scale = 1.0 / np.sqrt(area)
        v = v * scale
    W, M = cotangent_laplacian(v, f)
    # shift slightly below zero so that W - sigma M is positive definite (W is only PSD)
    sigma = -1e-8 * float(W.diagonal().mean() / M.diagonal().mean())
    opinv = _inverse_operator(W - sigma * M, backend)
    rng = np.random.default_rng(0)
    v0 = rng.standard_normal(n)
    # a few extra pairs: single-vector Lanczos can miss a copy of a multiple eigenvalue at the end
    # of the requested range (seen on icospheres); the extra ones are dropped
    k_solve = int(min(n - 2, k + max(4, k // 20))) if n > k + 2 else int(k)
    ncv = min(n - 1, 2 * k_solve + 1)  # ARPACK's default; larger subspaces cost more than they save here
    evals, evecs = sla.eigsh(W, k=k_solve, M=M, sigma=sigma, which="LM", OPinv=opinv, v0=v0, tol=1e-10, ncv=ncv)
    order = np.argsort(evals)[: int(k)]
    evals, evecs = evals[order], evecs[:, order]
    # re-orthonormalise in the mass inner product: Phi <- Phi R^{-T}, Phi^T M Phi = R R^T
    G = evecs.T @ (M @ evecs)
    G = 0.5 * (G + G.T)
    R = np.linalg.cholesky(G)
    evecs = np.linalg.solve(R, evecs.T).T
    evals = np.maximum(evals, 0.0)
    # deterministic signs: the largest-magnitude entry of each eigenvector is positive
    sgn = np.sign(evecs[np.abs(evecs).argmax(0), np.arange(evecs.shape[1])])
    evecs = evecs * np.where(sgn == 0, 1.0, sgn)
    basis = LBBasis(v, f, evals, evecs, M, W, scale)
    if cache:
        _CACHE[key] = basis
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    log.debug("LB basis: %d vertices, k=%d, lambda_max=%.4g", n, k, evals[-1])
    return basis


def clear_basis_cache() -> None:
    """Forget all cached eigenbases."""
    _CACHE.clear()

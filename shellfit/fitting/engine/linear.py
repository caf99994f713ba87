r"""Linear solves of the block-arrow normal equations of a least-squares step.

The system of :class:`~shellfit.fitting.engine.problem.Linearization`,

.. math::
    \begin{pmatrix} H_{ff} & H_{fs} \\ H_{fs}^\top & H_{ss} \end{pmatrix}
    \begin{pmatrix} x_f \\ x_s \end{pmatrix} = \begin{pmatrix} b_f \\ b_s \end{pmatrix},

has a per-frame part ``H_ff`` that is block diagonal (``T`` blocks ``nf x nf``) or block
tridiagonal (temporal pair residuals) and a small shared part. Eliminating the frames gives the
Schur complement of the shared block (as in bundle adjustment, Triggs et al. 2000):

.. math:: (H_{ss} - H_{fs}^\top H_{ff}^{-1} H_{fs})\, x_s = b_s - H_{fs}^\top H_{ff}^{-1} b_f,
          \qquad x_f = H_{ff}^{-1} (b_f - H_{fs} x_s).

Block-diagonal ``H_ff`` is factorised by one batched ``torch.linalg.cholesky`` over the frames;
block-tridiagonal ``H_ff`` by block Cholesky elimination along the frames (sequential in ``T``).
Equality constraints ``C x = d`` on an all-shared problem go through
:class:`shellfit.linalg.KKTSolver`.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["NotPositiveDefinite", "solve_block_arrow", "dense_matrix", "solve_kkt"]


_DENSE_KKT = 64  # KKT systems up to this size are solved densely (torch); larger ones by shellfit.linalg


class NotPositiveDefinite(RuntimeError):
    """A block of the damped system is not positive definite."""


def _chol(A: torch.Tensor) -> torch.Tensor:
    L, info = torch.linalg.cholesky_ex(A)
    if bool((info != 0).any()):
        raise NotPositiveDefinite("damped normal matrix is not positive definite")
    return L


def _tridiag_factor(D: torch.Tensor, Lo: torch.Tensor):
    """Block Cholesky of the symmetric block-tridiagonal matrix (diagonal ``D (T, n, n)``, lower ``Lo (T-1, n, n)``)."""
    T = D.shape[0]
    chol, M = [], []
    prev = None
    for t in range(T):
        Dt = D[t]
        if t:
            Mt = torch.cholesky_solve(Lo[t - 1].T, prev).T             # Lo_{t-1} D'_{t-1}^{-1}
            Dt = Dt - Mt @ Lo[t - 1].T
            M.append(Mt)
        prev = _chol(Dt)
        chol.append(prev)
    return chol, M


def _tridiag_solve(fac, Lo: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Solve with a factor of :func:`_tridiag_factor`; ``b (T, n, r)``."""
    chol, M = fac
    T = b.shape[0]
    bp = [b[0]]
    for t in range(1, T):
        bp.append(b[t] - M[t - 1] @ bp[-1])
    x = [None] * T
    x[T - 1] = torch.cholesky_solve(bp[T - 1], chol[T - 1])
    for t in range(T - 2, -1, -1):
        x[t] = torch.cholesky_solve(bp[t] - Lo[t].T @ x[t + 1], chol[t])
    return torch.stack(x)


def solve_block_arrow(Hff, bf, Hfs=None, Hss=None, bs=None, Hoff=None):
    """Solve the block-arrow system through the Schur complement of the shared block.

    Parameters
    ----------
    Hff : (T, nf, nf) float tensor or None
    bf : (T, nf) float tensor or None
    Hfs : (T, nf, ns) float tensor or None
    Hss : (ns, ns) float tensor or None
    bs : (ns,) float tensor or None
    Hoff : (T - 1, nf, nf) float tensor or None
        Lower off-diagonal blocks ``(t + 1, t)`` of the per-frame part.

    Returns
    -------
    xf : (T, nf) float tensor or None
    xs : (ns,) float tensor or None

    Raises
    ------
    NotPositiveDefinite
    """
    if Hff is None:
        return None, torch.cholesky_solve(bs[:, None], _chol(Hss))[:, 0]
    rhs = bf[..., None] if Hfs is None else torch.cat([bf[..., None], Hfs], -1)   # (T, nf, 1 + ns)
    if Hoff is None:
        Y = torch.cholesky_solve(rhs, _chol(Hff))
    else:
        Y = _tridiag_solve(_tridiag_factor(Hff, Hoff), Hoff, rhs)
    if Hss is None:
        return Y[..., 0], None
    Yb, Ys = Y[..., 0], Y[..., 1:]                                   # H_ff^-1 b_f, H_ff^-1 H_fs
    S = Hss - torch.einsum("tfi,tfj->ij", Hfs, Ys)                   # Schur complement (ns, ns)
    r = bs - torch.einsum("tfi,tf->i", Hfs, Yb)
    xs = torch.cholesky_solve(r[:, None], _chol(0.5 * (S + S.T)))[:, 0]
    xf = Yb - (Ys @ xs)
    return xf, xs


def dense_matrix(Hff, Hfs=None, Hss=None, Hoff=None) -> torch.Tensor:
    """The full matrix of a block-arrow system (frames first, then shared), for checks."""
    T, nf = (0, 0) if Hff is None else Hff.shape[:2]
    ns = 0 if Hss is None else Hss.shape[0]
    dt = (Hff if Hff is not None else Hss).dtype
    A = torch.zeros(T * nf + ns, T * nf + ns, dtype=dt)
    for t in range(T):
        A[t * nf:(t + 1) * nf, t * nf:(t + 1) * nf] = Hff[t]
        if Hoff is not None and t + 1 < T:
            A[(t + 1) * nf:(t + 2) * nf, t * nf:(t + 1) * nf] = Hoff[t]
            A[t * nf:(t + 1) * nf, (t + 1) * nf:(t + 2) * nf] = Hoff[t].T
        if Hfs is not None:
            A[t * nf:(t + 1) * nf, T * nf:] = Hfs[t]
            A[T * nf:, t * nf:(t + 1) * nf] = Hfs[t].T
    if Hss is not None:
        A[T * nf:, T * nf:] = Hss
    return A


def solve_kkt(H: torch.Tensor, b: torch.Tensor, C: torch.Tensor, r: torch.Tensor):
    """Solve ``H x + C^T nu = b``, ``C x = r`` with :class:`shellfit.linalg.KKTSolver` (systems of
    at most 64 unknowns and constraints by one dense ``torch.linalg.solve``).

    Parameters
    ----------
    H : (n, n) float tensor, positive definite on ``ker C``
    b : (n,) float tensor
    C : (c, n) float tensor of full row rank
    r : (c,) float tensor

    Returns
    -------
    x : (n,) float tensor
    nu : (c,) float tensor
    """
    n, c = H.shape[0], C.shape[0]
    if n + c <= _DENSE_KKT:                      # small systems (model weights): one dense solve
        K = torch.zeros(n + c, n + c, dtype=H.dtype)
        K[:n, :n], K[:n, n:], K[n:, :n] = H, C.T, C
        sol, info = torch.linalg.solve_ex(K, torch.cat([b, r]))
        if bool(info != 0) or not bool(torch.isfinite(sol).all()) or torch.linalg.matrix_rank(C) < c:
            raise ValueError("C: the constraint rows are dependent or the KKT matrix is singular")
        return sol[:n], sol[n:]
    import scipy.linalg
    import scipy.sparse as sp

    from shellfit.linalg import KKTSolver
    Cn = C.detach().cpu().numpy().astype(np.float64)
    piv = scipy.linalg.qr(Cn, pivoting=True, mode="r")[1][:Cn.shape[0]]
    kkt = KKTSolver(sp.csr_matrix(H.detach().cpu().numpy()), Cn, piv, backend="scipy")
    x, nu = kkt.solve(b.detach().cpu().numpy(), r.detach().cpu().numpy())
    return torch.as_tensor(x, dtype=H.dtype), torch.as_tensor(nu, dtype=H.dtype)

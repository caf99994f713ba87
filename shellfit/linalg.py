"""One sparse solver interface: factorise once, solve many times.

* :class:`SparseSPDSolver` -- sparse symmetric positive definite systems ``A x = b``;
* :class:`KKTSolver` -- saddle-point systems with a few dense linear constraints,

  .. math:: \\begin{pmatrix} H & C^T \\\\ C & 0 \\end{pmatrix}
            \\begin{pmatrix} x \\\\ \\lambda \\end{pmatrix} = \\begin{pmatrix} g \\\\ r \\end{pmatrix},

  as used for Newton steps under the six rigid-motion constraints of every free shape. ``H`` may
  be singular (it is, along rigid motions) as long as it is positive definite on ``ker C``.

Backends, chosen at run time by what they can do (``backend="auto"`` takes the first usable one):
``"cholmod"`` (scikit-sparse: supernodal CHOLMOD, or with ``mode="auto"`` supernodal or simplicial
by the factor's flops per entry, with a reusable symbolic analysis; a
scikit-sparse without ``analyze``/``Factor.cholesky`` is not used), ``"cholespy"`` (CPU/GPU
sparse Cholesky wheel; analysis and factorisation in one call) and ``"scipy"`` (SuperLU, always
available; does not detect indefiniteness). All give the same results up to rounding.

The KKT system is solved by null-space elimination: ``m`` pivot unknowns ``p`` with ``C_p``
invertible are expressed through the others, ``x_p = C_p^{-1}(r - C_f x_f)``; the reduced matrix
``Z^T H Z = H_ff + L S L^T`` is the sparse ``H_ff`` plus a rank-``2m`` term (``L = [H_fp, C_f^T]``),
so one sparse Cholesky of ``H_ff`` and the Woodbury identity give an exact solve.

CHOLMOD (inside cholespy, and some scikit-sparse builds) prints ``CHOLMOD warning: ...`` lines
from C directly on file descriptor 1 when a factorisation fails. Factorisations run with fd 1
redirected to a temporary file; the captured lines are counted
(:func:`cholmod_warning_count`) and logged at debug level, and other captured output is written
back to fd 1. Nothing else reaches the process's standard output.

Examples
--------
>>> import numpy as np, scipy.sparse as sp
>>> A = sp.diags([4.0, 5.0, 6.0]).tocsr()
>>> SparseSPDSolver(A, backend="scipy").solve(np.array([4.0, 10.0, 18.0]))
array([1., 2., 3.])
"""
from __future__ import annotations

import functools
import contextlib
import ctypes
import logging
import os
import sys
import tempfile
import threading

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["SparseSPDSolver", "KKTSolver", "NotPositiveDefiniteError", "available_backends", "backend_problem",
           "solve_spd", "cholmod_warning_count", "capture_c_stdout"]

log = logging.getLogger(__name__)

_SYMBOLIC_CACHE_SIZE = 6


class NotPositiveDefiniteError(RuntimeError):
    """The matrix given to a Cholesky backend is not (numerically) positive definite."""


# ---------------------------------------------------------------- C-level stdout capture
_capture_lock = threading.Lock()
_capture_file = None
_warnings_seen = 0


def cholmod_warning_count() -> int:
    """Number of ``CHOLMOD warning`` lines captured (and logged) in this process so far."""
    return _warnings_seen


@functools.cache
def _libc():
    """The process's C library (loaded once: ``ctypes.CDLL`` costs ~1 ms per call), or ``None``."""
    try:
        return ctypes.CDLL(None)
    except OSError:  # pragma: no cover - platforms without a global libc
        return None


def _libc_fflush():
    try:
        _libc().fflush(None)  # C stdio buffers of every stream (printf output not yet written)
    except AttributeError:  # pragma: no cover - platforms without a global libc / fflush
        pass


@contextlib.contextmanager
def capture_c_stdout():
    """Redirect file descriptor 1 to a temporary file for the duration of the block.

    Lines starting with ``CHOLMOD warning`` are counted and logged (debug level); any other
    captured output is written back to fd 1 afterwards. Process-wide (fd 1 is shared by all
    threads): calls are serialised by a lock.
    """
    global _capture_file, _warnings_seen
    with _capture_lock:
        try:
            sys.stdout.flush()
        except (AttributeError, ValueError):
            pass
        _libc_fflush()
        if _capture_file is None:
            _capture_file = tempfile.TemporaryFile(mode="w+b")
        saved = os.dup(1)
        try:
            os.dup2(_capture_file.fileno(), 1)
            yield
        finally:
            _libc_fflush()
            os.dup2(saved, 1)
            os.close(saved)
            _capture_file.seek(0)
            text = _capture_file.read().decode("utf-8", "replace")
            _capture_file.seek(0)
            _capture_file.truncate()
            if text:  # also when the block raised (a failed factorisation)
                _warnings_seen += _route_captured(text)


def _route_captured(text: str) -> int:
    """Log the ``CHOLMOD warning`` lines of ``text``, write the rest back to fd 1; returns the count."""
    count, other = 0, []
    for line in text.replace("CHOLMOD warning", "\nCHOLMOD warning").splitlines():
        if line.startswith("CHOLMOD warning"):
            count += 1
            log.debug("captured: %s", line.strip())
        elif line.strip():
            other.append(line)
    if other:
        os.write(1, ("\n".join(other) + "\n").encode())
    return count


# ---------------------------------------------------------------- backends


def available_backends() -> list[str]:
    """Names of the usable backends, fastest first.

    A backend counts as usable when it can do what the solvers ask of it, not merely when it
    imports: see :func:`backend_problem`.
    """
    return [name for name in ("cholmod", "cholespy") if backend_problem(name) is None] + ["scipy"]


@functools.cache
def backend_problem(backend: str) -> str | None:
    """Why ``backend`` cannot be used here, or ``None`` when it can.

    The check is by capability: the module must import, offer the calls :class:`SparseSPDSolver`
    makes (for CHOLMOD, scikit-sparse < 0.5's ``analyze``/``cholesky``; 0.5 removed ``analyze``)
    and factorise and solve a 2 x 2 SPD system correctly. The answer is cached per process.

    Parameters
    ----------
    backend : {"cholmod", "cholespy", "scipy"}

    Returns
    -------
    str or None
        A one-line reason naming the pip extra, or ``None``.

    Examples
    --------
    >>> backend_problem("scipy") is None
    True
    """
    A = sp.csc_matrix(np.array([[4.0, 1.0], [1.0, 3.0]]))
    b = np.array([1.0, 2.0])
    x_true = np.array([1.0, 7.0]) / 11.0
    if backend == "scipy":
        return None
    if backend == "cholmod":
        try:
            from sksparse import cholmod
        except ImportError as exc:
            return f"scikit-sparse is not installed ({exc}); pip install 'shellfit[cholmod]' (needs libsuitesparse-dev)"
        missing = [n for n in ("analyze", "cholesky", "CholmodNotPositiveDefiniteError") if not hasattr(cholmod, n)]
        if missing:
            return (f"scikit-sparse lacks {', '.join(missing)} (version 0.5 removed analyze); "
                    "pip install 'shellfit[cholmod]' installs a version < 0.5")
        try:
            x = cholmod.analyze(A, mode="supernodal", ordering_method="amd").cholesky(A)(b)
        except Exception as exc:  # noqa: BLE001 -- any failure of the probe means "not usable"
            return f"scikit-sparse CHOLMOD failed a 2 x 2 test factorisation ({type(exc).__name__}: {exc})"
    elif backend == "cholespy":
        try:
            import cholespy
        except ImportError as exc:
            return f"cholespy is not installed ({exc}); pip install 'shellfit[fast]'"
        try:
            coo = A.tocoo()
            f = cholespy.CholeskySolverD(2, coo.row.astype(np.int32), coo.col.astype(np.int32), coo.data,
                                         cholespy.MatrixType.COO)
            xx = np.zeros((2, 1))
            f.solve(np.ascontiguousarray(b[:, None]), xx)
            x = xx[:, 0]
        except Exception as exc:  # noqa: BLE001
            return f"cholespy failed a 2 x 2 test factorisation ({type(exc).__name__}: {exc})"
    else:
        raise ValueError(f"backend: expected 'cholmod', 'cholespy' or 'scipy', got {backend!r}")
    if not np.allclose(x, x_true, rtol=1e-10, atol=1e-12):
        return f"{backend} solved a 2 x 2 test system wrongly ({x} instead of {x_true})"
    return None


def _resolve(backend: str) -> str:
    avail = available_backends()
    if backend == "auto":
        return avail[0]
    if backend not in ("cholmod", "cholespy", "scipy"):
        raise ValueError(f"backend: expected 'auto', 'cholmod', 'cholespy' or 'scipy', got {backend!r}")
    if backend not in avail:
        raise ValueError(f"backend {backend!r} is not usable: {backend_problem(backend)}")
    return backend


def _ordering(n: int) -> str:
    """CHOLMOD fill-reducing ordering: AMD for small systems, nested dissection (METIS) for large
    ones, where it roughly halves the factor of multi-shape (path, spider) Hessians."""
    return "amd" if n < _NESDIS_MIN else "nesdis"


_NESDIS_MIN = 20000

# Supernodal CHOLMOD pays off through dense (BLAS-3) kernels when the factor has many flops per
# stored entry; below this ratio (sum of squared column counts of L over nnz(L)) the simplicial
# factorisation is faster on one thread. Measured on the FAUST (502 vertices) path systems: ratio
# 70 (one shape, n = 1506) simplicial 2.7 against supernodal 3.8 ms, ratio 133 (two shapes)
# 17.6 against 29 ms, ratio 203 (three shapes) 56 against 39 ms; cactus one shape (ratio 245)
# 256 against 116 ms.
_SIMPLICIAL_MAX_RATIO = 160.0
# Above this size the check is skipped (supernodal): every larger system measured had a ratio above
# 200, and the check copies the factor (~0.1-0.3 s for the 47k-unknown cactus path factor).
_AUTO_MODE_MAX_N = 10000


def _flops_per_entry(factor) -> float:
    """``sum_j c_j^2 / nnz(L)`` for the column counts ``c_j`` of the factor's ``L`` (a copy of it)."""
    L = factor.copy().L()
    counts = np.diff(L.indptr).astype(np.float64)
    return float(counts @ counts) / max(L.nnz, 1)


def _canonical_info(A):
    """:func:`_pattern_info` of a canonical float64 CSR matrix with a symmetric pattern, else ``None``."""
    if sp.isspmatrix_csr(A) and A.dtype == np.float64 and A.has_canonical_format:
        info = _pattern_info(A)
        if info.transpose is not None:
            return info
    return None


def _as_csc(A, info=None):
    """``A`` as a float64 CSC matrix (CHOLMOD and cholespy take CSC).

    A true conversion, not the CSR arrays read as CSC (the transpose): the Hessians are
    symmetric only to rounding (~1e-13), and on the FAUST path systems that rounding difference
    alone changes the Newton trajectory in its strongly regularised phase (mean -> low_reg_003:
    22 vs 35 iterations, same minimum). A canonical CSR matrix whose sparsity pattern is symmetric
    (every Hessian of this library) is converted by one gather of its values with the pattern's
    cached transpose permutation (:func:`_pattern_info`): the CSC index arrays of such a matrix are
    its CSR ones, and the values are the same numbers as those of a general conversion.
    """
    info = _canonical_info(A) if info is None else info
    if info is not None:
        return sp.csc_matrix((A.data[info.transpose], A.indices, A.indptr), shape=A.shape)
    return sp.csc_matrix(A, dtype=np.float64)


class _PatternInfo:
    """What the solvers derive from one sparsity pattern, computed once: the transpose permutation
    (``None`` when the pattern is not symmetric) and, per pivot set, the KKT masks."""

    def __init__(self, A):
        n, nnz = A.shape[0], A.nnz
        self.rows = np.repeat(np.arange(n), np.diff(A.indptr))  # (nnz,) row of every entry
        t = sp.csr_matrix((np.arange(nnz, dtype=np.float64), A.indices, A.indptr), shape=A.shape).T.tocsr()
        t.sort_indices()
        same = (A.shape[0] == A.shape[1] and np.array_equal(t.indptr, A.indptr)
                and np.array_equal(t.indices, A.indices))
        self.transpose = t.data.astype(np.int64) if same else None
        self.hashes = _array_hashes(A)
        self.kkt = {}


_PATTERNS: dict = {}
_PATTERN_CACHE_SIZE = 16


def _array_hashes(A):
    """Hashes of the index arrays of a compressed sparse matrix (its exact pattern)."""
    return hash(A.indptr.tobytes()), hash(A.indices.tobytes())


def _pattern_info(A) -> _PatternInfo:
    """The cached :class:`_PatternInfo` of the canonical CSR matrix ``A``, keyed by its exact index
    arrays (their contents; the assembled Hessians of one pattern share the array objects, which
    are found first without hashing); the few most recently used patterns are kept."""
    for key, info in _PATTERNS.items():  # a handful of entries
        if info.indptr is A.indptr and info.indices is A.indices:
            break
    else:
        key = (A.shape, A.nnz, A.indptr.dtype.str, A.indices.dtype.str, *_array_hashes(A))
        info = _PATTERNS.get(key)
        if info is None:
            info = _PatternInfo(A)
            while len(_PATTERNS) >= _PATTERN_CACHE_SIZE:
                _PATTERNS.pop(next(iter(_PATTERNS)))
        info.indptr, info.indices = A.indptr, A.indices  # the arrays last seen (kept alive: ids stay unique)
    _PATTERNS.pop(key, None)
    _PATTERNS[key] = info  # (re)inserted last: most recently used
    return info


class SparseSPDSolver:
    """Factorise a sparse SPD matrix once and solve for many right-hand sides.

    Parameters
    ----------
    A : (n, n) scipy sparse matrix, symmetric positive definite
    backend : {"auto", "cholmod", "cholespy", "scipy"}

    symbolic_cache : dict, optional
        Reuse the symbolic analysis (fill-reducing ordering) between matrices of the same
        sparsity pattern, e.g. across Newton iterations and solves (cholmod backend). Keyed by
        the exact pattern; the few most recently used analyses are kept.
    mode : {"supernodal", "auto"}
        CHOLMOD factorisation (cholmod backend): supernodal (default), or, with a
        ``symbolic_cache``, chosen per pattern: the first matrix of a pattern is factorised
        supernodally and, when it has at most ``_AUTO_MODE_MAX_N`` rows and that factor has few
        flops per stored entry (below ``_SIMPLICIAL_MAX_RATIO``: thin factors such as one
        500-vertex shape, where the simplicial factorisation is faster), again simplicially, and
        the simplicial analysis is the one kept for the pattern (so every factor of a pattern has
        the same mode).

    Raises
    ------
    NotPositiveDefiniteError
        When the Cholesky backend finds a non-positive pivot (cholmod, cholespy).
    """

    def __init__(self, A, backend: str = "auto", symbolic_cache: dict | None = None, mode: str = "supernodal"):
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
        if mode not in ("supernodal", "auto"):
            raise ValueError(f"mode: expected 'supernodal' or 'auto', got {mode!r}")
        self.n = A.shape[0]
        self.backend = _resolve(backend)
        info = _canonical_info(A)
        A = _as_csc(A, info)
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze, cholesky

            try:
                with capture_c_stdout():
                    if symbolic_cache is not None:
                        # the CSC index arrays are the CSR ones when info is given: the same hashes
                        key = (A.shape[0], A.nnz, *(info.hashes if info is not None else _array_hashes(A)), mode)
                        sym = symbolic_cache.pop(key, None)
                        if sym is None:
                            # new pattern: supernodal, or simplicial when that factor has few flops
                            # per entry (_SIMPLICIAL_MAX_RATIO); refactorised then, so that every
                            # factor of a pattern has the same mode whatever the cache held before
                            # (identical iterates in worker processes)
                            sym = analyze(A, mode="supernodal", ordering_method=_ordering(A.shape[0]))
                            self._f = sym.cholesky(A)
                            if (mode == "auto" and A.shape[0] <= _AUTO_MODE_MAX_N
                                    and _flops_per_entry(self._f) < _SIMPLICIAL_MAX_RATIO):
                                sym = analyze(A, mode="simplicial", ordering_method=_ordering(A.shape[0]))
                                self._f = sym.cholesky(A)
                            while len(symbolic_cache) >= _SYMBOLIC_CACHE_SIZE:  # least recently used out
                                symbolic_cache.pop(next(iter(symbolic_cache)))
                        else:
                            self._f = sym.cholesky(A)
                        symbolic_cache[key] = sym  # (re)inserted last: most recently used
                    else:
                        self._f = cholesky(A, mode="supernodal", ordering_method=_ordering(A.shape[0]))
            except CholmodNotPositiveDefiniteError as exc:
                raise NotPositiveDefiniteError(str(exc)) from exc
        elif self.backend == "cholespy":
            import cholespy

            A.sort_indices()
            try:
                with capture_c_stdout():
                    self._f = cholespy.CholeskySolverD(self.n, A.indptr.astype(np.int32), A.indices.astype(np.int32),
                                                       A.data, cholespy.MatrixType.CSC)
            except ValueError as exc:  # cholespy reports "Matrix is not positive definite!"
                raise NotPositiveDefiniteError(f"cholespy: {exc}") from exc
            probe = self.solve(np.ones(self.n))
            if not np.all(np.isfinite(probe)):
                raise NotPositiveDefiniteError("cholespy: factorisation produced non-finite values")
        else:
            self._f = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                options={"SymmetricMode": True})

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``A x = b`` for ``b`` of shape ``(n,)`` or ``(n, k)``."""
        b = np.asarray(b, dtype=np.float64)
        if b.shape[0] != self.n:
            raise ValueError(f"b: expected {self.n} rows, got shape {b.shape}")
        if self.backend == "cholmod":
            return self._f(b)
        if self.backend == "cholespy":
            bb = np.ascontiguousarray(b if b.ndim == 2 else b[:, None])
            x = np.zeros_like(bb)
            self._f.solve(bb, x)
            return x if b.ndim == 2 else x[:, 0]
        return self._f.solve(b)


def solve_spd(A, b, backend: str = "auto") -> np.ndarray:
    """One-shot ``A^{-1} b`` for a sparse SPD ``A`` (see :class:`SparseSPDSolver`)."""
    return SparseSPDSolver(A, backend).solve(b)


def _kkt_masks(H, p, is_p):
    """For the canonical CSR ``H`` and pivots ``p``: the value positions in a pivot row or column,
    those on a pivot's diagonal, and the positions, rows and pivot numbers of the entries of the
    pivot columns (cached per pattern and pivots)."""
    info = _pattern_info(H)
    key = p.tobytes()
    out = info.kkt.get(key)
    if out is None:
        rows, cols = info.rows, H.indices
        zero = np.flatnonzero(is_p[rows] | is_p[cols])
        one = np.flatnonzero(is_p[rows] & (rows == cols))
        k_of = np.full(H.shape[0], -1, dtype=np.int64)
        k_of[p] = np.arange(p.shape[0])
        col_pos = np.flatnonzero(is_p[cols])
        out = (zero, one, col_pos, rows[col_pos], k_of[cols[col_pos]])
        if len(info.kkt) >= 8:
            info.kkt.pop(next(iter(info.kkt)))
        info.kkt[key] = out
    return out


class KKTSolver:
    """Exact solver for ``[[H, C^T], [C, 0]] [x; lam] = [g; r]`` with few dense constraints.

    Parameters
    ----------
    H : (n, n) scipy sparse, symmetric; positive definite on ``ker C`` and with ``H_ff`` (``H``
        without the pivot rows/columns) positive definite.
    C : (m, n) sparse or dense constraint matrix, ``m << n``.
    pivots : (m,) int array
        Unknowns eliminated through the constraints; ``C[:, pivots]`` must be invertible. For rigid
        constraints use :func:`shellfit.mesh.rigid.rigid_pivots`.
    backend, mode : see :class:`SparseSPDSolver`.
    """

    def __init__(self, H, C, pivots, backend: str = "auto", symbolic_cache: dict | None = None,
                 mode: str = "supernodal"):
        n = H.shape[0]
        C = C.toarray() if sp.issparse(C) else np.asarray(C, dtype=np.float64)
        m = C.shape[0]
        p = np.asarray(pivots, dtype=np.int64)
        if C.shape[1] != n:
            raise ValueError(f"C: expected {n} columns, got shape {C.shape}")
        if p.shape != (m,) or len(np.unique(p)) != m:
            raise ValueError(f"pivots: expected {m} distinct indices, got {p.shape}")
        H = sp.csr_matrix(H, dtype=np.float64)
        H.sum_duplicates()  # canonical: sorted indices, no duplicates (a no-op for assembled Hessians)
        is_p = np.zeros(n, dtype=bool)
        is_p[p] = True
        self.n, self.m, self.p, self.is_p, self.H = n, m, p, is_p, H
        Cp = C[:, p]
        cond = np.linalg.cond(Cp)
        if not np.isfinite(cond) or cond > 1e12:
            raise ValueError(f"pivots: C[:, pivots] is singular or ill-conditioned (cond {cond:.3g})")
        self.K = np.linalg.inv(Cp)  # (m, m)
        self.Cf = C.copy()
        self.Cf[:, p] = 0.0  # C restricted to the free unknowns, embedded in R^n
        # H0 = H_ff on the free unknowns and the identity on the pivots, same sparsity pattern as H;
        # the entries to clear / set and those of the pivot columns depend only on the pattern and
        # the pivots (cached)
        zero, one, col_pos, col_rows, col_k = _kkt_masks(H, p, is_p)
        data = H.data.copy()
        data[zero] = 0.0
        data[one] = 1.0
        H0 = sp.csr_matrix((data, H.indices, H.indptr), shape=(n, n))
        Hcols = np.zeros((n, m))  # H[:, p], the same numbers as a column slice
        Hcols[col_rows, col_k] = H.data[col_pos]
        Hfp = Hcols.copy()
        Hfp[p] = 0.0
        Hpp = Hcols[p]
        self._Hcols = Hcols  # H[:, p]: what x = 0 off the pivots and the multipliers need (no full H x)
        self.fact_matrix = H0  # the sparse matrix that is factorised
        self.fact = SparseSPDSolver(H0, backend, symbolic_cache, mode)
        self.L = np.hstack([Hfp, self.Cf.T])  # (n, 2m), zero rows at the pivots
        S = np.zeros((2 * m, 2 * m))
        S[:m, m:] = -self.K
        S[m:, :m] = -self.K.T
        S[m:, m:] = self.K.T @ Hpp @ self.K
        self.Y = self.fact.solve(self.L)  # (n, 2m)
        self.M = np.linalg.solve(np.eye(2 * m) + S @ (self.L.T @ self.Y), S)

    @property
    def backend(self) -> str:
        return self.fact.backend

    def _reduced_solve(self, b):
        y = self.fact.solve(b)
        return y - self.Y @ (self.M @ (self.L.T @ y))

    def solve(self, g: np.ndarray, r: np.ndarray | None = None):
        """Return ``(x (n,), lam (m,))`` with ``H x + C^T lam = g`` and ``C x = r`` (default 0)."""
        g = np.asarray(g, dtype=np.float64)
        x = np.zeros(self.n)
        rhs = g
        if r is not None and np.any(r):
            x[self.p] = self.K @ np.asarray(r, dtype=np.float64)
            rhs = g - self._Hcols @ x[self.p]  # = g - H x (x vanishes off the pivots)
        zt = rhs - self.Cf.T @ (self.K.T @ rhs[self.p])
        zt[self.p] = 0.0
        xf = self._reduced_solve(zt)
        xf[self.p] = 0.0
        x = xf
        x[self.p] = self.K @ ((0 if r is None else r) - self.Cf @ xf)
        lam = self.K.T @ (g[self.p] - self._Hcols.T @ x)  # (H x)[p] by symmetry of H: m rows, not a full product
        return x, lam

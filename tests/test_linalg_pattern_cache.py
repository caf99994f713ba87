"""The per-pattern caches of shellfit.linalg (the CSR -> CSC transpose permutation and the KKT
masks): the same numbers as the general conversion and column slices, bit for bit."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

import shellfit.linalg as la
from shellfit.linalg import KKTSolver, available_backends
from shellfit.mesh import icosphere, rigid_constraints, rigid_pivots, vertex_areas
from shellfit.shell import DiscreteShell


def _system(seed=0):
    v, f = icosphere(1)
    g = torch.Generator().manual_seed(seed)
    ref = v * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    de = ref + 0.02 * torch.randn(ref.shape, generator=g, dtype=torch.float64)
    H = DiscreteShell(f, eta=0.05).hessian_deformed(ref, de)
    H = (H + 0.1 * sp.identity(H.shape[0], format="csr")).tocsr()  # positive definite, same pattern
    H.data += 1e-13 * np.random.default_rng(seed).standard_normal(H.nnz)  # symmetric only to rounding
    return H, rigid_constraints(de, vertex_areas(de, f)), rigid_pivots(de)


def test_csc_of_a_symmetric_pattern_is_the_general_conversion():
    H, _, _ = _system()
    B, R = la._as_csc(H), sp.csc_matrix(H)
    assert la._pattern_info(H).transpose is not None
    assert np.array_equal(B.data, R.data) and np.array_equal(B.indices, R.indices)
    assert np.array_equal(B.indptr, R.indptr)
    assert abs(B - H.T.tocsc()).max() > 0  # the CSR arrays read as CSC would be the transpose: different numbers


def test_unsymmetric_pattern_takes_the_general_conversion():
    A = sp.csr_matrix(np.array([[2.0, 1.0, 0.0], [0.0, 3.0, 0.0], [1.0, 0.0, 4.0]]))
    assert la._pattern_info(A).transpose is None
    B = la._as_csc(A)
    assert (abs(B - A)).max() == 0 and sp.isspmatrix_csc(B)


def _uncached(monkeypatch):
    """The general path: no transpose permutation, masks and pivot columns computed directly."""
    class Info:
        transpose = None

    def masks(H, p, is_p):
        rows = np.repeat(np.arange(H.shape[0]), np.diff(H.indptr))
        cols = H.indices
        zero = np.flatnonzero(is_p[rows] | is_p[cols])
        one = np.flatnonzero(is_p[rows] & (rows == cols))
        Hc = H[:, p].tocoo()  # a column slice, as the solver did before the cache
        pos = np.array([np.flatnonzero((rows == i) & (cols == p[k]))[0] for i, k in zip(Hc.row, Hc.col)],
                       dtype=np.int64)
        return zero, one, pos, Hc.row.astype(np.int64), Hc.col.astype(np.int64)

    monkeypatch.setattr(la, "_pattern_info", lambda A: Info())
    monkeypatch.setattr(la, "_kkt_masks", masks)


@pytest.mark.parametrize("backend", available_backends())
def test_kkt_solves_are_bit_identical_with_and_without_the_cache(backend, monkeypatch):
    H, C, piv = _system(1)
    rng = np.random.default_rng(2)
    g, r = rng.standard_normal(H.shape[0]), rng.standard_normal(6)
    a = KKTSolver(H, C, piv, backend, symbolic_cache={})
    b0 = KKTSolver(H, C, piv, backend, symbolic_cache={})  # second use: every cache hit
    with monkeypatch.context() as m:
        _uncached(m)
        c = KKTSolver(H, C, piv, backend, symbolic_cache={})
    for s in (b0, c):
        assert np.array_equal(s.fact_matrix.data, a.fact_matrix.data)
        assert np.array_equal(s._Hcols, a._Hcols)
        x1, l1 = a.solve(g, r)
        x2, l2 = s.solve(g, r)
        assert np.array_equal(x1, x2) and np.array_equal(l1, l2)
    assert np.array_equal(a._Hcols, H[:, piv].toarray())
    x, _ = a.solve(g, r)
    np.testing.assert_allclose(C @ x, r, atol=1e-10)  # and it is a solution


def test_pattern_cache_keeps_the_most_recent_patterns(monkeypatch):
    monkeypatch.setattr(la, "_PATTERNS", {})
    mats = [sp.random(20, 20, density=0.2, random_state=s, format="csr") for s in range(la._PATTERN_CACHE_SIZE + 3)]
    for A in mats:
        A = (A + A.T + sp.identity(20)).tocsr()
        la._pattern_info(A)
    assert len(la._PATTERNS) == la._PATTERN_CACHE_SIZE

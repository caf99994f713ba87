import numpy as np
import pytest
import scipy.sparse as sp
import torch

from shellfit.linalg import KKTSolver, NotPositiveDefiniteError, SparseSPDSolver, available_backends, solve_spd
from shellfit.mesh import icosphere, rigid_constraints, rigid_pivots, vertex_areas
from shellfit.shell import DiscreteShell

BACKENDS = available_backends()


def laplacian_spd(n=60, seed=0):
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.08, random_state=seed)
    A = A + A.T
    return (sp.diags(np.abs(A).sum(1).A1 + 1.0) - A).tocsr(), rng.standard_normal(n)


@pytest.mark.parametrize("backend", BACKENDS)
def test_spd_solve_matches_dense(backend):
    A, b = laplacian_spd()
    x = SparseSPDSolver(A, backend).solve(b)
    np.testing.assert_allclose(x, np.linalg.solve(A.toarray(), b), rtol=1e-10, atol=1e-12)
    B = np.stack([b, 2 * b + 1], 1)
    np.testing.assert_allclose(SparseSPDSolver(A, backend).solve(B), np.linalg.solve(A.toarray(), B), rtol=1e-10)
    assert solve_spd(A, b, backend).shape == b.shape


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "scipy"])
def test_indefinite_matrix_is_reported(backend):
    A, _ = laplacian_spd()
    A = A - sp.diags(np.full(A.shape[0], 100.0))
    with pytest.raises(NotPositiveDefiniteError):
        SparseSPDSolver(A, backend)


def test_backend_validation():
    A, _ = laplacian_spd()
    with pytest.raises(ValueError, match="backend"):
        SparseSPDSolver(A, "nonsense")
    with pytest.raises(ValueError, match="square"):
        SparseSPDSolver(sp.random(3, 4), "scipy")


@pytest.mark.parametrize("backend", BACKENDS)
def test_kkt_rigid_system_matches_dense(backend):
    v, f = icosphere(1)
    ref = v * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    H = DiscreteShell(f, eta=0.05).hessian_deformed(ref, ref)  # PSD, six rigid null directions
    C = rigid_constraints(ref, vertex_areas(ref, f))
    piv = rigid_pivots(ref)
    rng = np.random.default_rng(1)
    g, r = rng.standard_normal(H.shape[0]), rng.standard_normal(6)
    x, lam = KKTSolver(H, C, piv, backend).solve(g, r)
    n = H.shape[0]
    K = np.block([[H.toarray(), C.toarray().T], [C.toarray(), np.zeros((6, 6))]])
    sol = np.linalg.solve(K, np.concatenate([g, r]))
    np.testing.assert_allclose(x, sol[:n], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(lam, sol[n:], rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(C @ x, r, atol=1e-10)


def test_kkt_bad_pivots():
    A, _ = laplacian_spd()
    C = np.zeros((1, A.shape[0]))
    C[0, 0] = 1.0
    with pytest.raises(ValueError, match="singular"):
        KKTSolver(A, C, [1])
    with pytest.raises(ValueError, match="pivots"):
        KKTSolver(A, C, [0, 1])


def test_symbolic_cache_reuses_analysis_and_keys_on_the_exact_pattern():
    pytest.importorskip("sksparse.cholmod")
    rng = np.random.default_rng(5)
    n = 60
    B = sp.random(n, n, density=0.08, random_state=7)
    A1 = (B @ B.T + 5 * sp.eye(n)).tocsc()
    D = sp.diags(1.0 + rng.random(n))
    A2 = (D @ A1 @ D).tocsc()  # same pattern, other values
    A3 = (A1 + 0.01 * sp.csc_matrix(np.ones((n, n)))).tocsc()  # dense: another pattern
    assert A3.nnz > A1.nnz
    cache: dict = {}
    b = rng.standard_normal(n)
    for k, A in enumerate((A1, A2, A3)):
        x = SparseSPDSolver(A, "cholmod", symbolic_cache=cache).solve(b)
        np.testing.assert_allclose(A @ x, b, atol=1e-10)
        assert len(cache) == (1 if k < 2 else 2)
    x = SparseSPDSolver(A2, "cholmod", symbolic_cache=cache).solve(b)  # reused from the cache
    np.testing.assert_allclose(A2 @ x, b, atol=1e-10)
    assert len(cache) == 2



def test_symbolic_cache_mode_follows_flops_per_entry(monkeypatch):
    """The analysis cached for a pattern is simplicial for thin factors (few flops per entry),
    supernodal for dense ones; every solve is exact either way."""
    cholmod = pytest.importorskip("sksparse.cholmod")
    import shellfit.linalg as la

    modes = []
    real = cholmod.analyze

    def spy(A, mode="auto", ordering_method="default", **kw):
        modes.append(mode)
        return real(A, mode=mode, ordering_method=ordering_method, **kw)

    monkeypatch.setattr(cholmod, "analyze", spy)
    rng = np.random.default_rng(3)
    n = 400
    thin = (sp.diags(np.full(n, 4.0)) - sp.diags(np.ones(n - 1), 1) - sp.diags(np.ones(n - 1), -1)).tocsc()
    B = rng.standard_normal((n, n))
    dense = sp.csc_matrix(B @ B.T + n * np.eye(n))
    b = rng.standard_normal(n)
    cache: dict = {}
    for A, expect in ((thin, ["supernodal", "simplicial"]), (dense, ["supernodal"])):
        modes.clear()
        f = SparseSPDSolver(A, "cholmod", symbolic_cache=cache, mode="auto")
        assert modes == expect
        np.testing.assert_allclose(A @ f.solve(b), b, atol=1e-9)
        # the first factor of a pattern is the one later calls give (bit for bit): no cache history
        np.testing.assert_array_equal(f.solve(b),
                                      SparseSPDSolver(A, "cholmod", symbolic_cache=cache, mode="auto").solve(b))
        modes.clear()
        A2 = (sp.diags(1.0 + rng.random(n)) @ A @ sp.diags(1.0 + rng.random(n))).tocsc()
        A2 = ((A2 + A2.T) / 2).tocsc()  # same pattern, other values: the cached analysis, no new one
        f2 = SparseSPDSolver(A2, "cholmod", symbolic_cache=cache, mode="auto")
        assert modes == []
        np.testing.assert_allclose(A2 @ f2.solve(b), b, atol=1e-9)
    modes.clear()  # above _AUTO_MODE_MAX_N rows no check: supernodal, however thin
    monkeypatch.setattr(la, "_AUTO_MODE_MAX_N", n - 1)
    SparseSPDSolver(thin + sp.eye(n, format="csc"), "cholmod", symbolic_cache={}, mode="auto")
    assert modes == ["supernodal"]
    modes.clear()  # the default mode stays supernodal (own cache entry), and a bad mode is refused
    SparseSPDSolver(thin, "cholmod", symbolic_cache=cache)
    assert modes == ["supernodal"]
    with pytest.raises(ValueError, match="mode"):
        SparseSPDSolver(thin, "cholmod", mode="simplicial")
    thin_ratio = la._flops_per_entry(real(thin, mode="supernodal").cholesky(thin))
    dense_ratio = la._flops_per_entry(real(dense, mode="supernodal").cholesky(dense))
    assert thin_ratio < la._SIMPLICIAL_MAX_RATIO < dense_ratio
    # closed form: a tridiagonal matrix has a fill-free factor with columns of 2 entries (the last
    # of 1), so (4 (n - 1) + 1) / (2 n - 1) flops per entry (the supernodal one stores some zeros)
    simplicial = la._flops_per_entry(real(thin, mode="simplicial", ordering_method="amd").cholesky(thin))
    assert simplicial == pytest.approx((4 * (n - 1) + 1) / (2 * n - 1), rel=1e-12)

# ---------------------------------------------------------------- C-level output, capabilities
_NPD_SCRIPT = """
import logging, sys
import numpy as np, scipy.sparse as sp
from shellfit.linalg import NotPositiveDefiniteError, SparseSPDSolver, cholmod_warning_count
logging.basicConfig(stream=sys.stderr, level=logging.DEBUG, format="%(name)s %(message)s")
A = (sp.diags(np.full(40, 2.0)) - sp.diags(np.ones(39), 1) - sp.diags(np.ones(39), -1)).tocsr()
A = A - sp.diags(np.full(40, 5.0))  # indefinite
try:
    SparseSPDSolver(A, backend=sys.argv[1])
    sys.stderr.write("factorised\\n")
except NotPositiveDefiniteError:
    sys.stderr.write("not positive definite\\n")
sys.stderr.write(f"count={cholmod_warning_count()}\\n")
"""


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "scipy"])
def test_cholmod_warnings_never_reach_stdout(backend):
    import os
    import subprocess
    import sys

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd()] + sys.path))
    out = subprocess.run([sys.executable, "-c", _NPD_SCRIPT, backend], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "not positive definite" in out.stderr
    assert out.stdout == ""  # nothing on fd 1, although CHOLMOD prints there
    count = int(out.stderr.strip().rsplit("count=", 1)[1])
    if backend == "cholespy":  # its bundled CHOLMOD prints a warning for a failed factorisation
        assert count >= 1
        assert "captured: CHOLMOD warning" in out.stderr


def test_capture_passes_other_output_through(capfd):
    import os

    from shellfit.linalg import capture_c_stdout, cholmod_warning_count

    n0 = cholmod_warning_count()
    with capture_c_stdout():
        os.write(1, b"CHOLMOD warning: fake one\nkept line\n")
    assert cholmod_warning_count() == n0 + 1
    out = capfd.readouterr().out
    assert "kept line" in out and "CHOLMOD" not in out


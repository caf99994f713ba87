"""DiscreteShell.hessian_sum (the one-pass diagonal block of a sum of shell energies) against the
separate Hessian blocks, finite differences, rigid invariance, the torch fallback and validation;
ShellNetwork.hessian (which uses it) against a naive per-edge assembly."""
import numpy as np
import pytest
import torch

from shellfit.geodesic import ShellNetwork
from shellfit.mesh import cylinder
from shellfit.shell import DiscreteShell, _native

from .test_shell import ellipsoid_pair
from .test_shell_native import needs_native


def _shapes(kind, n=5, seed=0):
    if kind == "sphere":
        v, d, f = ellipsoid_pair(subdiv=1, noise=0.04)
    else:
        v, f = cylinder(7, 5, radius=0.4, length=1.5)  # open: boundary edges carry no bending
        d = v.clone()
        d[:, 0] = d[:, 0] + 0.2 * d[:, 2] ** 2
    g = torch.Generator().manual_seed(seed)
    out = [v + t * (d - v) + 0.03 * torch.randn(v.shape, generator=g, dtype=torch.float64)
           for t in np.linspace(0.0, 1.0, n)]
    return torch.stack(out), f


def _separate(shell, x, R, a, D, b):
    """The naive sum of the separately assembled blocks."""
    H = 0
    for j in range(R.shape[0]):
        H = H + float(a[j]) * shell.hessian(R[j], x, "dd")
    for j in range(D.shape[0]):
        H = H + float(b[j]) * shell.hessian(x, D[j], "rr")
    return H


def _rel(A, B):
    return float(abs(A - B).max()) / float(abs(B).max())


@needs_native
@pytest.mark.parametrize("kind", ["sphere", "cylinder"])
@pytest.mark.parametrize("consts", [dict(eta=0.05), dict(eta=0.3, mu=2.0, lam=0.5), dict(eta=0.0)])
@pytest.mark.parametrize("terms", ["dd", "rr", "both"])
def test_hessian_sum_equals_the_separate_blocks(kind, consts, terms):
    S, f = _shapes(kind)
    native = DiscreteShell(f, backend="native", **consts)
    torch_sh = DiscreteShell(f, backend="torch", **consts)
    x = S[2]
    R, a = (S[[0, 1]], torch.tensor([0.7, 1.9], dtype=torch.float64)) if terms != "rr" else (None, None)
    D, b = (S[[3, 4, 0]], torch.tensor([0.4, 1.1, 2.5], dtype=torch.float64)) if terms != "dd" else (None, None)
    H = native.hessian_sum(x, R, a, D, b)
    Ht = torch_sh.hessian_sum(x, R, a, D, b)  # torch fallback: the sum of torch-kernel blocks
    z = S[:0]
    naive = _separate(torch_sh, x, z if R is None else R, a, z if D is None else D, b)
    P = native.pattern()
    assert (H.indptr == P.indptr).all() and (H.indices == P.indices).all()
    assert _rel(H, naive) < 1e-12
    assert _rel(Ht, naive) < 1e-12
    assert abs(H - H.T).max() < 1e-12 * abs(H).max()  # a sum of symmetric blocks


@needs_native
def test_hessian_sum_is_the_derivative_of_the_summed_gradient():
    S, f = _shapes("sphere")
    sh = DiscreteShell(f, eta=0.1)
    x, R, D = S[2], S[[0, 1]], S[[3, 4]]
    a, b = torch.tensor([1.3, 0.6], dtype=torch.float64), torch.tensor([0.8, 2.0], dtype=torch.float64)

    def grad(y):
        g = sum(float(a[j]) * sh.grad_deformed(R[j], y) for j in range(2))
        return g + sum(float(b[j]) * sh.grad_ref(y, D[j]) for j in range(2))

    H = sh.hessian_sum(x, R, a, D, b)
    v = torch.randn(x.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    h = 1e-6
    fd = ((grad(x + h * v) - grad(x - h * v)) / (2 * h)).reshape(-1).numpy()
    Hv = H @ v.reshape(-1).numpy()
    assert np.abs(Hv - fd).max() < 1e-6 * np.abs(Hv).max()


@needs_native
def test_hessian_sum_is_rigidly_equivariant():
    S, f = _shapes("cylinder")
    sh = DiscreteShell(f, eta=0.1)
    Q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64))
    t = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    a = torch.tensor([1.0, 0.5], dtype=torch.float64)
    H = sh.hessian_sum(S[2], S[[0, 1]], a, S[[3, 4]], a).toarray()
    RS = S @ Q.T + t
    H2 = sh.hessian_sum(RS[2], RS[[0, 1]], a, RS[[3, 4]], a).toarray()
    B = np.kron(np.eye(S.shape[1]), Q.numpy())  # the rotation on every vertex
    assert np.abs(B @ H @ B.T - H2).max() < 1e-10 * np.abs(H).max()


@needs_native
def test_hessian_sum_float32_matches_float64():
    S, f = _shapes("sphere")
    sh = DiscreteShell(f, eta=0.05)
    a = torch.tensor([1.0, 2.0], dtype=torch.float64)
    H64 = sh.hessian_sum(S[2], S[[0, 1]], a, S[[3, 4]], a)
    H32 = sh.hessian_sum(S[2].float(), S[[0, 1]].float(), a, S[[3, 4]].float(), a)
    assert _rel(H32, H64) < 1e-4


def test_hessian_sum_rejects_bad_arguments():
    S, f = _shapes("sphere")
    sh = DiscreteShell(f, eta=0.05)
    with pytest.raises(ValueError, match="refs"):
        sh.hessian_sum(S[2], S[0])
    with pytest.raises(ValueError, match="deformeds"):
        sh.hessian_sum(S[2], deformeds=S[:2, :5])
    with pytest.raises(ValueError, match="ref_weights"):
        sh.hessian_sum(S[2], S[:2], torch.ones(3))
    with pytest.raises(ValueError, match="deformed_weights"):
        sh.hessian_sum(S[2], deformeds=S[:2], deformed_weights=torch.ones(1))


@pytest.mark.parametrize("backend", ["auto", "torch"])
def test_network_hessian_equals_the_naive_per_edge_assembly(backend):
    S, f = _shapes("sphere", n=6)
    sh = DiscreteShell(f, eta=0.05, backend=backend)
    nv = S.shape[1]
    # two free shapes with a coupling in both orders, fixed shapes on both sides, repeated pairs
    edges = [(2, 0, 1.5), (0, 1, 0.7), (1, 0, 0.3), (1, 3, 2.0), (4, 1, 0.9), (2, 1, 0.4), (0, 5, 1.1)]
    net = ShellNetwork(sh, S[2:], 2, edges)
    x = S[:2]
    y = net.shapes(x)
    n = 3 * nv
    naive = np.zeros((2 * n, 2 * n))
    for a, b, w in edges:
        blocks = {("r", "r"): sh.hessian(y[a], y[b], "rr"), ("d", "d"): sh.hessian(y[a], y[b], "dd"),
                  ("r", "d"): sh.hessian(y[a], y[b], "rd")}
        for (sa, ia), (sb, ib) in [(("r", a), ("r", a)), (("d", b), ("d", b)), (("r", a), ("d", b))]:
            if ia < 2 and ib < 2:
                M = w * blocks[(sa, sb)].toarray()
                naive[ia * n:(ia + 1) * n, ib * n:(ib + 1) * n] += M
                if (sa, sb) == ("r", "d"):
                    naive[ib * n:(ib + 1) * n, ia * n:(ia + 1) * n] += M.T
    H = net.hessian(x).toarray()
    assert np.abs(H - naive).max() < 1e-12 * np.abs(naive).max()

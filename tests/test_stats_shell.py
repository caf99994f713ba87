"""Shell PCA and Shell PGA (need the shell energy and the geodesic solvers); tiny tubes."""
import math

import numpy as np
import pytest
import torch

from shellfit.mesh import apply_rigid, bend_cylinder, cylinder
from shellfit.stats import ShellPCA, ShellPGA, ShellPGALayer, load_model, mean_vertex_distance, model_layer

ETA = 1e-2


def _rotation(seed):
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _rot_z(phi):
    c, s = math.cos(phi), math.sin(phi)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _tube():
    return cylinder(n_around=8, n_along=6, radius=0.3, length=1.5)


def _bent(v, angle, direction=0.0, bulge=0.0):
    z = v[:, 2]
    w = v.clone()
    w[:, :2] = w[:, :2] * (1 + bulge * torch.exp(-((z - 0.75) / 0.3) ** 2))[:, None]
    r = _rot_z(direction)
    return bend_cylinder(w @ r, angle, length=1.5) @ r.T


@pytest.fixture(scope="module")
def three_tubes():
    v, f = _tube()
    shapes = torch.stack([_bent(v, 0.9, 0.0), _bent(v, 0.7, math.pi / 2, 0.2), _bent(v, 0.2, 0.3, -0.1)])
    return shapes, f


@pytest.fixture(scope="module")
def pga3(three_tubes):
    shapes, f = three_tubes
    return ShellPGA(eta=ETA, steps=2).fit(shapes, f)


def _rigid_copies(n=3):
    v, f = _tube()
    b = _bent(v, 0.6)
    return torch.stack([apply_rigid(b, _rotation(i), torch.tensor([i, -1.0, 2 * i], dtype=torch.float64))
                        for i in range(n)]), f


def test_shell_pca_rigid_copies_have_zero_variance():
    shapes, f = _rigid_copies()
    m = ShellPCA(eta=ETA).fit(shapes, f)
    assert m.n_modes == 0 or float(np.max(m.eigenvalues)) < 1e-10
    assert m.mean_energy < 1e-10


def test_shell_pga_rigid_copies_have_zero_variance():
    shapes, f = _rigid_copies()
    m = ShellPGA(eta=ETA, steps=2).fit(shapes, f)
    assert m.n_modes == 0 or float(np.max(m.eigenvalues)) < 1e-10
    assert np.abs(m.gram).max() < 1e-8


def test_shell_pca_modes_are_metric_orthonormal(three_tubes):
    shapes, f = three_tubes
    m = ShellPCA(eta=ETA).fit(shapes, f)
    # three shapes: two modes, plus at most a third of the size of the nonlinearity
    assert m.n_modes in (2, 3) and m.explained_variance()[1] > 0.9
    r = m.n_modes
    np.testing.assert_allclose(m.inner(m.modes, m.modes), np.eye(r), atol=1e-9)
    # the metric is 1/2 Hessian: g(u, u) ~ W[mean, mean + u] for a small u
    u = 1e-4 * m.modes[0]
    w = float(m.shell(m.mean, m.mean + u))
    assert w == pytest.approx(float(m.inner(u[None], u[None])[0, 0]), rel=1e-3)
    # training shapes (aligned to the mean) are reproduced with all modes
    rec = m.reconstruct(shapes[1])
    assert mean_vertex_distance(shapes[1], rec) < 1e-8
    torch.testing.assert_close(m.shoot(torch.zeros(r, dtype=torch.float64), steps=3), m.mean, atol=1e-8, rtol=0)
    # the gradient of sum_i W[s_i, .] vanishes at the mean (it is the elastic average)
    g = m.shell.grad_deformed(shapes, m.mean.expand_as(shapes)).sum(0)
    assert float(g.norm()) < 1e-6


def test_shell_pca_shooting_agrees_with_linear_for_small_steps(three_tubes):
    shapes, f = three_tubes
    m = ShellPCA(eta=ETA).fit(shapes, f)
    z = torch.tensor([0.05, 0.0], dtype=torch.float64)
    lin, shot = m.shape(z), m.shoot(z, steps=4)
    # second-order agreement: the difference is much smaller than the displacement
    assert float((lin - shot).norm()) < 0.05 * float((lin - m.mean).norm())


def test_pga_of_two_shapes_lies_on_their_geodesic():
    from shellfit.geodesic import geodesic

    v, f = _tube()
    a, b = _bent(v, 0.0), _bent(v, 1.0)
    k = 2
    m = ShellPGA(eta=ETA, steps=k).fit(torch.stack([a, b]), f)
    assert m.explained_variance()[0] > 0.999
    full = torch.as_tensor(geodesic(m.shell, a, b, steps=2 * k).path)
    step = mean_vertex_distance(full[k], full[k - 1], align=False)
    # the mean is the midpoint of the geodesic, up to a rigid motion
    assert mean_vertex_distance(full[k], m.mean) < 0.02 * step
    p_plus, p_minus = m.variations[0, 0], m.variations[0, 1]
    near = [min(mean_vertex_distance(full[i], p) for i in (k - 1, k + 1)) for p in (p_plus, p_minus)]
    assert max(near) < 0.05 * step
    # and p_+1, p_-1 lie on opposite sides of the mean
    d = sorted([mean_vertex_distance(full[k - 1], p_plus), mean_vertex_distance(full[k + 1], p_plus)])
    assert d[1] > 0.5 * step


def test_pga_principal_variations_are_weighted_averages(pga3):
    from shellfit.geodesic import elastic_average

    m = pga3
    a = m.eigenvectors[:, 0]
    shapes = torch.where(torch.as_tensor(a >= 0)[:, None, None], m.log_shells, m.reflections)
    w = torch.as_tensor(np.abs(a) / np.abs(a).sum())
    x = elastic_average(m.shell, shapes, weights=w).x
    assert mean_vertex_distance(m.variations[0, 0], torch.as_tensor(x)) < 1e-7  # same up to the gauge
    # polarised Gram matrix: symmetric, PSD up to the discretisation (W is only a squared distance
    # to second order), C_ii = K^2 W[mean, s_i1]
    np.testing.assert_allclose(m.gram, m.gram.T)
    assert np.linalg.eigvalsh(m.gram).min() > -1e-2 * np.trace(m.gram)
    dii = m.steps ** 2 * np.array([float(m.shell(m.mean, s)) for s in m.log_shells])
    np.testing.assert_allclose(np.diag(m.gram), dii, rtol=1e-12)
    # the tangent coordinates of the log shells reproduce the positive part of the Gram matrix
    x = m.tangent_coordinates(m.log_shells)
    lam, vec = np.linalg.eigh(m.gram)
    pos = (vec * np.maximum(lam, 0)) @ vec.T
    np.testing.assert_allclose(x @ x.T, pos, atol=1e-10 * np.trace(m.gram))
    np.testing.assert_allclose(np.sort(m.eigenvalues * 3), np.sort(lam[lam > 0]), rtol=1e-10)


def test_pga_projection_of_training_shape_recovers_it(pga3, three_tubes):
    shapes, _ = three_tubes
    m = pga3
    for i in range(3):
        res = m.project(shapes[i])
        q = res["scaled_log_shell"]
        # the scaled log shell is (almost) on M_J: W[q, x(w*)] << W[mean, q]
        assert res["energy"] < 1e-3 * float(m.shell(m.mean, q))
        if res["scale"] == 1:
            torch.testing.assert_close(q, res["log_shell"])
        assert abs(float(res["weights"].sum()) - 1) < 1e-12 and (res["weights"] >= 0).all()
        dist = mean_vertex_distance(shapes[i], m.mean)
        assert mean_vertex_distance(shapes[i], res["reconstruction"]) < 0.02 * dist
    # fewer modes: worse or equal reconstruction, and zero modes gives the mean
    r0 = m.project(shapes[0], n_modes=0)
    torch.testing.assert_close(r0["reconstruction"], m.mean)


def test_pga_save_load_round_trip(pga3, three_tubes, tmp_path):
    shapes, _ = three_tubes
    path = pga3.save(tmp_path / "pga.npz")
    m2 = load_model(path)
    assert isinstance(m2, ShellPGA) and m2.steps == 2 and m2.eta == ETA
    for k in ("mean", "log_shells", "reflections", "variations"):
        torch.testing.assert_close(getattr(m2, k), getattr(pga3, k), atol=0, rtol=0)
    np.testing.assert_array_equal(m2.gram, pga3.gram)
    torch.testing.assert_close(m2.shape(torch.tensor([1.0, -0.5])), pga3.shape(torch.tensor([1.0, -0.5])),
                               atol=1e-12, rtol=0)


def test_shell_pca_save_load_round_trip(three_tubes, tmp_path):
    shapes, f = three_tubes
    m = ShellPCA(eta=ETA, n_modes=1).fit(shapes, f)
    m2 = load_model(m.save(tmp_path / "spca.npz"))
    assert isinstance(m2, ShellPCA) and m2.n_modes == 1
    torch.testing.assert_close(m2.reconstruct(shapes[2]), m.reconstruct(shapes[2]), atol=1e-12, rtol=0)


def test_pga_serial_and_process_agree(three_tubes, pga3):
    shapes, f = three_tubes
    par = ShellPGA(eta=ETA, steps=2, executor="process", max_workers=2).fit(shapes, f)
    torch.testing.assert_close(par.reflections, pga3.reflections, atol=1e-10, rtol=0)
    torch.testing.assert_close(par.variations, pga3.variations, atol=1e-10, rtol=0)
    np.testing.assert_allclose(par.eigenvalues, pga3.eigenvalues, rtol=1e-10)


def test_pga_layer_gradient_matches_finite_differences(pga3):
    layer = model_layer(pga3, n_modes=1)
    assert isinstance(layer, ShellPGALayer) and layer.n_weights == 3
    w = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64, requires_grad=True)
    target = pga3.log_shells[0]
    # a rigid-invariant function of the output (the output's placement is a solver gauge)
    pga3.shell(target, layer(w)).backward()
    d = torch.tensor([0.2, -0.5, 0.3], dtype=torch.float64)
    h = 1e-5
    with torch.no_grad():
        fd = (pga3.shell(target, layer(w + h * d)) - pga3.shell(target, layer(w - h * d))) / (2 * h)
    assert float(w.grad @ d) == pytest.approx(float(fd), rel=1e-4, abs=1e-10)
    assert mean_vertex_distance(pga3.submanifold_point(w.detach()), layer(w.detach()).detach()) < 1e-7


def test_pga_sampling_and_validation(pga3):
    s = pga3.sample(2, generator=torch.Generator().manual_seed(0))
    assert s.shape == (2, *pga3.mean.shape) and torch.isfinite(s).all()
    torch.testing.assert_close(pga3.shape(torch.zeros(2)), pga3.mean)
    with pytest.raises(ValueError, match="steps"):
        ShellPGA(steps=0)
    with pytest.raises(ValueError, match="method"):
        pga3.shape(torch.ones(1), method="linear")
    with pytest.raises(ValueError, match="topology mismatch"):
        pga3.project(pga3.mean[:-1])


@pytest.mark.slow
def test_demo_writes_model_and_meshes(tmp_path, capsys):
    import json

    from shellfit.cli import main

    assert main(["demo", "--out", str(tmp_path / "demo"), "--shapes", "4", "--steps", "2", "--modes", "1",
                 "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (tmp_path / "demo" / "model.npz").is_file() and (tmp_path / "demo" / "pv_+1.ply").is_file()
    assert (tmp_path / "demo" / "pv_-1.ply").is_file() and (tmp_path / "demo" / "summary.json").is_file()
    assert s["kind"] == "pga" and s["n_modes"] == 1
    assert isinstance(load_model(tmp_path / "demo" / "model.npz"), ShellPGA)


def test_shell_pca_has_rank_n_from_the_offset_of_the_elastic_average():
    """Not centred: n modes; the n-th is the second-order offset of the elastic average from the
    centroid of the aligned shapes (its variance ~ spread^4, the others ~ spread^2)."""
    v, f = _tube()
    ratios = []
    for sc in (0.5, 0.25):
        shapes = torch.stack([_bent(v, 0.9 * sc, 0.0), _bent(v, 0.7 * sc, math.pi / 2, 0.2 * sc),
                              _bent(v, 0.2 * sc, 0.3, -0.1 * sc)])
        m = ShellPCA(eta=ETA).fit(shapes, f)
        assert m.eigenvalues.shape[0] == 3  # n modes, not n - 1
        u = m._aligned(shapes) - m.mean
        torch.testing.assert_close(m.offset, u.mean(0), atol=1e-12, rtol=0)
        assert float(m.offset.norm(dim=-1).mean()) > 1e-4 * float(u.norm(dim=-1).mean())  # sum u_i != 0
        gram = m.inner(u, u)
        p = np.eye(3) - 1.0 / 3
        centred = np.linalg.eigvalsh(p @ gram @ p)[::-1] / 3
        assert abs(centred[-1]) < 1e-12 * centred[0]  # centring removes exactly one direction
        # total variance about the elastic average = covariance + g(offset, offset)
        assert m.eigenvalues.sum() == pytest.approx(centred.sum() + m.offset_variance, rel=1e-10)
        ratios.append(m.eigenvalues[-1] / m.eigenvalues[0])
    assert ratios[0] / ratios[1] > 3.0  # halving the spread: lambda_n / lambda_1 drops ~4x

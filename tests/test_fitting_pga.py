"""Shell PGA motion-capture fitting and model-constrained editing (small synthetic tube model)."""
import json
import math

import numpy as np
import pytest
import torch

from shellfit.cli import main
from shellfit.fitting.shape_space import (ModelEditor, PGAMocapConfig, PGAMocapFitter, SubmanifoldSpace,
                                          anchor_energy, anchor_weights, carry_marker_points, carry_marker_vertices,
                                          edit, fit_mocap_pga, is_stats_model_file, load_handles, marker_positions,
                                          project_simplex, shell_anchor_solve, validate_handles)
from shellfit.mesh import apply_rigid, bend_cylinder, cylinder, rigid_nullspace, save_mesh
from shellfit.stats import EuclideanPCA, ShellPGA

ETA = 1e-3


def _rot(a, b):
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    rz = torch.tensor([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rx = torch.tensor([[1.0, 0.0, 0.0], [0.0, cb, -sb], [0.0, sb, cb]], dtype=torch.float64)
    return rz @ rx


def _bent(v, angle, direction=0.0, bulge=0.0):
    z = v[:, 2]
    w = v.clone()
    w[:, :2] = w[:, :2] * (1 + bulge * torch.exp(-((z - 0.75) / 0.3) ** 2))[:, None]
    r = _rot(direction, 0.0)
    return bend_cylinder(w @ r, angle, length=1.5) @ r.T


@pytest.fixture(scope="module")
def pga():
    v, f = cylinder(n_around=8, n_along=6, radius=0.25, length=1.5)
    shapes = torch.stack([_bent(v, 0.8, 0.0), _bent(v, 0.6, math.pi / 2, 0.2), _bent(v, 0.2, 0.3, -0.1),
                          _bent(v, -0.4, 0.2, 0.1)])
    return ShellPGA(eta=ETA, steps=2).fit(shapes, f)


@pytest.fixture(scope="module")
def model_file(pga, tmp_path_factory):
    return pga.save(tmp_path_factory.mktemp("pga") / "pga.npz")


def _model_shape(pga):
    """A point of the submanifold with known weights, and the space."""
    space = SubmanifoldSpace(pga)
    w = np.zeros(space.num_weights)
    w[0], w[1], w[3] = 0.5, 0.3, 0.2
    return space, w, space.point(w)


# ----------------------------------------------------------------- solvers


def _check_anchor_derivatives(pga, prior, x, idx, targets, coef, order, gen, weights=None):
    """Energy, gradient and Hessian of ``anchor_energy`` against central differences along a random
    direction; the Hessian is symmetric. Returns the Hessian."""
    e, g, H = anchor_energy(pga.shell, prior, x, idx, targets, coef, order, hessian=True, weights=weights)
    d = torch.randn(prior.shape, generator=gen, dtype=torch.float64)
    h = 1e-6
    ep, gp = anchor_energy(pga.shell, prior, x + h * d, idx, targets, coef, order, weights=weights)
    em, gm = anchor_energy(pga.shell, prior, x - h * d, idx, targets, coef, order, weights=weights)
    fd_e = (ep - em) / (2 * h)
    assert abs(fd_e - float((g * d).sum())) < 1e-6 * max(1.0, abs(fd_e))
    fd_g = ((gp - gm) / (2 * h)).reshape(-1).numpy()
    hd = H @ d.reshape(-1).numpy()
    assert np.linalg.norm(fd_g - hd) < 1e-5 * np.linalg.norm(hd)
    assert abs(H - H.T).max() < 1e-10
    return H


@pytest.mark.parametrize("order", ["frame", "model"])
def test_per_frame_objective_gradient_and_hessian_match_finite_differences(pga, order):
    gen = torch.Generator().manual_seed(1)
    prior = pga.mean
    x = pga.log_shells[0] + 0.01 * torch.randn(prior.shape, generator=gen, dtype=torch.float64)
    idx = torch.tensor([0, 5, 17, 17, 30])
    targets = x[idx] + 0.05 * torch.randn(5, 3, generator=gen, dtype=torch.float64)
    targets[2] = float("nan")
    coef = torch.tensor([3.0, 1.0, 0.0, 2.0, 5.0], dtype=torch.float64)
    _check_anchor_derivatives(pga, prior, x, idx, targets, coef, order, gen)


@pytest.mark.parametrize("order", ["frame", "model"])
def test_barycentric_anchor_gradient_and_hessian_match_finite_differences(pga, order):
    """Surface-point markers X_l = sum_k w_lk x[f_lk] (a shared vertex, a repeated triangle)."""
    gen = torch.Generator().manual_seed(2)
    prior = pga.mean
    x = pga.log_shells[1] + 0.01 * torch.randn(prior.shape, generator=gen, dtype=torch.float64)
    f = pga.faces
    idx = torch.stack([f[0], f[3], f[3], f[10], torch.tensor([4, 4, 9])])
    w = torch.rand(5, 3, generator=gen, dtype=torch.float64)
    w = w / w.sum(1, keepdim=True)
    targets = marker_positions(x, idx, w) + 0.05 * torch.randn(5, 3, generator=gen, dtype=torch.float64)
    targets[1] = float("nan")
    coef = torch.tensor([3.0, 0.0, 1.0, 2.0, 5.0], dtype=torch.float64)
    H = _check_anchor_derivatives(pga, prior, x, idx, targets, coef, order, gen, weights=w)
    # the marker term alone: its Hessian is exactly 2 B^T C B (x) I3 (quadratic, so FD is exact)
    _, _, H0 = anchor_energy(pga.shell, prior, x, idx[:0], targets[:0], coef[:0], order, hessian=True,
                             weights=w[:0])
    B = np.zeros((5, x.shape[0]))
    np.add.at(B, (np.repeat(np.arange(5), 3), idx.reshape(-1).numpy()), w.reshape(-1).numpy())
    ref = np.kron(B.T @ np.diag(2 * coef.numpy()) @ B, np.eye(3))
    assert np.abs((H - H0).toarray() - ref).max() < 1e-12
    with pytest.raises(ValueError, match="weights"):
        anchor_energy(pga.shell, prior, x, idx, targets, coef, order, weights=w[:, :2])


def test_vertex_marker_as_one_hot_weights_is_the_old_behaviour(pga):
    x = pga.log_shells[0]
    idx = torch.tensor([0, 5, 17, 17, 30])
    targets = x[idx] + 0.1
    coef = torch.tensor([3.0, 1.0, 0.5, 2.0, 5.0], dtype=torch.float64)
    e1, g1, H1 = anchor_energy(pga.shell, pga.mean, x, idx, targets, coef, hessian=True)
    idx3 = torch.stack([idx, (idx + 1) % x.shape[0], (idx + 2) % x.shape[0]], 1)
    w3 = torch.zeros(5, 3, dtype=torch.float64)
    w3[:, 0] = 1.0
    e3, g3, H3 = anchor_energy(pga.shell, pga.mean, x, idx3, targets, coef, hessian=True, weights=w3)
    assert e1 == pytest.approx(e3, rel=1e-14) and torch.allclose(g1, g3, atol=1e-14)
    assert abs(H1 - H3).max() < 1e-12
    i0, w0 = anchor_weights(idx)
    assert i0.shape == (5, 1) and bool((w0 == 1).all())
    names, vid, pts, _ = _synthetic_markers(pga, frames=2)
    cfg = PGAMocapConfig(gamma=1e3)
    fa = PGAMocapFitter(pga, names, vid, cfg).fit(pts, list(names))
    vid3 = np.stack([vid, (vid + 1) % x.shape[0], (vid + 7) % x.shape[0]], 1)
    fb = PGAMocapFitter(pga, names, vid3, cfg, weights=np.eye(3)[np.zeros(len(vid), dtype=int)]).fit(pts, list(names))
    assert torch.allclose(fa.verts, fb.verts, atol=1e-12)
    assert np.allclose(fa.residuals, fb.residuals, atol=1e-12)


def test_anchor_solve_recovers_a_rigid_copy_of_the_prior(pga):
    prior = pga.log_shells[1]
    R = _rot(0.4, -0.3)
    target = apply_rigid(prior, R, torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64))
    idx = torch.tensor([0, 7, 20, 33, 47])
    coef = torch.full((5,), 100.0, dtype=torch.float64)
    res = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target[idx], coef, tol=1e-10, max_iter=60)
    assert res.converged
    assert float((res.x - target).abs().max()) < 1e-6
    assert res.energy < 1e-12


def test_anchor_solve_stops_at_the_round_off_floor(pga):
    # a gradient tolerance below the round-off of E cannot be met: the solve stops there (not at
    # max_iter, with line searches that cannot change E) and reports it; same minimiser
    prior = pga.log_shells[1]
    idx = torch.tensor([0, 7, 20, 33, 47])
    target = apply_rigid(prior, _rot(0.2, 0.1), torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64))[idx]
    target = target + 0.05 * torch.tensor([[1.0, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 0, 0], [0, 1, 1]], dtype=torch.float64)
    coef = torch.full((5,), 50.0, dtype=torch.float64)  # markers not on a rigid copy of the prior: E > 0
    ref = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target, coef, tol=1e-9, max_iter=60)
    res = shell_anchor_solve(pga.shell, prior, pga.mean, idx, target, coef, tol=1e-300, max_iter=60)
    assert ref.converged and not ref.roundoff and res.energy > 1e-6
    assert res.roundoff and res.converged and res.iterations <= ref.iterations + 3
    assert float((res.x - ref.x).abs().max()) < 1e-8
    assert res.energy <= ref.energy + 1e-14 * ref.energy


def test_submanifold_jacobian_matches_finite_differences(pga):
    space, w, x = _model_shape(pga)
    space.settings = type(space.settings)(tol=1e-12, max_iter=50)
    J = space.jacobian(w, x)
    d = np.zeros(space.num_weights)
    d[1], d[0] = 1.0, -1.0  # along positive weights (central differences stay on the simplex)
    h = 1e-5
    fd = ((space.point(w + h * d, x) - space.point(w - h * d, x)) / (2 * h)).reshape(-1).numpy()
    Q, _ = np.linalg.qr(rigid_nullspace(x.numpy()))
    proj = lambda v: v - Q @ (Q.T @ v)  # noqa: E731  compare modulo rigid motions (gauge)
    jd = J @ d
    assert np.linalg.norm(proj(fd) - proj(jd)) < 1e-5 * np.linalg.norm(proj(jd))
    assert np.linalg.norm(J @ w) < 1e-8 * np.linalg.norm(J)  # x(c w) = x(w)


def test_project_simplex():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=7) * 2
        p = project_simplex(v)
        assert abs(p.sum() - 1) < 1e-12 and (p >= 0).all()
        for _ in range(5):  # optimality against random simplex points
            q = project_simplex(rng.normal(size=7))
            assert np.linalg.norm(p - v) <= np.linalg.norm(q - v) + 1e-12
    w = np.array([0.2, 0.3, 0.5])
    assert np.allclose(project_simplex(w), w)


def test_projection_finds_a_submanifold_point(pga):
    space, w, x = _model_shape(pga)
    w0 = space.mean_weights()
    w1, x1, f1 = space.project(x, w0, iters=15)
    f0 = float(pga.shell.energy_parts(x, pga.mean)["total"])
    assert f1 < 1e-3 * f0


# ----------------------------------------------------------------- mocap


def test_carry_marker_vertices_identity_and_subsample():
    v, _ = cylinder(n_around=8, n_along=6)
    names, idx, dist = carry_marker_vertices({"a": 3, "b": 17, "c": 40}, v, v)
    assert names == ("a", "b", "c") and idx.tolist() == [3, 17, 40] and dist.max() == 0
    sub = v[::2]
    _, idx2, dist2 = carry_marker_vertices({"a": 3}, v, sub)
    assert float(dist2[0]) == pytest.approx(float((sub - v[3]).norm(dim=-1).min()))
    with pytest.raises(ValueError, match="layout"):
        carry_marker_vertices({"a": 999}, v, v)


def test_carry_marker_points_closest_surface_point():
    v, f = cylinder(n_around=8, n_along=6)
    # same mesh: the marker is its vertex (weight 1 there), at distance 0
    names, idx, w, dist = carry_marker_points({"a": 3, "b": 17}, v, v, f)
    assert names == ("a", "b") and idx.shape == (2, 3) and dist.max() < 1e-12
    assert np.allclose(marker_positions(v, idx, w).numpy(), v[[3, 17]].numpy(), atol=1e-12)
    assert np.allclose(w.sum(1), 1) and (w >= 0).all()
    # a source vertex at a face centroid pushed outward: the closest point is the centroid
    c = v[f[5]].mean(0)
    n = torch.linalg.cross(v[f[5, 1]] - v[f[5, 0]], v[f[5, 2]] - v[f[5, 0]])
    n = n / n.norm()
    out = c + 0.01 * n
    src = torch.cat([v, out[None], c[None] - 0.01 * n])
    _, idx, w, dist = carry_marker_points({"o": v.shape[0], "i": v.shape[0] + 1}, src, v, f)
    X = marker_positions(v, idx, w)
    assert float((X[0] - c).norm()) < 1e-9 and abs(float(dist[0]) - 0.01) < 1e-9
    assert sorted(idx[0].tolist()) == sorted(f[5].tolist()) and np.allclose(w[0], 1 / 3)
    # spread: weights over the triangle's 1-rings that still reproduce the closest point
    _, idx_s, w_s, _ = carry_marker_points({"o": v.shape[0]}, src, v, f, spread=0.5)
    assert idx_s.shape[1] > 3 and np.allclose(w_s.sum(1), 1)
    assert set(f[5].tolist()) <= set(idx_s[0].tolist()) and (np.abs(w_s) > 1e-3).sum() > 3
    assert float((marker_positions(v, idx_s, w_s)[0] - c).norm()) < 1e-9
    with pytest.raises(ValueError, match="spread"):
        carry_marker_points({"a": 3}, v, v, f, spread=-1.0)
    with pytest.raises(ValueError, match="layout"):
        carry_marker_points({"a": 999}, v, v, f)


def test_mocap_fit_recovers_a_model_shape_from_surface_markers(pga):
    """Markers at points inside faces (barycentric), under a similarity: sub-mm fit, shape recovered."""
    space, w, x = _model_shape(pga)
    fid = np.arange(0, pga.faces.shape[0], 4)
    idx = pga.faces[fid].numpy()
    rng = np.random.default_rng(3)
    bw = rng.dirichlet(np.ones(3), size=len(fid))
    names = [f"S{i}" for i in range(len(fid))]
    X = marker_positions(x, idx, bw)
    R = _rot(0.3, 0.2)
    pts = apply_rigid(X, R, torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64), 1.3).numpy()[None]
    cfg = PGAMocapConfig(gamma=1e4, projection_iters=4, first_rounds=4, newton_tol=1e-10)
    fit = fit_mocap_pga(pga, pts, list(names), names, idx, config=cfg, weights=bw)
    s = fit.summary()
    assert s["rms_mm"] < 0.01 and abs(s["scale"] - 1.3) < 1e-2
    assert np.allclose(fit.marker_points(0), pts[0], atol=1e-4)
    from shellfit.mesh import procrustes
    R2, t2, c2 = procrustes(x, fit.verts[0], scale=True)
    assert float((apply_rigid(x, R2, t2, c2) - fit.verts[0]).norm(dim=-1).max()) < 5e-3


def _synthetic_markers(pga, frames=3, scale=1.3):
    space, w, x = _model_shape(pga)
    vid = np.arange(0, x.shape[0], 3)
    names = [f"M{i}" for i in range(len(vid))]
    seq = []
    for k in range(frames):
        R = _rot(0.3 + 0.05 * k, 0.2)
        seq.append(apply_rigid(x, R, torch.tensor([1.0 + 0.02 * k, 2.0, 0.5], dtype=torch.float64), scale)[vid])
    return names, vid, torch.stack(seq).numpy(), x


def test_mocap_fit_recovers_a_model_shape_from_its_markers(pga):
    names, vid, pts, x = _synthetic_markers(pga)
    cfg = PGAMocapConfig(gamma=1e4, projection_iters=4, first_rounds=4, newton_tol=1e-10)
    fit = fit_mocap_pga(pga, pts, [f"Subj:{n}" for n in names], names, vid, config=cfg)
    s = fit.summary()
    assert s["frames"] == 3 and s["markers"] == len(names)
    assert s["rms_mm"] < 1e-3 * 1000 * 0.01  # < 0.01 mm on a 1.5-unit tube
    assert abs(s["scale"] - 1.3) < 1e-2
    # the whole shape, not only the markers, is the model shape (up to the capture's similarity)
    from shellfit.mesh import procrustes
    R, t, c = procrustes(x, fit.verts[-1], scale=True)
    assert float((apply_rigid(x, R, t, c) - fit.verts[-1]).norm(dim=-1).max()) < 5e-3


def test_mocap_missing_markers_neither_crash_nor_bias(pga):
    names, vid, pts, _ = _synthetic_markers(pga, frames=2)
    pts = pts.copy()
    pts[1, 2] = np.nan
    pts[1, 5, 0] = np.nan
    labels = list(names)
    cfg = PGAMocapConfig(gamma=1e3)
    fit = fit_mocap_pga(pga, pts, labels, names, vid, config=cfg)
    assert np.isnan(fit.residuals[1, 2]) and np.isnan(fit.residuals[1, 5])
    assert np.isfinite(fit.residuals[0]).all()
    # the same as never having those markers in frame 1: same first frame, then drop the columns
    keep = [i for i in range(len(names)) if i not in (2, 5)]
    ref = PGAMocapFitter(pga, names, vid, cfg)
    fit0 = ref.fit(pts[:1], labels)
    assert torch.allclose(fit0.verts[0], fit.verts[0], atol=1e-12)
    assert np.isfinite(fit.summary()["rms_mm"])
    assert np.nanmax(fit.residuals) * 1000 < 5.0
    # the visible markers of frame 1 are fitted as well as in a clean frame
    assert np.nanmax(fit.residuals[1, keep]) < 2 * np.nanmax(fit.residuals[0]) + 1e-6


def test_mocap_validation(pga):
    names, vid, pts, _ = _synthetic_markers(pga, frames=1)
    with pytest.raises(ValueError, match="vertices"):
        PGAMocapFitter(pga, names, vid[:-1])
    with pytest.raises(ValueError, match="vertices"):
        PGAMocapFitter(pga, names, vid + 10_000)
    with pytest.raises(ValueError, match="gamma"):
        PGAMocapConfig(gamma=-1.0)
    with pytest.raises(ValueError, match="labels"):
        fit_mocap_pga(pga, pts, ["x"] * pts.shape[1], names, vid)
    bad = pts.copy()
    bad[0, 2:] = np.nan
    with pytest.raises(ValueError, match="visible"):
        fit_mocap_pga(pga, bad, names, names, vid)
    with pytest.raises(ValueError, match="Shell PGA"):
        PGAMocapFitter(EuclideanPCA().fit(pga.log_shells, pga.faces), names, vid)


def test_fit_mocap_cli_dispatches_on_a_stats_model(pga, model_file, tmp_path):
    pytest.importorskip("ezc3d")
    from shellfit.io.c3d import write_c3d

    names, vid, pts, _ = _synthetic_markers(pga, frames=3, scale=1000.0)  # a "mm-sized" subject, metres
    pts = pts / 1000.0
    c3d = write_c3d(tmp_path / "seq.c3d", pts, names, rate=120.0)
    (tmp_path / "layout.json").write_text(json.dumps({"CMU": {n: int(v) for n, v in zip(names, vid)}}))
    mesh = tmp_path / "mesh.ply"
    save_mesh(mesh, pga.mean, pga.faces)
    assert is_stats_model_file(model_file) and not is_stats_model_file(mesh)
    out = tmp_path / "out"
    rc = main(["fit-mocap", str(c3d), "--model", str(model_file), "--layout", "CMU", "--layout-file",
               str(tmp_path / "layout.json"), "--source-mesh", str(mesh), "--model-mesh", str(mesh),
               "--gamma", "1000", "--out", str(out), "--json"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    for k in ("rms_mm", "mean_mm", "max_mm", "frames", "seconds"):
        assert k in summary
    assert summary["frames"] == 3 and summary["rms_mm"] < 1.0 and summary["carried_max_mm"] == 0
    assert len(list((out / "meshes").glob("*.ply"))) == 3
    assert main(["fit-mocap", str(c3d), "--model", str(model_file), "--layout-file", str(tmp_path / "no.json"),
                 "--out", str(out)]) == 2


# ----------------------------------------------------------------- editing


def _handles(pga):
    idx = [0, 21, 47]
    y = pga.mean[idx].clone()
    y[2] += torch.tensor([0.1, 0.05, -0.05], dtype=torch.float64)
    return idx, y


def test_hard_edit_meets_the_handles(pga):
    idx, y = _handles(pga)
    res = edit(pga, idx, y)
    assert res.handle_error <= 1e-6
    assert res.model_handle_error > 1e-3  # the model alone does not reach them
    assert res.energy > 0 and np.isclose(res.weights.sum(), 1) and (res.weights >= 0).all()


def test_soft_edit_moves_monotonically_towards_the_handles(pga):
    idx, y = _handles(pga)
    ed = ModelEditor(pga, warm_start=False)
    hard = ed.edit(idx, y)
    errs, dists = [], []
    for wt in (0.1, 1.0, 10.0, 100.0, 1e4):
        r = ed.edit(idx, y, mode="soft", weight=wt)
        errs.append(float((r.verts[idx] - y).norm(dim=-1).sum()))
        dists.append(float((r.verts - hard.verts).abs().max()))
    assert all(a > b for a, b in zip(errs, errs[1:]))
    assert dists[-1] < 1e-3 * dists[0]
    assert errs[-1] < 1e-3


def test_hard_edit_with_handles_on_a_model_shape_returns_it(pga):
    space, w, x = _model_shape(pga)
    R = _rot(0.5, 0.3)
    target = apply_rigid(x, R, torch.tensor([0.2, 0.1, -0.3], dtype=torch.float64))
    idx = list(range(0, x.shape[0], 4))
    res = ModelEditor(pga, fit_iters=8).edit(idx, target[idx])
    assert res.handle_error <= 1e-6
    assert res.model_handle_error < 1e-4
    assert float((res.verts - target).abs().max()) < 1e-3
    assert res.energy < 1e-8


def test_edit_validation(pga):
    nv = pga.mean.shape[0]
    with pytest.raises(ValueError, match="indices"):
        validate_handles([0, nv], [[0, 0, 0]] * 2, nv)
    with pytest.raises(ValueError, match="repeated"):
        validate_handles([1, 1], [[0, 0, 0]] * 2, nv)
    with pytest.raises(ValueError, match="targets"):
        validate_handles([1, 2], [[0, 0, 0]], nv)
    with pytest.raises(ValueError, match="targets"):
        validate_handles([1], [[0, float("nan"), 0]], nv)
    with pytest.raises(ValueError, match="indices"):
        validate_handles([], [], nv)
    with pytest.raises(ValueError, match="mode"):
        edit(pga, [0], [[0, 0, 0]], mode="stiff")
    with pytest.raises(ValueError, match="weight"):
        edit(pga, [0], [[0, 0, 0]], mode="soft", weight=0.0)
    with pytest.raises(ValueError, match="Shell PGA"):
        ModelEditor(EuclideanPCA().fit(pga.log_shells, pga.faces))


def test_edit_cli(pga, model_file, tmp_path):
    idx, y = _handles(pga)
    hf = tmp_path / "h.json"
    hf.write_text(json.dumps({"indices": idx, "targets": y.tolist()}))
    assert load_handles(hf)[0] == idx
    out = tmp_path / "e.ply"
    assert main(["edit", str(model_file), "--handles", str(hf), "--out", str(out), "--json"]) == 0
    from shellfit.mesh import load_mesh
    v, _ = load_mesh(out)
    assert float((v[idx] - y).abs().max()) < 1e-5  # ply stores float32
    assert main(["edit", str(model_file), "--handles", str(hf), "--out", str(tmp_path / "s.ply"), "--soft", "10"]) == 0
    # errors: exit code 2
    assert main(["edit", str(model_file), "--handles", str(tmp_path / "none.json"), "--out", str(out)]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"indices": [0, 10_000], "targets": [[0, 0, 0], [1, 1, 1]]}))
    assert main(["edit", str(model_file), "--handles", str(bad), "--out", str(out)]) == 2
    bad.write_text(json.dumps({"indices": [0, 1], "targets": [[0, 0, 0]]}))
    assert main(["edit", str(model_file), "--handles", str(bad), "--out", str(out)]) == 2
    bad.write_text("{not json")
    assert main(["edit", str(model_file), "--handles", str(bad), "--out", str(out)]) == 2
    notmodel = tmp_path / "m.npz"
    np.savez(notmodel, a=np.zeros(3))
    assert main(["edit", str(notmodel), "--handles", str(hf), "--out", str(out)]) == 2
    pca = EuclideanPCA().fit(pga.log_shells, pga.faces).save(tmp_path / "pca.npz")
    assert main(["edit", str(pca), "--handles", str(hf), "--out", str(out)]) == 2
    assert main(["edit", str(model_file), "--handles", str(hf), "--out", str(tmp_path / "e.txt")]) == 2


@pytest.mark.data
def test_real_mocap_first_frames_with_the_faust_model(datadir):
    from pathlib import Path

    from shellfit.io.c3d import read_c3d
    from shellfit.body.markers import load_marker_layout
    from shellfit.mesh import load_mesh
    from shellfit.stats import load_model

    path = Path(__file__).resolve().parents[1] / "experiments" / "results" / "stats_faust" / "model_pga.npz"
    model = load_model(path)
    src, _ = load_mesh(datadir / "faust" / "tr_reg_000.ply")
    dst, _ = load_mesh(datadir / "faust" / "low_reg_000.ply")
    names, verts, dist = carry_marker_vertices(
        load_marker_layout(datadir / "mocap" / "markers_smpl_topology.json", "MPI"), src, dst)
    assert dist.max() < 0.07  # metres, nearest vertex on the 502-vertex mesh
    seq = read_c3d(datadir / "mocap" / "50002_hips.c3d")
    fit = fit_mocap_pga(model, seq.points, seq.labels, names, verts, frames=slice(0, 9, 4))
    s = fit.summary()
    assert s["frames"] == 3 and s["rms_mm"] < 25.0 and s["max_edge_stretch"] < 10
    # surface markers spread over the 1-rings (the experiment's default): carried much closer than
    # the nearest vertex (3.7 vs 23.6 mm mean), the closest points reproduced exactly
    faces = load_mesh(datadir / "faust" / "low_reg_000.ply")[1]
    lay = load_marker_layout(datadir / "mocap" / "markers_smpl_topology.json", "MPI")
    names2, idx, w, dist2 = carry_marker_points(lay, src, dst, faces, spread=0.5)
    assert names2 == names and dist2.mean() < 0.25 * dist.mean()
    _, idx_b, w_b, _ = carry_marker_points(lay, src, dst, faces)
    assert torch.allclose(marker_positions(dst, idx, w), marker_positions(dst, idx_b, w_b), atol=1e-9)
    fit2 = fit_mocap_pga(model, seq.points, seq.labels, names, idx, frames=slice(0, 9, 4), weights=w)
    s2 = fit2.summary()
    assert s2["frames"] == 3 and s2["rms_mm"] < 25.0 and s2["max_edge_stretch"] < 10


def test_holdout_validation_ranks_gammas_by_held_out_markers(pga):
    """Noise-free markers of a tube bent beyond the model: a tiny gamma stays near the prior
    (large held-out error), more weight moves the whole shape towards the markers, so held-out
    markers (never fitted) get closer too; the rule picks the admissible minimiser."""
    from shellfit.fitting.shape_space import holdout_validation

    v, _ = cylinder(n_around=8, n_along=6, radius=0.25, length=1.5)
    vid = np.arange(0, v.shape[0], 3)
    names = [f"M{i}" for i in range(len(vid))]
    pts = _bent(v, 1.2, 0.5)[vid].numpy()[None]
    gammas = (1e-3, 1.0, 1e5)
    configs = {g: PGAMocapConfig(gamma=g, first_rounds=1, first_newton_iters=30) for g in gammas}
    res = holdout_validation(pga, names, vid, pts, list(names), [0], configs, folds=2, max_fitted_rms=0.05)
    c = res["candidates"]
    assert set(c) == set(gammas) and res["folds"] == 2 and res["frames"] == [0]
    fitted = [c[g]["fitted_rms_mm"] for g in gammas]
    held = [c[g]["holdout_rms_mm"] for g in gammas]
    assert fitted[0] > fitted[1] > fitted[2]  # more weight, closer fitted markers
    assert held[0] > 1.5 * held[2]  # ... and closer held-out markers
    assert fitted[0] > 50.0  # tiny gamma is not admissible (> 50 mm), so the rule picks among the others
    admissible = [g for g in gammas if c[g]["fitted_rms_mm"] <= 50.0]
    assert res["best"] == min(admissible, key=lambda g: c[g]["holdout_rms_mm"])
    assert all(np.isfinite(c[g]["max_edge_stretch"]) and c[g]["max_edge_stretch"] >= 1.0 for g in gammas)
    # nothing admissible: the smallest fitted RMS wins
    res2 = holdout_validation(pga, names, vid, pts, list(names), [0], {1e-3: configs[1e-3]}, folds=2,
                              max_fitted_rms=1e-9)
    assert res2["best"] == 1e-3
    with pytest.raises(ValueError, match="folds"):
        holdout_validation(pga, names, vid, pts, list(names), [0], configs, folds=1)
    with pytest.raises(ValueError, match="configs"):
        holdout_validation(pga, names, vid, pts, list(names), [0], {}, folds=2)
    with pytest.raises(ValueError, match="bending_scale"):
        PGAMocapConfig(bending_scale=0.0)


def test_bending_dominated_frame_energy_still_fits_model_markers(pga):
    names, vid, pts, _ = _synthetic_markers(pga, frames=1)
    fb = PGAMocapFitter(pga, names, vid, PGAMocapConfig(gamma=1e4, bending_scale=10.0, first_rounds=2))
    assert fb.frame_shell.eta == pytest.approx(10.0 * pga.shell.eta)
    assert fb.space.shell.eta == pytest.approx(pga.shell.eta)  # the model's averages keep eta
    assert fb.fit(pts, list(names)).summary()["rms_mm"] < 0.1


def test_attach_option_parses_and_rejects_bad_values():
    from shellfit.cli import parse_attach

    assert parse_attach("vertex") is None
    assert parse_attach("surface") == 0.0
    assert parse_attach("spread=0.5") == 0.5
    for bad in ("spread=-1", "spread=x", "nearest", "spread="):
        with pytest.raises(ValueError, match="--attach"):
            parse_attach(bad)


def test_old_module_paths_re_export_the_shape_space_names():
    import importlib

    import shellfit.fitting as fitting
    from shellfit.fitting import shape_space

    # (the attribute shellfit.fitting.edit is the function edit, as before: import the modules by name)
    for mod in [importlib.import_module(f"shellfit.fitting.{m}") for m in ("edit", "pga_mocap", "pga_space")]:
        for name in mod.__all__:
            assert getattr(mod, name) is getattr(shape_space, name), (mod.__name__, name)
    for name in ("PGAMocapConfig", "PGAMocapFit", "PGAMocapFitter", "fit_mocap_pga", "carry_marker_vertices",
                 "EditResult", "ModelEditor", "edit", "load_handles"):
        assert getattr(fitting, name) is getattr(shape_space, name)

"""Marker placement re-estimated against given poses (placement.py) and the held-out placement of the fitter."""
import dataclasses

import numpy as np
import pytest
import torch

from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap.placement import binding_candidates, placement_basis, refit_binding, refit_placement
from shellfit.body.rotations import axis_angle_to_matrix

from .test_fitting_mocap import _TIGHT, markers, model, truth  # noqa: F401 (fixtures of the mocap tests)

D = torch.float64
RIGID = ((("spine05", "spine04"), "root"), (("spine02", "spine01"), "spine01"))


def _case(model, markers, seed=0, frames=6):
    g = torch.Generator().manual_seed(seed)
    body = MarkerBody(model, markers, rigid=RIGID)
    rv, rj = body.rest(0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D))
    rot = 0.4 * torch.randn(frames, body.num_joints, 3, generator=g, dtype=D)
    tr = torch.randn(frames, 3, generator=g, dtype=D)
    M = body.num_markers
    normal = 0.0095 + 0.003 * torch.randn(M, generator=g, dtype=D)
    slide = 0.02 * torch.randn(M, 2, generator=g, dtype=D)
    return body, rv, rj, rot, tr, normal, slide, g


def test_placement_basis_is_the_exact_affine_map_and_orthonormal_on_a_rigid_marker(model, markers):
    body, rv, rj, rot, tr, normal, slide, _ = _case(model, markers)
    cols = [0, 5, markers.names.index("LFWT"), markers.names.index("RFIN")]
    base, G = placement_basis(body, rv, rj, rot, tr, cols)
    assert base.shape == (4, rot.shape[0], 3) and G.shape == (4, rot.shape[0], 3, 3)
    want = body.skin(body.rest_markers(rv, normal, slide), rj, rot, tr)[:, cols].transpose(0, 1)   # (H, K, 3)
    x = torch.cat([normal[cols, None], slide[cols]], 1)                                              # (H, 3)
    torch.testing.assert_close(base + torch.einsum("hkxy,hy->hkx", G, x), want, rtol=0, atol=1e-12)
    # closed form: a marker skinned rigidly with the root turns its offset frame (n, u1, u2) by the root's
    # rotation, so G^T G = I (n, u1, u2 orthonormal) and G = R_root [n u1 u2]
    h = cols.index(markers.names.index("LFWT"))
    assert int(body.rigid_bone[cols[h]]) == 0
    GtG = G[h].transpose(-1, -2) @ G[h]
    torch.testing.assert_close(GtG, torch.eye(3, dtype=D).expand_as(GtG), rtol=0, atol=1e-12)
    R = axis_angle_to_matrix(rot[:, 0])                                                              # (K, 3, 3)
    F = R.transpose(-1, -2) @ G[h]                                                                   # rest frame
    torch.testing.assert_close(F, F[:1].expand_as(F), rtol=0, atol=1e-12)                            # one frame


def test_refit_placement_recovers_the_placement_and_solves_the_normal_equations(model, markers):
    body, rv, rj, rot, tr, normal, slide, g = _case(model, markers, seed=1)
    cols = [markers.names.index(n) for n in ("RFIN", "LKNE", "STRN", "C7")]
    obs = body.skin(body.rest_markers(rv, normal, slide), rj, rot, tr)                              # (K, M, 3)
    obs[2, cols[1]] = float("nan")                                                                    # a gap
    start_n, start_s = torch.full_like(normal, 0.0095), torch.zeros_like(slide)
    kw = dict(offset=0.0095, offset_std=0.003, slide_std=0.02, sigma=0.1)
    # noise-free markers, a tiny noise (the data term dominates the prior): the true placement
    n1, s1 = refit_placement(body, rv, rj, rot, tr, obs, cols, start_n, start_s, noise=1e-5, **kw)
    torch.testing.assert_close(n1[cols], normal[cols], rtol=0, atol=1e-8)
    torch.testing.assert_close(s1[cols], slide[cols], rtol=0, atol=1e-8)
    others = [i for i in range(body.num_markers) if i not in cols]
    assert torch.equal(n1[others], start_n[others]) and torch.equal(s1[others], start_s[others])   # untouched
    # with noise and a real prior: the minimiser of the whitened least squares (a wide robust scale makes the
    # Geman-McClure term the squared one to ~ (r / sigma)^2), from the normal equations
    noisy = obs + 0.004 * torch.randn(obs.shape, generator=g, dtype=D)
    nu = 0.005
    n2, s2 = refit_placement(body, rv, rj, rot, tr, noisy, cols, start_n, start_s, noise=nu, **{**kw, "sigma": 1e4})
    base, G = placement_basis(body, rv, rj, rot, tr, cols)
    std = torch.tensor([0.003, 0.02, 0.02], dtype=D)
    x0 = torch.tensor([0.0095, 0.0, 0.0], dtype=D)
    for h, c in enumerate(cols):
        ok = ~torch.isnan(noisy[:, c]).any(-1)
        A = (G[h][ok] * std).reshape(-1, 3)                                                          # (3 K', 3)
        b = (noisy[ok, c] - base[h][ok] - G[h][ok] @ x0).reshape(-1)
        z = torch.linalg.solve(A.T @ A / nu ** 2 + torch.eye(3, dtype=D), A.T @ b / nu ** 2)
        torch.testing.assert_close(n2[c], x0[0] + std[0] * z[0], rtol=0, atol=1e-9)
        torch.testing.assert_close(s2[c], std[1:] * z[1:], rtol=0, atol=1e-9)
    # a minimum of the objective (the robust term at this sigma): central differences of its gradient vanish
    def objective(nn, ss):
        p = body.skin(body.rest_markers(rv, nn, ss), rj, rot, tr)[:, cols]
        r2 = (torch.nan_to_num(p - noisy[:, cols]) ** 2).sum(-1)
        rho = 1e8 * r2 / (r2 + 1e8)
        return float(rho.sum() / nu ** 2 + (((nn[cols] - 0.0095) / 0.003) ** 2).sum() + ((ss[cols] / 0.02) ** 2).sum())
    e, f0 = 1e-6, objective(n2, s2)
    for c in cols:
        for k in range(3):
            hi, lo = (n2.clone(), s2.clone()), (n2.clone(), s2.clone())
            if k == 0:
                hi[0][c] += e
                lo[0][c] -= e
            else:
                hi[1][c, k - 1] += e
                lo[1][c, k - 1] -= e
            grad = (objective(*hi) - objective(*lo)) / (2 * e)
            curv = (objective(*hi) - 2 * f0 + objective(*lo)) / e ** 2
            assert curv > 0 and abs(grad) < 1e-4 * curv                          # |step to the minimum| < 0.1 um


def test_refit_placement_is_invariant_to_a_rigid_motion_of_the_world_and_keeps_fixed_parts(model, markers):
    body, rv, rj, rot, tr, normal, slide, g = _case(model, markers, seed=2)
    cols = [markers.names.index(n) for n in ("LWRA", "RSHO")]
    obs = body.skin(body.rest_markers(rv, normal, slide), rj, rot, tr)
    obs = obs + 0.003 * torch.randn(obs.shape, generator=g, dtype=D)
    kw = dict(offset=0.0095, offset_std=0.003, slide_std=0.02, noise=0.005, sigma=0.1)
    start = (torch.full_like(normal, 0.0095), torch.zeros_like(slide))
    n1, s1 = refit_placement(body, rv, rj, rot, tr, obs, cols, *start, **kw)
    # the world turned and moved: the root rotation composed with Q, the translation and observations mapped alike
    Q = axis_angle_to_matrix(torch.tensor([0.3, -1.1, 0.7], dtype=D))
    t = torch.tensor([0.5, -0.2, 1.0], dtype=D)
    from shellfit.body.rotations import matrix_to_axis_angle
    R0 = axis_angle_to_matrix(rot[:, 0])
    rot2 = rot.clone()
    rot2[:, 0] = matrix_to_axis_angle(Q @ R0)
    root = rj[0]
    tr2 = (Q @ (tr + root)[..., None])[..., 0] - root + t                                        # joint 0 maps by Q, t
    assert torch.allclose(body.skin(body.rest_markers(rv, normal, slide), rj, rot2, tr2),
                          body.skin(body.rest_markers(rv, normal, slide), rj, rot, tr) @ Q.T + t, atol=1e-10)
    n2, s2 = refit_placement(body, rv, rj, rot2, tr2, obs @ Q.T + t, cols, *start, **kw)
    torch.testing.assert_close(n2, n1, rtol=0, atol=1e-8)                                          # 10 nm
    torch.testing.assert_close(s2, s1, rtol=0, atol=1e-8)
    # a zero std keeps that part at its prior mean; no columns: unchanged copies
    n3, s3 = refit_placement(body, rv, rj, rot, tr, obs, cols, *start, **{**kw, "slide_std": 0.0})
    assert torch.equal(s3[cols], torch.zeros(2, 2, dtype=D)) and not torch.equal(n3[cols], start[0][cols])
    n4, s4 = refit_placement(body, rv, rj, rot, tr, obs, [], normal, slide, **kw)
    assert torch.equal(n4, normal) and torch.equal(s4, slide) and n4 is not normal


def test_refit_placement_validates(model, markers):
    body, rv, rj, rot, tr, normal, slide, _ = _case(model, markers, frames=2)
    obs = body.skin(body.rest_markers(rv, normal, slide), rj, rot, tr)
    kw = dict(offset=0.0095, offset_std=0.003, slide_std=0.02, noise=0.005, sigma=0.1)
    for bad, name in ((dict(obs=obs[:1]), "obs"), (dict(tr=tr[:1]), "transl"), (dict(normal=normal[:3]), "normal"),
                      (dict(columns=[10_000]), "columns"), (dict(noise=0.0), "noise"), (dict(sigma=-1.0), "sigma"),
                      (dict(slide_std=-0.1), "slide_std")):
        a = dict(rot=rot, tr=tr, obs=obs, columns=[0], normal=normal, slide=slide, **kw)
        a.update(bad)
        with pytest.raises(ValueError, match=name):
            refit_placement(body, rv, rj, a.pop("rot"), a.pop("tr"), a.pop("obs"), a.pop("columns"), a.pop("normal"),
                            a.pop("slide"), **a)
    with pytest.raises(ValueError, match="holdout_placement"):
        MocapFitter(model, markers, MocapConfig(holdout_placement="fold"))


def test_held_out_placement_never_changes_the_poses_and_is_refitted_on_the_stage_two_poses(model, markers, truth):
    """The protocol: with ``holdout_placement="anchors"`` the held-out markers are placed on stage II's poses of the
    stage I frames; the poses are those of ``"stage1"`` exactly (the placement of a masked marker cannot reach them)."""
    held = ["LKNE", "RWRA"]
    cfg = MocapConfig(**{**_TIGHT, "offset_std": 0.003, "slide_std": 0.02})
    obs = truth["obs"].copy()
    cols = [markers.names.index(n) for n in held]
    obs[:, cols] += np.array([0.006, -0.004, 0.005])                      # the held-out markers sit off the model's
    modes = {"stage1": dict(holdout_placement="stage1"), "anchors": {}, "binding": dict(holdout_binding=True)}
    fits = {m: MocapFitter(model, markers, dataclasses.replace(cfg, **kw)).fit(
        obs, markers.names, shape=truth["logit"], holdout=held) for m, kw in modes.items()}
    a, s, ab = fits["anchors"], fits["stage1"], fits["binding"]
    assert torch.equal(a.pose, s.pose) and torch.equal(a.transl, s.transl)
    assert torch.equal(ab.pose, s.pose) and torch.equal(ab.transl, s.transl)
    others = [i for i in range(len(markers.names)) if i not in cols]
    assert torch.equal(a.markers.offsets[others], s.markers.offsets[others])
    assert torch.equal(a.slide[others], s.slide[others]) and not torch.equal(a.slide[cols], s.slide[cols])
    assert a.summary()["holdout_rms_mm"] < s.summary()["holdout_rms_mm"]
    # the same as refit_placement on the fit's poses of its stage I frames
    fitter = MocapFitter(model, markers, cfg)
    body = fitter._body(list(markers.names))
    with torch.no_grad():
        rv, rj = body.rest(a.betas)
    k = torch.as_tensor(a.shape_frames)
    rot = torch.cat([a.pose[k][:, :1], a.pose[k][:, body.kept[1:]]], 1)
    n, sl = refit_placement(body, rv, rj, rot, a.transl[k], torch.as_tensor(obs[a.shape_frames]), cols,
                            s.markers.offsets.to(D), s.slide, offset=cfg.offset, offset_std=cfg.offset_std,
                            slide_std=cfg.slide_std, noise=cfg.noise, sigma=cfg.sigma)
    torch.testing.assert_close(n, a.markers.offsets.to(D), rtol=0, atol=1e-9)
    torch.testing.assert_close(sl, a.slide, rtol=0, atol=1e-9)
    # with the binding (holdout_binding=True): refit_binding's placement, and its body predicts the held-out markers
    pb, n, sl, bones = refit_binding(body, rv, rj, rot, a.transl[k], torch.as_tensor(obs[a.shape_frames]), cols,
                                     s.markers.offsets.to(D), s.slide, offset=cfg.offset, offset_std=cfg.offset_std,
                                     slide_std=cfg.slide_std, noise=cfg.noise, sigma=cfg.sigma)
    torch.testing.assert_close(n, ab.markers.offsets.to(D), rtol=0, atol=1e-9)
    torch.testing.assert_close(sl, ab.slide, rtol=0, atol=1e-9)
    full = torch.cat([ab.pose[:, :1], ab.pose[:, body.kept[1:]]], 1)
    pred = pb.skin(pb.rest_markers(rv, n, sl), rj, full, ab.transl)
    np.testing.assert_allclose(ab.predicted[:, cols], pred[:, cols].numpy(), rtol=0, atol=1e-9)
    # without held-out markers the setting changes nothing
    plain = [MocapFitter(model, markers, dataclasses.replace(cfg, holdout_placement=m)).fit(
        obs, markers.names, shape=truth["logit"]) for m in ("stage1", "anchors")]
    assert torch.equal(plain[0].pose, plain[1].pose) and torch.equal(plain[0].slide, plain[1].slide)


def test_masked_start_lets_no_held_out_marker_inform_a_pose(model, markers, truth):
    """With the shape known and the placement fixed, the held-out markers' observations can reach stage II's poses
    only through its start: with ``holdout_start="masked"`` the poses do not depend on them at all (moved by 3 cm in
    every frame: bitwise the same poses); with ``"stage1"`` they do (the anchors start from poses that saw them)."""
    held = ["LSHO", "RFIN", "LKNE"]
    cols = [markers.names.index(n) for n in held]
    moved = truth["obs"].copy()
    moved[:, cols] += np.array([0.03, -0.02, 0.025])
    poses = {}
    for mode in ("masked", "stage1"):
        cfg = MocapConfig(**{**_TIGHT, "holdout_start": mode, "gn_iters": 3})
        poses[mode] = [MocapFitter(model, markers, cfg).fit(o, markers.names, shape=truth["logit"], holdout=held).pose
                       for o in (truth["obs"], moved)]
    assert torch.equal(poses["masked"][0], poses["masked"][1])
    assert (poses["stage1"][0] - poses["stage1"][1]).abs().max() > 1e-6
    with pytest.raises(ValueError, match="holdout_start"):
        MocapFitter(model, markers, MocapConfig(holdout_start="fold"))


def test_with_rigid_binds_only_the_given_markers_and_leaves_the_body_alone(model, markers):
    body, rv, rj, rot, tr, normal, slide, _ = _case(model, markers, seed=3)
    c = markers.names.index("RTHI")
    d = int(torch.argmax(body.skin_weights[c]))                                      # upperleg01.R
    bound = body.with_rigid([c], [d])
    assert int(bound.rigid_bone[c]) == d and int(body.rigid_bone[c]) == -1            # the original is unchanged
    rm = body.rest_markers(rv, normal, slide)
    a, b = body.skin(rm, rj, rot, tr), bound.skin(rm, rj, rot, tr)
    others = [i for i in range(body.num_markers) if i != c]
    torch.testing.assert_close(b[:, others], a[:, others], rtol=0, atol=0)
    # closed form: the rigid marker is W_d (p - j_d) + x_d of its rest point p, bone d's world rotation and joint
    _, wr, wj = bound.transforms(rj, rot, tr)
    p = (rm[c, :3] * body.bary[c][:, None]).sum(0) + rm[c, 3]
    want = (wr[:, d] @ (p - rj[d])[:, None])[..., 0] + wj[:, d]
    torch.testing.assert_close(b[:, c], want, rtol=0, atol=1e-12)
    assert (b[:, c] - a[:, c]).norm(dim=-1).max() > 1e-3                             # the binding matters here
    # -1 keeps the marker's skinning; the Jacobian of the bound body still equals autograd
    torch.testing.assert_close(body.with_rigid([c], [-1]).skin(rm, rj, rot, tr), a, rtol=0, atol=0)
    m, dr, _ = bound.skin_jacobian(rm, rj, rot[:1], tr[:1])
    jac = torch.autograd.functional.jacobian(lambda r: bound.skin(rm, rj, r, tr[:1]), rot[:1])   # (1, M, 3, 1, Jr, 3)
    torch.testing.assert_close(dr[0, c], jac[0, c, :, 0], rtol=0, atol=1e-10)
    for cols, bones in (([c], [d, d]), ([10_000], [0]), ([c], [body.num_joints])):
        with pytest.raises(ValueError, match="bones"):
            body.with_rigid(cols, bones)


def test_refit_binding_finds_the_bone_that_made_the_markers(model, markers):
    body, rv, rj, rot, tr, normal, slide, g = _case(model, markers, seed=4, frames=8)
    names = ("RTHI", "LSHO", "LKNE")
    cols = [markers.names.index(n) for n in names]
    cands = {c: binding_candidates(body, c) for c in cols}
    assert all(v[0] == -1 and len(v) >= 3 for v in cands.values())                  # the skin and >= 2 bones
    truth_bones = [cands[cols[0]][1], cands[cols[1]][2], -1]                       # two rigid, one skinned
    made = body.with_rigid(cols, truth_bones)
    obs = made.skin(made.rest_markers(rv, normal, slide), rj, rot, tr)
    kw = dict(offset=0.0095, offset_std=0.003, slide_std=0.02, noise=1e-4, sigma=0.1)
    start = (torch.full_like(normal, 0.0095), torch.zeros_like(slide))
    out, n, s, bones = refit_binding(body, rv, rj, rot, tr, obs, cols, *start, **kw)
    assert bones.tolist() == truth_bones
    torch.testing.assert_close(n[cols], normal[cols], rtol=0, atol=1e-6)
    torch.testing.assert_close(s[cols], slide[cols], rtol=0, atol=1e-6)
    pred = out.skin(out.rest_markers(rv, n, s), rj, rot, tr)
    torch.testing.assert_close(pred[:, cols], obs[:, cols], rtol=0, atol=1e-6)
    assert int(out.rigid_bone[cols[2]]) == -1 and int(body.rigid_bone[cols[0]]) == -1
    # the objective it compares: refit_placement's cost equals the placement objective evaluated directly
    noisy = obs + 0.004 * torch.randn(obs.shape, generator=g, dtype=D)
    kw2 = {**kw, "noise": 0.005}
    n2, s2, cost = refit_placement(body, rv, rj, rot, tr, noisy, cols, *start, return_cost=True, **kw2)
    p = body.skin(body.rest_markers(rv, n2, s2), rj, rot, tr)[:, cols]
    r2 = ((p - noisy[:, cols]) ** 2).sum(-1)
    want = (0.01 * r2 / (r2 + 0.01)).sum(0) / 0.005 ** 2 + ((n2[cols] - 0.0095) / 0.003) ** 2 + \
        ((s2[cols] / 0.02) ** 2).sum(-1)
    torch.testing.assert_close(cost, want, rtol=1e-10, atol=0)

"""Body shape under clothing (shellfit.fitting.clothing, Zhang et al. CVPR 2017) on tiny synthetic cases;
every stage runs through the fitting engine."""
import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing import (ClothingConfig, JointTerms, RestartConfig, ScanFrames, SequenceState,
                                       ShapeUnderClothing, SkinnedBody, TrackTerms, chain_skin_gaps, cloth_penalty,
                                       fit_canonical_shape, fit_shape, freeform_offsets, joint_cost,
                                       joint_sequence_fit, limb_chains, limb_restarts, point_to_surface_rms,
                                       frame_costs, keep_covered_frames, keep_lower_frames,
                                       pose_points, template_offsets, track, unpose_points)
from shellfit.fitting.clothing.fusion import uniform_laplacian
from shellfit.fitting.engine import SOLVER_NAME
from shellfit.fitting.scans import ScanSegmenter

D = torch.float64
_CFG = ClothingConfig.from_flat(points=800, iterations=5, track_iterations=6, rounds=1, yaw_candidates=4, initialise="yaw",
                                template_rounds=1, shape_rounds=1, template_inner=1, joint_iterations=5,
                                restart_refine=10)


@pytest.fixture(scope="module")
def model():
    return BodyModel.default(dtype=D)


@pytest.fixture(scope="module")
def body(model):
    return SkinnedBody(model, frozen=("eye", "toe", "finger", "thumb", "metacarpal"))


@pytest.fixture(scope="module")
def case(model):
    from data_tools.synthetic import clothed_scans, posed_sequences
    seq = posed_sequences(model, 1, 2, num_keyposes=2, pose_scale=0.1, seed=1)
    scans = clothed_scans(model, seq, style="tight", num_points=3000, seed=1)
    return seq, scans


@pytest.fixture(scope="module")
def tiny_fit(model, case):
    _, scans = case
    return ShapeUnderClothing(model, _CFG).fit(scans.points, scans.labels)


def _frames(pts, labs):
    return ScanFrames(pts, labs)


def _surface_samples(v, F, n, seed):
    rng = np.random.default_rng(seed)
    fi = rng.integers(0, len(F), n)
    b = rng.dirichlet(np.ones(3), n)
    return (v[F[fi]] * b[:, :, None]).sum(1), fi


def _clothed_template(model, body, z, thickness=0.02):
    from data_tools.synthetic import garment_regions
    from shellfit.body.markers import vertex_normals
    rv = body.rest(z)[0]
    reg = garment_regions(model)
    skin = (reg == 0).astype(float)
    D = torch.as_tensor(np.where(reg > 0, thickness, 0.0))[:, None] * vertex_normals(rv, body.faces)
    return D, skin


def _joint_case(model, body, frames=2, n=600, seed=8):
    """Scans of a clothed template (2 cm garment on the true shape) in ``frames`` poses."""
    from data_tools.synthetic import garment_regions
    z_true = torch.logit(torch.tensor([0.3, 0.7, 0.6, 0.35, 0.55, 0.45], dtype=D))
    Dt, skin = _clothed_template(model, body, z_true)
    C = body.rest(z_true)[0] + Dt
    rj = body.rest(z_true)[1]
    reg = garment_regions(model)
    g = torch.Generator().manual_seed(seed)
    Rs, ts, pts, labs = [], [], [], []
    for f in range(frames):
        R = axis_angle_to_matrix(0.15 * torch.randn(model.num_joints, 3, generator=g, dtype=D))
        t = torch.tensor([0.0, 0.05 * f, 0.0], dtype=D)
        p, fi = _surface_samples(body.pose(C, rj, R, t)["verts"].numpy(), body.faces_np, n, seed + f)
        Rs.append(R), ts.append(t), pts.append(p), labs.append(((reg[body.faces_np[fi]] > 0).sum(1) >= 2).astype(int))
    return z_true, C, Rs, ts, pts, labs, (skin[body.faces_np] > 0.5).all(1), g


def _fast_arm_case(model, body, n=600, seed=11):
    """Three frames of a clothed template whose right arm swings 0.5 rad per frame; frame 1's arm
    is then started 1.2 rad off (raised the wrong way)."""
    from data_tools.synthetic import garment_regions
    z_true = torch.logit(torch.tensor([0.3, 0.7, 0.6, 0.35, 0.55, 0.45], dtype=D))
    Dt, skin = _clothed_template(model, body, z_true)
    C = body.rest(z_true)[0] + Dt
    rj = body.rest(z_true)[1]
    reg = garment_regions(model)
    names = [nm.lower() for nm in model.joint_names]
    g = torch.Generator().manual_seed(seed)
    base = 0.05 * torch.randn(model.num_joints, 3, generator=g, dtype=D)
    base[~torch.isin(torch.arange(model.num_joints), body.active)] = 0
    arm, elbow = names.index("upperarm01.r"), names.index("lowerarm01.r")
    Rs, ts, pts, labs = [], [], [], []
    for f in range(3):
        pose = base.clone()
        pose[arm] += torch.tensor([0.0, 0.0, -0.5 + 0.5 * f], dtype=D)
        pose[elbow] += torch.tensor([0.0, 0.3 * f, 0.0], dtype=D)
        R, t = axis_angle_to_matrix(pose), torch.tensor([0.0, 0.02 * f, 0.0], dtype=D)
        p, fi = _surface_samples(body.pose(C, rj, R, t)["verts"].numpy(), body.faces_np, n, seed + f)
        Rs.append(R), ts.append(t), pts.append(p), labs.append(((reg[body.faces_np[fi]] > 0).sum(1) >= 2).astype(int))
    R0 = [R.clone() for R in Rs]
    R0[1][arm] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.2], dtype=D)) @ Rs[1][arm]
    return z_true, C, Rs, R0, ts, pts, labs, skin > 0.5, (skin[body.faces_np] > 0.5).all(1)


def test_cloth_penalty_hand_values_and_gradient():
    sigma = 0.01
    s = torch.tensor([-0.02, -0.005, 0.0, 0.005, 0.01, 0.05], dtype=D)
    expect = [4e-4, 2.5e-5, 0.0, 1e-4 * 2.5e-5 / (2.5e-5 + 1e-4), 1e-4 * 1e-4 / 2e-4, 1e-4 * 2.5e-3 / (2.5e-3 + 1e-4)]
    np.testing.assert_allclose(cloth_penalty(s, sigma).numpy(), expect, rtol=1e-12, atol=1e-18)
    # inside: quadratic without bound; outside: bounded by sigma^2
    assert float(cloth_penalty(torch.tensor(-1.0, dtype=D), sigma)) == 1.0
    assert float(cloth_penalty(torch.tensor(10.0, dtype=D), sigma)) < sigma ** 2
    # gradient: 2 s inside, 2 s sigma^4 / (s^2 + sigma^2)^2 outside (C1 at 0)
    x = s.clone().requires_grad_(True)
    cloth_penalty(x, sigma).sum().backward()
    sv = s.numpy()
    g = np.where(sv < 0, 2 * sv, 2 * sv * sigma ** 4 / (sv ** 2 + sigma ** 2) ** 2)
    np.testing.assert_allclose(x.grad.numpy(), g, rtol=1e-10, atol=1e-15)
    y = torch.tensor([-0.013, 0.004, 0.03], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: cloth_penalty(t, 0.02), (y,))
    with pytest.raises(ValueError, match="sigma"):
        cloth_penalty(s, 0.0)


# ------------------------------------------------------------------ posing / unposing


def test_freeform_offsets_align_to_a_displaced_surface(body):
    rv = body.rest(torch.zeros(body.num_shape, dtype=D))[0].numpy()
    from shellfit.body.markers import vertex_normals
    n = vertex_normals(torch.from_numpy(rv), body.faces).numpy()
    target = rv + 0.01 * n                                    # a 1 cm "garment"
    rng = np.random.default_rng(0)
    F = body.faces_np
    fi = rng.integers(0, len(F), 3000)
    b = rng.dirichlet(np.ones(3), 3000)
    pts = (target[F[fi]] * b[:, :, None]).sum(1)
    E = freeform_offsets(rv, F, pts, lap=uniform_laplacian(F, len(rv)), laplacian=0.5)
    before = point_to_surface_rms(target, rv, body.faces)
    after = point_to_surface_rms(target, rv + E, body.faces)
    assert after < 0.3 * before, (before, after)
    L = uniform_laplacian(F, len(rv))
    np.testing.assert_allclose(L @ np.ones(len(rv)), 0, atol=1e-12)


def test_canonical_shape_from_skin_and_cloth_points(model, body):
    """Cloth points outside the true body do not inflate the estimate (inside-quadratic, outside-robust)."""
    z_true = torch.logit(torch.tensor([0.3, 0.7, 0.6, 0.35, 0.55, 0.45], dtype=D))
    rv = body.rest(z_true)[0].numpy()
    from data_tools.synthetic import garment_regions
    from shellfit.body.markers import vertex_normals
    reg = garment_regions(model)
    n = vertex_normals(torch.from_numpy(rv), body.faces).numpy()
    cloth_v = rv + np.where(reg > 0, 0.02, 0.0)[:, None] * n
    rng = np.random.default_rng(3)
    F = body.faces_np
    fi = rng.integers(0, len(F), 4000)
    b = rng.dirichlet(np.ones(3), 4000)
    lab = (reg[F[fi]] > 0).sum(1) >= 2
    pts = np.where(lab[:, None], (cloth_v[F[fi]] * b[:, :, None]).sum(1), (rv[F[fi]] * b[:, :, None]).sum(1))
    z = fit_canonical_shape(body, torch.zeros(6, dtype=D), pts, lab.astype(int), sigma_cloth=0.0015, starts=12)
    err = point_to_surface_rms(rv, body.rest(z)[0], model.faces)
    base = point_to_surface_rms(rv, body.rest(torch.zeros(6, dtype=D))[0], model.faces)
    assert err < 2e-3 and err < 0.25 * base, (err, base)


def test_keep_covered_frames_undoes_exactly_the_frames_whose_coverage_worsened(model, body):
    """Frame 0 improved by the update (kept), frame 1's arm moved 1.2 rad off (its coverage score rises:
    put back), frame 2 unchanged (a tie, kept); the scores are those of CoverageScore of the posed
    clothed template; validation."""
    from shellfit.fitting.clothing.initialise import CoverageScore
    from shellfit.fitting.clothing.joint import pose_coverage
    z, C, Rs, R0, ts, pts, labs, skin_v, skin_f = _fast_arm_case(model, body)
    Rs, R0, ts = torch.stack(Rs), torch.stack(R0), torch.stack(ts)
    prev, new = Rs.clone(), Rs.clone()
    prev[0] = R0[1].clone()
    new[1] = R0[1].clone()
    cache = {}
    R, t, undone, scores = keep_covered_frames(body, pts, z, C, new, ts, prev, ts, tau=0.08, scorers=cache)
    assert undone.tolist() == [False, True, False]
    assert torch.equal(R, Rs) and torch.equal(t, ts)
    assert scores[0, 0] < scores[0, 1] and scores[1, 0] > scores[1, 1] and scores[2, 0] == scores[2, 1]
    direct = CoverageScore(pts[1], tau=0.08, reverse=0.5, num_points=0)
    rv, rj = body.rest(z)
    v = body.pose_frames(rj, new[1:2], ts[1:2]).apply(C).numpy()
    np.testing.assert_allclose(scores[1, 0], direct(v)[0])
    np.testing.assert_allclose(pose_coverage(body, cache[1], z, C, new[1:2], ts[1:2]), direct(v))
    # without a template the naked body is scored
    _, _, undone_naked, sn = keep_covered_frames(body, pts, z, None, new, ts, prev, ts, tau=0.08)
    assert undone_naked[1] and not np.allclose(sn, scores)
    with pytest.raises(ValueError, match="tau"):
        keep_covered_frames(body, pts, z, C, new, ts, prev, ts, tau=0.0)
    with pytest.raises(ValueError, match="R_prev"):
        keep_covered_frames(body, pts, z, C, new, ts, prev[:2], ts, tau=0.08)
    with pytest.raises(ValueError, match="transl"):
        keep_covered_frames(body, pts, z, C, new, ts[:2], prev, ts, tau=0.08)


def test_shape_only_joint_solve_keeps_every_pose(model, body):
    """``fix_poses``: the same joint objective for the shape only: every pose returned unchanged, the
    objective lowered, the shape moved towards the truth; both fixes at once is an error."""
    z_true, C, Rs, ts, pts, labs, skin_f, g = _joint_case(model, body, n=500)
    z0 = z_true + torch.tensor([0.0, 0.0, 0.3, -0.3, 0.0, 0.0], dtype=D)
    Rs, ts = torch.stack(Rs), torch.stack(ts)
    frames = _frames(pts, labs)
    terms = JointTerms()
    r = joint_sequence_fit(body, frames, z0, C, Rs, ts, terms, iterations=4, skin_faces=skin_f, fix_poses=True)
    assert torch.equal(r.R, Rs) and torch.equal(r.transl, ts)
    assert r.cost < joint_cost(body, frames, z0, C, Rs, ts, terms, skin_faces=skin_f)
    err = lambda z: float((body.rest(z)[0] - body.rest(z_true)[0]).norm(dim=1).pow(2).mean().sqrt())  # noqa: E731
    assert err(r.z) < 0.7 * err(z0), (err(z0), err(r.z))          # 1.14 -> 0.72 mm when written
    with pytest.raises(ValueError, match="fix_shape, fix_poses"):
        joint_sequence_fit(body, frames, z0, C, Rs, ts, terms, fix_shape=True, fix_poses=True)


def test_joint_stage_reruns_the_joint_stage_from_the_pre_joint_state(model, tiny_fit):
    """``joint_stage`` with the fit's own settings reproduces its result; ``joint_shape_only`` keeps the
    pre-joint poses (restarts off); ``joint_coverage`` records its checks and keeps only frames whose
    coverage score did not rise."""
    suc = ShapeUnderClothing(model, _CFG)
    again = suc.joint_stage(tiny_fit, _CFG)
    torch.testing.assert_close(again["vertices"], tiny_fit["vertices"])
    torch.testing.assert_close(again["shape"], tiny_fit["shape"])
    so = suc.joint_stage(tiny_fit, _CFG.replace_flat(restart_refine=0, joint_shape_only=True))
    torch.testing.assert_close(so["pose"], tiny_fit["before_joint"]["pose"])
    torch.testing.assert_close(so["transl"], tiny_fit["before_joint"]["transl"])
    assert not torch.equal(so["shape"], tiny_fit["before_joint"]["shape"])
    cov = suc.joint_stage(tiny_fit, _CFG.replace_flat(restart_refine=0, joint_coverage=0.08))
    j = cov["joint_info"]["joint"]
    sc = np.asarray(j["coverage_after_before"])
    assert sc.shape == (2, 2) and all(sc[f, 0] <= sc[f, 1] for f in range(2) if f not in j["coverage_undone"])
    with pytest.raises(ValueError, match="result"):
        suc.joint_stage({"shape": tiny_fit["shape"]}, _CFG)
    with pytest.raises(ValueError, match="config"):
        suc.joint_stage(tiny_fit, {})


# ------------------------------------------------------------------ the pipeline


def test_garment_prior_scale_is_the_clipped_median_thickness(model):
    from shellfit.fitting.clothing import garment_prior_scale
    off = torch.zeros(7, 3, dtype=D)
    off[:5, 2] = torch.tensor([0.004, 0.005, 0.006, 0.03, 0.04], dtype=D)     # median over non-zero: 6 mm
    assert garment_prior_scale(off, 0.024, 0.1) == pytest.approx(0.25)
    assert garment_prior_scale(off, 0.024, 0.5) == pytest.approx(0.5)             # clipped below
    assert garment_prior_scale(off, 0.003, 0.1) == 1.0                            # clipped above
    assert garment_prior_scale(off, 0.0, 0.1) == 1.0                              # disabled
    assert garment_prior_scale(torch.zeros(4, 3, dtype=D), 0.02, 0.1) == 1.0   # no cloth vertex
    for bad in (dict(prior_min_scale=0.0), dict(prior_thickness=-1.0)):
        with pytest.raises(ValueError, match="prior_thickness|prior_min_scale"):
            ShapeUnderClothing(model, ClothingConfig.from_flat(**bad))


def test_skin_points_are_drawn_first():
    from shellfit.fitting.clothing.pipeline import _subsample
    lab = np.r_[np.zeros(30, int), np.ones(170, int)]
    idx = _subsample(np.random.default_rng(0), lab, 100, 50)
    assert len(idx) == 100 and len(set(idx.tolist())) == 100 and (np.diff(idx) > 0).all()
    assert (lab[idx] == 0).sum() == 30                        # every skin point, the rest cloth
    idx = _subsample(np.random.default_rng(0), lab, 100, 20)
    assert (lab[idx] == 0).sum() == 20
    lab2 = np.r_[np.zeros(150, int), np.ones(10, int)]         # few cloth points: skin fills up
    idx = _subsample(np.random.default_rng(0), lab2, 100, 50)
    assert len(idx) == 100 and (lab2[idx] == 1).sum() == 10
    assert len(_subsample(np.random.default_rng(0), lab, 500, 50)) == 200


# ------------------------------------------------------------------ posing and the layer's Jacobians
def test_unposing_inverts_posing_exactly(model, body):
    g = torch.Generator().manual_seed(0)
    z = 0.5 * torch.randn(body.num_shape, generator=g, dtype=D)
    pose = 0.3 * torch.randn(model.num_joints, 3, generator=g, dtype=D)
    t = torch.tensor([0.1, -0.2, 0.3], dtype=D)
    rv, rj = body.rest(z)
    posed = body.pose(rv, rj, axis_angle_to_matrix(pose), t)
    ref = model(body.betas(z), pose[None], t).vertices[0]
    torch.testing.assert_close(posed["verts"], ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(pose_points(rv, posed["M"], posed["b"]), posed["verts"], rtol=0, atol=1e-12)
    off = 0.02 * torch.randn(rv.shape, generator=g, dtype=D)
    y = pose_points(rv + off, posed["M"], posed["b"])
    torch.testing.assert_close(unpose_points(y, posed["M"], posed["b"]), rv + off, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="y/M/b"):
        unpose_points(y[:, :2], posed["M"], posed["b"])


def test_body_jacobians_match_finite_differences(model, body):
    """The layer's closed-form pose Jacobian (local increments) and its shape Jacobian (autograd
    dbeta/dz, closed form through the kinematic chain, joints moving) against central differences
    (the only finite differences, in this test)."""
    from shellfit.fitting.clothing.body import retract_rotations
    from shellfit.fitting.clothing.tracking import estimated_joints
    g = torch.Generator().manual_seed(1)
    z = 0.4 * torch.randn(body.num_shape, generator=g, dtype=D)
    rv, rj = body.rest(z)
    R = axis_angle_to_matrix(0.2 * torch.randn(2, model.num_joints, 3, generator=g, dtype=D))
    t = torch.randn(2, 3, generator=g, dtype=D)
    posed = body.pose_frames(rj, R, t)
    cols = estimated_joints(body, (0, 1, 2, 3))
    J = body.vertex_jacobian(rv, posed, cols)                                   # (T, V, 3, 3 nc)
    jidx = body.active[cols]
    aa = matrix_to_axis_angle(R[:, jidx])
    h = 1e-6
    for c in (0, 3, 20):
        d = torch.zeros_like(aa)
        d[:, c] = torch.tensor([1.0, -2.0, 0.5], dtype=D)
        vs = []
        for sgn in (1, -1):
            R1 = R.clone()
            R1[:, jidx] = axis_angle_to_matrix(retract_rotations(aa, sgn * h * d))
            vs.append(body.pose_frames(rj, R1, t).apply(rv))
        fd = (vs[0] - vs[1]) / (2 * h)
        pred = J[..., 3 * c:3 * c + 3] @ d[:, c][:, None, :, None]
        assert float((fd - pred[..., 0]).abs().max()) < 1e-7 * float(fd.abs().max()) + 1e-12
    for moving in (True, False):
        Jz = body.posed_shape_jacobian(z, posed, moving)                       # (T, V, 3, P)

        def f(u):
            a, b = body.rest(u)
            return body.pose_frames(b, R, t).apply(a if moving else rv)
        E = torch.eye(body.num_shape, dtype=D)
        fd = torch.stack([(f(z + 1e-6 * e) - f(z - 1e-6 * e)) / 2e-6 for e in E], -1)
        torch.testing.assert_close(Jz, fd, rtol=0, atol=1e-7)
    torch.testing.assert_close(body.rest_jacobian(z), torch.stack(
        [(body.rest(z + 1e-6 * e)[0] - body.rest(z - 1e-6 * e)[0]) / 2e-6 for e in torch.eye(body.num_shape, dtype=D)],
        -1), rtol=0, atol=1e-7)


def test_engine_group_weights():
    """Per-group weights scale rho and the IRLS weights (and zero weights drop padded groups)."""
    from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, Robust, solve_least_squares
    x = torch.tensor([[0.3], [-0.1]], dtype=D)
    data = {"y": torch.tensor([[1.0, 2.0, 0.0], [0.5, 0.0, 0.0]], dtype=D),
            "w": torch.tensor([[1.0, 3.0, 0.0], [2.0, 0.0, 0.0]], dtype=D)}
    loss = Robust("gm", 0.7)
    res = Residual(lambda p, d: (p["x"] - d["y"])[..., None], data=data, group_weight="w", loss=loss)
    prob = Problem({"x": Block(x.clone(), per_frame=True)}, {"r": res})
    vals = prob.values()
    r2 = (x - data["y"]) ** 2
    expect = float((data["w"] * loss.rho(r2)).sum())
    assert float(prob.cost(vals)[0]) == pytest.approx(expect, rel=1e-12)
    out = solve_least_squares(prob, config=LMConfig(200, ftol=0.0))
    r = out.values["x"] - data["y"]                                   # stationary: sum_g w_g rho'(r_g^2) r_g = 0
    gr = (data["w"] * loss.weight(r ** 2) * r).sum(1)
    assert float(gr.abs().max()) < 1e-8
    assert float(out.values["x"][1, 0]) == pytest.approx(0.5, abs=1e-8)   # the zero-weight groups drop out
    with pytest.raises(ValueError, match="group_weight"):
        Residual(lambda p, d: p["x"], data={}, group_weight="w")


# ------------------------------------------------------------------ tracking on the engine
def _perturbed_case(model, body, seed=2, scale=0.06):
    g = torch.Generator().manual_seed(seed)
    z = torch.zeros(body.num_shape, dtype=D)
    rv, rj = body.rest(z)
    pose = scale * torch.randn(model.num_joints, 3, generator=g, dtype=D)
    pose[~torch.isin(torch.arange(model.num_joints), body.active)] = 0
    R_true = axis_angle_to_matrix(pose)
    v = body.pose(rv, rj, R_true, torch.zeros(3, dtype=D))["verts"].numpy()
    pts, _ = _surface_samples(v, body.faces_np, 1500, seed)
    R0 = torch.eye(3, dtype=D).repeat(model.num_joints, 1, 1)
    R0[0] = R_true[0]
    return z, rv, rj, v, pts, R0


def test_track_recovers_a_perturbed_pose_batched(model, body):
    """Engine ICP recovers a perturbed pose; two frames solved batched equal the frames solved alone."""
    z, rv, rj, v, pts, R0 = _perturbed_case(model, body)
    err0 = point_to_surface_rms(v, body.pose(rv, rj, R0, torch.zeros(3, dtype=D))["verts"], model.faces)
    terms = TrackTerms("align", sigma_skin=0.05, reverse=0.3)
    lab = np.zeros(len(pts), int)
    z2, rv2, rj2, v2, pts2, R02 = _perturbed_case(model, body, seed=3)
    frames = _frames([pts, pts2], [lab, lab])
    t0 = torch.zeros(2, 3, dtype=D)
    r = track(body, frames, torch.stack([R0, R02]), t0, z, terms, iterations=50, ftol=1e-10)
    assert r.result.solver == SOLVER_NAME
    err = point_to_surface_rms(v, body.pose(rv, rj, r.R[0], r.transl[0])["verts"], model.faces)
    assert err < 1.5e-3 and err < 0.1 * err0, (err, err0)
    one = track(body, frames.subset([1]), R02[None], t0[:1], z, terms, iterations=50, ftol=1e-10)
    torch.testing.assert_close(one.R[0], r.R[1], rtol=0, atol=5e-5)        # same minimum (the batch stops jointly)
    assert one.cost[0] == pytest.approx(r.cost[1], rel=1e-6)
    with pytest.raises(ValueError, match="free_shape"):
        track(body, frames, torch.stack([R0, R02]), t0, z, terms, free_shape=True)
    with pytest.raises(ValueError, match="mode"):
        TrackTerms("fit")


def test_fit_shape_in_posed_space(model, body):
    """Skin points on the body and cloth points 2 cm outside it, in two known poses: the shape is
    recovered by the engine shape fit (the cloth term keeps it inside without inflating it)."""
    from data_tools.synthetic import garment_regions
    from shellfit.body.markers import vertex_normals
    z_true = torch.logit(torch.tensor([0.3, 0.7, 0.6, 0.35, 0.55, 0.45], dtype=D))
    rv, rj = body.rest(z_true)
    reg = garment_regions(model)
    g = torch.Generator().manual_seed(6)
    Rs, pts, labs = [], [], []
    for f in range(2):
        R = axis_angle_to_matrix(0.15 * torch.randn(model.num_joints, 3, generator=g, dtype=D))
        v = body.pose(rv, rj, R, torch.zeros(3, dtype=D))["verts"]
        n = vertex_normals(v, body.faces).numpy()
        cloth_v = v.numpy() + np.where(reg > 0, 0.02, 0.0)[:, None] * n
        p, fi = _surface_samples(cloth_v, body.faces_np, 1000, 10 + f)
        Rs.append(R), pts.append(p), labs.append(((reg[body.faces_np[fi]] > 0).sum(1) >= 2).astype(int))
    z = fit_shape(body, _frames(pts, labs), torch.zeros(6, dtype=D), torch.stack(Rs), torch.zeros(2, 3, dtype=D),
                  starts=12)
    err = point_to_surface_rms(rv.numpy(), body.rest(z)[0], model.faces)
    base = point_to_surface_rms(rv.numpy(), body.rest(torch.zeros(6, dtype=D))[0], model.faces)
    assert err < 2e-3 and err < 0.25 * base, (err, base)
    with pytest.raises(ValueError, match="labels"):
        _frames(pts, [labs[0][:5], labs[1]])


def test_template_offsets_recover_a_shared_thickness(model, body):
    """Scans of a clothed template in two poses: one update of the shared displacement from zero
    recovers the 2 cm garment thickness (skin vertices exactly 0)."""
    z = torch.zeros(body.num_shape, dtype=D)
    Dt, skin = _clothed_template(model, body, z)
    rv, rj = body.rest(z)
    g = torch.Generator().manual_seed(4)
    R = axis_angle_to_matrix(0.15 * torch.randn(2, model.num_joints, 3, generator=g, dtype=D))
    t = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.1, 0.0]], dtype=D)
    v = body.pose_frames(rj, R, t).apply(rv + Dt).numpy()
    pts = [_surface_samples(v[f], body.faces_np, 4000, f)[0] for f in range(2)]
    frames = _frames(pts, [np.ones(4000, int)] * 2)
    lap = uniform_laplacian(body.faces_np, model.num_vertices)
    D0 = torch.zeros(model.num_vertices, 3, dtype=D)
    D1 = template_offsets(body, z, D0, R, t, frames, skin=skin, lap=lap, laplacian=0.5, normal=True)
    assert float(D1[skin == 1].abs().max()) == 0.0
    cov = skin == 0
    assert float((D1[cov] - Dt[cov]).norm(dim=-1).pow(2).mean().sqrt()) < 0.004
    with pytest.raises(ValueError, match="D"):
        template_offsets(body, z, D0[:10], R, t, frames)


# ------------------------------------------------------------------ the joint solve and the restarts
def test_joint_solve_recovers_shape_and_poses_through_the_schur_complement(model, body):
    """From a perturbed shape and poses, a few engine iterations over the shared shape and both poses
    (block-arrow system, the shape eliminated by the Schur complement) halve the naked-body error."""
    z_true, C, Rs, ts, pts, labs, skin_f, g = _joint_case(model, body, n=500)
    z0 = z_true + torch.tensor([0.0, 0.0, 0.3, -0.3, 0.0, 0.0], dtype=D)
    R0 = torch.stack([axis_angle_to_matrix(0.01 * torch.randn(model.num_joints, 3, generator=g, dtype=D)) @ R
                      for R in Rs])
    ts = torch.stack(ts)
    rv, rj = body.rest(z_true)
    naked = body.pose_frames(rj, torch.stack(Rs), ts).apply(rv).numpy()

    def err(z, R, t):
        a, b = body.rest(z)
        v = body.pose_frames(b, R, t).apply(a)
        return max(point_to_surface_rms(n, v[f], model.faces) for f, n in enumerate(naked))

    frames = _frames(pts, labs)
    terms = JointTerms()
    r = joint_sequence_fit(body, frames, z0, C, R0, ts, terms, iterations=4, skin_faces=skin_f)
    assert r.result.solver == SOLVER_NAME
    assert r.cost < joint_cost(body, frames, z0, C, R0, ts, terms, skin_faces=skin_f)
    e0, e1 = err(z0, R0, ts), err(r.z, r.R, r.transl)
    assert e1 < 7e-3 and e1 < 0.5 * e0, (e0, e1)
    from shellfit.fitting.clothing.joint import joint_problem
    sp = joint_problem(body, frames, z0, C, R0, ts, terms, skin_faces=skin_f)
    lin = sp.problem.linearize(sp.problem.values(), ["rot", "transl", "shape"])
    assert lin.Hfs.shape[:2] == (2, lin.Hff.shape[1]) and lin.Hss.shape == (6, 6)    # block arrow
    with pytest.raises(ValueError, match="C"):
        joint_sequence_fit(body, frames, z0, None, R0, ts, terms)
    with pytest.raises(ValueError, match="z"):
        joint_sequence_fit(body, frames, z0[:3], C, R0, ts, terms)
    with pytest.raises(ValueError, match="R/transl"):
        joint_sequence_fit(body, frames, z0, C, R0[:1], ts, terms)
    with pytest.raises(ValueError, match="sigma_cloth"):
        JointTerms(sigma_cloth=0.0)


def test_limb_restart_recovers_a_lost_arm(model, body):
    """The right arm of the middle frame started 1.2 rad off: the skin gap flags that chain; the
    restart (batched engine refinements of the candidates) recovers the frame and lowers the joint
    objective; a correct start is left unchanged."""
    z, C, Rs, R0, ts, pts, labs, skin_v, skin_f = _fast_arm_case(model, body)
    ts = torch.stack(ts)
    R0, Rs = torch.stack(R0), torch.stack(Rs)
    frames = _frames(pts, labs)
    chains = limb_chains(body)
    gaps = chain_skin_gaps(body, z, R0, ts, frames, skin_v, chains)
    arm = [nm for nm, _ in chains].index("upperarm01.r")
    med = np.median(gaps, 0)
    assert gaps[1, arm] > 10 * med[arm], gaps
    rv, rj = body.rest(z)
    naked = body.pose(rv, rj, Rs[1], ts[1])["verts"].numpy()

    def err(R, t):
        return point_to_surface_rms(naked, body.pose(rv, rj, R, t)["verts"], model.faces)

    skin = [(lab == 0).astype(float) for lab in labs]
    state = SequenceState(pts, skin, z, R0, ts, torch.zeros(model.num_vertices, 3, dtype=D), template=C,
                          skin_vertices=skin_v, skin_faces=skin_f)
    out, info = limb_restarts(body, state, JointTerms(), RestartConfig(refine=3, hop_keep=0))
    assert err(R0[1], ts[1]) > 0.03 and err(out.rotations[1], out.transl[1]) < 3e-3
    assert info["cost_after"] < info["cost_before"]
    assert {(f, c) for f, c, _ in info["accepted"]} == {(1, "upperarm01.r")}
    assert torch.equal(out.rotations[0], R0[0]) and torch.equal(out.rotations[2], R0[2])
    assert torch.equal(state.rotations, R0)                                      # the input state is not changed
    out3, _ = limb_restarts(body, state, JointTerms(), RestartConfig(refine=3, hop_keep=0, coverage=0.08))
    assert err(out3.rotations[1], out3.transl[1]) < 3e-3                      # a true recovery passes the coverage check
    out2, info2 = limb_restarts(body, state.copy(rotations=Rs.clone()), JointTerms(), RestartConfig(hop_keep=0))
    assert info2["accepted"] == [] and torch.equal(out2.rotations, Rs)
    with pytest.raises(ValueError, match="gate"):
        RestartConfig(gate=-1.0)
    with pytest.raises(ValueError, match="skin_vertices"):
        chain_skin_gaps(body, z, R0, ts, frames, skin_v[:10], chains)


def _unrelated_arm_case(model, body):
    """Three frames at their true poses; the middle frame's right arm is 1.0 rad away from its
    neighbours' (unrelated key poses), so the temporal prior pulls it towards theirs."""
    z, C, Rs, R0, ts, pts, labs, skin_v, skin_f = _fast_arm_case(model, body)
    names = [nm.lower() for nm in model.joint_names]
    arm = names.index("upperarm01.r")
    Rs = torch.stack(Rs)
    Rs[0, arm] = Rs[2, arm]
    rj = body.rest(z)[1]
    pts = list(pts)
    from data_tools.synthetic import garment_regions
    reg = garment_regions(model)
    for f in (0,):
        p, fi = _surface_samples(body.pose(C, rj, Rs[f], ts[f])["verts"].numpy(), body.faces_np, 600, 30 + f)
        pts[f], labs[f] = p, ((reg[body.faces_np[fi]] > 0).sum(1) >= 2).astype(int)
    skin = [(lab == 0).astype(float) for lab in labs]
    state = SequenceState(pts, skin, z, Rs.clone(), torch.stack(ts), torch.zeros(model.num_vertices, 3, dtype=D),
                          template=C, skin_vertices=skin_v, skin_faces=skin_f)
    return state, arm


def test_a_restart_that_worsens_its_frame_is_not_kept(model, body):
    """With a strong temporal prior, a neighbour's arm lowers the joint objective (the temporal term)
    but raises the restarted frame's own data terms: without ``own`` such a restart is accepted and the
    arm moves away from the truth; with ``own`` (default) it is rejected, that frame is unchanged and
    no frame's own objective rises."""
    state, arm = _unrelated_arm_case(model, body)
    terms = JointTerms(temporal=0.05)
    cfg = RestartConfig(refine=3, hop_keep=0, sweeps=1)
    frames = state.frames()

    def own(s):
        return frame_costs(body, frames, s.shape, s.template, s.rotations, s.transl, terms, s.skin_faces)

    loose, info0 = limb_restarts(body, state, terms, replace(cfg, own=False))
    worse = [f for f, c, _ in info0["accepted"] if own(loose)[f] > own(state)[f]]
    assert worse, info0["accepted"]                                    # the temporal term alone takes it ...
    f = worse[0]
    ang = float(matrix_to_axis_angle(state.rotations[f, arm].T @ loose.rotations[f, arm]).norm())
    assert ang > 0.3                                                    # ... and moves the arm off the truth
    kept, info1 = limb_restarts(body, state, terms, cfg)
    assert any(g == f for g, _, _ in info1["rejected_own"])
    assert torch.equal(kept.rotations[f], state.rotations[f])
    assert np.all(own(kept) <= own(state))
    assert info1["cost_after"] <= info1["cost_before"]
    # the coverage check alone (own objective off) rejects it too
    cov, info2 = limb_restarts(body, state, terms, replace(cfg, own=False, coverage=0.08))
    assert all(g != f for g, _, _ in info2["accepted"]) and torch.equal(cov.rotations[f], state.rotations[f])
    with pytest.raises(ValueError, match="coverage"):
        RestartConfig(coverage=-0.1)


def test_keep_lower_frames_undoes_only_the_frames_an_update_worsened(model, body):
    """Frame 0 improved by the update (kept), frame 1 worsened (put back); ties are kept; the costs are
    the frames' own objectives (temporal prior excluded: invariant to its weight)."""
    z, C, Rs, R0, ts, pts, labs, skin_v, skin_f = _fast_arm_case(model, body)
    Rs, R0, ts = torch.stack(Rs), torch.stack(R0), torch.stack(ts)
    frames = _frames(pts, labs)
    prev, new = Rs.clone(), Rs.clone()
    prev[0] = R0[1].clone()                                           # frame 0 starts off (wrong arm) ...
    new[1] = R0[1].clone()                                            # ... frame 1 is moved off by the update
    terms = JointTerms()
    R, t, undone, costs = keep_lower_frames(body, frames, z, C, new, ts, prev, ts, terms, skin_f)
    assert undone.tolist() == [False, True, False]
    assert torch.equal(R, Rs) and torch.equal(t, ts)
    assert costs[0, 0] < costs[0, 1] and costs[1, 0] > costs[1, 1] and costs[2, 0] == costs[2, 1]
    own = frame_costs(body, frames, z, C, new, ts, terms, skin_f)
    np.testing.assert_allclose(costs[:, 0], own)
    np.testing.assert_allclose(frame_costs(body, frames, z, C, new, ts, replace(terms, temporal=1.0), skin_f), own)
    _, _, same, _ = keep_lower_frames(body, frames, z, C, Rs, ts, Rs, ts, terms, skin_f)
    assert not same.any()
    with pytest.raises(ValueError, match="R_prev"):
        keep_lower_frames(body, frames, z, C, new, ts, prev[:2], ts, terms, skin_f)
    with pytest.raises(ValueError, match="transl"):
        keep_lower_frames(body, frames, z, C, new, ts[:2], prev, ts, terms, skin_f)


# ------------------------------------------------------------------ the pipeline
def test_tiny_tight_sequence_recovers_body_on_the_engine(model, case, tiny_fit):
    seq, scans = case
    res = tiny_fit
    err = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, res["vertices"])]
    with torch.no_grad():
        mean_body = model(torch.zeros(1, model.num_betas, dtype=D), seq.pose[0], seq.transl[0]).vertices
    base = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, mean_body)]
    assert np.mean(err) < 0.008 and max(err) < 0.012 and np.mean(err) < 0.4 * np.mean(base), (err, base)
    assert res["pose"].shape == (2, model.num_joints, 3) and res["vertices"].shape == (2, model.num_vertices, 3)
    # every stage ran through the engine and is recorded with its solver
    names = [s for s, _ in res["stages"]]
    for stage in ("align", "template-0", "shape-0", "track0-0", "restart0", "joint", "restart1"):
        assert stage in names, names
    assert {solver for _, solver in res["stages"]} == {SOLVER_NAME}
    assert "joint" in res["stage_seconds"] and res["before_joint"]["vertices"].shape == res["vertices"].shape
    # the guard (default on) records the frames it put back; the snapshots after each joint step
    assert set(res["joint_snapshots"]) == {"after_restart0", "after_joint", "after_restart1"}
    info = res["joint_info"]
    assert set(info["joint"]["undone"]) <= {0, 1} and "rejected_own" in info["restart0"]
    own = np.asarray(info["joint"]["own_after_before"])
    kept = [f for f in range(2) if f not in info["joint"]["undone"]]
    assert all(own[f, 0] <= own[f, 1] for f in kept)
    # given labels: the state holds them (1 skin, 0 cloth) and no segmentation ran
    assert all(set(np.unique(s)) <= {0.0, 1.0} for s in res["skin_probability"])


def test_per_frame_scheme_on_the_engine(model, case):
    _, scans = case
    cfg = _CFG.replace_flat(template_rounds=0, rounds=1)
    res = ShapeUnderClothing(model, cfg).fit(scans.points, scans.labels)
    err = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, res["vertices"])]
    assert np.mean(err) < 0.012, err
    assert [s for s, _ in res["stages"]] == ["align", "shape-0", "track-1"]
    assert len(res["fusion_points"]) == len(res["fusion_labels"]) > 0


def test_without_labels_the_segment_hook_estimates_them(model, case):
    """labels=None: the hook is called between rounds with the points and the posed body; its skin
    probabilities are stored in the state and used by the next stage."""
    _, scans = case
    calls = []

    def hook(points, verts, faces):
        calls.append((len(points), verts.shape, faces.shape))
        return ScanSegmenter()(points, verts, faces)

    cfg = _CFG.replace_flat(joint_iterations=0, restart_refine=0, template_rounds=1, shape_rounds=1)
    res = ShapeUnderClothing(model, cfg).fit(scans.points, None, segment=hook)
    assert len(calls) == 2 * 3 and calls[0][1] == (model.num_vertices, 3)           # align, template, shape-0
    assert [s for s, _ in res["stages"] if s.startswith("segment")] == ["segment-align", "segment-template",
                                                                        "segment-shape-0"]
    prob = res["skin_probability"]
    assert len(prob) == 2 and all(((p >= 0) & (p <= 1)).all() for p in prob)
    err = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, res["vertices"])]
    assert np.mean(err) < 0.015, err

    def bad(points, verts, faces):
        return np.full(len(points), 2.0)
    with pytest.raises(ValueError, match="segment"):
        ShapeUnderClothing(model, cfg).fit(scans.points, None, segment=bad)


def test_default_segment_hook_recovers_a_known_labelling(model, body):
    """The pipeline's default hook (the scans segmenter) on the body: the upper half pushed 2 cm out
    along the normals is cloth, the rest skin."""
    from shellfit.body.markers import vertex_normals
    rv = body.rest(torch.zeros(body.num_shape, dtype=D))[0]
    n = vertex_normals(rv, body.faces).numpy()
    up = rv.numpy()[:, 1]
    cloth = up > np.median(up)
    pts = rv.numpy() + np.where(cloth, 0.02, 0.0)[:, None] * n
    p = ScanSegmenter()(pts, rv.numpy(), body.faces_np)
    acc = ((p >= 0.5) == ~cloth).mean()
    assert acc > 0.95, acc


def test_inside_start_segments_a_known_labelling(model, body):
    """A 2 cm garment over the true body: the shape fitted to every point as a surface target lies on
    the cloth and its segmentation calls cloth skin; the conservative start (``segment_inside``: the
    shape fitted with every point cloth) lies under the cloth and its segmentation recovers the labels."""
    z_true, C, Rs, ts, pts, labs, _, _ = _joint_case(model, body, frames=2, n=1500)
    R, t = torch.stack(Rs), torch.stack(ts)
    z0 = torch.zeros(body.num_shape, dtype=D)
    on = fit_shape(body, _frames(pts, [np.zeros(len(p), dtype=np.int64) for p in pts]), z0, R, t)
    suc = ShapeUnderClothing(model, _CFG.replace_flat(segment_inside=True))
    state = SequenceState(pts, [np.zeros(len(p)) for p in pts], on.clone(), R, t,
                          torch.zeros(model.num_vertices, 3, dtype=D))
    inside = suc._inside_shape(state)

    def accuracy(z):
        rv, rj = body.rest(z)
        v = body.pose_frames(rj, R, t).apply(rv).numpy()
        return np.mean([((ScanSegmenter()(p, v[f], body.faces_np) >= 0.5) == (lab == 0)).mean()
                        for f, (p, lab) in enumerate(zip(pts, labs))])

    a_on, a_in = accuracy(on), accuracy(inside)
    assert a_in > 0.9 and a_in > a_on + 0.1, (a_on, a_in)
    assert state.stages[-1][0] == "shape-inside"


def test_config_is_nested_and_takes_the_flat_names():
    cfg = ClothingConfig.from_flat(points=300, template_rounds=0, joint_iterations=4, robust_levels=[1, 4])
    assert cfg.sampling.points == 300 and cfg.template.rounds == 0 and cfg.joint.iterations == 4
    assert cfg.align.robust_levels == (1, 4)
    assert cfg.flat()["points"] == 300 and cfg.replace_flat(points=5).sampling.points == 5
    with pytest.raises(ValueError, match="unknown"):
        ClothingConfig.from_flat(nonsense=1)
    for bad in (4, (), (1, 5)):
        with pytest.raises(ValueError, match="robust_levels"):
            ClothingConfig.from_flat(robust_levels=bad)
    with pytest.raises(ValueError, match="source"):
        ClothingConfig.from_flat(fusion="mesh")


def test_validation(model):
    f = ShapeUnderClothing(model, _CFG)
    with pytest.raises(ValueError, match="points"):
        f.fit([np.zeros((10, 3))], [])
    with pytest.raises(ValueError, match="points"):
        f.fit([np.zeros((10, 2))], [np.zeros(10)])
    with pytest.raises(ValueError, match="config"):
        ShapeUnderClothing(model, {"points": 3})
    with pytest.raises(ValueError, match="points/skin"):
        SequenceState([], [], torch.zeros(6), torch.zeros(0, 1, 3, 3), torch.zeros(0, 3), torch.zeros(1, 3))


@pytest.mark.parametrize("bad", [dict(iterations=-1), dict(track_iterations=-2), dict(shape_frames=-1),
                                 dict(points=-5), dict(points=0), dict(skin_points=-1), dict(joint_iterations=-1),
                                 dict(sigma_skin=0.0), dict(pose_prior=float("nan")), dict(rounds=0),
                                 dict(template_rounds=-1)])
def test_clothing_config_rejects_negative_counts(bad):
    name = next(iter(bad))
    from shellfit.fitting.clothing.config import FLAT_NAMES
    with pytest.raises(ValueError, match=FLAT_NAMES[name][1]):
        ClothingConfig.from_flat(**bad)


def test_cli_estimate_shape(tmp_path, case):
    from data_tools.synthetic import save_clothed_scans
    from shellfit.cli import main
    _, scans = case
    folder = save_clothed_scans(tmp_path / "scans", scans)
    out = tmp_path / "out"
    args = ["--points", "300", "--frames", "0:1", "--iterations", "2", "--template-rounds", "1",
            "--joint-iterations", "2", "--json"]
    rc = main(["estimate-shape", str(folder), "--out", str(out), "--labels", str(folder / "ground_truth.npz"), *args])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 1 and summary["labels"] == "given"
    hc = summary["height_check"]           # the ground-truth-free check: fitted rest height vs the scans' extent
    assert hc["ratio"] == pytest.approx(hc["rest_height"] / hc["scan_extent"]) and hc["scan_extent"] > 0
    for name in ("shape.ply", "params.npz", "labels_000.npy", "meshes/body_000.ply"):
        assert (out / name).is_file(), name
    assert np.array_equal(np.load(out / "labels_000.npy"), scans.labels[0].astype(np.int8))
    assert main(["estimate-shape", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert main(["estimate-shape", str(folder), "--out", str(tmp_path / "o2"), "--template-rounds", "-1"]) == 2
    np.savez(folder / "ground_truth.npz", betas=np.zeros(3))           # labels missing
    assert main(["estimate-shape", str(folder), "--out", str(tmp_path / "o3"), "--labels",
                 str(folder / "ground_truth.npz")]) == 2


def test_cli_estimate_shape_never_reads_labels_by_default(tmp_path, case):
    """Raw scans only: the labels file is deleted and the default path still fits and estimates labels."""
    from data_tools.synthetic import save_clothed_scans
    from shellfit.cli import main
    _, scans = case
    folder = save_clothed_scans(tmp_path / "scans", scans)
    (folder / "ground_truth.npz").unlink()
    for body in folder.glob("body_*.ply"):
        body.unlink()
    out = tmp_path / "out"
    assert main(["estimate-shape", str(folder / "scan_000.ply"), str(folder / "scan_001.ply"), "--out", str(out),
                 "--units", "m", "--points", "300", "--iterations", "2", "--template-rounds", "1",
                 "--joint-iterations", "2", "--json"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["labels"] == "estimated" and summary["frames"] == 2
    lab = np.load(out / "labels_001.npy")
    assert lab.shape == (len(scans.points[1]),) and set(np.unique(lab)) <= {0, 1}
    assert any(st[0].startswith("segment") for st in summary["stages"])


def test_clothing_report_pictures(tmp_path, model):
    """report.html with the label overlay and, given the truth, the distance heat map of the shape."""
    pytest.importorskip("viewer")
    from shellfit.report import load_viewer
    if load_viewer() is None:
        pytest.skip("no offscreen rendering here")
    from shellfit.fitting.clothing.report import render_clothing_report
    v = model.rest_shape(torch.zeros(1, model.num_betas, dtype=D)).vertices[0].numpy()
    F = model.faces.numpy()
    rng = np.random.default_rng(0)
    pts = [v + 0.01 * rng.standard_normal(v.shape) for _ in range(2)]
    skin = [rng.random(len(v)) for _ in range(2)]
    html = render_clothing_report(tmp_path, pts, skin, np.stack([v, v]), F, v, {"frames": 2},
                                  truth={"rest_vertices": 1.01 * v, "body_faces": F})
    assert html.is_file() and (tmp_path / "frames.png").is_file() and (tmp_path / "shape.png").is_file()
    with pytest.raises(ValueError, match="points/skin/posed"):
        render_clothing_report(tmp_path, pts, skin[:1], np.stack([v, v]), F, v, {})

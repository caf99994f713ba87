"""Stage II of the mocap fit: chains from the stage I frames, the Jacobi refinement, sparse skinning, folds."""
import numpy as np
import pytest
import torch

from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap import pose_problem
from shellfit.fitting.mocap.holdout import marker_folds
from shellfit.fitting.mocap.tracking import _refine_round, chain_plan

from .test_fitting_mocap import markers, model, pose_case  # noqa: F401 (the body and marker fixtures of the mocap tests)

D = torch.float64


def test_chain_plan_covers_every_frame_once_from_its_neighbour():
    T, anchors = 23, [2, 9, 10, 20]
    plan = chain_plan(anchors, T)
    assert plan[0][0].tolist() == anchors and plan[0][1].tolist() == [0, 1, 2, 3]
    seen = np.concatenate([f for f, _ in plan])
    assert sorted(seen.tolist()) == list(range(T))                  # every frame exactly once
    row_frame = dict(zip(plan[0][1].tolist() + [4 + k for k in range(4)], anchors + anchors))
    for frames, rows in plan[1:]:                                   # predecessor: the row's last frame, 1 away
        for f, r in zip(frames.tolist(), rows.tolist()):
            assert abs(f - row_frame[r]) == 1
            row_frame[r] = f
    assert len(plan) == 1 + max(2, 20 - 15, 22 - 20, (9 - 2) // 2)   # the longest chain
    assert len(chain_plan([0], 5)) == 5 and len(chain_plan([4], 5)) == 5
    for bad in ([3, 3], [5, 1], [-1], [23], []):
        with pytest.raises(ValueError, match="anchors"):
            chain_plan(bad, T)


def test_inner_joints_fold_exactly_and_the_sparse_jacobian_is_exact(model, markers):
    """A folded inner joint (its children re-hung from its parent) changes nothing while it does not rotate;
    the sparse marker Jacobian equals autograd on the folded tree too."""
    inner = ("spine04", "neck02", "shoulder01")
    from shellfit.fitting.mocap.body import DEFAULT_FROZEN
    full = MarkerBody(model, markers)
    red = MarkerBody(model, markers, DEFAULT_FROZEN + inner)
    assert red.num_joints == full.num_joints - 4                    # one spine, one neck, two shoulder bones
    assert MarkerBody(model, markers, ()).num_joints == model.num_joints
    g = torch.Generator().manual_seed(3)
    betas = 0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D)
    rot = 0.4 * torch.randn(2, red.num_joints, 3, generator=g, dtype=D)
    tr = torch.randn(2, 3, generator=g, dtype=D)
    rv, rj = red.rest(betas)
    mb = red.rest_markers(rv, markers.offsets.to(D))
    pose = red.full_pose(rot[:, 0], rot[:, 1:])                      # inner joints at zero
    rvf, rjf = full.rest(betas)
    want = full.skin(full.rest_markers(rvf, markers.offsets.to(D)), rjf, pose[:, full.kept], tr)
    torch.testing.assert_close(red.skin(mb, rj, rot, tr), want, atol=1e-12, rtol=0)
    mask = torch.ones(2, len(markers), dtype=D)
    mask[1, 5] = 0.0
    m, dr, dt = red.skin_jacobian(mb, rj, rot, tr, mask=mask)
    J = torch.autograd.functional.jacobian(lambda r, t: red.skin(mb, rj, r, t), (rot, tr))
    ref = torch.stack([J[0][i, :, :, i] for i in range(2)]) * mask[..., None, None, None]
    torch.testing.assert_close(dr, ref)
    torch.testing.assert_close(dt, torch.stack([J[1][i, :, :, i] for i in range(2)]) * mask[..., None, None])
    assert red.pair_marker.numel() < 0.5 * len(markers) * red.num_joints          # the sparsity used


def test_reference_residuals_equal_autograd_and_keep_frames_separable(model, markers):
    body = MarkerBody(model, markers.subset(markers.names[:10]))
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, torch.full((10,), 0.0095, dtype=D))
    g = torch.Generator().manual_seed(6)
    T, n = 4, 3 * body.num_joints + 3
    rot = 0.3 * torch.randn(T, body.num_joints, 3, generator=g, dtype=D)
    tr = 0.1 * torch.randn(T, 3, generator=g, dtype=D)
    obs = body.skin(mb, rj, rot + 0.05, tr + 0.01)
    prev, nxt = torch.randn(T, n, generator=g, dtype=D), torch.randn(T, n, generator=g, dtype=D)
    pm, nm = torch.tensor([0.0, 1, 1, 1], dtype=D), torch.tensor([1.0, 1, 1, 0], dtype=D)
    from shellfit.fitting.mocap.body import DEFAULT_FROZEN
    hinge = MarkerBody(model, markers, DEFAULT_FROZEN[:6]).hinge_axes()   # the limb split bones kept: 12 hinges
    assert len(hinge[0]) == 12 and torch.allclose(hinge[1].norm(dim=-1), torch.ones(12, dtype=D))
    assert len(MarkerBody(model, markers).hinge_axes()[0]) == 4      # folded by default: knees and elbows
    knee = hinge[1][0]
    assert abs(float(knee[0])) > 0.9                                # the knee flexes about the body's left-right axis
    hinge = (torch.tensor([1, 2]), hinge[1][:2])                    # on the 10-marker body: joints 1, 2
    prob = pose_problem(body, mb, rj, obs, rot, tr, scale=4e4, sigma=0.05, pose_prior=0.3, smooth=2.0, prev=prev,
                        prev_mask=pm, next=nxt, next_mask=nm, consecutive=False, hinge=hinge, hinge_prior=3.0)
    assert prob.separable(None) and "smooth" not in prob.residuals
    a = prob.linearize(prob.values(), per_frame=True)
    for r in prob.residuals.values():
        r.jacobian = None
    b = prob.linearize(prob.values(), per_frame=True)
    torch.testing.assert_close(a.Hff, b.Hff, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(a.gf, b.gf, rtol=1e-9, atol=1e-9)
    # closed form of the reference terms: smooth * mask * |x - ref|^2 per frame
    x = torch.cat([rot.reshape(T, -1), 10.0 * tr], 1)
    assert a.terms["prev"] == pytest.approx(float(2.0 * (pm[:, None] * (x - prev) ** 2).sum()))
    assert a.terms["next"] == pytest.approx(float(2.0 * (nm[:, None] * (x - nxt) ** 2).sum()))
    th = rot[:, 1:3]                                                 # hinge: off-axis part only
    off = th - (th * hinge[1]).sum(-1, keepdim=True) * hinge[1]
    assert a.terms["hinge"] == pytest.approx(float(3.0 * (off ** 2).sum()))
    on = rot.clone()
    on[:, 1:3] = 0.7 * hinge[1]                                      # turning about the axis is free
    p2 = pose_problem(body, mb, rj, obs, on, tr, scale=4e4, sigma=0.05, pose_prior=0.0, hinge=hinge, hinge_prior=3.0)
    assert p2.cost(p2.values())[1]["hinge"] == pytest.approx(0.0, abs=1e-20)
    with pytest.raises(ValueError, match="next"):
        pose_problem(body, mb, rj, obs, rot, tr, scale=1.0, sigma=None, pose_prior=0.0, smooth=1.0,
                     next=torch.zeros(2, n, dtype=D))


def test_jacobi_refinement_reaches_a_stationary_point_of_the_joint_objective(model, markers):
    """Rounds of one-step frame solves with the neighbours held converge to a point where the gradient of
    the coupled objective (data + prior + smoothness over consecutive frames) vanishes."""
    body = MarkerBody(model, markers)
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, markers.offsets.to(D))
    g = torch.Generator().manual_seed(7)
    T = 5
    rot = 0.2 * torch.randn(T, body.num_joints, 3, generator=g, dtype=D)
    tr = 0.05 * torch.randn(T, 3, generator=g, dtype=D)
    obs = body.skin(mb, rj, rot, tr) + 0.004 * torch.randn(T, len(markers), 3, generator=g, dtype=D)
    # Jacobi contracts a direction the markers do not see by smooth / (smooth + pose_prior) per round: a
    # prior of the smoothness' size makes 60 rounds plenty (with stage II's 0.05 those directions barely move)
    cfg = dict(scale=1e3, sigma=0.1, pose_prior=2.0, smooth=2.0)

    def problem(o, r, t, **refs):
        return pose_problem(body, mb, rj, o, r, t, consecutive=False, **cfg, **refs)

    joint = pose_problem(body, mb, rj, obs, rot, tr, **cfg)          # the coupled objective (pair residual)
    g0 = joint.linearize(joint.values()).gf.abs().max()
    r, t = rot + 0.03, tr.clone()
    for _ in range(60):
        r, t = _refine_round(problem, obs, r, t)
    at = pose_problem(body, mb, rj, obs, r, t, **cfg)
    lin = at.linearize(at.values())
    assert float(lin.gf.abs().max()) < 1e-6 * float(g0) + 1e-9
    start = pose_problem(body, mb, rj, obs, rot + 0.03, tr, **cfg)
    assert lin.cost < start.cost(start.values())[0]                 # and the coupled objective went down


def test_marker_folds_by_segment_put_one_limb_in_different_folds(model, markers):
    body = MarkerBody(model, markers)
    seg = body.segments()
    names = list(markers.names)
    legs = {seg[names.index("LKNE")], seg[names.index("RKNE")]}
    assert len(legs) == 2 and seg[names.index("LANK")] == seg[names.index("LKNE")]
    assert seg[names.index("LWRA")] == seg[names.index("LELB")] != seg[names.index("RELB")]
    with torch.no_grad():
        pts = markers.positions(model(torch.zeros(1, model.num_betas, dtype=D)).vertices, model.faces)[0].numpy()
    for F in (3, 8):
        folds = marker_folds(pts, F, seed=1, groups=seg)
        assert sorted(np.concatenate(folds).tolist()) == list(range(len(names)))
        assert max(map(len, folds)) - min(map(len, folds)) <= 1
        for s in np.unique(seg):
            members = np.flatnonzero(seg == s)
            per_fold = [np.isin(members, f).sum() for f in folds]
            assert max(per_fold) == int(np.ceil(len(members) / F))     # as spread as the fold count allows
    with pytest.raises(ValueError, match="groups"):
        marker_folds(pts, 3, groups=seg[:-1])


def test_fit_folds_shares_stage_one_and_equals_separate_fits(model, markers):
    from data_tools.synthetic import posed_sequences
    seq = posed_sequences(model, 1, 6, num_keyposes=2, pose_scale=0.2, seed=5)
    with torch.no_grad():
        verts = model(seq.betas[:1], seq.pose[0], seq.transl[0]).vertices
    obs = markers.positions(verts, model.faces).numpy()
    cfg = MocapConfig(shape_frames=3, stage1_rounds=2, stage1_iters=15, stage1_refine=1, pose_prior_start=(1000.0,))
    fitter = MocapFitter(model, markers, cfg)
    folds = [["LKNE", "RELB"], ["LFHD", "RTOE"]]
    both = fitter.fit_folds(obs, markers.names, folds, holdout_frames=3)
    one = fitter.fit(obs, markers.names, holdout=folds[1], holdout_frames=3)
    assert [f.holdout for f in both] == [("LKNE", "RELB"), ("LFHD", "RTOE")]
    torch.testing.assert_close(both[1].pose, one.pose, atol=1e-10, rtol=0)
    torch.testing.assert_close(both[0].betas, both[1].betas, atol=0, rtol=0)          # one stage I
    assert both[0].timings["stage1_cpu_s"] == both[1].timings["stage1_cpu_s"]
    assert ("pose-track", "engine.levenberg_marquardt") in both[0].stages
    with pytest.raises(ValueError, match="folds"):
        fitter.fit_folds(obs, markers.names, [])


def test_seam_windows_surround_the_chain_seams():
    from shellfit.fitting.mocap.tracking import seam_windows
    # anchors 0, 10, 30 in 40 frames: forward chains end at 5 and 20, the next backward chains start at 6 and 21
    assert seam_windows([0, 10, 30], 40, 2).tolist() == [4, 5, 6, 7, 19, 20, 21, 22]
    assert seam_windows([0, 3], 6, 4).tolist() == [0, 1, 2, 3, 4, 5]          # clipped and merged
    assert seam_windows([5], 20, 3).size == 0                                   # one anchor: no seam
    for T, a in ((40, [0, 10, 30]), (17, [2, 3, 9, 16])):
        plan = chain_plan(a, T)
        row = np.empty(T, dtype=np.int64)
        for frames, rows in plan:
            row[frames] = rows
        K = len(a)
        ends = [t for t in range(T - 1) if row[t] % K != row[t + 1] % K]     # the chains of anchor k meet k + 1
        assert ends == ((np.asarray(a[:-1]) + np.asarray(a[1:])) // 2).tolist()
        assert set(ends) <= set(seam_windows(a, T, 1).tolist())
    with pytest.raises(ValueError, match="width"):
        seam_windows([0, 10], 20, 0)


def test_cut_pairs_split_the_joint_problem_into_independent_windows(model, markers):
    """A pair mask of 0 between two runs of frames gives exactly the sum of the two windows' problems:
    the same objective, gradient and diagonal blocks, and a zero off-diagonal block at the cut."""
    T = 5
    body, rj, mb, rot, tr, obs, _ = pose_case(model, markers, 10, T, 8)
    cfg = dict(scale=4e4, sigma=0.05, pose_prior=0.3, smooth=2.0)
    cut = pose_problem(body, mb, rj, obs, rot, tr, pair_mask=torch.tensor([1.0, 0, 1, 1], dtype=D), **cfg)
    a = cut.linearize(cut.values())
    parts = [pose_problem(body, mb, rj, obs[s], rot[s], tr[s], **cfg) for s in (slice(0, 2), slice(2, 5))]
    lins = [p.linearize(p.values()) for p in parts]
    assert float(a.cost) == pytest.approx(sum(float(x.cost) for x in lins), rel=1e-12)
    torch.testing.assert_close(a.gf, torch.cat([x.gf for x in lins]))
    torch.testing.assert_close(a.Hff, torch.cat([x.Hff for x in lins]))
    assert float(a.Hoff[1].abs().max()) == 0.0 and float(a.Hoff[0].abs().max()) > 0
    torch.testing.assert_close(a.Hoff[2:], lins[1].Hoff)
    full = pose_problem(body, mb, rj, obs, rot, tr, **cfg)             # no mask: all pairs couple
    assert float(full.linearize(full.values()).Hoff[1].abs().max()) > 0


def test_seam_solve_lowers_the_coupled_objective_and_keeps_the_frames_outside(model, markers):
    """Two chains that meet with a jump in a joint the markers do not see (a folded-away direction of the
    spine): the joint solve of the seam window lowers the coupled objective (data + prior + smoothness over
    all frames) and leaves the frames outside the windows as they were."""
    from shellfit.fitting.mocap.tracking import _reconcile_seams, seam_windows
    from shellfit.fitting.engine import LMConfig
    body = MarkerBody(model, markers)
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, markers.offsets.to(D))
    g = torch.Generator().manual_seed(9)
    T, anchors = 12, np.array([0, 11])
    base = 0.1 * torch.randn(1, body.num_joints, 3, generator=g, dtype=D)
    steps = torch.linspace(0, 1, T, dtype=D)[:, None, None]
    rot = base + 0.2 * steps * torch.randn(1, body.num_joints, 3, generator=g, dtype=D)
    tr = 0.02 * steps[:, :, 0] * torch.ones(1, 3, dtype=D)
    obs = body.skin(mb, rj, rot, tr) + 0.002 * torch.randn(T, len(markers), 3, generator=g, dtype=D)
    start = rot.clone()
    start[6:] += 0.4 * torch.randn(1, body.num_joints, 3, generator=g, dtype=D)   # the second chain's own split
    cfg = dict(scale=1 / 0.005 ** 2, sigma=0.1, pose_prior=0.05, smooth=2.0)

    def problem(o, r, t, consecutive=False, **refs):
        return pose_problem(body, mb, rj, o, r, t, consecutive=consecutive, max_step=0.5, **cfg, **refs)

    def coupled(r, t):
        p = pose_problem(body, mb, rj, obs, r, t, **cfg)
        return float(p.cost(p.values())[0])

    r2, t2 = _reconcile_seams(problem, obs, start, tr, anchors, 3, 10, LMConfig())
    inside = seam_windows(anchors, T, 3)
    assert inside.tolist() == [3, 4, 5, 6, 7, 8]
    outside = np.setdiff1d(np.arange(T), inside)
    torch.testing.assert_close(r2[outside], start[outside], rtol=0, atol=0)
    assert coupled(r2, t2) < 0.5 * coupled(start, tr)


def test_consistent_interpolation_is_slerp_between_consistent_poses_and_avoids_contortions():
    from shellfit.body.rotations import axis_angle_to_matrix
    from shellfit.fitting.mocap.holdout import consistent_interpolation, interpolate_poses
    pts = torch.tensor([[0.0, 1, 0], [0, 0.5, 0.2]], dtype=D)

    def predict(pose, transl):                                       # two joints in a chain: R0 R1 p + t
        R = axis_angle_to_matrix(pose)
        return torch.einsum("qij,qjk,mk->qmi", R[:, 0], R[:, 1], pts) + transl[:, None]

    tr = torch.tensor([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0]], dtype=D)
    smooth = torch.tensor([[[0.0, 0, 0.1], [0.1, 0, 0]], [[0, 0, 0.2], [0.2, 0, 0]],
                           [[0, 0, 0.3], [0.3, 0, 0]]], dtype=D)          # one motion: slerp is right
    q, t, c = consistent_interpolation([0, 2, 4], smooth, tr, [1, 3], predict)
    q0, t0 = interpolate_poses([0, 2, 4], smooth, tr, [1, 3])
    assert c.tolist() == [0, 0]
    torch.testing.assert_close(q, q0)
    torch.testing.assert_close(t, t0)
    # the same marker with two splits of the chain: identity, and 3 rad about z then 3 rad about x
    # (R_z(pi) R_x(pi) = R_y(pi) leaves (0, 1, 0) in place); slerp half-way bends the chain by 1.5 rad each
    split = torch.tensor([[[0.0, 0, 0], [0, 0, 0]], [[0, 0, 3.0], [3.0, 0, 0]]], dtype=D)
    pts[1] = torch.tensor([0.0, 1.0, 0.0], dtype=D)
    two = tr[:2]
    q, t, c = consistent_interpolation([0, 2], split, two, [1], predict)
    s, _ = interpolate_poses([0, 2], split, two, [1])
    target = 0.5 * (predict(split[:1], two[:1]) + predict(split[1:], two[1:]))
    assert c[0] in (1, 2)
    bad = float((predict(s, t) - target).norm(dim=-1).max())
    good = float((predict(q, t) - target).norm(dim=-1).max())
    assert bad > 1.0 and good < 0.2

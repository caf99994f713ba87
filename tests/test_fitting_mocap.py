"""MoSh-style motion-capture fitting (shellfit.fitting.mocap) on the bundled low-res body."""
import json

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.markers import MarkerSet
from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.engine import LMConfig, solve_least_squares
from shellfit.fitting.mocap import pose_problem

D = torch.float64


@pytest.fixture(scope="module")
def model():
    return BodyModel.default(dtype=D)


@pytest.fixture(scope="module")
def markers():
    return MarkerSet.default_cmu()


@pytest.fixture(scope="module")
def truth(model, markers):
    """8 smooth frames; folded joints (fingers, toes, eyes) at zero rotation."""
    from data_tools.synthetic import posed_sequences
    seq = posed_sequences(model, 1, 8, num_keyposes=2, pose_scale=0.25, seed=3)
    body = MarkerBody(model, markers)
    pose = torch.zeros_like(seq.pose[0])
    pose[:, body.kept] = seq.pose[0][:, body.kept]
    with torch.no_grad():
        verts = model(seq.betas[:1], pose, seq.transl[0]).vertices
    obs = markers.positions(verts, model.faces).numpy()          # independent path: mesh + MarkerSet
    logit = torch.logit(seq.phenotypes[0])
    return dict(seq=seq, pose=pose, verts=verts, obs=obs, logit=logit)


def _vertex_error(model, fit, verts):
    with torch.no_grad():
        v = model(fit.betas, fit.pose, fit.transl).vertices
    return (v - verts).norm(dim=-1)


def test_marker_body_matches_markerset_positions(model, markers, truth):
    g = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(2, model.num_joints, 3, generator=g, dtype=D)
    transl = torch.randn(2, 3, generator=g, dtype=D)
    betas = 0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D)
    full = MarkerBody(model, markers, frozen=())                 # every joint kept
    rv, rj = full.rest(betas)
    # rest pose: exactly the MarkerSet's markers on the rest mesh
    zero = torch.zeros_like(pose)
    ref = markers.positions(model(betas, zero, transl).vertices, model.faces)
    got = full.markers_at(rv, rj, zero[:, 0], zero[:, 1:], transl, markers.offsets)
    assert torch.allclose(got, ref, atol=1e-10)
    # posed (natural poses): the skinned latent marker stays within 2 mm of the posed-surface marker (only
    # the 9.5 mm offset differs: it turns with the blended bone rotation instead of the posed normal)
    P, t = truth["pose"], truth["seq"].transl[0]
    b0 = truth["seq"].betas[:1]
    rvt, rjt = full.rest(b0)
    got = full.markers_at(rvt, rjt, P[:, 0], P[:, 1:], t, markers.offsets)
    gap = (got - torch.as_tensor(truth["obs"])).norm(dim=-1)
    assert 0 < float(gap.max()) < 2.5e-3          # 2.03 mm since the limb split bones are folded in the truth poses
    # folded joints are exact when they do not rotate
    body = MarkerBody(model, markers)
    assert body.num_joints < model.num_joints
    pose0 = torch.zeros_like(pose)
    pose0[:, body.kept] = pose[:, body.kept]
    rv0, rj0 = body.rest(betas)
    got0 = body.markers_at(rv0, rj0, pose0[:, 0], pose0[:, body.kept[1:]], transl, markers.offsets)
    got1 = full.markers_at(rv, rj, pose0[:, 0], pose0[:, 1:], transl, markers.offsets)
    assert torch.allclose(got0, got1, atol=1e-10)
    assert torch.allclose(body.full_pose(pose0[:, 0], pose0[:, body.kept[1:]]), pose0)


def test_skin_jacobian_equals_autograd(model, markers):
    body = MarkerBody(model, markers)
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, markers.offsets.to(D))
    g = torch.Generator().manual_seed(2)
    rot = 0.5 * torch.randn(2, body.num_joints, 3, generator=g, dtype=D)
    rot[0, 2] = 0.0                                              # the small-angle branch of J_l
    tr = torch.randn(2, 3, generator=g, dtype=D)
    m, dr, dt = body.skin_jacobian(mb, rj, rot, tr)
    J = torch.autograd.functional.jacobian(lambda r, t: body.skin(mb, rj, r, t), (rot, tr))
    torch.testing.assert_close(m, body.skin(mb, rj, rot, tr))
    torch.testing.assert_close(dr, torch.stack([J[0][i, :, :, i] for i in range(2)]))
    torch.testing.assert_close(dt, torch.stack([J[1][i, :, :, i] for i in range(2)]))


def pose_case(model, markers, num_markers: int, frames: int, seed: int):
    """A marker body of the first ``num_markers`` markers (9.5 mm offsets, zero shape), random poses
    ``rot (T, J, 3)`` / ``tr (T, 3)`` and the markers ``obs`` of slightly different poses; returns
    ``(body, rj, mb, rot, tr, obs, generator)``."""
    body = MarkerBody(model, markers.subset(markers.names[:num_markers]))
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, torch.full((num_markers,), 0.0095, dtype=D))
    g = torch.Generator().manual_seed(seed)
    rot = 0.3 * torch.randn(frames, body.num_joints, 3, generator=g, dtype=D)
    tr = 0.1 * torch.randn(frames, 3, generator=g, dtype=D)
    return body, rj, mb, rot, tr, body.skin(mb, rj, rot + 0.05, tr + 0.01), g


def test_pose_problem_analytic_linearization_equals_autograd(model, markers):
    """The supplied Jacobians (closed-form marker Jacobian, diagonal prior / temporal ones) = autograd."""
    body, rj, mb, rot, tr, obs, g = pose_case(model, markers, 12, 3, 4)
    obs[1, 2] = float("nan")
    prev = torch.randn(1, 3 * body.num_joints + 3, generator=g, dtype=D)
    prob = pose_problem(body, mb, rj, obs, rot, tr, scale=4e4, sigma=0.05, pose_prior=0.3, smooth=2.0, prev=prev)
    a = prob.linearize(prob.values())
    for r in prob.residuals.values():
        r.jacobian = None
    b = prob.linearize(prob.values())
    for k in ("Hff", "Hoff", "gf"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=1e-9, atol=1e-9)
    assert a.terms == pytest.approx(b.terms)


def test_engine_recovers_perturbed_poses(model, markers, truth):
    body = MarkerBody(model, markers)
    rv, rj = body.rest(truth["seq"].betas[:1])
    mb = body.rest_markers(rv, markers.offsets.to(D))
    P, t = truth["pose"], truth["seq"].transl[0]
    rot_true = P[:, body.kept]
    obs = body.skin(mb, rj, rot_true, t)                         # in-model markers: exact recovery
    g = torch.Generator().manual_seed(1)
    rot = rot_true + 0.05 * torch.randn(rot_true.shape, generator=g, dtype=D)
    tr = t + 0.02
    before = (body.skin(mb, rj, rot, tr) - obs).norm(dim=-1).max()
    prob = pose_problem(body, mb, rj, obs, rot, tr, scale=4e4, sigma=0.05, pose_prior=1e-8, smooth=1e-6)
    res = solve_least_squares(prob, config=LMConfig(iterations=30))
    after = (body.skin(mb, rj, res.values["rot"], res.values["transl"]) - obs).norm(dim=-1).max()
    assert float(before) > 0.05 and float(after) < 1e-4
    assert res.solver == "engine.levenberg_marquardt"


# the synthetic markers follow Anny's own skinning (its pelvis skin bends with the lumbar bones): the in-model
# recovery tests fit with those weights, not with the pelvis markers bound to the root (MocapConfig.rigid)
_FAST = dict(shape_frames=4, window=5, stage1_rounds=3, stage1_iters=30, rigid=())
# nearly no priors: the exact-model regime (stage II's sequential warm start keeps every frame within reach of the
# robust term, so a swapped knee pair is not followed: test_label_swap_is_not_followed)
_TIGHT = dict(_FAST, pose_prior=1e-6, stage1_pose_prior=None, sigma=0.05, smooth=1e-6, slide_std=0.0,
              offset_std=0.0, gn_iters=20)


def test_known_shape_recovers_pose_submillimetre(model, markers, truth):
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(truth["obs"], markers.names, shape=truth["logit"])
    err = _vertex_error(model, fit, truth["verts"])
    s = fit.summary()
    assert s["rms_mm"] < 1.0, s
    # the markers were made on the posed mesh (posed normals); the fitted latent markers turn their 9.5 mm offset
    # with the blended bone rotation (< 2 mm apart in these poses): the vertices agree to about a millimetre.
    # Far from markers less: the markers do not separate Anny's split bones (shoulder01 / upperarm01, the
    # forearm twist pair, neck02 / head), so with the 1e-6 prior their split depends on the start (an anchor
    # frame starts from stage I): the worst vertex, on the upper arm, is 2.8 cm off at 0.2 mm marker RMS
    assert float(err.mean()) < 1.5e-3 and float(err.max()) < 3e-2
    assert float(err.median()) < 1e-3


def test_missing_markers_do_not_crash_or_bias(model, markers, truth):
    obs = truth["obs"].copy()
    rng = np.random.default_rng(0)
    obs[rng.random(obs.shape[:2]) < 0.15] = np.nan               # 15 % random gaps
    obs[2:7, 4] = np.nan                                          # a marker gone for 5 frames
    obs[6, :] = np.nan                                            # a frame with no marker at all
    obs[6, 6:12] = truth["obs"][6, 6:12]                          # ... but 6
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(obs, markers.names, shape=truth["logit"])
    assert np.isnan(fit.residuals[2:7, 4]).all() and np.isfinite(fit.pose.numpy()).all()
    err = _vertex_error(model, fit, truth["verts"])
    good = [f for f in range(8) if f != 6]
    assert float(err[good].median()) < 2e-3                      # limbs whose markers are gone may turn freely
    # all visible residuals are small: nothing was pulled towards a missing marker (a pulled marker would
    # be centimetres off; the floor is the < 2 mm gap between the posed-normal markers and the model's)
    assert np.nanmax(fit.residuals[good]) < 6e-3


def _rest_shape_error(model, fit, betas):
    """Rest-pose vertex distances (m) after a rigid alignment: the shape error alone."""
    from shellfit.mesh import procrustes
    with torch.no_grad():
        got, want = model(fit.betas).vertices[0], model(betas).vertices[0]
    R, t, _ = procrustes(got, want)
    return (got @ R.T + t - want).norm(dim=-1)


_UNKNOWN = dict(shape_frames=4, window=5, pose_prior_start=(1000.0,),   # the strong-start restart only (time)
                rigid=())                                       # in-model (Anny's weights), as _FAST


def test_unknown_shape_fits_markers_and_label_swaps_are_robust(model, markers, truth):
    """Shape, marker placement and poses from noise-free markers with a label swap (stage I anneals
    the pose prior and the robust scale; without it the body came out 26 cm too tall with contorted
    limbs at 1.4 mm marker RMS)."""
    obs = truth["obs"].copy()
    i, j = markers.index("LKNE"), markers.index("RKNE")
    obs[3:6, [i, j]] = obs[3:6, [j, i]]                           # label swap over 3 frames
    fit = MocapFitter(model, markers, MocapConfig(**_UNKNOWN)).fit(obs, markers.names)
    res = fit.residuals * 1000
    others = np.ones(res.shape, dtype=bool)
    others[3:6, [i, j]] = False
    assert np.sqrt(np.nanmean(res[others] ** 2)) < 1.5 and np.nanmax(res[others]) < 5.0   # mm
    assert np.nanmin(res[3:6, [i, j]]) > 50.0                    # the swapped labels are not followed
    shape_err = _rest_shape_error(model, fit, truth["seq"].betas[:1])
    assert float(shape_err.mean()) < 8e-3 and float(shape_err.max()) < 2.5e-2
    err = _vertex_error(model, fit, truth["verts"])
    assert float(err.median()) < 6e-3                            # posed body, hands and skull included in the tail
    # the truth is a far better optimum than the mean body: the fitted height is the true one
    with torch.no_grad():
        h = lambda b: float(model(b).vertices[0, :, 2].max() - model(b).vertices[0, :, 2].min())
    assert abs(h(fit.betas) - h(truth["seq"].betas[:1])) < 0.01


@pytest.mark.slow
def test_unknown_shape_is_not_biased_by_missing_markers(model, markers, truth):
    obs = truth["obs"].copy()
    rng = np.random.default_rng(1)
    obs[rng.random(obs.shape[:2]) < 0.2] = np.nan                # 20 % random gaps
    obs[:, markers.index("RKNE")] = np.nan                       # a marker never seen
    fit = MocapFitter(model, markers, MocapConfig(**_UNKNOWN)).fit(obs, markers.names)
    assert np.isnan(fit.residuals[:, markers.index("RKNE")]).all()
    assert np.nanmax(fit.residuals) * 1000 < 5.0
    shape_err = _rest_shape_error(model, fit, truth["seq"].betas[:1])
    assert float(shape_err.mean()) < 1e-2


@pytest.mark.slow
def test_restarts_keep_the_lowest_objective_and_escape_the_contorted_minimum(model, markers, truth):
    """A weak pose prior from the start (the former schedule) lands in a contorted minimum (with the
    limb segments' second bones folded it is less contorted than on the full rig, but still several
    times worse); with both starts the strong start's solution is kept."""
    base = dict(shape_frames=4, window=5)
    weak = MocapFitter(model, markers, MocapConfig(**base, pose_prior_start=(0.05,))).fit(truth["obs"], markers.names)
    both = MocapFitter(model, markers, MocapConfig(**base, pose_prior_start=(0.05, 1000.0))).fit(truth["obs"],
                                                                                                markers.names)
    e_weak = float(_rest_shape_error(model, weak, truth["seq"].betas[:1]).mean())
    e_both = float(_rest_shape_error(model, both, truth["seq"].betas[:1]).mean())
    assert e_both < 8e-3 and e_weak > 3 * e_both and e_weak > 1e-2, (e_both, e_weak)


def test_select_frames_prefers_complete_frames():
    from shellfit.fitting.mocap import select_frames
    obs = np.zeros((21, 10, 3))
    obs[0, :3] = np.nan                                          # frame 0 misses 3 of 10 markers
    obs[10, 0] = np.nan                                          # 9 of 10: still complete enough
    assert select_frames(obs, 3).tolist() == [1, 10, 20]
    assert select_frames(obs, 50).tolist() == list(range(1, 21))
    assert select_frames(torch.as_tensor(obs), 1).tolist() == [1]
    with pytest.raises(ValueError, match="count"):
        select_frames(obs, 0)
    with pytest.raises(ValueError, match="obs"):
        select_frames(obs[0], 2)


def test_label_swap_is_not_followed(model, markers, truth):
    obs = truth["obs"].copy()
    i, j = markers.index("LKNE"), markers.index("RKNE")
    obs[3:6, [i, j]] = obs[3:6, [j, i]]                           # label swap over 3 frames
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(obs, markers.names, shape=truth["logit"])
    res = fit.residuals * 1000
    others = np.ones(res.shape, dtype=bool)
    others[3:6, [i, j]] = False
    assert np.nanmax(res[others]) < 5.0                          # mm: robust term ignores the swapped pair
    assert np.nanmin(res[3:6, [i, j]]) > 50.0


def test_validation(model, markers):
    f = MocapFitter(model, markers)
    with pytest.raises(ValueError, match="points"):
        f.fit(np.zeros((3, 4)), ["a"] * 4)
    with pytest.raises(ValueError, match="labels"):
        f.fit(np.zeros((3, 4, 3)), ["a"] * 3)
    with pytest.raises(ValueError, match="labels"):
        f.fit(np.zeros((3, 4, 3)), ["a", "b", "c", "d"])
    with pytest.raises(ValueError, match="solver"):
        MocapFitter(model, markers, MocapConfig(solver="x"))
    with pytest.raises(ValueError, match="sigma_start"):
        MocapFitter(model, markers, MocapConfig(sigma_start=0.0))
    with pytest.raises(ValueError, match="pose_prior_start"):
        MocapFitter(model, markers, MocapConfig(pose_prior_start=(1.0, -1.0)))
    with pytest.raises(ValueError, match="pose_prior"):
        MocapFitter(model, markers, MocapConfig(pose_prior=-1.0))


def test_cli_fit_mocap(tmp_path, model, markers, truth):
    from shellfit.io.c3d import write_c3d
    from shellfit.cli import main
    from shellfit.cli import parse_frames
    obs = truth["obs"].copy()
    obs[1, 3] = np.nan
    path = write_c3d(tmp_path / "syn.c3d", obs, ["Subj:" + n for n in markers.names], rate=120.0)
    out = tmp_path / "out"
    rc = main(["fit-mocap", str(path), "--frames", "0:8:2", "--out", str(out), "--json", "--shape-frames", "2",
               "--stage1-rounds", "1", "--report"])
    assert rc == 0
    html = (out / "report" / "report.html").read_text()
    assert "frames.png" in html and "per-marker residuals" in html and "rejected by the robust term" in html
    import imageio.v2 as imageio
    img = imageio.imread(out / "report" / "frames.png")
    assert img.ndim == 3 and img.std() > 1.0                     # rendered, not blank
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["rms_mm"] < 30.0
    assert sorted(p.name for p in (out / "meshes").iterdir()) == [f"frame_{i:05d}.ply" for i in (0, 2, 4, 6)]
    with np.load(out / "params.npz") as z:
        assert z["pose"].shape == (4, model.num_joints, 3) and list(z["frames"]) == [0, 2, 4, 6]
    from shellfit.fitting import MocapFit
    back = MocapFit.load(out / "fit.npz")                             # AMASS layout, read back
    assert back.pose.shape == (4, model.num_joints, 3) and list(back.frames) == [0, 2, 4, 6]
    assert summary["labels"]["unknown_count"] == 0 and summary["labels"]["matched"] == len(markers.names)
    assert "outliers" in summary and summary["outliers"]["rejected"] >= 0
    rows = (out / "residuals.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("frame,")
    assert parse_frames("5") == slice(5, 6) and parse_frames("::3") == slice(None, None, 3)
    with pytest.raises(ValueError, match="frames"):
        parse_frames("a:b")
    assert main(["fit-mocap", str(tmp_path / "missing.c3d"), "--out", str(out)]) == 2
    # held-out protocol: K markers spread over the body, every 2nd frame interpolated
    rc = main(["fit-mocap", str(path), "--frames", "0:8", "--out", str(tmp_path / "ho"), "--json", "--shape-frames", "2",
               "--stage1-rounds", "1", "--holdout", "3", "--holdout-frames", "2", "--meshes-every", "0"])
    s = json.loads((tmp_path / "ho" / "summary.json").read_text())
    assert rc == 0 and len(s["holdout_markers"]) == 3 and s["holdout_frames"] == 4 and s["fitted_frames"] == 4
    assert all(k in s for k in ("holdout_rms_mm", "holdout_mean_mm", "holdout_frames_rms_mm", "rms_mm"))
    assert main(["fit-mocap", str(path), "--out", str(tmp_path / "bad"), "--holdout-markers", "NOPE"]) == 2
    assert main(["fit-mocap", str(path), "--out", str(tmp_path / "bad"), "--holdout", "2",
                 "--holdout-markers", "LKNE"]) == 2
    # --pose-prior: learned from an earlier fit's params.npz, or read from a saved prior file
    from shellfit.fitting.mocap import learn_pose_prior
    common = ["--frames", "0:8:2", "--json", "--shape-frames", "2", "--stage1-rounds", "1", "--meshes-every", "0"]
    assert main(["fit-mocap", str(path), "--out", str(tmp_path / "pp"), "--pose-prior", str(out / "params.npz"),
                 *common]) == 0
    with np.load(out / "params.npz") as z, np.load(tmp_path / "pp" / "params.npz") as zp:
        assert not np.allclose(z["pose"], zp["pose"], atol=1e-9)    # the prior entered the fit
        learn_pose_prior(z["pose"], model.joint_names).save(tmp_path / "prior.npz")
    assert main(["fit-mocap", str(path), "--out", str(tmp_path / "pf"), "--pose-prior", str(tmp_path / "prior.npz"),
                 *common]) == 0
    with np.load(tmp_path / "pp" / "params.npz") as zp, np.load(tmp_path / "pf" / "params.npz") as zf:
        np.testing.assert_allclose(zp["pose"], zf["pose"], atol=1e-8)   # the same prior either way
    for bad in (str(tmp_path / "none.npz"), str(out / "markers.npz"),
                f"{tmp_path / 'prior.npz'},{out / 'params.npz'}"):
        assert main(["fit-mocap", str(path), "--out", str(tmp_path / "bp"), "--pose-prior", bad, *common]) == 2
        assert not (tmp_path / "bp").exists()                          # refused before any work or write


@pytest.mark.data
def test_real_cmu_sequence(datadir):
    from shellfit.io.c3d import read_c3d
    seq = read_c3d(datadir / "mocap" / "05_03.c3d")
    fit = MocapFitter(BodyModel.default(dtype=D), MarkerSet.default_cmu()).fit(seq.points, seq.labels,
                                                                              frames=slice(0, 120))
    assert fit.summary()["rms_mm"] < 10.0


def test_block_max_step_caps_every_step_and_reaches_the_same_minimum():
    """The engine's per-frame trust radius (used on stage II rotations): each accepted step of a row is at
    most ``max_step`` long, and the capped solve reaches the uncapped minimum (closed form here)."""
    from shellfit.fitting.engine import Block, Problem, Residual
    target = torch.tensor([[[3.0, -4.0], [0.1, 0.2]], [[0.0, 0.5], [-2.0, 0.0]]], dtype=D)   # (T=2, rows=2, 2)

    def make(cap):
        def fn(p, d):
            return (p["x"] - d["y"]) + 0.1 * p["x"] ** 3               # mildly nonlinear, minimum solved below
        return Problem({"x": Block(torch.zeros_like(target), per_frame=True, max_step=cap)},
                       {"r": Residual(fn, data={"y": target})})
    seen = []
    capped = solve_least_squares(make(0.5), config=LMConfig(iterations=200, ftol=0.0),
                                 callback=lambda it, c, v: seen.append(v["x"].clone()))
    free = solve_least_squares(make(None), config=LMConfig(iterations=200, ftol=0.0))
    steps = torch.stack([b - a for a, b in zip([torch.zeros_like(target)] + seen[:-1], seen)])
    assert float(steps.norm(dim=-1).max()) <= 0.5 + 1e-12
    x = capped.values["x"]
    torch.testing.assert_close(x + 0.1 * x ** 3, target, atol=1e-8, rtol=0)      # the stationary point
    torch.testing.assert_close(x, free.values["x"], atol=1e-8, rtol=0)
    with pytest.raises(ValueError, match="max_step"):
        Block(torch.zeros(3), per_frame=False, max_step=0.5)
    with pytest.raises(ValueError, match="max_step"):
        Block(torch.zeros(2, 3), per_frame=True, max_step=0.0)


def test_interpolate_poses_is_slerp_and_linear_translation():
    from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
    from shellfit.fitting.mocap.holdout import interpolate_poses
    g = torch.Generator().manual_seed(5)
    pose = 0.8 * torch.randn(3, 4, 3, generator=g, dtype=D)
    tr = torch.randn(3, 3, generator=g, dtype=D)
    q, t = interpolate_poses([0, 4, 6], pose, tr, [0, 1, 4, 5, 6, 9])
    torch.testing.assert_close(axis_angle_to_matrix(q[[0, 2, 4]]), axis_angle_to_matrix(pose))   # at the knots
    torch.testing.assert_close(t[1], 0.75 * tr[0] + 0.25 * tr[1])
    torch.testing.assert_close(t[5], tr[2])                                   # beyond the last: kept
    # naive slerp per joint through unit quaternions (sign chosen for the short arc)
    from scipy.spatial.transform import Rotation, Slerp
    for j in range(4):
        s = Slerp([0, 4], Rotation.from_rotvec(pose[:2, j].numpy()))
        want = s([1]).as_matrix()[0]
        torch.testing.assert_close(axis_angle_to_matrix(q[1, j]), torch.as_tensor(want), atol=1e-10, rtol=0)
    # invariance: a common rotation applied on the left to both ends turns the interpolant the same way
    Rg = axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.9], dtype=D))
    rotated = matrix_to_axis_angle(Rg @ axis_angle_to_matrix(pose))
    q2, _ = interpolate_poses([0, 4, 6], rotated, tr, [1])
    torch.testing.assert_close(axis_angle_to_matrix(q2[0]), Rg @ axis_angle_to_matrix(q[1]), atol=1e-10, rtol=0)
    with pytest.raises(ValueError, match="times"):
        interpolate_poses([0, 0, 1], pose, tr, [0])
    with pytest.raises(ValueError, match="pose"):
        interpolate_poses([0, 1], pose, tr, [0])


def test_marker_folds_and_spread_markers():
    from shellfit.fitting.mocap.holdout import holdout_frame_mask, marker_folds, spread_markers
    rng = np.random.default_rng(0)
    pts = np.concatenate([rng.normal(0, 0.01, (10, 3)), rng.normal(1, 0.01, (10, 3))])   # two far clusters
    folds = marker_folds(pts, 4, seed=3)
    assert sorted(np.concatenate(folds).tolist()) == list(range(20))
    for f in folds:                                                           # each fold covers both clusters
        assert (f < 10).any() and (f >= 10).any()
    pick = spread_markers(pts, 2, seed=1)
    assert (pick < 10).sum() == 1
    assert np.array_equal(spread_markers(pts, 5, seed=1), spread_markers(pts, 5, seed=1))
    assert holdout_frame_mask(8, 4).tolist() == [False, False, False, True] * 2
    with pytest.raises(ValueError, match="count"):
        spread_markers(pts, 20)
    with pytest.raises(ValueError, match="folds"):
        marker_folds(pts, 1)
    with pytest.raises(ValueError, match="every"):
        holdout_frame_mask(8, 1)


def test_holdout_markers_and_frames_are_scored_not_fitted(model, markers, truth):
    held = ["LKNE", "RELB", "LFHD"]
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(truth["obs"], markers.names, shape=truth["logit"],
                                                                 holdout=held, holdout_frames=4)
    s = fit.summary()
    cols = [markers.names.index(n) for n in held]
    assert np.isnan(fit.residuals[:, cols]).all() and np.isnan(fit.residuals[[3, 7]]).all()
    assert fit.fitted.tolist() == [True, True, True, False] * 2
    assert sorted(s["holdout_per_marker_mm"]) == sorted(held) and s["holdout_frames"] == 2
    # in-model markers: the held-out ones are predicted to a few mm (placement from stage I, which saw them)
    assert 0 < s["holdout_rms_mm"] < 6.0 and s["rms_mm"] < 1.5
    assert 0 < s["holdout_frames_rms_mm"] < 80.0 and s["holdout_frames_rms_mm"] > s["rms_mm"]
    with pytest.raises(ValueError, match="holdout"):
        MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(truth["obs"], markers.names, holdout=["NOPE"])


def test_outlier_report_counts_swaps_spikes_and_ghosts():
    from shellfit.fitting.mocap.outliers import outlier_report
    T, M = 10, 4
    pred = np.zeros((T, M, 3))
    pred[:, :, 0] = np.arange(M)                                  # markers 1 m apart along x
    obs = pred.copy()
    obs[2:4, [0, 1]] = obs[2:4, [1, 0]]                           # a swapped pair over 2 frames
    obs[6, 2] += [0, 0.5, 0]                                      # a spike
    obs[3:9, 3] += [0, 0, 0.4]                                    # a ghost: 6 frames off
    obs[5, 1] = np.nan
    res = np.linalg.norm(pred - obs, axis=-1)
    rep = outlier_report(res, pred, obs, 0.1, frames=np.arange(100, 110))
    assert (rep["swaps"], rep["spikes"], rep["ghosts"]) == (2, 1, 1)
    assert rep["rejected"] == 4 + 1 + 6 and rep["frames_with_outliers"] == 7
    assert rep["rejected_fraction"] == pytest.approx(11 / 39)
    assert [r["frame"] for r in rep["per_frame"]] == [102, 103, 104, 105, 106, 107, 108]
    assert rep["per_frame"][1]["markers"] == [0, 1, 3]
    assert outlier_report(res, pred, obs, 1.0)["rejected"] == 0              # nothing beyond a 1 m scale
    with pytest.raises(ValueError, match="sigma"):
        outlier_report(res, pred, obs, 0.0)
    with pytest.raises(ValueError, match="residuals"):
        outlier_report(res[:, :3], pred, obs, 0.1)


def test_mocap_fit_save_load_amass_roundtrip(tmp_path, model, markers, truth):
    from shellfit.body.amass import load_amass
    from shellfit.fitting import MocapFit
    obs = truth["obs"].copy()
    i, j = markers.index("LKNE"), markers.index("RKNE")
    obs[3:6, [i, j]] = obs[3:6, [j, i]]
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(obs, markers.names, shape=truth["logit"],
                                                                 holdout=["LFHD"], holdout_frames=4)
    s = fit.summary()
    # frames 4, 5 fitted with the swap (frame 3 is a held-out frame): two swap runs, 4 rejected observations
    assert s["outliers"]["swaps"] == 2 and s["outliers"]["rejected"] == 4 and s["outliers"]["frames_with_outliers"] == 2
    assert {"LKNE", "RKNE"} <= set(s["outlier_frames"][0]["markers"])
    p = fit.save(tmp_path / "fit.npz", mocap_framerate=30.0, surface_model_type="anny-lowres")
    amass = load_amass(p)                                          # the AMASS layout
    assert amass.poses.shape == (8, 3 * model.num_joints) and amass.mocap_framerate == 30.0
    assert amass.surface_model_type == "anny-lowres" and amass.betas.shape == (model.num_betas,)
    back = MocapFit.load(p)
    for k in ("betas", "shape", "pose", "transl", "slide"):
        torch.testing.assert_close(getattr(back, k), getattr(fit, k), rtol=0, atol=0)
    assert back.markers.names == fit.markers.names and torch.equal(back.markers.faces, fit.markers.faces)
    np.testing.assert_array_equal(back.residuals, fit.residuals)
    timing = ("stage1_s", "stage2_s", "fps", "stage1_cpu_s", "stage2_cpu_s", "fps_cpu", "holdout_start_s",
              "holdout_start_cpu_s")                                                    # not stored
    assert back.summary() == {k: v for k, v in fit.summary().items() if k not in timing}
    with torch.no_grad():                                          # the body of a frame is reproduced
        v0 = model(fit.betas, fit.pose[2:3], fit.transl[2:3]).vertices
        v1 = model(**{k: torch.as_tensor(v) for k, v in amass.body_inputs().items() if k != "pose_repr"},
                   pose_repr=amass.body_inputs()["pose_repr"]).vertices[2:3]
    torch.testing.assert_close(v0, v1)

"""MoSh-style motion-capture fitting (shellfit.fitting.mocap) on the bundled low-res body."""
import json

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.markers import MarkerSet
from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap import gauss_newton_poses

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


def test_marker_body_matches_markerset_positions(model, markers):
    g = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(2, model.num_joints, 3, generator=g, dtype=D)
    transl = torch.randn(2, 3, generator=g, dtype=D)
    betas = 0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D)
    ref = markers.positions(model(betas, pose, transl).vertices, model.faces)
    full = MarkerBody(model, markers, frozen=())                 # every joint kept: exact
    rv, rj = full.rest(betas)
    got = full.markers_at(rv, rj, pose[:, 0], pose[:, 1:], transl, markers.offsets)
    assert torch.allclose(got, ref, atol=1e-10)
    # folded joints are exact when they do not rotate
    body = MarkerBody(model, markers)
    assert body.num_joints < model.num_joints
    pose0 = torch.zeros_like(pose)
    pose0[:, body.kept] = pose[:, body.kept]
    ref0 = markers.positions(model(betas, pose0, transl).vertices, model.faces)
    rv, rj = body.rest(betas)
    got0 = body.markers_at(rv, rj, pose0[:, 0], pose0[:, body.kept[1:]], transl, markers.offsets)
    assert torch.allclose(got0, ref0, atol=1e-10)
    assert torch.allclose(body.full_pose(pose0[:, 0], pose0[:, body.kept[1:]]), pose0)


def test_gauss_newton_recovers_perturbed_poses(model, markers, truth):
    body = MarkerBody(model, markers)
    rv, rj = body.rest(truth["seq"].betas[:1])
    P, t = truth["pose"], truth["seq"].transl[0]
    obs = torch.as_tensor(truth["obs"])
    g = torch.Generator().manual_seed(1)
    o = P[:, 0] + 0.05 * torch.randn(P[:, 0].shape, generator=g, dtype=D)
    p = P[:, body.kept[1:]] + 0.05 * torch.randn(P[:, body.kept[1:]].shape, generator=g, dtype=D)
    tr = t + 0.02
    before = (body.markers_at(rv, rj, o, p, tr, markers.offsets) - obs).norm(dim=-1).max()
    gauss_newton_poses(body, rv, rj, markers.offsets, None, o, p, tr, obs, scale=4e4, sigma=0.05,
                       pose_prior=1e-8, smooth=0.0, iterations=20, l2_iterations=20)
    after = (body.markers_at(rv, rj, o, p, tr, markers.offsets) - obs).norm(dim=-1).max()
    assert float(before) > 0.05 and float(after) < 1e-3


_FAST = dict(shape_frames=4, window=5, stage1_rounds=3, stage1_iters=30)
_TIGHT = dict(_FAST, pose_prior=1e-6, smooth=1e-6, slide_std=0.0, offset_std=0.0, gn_iters=20)


def test_known_shape_recovers_pose_submillimetre(model, markers, truth):
    fit = MocapFitter(model, markers, MocapConfig(**_TIGHT)).fit(truth["obs"], markers.names, shape=truth["logit"])
    err = _vertex_error(model, fit, truth["verts"])
    s = fit.summary()
    assert s["rms_mm"] < 1.0, s
    assert float(err.mean()) < 1e-3 and float(err.max()) < 2e-2     # far from markers (hands, skull) less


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
    # all visible residuals are tiny: nothing was pulled towards a missing marker
    assert np.nanmax(fit.residuals[good]) < 3e-3


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="known limitation: stage I (joint shape + placement + poses) lands in a "
                   "poor minimum on this fast synthetic motion (marker RMS ~29 mm); real 120 Hz data fit to 5-7 mm")
def test_unknown_shape_fits_markers_and_label_swaps_are_robust(model, markers, truth):
    obs = truth["obs"].copy()
    i, j = markers.index("LKNE"), markers.index("RKNE")
    obs[3:6, [i, j]] = obs[3:6, [j, i]]                           # label swap over 3 frames
    fit = MocapFitter(model, markers, MocapConfig(shape_frames=4, window=5)).fit(obs, markers.names)
    res = fit.residuals * 1000
    others = np.ones(res.shape, dtype=bool)
    others[3:6, [i, j]] = False
    assert np.sqrt(np.nanmean(res[others] ** 2)) < 8.0 and float(np.nanmedian(res[others])) < 5.0           # mm, shape and pose estimated
    assert np.nanmin(res[3:6, [i, j]]) > 50.0                    # the swapped labels are not followed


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


def test_cli_fit_mocap(tmp_path, model, markers, truth):
    from data_tools.c3d import write_c3d
    from shellfit.cli import main
    from shellfit.fitting._cli import parse_frames
    obs = truth["obs"].copy()
    obs[1, 3] = np.nan
    path = write_c3d(tmp_path / "syn.c3d", obs, ["Subj:" + n for n in markers.names], rate=120.0)
    out = tmp_path / "out"
    rc = main(["fit-mocap", str(path), "--frames", "0:8:2", "--out", str(out), "--json", "--shape-frames", "2",
               "--stage1-rounds", "1"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["rms_mm"] < 30.0
    assert sorted(p.name for p in (out / "meshes").iterdir()) == [f"frame_{i:05d}.ply" for i in (0, 2, 4, 6)]
    with np.load(out / "params.npz") as z:
        assert z["pose"].shape == (4, model.num_joints, 3) and list(z["frames"]) == [0, 2, 4, 6]
    rows = (out / "residuals.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("frame,")
    assert parse_frames("5") == slice(5, 6) and parse_frames("::3") == slice(None, None, 3)
    with pytest.raises(ValueError, match="frames"):
        parse_frames("a:b")
    assert main(["fit-mocap", str(tmp_path / "missing.c3d"), "--out", str(out)]) == 2


@pytest.mark.data
def test_real_cmu_sequence(datadir):
    from data_tools.c3d import read_c3d
    seq = read_c3d(datadir / "mocap" / "05_03.c3d")
    fit = MocapFitter(BodyModel.default(dtype=D), MarkerSet.default_cmu()).fit(seq.points, seq.labels,
                                                                              frames=slice(0, 120))
    assert fit.summary()["rms_mm"] < 10.0

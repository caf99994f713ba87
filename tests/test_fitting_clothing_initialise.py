"""The pose initialiser of shape under clothing (coverage score and discrete pose search)."""
import dataclasses

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.rotations import axis_angle_to_matrix
from shellfit.fitting.clothing import ClothingConfig, SkinnedBody
from shellfit.fitting.clothing.align import _searched
from shellfit.fitting.clothing.config import AlignConfig
from shellfit.fitting.clothing.initialise import CoverageScore, PoseSearch, coverage_score, search_directions
from shellfit.fitting.clothing.terms import ScanFrames

D = torch.float64
UP = 2


@pytest.fixture(scope="module")
def body():
    return SkinnedBody(BodyModel.default(dtype=D), frozen=tuple(ClothingConfig().terms.frozen))


def _pose(body, joint, aa, yaw=0.7, transl=(0.3, -0.2, 0.1)):
    names = [n.lower() for n in body.model.joint_names]
    R = torch.eye(3, dtype=D).repeat(body.model.num_joints, 1, 1)
    if joint is not None:
        R[names.index(joint)] = axis_angle_to_matrix(torch.tensor(aa, dtype=D))
    R[0] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, yaw], dtype=D))
    return R, torch.tensor(transl, dtype=D)


def _verts(body, R, t, z=None):
    z = torch.zeros(body.num_shape, dtype=D) if z is None else z
    rv, rj = body.rest(z)
    return body.pose_frames(rj, R[None], t[None]).apply(rv)[0].detach().numpy()


def _surface_samples(body, v, n=1500, seed=1):
    rng = np.random.default_rng(seed)
    tri = v[body.faces_np]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(tri), n, p=area / area.sum())
    u = rng.random((n, 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    return tri[f, 0] + u[:, :1] * (tri[f, 1] - tri[f, 0]) + u[:, 1:] * (tri[f, 2] - tri[f, 0])


# ------------------------------------------------------------------ score
def test_score_zero_when_the_scan_is_the_body_and_closed_form_offset():
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), -1).reshape(-1, 3)   # 1 m apart
    assert coverage_score(grid, grid, tau=0.1, reverse=0.5) == 0.0
    h, tau, w = 0.02, 0.1, 0.7
    shifted = grid + h * np.array([0.6, 0.0, 0.8])
    # every distance is h both ways: S = (1 + w) h^2 / tau^2
    assert coverage_score(shifted, grid, tau=tau, reverse=w) == pytest.approx((1 + w) * h * h / tau ** 2, rel=1e-12)
    # truncation: far away costs exactly 1 + w
    assert coverage_score(grid + 10.0, grid, tau=tau, reverse=w) == pytest.approx(1 + w, rel=1e-12)
    pts = rng.normal(size=(200, 3))
    s = CoverageScore(pts, tau=0.3, reverse=0.5, num_points=0)(rng.normal(size=(3, 100, 3)))
    assert s.shape == (3,) and np.all((s > 0) & (s <= 1.5))


def test_score_of_split_bodies_equals_the_whole_and_a_naive_loop():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3))
    verts = rng.normal(size=(4, 80, 3))
    sc = CoverageScore(pts, tau=0.4, reverse=0.6, num_points=120, seed=3)
    whole = sc(verts)
    static = verts[0, :30]
    moving = verts[:, 30:].copy()
    moving[1:] += 0.1 * rng.normal(size=moving[1:].shape)
    split = sc.split(static, 80)(moving)
    full = np.concatenate([np.broadcast_to(static, (4, 30, 3)), moving], 1)
    np.testing.assert_allclose(split, sc(full), rtol=1e-12)
    np.testing.assert_allclose(split[0], whole[0], rtol=1e-12)
    # naive loop
    for b in range(4):
        d1 = np.array([min(np.linalg.norm(full[b] - p, axis=1).min(), 0.4) for p in sc.points])
        d2 = np.array([min(np.linalg.norm(pts - v, axis=1).min(), 0.4) for v in full[b]])
        assert split[b] == pytest.approx((d1 ** 2).mean() / 0.16 + 0.6 * (d2 ** 2).mean() / 0.16, rel=1e-10)


def test_joint_candidates_equal_forward_kinematics(body):
    """A candidate local rotation moves the subtree rigidly: a + G b equals the full forward kinematics."""
    R, t = _pose(body, "upperarm01.l", [0.3, -0.2, 0.5])
    R[45] = axis_angle_to_matrix(torch.tensor([0.1, 0.2, -0.1], dtype=D))
    pts = _verts(body, R, t)
    ps = PoseSearch(body, pts, UP, AlignConfig())
    z = torch.zeros(body.num_shape, dtype=D)
    rv, rj = body.rest(z)
    E = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, 0.0], [0.4, -1.1, 0.2], [2.0, 0.1, 0.3]], dtype=D))
    for j in (0, 45, [n.lower() for n in body.model.joint_names].index("lowerleg01.r")):
        moving, static = ps._joint_candidates(rv, rj, R, t, j, E)
        W = ps._parts(rv, rj, R, t, j)[2]
        for b in range(len(E)):
            R1 = R.clone()
            R1[j] = R[j] @ E[b]
            v = _verts(body, R1, t)
            np.testing.assert_allclose(moving[b].numpy(), v[W.numpy() > 0], atol=1e-12)
            np.testing.assert_allclose(static.numpy(), v[W.numpy() == 0], atol=1e-12)


def test_search_directions():
    d = search_directions()
    assert d.shape == (26, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert len(np.unique(np.round(d, 9), axis=0)) == 26


# ------------------------------------------------------------------ search
def test_limb_raise_recovered_from_the_zero_pose(body):
    """Clean, exactly representable frame (1500 surface samples of the body, one limb raised by
    1.2 rad, turned and moved): the search plus the alignment recover it from the zero pose."""
    cfg = ClothingConfig()
    R, t = _pose(body, "upperarm01.r", [1.2, 0.0, 0.0])
    v = _verts(body, R, t)
    pts = _surface_samples(body, v)
    z = torch.zeros(body.num_shape, dtype=D)
    zz, R1, t1, score = _searched(body, cfg, z, ScanFrames([pts], [np.zeros(len(pts))]), UP)
    rms = np.sqrt(((_verts(body, R1, t1, zz) - v) ** 2).sum(1).mean())
    assert rms < 0.008
    assert score <= PoseSearch(body, pts, UP, cfg.align).score_pose(z, R, t) * 1.05


@pytest.mark.slow
@pytest.mark.parametrize("joint,aa", [("upperarm01.l", [0.0, 0.0, 1.2]), ("upperleg01.l", [1.3, 0.0, 0.0]),
                                      ("upperarm01.l", [0.0, 1.4, 0.0]), ("upperleg01.r", [0.0, 0.0, 1.0])])
def test_limb_raises_recovered_slow(body, joint, aa):
    cfg = ClothingConfig()
    R, t = _pose(body, joint, aa)
    v = _verts(body, R, t)
    pts = _surface_samples(body, v)
    zz, R1, t1, _ = _searched(body, cfg, torch.zeros(body.num_shape, dtype=D),
                              ScanFrames([pts], [np.zeros(len(pts))]), UP)
    assert np.sqrt(((_verts(body, R1, t1, zz) - v) ** 2).sum(1).mean()) < 0.008


def test_search_is_invariant_to_a_rigid_motion_of_the_scan(body):
    """A rotation about the up axis and a translation of the scan move the searched body with it."""
    cfg = dataclasses.replace(AlignConfig(), init_yaws=4, init_beams=1, init_steps=(0.35,),
                              init_joints=("upperleg01",), init_screen=("upperleg01",))
    R, t = _pose(body, "upperleg01.l", [1.0, 0.0, 0.3])
    pts = _surface_samples(body, _verts(body, R, t))
    Q = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 2.1], dtype=D)).numpy()
    c = np.array([1.5, -0.4, 0.25])
    z = torch.zeros(body.num_shape, dtype=D)
    a = PoseSearch(body, pts, UP, cfg).search(z)[0]
    b = PoseSearch(body, pts @ Q.T + c, UP, cfg).search(z)[0]
    assert b.score == pytest.approx(a.score, rel=1e-6)
    np.testing.assert_allclose(_verts(body, b.R, b.transl), _verts(body, a.R, a.transl) @ Q.T + c, atol=1e-6)


def test_bad_input_raises(body):
    pts = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ValueError, match="points"):
        CoverageScore(pts[:, :2])
    with pytest.raises(ValueError, match="points"):
        CoverageScore(pts[:5])
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="points"):
        CoverageScore(bad)
    with pytest.raises(ValueError, match="tau"):
        CoverageScore(pts, tau=0.0)
    with pytest.raises(ValueError, match="reverse"):
        CoverageScore(pts, reverse=-1.0)
    with pytest.raises(ValueError, match="num_points"):
        CoverageScore(pts, num_points=2.5)
    with pytest.raises(ValueError, match="verts"):
        CoverageScore(pts)(np.zeros((2, 0, 3)))
    with pytest.raises(ValueError, match="up"):
        PoseSearch(body, pts, 3, AlignConfig())
    with pytest.raises(ValueError, match="R/transl"):
        PoseSearch(body, pts, UP, AlignConfig()).search(torch.zeros(body.num_shape, dtype=D), torch.eye(3, dtype=D))
    with pytest.raises(ValueError, match="initialise"):
        AlignConfig(initialise="magic")
    with pytest.raises(ValueError, match="init_angles"):
        AlignConfig(init_angles=(0.5, -1.0))
    with pytest.raises(ValueError, match="init_tau"):
        AlignConfig(init_tau=0.0)
    with pytest.raises(ValueError, match="init_beams"):
        AlignConfig(init_beams=0)


"""Tall and short subjects: the alignment's height search, the guarded all-cloth start, the height check."""
import dataclasses
import logging

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.rotations import axis_angle_to_matrix
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, SkinnedBody
from shellfit.fitting.clothing.align import _searched, height_shape, rest_height
from shellfit.fitting.clothing.config import AlignConfig
from shellfit.fitting.clothing.pipeline import limit_shrink
from shellfit.fitting.clothing.state import SequenceState
from shellfit.fitting.clothing.terms import ScanFrames
from shellfit.fitting.scans import height_check, scan_extent

from .test_fitting_clothing_initialise import _surface_samples as _samples

D = torch.float64
UP = 2


@pytest.fixture(scope="module")
def body():
    return SkinnedBody(BodyModel.default(dtype=D), frozen=tuple(ClothingConfig().terms.frozen))


def _zero(body):
    return torch.zeros(body.num_shape, dtype=D)


def _posed(body, z, yaw=0.6, transl=(0.2, -0.1, 0.05)):
    R = torch.eye(3, dtype=D).repeat(body.model.num_joints, 1, 1)
    R[0] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, yaw], dtype=D))
    t = torch.tensor(transl, dtype=D)
    rv, rj = body.rest(z)
    return R, t, body.pose_frames(rj, R[None], t[None]).apply(rv)[0].detach().numpy()


# ------------------------------------------------------------------ height_shape
@pytest.mark.parametrize("target", [1.15, 1.62, 2.05])
def test_height_shape_reaches_the_target(body, target):
    z = height_shape(body, _zero(body), target, UP)
    assert rest_height(body, z, UP) == pytest.approx(target, abs=1e-4)


def test_height_shape_moves_along_the_finite_difference_gradient(body):
    z0 = torch.tensor([0.3, -0.2, 0.1, 0.4, 0.2, -0.1], dtype=D)[: body.num_shape]
    h0 = rest_height(body, z0, UP)
    eps = 1e-6
    g = torch.tensor([(rest_height(body, z0 + eps * e, UP) - rest_height(body, z0 - eps * e, UP)) / (2 * eps)
                      for e in torch.eye(body.num_shape, dtype=D)], dtype=D)
    step = height_shape(body, z0, h0 + 0.2, UP) - z0
    cos = float(step @ g / (step.norm() * g.norm()))
    assert cos > 0.9999
    assert float(step @ g) > 0                          # taller: along +gradient
    assert float((height_shape(body, z0, h0 - 0.2, UP) - z0) @ g) < 0


def test_height_shape_out_of_reach_gives_the_end_and_bad_input_raises(body):
    z = height_shape(body, _zero(body), 5.0, UP, span=3.0)
    assert float((z - _zero(body)).norm()) == pytest.approx(3.0)
    assert rest_height(body, z, UP) < 5.0
    with pytest.raises(ValueError, match="height"):
        height_shape(body, _zero(body), 0.0, UP)
    with pytest.raises(ValueError, match="up"):
        height_shape(body, _zero(body), 1.7, 3)
    with pytest.raises(ValueError, match="init_heights"):
        AlignConfig(init_heights=(0.1,))
    with pytest.raises(ValueError, match="inside_shrink"):
        AlignConfig(inside_shrink=0.0)


# ------------------------------------------------------------------ height search in the alignment
def _search_case(body, height, heights):
    """A clean frame of a subject of rest ``height`` (turned and moved), aligned from the template shape."""
    zt = height_shape(body, _zero(body), height, UP)
    R, t, v = _posed(body, zt)
    pts = _samples(body, v)
    align = dataclasses.replace(AlignConfig(), init_heights=heights, init_yaws=4, init_beams=1,
                                init_joints=("upperarm01", "upperleg01"), init_screen=("upperleg01",))
    cfg = dataclasses.replace(ClothingConfig(), align=align)
    z1, R1, t1, _ = _searched(body, cfg, _zero(body), ScanFrames([pts], [np.zeros(len(pts))]), UP, heights=True)
    rv, rj = body.rest(z1)
    v1 = body.pose_frames(rj, R1[None], t1[None]).apply(rv)[0].detach().numpy()
    return rest_height(body, z1, UP), float(np.sqrt(((v1 - v) ** 2).sum(1).mean()))


def test_height_search_recovers_a_tall_subject(body):
    h, rms = _search_case(body, 2.05, (1.0,))
    assert abs(h - 2.05) < 0.03 and rms < 0.02


@pytest.mark.slow
@pytest.mark.parametrize("height", [1.15, 2.2])
def test_height_search_recovers_tall_and_short_subjects_but_the_template_start_does_not(body, height):
    h, rms = _search_case(body, height, (1.0,))
    assert abs(h - height) < 0.03 and rms < 0.02
    h0, rms0 = _search_case(body, height, ())             # the former default: stuck near the template's height
    assert abs(h0 - height) > 0.1 and rms0 > 0.05


# ------------------------------------------------------------------ guarded all-cloth start
def test_limit_shrink_cuts_the_step_at_the_bound(body):
    z0 = height_shape(body, _zero(body), 1.9, UP)
    small = height_shape(body, _zero(body), 1.2, UP)
    z = limit_shrink(body, z0, small, UP, 0.05)
    assert rest_height(body, z, UP) == pytest.approx(0.95 * rest_height(body, z0, UP), abs=1e-4)
    a = float((z - z0) @ (small - z0) / (small - z0).norm() ** 2)
    np.testing.assert_allclose(z.numpy(), (z0 + a * (small - z0)).numpy(), atol=1e-12)   # on the segment
    assert 0 < a < 1
    tall = height_shape(body, _zero(body), 2.1, UP)
    assert torch.equal(limit_shrink(body, z0, tall, UP, 0.05), tall)     # growing is not limited
    assert torch.equal(limit_shrink(body, z0, small, UP, 1.0), small)    # shrink >= 1: no guard
    with pytest.raises(ValueError, match="shrink"):
        limit_shrink(body, z0, small, UP, 0.0)


def test_all_cloth_start_does_not_shrink_with_a_misposed_frame(body, caplog):
    """Two frames of a tall subject under a 2 cm loose layer, the second frame's body misposed (turned
    by 0.5 rad): the all-cloth start may not lower the rest height by more than inside_shrink."""
    model = body.model
    suc = ShapeUnderClothing(model)
    zt = height_shape(body, _zero(body), 2.0, UP)
    pts, Rs, ts = [], [], []
    for f, yaw in enumerate((0.0, 0.5)):
        R, t, v = _posed(body, zt, yaw=0.0)
        from shellfit.mesh.geometry import vertex_normals
        n = vertex_normals(torch.as_tensor(v), torch.as_tensor(body.faces_np)).numpy()
        pts.append(_samples(body, v + 0.02 * n, n=800, seed=f))
        Rm, tm, _ = _posed(body, zt, yaw=yaw)
        Rs.append(Rm)
        ts.append(tm)
    st = SequenceState(pts, [np.zeros(len(p)) for p in pts], zt.clone(), torch.stack(Rs), torch.stack(ts),
                       torch.zeros(body.num_vertices, 3, dtype=D))
    with caplog.at_level(logging.WARNING):
        z = suc._inside_shape(st)
    assert rest_height(body, z, UP) >= 0.95 * rest_height(body, zt, UP) - 1e-4
    # the former start (32 random shapes, no guard) collapses the same case to a child-sized body
    old = ShapeUnderClothing(model, ClothingConfig().replace_flat(inside_starts=32, inside_shrink=1.0))
    st.shape = zt.clone()
    assert rest_height(body, old._inside_shape(st), UP) < 0.8 * rest_height(body, zt, UP)


# ------------------------------------------------------------------ height check
def test_scan_extent_closed_form_and_quantile():
    x = np.zeros((1001, 3))
    x[:, 2] = np.linspace(0.0, 2.0, 1001)
    assert scan_extent(x, 2, quantile=0.0) == pytest.approx(2.0)
    assert scan_extent(x, 2, quantile=0.1) == pytest.approx(1.6)
    x[0, 2] = -10.0                                        # one stray point
    assert scan_extent(x, 2) == pytest.approx(2.0, abs=0.01)
    with pytest.raises(ValueError, match="up"):
        scan_extent(x, 5)
    with pytest.raises(ValueError, match="quantile"):
        scan_extent(x, 2, quantile=0.5)


def test_height_check_flags_a_mismatch(body, caplog):
    _, _, v = _posed(body, height_shape(body, _zero(body), 2.0, UP))
    scans = [_samples(body, v, n=3000, seed=s) for s in (0, 1)]
    rest = body.rest(height_shape(body, _zero(body), 2.0, UP))[0].detach().numpy()
    good = height_check(rest, scans, UP)
    assert good.ok and good.ratio == pytest.approx(good.rest_height / good.scan_extent)
    assert abs(good.ratio - 1) < 0.02
    short = body.rest(_zero(body))[0].detach().numpy()    # the 1.62 m template in a 2 m subject's scans
    with caplog.at_level(logging.WARNING):
        bad = height_check(short, scans, UP)
    assert not bad.ok and bad.ratio < 0.85 and "height check" in caplog.text
    assert bad.as_dict()["bounds"] == [0.93, 1.15]
    # invariant to a translation of scans and body together
    c = np.array([0.5, -2.0, 3.0])
    assert height_check(short + c, [s + c for s in scans], UP).ratio == pytest.approx(bad.ratio, rel=1e-9)
    with pytest.raises(ValueError, match="scans"):
        height_check(rest, [], UP)
    with pytest.raises(ValueError, match="bounds"):
        height_check(rest, scans, UP, bounds=(1.2, 1.0))

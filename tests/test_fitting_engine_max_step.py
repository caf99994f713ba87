"""The engine's per-frame trust radius ``Block.max_step`` on additive and on retracted (rotation) blocks."""
import pytest
import torch

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, solve_least_squares

DT = torch.float64


def _retract(v, d):
    return matrix_to_axis_angle(axis_angle_to_matrix(v) @ axis_angle_to_matrix(d))


def _rotation_problem(max_step=None):
    """Per-frame rotations (T, 2, 3) fitted to targets 2 rad away: residual ``R - R_target`` (9 entries)."""
    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(3, 2, 3, generator=g, dtype=DT), dim=-1)
    target = axis_angle_to_matrix(2.0 * axis)                                     # (T, 2, 3, 3)

    def fn(p, d):
        return (axis_angle_to_matrix(p["rot"]) - d["target"]).reshape(p["rot"].shape[0], -1, 1)
    block = Block(torch.zeros(3, 2, 3, dtype=DT), per_frame=True, retract=_retract, max_step=max_step)
    return Problem({"rot": block}, {"fit": Residual(fn, "frame", data={"target": target})}), target


def _geodesic(R1, R2):
    return matrix_to_axis_angle(R1.transpose(-1, -2) @ R2).norm(dim=-1)


def test_retracted_block_steps_are_capped_and_reach_the_same_minimum():
    steps = []
    prob, target = _rotation_problem(max_step=0.3)
    last = [prob.values()["rot"]]

    def cb(it, cost, values):
        steps.append(float(_geodesic(axis_angle_to_matrix(last[0]), axis_angle_to_matrix(values["rot"])).max()))
        last[0] = values["rot"]
    res = solve_least_squares(prob, config=LMConfig(iterations=60), callback=cb)
    assert max(steps) <= 0.3 + 1e-9                        # every accepted step within the radius (per joint)
    assert len([s for s in steps if s > 0.29]) >= 5        # the radius was active: 2 rad took several steps
    ref_prob, _ = _rotation_problem(max_step=None)
    ref = solve_least_squares(ref_prob, config=LMConfig(iterations=60))
    R, Rref = axis_angle_to_matrix(res.values["rot"]), axis_angle_to_matrix(ref.values["rot"])
    assert float(_geodesic(R, target).max()) < 1e-6
    assert float(_geodesic(R, Rref).max()) < 1e-6


def test_flat_delta_of_a_retracted_block_is_the_scaled_step():
    """The gain ratio's model uses the step taken: the scaled tangent step of a retracted block."""
    prob, _ = _rotation_problem(max_step=0.3)
    vals = prob.values()
    dx = torch.zeros(3, 6, dtype=DT)
    dx[0, :3] = torch.tensor([1.0, 0.0, 0.0], dtype=DT)        # frame 0: 1 rad on joint 0 -> scaled to 0.3
    dx[1, 3:] = torch.tensor([0.0, 0.1, 0.0], dtype=DT)        # frame 1: within the radius -> unchanged
    new = prob.step(vals, ["rot"], dx, None)
    xf, _ = prob.flat_delta(vals, new, ["rot"], dx, None)
    expect = dx.clone()
    expect[0] *= 0.3
    torch.testing.assert_close(xf, expect)
    torch.testing.assert_close(new["rot"][0, 0], torch.tensor([0.3, 0.0, 0.0], dtype=DT))
    torch.testing.assert_close(new["rot"][1, 1], torch.tensor([0.0, 0.1, 0.0], dtype=DT))


def test_additive_block_max_step_unchanged():
    """An additive per-frame block: steps capped, same minimum as without the cap."""
    tgt = torch.tensor([[3.0, -4.0], [0.5, 0.0]], dtype=DT)[:, None, :]           # (T, 1, 2)

    def prob(ms):
        return Problem({"x": Block(torch.zeros(2, 1, 2, dtype=DT), per_frame=True, max_step=ms)},
                       {"r": Residual(lambda p, d: (p["x"] - d["t"]).reshape(p["x"].shape[0], -1, 1), "frame",
                                      data={"t": tgt})})
    moves = []
    p = prob(1.0)
    last = [p.values()["x"]]

    def cb(it, cost, values):
        moves.append(float((values["x"] - last[0]).norm(dim=-1).max()))
        last[0] = values["x"]
    res = solve_least_squares(p, config=LMConfig(iterations=30), callback=cb)
    assert max(moves) <= 1.0 + 1e-12 and moves[0] > 0.99
    torch.testing.assert_close(res.values["x"], tgt, rtol=0, atol=1e-8)


def test_max_step_validation():
    with pytest.raises(ValueError, match="max_step"):
        Block(torch.zeros(3, dtype=DT), max_step=0.3)                              # shared block
    with pytest.raises(ValueError, match="max_step"):
        Block(torch.zeros(2, 3, dtype=DT), per_frame=True, retract=_retract, max_step=0.0)
    with pytest.raises(ValueError, match="max_step"):
        Block(torch.zeros(2, dtype=DT), per_frame=True, max_step=0.3)             # no row dimension

"""Markers skinned rigidly with the root (MarkerBody ``rigid_root``, MocapConfig.rigid_root)."""
import pytest
import torch

from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap import pose_problem
from shellfit.body.rotations import axis_angle_to_matrix

from .test_fitting_mocap import markers, model  # noqa: F401 (the body and marker fixtures of the mocap tests)

D = torch.float64
PELVIS = ("spine05", "spine04")


def _case(model, markers, seed=0, frames=3):
    g = torch.Generator().manual_seed(seed)
    betas = 0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D)
    body = MarkerBody(model, markers, rigid_root=PELVIS)
    plain = MarkerBody(model, markers)
    rv, rj = body.rest(betas)
    mb = body.rest_markers(rv, markers.offsets.to(D))
    rot = 0.5 * torch.randn(frames, body.num_joints, 3, generator=g, dtype=D)
    tr = torch.randn(frames, 3, generator=g, dtype=D)
    return body, plain, rj, mb, rot, tr, g


def test_rigid_markers_are_the_pelvis_markers_and_move_with_the_root_only(model, markers):
    """Closed form: a rigid marker is ``R_0 (p - j_0) + j_0 + t`` of its rest point ``p`` (surface point plus
    offset), whatever the other joints do; the other markers are skinned exactly as without the binding."""
    body, plain, rj, mb, rot, tr, g = _case(model, markers)
    names = list(markers.names)
    assert sorted(names[i] for i in torch.nonzero(body.rigid).flatten().tolist()) == ["LBWT", "LFWT", "RBWT", "RFWT"]
    assert not bool(plain.rigid.any())
    # a rigid marker's corner c weighs its barycentric coordinate b_c, all on the root (an exact rigid motion);
    # the model's corner weights sum to b_c up to its float32 weights
    r = body.rigid
    assert torch.equal(body.marker_weights[r, 1:], torch.zeros_like(body.marker_weights[r, 1:]))
    assert torch.equal(body.corner_weights[r, :, 0], body.bary[r])
    torch.testing.assert_close(plain.corner_weights.sum(-1), body.bary, rtol=0, atol=1e-6)
    torch.testing.assert_close(body.corner_weights[~r], plain.corner_weights[~r], rtol=0, atol=0)
    torch.testing.assert_close(body.skin_weights, plain.marker_weights, rtol=0, atol=0)
    got = body.skin(mb, rj, rot, tr)
    rest = (mb[:, :3] * body.bary[:, :, None]).sum(1) + mb[:, 3]                    # (M, 3) rest points
    R0 = axis_angle_to_matrix(rot[:, 0])                                            # (T, 3, 3)
    want = torch.einsum("txy,my->tmx", R0, rest - rj[0]) + rj[0] + tr[:, None]
    torch.testing.assert_close(got[:, r], want[:, r], rtol=0, atol=1e-12)
    torch.testing.assert_close(got[:, ~r], plain.skin(mb, rj, rot, tr)[:, ~r], rtol=0, atol=1e-12)
    # at rest the binding changes nothing (up to the model's float32 weights: 1e-7 of the rest positions)
    zero = torch.zeros_like(rot)
    torch.testing.assert_close(body.skin(mb, rj, zero, tr), plain.skin(mb, rj, zero, tr), rtol=0, atol=1e-6)


def test_rigid_markers_are_invariant_to_the_other_joints_and_keep_their_distances(model, markers):
    body, plain, rj, mb, rot, tr, g = _case(model, markers, seed=1)
    r = body.rigid
    other = rot.clone()
    other[:, 1:] = 0.7 * torch.randn(other[:, 1:].shape, generator=g, dtype=D)      # every non-root joint changed
    a, b = body.skin(mb, rj, rot, tr)[:, r], body.skin(mb, rj, other, tr)[:, r]
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    # a rigid body: the pairwise distances of the rigid markers are those at rest, in every pose
    rest = body.skin(mb, rj, torch.zeros_like(rot), torch.zeros_like(tr))[:1, r]
    torch.testing.assert_close(torch.cdist(a, a), torch.cdist(rest, rest).expand(a.shape[0], -1, -1),
                               rtol=0, atol=1e-12)
    # without the binding they are not (the lumbar bones bend Anny's pelvis skin)
    c = plain.skin(mb, rj, other, tr)[:, r]
    assert float((torch.cdist(c, c) - torch.cdist(rest, rest)).abs().max()) > 1e-3


def test_rigid_binding_jacobian_equals_autograd_and_finite_differences(model, markers):
    body, plain, rj, mb, rot, tr, g = _case(model, markers, seed=2, frames=2)
    rot[0, 3] = 0.0                                                                  # the small-angle branch of J_l
    mask = torch.ones(2, len(markers), dtype=D)
    mask[1, int(torch.nonzero(body.rigid).flatten()[0])] = 0.0                             # a missing rigid marker
    m, dr, dt = body.skin_jacobian(mb, rj, rot, tr, mask=mask)
    J = torch.autograd.functional.jacobian(lambda q, t: body.skin(mb, rj, q, t), (rot, tr))
    torch.testing.assert_close(m, body.skin(mb, rj, rot, tr))
    torch.testing.assert_close(dr, torch.stack([J[0][i, :, :, i] for i in range(2)]) * mask[..., None, None, None])
    torch.testing.assert_close(dt, torch.stack([J[1][i, :, :, i] for i in range(2)]) * mask[..., None, None])
    # central differences along a random direction
    d = torch.randn(rot.shape, generator=g, dtype=D)
    h = 1e-6
    fd = (body.skin(mb, rj, rot + h * d, tr) - body.skin(mb, rj, rot - h * d, tr)) / (2 * h)
    lin = torch.einsum("tmxjy,tjy->tmx", body.skin_jacobian(mb, rj, rot, tr)[1], d)
    torch.testing.assert_close(lin, fd, rtol=0, atol=1e-7)
    # the pose problem's analytic linearisation with the rigid body equals autograd
    obs = body.skin(mb, rj, rot + 0.05, tr + 0.01)
    prob = pose_problem(body, mb, rj, obs, rot, tr, scale=4e4, sigma=0.05, pose_prior=0.3)
    a = prob.linearize(prob.values())
    for res in prob.residuals.values():
        res.jacobian = None
    b = prob.linearize(prob.values())
    for k in ("Hff", "gf"):
        torch.testing.assert_close(getattr(a, k), getattr(b, k), rtol=1e-9, atol=1e-9)


def test_rigid_root_keeps_the_folds_defaults_on_and_validates(model, markers):
    body, plain = MarkerBody(model, markers, rigid_root=PELVIS), MarkerBody(model, markers)
    assert body.segments().tolist() == plain.segments().tolist()                    # the folds do not change
    assert MocapConfig().rigid_root == PELVIS
    fitter = MocapFitter(model, markers)
    assert bool(fitter._body(list(markers.names)).rigid.any())
    off = MocapFitter(model, markers, MocapConfig(rigid_root=()))
    assert not bool(off._body(list(markers.names)).rigid.any())
    assert fitter.holdout_folds(markers.names, folds=8) == off.holdout_folds(markers.names, folds=8)
    # keywords that match no marker's bone: the model's weights
    none = MarkerBody(model, markers, rigid_root=("no-such-joint",))
    torch.testing.assert_close(none.marker_weights, plain.marker_weights, rtol=0, atol=0)
    for bad in ("spine04", (3,)):
        with pytest.raises(ValueError, match="rigid_root"):
            MarkerBody(model, markers, rigid_root=bad)

"""Markers skinned rigidly with one bone (MarkerBody ``rigid``, MocapConfig.rigid): the pelvis and thorax."""
import pytest
import torch

from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap import pose_problem
from shellfit.body.rotations import axis_angle_to_matrix

from .test_fitting_mocap import markers, model  # noqa: F401 (the body and marker fixtures of the mocap tests)

D = torch.float64
RIGID = ((("spine05", "spine04"), "root"), (("spine02", "spine01"), "spine01"))
PELVIS = ["LBWT", "LFWT", "RBWT", "RFWT"]
THORAX = ["C7", "CLAV", "RBAC", "RBAC-1", "STRN", "T10"]   # the default CMU set has a second RBAC


def _case(model, markers, seed=0, frames=3):
    g = torch.Generator().manual_seed(seed)
    betas = 0.1 * torch.randn(1, model.num_betas, generator=g, dtype=D)
    body = MarkerBody(model, markers, rigid=RIGID)
    plain = MarkerBody(model, markers)
    rv, rj = body.rest(betas)
    mb = body.rest_markers(rv, markers.offsets.to(D))
    rot = 0.5 * torch.randn(frames, body.num_joints, 3, generator=g, dtype=D)
    tr = torch.randn(frames, 3, generator=g, dtype=D)
    return body, plain, rj, mb, rot, tr, g


def test_rigid_markers_are_the_pelvis_and_thorax_markers_and_move_with_their_bone_only(model, markers):
    """Closed form: a marker bound to bone ``d`` is ``W_d (p - j_d) + x_d`` of its rest point ``p`` (surface point plus
    offset), ``W_d``, ``x_d`` the bone's world rotation and joint; the other markers are skinned as without binding."""
    body, plain, rj, mb, rot, tr, g = _case(model, markers)
    names = list(markers.names)
    jn = [model.joint_names[int(j)] for j in body.kept]
    bound = {names[i]: jn[int(body.rigid_bone[i])] for i in range(len(names)) if int(body.rigid_bone[i]) >= 0}
    assert bound == {**{n: "root" for n in PELVIS}, **{n: "spine01" for n in THORAX}}
    assert bool((plain.rigid_bone < 0).all())
    # a rigid marker's corner c weighs its barycentric coordinate b_c, all on its bone (an exact rigid motion);
    # the model's corner weights sum to b_c up to its float32 weights
    r = body.rigid_bone >= 0
    ri = torch.nonzero(r).flatten()
    assert torch.equal(body.corner_weights[ri, :, body.rigid_bone[ri]], body.bary[ri])
    assert torch.equal((body.marker_weights[r] > 0).sum(1), torch.ones(int(r.sum()), dtype=torch.long))
    torch.testing.assert_close(plain.corner_weights.sum(-1), body.bary, rtol=0, atol=1e-6)
    torch.testing.assert_close(body.corner_weights[~r], plain.corner_weights[~r], rtol=0, atol=0)
    torch.testing.assert_close(body.skin_weights, plain.marker_weights, rtol=0, atol=0)
    got = body.skin(mb, rj, rot, tr)
    _, wr, wp = body.transforms(rj, rot, tr)                                         # world rotations / joints
    rest = (mb[:, :3] * body.bary[:, :, None]).sum(1) + mb[:, 3]                    # (M, 3) rest points
    d = body.rigid_bone[ri]
    want = torch.einsum("tmxy,my->tmx", wr[:, d], rest[ri] - rj[d]) + wp[:, d]
    torch.testing.assert_close(got[:, ri], want, rtol=0, atol=1e-12)
    torch.testing.assert_close(got[:, ~r], plain.skin(mb, rj, rot, tr)[:, ~r], rtol=0, atol=1e-12)
    # at rest the binding changes nothing (up to the model's float32 weights: 1e-7 of the rest positions)
    zero = torch.zeros_like(rot)
    torch.testing.assert_close(body.skin(mb, rj, zero, tr), plain.skin(mb, rj, zero, tr), rtol=0, atol=1e-6)


def test_rigid_markers_are_invariant_to_the_other_joints_and_keep_their_distances(model, markers):
    body, plain, rj, mb, rot, tr, g = _case(model, markers, seed=1)
    names = list(markers.names)
    jn = [model.joint_names[int(j)] for j in body.kept]
    for group, bone in ((PELVIS, "root"), (THORAX, "spine01")):
        r = torch.tensor([names.index(n) for n in group])
        b = jn.index(bone)
        chain = set()
        while b >= 0:                                                                # the bone and its ancestors
            chain.add(b)
            b = int(body.tree.parents[b])
        other = rot.clone()
        free = [j for j in range(body.num_joints) if j not in chain]
        other[:, free] = 0.7 * torch.randn(other[:, free].shape, generator=g, dtype=D)   # every other joint changed
        a = body.skin(mb, rj, rot, tr)[:, r]
        torch.testing.assert_close(a, body.skin(mb, rj, other, tr)[:, r], rtol=0, atol=1e-12)
        # a rigid body: the pairwise distances of the group are those at rest, in every pose
        rest = body.skin(mb, rj, torch.zeros_like(rot), torch.zeros_like(tr))[:1, r]
        torch.testing.assert_close(torch.cdist(a, a), torch.cdist(rest, rest).expand(a.shape[0], -1, -1),
                                   rtol=0, atol=1e-12)
        # without the binding they are not (Anny's pelvis skin bends with the lumbar bones, the thorax's with
        # the arms and neck)
        c = plain.skin(mb, rj, rot, tr)[:, r]
        assert float((torch.cdist(c, c) - torch.cdist(rest, rest)).abs().max()) > 1e-3


def test_rigid_binding_jacobian_equals_autograd_and_finite_differences(model, markers):
    body, plain, rj, mb, rot, tr, g = _case(model, markers, seed=2, frames=2)
    rot[0, 3] = 0.0                                                                  # the small-angle branch of J_l
    mask = torch.ones(2, len(markers), dtype=D)
    mask[1, int(torch.nonzero(body.rigid_bone >= 0).flatten()[0])] = 0.0                  # a missing rigid marker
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


def test_rigid_binding_keeps_the_folds_defaults_on_and_validates(model, markers):
    body, plain = MarkerBody(model, markers, rigid=RIGID), MarkerBody(model, markers)
    assert body.segments().tolist() == plain.segments().tolist()                    # the folds do not change
    assert MocapConfig().rigid == RIGID
    fitter = MocapFitter(model, markers)
    assert int((fitter._body(list(markers.names)).rigid_bone >= 0).sum()) == len(PELVIS) + len(THORAX)
    off = MocapFitter(model, markers, MocapConfig(rigid=()))
    assert bool((off._body(list(markers.names)).rigid_bone < 0).all())
    assert fitter.holdout_folds(markers.names, folds=8) == off.holdout_folds(markers.names, folds=8)
    # the first matching binding wins; keywords that match no bone, or a bone the tree lacks, bind nothing
    first = MarkerBody(model, markers, rigid=((("spine0",), "root"), (("spine01",), "spine01")))
    assert bool((first.rigid_bone[first.rigid_bone >= 0] == 0).all()) and int((first.rigid_bone == 0).sum()) == len(PELVIS) + len(THORAX)
    for none in (((("no-such-joint",), "root"),), ((("spine04",), "no-such-bone"),)):
        torch.testing.assert_close(MarkerBody(model, markers, rigid=none).marker_weights, plain.marker_weights,
                                   rtol=0, atol=0)
    for bad in ("spine04", (("spine04", "root"),), ((("spine04",), 3),), (((1,), "root"),)):
        with pytest.raises(ValueError, match="rigid"):
            MarkerBody(model, markers, rigid=bad)

"""Stage II pose priors of the mocap fit: the learned Gaussian pose prior and the two-axis hinge."""
import numpy as np
import pytest
import torch

from shellfit.fitting import MarkerBody
from shellfit.fitting.mocap import GaussianPosePrior, learn_pose_prior, pose_problem

from .test_fitting_mocap import markers, model  # noqa: F401 (the body and marker fixtures of the mocap tests)

D = torch.float64


def _box_poses(J, stds):
    """Poses whose ``3 J`` axis-angle components take every sign pattern of ``+-std``: mean 0, covariance
    ``diag(std^2) N / (N - 1)`` exactly (``N = 2^(3 J)``)."""
    n = 3 * J
    bits = (torch.arange(2 ** n)[:, None] >> torch.arange(n)[None]) & 1         # (N, n)
    return ((2.0 * bits - 1.0).to(D) * stds).reshape(-1, J, 3)


def test_learned_prior_closed_form_marginal_and_zero_at_its_mean(tmp_path):
    J, names = 4, ("a", "b", "c", "d")
    stds = torch.linspace(0.1, 0.6, 3 * J, dtype=D)
    prior = learn_pose_prior(_box_poses(J, stds), names)
    N = 2 ** (3 * J)
    np.testing.assert_allclose(prior.mean, 0.0, atol=1e-15)
    # np.cov normalises by N - 1
    np.testing.assert_allclose(prior.cov, np.diag(stds.numpy() ** 2) * N / (N - 1), atol=1e-14)
    g = torch.Generator().manual_seed(0)
    th = 0.4 * torch.randn(5, 2, 3, generator=g, dtype=D)
    var = (stds.reshape(J, 3)[[3, 1]] ** 2 * N / (N - 1) + 0.1 ** 2)        # the marginal of joints d, b
    want = (th ** 2 / var).sum((-1, -2))
    torch.testing.assert_close(prior.energy(th, ("d", "b"), min_std=0.1), want)
    assert float(prior.energy(torch.zeros(1, J, 3, dtype=D), names)[0]) == pytest.approx(0.0, abs=1e-20)
    shifted = learn_pose_prior(_box_poses(J, stds) + 0.3, names)       # zero at the mean, positive elsewhere
    assert float(shifted.energy(torch.full((1, J, 3), 0.3, dtype=D), names)[0]) == pytest.approx(0.0, abs=1e-18)
    assert float(shifted.energy(torch.zeros(1, J, 3, dtype=D), names)[0]) > 1.0
    mean, W = prior.restrict(names, 0.1)
    cov = torch.as_tensor(prior.cov) + 0.01 * torch.eye(3 * J, dtype=D)
    torch.testing.assert_close(W.T @ W, torch.linalg.inv(cov))
    prior.save(tmp_path / "p.npz")
    back = GaussianPosePrior.load(tmp_path / "p.npz")
    assert back.joint_names == names and back.frames == N
    np.testing.assert_array_equal(back.cov, prior.cov)
    with pytest.raises(ValueError, match="joint_names"):
        prior.restrict(("a", "x"))
    with pytest.raises(ValueError, match="min_std"):
        prior.restrict(names, 0.0)
    with pytest.raises(ValueError, match="poses"):
        learn_pose_prior(torch.zeros(5, 3, 3, dtype=D), names)
    with pytest.raises(FileNotFoundError, match="path"):
        GaussianPosePrior.load(tmp_path / "missing.npz")


def _case(model, markers, T=3, seed=4):
    body = MarkerBody(model, markers.subset(markers.names[:12]))
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, torch.full((12,), 0.0095, dtype=D))
    g = torch.Generator().manual_seed(seed)
    Jr = body.num_joints
    rot = 0.3 * torch.randn(T, Jr, 3, generator=g, dtype=D)
    tr = 0.1 * torch.randn(T, 3, generator=g, dtype=D)
    obs = body.skin(mb, rj, rot + 0.05, tr + 0.01)
    # a correlated prior over the non-root joints
    A = torch.randn(3 * (Jr - 1), 3 * (Jr - 1), generator=g, dtype=D)
    poses = (0.2 * torch.randn(200, 3 * (Jr - 1), generator=g, dtype=D) @ A.T / A.shape[0] ** 0.5).reshape(200, Jr - 1, 3)
    prior = learn_pose_prior(poses + 0.1, [f"j{k}" for k in range(Jr - 1)])
    return body, mb, rj, obs, rot, tr, prior


def test_learned_prior_residual_equals_autograd_and_finite_differences(model, markers):
    body, mb, rj, obs, rot, tr, prior = _case(model, markers)
    Jr = body.num_joints
    learned = prior.restrict([f"j{k}" for k in range(Jr - 1)], 0.05)
    prob = pose_problem(body, mb, rj, obs, rot, tr, scale=4e4, sigma=None, pose_prior=0.0, learned=learned,
                        learned_prior=0.7, consecutive=False)
    a = prob.linearize(prob.values(), per_frame=True)
    want = 0.7 * float(prior.energy(rot[:, 1:], [f"j{k}" for k in range(Jr - 1)], 0.05).sum())
    assert a.terms["learned"] == pytest.approx(want, rel=1e-12)
    for r in prob.residuals.values():
        r.jacobian = None
    b = prob.linearize(prob.values(), per_frame=True)
    torch.testing.assert_close(a.Hff, b.Hff, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(a.gf, b.gf, rtol=1e-9, atol=1e-9)
    # the gradient of the learned term alone against central differences of its value
    only = pose_problem(body, mb, rj, obs, rot, tr, scale=0.0, sigma=None, pose_prior=0.0, learned=learned,
                        learned_prior=0.7, consecutive=False)
    g = only.linearize(only.values(), per_frame=True).gf                   # (T, n): J^T r = grad / 2
    h, (t, j, k) = 1e-6, (1, 3, 2)
    e = []
    for s in (h, -h):
        r2 = rot.clone()
        r2[t, j, k] += s
        e.append(0.7 * float(prior.energy(r2[:, 1:], [f"j{q}" for q in range(Jr - 1)], 0.05).sum()))
    assert 2 * float(g[t, 3 * j + k]) == pytest.approx((e[0] - e[1]) / (2 * h), rel=1e-6)


def test_learned_prior_is_invariant_to_a_global_rotation_and_zero_at_the_rest_configuration(model, markers):
    body, mb, rj, obs, rot, tr, _ = _case(model, markers)
    Jr = body.num_joints
    names = [f"j{k}" for k in range(Jr - 1)]
    g = torch.Generator().manual_seed(1)
    sym = torch.randn(50, Jr - 1, 3, generator=g, dtype=D)
    prior = learn_pose_prior(torch.cat([sym, -sym]), names)               # symmetric frames: mean 0
    learned = prior.restrict(names, 0.05)

    def term(r, t):
        p = pose_problem(body, mb, rj, obs, r, t, scale=4e4, sigma=None, pose_prior=0.0, learned=learned,
                         learned_prior=1.0, consecutive=False)
        return p.cost(p.values())[1]["learned"]

    turned = rot.clone()
    turned[:, 0] = torch.tensor([0.3, -1.2, 2.0], dtype=D)                # another global rotation and translation
    assert term(turned, tr + 1.0) == pytest.approx(term(rot, tr), rel=1e-14)
    rest = torch.zeros_like(rot)
    rest[:, 0] = rot[:, 0]
    assert term(rest, tr) == pytest.approx(0.0, abs=1e-20)
    assert term(rot, tr) > 0.0
    with pytest.raises(ValueError, match="learned"):
        pose_problem(body, mb, rj, obs, rot, tr, scale=1.0, sigma=None, pose_prior=0.0, learned_prior=1.0,
                     learned=(learned[0][:3], learned[1][:3, :3]))


def test_hinge_with_a_twist_axis_penalises_only_the_third_direction(model, markers):
    """A hinge joint allowed to twist too: flexion and twist are free, the rotation about the third axis costs
    ``w |theta . c|^2`` (closed form); the supplied model equals autograd; zero at rest."""
    body = MarkerBody(model, markers)
    j1, a1, t1 = body.hinge_axes()
    assert torch.count_nonzero(t1) == 0                                   # no twist axis unless asked
    j, a, t = body.hinge_axes(("lowerarm01",))
    names = [model.joint_names[int(body.kept[int(i)])] for i in j]
    for n, ai, ti in zip(names, a, t):
        if "lowerarm01" in n:
            assert float(ti.norm()) == pytest.approx(1.0) and abs(float(ai @ ti)) < 1e-12
        else:
            assert float(ti.norm()) == 0.0
    bc, mb, rj, obs, rot, tr, _ = _case(model, markers)
    axis = a[:2]
    twist = torch.stack([t[names.index("lowerarm01.L")], torch.zeros(3, dtype=D)])
    axis[0] = a[names.index("lowerarm01.L")]
    hinge = (torch.tensor([1, 2]), axis, twist)
    c = torch.linalg.cross(axis[0], twist[0], dim=-1)
    r2 = rot.clone()
    r2[:, 1] = 0.4 * axis[0] - 0.9 * twist[0] + 0.25 * c
    prob = pose_problem(bc, mb, rj, obs, r2, tr, scale=4e4, sigma=None, pose_prior=0.0, hinge=hinge, hinge_prior=3.0,
                        consecutive=False)
    a_ = prob.linearize(prob.values(), per_frame=True)
    th2 = r2[:, 2]
    off2 = th2 - (th2 @ axis[1])[:, None] * axis[1]
    assert a_.terms["hinge"] == pytest.approx(float(3.0 * (3 * 0.25 ** 2 + (off2 ** 2).sum())), rel=1e-10)
    for r in prob.residuals.values():
        r.jacobian = None
    b = prob.linearize(prob.values(), per_frame=True)
    torch.testing.assert_close(a_.Hff, b.Hff, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(a_.gf, b.gf, rtol=1e-9, atol=1e-9)
    rest = torch.zeros_like(rot)
    p0 = pose_problem(bc, mb, rj, obs, rest, tr, scale=4e4, sigma=None, pose_prior=0.0, hinge=hinge, hinge_prior=3.0)
    assert p0.cost(p0.values())[1]["hinge"] == pytest.approx(0.0, abs=1e-20)

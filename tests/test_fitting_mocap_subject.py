"""Stage II's subject pose prior (a Gaussian of the sequence's own stage I poses) and the product of Gaussians."""
import dataclasses

import numpy as np
import pytest
import torch

from shellfit.fitting import MarkerBody, MocapConfig, MocapFitter
from shellfit.fitting.mocap import combine_gaussians, learn_pose_prior
from shellfit.fitting.mocap.tracking import track_poses

from .test_fitting_mocap import markers, model  # noqa: F401 (the body and marker fixtures of the mocap tests)

D = torch.float64


def _gaussian(n, g):
    mean = torch.randn(n, generator=g, dtype=D)
    W = torch.triu(torch.randn(n, n, generator=g, dtype=D)) + 2.0 * torch.eye(n, dtype=D)
    return mean, W


def test_combined_gaussian_is_the_weighted_sum_up_to_a_constant():
    g = torch.Generator().manual_seed(0)
    n = 5
    parts = [(*_gaussian(n, g), w) for w in (0.3, 1.7, 0.05)]
    mean, W = combine_gaussians(parts)
    assert torch.equal(W, torch.triu(W))                                     # upper triangular

    def total(x):
        return sum(w * ((Wi @ (x - m)) ** 2).sum() for m, Wi, w in parts)

    def one(x):
        return ((W @ (x - mean)) ** 2).sum()

    xs = torch.randn(6, n, generator=g, dtype=D)
    diff = torch.stack([total(x) - one(x) for x in xs])
    torch.testing.assert_close(diff, diff[:1].expand(6), rtol=0, atol=1e-10)       # a constant
    for x in xs[:2]:                                                          # the same gradient (autograd)
        x = x.clone().requires_grad_(True)
        ga, = torch.autograd.grad(total(x), x)
        gb, = torch.autograd.grad(one(x), x)
        torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-10)
    # the gradient of the combined energy against central differences
    x, h, k = xs[0], 1e-6, 2
    e = [float(one(x + s * torch.eye(n, dtype=D)[k])) for s in (h, -h)]
    want = 2.0 * (W.T @ W @ (x - mean))[k]
    assert (e[0] - e[1]) / (2 * h) == pytest.approx(float(want), rel=1e-7)
    # closed form in 1-D: w1 (x - a)^2 + w2 (x - b)^2 = (w1 + w2) (x - (w1 a + w2 b) / (w1 + w2))^2 + c
    one_d = [(torch.tensor([1.0], dtype=D), torch.eye(1, dtype=D), 2.0),
             (torch.tensor([4.0], dtype=D), torch.eye(1, dtype=D), 1.0)]
    m1, W1 = combine_gaussians(one_d)
    assert float(m1) == pytest.approx(2.0, rel=1e-14) and float(W1) == pytest.approx(3.0 ** 0.5, rel=1e-14)
    # one term: its mean and sqrt(w) W; zero weights dropped; none left: None
    m, Wa, _ = parts[0]
    mo, Wo = combine_gaussians([parts[0], (m, Wa, 0.0)])
    assert torch.equal(mo, m) and torch.allclose(Wo, Wa * 0.3 ** 0.5, rtol=1e-15)
    assert combine_gaussians([]) is None and combine_gaussians([(m, Wa, 0.0)]) is None
    with pytest.raises(ValueError, match="parts"):
        combine_gaussians([(m, Wa, -1.0)])
    with pytest.raises(ValueError, match="parts"):
        combine_gaussians([parts[0], (m[:3], Wa[:3, :3], 1.0)])


def _sequence(model, markers, T=24, anchors=(0, 6, 12, 18)):
    """A sequence whose right wrist turns with the left shoulder (``a_t v``), the right hand's markers missing in
    every frame (stage II cannot see the wrist), the anchors' poses exact (a stage I that saw every marker)."""
    body = MarkerBody(model, markers)
    rv, rj = body.rest(torch.zeros(1, model.num_betas, dtype=D))
    mb = body.rest_markers(rv, markers.offsets.to(D))
    names = [model.joint_names[int(j)] for j in body.kept]
    v = torch.zeros(body.num_joints, 3, dtype=D)
    v[names.index("upperarm01.L"), 0] = 0.6
    v[names.index("wrist.R"), 2] = 0.5
    a = torch.sin(torch.linspace(0, 2 * np.pi, T, dtype=D))
    rot = a[:, None, None] * v + 0.1                                          # (T, Jr, 3), root included
    tr = torch.zeros(T, 3, dtype=D)
    obs = body.skin(mb, rj, rot, tr)
    hand = [i for i, n in enumerate(markers.names) if n in ("RFIN", "RWRA", "RWRB")]
    obs[:, hand] = float("nan")
    anc = np.asarray(anchors)
    return body, mb, rj, obs, rot, tr, anc, names.index("wrist.R")


def test_subject_prior_recovers_a_joint_stage_two_cannot_see_from_the_stage_one_poses(model, markers):
    """The right wrist turns with the left shoulder; stage II has no right-hand marker. A zero-mean prior leaves
    the wrist near rest; the subject prior, a Gaussian of the (exact) stage I poses, puts it where the shoulder's
    correlation says. Learned from stage II's own refits of the anchors (the hand masked), it knows nothing of
    the wrist: the gain comes from stage I having seen the hand."""
    body, mb, rj, obs, rot, tr, anc, w = _sequence(model, markers)
    a0 = torch.as_tensor(anc)
    assert MocapConfig().subject_prior > 0 and MocapConfig().subject_prior_from == "anchors"   # the clean default
    cfg = dataclasses.replace(MocapConfig(), subject_prior_from="stage1")

    def wrist_error(c):
        out, _, _ = track_poses(body, mb, rj, obs, anc, rot[a0], tr[a0], c)
        off = np.setdiff1d(np.arange(obs.shape[0]), anc)
        return float((out[off, w] - rot[off, w]).norm(dim=-1).pow(2).mean().sqrt())

    zero = wrist_error(dataclasses.replace(cfg, subject_prior=0.0))
    subject = wrist_error(cfg)
    masked = wrist_error(MocapConfig())
    assert zero > 0.2                                                         # radians: the wrist stays near rest
    assert subject < 0.3 * zero                                               # 0.07 against 0.39 rad
    assert masked > 0.7 * zero


def test_subject_prior_from_zero_stage_one_poses_is_a_stronger_zero_mean_prior(model, markers):
    """Stage I poses at rest (non-root joints zero): the subject Gaussian has mean 0 and no spread beyond its
    floor ``s``, so weight ``w`` adds ``w / s^2`` to a zero-mean pose prior, and stage II's poses are those of a
    pose prior of ``pose_prior + w / s^2`` (no per-joint multipliers, no hinge prior, so the two are the same
    objective)."""
    body, mb, rj, obs, rot, tr, anc, _ = _sequence(model, markers, T=10, anchors=(1, 7))
    rot0 = torch.zeros(len(anc), body.num_joints, 3, dtype=D)
    rot0[:, 0] = rot[torch.as_tensor(anc), 0]
    names = [f"j{k}" for k in range(body.num_joints - 1)]
    mean, W = learn_pose_prior(rot0[:, 1:], names).restrict(names, 0.05)
    assert torch.equal(mean, torch.zeros_like(mean))
    torch.testing.assert_close(W, torch.eye(len(mean), dtype=D) / 0.05, rtol=1e-12, atol=0)
    base = dataclasses.replace(MocapConfig(), secondary=(), hinge_prior=0.0, pose_prior=0.05, subject_prior=0.0,
                               subject_prior_from="stage1")                 # the poses given here, not refits
    with_subject = dataclasses.replace(base, subject_prior=0.2, subject_min_std=0.05)
    stronger = dataclasses.replace(base, pose_prior=0.05 + 0.2 / 0.05 ** 2)
    ra, ta, _ = track_poses(body, mb, rj, obs, anc, rot0, tr[torch.as_tensor(anc)], with_subject)
    rb, tb, _ = track_poses(body, mb, rj, obs, anc, rot0, tr[torch.as_tensor(anc)], stronger)
    torch.testing.assert_close(ra, rb, rtol=0, atol=1e-7)
    torch.testing.assert_close(ta, tb, rtol=0, atol=1e-8)
    rc, _, _ = track_poses(body, mb, rj, obs, anc, rot0, tr[torch.as_tensor(anc)], base)
    assert float((rc - ra).abs().max()) > 1e-3                                # the prior did change the poses


def test_subject_prior_settings_are_validated(model, markers):
    for field, bad in (("subject_prior", -1.0), ("subject_min_std", 0.0), ("subject_prior_from", "stage2")):
        with pytest.raises(ValueError, match=field):
            MocapFitter(model, markers, dataclasses.replace(MocapConfig(), **{field: bad}))

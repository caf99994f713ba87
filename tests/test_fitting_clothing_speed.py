"""The fast paths of shape under clothing: the engine's signed robust kind (the clothing term as one
block), the closed-form Jacobians of the rotation priors, and the closest-point queries."""
import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing.body import SkinnedBody, cloth_penalty, retract_rotations, right_jacobian_inverse, \
    surface_query
from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, Robust, solve_least_squares

D = torch.float64


@pytest.fixture(scope="module")
def model():
    return BodyModel.default(dtype=D)


# ------------------------------------------------------------------ signed robust kind
@pytest.mark.parametrize("scale", ["sigma2", "unit", "barron"])
def test_signed_gm_values_and_weights(scale):
    """Quadratic for r < 0, Geman-McClure for r >= 0; the IRLS weight is d rho / d s on both sides."""
    loss, gm = Robust("signed_gm", 0.3, scale), Robust("gm", 0.3, scale)
    r = torch.linspace(-2.0, 2.0, 41, dtype=D)
    r = r[r != 0]
    s = (r * r).requires_grad_()
    rho = loss.rho(s, r)
    torch.testing.assert_close(rho, torch.where(r < 0, s, gm.rho(s)))
    (d,) = torch.autograd.grad(rho.sum(), s)
    torch.testing.assert_close(loss.weight(s.detach(), r), d)
    assert loss.signed and not gm.signed
    if scale == "sigma2":       # the clothing term of the pipeline, value for value
        torch.testing.assert_close(rho.detach(), cloth_penalty(r, 0.3))
    with pytest.raises(ValueError, match="sign"):
        loss.rho(s.detach())


def test_signed_gm_in_the_engine_reaches_a_stationary_point():
    """A 1-D fit with the clothing term (points inside pull hard, outside saturate): the engine's
    solution zeroes the finite-difference gradient of the objective sum c(y_i - x)."""
    rng = np.random.default_rng(0)
    y = torch.tensor(np.concatenate([rng.normal(0.0, 0.05, 30), rng.uniform(0.2, 1.0, 20)]), dtype=D)
    sigma = 0.1

    def fn(p, d):
        return (d["y"] - p["x"])[..., None]                    # (1, G, 1): scan minus body, + outside

    prob = Problem({"x": Block(torch.tensor([[0.4]], dtype=D), per_frame=True)},
                   {"c": Residual(fn, loss=Robust("signed_gm", sigma), data={"y": y[None]})})
    res = solve_least_squares(prob, config=LMConfig(iterations=200, ftol=0.0, gtol=1e-14))
    x = float(res.values["x"])

    def obj(v):
        return float(cloth_penalty(y - v, sigma).sum())
    h = 1e-7
    assert abs((obj(x + h) - obj(x - h)) / (2 * h)) < 1e-5
    assert obj(x) == pytest.approx(float(res.cost), rel=1e-10)
    assert obj(x) < obj(x + 1e-3) and obj(x) < obj(x - 1e-3)
    # the cloth points outside do not drag the body out: the minimiser sits near the skin points
    assert x < 0.0


def test_signed_loss_needs_scalar_groups():
    prob = Problem({"x": Block(torch.zeros(1, 2, dtype=D), per_frame=True)},
                   {"c": Residual(lambda p, d: p["x"][:, None, :] - 1.0, loss=Robust("signed_gm", 0.1))})
    with pytest.raises(ValueError, match="scalar"):
        prob.cost(prob.values())


# ------------------------------------------------------------------ rotation priors
def test_right_jacobian_inverse_matches_finite_differences():
    g = torch.Generator().manual_seed(0)
    v = torch.cat([0.9 * torch.randn(6, 3, generator=g, dtype=D), torch.tensor([[1e-5, -2e-5, 0.0], [0, 0, 0]],
                                                                                 dtype=D)])
    J = right_jacobian_inverse(v)
    h = 1e-6
    E = torch.eye(3, dtype=D)
    fd = torch.stack([(retract_rotations(v, h * E[i].expand_as(v)) - retract_rotations(v, -h * E[i].expand_as(v)))
                      / (2 * h) for i in range(3)], -1)
    torch.testing.assert_close(J, fd, rtol=0, atol=1e-8)
    torch.testing.assert_close(J[-1], torch.eye(3, dtype=D))      # identity at the identity rotation
    # closed form: Jr^{-1}(v) v = v (the axis is fixed)
    torch.testing.assert_close((J @ v[..., None])[..., 0], v)


def test_prior_jacobians_equal_autograd(model):
    """The pose and temporal prior blocks' closed-form Jacobians equal the engine's autograd ones."""
    from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem
    body = SkinnedBody(model, frozen=("eye", "toe", "finger", "thumb", "metacarpal"))
    from shellfit.fitting.clothing.tracking import estimated_joints
    g = torch.Generator().manual_seed(3)
    T = 2
    R = axis_angle_to_matrix(0.3 * torch.randn(T, model.num_joints, 3, generator=g, dtype=D))
    t = torch.zeros(T, 3, dtype=D)
    z = torch.zeros(body.num_shape, dtype=D)
    cols = estimated_joints(body, (0, 1, 2, 3))
    nc = len(cols)
    targets = axis_angle_to_matrix(0.3 * torch.randn(T, nc, 3, generator=g, dtype=D))
    pose = PoseTerms(prior=torch.rand(nc, generator=g, dtype=D), targets=targets,
                     temporal=torch.rand(T, nc, generator=g, dtype=D))
    pts = [np.random.default_rng(f).normal(size=(20, 3)) for f in range(T)]
    sp = SequenceProblem(body, ScanFrames(pts, [np.zeros(20)] * T), R, t, z, cols, [], None, pose)
    prob = sp.problem
    vals = prob.values()
    for name in ("pose", "temporal"):
        r = prob.residuals[name]
        res, Jf, _ = prob._jac_frame(r, vals, ["rot"], [])
        auto = Residual(r.fn, kind="frame", loss=r.loss, data=r.data, group_weight=r.group_weight)
        res2, Jf2, _ = prob._jac_frame(auto, vals, ["rot"], [])
        torch.testing.assert_close(res, res2)
        torch.testing.assert_close(Jf, Jf2, rtol=0, atol=1e-9)


# ------------------------------------------------------------------ closest points
def _posed_case(model, seed=0, n=1500):
    body = SkinnedBody(model, frozen=("eye", "toe", "finger", "thumb", "metacarpal"))
    g = torch.Generator().manual_seed(seed)
    rv, rj = body.rest(torch.zeros(body.num_shape, dtype=D))
    R = axis_angle_to_matrix(0.2 * torch.randn(model.num_joints, 3, generator=g, dtype=D))
    v = body.pose(rv, rj, R, torch.zeros(3, dtype=D))["verts"].numpy()
    rng = np.random.default_rng(seed)
    p = v[rng.integers(0, len(v), n)] + rng.normal(0, 0.02, (n, 3))
    return body, v, p


def test_surface_query_equals_igl_signed_distance(model):
    import igl
    body, v, p = _posed_case(model)
    F = body.faces_np
    s, face, bary, n = surface_query(p, v, F)
    s_ref, f_ref, c_ref, _ = igl.signed_distance(p, v, F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    np.testing.assert_allclose(s, s_ref, rtol=0, atol=1e-12)
    c = (v[F[face]] * bary[:, :, None]).sum(1)
    np.testing.assert_allclose(c, c_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(p - c, s[:, None] * n, rtol=0, atol=1e-9)


def test_skin_face_correspondences_equal_a_query_on_the_skin_faces(model):
    """Skin points are matched to skin faces only: the pipeline queries again only the skin points
    whose closest face is not a skin face; the result equals querying every skin point on the skin faces."""
    from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem, Surface
    from shellfit.fitting.clothing.tracking import estimated_joints
    from data_tools.synthetic import garment_regions
    body, v, p = _posed_case(model, seed=1)
    F = body.faces_np
    skin_f = (garment_regions(model)[F] == 0).all(1)
    rng = np.random.default_rng(2)
    skin = rng.random(len(p)) < 0.5
    cols = estimated_joints(body, (0,))
    sp = SequenceProblem(body, ScanFrames([p], [(~skin).astype(int)]), torch.eye(3, dtype=D).repeat(
        1, model.num_joints, 1, 1), torch.zeros(1, 3, dtype=D), torch.zeros(body.num_shape, dtype=D), cols,
        [Surface("body", skin_faces=skin_f)], None, PoseTerms(prior=torch.ones(len(cols), dtype=D)))
    s, face, bary, n = sp._correspond(sp.surfaces["body"], v[None])[0]
    sub = np.flatnonzero(skin_f)
    s2, f2, b2, _ = surface_query(p[skin], v, F[sub])
    np.testing.assert_allclose(np.abs(s[skin]), np.abs(s2), rtol=0, atol=1e-12)
    assert skin_f[face[skin]].all()
    s3, f3, _, _ = surface_query(p[~skin], v, F)
    np.testing.assert_array_equal(face[~skin], f3)
    np.testing.assert_allclose(s[~skin], s3, rtol=0, atol=1e-12)


def test_point_jacobian_equals_the_einsum_form_and_finite_differences(model):
    """The scan-to-surface Jacobian (barycentric interpolation of the moment arms and shape tangents)
    equals the former einsum construction, and its pose and shape columns equal central differences
    of ``n . (c(x) - p)`` with the correspondences (face, barycentric, normal) held fixed."""
    from shellfit.fitting.clothing.body import retract_rotations
    from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem, Surface
    from shellfit.fitting.clothing.tracking import estimated_joints
    body, v, p = _posed_case(model, seed=4, n=300)
    g = torch.Generator().manual_seed(5)
    T = 1
    R = axis_angle_to_matrix(0.2 * torch.randn(T, model.num_joints, 3, generator=g, dtype=D))
    t = 0.01 * torch.randn(T, 3, generator=g, dtype=D)
    z = 0.3 * torch.randn(body.num_shape, generator=g, dtype=D)
    cols = estimated_joints(body, (0, 1, 2))
    sp = SequenceProblem(body, ScanFrames([p], [np.zeros(len(p))]), R, t, z, cols, [Surface("body")], None,
                         PoseTerms(prior=torch.ones(len(cols), dtype=D)), free=("rot", "transl", "shape"))
    vals = sp.problem.values()
    J = sp._point_jacobian(vals, "body")
    c = sp.posed(vals)
    s, face, bary, n = c["surf"]["body"]["corr"][0]
    tri = body.faces_np[face]
    y = sp._moment_arms(c, "body").numpy()[0]
    G = c["posed"].world_rot[0, sp.jidx].numpy()
    yb = np.einsum("nk,nkcx->ncx", bary, y[tri])
    ref = -np.einsum("cab,nca->ncb", G, np.cross(yb, n[:, None, :])).reshape(len(s), -1)
    np.testing.assert_allclose(J["rot"][0], ref, rtol=0, atol=1e-13)
    Jz = sp._shape_vertex_jacobian(vals, "body", c)[0]
    np.testing.assert_allclose(J["shape"][0], -np.einsum("nap,na->np", np.einsum("nk,nkap->nap", bary, Jz[tri]), n),
                               rtol=0, atol=1e-13)

    def signed(rot, zz):
        rv, rj = body.rest(zz)
        verts = body.pose_frames(rj, sp.rotations(rot), t).apply(rv)[0].numpy()
        cp = (verts[tri] * bary[:, :, None]).sum(1)
        return ((p - cp) * n).sum(1)
    h = 1e-6
    for k in (0, 5, 3 * len(cols) - 1):
        d = torch.zeros(T, len(cols) * 3, dtype=D)
        d[0, k] = 1.0
        up = signed(retract_rotations(vals["rot"], h * d.reshape(T, -1, 3)), z)
        dn = signed(retract_rotations(vals["rot"], -h * d.reshape(T, -1, 3)), z)
        np.testing.assert_allclose(J["rot"][0][:, k], (up - dn) / (2 * h), rtol=0, atol=1e-6)
    for k in (0, body.num_shape - 1):
        e = torch.zeros(body.num_shape, dtype=D)
        e[k] = h
        fd = (signed(vals["rot"], z + e) - signed(vals["rot"], z - e)) / (2 * h)
        np.testing.assert_allclose(J["shape"][0][:, k], fd, rtol=0, atol=1e-6)


def test_vertex_jacobian_equals_the_skew_matrix_form(model):
    """The cross-product columns of the pose Jacobian equal ``-[y]_x G`` (the former construction)."""
    body = SkinnedBody(model)
    g = torch.Generator().manual_seed(4)
    rv, rj = body.rest(torch.zeros(body.num_shape, dtype=D))
    R = axis_angle_to_matrix(0.3 * torch.randn(2, model.num_joints, 3, generator=g, dtype=D))
    posed = body.pose_frames(rj, R, torch.randn(2, 3, generator=g, dtype=D))
    cols = torch.arange(0, body.num_active, 3)
    y = body.moment_arms(rv, posed, cols)                                       # (T, V, nc, 3)
    G = posed.world_rot[:, body.active[cols]]
    sk = torch.zeros(y.shape + (3,), dtype=D)
    sk[..., 0, 1], sk[..., 0, 2] = -y[..., 2], y[..., 1]
    sk[..., 1, 0], sk[..., 1, 2] = y[..., 2], -y[..., 0]
    sk[..., 2, 0], sk[..., 2, 1] = -y[..., 1], y[..., 0]
    ref = (-(sk @ G[:, None])).permute(0, 1, 3, 2, 4).reshape(2, y.shape[1], 3, -1)
    torch.testing.assert_close(body.vertex_jacobian(rv, posed, cols, arms=y), ref, rtol=0, atol=1e-15)


def test_rest_shape_and_tangent_caches_follow_the_shape(model):
    """The per-value caches of the rest shape (SequenceProblem) and the shape tangents (SkinnedBody)
    return the values of the current shape, also after the shape changes in place or back."""
    from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem, Surface
    from shellfit.fitting.clothing.tracking import estimated_joints
    body, v, p = _posed_case(model, seed=6, n=50)
    cols = estimated_joints(body, (0,))
    z1 = torch.zeros(body.num_shape, dtype=D)
    sp = SequenceProblem(body, ScanFrames([p], [np.zeros(len(p))]), torch.eye(3, dtype=D).repeat(
        1, model.num_joints, 1, 1), torch.zeros(1, 3, dtype=D), z1, cols, [Surface("body")], None,
        PoseTerms(prior=torch.ones(len(cols), dtype=D)))
    z2 = 0.5 * torch.ones(body.num_shape, dtype=D)
    for z in (z1, z2, z1.clone(), z2):
        rv, rj = sp._rest(z)
        rv0, rj0 = body.rest(z)
        assert torch.equal(rv, rv0) and torch.equal(rj, rj0)
        tv, tj = body.rest_tangents(z)
        body._tangents = None
        tv0, tj0 = body.rest_tangents(z)
        assert torch.equal(tv, tv0) and torch.equal(tj, tj0)
    z3 = z2.clone()
    sp._rest(z3)
    z3 += 0.1                                   # changed in place: the cache holds a copy
    assert torch.equal(sp._rest(z3)[0], body.rest(z3)[0])


def test_track_trust_radii(model):
    """``TrackTerms.max_rotation_step`` / ``max_translation_step`` (engine ``Block.max_step``): inactive on a
    small perturbation (same result as without), and a step never moves a joint or the translation farther."""
    from shellfit.fitting.clothing import ClothingConfig
    from shellfit.fitting.clothing.align import stage_terms
    from shellfit.fitting.clothing.terms import ScanFrames
    from shellfit.fitting.clothing.tracking import TrackTerms, track
    body, v, p = _posed_case(model, seed=7, n=800)
    frames = ScanFrames([p], [np.zeros(len(p))])
    z = torch.zeros(body.num_shape, dtype=D)
    R0 = torch.eye(3, dtype=D).repeat(1, model.num_joints, 1, 1)
    t0 = torch.tensor([[0.03, -0.02, 0.01]], dtype=D)
    free = track(body, frames, R0, t0, z, TrackTerms("align", sigma_skin=0.05), iterations=4)
    wide = track(body, frames, R0, t0, z, TrackTerms("align", sigma_skin=0.05, max_rotation_step=3.0,
                                                     max_translation_step=1.0), iterations=4)
    torch.testing.assert_close(wide.R, free.R, rtol=0, atol=1e-12)
    cap_r, cap_t = 0.01, 0.004
    one = track(body, frames, R0, t0, z, TrackTerms("align", sigma_skin=0.05, max_rotation_step=cap_r,
                                                    max_translation_step=cap_t), iterations=1)
    ang = matrix_to_axis_angle(R0.transpose(-1, -2) @ one.R).norm(dim=-1)
    assert float(ang.max()) <= cap_r + 1e-12 and float(ang.max()) > 0.5 * cap_r      # capped and active
    assert float((one.transl - t0).norm()) <= cap_t + 1e-12
    assert one.cost[0] < track(body, frames, R0, t0, z, TrackTerms("align", sigma_skin=0.05), iterations=0).cost[0]
    cfg = ClothingConfig.from_flat(step_rotation=0.3, step_translation=0.1)
    for mode in ("align", "shape"):
        tt = stage_terms(cfg, mode)
        assert (tt.max_rotation_step, tt.max_translation_step) == (0.3, 0.1)
    with pytest.raises(ValueError, match="max_rotation_step"):
        TrackTerms("align", max_rotation_step=-1.0)


# ------------------------------------------------------------------ coarse stages' points
def test_coarse_frames_are_a_fixed_subset_with_their_labels():
    from shellfit.fitting.clothing.state import SequenceState, coarse_subset
    rng = np.random.default_rng(0)
    pts = [rng.normal(size=(50, 3)), rng.normal(size=(8, 3))]
    skin = [rng.random(50), rng.random(8)]
    st = SequenceState(pts, skin, torch.zeros(6, dtype=D), torch.eye(3, dtype=D).repeat(2, 4, 1, 1),
                       torch.zeros(2, 3, dtype=D), torch.zeros(10, 3, dtype=D))
    full, c1, c2 = st.frames(), st.frames(20), st.frames(20)
    assert [len(p) for p in c1.points] == [20, 8]                  # at most 20, all of a smaller frame
    for f in range(2):
        np.testing.assert_array_equal(c1.points[f], c2.points[f])  # the same subset on every call
        k = coarse_subset(len(pts[f]), 20)
        np.testing.assert_array_equal(c1.points[f], pts[f][k])
        np.testing.assert_array_equal(c1.labels[f], full.labels[f][k])
    assert len(np.unique(coarse_subset(50, 20))) == 20 and np.all(np.diff(coarse_subset(50, 20)) > 0)
    np.testing.assert_array_equal(coarse_subset(5, 0), np.arange(5))

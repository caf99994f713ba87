"""Our layer reproduces Anny's own vertices (needs the optional ``anny`` package; ``-m anny``).

Set ``ANNY_CACHE_DIR`` (and ``WARP_CACHE_PATH``) to a scratch folder: the first build of each
topology takes about a minute and caches several hundred MB.
"""
import numpy as np
import pytest
import torch

pytestmark = pytest.mark.anny


def _models(topology, skinning="lbs"):
    import anny as _anny  # noqa: F401  (ImportError = failure when this marker is selected)
    from data_tools.export_anny import anny_model_arrays
    from shellfit.body import BodyModel
    from shellfit.body.io import read_model_arrays, save_body_model
    import os
    import tempfile
    ref = _anny.Anny(topology=topology, skinning_method=skinning)
    arrays = anny_model_arrays(ref, dtype=np.float64, topology=topology)
    with tempfile.TemporaryDirectory() as d:
        p = save_body_model(os.path.join(d, "m.npz"), arrays)
        kw, meta, extras = read_model_arrays(p)
    ours = BodyModel(**kw, meta=meta, extras=extras, dtype=torch.float64, skinning=skinning)
    return ref, ours


def _random(ours, B, gen):
    from shellfit.body import axis_angle_to_matrix
    ph = torch.rand(B, 6, dtype=torch.float64, generator=gen)
    J = ours.num_joints
    D = axis_angle_to_matrix(0.5 * torch.randn(B, J, 3, dtype=torch.float64, generator=gen))
    deltas = torch.eye(4, dtype=torch.float64).repeat(B, J, 1, 1)
    deltas[..., :3, :3] = D
    deltas[:, 0, :3, 3] = torch.randn(B, 3, dtype=torch.float64, generator=gen)
    return ph, deltas


@pytest.mark.parametrize("topology", ["notoes_collapse10pc", "anny"])
@pytest.mark.parametrize("skinning", ["lbs", "dqs"])
def test_reproduces_anny_vertices(topology, skinning):
    from shellfit.body import anny_pose_to_local, local_to_anny_pose, phenotype_to_betas, axis_angle_to_matrix
    ref, ours = _models(topology, skinning)
    gen = torch.Generator().manual_seed(7)
    ph, deltas = _random(ours, 4, gen)
    betas = phenotype_to_betas(ours, ph)
    zeros = torch.zeros(4, 0, dtype=torch.float64)
    torch.testing.assert_close(betas, ref._get_phenotype_blendshape_coefficients(ph, zeros, zeros), atol=1e-12, rtol=0)
    # Anny's pose parameters -> ours
    expect = ref(pose_parameters=deltas, phenotype_kwargs=ph)
    pose, transl = anny_pose_to_local(ours, betas, deltas)
    out = ours(betas, pose, transl)
    assert (out.vertices - expect["vertices"]).abs().max() < 1e-6
    assert (out.joints - expect["bone_poses"][:, :, :3, 3]).abs().max() < 1e-6
    # our pose parameters -> Anny's
    R = axis_angle_to_matrix(0.5 * torch.randn(4, ours.num_joints, 3, dtype=torch.float64, generator=gen))
    t = torch.randn(4, 3, dtype=torch.float64, generator=gen)
    ex2 = ref(pose_parameters=local_to_anny_pose(ours, betas, R, t), phenotype_kwargs=ph)
    assert (ours(betas, R, t).vertices - ex2["vertices"]).abs().max() < 1e-6


def test_bundled_float32_model_matches_anny():
    from shellfit.body import BodyModel, anny_pose_to_local, phenotype_to_betas
    ref, _ = _models("notoes_collapse10pc")
    bundled = BodyModel.default(dtype=torch.float64)
    gen = torch.Generator().manual_seed(3)
    ph, deltas = _random(bundled, 3, gen)
    betas = phenotype_to_betas(bundled, ph)
    pose, transl = anny_pose_to_local(bundled, betas, deltas)
    err = (bundled(betas, pose, transl).vertices - ref(pose_parameters=deltas, phenotype_kwargs=ph)["vertices"]).abs().max()
    assert err < 1e-5   # float32 storage

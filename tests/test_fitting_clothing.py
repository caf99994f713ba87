"""Body shape under clothing (shellfit.fitting.clothing) on a tiny synthetic clothed sequence."""
import json

import numpy as np
import pytest
import torch

from shellfit.body import BodyModel
from shellfit.fitting import signed_distance
from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, point_to_surface_rms

D = torch.float64
_CFG = ClothingConfig(shape_frames=2, points=800, iterations=30, rounds=2, track_iterations=20)


@pytest.fixture(scope="module")
def case():
    from data_tools.synthetic import clothed_scans, posed_sequences
    model = BodyModel.default(dtype=D)
    seq = posed_sequences(model, 1, 2, num_keyposes=2, pose_scale=0.05, seed=1)
    scans = clothed_scans(model, seq, style="tight", num_points=4000, seed=1)
    return model, seq, scans


def test_tiny_tight_sequence_recovers_body(case):
    model, seq, scans = case
    res = ShapeUnderClothing(model, _CFG).fit(scans.points, scans.labels)
    err = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, res["vertices"])]
    # the mean-shape body placed by the rigid initialisation is much further off
    with torch.no_grad():
        mean_body = model(torch.zeros(1, model.num_betas, dtype=D), seq.pose[0], seq.transl[0]).vertices
    base = [point_to_surface_rms(b.numpy(), v, model.faces) for b, v in zip(scans.body_vertices, mean_body)]
    assert max(err) < 0.02 and np.mean(err) < 0.5 * np.mean(base), (err, base)
    # the body stays (mostly) inside the clothing
    cloth = torch.as_tensor(scans.points[0][scans.labels[0] == 1])
    s = signed_distance(cloth, res["vertices"][0], model.faces)
    assert float((s > -0.005).double().mean()) > 0.9
    assert res["pose"].shape == (2, model.num_joints, 3)


def test_validation(case):
    model, _, _ = case
    f = ShapeUnderClothing(model, _CFG)
    with pytest.raises(ValueError, match="points"):
        f.fit([np.zeros((10, 3))], [])
    with pytest.raises(ValueError, match="points"):
        f.fit([np.zeros((10, 2))], [np.zeros(10)])


def test_cli_estimate_shape(tmp_path, case):
    from data_tools.synthetic import save_clothed_scans
    from shellfit.cli import main
    model, seq, scans = case
    folder = save_clothed_scans(tmp_path / "scans", scans)
    out = tmp_path / "out"
    rc = main(["estimate-shape", str(folder), "--out", str(out), "--points", "400", "--shape-frames", "1",
               "--frames", "0:1", "--iterations", "8", "--json"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 1 and len(summary["per_frame_rms_mm"]) == 1 and summary["rms_mm"] > 0
    assert (out / "meshes" / "body_000.ply").is_file() and (out / "params.npz").is_file()
    assert main(["estimate-shape", str(tmp_path / "nope"), "--out", str(out)]) == 2

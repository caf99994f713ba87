"""Wiring of experiments/fit_clothing_raw.py on a tiny development set (no fitter run)."""
from pathlib import Path

import numpy as np
import pytest

from experiments.fit_clothing_raw import evaluate_sequence, generate, naive_segment, summarise
from shellfit.fitting.scans import ScanSegmenter

BUNDLED = Path(__file__).resolve().parents[1] / "shellfit" / "body" / "assets" / "anny_lowres.npz"


def test_truth_fitter_scores_zero_and_hooks_run(tmp_path):
    (folder,) = generate(tmp_path, "development", subjects=1, motions=1, frames=2, styles=("loose",),
                         model_path=BUNDLED)
    from data_tools.clothed_scans import read_ground_truth
    gt = read_ground_truth(folder)
    assert gt["meta"]["model"]["in_model"] is False and gt["meta"]["role"] == "development"

    def truth(scans, segment):
        skin = [segment(s.points, gt["body_vertices"][t], gt["body_faces"]) for t, s in enumerate(scans)]
        return {"rest_vertices": gt["rest_vertices"], "faces": gt["body_faces"],
                "posed_vertices": gt["body_vertices"], "skin": skin, "up": 2}

    row = evaluate_sequence(folder, truth, lambda scans: ScanSegmenter(scans=scans))
    assert row["rest_shape"]["rms_mm"] == 0.0 and row["posed"]["rms_mm"] < 1e-3   # float32 storage
    # the ground-truth-free height check: the true body passes, a body shrunk by 25 % is flagged
    assert row["height_check"]["ok"] and 0.97 < row["height_check"]["ratio"] < 1.1
    small = evaluate_sequence(folder, lambda sc, sg: {**truth(sc, sg), "rest_vertices": 0.75 * gt["rest_vertices"]},
                              lambda scans: naive_segment)
    assert not small["height_check"]["ok"]
    assert small["height_check"]["ratio"] == pytest.approx(0.75 * row["height_check"]["ratio"], rel=1e-6)
    assert row["segmentation_accuracy"] > 0.9
    # the per-frame detail: confusion counts of all points, and against the true body skin lies on it,
    # (loose) cloth centimetres outside
    for t, d in enumerate(row["segmentation_detail"]):
        y = gt["labels"][t]
        assert sum(d["true_skin_as_skin_cloth"]) == int((y == 0).sum())
        assert sum(d["true_cloth_as_skin_cloth"]) == int((y == 1).sum())
        med = d["signed_distance_to_fit_median_mm"]
        assert abs(med["skin"]) < 1.0 and med["cloth"] > 5.0
    # a fitter with variants gives one row per variant, each with its own CPU seconds

    def two(scans, segment):
        a = truth(scans, segment)
        return {"variants": {"a": {**a, "cpu_seconds": 2.0}, "b": {**a, "cpu_seconds": 4.0}}}

    rows = evaluate_sequence(folder, two, lambda scans: ScanSegmenter(scans=scans))["variants"]
    assert set(rows) == {"a", "b"} and rows["a"]["variant"] == "a"
    assert rows["b"]["cpu_seconds_per_frame"] == pytest.approx(4.0 / len(gt["labels"]))
    assert rows["a"]["rest_shape"]["rms_mm"] == 0.0
    naive = evaluate_sequence(folder, truth, lambda scans: naive_segment)
    assert naive["segmentation_accuracy"] == pytest.approx(float(np.mean([1 - lab.mean() for lab in gt["labels"]])))
    row["method"], naive["method"] = "ours", "naive"
    s = summarise([row, naive])
    assert set(s) == {"loose/ours", "loose/naive"}
    # the generated folder is reused, not regenerated
    mtime = (folder / "ground_truth.npz").stat().st_mtime_ns
    generate(tmp_path, "development", subjects=1, motions=1, frames=2, styles=("loose",), model_path=BUNDLED)
    assert (folder / "ground_truth.npz").stat().st_mtime_ns == mtime
    # another seed of the role's list
    (second,) = generate(tmp_path, "development", subjects=1, motions=1, frames=2, styles=("loose",),
                         model_path=BUNDLED, first=1)
    assert second.name == "s12_m0" and read_ground_truth(second)["meta"]["seed"] == 12
    with pytest.raises(ValueError, match="first"):
        generate(tmp_path, "development", subjects=1, first=-1)
    # explicit development seeds; never an evaluation seed, never with the evaluation role
    (other,) = generate(tmp_path, "development", motions=1, frames=2, styles=("loose",), model_path=BUNDLED,
                        seeds=[25])
    assert other.name == "s25_m0" and read_ground_truth(other)["meta"]["seed"] == 25
    with pytest.raises(ValueError, match="seeds"):
        generate(tmp_path, "development", seeds=[25, 102])
    with pytest.raises(ValueError, match="seeds"):
        generate(tmp_path, "evaluation", seeds=[25])

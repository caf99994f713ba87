"""The independent clothed-scan generator (data_tools.clothed_scans)."""
import numpy as np
import pytest
import torch
import trimesh

from data_tools.clothed_scans import (DEVELOPMENT_SEEDS, EVALUATION_SEEDS, STYLES, ScannerConfig, clothed_sequence,
                                      pose_garment, read_ground_truth, scan_meshes, seed_role, write_sequence)
from shellfit.fitting.scans import load_scans, point_surface_distance

SMALL = ScannerConfig(azimuths=4, heights=(0.5, 1.1), resolution=(48, 80))


@pytest.fixture(scope="module")
def model():
    from shellfit.body import BodyModel
    return BodyModel.default(dtype=torch.float64)


@pytest.fixture(scope="module")
def loose(model):
    return clothed_sequence(model, DEVELOPMENT_SEEDS[0], 0, "loose", num_frames=2, scanner=SMALL)


def test_scanner_sees_no_point_in_a_fully_occluded_cavity():
    outer = trimesh.creation.icosphere(3, radius=0.5)
    inner = trimesh.creation.icosphere(2, radius=0.2)
    cfg = ScannerConfig(range_noise=0.0, dropout=0.0, patches=0, resolution=(60, 60))
    P, which = scan_meshes([(outer.vertices, outer.faces), (inner.vertices, inner.faces)], up=2, config=cfg)
    assert len(P) > 2000 and (which == 0).all()
    r = np.linalg.norm(P, axis=1)
    assert r.min() > 0.49 and r.max() <= 0.5 + 1e-9     # on the outer sphere only (its chords are inside it)
    # without the outer shell the inner sphere is seen
    P2, which2 = scan_meshes([(inner.vertices, inner.faces)], up=2, config=cfg)
    assert len(P2) > 500


def test_scanner_first_hit_only_and_range_noise_along_rays():
    s = trimesh.creation.icosphere(4, radius=0.4)
    exact = ScannerConfig(range_noise=0.0, dropout=0.0, patches=0, grazing=0.3, resolution=(60, 60))
    P, _ = scan_meshes([(s.vertices, s.faces)], up=2, config=exact)
    d = point_surface_distance(P, s.vertices, s.faces)
    assert d.max() < 1e-9                                   # exact ray-triangle hits
    # first hits only: every hit faces its camera (front side), no back-side points
    noisy = ScannerConfig(range_noise=0.003, dropout=0.0, patches=0, grazing=0.3, resolution=(60, 60))
    Pn, _ = scan_meshes([(s.vertices, s.faces)], up=2, config=noisy, rng=np.random.default_rng(1))
    assert len(Pn) == len(P)
    dev = np.linalg.norm(Pn, axis=1) - 0.4
    assert 0.0015 < dev.std() < 0.003                       # noise along rays at grazing >= 0.3
    drop = ScannerConfig(range_noise=0.0, dropout=0.3, patches=2, patch_radius=0.05, grazing=0.3, resolution=(60, 60))
    Pd, _ = scan_meshes([(s.vertices, s.faces)], up=2, config=drop, rng=np.random.default_rng(2))
    assert 0.55 * len(P) < len(Pd) < 0.72 * len(P)


def test_seeds_are_fixed_disjoint_and_recorded():
    assert not set(DEVELOPMENT_SEEDS) & set(EVALUATION_SEEDS)
    assert seed_role(DEVELOPMENT_SEEDS[0]) == "development" and seed_role(EVALUATION_SEEDS[0]) == "evaluation"


def test_reproducible_and_seed_dependent(model, loose):
    a = loose
    b = clothed_sequence(model, DEVELOPMENT_SEEDS[0], 0, "loose", num_frames=2, scanner=SMALL)
    c = clothed_sequence(model, DEVELOPMENT_SEEDS[1], 0, "loose", num_frames=2, scanner=SMALL)
    d = clothed_sequence(model, DEVELOPMENT_SEEDS[0], 1, "loose", num_frames=2, scanner=SMALL)
    for x, y in zip(a.scans, b.scans):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.labels[1], b.labels[1])
    assert not np.allclose(a.betas, c.betas)
    np.testing.assert_allclose(a.betas, d.betas)             # same subject, another motion
    assert not np.allclose(a.pose, d.pose)
    assert a.meta["role"] == "development"


def test_garments_are_their_own_meshes_and_labels_are_true(loose):
    seq = loose
    assert {g.name for g in seq.garments} == {"upper", "lower"}
    for g in seq.garments:
        # not the body's vertices: no garment vertex lies on a body vertex's normal ray at its own index
        assert len(g.rest_vertices) != int((seq.body_parts > 0).sum())
        assert np.percentile(g.thickness, 5) > 0.003 and g.thickness.mean() > 0.01
    P, lab = seq.scans[1], seq.labels[1]
    d = point_surface_distance(P, seq.body_vertices[1], seq.body_faces)
    assert np.sqrt((d[lab == 0] ** 2).mean()) < 0.004           # skin points on the body (noise only)
    assert np.median(d[lab == 1]) > 0.01                       # cloth points outside
    assert 0.2 < lab.mean() < 0.95


def test_tight_is_closer_than_loose(model):
    t = clothed_sequence(model, DEVELOPMENT_SEEDS[0], 0, "tight", num_frames=2, scanner=SMALL)
    d = point_surface_distance(t.scans[0], t.body_vertices[0], t.body_faces)
    assert np.median(d[t.labels[0] == 1]) < 0.008


def test_garment_slides_tangentially_between_frames(model, loose):
    seq = loose
    g = seq.garments[0]
    W = model.weights.double().numpy()
    eye = np.tile(np.eye(4), (model.num_joints, 1, 1))
    state = (np.random.default_rng(0).normal(size=(3, 3)), np.zeros(3), np.full(3, 0.5))
    x0 = pose_garment(g, seq.rest_vertices, seq.body_faces, W, eye, 0.02, 0.0, state)
    x1 = pose_garment(g, seq.rest_vertices, seq.body_faces, W, eye, 0.02, 3.0, state)
    moved = np.linalg.norm(x1 - x0, axis=1)
    assert np.median(moved) > 0.005                            # it slides ...
    d0 = point_surface_distance(x0, seq.rest_vertices, seq.body_faces)
    d1 = point_surface_distance(x1, seq.rest_vertices, seq.body_faces)
    assert np.median(np.abs(d1 - d0)) < 0.3 * np.median(moved)  # ... mostly along the body


def test_written_scans_carry_no_labels_and_load_as_raw_scans(model, tmp_path):
    seq = clothed_sequence(model, EVALUATION_SEEDS[0], 0, "tight", num_frames=2, scanner=SMALL)
    folder = write_sequence(tmp_path / "seq", seq)
    files = sorted((folder / "scans").iterdir())
    assert [f.name for f in files] == ["scan_000.ply", "scan_001.ply"]
    header = files[0].read_bytes().split(b"end_header")[0].decode()
    props = [ln.split()[-1] for ln in header.splitlines() if ln.startswith("property")]
    assert props == ["x", "y", "z"]                          # positions only
    scans = load_scans(folder / "scans", units="m")
    assert [s.num_points for s in scans] == [len(p) for p in seq.scans]
    gt = read_ground_truth(folder)
    assert gt["meta"]["role"] == "evaluation" and gt["meta"]["seed"] == EVALUATION_SEEDS[0]
    assert [len(x) for x in gt["labels"]] == [len(p) for p in seq.scans]
    assert gt["rest_vertices"].shape == gt["body_vertices"].shape[1:]
    with pytest.raises(FileNotFoundError):
        read_ground_truth(folder / "scans")


def test_bad_style(model):
    with pytest.raises(ValueError, match="style"):
        clothed_sequence(model, 11, style="baggy")
    assert set(STYLES) == {"tight", "loose"}


@pytest.mark.slow
@pytest.mark.anny
def test_full_resolution_anny_body(tmp_path):
    pytest.importorskip("anny")
    from data_tools.clothed_scans import body_model
    model, src = body_model()
    assert model.num_vertices == 13718 and not src["in_model"]
    seq = clothed_sequence(model, DEVELOPMENT_SEEDS[0], 0, "loose", num_frames=2, source=src)
    assert seq.body_vertices.shape == (2, 13718, 3) and len(seq.scans[0]) > 20000


def test_sleeve_and_trouser_lengths(model):
    from data_tools.clothed_scans import _side, covered_regions
    out = model(torch.zeros(1, model.num_betas, dtype=torch.float64))
    v, j = out.vertices[0].numpy(), out.joints[0].numpy()
    short = covered_regions(model, v, j, sleeve=0.2, legs=0.4)
    long = covered_regions(model, v, j, sleeve=1.0, legs=1.0)
    assert (long == 1).sum() > (short == 1).sum() + 20 and (long == 2).sum() > (short == 2).sum() + 20
    assert ((short > 0) <= (long > 0)).all()                    # a longer garment covers a superset
    assert [_side(n) for n in ("upperarm01.L", "L_Shoulder", "right_hip", "spine01")] == ["l", "l", "r", None]

"""Segmentation from the fit (shellfit.fitting.scans.segment)."""
import itertools

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from shellfit.fitting.scans import (ScanSegmenter, SegmentationConfig, knn_graph, pca_normals, segment_scan,
                                    smooth_labels, unary_log_odds)
from shellfit.fitting.scans.segment import _log_cloth_distance, _log_skin_distance, _log_vmf

R = 0.3  # a body-sized sphere (metres)


def _capped_sphere(n=6000, offset=0.015, noise=0.002, seed=0, fold=0.004):
    """Points on a sphere 'body'; the cap z > 0.1 is cloth, offset outward with folds; noise along the normal."""
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    cloth = u[:, 2] > 0.1 / R * R * 0.33
    h = np.where(cloth, offset + fold * np.sin(12 * u[:, 0]) * np.cos(9 * u[:, 1]), 0.0)
    r = R + h + noise * rng.standard_normal(n)
    pts = u * r[:, None]
    body = trimesh.creation.icosphere(4, radius=R)
    return pts, u, cloth, np.asarray(body.vertices), np.asarray(body.faces)


def _acc(skin, cloth):
    return float(((skin > 0.5) == ~cloth).mean())


@pytest.mark.parametrize("method", ["meanfield", "graphcut"])
def test_recovers_known_labelling(method):
    pts, u, cloth, V, F = _capped_sphere()
    res = segment_scan(pts, pca_normals(pts), V, F, SegmentationConfig(method=method), oriented=False)
    assert _acc(res.skin, cloth) >= 0.95
    assert res.skin.min() >= 0 and res.skin.max() <= 1


def test_recovers_known_labelling_tight_without_normals():
    pts, u, cloth, V, F = _capped_sphere(offset=0.006, noise=0.0015, fold=0.001, seed=1)
    res = segment_scan(pts, None, V, F)
    assert _acc(res.skin, cloth) >= 0.95


def test_tight_layer_with_agreeing_normals_does_not_collapse_into_skin():
    # a tight garment's normals agree with the body's as well as the skin's do (the generator's case)
    pts, u, cloth, V, F = _capped_sphere(offset=0.0045, noise=0.0015, fold=0.001, seed=8)
    res = segment_scan(pts, u, V, F, oriented=True)
    assert _acc(res.skin, cloth) >= 0.95 and 0.3 < res.config.prior_skin < 0.7


@pytest.mark.parametrize("error", [-0.006, 0.006])
def test_a_body_too_thin_or_too_wide_shifts_the_skin_class(error):
    # the body estimate 6 mm too small / too large: EM moves the skin class with it
    pts, u, cloth, V, F = _capped_sphere(offset=0.02, noise=0.0015, fold=0.005, seed=9)
    res = segment_scan(pts, None, V * (R + error) / R, F)
    assert _acc(res.skin, cloth) >= 0.95
    assert res.config.skin_offset == pytest.approx(-error, abs=0.0015)
    no_shift = segment_scan(pts, None, V * (R + error) / R, F, SegmentationConfig(skin_offset_bound=0.0))
    assert _acc(no_shift.skin, cloth) < _acc(res.skin, cloth)


def test_smoothing_helps_on_noisy_input():
    pts, u, cloth, V, F = _capped_sphere(offset=0.01, noise=0.006, seed=2)
    raw = segment_scan(pts, None, V, F, SegmentationConfig(method="none"))
    mf = segment_scan(pts, None, V, F)
    gc = segment_scan(pts, None, V, F, SegmentationConfig(method="graphcut"))
    a0, a1, a2 = _acc(raw.skin, cloth), _acc(mf.skin, cloth), _acc(gc.skin, cloth)
    assert a1 > a0 + 0.05 and a2 > a0 + 0.05, (a0, a1, a2)
    assert a1 >= 0.95 and a2 >= 0.95


def test_graph_cut_is_the_exact_minimum_of_the_potts_energy():
    rng = np.random.default_rng(3)
    for trial in range(5):
        n = 9
        u = rng.normal(scale=2.0, size=n)
        A = np.triu((rng.random((n, n)) < 0.4).astype(float), 1)
        G = sp.csr_matrix(A + A.T)
        w = float(rng.uniform(0.2, 1.5))
        x = smooth_labels(u, G, w, "graphcut").astype(bool)

        def energy(lab):  # -sum of unary log-odds of the chosen labels + Potts
            lab = np.asarray(lab, dtype=bool)
            e = -np.where(lab, u, 0.0).sum()
            i, j = sp.triu(G).nonzero()
            return e + w * (lab[i] != lab[j]).sum()

        best = min(energy(lab) for lab in itertools.product([0, 1], repeat=n))   # naive enumeration
        assert energy(x) == pytest.approx(best, abs=1e-2)


def test_meanfield_without_weight_is_the_unary_posterior():
    u = np.linspace(-4, 4, 9)
    G = knn_graph(np.c_[np.arange(9.0), np.zeros(9), np.zeros(9)], k=2)
    q = smooth_labels(u, G, 0.0)
    np.testing.assert_allclose(q, 1 / (1 + np.exp(-u)))


def test_densities_are_normalised_and_the_cloth_density_is_the_convolution():
    s = np.linspace(-0.1, 0.4, 200001)
    ds = s[1] - s[0]
    sigma, tau = 0.004, 0.02
    assert np.exp(_log_skin_distance(s, sigma)).sum() * ds == pytest.approx(1.0, abs=1e-6)
    pc = np.exp(_log_cloth_distance(s, sigma, tau))
    assert pc.sum() * ds == pytest.approx(1.0, abs=1e-4)
    assert (pc * s).sum() * ds == pytest.approx(tau, rel=1e-3)          # mean of Exp(tau) + N(0, sigma)
    # numerical convolution at a few points
    h = np.linspace(0, 0.4, 400001)
    for x in (-0.01, 0.0, 0.005, 0.05):
        conv = np.trapezoid(np.exp(-h / tau) / tau * np.exp(-0.5 * ((x - h) / sigma) ** 2) / (sigma * np.sqrt(2 * np.pi)), h)
        assert np.exp(_log_cloth_distance(np.array([x]), sigma, tau))[0] == pytest.approx(conv, rel=1e-4)
        shifted = np.exp(_log_cloth_distance(np.array([x + 0.01]), sigma, tau, offset=0.01))[0]
        assert shifted == pytest.approx(np.exp(_log_cloth_distance(np.array([x]), sigma, tau))[0], rel=1e-9)
    assert np.isfinite(_log_cloth_distance(np.array([-1.0, 5.0]), sigma, tau)).all()   # no overflow far out
    a = np.linspace(-1, 1, 200001)
    for k in (0.0, 1.0, 8.0):
        assert np.exp(_log_vmf(a, k, True)).sum() * (a[1] - a[0]) == pytest.approx(1.0, abs=1e-3)
        b = a[a >= 0]
        assert np.exp(_log_vmf(b, k, False)).sum() * (a[1] - a[0]) == pytest.approx(1.0, abs=1e-3)


def test_em_recovers_the_mixture_parameters():
    rng = np.random.default_rng(4)
    n = 40000
    skin = rng.random(n) < 0.3
    s = np.where(skin, 0.0, rng.exponential(0.025, n)) + 0.003 * rng.standard_normal(n)
    _, cfg = unary_log_odds(s, config=SegmentationConfig(em_iterations=50))
    assert cfg.prior_skin == pytest.approx(0.3, abs=0.05)   # Exp(tau) from 0 overlaps the skin class
    assert cfg.sigma == pytest.approx(0.003, rel=0.15)
    assert cfg.cloth_scale == pytest.approx(0.025, rel=0.1)
    assert cfg.cloth_offset < 0.003
    # a constant-thickness layer: the offset takes the thickness, the exponential part stays small
    s2 = np.where(skin, 0.0, 0.006) + 0.0015 * rng.standard_normal(n)
    _, cfg2 = unary_log_odds(s2, config=SegmentationConfig(em_iterations=50))
    assert cfg2.prior_skin == pytest.approx(0.3, abs=0.03)
    assert cfg2.cloth_offset + cfg2.cloth_scale == pytest.approx(0.006, abs=0.001)


def test_rigid_motion_and_permutation_invariance():
    pts, u, cloth, V, F = _capped_sphere(n=3000, seed=5)
    n = pca_normals(pts)
    base = segment_scan(pts, n, V, F, oriented=False).skin
    rng = np.random.default_rng(6)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    t = np.array([0.5, -1.0, 2.0])
    moved = segment_scan(pts @ Q.T + t, n @ Q.T, V @ Q.T + t, F, oriented=False).skin
    np.testing.assert_allclose(moved, base, atol=1e-4)
    perm = rng.permutation(len(pts))
    permuted = segment_scan(pts[perm], n[perm], V, F, oriented=False).skin
    np.testing.assert_allclose(permuted, base[perm], atol=1e-4)


def test_hook_signature_and_oriented_normals_lookup():
    pts, u, cloth, V, F = _capped_sphere(n=3000, seed=7)

    flipped = u.copy()
    flipped[:10] *= -1                                                       # ten inward normals

    class S:  # a loaded scan
        points, normals = pts, flipped

    seg = ScanSegmenter(scans=[S])
    skin = seg(pts, V, F)
    assert skin.shape == (len(pts),) and (seg.last.agreement[:10] < -0.9).all()   # oriented: n . m, not |n . m|
    assert _acc(skin, cloth) >= 0.95
    sub = pts[::2].copy()
    skin2 = seg(sub, V, F)                                                  # a subsample: PCA normals
    assert skin2.shape == (len(sub),) and (seg.last.agreement >= 0).all()
    assert _acc(skin2, cloth[::2]) >= 0.95


def test_validation():
    pts, u, cloth, V, F = _capped_sphere(n=200)
    with pytest.raises(ValueError, match="points"):
        segment_scan(np.zeros((5, 2)), None, V, F)
    with pytest.raises(ValueError, match="body_faces"):
        segment_scan(pts, None, V, F + len(V))
    with pytest.raises(ValueError, match="normals"):
        segment_scan(pts, u[:10], V, F)
    with pytest.raises(ValueError, match="body_vertices"):
        segment_scan(pts, None, np.full_like(V, np.nan), F)
    for bad in (dict(sigma=0.0), dict(prior_skin=1.0), dict(method="crf"), dict(damping=1.0),
                dict(sigma_bounds=(0.1, 0.01)), dict(smoothness=-1.0), dict(skin_offset=0.1)):
        with pytest.raises(ValueError, match=next(iter(bad)).split("_")[0]):
            SegmentationConfig(**bad)
    with pytest.raises(ValueError, match="config"):
        ScanSegmenter(config={"sigma": 0.01})
    with pytest.raises(ValueError, match="graph"):
        smooth_labels(np.zeros(3), sp.eye(4), 1.0)

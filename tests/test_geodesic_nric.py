"""NRIC (edge lengths and dihedral angles): Jacobian, blend, reconstruction, initial path, multilevel geodesic."""
import math

import numpy as np
import pytest
import torch

from shellfit.geodesic import geodesic, path_energy
from shellfit.geodesic.nric import nric, nric_blend, nric_jacobian, nric_path, nric_reconstruct
from shellfit.mesh import (apply_rigid, bend_cylinder, build_topology, cylinder, dihedral_angles, edge_lengths, hinge,
                           icosphere, procrustes)
from shellfit.shell import DiscreteShell

from .test_mesh import random_rotation


def rigid_dist(x, y):
    x, y = torch.as_tensor(x, dtype=torch.float64), torch.as_tensor(y, dtype=torch.float64)
    R, t, _ = procrustes(x, y)
    return float((apply_rigid(x, R, t) - y).abs().max())


@pytest.fixture(scope="module")
def noisy_sphere():
    v, f = icosphere(1)
    g = torch.Generator().manual_seed(3)
    x = v + 0.05 * torch.randn(v.shape, generator=g, dtype=v.dtype)
    return x, f, build_topology(f)


@pytest.fixture(scope="module")
def tube():
    v, f = cylinder(8, 7, radius=0.3, length=1.5)
    return v, f, DiscreteShell(f, eta=1e-2)


def test_nric_closed_form_hinge_and_naive_loop(noisy_sphere):
    verts, faces = hinge(angle=0.7)
    topo = build_topology(faces)
    lengths, angles = nric(verts, topo)
    assert angles[0] == pytest.approx(0.7, abs=1e-12)
    x, f, topo = noisy_sphere
    lengths, angles = nric(x, topo)
    e = topo.edges.numpy()
    naive = [float(np.linalg.norm(x[j].numpy() - x[i].numpy())) for i, j in e]
    assert np.allclose(lengths, naive, rtol=0, atol=1e-14)
    assert np.allclose(angles, dihedral_angles(x, topo.hinge_verts).numpy(), atol=1e-13)
    assert np.allclose(lengths, edge_lengths(x, topo.edges).numpy(), atol=1e-14)


def test_nric_jacobian_matches_finite_differences(noisy_sphere):
    x, f, topo = noisy_sphere
    x = x.numpy()
    J = nric_jacobian(x, topo).toarray()
    h = 1e-6
    Jn = np.zeros_like(J)
    for i in range(x.size):
        xp, xm = x.copy().reshape(-1), x.copy().reshape(-1)
        xp[i] += h
        xm[i] -= h
        lp, ap = nric(xp.reshape(-1, 3), topo)
        lm, am = nric(xm.reshape(-1, 3), topo)
        Jn[:, i] = np.concatenate([lp - lm, ap - am]) / (2 * h)
    assert np.abs(J - Jn).max() < 1e-7 * np.abs(J).max()
    # every row annihilates the six rigid motions (translations and infinitesimal rotations)
    for c in range(3):
        t = np.zeros_like(x)
        t[:, c] = 1.0
        assert np.abs(J @ t.reshape(-1)).max() < 1e-12
        w = np.zeros(3)
        w[c] = 1.0
        assert np.abs(J @ np.cross(w, x).reshape(-1)).max() < 1e-11


def test_nric_is_rigid_motion_invariant(noisy_sphere):
    x, f, topo = noisy_sphere
    R = random_rotation(1)
    y = apply_rigid(x, R, torch.tensor([0.3, -1.0, 2.0], dtype=x.dtype))
    for a, b in zip(nric(x, topo), nric(y, topo)):
        assert np.allclose(a, b, atol=1e-12)


def test_blend_end_points_and_no_wrap_through_pi():
    va, faces = hinge(angle=-3.0)
    vb, _ = hinge(angle=3.0)
    topo = build_topology(faces)
    l0, a0 = nric_blend(topo, va, vb, 0.0)
    l1, a1 = nric_blend(topo, va, vb, 1.0)
    assert a0[0] == pytest.approx(-3.0, abs=1e-12) and a1[0] == pytest.approx(3.0, abs=1e-12)
    _, am = nric_blend(topo, va, vb, 0.5)
    assert am[0] == pytest.approx(0.0, abs=1e-12)  # unfolds through 0, not through +-pi
    L, A = nric_blend(topo, va, vb, [0.25, 0.75])
    assert L.shape == (2, topo.num_edges) and A[:, 0] == pytest.approx([-1.5, 1.5], abs=1e-12)


def test_reconstruct_recovers_a_rigidly_moved_mesh_exactly(noisy_sphere):
    x, f, topo = noisy_sphere
    lengths, angles = nric(x, topo)
    R = random_rotation(2)
    g = torch.Generator().manual_seed(5)
    start = apply_rigid(x, R, torch.tensor([1.0, 0.0, 0.0], dtype=x.dtype))
    start = start + 0.01 * torch.randn(start.shape, generator=g, dtype=start.dtype)  # perturbed start
    y = nric_reconstruct(topo, f, lengths, angles, start, eta=1e-2)
    assert rigid_dist(y, x) < 1e-8
    l2, a2 = nric(y, topo)
    assert np.abs(l2 - lengths).max() < 1e-9 and np.abs(a2 - angles).max() < 1e-8


def test_reconstruct_validates_its_input(noisy_sphere):
    x, f, topo = noisy_sphere
    lengths, angles = nric(x, topo)
    with pytest.raises(ValueError, match="lengths"):
        nric_reconstruct(topo, f, -lengths, angles, x)
    with pytest.raises(ValueError, match="angles"):
        nric_reconstruct(topo, f, lengths, angles[:-1], x)
    with pytest.raises(ValueError, match="init"):
        nric_reconstruct(topo, f, lengths, angles, x[:-1])
    with pytest.raises(ValueError, match="eta"):
        nric_reconstruct(topo, f, lengths, angles, x, eta=-1.0)
    with pytest.raises(ValueError, match="verts"):
        nric(torch.full_like(x, float("nan")), topo)


def test_nric_path_is_rigid_motion_equivariant_and_exact_for_rigid_pairs(tube):
    v, f, sh = tube
    b = bend_cylinder(v, 1.5)
    p = nric_path(sh, v, b, 4)
    assert p.shape == (5, v.shape[0], 3)
    assert torch.equal(p[0], v) and torch.equal(p[-1], b)
    R = random_rotation(4)
    t = torch.tensor([0.5, 0.2, -0.1], dtype=v.dtype)
    q = nric_path(sh, apply_rigid(v, R, t), apply_rigid(b, R, t), 4)
    assert float((q - apply_rigid(p, R, t)).abs().max()) < 1e-8
    # a rigid motion of the start: every inner shape is a rigid motion too (zero path energy)
    r = nric_path(sh, v, apply_rigid(v, R, t), 4)
    assert float(path_energy(sh, r)) < 1e-13
    assert max(rigid_dist(r[k], v) for k in range(5)) < 1e-8
    # the midpoint keeps the blended edge lengths, which the vertex average shortens
    lin = 0.5 * (v + b)
    el = sh.topology.edges
    ref = torch.as_tensor(nric_blend(sh.topology, v, b, 0.5)[0])
    assert float((edge_lengths(p[2], el) / ref - 1).abs().max()) < 0.3 * float((edge_lengths(lin, el) / ref - 1).abs().max())
    assert float(path_energy(sh, p)) < float(path_energy(sh, torch.stack([v + k / 4 * (b - v) for k in range(5)])))
    m = nric_path(sh, v, b, 2, times=[0.5])
    assert m.shape == (1, v.shape[0], 3)
    with pytest.raises(ValueError, match="steps"):
        nric_path(sh, v, b, 0)
    with pytest.raises(ValueError, match="times"):
        nric_path(sh, v, b, 2, times=[1.5])


def test_multilevel_geodesic_same_minimum_fewer_iterations(tube):
    """An articulated bend of 150 degrees: the default multilevel start reaches the linear start's
    minimum with fewer final Newton iterations and counts its coarse-level work."""
    v, f, sh = tube
    b = bend_cylinder(v, 2.6)
    g_lin = geodesic(sh, v, b, 4, init="linear")
    g = geodesic(sh, v, b, 4)
    assert g.converged and g_lin.converged and g.grad_norm <= 1e-8
    assert g.energy <= g_lin.energy * (1 + 1e-10)
    assert g.iterations <= 4 < g_lin.iterations
    assert g.init_iterations > 0 and g.summary()["init_iterations"] == g.init_iterations
    g3 = geodesic(sh, v, b, 3)  # odd K: the NRIC path
    assert g3.converged and g3.init_iterations == 0
    gn = geodesic(sh, v, b, 4, init="nric")
    assert gn.converged and gn.energy == pytest.approx(g.energy, rel=1e-9)
    small = bend_cylinder(v, 0.05)  # nearly rigid: the multilevel start is the linear path itself
    g_small, g_small_lin = geodesic(sh, v, small, 4), geodesic(sh, v, small, 4, init="linear")
    assert g_small.init_iterations == 0 and g_small.iterations == g_small_lin.iterations
    assert g_small.energy == pytest.approx(g_small_lin.energy, rel=1e-12)
    with pytest.raises(ValueError, match="init"):
        geodesic(sh, v, b, 4, init="spline")
    with pytest.raises(ValueError, match="steps"):
        geodesic(sh, v, b, 2.5)


def test_multilevel_midpoint_rule_blend_or_nric(tube, monkeypatch):
    """K = 2 "multilevel" starts at the rotation blend's midpoint where it keeps the blended edge
    lengths (strain below ``_BLEND_STRAIN``), else at the NRIC midpoint; both reach the same minimum."""
    import shellfit.geodesic.paths as paths
    from shellfit.geodesic.paths import _midpoint_strain, rotation_blend

    v, f, sh = tube
    R = random_rotation(7)
    t = torch.tensor([0.3, -0.2, 0.1], dtype=v.dtype)
    moved = apply_rigid(v, R, t)
    el = sh.topology.edges
    assert _midpoint_strain(sh, v, v, v) == 0.0
    assert _midpoint_strain(sh, v, moved, rotation_blend(el, v, moved, 0.5)) < 1e-6   # a rigid motion: kept rigid
    assert _midpoint_strain(sh, v, moved, 0.5 * (v + moved)) > 0.1                    # the vertex average shrinks it
    calls = []
    real = paths.nric_path
    monkeypatch.setattr(paths, "nric_path", lambda *a, **k: calls.append(1) or real(*a, **k))
    b = bend_cylinder(v, 2.6)
    s_blend = _midpoint_strain(sh, v, b, rotation_blend(el, v, b, 0.5))
    energies = {}
    for rule in (0.0, s_blend + 1e-6):             # NRIC forced, then the blend admitted
        monkeypatch.setattr(paths, "_BLEND_STRAIN", rule)
        calls.clear()
        g = geodesic(sh, v, b, 2)
        energies[rule] = g.energy
        assert g.converged and g.grad_norm <= 1e-8
        assert len(calls) == (1 if rule == 0.0 else 0)
    a, c = energies.values()
    assert c == pytest.approx(a, rel=1e-9)

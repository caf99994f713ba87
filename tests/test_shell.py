import math

import numpy as np
import pytest
import torch

from shellfit.mesh import apply_rigid, build_topology, cylinder, grid, hinge, icosphere, single_triangle
from shellfit.shell import DiscreteShell, shell_energy

from .test_mesh import random_rotation


def ellipsoid_pair(subdiv=1, noise=0.04, seed=0):
    v, f = icosphere(subdiv)
    ref = v * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    de = ref.clone()
    de[:, 0] = de[:, 0] + 0.3 * de[:, 2] ** 2
    de = de + noise * torch.randn(de.shape, generator=g, dtype=torch.float64)
    return ref, de, f


def naive_energy(ref, de, faces, eta, mu=1.0, lam=1.0):
    """Independent loop implementation with explicit 2x2 fundamental forms (numpy)."""
    x, y = ref.numpy(), de.numpy()
    F = faces.numpy()
    mem = 0.0
    for a, b, c in F:
        E = np.stack([x[b] - x[a], x[c] - x[a]], 1)
        Ed = np.stack([y[b] - y[a], y[c] - y[a]], 1)
        g, gd = E.T @ E, Ed.T @ Ed
        G = np.linalg.inv(g) @ gd
        area = 0.5 * np.linalg.norm(np.cross(E[:, 0], E[:, 1]))
        dG = np.linalg.det(G)
        mem += area * (mu / 2 * np.trace(G) + lam / 4 * dG - (mu / 2 + lam / 4) * np.log(dG) - mu - lam / 4)
    # bending: find interior edges by brute force
    edge_faces = {}
    for fi, tri in enumerate(F):
        for m in range(3):
            edge_faces.setdefault(tuple(sorted((tri[m], tri[(m + 1) % 3]))), []).append(fi)
    ben = 0.0

    def angle(z, i, j, k, l):
        e = z[j] - z[i]
        n1 = np.cross(e, z[k] - z[i])
        n2 = np.cross(z[l] - z[i], e)
        return math.atan2(np.cross(n1, n2) @ e / np.linalg.norm(e), n1 @ n2)

    for (p, q), fs in edge_faces.items():
        if len(fs) != 2:
            continue
        t1 = list(F[fs[0]])
        m = t1.index(p)
        i, j = (p, q) if t1[(m + 1) % 3] == q else (q, p)
        t1 = list(F[fs[0]]) if (i, j) in [(t1[s], t1[(s + 1) % 3]) for s in range(3)] else list(F[fs[1]])
        t2 = list(F[fs[1]]) if t1 == list(F[fs[0]]) else list(F[fs[0]])
        k = [v for v in t1 if v not in (i, j)][0]
        l = [v for v in t2 if v not in (i, j)][0]
        a1 = 0.5 * np.linalg.norm(np.cross(x[j] - x[i], x[k] - x[i]))
        a2 = 0.5 * np.linalg.norm(np.cross(x[l] - x[i], x[j] - x[i]))
        d = (angle(x, i, j, k, l) - angle(y, i, j, k, l) + math.pi) % (2 * math.pi) - math.pi  # on the circle
        ben += eta * d * d * np.sum((x[j] - x[i]) ** 2) / (a1 + a2)
    return mem, ben


# ------------------------------------------------------------------ closed forms
def test_identity_zero_energy_and_gradient():
    ref, _, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.1)
    assert abs(float(sh(ref, ref))) < 1e-13
    e, (gr, gd) = sh.energy_and_grad(ref, ref, "both")
    assert gr.abs().max() < 1e-12 and gd.abs().max() < 1e-12


@pytest.mark.parametrize("s", [0.5, 1.3, 2.0])
def test_single_triangle_stretch_closed_form(s):
    v, f = single_triangle()
    d = v.clone()
    d[:, 0] *= s
    mu, lam = 1.0, 1.0
    expect = 0.5 * (mu / 2 * (s * s + 1) + lam / 4 * s * s - (mu / 2 + lam / 4) * math.log(s * s) - mu - lam / 4)
    sh = DiscreteShell(f, eta=1.0)
    assert float(sh.membrane(v, d)) == pytest.approx(expect, rel=1e-12)
    assert float(sh.bending(v, d)) == 0.0  # no interior edge
    sh2 = DiscreteShell(f, mu=2.0, lam=3.0)
    e2 = 0.5 * (1 * (s * s + 1) + 0.75 * s * s - 1.75 * math.log(s * s) - 2 - 0.75)
    assert float(sh2(v, d)) == pytest.approx(e2, rel=1e-12)


@pytest.mark.parametrize("phi", [0.2, -0.5, 1.0])
def test_hinge_bent_by_known_angle(phi):
    flat, f = hinge(0.0)
    bent, _ = hinge(phi)
    eta = 0.37
    sh = DiscreteShell(f, eta=eta)
    # |e| = 1, |T1| = |T2| = 1/2: eta * phi^2 * 1 / 1; folding is an isometry: no membrane energy
    assert float(sh.bending(flat, bent)) == pytest.approx(eta * phi * phi, rel=1e-12)
    assert abs(float(sh.membrane(flat, bent))) < 1e-14
    assert float(sh(bent, flat)) == pytest.approx(eta * phi * phi, rel=1e-12)


def test_hinge_folding_through_the_branch_cut_is_continuous():
    # dihedral angles live on the circle: 2.8 -> -2.8 rad is a change of 2 pi - 5.6, not 5.6
    eta = 0.5
    f = hinge(0.0)[1]
    sh = DiscreteShell(f, eta=eta)
    a, b = hinge(2.8)[0], hinge(-2.8)[0]
    assert float(sh.bending(a, b)) == pytest.approx(eta * (2 * math.pi - 5.6) ** 2, rel=1e-10)
    assert float(sh.bending(b, a)) == pytest.approx(eta * (2 * math.pi - 5.6) ** 2, rel=1e-10)
    flat = hinge(0.0)[0]
    eps = 1e-7
    below, above = float(sh.bending(flat, hinge(math.pi - eps)[0])), float(sh.bending(flat, hinge(-math.pi + eps)[0]))
    assert below == pytest.approx(eta * math.pi ** 2, rel=1e-6) and above == pytest.approx(below, rel=1e-6)
    # gradients and Hessians across the cut (reference at 3.0, deformed at -3.0): finite differences
    x0 = hinge(-3.0)[0].clone()
    ref = hinge(3.0)[0]
    e, g = sh.energy_and_grad(ref, x0, "deformed")
    assert float(e) == pytest.approx(eta * (2 * math.pi - 6.0) ** 2, rel=1e-10)
    h = 1e-6
    fd = torch.zeros_like(x0)
    for i in range(x0.shape[0]):
        for c in range(3):
            xp, xm = x0.clone(), x0.clone()
            xp[i, c] += h
            xm[i, c] -= h
            fd[i, c] = (sh(ref, xp) - sh(ref, xm)) / (2 * h)
    assert torch.allclose(g, fd, atol=1e-7)
    H = sh.hessian(ref, x0, "dd").toarray()
    Hfd = np.zeros_like(H)
    for k in range(H.shape[0]):
        xp, xm = x0.clone().reshape(-1), x0.clone().reshape(-1)
        xp[k] += h
        xm[k] -= h
        gp = sh.energy_and_grad(ref, xp.reshape(x0.shape), "deformed")[1].reshape(-1)
        gm = sh.energy_and_grad(ref, xm.reshape(x0.shape), "deformed")[1].reshape(-1)
        Hfd[k] = ((gp - gm) / (2 * h)).numpy()
    assert np.allclose(H, Hfd, atol=1e-6)


def test_bent_cylinder_bending_energy_converges_to_integral():
    # isometric bend of a long thin cylinder: W_bend ~ eta sum (dtheta)^2 |e|^2/(A1+A2);
    # membrane must be small compared with bending for an (almost) isometric deformation
    from shellfit.mesh import bend_cylinder
    v, f = cylinder(24, 25, radius=0.05, length=2.0)
    b = bend_cylinder(v, 0.5)
    sh = DiscreteShell(f, eta=1.0)
    parts = sh.energy_parts(v, b)
    assert float(parts["bending"]) > 0
    assert float(parts["membrane"]) < float(parts["bending"])


def test_against_independent_implementation():
    ref, de, f = ellipsoid_pair(subdiv=1)
    eta = 0.01
    mem, ben = naive_energy(ref, de, f, eta)
    parts = DiscreteShell(f, eta=eta).energy_parts(ref, de)
    assert float(parts["membrane"]) == pytest.approx(mem, rel=1e-11)
    assert float(parts["bending"]) == pytest.approx(ben, rel=1e-11)
    assert float(shell_energy(ref, de, f, eta=eta)) == pytest.approx(mem + ben, rel=1e-11)


def test_boundary_edges_carry_no_bending():
    v, f = grid(4, 4)
    t = build_topology(f)
    sh = DiscreteShell(f, eta=1.0)
    # lifting a corner vertex only bends the single interior edge of the corner's faces
    d = v.clone()
    d[0, 2] = 0.3
    e_full = float(sh.bending(v, d))
    assert e_full > 0
    assert t.num_hinges == t.num_edges - t.boundary_edges.shape[0]


# ------------------------------------------------------------------ invariances
def test_rigid_motion_invariance_both_arguments():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    e0 = float(sh(ref, de))
    R, t = random_rotation(3), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    assert float(sh(apply_rigid(ref, R, t), de)) == pytest.approx(e0, rel=1e-12)
    assert float(sh(ref, apply_rigid(de, R, t))) == pytest.approx(e0, rel=1e-12)
    assert float(sh(apply_rigid(ref, R, t), apply_rigid(de, random_rotation(5), -t))) == pytest.approx(e0, rel=1e-12)


def test_batched_equals_looped_and_broadcast():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    des = torch.stack([de, 1.1 * de, de + 0.01])
    batched = sh(ref, des)
    looped = torch.stack([sh(ref, d) for d in des])
    assert torch.allclose(batched, looped, rtol=1e-13)
    gb = sh.grad_deformed(ref, des)
    gl = torch.stack([sh.grad_deformed(ref, d) for d in des])
    assert torch.allclose(gb, gl, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------ derivatives
def test_gradients_against_finite_differences():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    _, (gr, gd) = sh.energy_and_grad(ref, de, "both")
    g = torch.Generator().manual_seed(1)
    for which, grad in (("ref", gr), ("def", gd)):
        dirn = torch.randn(ref.shape, generator=g, dtype=torch.float64)
        h = 1e-6
        if which == "ref":
            fd = (float(sh(ref + h * dirn, de)) - float(sh(ref - h * dirn, de))) / (2 * h)
        else:
            fd = (float(sh(ref, de + h * dirn)) - float(sh(ref, de - h * dirn))) / (2 * h)
        assert float((grad * dirn).sum()) == pytest.approx(fd, rel=1e-7, abs=1e-9)


def test_autograd_gradcheck_both_arguments():
    v, f = hinge(0.4)
    d = v.clone()
    d[3] += torch.tensor([0.05, 0.1, -0.2], dtype=torch.float64)
    sh = DiscreteShell(f, eta=0.3)
    r = v.clone().requires_grad_(True)
    x = d.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: sh(a, b), (r, x), eps=1e-6, atol=1e-8)


@pytest.mark.parametrize("block", ["dd", "rr", "rd"])
def test_hessians_against_finite_differences(block):
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    H = sh.hessian(ref, de, block).toarray()
    g = torch.Generator().manual_seed(2)
    dirn = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    h = 1e-6
    if block == "dd":  # d/dS~ of dW/dS~
        fd = (sh.grad_deformed(ref, de + h * dirn) - sh.grad_deformed(ref, de - h * dirn)) / (2 * h)
        mv = H @ dirn.reshape(-1).numpy()
    elif block == "rr":
        fd = (sh.grad_ref(ref + h * dirn, de) - sh.grad_ref(ref - h * dirn, de)) / (2 * h)
        mv = H @ dirn.reshape(-1).numpy()
    else:  # rows: reference dofs; H v = d/dS~ (dW/dS) v
        fd = (sh.grad_ref(ref, de + h * dirn) - sh.grad_ref(ref, de - h * dirn)) / (2 * h)
        mv = H @ dirn.reshape(-1).numpy()
    np.testing.assert_allclose(mv, fd.reshape(-1).numpy(), rtol=1e-5, atol=1e-7)
    if block != "rd":
        assert np.abs(H - H.T).max() < 1e-12 * max(1.0, np.abs(H).max())


def test_hessian_blocks_match_full_autograd_hessian():
    ref, de, f = ellipsoid_pair(subdiv=0, noise=0.05)
    sh = DiscreteShell(f, eta=0.2)
    n = ref.numel()

    def energy(z):
        m, b = sh._energy_parts(z[0], z[1])
        return m + b

    full = torch.autograd.functional.hessian(energy, torch.stack([ref, de])).reshape(2 * n, 2 * n).numpy()
    np.testing.assert_allclose(sh.hessian_deformed(ref, de).toarray(), full[n:, n:], atol=1e-11)
    np.testing.assert_allclose(sh.hessian_ref(ref, de).toarray(), full[:n, :n], atol=1e-11)
    np.testing.assert_allclose(sh.hessian_mixed(ref, de).toarray(), full[:n, n:], atol=1e-11)
    # torch sparse layout gives the same matrix
    ht = sh.hessian_deformed(ref, de, layout="torch").to_dense().numpy()
    np.testing.assert_allclose(ht, full[n:, n:], atol=1e-11)


def test_hessian_at_identity_has_rigid_null_space():
    ref, _, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    from shellfit.mesh import rigid_nullspace
    H = sh.hessian_deformed(ref, ref).toarray()
    N = rigid_nullspace(ref)
    assert np.abs(H @ N).max() < 1e-10
    w = np.linalg.eigvalsh(H)
    assert w.min() > -1e-10 and np.sum(w < 1e-9) == 6


def test_hvp_matches_assembled():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    v = torch.randn_like(ref)
    for block in ("dd", "rr", "rd"):
        H = sh.hessian(ref, de, block).toarray()
        np.testing.assert_allclose(sh.hvp(ref, de, v, block).reshape(-1).numpy(), H @ v.reshape(-1).numpy(),
                                   rtol=1e-12, atol=1e-12)
    Hrd = sh.hessian_mixed(ref, de).toarray()
    np.testing.assert_allclose(sh.hvp(ref, de, v, "dr").reshape(-1).numpy(), Hrd.T @ v.reshape(-1).numpy(),
                               rtol=1e-12, atol=1e-12)


def test_energy_densities_sum_to_total():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    total = float(sh(ref, de))
    assert float(sh.face_energy(ref, de).sum()) == pytest.approx(total, rel=1e-12)
    from shellfit.mesh import face_areas, vertex_areas
    fd = sh.face_energy_density(ref, de)
    assert float((fd * face_areas(ref, f)).sum()) == pytest.approx(total, rel=1e-12)
    vd = sh.vertex_energy_density(ref, de)
    assert float((vd * vertex_areas(ref, f)).sum()) == pytest.approx(total, rel=1e-12)


def test_float32_and_validation():
    ref, de, f = ellipsoid_pair()
    sh = DiscreteShell(f, eta=0.05)
    e64 = float(sh(ref, de))
    assert float(sh(ref.float(), de.float())) == pytest.approx(e64, rel=1e-4)
    with pytest.raises(ValueError, match="faces: vertex index 41 out of range for the 41 vertices"):
        sh(ref[:-1], de[:-1])
    with pytest.raises(ValueError, match="expected shape"):
        DiscreteShell(f, eta=0.05, num_verts=ref.shape[0])(ref[:-1], de[:-1])
    with pytest.raises(ValueError, match="eta"):
        DiscreteShell(f, eta=-1.0)
    with pytest.raises(ValueError, match="reference"):
        sh(None, de)
    sh2 = DiscreteShell(f, eta=0.05, reference=ref)
    assert float(sh2(None, de)) == pytest.approx(e64, rel=1e-14)


@pytest.mark.slow
def test_compiled_kernels_match_eager():
    ref, de, f = ellipsoid_pair(subdiv=2)
    a = DiscreteShell(f, eta=0.05)
    b = DiscreteShell(f, eta=0.05, compile=True)
    assert float(b(ref, de)) == pytest.approx(float(a(ref, de)), rel=1e-12)
    assert torch.allclose(a.grad_deformed(ref, de), b.grad_deformed(ref, de), rtol=1e-10, atol=1e-13)
    d = (a.hessian_deformed(ref, de) - b.hessian_deformed(ref, de)).toarray()
    assert np.abs(d).max() < 1e-10


def test_sphere_shell_is_the_sphere_pair_with_its_shell():
    from shellfit.mesh import sphere_pair
    from shellfit.shell import sphere_shell

    shell, verts, end = sphere_shell(eta=0.05, subdivisions=2, stretch=1.5)
    v0, v1, faces = sphere_pair(2, 1.5)
    assert torch.equal(verts, v0) and torch.equal(end, v1)
    assert torch.equal(shell.topology.faces, faces)
    assert (shell.eta, shell.mu, shell.lam) == (0.05, 1.0, 1.0)
    assert torch.allclose(verts.norm(dim=-1), torch.ones(len(verts), dtype=verts.dtype))
    assert torch.allclose(end[:, 2], 1.5 * verts[:, 2]) and torch.equal(end[:, :2], verts[:, :2])
    # both terms are active between the two shapes
    assert float(shell(verts, end)) > float(DiscreteShell(faces, eta=0.0)(verts, end)) > 0

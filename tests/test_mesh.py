import math

import numpy as np
import pytest
import torch

from shellfit.mesh import (
    apply_rigid,
    build_topology,
    cylinder,
    dihedral_angles,
    face_areas,
    face_normals,
    generalized_procrustes,
    grid,
    hinge,
    icosphere,
    load_mesh,
    load_meshes,
    mesh_area,
    procrustes,
    rigid_constraints,
    rigid_nullspace,
    rigid_pivots,
    save_mesh,
    single_triangle,
    validate_faces,
    validate_manifold,
    validate_mesh,
    validate_nondegenerate,
    validate_same_topology,
    validate_verts,
    vertex_areas,
)


def random_rotation(seed=0):
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ------------------------------------------------------------------ topology
def test_topology_closed_sphere_euler():
    v, f = icosphere(2)
    t = build_topology(f)
    assert t.num_edges == 3 * t.num_faces // 2
    assert t.num_hinges == t.num_edges
    assert t.boundary_edges.shape[0] == 0
    assert v.shape[0] - t.num_edges + t.num_faces == 2


def test_topology_grid_boundary_counts():
    nx, ny = 5, 4
    _, f = grid(nx, ny)
    t = build_topology(f)
    assert t.boundary_edges.shape[0] == 2 * (nx - 1) + 2 * (ny - 1)
    assert t.num_hinges + t.boundary_edges.shape[0] == t.num_edges
    assert set(t.boundary_vertices().tolist()) == {i * ny + j for i in range(nx) for j in range(ny)
                                                   if i in (0, nx - 1) or j in (0, ny - 1)}


def test_hinge_convention_matches_faces():
    _, f = cylinder(6, 4)
    t = build_topology(f)
    F = f.numpy()
    for h in range(t.num_hinges):
        i, j, k, l = t.hinge_verts[h].tolist()
        t1, t2 = t.hinge_faces[h].tolist()
        c1 = list(F[t1])
        c2 = list(F[t2])
        # T1 traverses i -> j, T2 traverses j -> i, k / l are the opposite corners
        assert any(c1[m] == i and c1[(m + 1) % 3] == j for m in range(3)) and k in c1
        assert any(c2[m] == j and c2[(m + 1) % 3] == i for m in range(3)) and l in c2


# ------------------------------------------------------------------ geometry
@pytest.mark.parametrize("angle", [0.0, 0.3, -0.7, 2.5, -3.0])
def test_dihedral_closed_form_hinge(angle):
    v, f = hinge(angle)
    t = build_topology(f)
    assert float(dihedral_angles(v, t.hinge_verts)) == pytest.approx(angle, abs=1e-12)


def _naive_dihedral(x, hv):
    out = []
    for i, j, k, l in hv:
        e = x[j] - x[i]
        n1 = np.cross(e, x[k] - x[i])
        n2 = np.cross(x[l] - x[i], e)
        n1 /= np.linalg.norm(n1)
        n2 /= np.linalg.norm(n2)
        ang = math.acos(np.clip(n1 @ n2, -1, 1))
        out.append(ang if np.cross(n1, n2) @ e > 0 else -ang)
    return np.array(out)


def test_dihedral_against_naive_loop_and_signs():
    v, f = icosphere(1)
    x = (v * torch.tensor([1.0, 0.7, 0.4], dtype=torch.float64)).numpy()
    x = x + 0.03 * np.random.default_rng(0).standard_normal(x.shape)
    t = build_topology(f)
    ours = dihedral_angles(torch.as_tensor(x), t.hinge_verts).numpy()
    np.testing.assert_allclose(ours, _naive_dihedral(x, t.hinge_verts.numpy()), atol=1e-10)
    # a convex surface with outward normals has positive angles, a flat one zero
    assert (dihedral_angles(v, t.hinge_verts) > 0).all()
    g, gf = grid(4, 4)
    assert dihedral_angles(g, build_topology(gf).hinge_verts).abs().max() < 1e-14


def test_areas_normals_closed_forms_and_batch():
    v, f = single_triangle()
    assert float(face_areas(v, f)) == pytest.approx(0.5)
    np.testing.assert_allclose(face_normals(v, f).numpy(), [[0, 0, 1]])
    s, sf = icosphere(3)
    assert float(mesh_area(s, sf)) == pytest.approx(4 * math.pi, rel=5e-3)
    va = vertex_areas(s, sf)
    assert float(va.sum()) == pytest.approx(float(mesh_area(s, sf)), rel=1e-12)
    batch = torch.stack([s, 2 * s])
    np.testing.assert_allclose(face_areas(batch, sf)[1].numpy(), 4 * face_areas(s, sf).numpy(), rtol=1e-12)
    np.testing.assert_allclose(vertex_areas(batch, sf)[1].numpy(), 4 * va.numpy(), rtol=1e-12)


# ------------------------------------------------------------------ validation
def test_validation_errors_name_the_problem():
    v, f = icosphere(1)
    with pytest.raises(ValueError, match="triangles"):
        validate_faces(torch.zeros(4, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="negative"):
        validate_faces(torch.tensor([[0, 1, -1]]))
    with pytest.raises(ValueError, match="out of range"):
        validate_faces(torch.tensor([[0, 1, 5]]), num_verts=3)
    with pytest.raises(ValueError, match="integer"):
        validate_faces(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        bad = v.clone()
        bad[3, 1] = float("nan")
        validate_verts(bad)
    with pytest.raises(ValueError, match="shape"):
        validate_verts(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="degenerate"):
        d = v.clone()
        d[f[0, 1]] = d[f[0, 0]]
        validate_nondegenerate(d, f)
    with pytest.raises(ValueError, match="non-manifold"):
        validate_manifold(torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    with pytest.raises(ValueError, match="orientation"):
        validate_manifold(torch.tensor([[0, 1, 2], [0, 1, 3]]))
    with pytest.raises(ValueError, match="vertices"):
        validate_same_topology(f, f, 10, 11)
    with pytest.raises(ValueError, match="faces"):
        validate_same_topology(f, f[:-1], 42, 42)
    f2 = f.clone()
    f2[3] = f2[3].flip(0)
    with pytest.raises(ValueError, match="face 3"):
        validate_same_topology(f, f2, 42, 42)
    validate_mesh(v, f)  # a good mesh passes


# ------------------------------------------------------------------ io
def test_save_load_roundtrip_keeps_vertex_order(tmp_path):
    v, f = icosphere(1)
    perm = torch.randperm(v.shape[0])
    inv = torch.argsort(perm)
    v2, f2 = v[perm], inv[f]
    # a duplicated, unreferenced vertex must survive (process=False never merges)
    v2 = torch.cat([v2, v2[:1]])
    p = save_mesh(tmp_path / "m.ply", v2, f2)
    lv, lf = load_mesh(p)
    np.testing.assert_allclose(lv.numpy(), v2.numpy(), atol=1e-12)
    assert torch.equal(lf, f2)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind
    both, ff = load_meshes([p, p])
    assert both.shape == (2, v2.shape[0], 3) and torch.equal(ff, f2)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_text("not a mesh")
    with pytest.raises(ValueError):
        load_mesh(tmp_path / "junk.ply")
    a, fa = icosphere(1)
    b, fb = icosphere(2)
    save_mesh(tmp_path / "a.ply", a, fa)
    save_mesh(tmp_path / "b.ply", b, fb)
    with pytest.raises(ValueError, match="do not share topology"):
        load_meshes([tmp_path / "a.ply", tmp_path / "b.ply"])


# ------------------------------------------------------------------ rigid tools
def test_procrustes_recovers_similarity():
    v, _ = icosphere(1)
    x = v * torch.tensor([1.0, 0.6, 0.3], dtype=torch.float64)
    R = random_rotation(1)
    t = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    y = apply_rigid(x, R, t, torch.tensor(1.7, dtype=torch.float64))
    R2, t2, s2 = procrustes(x, y, scale=True)
    assert torch.allclose(R2, R, atol=1e-12) and torch.allclose(t2, t, atol=1e-12)
    assert float(s2) == pytest.approx(1.7, abs=1e-12)
    R3, _, s3 = procrustes(x, apply_rigid(x, R, t))
    assert torch.allclose(R3, R, atol=1e-12) and float(s3) == 1.0
    assert float(torch.det(R3)) == pytest.approx(1.0)


def test_generalized_procrustes_aligns_rigid_copies():
    v, _ = icosphere(1)
    x = v * torch.tensor([1.0, 0.6, 0.3], dtype=torch.float64)
    copies = torch.stack([apply_rigid(x, random_rotation(i), torch.randn(3, dtype=torch.float64)) for i in range(4)])
    aligned, mean = generalized_procrustes(copies)
    assert (aligned - mean).abs().max() < 1e-10


def test_rigid_constraints_and_pivots():
    v, f = icosphere(1)
    x = v * torch.tensor([1.0, 0.6, 0.3], dtype=torch.float64)
    C = rigid_constraints(x, vertex_areas(x, f)).toarray()
    N = rigid_nullspace(x)
    assert C.shape == (6, 3 * x.shape[0])
    assert np.linalg.matrix_rank(C @ N) == 6
    piv = rigid_pivots(x)
    assert len(set(piv.tolist())) == 6
    assert np.linalg.cond(C[:, piv]) < 1e8 and np.linalg.matrix_rank(N[piv]) == 6
    # a rigid motion of the shape is an exact null direction of the translation rows only when
    # it is a translation; rotations about the centroid satisfy the rotation rows' definition
    d = np.random.default_rng(0).standard_normal(3 * x.shape[0])
    d_proj = d - N @ np.linalg.solve(C @ N, C @ d)
    assert np.abs(C @ d_proj).max() < 1e-12


def test_folded_hinges_by_dihedral_angle():
    from shellfit.mesh import folded_hinges, hinge

    f = hinge(0.0)[1]
    hf = build_topology(f).hinge_faces
    # normals at dihedral angle phi have n1 . n2 = cos(phi): folded beyond 120 degrees by default
    batch = torch.stack([hinge(p)[0] for p in (0.0, 1.0, 2.0, 2.5, -2.9)])
    assert folded_hinges(batch, f, hf).reshape(-1).tolist() == [False, False, False, True, True]
    assert folded_hinges(hinge(1.0)[0], f, hf, max_dot=0.6).tolist() == [True]  # cos 1 = 0.54

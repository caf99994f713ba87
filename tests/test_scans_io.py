"""Raw scan input (shellfit.fitting.scans.io, .normals): units, normals, repair, bad files."""
import logging

import numpy as np
import pytest
import trimesh

from shellfit.fitting.scans import (detect_units, estimate_normals, load_scan, load_scans, orient_normals, pca_normals,
                                    scan_files)


def _sphere(sub=3, r=1.0):
    m = trimesh.creation.icosphere(sub, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def _radial_agreement(points, normals):
    u = points - points.mean(0)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", u, normals)


def test_pca_normals_plane_and_rotation_equivariance():
    rng = np.random.default_rng(0)
    p = np.c_[rng.uniform(-1, 1, (300, 2)), np.zeros(300)]
    n = pca_normals(p, k=10)
    np.testing.assert_allclose(np.abs(n[:, 2]), 1.0, atol=1e-9)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    n2 = pca_normals(p @ R.T + 0.3, k=10)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", n2, n @ R.T)), 1.0, atol=1e-9)


def test_estimate_normals_outward_on_sphere_any_order_and_scale():
    v, _ = _sphere(3, r=0.4)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(v))
    n = estimate_normals(v[perm] + [1.0, -2.0, 0.5])
    assert (_radial_agreement(v[perm], n) > 0.95).all()


def test_orientation_does_not_jump_across_a_thin_gap():
    # two facing plates 5 sample spacings apart: each must point away from the other
    g = np.stack(np.meshgrid(np.linspace(0, 1, 30), np.linspace(0, 1, 30)), -1).reshape(-1, 2)
    gap = 5 * (1 / 29)
    p = np.concatenate([np.c_[g, np.zeros(len(g))], np.c_[g, np.full(len(g), gap)]])
    n = estimate_normals(p, k=10)
    assert (n[: len(g), 2] < -0.99).all() and (n[len(g):, 2] > 0.99).all()


def test_orient_normals_follows_reference_where_given():
    v, _ = _sphere(2)
    ref = np.full_like(v, np.nan)
    ref[:5] = -v[:5]                                           # trusted normals pointing inward
    n = orient_normals(v, v.copy(), reference=ref)
    assert (_radial_agreement(v, n) < -0.99).all()


def test_orient_normals_validates():
    v, _ = _sphere(1)
    with pytest.raises(ValueError, match="normals"):
        orient_normals(v, v[:3])
    with pytest.raises(ValueError, match="points"):
        estimate_normals(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="k"):
        pca_normals(v, k=2)


def test_detect_units():
    assert [detect_units(x) for x in (0.5, 1.9, 180.0, 1750.0)] == ["m", "m", "cm", "mm"]
    with pytest.raises(ValueError, match="extent"):
        detect_units(0.0)


def test_point_cloud_mm_detected_with_warning(tmp_path, caplog):
    v, _ = _sphere(3, r=850.0)
    trimesh.PointCloud(v).export(tmp_path / "scan.ply")
    with caplog.at_level(logging.WARNING, logger="shellfit.fitting.scans.io"):
        (scan,) = load_scans(tmp_path)
    assert scan.units == "mm" and scan.faces is None and scan.normals_source == "pca"
    assert any("detected 'mm'" in r.getMessage() for r in caplog.records)
    np.testing.assert_allclose(scan.points, v * 1e-3)       # order kept, scaled to metres
    assert (_radial_agreement(scan.points, scan.normals) > 0.95).all()


def test_given_units_scale_without_warning(tmp_path, caplog):
    v, _ = _sphere(2, r=90.0)
    trimesh.PointCloud(v).export(tmp_path / "a.ply")
    with caplog.at_level(logging.WARNING, logger="shellfit.fitting.scans.io"):
        scan = load_scan(tmp_path / "a.ply", units="cm")
    assert not caplog.records
    np.testing.assert_allclose(scan.points, v * 0.01)


def test_mesh_with_bad_winding_holes_pieces_and_shuffled_vertices(tmp_path):
    v, f = _sphere(3)
    rng = np.random.default_rng(2)
    f = f[rng.random(len(f)) > 0.03]                           # holes
    flip = rng.random(len(f)) < 0.4
    f = np.where(flip[:, None], f[:, ::-1], f)                 # inconsistent winding
    perm = rng.permutation(len(v))                             # unknown vertex order
    inv = np.argsort(perm)
    v, f = v[perm], inv[f]
    piece = trimesh.creation.icosphere(1, radius=0.1)          # a separate small piece
    v2 = np.concatenate([v, np.asarray(piece.vertices) + [2.0, 0, 0]])
    f2 = np.concatenate([f, np.asarray(piece.faces) + len(v)])
    trimesh.Trimesh(v2, f2, process=False).export(tmp_path / "scan.obj")
    scan = load_scan(tmp_path / "scan.obj", units="m")
    assert scan.points.shape == v2.shape and scan.faces.shape == f2.shape
    np.testing.assert_allclose(scan.points, v2, atol=1e-6)
    assert scan.normals_source in ("mesh", "mesh+pca") and scan.repairs
    main = _radial_agreement(scan.points[: len(v)], scan.normals[: len(v)])
    assert (main > 0.9).mean() > 0.99
    small = scan.points[len(v):] - [2.0, 0, 0]
    small /= np.linalg.norm(small, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", small, scan.normals[len(v):]) > 0.5).all()


def test_ply_normals_from_the_file_are_used(tmp_path):
    v, _ = _sphere(2)
    rng = np.random.default_rng(3)
    n = rng.normal(size=v.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    trimesh.PointCloud(v).export(tmp_path / "pc.ply")
    header = "ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\nproperty float z\n" \
             "property float nx\nproperty float ny\nproperty float nz\nend_header\n" % len(v)
    body = "\n".join(" ".join(f"{x:.7f}" for x in row) for row in np.c_[v, n])
    (tmp_path / "pcn.ply").write_text(header + body + "\n")
    scan = load_scan(tmp_path / "pcn.ply", units="m")
    assert scan.normals_source == "file"
    np.testing.assert_allclose(scan.normals, n, atol=1e-5)


def test_obj_point_cloud(tmp_path):
    v, _ = _sphere(2)
    (tmp_path / "pc.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v))
    scan = load_scan(tmp_path / "pc.obj", units="m")
    assert scan.faces is None and len(scan.points) == len(v)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        load_scan(tmp_path / "missing.ply")
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    with pytest.raises(ValueError, match="empty.ply"):
        load_scan(tmp_path / "empty.ply")
    (tmp_path / "junk.ply").write_bytes(b"\x00\x01 this is not a ply file")
    with pytest.raises(ValueError, match="junk.ply"):
        load_scan(tmp_path / "junk.ply")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\n")
    with pytest.raises(ValueError, match="nan.obj.*NaN"):
        load_scan(tmp_path / "nan.obj", units="m")
    with pytest.raises(ValueError, match="units"):
        load_scan(tmp_path / "nan.obj", units="inch")
    empty = tmp_path / "nothing"
    empty.mkdir()
    with pytest.raises(ValueError, match="no .ply/.obj"):
        scan_files(empty)
    with pytest.raises(ValueError, match="at least one"):
        load_scans([])

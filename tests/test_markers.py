"""Marker sets: positions, offsets along normals, transfer to a subdivided copy, label matching."""
import json

import numpy as np
import pytest
import torch
import trimesh

from shellfit.body import BodyModel
from shellfit.body.markers import MarkerSet, load_marker_layout, match_labels, strip_label, vertex_normals
from shellfit.mesh import icosphere


def test_positions_on_vertices_and_offsets_on_sphere():
    v, f = icosphere(2)
    ms = MarkerSet.from_vertices(["a", "b", "c"], [0, 5, 17], f, offsets=0.1)
    p = ms.positions(v, f)
    # a sphere's normal is radial: offset markers sit at radius 1.1 above their vertex
    torch.testing.assert_close(p.norm(dim=-1), torch.full((3,), 1.1, dtype=torch.float64), atol=2e-3, rtol=0)
    ms0 = MarkerSet.from_vertices(["a", "b", "c"], [0, 5, 17], f)
    torch.testing.assert_close(ms0.positions(v, f), v[[0, 5, 17]])
    # batched and differentiable
    vb = v.expand(2, -1, -1).clone().requires_grad_()
    ms.positions(vb, f).sum().backward()
    assert vb.grad.abs().sum() > 0


def test_vertex_normals_sphere():
    v, f = icosphere(2)
    n = vertex_normals(v, f)
    assert (n * v / v.norm(dim=-1, keepdim=True)).sum(-1).min() > 0.99


def test_transfer_to_subdivided_copy_and_moved_copy():
    v, f = icosphere(1)
    rng = np.random.default_rng(0)
    v = v * torch.tensor([1.0, 1.5, 0.7], dtype=torch.float64)  # an ellipsoid (no rotational symmetry)
    ms = MarkerSet.from_vertices([f"m{i}" for i in range(6)], rng.choice(len(v), 6, replace=False), f)
    vs, fs = trimesh.remesh.subdivide(v.numpy(), f.numpy())
    out = ms.transfer(v, f, vs, fs, align="none", icp_iters=0)
    torch.testing.assert_close(out.positions(torch.from_numpy(vs), torch.from_numpy(fs)), ms.positions(v, f),
                               atol=1e-9, rtol=0)
    # moved, rotated and scaled target: rough alignment (given rotation) + ICP recovers the points
    ang = 0.3
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    vt = 2.0 * vs @ R.T + np.array([1.0, -2.0, 0.5])
    out2 = ms.transfer(v, f, vt, fs, rotation=R, icp_iters=20)
    expect = 2.0 * ms.positions(v, f).numpy() @ R.T + np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(out2.positions(torch.from_numpy(vt), torch.from_numpy(fs)).numpy(), expect, atol=1e-3)
    rough = ms.transfer(v, f, vt, fs, rotation=R, icp_iters=0)
    assert np.abs(rough.positions(torch.from_numpy(vt), torch.from_numpy(fs)).numpy() - expect).max() > 1e-2


def test_label_matching():
    assert strip_label("Dance:LFHD") == "LFHD" and strip_label(" RBHD ") == "RBHD"
    m = match_labels(["Subj:LFHD", "Subj:rbhd", "Subj:*12", "C7", "LFHD"], ["C7", "LFHD", "RBHD", "T10"])
    assert m.label_index.tolist() == [0, 1, 3] and m.marker_index.tolist() == [1, 2, 0]
    assert m.unknown == ("*12", "LFHD") and m.missing == ("T10",)


def test_layout_errors(tmp_path):
    p = tmp_path / "layout.json"
    p.write_text(json.dumps({"description": "x", "CMU": {"C7": 3}}))
    assert load_marker_layout(p, "CMU") == {"C7": 3}
    with pytest.raises(ValueError, match="layout"):
        load_marker_layout(p, "MPI")
    with pytest.raises(FileNotFoundError):
        load_marker_layout(tmp_path / "none.json", "CMU")
    with pytest.raises(ValueError, match="vertex_ids"):
        MarkerSet.from_vertices(["a"], [10 ** 6], icosphere(1)[1])
    v, f = icosphere(1)
    ms = MarkerSet.from_vertices(["a"], [0], f)
    assert MarkerSet.from_dict(ms.to_dict()).names == ("a",)
    with pytest.raises(ValueError, match="name"):
        ms.index("zz")


@pytest.mark.data
def test_real_layouts_transfer_to_faust_low_and_default_body(datadir):
    from shellfit.mesh import load_mesh
    layout = datadir / "mocap" / "markers_smpl_topology.json"
    src_v, src_f = load_mesh(datadir / "faust" / "tr_reg_000.ply")
    for name, count in (("CMU", 42), ("MPI", 90)):
        ms = MarkerSet.from_layout(layout, name, src_f)
        assert len(ms) == count
        low_v, low_f = load_mesh(datadir / "faust" / "low_reg_000.ply")
        low = ms.transfer(src_v, src_f, low_v, low_f, align="none", icp_iters=0)
        err = (low.positions(low_v, low_f) - ms.positions(src_v, src_f)).norm(dim=-1)
        assert err.max() < 0.05 and err.median() < 0.015   # decimated surface
    # onto the default (Anny, Z-up) body, posed by a rough fit: FAUST is Y-up
    from shellfit.body.markers import transfer_to_model
    body = BodyModel.default(dtype=torch.float64)
    yz = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    ms = MarkerSet.from_layout(layout, "CMU", src_f)
    on_body = transfer_to_model(ms, src_v, src_f, body, rotation=yz, iters=120)
    assert len(on_body) == 42 and int(on_body.faces.max()) < body.faces.shape[0]
    # the bundled CMU set matches a fresh transfer: same markers, hands on hands (not on the thighs)
    bundled = MarkerSet.default_cmu(offset=0.0)
    assert bundled.names == on_body.names
    rest = body().vertices
    d = (bundled.positions(rest, body.faces) - on_body.positions(rest, body.faces)).norm(dim=-1)
    assert torch.median(d) < 0.03


def test_default_cmu_markers_and_save_load(tmp_path):
    body = BodyModel.default()
    ms = MarkerSet.default_cmu()
    assert len(ms) == 42 and float(ms.offsets[0]) == 0.0095
    p = ms.positions(body().vertices, body.faces)
    assert p.shape == (1, 42, 3) and torch.isfinite(p).all()
    # finger markers sit at the ends of the arms (far from the body axis, Anny is Z-up with X lateral)
    fin = [ms.index("LFIN"), ms.index("RFIN")]
    assert (p[0, fin, 0].abs() > 0.35).all()
    ms.save(tmp_path / "m.npz")
    back = MarkerSet.load(tmp_path / "m.npz")
    assert back.names == ms.names and torch.equal(back.faces, ms.faces)
    with pytest.raises(FileNotFoundError):
        MarkerSet.load(tmp_path / "none.npz")

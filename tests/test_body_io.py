"""Body model files: our npz round trip, fake SMPL npz/pkl (chumpy-free loading), errors."""
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from shellfit.body import BodyModel, load_body_model, save_body_model
try:  # tests/ may or may not be a package
    from .test_body import tiny_arrays
except ImportError:
    from test_body import tiny_arrays


def smpl_dict(a):
    """The tiny model in SMPL's key layout."""
    J = len(a["parents"])
    kt = np.stack([np.where(a["parents"] < 0, 4294967295, a["parents"]), np.arange(J)]).astype(np.int64)
    return dict(v_template=a["v_template"], shapedirs=np.moveaxis(a["shapedirs"], 0, 2),
                posedirs=np.moveaxis(a["posedirs"], 0, 2), J_regressor=a["J_regressor"],
                weights=a["weights"], kintree_table=kt, f=a["faces"].astype(np.uint32))


def _same_output(m1, m2):
    betas = torch.randn(2, 3, dtype=torch.float64)
    pose = 0.5 * torch.randn(2, 4, 3, dtype=torch.float64)
    torch.testing.assert_close(m1(betas, pose).vertices, m2(betas, pose).vertices, atol=1e-12, rtol=0)


@pytest.mark.parametrize("regressor", [True, False])
def test_npz_round_trip(tmp_path, regressor):
    m = BodyModel(**tiny_arrays(regressor=regressor), dtype=torch.float64, meta={"name": "tiny"},
                  joint_names=[f"j{i}" for i in range(5)])
    p = save_body_model(tmp_path / "tiny.npz", m)
    m2 = load_body_model(p, dtype=torch.float64)
    _same_output(m, m2)
    assert m2.meta["name"] == "tiny" and m2.joint_names == m.joint_names and m2.joint_mode == m.joint_mode


def test_fake_smpl_npz(tmp_path):
    a = tiny_arrays()
    np.savez(tmp_path / "smpl.npz", **smpl_dict(a))
    m = load_body_model(tmp_path / "smpl.npz", dtype=torch.float64)
    _same_output(m, BodyModel(**a, dtype=torch.float64))
    assert m.meta["source"] == "smpl"


def _install_fake_chumpy():
    """A throwaway 'chumpy' package whose Ch objects pickle like chumpy's (state dict with 'x')."""
    pkg = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)
            self._dirty_vars = set()

        def __getstate__(self):
            return {"x": self.x, "_dirty_vars": self._dirty_vars}

    class Select(Ch):
        def __getstate__(self):
            return {"a": self.x, "idxs": [0]}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    Select.__module__, Select.__qualname__ = "chumpy.reordering", "Select"
    ch.Ch = Ch
    reo = types.ModuleType("chumpy.reordering")
    reo.Select = Select
    pkg.ch = ch
    sys.modules.update({"chumpy": pkg, "chumpy.ch": ch, "chumpy.reordering": reo})
    return Ch, Select


def _remove_fake_chumpy():
    for k in ("chumpy", "chumpy.ch", "chumpy.reordering"):
        sys.modules.pop(k, None)


def test_fake_smpl_pickle_with_chumpy_loads_without_chumpy(tmp_path):
    a = tiny_arrays()
    d = smpl_dict(a)
    Ch, _ = _install_fake_chumpy()
    try:
        d["shapedirs"] = Ch(d["shapedirs"])
        d["v_template"] = Ch(d["v_template"])
        d["J_regressor"] = sp.csc_matrix(d["J_regressor"])
        with open(tmp_path / "smpl.pkl", "wb") as fh:
            pickle.dump(d, fh, protocol=2)
    finally:
        _remove_fake_chumpy()
    assert "chumpy" not in sys.modules
    m = load_body_model(tmp_path / "smpl.pkl", dtype=torch.float64)
    _same_output(m, BodyModel(**a, dtype=torch.float64))


def test_chumpy_expression_is_reported(tmp_path):
    d = smpl_dict(tiny_arrays())
    _, Select = _install_fake_chumpy()
    try:
        d["shapedirs"] = Select(d["shapedirs"])
        with open(tmp_path / "smpl.pkl", "wb") as fh:
            pickle.dump(d, fh, protocol=2)
    finally:
        _remove_fake_chumpy()
    with pytest.raises(ValueError, match="shapedirs"):
        load_body_model(tmp_path / "smpl.pkl")


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_body_model(tmp_path / "none.npz")
    d = smpl_dict(tiny_arrays())
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in d.items() if k != "kintree_table"})
    with pytest.raises(ValueError, match="kintree_table"):
        load_body_model(tmp_path / "missing.npz")
    np.savez(tmp_path / "shape.npz", **dict(d, shapedirs=d["shapedirs"][:5]))
    with pytest.raises(ValueError, match="shapedirs"):
        load_body_model(tmp_path / "shape.npz")
    np.savez(tmp_path / "weights.npz", **dict(d, weights=d["weights"][:, :2]))
    with pytest.raises(ValueError, match="weights"):
        load_body_model(tmp_path / "weights.npz")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="junk.pkl"):
        load_body_model(tmp_path / "junk.pkl")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="junk.npz"):
        load_body_model(tmp_path / "junk.npz")
    (tmp_path / "x.obj").write_text("")
    with pytest.raises(ValueError, match="path"):
        load_body_model(tmp_path / "x.obj")
    np.savez(tmp_path / "fmt.npz", format=np.asarray("other-format"), v_template=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="format"):
        load_body_model(tmp_path / "fmt.npz")

"""Small random body models for the body tests (not a test module)."""
import numpy as np
import torch

from shellfit.body import BodyModel


def tiny_arrays(V=24, J=5, K=3, posedirs=True, regressor=True, seed=0, k_sparse=None):
    rng = np.random.default_rng(seed)
    parents = np.array([-1, 0, 1, 1, 3][:J] + list(range(4, J - 1)))[:J]
    verts = rng.normal(size=(V, 3))
    faces = np.stack([np.arange(V - 2), np.arange(1, V - 1), np.arange(2, V)], 1)
    w = rng.random((V, J)) ** 3
    if k_sparse is not None:  # keep the k largest
        cut = np.sort(w, 1)[:, -k_sparse][:, None]
        w = np.where(w >= cut, w, 0.0)
    w /= w.sum(1, keepdims=True)
    out = dict(v_template=verts, faces=faces, parents=parents, weights=w,
               shapedirs=0.1 * rng.normal(size=(K, V, 3)))
    if regressor:
        reg = rng.random((J, V))
        out["J_regressor"] = reg / reg.sum(1, keepdims=True)
    else:
        out["joint_template"] = rng.normal(size=(J, 3))
        out["joint_shapedirs"] = 0.1 * rng.normal(size=(K, J, 3))
    if posedirs:
        out["posedirs"] = 0.01 * rng.normal(size=(9 * (J - 1), V, 3))
    return out


def tiny_model(dtype=torch.float64, **kw):
    skinning = kw.pop("skinning", "lbs")
    return BodyModel(**tiny_arrays(**kw), dtype=dtype, skinning=skinning)

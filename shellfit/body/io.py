r"""Reading and writing body model files, as plain arrays.

This module deals in numpy arrays only and never builds a model: :meth:`shellfit.body.BodyModel.from_file`
(and :func:`shellfit.body.load_body_model`) are built on :func:`read_model_arrays`.

Two families of files are read, given by path (nothing downloads):

**Our format** (``.npz``, ``format = "shellfit-body-1"``), arrays by key:

==================  ==================  =====================================================
key                 shape / dtype       meaning
==================  ==================  =====================================================
format              str                 ``"shellfit-body-1"``
v_template          (V, 3) float        template (rest) vertices, metres
faces               (F, 3) int          triangles
parents             (J,) int            kinematic tree, ``parents[0] = -1``
weights             (V, J) or (V, k)    skinning weights (dense, or sparse with skin_indices)
skin_indices        (V, k) int          optional: bone of each sparse weight
shapedirs           (V, 3, K) float     optional: shape blend shapes (SMPL layout)
J_regressor         (J, V) float        joints regressed from the shaped vertices, or
joint_template      (J, 3) float        blend-shaped joints ``joint_template +``
joint_shapedirs     (J, 3, K) float     ``joint_shapedirs @ betas``
posedirs            (V, 3, 9(J-1))      optional: pose correctives driven by vec(R - I)
joint_names         (J,) str            optional
beta_names          (K,) str            optional
meta                str (JSON)          optional: name, units, licence, pose convention...
anny_*              arrays              optional extras (see :mod:`shellfit.body.anny`)
==================  ==================  =====================================================

**SMPL / SMPL-H files** (``.npz`` or ``.pkl``) with keys ``v_template, shapedirs, posedirs,
J_regressor, weights, kintree_table, f``. Pickles written with chumpy arrays are read *without*
chumpy: a restricted unpickler maps chumpy classes to a stub from which the stored array is
recovered, and scipy sparse matrices are densified.
"""
from __future__ import annotations

import json
import logging
import pickle
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "save_body_model",
    "read_model_arrays",
    "read_smpl_arrays",
    "validate_model_arrays",
]

log = logging.getLogger(__name__)

FORMAT = "shellfit-body-1"
SMPL_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")


# ---------------------------------------------------------------------------------- validation
def _dense(x):
    if x is None:
        return None
    if hasattr(x, "toarray"):  # scipy sparse
        return np.asarray(x.toarray())
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _check_shape(name, arr, shape):
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")


def validate_model_arrays(a: dict) -> dict:
    """Check (and densify) the arrays of a body model; raise ``ValueError`` naming the key.

    Parameters
    ----------
    a : dict
        Keys as in :class:`shellfit.body.BodyModel` (``shapedirs`` as ``(K, V, 3)``).

    Returns
    -------
    dict of numpy arrays (None for absent optional keys)

    Examples
    --------
    >>> a = dict(v_template=np.zeros((3, 3)), faces=[[0, 1, 2]], parents=[-1], weights=np.ones((3, 1)),
    ...          J_regressor=np.full((1, 3), 1 / 3))
    >>> validate_model_arrays(a)["parents"].tolist()
    [-1]
    >>> validate_model_arrays(dict(a, weights=np.ones((3, 2))))
    Traceback (most recent call last):
    ...
    ValueError: weights: expected shape (3, 1), got (3, 2)
    """
    out = {k: _dense(a.get(k)) for k in ("v_template", "faces", "parents", "weights", "shapedirs", "skin_indices",
                                          "J_regressor", "joint_template", "joint_shapedirs", "posedirs")}
    for k in ("v_template", "faces", "parents", "weights"):
        if out[k] is None:
            raise ValueError(f"{k}: missing (required)")
    _check_shape("v_template", out["v_template"], (None, 3))
    V = out["v_template"].shape[0]
    _check_shape("faces", out["faces"], (None, 3))
    if out["faces"].size and (out["faces"].min() < 0 or out["faces"].max() >= V):
        raise ValueError(f"faces: indices must lie in [0, {V}), got [{out['faces'].min()}, {out['faces'].max()}]")
    parents = out["parents"].astype(np.int64).reshape(-1)
    out["parents"] = parents
    J = len(parents)
    if out["skin_indices"] is not None:
        _check_shape("skin_indices", out["skin_indices"], (V, None))
        _check_shape("weights", out["weights"], (V, out["skin_indices"].shape[1]))
        if out["skin_indices"].min() < 0 or out["skin_indices"].max() >= J:
            raise ValueError(f"skin_indices: must lie in [0, {J})")
    else:
        _check_shape("weights", out["weights"], (V, J))
    if out["shapedirs"] is not None:
        _check_shape("shapedirs", out["shapedirs"], (None, V, 3))
    K = 0 if out["shapedirs"] is None else out["shapedirs"].shape[0]
    if out["J_regressor"] is not None:
        _check_shape("J_regressor", out["J_regressor"], (J, V))
    elif out["joint_template"] is not None:
        _check_shape("joint_template", out["joint_template"], (J, 3))
        if out["joint_shapedirs"] is not None:
            _check_shape("joint_shapedirs", out["joint_shapedirs"], (K, J, 3))
        elif K:
            raise ValueError("joint_shapedirs: missing (required with joint_template and shapedirs)")
    else:
        raise ValueError("J_regressor: missing (give J_regressor or joint_template + joint_shapedirs)")
    if out["posedirs"] is not None:
        _check_shape("posedirs", out["posedirs"], (9 * (J - 1), V, 3))
    return out


# ---------------------------------------------------------------------------------- chumpy-free pickle
class _ChumpyStub:
    """Stands in for any chumpy class while unpickling; keeps the pickled state."""

    def __init__(self, *args, **kwargs):
        self._state = {}

    def __setstate__(self, state):
        self._state = state if isinstance(state, dict) else {"_raw": state}

    def to_array(self, name: str) -> np.ndarray:
        st = self._state
        if "x" in st:
            return np.asarray(st["x"])
        raise ValueError(f"{name}: a chumpy expression ({sorted(st)[:5]}) that is not a plain array; "
                         "re-save the model with numpy arrays")


class _NoChumpyUnpickler(pickle.Unpickler):
    """An unpickler that resolves ``chumpy.*`` classes to :class:`_ChumpyStub`."""

    def find_class(self, module, name):
        if module.split(".")[0] == "chumpy":
            return _ChumpyStub
        return super().find_class(module, name)


def _unstub(name, x):
    if isinstance(x, _ChumpyStub):
        return x.to_array(name)
    return x


def _read_pickle(path: Path) -> dict:
    with open(path, "rb") as fh:
        try:
            d = _NoChumpyUnpickler(fh, encoding="latin1").load()
        except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ModuleNotFoundError) as exc:
            raise ValueError(f"{path}: not a readable model pickle ({exc})") from exc
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a pickled dict of arrays, got {type(d).__name__}")
    return {k: _unstub(k, v) for k, v in d.items()}


def _read_raw(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"body model file not found: {path}")
    if path.suffix == ".pkl":
        return _read_pickle(path)
    if path.suffix == ".npz":
        import zipfile
        if not zipfile.is_zipfile(path):
            raise ValueError(f"{path}: not a readable .npz file (not a zip archive)")
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError:
            # SMPL .npz exports sometimes hold object arrays (e.g. a sparse J_regressor)
            try:
                with np.load(path, allow_pickle=True) as z:
                    return {k: (z[k].item() if z[k].dtype == object and z[k].shape == () else z[k])
                            for k in z.files}
            except (pickle.UnpicklingError, OSError, EOFError) as exc:
                raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc
        except (OSError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: not a readable .npz file ({exc})") from exc
    raise ValueError(f"path: expected a .npz or .pkl body model, got {path.name!r}")


def read_smpl_arrays(raw: dict, source: str = "model") -> dict:
    """Convert SMPL/SMPL-H keys to the :class:`BodyModel` keyword arguments.

    Parameters
    ----------
    raw : dict
        ``v_template (V,3), shapedirs (V,3,K), posedirs (V,3,P), J_regressor (J,V),
        weights (V,J), kintree_table (2,J), f (F,3)``; ``posedirs`` is optional.
    source : str
        Used in error messages.

    Returns
    -------
    dict

    Examples
    --------
    >>> raw = dict(v_template=np.zeros((3, 3)), shapedirs=np.zeros((3, 3, 2)), J_regressor=np.full((1, 3), 1 / 3),
    ...            weights=np.ones((3, 1)), kintree_table=np.array([[4294967295], [0]]), f=np.array([[0, 1, 2]]))
    >>> kw = read_smpl_arrays(raw)
    >>> kw["shapedirs"].shape, kw["parents"].tolist()
    ((2, 3, 3), [-1])
    """
    missing = [k for k in SMPL_KEYS if k not in raw]
    if missing:
        raise ValueError(f"{source}: missing SMPL key(s) {missing}; expected {list(SMPL_KEYS)}")
    v = _dense(raw["v_template"]).astype(np.float64)
    sd = _dense(raw["shapedirs"]).astype(np.float64)
    if sd.ndim != 3 or sd.shape[:2] != v.shape:
        raise ValueError(f"shapedirs: expected shape ({v.shape[0]}, 3, K), got {tuple(sd.shape)}")
    kt = _dense(raw["kintree_table"]).astype(np.int64)
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise ValueError(f"kintree_table: expected shape (2, J), got {tuple(kt.shape)}")
    parents = kt[0].copy()
    parents[0] = -1
    parents[parents >= kt.shape[1]] = -1
    out = dict(v_template=v, faces=_dense(raw["f"]).astype(np.int64), parents=parents,
               weights=_dense(raw["weights"]).astype(np.float64), shapedirs=np.moveaxis(sd, 2, 0),
               J_regressor=_dense(raw["J_regressor"]).astype(np.float64))
    if raw.get("posedirs") is not None:
        pd = _dense(raw["posedirs"]).astype(np.float64)
        if pd.ndim != 3 or pd.shape[:2] != v.shape:
            raise ValueError(f"posedirs: expected shape ({v.shape[0]}, 3, P), got {tuple(pd.shape)}")
        out["posedirs"] = np.moveaxis(pd, 2, 0)
    return out


def read_model_arrays(path) -> tuple[dict, dict, dict]:
    """Read a body model file into ``(kwargs, meta, extras)``.

    Parameters
    ----------
    path : str or Path
        Our ``.npz`` format, or an SMPL/SMPL-H ``.npz``/``.pkl``.

    Returns
    -------
    kwargs : dict
        Arrays for :class:`BodyModel` (``shapedirs`` as ``(K, V, 3)``).
    meta : dict
    extras : dict
        ``anny_*`` arrays of an exported Anny model.

    Examples
    --------
    >>> from shellfit.body.model import DEFAULT_MODEL_PATH
    >>> kw, meta, extras = read_model_arrays(DEFAULT_MODEL_PATH)
    >>> kw["v_template"].shape
    (1229, 3)
    """
    raw = _read_raw(path)
    if "format" in raw:
        fmt = str(np.asarray(raw["format"]))
        if fmt != FORMAT:
            raise ValueError(f"{path}: unsupported body model format {fmt!r}, expected {FORMAT!r}")
        missing = [k for k in ("v_template", "faces", "parents", "weights") if k not in raw]
        if missing:
            raise ValueError(f"{path}: missing key(s) {missing}")
        kw = {k: raw.get(k) for k in ("v_template", "faces", "parents", "weights", "skin_indices",
                                       "J_regressor", "joint_template", "posedirs")}
        if "shapedirs" in raw:
            _check_shape("shapedirs", np.asarray(raw["shapedirs"]), (np.asarray(raw["v_template"]).shape[0], 3, None))
            kw["shapedirs"] = np.moveaxis(raw["shapedirs"], 2, 0)
        if "joint_shapedirs" in raw:
            kw["joint_shapedirs"] = np.moveaxis(raw["joint_shapedirs"], 2, 0)
        if kw.get("posedirs") is not None:
            kw["posedirs"] = np.moveaxis(kw["posedirs"], 2, 0)
        for k in ("joint_names", "beta_names"):
            if k in raw:
                kw[k] = [str(s) for s in raw[k]]
        meta = json.loads(str(raw["meta"])) if "meta" in raw else {}
        extras = {k: raw[k] for k in raw if k.startswith("anny_")}
        return kw, meta, extras
    kw = read_smpl_arrays(raw, source=str(path))
    meta = {"source": "smpl", "path": str(path)}
    return kw, meta, {}


def save_body_model(path, model_or_arrays, compressed: bool = True) -> Path:
    """Write a model in our ``.npz`` format (atomically).

    Parameters
    ----------
    path : str or Path
        Destination, ending in ``.npz``.
    model_or_arrays : dict or BodyModel
        A dict in the file layout (see the module docstring), or any object with a
        ``to_arrays()`` method giving one (:meth:`shellfit.body.BodyModel.to_arrays`).
    compressed : bool

    Returns
    -------
    Path
        The model file written.

    Examples
    --------
    >>> import os, tempfile
    >>> a = dict(v_template=np.zeros((3, 3)), faces=np.array([[0, 1, 2]]), parents=np.array([-1]),
    ...          weights=np.ones((3, 1)), J_regressor=np.full((1, 3), 1 / 3))
    >>> with tempfile.TemporaryDirectory() as d:
    ...     kw, meta, _ = read_model_arrays(save_body_model(os.path.join(d, "m.npz"), dict(a, meta={"name": "tri"})))
    >>> meta
    {'name': 'tri'}
    """
    from shellfit.mesh.io import atomic_path
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {path.name!r}")
    if isinstance(model_or_arrays, dict):
        arrays = model_or_arrays
    elif hasattr(model_or_arrays, "to_arrays"):
        arrays = model_or_arrays.to_arrays()
    else:
        raise ValueError(f"model_or_arrays: expected a dict of arrays or a BodyModel, "
                         f"got {type(model_or_arrays).__name__}")
    arrays = dict(arrays)
    arrays.setdefault("format", np.asarray(FORMAT))
    if isinstance(arrays.get("meta"), dict):
        arrays["meta"] = np.asarray(json.dumps(arrays["meta"]))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return path

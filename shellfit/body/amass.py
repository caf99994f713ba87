r"""Motion files in the AMASS layout (``.npz`` of arrays; Mahmood et al., "AMASS: Archive of Motion
Capture as Surface Shapes", ICCV 2019).

==================  ===============  ==========================================================
key                 shape / dtype    meaning
==================  ===============  ==========================================================
poses               (T, 3J) float    axis-angle local rotations of all ``J`` joints, root first
                                     (SMPL-H files: ``J = 52``, 156 columns)
trans               (T, 3) float     root translation (metres), ``transl`` of the body layer
betas               (K,) float       shape coefficients of the subject
mocap_framerate     () float         frames per second (newer AMASS files: ``mocap_frame_rate``)
gender              () str           ``"male"``, ``"female"`` or ``"neutral"``
surface_model_type  () str           model id (e.g. ``"smplh"``, ``"anny_lowres"``); optional
root_orient         (T, 3) float     ``poses[:, :3]`` (written for readers of the newer layout)
pose_body           (T, 3(J-1))      ``poses[:, 3:]``
==================  ===============  ==========================================================

Any further arrays (e.g. fitted marker placements, residuals) are stored under their own keys and
read back in :attr:`AmassMotion.extras`. Files are read without pickle.
"""
from __future__ import annotations

import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shellfit.mesh.io import atomic_path

__all__ = ["AmassMotion", "save_amass", "load_amass"]

log = logging.getLogger(__name__)

_RESERVED = ("poses", "trans", "betas", "mocap_framerate", "mocap_frame_rate", "gender", "surface_model_type",
             "root_orient", "pose_body")


@dataclass(frozen=True)
class AmassMotion:
    """One motion in the AMASS layout (see the module table).

    Attributes
    ----------
    poses : (T, 3J) float64 array
    trans : (T, 3) float64 array
    betas : (K,) float64 array
    mocap_framerate : float
    gender : str
    surface_model_type : str
    extras : dict of arrays
    """

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    mocap_framerate: float
    gender: str = "neutral"
    surface_model_type: str = ""
    extras: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def body_inputs(self) -> dict:
        """Keyword arguments of :meth:`shellfit.body.BodyModel.forward` (numpy, float64):
        ``betas (1, K)``, ``pose (T, J, 3)`` axis-angle root first, ``transl (T, 3)``."""
        return {"betas": self.betas[None], "pose": self.poses.reshape(self.num_frames, -1, 3),
                "transl": self.trans, "pose_repr": "axis_angle"}


def _array(x, name):
    if hasattr(x, "detach"):                                   # torch tensors, without importing torch
        x = x.detach().cpu().numpy()
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a float array, got {type(x).__name__}") from exc
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
    return a


def _text(x) -> str:
    """A stored string: numpy str or bytes scalar (AMASS files hold either)."""
    x = np.asarray(x).reshape(-1)[0] if np.asarray(x).size else ""
    return x.decode() if isinstance(x, (bytes, np.bytes_)) else str(x)


def save_amass(path, poses, trans, betas, mocap_framerate: float, gender: str = "neutral",
               surface_model_type: str = "", extras: dict | None = None, compressed: bool = True) -> Path:
    """Write a motion in the AMASS ``.npz`` layout (atomically).

    Parameters
    ----------
    path : str or Path
        Destination ending in ``.npz``.
    poses : (T, 3J) or (T, J, 3) float array or tensor
        Axis-angle local rotations of all joints, root first.
    trans : (T, 3) float array or tensor
    betas : (K,) or (1, K) float array or tensor
    mocap_framerate : float
        Frames per second, > 0.
    gender : str
    surface_model_type : str
        Model id, e.g. the body model file's name.
    extras : dict of arrays or None
        Further arrays, under keys not in the table.
    compressed : bool

    Returns
    -------
    Path
        The motion file written.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = save_amass(os.path.join(d, "fit.npz"), np.zeros((4, 72)), np.zeros((4, 3)), np.zeros(10), 120.0)
    ...     m = load_amass(p)
    >>> m.poses.shape, m.mocap_framerate, m.gender
    ((4, 72), 120.0, 'neutral')
    """
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path: expected a .npz file name, got {path.name!r}")
    poses = _array(poses, "poses")
    if poses.ndim == 3 and poses.shape[-1] == 3:
        poses = poses.reshape(poses.shape[0], -1)
    if poses.ndim != 2 or poses.shape[1] % 3 or poses.shape[1] == 0:
        raise ValueError(f"poses: expected shape (T, 3J) or (T, J, 3), got {tuple(poses.shape)}")
    T = poses.shape[0]
    trans = _array(trans, "trans")
    if trans.shape != (T, 3):
        raise ValueError(f"trans: expected shape ({T}, 3), got {tuple(trans.shape)}")
    betas = _array(betas, "betas")
    if betas.ndim == 2 and betas.shape[0] == 1:
        betas = betas[0]
    if betas.ndim != 1:
        raise ValueError(f"betas: expected shape (K,) or (1, K), got {tuple(betas.shape)}")
    fps = float(mocap_framerate)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"mocap_framerate: expected a positive frame rate, got {mocap_framerate!r}")
    if not isinstance(gender, str) or not isinstance(surface_model_type, str):
        raise ValueError(f"gender/surface_model_type: expected strings, got {type(gender).__name__}, "
                         f"{type(surface_model_type).__name__}")
    arrays = {"poses": poses, "trans": trans, "betas": betas, "mocap_framerate": np.asarray(fps),
              "gender": np.asarray(gender), "surface_model_type": np.asarray(surface_model_type),
              "root_orient": poses[:, :3], "pose_body": poses[:, 3:]}
    for k, v in (extras or {}).items():
        if k in _RESERVED:
            raise ValueError(f"extras: key {k!r} is reserved by the AMASS layout")
        a = np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v)
        if a.dtype == object:
            raise ValueError(f"extras: {k!r} is not a plain array (dtype object)")
        arrays[str(k)] = a
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return path


def load_amass(path) -> AmassMotion:
    """Read an AMASS-layout ``.npz`` (ours, or an AMASS release file; no pickle).

    ``poses`` is taken from ``poses``, or assembled from ``root_orient``, ``pose_body`` and
    ``pose_hand`` when only those are present; the frame rate from ``mocap_framerate`` or
    ``mocap_frame_rate``.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    AmassMotion
        ``poses``, ``trans`` and ``betas`` as float64 arrays; keys outside the layout in ``extras``.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = save_amass(os.path.join(d, "m.npz"), np.zeros((2, 6)), np.zeros((2, 3)), [0.5], 30, gender="male")
    ...     m = load_amass(p)
    >>> m.num_frames, m.betas.tolist(), m.gender
    (2, [0.5], 'male')
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion file not found: {path}")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a readable .npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = {k: z[k] for k in z.files}
    except ValueError as exc:
        raise ValueError(f"{path}: holds object arrays; re-save it with plain arrays ({exc})") from exc
    if "poses" in raw:
        poses = np.asarray(raw["poses"], dtype=np.float64)
    elif "root_orient" in raw and "pose_body" in raw:
        parts = [raw["root_orient"], raw["pose_body"]] + ([raw["pose_hand"]] if "pose_hand" in raw else [])
        poses = np.concatenate([np.asarray(p, dtype=np.float64) for p in parts], 1)
    else:
        raise ValueError(f"{path}: missing key 'poses' (or 'root_orient' + 'pose_body')")
    for k in ("trans", "betas"):
        if k not in raw:
            raise ValueError(f"{path}: missing key {k!r}")
    fps_key = "mocap_framerate" if "mocap_framerate" in raw else "mocap_frame_rate"
    if fps_key not in raw:
        raise ValueError(f"{path}: missing key 'mocap_framerate'")
    trans = np.asarray(raw["trans"], dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] % 3 or trans.shape != (poses.shape[0], 3):
        raise ValueError(f"{path}: poses {tuple(poses.shape)} and trans {tuple(trans.shape)} are not "
                         f"(T, 3J) and (T, 3)")
    return AmassMotion(poses=poses, trans=trans, betas=np.asarray(raw["betas"], dtype=np.float64).reshape(-1),
                       mocap_framerate=float(raw[fps_key]), gender=_text(raw.get("gender", "neutral")),
                       surface_model_type=_text(raw.get("surface_model_type", "")),
                       extras={k: v for k, v in raw.items() if k not in _RESERVED and k != "pose_hand"})

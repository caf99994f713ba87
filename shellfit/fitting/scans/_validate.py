"""Argument checks shared by the scan modules (ValueError naming the argument)."""
from __future__ import annotations

import numpy as np


def as_points(x, name: str = "points", min_points: int = 1) -> np.ndarray:
    """A finite ``(N, 3)`` float64 array with ``N >= min_points`` from an array or tensor."""
    a = np.asarray(x.detach().cpu().numpy() if hasattr(x, "detach") else x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {tuple(a.shape)}")
    if len(a) < min_points:
        raise ValueError(f"{name}: expected at least {min_points} points, got {len(a)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or Inf coordinates")
    return np.ascontiguousarray(a)


def up_axis(up) -> int:
    """The up axis ``up`` (0, 1 or 2) as an int."""
    if up not in (0, 1, 2):
        raise ValueError(f"up: expected 0, 1 or 2, got {up!r}")
    return int(up)


def as_faces(f, num_verts: int, name: str = "faces") -> np.ndarray:
    """A non-empty integer ``(F, 3)`` int64 array of indices in ``[0, num_verts)``."""
    a = np.asarray(f.detach().cpu().numpy() if hasattr(f, "detach") else f)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name}: expected a non-empty integer array of shape (F, 3), got {tuple(a.shape)} {a.dtype}")
    if a.min() < 0 or a.max() >= num_verts:
        raise ValueError(f"{name}: indices must lie in [0, {num_verts}), got [{int(a.min())}, {int(a.max())}]")
    return np.ascontiguousarray(a, dtype=np.int64)


def vertex_normals_np(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (:func:`shellfit.mesh.vertex_normals`) as a float64 array."""
    import torch

    from shellfit.mesh.geometry import vertex_normals

    return vertex_normals(torch.as_tensor(np.asarray(verts, dtype=np.float64)),
                          torch.as_tensor(np.asarray(faces, dtype=np.int64))).numpy()

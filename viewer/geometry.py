"""Small numpy geometry for rendering: validation, vertex normals, marker spheres, line tubes."""
from __future__ import annotations

import numpy as np

__all__ = ["validate_mesh_arrays", "validate_points", "vertex_normals", "vertex_face_incidence",
           "face_normals_unnormalised", "spheres", "tubes"]


def _to_numpy(x, name: str) -> np.ndarray:
    """Arrays, lists or torch tensors (detached, on CPU) as numpy."""
    if hasattr(x, "detach") and hasattr(x, "cpu"):  # torch tensor, without importing torch
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be array-like, got {type(x).__name__}") from exc


def validate_points(points, name: str = "points") -> np.ndarray:
    """``points`` as an ``(N, 3)`` float64 array (N may be 0); NaN rows are kept."""
    p = _to_numpy(points, name)
    if p.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got dtype {p.dtype}")
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p.astype(np.float64)


def validate_mesh_arrays(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check and convert a mesh.

    Parameters
    ----------
    verts : (V, 3) float array (numpy, list or torch tensor)
    faces : (F, 3) int array with indices in [0, V)

    Returns
    -------
    verts : (V, 3) float64 ndarray
    faces : (F, 3) int64 ndarray
    """
    v = validate_points(verts, "verts")
    if v.shape[0] == 0:
        raise ValueError("verts must have at least one vertex, got shape (0, 3)")
    if not np.all(np.isfinite(v)):
        raise ValueError("verts contains NaN or inf")
    f = _to_numpy(faces, "faces")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.dtype.kind not in "iu":
        if f.dtype.kind == "f" and f.size and np.all(f == np.round(f)):
            f = f.astype(np.int64)
        elif f.size:
            raise ValueError(f"faces must hold integer indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise ValueError(f"faces indices must lie in [0, {v.shape[0]}), got range "
                         f"[{f.min()}, {f.max()}]")
    return v, f


def face_normals_unnormalised(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(v1 - v0) x (v2 - v0)`` per face, ``(F, 3)``: twice the area times the unit normal."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    a, b = v1 - v0, v2 - v0
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                     a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def vertex_face_incidence(faces: np.ndarray, n_verts: int):
    """Sparse ``(V, F)`` matrix with a 1 where vertex ``i`` is a corner of face ``j``."""
    import scipy.sparse as sp
    n_faces = len(faces)
    rows = faces.reshape(-1)
    cols = np.repeat(np.arange(n_faces), 3)
    return sp.csr_matrix((np.ones(len(rows), dtype=np.float32), (rows, cols)), shape=(n_verts, n_faces))


def vertex_normals(verts: np.ndarray, faces: np.ndarray, incidence=None) -> np.ndarray:
    """Area-weighted unit vertex normals (smooth shading).

    Parameters
    ----------
    verts : (V, 3) float ndarray
    faces : (F, 3) int ndarray
    incidence : (V, F) sparse matrix, optional
        :func:`vertex_face_incidence` of ``faces``, to reuse across frames of one topology.

    Returns
    -------
    (V, 3) float32 ndarray; isolated vertices get ``(0, 0, 1)``.
    """
    fn = face_normals_unnormalised(np.asarray(verts, dtype=np.float32), faces)  # (F, 3)
    if incidence is None:
        incidence = vertex_face_incidence(faces, len(verts))
    n = np.asarray(incidence @ fn, dtype=np.float32)  # (V, 3) sum over incident faces
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    ok = norm[:, 0] > 0
    out = np.zeros_like(n)
    out[:, 2] = 1.0
    out[ok] = n[ok] / norm[ok]
    return out


def _icosphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5 ** 0.5) / 2.0
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(subdivisions):  # split every edge once, sharing midpoints
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mids = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoint of edges 01, 12, 20
        v = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = mids[:, 0], mids[:, 1], mids[:, 2]
        f = np.concatenate([np.stack([a, m01, m20], 1), np.stack([b, m12, m01], 1),
                            np.stack([c, m20, m12], 1), np.stack([m01, m12, m20], 1)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v, f


_UNIT_SPHERE = _icosphere(2)


def spheres(centers: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One merged mesh of small spheres.

    Parameters
    ----------
    centers : (N, 3) float ndarray
    radius : float

    Returns
    -------
    verts : (N * S, 3) float32, faces : (N * T, 3) int64, normals : (N * S, 3) float32
        with ``S, T`` the vertex and face counts of one sphere (sphere ``i`` owns rows
        ``i*S:(i+1)*S``).
    """
    uv, uf = _UNIT_SPHERE
    n, s = len(centers), len(uv)
    verts = (centers[:, None, :] + radius * uv[None]).reshape(-1, 3)
    faces = (uf[None] + s * np.arange(n)[:, None, None]).reshape(-1, 3)
    normals = np.broadcast_to(uv, (n, s, 3)).reshape(-1, 3)
    return verts.astype(np.float32), faces.astype(np.int64), normals.astype(np.float32)


def tubes(starts: np.ndarray, ends: np.ndarray, radius: float, sides: int = 8):
    """One merged mesh of open cylinders from ``starts[i]`` to ``ends[i]`` (line segments).

    Parameters
    ----------
    starts, ends : (N, 3) float ndarray
    radius : float
    sides : int

    Returns
    -------
    verts : (N * 2 * sides, 3) float32, faces : (N * 2 * sides, 3) int64,
    normals : (N * 2 * sides, 3) float32
    """
    axis = ends - starts  # (N, 3)
    length = np.linalg.norm(axis, axis=1, keepdims=True)
    keep = length[:, 0] > 0
    starts, ends, axis, length = starts[keep], ends[keep], axis[keep], length[keep]
    n = len(starts)
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32)
    a = axis / length
    helper = np.where(np.abs(a[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(a, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(a, u)
    ang = 2 * np.pi * np.arange(sides) / sides
    ring = np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * w[:, None]
    verts = np.concatenate([starts[:, None] + radius * ring, ends[:, None] + radius * ring], axis=1)
    normals = np.concatenate([ring, ring], axis=1)
    k = np.arange(sides)
    k1 = (k + 1) % sides
    quad = np.concatenate([np.stack([k, k1, sides + k1], 1), np.stack([k, sides + k1, sides + k], 1)])
    faces = quad[None] + (2 * sides) * np.arange(n)[:, None, None]
    return (verts.reshape(-1, 3).astype(np.float32), faces.reshape(-1, 3).astype(np.int64),
            normals.reshape(-1, 3).astype(np.float32))

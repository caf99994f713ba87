"""Small procedural meshes for tests, benchmarks and the demo (no files, no downloads)."""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["icosphere", "sphere_pair", "grid", "cylinder", "bend_cylinder", "single_triangle", "hinge"]


def icosphere(subdivisions: int = 2, radius: float = 1.0, dtype=torch.float64):
    """Unit icosphere (outward-oriented faces): ``10 * 4**s + 2`` vertices.

    Returns ``(verts (V, 3), faces (F, 3))``.

    Examples
    --------
    >>> from shellfit.mesh import icosphere
    >>> verts, faces = icosphere(1)
    >>> tuple(verts.shape), tuple(faces.shape)
    ((42, 3), (80, 3))
    """
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.as_tensor(np.asarray(m.vertices), dtype=dtype), torch.as_tensor(np.asarray(m.faces), dtype=torch.long)


def sphere_pair(subdivisions: int = 1, stretch: float = 1.3, dtype=torch.float64):
    """An icosphere and a copy stretched by ``stretch`` along z: the smallest non-trivial shell pair
    (both membrane and bending terms are active), used by the examples of the geodesic calculus.

    Returns ``(verts (V, 3), stretched (V, 3), faces (F, 3))``.

    Examples
    --------
    >>> from shellfit.mesh import sphere_pair
    >>> verts, end, faces = sphere_pair()
    >>> tuple(end.shape), float(end[:, 2].max() / verts[:, 2].max())
    ((42, 3), 1.3)
    """
    verts, faces = icosphere(subdivisions, dtype=dtype)
    scale = torch.tensor([1.0, 1.0, stretch], dtype=dtype)
    return verts, verts * scale, faces


def grid(nx: int = 5, ny: int = 5, size: tuple[float, float] = (1.0, 1.0), dtype=torch.float64):
    """Flat regular triangulated grid in the z = 0 plane with ``nx * ny`` vertices, normals +z.

    Examples
    --------
    >>> from shellfit.mesh import grid
    >>> verts, faces = grid(3, 4)
    >>> tuple(verts.shape), tuple(faces.shape), float(verts[:, 2].abs().max())
    ((12, 3), (12, 3), 0.0)
    """
    xs = torch.linspace(0, size[0], nx, dtype=dtype)
    ys = torch.linspace(0, size[1], ny, dtype=dtype)
    X, Y = torch.meshgrid(xs, ys, indexing="ij")
    verts = torch.stack([X, Y, torch.zeros_like(X)], -1).reshape(-1, 3)
    idx = torch.arange(nx * ny).reshape(nx, ny)
    a, b = idx[:-1, :-1].reshape(-1), idx[1:, :-1].reshape(-1)
    c, d = idx[1:, 1:].reshape(-1), idx[:-1, 1:].reshape(-1)
    faces = torch.cat([torch.stack([a, b, c], 1), torch.stack([a, c, d], 1)])
    return verts, faces


def cylinder(n_around: int = 16, n_along: int = 9, radius: float = 0.25, length: float = 2.0,
             dtype=torch.float64):
    """Open cylinder along the z axis (two boundary loops), outward normals; z in [0, length].

    Examples
    --------
    >>> from shellfit.mesh import build_topology, cylinder
    >>> verts, faces = cylinder(n_around=8, n_along=5)
    >>> tuple(verts.shape), tuple(faces.shape), build_topology(faces).boundary_edges.shape[0]
    ((40, 3), (64, 3), 16)
    """
    th = torch.arange(n_around, dtype=dtype) * (2 * math.pi / n_around)
    zs = torch.linspace(0, length, n_along, dtype=dtype)
    Z, T = torch.meshgrid(zs, th, indexing="ij")
    verts = torch.stack([radius * torch.cos(T), radius * torch.sin(T), Z], -1).reshape(-1, 3)
    idx = torch.arange(n_along * n_around).reshape(n_along, n_around)
    nxt = torch.roll(idx, -1, dims=1)
    a, b = idx[:-1].reshape(-1), nxt[:-1].reshape(-1)
    c, d = nxt[1:].reshape(-1), idx[1:].reshape(-1)
    faces = torch.cat([torch.stack([a, b, c], 1), torch.stack([a, c, d], 1)])
    return verts, faces


def bend_cylinder(verts: torch.Tensor, angle: float, length: float | None = None) -> torch.Tensor:
    """Bend a z-aligned shape around the y axis so that its axis becomes a circular arc of total
    angle ``angle`` (radians) with the same length (inextensible centre line).

    Examples
    --------
    >>> import math
    >>> from shellfit.mesh import bend_cylinder, cylinder
    >>> verts, faces = cylinder(8, 5, length=2.0)
    >>> bent = bend_cylinder(verts, math.pi / 2)  # quarter circle, radius 2 / (pi / 2)
    >>> end = bent[-8:].mean(0)  # centre of the far boundary loop
    >>> [round(float(c), 4) for c in end]  # = (R, 0, R) with R = 4 / pi
    [1.2732, 0.0, 1.2732]
    """
    if abs(angle) < 1e-14:
        return verts.clone()
    z = verts[..., 2]
    L = float(z.max() - z.min()) if length is None else length
    R = L / angle
    phi = z / R
    x = verts[..., 0]
    out = verts.clone()
    out[..., 0] = (R - x) * torch.cos(phi) * -1 + R
    out[..., 2] = (R - x) * torch.sin(phi)
    return out


def single_triangle(dtype=torch.float64):
    """One right triangle with unit legs in the z = 0 plane.

    Examples
    --------
    >>> from shellfit.mesh import single_triangle
    >>> verts, faces = single_triangle()
    >>> verts.tolist(), faces.tolist()
    ([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0, 1, 2]])
    """
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype)
    return v, torch.tensor([[0, 1, 2]])


def hinge(angle: float = 0.0, dtype=torch.float64):
    """Two unit right triangles sharing the edge (0,0,0)-(1,0,0), folded so that the signed
    dihedral angle is ``angle`` (flat at 0). Returns ``(verts (4, 3), faces (2, 3))``.

    Examples
    --------
    >>> from shellfit.mesh import build_topology, dihedral_angles, hinge
    >>> verts, faces = hinge(angle=-0.25)
    >>> dihedral_angles(verts, build_topology(faces).hinge_verts)
    tensor([-0.2500], dtype=torch.float64)
    """
    # T1 = (0, 1, 2) in the z=0 plane (normal +z); T2 = (1, 0, 3) rotated about the x axis
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1.0, 0.0],
                      [0.5, -math.cos(angle), -math.sin(angle)]], dtype=dtype)
    return v, torch.tensor([[0, 1, 2], [1, 0, 3]])

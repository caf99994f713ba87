"""Small procedural meshes for tests, benchmarks and the demo (no files, no downloads)."""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["icosphere", "grid", "cylinder", "bend_cylinder", "single_triangle", "hinge"]


def icosphere(subdivisions: int = 2, radius: float = 1.0, dtype=torch.float64):
    """Unit icosphere (outward-oriented faces): ``10 * 4**s + 2`` vertices.

    Returns ``(verts (V, 3), faces (F, 3))``.
    """
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.as_tensor(np.asarray(m.vertices), dtype=dtype), torch.as_tensor(np.asarray(m.faces), dtype=torch.long)


def grid(nx: int = 5, ny: int = 5, size: tuple[float, float] = (1.0, 1.0), dtype=torch.float64):
    """Flat regular triangulated grid in the z = 0 plane with ``nx * ny`` vertices, normals +z."""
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
    """Open cylinder along the z axis (two boundary loops), outward normals; z in [0, length]."""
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
    angle ``angle`` (radians) with the same length (inextensible centre line)."""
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
    """One right triangle with unit legs in the z = 0 plane."""
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype)
    return v, torch.tensor([[0, 1, 2]])


def hinge(angle: float = 0.0, dtype=torch.float64):
    """Two unit right triangles sharing the edge (0,0,0)-(1,0,0), folded so that the signed
    dihedral angle is ``angle`` (flat at 0). Returns ``(verts (4, 3), faces (2, 3))``."""
    # T1 = (0, 1, 2) in the z=0 plane (normal +z); T2 = (1, 0, 3) rotated about the x axis
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1.0, 0.0],
                      [0.5, -math.cos(angle), -math.sin(angle)]], dtype=dtype)
    return v, torch.tensor([[0, 1, 2], [1, 0, 3]])

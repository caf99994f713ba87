"""Mesh topology precomputed once from the faces: unique edges, hinges (interior edges with their
two faces and two opposite vertices) and boundary edges.

Hinge convention
----------------
An interior edge shared by faces ``T1`` and ``T2`` is stored as ``hinge_verts[h] = (i, j, k, l)``
where ``T1`` contains the directed edge ``i -> j`` with opposite vertex ``k`` and ``T2`` contains
``j -> i`` with opposite vertex ``l``; ``hinge_faces[h] = (T1, T2)``. With consistently oriented
faces the signed dihedral angle of :func:`shellfit.mesh.geometry.dihedral_angles` is positive on a
convex fold (for outward normals, e.g. everywhere on a sphere) and zero when flat.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .validation import as_numpy, validate_faces, validate_manifold

__all__ = ["MeshTopology", "build_topology"]


@dataclass(frozen=True)
class MeshTopology:
    """Connectivity of a triangle mesh (all index arrays are ``int64`` torch tensors on CPU).

    Attributes
    ----------
    num_verts : int
    faces : (F, 3) long tensor
    edges : (E, 2) long tensor, unique undirected edges with ``edges[:, 0] < edges[:, 1]``
    face_edges : (F, 3) long tensor, index into ``edges`` of the edge opposite each face corner
    hinge_verts : (H, 4) long tensor, ``(i, j, k, l)`` per interior edge (see module docstring)
    hinge_faces : (H, 2) long tensor, ``(T1, T2)``
    hinge_edges : (H,) long tensor, index into ``edges`` of each hinge's edge
    boundary_edges : (B, 2) long tensor, directed as in their single face

    Examples
    --------
    >>> from shellfit.mesh import build_topology, hinge
    >>> topo = build_topology(hinge()[1])
    >>> topo.num_edges, topo.num_hinges, topo.boundary_vertices().tolist()
    (5, 1, [0, 1, 2, 3])
    """

    num_verts: int  # V
    faces: torch.Tensor  # (F, 3)
    edges: torch.Tensor  # (E, 2), i < j
    face_edges: torch.Tensor  # (F, 3) edge opposite each corner
    hinge_verts: torch.Tensor  # (H, 4) (i, j, k, l)
    hinge_faces: torch.Tensor  # (H, 2) (T1, T2)
    hinge_edges: torch.Tensor  # (H,)
    boundary_edges: torch.Tensor  # (B, 2) directed as in their face

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def num_edges(self) -> int:
        """E, the number of unique undirected edges, interior (:attr:`num_hinges` of them) and
        boundary."""
        return int(self.edges.shape[0])

    @property
    def num_hinges(self) -> int:
        return int(self.hinge_verts.shape[0])

    def boundary_vertices(self) -> torch.Tensor:
        """Sorted unique indices of vertices on a boundary edge."""
        return torch.unique(self.boundary_edges.reshape(-1))


def build_topology(faces, num_verts: int | None = None, check: bool = True) -> MeshTopology:
    """Precompute edges, hinges and boundary edges of a manifold triangle mesh.

    Parameters
    ----------
    faces : (F, 3) integer array or tensor
    num_verts : int, optional
        Number of vertices (defaults to ``faces.max() + 1``; give it when trailing vertices are unused).
    check : bool
        Validate faces (indices, manifoldness, orientation) first.

    Returns
    -------
    MeshTopology

    Examples
    --------
    >>> from shellfit.mesh import build_topology
    >>> topo = build_topology(torch.tensor([[0, 1, 2], [1, 0, 3]]))  # two faces sharing edge 0-1
    >>> topo.edges.tolist()
    [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3]]
    >>> topo.hinge_verts.tolist(), topo.hinge_faces.tolist()  # (i, j, k, l) and (T1, T2)
    ([[0, 1, 2, 3]], [[0, 1]])
    """
    f = as_numpy(faces).astype(np.int64)
    if num_verts is None:
        num_verts = int(f.max()) + 1 if f.size else 0
    if check:
        validate_faces(f, num_verts)
        validate_manifold(f)
    nf = f.shape[0]
    # directed half-edges: corner c of face t is opposite the edge (f[t, c+1], f[t, c+2])
    src = f[:, [1, 2, 0]].reshape(-1)
    dst = f[:, [2, 0, 1]].reshape(-1)
    opp = f.reshape(-1)
    face_of = np.repeat(np.arange(nf), 3)
    lo, hi = np.minimum(src, dst), np.maximum(src, dst)
    key = lo * num_verts + hi
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    edges = np.stack([uniq // num_verts, uniq % num_verts], axis=1)
    face_edges = inv.reshape(nf, 3)

    # half-edge i->j with i < j goes in slot 0 ("forward"), j->i in slot 1
    forward = src < dst
    interior = counts[inv] == 2
    fwd = np.flatnonzero(forward & interior)
    bwd = np.flatnonzero(~forward & interior)
    fwd = fwd[np.argsort(inv[fwd], kind="stable")]
    bwd = bwd[np.argsort(inv[bwd], kind="stable")]
    hinge_verts = np.stack([src[fwd], dst[fwd], opp[fwd], opp[bwd]], axis=1)
    hinge_faces = np.stack([face_of[fwd], face_of[bwd]], axis=1)
    hinge_edges = inv[fwd]
    bnd = np.flatnonzero(~interior)
    bnd = bnd[np.argsort(inv[bnd], kind="stable")]
    boundary_edges = np.stack([src[bnd], dst[bnd]], axis=1)

    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.long)  # noqa: E731
    return MeshTopology(
        num_verts=int(num_verts),
        faces=t(f),
        edges=t(edges),
        face_edges=t(face_edges),
        hinge_verts=t(hinge_verts.reshape(-1, 4)),
        hinge_faces=t(hinge_faces.reshape(-1, 2)),
        hinge_edges=t(hinge_edges),
        boundary_edges=t(boundary_edges.reshape(-1, 2)),
    )

"""Differentiable mesh geometry in torch, batched over leading dimensions.

Every function takes ``verts : (..., V, 3)`` float tensor and integer index tensors from
:class:`shellfit.mesh.topology.MeshTopology`; outputs keep the leading batch dimensions and the
dtype/device of ``verts``.
"""
from __future__ import annotations

import torch

__all__ = [
    "face_normals",
    "face_areas",
    "edge_lengths",
    "dihedral_angles",
    "vertex_areas",
    "vertex_normals",
    "mesh_area",
    "folded_hinges",
]


def _corners(verts: torch.Tensor, faces: torch.Tensor):
    faces = faces.to(verts.device)
    return verts[..., faces[:, 0], :], verts[..., faces[:, 1], :], verts[..., faces[:, 2], :]


def face_normals(verts: torch.Tensor, faces: torch.Tensor, unit: bool = True) -> torch.Tensor:
    """Face normals ``(x1 - x0) x (x2 - x0)``.

    Parameters
    ----------
    verts : (..., V, 3) float tensor
    faces : (F, 3) long tensor
    unit : bool
        Normalise to unit length (otherwise the length is twice the face area).

    Returns
    -------
    (..., F, 3) float tensor

    Examples
    --------
    >>> from shellfit.mesh import face_normals, single_triangle
    >>> verts, faces = single_triangle()
    >>> face_normals(verts, faces)
    tensor([[0., 0., 1.]], dtype=torch.float64)
    >>> face_normals(torch.stack([verts, 2 * verts]), faces, unit=False)[:, 0, 2]  # batched; 2|T|
    tensor([1., 4.], dtype=torch.float64)
    """
    a, b, c = _corners(verts, faces)
    n = torch.cross(b - a, c - a, dim=-1)
    return n / n.norm(dim=-1, keepdim=True) if unit else n


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    r"""Area-weighted unit vertex normals.

    .. math:: n_v = \frac{\sum_{f \ni v} (x_1 - x_0) \times (x_2 - x_0)}{\| \cdot \|}

    (each face's unnormalised normal has length twice its area). A vertex in no face, or whose
    faces cancel, gets the zero vector.

    Parameters
    ----------
    verts : (..., V, 3) float tensor
    faces : (F, 3) long tensor
        Consistently oriented faces (counter-clockwise seen from the normal's side).

    Returns
    -------
    (..., V, 3) float tensor
        Unit normals (zero where undefined, see above).

    Examples
    --------
    >>> from shellfit.mesh import single_triangle
    >>> v, f = single_triangle()
    >>> vertex_normals(v, f)[0].tolist()
    [0.0, 0.0, 1.0]
    """
    fn = face_normals(verts, faces, unit=False)              # (..., F, 3), |n| = 2 area
    idx = faces.to(verts.device).reshape(-1)                 # (3F,)
    n = torch.zeros_like(verts).index_add(-2, idx, fn.repeat_interleave(3, dim=-2))
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def face_areas(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Triangle areas ``|T| = |(x1 - x0) x (x2 - x0)| / 2``; ``(..., V, 3) -> (..., F)``.

    Examples
    --------
    >>> from shellfit.mesh import face_areas, single_triangle
    >>> verts, faces = single_triangle()
    >>> face_areas(verts, faces)
    tensor([0.5000], dtype=torch.float64)
    """
    return 0.5 * face_normals(verts, faces, unit=False).norm(dim=-1)


def mesh_area(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Total surface area; ``(..., V, 3) -> (...)``.

    Examples
    --------
    >>> from shellfit.mesh import grid, mesh_area
    >>> verts, faces = grid(3, 4, size=(2.0, 1.5))
    >>> float(mesh_area(verts, faces))
    3.0
    """
    return face_areas(verts, faces).sum(-1)


def edge_lengths(verts: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Lengths of the edges ``(E, 2)``; ``(..., V, 3) -> (..., E)``.

    Examples
    --------
    >>> from shellfit.mesh import build_topology, edge_lengths, single_triangle
    >>> verts, faces = single_triangle()
    >>> edges = build_topology(faces).edges  # (0, 1), (0, 2), (1, 2)
    >>> edge_lengths(verts, edges)
    tensor([1.0000, 1.0000, 1.4142], dtype=torch.float64)
    """
    edges = edges.to(verts.device)
    return (verts[..., edges[:, 1], :] - verts[..., edges[:, 0], :]).norm(dim=-1)


def dihedral_angles(verts: torch.Tensor, hinge_verts: torch.Tensor) -> torch.Tensor:
    """Signed dihedral angles of the hinges ``(i, j, k, l)``.

    With ``e = x_j - x_i``, ``n1 = e x (x_k - x_i)`` (normal of ``T1 = (i, j, k)``) and
    ``n2 = (x_l - x_i) x e`` (normal of ``T2 = (j, i, l)``):

    .. math:: \\theta = \\operatorname{atan2}\\big((n_1 \\times n_2)\\cdot e/|e|,\\; n_1 \\cdot n_2\\big)
              \\in (-\\pi, \\pi]

    zero when the two faces are coplanar, positive on a convex fold (outward normals).

    Parameters
    ----------
    verts : (..., V, 3) float tensor
    hinge_verts : (H, 4) long tensor
        ``(i, j, k, l)`` per hinge, as in :attr:`shellfit.mesh.MeshTopology.hinge_verts`.

    Returns
    -------
    (..., H) float tensor, radians

    Examples
    --------
    >>> from shellfit.mesh import build_topology, dihedral_angles, hinge
    >>> verts, faces = hinge(angle=0.5)  # two triangles folded by 0.5 rad
    >>> dihedral_angles(verts, build_topology(faces).hinge_verts)
    tensor([0.5000], dtype=torch.float64)
    """
    h = hinge_verts.to(verts.device)
    xi, xj = verts[..., h[:, 0], :], verts[..., h[:, 1], :]
    xk, xl = verts[..., h[:, 2], :], verts[..., h[:, 3], :]
    e = xj - xi
    n1 = torch.cross(e, xk - xi, dim=-1)
    n2 = torch.cross(xl - xi, e, dim=-1)
    sin = (torch.cross(n1, n2, dim=-1) * e).sum(-1) / e.norm(dim=-1)
    cos = (n1 * n2).sum(-1)
    return torch.atan2(sin, cos)


def vertex_areas(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Lumped (barycentric) vertex areas: a third of the area of every incident face.

    ``(..., V, 3) -> (..., V)``; sums to the total surface area.

    Examples
    --------
    >>> from shellfit.mesh import single_triangle, vertex_areas
    >>> verts, faces = single_triangle()
    >>> vertex_areas(verts, faces)  # a third of the area 1/2 each
    tensor([0.1667, 0.1667, 0.1667], dtype=torch.float64)
    """
    faces = faces.to(verts.device)
    a = face_areas(verts, faces) / 3.0  # (..., F)
    out = torch.zeros(verts.shape[:-1], dtype=verts.dtype, device=verts.device)
    idx = faces.reshape(-1)
    src = a.unsqueeze(-1).expand(*a.shape, 3).reshape(*a.shape[:-1], -1)
    return out.index_add_(out.dim() - 1, idx, src)


def folded_hinges(verts: torch.Tensor, faces: torch.Tensor, hinge_faces: torch.Tensor,
                  max_dot: float = -0.5) -> torch.Tensor:
    """Interior edges whose two faces are folded over: unit normals with ``n1 . n2 < max_dot``
    (the default -0.5: a dihedral angle beyond 120 degrees).

    A shape with folded hinges that another shape of the same mesh does not have differs from it
    by an orientation flip of some face, which no deformation reaches without passing that face
    through zero area; the shell energy of a geodesic between the two is then dominated by
    near-degenerate triangles.

    Parameters
    ----------
    verts : (..., V, 3) float tensor
    faces : (F, 3) long tensor
    hinge_faces : (H, 2) long tensor, :attr:`MeshTopology.hinge_faces`
    max_dot : float

    Returns
    -------
    (..., H) bool tensor

    Examples
    --------
    >>> from shellfit.mesh import build_topology, folded_hinges, hinge
    >>> verts, faces = hinge(0.3)
    >>> folds = torch.stack([verts, hinge(2.5)[0]])  # folded by 0.3 and by 2.5 rad (> 120 degrees)
    >>> folded_hinges(folds, faces, build_topology(faces).hinge_faces)
    tensor([[False],
            [ True]])
    """
    n = face_normals(verts, faces)
    hf = hinge_faces.to(n.device)
    return (n[..., hf[:, 0], :] * n[..., hf[:, 1], :]).sum(-1) < max_dot

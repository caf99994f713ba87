"""The smallest non-trivial shell problem, shared by the ``Examples`` sections of the geodesic calculus."""
from __future__ import annotations

import torch

from ..mesh.primitives import sphere_pair
from .discrete_shell import DiscreteShell

__all__ = ["sphere_shell"]


def sphere_shell(eta: float = 1e-2, subdivisions: int = 1, stretch: float = 1.3, dtype=torch.float64):
    """A :class:`DiscreteShell` on an icosphere, with the sphere and its stretched copy.

    Both the membrane and the bending terms are active between the two shapes (see
    :func:`shellfit.mesh.sphere_pair`), yet every solve on them takes milliseconds.

    Parameters
    ----------
    eta : float
        Bending weight of the shell (the default suits the unit sphere: both terms matter).
    subdivisions : int
        Icosphere subdivisions (1: 42 vertices, 80 faces).
    stretch : float
        Scale of the second shape along z.
    dtype : torch.dtype

    Returns
    -------
    shell : DiscreteShell
        Built on the sphere's faces with ``eta`` (``mu = lambda = 1``).
    verts : (V, 3) float tensor
        The unit sphere.
    end : (V, 3) float tensor
        The sphere stretched by ``stretch`` along z, same vertex order.

    Examples
    --------
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()
    >>> shell.num_verts, float(shell(verts, verts)), float(shell(verts, end)) > 0
    (42, 0.0, True)
    """
    verts, end, faces = sphere_pair(subdivisions, stretch, dtype=dtype)
    return DiscreteShell(faces, eta=eta), verts, end

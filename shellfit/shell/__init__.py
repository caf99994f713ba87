"""The discrete shell energy (membrane + bending) with exact first and second derivatives."""
from .assembly import BlockPattern
from .discrete_shell import DiscreteShell, gather_stencils, scatter_stencils, shell_energy
from .elements import bending_stencil, dihedral_stencil, membrane_stencil
from .examples import sphere_shell

__all__ = [
    "DiscreteShell",
    "shell_energy",
    "BlockPattern",
    "membrane_stencil",
    "bending_stencil",
    "dihedral_stencil",
    "gather_stencils",
    "scatter_stencils",
    "sphere_shell",
]

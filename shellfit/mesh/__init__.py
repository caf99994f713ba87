"""Mesh structures: topology, validation, differentiable geometry, I/O and rigid tools."""
from .geometry import (dihedral_angles, edge_lengths, face_areas, face_normals, folded_hinges, mesh_area, vertex_areas,
                       vertex_normals)
from .io import atomic_path, load_mesh, load_meshes, save_mesh
from .primitives import bend_cylinder, cylinder, grid, hinge, icosphere, single_triangle, sphere_pair
from .rigid import apply_rigid, generalized_procrustes, procrustes, rigid_constraints, rigid_nullspace, rigid_pivots
from .topology import MeshTopology, build_topology
from .validation import (
    validate_faces,
    validate_manifold,
    validate_mesh,
    validate_nondegenerate,
    validate_same_topology,
    validate_verts,
)

__all__ = [
    # topology, io
    "MeshTopology", "build_topology", "load_mesh", "load_meshes", "save_mesh", "atomic_path",
    # geometry
    "face_normals", "face_areas", "mesh_area", "edge_lengths", "dihedral_angles", "folded_hinges", "vertex_areas", "vertex_normals",
    # rigid motions
    "rigid_constraints", "rigid_nullspace", "rigid_pivots", "procrustes", "apply_rigid", "generalized_procrustes",
    # primitives
    "icosphere", "sphere_pair", "grid", "cylinder", "bend_cylinder", "single_triangle", "hinge",
    # validation
    "validate_faces", "validate_verts", "validate_nondegenerate", "validate_manifold", "validate_same_topology",
    "validate_mesh",
]

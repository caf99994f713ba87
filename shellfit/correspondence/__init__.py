"""Groupwise dense correspondence with functional maps: Laplace–Beltrami bases, descriptors,
pairwise and groupwise (cycle-consistent, Stiefel-constrained) functional maps, refinement,
point-to-point maps, colour transfer and evaluation."""
from .descriptors import (
    color_channels,
    default_descriptors,
    default_energies,
    default_times,
    heat_kernel_signature,
    landmark_heat_kernel,
    landmark_wave_kernel,
    normalize_functions,
    project_functions,
    segment_indicators,
    wave_kernel_signature,
)
from .evaluation import (
    CollectionEvaluator,
    GeodesicErrors,
    cumulative_curve,
    edge_graph,
    fmap_cycle_residual,
    geodesic_distances,
    geodesic_errors,
    is_flipped,
    p2p_cycle_residual,
    reflection_symmetry,
    texture_consistency,
)
from .fmap import (
    FMapConfig,
    SpectralShape,
    fit_fmap,
    fmap_energy,
    multiplication_operator,
    orientation_operator,
    resolvent,
    spectral_shape,
    term_scales,
)
from .groupwise import (
    FunctionalMapNetwork,
    GroupwiseConfig,
    choose_reference,
    groupwise_data,
    groupwise_energy,
    groupwise_energy_grad,
    optimize_groupwise,
)
from .laplacian import LBBasis, clear_basis_cache, cotangent_laplacian, laplace_beltrami_basis
from .p2p import (
    fmap_from_p2p,
    nearest_neighbors,
    nearest_neighbors_both,
    p2p_from_fmap,
    transfer_colors,
    transfer_functions,
)
from .pipeline import MatchConfig, MatchResult, collection_descriptors, match_shapes
from .refine import (
    consistent_zoomout,
    farthest_point_sampling,
    groupwise_icp,
    linear_latent_solve,
    linear_refinement,
    pair_graph,
    synchronize,
)
from .repair import MeshRepairWarning, RepairedMesh, as_mesh_arrays, repair_mesh
from .remesh import TestCollection, locate_on_mesh, make_test_collection, remesh
from .selection import dirichlet_ratio, select_per_shape
from .stiefel import StiefelResult, minimize_stiefel, polar, project_tangent, qr_retraction

__all__ = [
    "LBBasis", "laplace_beltrami_basis", "cotangent_laplacian", "clear_basis_cache",
    "heat_kernel_signature", "wave_kernel_signature", "landmark_heat_kernel", "landmark_wave_kernel",
    "segment_indicators", "color_channels", "default_times", "default_energies", "normalize_functions",
    "project_functions", "default_descriptors",
    "FMapConfig", "SpectralShape", "spectral_shape", "orientation_operator", "multiplication_operator",
    "fmap_energy", "fit_fmap", "term_scales", "resolvent",
    "StiefelResult", "minimize_stiefel", "project_tangent", "qr_retraction", "polar",
    "GroupwiseConfig", "FunctionalMapNetwork", "groupwise_data", "groupwise_energy", "groupwise_energy_grad",
    "optimize_groupwise",
    "choose_reference",
    "farthest_point_sampling", "synchronize", "consistent_zoomout", "groupwise_icp",
    "linear_latent_solve", "linear_refinement",
    "pair_graph", "dirichlet_ratio", "select_per_shape",
    "nearest_neighbors", "nearest_neighbors_both", "p2p_from_fmap", "fmap_from_p2p", "transfer_functions", "transfer_colors",
    "edge_graph", "geodesic_distances", "GeodesicErrors", "CollectionEvaluator", "geodesic_errors", "cumulative_curve",
    "fmap_cycle_residual", "p2p_cycle_residual", "texture_consistency", "reflection_symmetry", "is_flipped",
    "MeshRepairWarning", "RepairedMesh", "as_mesh_arrays", "repair_mesh",
    "TestCollection", "remesh", "locate_on_mesh", "make_test_collection",
    "MatchConfig", "MatchResult", "match_shapes", "collection_descriptors",
]

"""Shape-space applications of a Shell PGA model on the fitting engine: model-constrained editing
and motion-capture fitting.

Modules: :mod:`.space` (fits over the submanifold weights on the engine), :mod:`.anchors` (Newton
for a shell energy with point anchors), :mod:`.edit` (editing), :mod:`.config`, :mod:`.markers`,
:mod:`.pga_mocap` (mocap fitting).
"""
from shellfit.fitting.shape_space.anchors import AnchorSolveResult, anchor_energy, anchor_weights, shell_anchor_solve
from shellfit.fitting.shape_space.space import SubmanifoldSpace, project_simplex
from shellfit.fitting.shape_space.edit import EditResult, ModelEditor, edit, load_handles, validate_handles
from shellfit.fitting.shape_space.config import PGAMocapConfig
from shellfit.fitting.shape_space.markers import (carry_marker_points, carry_marker_vertices, is_stats_model_file,
                                                  marker_positions)
from shellfit.fitting.shape_space.pga_mocap import (PGAMocapFit, PGAMocapFitter, fit_mocap_pga, holdout_validation,
                                                    write_pga_mocap_fit)

__all__ = [
    "AnchorSolveResult",
    "anchor_energy",
    "anchor_weights",
    "shell_anchor_solve",
    "SubmanifoldSpace",
    "project_simplex",
    "EditResult",
    "ModelEditor",
    "edit",
    "load_handles",
    "validate_handles",
    "PGAMocapConfig",
    "PGAMocapFit",
    "PGAMocapFitter",
    "fit_mocap_pga",
    "holdout_validation",
    "write_pga_mocap_fit",
    "carry_marker_points",
    "carry_marker_vertices",
    "is_stats_model_file",
    "marker_positions",
]

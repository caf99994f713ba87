"""Motion-capture fitting, MoSh-style, on the fitting engine (see :mod:`shellfit.fitting.mocap.fitter`)."""
from shellfit.fitting.mocap.body import DEFAULT_FROZEN, MarkerBody, left_jacobian, rigid_init
from shellfit.fitting.mocap.problems import pose_problem
from shellfit.fitting.mocap.config import MocapConfig, select_frames
from shellfit.fitting.mocap.fitter import MocapFitter, fit_mocap
from shellfit.fitting.mocap.result import MocapFit
from shellfit.fitting.mocap.holdout import (consistent_interpolation, holdout_frame_mask, interpolate_poses,
                                            marker_folds, spread_markers)
from shellfit.fitting.mocap.outliers import outlier_report
from shellfit.fitting.mocap.placement import binding_candidates, placement_basis, refit_binding, refit_placement
from shellfit.fitting.mocap.prior import GaussianPosePrior, combine_gaussians, learn_pose_prior
from shellfit.fitting.mocap.report import render_mocap_report
from shellfit.fitting.mocap.tracking import chain_plan, seam_windows, track_poses

__all__ = [
    "DEFAULT_FROZEN",
    "MarkerBody",
    "left_jacobian",
    "rigid_init",
    "pose_problem",
    "MocapConfig",
    "MocapFit",
    "MocapFitter",
    "fit_mocap",
    "select_frames",
    "render_mocap_report",
    "holdout_frame_mask",
    "consistent_interpolation",
    "seam_windows",
    "interpolate_poses",
    "marker_folds",
    "spread_markers",
    "outlier_report",
    "binding_candidates",
    "placement_basis",
    "refit_binding",
    "refit_placement",
    "GaussianPosePrior",
    "combine_gaussians",
    "learn_pose_prior",
    "chain_plan",
    "track_poses",
]

"""Compatibility module: the Shell PGA mocap fit lives in :mod:`shellfit.fitting.shape_space`
(:mod:`~shellfit.fitting.shape_space.pga_mocap`, :mod:`~shellfit.fitting.shape_space.config`,
:mod:`~shellfit.fitting.shape_space.markers`)."""
from shellfit.fitting.shape_space.config import PGAMocapConfig
from shellfit.fitting.shape_space.markers import (carry_marker_points, carry_marker_vertices, is_stats_model_file,
                                                  marker_positions)
from shellfit.fitting.shape_space.pga_mocap import (PGAMocapFit, PGAMocapFitter, fit_mocap_pga, holdout_validation,
                                                    write_pga_mocap_fit)

__all__ = ["PGAMocapConfig", "PGAMocapFit", "PGAMocapFitter", "fit_mocap_pga", "carry_marker_vertices",
           "carry_marker_points", "marker_positions", "is_stats_model_file", "write_pga_mocap_fit",
           "holdout_validation"]

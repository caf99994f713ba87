"""Body shape under clothing from raw scans: scan input, segmentation estimated from the fit, metrics.

- :mod:`~shellfit.fitting.scans.io`: :func:`load_scans` reads PLY/OBJ meshes or point clouds as a
  user has them (any size, holes, inconsistent winding, no normals, any vertex order) into metres
  with outward normals (:mod:`~shellfit.fitting.scans.normals`).
- :mod:`~shellfit.fitting.scans.segment`: :func:`segment_scan`, the skin probability of every scan
  point from its residual to the current body and the agreement of normals, smoothed over the
  scan's neighbourhood graph (mean-field MRF or graph cut); :class:`ScanSegmenter` is the fitter's
  ``segment(points, body_vertices, body_faces)`` hook.
- :mod:`~shellfit.fitting.scans.metrics`: two-sided vertex-to-surface errors (RMS, mean, per part)
  and segmentation accuracy.
- :mod:`~shellfit.fitting.scans.checks`: ground-truth-free checks (:func:`height_check`: the fitted rest
  height against the scans' vertical extent).
"""
from shellfit.fitting.scans.checks import HeightCheck, height_check, scan_extent
from shellfit.fitting.scans.io import (
    SCAN_SUFFIXES,
    UNIT_SCALES,
    Scan,
    detect_units,
    load_scan,
    load_scans,
    scan_files,
)
from shellfit.fitting.scans.metrics import (
    SegmentationScore,
    SurfaceError,
    point_surface_distance,
    segmentation_accuracy,
    surface_error,
)
from shellfit.fitting.scans.normals import estimate_normals, orient_normals, pca_normals
from shellfit.fitting.scans.segment import (
    ScanSegmenter,
    SegmentationConfig,
    SegmentationResult,
    body_residuals,
    knn_graph,
    segment_scan,
    smooth_labels,
    unary_log_odds,
)

__all__ = [
    "Scan", "SCAN_SUFFIXES", "UNIT_SCALES", "detect_units", "load_scan", "load_scans", "scan_files",
    "pca_normals", "orient_normals", "estimate_normals",
    "SegmentationConfig", "SegmentationResult", "segment_scan", "body_residuals", "unary_log_odds", "knn_graph",
    "smooth_labels", "ScanSegmenter",
    "SurfaceError", "SegmentationScore", "point_surface_distance", "surface_error", "segmentation_accuracy",
    "HeightCheck", "height_check", "scan_extent",
]

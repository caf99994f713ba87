"""Body shape under clothing from a clothed scan sequence (Zhang, Pujades, Black, Pons-Moll, CVPR 2017).

Every stage is a least-squares problem of the fitting engine (:mod:`shellfit.fitting.engine`):

=================  ==========================================================================
module             contents
=================  ==========================================================================
``config``         :class:`ClothingConfig`, one nested dataclass per stage
``state``          :class:`SequenceState` (shape, poses, translations, offsets, skin labels)
``body``           :class:`SkinnedBody` (batched posing, closed-form pose / autograd shape Jacobians)
``terms``          the residual blocks (scan-to-surface, body-to-scan, priors) as engine problems
``tracking``       :func:`track` (per-frame ICP, batched over frames)
``initialise``     coverage-scored pose search (a start without temporal continuity)
``align``          stage 1, the initial alignment
``fusion``         free-form offsets, fusion scan, shape fits
``template``       the clothed template ``T(z) + D`` and its tracking
``joint``          the joint shape-with-all-poses solve (Schur complement of the shape)
``restart``        limb restarts
``segment``        the default skin/cloth segmentation hook (no labels given)
``pipeline``       :class:`ShapeUnderClothing`, :func:`estimate_shape`
``io``             scan folders in and out
=================  ==========================================================================
"""
from shellfit.fitting.clothing.body import SkinnedBody, cloth_penalty, pose_points, unpose_points, surface_query
from shellfit.fitting.clothing.config import ClothingConfig
from shellfit.fitting.clothing.state import SequenceState
from shellfit.fitting.clothing.terms import ScanFrames, SequenceProblem
from shellfit.fitting.clothing.tracking import TrackTerms, track
from shellfit.fitting.clothing.fusion import fit_canonical_shape, fit_shape, freeform_offsets, fusion_points
from shellfit.fitting.clothing.template import template_offsets, track_template, vertex_labels
from shellfit.fitting.clothing.joint import (JointTerms, frame_costs, joint_cost, joint_sequence_fit, keep_covered_frames,
                                            keep_lower_frames, temporal_targets)
from shellfit.fitting.clothing.restart import RestartConfig, chain_skin_gaps, limb_chains, limb_restarts, restart_sequence
from shellfit.fitting.clothing.pipeline import ShapeUnderClothing, estimate_shape, garment_prior_scale
from shellfit.fitting.clothing.io import (estimate_shape_from_folder, estimate_shape_from_scans, load_scan_folder,
                                         point_to_surface_rms, read_frame_labels, read_truth)

__all__ = ["SkinnedBody", "cloth_penalty", "pose_points", "unpose_points", "surface_query", "ClothingConfig",
           "SequenceState", "ScanFrames", "SequenceProblem", "TrackTerms", "track", "fit_canonical_shape",
           "fit_shape", "freeform_offsets", "fusion_points", "template_offsets", "track_template", "vertex_labels",
           "JointTerms", "joint_cost", "joint_sequence_fit", "temporal_targets", "frame_costs", "keep_lower_frames",
           "keep_covered_frames", "RestartConfig", "chain_skin_gaps",
           "limb_chains", "limb_restarts", "restart_sequence", "ShapeUnderClothing",
           "estimate_shape", "garment_prior_scale", "estimate_shape_from_folder", "estimate_shape_from_scans",
           "load_scan_folder", "read_frame_labels", "read_truth", "point_to_surface_rms"]

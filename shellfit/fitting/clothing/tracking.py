r"""Per-frame pose tracking of the shape-under-clothing pipeline on the engine.

:func:`track` is ICP on the pose (and optionally the shape) of a batch of frames: the
:class:`~shellfit.fitting.clothing.terms.SequenceProblem` of the frames (scan-to-surface term with
correspondences re-found at every evaluation, optional body-to-scan term, pose prior, optional
temporal prior) solved by :func:`shellfit.fitting.engine.solve_least_squares`. Without a free shape
the frames are independent and solved batched (one damping and acceptance per frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shellfit.fitting.clothing.body import SkinnedBody
from shellfit.fitting.clothing.config import check_fields
from shellfit.fitting.clothing.terms import PoseTerms, Reverse, ScanFrames, SequenceProblem, Surface
from shellfit.fitting.engine import LMConfig, solve_least_squares

__all__ = ["TrackTerms", "TrackResult", "track", "prior_weights", "estimated_joints"]


@dataclass(frozen=True)
class TrackTerms:
    """Weights and scales (metres) of :func:`track`.

    ``mode="align"``: every scan point is a target of the body surface (Geman–McClure ``sigma_cloth``
    on cloth points); ``mode="track"``: cloth points by the clothing term (outside branch
    ``sigma_cloth``). The body-to-scan term takes each vertex to its nearest scan point (in ``track``
    mode only vertices whose nearest scan point is skin).
    """

    mode: str = "align"  # "align" or "track"
    sigma_skin: float = 0.01  # Geman–McClure scale of the skin points
    sigma_cloth: float = 0.02  # scale of the cloth points (see mode)
    skin: float = 1.0  # weight of the mean skin term
    cloth: float = 1.0  # weight of the mean cloth term
    reverse: float = 0.0  # weight of the mean body-to-scan term (0: off)
    sigma_reverse: float = 0.03  # Geman–McClure scale of the body-to-scan term
    sigma_reverse_skin: float = 0.03  # same, for its skin-vertex-to-skin-point pairs
    pose_prior: float = 1e-7  # |theta|^2 of the body joints
    fine_prior: float = 1e-5  # |theta|^2 of fingers and toes
    shape_prior: float = 1e-7  # |z|^2
    stiff_factor: float = 1.0  # pose-prior factor of pelvis, spine, clavicles, shoulder girdle, neck
    max_rotation_step: float = 0.0  # trust radius (rad per joint) of a step of the rotations (0: none)
    max_translation_step: float = 0.0  # trust radius (metres) of a step of the translation (0: none)

    def __post_init__(self):
        if self.mode not in ("align", "track"):
            raise ValueError(f"mode: expected 'align' or 'track', got {self.mode!r}")
        check_fields(self, positive=("sigma_skin", "sigma_cloth", "sigma_reverse", "sigma_reverse_skin"))


@dataclass
class TrackResult:
    """Outcome of :func:`track`: ``z (P,)``, ``R (T, J, 3, 3)``, ``transl (T, 3)``, final objective per
    frame ``cost (T,)`` and the engine result (``solver``, iterations)."""

    z: torch.Tensor
    R: torch.Tensor
    transl: torch.Tensor
    cost: np.ndarray
    result: object


def estimated_joints(body: SkinnedBody, groups) -> torch.Tensor:
    """Indices (into ``body.active``) of the active joints of the coarse-to-fine ``groups``."""
    return torch.nonzero(torch.isin(body.group, torch.as_tensor(list(groups)))).reshape(-1)


def prior_weights(body: SkinnedBody, cols, pose_prior: float, fine_prior: float, stiff_factor: float) -> torch.Tensor:
    """Pose-prior weight of each estimated joint: ``fine_prior`` on fingers/toes, ``stiff_factor *
    pose_prior`` on the stiff joints, ``pose_prior`` else, 0 on the global orientation."""
    pw = torch.where(body.fine, fine_prior, pose_prior)
    pw = torch.where(body.stiff, pose_prior * stiff_factor, pw)[cols].to(torch.float64)
    pw[body.group[cols] == 0] = 0.0
    return pw


def temporal_terms(body, cols, targets, weight: float, T: int):
    """``(targets (T, nc, 3, 3), weights (T, nc))`` of the temporal prior (None entries of ``targets``
    and the orientation weigh 0), or ``(None, None)``."""
    if targets is None or weight <= 0 or all(t is None for t in targets):
        return None, None
    if len(targets) != T:
        raise ValueError(f"targets: expected {T} entries, got {len(targets)}")
    jidx = body.active[cols]
    eye = torch.eye(3, dtype=torch.float64).expand(len(cols), 3, 3)
    tg = torch.stack([eye if t is None else t[jidx] for t in targets])
    w = torch.stack([torch.full((len(cols),), 0.0 if t is None else float(weight), dtype=torch.float64)
                     for t in targets])
    w[:, body.group[cols] == 0] = 0.0
    return tg, w


def track(body: SkinnedBody, frames: ScanFrames, R: torch.Tensor, transl: torch.Tensor, z: torch.Tensor,
          terms: TrackTerms, groups=(0, 1, 2, 3), free_shape: bool = False, iterations: int = 10,
          offset: torch.Tensor | None = None, skin_vertices=None, skin_faces=None, targets=None,
          target_prior: float = 0.0, lam: float = 1e-3, ftol: float = 1e-6) -> TrackResult:
    """ICP of the pose (and, ``free_shape``, the shape) of ``T`` frames on the engine.

    Parameters
    ----------
    body : SkinnedBody
    frames : ScanFrames
        ``T`` frames (0 skin, 1 cloth labels).
    R : (T, J, 3, 3) float64 tensor
        Initial local rotations.
    transl : (T, 3) float64 tensor
    z : (P,) float64 tensor
        Shape (estimated when ``free_shape``: then ``T`` must be 1, the shape is the frame's own).
    terms : TrackTerms
    groups : tuple of int
        Joint groups estimated (0 root, 1 torso/proximal, 2 distal, 3 fingers/toes).
    iterations : int
        Levenberg–Marquardt iterations (linearisations).
    offset : (V, 3) float64 tensor or None
        Canonical displacement ``D`` added to the rest body before posing (the clothed template
        ``T(z) + D``; the joints stay those of ``T(z)``).
    skin_vertices : (V,) bool array or None
        Vertices on uncovered skin, matched in the body-to-scan term to the nearest skin point.
    skin_faces : (F,) bool array or None
        Skin points are matched to these faces only.
    targets : list of (J, 3, 3) tensors or None, or None
        Temporal-prior targets per frame (weight ``target_prior``, not on the orientation).
    lam, ftol : float
        Initial damping; relative decrease of the objective below which the engine stops.

    Returns
    -------
    TrackResult
    """
    T = len(frames)
    if free_shape and T != 1:
        raise ValueError(f"free_shape: a per-frame shape needs one frame at a time, got {T}")
    cols = estimated_joints(body, groups)
    canon = "naked" if offset is None else "offset"
    surf = Surface("body", canonical=canon, x=offset, mode="gm" if terms.mode == "align" else "cloth",
                   sigma_skin=terms.sigma_skin, sigma_cloth=terms.sigma_cloth, skin=terms.skin, cloth=terms.cloth,
                   skin_faces=skin_faces)
    sv = None
    if skin_vertices is not None:
        sv = np.asarray(skin_vertices, dtype=bool).reshape(-1)
        if len(sv) != body.num_vertices:
            raise ValueError(f"skin_vertices: expected {body.num_vertices} flags, got {len(sv)}")
    rev = Reverse(terms.reverse, terms.sigma_reverse, skin_only=terms.mode == "track", skin_vertices=sv,
                  sigma_skin=terms.sigma_reverse_skin) if terms.reverse > 0 else None
    tg, tw = temporal_terms(body, cols, targets, target_prior, T)
    pose = PoseTerms(prior_weights(body, cols, terms.pose_prior, terms.fine_prior, terms.stiff_factor), tg, tw,
                     terms.shape_prior if free_shape else 0.0)
    free = ["rot", "transl"] + (["shape"] if free_shape else [])
    sp = SequenceProblem(body, frames, R, transl, z, cols, [surf], rev, pose, free,
                         max_step=(terms.max_rotation_step or None, terms.max_translation_step or None))
    res = solve_least_squares(sp.problem, free, LMConfig(iterations=iterations, lam=lam, ftol=ftol))
    R1, t1, z1 = sp.unpack(res.values)
    cost, _ = sp.problem.cost(res.values, per_frame=not free_shape)
    cost = np.atleast_1d(cost.detach().numpy()).astype(float)
    return TrackResult(z1, R1, t1, cost, res)

"""Settings of the motion-capture fit and the choice of the stage I frames."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from shellfit.fitting.mocap.body import DEFAULT_FROZEN

__all__ = ["MocapConfig", "select_frames"]


@dataclass(frozen=True)
class MocapConfig:
    """Settings of :class:`MocapFitter` (lengths in metres, angles in radians).

    Every field is documented where it is defined (attribute docstrings, read by Sphinx autodoc). Stage I
    fits shape, marker placement and the poses of ``shape_frames`` frames; stage II (``solver="gn"``)
    tracks every frame along chains from the stage I frames (:mod:`shellfit.fitting.mocap.tracking`).
    """

    # --- marker placement (stage I) and the marker term
    offset: float = 0.0095
    """Nominal marker distance from the skin (skin plus marker radius)."""
    offset_std: float = 0.003
    """Std of the normal-offset prior (0: the offset is fixed at ``offset``)."""
    slide_std: float = 0.02
    """Std of the tangential marker slide prior (0: no slide)."""
    shape_frames: int = 12
    """Frames used by stage I, spread evenly over the selected frames and moved to nearby frames with (nearly)
    all markers visible (:func:`select_frames`); they are also stage II's chain anchors."""
    sigma: float = 0.1
    """Geman–McClure scale of the marker term (``"sigma2"`` scaling); a marker farther than it from its
    prediction stops pulling (label swaps, ghosts)."""
    sigma_start: float = 0.3
    """Stage I starts with this wide robust scale and shrinks it geometrically to ``sigma`` over
    ``stage1_rounds`` (graduated non-convexity)."""
    noise: float = 0.005
    """Marker noise level that normalises the data term (residuals in units of it)."""

    # --- priors
    pose_prior: float = 0.05
    """Weight of the L2 prior on the non-root joint rotations (stage II)."""
    pose_prior_start: tuple = (1000.0, 0.05)
    """Stage I restarts, one per value: the pose prior weight starts there and shrinks geometrically to the
    final stage I weight (a strong start makes the shape explain the marker distances before the poses may
    bend); the restart with the lowest final stage I objective is kept (with a known shape only the first is
    run)."""
    secondary: tuple = ("wrist", "pelvis", "spine05")
    """Joint-name keywords of *secondary* joints, whose pose prior is ``secondary_prior`` times stronger (a soft
    fold): the wrists, which only the hand's three markers turn (with one of WRA, WRB, FIN held out, the hand's
    rotation is otherwise free), and the bones between the root and the pelvis markers (Anny's ``pelvis.L/R``,
    root to hip joint, and ``spine05``): no marker sits on the root, so a root rotation undone by ``spine05`` and
    both ``pelvis`` bones moves the hip joints under fixed pelvis markers (in stage I fits without this prior the
    ``pelvis.L`` bone turned by up to 90 degrees)."""
    secondary_prior: float = 100.0
    """Multiplier of the pose prior on the ``secondary`` joints (1: none). Chosen on 05_03 (8 folds by limb, every
    4th frame held out, with ``stage1_joint_priors``): held-out markers 23.4 mm with the wrists x20 only, 21.3
    with the pelvis bones and spine05 x20, 20.3 x100 (x50 / x300 / x1000: 20.2 / 21.1 / 22.2)."""
    hinge_prior: float = 5.0
    """Stage II weight of the rotation of the knees and elbows off their flexion axis and of the split limb bones
    off their twist axis (:meth:`~shellfit.fitting.mocap.body.MarkerBody.hinge_axes`; 0: none). Chosen on 05_03
    (8 folds by limb, every 4th frame held out): held-out markers 25.4 mm without either prior, 23.9 with this
    one, 23.4 with the wrist prior too (hinge 1 / 20: 24.9 / 24.0); the thigh marker is the one it helps most (a
    knee that cannot twist carries the thigh's twist to the shin markers)."""
    hinge_twist: tuple = ()
    """Keywords of hinge joints that may also twist about their distal bone under ``hinge_prior`` (e.g.
    ``("lowerarm01",)``: the elbow pronates the forearm, the second limb bone being folded; :meth:`~shellfit.
    fitting.mocap.body.MarkerBody.hinge_axes`). Tried on 05_03 for the elbows: held-out markers 23.4 -> 24.2 mm
    (the wrist markers worse), so none by default."""
    rigid: tuple = ((("spine05", "spine04"), "root"), (("spine02", "spine01"), "spine01"))
    """Rigid marker bindings ``(keywords, bone)``: a marker whose most weighted bone (the model's skinning weights)
    matches one of ``keywords`` is skinned rigidly with ``bone`` (:class:`~shellfit.fitting.mocap.body.MarkerBody`;
    (): the model's weights). Anny weights the skin of the pelvis (iliac crests, sacrum: the CMU and MPI
    ``*FWT``/``*BWT`` markers) to the lower spine bones ``spine05``/``spine04`` (and some to ``spine03``/``spine02``),
    which bend with the lumbar spine, while the hip joints hang from the root through ``pelvis.L/R``: the pelvis
    markers then do not hold the hip joints (with a thigh and a waist marker held out the hip joint moved by 35 mm).
    The thorax markers (C7, CLAV, STRN, T10, RBAC: ``spine01``/``spine02`` skin) are bound to ``spine01``, a rigid
    rib cage. Chosen on 05_03 (8 folds by limb, every 4th frame held out; development runs, not recorded except the
    chosen setting, ``experiments/results/fitting_mocap_heldout_8fold_s11.json``): held-out markers 20.2 mm with Anny's
    weights, 18.5 with the pelvis bound to the root, 17.2 with the thorax to ``spine01`` as well (to ``spine02``:
    17.5; only C7, CLAV, STRN and T10: 17.9). Pelvis: only the ``spine05``/``spine04`` weights moved 20.7, 70 % of
    every weight 19.1. Tried on top, not kept: the shoulder markers on ``shoulder01`` 18.8 (pelvis binding only), the
    knee markers on the thigh 17.5, the elbow markers on the upper arm 19.4, the ankle markers on the shank 17.3."""
    stage1_joint_priors: bool = True
    """Stage I uses stage II's per-joint priors too (the ``secondary`` multipliers and the ``hinge_prior``), so
    that the marker placement is estimated with the poses split over redundant joints as stage II splits them
    (05_03, 8 folds: held-out markers 23.4 -> 22.1 mm with the previous priors)."""
    learned_prior: float = 0.012
    """Stage II weight of a Gaussian pose prior learned from fits of other sequences, when one is given
    (``MocapFitter(..., pose_prior=)``, :mod:`shellfit.fitting.mocap.prior`; 0: not used). Chosen on 05_03 with
    the prior learned from the full fits of 55_01 and 50002_hips: held-out markers 20.3 mm without it, 19.8 /
    19.3 / 19.1 / 18.8 / 19.0 at 0.001 / 0.003 / 0.006 / 0.012 / 0.025."""
    learned_min_std: float = 0.05
    """Floor of the learned prior's spread in every direction (radians, added as ``s^2 I`` to its covariance)."""
    subject_prior: float = 0.2
    """Stage II weight of a Gaussian pose prior of the sequence's *own* poses (0: none): the mean and covariance
    (:func:`~shellfit.fitting.mocap.prior.learn_pose_prior`) of the non-root local rotations at the stage I frames
    (``subject_prior_from``), spread floored by ``subject_min_std``; with ``K`` stage I frames it holds the poses
    near the affine span of those ``K`` poses (``weight / subject_min_std^2`` per squared radian off it). A joint that
    stage II's markers hold only loosely (the hand's flexion with a hand marker held out) is then pulled to where
    this subject's motion puts it given the other joints, rather than to the rest pose. Added to a learned prior's
    energy (:func:`~shellfit.fitting.mocap.prior.combine_gaussians`); needs at least two stage I frames. Chosen on
    05_03 (8 folds by limb, every 4th frame held out; development runs, not recorded): held-out markers 17.4 mm
    without it; off-span stiffness ``weight / min_std^2`` 1.2 / 5 / 20 / 40 / **80** / 200 / 500: 16.4 / 15.0 / 13.4 /
    12.7 / **12.2** / 11.8 / 11.8 mm, fit residual 5.5 / 5.6 / 5.7 / 5.9 / **6.1** / 6.4 / 7.0 mm (the knee of the curve
    kept, with the poses of ``"stage1"``); at a given stiffness the floor hardly matters. That gain came from the
    held-out markers seen by stage I: learned from the masked anchors (``"anchors"``, the default) the same setting
    gives 17.1 mm on 05_03 (recorded, ``fitting_mocap_heldout_8fold_s12_anchors.json``)."""
    subject_min_std: float = 0.05
    """Floor of the subject prior's spread in every direction (radians, ``s^2 I`` added to its covariance)."""
    subject_prior_from: str = "anchors"
    """Poses of the subject prior: ``"anchors"``, stage II's refits of the chain anchors (the stage I frames, with
    stage II's markers: held-out markers masked, outlier anchors dropped), or ``"stage1"``, stage I's poses of those
    frames (fitted with every marker). Without held-out markers the two see the same data; in a held-out evaluation
    ``"stage1"`` lets the held-out markers inform stage II's poses through the prior, so it is not the default."""
    holdout_start: str = "masked"
    """Start of stage II in a fit with ``holdout`` markers: ``"masked"``, the poses of the stage I frames fitted
    again by stage I's schedule with the held-out markers masked (the shape kept; the placement it re-estimates is
    discarded; ``timings["holdout_start_s"]``), or ``"stage1"``, stage I's poses of those frames, fitted with every
    marker. Stage II refits its anchors from this start, and where the other markers hold a joint only loosely
    (a shoulder with its marker out) the refit stops near the start: with ``"stage1"`` the held-out markers then
    inform stage II's poses. On 05_03 (development, not recorded) the held-out error with ``"stage1"`` grew from
    17.1 to 17.9 mm when the anchor refit ran 40 or 100 iterations instead of 12, and was 17.8 mm from the
    ``"masked"`` start: that 0.7 mm came from the held-out markers. No effect without held-out markers."""
    holdout_placement: str = "anchors"
    """Placement of the held-out markers of a fit with ``holdout`` markers (:meth:`MocapFitter.fit`, ``fit_folds``):
    ``"anchors"``, re-estimated from their observations in the stage I frames on stage II's poses of those frames,
    fitted without them (:func:`~shellfit.fitting.mocap.placement.refit_placement`, stage I's placement objective);
    ``"stage1"``, stage I's placement, estimated with poses fitted with every marker. Either way the held-out
    markers inform only their own placement, from the shape frames, never a pose; ``"anchors"`` places them on
    the body the other markers give, as they are predicted. No effect without held-out markers. Chosen on 05_03
    (8 folds by limb, every 4th frame held out; development runs, not recorded): held-out markers 17.1 mm with
    ``"stage1"`` (recorded, ``fitting_mocap_heldout_8fold_s12_anchors.json``), 15.9 with ``"anchors"``."""
    holdout_binding: bool = False
    """With ``holdout_placement="anchors"``: each held-out marker's *skinning* is also chosen from its observations
    in the stage I frames (:func:`~shellfit.fitting.mocap.placement.refit_binding`): the model's skin, or rigid with
    one of the three bones the model's skin weighs most (>= 0.05), whichever fits those frames best (the lowest
    placement objective, three unknowns each). Off by default: a fit without held-out markers skins every marker
    with the model's skin, so with the binding the held-out markers would be predicted by a marker model the fit
    itself does not use. A variant for studying the marker model: on 05_03 (development) held-out markers 16.72 mm
    without it, 15.83 with it (``fitting_mocap_heldout_8fold_s13.json`` / ``_s13b.json``)."""
    stage1_pose_prior: float | None = 0.5
    """Final pose prior weight of stage I (None: ``pose_prior``); stronger than stage II's so that the shape and
    placement, shared by all frames, are not fitted to contorted poses of a few frames."""
    shape_prior: float = 0.1
    """Weight of the shape prior (L2 on the betas or phenotype logits)."""
    beta_std: float = 0.0
    """Anny models: std (in units of the phenotype-induced spread of each beta) of a free beta correction added
    to the phenotype shape (0: none; unused for other models)."""
    smooth: float = 2.0
    """Weight of the first-order temporal smoothness of ``[rotations, 10 translation]`` (stage II)."""

    # --- stage I schedule
    stage1_iters: int = 60
    """L-BFGS iterations of each stage I step."""
    stage1_rounds: int = 5
    """Annealing rounds of the joint shape + pose fit (``sigma_start -> sigma``, prior start -> final)."""
    stage1_refine: int = 2
    """Alternations, after the annealing, of per-frame poses (Levenberg–Marquardt) and shape + placement."""

    # --- stage II
    solver: str = "gn"
    """Stage II solver: ``"gn"``, the engine's Levenberg–Marquardt along chains from the stage I frames
    (:func:`~shellfit.fitting.mocap.tracking.track_poses`), or ``"lbfgs"``, L-BFGS on windows of ``window``
    frames (``stage2_l2_iters`` squared, then ``stage2_iters`` robust iterations, with ``history``; each window
    starts from the last frame of the one before plus ``extrapolate`` times its velocity per frame)."""
    gn_iters: int = 12
    """Levenberg–Marquardt iterations of the stage I pose steps and of stage II's anchor frames."""
    track_iters: int = 3
    """Robust Levenberg–Marquardt iterations of every chain step (each frame from its predecessor, with the
    smoothness to it); the relative-decrease stop ``lm_ftol`` ends them early."""
    refine: int = 0
    """Jacobi refinement rounds after the seams: one step of every frame with the two-sided smoothness to its
    neighbours held at their current values (0: none; on 05_03 the seam solve below does more for less)."""
    seam_iters: int = 5
    """Levenberg–Marquardt iterations of the joint (block-tridiagonal) solve of the frames around the chain seams,
    where chains from different anchors meet (:func:`~shellfit.fitting.mocap.tracking.track_poses`; 0: none)."""
    seam_window: int = 4
    """Frames on each side of a chain seam in that solve."""
    max_rotation_step: float | None = 0.5
    """Trust radius: no joint turns by more than this in one Levenberg–Marquardt step (None: no limit; joints
    few markers pin down otherwise drift by whole turns)."""
    lm_lambda: float = 1e-3
    """Initial damping of the Levenberg–Marquardt stages (relative to ``diag(H)``)."""
    lm_ftol: float = 1e-6
    """Relative-decrease stop of the Levenberg–Marquardt stages."""
    window: int = 8
    """``solver="lbfgs"``: frames per window."""
    stage2_iters: int = 30
    """``solver="lbfgs"``: robust L-BFGS iterations per window."""
    stage2_l2_iters: int = 30
    """``solver="lbfgs"``: L-BFGS iterations with a squared marker term before the robust ones (0: none)."""
    history: int = 20
    """``solver="lbfgs"``: L-BFGS history size."""
    extrapolate: float = 0.0
    """``solver="lbfgs"``: a window starts from the last fitted frame plus this fraction of its velocity per
    frame ahead (0: the last frame, as a constant)."""

    # --- model
    frozen: tuple = DEFAULT_FROZEN
    """Joint-name keywords of joints kept at zero rotation, folded into their nearest kept ancestor."""
    seed: int = 0
    """Seed of the Trainer's generator (the global RNG is not touched)."""


def _as_tuple(v) -> tuple:
    return tuple(v) if isinstance(v, (tuple, list)) else (v,)


def select_frames(obs, count: int, completeness: float = 0.9) -> np.ndarray:
    """Stage I frames: ``count`` frames spread evenly over the sequence, each moved to the nearest
    frame where at least ``completeness`` of the most markers seen in one frame are visible.

    Parameters
    ----------
    obs : (T, M, 3) float array/tensor with NaN
    count : int
    completeness : float in (0, 1]

    Returns
    -------
    (K,) int64 array
        Sorted unique frame indices, ``K <= count``.
    """
    x = obs.numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)
    if x.ndim != 3 or x.shape[0] == 0:
        raise ValueError(f"obs: expected shape (T, M, 3) with T >= 1, got {x.shape}")
    if int(count) < 1:
        raise ValueError(f"count: expected >= 1, got {count}")
    T = x.shape[0]
    nvis = (~np.isnan(x).any(-1)).sum(1)                     # (T,)
    good = np.flatnonzero(nvis >= completeness * nvis.max())
    target = np.linspace(0, T - 1, min(int(count), T))
    pick = good[np.abs(good[None, :] - target[:, None]).argmin(1)]
    return np.unique(pick).astype(np.int64)

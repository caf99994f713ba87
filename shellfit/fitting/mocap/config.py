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

    Attributes
    ----------
    offset, offset_std : float
        Nominal marker distance from the skin and the std of its prior (0: fixed at ``offset``).
    slide_std : float
        Std of the tangential marker slide prior (0: no slide).
    shape_frames : int
        Frames used by stage I (spread evenly over the selected frames, moved to nearby frames with
        (nearly) all markers visible: :func:`select_frames`).
    sigma : float
        Geman–McClure scale of the marker term (``"sigma2"`` scaling).
    sigma_start : float
        Stage I starts with this wide robust scale and shrinks it geometrically to ``sigma`` over
        ``stage1_rounds`` (graduated non-convexity; label swaps stop pulling once it is small).
    pose_prior_start : float or tuple of float
        Stage I restarts, one per value: the pose prior weight starts there and shrinks
        geometrically to ``pose_prior`` (a strong start makes the shape explain the marker
        distances before the poses may bend: without it a body of the wrong height fits the
        markers with contorted limbs); the restart with the lowest final stage I objective is
        kept (with a known shape only the first is run).
    noise : float
        Marker noise level that normalises the data term (residuals are measured in units of it).
    pose_prior, shape_prior, smooth : float
        Weights of the pose L2 prior (non-root joints), the shape prior and the first-order temporal
        smoothness (stage II, pose and translation to the previous frames).
    stage1_pose_prior : float or None
        Final pose prior weight of stage I (None: ``pose_prior``); stronger than stage II's so that
        the shape and marker placement, shared by all frames, are not fitted to contorted poses of
        the few stage I frames.
    beta_std : float
        Anny models: std (in units of the phenotype-induced spread of each beta) of the free beta
        correction added to the phenotype shape (0 would forbid it; not used for other models).
    stage1_rounds : int
        Stage I annealing rounds of the joint shape + pose fit (L-BFGS, ``sigma_start -> sigma``,
        ``pose_prior_start -> pose_prior``).
    stage1_refine : int
        Stage I alternations, after the annealing, of per-frame poses (Levenberg–Marquardt) and
        shape + marker placement (L-BFGS).
    stage1_iters, stage2_iters : int
        L-BFGS iterations of each stage I step / of each stage II window (robust term).
    stage2_l2_iters : int
        Stage II iterations with a squared marker term before the robust one (0: none).
    history : int
        L-BFGS history of stage II.
    solver : {"gn", "lbfgs"}
        Stage II solver: the engine's Levenberg–Marquardt on the pose problem
        (:func:`~shellfit.fitting.mocap.problems.pose_problem`) or L-BFGS on the terms.
    lm_lambda, lm_ftol : float
        Initial damping and relative-decrease stop of the Levenberg–Marquardt stages.
    extrapolate : float
        Stage II warm start of a window: the last fitted frame plus this fraction of its velocity
        per frame ahead (0: the last frame, as a constant).
    gn_iters, gn_l2_iters : int
        Levenberg–Marquardt iterations per window, the first ``gn_l2_iters`` with a squared marker term.
    window : int
        Frames optimised jointly in stage II.
    track_iters : int
        Stage II sequential warm start: before a window's joint solve, each of its frames starts from
        the frame before it and takes this many robust Levenberg–Marquardt steps alone (0: every frame
        of the window starts from the frame before the window).
    max_rotation_step : float or None
        Stage II trust radius: no joint turns by more than this (radians) in one Levenberg–Marquardt
        step (None: no limit; joints that few markers pin down otherwise drift by whole turns).
    frozen : tuple of str
        Joint-name keywords of joints kept at zero rotation (folded into their parents).
    seed : int
    """

    offset: float = 0.0095
    offset_std: float = 0.003
    slide_std: float = 0.02
    shape_frames: int = 12
    sigma: float = 0.1
    sigma_start: float = 0.3
    noise: float = 0.005
    pose_prior: float = 0.05
    pose_prior_start: tuple = (1000.0, 0.05)
    stage1_pose_prior: float | None = 0.5
    shape_prior: float = 0.1
    beta_std: float = 0.0
    smooth: float = 2.0
    stage1_iters: int = 60
    stage1_rounds: int = 5
    stage1_refine: int = 2
    stage2_iters: int = 30
    stage2_l2_iters: int = 30
    solver: str = "gn"
    gn_iters: int = 12
    gn_l2_iters: int = 3
    history: int = 20
    window: int = 8
    track_iters: int = 5
    refine: int = 2
    max_rotation_step: float | None = 0.5
    lm_lambda: float = 1e-3
    extrapolate: float = 0.0
    lm_ftol: float = 1e-6
    frozen: tuple = DEFAULT_FROZEN
    seed: int = 0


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

"""Initial per-frame alignment of shape under clothing (stage 1), on the engine.

Frame 0 starts from the coverage-scored pose search (:mod:`~shellfit.fitting.clothing.initialise`,
``initialise = "search"``, default; every later frame is also searched and the lower coverage score
kept, see :func:`align_sequence`) or (``"yaw"``) from the best of ``yaw_candidates`` rotations about the up axis (centroids matched;
all candidates tracked in one batched engine solve), later frames from the previous frame and
(``predict``) its constant-velocity prediction and the prior mean pose; each start is aligned
coarse-to-fine over the kinematic tree (root; torso and proximal limbs; distal limbs; fingers and
toes) with a per-frame shape, and the start with the lowest final objective is kept.
"""
from __future__ import annotations

import logging

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, special_procrustes
from shellfit.fitting.clothing.body import SkinnedBody
from shellfit.fitting.clothing.config import ClothingConfig
from shellfit.fitting.clothing.initialise import PoseSearch
from shellfit.fitting.clothing.terms import ScanFrames
from shellfit.fitting.clothing.tracking import TrackTerms, track

__all__ = ["stage_terms", "align_sequence"]

log = logging.getLogger(__name__)

LEVELS = ((0,), (0, 1), (0, 1, 2), (0, 1, 2, 3))


def stage_terms(cfg: ClothingConfig, mode: str) -> TrackTerms:
    """Tracking terms of the alignment (``"align"``), the clothing-aware levels (``"shape"``) and the
    per-frame scheme's tracking (``"track"``)."""
    t = cfg.terms
    caps = dict(max_rotation_step=t.step_rotation, max_translation_step=t.step_translation)
    if mode == "align":
        return TrackTerms("align", sigma_skin=t.sigma_skin, sigma_cloth=t.sigma_align, reverse=t.reverse,
                          pose_prior=t.pose_prior, fine_prior=t.fine_prior, shape_prior=t.shape_prior, **caps)
    return TrackTerms("track", sigma_skin=t.sigma_skin, reverse=t.reverse, skin=t.skin_weight,
                      sigma_cloth=t.sigma_shape if mode == "shape" else t.sigma_track,
                      pose_prior=t.pose_prior, fine_prior=t.fine_prior, shape_prior=t.shape_prior, **caps)


def _init_rigid(body: SkinnedBody, cfg: ClothingConfig, z, frame: ScanFrames, up: int):
    """Orientation (best yaw, batched over the candidates) and translation of the first frame."""
    J = body.model.num_joints
    rv, rj = body.rest(z)
    c0 = rv.mean(0)
    pts = frame.points[0]
    n = cfg.align.yaw_candidates
    R = torch.eye(3, dtype=torch.float64).repeat(n, J, 1, 1)
    t = torch.zeros(n, 3, dtype=torch.float64)
    for i, a in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        aa = torch.zeros(3, dtype=torch.float64)
        aa[up] = float(a)
        R[i, 0] = axis_angle_to_matrix(aa)
        t[i] = torch.as_tensor(pts.mean(0)) - (R[i, 0] @ (c0 - rj[0]) + rj[0])
    r = track(body, frame.subset([0] * n), R, t, z, stage_terms(cfg, "align"), groups=(0,), iterations=3)
    k = int(np.argmin(r.cost))
    return r.R[k], r.transl[k]


def _align(body, cfg: ClothingConfig, z, R, t, frame: ScanFrames, first: bool):
    """Coarse-to-fine alignment of one frame for each setting of ``robust_levels``; returns
    ``(z, R, t, cost)`` of the lowest clothing-aware objective (one setting: its final objective)."""
    it = cfg.align.iterations * (cfg.align.first_frame_factor if first else 1)
    best = None
    for robust in cfg.align.robust_levels:
        z1, R1, t1 = z, R[None], t[None]
        for k, groups in enumerate(LEVELS):
            terms = stage_terms(cfg, "align" if k < robust else "shape")
            r = track(body, frame, R1, t1, z1, terms, groups=groups, free_shape=cfg.align.free_shape, iterations=it)
            z1, R1, t1, cost = r.z, r.R, r.transl, float(r.cost[0])
        if len(cfg.align.robust_levels) > 1:
            cost = float(track(body, frame, R1, t1, z1, stage_terms(cfg, "shape"), free_shape=True,
                               iterations=0).cost[0])
        if best is None or cost < best[3]:
            best = (z1, R1[0], t1[0], cost)
    return best


def _starts(cfg: ClothingConfig, Rs, ts, frames: ScanFrames, f: int):
    """Initial poses of frame ``f >= 1``: the previous pose, and (``predict``) its constant-velocity
    prediction ``R_c(f-1) R_c(f-2)^T R_c(f-1)`` per joint and the zero pose with the previous orientation."""
    shift = torch.as_tensor(frames.points[f].mean(0) - frames.points[f - 1].mean(0))
    out = [(Rs[-1], ts[-1] + shift)]
    if cfg.align.predict and len(Rs) >= 2:
        out.append((special_procrustes(Rs[-1] @ Rs[-2].transpose(-1, -2) @ Rs[-1]), ts[-1] + shift))
    if cfg.align.predict:
        R0 = torch.eye(3, dtype=Rs[-1].dtype).repeat(len(Rs[-1]), 1, 1)
        R0[0] = Rs[-1][0]
        out.append((R0, ts[-1] + shift))
    return out


def _searched(body, cfg: ClothingConfig, z, frame: ScanFrames, up: int, warm=None, search: PoseSearch | None = None):
    """The frame aligned from the coverage-scored pose search (:mod:`~shellfit.fitting.clothing.initialise`;
    ``search``: one already set up for this scan): the search from the zero pose (and, ``warm = (z, R, t)``,
    from the warm-started alignment with its orientation kept), its ``init_refine`` best candidates refined by
    :func:`_align`; the result of lowest coverage score (``warm`` included) as ``(z, R, t, score)``."""
    if search is None:
        search = PoseSearch(body, frame.points[0], up, cfg.align, seed=cfg.sampling.seed)
    cands = search.search(z)
    if warm is not None:
        cands = sorted(cands + search.search(warm[0], warm[1], warm[2], orientation=False), key=lambda r: r.score)
    out = [] if warm is None else [tuple(warm) + (search.score_pose(*warm),)]
    for c in cands[: cfg.align.init_refine]:
        z1, R1, t1, _ = _align(body, cfg, z, c.R, c.transl, frame, first=False)
        out.append((z1, R1, t1, search.score_pose(z1, R1, t1)))
    log.debug("searched frame: scores %s", [round(o[3], 4) for o in out])
    return min(out, key=lambda o: o[3])


def align_sequence(body: SkinnedBody, cfg: ClothingConfig, frames: ScanFrames, up: int, callbacks=()):
    """Stage 1 over all frames, warm-started; with ``align.initialise == "search"`` frame 0 is aligned
    from the pose search, and every later frame also (the lower coverage score kept) unless
    ``align.lost_ratio > 0`` and its warm-started score is at most ``lost_ratio`` times the previous
    frame's. Returns per-frame shapes ``(T, P)``, rotations ``(T, J, 3, 3)`` and translations ``(T, 3)``."""
    z = torch.zeros(body.num_shape, dtype=torch.float64)
    zs, Rs, ts = [], [], []
    search = cfg.align.initialise == "search"
    prev = None
    for f in range(len(frames)):
        frame = frames.subset([f])
        z0 = z
        ps = PoseSearch(body, frame.points[0], up, cfg.align, seed=cfg.sampling.seed) if search else None
        if f == 0 and search:
            z, R, t, prev = _searched(body, cfg, z0, frame, up, search=ps)
        else:
            starts = [_init_rigid(body, cfg, z, frame, up)] if f == 0 else _starts(cfg, Rs, ts, frames, f)
            z, R, t, _ = min((_align(body, cfg, z0, R, t, frame, first=f == 0) for R, t in starts),
                             key=lambda x: x[3])
            if search:
                sc = ps.score_pose(z, R, t) if cfg.align.lost_ratio > 0 else None
                if sc is None or sc > cfg.align.lost_ratio * prev:
                    z, R, t, sc = _searched(body, cfg, z0, frame, up, warm=(z, R, t), search=ps)
                prev = sc
        zs.append(z)
        Rs.append(R)
        ts.append(t)
        for cb in callbacks:
            cb("align", f)
    return torch.stack(zs), torch.stack(Rs), torch.stack(ts)

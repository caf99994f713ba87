"""Initial per-frame alignment of shape under clothing (stage 1), on the engine.

Frame 0 starts from the coverage-scored pose search (:mod:`~shellfit.fitting.clothing.initialise`,
``initialise = "search"``, default; every later frame is also searched and the lower coverage score
kept, see :func:`align_sequence`) or (``"yaw"``) from the best of ``yaw_candidates`` rotations about the up axis (centroids matched;
all candidates tracked in one batched engine solve), later frames from the previous frame and
(``predict``) its constant-velocity prediction and the prior mean pose; each start is aligned
coarse-to-fine over the kinematic tree (root; torso and proximal limbs; distal limbs; fingers and
toes) with a per-frame shape, and the start with the lowest final objective is kept.

**Height search** (``align.init_heights``): the alignment stays in the basin of its start shape (its
2 cm Geman–McClure kernel gets no pull from scan points beyond the head and feet), so frame 0's pose
search also starts from shapes whose rest height matches factors of the scan's up extent
(:func:`height_shape`, a 1-D bisection along the rest height's gradient in shape space); the
candidates of all starts are pooled and the refined one of lowest coverage score is kept, so a
ground-truth-free score chooses the height.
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
from shellfit.fitting.scans._validate import up_axis
from shellfit.fitting.scans.checks import scan_extent

__all__ = ["stage_terms", "align_sequence", "rest_height", "height_shape"]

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


def rest_height(body: SkinnedBody, z: torch.Tensor, up: int) -> float:
    """Extent (metres) of the rest body of shape ``z (P,)`` along the up axis ``up``."""
    with torch.no_grad():
        rv = body.rest(z)[0][:, up]
    return float(rv.max() - rv.min())


def bisect(inside, a: float, b: float, steps: int) -> tuple[float, float]:
    """``(a, b)`` after ``steps`` halvings of ``[a, b]`` that keep ``inside(a)`` true and ``inside(b)``
    false (``inside`` monotone on the interval)."""
    for _ in range(steps):
        m = 0.5 * (a + b)
        if inside(m):
            a = m
        else:
            b = m
    return a, b


def height_shape(body: SkinnedBody, z: torch.Tensor, height: float, up: int, span: float = 8.0,
                 steps: int = 40) -> torch.Tensor:
    r"""Shape ``z + s d`` whose rest height (:func:`rest_height`) is ``height`` (metres).

    ``d`` is the unit gradient of the rest height at ``z`` (the up-coordinate tangents of the
    highest minus the lowest rest vertex, :meth:`SkinnedBody.rest_tangents`), so the other shape
    directions move as little as possible; ``s`` in ``[-span, span]`` by bisection of
    ``h(s) - height`` (``steps`` halvings); a height out of reach gives the nearer end.

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
        Shape to start from.
    height : float
        Target rest height (metres), > 0.
    up : int
        Up axis (0, 1, 2).

    Returns
    -------
    (P,) float64 tensor
    """
    if not (np.isfinite(height) and height > 0):
        raise ValueError(f"height: expected a positive height in metres, got {height!r}")
    up = up_axis(up)
    z = z.detach()
    with torch.no_grad():
        rv = body.rest(z)[0]
    T = body.rest_tangents(z)[0]                                        # (P, V, 3)
    g = T[:, int(rv[:, up].argmax()), up] - T[:, int(rv[:, up].argmin()), up]
    if not float(g.norm()) > 0:
        log.warning("height_shape: the rest height does not change with the shape; start unchanged")
        return z.clone()
    d = g / g.norm()
    f = lambda s: rest_height(body, z + s * d, up) - height            # noqa: E731
    a, b = -float(span), float(span)
    if f(a) >= 0:
        return z + a * d
    if f(b) <= 0:
        return z + b * d
    a, b = bisect(lambda s: f(s) < 0, a, b, steps)
    return z + 0.5 * (a + b) * d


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


def _searched(body, cfg: ClothingConfig, z, frame: ScanFrames, up: int, warm=None, search: PoseSearch | None = None,
              heights: bool = False):
    """The frame aligned from the coverage-scored pose search (:mod:`~shellfit.fitting.clothing.initialise`;
    ``search``: one already set up for this scan): the search from the zero pose (and, ``warm = (z, R, t)``,
    from the warm-started alignment with its orientation kept), its ``init_refine`` best candidates refined by
    :func:`_align`; the result of lowest coverage score (``warm`` included) as ``(z, R, t, score)``.

    ``heights`` (frame 0): the search also starts from the shapes of rest height ``align.init_heights`` x the
    scan's up extent (:func:`height_shape`); the candidates of all starts are pooled, the ``init_refine``
    best of them and the best of ``z``'s own start are refined, each from its start's shape."""
    if search is None:
        search = PoseSearch(body, frame.points[0], up, cfg.align, seed=cfg.sampling.seed)
    cands = [(z, c) for c in search.search(z)]
    if warm is not None:
        cands += [(z, c) for c in search.search(warm[0], warm[1], warm[2], orientation=False)]
    extra = heights and bool(cfg.align.init_heights)
    if extra:
        ext = scan_extent(frame.points[0], up)
        for h in cfg.align.init_heights:
            zh = height_shape(body, z, h * ext, up)
            cands += [(zh, c) for c in search.search(zh)]
    order = sorted(range(len(cands)), key=lambda i: cands[i][1].score)    # stable: ties keep the earlier start
    pick = order[: cfg.align.init_refine]
    if extra and 0 not in pick:                        # the best candidate of z's own start (search sorts it first)
        pick.append(0)
    out = [] if warm is None else [tuple(warm) + (search.score_pose(*warm),)]
    for i in pick:
        zc, c = cands[i]
        z1, R1, t1, _ = _align(body, cfg, zc, c.R, c.transl, frame, first=False)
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
            z, R, t, prev = _searched(body, cfg, z0, frame, up, search=ps, heights=True)
            log.info("frame 0 aligned: rest height %.3f m, scan up extent %.3f m", rest_height(body, z, up),
                     scan_extent(frame.points[0], up))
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

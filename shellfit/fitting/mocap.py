r"""Motion-capture fitting with a skinned body model, MoSh-style (Loper, Mahmood, Black, SIGGRAPH Asia 2014).

Markers are *latent points attached to the body*: marker ``m`` sits at a barycentric point of a
rest-shape triangle, slides tangentially by ``s_m`` (two coordinates in the triangle's frame) and
is pushed out along the interpolated normal by ``d_m`` (default 9.5 mm, skin plus marker radius):

.. math:: \bar m_m(\beta) = \sum_k b_{mk} \bar v_{f_{mk}}(\beta) + s_{m1} u_{m1} + s_{m2} u_{m2} + d_m n_m(\beta),

and follows the body by linear blend skinning with the barycentric blend of its triangle's vertex
weights, ``m_m = (\sum_c w_{mc} A_c(\theta, \beta)) \bar m_m``. Only the markers are skinned (not
the mesh), and joints that carry no marker motion (fingers, toes, eyes by default) are folded
into their nearest kept ancestor, which is exact while their rotations are zero; so a frame costs a
forward-kinematics pass over a few dozen joints and ``M`` skinned points.

Stage I (a subset of frames with (nearly) all markers visible, :func:`select_frames`): body shape
(Anny phenotypes through a sigmoid, or betas with an L2 prior for other models), the marker
placements (normal offset with a Gaussian prior around its nominal value, tangential slide with a
zero-mean prior) and the poses of those frames, with a pose prior. Shape and pose are coupled
(a body of the wrong height fits markers to a millimetre with bent, twisted limbs), so the schedule
is graduated: rigid alignment, then rounds of per-frame Levenberg–Marquardt poses and a *joint*
L-BFGS step on shape + poses in which the pose prior falls geometrically from a strong start and
the Geman–McClure scale from a wide one (the placement is freed in the second half), then
alternations at the final weights and a last joint step. Restarts from several pose prior starts
keep the lowest final objective. Stage II (every frame, in short windows
warm-started from the previous window): pose and translation with the shape and markers fixed,
temporal smoothness to the previous frames, a robust Geman–McClure marker term (``sigma^2 r^2 /
(r^2 + sigma^2)``, label swaps and outliers stop pulling beyond ``sigma``) and missing (NaN)
markers masked.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from shellfit.body.anny import is_anny_model
from shellfit.body.markers import MarkerSet, match_labels
from shellfit.fitting.losses import l2_prior, marker_loss, marker_residuals, temporal_smoothness
from shellfit.fitting.marker_body import DEFAULT_FROZEN, MarkerBody, gauss_newton_poses, rigid_init
from shellfit.fitting.trainer import Stage, Trainer

__all__ = ["MocapConfig", "MarkerBody", "MocapFit", "MocapFitter", "fit_mocap", "rigid_init", "gauss_newton_poses",
           "DEFAULT_FROZEN", "select_frames", "render_mocap_report"]

log = logging.getLogger(__name__)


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
        Stage II solver: Levenberg–Marquardt (:func:`gauss_newton_poses`) or L-BFGS on the terms.
    gn_iters, gn_l2_iters : int
        Levenberg–Marquardt iterations per window, the first ``gn_l2_iters`` with a squared marker term.
    window : int
        Frames optimised jointly in stage II.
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


class _ShapeParams(torch.nn.Module):
    def __init__(self, shape, M, orient, transl, nj, offset, nb):
        super().__init__()
        self.shape = torch.nn.Parameter(shape.clone())
        # marker placement, whitened by its prior: normal = offset + offset_std * u, slide = slide_std * w
        self.u = torch.nn.Parameter(torch.zeros(M, dtype=shape.dtype))
        self.w = torch.nn.Parameter(torch.zeros(M, 2, dtype=shape.dtype))
        self.orient = torch.nn.Parameter(orient.clone())
        self.transl = torch.nn.Parameter(transl.clone())
        self.pose = torch.nn.Parameter(torch.zeros(orient.shape[0], nj - 1, 3, dtype=shape.dtype))
        self.dbeta = torch.nn.Parameter(torch.zeros(nb, dtype=shape.dtype))


class _PoseParams(torch.nn.Module):
    def __init__(self, W, nj, dtype):
        super().__init__()
        self.orient = torch.nn.Parameter(torch.zeros(W, 3, dtype=dtype))
        self.transl = torch.nn.Parameter(torch.zeros(W, 3, dtype=dtype))
        self.pose = torch.nn.Parameter(torch.zeros(W, nj - 1, 3, dtype=dtype))


@dataclass
class MocapFit:
    """Result of :meth:`MocapFitter.fit`.

    Attributes
    ----------
    betas : (1, K) float64 tensor
    shape : (P,) float64 tensor
        The optimised shape parameters (Anny phenotype logits, or betas).
    pose : (T, J, 3) float64 tensor
        Axis-angle, all joints, root first.
    transl : (T, 3) float64 tensor
    markers : MarkerSet
        Fitted placement (faces/bary of the layout, fitted normal offsets; the slide is in
        ``slide``).
    slide : (M, 2) float64 tensor
    residuals : (T, M) float64 array
        Marker distances (metres), NaN where missing.
    frames : (T,) int array
        Frame indices fitted.
    timings : dict
        ``stage1_s``, ``stage2_s``, ``fps`` (stage II frames per second).
    predicted : (T, M, 3) float64 array or None
        Fitted model markers (metres; slide included).
    observed : (T, M, 3) float64 array or None
        The observed markers matched to ``markers`` (NaN where missing).
    """

    betas: torch.Tensor
    shape: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    markers: MarkerSet
    slide: torch.Tensor
    residuals: np.ndarray
    frames: np.ndarray
    timings: dict = field(default_factory=dict)
    predicted: np.ndarray | None = None
    observed: np.ndarray | None = None

    def summary(self) -> dict:
        """``rms_mm, mean_mm, max_mm`` over all visible marker observations, ``frames``, per-frame RMS."""
        r = self.residuals[~np.isnan(self.residuals)] * 1000.0
        per = np.sqrt(np.nanmean(self.residuals ** 2, axis=1)) * 1000.0 if self.residuals.size else np.zeros(0)
        return {"rms_mm": float(np.sqrt(np.mean(r ** 2))) if r.size else float("nan"),
                "mean_mm": float(r.mean()) if r.size else float("nan"),
                "max_mm": float(r.max()) if r.size else float("nan"),
                "median_frame_rms_mm": float(np.nanmedian(per)) if per.size else float("nan"),
                "frames": int(len(self.frames)), **self.timings}


class MocapFitter:
    """MoSh-style fitting of a body model to marker trajectories (set-up once, :meth:`fit` per sequence).

    Parameters
    ----------
    model : BodyModel
    markers : MarkerSet
        Nominal layout on ``model.faces`` (offsets are replaced by ``config.offset``).
    config : MocapConfig
    callbacks : sequence of Callback
        Passed to the stage II :class:`~shellfit.fitting.trainer.Trainer`.
    """

    def __init__(self, model, markers: MarkerSet, config: MocapConfig = MocapConfig(), callbacks=()):
        if config.solver not in ("gn", "lbfgs"):
            raise ValueError(f"config.solver: expected 'gn' or 'lbfgs', got {config.solver!r}")
        if config.window < 1 or config.shape_frames < 1:
            raise ValueError(f"config: window and shape_frames must be >= 1, got {config.window}, {config.shape_frames}")
        for k in ("sigma", "sigma_start", "noise"):
            if not getattr(config, k) > 0:
                raise ValueError(f"config.{k}: expected a positive number, got {getattr(config, k)!r}")
        for k in ("pose_prior", "shape_prior", "smooth"):
            if not getattr(config, k) >= 0:
                raise ValueError(f"config.{k}: expected a non-negative number, got {getattr(config, k)!r}")
        if config.stage1_pose_prior is not None and not config.stage1_pose_prior >= 0:
            raise ValueError(f"config.stage1_pose_prior: expected None or >= 0, got {config.stage1_pose_prior!r}")
        starts = _as_tuple(config.pose_prior_start)
        if not starts or not all(float(v) >= 0 for v in starts):
            raise ValueError(f"config.pose_prior_start: expected non-negative numbers, got {config.pose_prior_start!r}")
        self.model, self.config, self.callbacks = model, config, list(callbacks)
        self.layout = markers
        self.dtype = torch.float64

    def _body(self, names):
        ms = self.layout.subset(names)
        return MarkerBody(self.model, ms, self.config.frozen, self.dtype)

    def fit(self, points, labels, frames=None, checkpoint=None, shape=None) -> MocapFit:
        """Fit a sequence.

        Parameters
        ----------
        points : (T, N, 3) float array
            Marker positions (metres), NaN where missing.
        labels : sequence of str, length N
            C3D labels (``Subject:`` prefixes allowed); labels not in the layout are ignored
            (and logged).
        frames : slice, sequence of int or None
            Frames to fit (default all).
        checkpoint : path or None
            Stage II checkpoint (resume an interrupted fit).
        shape : (P,) float tensor or None
            Known shape parameters (Anny: phenotype logits; otherwise betas), kept fixed; stage I
            then estimates only the marker placement and the poses.

        Returns
        -------
        MocapFit
        """
        cfg = self.config
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise ValueError(f"points: expected shape (T, N, 3), got {pts.shape}")
        if len(labels) != pts.shape[1]:
            raise ValueError(f"labels: expected {pts.shape[1]} labels, got {len(labels)}")
        idx = np.arange(pts.shape[0])
        if frames is not None:
            idx = idx[frames] if isinstance(frames, slice) else np.asarray(frames, dtype=np.int64)
        if len(idx) == 0:
            raise ValueError("frames: selects no frame")
        match = match_labels(labels, self.layout.names)
        if len(match.marker_index) < 4:
            raise ValueError(f"labels: only {len(match.marker_index)} labels match the marker layout "
                             f"({list(self.layout.names)[:6]}...)")
        names = [self.layout.names[i] for i in match.marker_index.tolist()]
        body = self._body(names)
        obs = torch.as_tensor(pts[idx][:, match.label_index.numpy()], dtype=self.dtype)   # (T, M, 3)
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        shape, dbeta, normal, slide, first = self._stage1(body, obs, names, shape)
        t1 = time.perf_counter()
        with torch.no_grad():
            betas = body.betas(shape[None], None if dbeta is None else dbeta[None])
            rest_v, rest_j = body.rest(betas)
        orient, pose, transl = self._stage2(body, obs, rest_v, rest_j, normal, slide, first, checkpoint)
        t2 = time.perf_counter()
        with torch.no_grad():
            pred = body.markers_at(rest_v, rest_j, orient, pose, transl, normal, slide)
            dist, vis = marker_residuals(pred, obs)
            res = torch.where(vis, dist, torch.full_like(dist, float("nan"))).numpy()
            full = body.full_pose(orient, pose)
        placed = MarkerSet(tuple(names), body.markers.faces, body.markers.bary, normal.detach().clone())
        T = len(idx)
        return MocapFit(betas=betas.detach(), shape=shape.detach(), pose=full, transl=transl.detach(),
                        markers=placed, slide=slide.detach(), residuals=res, frames=idx,
                        timings={"stage1_s": t1 - t0, "stage2_s": t2 - t1, "fps": T / max(t2 - t1, 1e-9)},
                        predicted=pred.detach().numpy(), observed=obs.numpy())

    # ------------------------------------------------------------------ stage I
    def _initial_shape(self):
        if is_anny_model(self.model):
            return torch.zeros(len(self.model.extras["anny_phenotype_labels"]), dtype=self.dtype)
        return torch.zeros(self.model.num_betas, dtype=self.dtype)

    def _stage1(self, body: MarkerBody, obs: torch.Tensor, names, known=None):
        cfg = self.config
        sel = torch.as_tensor(select_frames(obs, cfg.shape_frames))
        sub = obs[sel]
        shape0 = self._initial_shape() if known is None else torch.as_tensor(known, dtype=self.dtype).reshape(-1)
        with torch.no_grad():
            v0, j0 = body.rest(body.betas(shape0[None]))
            m0 = body.marker_positions(v0[None], torch.full((body.num_markers,), cfg.offset, dtype=self.dtype))[0]
        o0, t0 = rigid_init(body, m0, j0, sub, names)
        nb = self.model.num_betas if body.anny and cfg.beta_std > 0 else 0
        bstd = body.beta_std() * cfg.beta_std if nb else None
        scale = 1.0 / (cfg.noise ** 2)

        def placement(p):
            return cfg.offset + cfg.offset_std * p.u, cfg.slide_std * p.w

        def predict(p):
            rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
            return body.markers_at(rv, rj, p.orient, p.pose, p.transl, *placement(p))

        R = max(1, int(cfg.stage1_rounds))
        pp1 = cfg.pose_prior if cfg.stage1_pose_prior is None else cfg.stage1_pose_prior
        # graduated non-convexity: the robust scale and the pose prior start wide / strong and shrink
        # geometrically to their final values over the rounds (the first rounds fit the bone lengths
        # with the shape, not with contorted poses; label swaps are ignored once sigma is small)
        sig = [cfg.sigma_start ** (1 - a) * cfg.sigma ** a for a in np.linspace(0, 1, R)] if R > 1 else [cfg.sigma]

        def data_term(sigma):
            return lambda p: scale * marker_loss(predict(p), sub, "gm", sigma)

        terms = {
            "data": data_term(cfg.sigma),
            "pose": lambda p: l2_prior(p.pose),
            "shape": lambda p: l2_prior(p.shape) + (l2_prior(p.dbeta, 0.0, bstd) if p.dbeta.numel() else 0.0),
            "offset": lambda p: l2_prior(p.u) + l2_prior(p.w),
        }
        for r in range(R):
            terms[f"data-{r}"] = data_term(sig[r])
        terms["data-rigid"] = data_term(max(sig[0], cfg.sigma))
        it = cfg.stage1_iters
        place = (("u",) if cfg.offset_std > 0 else ()) + (("w",) if cfg.slide_std > 0 else ())
        shape_keys = ("shape", "dbeta") if known is None else ()
        free_all = ("orient", "transl", "pose") + shape_keys + place

        def gn_poses(r, pose_prior):
            def solve(trainer, stage, weights):
                p = trainer.params
                with torch.no_grad():
                    rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
                    nrm, sld = placement(p)
                return gauss_newton_poses(body, rv, rj, nrm, sld, p.orient.data, p.pose.data, p.transl.data, sub,
                                          scale=scale, sigma=sig[r], pose_prior=pose_prior, smooth=0.0,
                                          iterations=cfg.gn_iters, l2_iterations=0)
            return solve

        def schedule(pp_start):
            ppw = [pp_start ** (1 - a) * pp1 ** a for a in np.linspace(0, 1, R)] if R > 1 else [pp1]
            stages = [Stage("rigid", it, {"data-rigid": 1.0}, free=("orient", "transl"))]
            # 1) joint shape + poses (L-BFGS), annealed: the coupled problem, where alternating blocks
            #    stall (poses bent to make up for a wrong body height)
            for r in range(R):
                w = {f"data-{r}": 1.0, "pose": ppw[r]}
                stages.append(Stage(f"poses-a{r}", cfg.gn_iters, w, free=("orient", "transl", "pose"),
                                    solver=gn_poses(r, ppw[r])))
                free = shape_keys + (place if 2 * r >= R - 1 else ())
                if free:
                    stages.append(Stage(f"joint-{r}", it, {**w, "shape": cfg.shape_prior, "offset": 1.0},
                                        free=("orient", "transl", "pose") + free))
            # 2) refinement at the final weights: poses by Levenberg–Marquardt, then shape + placement
            final = {"data": 1.0, "pose": pp1}
            for r in range(int(cfg.stage1_refine)):
                stages.append(Stage(f"poses-{r}", cfg.gn_iters, final, free=("orient", "transl", "pose"),
                                    solver=gn_poses(R - 1, pp1)))
                if shape_keys + place:
                    stages.append(Stage(f"shape-{r}", it, {**final, "shape": cfg.shape_prior, "offset": 1.0},
                                        free=shape_keys + place))
            stages.append(Stage("all", 2 * it, {**final, "shape": cfg.shape_prior, "offset": 1.0}, free=free_all))
            return stages

        best = None
        starts = _as_tuple(cfg.pose_prior_start)
        if known is not None or R == 1:                      # one round: the start is not used
            starts = starts[:1]
        for pp_start in starts:                              # restarts: the lowest final objective wins
            prm = _ShapeParams(shape0, body.num_markers, o0, t0, body.num_joints, cfg.offset, nb)
            hist = Trainer(prm, terms, schedule(float(pp_start)), seed=cfg.seed).fit().history
            for h in hist:
                log.debug("stage I (start %g) %s: %s", pp_start, h["stage"],
                          {k: round(v, 4) for k, v in h.items() if isinstance(v, float)})
            log.info("stage I start %g: objective %.6g", pp_start, hist[-1]["total"])
            if best is None or hist[-1]["total"] < best[0]:
                best = (hist[-1]["total"], prm)
        prm = best[1]
        log.info("stage I: %d frames, shape %s", len(sel), prm.shape.detach().numpy().round(3))
        first = {k: getattr(prm, k)[:1].detach().clone() for k in ("orient", "pose", "transl")}   # first stage I frame
        normal, slide = (t.detach() for t in placement(prm))
        return prm.shape.detach(), prm.dbeta.detach() if prm.dbeta.numel() else None, normal, slide, first

    # ------------------------------------------------------------------ stage II
    def _stage2(self, body: MarkerBody, obs: torch.Tensor, rest_v, rest_j, normal, slide, first, checkpoint):
        cfg = self.config
        T, W = obs.shape[0], max(1, int(cfg.window))
        starts = list(range(0, T, W))
        prm = _PoseParams(W, body.num_joints, self.dtype)
        scale = 1.0 / (cfg.noise ** 2)
        state = {"obs": obs[:W], "prev": None, "n": W}
        with torch.no_grad():                                # warm start: stage I's first frame
            for k, v in first.items():
                getattr(prm, k)[:] = v

        def data(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "gm", cfg.sigma)

        def vec(p, n):
            return torch.cat([p.orient[:n], p.pose[:n].reshape(n, -1), p.transl[:n] * 10.0], 1)

        def smooth(p):
            return temporal_smoothness(vec(p, state["n"]), 1, state["prev"])

        def data_l2(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "squared")

        terms = {"data": data, "data_l2": data_l2, "pose": lambda p: l2_prior(p.pose[:state["n"]]), "smooth": smooth}
        reg = {"pose": cfg.pose_prior, "smooth": cfg.smooth}
        it, l2 = int(cfg.stage2_iters), int(cfg.stage2_l2_iters)
        if cfg.solver == "gn":
            def solve(trainer, stage, weights):
                n = state["n"]
                return gauss_newton_poses(body, rest_v, rest_j, normal, slide, prm.orient.data[:n], prm.pose.data[:n],
                                          prm.transl.data[:n], state["obs"], scale=scale, sigma=cfg.sigma,
                                          pose_prior=cfg.pose_prior, smooth=cfg.smooth, prev=state["prev"],
                                          iterations=cfg.gn_iters, l2_iterations=cfg.gn_l2_iters)
            stages = [Stage("pose-gn", cfg.gn_iters, {"data": 1.0, **reg}, solver=solve)]
        elif cfg.solver == "lbfgs":
            stages = ([Stage("pose-l2", l2, {"data_l2": 1.0, **reg}, history=cfg.history)] if l2 else []) + \
                [Stage("pose-robust", it, {"data": 1.0, **reg}, history=cfg.history)]
        else:
            raise ValueError(f"config.solver: expected 'gn' or 'lbfgs', got {cfg.solver!r}")

        def prepare(i, p):
            s = starts[i]
            n = min(W, T - s)
            state.update(obs=obs[s:s + n], n=n)
            if i > 0:
                with torch.no_grad():
                    last = min(W, T - starts[i - 1]) - 1     # last frame of the previous window
                    state["prev"] = vec(p, last + 1)[last:last + 1].detach().clone()
                    for t in (p.orient, p.pose, p.transl):  # warm start: the last fitted frame
                        t[:] = t[last:last + 1].clone()

        trainer = Trainer(prm, terms, stages, callbacks=self.callbacks, seed=cfg.seed)

        def collect(i, p):
            n = state["n"]
            return {k: getattr(p, k)[:n].detach().clone() for k in ("orient", "pose", "transl")}

        res = trainer.fit_sequence(len(starts), prepare, collect, checkpoint=checkpoint)
        cat = {k: torch.cat([o[k] for o in res.outputs], 0) for k in ("orient", "pose", "transl")}
        return cat["orient"], cat["pose"], cat["transl"]


def fit_mocap(points, labels, model=None, markers: MarkerSet | None = None, frames=None,
              config: MocapConfig = MocapConfig(), checkpoint=None) -> MocapFit:
    """One-shot :class:`MocapFitter` (default: the bundled body and the CMU layout on it).

    Returns
    -------
    MocapFit
    """
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    if markers is None:
        markers = MarkerSet.default_cmu(config.offset)
    return MocapFitter(model, markers, config).fit(points, labels, frames=frames, checkpoint=checkpoint)


def render_mocap_report(fit: MocapFit, model, out, num_frames: int = 4, title: str = "mocap fit",
                        size: int = 280, views=("front", "left"), renderer=None):
    """HTML report of a fit through the optional ``viewer`` package (offscreen pyrender).

    A few frames (spread evenly) from each of ``views``: the fitted body, the model markers (red),
    the observed markers (blue) and the residual lines between them; the summary, per-frame RMS
    over time and per-marker RMS. Written atomically to ``out/report.html`` with its PNGs.

    Parameters
    ----------
    fit : MocapFit
        With ``predicted`` and ``observed`` (as returned by :meth:`MocapFitter.fit`).
    model : BodyModel
    out : str or Path
        Report folder.
    num_frames : int
    title : str
    size : int
        Pixels of each rendered cell.
    views : sequence of str
        Camera directions (:func:`viewer.camera.view_direction`).
    renderer : viewer.OffscreenRenderer or None

    Returns
    -------
    Path
        The HTML file.
    """
    try:
        import viewer
    except ImportError as exc:  # pragma: no cover - optional
        raise ImportError("mocap reports need the render extra: pip install 'shellfit[render]'") from exc
    if fit.predicted is None or fit.observed is None:
        raise ValueError("fit: has no predicted/observed markers (a MocapFit from MocapFitter.fit has)")
    if int(num_frames) < 1:
        raise ValueError(f"num_frames: expected >= 1, got {num_frames}")
    T = len(fit.frames)
    idx = np.unique(np.linspace(0, T - 1, min(int(num_frames), T)).round().astype(int))
    up = str(model.meta.get("up_axis", "y")).lower() if hasattr(model, "meta") else "y"
    faces = model.faces.numpy()
    imgs, labels = [], []
    per = np.sqrt(np.nanmean(fit.residuals ** 2, axis=1)) * 1000.0
    for view in views:
        for i in idx:
            with torch.no_grad():
                v = model(fit.betas, fit.pose[i:i + 1], fit.transl[i:i + 1]).vertices[0].numpy()
            imgs.append(viewer.render_mesh(v, faces, points=fit.predicted[i], observed=fit.observed[i], up=up,
                                           view=view, size=size, point_colors=(0.85, 0.15, 0.1),
                                           renderer=renderer))
            labels.append(f"{int(fit.frames[i])} {view} {per[i]:.1f} mm")
    rep = viewer.Report(title)
    s = fit.summary()
    rep.add_table({k: v for k, v in s.items() if isinstance(v, (int, float))}, "summary (mm, s, frames/s)")
    rep.add_image(viewer.tile_images(imgs, len(idx), labels=labels),
                  "fitted body, model markers (red), observed markers (blue), residual lines", name="frames")
    rep.add_plot(viewer.plot_curves({"frame RMS": (fit.frames.astype(float), per)}, "frame", "marker RMS (mm)"),
                 "per-frame marker RMS", name="frame_rms")
    rows = [{"marker": n, "rms_mm": float(np.sqrt(np.nanmean(fit.residuals[:, m] ** 2)) * 1000.0),
             "max_mm": float(np.nanmax(fit.residuals[:, m])) * 1000.0 if np.isfinite(fit.residuals[:, m]).any()
             else float("nan"), "visible": float(np.isfinite(fit.residuals[:, m]).mean())}
            for m, n in enumerate(fit.markers.names)]
    rep.add_table(sorted(rows, key=lambda r: -np.nan_to_num(r["rms_mm"])), "per-marker residuals (worst first)")
    return rep.write(out)

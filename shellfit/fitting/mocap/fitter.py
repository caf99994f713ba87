r"""Motion-capture fitting with a skinned body model, MoSh-style (Loper, Mahmood, Black, SIGGRAPH Asia 2014).

Markers are *latent points attached to the body*: marker ``m`` sits at a barycentric point of a
rest-shape triangle, slides tangentially by ``s_m`` (two coordinates in the triangle's frame) and
is pushed out along the interpolated normal by ``d_m`` (default 9.5 mm, skin plus marker radius):

.. math:: \bar m_m(\beta) = \sum_k b_{mk} \bar v_{f_{mk}}(\beta) + s_{m1} u_{m1} + s_{m2} u_{m2} + d_m n_m(\beta),

and follows the body by linear blend skinning with the barycentric blend of its triangle's vertex
weights, ``m_m = (\sum_c w_{mc} A_c(\theta, \beta)) \bar m_m``; the pelvis and thorax markers are skinned rigidly
with the root and ``spine01`` instead (:attr:`MocapConfig.rigid`: Anny's pelvis skin bends with the lumbar bones,
while the hip joints hang from the root). Only the markers are skinned (not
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
markers masked. Stage II's pose prior is the zero-mean per-joint prior plus a *subject prior*
(:attr:`MocapConfig.subject_prior`): a Gaussian of the sequence's own poses in the stage I frames, so a joint
the markers of a frame do not hold (a hand with one of its markers missing) follows this subject's motion
rather than returning to the rest pose. It is learned from stage II's own refits of those frames
(``subject_prior_from="anchors"``), so in a held-out evaluation the held-out markers never inform it;
``"stage1"`` learns it from stage I's poses, which saw every marker.

Held-out evaluation (``holdout`` markers): stage I places every marker, held-out ones included, from the shape
frames; stage II fits the poses without the held-out markers, from the shape frames' poses fitted again without
them by stage I's schedule (shape and placement kept; :attr:`MocapConfig.holdout_start`: a start that saw the
held-out markers carries them into the poses where the other markers hold a joint only loosely). Each held-out
marker is then placed again from its observations in the same shape frames, on stage II's poses of those frames
(:attr:`MocapConfig.holdout_placement`, :func:`~shellfit.fitting.mocap.placement.refit_placement`; optionally
with the skinning, the model's or rigid with one of its bones, that fits those frames best,
:attr:`MocapConfig.holdout_binding`), so that it is predicted where the body the other markers give puts it (the
fold's ``MocapFit.predicted``; ``MocapFit.markers`` holds its placement). The masked markers cannot move a pose,
so they inform only their own placement.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import torch

from shellfit.body.anny import is_anny_model
from shellfit.body.markers import MarkerSet, match_labels
from shellfit.fitting.engine import SOLVER_NAME, LMConfig, Stage, Trainer, solve_least_squares
from shellfit.fitting.losses import l2_prior, marker_loss, marker_residuals
from shellfit.fitting.mocap.body import MarkerBody, rigid_init
from shellfit.fitting.mocap.config import MocapConfig, _as_tuple, select_frames
from shellfit.fitting.mocap.result import MocapFit
from shellfit.fitting.mocap.holdout import consistent_interpolation, holdout_frame_mask, marker_folds, spread_markers
from shellfit.fitting.mocap.placement import refit_binding, refit_placement
from shellfit.fitting.mocap.problems import TRANSL_SCALE, hinge_projectors, pose_problem
from shellfit.fitting.mocap.tracking import track_poses

__all__ = ["MocapConfig", "MocapFit", "MocapFitter", "fit_mocap", "select_frames"]

log = logging.getLogger(__name__)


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
    pose_prior : GaussianPosePrior or None
        A pose prior learned from fits of *other* sequences (:func:`~shellfit.fitting.mocap.prior.learn_pose_prior`),
        used by stage II with weight ``config.learned_prior``.
    """

    def __init__(self, model, markers: MarkerSet, config: MocapConfig = MocapConfig(), callbacks=(), pose_prior=None):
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
        if not config.subject_prior >= 0 or not config.subject_min_std > 0:
            raise ValueError(f"config: subject_prior must be >= 0 and subject_min_std > 0, got "
                             f"{config.subject_prior!r}, {config.subject_min_std!r}")
        if config.subject_prior_from not in ("stage1", "anchors"):
            raise ValueError(f"config.subject_prior_from: expected 'stage1' or 'anchors', got "
                             f"{config.subject_prior_from!r}")
        if config.holdout_start not in ("stage1", "masked"):
            raise ValueError(f"config.holdout_start: expected 'stage1' or 'masked', got {config.holdout_start!r}")
        if config.holdout_placement not in ("stage1", "anchors"):
            raise ValueError(f"config.holdout_placement: expected 'stage1' or 'anchors', got "
                             f"{config.holdout_placement!r}")
        if not config.learned_prior >= 0 or not config.learned_min_std > 0:
            raise ValueError(f"config: learned_prior must be >= 0 and learned_min_std > 0, got "
                             f"{config.learned_prior!r}, {config.learned_min_std!r}")
        self.model, self.config, self.callbacks = model, config, list(callbacks)
        self.pose_prior = pose_prior
        self.layout = markers
        self.stage1_stages, self.last_stages = [], []
        self.dtype = torch.float64

    def _body(self, names):
        ms = self.layout.subset(names)
        return MarkerBody(self.model, ms, self.config.frozen, self.dtype, self.config.rigid)

    def matched_names(self, labels) -> list:
        """The layout markers that ``labels`` match (the markers a fit uses), silently."""
        match = match_labels(labels, self.layout.names, report=False)
        return [self.layout.names[i] for i in match.marker_index.tolist()]

    def holdout_folds(self, labels, folds: int = 0, count: int = 0, seed: int = 0, by_segment: bool = True) -> list:
        """Held-out marker sets spread over the body (seeded farthest-point rule on the rest body):
        ``count`` markers (one set), or the matched markers split into ``folds`` folds (``by_segment``:
        the markers of one limb in different folds, :func:`~shellfit.fitting.mocap.holdout.marker_folds`
        with :meth:`MarkerBody.segments`).

        Returns
        -------
        list of list of str
        """
        names = self.matched_names(labels)
        with torch.no_grad():
            v = self.model(torch.zeros(1, self.model.num_betas, dtype=self.dtype)).vertices
            pts = self.layout.subset(names).positions(v, self.model.faces)[0].numpy()
        if count:
            return [[names[i] for i in spread_markers(pts, count, seed)]]
        groups = self._body(names).segments() if by_segment else None
        return [[names[i] for i in f] for f in marker_folds(pts, folds, seed, groups)]

    def fit(self, points, labels, frames=None, checkpoint=None, shape=None, holdout=(),
            holdout_frames: int = 0) -> MocapFit:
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
        holdout : sequence of str
            Held-out markers (layout names): stage I places them with the others, stage II fits the
            poses without them; ``MocapFit.holdout_residuals`` holds their errors.
        holdout_frames : int
            ``N >= 2``: every ``N``-th frame (:func:`~shellfit.fitting.mocap.holdout.holdout_frame_mask`)
            is fitted by neither stage; its pose is interpolated (:func:`~shellfit.fitting.mocap.holdout.
            consistent_interpolation`) and its markers scored (``MocapFit.fitted`` False). 0: none.

        Returns
        -------
        MocapFit
        """
        return self._fit(points, labels, frames, checkpoint, shape, [holdout], holdout_frames)[0]

    def fit_folds(self, points, labels, folds, frames=None, shape=None, holdout_frames: int = 0) -> list:
        """Fits of one sequence with each fold of markers held out in turn (a K-fold over markers).

        Stage I is run once: it places every marker, held-out ones included, on the same fitted frames
        for every fold, so its result is the same for all of them; stage II is run per fold without
        the fold's markers. Parameters as :meth:`fit`; ``folds`` is a sequence of held-out marker sets.

        Returns
        -------
        list of MocapFit
            One per fold (``timings["stage1_s"]`` is the shared stage I's).
        """
        if not len(folds):
            raise ValueError("folds: expected at least one fold of held-out markers")
        return self._fit(points, labels, frames, None, shape, [list(f) for f in folds], holdout_frames)

    def _fit(self, points, labels, frames, checkpoint, shape, folds, holdout_frames) -> list:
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
        helds = [_holdout_columns(h, names) for h in folds]
        fitted = ~holdout_frame_mask(len(idx), holdout_frames)                          # (T,)
        if not fitted.any():
            raise ValueError(f"holdout_frames: {holdout_frames} leaves no frame of {len(idx)} to fit")
        body = self._body(names)
        obs = torch.as_tensor(pts[idx][:, match.label_index.numpy()], dtype=self.dtype)   # (T, M, 3)
        rows = torch.as_tensor(np.flatnonzero(fitted))
        t0, c0 = time.perf_counter(), time.process_time()
        shape, dbeta, normal, slide, first = self._stage1(body, obs[rows], names, shape)
        t1, c1 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            betas = body.betas(shape[None], None if dbeta is None else dbeta[None])
            rest_v, rest_j = body.rest(betas)
        placed = MarkerSet(tuple(names), body.markers.faces, body.markers.bary, normal.detach().clone())
        out = []
        for held in helds:
            t1, c1 = time.perf_counter(), time.process_time()
            obs2 = obs[rows].clone()
            obs2[:, held] = float("nan")                                              # stage II without them
            start = first
            if held and cfg.holdout_start == "masked":       # the shape frames' poses refitted without them
                start = self._stage1(body, obs2, names, shape, dbeta, frames=first["frames"])[4]
            t15, c15 = time.perf_counter(), time.process_time()
            orient, pose, transl = self._stage2(body, obs2, rest_v, rest_j, normal, slide, start, checkpoint)
            t2, c2 = time.perf_counter(), time.process_time()
            fold_normal, fold_slide, pbody = normal, slide, body
            if held and cfg.holdout_placement == "anchors":      # the held-out markers placed on stage II's poses
                sel = first["frames"]
                args = (rest_v, rest_j, torch.cat([orient[sel, None], pose[sel]], 1).detach(), transl[sel].detach(),
                        obs[rows][sel], held, normal, slide)
                kw = dict(offset=cfg.offset, offset_std=cfg.offset_std, slide_std=cfg.slide_std, noise=cfg.noise,
                          sigma=cfg.sigma)
                if cfg.holdout_binding:                          # and skinned as those frames fit them best
                    pbody, fold_normal, fold_slide, _ = refit_binding(body, *args, **kw)
                else:
                    fold_normal, fold_slide = refit_placement(body, *args, **kw)
            with torch.no_grad():
                full = body.full_pose(orient, pose)
                transl = transl.detach()
                if not fitted.all():                                                  # held-out frames
                    held_t = torch.as_tensor(np.flatnonzero(~fitted))
                    hp, ht, _ = consistent_interpolation(rows.numpy(), full, transl, held_t.numpy(), lambda f, t:
                                                         pbody.markers_at(rest_v, rest_j, f[:, 0], f[:, body.kept[1:]],
                                                                          t, fold_normal, fold_slide))
                    full = full.new_zeros(len(idx), *full.shape[1:]).index_copy(0, rows, full).index_copy(0, held_t, hp)
                    transl = transl.new_zeros(len(idx), 3).index_copy(0, rows, transl).index_copy(0, held_t, ht)
                    orient, pose = full[:, 0], full[:, body.kept[1:]]
                pred = pbody.markers_at(rest_v, rest_j, orient, pose, transl, fold_normal, fold_slide)
                dist, vis = marker_residuals(pred, obs)
                dist = torch.where(vis, dist, torch.full_like(dist, float("nan"))).numpy()
            is_held = np.zeros(len(names), dtype=bool)
            is_held[held] = True
            T = int(fitted.sum())
            timings = {"stage1_s": t1 - t0 if not out else out[0].timings["stage1_s"], "stage2_s": t2 - t15,
                       "fps": T / max(t2 - t15, 1e-9), "stage1_cpu_s": c1 - c0 if not out else
                       out[0].timings["stage1_cpu_s"], "stage2_cpu_s": c2 - c15, "fps_cpu": T / max(c2 - c15, 1e-9),
                       "holdout_start_s": t15 - t1, "holdout_start_cpu_s": c15 - c1}
            out.append(MocapFit(betas=betas.detach(), shape=shape.detach(), pose=full, transl=transl,
                                markers=placed if fold_normal is normal else
                                MarkerSet(tuple(names), body.markers.faces, body.markers.bary, fold_normal.clone()),
                                slide=fold_slide.detach(),
                                residuals=np.where(fitted[:, None] & ~is_held[None], dist, np.nan), frames=idx,
                                timings=timings, predicted=pred.detach().numpy(), observed=obs.numpy(),
                                stages=sorted(set(self.stage1_stages) | set(self.last_stages)),
                                holdout=tuple(names[i] for i in held), fitted=fitted,
                                holdout_residuals=np.where(is_held[None] | ~fitted[:, None], dist, np.nan),
                                sigma=float(cfg.sigma), shape_frames=rows.numpy()[first["frames"].numpy()]))
        return out

    # ------------------------------------------------------------------ stage I
    def _initial_shape(self):
        if is_anny_model(self.model):
            return torch.zeros(len(self.model.extras["anny_phenotype_labels"]), dtype=self.dtype)
        return torch.zeros(self.model.num_betas, dtype=self.dtype)

    def _stage1(self, body: MarkerBody, obs: torch.Tensor, names, known=None, known_dbeta=None, frames=None):
        cfg = self.config
        sel = torch.as_tensor(select_frames(obs, cfg.shape_frames) if frames is None else frames)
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

        # stage II's per-joint priors in stage I too (``stage1_joint_priors``): the placement is then estimated
        # with the poses split over redundant joints as stage II will split them
        jp = body.joint_weights(cfg.secondary, cfg.secondary_prior) if cfg.stage1_joint_priors else None
        hinge = body.hinge_axes(cfg.hinge_twist) if cfg.stage1_joint_priors and cfg.hinge_prior > 0 else None
        pose_std = None if jp is None else jp[1:, None].rsqrt()                 # (Jr - 1, 1)

        hinge_P = None if hinge is None else hinge_projectors(hinge[1], hinge[2])   # (H, 3, 3)

        def hinge_energy(p):
            th = p.pose[:, hinge[0] - 1]                                        # (K, H, 3) non-root joints
            return (torch.einsum("hxy,khy->khx", hinge_P, th) ** 2).sum()

        terms = {
            "data": data_term(cfg.sigma),
            "pose": (lambda p: l2_prior(p.pose)) if jp is None else (lambda p: l2_prior(p.pose, 0.0, pose_std)),
            "shape": lambda p: l2_prior(p.shape) + (l2_prior(p.dbeta, 0.0, bstd) if p.dbeta.numel() else 0.0),
            "offset": lambda p: l2_prior(p.u) + l2_prior(p.w),
        }
        if hinge is not None and len(hinge[0]):
            terms["hinge"] = hinge_energy
        for r in range(R):
            terms[f"data-{r}"] = data_term(sig[r])
        terms["data-rigid"] = data_term(max(sig[0], cfg.sigma))
        it = cfg.stage1_iters
        place = (("u",) if cfg.offset_std > 0 else ()) + (("w",) if cfg.slide_std > 0 else ())
        shape_keys = ("shape", "dbeta") if known is None else ()
        free_all = ("orient", "transl", "pose") + shape_keys + place

        def lsq_poses(r, pose_prior):
            def problem(p, weights):
                with torch.no_grad():
                    rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
                    mb = body.rest_markers(rv, *placement(p))
                rot = torch.cat([p.orient[:, None], p.pose], 1).detach()
                return pose_problem(body, mb, rj, sub, rot, p.transl.detach(), scale=scale, sigma=sig[r],
                                    pose_prior=pose_prior, joint_prior=jp, hinge=hinge,
                                    hinge_prior=cfg.hinge_prior if hinge is not None else 0.0)
            return problem

        hw = {"hinge": float(cfg.hinge_prior)} if "hinge" in terms else {}

        def schedule(pp_start):
            ppw = [pp_start ** (1 - a) * pp1 ** a for a in np.linspace(0, 1, R)] if R > 1 else [pp1]
            stages = [Stage("rigid", it, {"data-rigid": 1.0}, free=("orient", "transl"))]
            # 1) joint shape + poses (L-BFGS), annealed: the coupled problem, where alternating blocks
            #    stall (poses bent to make up for a wrong body height)
            for r in range(R):
                w = {f"data-{r}": 1.0, "pose": ppw[r], **hw}
                stages.append(Stage(f"poses-a{r}", cfg.gn_iters, w, optimizer="lsq", problem=lsq_poses(r, ppw[r]),
                                    write=_write_rot))
                free = shape_keys + (place if 2 * r >= R - 1 else ())
                if free:
                    stages.append(Stage(f"joint-{r}", it, {**w, "shape": cfg.shape_prior, "offset": 1.0},
                                        free=("orient", "transl", "pose") + free))
            # 2) refinement at the final weights: poses by Levenberg–Marquardt, then shape + placement
            final = {"data": 1.0, "pose": pp1, **hw}
            for r in range(int(cfg.stage1_refine)):
                stages.append(Stage(f"poses-{r}", cfg.gn_iters, final, optimizer="lsq",
                                    problem=lsq_poses(R - 1, pp1), write=_write_rot))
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
            if known_dbeta is not None and nb:
                with torch.no_grad():
                    prm.dbeta.copy_(known_dbeta)
            hist = Trainer(prm, terms, schedule(float(pp_start)), seed=cfg.seed).fit().history
            self.stage1_stages = sorted({(h["stage"], h["solver"]) for h in hist})
            for h in hist:
                log.debug("stage I (start %g) %s: %s", pp_start, h["stage"],
                          {k: round(v, 4) for k, v in h.items() if isinstance(v, float)})
            log.info("stage I start %g: objective %.6g", pp_start, hist[-1]["total"])
            if best is None or hist[-1]["total"] < best[0]:
                best = (hist[-1]["total"], prm)
        prm = best[1]
        log.info("stage I: %d frames, shape %s", len(sel), prm.shape.detach().numpy().round(3))
        first = {k: getattr(prm, k).detach().clone() for k in ("orient", "pose", "transl")}   # the stage I frames
        first["frames"] = sel.clone()
        normal, slide = (t.detach() for t in placement(prm))
        return prm.shape.detach(), prm.dbeta.detach() if prm.dbeta.numel() else None, normal, slide, first

    # ------------------------------------------------------------------ stage II
    def _stage2(self, body: MarkerBody, obs: torch.Tensor, rest_v, rest_j, normal, slide, first, checkpoint):
        cfg = self.config
        if cfg.solver == "gn":                               # chains from the stage I frames (tracking.py)
            with torch.no_grad():
                mb = body.rest_markers(rest_v, normal, slide)
            frames = first.get("frames", torch.zeros(1, dtype=torch.long))
            rot0 = torch.cat([first["orient"][:, None], first["pose"]], 1)
            rot, transl, stages = track_poses(body, mb, rest_j, obs, frames.numpy(), rot0, first["transl"], cfg,
                                              self.callbacks, checkpoint, learned=self.pose_prior)
            self.last_stages = sorted(stages)
            return rot[:, 0], rot[:, 1:], transl
        # L-BFGS on windows, each warm-started from the window before (the first from the first stage I frame)
        first = {k: first[k][:1] for k in ("orient", "pose", "transl")}
        T, W = obs.shape[0], max(1, int(cfg.window))
        starts = list(range(0, T, W))
        prm = _PoseParams(W, body.num_joints, self.dtype)
        scale = 1.0 / (cfg.noise ** 2)
        with torch.no_grad():
            mb = body.rest_markers(rest_v, normal, slide)
            for k, v in first.items():                       # warm start: stage I's first frame
                getattr(prm, k)[:] = v
        state = {"obs": obs[:W], "prev": None, "n": min(W, T)}

        def n_of(i):
            return min(W, T - starts[i])

        def vec(p, n):
            return torch.cat([p.orient[:n], p.pose[:n].reshape(n, -1), p.transl[:n] * TRANSL_SCALE], 1)

        def data(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "gm", cfg.sigma)

        def data_l2(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "squared")

        def smooth(p):
            v = vec(p, state["n"])
            if state["prev"] is not None:
                v = torch.cat([state["prev"], v], 0)
            return ((v[1:] - v[:-1]) ** 2).sum()

        terms = {"data": data, "data_l2": data_l2, "pose": lambda p: l2_prior(p.pose[:state["n"]]), "smooth": smooth}
        reg = {"pose": cfg.pose_prior, "smooth": cfg.smooth}
        it, l2 = int(cfg.stage2_iters), int(cfg.stage2_l2_iters)
        stages = ([Stage("pose-l2", l2, {"data_l2": 1.0, **reg}, history=cfg.history)] if l2 else []) + \
            [Stage("pose-robust", it, {"data": 1.0, **reg}, history=cfg.history)]

        def prepare(i, p):
            state.update(obs=obs[starts[i]:starts[i] + n_of(i)], n=n_of(i))
            if i > 0:
                with torch.no_grad():
                    last = n_of(i - 1) - 1                   # last frame of the previous window
                    state["prev"] = vec(p, last + 1)[last:last + 1].detach().clone()
                    steps = torch.arange(1, W + 1, dtype=self.dtype)
                    for t in (p.orient, p.pose, p.transl):  # warm start: constant velocity from the last frames
                        x1 = t[last:last + 1].clone()
                        v = (x1 - t[last - 1:last]) * cfg.extrapolate if last >= 1 else torch.zeros_like(x1)
                        t[:] = x1 + steps.reshape(-1, *[1] * (t.dim() - 1)) * v
            if cfg.track_iters:
                track(p)

        def data_cost(o_t, orient, pose, transl):
            pred = body.markers_at(rest_v, rest_j, orient, pose, transl, normal, slide)
            return float(marker_loss(pred, o_t, "gm", cfg.sigma))

        def track(p):
            # sequential warm start: frame t starts from the tracked frame t - 1 (a window's far frames,
            # all started from the frame before the window, can be out of the robust term's reach, where
            # the LM follows a swapped label pair); robust per-frame LM steps with the smoothness to t - 1
            prev = state["prev"]
            lm = LMConfig(iterations=int(cfg.track_iters), lam=cfg.lm_lambda, ftol=cfg.lm_ftol)
            with torch.no_grad():
                start = [x[:1].clone() for x in (p.orient, p.pose, p.transl)]    # the window's warm start
                for t in range(state["n"]):
                    o_t = state["obs"][t:t + 1]
                    if t > 0 and data_cost(o_t, p.orient[t - 1:t], p.pose[t - 1:t], p.transl[t - 1:t]) < \
                            data_cost(o_t, *start):
                        for x in (p.orient, p.pose, p.transl):
                            x[t] = x[t - 1]
                    rot = torch.cat([p.orient[t:t + 1, None], p.pose[t:t + 1]], 1)
                    prob = pose_problem(body, mb, rest_j, state["obs"][t:t + 1], rot, p.transl[t:t + 1], scale=scale,
                                        sigma=cfg.sigma, pose_prior=cfg.pose_prior, smooth=cfg.smooth, prev=prev,
                                        max_step=cfg.max_rotation_step)
                    out = solve_least_squares(prob, config=lm).values
                    p.orient[t], p.pose[t], p.transl[t] = out["rot"][0, 0], out["rot"][0, 1:], out["transl"][0]
                    prev = vec(p, t + 1)[t:t + 1].clone()

        def collect(i, p):
            n = state["n"]
            return {k: getattr(p, k)[:n].detach().clone() for k in ("orient", "pose", "transl")}

        trainer = Trainer(prm, terms, stages, callbacks=self.callbacks, seed=cfg.seed)
        res = trainer.fit_sequence(len(starts), prepare, collect, checkpoint=checkpoint)
        self.last_stages = sorted({(h["stage"], h["solver"]) for h in res.history} |
                                  ({("pose-track", SOLVER_NAME)} if cfg.track_iters else set()))
        cat = {k: torch.cat([o[k] for o in res.outputs], 0) for k in ("orient", "pose", "transl")}
        return cat["orient"], cat["pose"], cat["transl"]


def _holdout_columns(holdout, names) -> list:
    """Columns of the held-out markers among the fitted ``names`` (ValueError naming unknown ones)."""
    from shellfit.body.labels import strip_label

    want = [strip_label(str(n)) for n in holdout]
    bad = [n for n in want if n not in names]
    if bad:
        raise ValueError(f"holdout: markers {bad} are not among the {len(names)} matched markers "
                         f"({', '.join(names[:8])}, ...)")
    cols = sorted({names.index(n) for n in want})
    if len(names) - len(cols) < 4:
        raise ValueError(f"holdout: {len(cols)} held-out markers leave fewer than 4 of {len(names)} to fit")
    return cols


def _write_rot(p, values) -> None:
    """Put a pose problem's ``rot``/``transl`` (first ``n`` frames) back into ``orient``/``pose``/``transl``."""
    rot, tr = values["rot"], values["transl"]
    n = rot.shape[0]
    with torch.no_grad():
        p.orient[:n] = rot[:, 0]
        p.pose[:n] = rot[:, 1:]
        p.transl[:n] = tr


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

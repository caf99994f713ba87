r"""Body shape under clothing from a clothed scan sequence (Zhang, Pujades, Black, Pons-Moll,
"Detailed, accurate, human shape estimation from clothed 3D scan sequences", CVPR 2017).

Every stage is an engine least-squares problem (:mod:`~shellfit.fitting.clothing.terms`) solved
by :func:`shellfit.fitting.engine.solve_least_squares`; the stages pass one
:class:`~shellfit.fitting.clothing.state.SequenceState` (shape, poses, translations, garment
offsets, per-frame skin labels) and record ``(stage, solver)`` in it.

1. **Alignment** (:mod:`~shellfit.fitting.clothing.align`): per frame, coarse-to-fine over the
   kinematic tree with a per-frame shape, warm-started and (default) also started from the
   coverage-scored pose search (:mod:`~shellfit.fitting.clothing.initialise`).
2. **Clothed template** (default, ``template.rounds > 0``; :mod:`~shellfit.fitting.clothing.template`):
   a canonical garment displacement ``D`` shared by the sequence, alternated with re-tracking all
   poses against ``T(z) + D``; the shape fitted to all frames at once in their posed spaces
   (:func:`~shellfit.fitting.clothing.fusion.fit_shape`); afterwards the pose prior is scaled by the
   garment thickness (:func:`garment_prior_scale`).
3. **Joint solve** (``joint.iterations > 0``; :mod:`~shellfit.fitting.clothing.joint`): the shared
   shape with all poses (Schur complement of the shape block), with limb restarts
   (:mod:`~shellfit.fitting.clothing.restart`) before and after it. ``joint.guard`` (default): no
   restart may raise its frame's own objective (data terms and pose prior), and a frame whose own
   objective the joint solve raised gets its previous pose back
   (:func:`~shellfit.fitting.clothing.joint.keep_lower_frames`).

``template.rounds = 0`` runs the paper's per-frame scheme instead: fusion scan of the unposed
alignments, canonical shape fit, clothing-aware tracking, ``fusion.rounds`` alternations.

Labels: with ``labels`` given they are the per-point skin/cloth labels (0 skin); with
``labels=None`` a ``segment`` hook (see :mod:`~shellfit.fitting.scans.segment`; default
:class:`~shellfit.fitting.scans.ScanSegmenter`) estimates them after the alignment and
after every round (``align.segment_inside``: the first segmentation against the shape fitted with
every point cloth, BUFF's conservative start, instead of the alignment body). Units are metres.
"""
from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

from shellfit.fitting.clothing.align import align_sequence, bisect, rest_height, stage_terms
from shellfit.fitting.clothing.config import ClothingConfig
from shellfit.fitting.clothing.fusion import fit_canonical_shape, fit_shape, freeform_offsets, fusion_points, uniform_laplacian
from shellfit.fitting.clothing.joint import JointTerms, joint_sequence_fit, keep_covered_frames, keep_lower_frames
from shellfit.fitting.clothing.restart import RestartConfig, restart_sequence
from shellfit.fitting.scans.segment import ScanSegmenter
from shellfit.fitting.clothing.state import SequenceState
from shellfit.fitting.clothing.template import template_offsets, track_template, vertex_labels
from shellfit.fitting.clothing.terms import ScanFrames
from shellfit.fitting.clothing.tracking import TrackTerms, track
from shellfit.fitting.engine import SOLVER_NAME

__all__ = ["ShapeUnderClothing", "estimate_shape", "garment_prior_scale", "limit_shrink"]

log = logging.getLogger(__name__)


def garment_prior_scale(D: torch.Tensor, thickness: float, min_scale: float) -> float:
    """``clip(h / thickness, min_scale, 1)`` with ``h`` the median garment thickness ``|D_v|`` over the
    cloth vertices (``D_v != 0``); ``thickness <= 0`` (or no cloth vertex) gives 1."""
    if thickness <= 0:
        return 1.0
    h = D.norm(dim=-1)
    h = h[h > 0]
    if h.numel() == 0:
        return 1.0
    return float(min(1.0, max(min_scale, float(h.median()) / thickness)))


def limit_shrink(body, z_from: torch.Tensor, z_to: torch.Tensor, up: int, shrink: float, steps: int = 30) -> torch.Tensor:
    """``z_from + a (z_to - z_from)`` with the largest ``a`` in [0, 1] (bisection, ``steps`` halvings) whose rest
    height (:func:`~shellfit.fitting.clothing.align.rest_height`) is at least ``(1 - shrink)`` times that of
    ``z_from`` (a trust region against collapsing the body; ``shrink >= 1``: ``z_to`` unchanged). A step cut
    back is logged as a warning."""
    if not (np.isfinite(shrink) and shrink > 0):
        raise ValueError(f"shrink: expected a positive fraction, got {shrink!r}")
    if shrink >= 1:
        return z_to
    h0 = rest_height(body, z_from, up)
    floor = (1 - shrink) * h0
    h1 = rest_height(body, z_to, up)
    if h1 >= floor:
        return z_to
    a, _ = bisect(lambda m: rest_height(body, z_from + m * (z_to - z_from), up) >= floor, 0.0, 1.0, steps)
    log.warning("all-cloth start: rest height %.3f -> %.3f m exceeds the %.0f %% shrink limit; step cut to %.3f",
                h0, h1, 100 * shrink, a)
    return z_from + a * (z_to - z_from)


def _subsample(rng, labels, n, n_skin):
    """Sorted indices of ``n`` points: up to ``n_skin`` skin points (label 0) first, then the others
    (uniform when ``n_skin == 0`` or without labels)."""
    if labels is None or n_skin <= 0 or len(labels) <= n:
        return np.sort(rng.choice(len(labels), min(n, len(labels)), replace=False))
    skin, cloth = np.flatnonzero(labels == 0), np.flatnonzero(labels != 0)
    ks = min(len(skin), n_skin, n)
    kc = min(len(cloth), n - ks)
    ks = min(len(skin), n - kc)
    return np.sort(np.concatenate([rng.choice(skin, ks, replace=False), rng.choice(cloth, kc, replace=False)]))


class ShapeUnderClothing:
    """Estimate a naked body from clothed scans (set-up once per model).

    Parameters
    ----------
    model : BodyModel
        Without pose correctives; an exported Anny model (shape = phenotype logits) or any model.
    config : ClothingConfig
    """

    def __init__(self, model, config: ClothingConfig = ClothingConfig()):
        from shellfit.fitting.clothing.body import SkinnedBody
        if not isinstance(config, ClothingConfig):
            raise ValueError(f"config: expected a ClothingConfig, got {type(config).__name__}")
        self.model, self.config = model, config
        self.body = SkinnedBody(model, frozen=tuple(config.terms.frozen))
        self.lap = uniform_laplacian(self.body.faces_np, model.num_vertices)
        self.up = {"x": 0, "y": 1, "z": 2}[str(model.meta.get("up_axis", "y")).lower()]

    # ------------------------------------------------------------------ input
    def _inputs(self, points, labels):
        cfg = self.config
        if len(points) == 0 or (labels is not None and len(points) != len(labels)):
            raise ValueError(f"points/labels: expected the same non-zero number of frames, got {len(points)} and "
                             f"{None if labels is None else len(labels)}")
        rng = np.random.default_rng(cfg.sampling.seed)
        pts, skin = [], []
        for f, x in enumerate(points):
            x = np.asarray(x, dtype=np.float64)
            lab = None if labels is None else np.asarray(labels[f]).reshape(-1)
            if x.ndim != 2 or x.shape[1] != 3 or len(x) < 10 or (lab is not None and len(lab) != len(x)):
                raise ValueError(f"points: expected (N >= 10, 3) arrays with N labels, got {x.shape} and "
                                 f"{None if lab is None else lab.shape}")
            if not np.isfinite(x).all():
                raise ValueError(f"points: frame {f} has non-finite coordinates")
            keep = _subsample(rng, lab if lab is not None else np.zeros(len(x)), cfg.sampling.points,
                              cfg.sampling.skin_points if lab is not None else 0)
            pts.append(np.ascontiguousarray(x[keep]))
            skin.append(np.zeros(len(keep)) if lab is None else (lab[keep] == 0).astype(np.float64))
        return pts, skin

    def _segment(self, state: SequenceState, segment, tag: str) -> None:
        """Re-estimate the per-frame skin probabilities with the ``segment`` hook (naked body in each frame's pose)."""
        if segment is None:
            return
        rv, rj = self.body.rest(state.shape)
        v = self.body.pose_frames(rj, state.rotations, state.transl).apply(rv).numpy()
        for f, p in enumerate(state.points):
            prob = np.asarray(segment(p, v[f], self.body.faces_np), dtype=np.float64).reshape(-1)
            if prob.shape != (len(p),) or not np.all((prob >= 0) & (prob <= 1)):
                raise ValueError(f"segment: expected {len(p)} skin probabilities in [0, 1] for frame {f}")
            state.skin[f] = prob
        state.record(f"segment-{tag}", getattr(segment, "__name__", type(segment).__name__))

    # ------------------------------------------------------------------ fit
    def fit(self, points, labels=None, callbacks=(), segment=None) -> dict:
        """Estimate the shape and the per-frame poses.

        Parameters
        ----------
        points : list of (N_f, 3) float arrays
            Scan points per frame (metres).
        labels : list of (N_f,) int arrays or None
            0 skin, 1 cloth; None: estimated by ``segment``.
        callbacks : sequence of callables
            Called as ``cb(stage_name, frame)`` (progress).
        segment : callable or None
            Segmentation hook (:mod:`~shellfit.fitting.scans.segment`), used only when
            ``labels is None`` (default :class:`~shellfit.fitting.scans.ScanSegmenter`).

        Returns
        -------
        dict
            ``betas (1, K)``, ``shape (P,)``, ``pose (T, J, 3)``, ``transl (T, 3)``, ``vertices (T, V, 3)``,
            ``skin_probability`` (list of per-point arrays of the subsampled points) and ``points``,
            ``stages`` (list of ``(stage, solver)``), ``state`` (the final :class:`SequenceState`),
            ``seconds``, ``stage_seconds``; with the template also ``garment_offsets``,
            ``pose_prior_scale`` and (joint solve) ``before_joint``, ``joint_snapshots`` (the same after
            ``restart0``, ``joint``, ``restart1``) and ``joint_info`` (accepted / rejected restarts, frames
            put back by the guard).
        """
        t0 = time.perf_counter()
        if labels is None and segment is None:
            segment = ScanSegmenter()
        elif labels is not None:
            segment = None
        pts, skin = self._inputs(points, labels)
        T = len(pts)
        times = {}
        state = SequenceState(pts, skin, torch.zeros(self.body.num_shape, dtype=torch.float64),
                              torch.zeros(T, self.model.num_joints, 3, 3, dtype=torch.float64),
                              torch.zeros(T, 3, dtype=torch.float64), torch.zeros(self.body.num_vertices, 3, dtype=torch.float64))
        zs, R, t = align_sequence(self.body, self.config, state.frames(self.config.sampling.coarse_points), self.up,
                                  callbacks)
        state.shape, state.rotations, state.transl = zs.mean(0), R, t
        state.record("align", SOLVER_NAME)
        times["align"] = time.perf_counter() - t0
        if labels is None and self.config.align.segment_inside:
            ta = time.perf_counter()
            state.shape = self._inside_shape(state)
            times["shape-inside"] = time.perf_counter() - ta
        if self.config.align.segment_after or labels is not None:
            self._segment(state, segment, "align")
        if self.config.template.rounds > 0:
            out = self._fit_template(state, zs, times, callbacks, segment)
        else:
            out = self._fit_fusion(state, zs, times, callbacks, segment)
        return self._result(out, times, t0)

    def _inside_shape(self, state: SequenceState) -> torch.Tensor:
        """The conservative start of BUFF: the shape fitted (:func:`fit_shape`, poses fixed) with every scan
        point cloth, i.e. only the clothing term, which keeps the body inside the scan and pulls it
        weakly towards it; the first segmentation is then made against a body under the cloth, not
        on it. The fit is local (``align.inside_starts`` random starts, default 0) and may not lower the
        rest height by more than ``align.inside_shrink`` (:func:`limit_shrink`): the objective only
        penalises penetration, so a multi-start finds the smallest body no scan point penetrates."""
        tc, ca = self.config.terms, self.config.align
        cloth = ScanFrames(state.points, [np.ones(len(p), dtype=np.int64) for p in state.points])
        z = fit_shape(self.body, cloth, state.shape, state.rotations, state.transl, sigma_skin=tc.sigma_skin,
                      sigma_cloth=tc.sigma_shape, shape_prior=tc.shape_prior, seed=self.config.sampling.seed,
                      starts=ca.inside_starts)
        z = limit_shrink(self.body, state.shape, z, self.up, ca.inside_shrink)
        state.record("shape-inside", SOLVER_NAME)
        return z

    def _result(self, out: dict, times: dict, t0: float) -> dict:
        from shellfit.body.rotations import matrix_to_axis_angle
        state = out.pop("state")
        with torch.no_grad():
            rv, rj = self.body.rest(state.shape)
            verts = self.body.pose_frames(rj, state.rotations, state.transl).apply(rv)
        out.update({"betas": self.body.betas(state.shape).detach(), "shape": state.shape.clone(),
                    "pose": matrix_to_axis_angle(state.rotations), "transl": state.transl.clone(), "vertices": verts,
                    "skin_probability": [s.copy() for s in state.skin], "points": state.points,
                    "stages": list(state.stages), "state": state, "seconds": time.perf_counter() - t0,
                    "stage_seconds": times})
        return out

    def _fusion(self, state: SequenceState, zs, frames):
        xs, ls = [], []
        labels = state.labels
        for f in frames:
            rv, rj = self.body.rest(zs[f])
            posed = self.body.pose(rv, rj, state.rotations[f], state.transl[f])
            E = freeform_offsets(posed["verts"].numpy(), self.body.faces_np, state.points[f], lap=self.lap,
                                 laplacian=self.config.track.offset_laplacian)
            x, lab = fusion_points(self.body, rv, posed, E, state.points[f], labels[f],
                                   source=self.config.fusion.source)
            xs.append(x)
            ls.append(lab)
        return np.concatenate(xs), np.concatenate(ls)

    def _fit_fusion(self, state: SequenceState, zs, times, callbacks, segment) -> dict:
        """The paper's per-frame scheme (``template.rounds == 0``)."""
        cfg = self.config
        T = state.num_frames
        sel = list(range(T)) if cfg.fusion.shape_frames <= 0 else \
            sorted(set(np.linspace(0, T - 1, min(cfg.fusion.shape_frames, T)).round().astype(int).tolist()))
        terms = stage_terms(cfg, "track")
        zs = list(zs)
        fx = fl = None
        for r in range(cfg.fusion.rounds + 1):
            ta = time.perf_counter()
            if r > 0:
                res = track(self.body, state.frames(), state.rotations, state.transl, state.shape, terms,
                            iterations=cfg.track.iterations)
                state.rotations, state.transl = res.R, res.transl
                state.record(f"track-{r}", res.result.solver)
                zs = [state.shape] * T
                for cb in callbacks:
                    cb(f"track-{r}", T - 1)
                self._segment(state, segment, f"track-{r}")
            times[f"track-{r}"] = time.perf_counter() - ta
            if r == cfg.fusion.rounds:
                break
            ta = time.perf_counter()
            fx, fl = self._fusion(state, zs, sel)
            state.shape = fit_canonical_shape(self.body, state.shape, fx, fl, sigma_skin=cfg.terms.sigma_skin,
                                              sigma_cloth=cfg.terms.sigma_shape, shape_prior=cfg.terms.shape_prior)
            state.record(f"shape-{r}", SOLVER_NAME)
            times[f"shape-{r}"] = time.perf_counter() - ta
        return {"state": state, "fusion_points": fx, "fusion_labels": fl}

    def _template_round(self, state: SequenceState, skin, rounds, tag, pull, terms, times, callbacks):
        cfg = self.config.template
        frames = state.frames()
        coarse = state.frames(self.config.sampling.coarse_points)
        skin_v = skin > 0.5
        skin_f = skin_v[self.body.faces_np].all(1) if cfg.skin_faces else None
        for k in range(rounds):
            nb = ("forward", "backward")[k % 2] if cfg.neighbours else "none"
            ta = time.perf_counter()
            state.offsets = template_offsets(self.body, state.shape, state.offsets, state.rotations, state.transl,
                                             frames, skin=skin, lap=self.lap,
                                             laplacian=self.config.track.offset_laplacian, normal=cfg.normal)
            R, t, _ = track_template(self.body, state.shape, state.offsets, state.rotations, state.transl, coarse,
                                     terms, iterations=self.config.track.iterations, neighbours=nb,
                                     skin_vertices=skin_v if pull else None, lost=cfg.lost, skin_faces=skin_f,
                                     temporal=self.config.terms.temporal_prior)
            state.rotations, state.transl = R, t
            state.record(f"{tag}-{k}", SOLVER_NAME)
            times[f"{tag}-{k}"] = time.perf_counter() - ta
            for cb in callbacks:
                cb(f"{tag}-{k}", state.num_frames - 1)

    def _fit_template(self, state: SequenceState, zs, times, callbacks, segment) -> dict:
        """Clothed template, posed-space shape fits and the joint solve (``template.rounds > 0``)."""
        cfg = self.config
        tc = cfg.terms
        terms = TrackTerms("align", sigma_skin=cfg.template.sigma, sigma_cloth=cfg.template.sigma, reverse=tc.reverse,
                           pose_prior=tc.pose_prior, fine_prior=tc.fine_prior, stiff_factor=tc.stiff_factor,
                           max_rotation_step=tc.step_rotation, max_translation_step=tc.step_translation)
        skin = vertex_labels(self.body, state.shape, state.offsets, state.rotations, state.transl, state.frames())
        self._template_round(state, skin, cfg.template.rounds, "template", cfg.template.skin_pull, terms, times,
                             callbacks)
        self._segment(state, segment, "template")
        prior_scale = garment_prior_scale(state.offsets, cfg.template.prior_thickness, cfg.template.prior_min_scale)
        later = dataclasses.replace(terms, pose_prior=tc.pose_prior * prior_scale)
        log.info("garment thickness: pose prior x %.3g", prior_scale)
        keep = torch.as_tensor(1.0 - skin)[:, None]
        for r in range(cfg.template.shape_rounds):
            ta = time.perf_counter()
            zn = fit_shape(self.body, state.frames(), state.shape, state.rotations, state.transl,
                           sigma_skin=tc.sigma_skin, sigma_cloth=tc.sigma_shape, shape_prior=tc.shape_prior,
                           seed=cfg.sampling.seed + r)
            state.record(f"shape-{r}", SOLVER_NAME)
            times[f"shape-{r}"] = time.perf_counter() - ta
            state.offsets = (self.body.rest(state.shape)[0] + state.offsets - self.body.rest(zn)[0]) * keep
            state.shape = zn
            self._template_round(state, skin, cfg.template.inner, f"track{r}", False, later, times, callbacks)
            self._segment(state, segment, f"shape-{r}")
        out = {"garment_offsets": None, "pose_prior_scale": prior_scale,
               "joint_inputs": (state.copy(), skin, tc.pose_prior * prior_scale, keep)}
        if cfg.joint.iterations > 0:
            out["before_joint"] = self._snapshot(state)
            out["joint_snapshots"], out["joint_info"] = {}, {}
            state = self._joint(state, skin, tc.pose_prior * prior_scale, keep, times, out["joint_snapshots"],
                                out["joint_info"])
        out["garment_offsets"] = state.offsets
        out["state"] = state
        return out

    def _snapshot(self, state: SequenceState) -> dict:
        from shellfit.body.rotations import matrix_to_axis_angle
        with torch.no_grad():
            rv, rj = self.body.rest(state.shape)
            v = self.body.pose_frames(rj, state.rotations, state.transl).apply(rv)
        return {"shape": state.shape.clone(), "transl": state.transl.clone(),
                "pose": matrix_to_axis_angle(state.rotations), "vertices": v}

    def joint_stage(self, result: dict, config: ClothingConfig) -> dict:
        """The joint stage (limb restarts, joint solve, guards) of ``config`` run again from the state a
        :meth:`fit` ``result`` of the template scheme had before its joint stage; only ``config.joint``
        and ``config.restart`` matter (the earlier stages are those of ``result``). Returns a result
        dict like :meth:`fit` (``stage_seconds`` of the joint stage only). For experiments that compare
        joint-stage settings on the same earlier stages."""
        if not isinstance(config, ClothingConfig):
            raise ValueError(f"config: expected a ClothingConfig, got {type(config).__name__}")
        if result.get("joint_inputs") is None:
            raise ValueError("result: expected a fit() result of the template scheme (with 'joint_inputs')")
        t0 = time.perf_counter()
        state, skin, pose_prior, keep = result["joint_inputs"]
        state = state.copy()
        out = {"garment_offsets": None, "pose_prior_scale": result.get("pose_prior_scale"),
               "joint_inputs": result["joint_inputs"]}
        times = {}
        if config.joint.iterations > 0:
            out["before_joint"] = self._snapshot(state)
            out["joint_snapshots"], out["joint_info"] = {}, {}
            state = self._joint(state, skin, pose_prior, keep, times, out["joint_snapshots"], out["joint_info"], config)
        out["garment_offsets"] = state.offsets
        out["state"] = state
        return self._result(out, times, t0)

    def _joint(self, state: SequenceState, skin, pose_prior, keep, times, snapshots, info,
               config: ClothingConfig = None) -> SequenceState:
        """Limb restarts, joint solve of the shape with all poses (``joint.shape_only``: the shape only),
        limb restarts (``joint.guard``: none of them may raise a frame's own objective; ``joint.coverage``:
        a frame whose coverage score the joint solve raised gets its previous pose back);
        ``snapshots`` / ``info`` (dicts) receive the state after each step and the restarts' and guards'
        records. ``config`` (default ``self.config``) gives the joint and restart sections."""
        cfg = self.config if config is None else config
        tc = self.config.terms
        ta = time.perf_counter()
        jt = JointTerms(template=cfg.joint.template, skin=cfg.joint.skin, sigma_template=cfg.template.sigma,
                        sigma_skin=tc.sigma_skin, sigma_cloth=tc.sigma_shape, pose_prior=pose_prior,
                        fine_prior=tc.fine_prior, stiff_factor=tc.stiff_factor, shape_prior=tc.shape_prior,
                        temporal=tc.temporal_prior)
        C = self.body.rest(state.shape)[0] + state.offsets
        skin_v = skin > 0.5
        state.template = C if cfg.joint.template > 0 else None
        state.skin_vertices = skin_v
        state.skin_faces = skin_v[self.body.faces_np].all(1) if cfg.template.skin_faces else None
        guard = cfg.joint.guard
        rc = RestartConfig(gate=cfg.restart.gate, refine=cfg.restart.refine, hop_chains=tuple(cfg.restart.hops),
                           own=guard, coverage=cfg.restart.coverage)
        if cfg.restart.refine > 0:
            tb = time.perf_counter()
            info["restart0"] = {}
            state = restart_sequence(self.body, state, jt, rc, 0, "restart0", guard, info["restart0"])
            times["restart0"] = time.perf_counter() - tb
            snapshots["after_restart0"] = self._snapshot(state)
        frames = state.frames()
        r = joint_sequence_fit(self.body, frames, state.shape, state.template, state.rotations, state.transl,
                               jt, iterations=cfg.joint.iterations, skin_faces=state.skin_faces,
                               fix_poses=cfg.joint.shape_only)
        R, t = r.R, r.transl
        info["joint"] = {}
        if guard and not cfg.joint.shape_only:
            R, t, undone, costs = keep_lower_frames(self.body, frames, r.z, state.template, R, t, state.rotations,
                                                    state.transl, jt, state.skin_faces)
            info["joint"].update({"undone": np.flatnonzero(undone).tolist(), "own_after_before": costs.tolist()})
            log.info("joint: frames put back (own objective rose) %s", info["joint"]["undone"])
        if cfg.joint.coverage > 0 and not cfg.joint.shape_only:
            R, t, undone, scores = keep_covered_frames(self.body, frames.points, r.z, state.template, R, t,
                                                       state.rotations, state.transl, cfg.joint.coverage)
            info["joint"].update({"coverage_undone": np.flatnonzero(undone).tolist(),
                                  "coverage_after_before": scores.tolist()})
            log.info("joint: frames put back (coverage score rose) %s", info["joint"]["coverage_undone"])
        state.shape, state.rotations, state.transl = r.z, R, t
        state.record("joint", r.result.solver)
        snapshots["after_joint"] = self._snapshot(state)
        if cfg.restart.refine > 0:
            tb = time.perf_counter()
            info["restart1"] = {}
            state = restart_sequence(self.body, state, jt, rc, cfg.joint.iterations, "restart1", guard,
                                     info["restart1"])
            times["restart1"] = time.perf_counter() - tb
            snapshots["after_restart1"] = self._snapshot(state)
        state.offsets = (C - self.body.rest(state.shape)[0]) * keep
        times["joint"] = time.perf_counter() - ta
        return state


def estimate_shape(points, labels=None, model=None, config: ClothingConfig = ClothingConfig(), segment=None) -> dict:
    """One-shot :class:`ShapeUnderClothing` (default model: the bundled body)."""
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    return ShapeUnderClothing(model, config).fit(points, labels, segment=segment)

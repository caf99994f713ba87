r"""Limb restarts for the joint solve of shape under clothing.

A limb that moves fast between scans can be captured by a wrong local minimum of the tracking (an
arm inside the torso's garment). :func:`limb_restarts` detects the chains (arms, legs, head) whose
uncovered skin vertices are far from the scan's skin points, or that jump away from the
neighbours' prediction, and replaces the chain's local rotations by those of the neighbouring
frames, their geodesic midpoint and the constant-velocity extrapolations

.. math::
    R_{f-1} (R_{f-2}^T R_{f-1}), \qquad R_{f+1} (R_{f+2}^T R_{f+1}), \qquad
    R_{f-2} (R_{f-3}^T R_{f-2})^2, \qquad R_{f+2} (R_{f+3}^T R_{f+2})^2 .

The hands (``hop_chains``) are also offered *hops* of the wrist rotation ``R_w exp([a e_k]_x)``
(``hop_angles``, both signs, pi once), ranked by the unrefined frame objective. Every candidate is
refined by ``refine`` engine iterations of the joint objective with the shape fixed (all
candidates of a chain in one batched solve) and kept only if the exact joint objective (temporal
targets recomputed from the candidate poses) drops below that of the same refinement started from
the current pose and (``own``, default) the candidate frame's own terms (data terms and pose prior,
without the temporal prior) do not increase: the temporal prior alone cannot pull a limb towards its
neighbours' pose against the frame's own scan. Frames are swept forward then backward. The objective of a candidate is the
cached objective of the other frames plus the candidate frame's own terms and the temporal terms
of all frames (no other frame is re-evaluated). Nothing here uses the ground truth.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing.body import SkinnedBody
from shellfit.fitting.clothing.joint import (JointTerms, joint_cost, joint_sequence_fit, keep_lower_frames, pose_coverage,
                                            temporal_targets)
from shellfit.fitting.clothing.state import SequenceState
from shellfit.fitting.clothing.terms import ScanFrames

__all__ = ["RestartConfig", "limb_chains", "chain_skin_gaps", "limb_restarts", "restart_sequence", "CHAIN_ROOTS"]

log = logging.getLogger(__name__)

#: Chain roots (lower-case joint names) of :func:`limb_chains`.
CHAIN_ROOTS = ("upperarm01.l", "upperarm01.r", "upperleg01.l", "upperleg01.r", "neck01")


@dataclass(frozen=True)
class RestartConfig:
    """Settings of :func:`limb_restarts`.

    Attributes
    ----------
    gate : float
        A chain of a frame is tried when the median distance (metres) of its skin vertices to the
        nearest skin point exceeds ``gate`` (0: every chain of every frame) and ``relative`` times
        that chain's median over the frames.
    relative : float
    jump : float
        A chain is also tried when one of its joints is rotated more than ``jump`` (rad) away from
        the neighbours' prediction.
    refine : int
        Engine iterations of the candidate frame (shape fixed); 0 disables the restarts in the pipeline.
    sweeps : int
        Forward/backward passes over the frames.
    hop_chains : tuple of str
        Chain roots offered rotation hops in every frame; ``()`` disables the hops.
    hop_angles : tuple of float
        Hop angles (rad, in (0, pi]).
    hop_keep : int
        Hop candidates refined per frame (the best by the unrefined frame objective).
    own : bool
        Also require that the candidate frame's own objective (data terms and pose prior) does not
        increase (a restart that worsens its frame is never kept).
    coverage : float
        > 0: also require that the frame's coverage score
        (:class:`~shellfit.fitting.clothing.initialise.CoverageScore`, truncation ``coverage`` metres) of
        the posed clothed template (the naked body without one) does not increase: the robust
        objective saturates and can prefer a limb in the wrong basin, the two-sided truncated
        distance sees scan points no body part explains. 0: off.
    """

    gate: float = 0.01
    relative: float = 2.0
    jump: float = 0.35
    refine: int = 10
    sweeps: int = 2
    hop_chains: tuple = ("wrist.l", "wrist.r")
    hop_angles: tuple = (np.pi / 4, np.pi / 2, np.pi)
    hop_keep: int = 2
    own: bool = True
    coverage: float = 0.0

    def __post_init__(self):
        if not self.gate >= 0:
            raise ValueError(f"gate: expected >= 0, got {self.gate}")
        if not (np.isfinite(self.coverage) and self.coverage >= 0):
            raise ValueError(f"coverage: expected a truncation distance >= 0, got {self.coverage}")
        if not self.relative >= 0:
            raise ValueError(f"relative: expected >= 0, got {self.relative}")
        if not all(0 < a <= np.pi for a in self.hop_angles):
            raise ValueError(f"hop_angles: expected angles in (0, pi], got {self.hop_angles}")
        for name in ("refine", "sweeps", "hop_keep"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")


def limb_chains(body: SkinnedBody, roots=CHAIN_ROOTS) -> list:
    """``(name, joint indices)`` of each root joint (exact lower-case name; unknown names skipped) and its descendants."""
    names = [n.lower() for n in body.model.joint_names]
    parents = body.model.parents
    out = []
    for r in roots:
        if r not in names:
            continue
        j0 = names.index(r)
        idx = []
        for j in range(len(names)):
            a = j
            while a >= 0 and a != j0:
                a = parents[a]
            if a == j0:
                idx.append(j)
        out.append((r, torch.as_tensor(idx, dtype=torch.long)))
    return out


def _vertex_chain(body: SkinnedBody, chains) -> np.ndarray:
    """Chain of each vertex by its dominant skinning joint (-1: none), ``(V,)`` int."""
    w, idx = body.w.numpy(), body.idx.numpy()
    dom = idx[np.arange(len(w)), w.argmax(1)]
    out = -np.ones(len(w), dtype=np.int64)
    for c, (_, js) in enumerate(chains):
        out[np.isin(dom, js.numpy())] = c
    return out


def chain_skin_gaps(body: SkinnedBody, z, R, transl, frames: ScanFrames, skin_vertices, chains) -> np.ndarray:
    """``(T, C)`` median distance (metres) of each chain's skin vertices (posed naked body) to the nearest
    skin scan point (0 where a chain has no skin vertex or a frame no skin point)."""
    skin_vertices = np.asarray(skin_vertices, dtype=bool).reshape(-1)
    if len(skin_vertices) != body.num_vertices:
        raise ValueError(f"skin_vertices: expected {body.num_vertices} flags, got {len(skin_vertices)}")
    vc = _vertex_chain(body, chains)
    rv, rj = body.rest(z)
    v = body.pose_frames(rj, R, transl).apply(rv).numpy()
    gaps = np.zeros((len(frames), len(chains)))
    for f in range(len(frames)):
        st = frames.skin_tree(f)
        if st is None:
            continue
        d = st.query(v[f])[0]
        for c in range(len(chains)):
            m = skin_vertices & (vc == c)
            if m.any():
                gaps[f, c] = float(np.median(d[m]))
    return gaps


def _candidates(R, f, js) -> list:
    """Chain rotations proposed for frame ``f`` from its neighbours (module docstring)."""
    T = len(R)
    out = []
    if f >= 1:
        out.append(R[f - 1][js])
        if f >= 2:
            out.append(R[f - 1][js] @ (R[f - 2][js].transpose(-1, -2) @ R[f - 1][js]))
    if f + 1 < T:
        out.append(R[f + 1][js])
        if f + 2 < T:
            out.append(R[f + 1][js] @ (R[f + 2][js].transpose(-1, -2) @ R[f + 1][js]))
    if 1 <= f < T - 1:
        rel = matrix_to_axis_angle(R[f - 1][js].transpose(-1, -2) @ R[f + 1][js])
        out.append(R[f - 1][js] @ axis_angle_to_matrix(0.5 * rel))
    for g, h in ((f - 2, f - 3), (f + 2, f + 3)):
        if 0 <= h < T and 0 <= g < T:
            step = R[h][js].transpose(-1, -2) @ R[g][js]
            out.append(R[g][js] @ step @ step)
    return out


def _hops(R_root, angles) -> list:
    """Rotations ``R_root exp([a e_k]_x)`` for each local axis and each angle ``+-a`` (pi once)."""
    out = []
    for k in range(3):
        for a in angles:
            for sgn in ((1.0,) if abs(a - np.pi) < 1e-12 else (1.0, -1.0)):
                w = torch.zeros(3, dtype=R_root.dtype)
                w[k] = sgn * a
                out.append(R_root @ axis_angle_to_matrix(w))
    return out


def _chain_jumps(R, f, chains) -> np.ndarray:
    """Largest rotation angle (rad) of each chain's joints away from the neighbours' prediction."""
    T = len(R)
    if 1 <= f < T - 1:
        ref = temporal_targets(R[f - 1:f + 2])[1]
    elif T >= 3:
        a, b = (R[1], R[2]) if f == 0 else (R[T - 2], R[T - 3])
        ref = a @ (b.transpose(-1, -2) @ a)
    else:
        ref = R[1 - f]
    ang = matrix_to_axis_angle(ref.transpose(-1, -2) @ R[f]).norm(dim=-1)
    return np.array([float(ang[js].max()) for _, js in chains])


class _Objective:
    """The joint objective split into cached per-frame terms and the temporal terms of all frames."""

    def __init__(self, body, frames, z, C, terms, skin_faces):
        self.body, self.frames, self.z, self.C, self.skin_faces = body, frames, z, C, skin_faces
        self.terms = terms
        self.local = replace(terms, temporal=0.0)
        self.jidx = body.active[body.group != 0]
        self.shape = len(frames) * terms.shape_prior * float((z ** 2).sum())

    def frame_costs(self, f: int, R, transl) -> np.ndarray:
        """Own terms (data and pose prior) of frame ``f`` at each of the poses ``R (n, J, 3, 3)``."""
        sub = self.frames.subset([f] * len(R))
        return joint_cost(self.body, sub, self.z, self.C, R, transl, self.local, skin_faces=self.skin_faces,
                          per_frame=True)

    def temporal(self, R) -> float:
        if self.terms.temporal <= 0:
            return 0.0
        tg = temporal_targets(R)
        out = 0.0
        for f, t in enumerate(tg):
            if t is not None:
                d = matrix_to_axis_angle(t[self.jidx].transpose(-1, -2) @ R[f][self.jidx])
                out += self.terms.temporal * float((d ** 2).sum())
        return out

    def refine(self, f, R, transl, target, iterations):
        """Batched refinement of candidate poses ``R (n, J, 3, 3)`` of frame ``f``."""
        sub = self.frames.subset([f] * len(R))
        r = joint_sequence_fit(self.body, sub, self.z, self.C, R, transl, self.terms, iterations=iterations,
                               targets=[target] * len(R), skin_faces=self.skin_faces, fix_shape=True)
        return r.R, r.transl


def limb_restarts(body: SkinnedBody, state: SequenceState, terms: JointTerms = JointTerms(),
                  config: RestartConfig = RestartConfig(), chains=None):
    """Restart the limb chains of badly fitted frames from their neighbours (module docstring).

    Parameters
    ----------
    body : SkinnedBody
    state : SequenceState
        Shape (fixed here), poses, clothed template (``state.template``, used when
        ``terms.template > 0``), ``skin_vertices`` (None: every chain is tried) and ``skin_faces``.
    terms : JointTerms
    config : RestartConfig
    chains : list or None
        :func:`limb_chains` (default: arms, legs, head).

    Returns
    -------
    SequenceState
        A copy with the new poses.
    info : dict
        ``cost_before``, ``cost_after``, ``tried``, ``accepted`` and ``rejected_own`` (candidates of
        lower joint objective that raised their frame's own objective or coverage score), each
        ``(frame, chain, candidate)``.
    """
    frames = state.frames()
    chains = limb_chains(body) if chains is None else list(chains)
    hop = limb_chains(body, config.hop_chains) if config.hop_keep > 0 and config.refine > 0 else []
    names = [n.lower() for n in body.model.joint_names]
    T = len(frames)
    out = state.copy()
    R, t = out.rotations, out.transl
    obj = _Objective(body, frames, out.shape, out.template, terms, out.skin_faces)
    own = np.array([obj.frame_costs(f, R[f][None], t[f][None])[0] for f in range(T)])
    cost = float(own.sum()) + obj.temporal(R) + obj.shape
    info = {"cost_before": cost, "tried": [], "accepted": [], "rejected_own": []}
    if T < 2 or not (chains or hop):
        info["cost_after"] = cost
        return out, info

    scorers = {}

    def coverage(f, Rn, tn) -> np.ndarray:
        """Coverage scores ``(n,)`` of frame ``f`` at the poses ``Rn (n, J, 3, 3)``, ``tn (n, 3)``."""
        from shellfit.fitting.clothing.initialise import CoverageScore
        if f not in scorers:
            scorers[f] = CoverageScore(frames.points[f], tau=config.coverage, reverse=0.5, num_points=0)
        return pose_coverage(body, scorers[f], out.shape, out.template, Rn, tn)

    def total(f, Rf, own_f):
        Rn = R.clone()
        Rn[f] = Rf
        return float(own.sum() - own[f] + own_f) + obj.temporal(Rn) + obj.shape

    for sweep in range(config.sweeps):
        order = range(T) if sweep % 2 == 0 else range(T - 1, -1, -1)
        changed = False
        for f in order:
            if out.skin_vertices is None or config.gate == 0:
                todo = list(range(len(chains)))
            else:
                g = chain_skin_gaps(body, out.shape, R, t, frames, out.skin_vertices, chains)
                thr = np.maximum(config.gate, config.relative * np.median(g, 0))
                jump = _chain_jumps(R, f, chains)
                todo = [c for c in range(len(chains)) if g[f, c] > thr[c] or jump[c] > config.jump]
            todo = [(c, False) for c in todo] + [(c, True) for c in range(len(hop))]
            if not todo:
                continue
            tg = temporal_targets(R)[f]
            base = None
            for c, is_hop in todo:
                name, js = (hop if is_hop else chains)[c]
                cands = []
                for Rc in _candidates(R, f, js):
                    R1 = R[f].clone()
                    R1[js] = Rc
                    cands.append(R1)
                if is_hop:
                    r = names.index(name)
                    cands += [_with(R[f], r, Rh) for Rh in _hops(R[f][r], config.hop_angles)]
                    pool = torch.stack([R[f]] + cands)
                    score = obj.frame_costs(f, pool, t[f].expand(len(pool), 3))
                    cands = [cands[i - 1] for i in np.argsort(score)[:config.hop_keep] if i > 0 and score[i] < score[0]]
                if not cands:
                    continue
                if base is None:                       # the same refinement from the current pose
                    Rb, tb = obj.refine(f, R[f][None], t[f][None], tg, config.refine)
                    base = min(cost, total(f, Rb[0], obj.frame_costs(f, Rb, tb)[0]))
                Rc, tc = obj.refine(f, torch.stack(cands), t[f].expand(len(cands), 3).clone(), tg, config.refine)
                oc = obj.frame_costs(f, Rc, tc)
                cov = None
                if config.coverage > 0:
                    cov = coverage(f, torch.cat([R[f][None], Rc]), torch.cat([t[f][None], tc]))
                best = None
                for k in range(len(cands)):
                    c1 = total(f, Rc[k], oc[k])
                    info["tried"].append((f, name, k))
                    worse = config.own and not oc[k] <= own[f]
                    if cov is not None and not cov[k + 1] <= cov[0]:
                        worse = True
                    if worse:
                        info["rejected_own"].append((f, name, k))
                    if np.isfinite(c1) and c1 < base and not worse and (best is None or c1 < best[0]):
                        best = (c1, k)
                if best is not None:
                    k = best[1]
                    cost = base = best[0]
                    R[f], t[f], own[f] = Rc[k], tc[k], oc[k]
                    info["accepted"].append((f, name, k))
                    changed = True
        if not changed:
            break
    info["cost_after"] = cost
    return out, info


def _with(R, j, Rj):
    out = R.clone()
    out[j] = Rj
    return out


def restart_sequence(body: SkinnedBody, state: SequenceState, terms: JointTerms, config: RestartConfig = RestartConfig(),
                     joint: int = 0, tag: str = "restart", guard: bool = False, info: dict = None) -> SequenceState:
    """:func:`limb_restarts`, then (``joint > 0``, only where a restart was accepted) that many
    iterations of :func:`~shellfit.fitting.clothing.joint.joint_sequence_fit`; recorded as ``tag``.
    ``guard``: after those iterations the frames whose own objective rose are put back
    (:func:`~shellfit.fitting.clothing.joint.keep_lower_frames`). ``info`` (a dict) receives
    :func:`limb_restarts`' info and ``undone`` (frames put back)."""
    out, inf = limb_restarts(body, state, terms, config)
    log.info("%s: accepted %s, objective %.6g -> %.6g (%d tried, %d rejected by their frame's own objective)", tag,
             inf["accepted"], inf["cost_before"], inf["cost_after"], len(inf["tried"]), len(inf["rejected_own"]))
    out.record(tag, "engine.levenberg_marquardt")
    inf["undone"] = []
    if joint > 0 and inf["accepted"]:
        frames = out.frames()
        r = joint_sequence_fit(body, frames, out.shape, out.template, out.rotations, out.transl, terms,
                               iterations=joint, skin_faces=out.skin_faces)
        R, t = r.R, r.transl
        if guard:
            R, t, undone, _ = keep_lower_frames(body, frames, r.z, out.template, R, t, out.rotations, out.transl,
                                                terms, out.skin_faces)
            inf["undone"] = np.flatnonzero(undone).tolist()
            log.info("%s-joint: frames put back (own objective rose) %s", tag, inf["undone"])
        out.shape, out.rotations, out.transl = r.z, R, t
        out.record(f"{tag}-joint", r.result.solver)
    if info is not None:
        info.update(inf)
    return out

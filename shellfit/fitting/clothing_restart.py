r"""Limb restarts for the shape-under-clothing joint solve (:mod:`shellfit.fitting.clothing_joint`;
Zhang, Pujades, Black, Pons-Moll, CVPR 2017).

A limb that moves fast between scans (0.5 rad between frames) can be captured by a wrong local
minimum of the tracking: the arm lies inside the torso's garment, its skin points matched to
other parts. Gauss–Newton cannot leave such a minimum. :func:`limb_restarts` detects the chains
(arms, legs, head) whose uncovered skin vertices are far from the scan's skin points and, for
each, replaces the chain's local rotations by those of the neighbouring frames, their geodesic
midpoint and the constant-velocity extrapolations

.. math::
    R_{f-1} (R_{f-2}^T R_{f-1}), \qquad R_{f+1} (R_{f+2}^T R_{f+1}), \qquad
    R_{f-2} (R_{f-3}^T R_{f-2})^2, \qquad R_{f+2} (R_{f+3}^T R_{f+2})^2

refines each candidate frame by a few Levenberg–Marquardt iterations of the same objective (shape
fixed) and keeps the best one only if the exact joint objective
(:func:`~shellfit.fitting.clothing_joint.joint_cost`, temporal targets recomputed from the
candidate poses) drops below that of the same refinement started from the current pose (so a
restart is not credited with what the refinement alone would find). Frames are swept forward then backward, so that a recovered frame
seeds its neighbour.

The hands (``hop_chains``: the wrists and their descendants) are uncovered and carry many of the
body's vertices, but few scan points each; a hand turned the wrong way about its forearm is a
local minimum that the neighbours rarely fix (they drift with it). In every frame each hand is
therefore also offered *hops* of its wrist rotation, ``R_w \exp([a e_k]_\times)`` for the angles
``hop_angles`` (both signs, pi once) about each local axis ``e_k``. All candidates of a hand are
ranked by the unrefined objective of the frame, the best ``hop_keep`` are refined, and the same
acceptance rule applies. Nothing here uses the ground truth.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing_body import SkinnedBody
from shellfit.fitting.clothing_joint import JointTerms, _Problem, _validate_fit, joint_sequence_fit, temporal_targets

__all__ = ["RestartConfig", "limb_chains", "chain_skin_gaps", "limb_restarts", "restart_sequence"]

log = logging.getLogger(__name__)

#: Chain roots (joint-name keywords, first match per side) of :func:`limb_chains`.
CHAIN_ROOTS = ("upperarm01.l", "upperarm01.r", "upperleg01.l", "upperleg01.r", "neck01")


@dataclass(frozen=True)
class RestartConfig:
    """Settings of :func:`limb_restarts`.

    Attributes
    ----------
    gate : float
        A chain of a frame is tried when the median distance (metres) of its skin vertices to the
        nearest skin-labelled scan point exceeds ``gate`` (0: every chain of every frame) and
        ``relative`` times that chain's median over the frames (the sampling spacing of the scan
        sets the distance of a well-fitted chain).
    relative : float
    jump : float
        A chain is also tried when one of its joints is rotated more than ``jump`` (rad) away from
        the neighbours' prediction (midpoint; constant velocity at the ends).
    refine : int
        Levenberg–Marquardt iterations of the candidate frame (shape fixed).
    sweeps : int
        Forward/backward passes over the frames.
    hop_chains : tuple of str
        Chain roots (joint names, lower case) offered rotation hops in every frame (module
        docstring); ``()`` disables the hops.
    hop_angles : tuple of float
        Hop angles (rad, positive; each is tried with both signs about each local axis).
    hop_keep : int
        Candidates of a hop chain refined per frame, the best by the unrefined frame objective.
    """

    gate: float = 0.01
    relative: float = 2.0
    jump: float = 0.35
    refine: int = 10
    sweeps: int = 2
    hop_chains: tuple = ("wrist.l", "wrist.r")
    hop_angles: tuple = (np.pi / 4, np.pi / 2, np.pi)
    hop_keep: int = 2

    def __post_init__(self):
        if not self.gate >= 0:
            raise ValueError(f"gate: expected >= 0, got {self.gate}")
        if not self.relative >= 0:
            raise ValueError(f"relative: expected >= 0, got {self.relative}")
        if not all(0 < a <= np.pi for a in self.hop_angles):
            raise ValueError(f"hop_angles: expected angles in (0, pi], got {self.hop_angles}")
        for name in ("refine", "sweeps", "hop_keep"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")


def limb_chains(body: SkinnedBody, roots=CHAIN_ROOTS) -> list:
    """Joint index sets of the limb chains: each root joint (by name) and all its descendants.

    Parameters
    ----------
    body : SkinnedBody
    roots : sequence of str
        Lower-case joint names (exact match) of the chain roots; unknown names are skipped.

    Returns
    -------
    list of (name, (n,) long tensor of joint indices)
    """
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


def chain_skin_gaps(body: SkinnedBody, z, Rs, ts, points, labels, skin_vertices, chains) -> np.ndarray:
    """Median distance of each chain's skin vertices (posed naked body) to the nearest skin scan point.

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
    Rs, ts : lists of (J, 3, 3) and (3,) tensors
    points, labels : lists of (N_f, 3) arrays and (N_f,) int arrays (0 skin)
    skin_vertices : (V,) bool array
        Vertices of uncovered skin.
    chains : list from :func:`limb_chains`

    Returns
    -------
    (T, C) float array (metres; 0 where a chain has no skin vertex or a frame no skin point)
    """
    skin_vertices = np.asarray(skin_vertices, dtype=bool).reshape(-1)
    if len(skin_vertices) != body.model.num_vertices:
        raise ValueError(f"skin_vertices: expected {body.model.num_vertices} flags, got {len(skin_vertices)}")
    vc = _vertex_chain(body, chains)
    rv, rj = body.rest(z)
    gaps = np.zeros((len(points), len(chains)))
    for f in range(len(points)):
        sp = np.asarray(points[f])[np.asarray(labels[f]).reshape(-1) == 0]
        if len(sp) == 0:
            continue
        v = body.pose(rv, rj, Rs[f], ts[f])["verts"].detach().numpy()
        d = cKDTree(sp).query(v, workers=1)[0]
        for c in range(len(chains)):
            m = skin_vertices & (vc == c)
            if m.any():
                gaps[f, c] = float(np.median(d[m]))
    return gaps


def _candidates(Rs, f, js):
    """Chain rotations ``(n, 3, 3)`` proposed for frame ``f`` from its neighbours."""
    T = len(Rs)
    out = []
    if f >= 1:
        out.append(Rs[f - 1][js])
        if f >= 2:
            out.append(Rs[f - 1][js] @ (Rs[f - 2][js].transpose(-1, -2) @ Rs[f - 1][js]))
    if f + 1 < T:
        out.append(Rs[f + 1][js])
        if f + 2 < T:
            out.append(Rs[f + 1][js] @ (Rs[f + 2][js].transpose(-1, -2) @ Rs[f + 1][js]))
    if 1 <= f < T - 1:
        rel = matrix_to_axis_angle(Rs[f - 1][js].transpose(-1, -2) @ Rs[f + 1][js])
        out.append(Rs[f - 1][js] @ axis_angle_to_matrix(0.5 * rel))
    for g, h in ((f - 2, f - 3), (f + 2, f + 3)):           # two-step extrapolation past a lost neighbour
        if 0 <= h < T and 0 <= g < T:
            step = Rs[h][js].transpose(-1, -2) @ Rs[g][js]
            out.append(Rs[g][js] @ step @ step)
    return out


def _hops(R_root, angles):
    """Rotations ``R_root exp([a e_k]_x)`` for each local axis ``e_k`` and each angle ``+-a`` (pi once)."""
    out = []
    for k in range(3):
        for a in angles:
            for sgn in ((1.0,) if abs(a - np.pi) < 1e-12 else (1.0, -1.0)):
                w = torch.zeros(3, dtype=R_root.dtype)
                w[k] = sgn * a
                out.append(R_root @ axis_angle_to_matrix(w))
    return out


def _chain_jumps(Rs, f, chains) -> np.ndarray:
    """Largest rotation angle (rad) of each chain's joints away from the neighbours' prediction
    (their geodesic midpoint; at the ends the constant-velocity extrapolation or the neighbour)."""
    T = len(Rs)
    if 1 <= f < T - 1:
        ref = temporal_targets(Rs[f - 1:f + 2])[1]
    elif T >= 3:
        a, b = (Rs[1], Rs[2]) if f == 0 else (Rs[T - 2], Rs[T - 3])
        ref = a @ (b.transpose(-1, -2) @ a)
    else:
        ref = Rs[1 - f]
    ang = matrix_to_axis_angle(ref.transpose(-1, -2) @ Rs[f]).norm(dim=-1)
    return np.array([float(ang[js].max()) for _, js in chains])


def limb_restarts(body: SkinnedBody, z: torch.Tensor, C, Rs, ts, points, labels, terms: JointTerms = JointTerms(),
                  skin_vertices=None, skin_faces=None, config: RestartConfig = RestartConfig(), chains=None):
    """Restart the limb chains of badly fitted frames from their neighbours (module docstring).

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
        Shared shape (fixed here).
    C : (V, 3) float64 tensor or None
        Clothed template (``terms.template > 0``).
    Rs, ts : lists of (J, 3, 3) and (3,) float64 tensors
        Local rotations and translations per frame.
    points, labels : lists of (N_f, 3) arrays and (N_f,) int arrays (0 skin, 1 cloth)
    terms : JointTerms
        The objective (:func:`~shellfit.fitting.clothing_joint.joint_cost`).
    skin_vertices : (V,) bool array or None
        Uncovered-skin vertices for the detection; None: every chain is tried (as ``gate = 0``).
    skin_faces : (F,) bool array or None
        As :func:`~shellfit.fitting.clothing_joint.joint_sequence_fit`.
    config : RestartConfig
    chains : list or None
        :func:`limb_chains` (default: arms, legs, head).

    Returns
    -------
    Rs, ts : lists of tensors
        The poses (unchanged where no candidate lowered the objective).
    info : dict
        ``cost_before``, ``cost_after`` (objective), ``tried`` and ``accepted`` (lists of
        ``(frame, chain name, candidate index)``).
    """
    pts, skins, skin_faces = _validate_fit(body, z, C, Rs, ts, points, labels, terms, skin_faces)
    chains = limb_chains(body) if chains is None else list(chains)
    hop = limb_chains(body, config.hop_chains) if config.hop_keep > 0 and config.refine > 0 else []
    names = [n.lower() for n in body.model.joint_names]
    labs = [~s * 1 for s in skins]                              # the checked labels (0 skin)
    T = len(pts)
    Rs, ts = [R.clone() for R in Rs], [t.clone() for t in ts]

    def cost_of(Rs_, ts_):
        prob = _Problem(body, C, pts, skins, terms, temporal_targets(Rs_), (0, 1, 2, 3), skin_faces)
        return prob.evaluate(z, Rs_, ts_, need=False)[0]

    cost = cost_of(Rs, ts)
    info = {"cost_before": cost, "tried": [], "accepted": []}
    if T < 2 or not (chains or hop):
        info["cost_after"] = cost
        return Rs, ts, info

    def refine(R1, t1, tg, f):
        _, (R1,), (t1,), _ = joint_sequence_fit(body, z, C, [R1], [t1], [pts[f]], [labs[f]], terms,
                                                iterations=config.refine, targets=[tg], skin_faces=skin_faces,
                                                fix_shape=True)
        return R1, t1
    for sweep in range(config.sweeps):
        order = range(T) if sweep % 2 == 0 else range(T - 1, -1, -1)
        changed = False
        for f in order:
            if skin_vertices is None or config.gate == 0:
                todo = range(len(chains))
            else:
                g = chain_skin_gaps(body, z, Rs, ts, pts, labs, skin_vertices, chains)
                thr = np.maximum(config.gate, config.relative * np.median(g, 0))
                jump = _chain_jumps(Rs, f, chains)
                todo = [c for c in range(len(chains)) if g[f, c] > thr[c] or jump[c] > config.jump]
            todo = [(c, False) for c in todo] + [(c, True) for c in range(len(hop))]
            if not todo:
                continue
            tg = temporal_targets(Rs)[f]
            base = None

            def baseline():                            # the same refinement from the current pose
                if config.refine <= 0:
                    return cost
                Rb, tb = refine(Rs[f], ts[f], tg, f)
                Rn, tn = list(Rs), list(ts)
                Rn[f], tn[f] = Rb, tb
                return min(cost, cost_of(Rn, tn))
            for c, is_hop in todo:
                name, js = (hop if is_hop else chains)[c]
                best = None
                cands = []
                for Rc in _candidates(Rs, f, js):
                    R1 = Rs[f].clone()
                    R1[js] = Rc
                    cands.append(R1)
                if is_hop:                             # rank with the hops by the unrefined frame objective
                    r = names.index(name)
                    for Rh in _hops(Rs[f][r], config.hop_angles):
                        R1 = Rs[f].clone()
                        R1[r] = Rh
                        cands.append(R1)
                    frame = _Problem(body, C, [pts[f]], [skins[f]], terms, [tg], (0, 1, 2, 3), skin_faces)
                    score = [frame.evaluate(z, [R1], [ts[f]], need=False)[0] for R1 in [Rs[f]] + cands]
                    cands = [cands[i - 1] for i in np.argsort(score)[:config.hop_keep] if score[i] < score[0]]
                if cands and base is None:
                    base = baseline()
                for k, R1 in enumerate(cands):
                    if config.refine > 0:
                        R1, t1 = refine(R1, ts[f], tg, f)
                    else:
                        t1 = ts[f]
                    Rn, tn = list(Rs), list(ts)
                    Rn[f], tn[f] = R1, t1
                    c1 = cost_of(Rn, tn)
                    info["tried"].append((f, name, k))
                    if np.isfinite(c1) and c1 < base and (best is None or c1 < best[0]):
                        best = (c1, R1, t1, k)
                if best is not None:
                    cost = base = best[0]
                    Rs[f], ts[f] = best[1], best[2]
                    info["accepted"].append((f, name, best[3]))
                    changed = True
        if not changed:
            break
    info["cost_after"] = cost
    return Rs, ts, info


def restart_sequence(body: SkinnedBody, z, C, Rs, ts, points, labels, terms: JointTerms, skin_vertices, skin_faces,
                     config: RestartConfig = RestartConfig(), joint: int = 0, tag: str = "restart"):
    """:func:`limb_restarts`, then (``joint > 0``, only where a restart was accepted) that many
    iterations of :func:`~shellfit.fitting.clothing_joint.joint_sequence_fit`; logged as ``tag``.

    Returns
    -------
    z : (P,) tensor
    Rs, ts : lists of tensors
    """
    Rs, ts, info = limb_restarts(body, z, C, Rs, ts, points, labels, terms, skin_vertices=skin_vertices,
                                 skin_faces=skin_faces, config=config)
    log.info("%s: accepted %s, objective %.6g -> %.6g (%d tried)", tag, info["accepted"], info["cost_before"],
             info["cost_after"], len(info["tried"]))
    if joint > 0 and info["accepted"]:
        z, Rs, ts, _ = joint_sequence_fit(body, z, C, Rs, ts, points, labels, terms, iterations=joint,
                                          skin_faces=skin_faces)
    return z, Rs, ts

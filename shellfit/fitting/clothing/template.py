r"""The clothed template of a scan sequence: one canonical displacement field ``D`` shared by all
frames (SMPL+D with a sequence-wide ``D``), used to track the pose under loose clothing.

.. math::
    C(z, D) = T(z) + D, \qquad v_{f,i} = M_{f,i} (T_i(z) + D_i) + b_{f,i}

``D`` is estimated from the free-form alignments of all frames, unposed exactly and averaged
(:func:`template_offsets`), zero on the skin vertices; the poses are re-tracked against the posed
template with every scan point a surface target (:func:`track_template`, engine tracking batched
over the frames), and the two steps alternate.
"""
from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import torch

from shellfit.fitting.clothing.body import SkinnedBody
from shellfit.fitting.clothing.fusion import freeform_offsets
from shellfit.fitting.clothing.joint import temporal_targets
from shellfit.fitting.clothing.terms import ScanFrames
from shellfit.fitting.clothing.tracking import TrackTerms, track

__all__ = ["vertex_labels", "template_offsets", "track_template"]

log = logging.getLogger(__name__)


def _posed_template(body, z, D, R, transl):
    rv, rj = body.rest(z)
    return body.pose_frames(rj, R, transl), rv + D


def vertex_labels(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, R, transl, frames: ScanFrames,
                  radius: float = 0.03) -> np.ndarray:
    """Skin fraction of each vertex over the frames: the share of frames whose nearest scan point
    (within ``radius``) of the posed clothed template is skin. ``(V,)`` in [0, 1] (0.5 where no
    frame has a scan point within ``radius``)."""
    posed, x = _posed_template(body, z, D, R, transl)
    v = posed.apply(x).numpy()
    num, den = np.zeros(len(x)), np.zeros(len(x))
    for f in range(len(frames)):
        d, j = frames.tree(f).query(v[f])
        ok = d < radius
        num += ok * frames.skin[f][j]
        den += ok
    return np.where(den > 0, num / np.maximum(den, 1), 0.5)


def template_offsets(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, R, transl, frames: ScanFrames,
                     skin=None, lap=None, laplacian: float = 2.0, rounds: int = 2, sigma: float = 0.02,
                     radius: float = 0.015, normal: bool = False) -> torch.Tensor:
    r"""One update of the shared canonical displacement ``D``: each frame's clothed template is
    aligned by free-form offsets ``E_f`` (posed space), unposed exactly
    ``\Delta_{f,i} = M_{f,i}^{-1} E_{f,i}`` and averaged over the frames with weight 1 where the frame
    has a scan point within ``radius`` and 0.05 elsewhere; ``D <- (D + mean_f \Delta_f) (1 - skin)``.
    ``normal``: only the non-negative component along the rest normals of ``T(z)`` is kept."""
    if D.shape != (body.num_vertices, 3):
        raise ValueError(f"D: expected shape ({body.num_vertices}, 3), got {tuple(D.shape)}")
    posed, x = _posed_template(body, z, D, R, transl)
    v = posed.apply(x).numpy()
    acc, wsum = torch.zeros_like(D), torch.zeros(len(D), dtype=D.dtype)
    for f in range(len(frames)):
        p = frames.points[f]
        E = freeform_offsets(v[f], body.faces_np, p, rounds=rounds, sigma=sigma, lap=lap, laplacian=laplacian)
        d = frames.tree(f).query(v[f] + E)[0]
        w = torch.from_numpy(np.where(d < radius, 1.0, 0.05))
        acc += w[:, None] * torch.linalg.solve(posed.M[f], torch.from_numpy(E)[..., None])[..., 0]
        wsum += w
    out = D + acc / wsum[:, None]
    if normal:
        from shellfit.body.markers import vertex_normals
        nr = vertex_normals(body.rest(z)[0], body.faces)
        out = (out * nr).sum(-1).clamp(min=0.0)[:, None] * nr
    if skin is not None:
        out = out * torch.as_tensor(1.0 - np.asarray(skin, dtype=np.float64))[:, None]
    return out


def skin_gaps(body: SkinnedBody, z, D, R, transl, frames: ScanFrames, skin_vertices, q: float = 90.0) -> np.ndarray:
    """Per frame the ``q``-th percentile of the distances of the posed skin vertices to the nearest
    skin scan point (a lost hand is a tenth of the skin vertices)."""
    sv = np.asarray(skin_vertices, dtype=bool)
    posed, x = _posed_template(body, z, D, R, transl)
    v = posed.apply(x).numpy()
    out = np.zeros(len(frames))
    for f in range(len(frames)):
        st = frames.skin_tree(f)
        if st is not None and sv.any():
            out[f] = float(np.percentile(st.query(v[f][sv])[0], q))
    return out


def track_template(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, R: torch.Tensor, transl: torch.Tensor,
                   frames: ScanFrames, terms: TrackTerms, iterations: int = 10, groups=(0, 1, 2, 3),
                   neighbours: str = "none", skin_vertices=None, lost: float = 0.03, pull=(0.2, 0.08),
                   skin_faces=None, temporal: float = 0.0):
    """Re-track every frame's pose against the posed clothed template ``T(z) + D``.

    All frames are first tracked from their own poses in one batched engine solve. ``neighbours``
    (``"forward"``/``"backward"``): frame ``f`` is also tracked from the just re-tracked neighbour
    (translated by the scan centroid shift) and the start with the lower final objective is kept.
    ``skin_vertices``: a frame whose skin vertices are farther than ``lost`` (90th percentile) from
    the skin points is restarted with the skin vertices pulled to them (body-to-scan scales ``pull``
    in turn), then tracked with ``terms``; the lower objective is kept. ``temporal``: weight of the
    prior to the geodesic midpoint of the neighbours' incoming poses.

    Returns
    -------
    R (T, J, 3, 3), transl (T, 3) tensors, cost (T,) array
    """
    if neighbours not in ("none", "forward", "backward"):
        raise ValueError(f"neighbours: expected 'none', 'forward' or 'backward', got {neighbours!r}")
    T = len(frames)
    targets = temporal_targets(R) if temporal > 0 and T > 1 else None
    kw = dict(groups=groups, iterations=iterations, offset=D, skin_faces=skin_faces, target_prior=temporal)
    first = track(body, frames, R, transl, z, terms, targets=targets, **kw)
    R1, t1, cost = first.R.clone(), first.transl.clone(), first.cost.copy()
    if neighbours != "none":
        order = list(range(T)) if neighbours == "forward" else list(range(T - 1, -1, -1))
        for prev, f in zip(order[:-1], order[1:]):
            shift = torch.as_tensor(frames.points[f].mean(0) - frames.points[prev].mean(0))
            r = track(body, frames.subset([f]), R1[prev][None], (t1[prev] + shift)[None], z, terms,
                      targets=None if targets is None else [targets[f]], **kw)
            if r.cost[0] < cost[f]:
                log.debug("track_template: frame %d takes the %s neighbour's pose (%.4g < %.4g)", f, neighbours,
                          r.cost[0], cost[f])
                R1[f], t1[f], cost[f] = r.R[0], r.transl[0], r.cost[0]
    if skin_vertices is not None:
        gaps = skin_gaps(body, z, D, R1, t1, frames, skin_vertices)
        todo = [f for f in range(T) if gaps[f] > lost]
        if todo:
            sub = frames.subset(todo)
            tg = None if targets is None else [targets[f] for f in todo]
            Rp, tp = R1[todo], t1[todo]
            for sg in pull:
                coarse = replace(terms, reverse=1.0, sigma_reverse_skin=sg)
                r = track(body, sub, Rp, tp, z, coarse, targets=tg, skin_vertices=skin_vertices, **kw)
                Rp, tp = r.R, r.transl
            r = track(body, sub, Rp, tp, z, terms, targets=tg, **kw)
            for i, f in enumerate(todo):
                log.debug("track_template: frame %d skin gap %.4g m, pulled start %s (%.4g vs %.4g)", f, gaps[f],
                          "taken" if r.cost[i] < cost[f] else "rejected", r.cost[i], cost[f])
                if r.cost[i] < cost[f]:
                    R1[f], t1[f], cost[f] = r.R[i], r.transl[i], r.cost[i]
    return R1, t1, cost

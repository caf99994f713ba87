r"""The clothed template of a scan sequence: one canonical displacement field shared by all frames
(SMPL+D with a sequence-wide ``D``), used to track the pose under loose clothing.

Part of the shape-under-clothing pipeline (:mod:`shellfit.fitting.clothing`; Zhang, Pujades,
Black, Pons-Moll, CVPR 2017). The paper aligns the body model plus per-vertex offsets to every
frame separately. Under loose garments that never touch the body the pose of the naked body is
then poorly determined (the one-sided cloth term lets it slide inside the garment), and the
per-frame offsets absorb pose errors. Here the offsets are *coupled over time*: the clothed
template

.. math::
    C(z, D) = T(z) + D, \qquad v_{f,i} = M_{f,i} (T_i(z) + D_i) + b_{f,i}

is posed with each frame's blended skinning maps ``[M_f | b_f]``, and ``D`` is shared by the
frames, so a per-frame pose error cannot hide in it. ``D`` is estimated from the free-form
alignments of all frames, unposed exactly and averaged (:func:`template_offsets`); it is zero on
the skin-labelled vertices (uncovered head, hands, forearms, feet are on the body); the poses are
then re-tracked against the clothed template with every scan point a surface target
(:func:`track_template`), and the two steps alternate. The naked body is posed with the same
poses; its shape comes from the fusion scan (:func:`~shellfit.fitting.clothing_fusion.fit_canonical_shape`).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing_body import SkinnedBody, TrackTerms, lm_track

__all__ = ["template_offsets", "track_template", "vertex_labels", "fit_sequence_shape"]


def _validate_frames(Rs, ts, points):
    if not (len(Rs) == len(ts) == len(points)) or len(points) == 0:
        raise ValueError(f"Rs/ts/points: expected the same non-zero number of frames, got {len(Rs)}, {len(ts)}, "
                         f"{len(points)}")


def vertex_labels(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, Rs, ts, points, labels,
                  radius: float = 0.03) -> np.ndarray:
    """Skin fraction of each vertex over the frames: the share of frames whose nearest scan point
    (within ``radius``) of the posed clothed template is skin-labelled.

    Returns
    -------
    (V,) float64 array in [0, 1] (0.5 where no frame has a scan point within ``radius``).
    """
    from scipy.spatial import cKDTree
    _validate_frames(Rs, ts, points)
    rv, rj = body.rest(z)
    num, den = np.zeros(len(rv)), np.zeros(len(rv))
    for R, t, p, lab in zip(Rs, ts, points, labels):
        v = body.pose(rv + D, rj, R, t)["verts"].numpy()
        d, j = cKDTree(p).query(v)
        ok = d < radius
        num += ok * (np.asarray(lab)[j] == 0)
        den += ok
    return np.where(den > 0, num / np.maximum(den, 1), 0.5)


def template_offsets(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, Rs, ts, points, skin=None,
                     lap=None, laplacian: float = 2.0, rounds: int = 2, sigma: float = 0.02,
                     radius: float = 0.015, normal: bool = False) -> torch.Tensor:
    r"""One update of the shared canonical displacement ``D``.

    Each frame's clothed template is aligned to its scan by free-form offsets ``E_f``
    (:func:`~shellfit.fitting.clothing_fusion.freeform_offsets`, posed space); they are unposed
    exactly, ``\Delta_{f,i} = M_{f,i}^{-1} E_{f,i}``, and averaged over the frames with weight 1
    where the frame has a scan point within ``radius`` of the vertex and 0.05 elsewhere (holes are
    filled by the Laplacian); ``D <- (D + mean_f \Delta_f) (1 - skin)``.

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
        Shape of ``T(z)``.
    D : (V, 3) float64 tensor
        Current displacement.
    Rs : list of (J, 3, 3) float64 tensors
    ts : list of (3,) float64 tensors
    points : list of (N_f, 3) float64 arrays
    skin : (V,) float array in [0, 1] or None
        Skin fraction of the vertices (:func:`vertex_labels`); ``D`` is scaled by ``1 - skin``.
    lap : sparse (V, V) or None
        :func:`~shellfit.fitting.clothing_fusion.uniform_laplacian`.
    laplacian, rounds, sigma : float, int, float
        Settings of the free-form alignment.
    radius : float
    normal : bool
        Keep only the non-negative component along the rest normals of ``T(z)`` (the garment as
        a thickness field outside the body: a tangential ``D`` could absorb a constant pose error).

    Returns
    -------
    (V, 3) float64 tensor
    """
    from scipy.spatial import cKDTree

    from shellfit.fitting.clothing_fusion import freeform_offsets
    _validate_frames(Rs, ts, points)
    if D.shape != (body.model.num_vertices, 3):
        raise ValueError(f"D: expected shape ({body.model.num_vertices}, 3), got {tuple(D.shape)}")
    rv, rj = body.rest(z)
    acc, wsum = torch.zeros_like(D), torch.zeros(len(D), dtype=D.dtype)
    for R, t, p in zip(Rs, ts, points):
        posed = body.pose(rv + D, rj, R, t)
        v = posed["verts"].numpy()
        E = freeform_offsets(v, body.faces_np, p, rounds=rounds, sigma=sigma, lap=lap, laplacian=laplacian)
        d = cKDTree(p).query(v + E)[0]
        w = torch.from_numpy(np.where(d < radius, 1.0, 0.05))
        delta = torch.linalg.solve(posed["M"], torch.from_numpy(E)[..., None])[..., 0]
        acc += w[:, None] * delta
        wsum += w
    out = D + acc / wsum[:, None]
    if normal:                                       # thickness along the rest normals, >= 0
        from shellfit.body.markers import vertex_normals
        nr = vertex_normals(rv, body.faces)
        out = (out * nr).sum(-1).clamp(min=0.0)[:, None] * nr
    if skin is not None:
        out = out * torch.as_tensor(1.0 - np.asarray(skin, dtype=np.float64))[:, None]
    return out


def track_template(body: SkinnedBody, z: torch.Tensor, D: torch.Tensor, Rs, ts, points, labels,
                   terms: TrackTerms, iterations: int = 10, groups=(0, 1, 2, 3), neighbours: str = "none",
                   skin_vertices=None, lost: float = 0.03, pull=(0.2, 0.08), skin_faces=None,
                   temporal: float = 0.0):
    """Re-track every frame's pose against the posed clothed template ``T(z) + D``.

    Parameters
    ----------
    body, z, D, Rs, ts, points : as :func:`template_offsets`
    labels : list of (N_f,) int arrays
        0 skin, 1 cloth.
    terms : TrackTerms
        Usually ``mode="align"``: every scan point is a target of the template surface.
    iterations : int
        LM iterations per frame.
    groups : tuple of int
    neighbours : {"none", "forward", "backward"}
        Also start frame ``f`` from the just re-tracked frame ``f - 1`` (forward pass) or ``f + 1``
        (backward pass), translated by the scan centroid shift, and keep the start with the lowest
        final cost: a frame lost by the per-frame alignment (a limb in a wrong local minimum) is
        recovered from a neighbour, the template being shared.
    skin_vertices : (V,) bool array or None
        Uncovered-skin vertices (:func:`vertex_labels` > 0.5). A frame whose tracked skin
        vertices are on average further than ``lost`` from the nearest skin-labelled scan point
        (90th percentile; a forearm or hand in a wrong local minimum, inside another part's clothing) is also
        restarted with the skin vertices pulled to the skin points (:func:`~shellfit.fitting.clothing_body.lm_track`
        ``skin_vertices``, Geman–McClure scales ``pull`` in turn, weight 1), then tracked with
        ``terms``; the lower final cost is kept.
    lost : float
    pull : tuple of float
    skin_faces : (F,) bool array or None
        Label-consistent matching (:func:`~shellfit.fitting.clothing_body.lm_track`).
    temporal : float
        Weight of the temporal smoothness prior: each frame's local rotations are pulled to the
        geodesic midpoint of its neighbours' incoming poses (interior frames only), so a hand
        inside a scan hole follows its neighbours; constant-velocity motion is not penalised.

    Returns
    -------
    Rs, ts : lists of new tensors
    costs : list of float
    """
    _validate_frames(Rs, ts, points)
    if neighbours not in ("none", "forward", "backward"):
        raise ValueError(f"neighbours: expected 'none', 'forward' or 'backward', got {neighbours!r}")
    T = len(points)
    order = list(range(T)) if neighbours != "backward" else list(range(T - 1, -1, -1))
    outR, outt, costs = list(Rs), list(ts), [0.0] * T
    targets = [None] * T
    if temporal > 0 and T > 1:
        for f in range(1, T - 1):
            rel = matrix_to_axis_angle(Rs[f - 1].transpose(-1, -2) @ Rs[f + 1])
            targets[f] = Rs[f - 1] @ axis_angle_to_matrix(0.5 * rel)
    prev = None
    for f in order:
        starts = [(Rs[f], ts[f])]
        if prev is not None:
            shift = torch.as_tensor(np.asarray(points[f]).mean(0) - np.asarray(points[prev]).mean(0))
            starts.append((outR[prev], outt[prev] + shift))
        best = None
        for R, t in starts:
            _, R1, t1, c = lm_track(body, z, R, t, points[f], labels[f], terms, groups=groups,
                                    iterations=iterations, offset=D, skin_faces=skin_faces,
                                    pose_target=targets[f], target_prior=temporal)
            if best is None or c < best[2]:
                best = (R1, t1, c)
        if skin_vertices is not None and _skin_gap(body, z, D, best[0], best[1], points[f], labels[f],
                                                   skin_vertices) > lost:
            R1, t1 = best[0], best[1]
            for sg in pull:
                coarse = replace(terms, reverse=1.0, sigma_reverse_skin=sg)
                _, R1, t1, _ = lm_track(body, z, R1, t1, points[f], labels[f], coarse, groups=groups,
                                        iterations=iterations, offset=D, skin_vertices=skin_vertices,
                                        skin_faces=skin_faces, pose_target=targets[f], target_prior=temporal)
            _, R1, t1, c = lm_track(body, z, R1, t1, points[f], labels[f], terms, groups=groups,
                                    iterations=iterations, offset=D, skin_faces=skin_faces,
                                    pose_target=targets[f], target_prior=temporal)
            if c < best[2]:
                best = (R1, t1, c)
        outR[f], outt[f], costs[f] = best
        if neighbours != "none":
            prev = f
    return outR, outt, costs


def _skin_gap(body, z, D, R, t, points, labels, skin_vertices, q: float = 90.0) -> float:
    """``q``-th percentile of the distances of the posed skin vertices to the nearest
    skin-labelled scan point (a lost hand is a tenth of the skin vertices)."""
    from scipy.spatial import cKDTree
    sk = np.asarray(labels).reshape(-1) == 0
    if not sk.any() or not np.any(skin_vertices):
        return 0.0
    rv, rj = body.rest(z)
    v = body.pose(rv + D, rj, R, t)["verts"].numpy()[np.asarray(skin_vertices, dtype=bool)]
    return float(np.percentile(cKDTree(np.asarray(points)[sk]).query(v)[0], q))


def _posed_bodies(body, z, Rs, ts):
    rv, rj = body.rest(z)
    return [body.pose(rv, rj, R, t)["verts"].numpy() for R, t in zip(Rs, ts)]


def _sequence_cost(body, z, Rs, ts, points, skin_masks, sigma_skin, sigma_cloth, skin, cloth, shape_prior,
                   need_weights=False):
    from shellfit.fitting.clothing_body import surface_query
    from shellfit.fitting.clothing_fusion import skin_cloth_terms
    vs = _posed_bodies(body, z, Rs, ts)
    c, extra = 0.0, []
    T = len(vs)
    for v, p, sk in zip(vs, points, skin_masks):
        s, face, bary, n = surface_query(p, v, body.faces_np)
        lam, rho, w = skin_cloth_terms(s, sk, sigma_skin, sigma_cloth, skin, cloth)
        lam = lam / T
        c += float((lam * rho).sum())
        if need_weights:
            extra.append((s, face, bary, n, lam * w))
    return c + shape_prior * float((z ** 2).sum()), extra


def fit_sequence_shape(body: SkinnedBody, z: torch.Tensor, Rs, ts, points, labels, sigma_skin: float = 0.01,
                       sigma_cloth: float = 0.0015, skin: float = 1.0, cloth: float = 1.0, shape_prior: float = 1e-7,
                       iterations: int = 15, lam: float = 1e-3, starts: int = 32, keep: int = 3, seed: int = 0,
                       h: float = 1e-4) -> torch.Tensor:
    r"""Shape ``z`` fitted to all frames at once in their posed spaces, the poses fixed:

    .. math::
        \frac{1}{T} \sum_f \Big[ \frac{\lambda_s}{|S_f|} \sum_{x \in S_f} \rho_{\sigma_s}(d(x, B_f(z)))
        + \frac{\lambda_c}{|C_f|} \sum_{x \in C_f} c_{\sigma_c}(s(x, B_f(z))) \Big] + \lambda_z |z|^2

    with ``B_f(z)`` the body of shape ``z`` in frame ``f``'s pose (its joints move with ``z``).
    The same skin and cloth terms as the fusion-scan fit
    (:func:`~shellfit.fitting.clothing_fusion.fit_canonical_shape`), evaluated where the data
    were measured: the scan points are not unposed, so the fit does not depend on the shape used
    to unpose them (the fusion couples the frames through the shared ``z``). Levenberg–Marquardt
    with correspondences re-found each iteration; the Jacobian of the posed vertices by central
    differences (step ``h``); multi-start as :func:`~shellfit.fitting.clothing_fusion.fit_canonical_shape`.

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
        Initial shape.
    Rs : list of (J, 3, 3) float64 tensors
    ts : list of (3,) float64 tensors
    points : list of (N_f, 3) float64 arrays
    labels : list of (N_f,) int arrays
        0 skin, 1 cloth.
    sigma_skin, sigma_cloth, skin, cloth, shape_prior : float
    iterations : int
    lam : float
    starts, keep, seed : int
        ``starts`` seeded random shapes are scored on a subsample; LM runs from the best ``keep``
        (with ``z``).
    h : float

    Returns
    -------
    (P,) float64 tensor
    """
    _validate_frames(Rs, ts, points)
    pts = [np.ascontiguousarray(p, dtype=np.float64) for p in points]
    masks = [np.asarray(lab).reshape(-1) == 0 for lab in labels]
    if any(len(m) != len(p) for m, p in zip(masks, pts)):
        raise ValueError("labels: expected one label per point in every frame")
    args = (sigma_skin, sigma_cloth, skin, cloth, shape_prior)
    if starts > 0:
        rng = np.random.default_rng(seed)
        cand = [z]
        for _ in range(starts):
            u = rng.uniform(0.1, 0.9, z.numel()) if body.anny else rng.standard_normal(z.numel())
            cand.append(torch.from_numpy(np.log(u / (1 - u)) if body.anny else u))
        subs = [rng.choice(len(p), min(len(p), 400), replace=False) for p in pts]
        sp_, sm_ = [p[i] for p, i in zip(pts, subs)], [m[i] for m, i in zip(masks, subs)]
        costs = [_sequence_cost(body, c, Rs, ts, sp_, sm_, *args)[0] for c in cand]
        order = list(np.argsort(costs)[:keep])
        if 0 not in order:
            order.append(0)
        outs = [_lm_sequence_shape(body, cand[i], Rs, ts, pts, masks, args, iterations, lam, h) for i in order]
        full = [_sequence_cost(body, c, Rs, ts, pts, masks, *args)[0] for c in outs]
        return outs[int(np.argmin(full))]
    return _lm_sequence_shape(body, z, Rs, ts, pts, masks, args, iterations, lam, h)


def _lm_sequence_shape(body, z, Rs, ts, pts, masks, args, iterations, lam, h):
    from shellfit.fitting.clothing_fusion import distance_jacobian, lm_shape_step
    shape_prior = args[-1]
    cost, extra = _sequence_cost(body, z, Rs, ts, pts, masks, *args, need_weights=True)
    P = z.numel()
    for _ in range(iterations):
        H = shape_prior * np.eye(P)
        g = shape_prior * z.numpy().copy()
        cols = []
        for k in range(P):
            e = torch.zeros_like(z)
            e[k] = h
            vp, vm = _posed_bodies(body, z + e, Rs, ts), _posed_bodies(body, z - e, Rs, ts)
            cols.append([(a - b) / (2 * h) for a, b in zip(vp, vm)])
        for f, (s, face, bary, n, w) in enumerate(extra):
            Jv = np.stack([cols[k][f] for k in range(P)], -1)                   # (V, 3, P)
            Js = distance_jacobian(bary, face, n, Jv, body.faces_np)            # (N, P)
            H += Js.T @ (w[:, None] * Js)
            g += Js.T @ (w * s)
        z, cost, e1, lam, step = lm_shape_step(
            H, g, z, cost, lam, lambda z_: _sequence_cost(body, z_, Rs, ts, pts, masks, *args, need_weights=True))
        if e1 is None or np.abs(step).max() < 1e-6:
            break
        extra = e1
    return z

r"""Held-out evaluation of a motion-capture fit (MoSh's protocol, Loper et al. 2014, Sec. 6).

Two kinds of data the poses were not fitted to:

* **held-out markers**: stage I estimates the body shape and the placement of *every* marker from the
  shape frames, held-out ones included; stage II fits the poses without the held-out markers, whose
  predicted latent positions are then compared with their observations;
* **held-out frames**: every ``N``-th frame is not fitted; its pose is interpolated from the fitted
  neighbours (geodesic interpolation of every joint rotation, i.e. slerp, and linear translation;
  :func:`consistent_interpolation` keeps a neighbour's pose instead where the two neighbours split a
  redundant chain differently) and its markers are scored.

:func:`spread_markers` chooses markers spread over the body by a seeded farthest-point rule;
:func:`marker_folds` splits a layout into folds of such markers (rotating K-fold over markers).
"""
from __future__ import annotations

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["spread_markers", "marker_folds", "holdout_frame_mask", "interpolate_poses", "consistent_interpolation"]


def _validate_points(points) -> np.ndarray:
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0 or not np.isfinite(x).all():
        raise ValueError(f"points: expected a finite (M, 3) array with M >= 1, got shape {x.shape}")
    return x


def spread_markers(points, count: int, seed: int = 0) -> np.ndarray:
    """``count`` markers spread over the body: farthest-point order from a seeded random first marker.

    Parameters
    ----------
    points : (M, 3) float array
        Marker positions on the rest body (any units).
    count : int
        ``1 <= count < M`` (at least one marker must stay fitted).
    seed : int
        Seeds the first marker (``numpy.random.default_rng``; the global RNG is not touched).

    Returns
    -------
    (count,) int64 array
        Marker indices, in the order they were picked.

    Examples
    --------
    >>> pts = np.array([[0., 0, 0], [0.01, 0, 0], [1., 0, 0], [0, 1., 0]])
    >>> sorted(spread_markers(pts, 3, seed=0).tolist()) in ([0, 2, 3], [1, 2, 3])
    True
    """
    x = _validate_points(points)
    if not 1 <= int(count) < len(x):
        raise ValueError(f"count: expected 1 <= count < {len(x)} (markers), got {count}")
    order = _farthest_order(x, int(np.random.default_rng(seed).integers(len(x))))
    return order[:int(count)]


def _farthest_order(x: np.ndarray, first: int) -> np.ndarray:
    order = [first]
    d = np.linalg.norm(x - x[first], axis=1)
    d[first] = -np.inf
    for _ in range(len(x) - 1):                              # sequential by nature (greedy)
        k = int(np.argmax(d))                                # coincident points: each once all the same
        order.append(k)
        d = np.minimum(d, np.linalg.norm(x - x[k], axis=1))
        d[order] = -np.inf
    return np.asarray(order, dtype=np.int64)


def marker_folds(points, folds: int, seed: int = 0, groups=None) -> list:
    """Split the markers into ``folds`` disjoint folds, each spread over the body.

    Without ``groups`` the markers are taken in farthest-point order (seeded first marker) in rounds
    of ``folds``; in each round every fold receives one marker, each marker going to the fold (of
    those still open in the round) whose markers are farthest from it (largest minimum distance). So
    a fold never takes a whole cluster (the four head markers land in four folds).

    With ``groups`` (a body segment per marker, e.g. :meth:`MarkerBody.segments`) the markers are
    dealt to the folds in turn, segment after segment (largest first; within a segment in
    farthest-point order): the markers of a segment with at most ``folds`` markers all land in
    different folds, so no fold removes two markers of one limb while another fold keeps them all.

    Either way the fold sizes differ by at most one.

    Parameters
    ----------
    points : (M, 3) float array
    folds : int
        ``2 <= folds <= M``.
    seed : int
    groups : (M,) int array or None

    Returns
    -------
    list of (n_f,) int64 arrays
        Sorted marker indices per fold; together they are ``0 .. M-1`` once each.

    Examples
    --------
    >>> f = marker_folds(np.random.default_rng(0).random((10, 3)), 3)
    >>> sorted(np.concatenate(f).tolist()) == list(range(10)), sorted(len(a) for a in f)
    (True, [3, 3, 4])
    """
    x = _validate_points(points)
    F = int(folds)
    if not 2 <= F <= len(x):
        raise ValueError(f"folds: expected 2 <= folds <= {len(x)} (markers), got {folds}")
    rng = np.random.default_rng(seed)
    order = _farthest_order(x, int(rng.integers(len(x))))
    out = [[] for _ in range(F)]
    if groups is not None:
        g = np.asarray(groups).reshape(-1)
        if g.shape[0] != len(x):
            raise ValueError(f"groups: expected {len(x)} entries (one per marker), got {g.shape[0]}")
        ids, counts = np.unique(g, return_counts=True)
        k = int(rng.integers(F))                             # seeded first fold
        for gid in ids[np.argsort(-counts, kind="stable")]:  # largest segment first
            for m in order[g[order] == gid]:                 # farthest-point order within the segment
                out[k % F].append(int(m))
                k += 1
        return [np.sort(np.asarray(f, dtype=np.int64)) for f in out]
    for r in range(0, len(order), F):                        # one marker per fold and round
        open_ = list(range(F))
        for m in order[r:r + F]:
            gap = [np.linalg.norm(x[out[f]] - x[m], axis=1).min() if out[f] else np.inf for f in open_]
            f = open_[int(np.argmax(gap))]
            out[f].append(int(m))
            open_.remove(f)
    return [np.sort(np.asarray(f, dtype=np.int64)) for f in out]


def holdout_frame_mask(num_frames: int, every: int) -> np.ndarray:
    """Frames left out: positions ``every - 1, 2 every - 1, ...`` (the first frame is always fitted).

    Parameters
    ----------
    num_frames : int
    every : int
        ``>= 2`` (``every = 4``: one frame in four is held out); 0 holds out nothing.

    Returns
    -------
    (num_frames,) bool array
        True where the frame is held out.

    Examples
    --------
    >>> holdout_frame_mask(9, 4).nonzero()[0].tolist()
    [3, 7]
    """
    if int(num_frames) < 0:
        raise ValueError(f"num_frames: expected >= 0, got {num_frames}")
    if int(every) == 0:
        return np.zeros(int(num_frames), dtype=bool)
    if int(every) < 2:
        raise ValueError(f"every: expected 0 or >= 2, got {every}")
    k = np.arange(int(num_frames))
    return (k % int(every)) == int(every) - 1


def interpolate_poses(times, pose: torch.Tensor, transl: torch.Tensor, query) -> tuple:
    r"""Poses at ``query`` times from poses known at ``times``.

    Every joint rotation is interpolated along the geodesic of SO(3) (slerp),

    .. math:: R(t) = R_a \exp\big(u \log(R_a^\top R_b)\big), \qquad u = \frac{t - t_a}{t_b - t_a},

    between the neighbouring known times ``t_a <= t <= t_b``, the translation linearly; outside the
    known range the nearest known pose is kept.

    Parameters
    ----------
    times : (T,) increasing float/int array
    pose : (T, J, 3) float tensor
        Axis-angle rotations.
    transl : (T, 3) float tensor
    query : (Q,) float/int array

    Returns
    -------
    (pose (Q, J, 3), transl (Q, 3))

    Examples
    --------
    >>> p = torch.tensor([[[0., 0, 0]], [[0., 0, 1.0]]], dtype=torch.float64)
    >>> q, t = interpolate_poses([0, 2], p, torch.zeros(2, 3, dtype=torch.float64), [1])
    >>> round(float(q[0, 0, 2]), 6)
    0.5
    """
    ts = np.asarray(times, dtype=np.float64)
    qs = np.asarray(query, dtype=np.float64)
    if ts.ndim != 1 or len(ts) == 0 or (np.diff(ts) <= 0).any():
        raise ValueError(f"times: expected a non-empty increasing 1-D array, got {ts.tolist()[:8]}")
    if pose.dim() != 3 or pose.shape[0] != len(ts) or pose.shape[-1] != 3:
        raise ValueError(f"pose: expected shape ({len(ts)}, J, 3), got {tuple(pose.shape)}")
    if transl.shape != (len(ts), 3):
        raise ValueError(f"transl: expected shape ({len(ts)}, 3), got {tuple(transl.shape)}")
    if qs.ndim != 1:
        raise ValueError(f"query: expected a 1-D array, got shape {qs.shape}")
    ia, ib, u = _neighbours(ts, qs, pose.dtype)
    Ra, Rb = axis_angle_to_matrix(pose[ia]), axis_angle_to_matrix(pose[ib])                 # (Q, J, 3, 3)
    rel = matrix_to_axis_angle(Ra.transpose(-1, -2) @ Rb)                                   # (Q, J, 3)
    R = Ra @ axis_angle_to_matrix(u[:, None, None] * rel)
    tr = (1 - u)[:, None] * transl[ia] + u[:, None] * transl[ib]
    return matrix_to_axis_angle(R), tr


def _neighbours(ts: np.ndarray, qs: np.ndarray, dtype):
    """Known neighbours ``a <= q <= b`` of every query (indices into ``ts``) and ``u = (q - t_a) / (t_b - t_a)``."""
    b = np.clip(np.searchsorted(ts, qs, side="left"), 1, max(len(ts) - 1, 1))
    a = b - 1 if len(ts) > 1 else b * 0
    b = np.minimum(b, len(ts) - 1)
    span = np.where(ts[b] > ts[a], ts[b] - ts[a], 1.0)
    u = torch.as_tensor(np.clip((qs - ts[a]) / span, 0.0, 1.0), dtype=dtype)                # (Q,)
    return torch.as_tensor(a), torch.as_tensor(b), u


def consistent_interpolation(times, pose: torch.Tensor, transl: torch.Tensor, query, predict) -> tuple:
    r"""Poses at ``query`` times that agree with the interpolated *predicted* markers of the neighbours.

    Slerp (:func:`interpolate_poses`) is right between two poses of one motion, but two fitted
    neighbours can fit their markers with different splits of a redundant chain (where two tracking
    chains meet); every joint interpolated between them then contorts the body. So three candidates
    are scored against the linear interpolation ``(1 - u) m_a + u m_b`` of the markers *predicted*
    at the fitted neighbours (model output only, no observation of the query frame): the slerp, and
    each neighbour's pose with the interpolated translation. The candidate whose predicted markers
    lie closest (mean squared distance) wins; between consistent neighbours that is the slerp.

    Parameters
    ----------
    times, pose, transl, query
        As :func:`interpolate_poses`.
    predict : callable(pose (Q, J, 3), transl (Q, 3)) -> (Q, M, 3)
        Predicted markers of poses.

    Returns
    -------
    (pose (Q, J, 3), transl (Q, 3), choice (Q,) int64 array)
        ``choice``: 0 slerp, 1 the earlier neighbour's pose, 2 the later one's.
    """
    ts = np.asarray(times, dtype=np.float64)
    qs = np.asarray(query, dtype=np.float64)
    slerp, tr = interpolate_poses(ts, pose, transl, qs)
    ia, ib, u = _neighbours(ts, qs, pose.dtype)
    cands = [slerp, pose[ia], pose[ib]]
    target = (1 - u)[:, None, None] * predict(pose[ia], transl[ia]) + u[:, None, None] * predict(pose[ib], transl[ib])
    err = torch.stack([((predict(c, tr) - target) ** 2).sum(-1).mean(-1) for c in cands])   # (3, Q)
    choice = err.argmin(0)
    out = torch.stack(cands)[choice, torch.arange(len(qs))]
    return out, tr, choice.numpy()

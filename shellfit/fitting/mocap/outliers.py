r"""Which marker observations the robust marker term rejected, and why (per-frame outlier report).

An observation is *rejected* when its final distance to the fitted latent marker exceeds the
Geman–McClure scale ``sigma`` (there its IRLS weight ``sigma^4 / (r^2 + sigma^2)^2`` has fallen below
1/4 and keeps falling as ``r^-4``). Rejected observations are grouped into runs (consecutive frames
of one marker) and classified:

* **swap**: in every frame of the run the observation lies within ``sigma`` of *another* marker's
  prediction (two labels exchanged);
* **spike**: a run of at most ``spike_frames`` frames (a single-frame jump);
* **ghost**: a longer run (the label follows a wrong point: a ghost or a drifted marker).
"""
from __future__ import annotations

import numpy as np

__all__ = ["outlier_report"]


def outlier_report(residuals, predicted, observed, sigma: float, frames=None, spike_frames: int = 2,
                   max_listed: int = 50) -> dict:
    """Counts and a per-frame list of the observations the robust marker term rejected.

    Parameters
    ----------
    residuals : (T, M) float array
        Distances (metres) between fitted and observed markers, NaN where missing or not fitted.
    predicted, observed : (T, M, 3) float arrays
        Fitted latent markers and observations (NaN where missing).
    sigma : float
        Robust scale (metres), > 0.
    frames : (T,) int array or None
        Frame numbers for the per-frame list (default ``0 .. T-1``).
    spike_frames : int
        Longest run counted as a spike.
    max_listed : int
        Frames listed in ``per_frame`` (those with the most rejections).

    Returns
    -------
    dict
        ``threshold_mm``, ``rejected`` (observations), ``rejected_fraction``, ``frames_with_outliers``,
        ``swaps``/``spikes``/``ghosts`` (runs of one marker; an exchanged pair gives two swap runs), and ``per_frame``: ``[{"frame", "rejected", "markers"}]``
        (marker columns) for up to ``max_listed`` frames, the worst first, in frame order.

    Examples
    --------
    >>> r = np.zeros((5, 2)); r[2, 0] = 1.0
    >>> pred = np.zeros((5, 2, 3)); obs = pred.copy(); obs[2, 0] = 1.0
    >>> rep = outlier_report(r, pred, obs, 0.1)
    >>> rep["rejected"], rep["spikes"], rep["per_frame"][0]["frame"]
    (1, 1, 2)
    """
    res = np.asarray(residuals, dtype=np.float64)
    pred = np.asarray(predicted, dtype=np.float64)
    obs = np.asarray(observed, dtype=np.float64)
    if res.ndim != 2 or pred.shape != res.shape + (3,) or obs.shape != pred.shape:
        raise ValueError(f"residuals/predicted/observed: expected (T, M), (T, M, 3), (T, M, 3), got "
                         f"{res.shape}, {pred.shape}, {obs.shape}")
    if not float(sigma) > 0:
        raise ValueError(f"sigma: expected > 0, got {sigma!r}")
    T, M = res.shape
    frames = np.arange(T) if frames is None else np.asarray(frames)
    bad = np.nan_to_num(res, nan=0.0) > sigma                                   # (T, M)
    # distance of each observation to every other marker's prediction: a swap lands on one of them
    d = np.linalg.norm(obs[:, :, None] - pred[:, None], axis=-1)                 # (T, M, M)
    d[:, np.arange(M), np.arange(M)] = np.inf
    on_other = np.nan_to_num(d, nan=np.inf).min(-1) < sigma                      # (T, M)
    counts = {"swaps": 0, "spikes": 0, "ghosts": 0}
    for m in range(M):                                                           # runs per marker
        col = np.concatenate([[False], bad[:, m], [False]])
        starts = np.flatnonzero(~col[:-1] & col[1:])
        ends = np.flatnonzero(col[:-1] & ~col[1:])
        for a, b in zip(starts, ends):
            if on_other[a:b, m].all():
                counts["swaps"] += 1
            elif b - a <= spike_frames:
                counts["spikes"] += 1
            else:
                counts["ghosts"] += 1
    per = bad.sum(1)                                                             # (T,)
    worst = np.sort(np.argsort(-per, kind="stable")[:max_listed][per[np.argsort(-per, kind="stable")[:max_listed]] > 0])
    seen = (~np.isnan(res)).sum()
    return {"threshold_mm": float(sigma) * 1000.0, "rejected": int(bad.sum()),
            "rejected_fraction": float(bad.sum() / seen) if seen else 0.0,
            "frames_with_outliers": int((per > 0).sum()), **counts,
            "per_frame": [{"frame": int(frames[t]), "rejected": int(per[t]),
                           "markers": np.flatnonzero(bad[t]).tolist()} for t in worst]}

"""Ground-truth-free sanity checks of a fit against its scans.

:func:`height_check` compares the fitted body's rest height with the scans' vertical extent: a
person's scans span about their height in an upright frame (less when every frame is bent, a little
more with shoes or hair), so a fitted rest height far from the largest extent over the frames flags
a body stuck at the wrong size (a tall subject fitted at the template's height, a body collapsed to
a child's) without any ground truth. Units are the data's own (metres in the pipeline).
"""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

from ._validate import as_points, up_axis

__all__ = ["HeightCheck", "height_check", "scan_extent"]

log = logging.getLogger(__name__)


def scan_extent(points, up: int, quantile: float = 0.002) -> float:
    """Extent of ``points (N, 3)`` along the axis ``up`` between the ``quantile`` and ``1 - quantile``
    quantiles of that coordinate (robust to a few stray points; ``quantile = 0``: max - min)."""
    x = as_points(points, "points", min_points=2)
    up = up_axis(up)
    if not (np.isfinite(quantile) and 0 <= quantile < 0.5):
        raise ValueError(f"quantile: expected in [0, 0.5), got {quantile!r}")
    lo, hi = np.quantile(x[:, up], [quantile, 1 - quantile])
    return float(hi - lo)


@dataclass(frozen=True)
class HeightCheck:
    """Result of :func:`height_check`: ``rest_height`` of the fit, ``scan_extent`` (largest over the
    frames), ``ratio = rest_height / scan_extent``, the accepted ``bounds`` and ``ok``."""

    rest_height: float
    scan_extent: float
    ratio: float
    bounds: tuple
    ok: bool

    def as_dict(self) -> dict:
        return {**asdict(self), "bounds": list(self.bounds)}


def height_check(rest_vertices, scans, up: int, bounds=(0.93, 1.15), quantile: float = 0.002) -> HeightCheck:
    """Compare the rest height of a fitted body with the vertical extent of its scans.

    Parameters
    ----------
    rest_vertices : (V, 3) float array
        Fitted body in the rest pose.
    scans : sequence of (N_f, 3) float arrays
        Scan points of every frame (the same units).
    up : int
        Up axis (0, 1, 2).
    bounds : (float, float)
        Accepted range ``lo <= ratio <= hi`` of ``rest height / max_f extent_f`` (default 0.93 to 1.15:
        an upright frame spans about the height; bent frames less, so the height may exceed the extent).
    quantile : float
        Of :func:`scan_extent`.

    Returns
    -------
    HeightCheck
        A ratio outside ``bounds`` is also logged as a warning.
    """
    rv = as_points(rest_vertices, "rest_vertices", min_points=2)
    up = up_axis(up)
    if len(scans) == 0:
        raise ValueError("scans: expected at least one frame, got none")
    lo, hi = (float(b) for b in bounds)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"bounds: expected 0 < lo <= hi, got {bounds!r}")
    ext = max(scan_extent(p, up, quantile) for p in scans)
    if not ext > 0:
        raise ValueError("scans: expected a positive vertical extent, got 0")
    h = float(np.ptp(rv[:, up]))
    ratio = h / ext
    ok = bool(lo <= ratio <= hi)
    if not ok:
        log.warning("height check: the fitted rest height %.3f is %.2f x the scans' vertical extent %.3f "
                    "(accepted %.2f to %.2f): the body may be stuck at the wrong size", h, ratio, ext, lo, hi)
    return HeightCheck(h, ext, ratio, (lo, hi), ok)

"""HTML report of a shape-under-clothing estimate (through the optional ``viewer`` package, imported lazily)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["render_clothing_report"]

SKIN_COLOR = (0.95, 0.55, 0.2)
CLOTH_COLOR = (0.15, 0.4, 0.9)


def render_clothing_report(out, points, skin, posed, faces, rest, summary: dict, up: str = "y", truth=None,
                           indices=None, num_frames: int = 4, max_points: int = 1500, size: int = 300,
                           seed: int = 0):
    """Pictures and ``report.html`` of an estimate: per shown frame the scan points coloured by their
    estimated label (skin orange, cloth blue) over the estimated naked body, and the body alone; the
    zero-pose shape; with ``truth`` (:func:`~shellfit.fitting.clothing.io.read_truth`) the estimated
    shape coloured by its distance to the true zero-pose body (mm).

    Parameters
    ----------
    out : str or Path
        Report folder (``report.html`` and its PNGs).
    points : list of (N_f, 3) arrays
        Scan points per frame.
    skin : list of (N_f,) arrays
        Skin probability per scan point.
    posed : (T, V, 3) array
    faces : (F, 3) int array
    rest : (V, 3) array
        Estimated naked body in zero pose.
    summary : dict
        Numbers for the summary table (non-numeric entries are skipped).
    up : {"y", "z"}
    truth : dict or None
    indices : list of int or None
        Frame numbers for the captions.
    num_frames, max_points, size, seed : int
        Frames shown, scan points drawn per frame (a seeded subsample), pixels per cell.

    Returns
    -------
    Path
        The HTML file.
    """
    from shellfit.report import require_viewer
    viewer = require_viewer("shape-under-clothing reports")
    T = len(points)
    if T == 0 or len(skin) != T or len(posed) != T:
        raise ValueError(f"points/skin/posed: expected the same non-zero number of frames, got {T}, {len(skin)}, "
                         f"{len(posed)}")
    indices = list(range(T)) if indices is None else list(indices)
    rng = np.random.default_rng(seed)
    shown = np.unique(np.linspace(0, T - 1, min(int(num_frames), T)).round().astype(int))
    faces = np.asarray(faces)
    imgs, labels = [], []
    for i in shown:
        p, s = np.asarray(points[i]), np.asarray(skin[i])
        keep = rng.choice(len(p), min(max_points, len(p)), replace=False)
        colors = np.where((s[keep] >= 0.5)[:, None], SKIN_COLOR, CLOTH_COLOR)
        imgs.append(viewer.render_mesh(posed[i], faces, points=p[keep], point_colors=colors, up=up, size=size,
                                       point_radius=0.006, colors=(0.8, 0.8, 0.8)))
        labels.append(f"{indices[i]}: labels, {np.mean(s < 0.5):.0%} cloth")
        imgs.append(viewer.render_mesh(posed[i], faces, up=up, size=size, colors=(0.8, 0.8, 0.8)))
        labels.append(f"{indices[i]}: body")
    rep = viewer.Report("body shape under clothing")
    rep.add_table({k: v for k, v in summary.items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
                  "summary (mm, s)")
    rep.add_image(viewer.tile_images(imgs, 2, labels=labels),
                  "scan points by estimated label (skin orange, cloth blue) over the estimated body", name="frames")
    cells, cell_labels = [viewer.render_mesh(rest, faces, up=up, size=size, colors=(0.8, 0.8, 0.8))], ["shape"]
    if truth is not None:
        from shellfit.fitting.scans.metrics import point_surface_distance
        d = 1000 * np.abs(point_surface_distance(np.asarray(rest), truth["rest_vertices"], truth["body_faces"]))
        cells.append(viewer.render_mesh(rest, faces, scalars=d, up=up, size=size, colorbar_label="mm"))
        cell_labels.append("distance to the true shape (mm)")
    rep.add_image(viewer.tile_images(cells, len(cells), labels=cell_labels), "estimated naked body, zero pose",
                  name="shape")
    return rep.write(Path(out))

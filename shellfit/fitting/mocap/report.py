"""HTML report of a motion-capture fit (through the optional ``viewer`` package, imported lazily)."""
from __future__ import annotations

import warnings

import numpy as np
import torch

__all__ = ["render_mocap_report"]


def render_mocap_report(fit: MocapFit, model, out, num_frames: int = 4, title: str = "mocap fit",
                        size: int = 280, views=("front", "left"), renderer=None):
    """HTML report of a fit through the optional ``viewer`` package (offscreen pyrender).

    A few frames (spread evenly) from each of ``views``: the fitted body, the model markers (red),
    the observed markers (blue) and the residual lines between them; the summary, per-frame RMS
    over time and per-marker RMS. Written atomically to ``out/report.html`` with its PNGs.

    Parameters
    ----------
    fit : MocapFit
        With ``predicted`` and ``observed`` (as returned by :meth:`MocapFitter.fit`).
    model : BodyModel
    out : str or Path
        Report folder.
    num_frames : int
    title : str
    size : int
        Pixels of each rendered cell.
    views : sequence of str
        Camera directions (:func:`viewer.camera.view_direction`).
    renderer : viewer.OffscreenRenderer or None

    Returns
    -------
    Path
        The HTML file.
    """
    from shellfit.report import require_viewer
    viewer = require_viewer("mocap reports")
    if fit.predicted is None or fit.observed is None:
        raise ValueError("fit: has no predicted/observed markers (a MocapFit from MocapFitter.fit has)")
    if int(num_frames) < 1:
        raise ValueError(f"num_frames: expected >= 1, got {num_frames}")
    T = len(fit.frames)
    idx = np.unique(np.linspace(0, T - 1, min(int(num_frames), T)).round().astype(int))
    up = str(model.meta.get("up_axis", "y")).lower() if hasattr(model, "meta") else "y"
    faces = model.faces.numpy()
    imgs, labels = [], []
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)                  # held-out frames / markers: all NaN
        per = np.sqrt(np.nanmean(fit.residuals ** 2, axis=1)) * 1000.0
    for view in views:
        for i in idx:
            with torch.no_grad():
                v = model(fit.betas, fit.pose[i:i + 1], fit.transl[i:i + 1]).vertices[0].numpy()
            imgs.append(viewer.render_mesh(v, faces, points=fit.predicted[i], observed=fit.observed[i], up=up,
                                           view=view, size=size, point_colors=(0.85, 0.15, 0.1),
                                           renderer=renderer))
            labels.append(f"{int(fit.frames[i])} {view} {per[i]:.1f} mm")
    rep = viewer.Report(title)
    s = fit.summary()
    rep.add_table({k: v for k, v in s.items() if isinstance(v, (int, float))}, "summary (mm, s, frames/s)")
    rep.add_image(viewer.tile_images(imgs, len(idx), labels=labels),
                  "fitted body, model markers (red), observed markers (blue), residual lines", name="frames")
    rep.add_plot(viewer.plot_curves({"frame RMS": (fit.frames.astype(float), per)}, "frame", "marker RMS (mm)"),
                 "per-frame marker RMS", name="frame_rms")
    rows = [{"marker": n, "rms_mm": float(np.sqrt(np.nanmean(fit.residuals[:, m] ** 2)) * 1000.0),
             "max_mm": float(np.nanmax(fit.residuals[:, m])) * 1000.0 if np.isfinite(fit.residuals[:, m]).any()
             else float("nan"), "visible": float(np.isfinite(fit.residuals[:, m]).mean())}
            for m, n in enumerate(fit.markers.names)]
    rep.add_table(sorted(rows, key=lambda r: -np.nan_to_num(r["rms_mm"])), "per-marker residuals (worst first)")
    if s.get("holdout_per_marker_mm"):
        rep.add_table([{"marker": n, "rms_mm": v} for n, v in s["holdout_per_marker_mm"].items()],
                      "held-out markers (placed by stage I, not fitted by stage II)")
    if "outliers" in s:
        rep.add_table(s["outliers"], f"observations rejected by the robust term (beyond "
                                     f"{s['outliers']['threshold_mm']:.0f} mm): swap, spike and ghost runs")
        if s["outlier_frames"]:
            rep.add_table([{"frame": r["frame"], "rejected": r["rejected"], "markers": " ".join(r["markers"])}
                           for r in s["outlier_frames"]], "frames with the most rejected observations")
    return rep.write(out)

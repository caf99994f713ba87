"""The result of a motion-capture fit: poses, placement, residuals, held-out errors; AMASS-layout I/O."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from shellfit.body.markers import MarkerSet
from shellfit.fitting.engine import SOLVER_NAME
from shellfit.fitting.mocap.outliers import outlier_report

__all__ = ["MocapFit"]


@dataclass
class MocapFit:
    """Result of :meth:`MocapFitter.fit`.

    Attributes
    ----------
    betas : (1, K) float64 tensor
    shape : (P,) float64 tensor
        The optimised shape parameters (Anny phenotype logits, or betas).
    pose : (T, J, 3) float64 tensor
        Axis-angle, all joints, root first.
    transl : (T, 3) float64 tensor
    markers : MarkerSet
        Fitted placement (faces/bary of the layout, fitted normal offsets; the slide is in
        ``slide``).
    slide : (M, 2) float64 tensor
    residuals : (T, M) float64 array
        Marker distances (metres), NaN where missing.
    frames : (T,) int array
        Frame indices fitted.
    timings : dict
        ``stage1_s``, ``stage2_s``, ``fps`` (stage II frames per second), wall clock; ``stage1_cpu_s``,
        ``stage2_cpu_s``, ``fps_cpu`` the same in CPU seconds of the process.
    predicted : (T, M, 3) float64 array or None
        Fitted model markers (metres; slide included).
    observed : (T, M, 3) float64 array or None
        The observed markers matched to ``markers`` (NaN where missing).
    stages : list of (stage, solver)
    holdout : tuple of str
        Held-out markers (stage II did not fit them).
    fitted : (T,) bool array or None
        False at held-out frames (pose interpolated).
    holdout_residuals : (T, M) float64 array or None
        Distances (metres) of the held-out markers (all frames) and of every marker in the held-out
        frames; NaN elsewhere. ``residuals`` holds the fitted markers in the fitted frames only.
    shape_frames : (K,) int array or None
        Rows (into ``frames``) of the stage I frames, where stage I fitted the poses with every marker, held-out
        ones included (the chain anchors; with ``MocapConfig.subject_prior`` their poses make stage II's subject
        prior).
    """

    betas: torch.Tensor
    shape: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    markers: MarkerSet
    slide: torch.Tensor
    residuals: np.ndarray
    frames: np.ndarray
    timings: dict = field(default_factory=dict)
    predicted: np.ndarray | None = None
    observed: np.ndarray | None = None
    stages: list = field(default_factory=list)
    holdout: tuple = ()
    fitted: np.ndarray | None = None
    holdout_residuals: np.ndarray | None = None
    sigma: float = 0.1
    shape_frames: np.ndarray | None = None

    def outliers(self, max_listed: int = 50) -> dict:
        """Observations the robust marker term rejected (:func:`~shellfit.fitting.mocap.outliers.outlier_report`),
        with marker names in the per-frame list."""
        if self.predicted is None or self.observed is None:
            raise ValueError("predicted/observed: the fit holds no marker positions (loaded without them)")
        rep = outlier_report(self.residuals, self.predicted, self.observed, self.sigma, self.frames,
                             max_listed=max_listed)
        for row in rep["per_frame"]:
            row["markers"] = [self.markers.names[i] for i in row["markers"]]
        return rep

    def save(self, path, mocap_framerate: float, gender: str = "neutral", surface_model_type: str = ""):
        """Write the fit as an AMASS-layout ``.npz`` (:func:`shellfit.body.amass.save_amass`: ``poses``,
        ``trans``, ``betas``, ``mocap_framerate``, ``gender``, ``surface_model_type``) plus the marker
        placement, residuals and held-out data as extra arrays; :meth:`load` reads it back.

        Returns
        -------
        Path
        """
        from shellfit.body.amass import save_amass

        extras = {"shape": self.shape, "marker_names": np.asarray(self.markers.names), "marker_faces": self.markers.faces,
                  "marker_bary": self.markers.bary, "marker_offsets": self.markers.offsets, "slide": self.slide,
                  "residuals": self.residuals, "frames": self.frames, "holdout": np.asarray(self.holdout, dtype=str),
                  "sigma": np.asarray(self.sigma),
                  "stages": np.asarray([f"{a}|{b}" for a, b in self.stages], dtype=str)}
        for k in ("fitted", "holdout_residuals", "predicted", "observed", "shape_frames"):
            if getattr(self, k) is not None:
                extras[k] = getattr(self, k)
        return save_amass(path, self.pose, self.transl, self.betas, mocap_framerate, gender, surface_model_type, extras)

    @classmethod
    def load(cls, path) -> "MocapFit":
        """Read a fit written by :meth:`save` (an AMASS file without the extras loads with empty placement)."""
        from shellfit.body.amass import load_amass

        m = load_amass(path)
        x = m.extras
        d = torch.float64
        T = m.num_frames
        pose = torch.as_tensor(m.poses, dtype=d).reshape(T, -1, 3)
        names = tuple(str(n) for n in x.get("marker_names", np.zeros(0, dtype=str)))
        M = len(names)
        markers = MarkerSet(names, torch.as_tensor(x.get("marker_faces", np.zeros((M, 3), np.int64))).long(),
                            torch.as_tensor(x.get("marker_bary", np.zeros((M, 3))), dtype=d),
                            torch.as_tensor(x.get("marker_offsets", np.zeros(M)), dtype=d))
        opt = {k: np.asarray(x[k]) for k in ("fitted", "holdout_residuals", "predicted", "observed", "shape_frames")
               if k in x}
        if "fitted" in opt:
            opt["fitted"] = opt["fitted"].astype(bool)
        return cls(betas=torch.as_tensor(m.betas, dtype=d)[None], shape=torch.as_tensor(x.get("shape", m.betas), dtype=d),
                   pose=pose, transl=torch.as_tensor(m.trans, dtype=d), markers=markers,
                   slide=torch.as_tensor(x.get("slide", np.zeros((M, 2))), dtype=d),
                   residuals=np.asarray(x.get("residuals", np.full((T, M), np.nan))),
                   frames=np.asarray(x.get("frames", np.arange(T))),
                   stages=[tuple(str(s).split("|", 1)) for s in x.get("stages", [])],
                   holdout=tuple(str(n) for n in x.get("holdout", [])), sigma=float(x.get("sigma", 0.1)), **opt)

    def summary(self) -> dict:
        """``rms_mm, mean_mm, max_mm`` (the fit residual: fitted markers in fitted frames), ``frames``,
        per-frame RMS; with held-out markers ``holdout_rms_mm, holdout_mean_mm, holdout_max_mm`` and
        ``holdout_per_marker_mm`` (RMS per marker) over the fitted frames; with held-out frames
        ``holdout_frames_rms_mm, holdout_frames_mean_mm`` over their fitted markers."""
        with np.errstate(invalid="ignore"):
            rows = self.residuals if self.fitted is None else self.residuals[self.fitted]
            per = np.sqrt(np.nanmean(rows ** 2, axis=1)) * 1000.0 if rows.size else np.zeros(0)
        out = {**_stats(self.residuals, ""), "median_frame_rms_mm": float(np.nanmedian(per)) if per.size else float("nan"),
               "frames": int(len(self.frames)), **self.timings,
               "solver": SOLVER_NAME, "stages": [list(s) for s in self.stages]}
        if self.predicted is not None and self.observed is not None:
            rep = self.outliers(max_listed=20)
            out["outliers"] = {k: v for k, v in rep.items() if k != "per_frame"}
            out["outlier_frames"] = rep["per_frame"]
        if self.holdout_residuals is None:
            return out
        fitted = np.ones(len(self.frames), dtype=bool) if self.fitted is None else self.fitted
        cols = [self.markers.names.index(n) for n in self.holdout]
        if cols:
            h = self.holdout_residuals[fitted][:, cols]
            with np.errstate(invalid="ignore"):
                per_m = np.sqrt(np.nanmean(h ** 2, axis=0)) * 1000.0
            out.update(_stats(h, "holdout_"), holdout_markers=list(self.holdout),
                       holdout_per_marker_mm={n: float(v) for n, v in zip(self.holdout, per_m) if np.isfinite(v)})
        if not fitted.all():
            keep = np.setdiff1d(np.arange(len(self.markers)), cols)
            out.update(_stats(self.holdout_residuals[~fitted][:, keep], "holdout_frames_"),
                       holdout_frames=int((~fitted).sum()), fitted_frames=int(fitted.sum()))
        return out


def _stats(res: np.ndarray, prefix: str) -> dict:
    """``{prefix}rms_mm, {prefix}mean_mm, {prefix}max_mm`` of the finite distances (metres) in ``res``."""
    r = res[~np.isnan(res)] * 1000.0
    if not r.size:
        return {f"{prefix}rms_mm": float("nan"), f"{prefix}mean_mm": float("nan"), f"{prefix}max_mm": float("nan")}
    return {f"{prefix}rms_mm": float(np.sqrt(np.mean(r ** 2))), f"{prefix}mean_mm": float(r.mean()),
            f"{prefix}max_mm": float(r.max())}

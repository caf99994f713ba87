"""Scan folders in and out of shape under clothing: reading a folder of clothed scans, running the
pipeline on it, writing ``params.npz``, ``meshes/body_XXX.ply``, ``labels_XXX.npy`` and ``summary.json``."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch

from shellfit.fitting.clothing.config import ClothingConfig
from shellfit.fitting.losses import point_to_surface

__all__ = ["point_to_surface_rms", "load_scan_folder", "estimate_shape_from_folder", "estimate_shape_from_scans",
           "read_frame_labels", "read_truth"]


def point_to_surface_rms(points, verts, faces) -> float:
    """RMS distance (same units) of points to a triangle mesh."""
    d2 = point_to_surface(torch.as_tensor(points, dtype=torch.float64), torch.as_tensor(verts, dtype=torch.float64),
                          torch.as_tensor(faces))
    return float(d2.mean().sqrt())


def load_scan_folder(folder, frames=None):
    """Read a folder written by :func:`data_tools.synthetic.save_clothed_scans`.

    Returns
    -------
    points : list of (N, 3) arrays
    labels : list of (N,) arrays
    bodies : list of (V, 3) arrays or None
        Ground-truth naked bodies (``body_XXX.ply``) when present.
    body_faces : (F, 3) array or None

    Every selected scan is checked before it is returned (finite, non-empty points; labels of
    matching length; a readable archive): ValueError naming the file.
    """

    import trimesh
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"scans folder not found: {folder}")
    scans = sorted(folder.glob("scan_*.ply"))
    if not scans:
        raise FileNotFoundError(f"{folder}: no scan_*.ply files")
    idx = list(range(len(scans)))
    if frames is not None:
        idx = idx[frames]
    if not idx:
        raise ValueError(f"--frames selects no frame of {folder} ({len(scans)} scans)")
    gt_path = folder / "ground_truth.npz"
    gt = {}
    if gt_path.is_file():
        try:
            with zipfile.ZipFile(gt_path) as z:
                bad = z.testzip()
            if bad is not None:
                raise zipfile.BadZipFile(f"member {bad} is corrupt")
            with np.load(gt_path) as z:
                gt = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:
            raise ValueError(f"{gt_path}: not a readable .npz archive (truncated or corrupt: {exc})") from None
    points, labels, bodies, faces = [], [], [], None
    for t in idx:
        m = trimesh.load(scans[t], process=False)
        x = np.asarray(m.vertices, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
            raise ValueError(f"{scans[t]}: expected a non-empty (N, 3) point set, got shape {tuple(x.shape)}")
        bad = ~np.isfinite(x).all(1)
        if bad.any():
            raise ValueError(f"{scans[t]}: {int(bad.sum())} points are not finite (NaN or infinity; first index "
                             f"{int(np.flatnonzero(bad)[0])})")
        points.append(x)
        key = f"labels_{t:03d}"
        if key not in gt:
            raise ValueError(f"{gt_path}: missing {key} (skin/cloth labels of {scans[t].name})")
        if len(gt[key]) != len(x):
            raise ValueError(f"{gt_path}: {key} has {len(gt[key])} labels, {scans[t].name} has {len(x)} points")
        labels.append(np.asarray(gt[key]))
        bp = folder / f"body_{t:03d}.ply"
        if bp.is_file():
            b = trimesh.load(bp, process=False)
            bodies.append(np.asarray(b.vertices, dtype=np.float64))
            faces = np.asarray(b.faces)
    return points, labels, (bodies if len(bodies) == len(idx) else None), faces


def _read_npz(path: Path) -> dict:
    """Every array of an ``.npz``; ValueError naming the file when it is not a readable archive."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path}: not a readable .npz archive ({exc})") from None


def read_frame_labels(path, indices, counts) -> list:
    """Per-frame skin/cloth labels (0 skin, 1 cloth) ``labels_XXX`` of the frames ``indices`` from an
    ``.npz`` (a generator's ``ground_truth.npz``); ValueError naming the file and the key."""
    path = Path(path)
    found = _read_npz(path)
    out = []
    for t, n in zip(indices, counts):
        key = f"labels_{t:03d}"
        if key not in found:
            raise ValueError(f"{path}: missing {key}")
        lab = np.asarray(found[key]).reshape(-1)
        if len(lab) != n:
            raise ValueError(f"{path}: {key} has {len(lab)} labels, the scan has {n} points")
        out.append(lab)
    return out


def read_truth(path) -> dict:
    """Ground truth for evaluation (``rest_vertices``, ``body_vertices (T, V, 3)``, ``body_faces``,
    optional ``labels_XXX``) from an ``.npz``; ValueError naming the file."""
    path = Path(path)
    gt = _read_npz(path)
    missing = [k for k in ("rest_vertices", "body_faces") if k not in gt]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)} (expected a clothed_scans ground_truth.npz)")
    return gt


def _evaluate(truth: dict, indices, rest, posed, faces, skin) -> dict:
    """Two-sided rest-shape and posed errors (mm) and segmentation accuracy against ``truth``."""
    from shellfit.fitting.scans.metrics import segmentation_accuracy, surface_error
    Fb = truth["body_faces"]
    out = {"rest_shape_rms_mm": 1000 * surface_error(rest, faces, truth["rest_vertices"], Fb).rms}
    if "body_vertices" in truth:
        per = [1000 * surface_error(posed[i], faces, truth["body_vertices"][t], Fb).rms for i, t in enumerate(indices)]
        out.update(posed_rms_mm=float(np.sqrt(np.mean(np.square(per)))), per_frame_posed_rms_mm=per)
    keys = [f"labels_{t:03d}" for t in indices]
    if all(k in truth for k in keys):
        out["segmentation_accuracy"] = float(np.mean([segmentation_accuracy(p, truth[k]).accuracy
                                                      for p, k in zip(skin, keys)]))
    return out


def estimate_shape_from_scans(scans, out, model=None, indices=None, config: ClothingConfig = ClothingConfig(),
                              labels=None, segment=None, truth=None, report: bool = True) -> dict:
    """Body shape under clothing from raw scans (no labels needed), written to ``out``.

    Parameters
    ----------
    scans : list of :class:`shellfit.fitting.scans.Scan`
        One sequence, in metres (:func:`shellfit.fitting.scans.load_scans`).
    out : str or Path
        Folder for ``shape.ply`` (naked body, zero pose), ``meshes/body_XXX.ply`` (posed),
        ``params.npz`` (``betas``, ``shape``, ``poses (T, J, 3)`` axis-angle, ``transl``),
        ``labels_XXX.npy`` (0 skin, 1 cloth for every scan point, from the final fit) and
        ``summary.json``; files are written atomically.
    model : BodyModel or None
        Default: the bundled body.
    indices : list of int or None
        Frame numbers of the scans (file names and the keys of ``labels`` / ``truth``); default 0..T-1.
    labels : list of (N_f,) int arrays or None
        Known labels (experiments only); None: estimated jointly with the fit by ``segment``.
    segment : callable or None
        The segmentation hook; default :class:`shellfit.fitting.scans.ScanSegmenter` over ``scans``.
    truth : dict or None
        Ground truth (:func:`read_truth`): adds two-sided rest-shape and posed errors and the
        segmentation accuracy to the summary.
    report : bool
        Also write ``report.html`` with its pictures (:func:`~shellfit.fitting.clothing.report.render_clothing_report`;
        skipped with a logged warning when the viewer is not usable).

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    indices = list(range(len(scans))) if indices is None else list(indices)
    summary, points, skin, posed, rest = _fit_and_write(scans, Path(out), model, indices, config, labels, segment)
    faces = model.faces.numpy()
    if truth is not None:
        summary.update(_evaluate(truth, indices, rest, posed, faces, skin))
    _write_summary(Path(out), summary)
    if report:
        _report(out, points, skin, posed, faces, rest, summary, model, truth, indices)
    return summary


def _write_summary(out: Path, summary: dict) -> None:
    import json

    from shellfit.mesh.io import atomic_path
    with atomic_path(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2, allow_nan=False))


def _fit_and_write(scans, out: Path, model, indices, config, labels, segment):
    """Fit, write params, shape, meshes and labels; returns ``(summary, points, skin, posed, rest)``."""
    from shellfit.fitting.clothing.pipeline import ShapeUnderClothing
    from shellfit.fitting.scans import ScanSegmenter, height_check
    from shellfit.mesh.io import atomic_path, save_mesh
    if labels is None and segment is None:
        segment = ScanSegmenter(scans=scans)
    suc = ShapeUnderClothing(model, config)
    points = [s.points for s in scans]
    res = suc.fit(points, labels, segment=None if labels is not None else segment)
    faces = model.faces.numpy()
    with torch.no_grad():
        rest = suc.body.rest(res["shape"])[0].numpy()
    posed = res["vertices"].detach().numpy()
    if labels is not None:
        skin = [(np.asarray(lab).reshape(-1) == 0).astype(np.float64) for lab in labels]
    else:  # every scan point against the final posed body
        skin = [np.asarray(segment(p, posed[i], faces), dtype=np.float64) for i, p in enumerate(points)]
    with atomic_path(out / "params.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, betas=res["betas"].numpy(), shape=res["shape"].numpy(), poses=res["pose"].numpy(),
                     transl=res["transl"].numpy(), frames=np.asarray(indices))
    save_mesh(out / "shape.ply", torch.as_tensor(rest), model.faces)
    for i, t in enumerate(indices):
        save_mesh(out / "meshes" / f"body_{t:03d}.ply", torch.as_tensor(posed[i]), model.faces)
        with atomic_path(out / f"labels_{t:03d}.npy") as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, (skin[i] < 0.5).astype(np.int8))
    T = len(points)
    summary = {"frames": T, "seconds": res["seconds"], "seconds_per_frame": res["seconds"] / T,
               "labels": "given" if labels is not None else "estimated",
               "cloth_fraction": [float(np.mean(s < 0.5)) for s in skin],
               "stages": [list(x) for x in res["stages"]],
               "height_check": height_check(rest, points, suc.up).as_dict()}   # warns when far off the scans
    return summary, points, skin, posed, rest


def _report(out, points, skin, posed, faces, rest, summary, model, truth, indices) -> None:
    import logging

    from shellfit.report import load_viewer
    if load_viewer() is None:
        return
    from shellfit.fitting.clothing.report import render_clothing_report
    up = str(model.meta.get("up_axis", "y")).lower() if hasattr(model, "meta") else "y"
    try:
        render_clothing_report(out, points, skin, posed, faces, rest, summary, up=up, truth=truth, indices=indices)
    except Exception as exc:  # pictures are optional: the estimate is already written
        logging.getLogger(__name__).warning("report skipped: %s", exc)


def estimate_shape_from_folder(scans_dir, out, model=None, frames=None, config: ClothingConfig = ClothingConfig()) -> dict:
    """The labelled experiment mode on a :func:`data_tools.synthetic.save_clothed_scans` folder
    (``scan_XXX.ply`` and ``ground_truth.npz`` with the labels): :func:`estimate_shape_from_scans`
    with the folder's labels, plus the RMS distance of the true bodies ``body_XXX.ply`` (when present)
    to the estimate (``rms_mm``, ``per_frame_rms_mm``, one-sided).

    Returns
    -------
    dict
        The summary.
    """
    from shellfit.fitting.scans import Scan
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    points, labels, bodies, _ = load_scan_folder(scans_dir, frames)
    scans = [Scan(p, np.zeros_like(p), None, None, "m", "none") for p in points]
    out = Path(out)
    summary, _, _, posed, _ = _fit_and_write(scans, out, model, list(range(len(scans))), config, labels, None)
    if bodies is not None:
        per = [point_to_surface_rms(b, v, model.faces) * 1000 for b, v in zip(bodies, posed)]
        summary.update(rms_mm=float(np.sqrt(np.mean(np.square(per)))), per_frame_rms_mm=per)
    _write_summary(out, summary)
    return summary

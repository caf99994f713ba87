"""Scan folders in and out of shape under clothing: reading a folder of clothed scans, running the
pipeline on it, writing ``params.npz``, ``meshes/body_XXX.ply``, ``labels_XXX.npy`` and ``summary.json``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from shellfit.fitting.clothing.config import ClothingConfig
from shellfit.fitting.losses import point_to_surface

__all__ = ["point_to_surface_rms", "load_scan_folder", "estimate_shape_from_folder"]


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
    import zipfile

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


def estimate_shape_from_folder(scans_dir, out, model=None, frames=None, config: ClothingConfig = ClothingConfig()) -> dict:
    """Run :func:`estimate_shape` on a scan folder, write ``params.npz``, ``meshes/body_XXX.ply`` and
    ``summary.json`` to ``out`` (atomic) and evaluate against the ground-truth bodies when present
    (RMS point-to-surface distance of the true body vertices to the estimate, mm, per frame).

    Returns
    -------
    dict
        Summary (``rms_mm`` over all frames, ``per_frame_rms_mm``, ``frames``, ``seconds_per_frame``).
    """
    import json

    from shellfit.fitting.clothing.pipeline import ShapeUnderClothing
    from shellfit.mesh.io import atomic_path, save_mesh
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    points, labels, bodies, _ = load_scan_folder(scans_dir, frames)
    res = ShapeUnderClothing(model, config).fit(points, labels)
    out = Path(out)
    with atomic_path(out / "params.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, betas=res["betas"].numpy(), shape=res["shape"].numpy(), pose=res["pose"].numpy(),
                     transl=res["transl"].numpy())
    for t, v in enumerate(res["vertices"]):
        save_mesh(out / "meshes" / f"body_{t:03d}.ply", v, model.faces)
    summary = {"frames": len(points), "seconds": res["seconds"], "seconds_per_frame": res["seconds"] / len(points)}
    if bodies is not None:
        per = [point_to_surface_rms(b, v, model.faces) * 1000 for b, v in zip(bodies, res["vertices"])]
        summary.update(rms_mm=float(np.sqrt(np.mean(np.square(per)))), per_frame_rms_mm=per)
    with atomic_path(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2))
    return summary

r"""Body shape under clothing from a clothed scan sequence (after Zhang, Pujades, Black, Pons-Moll, CVPR 2017).

A simplified version of the method: one body shape is shared by all frames and every frame has its
own pose and translation; they minimise, over a subset of frames,

.. math::
    E = \sum_f \Big[ \lambda_s \sum_{p \in \mathrm{skin}_f} d(p, B_f)^2
        + \lambda_c \sum_{p \in \mathrm{cloth}_f} \big( [s_p < 0]\, s_p^2 + [s_p \ge 0]\, \rho_\sigma(s_p) \big) \Big]
        + \lambda_\theta \sum_f |\theta_f|^2 + \lambda_\beta |\beta|^2 ,

with ``d`` the distance to the body surface ``B_f``, ``s_p`` the signed distance of a cloth point to
the body (negative inside), and ``rho_sigma(s) = sigma^2 s^2 / (s^2 + sigma^2)`` (Geman–McClure):
clothing points inside the body are penalised quadratically, points outside only robustly, so the
body stays inside the garments without being pulled out to them, while skin points (face, hands,
feet, forearms) pin it. After the shape, the pose of every frame is tracked with the shape fixed
(warm starts). The paper's per-frame free-form alignments, their unposing and the fusion scan that
couples the shape estimate are *not* implemented here (the skin/cloth energy is applied to the
scans directly); see the module tests and ``experiments/fit_clothing.py`` for the accuracy reached.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shellfit.fitting.losses import l2_prior, point_to_surface, signed_distance
from shellfit.fitting.trainer import Stage, Trainer

__all__ = ["ClothingConfig", "ShapeUnderClothing", "estimate_shape", "estimate_shape_from_folder",
           "point_to_surface_rms", "load_scan_folder"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClothingConfig:
    """Settings of :func:`estimate_shape` (metres).

    Attributes
    ----------
    shape_frames : int
        Frames used for the shape (spread evenly).
    points : int
        Scan points sampled per frame (seeded).
    sigma : float
        Geman–McClure scale of the cloth term outside the body.
    skin, cloth, pose_prior, shape_prior : float
        Term weights (data terms per point, mean over points).
    iterations, rounds : int
        L-BFGS iterations per stage, shape/pose alternations.
    track_iterations : int
        L-BFGS iterations per frame of the pose tracking.
    yaw_candidates : int
        Rotations about the up axis tried for the rigid initialisation of each frame.
    seed : int
    """

    shape_frames: int = 4
    points: int = 1500
    sigma: float = 0.01
    skin: float = 1.0
    cloth: float = 1.0
    pose_prior: float = 1e-5
    shape_prior: float = 1e-6
    iterations: int = 40
    rounds: int = 3
    track_iterations: int = 40
    yaw_candidates: int = 12
    seed: int = 0


class _Params(torch.nn.Module):
    def __init__(self, P, T, J, dtype):
        super().__init__()
        self.shape = torch.nn.Parameter(torch.zeros(P, dtype=dtype))
        self.orient = torch.nn.Parameter(torch.zeros(T, 3, dtype=dtype))
        self.pose = torch.nn.Parameter(torch.zeros(T, J - 1, 3, dtype=dtype))
        self.transl = torch.nn.Parameter(torch.zeros(T, 3, dtype=dtype))


class ShapeUnderClothing:
    """Estimate a naked body from clothed scans (set-up once per model).

    Parameters
    ----------
    model : BodyModel
        An exported Anny model (shape = phenotype logits) or any model (shape = betas).
    config : ClothingConfig
    """

    def __init__(self, model, config: ClothingConfig = ClothingConfig()):
        from shellfit.body.anny import is_anny_model
        from shellfit.body.markers import MarkerSet
        from shellfit.fitting.mocap import MarkerBody
        self.model, self.config = model, config
        self.anny = is_anny_model(model)
        dummy = MarkerSet.from_vertices(["v0"], [int(model.faces[0, 0])], model.faces)
        self.kept = MarkerBody(model, dummy).kept                # joints that rotate (fingers etc. frozen)
        self.up = {"x": 0, "y": 1, "z": 2}[str(model.meta.get("up_axis", "y")).lower()]

    def _betas(self, shape):
        if self.anny:
            from shellfit.body.anny import phenotype_to_betas
            return phenotype_to_betas(self.model, torch.sigmoid(shape[None]))
        return shape[None]

    def _pose_full(self, p, idx):
        T = p.orient[idx].shape[0]
        full = torch.zeros(T, self.model.num_joints, 3, dtype=p.orient.dtype)
        full[:, self.kept] = torch.cat([p.orient[idx][:, None], p.pose[idx]], 1)
        return full

    def _verts(self, p, idx):
        return self.model(self._betas(p.shape), self._pose_full(p, idx), p.transl[idx]).vertices

    def _energy(self, p, idx, pts, labs):
        cfg = self.config
        V = self._verts(p, idx)
        e = 0.0
        for k, f in enumerate(idx):
            x, lab = pts[f], labs[f]
            skin, cloth = x[lab == 0], x[lab != 0]
            if len(skin):
                e = e + cfg.skin * point_to_surface(skin, V[k], self.model.faces).mean() / cfg.sigma ** 2
            if len(cloth):
                s = signed_distance(cloth, V[k], self.model.faces)
                inside = s < 0
                rho = torch.where(inside, s * s, cfg.sigma ** 2 * s * s / (s * s + cfg.sigma ** 2))
                e = e + cfg.cloth * rho.mean() / cfg.sigma ** 2
        return e

    def _init_rigid(self, p, pts, labs):
        """Translation by centroids and the best of ``yaw_candidates`` rotations about the up axis."""
        from shellfit.body.rotations import matrix_to_axis_angle
        with torch.no_grad():
            v0 = self.model(self._betas(p.shape)).vertices[0]
            j0 = self.model.rest_shape(self._betas(p.shape)).joints[0, 0]
            c0 = v0.mean(0)
            for f, x in enumerate(pts):
                best = None
                for a in np.linspace(0, 2 * np.pi, self.config.yaw_candidates, endpoint=False):
                    aa = torch.zeros(3, dtype=v0.dtype)
                    aa[self.up] = float(a)
                    from shellfit.body.rotations import axis_angle_to_matrix
                    R = axis_angle_to_matrix(aa)
                    t = x.mean(0) - (R @ (c0 - j0) + j0)
                    v = (v0 - j0) @ R.T + j0 + t
                    d = point_to_surface(x, v, self.model.faces).mean()
                    if best is None or d < best[0]:
                        best = (d, matrix_to_axis_angle(R), t)
                p.orient[f], p.transl[f] = best[1], best[2]

    def fit(self, points, labels, callbacks=()) -> dict:
        """Estimate the shape and the per-frame poses.

        Parameters
        ----------
        points : list of (N_f, 3) float arrays
            Scan points per frame (metres).
        labels : list of (N_f,) int arrays
            0 skin, 1 cloth.

        Returns
        -------
        dict
            ``betas (1, K)``, ``shape (P,)``, ``pose (T, J, 3)``, ``transl (T, 3)``, ``vertices (T, V, 3)``
            (float64 tensors) and ``seconds``.
        """
        cfg = self.config
        if len(points) == 0 or len(points) != len(labels):
            raise ValueError(f"points/labels: expected the same non-zero number of frames, got "
                             f"{len(points)} and {len(labels)}")
        t0 = time.perf_counter()
        rng = np.random.default_rng(cfg.seed)
        pts, labs = [], []
        for x, lab in zip(points, labels):
            x, lab = np.asarray(x, dtype=np.float64), np.asarray(lab).reshape(-1)
            if x.ndim != 2 or x.shape[1] != 3 or len(lab) != len(x):
                raise ValueError(f"points: expected (N, 3) arrays with N labels, got {x.shape} and {lab.shape}")
            keep = rng.choice(len(x), min(cfg.points, len(x)), replace=False)
            pts.append(torch.as_tensor(x[keep]))
            labs.append(torch.as_tensor(lab[keep]))
        T = len(pts)
        P = len(self.model.extras["anny_phenotype_labels"]) if self.anny else self.model.num_betas
        prm = _Params(P, T, len(self.kept), torch.float64)
        self._init_rigid(prm, pts, labs)
        sel = sorted(set(np.linspace(0, T - 1, min(cfg.shape_frames, T)).round().astype(int).tolist()))
        cur = {"idx": sel}
        terms = {"data": lambda p: self._energy(p, cur["idx"], pts, labs),
                 "pose": lambda p: l2_prior(p.pose[cur["idx"]]),
                 "shape": lambda p: l2_prior(p.shape)}
        w = {"data": 1.0, "pose": cfg.pose_prior, "shape": cfg.shape_prior}
        stages = [Stage("rigid", cfg.iterations, w, free=("orient", "transl"))]
        for r in range(cfg.rounds):
            stages.append(Stage(f"pose-{r}", cfg.iterations, w, free=("orient", "transl", "pose")))
            stages.append(Stage(f"shape-{r}", cfg.iterations, w, free=("shape",)))
        stages.append(Stage("all", cfg.iterations, w))
        Trainer(prm, terms, stages, callbacks=callbacks, seed=cfg.seed).fit()
        # per-frame pose tracking with the shape fixed, warm-started from the previous frame
        rest = [f for f in range(T) if f not in sel]
        track = Trainer(prm, terms, [Stage("track", cfg.track_iterations, w, free=("orient", "transl", "pose"))],
                        callbacks=callbacks, seed=cfg.seed)
        done = set(sel)
        for f in rest:
            with torch.no_grad():
                near = min(done, key=lambda g: abs(g - f))
                prm.pose[f] = prm.pose[near]
                prm.orient[f] = prm.orient[near]
                prm.transl[f] = prm.transl[near] + (pts[f].mean(0) - pts[near].mean(0))
            cur["idx"] = [f]
            track.fit()
            done.add(f)
        with torch.no_grad():
            idx = list(range(T))
            verts = self._verts(prm, idx)
            full = self._pose_full(prm, idx)
        return {"betas": self._betas(prm.shape).detach(), "shape": prm.shape.detach().clone(), "pose": full.detach(),
                "transl": prm.transl.detach().clone(), "vertices": verts.detach(), "seconds": time.perf_counter() - t0}


def estimate_shape(points, labels, model=None, config: ClothingConfig = ClothingConfig()) -> dict:
    """One-shot :class:`ShapeUnderClothing` (default model: the bundled body)."""
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    return ShapeUnderClothing(model, config).fit(points, labels)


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
    gt_path = folder / "ground_truth.npz"
    gt = dict(np.load(gt_path)) if gt_path.is_file() else {}
    points, labels, bodies, faces = [], [], [], None
    for t in idx:
        m = trimesh.load(scans[t], process=False)
        x = np.asarray(m.vertices, dtype=np.float64)
        points.append(x)
        key = f"labels_{t:03d}"
        if key not in gt:
            raise ValueError(f"{gt_path}: missing {key} (skin/cloth labels of {scans[t].name})")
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

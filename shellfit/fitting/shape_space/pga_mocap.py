r"""Motion-capture fitting with a Shell PGA model (Zhang's thesis, chapter 6; Heeren, Zhang, Rumpf,
Smith, "Principal geodesic analysis in the space of discrete shells", SGP 2018).

Markers are points of the model's surface, ``X_l(s) = sum_k w_lk s_{v_lk}``: a triangle and barycentric
coordinates (:func:`carry_marker_points` carries a layout from another topology to the closest
surface point on a shared pose, optionally spread over a Gaussian neighbourhood) or a single vertex
(:func:`carry_marker_vertices`, nearest vertex; ``K = 1``). ``X_l`` is linear in ``s``, so the
marker term's Hessian stays exact. On the first frame the model mean is
aligned to the visible markers by a similarity transform ``x ~ c R m + t`` (Umeyama); the fit runs
in the model's frame, where the markers are ``x' = R^T (x - t) / c``, and the meshes and residuals
are mapped back to the capture frame (metres; residuals reported in mm). Then, frame by frame,

.. math:: s_f = \operatorname{argmin}_s \; W[s, P(s_{f-1})]
          + \gamma \sum_l m_{fl} \, \| X_l(s) - x'_{fl} \|^2

(``m_fl = 0`` for a missing marker) by Newton's method with the exact shell Hessian plus the
marker term (:func:`~shellfit.fitting.shape_space.anchors.shell_anchor_solve`; one sparse Cholesky
factorisation per frame, the frame's later Newton systems by conjugate gradients preconditioned with it), started
from the extrapolation ``2 s_{f-1} - s_{f-2}``. ``W`` is invariant to rigid motions of ``s``, so the body moves freely; the markers
fix its placement. ``P(s) = x(w*)``, ``w* = argmin_w W[s, x(w)]``, is the point of the model's
submanifold ``M_J`` (weighted elastic averages of the mean and the principal variations) nearest
to ``s`` in elastic energy, a least-squares problem on the fitting engine over the simplex weights
(:meth:`~shellfit.fitting.shape_space.space.SubmanifoldSpace.project`), warm started from the
previous frame's weights; on the first frame ``P`` is the mean, then ``first_rounds`` projection/fit alternations.

Notes
-----
``P`` is the direct projection onto ``M_J``. :meth:`ShellPGA.project` instead goes through the log
map, a rescaling and shooting (``M_J`` itself only holds shapes near the mean: its anchors are
first steps of ``K``-step geodesics); that costs tens of seconds per shape on the 502-vertex FAUST
model (re-measured after the geodesic speed-ups: 64 s wall / 21 s CPU for ``low_reg_005``, against
0.13 s / 0.05 s for one warm-startable iteration of the direct projection), too slow per frame, so
the prior here is the nearest point of ``M_J``. ``bending_scale`` weights the bending term of the
per-frame energy only (a bending-dominated frame energy spreads marker pulls). The per-frame shape
is free (1506 unknowns for 502 vertices), so the fitted markers are matched closely for a large
``gamma``; held-out markers (see ``experiments/fit_mocap_pga.py``) measure the shape between them.
With vertex markers, each marker pulls one vertex of the 502-vertex FAUST mesh out into a tent
(the most stretched edges touch marker vertices), and markers carried to a shared vertex (CMU
``RBAC``/``RBAC-1``, MPI ``LMT1``/``LTOE``) cannot both be met. Surface markers are carried 3.7 mm
(mean) instead of 22 mm; barycentric ones alone still pull tents (a triangle instead of a vertex),
spreading each over the closest triangle's 1-rings (``spread=0.5``, weights that still reproduce
the closest point) lowers the max edge stretch (100 frames of 05_03/55_01/50002_hips: 3.9/3.5/3.5
against 5.1/5.9/3.3) and the held-out marker error (94/64/54 mm against 91/73/65 mm; see
``experiments/results/fitting_mocap_pga.json``). The library's default stays the vertex marker
(no ``weights``).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shellfit.fitting.engine import SOLVER_NAME
from shellfit.mesh import edge_lengths, procrustes

from .anchors import NEWTON_SOLVER, anchor_weights, shell_anchor_solve
from .config import PGAMocapConfig
from .markers import marker_positions
from .space import PROJECT_STAGE, SubmanifoldSpace

FRAME_STAGE = "frame-shape"

__all__ = ["PGAMocapFit", "PGAMocapFitter", "fit_mocap_pga", "write_pga_mocap_fit", "holdout_validation"]

log = logging.getLogger(__name__)


@dataclass
class PGAMocapFit:
    """Result of a Shell PGA mocap fit.

    Attributes
    ----------
    frames : (T,) int array, the fitted C3D frame indices
    verts : (T, V, 3) float64 tensor, fitted meshes in the capture frame (metres)
    residuals : (T, M) float64 array, marker distances in metres (NaN where missing)
    names : tuple of str, the M marker names; vertices (M, K) int array, their model vertices, and
        marker_weights (M, K) float64 array: marker ``l`` is ``sum_k w_lk s[v_lk]`` (``K = 1``: a vertex)
    weights : (T, 2J + 1) float64 array, submanifold weights of ``P`` at each frame
    similarity : dict ``scale`` (float), ``R`` (3, 3), ``t`` (3,): capture = scale R model + t
    seconds : float, fitting time (first frame included); first_seconds : time of the first frame
    newton_iterations : (T,) int array
    stretch : (T,) float64 array, max edge-length ratio ``|e(s_f)| / |e(mean)|`` (a check for
        spikes at vertices far from every marker; about 1-2 for a plausible body)
    stages : list of (stage, solver): the projection onto ``M_J`` on the engine
        (``submanifold-projection``, ``engine.levenberg_marquardt``) and the per-frame Newton solve
    """

    frames: np.ndarray
    verts: torch.Tensor
    residuals: np.ndarray
    names: tuple
    vertices: np.ndarray
    weights: np.ndarray
    similarity: dict
    seconds: float
    first_seconds: float
    newton_iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    faces: torch.Tensor | None = None
    stretch: np.ndarray = field(default_factory=lambda: np.zeros(0))
    marker_weights: np.ndarray | None = None
    stages: list = field(default_factory=list)

    def marker_points(self, i: int) -> np.ndarray:
        """``(M, 3)`` model marker positions on fitted frame ``i`` (capture frame, metres)."""
        w = np.ones(self.vertices.shape) if self.marker_weights is None else self.marker_weights
        return marker_positions(self.verts[i], self.vertices, w).numpy()

    def summary(self) -> dict:
        """``rms_mm``, ``mean_mm``, ``max_mm`` over all visible markers of all frames, per-frame RMS,
        ``frames``, ``seconds`` and ``fps`` (frames per second after the first frame)."""
        r = self.residuals[np.isfinite(self.residuals)] * 1000.0
        per = [float(np.sqrt(np.nanmean(row ** 2))) * 1000.0 if np.isfinite(row).any() else float("nan")
               for row in self.residuals]
        n = len(self.frames)
        rest = self.seconds - self.first_seconds
        return {"rms_mm": float(np.sqrt(np.mean(r ** 2))) if r.size else float("nan"),
                "mean_mm": float(r.mean()) if r.size else float("nan"),
                "max_mm": float(r.max()) if r.size else float("nan"),
                "frames": n, "seconds": float(self.seconds),
                "fps": float((n - 1) / rest) if n > 1 and rest > 0 else float("nan"),
                "first_frame_rms_mm": per[0] if per else float("nan"),
                "first_frame_seconds": float(self.first_seconds),
                "per_frame_rms_mm": per, "scale": float(self.similarity["scale"]),
                "max_edge_stretch": float(self.stretch.max()) if self.stretch.size else float("nan"),
                "mean_edge_stretch": float(self.stretch.mean()) if self.stretch.size else float("nan"),
                "markers": len(self.names), "solver": SOLVER_NAME, "stages": [list(x) for x in self.stages]}


class PGAMocapFitter:
    """Fit a :class:`~shellfit.stats.ShellPGA` model to marker trajectories (see module docstring).

    Parameters
    ----------
    model : ShellPGA (fitted)
    names : sequence of str, marker names (without ``Subject:`` prefixes)
    vertices : (M,) int array, the model vertex of each marker, or (M, K) with ``weights``
    config : PGAMocapConfig
    weights : (M, K) float array, optional: marker ``l`` is ``sum_k w_lk s[v_lk]`` (e.g. barycentric
        coordinates from :func:`carry_marker_points`)
    """

    def __init__(self, model, names, vertices, config: PGAMocapConfig = PGAMocapConfig(), weights=None):
        if getattr(model, "kind", None) != "pga":
            raise ValueError(f"model: expected a Shell PGA model (kind 'pga'), got {getattr(model, 'kind', type(model))!r}")
        self.model = model
        self.config = config
        self.names = tuple(str(n) for n in names)
        vt, wt = anchor_weights(np.asarray(vertices, dtype=np.int64), weights)
        v = vt.numpy()
        nv = int(model.mean.shape[0])
        if v.shape[0] != len(self.names):
            raise ValueError(f"vertices: expected {len(self.names)} rows (one per name), got {v.shape[0]}")
        if v.size and (v.min() < 0 or v.max() >= nv):
            raise ValueError(f"vertices: must lie in [0, {nv}), got [{v.min()}, {v.max()}]")
        self.vertices, self.weights = v, wt.numpy()
        self.space = SubmanifoldSpace(model, config.n_modes)
        self.space.reuse_radius = float(config.jacobian_reuse)
        self.space.correction_steps = int(config.correction_steps)
        self.frame_shell = self.space.shell
        self._factor: dict = {}  # Cholesky factor of the frame's first Newton system (preconditioner)
        if config.bending_scale != 1.0:
            from shellfit.shell import DiscreteShell

            sh = self.space.shell
            self.frame_shell = DiscreteShell(model.faces, eta=sh.eta * config.bending_scale, mu=sh.mu, lam=sh.lam,
                                             topology=sh.topology)

    def _solve(self, prior, s0, idx, wts, obs, vis, iters):
        c = self.config
        coef = torch.as_tensor(vis, dtype=torch.float64) * c.gamma
        return shell_anchor_solve(self.frame_shell, prior, s0, idx, obs, coef, order=c.order,
                                  tol=c.newton_tol, max_iter=iters, weights=wts,
                                  preconditioner=self._factor if c.newton_preconditioner else None)

    def _select(self, points, labels, frames):
        """Validated observations: frame indices ``(T,)``, observed markers ``(T, M', 3)``, their
        model anchors ``idx (M', K)``, ``wts (M', K)`` and names."""
        from shellfit.body.markers import match_labels

        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 3 or pts.shape[-1] != 3:
            raise ValueError(f"points: expected (frames, markers, 3), got shape {pts.shape}")
        if len(labels) != pts.shape[1]:
            raise ValueError(f"labels: expected {pts.shape[1]} labels, got {len(labels)}")
        m = match_labels(labels, self.names)
        if m.marker_index.numel() < 3:
            raise ValueError(f"labels: only {m.marker_index.numel()} labels match the {len(self.names)} markers")
        li, mi = m.label_index.numpy(), m.marker_index.numpy()
        idx_all = np.arange(pts.shape[0])
        fr = np.atleast_1d(idx_all[frames] if frames is not None else idx_all)
        if fr.size == 0:
            raise ValueError("frames: selects no frame")
        return (fr, pts[fr][:, li], torch.as_tensor(self.vertices[mi]), torch.as_tensor(self.weights[mi]),
                tuple(self.names[i] for i in mi))

    def _similarity(self, obs0, idx, wts, frame: int):
        """Similarity ``capture = c R model + t`` of the mean's markers onto the first frame's
        visible markers (Umeyama)."""
        vis0 = np.isfinite(obs0).all(-1)
        if vis0.sum() < 3:
            raise ValueError(f"points: the first frame {frame} has only {int(vis0.sum())} visible markers")
        R, t, sc = procrustes(marker_positions(self.model.mean, idx, wts)[vis0], torch.as_tensor(obs0[vis0]),
                              scale=True)
        return R.double(), t.double(), float(sc)

    def _first_frame(self, s, w, prior, idx, wts, obs, vis):
        """The first frame: a fit to the mean, then ``first_rounds`` projection/fit alternations."""
        c = self.config
        res = self._solve(prior, s, idx, wts, obs, vis, c.first_newton_iters)
        nit = res.iterations
        for _ in range(c.first_rounds):
            w, prior, _ = self.space.project(res.x, w, prior, iters=max(c.projection_iters, 3))
            res = self._solve(prior, res.x, idx, wts, obs, vis, c.first_newton_iters)
            nit += res.iterations
        return res.x, w, prior, nit

    def fit(self, points, labels, frames=None, progress: bool = False) -> PGAMocapFit:
        """Fit the frames ``frames`` (slice or index array; default all) of ``points (T, L, 3)``
        (metres, NaN missing) with C3D ``labels`` (length L).

        Raises
        ------
        ValueError
            Bad shapes, fewer than 3 labels matching the markers, or fewer than 3 visible
            markers on the first frame (no similarity alignment possible).
        """
        fr, obs_all, idx, wts, names = self._select(points, labels, frames)
        c = self.config
        self._factor = {"refresh": True}  # a factor per frame; each fit starts afresh: fits are reproducible
        t0 = time.perf_counter()
        R, t, sc = self._similarity(obs_all[0], idx, wts, int(fr[0]))
        mean = self.model.mean
        w, prior, s, s_prev = self.space.mean_weights(), mean.clone(), mean.clone(), None
        out_v, out_r, out_w, its, stretch = [], [], [], [], []
        edges = self.space.shell.topology.edges
        len0 = edge_lengths(mean, edges)
        first_seconds = 0.0
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=len(fr), desc="pga mocap", leave=False)
        for i, f in enumerate(fr):
            obs = torch.as_tensor((obs_all[i] - t.numpy()) @ R.numpy() / sc)  # model frame: R^T (x - t) / c
            vis = np.isfinite(obs_all[i]).all(-1)
            if i == 0:
                s_new, w, prior, nit = self._first_frame(s, w, prior, idx, wts, obs, vis)
                first_seconds = time.perf_counter() - t0
            else:
                if c.projection_iters > 0 and i % c.project_every == 0:
                    w, prior, _ = self.space.project(s, w, prior, iters=c.projection_iters)
                s0 = 2 * s - s_prev if (c.extrapolate and i >= 2) else s
                res = self._solve(prior, s0, idx, wts, obs, vis, c.newton_iters)
                s_new, nit = res.x, res.iterations
            s_prev, s = s, s_new
            its.append(nit)
            r = (marker_positions(s, idx, wts) - torch.nan_to_num(obs)).norm(dim=-1).numpy() * sc  # capture units
            r[~vis] = np.nan
            out_r.append(r)
            out_v.append(sc * s @ R.T + t)
            out_w.append(w.copy())
            stretch.append(float((edge_lengths(s, edges) / len0).max()))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(rms_mm=f"{np.sqrt(np.nanmean(r ** 2)) * 1000:.1f}")
            log.debug("frame %d: rms %.2f mm, %d Newton iterations", int(f), np.sqrt(np.nanmean(r ** 2)) * 1e3, nit)
        if bar is not None:
            bar.close()
        return PGAMocapFit(frames=fr.astype(np.int64), verts=torch.stack(out_v), residuals=np.stack(out_r),
                           names=names, vertices=idx.numpy(), marker_weights=wts.numpy(), weights=np.stack(out_w),
                           similarity={"scale": sc, "R": R.numpy(), "t": t.numpy()},
                           seconds=time.perf_counter() - t0, first_seconds=first_seconds,
                           newton_iterations=np.asarray(its), faces=self.model.faces, stretch=np.asarray(stretch),
                           stages=[(PROJECT_STAGE, SOLVER_NAME), (FRAME_STAGE, NEWTON_SOLVER)])


def fit_mocap_pga(model, points, labels, names, vertices, frames=None, config: PGAMocapConfig = PGAMocapConfig(),
                  progress: bool = False, weights=None) -> PGAMocapFit:
    """One-shot :class:`PGAMocapFitter` ``(model, names, vertices, config, weights).fit(points, labels, frames)``."""
    return PGAMocapFitter(model, names, vertices, config, weights).fit(points, labels, frames, progress=progress)


def _mask_labels(labels, label_ids):
    hide = set(int(j) for j in label_ids)
    return [f"__held_out_{j}" if j in hide else str(lab) for j, lab in enumerate(labels)]


def holdout_validation(model, names, vertices, points, labels, frames, configs, folds: int = 5,
                       max_fitted_rms: float = 0.025, seed: int = 0, weights=None) -> dict:
    """Choose the fitting settings (e.g. ``gamma``) by k-fold cross-validation over the markers.

    For every frame in ``frames`` (each fitted on its own, as a first frame: similarity alignment,
    projection/fit rounds) and every fold ``k``, the markers of fold ``k`` are hidden, the others
    fitted, and the hidden markers' distances to their vertices on the fitted mesh recorded.

    Parameters
    ----------
    model : ShellPGA; names, vertices, weights : markers as for :class:`PGAMocapFitter`
    points : (T, L, 3) float array (metres, NaN missing); labels : length-L sequence of str
    frames : sequence of int, frames of ``points`` to validate on
    configs : dict key -> PGAMocapConfig, the candidates
    folds : int, number of marker folds (markers assigned at random, seeded)
    max_fitted_rms : float, metres: admissible candidates fit the visible markers to at most this
        RMS (the issue's 25 mm); the chosen one minimises the held-out RMS among them (the
        smallest fitted RMS if none is admissible)

    Returns
    -------
    dict: ``candidates`` key -> ``fitted_rms_mm``, ``holdout_rms_mm``, ``holdout_mean_mm``,
    ``max_edge_stretch``, ``mean_edge_stretch`` (mean over fits of the per-fit max), ``seconds``;
    ``best`` (key), ``folds``, ``frames``.
    """
    from shellfit.body.markers import match_labels

    if int(folds) < 2:
        raise ValueError(f"folds: expected at least 2, got {folds}")
    if not configs:
        raise ValueError("configs: expected at least one candidate")
    pts = np.asarray(points, dtype=np.float64)
    m = match_labels(labels, tuple(names))
    li, mi = m.label_index.numpy(), m.marker_index.numpy()
    if li.size < int(folds) + 3:
        raise ValueError(f"labels: {li.size} matched markers are too few for {folds} folds")
    rng = np.random.default_rng(seed)
    fold_of = rng.permutation(li.size) % int(folds)  # (M',)
    vt, wt = anchor_weights(np.asarray(vertices, dtype=np.int64), weights)
    vid, wid = vt.numpy()[mi], wt.numpy()[mi]
    out = {}
    for key, cfg in configs.items():
        fitter = PGAMocapFitter(model, names, vertices, cfg, weights)
        fit_r, held_r, stretch, t0 = [], [], [], time.perf_counter()
        for f in frames:
            for k in range(int(folds)):
                hid = fold_of == k
                fit = fitter.fit(pts, _mask_labels(labels, li[hid]), frames=[int(f)])
                fit_r.append(fit.residuals[np.isfinite(fit.residuals)])
                obs = pts[int(f)][li[hid]]  # (h, 3)
                r = np.linalg.norm(marker_positions(fit.verts[0], vid[hid], wid[hid]).numpy() - obs, axis=-1)
                held_r.append(r[np.isfinite(r)])
                stretch.append(float(fit.stretch[0]))
        fr, hr = np.concatenate(fit_r), np.concatenate(held_r)
        out[key] = {"fitted_rms_mm": float(np.sqrt(np.mean(fr ** 2)) * 1e3),
                    "holdout_rms_mm": float(np.sqrt(np.mean(hr ** 2)) * 1e3),
                    "holdout_mean_mm": float(hr.mean() * 1e3), "max_edge_stretch": float(max(stretch)),
                    "mean_edge_stretch": float(np.mean(stretch)), "seconds": time.perf_counter() - t0}
        log.info("holdout %s: %s", key, out[key])
    ok = [k for k, v in out.items() if v["fitted_rms_mm"] <= max_fitted_rms * 1e3]
    best = (min(ok, key=lambda k: out[k]["holdout_rms_mm"]) if ok
            else min(out, key=lambda k: out[k]["fitted_rms_mm"]))
    return {"candidates": out, "best": best, "folds": int(folds), "frames": [int(f) for f in frames],
            "max_fitted_rms_mm": max_fitted_rms * 1e3}


def write_pga_mocap_fit(out, fit: PGAMocapFit, meshes_every: int = 1, extra: dict | None = None) -> dict:
    """Write ``residuals.csv`` (mm, empty where missing), ``params.npz`` (frames, weights,
    similarity, marker vertices), ``meshes/frame_XXXXX.ply`` and ``summary.json`` (all atomic).

    Returns
    -------
    dict, the summary (plus ``extra``).
    """
    from shellfit.mesh.io import atomic_path, save_mesh

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "residuals.csv") as tmp:
        with open(tmp, "w") as fh:
            fh.write("frame," + ",".join(fit.names) + "\n")
            for f, row in zip(fit.frames, fit.residuals * 1000.0):
                fh.write(f"{int(f)}," + ",".join("" if np.isnan(x) else f"{x:.3f}" for x in row) + "\n")
    with atomic_path(out / "params.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, frames=fit.frames, weights=fit.weights, scale=fit.similarity["scale"],
                     R=fit.similarity["R"], t=fit.similarity["t"], marker_vertices=fit.vertices,
                     marker_weights=(np.ones(fit.vertices.shape) if fit.marker_weights is None
                                     else fit.marker_weights),
                     marker_names=np.asarray(fit.names), newton_iterations=fit.newton_iterations)
    if meshes_every > 0:
        for i in range(0, len(fit.frames), meshes_every):
            save_mesh(out / "meshes" / f"frame_{int(fit.frames[i]):05d}.ply", fit.verts[i], fit.faces)
    summary = {**fit.summary(), **(extra or {})}
    with atomic_path(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2))
    return summary

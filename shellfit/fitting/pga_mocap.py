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
marker term (:func:`~shellfit.fitting.pga_space.shell_anchor_solve`), warm started from
``s_{f-1}``. ``W`` is invariant to rigid motions of ``s``, so the body moves freely; the markers
fix its placement. ``P(s) = x(w*)``, ``w* = argmin_w W[s, x(w)]``, is the point of the model's
submanifold ``M_J`` (weighted elastic averages of the mean and the principal variations) nearest
to ``s`` in elastic energy, computed by projected Levenberg--Marquardt on the weights
(:class:`~shellfit.fitting.pga_space.SubmanifoldSpace`), warm started from the previous frame's
weights; on the first frame ``P`` is the mean, then ``first_rounds`` projection/fit alternations.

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

from shellfit.mesh import edge_lengths, procrustes

from .pga_space import SubmanifoldSpace, anchor_weights, shell_anchor_solve

__all__ = ["PGAMocapConfig", "PGAMocapFit", "PGAMocapFitter", "fit_mocap_pga", "carry_marker_vertices",
           "carry_marker_points", "marker_positions", "is_stats_model_file", "write_pga_mocap_fit",
           "holdout_validation"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PGAMocapConfig:
    """Settings of :class:`PGAMocapFitter`.

    Attributes
    ----------
    gamma : float
        Marker weight ``gamma`` (model frame, i.e. per squared model unit). The defaults
        (``gamma = 10``, ``bending_scale = 10``) were chosen by 5-fold held-out marker validation
        (:func:`holdout_validation`, ``experiments/fit_mocap_pga.py --validate``) with the FAUST
        502-vertex model: the least held-out error among settings fitting the markers to
        <= 25 mm RMS.
    order : {"frame", "model"}
        ``W[s_f, P]`` (the thesis's order, default) or ``W[P, s_f]``.
    n_modes : int, optional
        Modes ``J`` of the submanifold (default: the model's).
    projection_iters : int
        Levenberg--Marquardt iterations of each projection onto ``M_J`` (warm started).
    project_every : int
        Recompute ``P`` every n-th fitted frame (1: every frame; the thesis's scheme).
    first_rounds : int
        Projection/fit alternations on the first frame.
    newton_tol, newton_iters, first_newton_iters : float, int, int
        Tolerance (gradient norm) and iteration caps of the per-frame Newton solves.
    bending_scale : float
        Factor on the model's bending weight ``eta`` in the per-frame energy only (the model's
        averages and projection keep ``eta``); ``> 1`` makes the frame energy bending-dominated,
        which spreads marker pulls over the surface instead of pulling spikes.
    """

    gamma: float = 10.0
    order: str = "frame"
    n_modes: int | None = None
    projection_iters: int = 1
    project_every: int = 1
    first_rounds: int = 3
    newton_tol: float = 1e-7
    newton_iters: int = 15
    first_newton_iters: int = 60
    bending_scale: float = 10.0

    def __post_init__(self):
        if not (np.isfinite(self.gamma) and self.gamma > 0):
            raise ValueError(f"gamma: expected a positive marker weight, got {self.gamma}")
        if not (np.isfinite(self.bending_scale) and self.bending_scale > 0):
            raise ValueError(f"bending_scale: expected a positive factor, got {self.bending_scale}")
        if self.order not in ("frame", "model"):
            raise ValueError(f"order: expected 'frame' or 'model', got {self.order!r}")
        for name in ("projection_iters", "first_rounds", "newton_iters", "first_newton_iters"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: expected a non-negative integer, got {getattr(self, name)}")
        if int(self.project_every) < 1:
            raise ValueError(f"project_every: expected a positive integer, got {self.project_every}")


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
                "markers": len(self.names)}


def is_stats_model_file(path) -> bool:
    """True if ``path`` is a shellfit statistical model archive (``metadata`` with
    ``"format": "shellfit-model"``), False for anything else (e.g. a body model ``.npz``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "metadata" not in z.files:
                return False
            meta = json.loads(str(z["metadata"]))
    except Exception:  # not an npz / no readable metadata: not a stats model
        return False
    return isinstance(meta, dict) and meta.get("format") == "shellfit-model"


def _layout_points(layout: dict, src_verts):
    """Marker names and their source positions (M, 3) for a ``name -> vertex`` layout, validated."""
    src = np.asarray(src_verts, dtype=np.float64)
    names = tuple(layout)
    ids = np.asarray([layout[n] for n in names], dtype=np.int64)
    if ids.size and (ids.min() < 0 or ids.max() >= src.shape[0]):
        raise ValueError(f"layout: vertex indices must lie in [0, {src.shape[0]}), got [{ids.min()}, {ids.max()}]")
    return names, src[ids]


def carry_marker_vertices(layout: dict, src_verts, dst_verts):
    """Carry ``name -> vertex`` markers from one topology to another by nearest vertex.

    The two meshes must show the same body in the same pose and frame (e.g. FAUST
    ``tr_reg_000`` with 6890 vertices and ``low_reg_000`` with 502).

    Parameters
    ----------
    layout : dict name -> int, vertices of ``src_verts``
    src_verts : (Vs, 3) array or tensor
    dst_verts : (Vd, 3) array or tensor

    Returns
    -------
    names : tuple of str; vertices : (M,) int64 array on ``dst``; distance : (M,) float64 array
        (the carried distance, in the meshes' units)
    """
    from scipy.spatial import cKDTree

    names, q = _layout_points(layout, src_verts)
    dist, idx = cKDTree(np.asarray(dst_verts, dtype=np.float64)).query(q)
    return names, idx.astype(np.int64), dist.astype(np.float64)


def marker_positions(verts, vertices, weights=None) -> torch.Tensor:
    """Marker positions ``X_l = sum_k w_lk verts[v_lk]``.

    Parameters
    ----------
    verts : (V, 3) tensor or array
    vertices : (M,) or (M, K) int array or tensor
    weights : (M, K) float array or tensor, optional (default ones: vertex markers)

    Returns
    -------
    (M, 3) float64 tensor
    """
    idx, w = anchor_weights(vertices, weights)
    v = torch.as_tensor(verts, dtype=torch.float64)
    return torch.einsum("mk,mkd->md", w, v[idx])


def _barycentric(p, tri):
    """Barycentric coordinates ``(M, 3)`` of points ``p (M, 3)`` in triangles ``tri (M, 3, 3)``
    (clipped to the triangle and normalised: the points are closest points on it)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 ** 2
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    out = np.clip(np.stack([1 - v - w, v, w], 1), 0.0, None)
    return out / out.sum(1, keepdims=True)


def carry_marker_points(layout: dict, src_verts, dst_verts, dst_faces, spread: float = 0.0):
    """Carry ``name -> vertex`` markers from one topology to the closest surface point of another.

    Each marker (a vertex of ``src_verts``) becomes the closest point of the ``dst`` triangle mesh:
    a triangle and its barycentric coordinates, ``X = sum_k w_k dst[f_k]``. With ``spread > 0`` the
    weights spread over the triangle's vertices and their 1-rings: the weights nearest (least
    squares) to the Gaussian ``g_j ~ exp(-|dst_j - p|^2 / (2 sigma^2))`` (``sigma = spread`` times
    the mean edge length, normalised) subject to ``sum w = 1`` and ``sum w_j dst_j = p``, so the
    marker is still the closest point ``p`` on ``dst`` (and on its affine images); some weights may
    be negative.

    Parameters
    ----------
    layout : dict name -> int, vertices of ``src_verts``
    src_verts : (Vs, 3) array or tensor
    dst_verts : (Vd, 3) array or tensor; dst_faces : (F, 3) int array or tensor
    spread : float, non-negative (0: barycentric coordinates of the closest point)

    Returns
    -------
    names : tuple of str; vertices : (M, K) int64 array on ``dst`` (K = 3 for ``spread = 0``,
    padded with weight 0 otherwise); weights : (M, K) float64 array (rows sum to 1; with ``spread``
    they reproduce ``p`` and may be negative); distance : (M,)
    float64 array, distance from the marker's source vertex to the closest point (mesh units)
    """
    if not (np.isfinite(spread) and spread >= 0):
        raise ValueError(f"spread: expected a non-negative number, got {spread}")
    try:
        import igl
    except ImportError as exc:  # pragma: no cover - libigl is a core dependency here
        raise ImportError("carry_marker_points needs libigl: pip install libigl") from exc
    dst = np.asarray(dst_verts, dtype=np.float64)
    faces = np.asarray(dst_faces, dtype=np.int64)
    names, q = _layout_points(layout, src_verts)
    d2, tri, p = igl.point_mesh_squared_distance(q, dst, faces)[:3]
    tri = np.asarray(tri, dtype=np.int64).reshape(-1)
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    bary = _barycentric(p, dst[faces[tri]])
    dist = np.sqrt(np.maximum(np.asarray(d2, dtype=np.float64).reshape(-1), 0.0))
    if spread == 0:
        return names, faces[tri], bary, dist
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    sigma = spread * float(np.linalg.norm(dst[e[:, 0]] - dst[e[:, 1]], axis=1).mean())
    nbr = [set() for _ in range(dst.shape[0])]
    for a, b in e:
        nbr[a].add(int(b))
        nbr[b].add(int(a))
    rows = []
    for j in range(len(names)):
        hood = set(int(v) for v in faces[tri[j]])
        for v in list(hood):
            hood.update(nbr[v])
        hood = np.asarray(sorted(hood))
        w = np.exp(-((dst[hood] - p[j]) ** 2).sum(1) / (2 * sigma ** 2))
        w = w / w.sum()
        # nearest weights (least squares) that reproduce the point: sum w = 1, sum w_k dst_k = p
        A = np.vstack([np.ones(hood.size), (dst[hood] - p[j]).T])  # (4, K)
        lam = np.linalg.lstsq(A @ A.T, np.array([1.0, 0.0, 0.0, 0.0]) - A @ w, rcond=1e-12)[0]
        rows.append((hood, w + A.T @ lam))
    K = max(len(h) for h, _ in rows)
    idx = np.zeros((len(rows), K), dtype=np.int64)
    wts = np.zeros((len(rows), K))
    for j, (h, w) in enumerate(rows):
        idx[j, :len(h)], idx[j, len(h):], wts[j, :len(h)] = h, h[0], w
    return names, idx, wts, np.asarray(dist, dtype=np.float64)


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
        self.frame_shell = self.space.shell
        if config.bending_scale != 1.0:
            from shellfit.shell import DiscreteShell

            sh = self.space.shell
            self.frame_shell = DiscreteShell(model.faces, eta=sh.eta * config.bending_scale, mu=sh.mu, lam=sh.lam,
                                             topology=sh.topology)

    def _solve(self, prior, s0, idx, wts, obs, vis, iters):
        c = self.config
        coef = torch.as_tensor(vis, dtype=torch.float64) * c.gamma
        return shell_anchor_solve(self.frame_shell, prior, s0, idx, obs, coef, order=c.order,
                                  tol=c.newton_tol, max_iter=iters, weights=wts)

    def fit(self, points, labels, frames=None, progress: bool = False) -> PGAMocapFit:
        """Fit the frames ``frames`` (slice or index array; default all) of ``points (T, L, 3)``
        (metres, NaN missing) with C3D ``labels`` (length L).

        Raises
        ------
        ValueError
            Bad shapes, fewer than 3 labels matching the markers, or fewer than 3 visible
            markers on the first frame (no similarity alignment possible).
        """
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
        fr = idx_all[frames] if frames is not None else idx_all
        fr = np.atleast_1d(fr)
        if fr.size == 0:
            raise ValueError("frames: selects no frame")
        obs_all = pts[fr][:, li]  # (T, M', 3)
        idx = torch.as_tensor(self.vertices[mi])
        wts = torch.as_tensor(self.weights[mi])
        names = tuple(self.names[i] for i in mi)
        c = self.config
        t0 = time.perf_counter()
        # first frame: similarity alignment of the mean's marker vertices to the visible markers
        vis0 = np.isfinite(obs_all[0]).all(-1)
        if vis0.sum() < 3:
            raise ValueError(f"points: the first frame {int(fr[0])} has only {int(vis0.sum())} visible markers")
        mean = self.model.mean
        R, t, sc = procrustes(marker_positions(mean, idx, wts)[vis0], torch.as_tensor(obs_all[0][vis0]), scale=True)
        R, t, sc = R.double(), t.double(), float(sc)

        def to_model(x):  # capture -> model frame, x' = R^T (x - t) / c
            return torch.as_tensor((x - t.numpy()) @ R.numpy() / sc)

        space = self.space
        w, prior = space.mean_weights(), mean.clone()
        s = mean.clone()
        out_v, out_r, out_w, its, stretch = [], [], [], [], []
        edges = self.space.shell.topology.edges
        len0 = edge_lengths(mean, edges)
        first_seconds = 0.0
        bar = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=len(fr), desc="pga mocap", leave=False)
        for i, f in enumerate(fr):
            obs = to_model(obs_all[i])
            vis = np.isfinite(obs_all[i]).all(-1)
            if i == 0:
                res = self._solve(prior, s, idx, wts, obs, vis, c.first_newton_iters)
                nit = res.iterations
                for _ in range(c.first_rounds):
                    w, prior, _ = space.project(res.x, w, prior, iters=max(c.projection_iters, 3))
                    res = self._solve(prior, res.x, idx, wts, obs, vis, c.first_newton_iters)
                    nit += res.iterations
                first_seconds = time.perf_counter() - t0
            else:
                if c.projection_iters > 0 and i % c.project_every == 0:
                    w, prior, _ = space.project(s, w, prior, iters=c.projection_iters)
                res = self._solve(prior, s, idx, wts, obs, vis, c.newton_iters)
                nit = res.iterations
            s = res.x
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
                           newton_iterations=np.asarray(its), faces=self.model.faces, stretch=np.asarray(stretch))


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

r"""Skin / cloth segmentation of a scan estimated from the current body fit (BUFF-like).

Zhang, Pujades, Black, Pons-Moll, "Detailed, accurate, human shape estimation from clothed 3D scan
sequences" (CVPR 2017) label scan points from the fit and alternate labelling with the body fit.
Here every scan point :math:`p_i` gets a **data term** from its relation to the current body:

- the signed distance :math:`s_i` to the body (positive outside; sign from the body's
  pseudonormal, the body mesh closed and outward-oriented). Skin lies on the body up to the fit
  error and scanner noise, :math:`s \mid \text{skin} \sim \mathcal N(\mu, \sigma^2)` (:math:`\mu = 0`
  for a right body; EM estimates it, so a body that is a few mm too thin or too wide shifts the
  skin class instead of turning it into cloth); cloth lies
  outside at a thickness :math:`h = h_0 + e`, :math:`e \sim \operatorname{Exp}(\tau)`, seen through
  the same noise, :math:`s \mid \text{cloth} \sim \mu + h + \mathcal N(0, \sigma^2)`: the
  exponentially modified Gaussian shifted by :math:`h_0 \ge 0` (a constant-thickness tight
  garment: small :math:`\tau`; a loose one with folds: large :math:`\tau`), with :math:`x = s - \mu - h_0`

  .. math:: p(s \mid \text{cloth}) = \frac{1}{2\tau} \exp\Big(\frac{\sigma^2}{2\tau^2} - \frac{x}{\tau}\Big)
            \operatorname{erfc}\Big(\frac{\sigma^2/\tau - x}{\sqrt 2\, \sigma}\Big);

- the agreement :math:`a_i = n_i \cdot m_i` of the scan normal with the body normal at the closest
  point (a von Mises--Fisher density :math:`\propto e^{\kappa a}` on the sphere, concentrated on
  skin, ``kappa_skin``, broad on cloth with its folds, ``kappa_cloth``); with unoriented normals
  :math:`|a_i|` is used (:math:`\propto \cosh \kappa |a|`).

The unary log-odds of skin are :math:`u_i = \log\frac{p(s_i, a_i \mid \text{skin})\,\pi}{p(s_i, a_i \mid
\text{cloth})\,(1 - \pi)}`. With ``adapt`` the parameters :math:`\pi, \mu, \sigma, h_0, \tau` are first
re-estimated by a few EM steps of this two-class mixture from a few starts of :math:`\mu` (the
likeliest result is kept; :math:`\mu` and :math:`\sigma` from the skin-weighted moments;
:math:`\tau, h_0` by matching the cloth-weighted mean :math:`h_0 + \tau` of :math:`s - \mu` and its
variance :math:`\sigma^2 + \tau^2`; all within bounds), so a tight and a loose garment need no
separate settings. Moment matching is not the exact M step of the shifted EMG; it is a stable
fixed point on the tests' cases (a lower end placed further below the mean collapsed the mixture).
The E steps use the distances only: with the normal term in them, a tight garment, whose normals
agree with the body's, collapsed into the skin class on the development data.

A **smoothness prior** couples neighbouring points of the scan's symmetrised k-nearest-neighbour
graph with a Potts energy :math:`\sum_{ij} w\,[x_i \ne x_j]`, :math:`w = \lambda / k`
(``smoothness`` :math:`\lambda`):

- ``method="meanfield"`` (default): the mean-field fixed point
  :math:`q_i = \operatorname{sigmoid}\big(u_i + \sum_j w (2 q_j - 1)\big)`, damped parallel
  updates; returns soft skin probabilities;
- ``method="graphcut"``: the exact minimum of the binary energy by a minimum s-t cut
  (``scipy.sparse.csgraph.maximum_flow``, Dinic; capacities quantised to integers); returns 0/1;
- ``method="none"``: the unary posterior :math:`\operatorname{sigmoid}(u_i)`.

:func:`segment_scan` is the one-shot function; :class:`ScanSegmenter` holds a configuration and
is the fitter's hook ``segment(points, body_vertices, body_faces) -> skin probability``.
"""
from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp

from ._validate import as_faces, as_points

__all__ = ["SegmentationConfig", "SegmentationResult", "segment_scan", "body_residuals", "unary_log_odds",
           "smooth_labels", "knn_graph", "ScanSegmenter"]

log = logging.getLogger(__name__)

_METHODS = ("meanfield", "graphcut", "none")


@dataclass(frozen=True)
class SegmentationConfig:
    """Settings of :func:`segment_scan` (lengths in the scan's units, metres for shellfit's bodies):
    the skin / cloth mixture of the signed distance and the normal agreement, its EM re-estimation,
    and the Potts smoothness prior over the k-NN graph.

    Attributes
    ----------
    sigma : float
        Std of a skin point's signed distance to the body (fit error and scanner noise).
    skin_offset : float
        Mean signed distance :math:`\\mu` of skin points (0 when the body is right; a body estimate
        that is too thin or too wide shifts it).
    skin_offset_bound : float
        EM keeps :math:`|\\mu|` within this bound (EM runs from a few starts of :math:`\\mu` and keeps
        the likeliest). A wider bound lets a noisy scan (6 mm noise, 1 cm garment) find a likelier
        but wrong split (accuracy 0.99 at 8 mm, 0.72 at 15 mm on the tests' sphere).
    cloth_offset : float
        Minimum garment thickness :math:`h_0` (>= 0).
    cloth_scale : float
        Mean thickness above it, :math:`\\tau`, of the exponential part of the cloth model.
    kappa_skin, kappa_cloth : float
        Concentration of the normal agreement on skin and on cloth (0 ignores the normals). The
        defaults are weak: on the development sequences of :mod:`data_tools.clothed_scans` a cloth
        point's normal agrees with the body's nearly as well as a skin point's (tight garments),
        and a strong normal term (8 vs 1) cost up to 1 % accuracy there; the term mainly flags
        points whose normal opposes the body's.
    prior_skin : float
        Prior probability of skin, in (0, 1).
    adapt : bool
        Re-estimate ``prior_skin, skin_offset, sigma, cloth_offset, cloth_scale`` by EM on this scan first.
    em_iterations : int
    sigma_bounds, cloth_scale_bounds : (float, float)
        Ranges the EM estimates are clipped to.
    neighbours : int
        k of the k-NN graph of the smoothness prior.
    smoothness : float
        Potts weight :math:`\\lambda` (log-odds a unanimous neighbourhood adds); 0 switches it off.
    method : {"meanfield", "graphcut", "none"}
    iterations : int
        Mean-field iterations.
    damping : float
        Mean-field damping in [0, 1) (weight of the previous estimate).
    """

    sigma: float = 0.004
    skin_offset: float = 0.0
    skin_offset_bound: float = 0.008
    cloth_offset: float = 0.0
    cloth_scale: float = 0.015
    kappa_skin: float = 6.0
    kappa_cloth: float = 3.0
    prior_skin: float = 0.5
    adapt: bool = True
    em_iterations: int = 8
    sigma_bounds: tuple = (0.0015, 0.02)
    cloth_scale_bounds: tuple = (0.001, 0.1)
    neighbours: int = 10
    smoothness: float = 4.0
    method: str = "meanfield"
    iterations: int = 30
    damping: float = 0.3

    def __post_init__(self):
        for name in ("sigma", "cloth_scale"):
            if not (getattr(self, name) > 0 and np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: expected a positive finite length, got {getattr(self, name)}")
        if not (self.skin_offset_bound >= 0 and abs(self.skin_offset) <= self.skin_offset_bound):
            raise ValueError(f"skin_offset: expected |skin_offset| <= skin_offset_bound >= 0, got "
                             f"{self.skin_offset}, {self.skin_offset_bound}")
        if not (self.cloth_offset >= 0 and np.isfinite(self.cloth_offset)):
            raise ValueError(f"cloth_offset: expected a finite length >= 0, got {self.cloth_offset}")
        if not 0 < self.prior_skin < 1:
            raise ValueError(f"prior_skin: expected a probability in (0, 1), got {self.prior_skin}")
        if self.kappa_skin < 0 or self.kappa_cloth < 0 or self.smoothness < 0:
            raise ValueError(f"kappa_skin, kappa_cloth, smoothness: expected >= 0, got "
                             f"{self.kappa_skin}, {self.kappa_cloth}, {self.smoothness}")
        if self.method not in _METHODS:
            raise ValueError(f"method: expected one of {_METHODS}, got {self.method!r}")
        if self.neighbours < 1 or self.iterations < 0 or self.em_iterations < 0:
            raise ValueError(f"neighbours, iterations, em_iterations: expected >= 1, >= 0, >= 0, got "
                             f"{self.neighbours}, {self.iterations}, {self.em_iterations}")
        if not 0 <= self.damping < 1:
            raise ValueError(f"damping: expected a value in [0, 1), got {self.damping}")
        for name in ("sigma_bounds", "cloth_scale_bounds"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name}: expected 0 < low <= high, got {(lo, hi)}")


@dataclass(frozen=True)
class SegmentationResult:
    """Output of :func:`segment_scan`.

    Attributes
    ----------
    skin : (N,) float64 array
        Skin probability of every point, in [0, 1] (0/1 for the graph cut).
    unary : (N,) float64 array
        Unary log-odds of skin.
    signed_distance : (N,) float64 array
        Signed distance of every point to the body (positive outside).
    agreement : (N,) float64 array or None
        Normal agreement ``n . m`` (``|n . m|`` for unoriented normals); None without normals.
    config : SegmentationConfig
        The settings used, with the EM estimates in ``prior_skin, skin_offset, sigma, cloth_offset, cloth_scale``.
    """

    skin: np.ndarray
    unary: np.ndarray
    signed_distance: np.ndarray
    agreement: np.ndarray | None
    config: SegmentationConfig


def body_residuals(points, body_vertices, body_faces, normals=None, oriented: bool = True):
    """Signed distance of scan points to the body and the agreement of normals.

    Parameters
    ----------
    points : (N, 3) float array or tensor
    body_vertices : (V, 3) float array or tensor, a closed outward-oriented surface
    body_faces : (F, 3) integer array or tensor
    normals : (N, 3) float array or None
        Unit scan normals.
    oriented : bool
        False: the normals' signs are arbitrary and ``|n . m|`` is returned.

    Returns
    -------
    signed_distance : (N,) float64 array, positive outside
    agreement : (N,) float64 array or None, ``n_i . m_i`` with ``m_i`` the normal of the closest body face

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from shellfit.fitting.scans import body_residuals
    >>> s = trimesh.creation.icosphere(3)
    >>> d, a = body_residuals(np.array([[0, 0, 1.5], [0, 0, 0.5]]), s.vertices, s.faces, normals=[[0, 0, 1.0]] * 2)
    >>> np.round(d, 2).tolist(), bool((a > 0.99).all())
    ([0.5, -0.5], True)
    """
    import igl

    P = as_points(points, "points")
    V = as_points(body_vertices, "body_vertices")
    F = as_faces(body_faces, len(V), "body_faces")
    out = igl.signed_distance(P, V, F, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    s, tri = np.asarray(out[0], dtype=np.float64).reshape(-1), np.asarray(out[1], dtype=np.int64).reshape(-1)
    if normals is None:
        return s, None
    n = as_points(normals, "normals")
    if n.shape != P.shape:
        raise ValueError(f"normals: expected shape {P.shape} like points, got {n.shape}")
    fn = np.cross(V[F[tri, 1]] - V[F[tri, 0]], V[F[tri, 2]] - V[F[tri, 0]])   # (N, 3)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    a = np.einsum("ij,ij->i", nn, fn)
    return s, (a if oriented else np.abs(a))


def _log_skin_distance(s, sigma):
    return -0.5 * (s / sigma) ** 2 - np.log(sigma * np.sqrt(2 * np.pi))


def _log_cloth_distance(s, sigma, tau, offset=0.0):
    """Log of the shifted exponentially modified Gaussian (module docstring), stable for all ``s``."""
    from scipy.special import log_ndtr

    s = s - offset
    z = (sigma / tau - s / sigma) / np.sqrt(2.0)
    log_erfc = np.log(2.0) + log_ndtr(-np.sqrt(2.0) * z)
    return -np.log(2 * tau) + sigma**2 / (2 * tau**2) - s / tau + log_erfc


def _log_vmf(a, kappa, oriented):
    if kappa == 0:
        return np.full_like(a, np.log(0.5) if oriented else 0.0)
    if oriented:                               # density of a = cos(angle) in [-1, 1]
        return np.log(kappa) - (kappa + np.log1p(-np.exp(-2 * kappa))) + kappa * a
    return np.log(kappa) + np.logaddexp(kappa * a, -kappa * a) - np.log(2.0) - \
        (kappa + np.log1p(-np.exp(-2 * kappa)) - np.log(2.0))      # kappa cosh(kappa a) / sinh(kappa), a in [0, 1]


def unary_log_odds(signed_distance, agreement=None, config: SegmentationConfig = SegmentationConfig(),
                   oriented: bool = True):
    """Unary skin log-odds of the mixture model (module docstring), with the EM update if ``config.adapt``.

    Parameters
    ----------
    signed_distance : (N,) float array
    agreement : (N,) float array or None
    config : SegmentationConfig
    oriented : bool
        Whether ``agreement`` is ``n . m`` (True) or ``|n . m|``.

    Returns
    -------
    log_odds : (N,) float64 array
    config : SegmentationConfig with the estimated ``prior_skin, sigma, cloth_scale``

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import SegmentationConfig, unary_log_odds
    >>> u, _ = unary_log_odds(np.array([0.0, 0.03]), config=SegmentationConfig(adapt=False))
    >>> bool(u[0] > 0 > u[1])                     # on the body: skin; 3 cm out: cloth
    True
    """
    s = np.asarray(signed_distance, dtype=np.float64)
    a = None if agreement is None else np.asarray(agreement, dtype=np.float64)
    if s.ndim != 1 or not np.isfinite(s).all():
        raise ValueError(f"signed_distance: expected a finite (N,) array, got shape {s.shape}")
    if a is not None and a.shape != s.shape:
        raise ValueError(f"agreement: expected shape {s.shape} like signed_distance, got {a.shape}")
    cfg = config

    def odds(c, normals=True):
        x = s - c.skin_offset
        u = _log_skin_distance(x, c.sigma) - _log_cloth_distance(x, c.sigma, c.cloth_scale, c.cloth_offset)
        if a is not None and normals:
            u = u + _log_vmf(a, c.kappa_skin, oriented) - _log_vmf(a, c.kappa_cloth, oriented)
        return u + np.log(c.prior_skin) - np.log1p(-c.prior_skin)

    if cfg.adapt:
        lo, hi = -cfg.skin_offset_bound, cfg.skin_offset_bound
        starts = sorted({float(np.clip(m, lo, hi)) for m in (cfg.skin_offset, np.percentile(s, 5), lo / 2, hi / 2)})
        best = None
        for m0 in starts:                                        # a few starts, keep the likeliest
            c = _em(s, replace(cfg, sigma=cfg.sigma_bounds[0], skin_offset=m0), odds, lo, hi)
            ll = _log_likelihood(s, c)
            if best is None or ll > best[0] + 1e-9:
                best = (ll, c)
        cfg = best[1]
    return odds(cfg), cfg


def _em(s, cfg, odds, lo, hi):
    """EM on the distances (E step without the normal term); starts from the tightest skin class,
    since a wide start lets it swallow a tight garment."""
    for _ in range(cfg.em_iterations):
        q = _sigmoid(odds(cfg, normals=False))                   # E step
        w_s, w_c = q.sum(), (1 - q).sum()
        pi = float(np.clip(w_s / len(s), 0.02, 0.98))          # M step (clipped)
        mu = float(np.clip((q * s).sum() / max(w_s, 1e-12), lo, hi))
        x = s - mu
        sig = float(np.clip(np.sqrt((q * x**2).sum() / max(w_s, 1e-12)), *cfg.sigma_bounds))
        mean = float(((1 - q) * x).sum() / max(w_c, 1e-12))
        var = float(((1 - q) * (x - mean) ** 2).sum() / max(w_c, 1e-12))
        tau = float(np.clip(np.sqrt(max(var - sig**2, 0.0)), *cfg.cloth_scale_bounds))
        cfg = replace(cfg, prior_skin=pi, skin_offset=mu, sigma=sig, cloth_scale=tau,
                      cloth_offset=max(mean - tau, 0.0))
    return cfg


def _log_likelihood(s, c) -> float:
    """Mixture log-likelihood of the distances under ``c``."""
    x = s - c.skin_offset
    return float(np.logaddexp(np.log(c.prior_skin) + _log_skin_distance(x, c.sigma),
                              np.log1p(-c.prior_skin) + _log_cloth_distance(x, c.sigma, c.cloth_scale,
                                                                           c.cloth_offset)).sum())


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def knn_graph(points, k: int = 10) -> sp.csr_matrix:
    """Symmetrised k-nearest-neighbour graph of a point cloud, unit weights, no self loops.

    Parameters
    ----------
    points : (N, 3) float array
        The scan points.
    k : int
        Neighbours of every point before symmetrisation (an edge where either point picked the other).

    Returns
    -------
    (N, N) scipy CSR matrix with ones on the edges

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import knn_graph
    >>> G = knn_graph(np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]]), k=1)
    >>> G.toarray().astype(int).tolist()
    [[0, 1, 0], [1, 0, 1], [0, 1, 0]]
    """
    from scipy.spatial import cKDTree

    P = as_points(points, "points")
    N = len(P)
    kk = int(min(k + 1, N))
    _, idx = cKDTree(P).query(P, k=kk)
    idx = idx.reshape(N, kk)
    rows = np.repeat(np.arange(N), kk)
    cols = idx.ravel()
    keep = rows != cols
    G = sp.coo_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])), shape=(N, N)).tocsr()
    G = G.maximum(G.T)
    G.data[:] = 1.0
    return G


def smooth_labels(unary, graph, weight: float, method: str = "meanfield", iterations: int = 30,
                  damping: float = 0.3) -> np.ndarray:
    """Skin probabilities under the Potts prior ``weight * [x_i != x_j]`` on ``graph``'s edges.

    Parameters
    ----------
    unary : (N,) float array
        Skin log-odds.
    graph : (N, N) sparse matrix, symmetric, edges non-zero
    weight : float
        Potts weight per edge (>= 0).
    method : {"meanfield", "graphcut", "none"}
    iterations : int
    damping : float

    Returns
    -------
    (N,) float64 array in [0, 1]

    Examples
    --------
    >>> import numpy as np, scipy.sparse as sp
    >>> from shellfit.fitting.scans import smooth_labels
    >>> chain = sp.diags([np.ones(4), np.ones(4)], [-1, 1], shape=(5, 5)).tocsr()
    >>> u = np.array([3.0, 3.0, -0.5, 3.0, 3.0])          # one weakly disagreeing point
    >>> smooth_labels(u, chain, 2.0, "graphcut").tolist()
    [1.0, 1.0, 1.0, 1.0, 1.0]
    """
    u = np.asarray(unary, dtype=np.float64)
    if u.ndim != 1 or not np.isfinite(u).all():
        raise ValueError(f"unary: expected a finite (N,) array, got shape {u.shape}")
    if method not in _METHODS:
        raise ValueError(f"method: expected one of {_METHODS}, got {method!r}")
    if weight < 0:
        raise ValueError(f"weight: expected >= 0, got {weight}")
    G = sp.csr_matrix(graph, dtype=np.float64)
    if G.shape != (len(u), len(u)):
        raise ValueError(f"graph: expected shape {(len(u), len(u))}, got {G.shape}")
    if method == "none" or weight == 0:
        return _sigmoid(u)
    if method == "graphcut":
        return _graph_cut(u, G, weight)
    W = G * weight
    q = _sigmoid(u)
    for _ in range(iterations):                       # fixed-point iterations (sequential by nature)
        q = damping * q + (1 - damping) * _sigmoid(u + W @ (2 * q - 1))
    return q


def _graph_cut(u, G, weight, resolution: float = 1e-3):
    """Exact binary MAP by a minimum s-t cut: source side = skin."""
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    N = len(u)
    big = float(max(np.abs(u).max(), weight, 1e-12))
    scale = min(1.0 / resolution, (2**30) / (big * (G.getnnz(axis=1).max() + 2)))
    src, snk = N, N + 1
    Gc = G.tocoo()
    pair = np.rint(weight * scale * Gc.data).astype(np.int64)
    tu = np.rint(np.abs(u) * scale).astype(np.int64)
    pos = u > 0
    # u > 0 (skin likelier): cutting source -> i (labelling i cloth) costs u; else i -> sink costs -u
    rows = np.concatenate([Gc.row, np.full(int(pos.sum()), src), np.flatnonzero(~pos)])
    cols = np.concatenate([Gc.col, np.flatnonzero(pos), np.full(int((~pos).sum()), snk)])
    caps = np.concatenate([pair, tu[pos], tu[~pos]])
    # structurally symmetric (reverse edges with capacity 0), as the residual needs them
    C = sp.coo_matrix((caps, (rows, cols)), shape=(N + 2, N + 2)).tocsr()
    C = (C + sp.coo_matrix((np.zeros(len(caps)), (cols, rows)), shape=(N + 2, N + 2))).tocsr()
    C.data = C.data.astype(np.int32)
    flow = maximum_flow(C, src, snk, method="dinic").flow
    R = (C.astype(np.int64) - flow.astype(np.int64)).tocsr()
    R.data = (R.data > 0).astype(np.int8)
    R.eliminate_zeros()
    reach = breadth_first_order(R, src, directed=True, return_predecessors=False)
    skin = np.zeros(N + 2, dtype=bool)
    skin[reach] = True
    return skin[:N].astype(np.float64)


def segment_scan(points, normals, body_vertices, body_faces, config: SegmentationConfig = SegmentationConfig(),
                 oriented: bool = True, graph=None) -> SegmentationResult:
    """Skin probability of every scan point from the current body (module docstring).

    Parameters
    ----------
    points : (N, 3) float array or tensor
        Scan points (the body's units).
    normals : (N, 3) float array or None
        Unit scan normals; None uses the distances only.
    body_vertices : (V, 3) float array or tensor
        The current body estimate, posed like the scan (closed, outward-oriented).
    body_faces : (F, 3) integer array or tensor
    config : SegmentationConfig
    oriented : bool
        Whether the normals' signs are meaningful (outward); False uses ``|n . m|``.
    graph : (N, N) sparse matrix or None
        Neighbourhood graph of the points (default: :func:`knn_graph` with ``config.neighbours``).

    Returns
    -------
    SegmentationResult
        Skin probability of every point, with the unary terms and the EM estimates behind it.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from shellfit.fitting.scans import segment_scan
    >>> body = trimesh.creation.icosphere(3)
    >>> u = np.random.default_rng(0).normal(size=(2000, 3))
    >>> u /= np.linalg.norm(u, axis=1, keepdims=True)
    >>> cloth = u[:, 2] < 0                                  # the lower half is 2 cm out
    >>> pts = u * np.where(cloth, 1.02, 1.0)[:, None]
    >>> res = segment_scan(pts, u, body.vertices, body.faces)
    >>> float(((res.skin > 0.5) == ~cloth).mean()) > 0.97
    True
    """
    P = as_points(points, "points")
    s, a = body_residuals(P, body_vertices, body_faces, normals=normals, oriented=oriented)
    u, cfg = unary_log_odds(s, a, config, oriented=oriented)
    if cfg.method == "none" or cfg.smoothness == 0:
        q = _sigmoid(u)
    else:
        G = knn_graph(P, cfg.neighbours) if graph is None else graph
        q = smooth_labels(u, G, cfg.smoothness / cfg.neighbours, cfg.method, cfg.iterations, cfg.damping)
    log.debug("segment_scan: %d points, skin %.1f %%, sigma %.4g, cloth_scale %.4g", len(P), 100 * float(q.mean()),
              cfg.sigma, cfg.cloth_scale)
    return SegmentationResult(skin=q, unary=u, signed_distance=s, agreement=a, config=cfg)


class ScanSegmenter:
    """The fitter's segmentation hook: ``segmenter(points, body_vertices, body_faces) -> (N,) skin probability``.

    Normals: when ``scans`` are given, a points array equal to one of their ``points`` (the same
    bytes) uses that scan's oriented normals; any other array (e.g. a subsample) gets PCA normals
    over ``normal_neighbours`` neighbours, used unoriented (``|n . m|``).

    Parameters
    ----------
    config : SegmentationConfig
    scans : sequence of objects with ``.points`` and ``.normals`` (e.g. :class:`~shellfit.fitting.scans.Scan`), optional
    normal_neighbours : int

    Attributes
    ----------
    last : SegmentationResult or None
        The result of the latest call (EM estimates, distances), for reports.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from shellfit.fitting.scans import ScanSegmenter
    >>> body = trimesh.creation.icosphere(3)
    >>> v = body.vertices                                    # the scan: the body's own vertices,
    >>> pts = v * np.where(v[:, 2] < 0, 1.03, 1.0)[:, None]  # the lower half 3 cm out (cloth)
    >>> seg = ScanSegmenter()
    >>> skin = seg(pts, body.vertices, body.faces)
    >>> skin.shape, float(((skin > 0.5) == (v[:, 2] >= 0)).mean()) > 0.97, seg.last.skin is skin
    ((642,), True, True)
    """

    def __init__(self, config: SegmentationConfig = SegmentationConfig(), scans=None, normal_neighbours: int = 12):
        if not isinstance(config, SegmentationConfig):
            raise ValueError(f"config: expected a SegmentationConfig, got {type(config).__name__}")
        self.config = config
        self.normal_neighbours = int(normal_neighbours)
        self._normals = {}
        for sc in scans or ():
            P = np.ascontiguousarray(sc.points, dtype=np.float64)
            self._normals[self._key(P)] = np.asarray(sc.normals, dtype=np.float64)
        self.last = None

    @staticmethod
    def _key(P: np.ndarray) -> bytes:
        return hashlib.blake2b(P.tobytes(), digest_size=16).digest() + str(P.shape).encode()

    def __call__(self, points, body_vertices, body_faces) -> np.ndarray:
        from .normals import pca_normals

        P = as_points(points, "points")
        n = self._normals.get(self._key(P))
        oriented = n is not None
        if n is None:
            n = pca_normals(P, k=min(self.normal_neighbours, len(P))) if len(P) >= 3 else None
        self.last = segment_scan(P, n, body_vertices, body_faces, self.config, oriented=oriented)
        return self.last.skin

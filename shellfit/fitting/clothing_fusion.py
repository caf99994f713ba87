r"""Free-form alignments, unposing, the fusion scan and the canonical shape fit of the
shape-under-clothing pipeline (Zhang, Pujades, Black, Pons-Moll, CVPR 2017).

Alignment of a frame: the posed body ``v`` plus per-vertex offsets ``E`` minimising

.. math::
    \sum_p w_p |c_p(v + E) - p|^2 + \lambda_r \sum_i w_i |v_i + E_i - q_i|^2
    + \lambda_L |L E|^2 + \lambda_0 |E|^2

(``c_p`` the closest surface point of scan point ``p``, ``q_i`` the scan point nearest to vertex
``i``, Geman–McClure IRLS weights ``w``, ``L`` the uniform graph Laplacian), a sparse linear
solve per ICP round. The offsets are unposed exactly through each vertex's blended map,
``D_i = M_i^{-1} E_i``, and the canonical alignment is ``\bar v_i + D_i``; the fusion scan is the
union over frames of the canonical alignment vertices that have scan data nearby, labelled skin or
cloth by their nearest scan points (or, ``source="points"``, the scan points themselves unposed
with the blended map interpolated at their closest body point).

Canonical shape: the shape parameters ``z`` of the rest body ``T(z)`` minimise

.. math::
    \frac{\lambda_s}{|S|} \sum_{x \in S} \rho_{\sigma_s}(d(x, T(z)))
    + \frac{\lambda_c}{|C|} \sum_{x \in C} c_{\sigma_c}(s(x, T(z))) + \lambda_z |z|^2

(skin points ``S`` on the body, cloth points ``C`` by :func:`~shellfit.fitting.clothing_body.cloth_penalty`
of their signed distance), by Levenberg–Marquardt with the correspondences re-found each iteration.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from shellfit.fitting.clothing_body import SkinnedBody, _cloth_weight, _gm, cloth_penalty, surface_query

__all__ = ["uniform_laplacian", "freeform_offsets", "fusion_points", "fit_canonical_shape"]


def uniform_laplacian(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """Uniform graph Laplacian ``(L x)_i = x_i - mean_{j ~ i} x_j`` as a sparse ``(V, V)`` matrix."""
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices)).tocsr()
    A.data[:] = 1.0                                         # duplicates -> 1
    deg = np.asarray(A.sum(1)).reshape(-1)
    Dinv = sp.diags(1.0 / np.maximum(deg, 1))
    return (sp.eye(num_vertices) - Dinv @ A).tocsr()


def freeform_offsets(verts: np.ndarray, faces: np.ndarray, points: np.ndarray, rounds: int = 3,
                     sigma: float = 0.02, reverse: float = 0.5, laplacian: float = 2.0, damping: float = 1e-3,
                     lap: sp.csr_matrix | None = None) -> np.ndarray:
    """Per-vertex offsets ``E (V, 3)`` aligning the mesh ``verts + E`` to scan ``points``.

    Parameters
    ----------
    verts : (V, 3) float64 array
        The posed body.
    faces : (F, 3) int array
    points : (N, 3) float64 array
    rounds : int
        ICP rounds (correspondences re-found on ``verts + E``).
    sigma : float
        Geman–McClure scale of both data terms.
    reverse, laplacian, damping : float
        ``lambda_r`` (relative to the per-point data weight, times ``N / V``), ``lambda_L``,
        ``lambda_0`` (per vertex).
    lap : sparse (V, V) or None
        Precomputed :func:`uniform_laplacian`.

    Returns
    -------
    (V, 3) float64 array
    """
    from scipy.sparse.linalg import factorized
    from scipy.spatial import cKDTree
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points: expected shape (N > 0, 3), got {points.shape}")
    V, N = len(verts), len(points)
    if lap is None:
        lap = uniform_laplacian(faces, V)
    LtL = (lap.T @ lap).tocsr()
    tree = cKDTree(points)
    E = np.zeros_like(verts)
    scale = N / V
    for _ in range(rounds):
        x = verts + E
        s, face, bary, _ = surface_query(points, x, faces)
        _, wp = _gm(s, sigma)
        tri = faces[face]
        B = sp.csr_matrix((bary.reshape(-1), (np.repeat(np.arange(N), 3), tri.reshape(-1))), shape=(N, V))
        d, j = tree.query(x)
        _, wv = _gm(d, sigma)
        wv = reverse * scale * wv
        BtW = B.T.multiply(wp[None, :]).tocsr()
        A = BtW @ B + sp.diags(wv) + laplacian * scale * LtL + damping * scale * sp.eye(V)
        rhs = BtW @ (points - B @ verts) + wv[:, None] * (points[j] - verts)
        solve = factorized(A.tocsc())
        E = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
    return E


def fusion_points(body: SkinnedBody, rest_v: torch.Tensor, posed: dict, E: np.ndarray, points: np.ndarray,
                  labels: np.ndarray, source: str = "alignments", radius: float = 0.015):
    """Canonical (unposed) points of one frame for the fusion scan.

    Parameters
    ----------
    body : SkinnedBody
    rest_v : (V, 3) float64 tensor
        Rest vertices of the shape used for the frame's pose.
    posed : dict
        :meth:`SkinnedBody.pose` output (``verts``, ``M``, ``b``).
    E : (V, 3) float64 array
        Posed free-form offsets (:func:`freeform_offsets`).
    points : (N, 3) float64 array
    labels : (N,) int array
    source : {"alignments", "points"}
    radius : float
        Alignment vertices with no scan point within ``radius`` are dropped (holes).

    Returns
    -------
    x : (K, 3) float64 array
    lab : (K,) int array
    """
    from scipy.spatial import cKDTree

    from shellfit.fitting.clothing_body import unpose_points
    M, b = posed["M"], posed["b"]
    v = posed["verts"].numpy()
    if source == "alignments":
        a = v + E
        d, j = cKDTree(points).query(a)
        keep = d < radius
        D = torch.linalg.solve(M, torch.from_numpy(E)[..., None])[..., 0].numpy()
        return (rest_v.numpy() + D)[keep], np.asarray(labels)[j[keep]]
    if source != "points":
        raise ValueError(f"source: expected 'alignments' or 'points', got {source!r}")
    _, face, bary, _ = surface_query(points, v + E, body.faces_np)
    tri = torch.from_numpy(body.faces_np[face])
    bt = torch.from_numpy(bary)
    Mp = (M[tri] * bt[:, :, None, None]).sum(1)
    bp = (b[tri] * bt[:, :, None]).sum(1)
    return unpose_points(torch.from_numpy(points), Mp, bp).numpy(), np.asarray(labels)


def _shape_cost(body, z, points, labels, sigma_skin, sigma_cloth, skin, cloth, shape_prior):
    pts = np.ascontiguousarray(points, dtype=np.float64)
    isskin = np.asarray(labels).reshape(-1) == 0
    ns, nc = max(int(isskin.sum()), 1), max(int((~isskin).sum()), 1)
    s = surface_query(pts, body.rest(z)[0].numpy(), body.faces_np)[0]
    c = skin * float(_gm(s[isskin], sigma_skin)[0].sum()) / ns
    c += cloth * float(cloth_penalty(torch.from_numpy(s[~isskin]), sigma_cloth).sum()) / nc
    return c + shape_prior * float((z ** 2).sum())


def fit_canonical_shape(body: SkinnedBody, z: torch.Tensor, points: np.ndarray, labels: np.ndarray,
                        sigma_skin: float = 0.01, sigma_cloth: float = 0.01, skin: float = 1.0, cloth: float = 1.0,
                        shape_prior: float = 1e-7, iterations: int = 15, lam: float = 1e-3, starts: int = 32,
                        keep: int = 3, seed: int = 0) -> torch.Tensor:
    """Shape parameters ``z`` of the rest body fitted to the fusion scan (see the module docstring).

    Parameters
    ----------
    body : SkinnedBody
    z : (P,) float64 tensor
        Initial shape.
    points : (K, 3) float64 array
        Canonical fusion points.
    labels : (K,) int array
        0 skin, 1 cloth.

    starts, keep : int
        Multi-start: the cost is evaluated at ``z`` and ``starts`` seeded random shapes (Anny:
        phenotypes uniform in [0.1, 0.9]; else betas ~ N(0, 1)) on a subsample, and LM runs from
        the best ``keep`` (the shape space is not convex: LM from one start stalls).
    seed : int

    Returns
    -------
    (P,) float64 tensor
    """
    if starts > 0:
        rng = np.random.default_rng(seed)
        cand = [z]
        for _ in range(starts):
            u = rng.uniform(0.1, 0.9, z.numel()) if body.anny else rng.standard_normal(z.numel())
            cand.append(torch.from_numpy(np.log(u / (1 - u)) if body.anny else u))
        sub = rng.choice(len(points), min(len(points), 2000), replace=False)
        costs = [_shape_cost(body, c, points[sub], np.asarray(labels)[sub], sigma_skin, sigma_cloth, skin, cloth,
                             shape_prior) for c in cand]
        best = [cand[i] for i in np.argsort(costs)[:keep]]
        outs = [fit_canonical_shape(body, c, points, labels, sigma_skin, sigma_cloth, skin, cloth, shape_prior,
                                    iterations, lam, starts=0) for c in best]
        full = [_shape_cost(body, c, points, labels, sigma_skin, sigma_cloth, skin, cloth, shape_prior) for c in outs]
        return outs[int(np.argmin(full))]
    pts = np.ascontiguousarray(points, dtype=np.float64)
    isskin = np.asarray(labels).reshape(-1) == 0

    def evaluate(z_):
        rv = body.rest(z_)[0].numpy()
        s, face, bary, n = surface_query(pts, rv, body.faces_np)
        lamw, rho, w = skin_cloth_terms(s, isskin, sigma_skin, sigma_cloth, skin, cloth)
        c = float((lamw * rho).sum()) + shape_prior * float((z_ ** 2).sum())
        return c, (s, face, bary, n, lamw * w)

    cost, (s, face, bary, n, w) = evaluate(z)
    P = z.numel()
    for _ in range(iterations):
        Js = distance_jacobian(bary, face, n, body.rest_jacobian(z).numpy(), body.faces_np)  # (K, P)
        H = Js.T @ (w[:, None] * Js) + shape_prior * np.eye(P)
        g = Js.T @ (w * s) + shape_prior * z.numpy()
        z, cost, extra, lam, step = lm_shape_step(H, g, z, cost, lam, evaluate)
        if extra is None or np.abs(step).max() < 1e-6:
            break
        s, face, bary, n, w = extra
    return z


def skin_cloth_terms(s: np.ndarray, isskin: np.ndarray, sigma_skin: float, sigma_cloth: float, skin: float,
                     cloth: float):
    """Per-point weights, penalties and IRLS weights of the skin / cloth data terms.

    ``s (K,)`` signed distances of scan points to the body, ``isskin (K,)`` their labels. Skin
    points: Geman–McClure of ``s`` (scale ``sigma_skin``); cloth points: :func:`cloth_penalty`
    (quadratic inside, Geman–McClure outside). Returns ``(lam, rho, w)``: the term weights
    (``skin`` / ``cloth`` over the number of points of the kind), the penalties and their
    Gauss–Newton weights (``rho ~ w s^2`` locally)."""
    ns, nc = max(int(isskin.sum()), 1), max(int((~isskin).sum()), 1)
    lam = np.where(isskin, skin / ns, cloth / nc)
    rho, w = np.empty_like(s), np.empty_like(s)
    rho[isskin], w[isskin] = _gm(s[isskin], sigma_skin)
    sc = s[~isskin]
    rho[~isskin] = cloth_penalty(torch.from_numpy(sc), sigma_cloth).numpy()
    w[~isskin] = _cloth_weight(sc, sigma_cloth)
    return lam, rho, w


def distance_jacobian(bary: np.ndarray, face: np.ndarray, normals: np.ndarray, J: np.ndarray,
                      faces: np.ndarray) -> np.ndarray:
    """``(K, P)`` derivative of the point-to-surface signed distances (closest points on faces
    ``face`` with barycentric ``bary``, surface normals ``normals``) with respect to ``P`` shape
    parameters, from the vertex Jacobian ``J (V, 3, P)``; the closest points move with the surface."""
    Jp = np.einsum("nk,nkap->nap", bary, J[faces[face]])
    return -np.einsum("nap,na->np", Jp, normals)


def lm_shape_step(H: np.ndarray, g: np.ndarray, z: torch.Tensor, cost: float, lam: float, evaluate):
    """One Levenberg–Marquardt step on shape parameters ``z``: solve ``(H + lam diag(H)) d = -g``,
    raise ``lam`` (x 5, at most 6 tries) while a coordinate moves by more than 0.5 or ``evaluate``
    (``z -> (cost, extra)``) does not decrease, lower it (/ 3) on success.

    Returns ``(z, cost, extra, lam, step)``; ``extra`` is ``None`` when no step was accepted."""
    step = np.zeros_like(g)
    for _ in range(6):
        step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
        if np.abs(step).max() > 0.5:
            lam *= 5
            continue
        z1 = z + torch.from_numpy(step)
        c1, e1 = evaluate(z1)
        if np.isfinite(c1) and c1 < cost:
            return z1, c1, e1, max(lam / 3, 1e-8), step
        lam *= 5
    return z, cost, None, lam, step

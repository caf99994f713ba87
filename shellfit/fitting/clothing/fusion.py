r"""Free-form alignments, unposing, the fusion scan and the shape fits of the shape-under-clothing
pipeline.

Alignment of a frame: the posed body ``v`` plus per-vertex offsets ``E`` minimising

.. math::
    \sum_p w_p |c_p(v + E) - p|^2 + \lambda_r \sum_i w_i |v_i + E_i - q_i|^2
    + \lambda_L |L E|^2 + \lambda_0 |E|^2

(``c_p`` the closest surface point of scan point ``p``, ``q_i`` the scan point nearest to vertex
``i``, Geman–McClure IRLS weights ``w`` from the engine's :class:`~shellfit.fitting.engine.Robust`,
``L`` the uniform graph Laplacian): a *linear* sparse least-squares problem per ICP round (``3 V``
unknowns, solved by a sparse factorisation; not a Levenberg–Marquardt loop). The offsets are
unposed exactly through each vertex's blended map.

Shape fits (:func:`fit_shape`): the shape parameters ``z`` minimise the skin and cloth terms of
scan points against the body in fixed poses (the canonical fusion scan in the rest pose, or all
frames in their posed spaces) plus ``lambda_z |z|^2`` — an engine problem over the shared ``shape``
block, multi-started (the shape space is not convex).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from shellfit.fitting.clothing.body import SkinnedBody, surface_query, unpose_points
from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem, Surface
from shellfit.fitting.engine import LMConfig, Robust, solve_least_squares

__all__ = ["uniform_laplacian", "freeform_offsets", "fusion_points", "fit_shape", "fit_canonical_shape",
           "random_shapes"]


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


def _gm_weight(d: np.ndarray, sigma: float) -> np.ndarray:
    return Robust("gm", sigma).weight(torch.from_numpy(np.asarray(d, dtype=np.float64)) ** 2).numpy()


def freeform_offsets(verts: np.ndarray, faces: np.ndarray, points: np.ndarray, rounds: int = 3,
                     sigma: float = 0.02, reverse: float = 0.5, laplacian: float = 2.0, damping: float = 1e-3,
                     lap: sp.csr_matrix | None = None) -> np.ndarray:
    """Per-vertex offsets ``E (V, 3)`` aligning the mesh ``verts + E`` to scan ``points`` (module docstring).

    Parameters
    ----------
    verts : (V, 3) float64 array
        The posed body the offsets start from (metres).
    faces : (F, 3) int array
        Its triangles (the Laplacian's connectivity when ``lap`` is None).
    points : (N, 3) float64 array
        The frame's scan points, skin and cloth alike.
    rounds : int
        ICP rounds (correspondences re-found on ``verts + E``).
    sigma : float
        Geman–McClure scale of both data terms.
    reverse, laplacian, damping : float
        ``lambda_r`` (relative to the per-point data weight, times ``N / V``), ``lambda_L``,
        ``lambda_0`` (per vertex).
    lap : sparse (V, V) or None
        Precomputed :func:`uniform_laplacian`.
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
        wp = _gm_weight(s, sigma)
        tri = faces[face]
        B = sp.csr_matrix((bary.reshape(-1), (np.repeat(np.arange(N), 3), tri.reshape(-1))), shape=(N, V))
        d, j = tree.query(x)
        wv = reverse * scale * _gm_weight(d, sigma)
        BtW = B.T.multiply(wp[None, :]).tocsr()
        A = BtW @ B + sp.diags(wv) + laplacian * scale * LtL + damping * scale * sp.eye(V)
        rhs = BtW @ (points - B @ verts) + wv[:, None] * (points[j] - verts)
        solve = factorized(A.tocsc())
        E = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
    return E


def fusion_points(body: SkinnedBody, rest_v: torch.Tensor, posed: dict, E: np.ndarray, points: np.ndarray,
                  labels: np.ndarray, source: str = "alignments", radius: float = 0.015):
    """Canonical (unposed) points of one frame for the fusion scan.

    ``posed``: :meth:`SkinnedBody.pose` output; ``E``: posed free-form offsets; ``source``:
    ``"alignments"`` (the unposed alignment vertices with a scan point within ``radius``) or
    ``"points"`` (the scan points unposed with the blended map at their closest alignment point).
    Returns ``x (K, 3)`` and labels ``(K,)``.
    """
    from scipy.spatial import cKDTree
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


def random_shapes(body: SkinnedBody, rng: np.random.Generator, n: int, like: torch.Tensor) -> list:
    """``n`` seeded random shapes (Anny: phenotypes uniform in [0.1, 0.9] as logits; else betas ~ N(0, 1))."""
    out = []
    for _ in range(n):
        u = rng.uniform(0.1, 0.9, like.numel()) if body.anny else rng.standard_normal(like.numel())
        out.append(torch.from_numpy(np.log(u / (1 - u)) if body.anny else u).to(like.dtype))
    return out


def _shape_problem(body, frames: ScanFrames, z, R, transl, sigma_skin, sigma_cloth, skin, cloth, shape_prior):
    T = len(frames)
    surf = Surface("naked", mode="cloth", sigma_skin=sigma_skin, sigma_cloth=sigma_cloth, skin=skin / T,
                   cloth=cloth / T)
    cols = torch.zeros(0, dtype=torch.long)
    pose = PoseTerms(torch.zeros(0, dtype=torch.float64), shape_prior=shape_prior)
    return SequenceProblem(body, frames, R, transl, z, cols, [surf], None, pose, free=("shape",))


def fit_shape(body: SkinnedBody, frames: ScanFrames, z: torch.Tensor, R: torch.Tensor, transl: torch.Tensor,
              sigma_skin: float = 0.01, sigma_cloth: float = 0.0015, skin: float = 1.0, cloth: float = 1.0,
              shape_prior: float = 1e-7, iterations: int = 15, starts: int = 32, keep: int = 3, seed: int = 0,
              subsample: int = 400, lam: float = 1e-3) -> torch.Tensor:
    r"""Shape ``z`` fitted to scan points of frames in fixed poses:

    .. math::
        \frac{1}{T} \sum_f \Big[ \frac{\lambda_s}{|S_f|} \sum_{x \in S_f} \rho_{\sigma_s}(d(x, B_f(z)))
        + \frac{\lambda_c}{|C_f|} \sum_{x \in C_f} c_{\sigma_c}(s(x, B_f(z))) \Big] + \lambda_z |z|^2

    ``B_f(z)`` the body of shape ``z`` in frame ``f``'s pose (its joints move with ``z``; identity
    rotations and zero translation give the rest pose). Multi-start: the objective is evaluated at
    ``z`` and ``starts`` seeded random shapes on ``subsample`` points per frame and the engine runs
    from the best ``keep`` (and ``z``); the lowest full objective wins.

    Parameters
    ----------
    frames : ScanFrames
    z : (P,) tensor
    R : (T, J, 3, 3) tensor
    transl : (T, 3) tensor

    Returns
    -------
    (P,) float64 tensor
    """
    args = (sigma_skin, sigma_cloth, skin, cloth, shape_prior)
    cands = [z]
    if starts > 0:
        rng = np.random.default_rng(seed)
        cands += random_shapes(body, rng, starts, z)
        subs = [np.sort(rng.choice(len(p), min(len(p), subsample), replace=False)) for p in frames.points]
        small = ScanFrames([p[i] for p, i in zip(frames.points, subs)],
                           [lab[i] for lab, i in zip(frames.labels, subs)])
        sp = _shape_problem(body, small, z, R, transl, *args)
        vals = sp.problem.values()
        costs = [float(sp.problem.cost({**vals, "shape": c})[0]) for c in cands]
        order = list(np.argsort(costs)[:keep])
        if 0 not in order:
            order.append(0)
        cands = [cands[i] for i in order]
    best = None
    for c in cands:
        sp = _shape_problem(body, frames, c, R, transl, *args)
        res = solve_least_squares(sp.problem, ["shape"], LMConfig(iterations=iterations, lam=lam, ftol=1e-8))
        if best is None or res.cost < best[0]:
            best = (res.cost, res.values["shape"].clone())
    return best[1]


def fit_canonical_shape(body: SkinnedBody, z: torch.Tensor, points: np.ndarray, labels: np.ndarray,
                        sigma_skin: float = 0.01, sigma_cloth: float = 0.01, skin: float = 1.0, cloth: float = 1.0,
                        shape_prior: float = 1e-7, iterations: int = 15, starts: int = 32, keep: int = 3,
                        seed: int = 0) -> torch.Tensor:
    """Shape of the rest body fitted to the canonical fusion scan ``points (K, 3)`` with labels
    ``(K,)`` (0 skin): :func:`fit_shape` with one frame in the rest pose (2000-point subsample for the
    multi-start)."""
    J = body.model.num_joints
    R = torch.eye(3, dtype=torch.float64).expand(1, J, 3, 3).clone()
    frames = ScanFrames([points], [labels])
    return fit_shape(body, frames, z, R, torch.zeros(1, 3, dtype=torch.float64), sigma_skin, sigma_cloth, skin,
                     cloth, shape_prior, iterations, starts, keep, seed, subsample=2000)

"""Ground-truth-free quality of point-to-point maps and per-shape selection among several
cycle-consistent networks.

For a map ``T: M_i -> M_j`` the pulled-back coordinates ``X = V_j[T]`` are functions on ``M_i``;
their Dirichlet energy :math:`\\operatorname{tr}(X^\\top W_i X)` (``W_i`` the cotangent stiffness)
equals twice the area of ``M_j`` for an isometric, continuous map (the Dirichlet energy of an
isometric immersion), and grows where the map tears the surface (a swapped hand, a flipped
limb). The *Dirichlet ratio* divides it by the same energy of ``M_j``'s own coordinates, so that
good maps score ~1 whatever the pose and the meshing, and discontinuous ones score higher.

Several networks refined from different initialisations share the reference's latent basis
(``Y_ref = I``), so their maps can be mixed shape by shape: :func:`select_per_shape` keeps, for
every shape, the candidate ``Y_i`` whose maps to and from the others have the lowest Dirichlet
ratio (greedy block-coordinate descent); any mix is still cycle-consistent by construction (``C_ij = Y_j Y_i^T``).
"""
from __future__ import annotations

import logging

import numpy as np

from .groupwise import FunctionalMapNetwork
from .laplacian import LBBasis
from .p2p import nearest_neighbors_both

__all__ = ["dirichlet_ratio", "vertex_normals", "orientation_signs", "reversed_fraction", "select_per_shape"]

log = logging.getLogger(__name__)


def dirichlet_ratio(basis_i: LBBasis, basis_j: LBBasis, p2p_ij) -> float:
    """Dirichlet energy of ``M_j``'s coordinates pulled back to ``M_i`` by ``p2p_ij (V_i,)``, divided by
    the Dirichlet energy of ``M_j``'s coordinates on ``M_j`` (1 for the identity map)."""
    p = np.asarray(p2p_ij)
    if p.shape != (basis_i.num_verts,):
        raise ValueError(f"p2p_ij: expected shape ({basis_i.num_verts},), got {p.shape}")
    X = basis_j.verts[p]
    den = float(np.einsum("vc,vc->", basis_j.verts, basis_j.stiff @ basis_j.verts))
    return float(np.einsum("vc,vc->", X, basis_i.stiff @ X)) / max(den, 1e-300)


def vertex_normals(verts, faces) -> np.ndarray:
    """Unit area-weighted vertex normals ``(V, 3)`` (the faces' winding gives the side)."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = twice the area
    n = np.zeros_like(v)
    for c in range(3):
        np.add.at(n, f[:, c], fn)
    nrm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(nrm > 0, nrm, 1.0)


def orientation_signs(basis_i: LBBasis, basis_j: LBBasis, p2p_ij, delta: float | None = None,
                      rows=None) -> np.ndarray:
    """Local orientation of the point map ``p2p_ij (V_i,)`` at vertices of ``M_i`` -> ``(len(rows),)`` in [-1, 1].

    At a vertex ``x`` with unit normal ``n_i`` and tangent frame ``(e_1, e_2)``, ``e_1 x e_2 = n_i``, the
    vertices ``y_a`` of ``M_i`` nearest to ``x + delta e_a`` are mapped with ``x``; the value is the sine of
    the angle of the image triangle ``(T x, T y_1, T y_2)`` about the target normal ``n_j(T x)``:
    ``+1`` where the map keeps the orientation (the surfaces' own, given by their winding), ``-1`` where it
    reverses it (a mirrored limb), ~0 where the image is degenerate. ``delta`` (default ``0.03
    sqrt(area_i)``) should exceed the map's vertex-scale jitter. Invariant to rigid motions and
    vertex numbering of either mesh; reflecting one mesh (with its winding reversed, so that its normals stay
    outward) flips the sign.
    """
    p = np.asarray(p2p_ij, dtype=np.int64)
    if p.shape != (basis_i.num_verts,):
        raise ValueError(f"p2p_ij: expected shape ({basis_i.num_verts},), got {p.shape}")
    if p.size and (p.min() < 0 or p.max() >= basis_j.num_verts):
        raise ValueError(f"p2p_ij: indices must lie in [0, {basis_j.num_verts})")
    rows, y1, y2 = _frame(basis_i, delta, rows)
    return _signs(basis_j.verts, vertex_normals(basis_j.verts, basis_j.faces), p, rows, y1, y2)


def _frame(basis_i: LBBasis, delta, rows=None) -> tuple:
    """The map-independent part of :func:`orientation_signs` on ``M_i``: ``(rows, y1, y2)``, the vertices
    nearest to ``x + delta e_1`` and ``x + delta e_2`` for the vertices ``x`` in ``rows``."""
    from scipy.spatial import cKDTree

    vi = basis_i.verts
    d = 0.03 * np.sqrt(basis_i.area) if delta is None else float(delta)
    if not d > 0:
        raise ValueError(f"delta: expected a positive length, got {delta}")
    rows = np.arange(len(vi)) if rows is None else np.asarray(rows, dtype=np.int64)
    ni = vertex_normals(vi, basis_i.faces)[rows]
    a = np.where(np.abs(ni[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = np.cross(ni, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(ni, e1)
    x = vi[rows]
    _, y = cKDTree(vi).query(np.concatenate([x + d * e1, x + d * e2]))
    return rows, y[: len(rows)], y[len(rows):]


def _signs(vj, nj, p, rows, y1, y2) -> np.ndarray:
    """Sine of the image triangle's angle about the target normal (see :func:`orientation_signs`)."""
    P0, P1, P2 = vj[p[rows]], vj[p[y1]], vj[p[y2]]
    u, w = P1 - P0, P2 - P0
    den = np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1)
    s = np.einsum("vc,vc->v", np.cross(u, w), nj[p[rows]])
    return np.where(den > 0, s / np.where(den > 0, den, 1.0), 0.0)


def reversed_fraction(basis_i: LBBasis, basis_j: LBBasis, p2p_ij, n_smooth: int = 30,
                      delta: float | None = None) -> float:
    """Fraction of the area of ``M_i`` where the point map ``p2p_ij`` reverses the orientation: the
    :func:`orientation_signs`, low-pass filtered on the first ``n_smooth`` eigenfunctions of ``M_i``
    (removes the vertex-scale noise of nearest-neighbour maps), negative. 0 for an orientation-preserving
    map, 1 for a mirror image, in between for a map with mirrored parts (e.g. swapped legs)."""
    return _smoothed_negative_area(basis_i, orientation_signs(basis_i, basis_j, p2p_ij, delta), n_smooth)


def _smoothed_negative_area(basis_i: LBBasis, s: np.ndarray, n_smooth: int) -> float:
    k = max(1, min(int(n_smooth), basis_i.k))
    sm = basis_i.decode(basis_i.project(s[:, None], k))[:, 0]
    m = basis_i.mass.diagonal() if hasattr(basis_i.mass, "diagonal") else np.full(len(s), 1.0)
    return float(m[sm < 0].sum() / m.sum())


def _pair_score(bases, i, j, Ei, Ej, w_orient: float = 0.0, frames: dict | None = None) -> float:
    """Two-way Dirichlet ratio of the nearest-neighbour maps between embeddings ``Ei`` and ``Ej``, times
    ``1 + w_orient * r`` with ``r`` their two-way :func:`reversed_fraction` (when ``w_orient > 0``).
    ``frames``: a dict filled with the map-independent parts of the orientation check per shape (reused
    by later calls; same values)."""
    t_ij, t_ji = nearest_neighbors_both(Ei, Ej)
    d = 0.5 * (dirichlet_ratio(bases[i], bases[j], t_ij) + dirichlet_ratio(bases[j], bases[i], t_ji))
    if w_orient > 0:
        frames = {} if frames is None else frames
        for a in (i, j):
            if a not in frames:
                frames[a] = (_frame(bases[a], None), vertex_normals(bases[a].verts, bases[a].faces))
        r = 0.0
        for a, b, t in ((i, j, t_ij), (j, i, t_ji)):
            s = _signs(bases[b].verts, frames[b][1], t, *frames[a][0])
            r += 0.5 * _smoothed_negative_area(bases[a], s, 30)
        d *= 1.0 + w_orient * r
    return d


def select_per_shape(nets: list, n_dims: int | None = None, n_sweeps: int = 2, same_tol: float = 0.1,
                     pairs: list | None = None, w_orient: float = 0.0, frames: dict | None = None) -> tuple:
    """Mix several networks shape by shape, minimising the Dirichlet ratio of the maps.

    Starts from ``nets[0]`` (the primary run); then, in up to ``n_sweeps`` sweeps over the non-reference
    shapes, replaces ``Y_i`` by the candidate (from any network) with the lowest mean two-way ratio (maps to and from
    every other shape, as currently chosen). Candidates whose leading ``n_dims x n_dims`` block differs
    from the current one by less than ``same_tol`` in relative Frobenius norm (the block of an orthogonal
    matrix has norm ~``sqrt(n_dims)``) are the same solution and skipped.

    Parameters
    ----------
    nets : list of FunctionalMapNetwork, same bases, reference and size ``K`` (orthogonal or not: the mix is
        orthogonal when every chosen ``Y_i`` comes from an orthogonal network)
    n_dims : int, optional, leading latent dimensions used for the nearest-neighbour maps and the
        comparison of candidates (default all)
    n_sweeps : int
    same_tol : float
    pairs : list of unordered pairs ``(i, j)`` or None, the pairs whose maps are scored (default all pairs;
        a sparse graph such as :func:`.refine.pair_graph` keeps the cost linear in the number of shapes)
    w_orient : float, each pair's Dirichlet ratio is multiplied by ``1 + w_orient * r``, ``r`` the two-way
        :func:`reversed_fraction` of its maps: a map with mirrored parts (legs, arms) is continuous almost
        everywhere, so its Dirichlet ratio hardly shows it, but it reverses the orientation there
    frames : dict or None, the map-independent parts of the orientation check per shape (they depend on the
        meshes only): a dict passed to several selections on the same bases is filled once and reused (same
        values); None: computed for this call

    Returns
    -------
    net : FunctionalMapNetwork, the mixed network
    choice : (N,) int array, index of the network each shape's ``Y_i`` comes from
    """
    if not nets:
        raise ValueError("nets: expected at least one network")
    ref, K, bases = nets[0].reference, nets[0].k, nets[0].bases
    for m in nets[1:]:
        if m.reference != ref or m.k != K or len(m.bases) != len(bases):
            raise ValueError("nets: expected networks with the same reference, size and shapes")
    n = len(bases)
    nbrs = {i: [j for j in range(n) if j != i] for i in range(n)}
    if pairs is not None:
        nbrs = {i: [] for i in range(n)}
        for a, b in pairs:
            if a != b:
                nbrs[a].append(b)
                nbrs[b].append(a)
    choice = np.zeros(n, dtype=np.int64)
    if len(nets) == 1:
        return nets[0], choice
    d = K if n_dims is None else max(1, min(int(n_dims), K))

    def same(r, c, i):
        return np.linalg.norm(nets[r].Y[i][:d, :d] - nets[c].Y[i][:d, :d]) < same_tol * np.sqrt(d)

    emb = {}

    def E(i, r):
        if (i, r) not in emb:
            emb[(i, r)] = bases[i].evecs[:, :K] @ nets[r].Y[i][:, :d]
        return emb[(i, r)]

    cache = {}
    frames = {} if frames is None else frames

    def score(i, r, j, c):
        key = (i, r, j, c) if i < j else (j, c, i, r)
        if key not in cache:
            cache[key] = _pair_score(bases, key[0], key[2], E(key[0], key[1]), E(key[2], key[3]), w_orient, frames)
        return cache[key]

    for _ in range(n_sweeps):
        changed = False
        for i in range(n):
            if i == ref:
                continue
            scores = []
            for r in range(len(nets)):
                if r != choice[i] and same(r, choice[i], i):
                    scores.append(np.inf)
                    continue
                scores.append(np.mean([score(i, r, j, choice[j]) for j in nbrs[i]]) if nbrs[i] else np.inf)
            r = int(np.argmin(scores))
            if r != choice[i] and scores[r] < scores[choice[i]]:
                choice[i], changed = r, True
        if not changed:
            break
    log.info("per-shape selection: choice %s (%d pair scores)", choice, len(cache))
    Y = np.stack([nets[c].Y[i] for i, c in enumerate(choice)])
    return FunctionalMapNetwork(bases, Y, ref, orthogonal=all(nets[c].orthogonal for c in set(choice.tolist()))), choice

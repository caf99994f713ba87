"""Benchmark family for groupwise correspondence: N different people from the bundled body model
(:meth:`shellfit.body.BodyModel.default`, Anny low resolution), each remeshed independently, some with
holes and noise, with ground truth through the body model's surface.

Each body ``b`` draws (from one seeded generator):

- a phenotype: gender alternating female / male (``gender`` in [0, 0.25] or [0.75, 1]), ``age``
  uniform in [0.15, 0.9] (about a 1.0 m child to an elderly adult; 0.5 is a young adult), ``muscle``,
  ``weight``, ``height`` and ``proportions`` uniform in [0.2, 0.8];
- a pose: one of :data:`POSE_CLASSES` (cycled so that every class appears: ``'crossed_arms'``,
  ``'sitting'``, ``'walking'``, ``'arms_raised'``, ``'reaching'``, ``'a_pose'``), each limb direction
  perturbed by ~0.15 rad, plus random spine / neck rotations and a random heading;
- a vertex count uniform in ``vertex_range`` (default 3k-10k).

Remeshing: the rest-pose body mesh (1229 vertices) is Loop-subdivided three times (78k vertices,
shared topology for all bodies), decimated with quadric error metrics (``fast-simplification``) to
its own vertex count, and its vertices shuffled; every remeshed vertex is located on the subdivided
rest surface (face + barycentric coordinates) and posed by evaluating that point on the subdivided
*posed* surface. Locating in the rest pose avoids the ambiguity where posed limbs touch. The true
match of a vertex of shape ``i`` on shape ``j`` is the vertex of ``j`` nearest to the point with the
same face and barycentric coordinates on subdivided posed body ``j``
(:class:`shellfit.correspondence.TestCollection`).

A ``hole_fraction`` of the shapes lose 1-3 discs of faces (radius 1.5-3 % of ``sqrt(area)``, a few
centimetres on an adult); a ``noise_fraction`` get Gaussian displacements along the vertex normals
(standard deviation 10-20 % of the mean edge length).

Seeds: :data:`DEVELOPMENT_SEEDS` are for tuning, :data:`EVALUATION_SEEDS` for reported numbers only
(fixed before any tuning; never tune on them).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["DEVELOPMENT_SEEDS", "EVALUATION_SEEDS", "POSE_CLASSES", "Family", "random_bodies", "make_family",
           "anchor_vertices"]

log = logging.getLogger(__name__)

# 11-13: the first development seeds (nearly solved by the time 21-30 were added); 21-30: more development
# seeds, declared before they were looked at, to find the remaining failures (mirrored limbs). Evaluation
# seeds are unchanged.
DEVELOPMENT_SEEDS = (11, 12, 13) + tuple(range(21, 31))
EVALUATION_SEEDS = (1001, 1002, 1003)

# limb directions (world axes of the rest pose: x to the body's left, -y forward, z up) for the left
# side; the right side mirrors x. Keys: (parent joint of the segment, child joint marking its end).
_L = {
    "upperarm": ("upperarm01", "lowerarm01"),
    "forearm": ("lowerarm01", "wrist"),
    "thigh": ("upperleg01", "lowerleg01"),
    "shank": ("lowerleg01", "foot"),
}
POSE_CLASSES = {
    "a_pose": {},
    "crossed_arms": {"upperarm": ((0.22, -0.55, -0.80), (-0.22, -0.60, -0.77)),
                     "forearm": ((-0.88, -0.30, 0.36), (0.86, -0.42, 0.30))},
    "sitting": {"thigh": ((0.12, -0.99, -0.05), (-0.12, -0.99, -0.05)),
                "shank": ((0.05, 0.05, -1.0), (-0.05, 0.05, -1.0)),
                "upperarm": ((0.25, -0.3, -0.92), (-0.25, -0.3, -0.92)),
                "forearm": ((0.05, -0.95, -0.3), (-0.05, -0.95, -0.3))},
    "walking": {"thigh": ((0.05, -0.45, -0.89), (-0.05, 0.35, -0.94)),
                "shank": ((0.05, 0.25, -0.97), (-0.05, 0.55, -0.83)),
                "upperarm": ((0.2, 0.35, -0.92), (-0.2, -0.4, -0.9)),
                "forearm": ((0.1, -0.3, -0.95), (-0.1, -0.75, -0.66))},
    "arms_raised": {"upperarm": ((0.55, -0.1, 0.83), (-0.55, -0.1, 0.83)),
                    "forearm": ((0.35, -0.1, 0.93), (-0.35, -0.1, 0.93))},
    "reaching": {"upperarm": ((0.3, -0.95, 0.05), (-0.6, 0.0, -0.8)),
                 "forearm": ((0.2, -0.98, 0.05), (-0.4, -0.5, -0.77)),
                 "thigh": ((0.2, -0.15, -0.97), (-0.05, 0.0, -1.0))},
}


def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation ``(3, 3)`` taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        p /= np.linalg.norm(p)
        return 2 * np.outer(p, p) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def _log_rot(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def _perturb(d: np.ndarray, rng, scale: float) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    d = d / np.linalg.norm(d) + scale * rng.standard_normal(3)
    return d / np.linalg.norm(d)


def _pose_for(model, joints_rest: np.ndarray, cls: str, rng, jitter: float = 0.15) -> np.ndarray:
    """Local axis-angle pose ``(J, 3)`` of one body: limb directions of the class (perturbed), random
    spine / neck rotations and heading. Local rotations are relative to the parent in rest-pose world
    axes, so a segment's global rotation is the product along its chain."""
    names = list(model.joint_names)
    J = len(names)
    pose = np.zeros((J, 3))
    glob = {}  # (side, segment) -> global rotation of the segment
    spec = POSE_CLASSES[cls]
    for jn, s in (("spine03", 0.12), ("spine01", 0.1), ("neck01", 0.2)):
        if jn in names:
            pose[names.index(jn)] = s * rng.standard_normal(3)
    for side, sgn in (("L", 0), ("R", 1)):
        for seg in ("upperarm", "forearm", "thigh", "shank"):
            a, b = (names.index(f"{_L[seg][k]}.{side}") for k in (0, 1))
            rest_dir = joints_rest[b] - joints_rest[a]
            if seg in spec:
                target = np.asarray(spec[seg][sgn], dtype=np.float64)
            else:
                target = rest_dir / np.linalg.norm(rest_dir)
            target = _perturb(target, rng, jitter)
            R_glob = _rot_between(rest_dir, target)
            parent = {"forearm": "upperarm", "shank": "thigh"}.get(seg)
            R_par = glob[(side, parent)] if parent is not None else np.eye(3)
            pose[a] = _log_rot(R_par.T @ R_glob)
            glob[(side, seg)] = R_glob
    pose[0] = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])  # heading about the up axis (z)
    return pose


def random_bodies(n: int, seed: int, model=None):
    """``n`` random people: phenotypes, pose classes and poses (see the module docstring).

    Returns
    -------
    rest : (n, V, 3) float64 array, shaped rest meshes
    posed : (n, V, 3) float64 array
    faces : (F, 3) int64 array
    phenotypes : (n, 6) float64 array (``gender, age, muscle, weight, height, proportions``)
    classes : list of n str
    """
    from shellfit.body import BodyModel, phenotype_to_betas

    if n < 1:
        raise ValueError(f"n: expected at least 1 body, got {n}")
    model = BodyModel.default(dtype=torch.float64) if model is None else model
    rng = np.random.default_rng(seed)
    order = list(POSE_CLASSES)[1:] + ["a_pose"]
    start = int(rng.integers(len(order)))
    classes = [order[(start + b) % len(order)] for b in range(n)]
    phen = np.empty((n, 6))
    female_first = bool(rng.integers(2))
    for b in range(n):
        female = (b % 2 == 0) == female_first
        phen[b, 0] = rng.uniform(0.0, 0.25) if female else rng.uniform(0.75, 1.0)
        phen[b, 1] = rng.uniform(0.15, 0.9)
        phen[b, 2:] = rng.uniform(0.2, 0.8, 4)
    betas = phenotype_to_betas(model, torch.tensor(phen, dtype=torch.float64)).to(torch.float64)
    rest, posed = [], []
    with torch.no_grad():
        for b in range(n):
            out0 = model(betas=betas[b:b + 1])
            jr = out0.joints[0].numpy()
            pose = _pose_for(model, jr, classes[b], rng)
            out = model(betas=betas[b:b + 1], pose=torch.tensor(pose[None]))
            rest.append(out0.vertices[0].numpy())
            posed.append(out.vertices[0].numpy())
    return np.stack(rest), np.stack(posed), model.faces.numpy().astype(np.int64), phen, classes


@dataclass(frozen=True)
class Family:
    """A generated benchmark family.

    Attributes
    ----------
    collection : shellfit.correspondence.TestCollection, the remeshed shapes with ground truth
    seed : int
    split : str, ``'development'``, ``'evaluation'`` or ``'other'`` (from the seed)
    phenotypes : (N, 6) float array
    classes : list of N pose class names
    holes, noise : (N,) bool arrays, which shapes got holes / noise
    symmetry : (Vs,) int array, left/right mirror vertex of each vertex of the subdivided body topology
    rest_verts : list of N (V_i, 3) float arrays, each remeshed vertex on its body's *rest* surface
    rest_orig : (N, Vs, 3) float array, the subdivided rest bodies

    Ground truth for evaluation is located in the rest pose (:func:`anchor_vertices`): where posed parts
    touch (hands on the thighs when sitting, crossed forearms), the posed vertex nearest to a surface point
    can lie on the touching part, geodesically far away.
    """

    collection: object
    seed: int
    split: str
    phenotypes: np.ndarray
    classes: list
    holes: np.ndarray
    noise: np.ndarray
    symmetry: np.ndarray
    rest_verts: list | None = None
    rest_orig: np.ndarray | None = None

    def describe(self) -> list:
        """One line per shape."""
        tc = self.collection
        out = []
        for i in range(len(tc)):
            p = self.phenotypes[i]
            out.append(f"{tc.names[i]}: {'female' if p[0] < 0.5 else 'male'}, age {p[1]:.2f}, {self.classes[i]}, "
                       f"{len(tc.verts[i])} vertices" + (", holes" if self.holes[i] else "")
                       + (", noise" if self.noise[i] else ""))
        return out


def _cut_holes(v, f, rng, n_holes):
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    cen = tri.mean(1)
    drop = np.zeros(len(f), dtype=bool)
    for _ in range(n_holes):
        c = v[rng.integers(len(v))]
        r = rng.uniform(0.015, 0.03) * np.sqrt(area)
        drop |= np.linalg.norm(cen - c, axis=1) < r
    return f[~drop]


def _largest_component(f, n_verts):
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    _, lab = connected_components(sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts)),
                                  directed=False)
    big = np.bincount(lab[f[:, 0]]).argmax()
    return f[lab[f[:, 0]] == big]


def make_family(n: int, seed: int, vertex_range=(3000, 10000), hole_fraction: float = 0.25,
                noise_fraction: float = 0.25, subdivisions: int = 3, model=None) -> Family:
    """Generate a benchmark family of ``n`` different people (see the module docstring).

    Parameters
    ----------
    n : int, number of bodies
    seed : int, seeds everything (bodies, vertex counts, holes, noise, vertex shuffles)
    vertex_range : (int, int), vertex counts drawn uniformly in this range
    hole_fraction, noise_fraction : float, expected fraction of shapes with holes / noise (at least one
        shape of each when the fraction is positive and ``n >= 4``)
    subdivisions : int, Loop subdivisions of the body mesh before decimation
    model : BodyModel, optional (default: the bundled Anny model)

    Returns
    -------
    Family
    """
    import igl

    from shellfit.correspondence import TestCollection, locate_on_mesh
    from shellfit.correspondence.remesh import remesh

    lo, hi = (int(x) for x in vertex_range)
    if not 4 <= lo <= hi:
        raise ValueError(f"vertex_range: expected 4 <= low <= high, got {vertex_range}")
    for nm, fr in (("hole_fraction", hole_fraction), ("noise_fraction", noise_fraction)):
        if not 0.0 <= fr <= 1.0:
            raise ValueError(f"{nm}: expected a value in [0, 1], got {fr}")
    rest, posed, faces, phen, classes = random_bodies(n, seed, model)
    rng = np.random.default_rng([seed, 1])
    targets = rng.integers(lo, hi + 1, n)
    holes = rng.random(n) < hole_fraction
    noise = rng.random(n) < noise_fraction
    if n >= 4:
        if hole_fraction > 0 and not holes.any():
            holes[rng.integers(n)] = True
        if noise_fraction > 0 and not noise.any():
            noise[rng.integers(n)] = True
    sub_rest, sub_posed = [], []
    fs = None
    for b in range(n):
        vr, fs = igl.loop(rest[b], faces, subdivisions)
        vp, _ = igl.loop(posed[b], faces, subdivisions)
        sub_rest.append(np.asarray(vr))
        sub_posed.append(np.asarray(vp))
    fs = np.asarray(fs, dtype=np.int64)
    sub_posed = np.stack(sub_posed)
    vs, fl, lf, lb, clean, rv = [], [], [], [], [], []
    for b in range(n):
        v_r, f_r = remesh(sub_rest[b], fs, int(targets[b]), subdivide=0, seed=seed * 1000 + b)
        fi, bary = locate_on_mesh(v_r, sub_rest[b], fs)
        bary = np.clip(bary, 0.0, None)
        bary /= bary.sum(1, keepdims=True)
        v = np.einsum("nc,ncd->nd", bary, sub_posed[b][fs[fi]])  # the same surface point, posed
        f = f_r
        if holes[b]:
            f = _largest_component(_cut_holes(v, f, rng, int(rng.integers(1, 4))), len(v))
            used = np.unique(f)
            remap = -np.ones(len(v), dtype=np.int64)
            remap[used] = np.arange(len(used))
            v, f, fi, bary = v[used], remap[f], fi[used], bary[used]
        clean.append(v)
        rv.append(np.einsum("nc,ncd->nd", bary, sub_rest[b][fs[fi]]))
        if noise[b]:
            nrm = igl.per_vertex_normals(v, f)
            h = float(igl.avg_edge_length(v, f))
            v = v + nrm * (rng.uniform(0.1, 0.2) * h * rng.standard_normal(len(v)))[:, None]
        vs.append(v)
        fl.append(f)
        lf.append(fi)
        lb.append(bary)
    names = [f"body{b}" for b in range(n)]
    tc = TestCollection(vs, fl, sub_posed, fs, lf, lb, names, clean)
    split = "development" if seed in DEVELOPMENT_SEEDS else "evaluation" if seed in EVALUATION_SEEDS else "other"
    from shellfit.correspondence import reflection_symmetry

    sym, _ = reflection_symmetry(sub_rest[0])  # the rest pose is mirror-symmetric
    return Family(tc, int(seed), split, phen, classes, holes, noise, sym, rv, np.stack(sub_rest))


def anchor_vertices(family: Family, n_anchors: int = 64, seed: int = 0):
    """Evaluation anchors: ``n_anchors`` points spread over the body (farthest-point samples of the
    subdivided body topology, on the first body) and, for each shape, the vertex nearest to each
    anchor and to its mirror image, nearest **in the rest pose** (``family.rest_verts``; the posed
    surface for families without them): in the posed shape a point of a hand resting on a thigh can
    be nearest to a thigh vertex, a wrong truth 1 m of geodesic distance away.

    Returns
    -------
    anchors, anchors_sym : (N, n_anchors) int arrays (see
        :class:`shellfit.correspondence.CollectionEvaluator`)
    """
    from scipy.spatial import cKDTree

    from shellfit.correspondence import farthest_point_sampling

    tc = family.collection
    a = farthest_point_sampling(tc.orig_verts[0], n_anchors, seed=seed)
    if family.rest_verts is not None:
        pts, orig = family.rest_verts, family.rest_orig
    else:
        pts, orig = tc.clean_verts, tc.orig_verts
    trees = [cKDTree(pts[j]) for j in range(len(tc))]
    A = np.stack([trees[j].query(orig[j][a])[1] for j in range(len(tc))])
    S = np.stack([trees[j].query(orig[j][family.symmetry[a]])[1] for j in range(len(tc))])
    return A.astype(np.int64), S.astype(np.int64)

r"""Pose initialisation of one scan from any start: a discrete search scored by scan coverage.

The warm-started alignment (:mod:`~shellfit.fitting.clothing.align`) only finds the basin it
starts in: a limb that moved far between two scans (or a first frame far from the zero pose) is
not recovered, and its Geman–McClure objective saturates, so it cannot see scan points that no
body part explains. This module finds a start without temporal continuity:

1. **Score** (:class:`CoverageScore`, set up once per scan): a two-sided truncated distance between
   a subsample of ``M`` scan points ``p`` and the ``V`` body vertices ``v``,

   .. math::
       S = \frac{1}{M} \sum_p \min(d(p, \mathcal V), \tau)^2 / \tau^2
         + \frac{w}{V} \sum_v \min(d(v, \mathcal P), \tau)^2 / \tau^2 ,

   ``d(p, V)`` the distance to the nearest body vertex, ``d(v, P)`` to the nearest scan point (a
   KD-tree of the whole scan built once). The first mean counts scan points left unexplained (a
   limb of the scan no body part covers), the second body vertices with no scan nearby (a limb in
   empty space); both saturate at ``tau``, so garments (a few cm) cost little and nothing far
   dominates. ``S = 0`` when the scan points are body vertices; ``0 <= S <= 1 + w``.
2. **Candidates** (:class:`PoseSearch`): forward kinematics only, no optimisation. The orientation
   from ``yaws`` rotations about the up axis measured from the scan's own horizontal principal
   direction (so a rotation of the scan about the up axis rotates the candidates with it) and the
   centroid; then a pattern search on the translation; then greedily over the kinematic tree
   (``joints``: torso, upper limbs, lower limbs, in that order) each joint's local rotation
   ``R_j exp([a u]_x)`` over ``angles`` x 26 axes ``u`` (the cube's face, edge and corner
   directions), refined with the ``steps`` while the score decreases. A candidate changes only the
   subtree of ``j``, exactly a rigid motion ``G`` of the subtree's transforms, so with the
   subtree weight ``W_i`` the vertices are ``v_i' = a_i + G b_i`` from two precomputed parts
   (no forward kinematics per candidate). The ``beams`` best orientations are searched each.
3. The pipeline refines the best candidates with the existing robust alignment and keeps the one
   of lowest score (:func:`~shellfit.fitting.clothing.align.align_sequence`).

Units are metres. The up axis is known (the scanner's, the model's ``up_axis``).
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from shellfit.body.rotations import axis_angle_to_matrix
from shellfit.fitting.scans._validate import up_axis

__all__ = ["CoverageScore", "PoseSearch", "SearchResult", "coverage_score", "search_directions"]

log = logging.getLogger(__name__)


def search_directions() -> np.ndarray:
    """The 26 unit directions from the centre of a cube to its face centres, edge midpoints and
    corners, ``(26, 3)`` float64."""
    d = np.array([v for v in itertools.product((-1, 0, 1), repeat=3) if any(v)], dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _validate_points(points, name: str = "points", minimum: int = 10) -> np.ndarray:
    x = np.asarray(points, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) < minimum:
        raise ValueError(f"{name}: expected an (N >= {minimum}, 3) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name}: expected finite coordinates")
    return np.ascontiguousarray(x)


class CoverageScore:
    """Two-sided truncated coverage distance of body vertices to one scan (module docstring, item 1).

    Parameters
    ----------
    points : (N, 3) float array
        Scan points (metres), N >= 10.
    tau : float
        Truncation distance (metres), > 0.
    reverse : float
        Weight ``w`` of the body-to-scan mean, >= 0.
    num_points : int
        Size ``M`` of the seeded scan subsample of the scan-to-body mean (0: all points).
    seed : int

    Examples
    --------
    >>> import numpy as np
    >>> v = np.random.default_rng(0).normal(size=(50, 3))
    >>> float(CoverageScore(v, tau=0.1, reverse=0.5, num_points=0)(v[None])[0])
    0.0
    """

    def __init__(self, points, tau: float = 0.08, reverse: float = 0.5, num_points: int = 1000, seed: int = 0):
        x = _validate_points(points)
        if not (np.isfinite(tau) and tau > 0):
            raise ValueError(f"tau: expected a positive distance, got {tau!r}")
        if not (np.isfinite(reverse) and reverse >= 0):
            raise ValueError(f"reverse: expected >= 0, got {reverse!r}")
        if int(num_points) != num_points or num_points < 0:
            raise ValueError(f"num_points: expected an integer >= 0, got {num_points!r}")
        self.tau, self.reverse = float(tau), float(reverse)
        self.tree = cKDTree(x)
        if 0 < num_points < len(x):
            x = x[np.sort(np.random.default_rng(seed).choice(len(x), int(num_points), replace=False))]
        self.points = x                                       # (M, 3) subsample
        self.centroid = self.tree.data.mean(0)

    def _sq(self, d: np.ndarray) -> np.ndarray:
        """``min(d, tau)^2 / tau^2`` (``d = inf`` beyond the query bound)."""
        return np.minimum(d, self.tau) ** 2 / self.tau ** 2

    def _to_bodies(self, verts: np.ndarray) -> np.ndarray:
        """Distances ``(B, M)`` of the subsampled scan points to each body's nearest vertex (inf
        beyond ``tau``), ``verts (B, V, 3)``."""
        return np.stack([cKDTree(v).query(self.points, distance_upper_bound=self.tau)[0] for v in verts])

    def forward_terms(self, verts: np.ndarray) -> np.ndarray:
        """``min(d(v, P), tau)^2 / tau^2`` per vertex, ``(B, V)``, of ``verts (B, V, 3)``."""
        B, V = verts.shape[:2]
        d, _ = self.tree.query(verts.reshape(-1, 3), distance_upper_bound=self.tau)
        return self._sq(d).reshape(B, V)

    def scan_terms(self, verts: np.ndarray) -> np.ndarray:
        """``min(d(p, V), tau)^2 / tau^2`` per subsampled scan point, ``(B, M)``."""
        return self._sq(self._to_bodies(verts))

    def split(self, static: np.ndarray, num_vertices: int):
        """A scorer of bodies of which only some vertices move: ``static (Vs, 3)`` are fixed, the
        returned function maps the other ``moving (B, Vm, 3)`` (``Vs + Vm = num_vertices``) to the
        scores ``(B,)``, equal to :meth:`__call__` of the whole bodies."""
        ds = np.full(len(self.points), np.inf)
        fs = 0.0
        if len(static):
            ds = self._to_bodies(static[None])[0]
            fs = float(self.forward_terms(static[None]).sum())

        def score(moving: np.ndarray) -> np.ndarray:
            fwd = self.forward_terms(moving).sum(1)
            return self._sq(np.minimum(self._to_bodies(moving), ds)).mean(1) + self.reverse * (fs + fwd) / num_vertices
        return score

    def __call__(self, verts) -> np.ndarray:
        """Scores ``(B,)`` of ``B`` bodies ``verts (B, V, 3)`` (or one ``(V, 3)``: shape ``(1,)``)."""
        v = np.asarray(verts.detach().numpy() if torch.is_tensor(verts) else verts, dtype=np.float64)
        if v.ndim == 2:
            v = v[None]
        if v.ndim != 3 or v.shape[-1] != 3 or v.shape[1] == 0 or not np.isfinite(v).all():
            raise ValueError(f"verts: expected finite (B, V > 0, 3) vertices, got shape {v.shape}")
        return self.scan_terms(v).mean(1) + self.reverse * self.forward_terms(v).mean(1)


def coverage_score(points, verts, tau: float = 0.08, reverse: float = 0.5) -> float:
    """One-shot :class:`CoverageScore` of one body ``verts (V, 3)`` against all ``points (N, 3)``."""
    return float(CoverageScore(points, tau, reverse, num_points=0)(verts)[0])


@dataclass
class SearchResult:
    """A candidate of :meth:`PoseSearch.search`: local rotations ``R (J, 3, 3)``, ``transl (3,)``, ``score``."""

    R: torch.Tensor
    transl: torch.Tensor
    score: float


class PoseSearch:
    """Discrete pose search of one scan (module docstring, item 2), set up once per scan.

    Parameters
    ----------
    body : SkinnedBody
    points : (N, 3) float array
        Scan points (metres).
    up : int
        Up axis (0, 1, 2).
    config : AlignConfig
        Uses ``init_tau``, ``init_reverse``, ``init_points``, ``init_yaws`` (each screened by the
        translation and the coarse angles of the ``init_screen`` joints), ``init_beams`` (searched further),
        ``init_angles``, ``init_steps``, ``init_joints`` (name prefixes, matched case-insensitively
        against the model's joint names, each to every joint it starts; order = search order).
    seed : int
    """

    def __init__(self, body, points, up: int, config, seed: int = 0):
        self.body, self.up, self.cfg = body, up_axis(up), config
        self.score = CoverageScore(points, config.init_tau, config.init_reverse, config.init_points, seed)
        self.joints = self._match(config.init_joints, "init_joints")
        self.screen = self._match(config.init_screen, "init_screen")
        self.dirs = torch.as_tensor(search_directions())
        parents = body.model.parents
        sub = np.zeros((body.model.num_joints, body.model.num_joints), dtype=bool)   # sub[a, d]: d in subtree(a)
        for d in range(body.model.num_joints):
            a = d
            while a >= 0:
                sub[a, d] = True
                a = parents[a]
        self.subtree = torch.as_tensor(sub)

    def _match(self, keys, name: str) -> list:
        """Estimated joints whose lower-case name starts with one of ``keys``, in the order of ``keys``."""
        names = [n.lower() for n in self.body.model.joint_names]
        active = set(self.body.active.tolist())
        out = []
        for key in keys:
            js = [j for j, n in enumerate(names) if n.startswith(key.lower()) and j in active]
            if not js:
                log.warning("%s: no estimated joint of the model starts with %r; not searched", name, key)
            out += js
        return out

    # ------------------------------------------------------------------ candidates
    def _yaw_start(self):
        """Yaw angles (radians about ``up``) of the orientation candidates: ``init_yaws`` evenly
        spaced from the angle of the scan's horizontal principal direction."""
        h = [a for a in range(3) if a != self.up]
        x = self.score.tree.data[:, h] - self.score.tree.data[:, h].mean(0)
        w, U = np.linalg.eigh(x.T @ x)
        u = U[:, -1]
        base = float(np.arctan2(u[1], u[0]))
        n = self.cfg.init_yaws
        return base + 2 * np.pi * np.arange(n) / n

    def _rot_up(self, angle: float) -> torch.Tensor:
        aa = torch.zeros(3, dtype=torch.float64)
        aa[self.up] = float(angle)
        return axis_angle_to_matrix(aa)

    def _parts(self, rv, rj, R, t, j):
        """Static part ``a (V, 3)``, subtree part ``y = b - W p_j (V, 3)`` (moment arms about the
        posed joint), the posed joint ``p_j (3,)`` and world rotation ``G_j (3, 3)`` of joint ``j``."""
        posed = self.body.pose_frames(rj, R[None], t[None])
        A = posed.A[0][self.body.idx]                                            # (V, k, 3, 4)
        X = (A[..., :3] @ rv[:, None, :, None])[..., 0] + A[..., 3]              # (V, k, 3)
        insub = self.subtree[j][self.body.idx].to(torch.float64) * self.body.w   # (V, k)
        b = (insub[..., None] * X).sum(1)
        a = ((self.body.w - insub)[..., None] * X).sum(1)
        W = insub.sum(1)
        p = posed.joints[0, j]
        return a, b - W[:, None] * p, W, p, posed.world_rot[0, j]

    def _joint_candidates(self, rv, rj, R, t, j, rotations):
        """Vertices of the local rotations ``R_j E`` for ``E`` in ``rotations (B, 3, 3)``: the moving
        ones ``(B, Vm, 3)`` (subtree weight > 0) and the static ones ``(Vs, 3)``."""
        a, y, W, p, G = self._parts(rv, rj, R, t, j)
        mov = W > 0
        Gw = G @ rotations @ G.T                                                 # (B, 3, 3) world deltas
        moving = a[mov][None] + torch.einsum("bxy,vy->bvx", Gw, y[mov]) + W[mov][None, :, None] * p
        return moving, a[~mov] + W[~mov, None] * p

    def _local(self, angles) -> torch.Tensor:
        """Identity and ``exp(a u)`` for ``a`` in ``angles``, ``u`` the 26 directions, ``(1 + 26 n, 3, 3)``."""
        aa = torch.cat([torch.zeros(1, 3, dtype=torch.float64)] +
                       [float(a) * self.dirs for a in angles])
        return axis_angle_to_matrix(aa)

    def _search_joint(self, rv, rj, R, t, j, best, coarse: bool = True, fine: bool = True):
        """Greedy search of joint ``j``: the ``init_angles`` once (``coarse``), then (``fine``) each of
        ``init_steps`` while the score decreases (at most 4 times). Returns ``(R, score)``."""
        levels = ([self.cfg.init_angles] if coarse else []) + ([(s,) for s in self.cfg.init_steps] if fine else [])
        for level, angles in enumerate(levels):
            for _ in range(1 if coarse and level == 0 else 4):
                E = self._local(angles)
                moving, static = self._joint_candidates(rv, rj, R, t, j, E)
                sc = self.score.split(static.numpy(), len(rv))(moving.numpy())
                k = int(np.argmin(sc))
                if k == 0 or not sc[k] < best:
                    break
                R = R.clone()
                R[j] = R[j] @ E[k]
                best = float(sc[k])
        return R, best

    def _search_translation(self, rv, rj, R, t, best):
        """Pattern search of the translation (steps 10, 5, 2.5 cm along the 26 directions in the
        frame of the root orientation, so that it turns with the scan)."""
        steps = (0.1, 0.05, 0.025)
        off = torch.cat([torch.zeros(1, 3, dtype=torch.float64), self.dirs @ R[0].T])
        v0 = self.body.pose_frames(rj, R[None], t[None]).apply(rv)[0]
        for s in steps:
            for _ in range(4):
                sc = self.score((v0[None] + s * off[:, None]).numpy())
                k = int(np.argmin(sc))
                if k == 0 or not sc[k] < best:
                    break
                v0 = v0 + s * off[k]
                t = t + s * off[k]
                best = float(sc[k])
        return t, best

    def search(self, z: torch.Tensor, R: torch.Tensor | None = None, transl: torch.Tensor | None = None,
               orientation: bool = True) -> list:
        """Best candidates, lowest score first.

        Parameters
        ----------
        z : (P,) float64 tensor
            Shape.
        R : (J, 3, 3) float64 tensor or None
            Local rotations to start from (None: the zero pose); with ``orientation`` the global
            orientation (``R[0]``) is replaced by the yaw candidates.
        transl : (3,) float64 tensor or None
            Start translation (None or ``orientation``: matched centroids).
        orientation : bool
            Search the orientation (every yaw screened, the ``init_beams`` best searched further) or keep ``R[0]`` and
            ``transl`` (one beam).

        Returns
        -------
        list of SearchResult
        """
        J = self.body.model.num_joints
        if R is None:
            R = torch.eye(3, dtype=torch.float64).repeat(J, 1, 1)
        if R.shape != (J, 3, 3) or (transl is not None and transl.shape != (3,)):
            raise ValueError(f"R/transl: expected ({J}, 3, 3) and (3,), got {tuple(R.shape)} and "
                             f"{None if transl is None else tuple(transl.shape)}")
        with torch.no_grad():
            rv, rj = self.body.rest(z)
            starts = []
            if orientation:
                c = torch.as_tensor(self.score.centroid)
                cands = []
                for a in self._yaw_start():
                    R1 = R.clone()
                    R1[0] = self._rot_up(a)
                    v = self.body.pose_frames(rj, R1[None], torch.zeros(1, 3, dtype=torch.float64)).apply(rv)[0]
                    t1 = c - v.mean(0)
                    cands.append((R1, t1, v + t1))
                sc = self.score(torch.stack([v for _, _, v in cands]).numpy())
                order = np.argsort(sc, kind="stable")
                starts = [(cands[k][0], cands[k][1], float(sc[k])) for k in order]
            else:
                t1 = transl if transl is not None else \
                    torch.as_tensor(self.score.centroid) - self.body.pose_frames(
                        rj, R[None], torch.zeros(1, 3, dtype=torch.float64)).apply(rv)[0].mean(0)
                v = self.body.pose_frames(rj, R[None], t1[None]).apply(rv)[0]
                starts = [(R.clone(), t1, float(self.score(v.numpy())[0]))]
            screened = []
            for R1, t1, best in starts:                   # screening: coarse angles only
                t1, best = self._search_translation(rv, rj, R1, t1, best)
                for j in self.screen:
                    R1, best = self._search_joint(rv, rj, R1, t1, j, best, fine=False)
                screened.append((R1, t1, best))
            screened.sort(key=lambda c: c[2])
            out = []
            for R1, t1, best in screened[: self.cfg.init_beams]:
                if orientation:
                    R1, best = self._search_joint(rv, rj, R1, t1, 0, best, coarse=False)
                for j in self.joints:
                    R1, best = self._search_joint(rv, rj, R1, t1, j, best)
                t1, best = self._search_translation(rv, rj, R1, t1, best)
                out.append(SearchResult(R1, t1, best))
        out.sort(key=lambda r: r.score)
        return out

    def score_pose(self, z: torch.Tensor, R: torch.Tensor, transl: torch.Tensor) -> float:
        """Score of one pose (``R (J, 3, 3)``, ``transl (3,)``) with shape ``z``."""
        with torch.no_grad():
            rv, rj = self.body.rest(z)
            v = self.body.pose_frames(rj, R[None], transl[None]).apply(rv)[0]
        return float(self.score(v.numpy())[0])

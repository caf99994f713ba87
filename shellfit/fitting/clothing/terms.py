r"""The least-squares problems of shape under clothing, as engine residual blocks.

Every stage of the pipeline (per-frame tracking, the clothed-template tracking, the shape fits, the
joint shape-with-all-poses solve, the limb restarts) minimises a sum of these blocks with
:func:`shellfit.fitting.engine.solve_least_squares`:

* **surface terms** (:class:`Surface`): the signed distance ``s`` of every scan point to a posed
  surface — the naked body ``T(z)``, the body plus a canonical offset ``T(z) + D``, or a fixed
  canonical surface ``C`` posed with the joints of ``T(z)`` (the clothed template). Skin points:
  Geman–McClure of ``s``; cloth points either Geman–McClure (``mode="gm"``) or the clothing term
  (``mode="cloth"``: :func:`~shellfit.fitting.clothing.body.cloth_penalty`, one block with the
  engine's signed robust kind ``Robust("signed_gm")``, quadratic inside, Geman–McClure outside). Each kind of point is weighted by
  ``weight / count`` of its frame (engine group weights). The correspondences (closest point, face,
  barycentric coordinates, normal) are re-found at every evaluation of the objective, so the
  solver's gain ratio compares exact robust objectives; the Jacobian at the current point holds
  them fixed (ICP);
* the **body-to-scan term** (:class:`Reverse`): every posed vertex to its nearest scan point
  (in the clothing-aware mode only where that point is skin; skin vertices optionally to the nearest
  skin point with their own scale);
* **priors**: ``|theta|^2`` of the estimated joints, a temporal prior to fixed target rotations
  ``|log(R_target^T R)|^2`` (both with the closed-form Jacobian ``Jr^{-1}`` of the rotation
  retraction), and ``|z|^2``.

Blocks: ``rot (T, nc, 3)`` axis-angle local rotations of the estimated joints, updated in the
joint's frame (:func:`~shellfit.fitting.clothing.body.retract_rotations`), ``transl (T, 3)`` and the
shared shape ``shape (P,)``. The surface and body-to-scan Jacobians are the layer's closed-form pose
Jacobian and forward-mode autograd for the shape (:class:`~shellfit.fitting.clothing.body.SkinnedBody`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing.body import (SkinnedBody, retract_rotations, right_jacobian_inverse, skin_face_mask,
                                           surface_query)
from shellfit.fitting.engine import Block, Problem, Residual, Robust

__all__ = ["ScanFrames", "Surface", "Reverse", "PoseTerms", "SequenceProblem"]


class ScanFrames:
    """Scan points and skin/cloth labels of ``T`` frames (validated, with cached search trees).

    Parameters
    ----------
    points : list of (N_f, 3) float arrays
    labels : list of (N_f,) arrays
        0 skin, non-zero cloth.
    """

    def __init__(self, points, labels):
        if len(points) == 0 or len(points) != len(labels):
            raise ValueError(f"points/labels: expected the same non-zero number of frames, got {len(points)} and "
                             f"{len(labels)}")
        self.points = [np.ascontiguousarray(p, dtype=np.float64) for p in points]
        self.skin = [np.asarray(lab).reshape(-1) == 0 for lab in labels]
        for p, s in zip(self.points, self.skin):
            if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
                raise ValueError(f"points: expected shape (N > 0, 3), got {p.shape}")
            if len(s) != len(p):
                raise ValueError(f"labels: expected {len(p)} labels, got {len(s)}")
        self._trees, self._skin_trees = {}, {}

    def __len__(self) -> int:
        return len(self.points)

    @property
    def labels(self) -> list:
        return [(~s).astype(np.int64) for s in self.skin]

    def subset(self, frames) -> "ScanFrames":
        out = ScanFrames([self.points[f] for f in frames], [self.labels[f] for f in frames])
        out._trees = {i: self._trees[f] for i, f in enumerate(frames) if f in self._trees}
        return out

    def tree(self, f: int) -> cKDTree:
        if f not in self._trees:
            self._trees[f] = cKDTree(self.points[f])
        return self._trees[f]

    def skin_tree(self, f: int):
        if f not in self._skin_trees:
            sp = self.points[f][self.skin[f]]
            self._skin_trees[f] = cKDTree(sp) if len(sp) else None
        return self._skin_trees[f]


@dataclass(frozen=True)
class Surface:
    """A surface term (module docstring).

    Attributes
    ----------
    name : str
    canonical : "naked", "offset" or "fixed"
        ``T(z)``, ``T(z) + x`` or the fixed canonical vertices ``x`` (joints of ``T(z)``).
    x : (V, 3) tensor or None
    mode : "gm" or "cloth"
    sigma_skin, sigma_cloth, skin, cloth : float
    skin_faces : (F,) bool array or None
        Skin points are matched to these faces only.
    """

    name: str
    canonical: str = "naked"
    x: torch.Tensor | None = None
    mode: str = "gm"
    sigma_skin: float = 0.01
    sigma_cloth: float = 0.02
    skin: float = 1.0
    cloth: float = 1.0
    skin_faces: object = None

    def __post_init__(self):
        if self.canonical not in ("naked", "offset", "fixed"):
            raise ValueError(f"canonical: expected 'naked', 'offset' or 'fixed', got {self.canonical!r}")
        if self.mode not in ("gm", "cloth"):
            raise ValueError(f"mode: expected 'gm' or 'cloth', got {self.mode!r}")
        if self.canonical != "naked" and self.x is None:
            raise ValueError(f"x: required for canonical={self.canonical!r}")
        for k in ("sigma_skin", "sigma_cloth"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k}: expected > 0, got {getattr(self, k)}")


@dataclass(frozen=True)
class Reverse:
    """Body-to-scan term: weight (of the mean over vertices), scale, ``skin_only`` (only vertices whose
    nearest scan point is skin), ``skin_vertices (V,)`` matched to the nearest skin point with scale
    ``sigma_skin``; ``surface`` names the :class:`Surface` whose vertices are used."""

    weight: float
    sigma: float = 0.03
    skin_only: bool = False
    skin_vertices: object = None
    sigma_skin: float = 0.03
    surface: str = ""


@dataclass(frozen=True)
class PoseTerms:
    """Per-joint weights ``prior (nc,)`` of ``|theta|^2``; temporal prior ``targets (T, nc, 3, 3)`` or None with
    weights ``temporal (T, nc)``; ``shape_prior`` of ``|z|^2`` (times the number of frames in the joint solve)."""

    prior: torch.Tensor
    targets: torch.Tensor | None = None
    temporal: torch.Tensor | None = None
    shape_prior: float = 0.0


def _pad(idx_lists):
    """Index lists -> padded ``(T, G)`` long array (pad 0) and mask."""
    G = max(1, max(len(i) for i in idx_lists))
    out = np.zeros((len(idx_lists), G), dtype=np.int64)
    mask = np.zeros((len(idx_lists), G), dtype=bool)
    for t, i in enumerate(idx_lists):
        out[t, :len(i)] = i
        mask[t, :len(i)] = True
    return out, mask


def _interpolate(values: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation ``sum_k bary[:, k] values[tri[:, k]]`` of per-vertex rows ``values (V, d)``
    at ``N`` surface points (``tri (N, 3)`` vertex indices, ``bary (N, 3)``); ``(N, d)``."""
    return (bary[:, 0, None] * values[tri[:, 0]] + bary[:, 1, None] * values[tri[:, 1]]
            + bary[:, 2, None] * values[tri[:, 2]])


def _rotation_jacobian(res: torch.Tensor, at: torch.Tensor, scale=None):
    r"""``(res, {"rot": J})`` for a residual ``res (T, nc, 3)`` whose joint ``c`` changes as
    ``scale_c Jr^{-1}(at_c)`` under the local increment ``R_c <- R_c exp(delta_c)`` (block diagonal
    ``J (T, 3 nc, 3 nc)``): the pose prior ``scale v`` at ``v`` and the temporal prior
    ``log(R_target^T R)`` at itself (:func:`~shellfit.fitting.clothing.body.right_jacobian_inverse`)."""
    J = right_jacobian_inverse(at)                                                   # (T, nc, 3, 3)
    if scale is not None:
        J = J * scale.to(J.dtype)[None, :, None, None]
    return res, {"rot": torch.func.vmap(lambda b: torch.block_diag(*b))(J)}


class SequenceProblem:
    """Builds the engine :class:`~shellfit.fitting.engine.Problem` of ``T`` frames (module docstring).

    Parameters
    ----------
    body : SkinnedBody
    frames : ScanFrames
    R : (T, J, 3, 3) tensor
        Local rotations (the joints not in ``cols`` stay fixed).
    transl : (T, 3) tensor
    z : (P,) tensor
    cols : (nc,) long tensor
        Estimated active joints (indices into ``body.active``).
    surfaces : list of Surface
    reverse : Reverse or None
    pose : PoseTerms
    free : sequence of str
        The optimised blocks (of ``rot``, ``transl``, ``shape``; only their Jacobians are formed).
    max_step : (float or None, float or None)
        Trust radii of a step (engine ``Block.max_step``): radians per joint of ``rot``, metres of ``transl``.
    """

    def __init__(self, body: SkinnedBody, frames: ScanFrames, R, transl, z, cols, surfaces, reverse, pose: PoseTerms,
                 free=("rot", "transl"), max_step=(None, None)):
        T = len(frames)
        if R.shape != (T, body.model.num_joints, 3, 3) or transl.shape != (T, 3):
            raise ValueError(f"R/transl: expected ({T}, {body.model.num_joints}, 3, 3) and ({T}, 3), got "
                             f"{tuple(R.shape)} and {tuple(transl.shape)}")
        if z.shape != (body.num_shape,):
            raise ValueError(f"z: expected shape ({body.num_shape},), got {tuple(z.shape)}")
        self.body, self.frames, self.cols = body, frames, cols
        self.jidx = body.active[cols]
        self.base = R.clone()
        self.surfaces = {s.name: s for s in surfaces}
        self.free = tuple(free)
        if set(self.free) - {"rot", "transl", "shape"}:
            raise ValueError(f"free: expected names of 'rot', 'transl', 'shape', got {free}")
        self.free_shape = "shape" in self.free
        self.reverse, self.pose = reverse, pose
        self._cache = None
        self.skin_idx = _pad([np.flatnonzero(s) for s in frames.skin])
        self.cloth_idx = _pad([np.flatnonzero(~s) for s in frames.skin])
        self.sub_faces, self.sub_mask = {}, {}
        for s in surfaces:
            sf = skin_face_mask(len(body.faces_np), s.skin_faces)
            self.sub_faces[s.name] = None if sf is None else np.flatnonzero(sf)
            self.sub_mask[s.name] = sf
        rot0 = matrix_to_axis_angle(R[:, self.jidx])
        blocks = {"rot": Block(rot0, per_frame=True, retract=retract_rotations, max_step=max_step[0]),
                  "transl": Block(transl.clone(), per_frame=True, max_step=max_step[1]), "shape": Block(z.clone())}
        self.problem = Problem(blocks, self._residuals())

    # ------------------------------------------------------------------ evaluation
    def rotations(self, rot: torch.Tensor) -> torch.Tensor:
        """Full local rotations ``(T, J, 3, 3)`` for the estimated-joint block ``rot (T, nc, 3)``."""
        R = self.base.clone()
        R[:, self.jidx] = axis_angle_to_matrix(rot)
        return R

    def posed(self, p):
        """Rest shape, blended maps and the posed vertices of every surface (cached per value)."""
        key = (p["rot"], p["transl"], p["shape"])
        c = self._cache
        if c is not None and all(a is b for a, b in zip(c["key"], key)):
            return c
        rv, rj = self._rest(p["shape"])
        posed = self.body.pose_frames(rj, self.rotations(p["rot"]), p["transl"])
        c = {"key": key, "rv": rv, "rj": rj, "posed": posed, "surf": {}, "rev": None, "jac": {}}
        for name, s in self.surfaces.items():
            x = self._canonical(s, rv)
            v = posed.apply(x)
            c["surf"][name] = {"x": x, "v": v, "corr": self._correspond(s, v.numpy())}
        if self.reverse is not None and self.reverse.weight > 0:
            c["rev"] = self._nearest(c["surf"][self.reverse.surface or next(iter(self.surfaces))]["v"].numpy())
        self._cache = c
        return c

    def _rest(self, z: torch.Tensor):
        """Rest vertices and joints of ``z`` (cached per value: the shape is fixed in most stages)."""
        c = getattr(self, "_rest_cache", None)
        if c is None or not (c[0] is z or torch.equal(c[0], z)):
            c = (z.detach().clone(),) + tuple(self.body.rest(z))
            self._rest_cache = c
        return c[1], c[2]

    def _canonical(self, s: Surface, rv):
        if s.canonical == "naked":
            return rv
        return rv + s.x if s.canonical == "offset" else s.x

    def _correspond(self, s: Surface, verts: np.ndarray):
        """Per frame: signed distance, face, barycentric, normal of every scan point (skin points
        on the skin faces when given)."""
        out = []
        faces = self.body.faces_np
        sub = self.sub_faces[s.name]
        for f in range(len(self.frames)):
            pts, skin = self.frames.points[f], self.frames.skin[f]
            if not np.isfinite(verts[f]).all():
                out.append(None)
                continue
            q = list(surface_query(pts, verts[f], faces))
            if sub is not None and skin.any():
                # a skin point whose closest face is a skin face has it as its closest skin face too:
                # only the others are queried again on the skin faces
                redo = skin & ~self.sub_mask[s.name][q[1]]
                if redo.any():
                    s2, f2, b2, n2 = surface_query(pts[redo], verts[f], faces[sub])
                    q[0][redo], q[1][redo], q[2][redo], q[3][redo] = s2, sub[f2], b2, n2
            out.append(q)
        return out

    def _nearest(self, verts: np.ndarray):
        """Per frame: nearest scan point of every vertex (and of the skin vertices among the skin points)."""
        rv = self.reverse
        out = []
        for f in range(len(self.frames)):
            d, j = self.frames.tree(f).query(verts[f])
            q = self.frames.points[f][j]
            keep = self.frames.skin[f][j] if rv.skin_only else np.ones(len(j), dtype=bool)
            qs = None
            st = self.frames.skin_tree(f) if rv.skin_vertices is not None else None
            if st is not None:
                qs = st.data[st.query(verts[f])[1]]
            out.append((q, keep, qs))
        return out

    # ------------------------------------------------------------------ residual blocks
    def _residuals(self) -> dict:
        T = len(self.frames)
        res = {}
        for name, s in self.surfaces.items():
            ns = torch.as_tensor([max(int(k.sum()), 1) for k in self.frames.skin], dtype=torch.float64)
            nc = torch.as_tensor([max(int((~k).sum()), 1) for k in self.frames.skin], dtype=torch.float64)
            ws = torch.as_tensor(self.skin_idx[1], dtype=torch.float64) * (s.skin / ns)[:, None]
            wc = torch.as_tensor(self.cloth_idx[1], dtype=torch.float64) * (s.cloth / nc)[:, None]
            res[f"{name}.skin"] = self._point_block(name, "skin", Robust("gm", s.sigma_skin), ws)
            kind = "gm" if s.mode == "gm" else "signed_gm"    # signed_gm: the clothing term, one block
            res[f"{name}.cloth"] = self._point_block(name, "cloth", Robust(kind, s.sigma_cloth), wc)
        rv = self.reverse
        if rv is not None and rv.weight > 0:
            V = self.body.num_vertices
            wv = torch.full((T, V), rv.weight / V, dtype=torch.float64)
            res["reverse"] = self._reverse_block("all", Robust("gm", rv.sigma), wv)
            if rv.skin_vertices is not None:
                res["reverse_skin"] = self._reverse_block("skin", Robust("gm", rv.sigma_skin), wv)
        pw = self.pose.prior.to(torch.float64).sqrt()
        if len(pw) and "rot" in self.free:
            res["pose"] = Residual(lambda p, d: p["rot"] * pw[None, :, None], kind="frame",
                                   jacobian=lambda p, d: _rotation_jacobian(p["rot"] * pw[None, :, None],
                                                                            p["rot"], pw))
        if self.pose.targets is not None and "rot" in self.free:
            def temporal(p, d):
                return matrix_to_axis_angle(d["target"].transpose(-1, -2) @ axis_angle_to_matrix(p["rot"]))
            res["temporal"] = Residual(temporal, kind="frame", data={"target": self.pose.targets,
                                                                      "w": self.pose.temporal}, group_weight="w",
                                       jacobian=lambda p, d: (lambda r: _rotation_jacobian(r, r))(temporal(p, d)))
        if self.pose.shape_prior > 0:
            sw = float(self.pose.shape_prior) ** 0.5
            res["shape_prior"] = Residual(lambda p: (sw * p["shape"])[:, None], kind="shared")
        return res

    def _point_block(self, surface: str, part: str, loss, gw) -> Residual:
        idx, mask = self.skin_idx if part == "skin" else self.cloth_idx

        def gather(arr, f):
            return arr[idx[f]] * mask[f].reshape((-1,) + (1,) * (arr.ndim - 1))

        def residual(p, data=None):
            corr = self.posed(p)["surf"][surface]["corr"]
            out = np.zeros(idx.shape)
            for f, q in enumerate(corr):
                out[f] = np.inf if q is None else gather(q[0], f)
            return torch.from_numpy(out)[..., None]

        def jacobian(p, data):
            J = self._point_jacobian(p, surface)
            return residual(p), {k: torch.from_numpy(np.stack([gather(Jk[f], f) for f in range(len(Jk))]))
                                 for k, Jk in J.items()}

        return Residual(residual, kind="frame", loss=loss, data={"w": gw}, group_weight="w", jacobian=jacobian)

    def _point_jacobian(self, p, surface: str) -> dict:
        """Per frame ``ds/d(block)`` of every scan point: ``rot (N, 3 nc)``, ``transl (N, 3)``, ``shape (N, P)``."""
        c = self.posed(p)
        if surface in c["jac"]:
            return c["jac"][surface]
        sc = c["surf"][surface]
        posed, faces = c["posed"], self.body.faces_np
        rot = "rot" in self.free and len(self.cols) > 0
        if rot:
            y = self._moment_arms(c, surface).numpy()                              # (T, V, nc, 3)
            G = posed.world_rot[:, self.jidx].numpy()                              # (T, nc, 3, 3)
        Jz = self._shape_vertex_jacobian(p, surface, c) if self.free_shape else None
        out = {k: [] for k in self.free}
        for f, (s, face, bary, n) in enumerate(sc["corr"]):
            tri = faces[face]
            if rot:
                yb = _interpolate(y[f].reshape(len(y[f]), -1), tri, bary).reshape(len(s), -1, 3)   # (N, nc, 3)
                # ds/d delta_c = -G_c^T (yb_c x n)
                out["rot"].append(-np.einsum("nca,cab->ncb", np.cross(yb, n[:, None, :]), G[f],
                                             optimize=True).reshape(len(s), -1))
            if "transl" in out:
                out["transl"].append(-n)
            if Jz is not None:
                Jb = _interpolate(Jz[f].reshape(len(Jz[f]), -1), tri, bary).reshape(len(s), 3, -1)    # (N, 3, P)
                out["shape"].append(-(Jb * n[:, :, None]).sum(1))
        out = {k: v for k, v in out.items() if len(v)}
        c["jac"][surface] = out
        return out

    def _moment_arms(self, c, surface: str) -> torch.Tensor:
        key = ("arms", surface)
        if key not in c["jac"]:
            c["jac"][key] = self.body.moment_arms(c["surf"][surface]["x"], c["posed"], self.cols)
        return c["jac"][key]

    def _shape_vertex_jacobian(self, p, surface: str, c) -> np.ndarray:
        """``(T, V, 3, P)`` shape Jacobian of the posed surface (the layer's, joints moving)."""
        key = ("shape", surface)
        if key not in c["jac"]:
            moving = self.surfaces[surface].canonical != "fixed"
            c["jac"][key] = self.body.posed_shape_jacobian(p["shape"], c["posed"], moving).numpy()
        return c["jac"][key]

    def _reverse_block(self, part: str, loss, gw) -> Residual:
        rvs = self.reverse
        sv = None if rvs.skin_vertices is None else np.asarray(rvs.skin_vertices, dtype=bool).reshape(-1)
        name = rvs.surface or next(iter(self.surfaces))

        def residual(p, data=None):
            c = self.posed(p)
            v = c["surf"][name]["v"].numpy()
            out = np.zeros(v.shape)
            for f, (q, keep, qs) in enumerate(c["rev"]):
                if part == "all":
                    m = keep if sv is None or qs is None else keep & ~sv
                    out[f] = (v[f] - q) * m[:, None]
                elif qs is not None:
                    out[f] = (v[f] - qs) * sv[:, None]
            return torch.from_numpy(out)

        def jacobian(p, data):
            r = residual(p)
            c = self.posed(p)
            sc = c["surf"][name]
            mask = (r.abs().sum(-1) > 0).to(torch.float64)[..., None, None]          # (T, V, 1, 1)
            T, V = r.shape[:2]
            out = {}
            if "rot" in self.free and len(self.cols):
                y = self._moment_arms(c, name)
                Jr = self.body.vertex_jacobian(sc["x"], c["posed"], self.cols, arms=y) * mask
                out["rot"] = Jr.reshape(T, 3 * V, -1)
            if "transl" in self.free:
                out["transl"] = (torch.eye(3, dtype=r.dtype) * mask).reshape(T, 3 * V, 3)
            if self.free_shape:
                Jz = torch.from_numpy(self._shape_vertex_jacobian(p, name, c)) * mask
                out["shape"] = Jz.reshape(T, 3 * V, -1)
            return r, out

        return Residual(residual, kind="frame", loss=loss, data={"w": gw}, group_weight="w", jacobian=jacobian)

    # ------------------------------------------------------------------ results
    def unpack(self, values: dict):
        """``R (T, J, 3, 3)``, ``transl (T, 3)``, ``z (P,)`` of engine block values."""
        return self.rotations(values["rot"]), values["transl"].clone(), values["shape"].clone()

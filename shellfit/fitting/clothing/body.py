r"""The skinned body of the shape-under-clothing pipeline: batched posing, exact (un)posing of
points, closest points on the posed surface, and the body layer's Jacobians.

Posing (linear blend skinning, no pose correctives): a canonical point ``x_i`` attached to vertex
``i`` moves by the blended affine map of that vertex,

.. math::
    P(x_i) = M_i x_i + b_i, \qquad [M_i \mid b_i] = \sum_d w_{id} A_d ,

so unposing is exact: ``x_i = M_i^{-1} (P(x_i) - b_i)``.

Jacobians (:meth:`SkinnedBody.vertex_jacobian`). Pose: the rotation of an estimated joint ``c``
is updated in its own frame, ``R_c <- R_c \exp([\delta_c]_\times)``; with ``G_c`` its world rotation
this is the world-frame rotation ``\omega_c = G_c \delta_c`` of its subtree about the posed joint
``p_c``, so ``dv_i = (G_c \delta_c) \times y_{ic}`` with the moment arms
``y_{ic} = \sum_{d \in sub(c)} w_{id} (A_d \bar v_i) - W_{ic} p_c`` (``W_{ic}`` the skinning weight of
the subtree; closed form, supplied by the layer). Translation: the identity. Shape: ``dbeta/dz`` by
forward-mode autograd through the shape layer, then closed form (the rest shape is affine in the
betas; the posed joints move along the kinematic chain, :meth:`SkinnedBody.posed_shape_jacobian`). Nothing here uses finite differences.
"""
from __future__ import annotations

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.anny import is_anny_model, phenotype_to_betas
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle, right_jacobian_inverse
from shellfit.fitting.losses import geman_mcclure

__all__ = ["SkinnedBody", "Posed", "cloth_penalty", "pose_points", "unpose_points", "surface_query",
           "skin_face_mask", "retract_rotations", "right_jacobian_inverse"]

_FINE = ("finger", "metacarpal", "toe", "thumb", "jaw")
_LIMB = ("lowerleg", "lowerarm", "foot", "wrist", "head", "neck")
_STIFF = ("pelvis", "spine", "clavicle", "shoulder", "neck")


def cloth_penalty(s: torch.Tensor, sigma: float) -> torch.Tensor:
    r"""Clothing term of signed distances ``s`` (negative inside the body):

    .. math::
        c(s) = s^2 \ \ (s < 0), \qquad c(s) = \frac{\sigma^2 s^2}{s^2 + \sigma^2} \ \ (s \ge 0),

    quadratic inside (cloth cannot be inside the body), Geman–McClure outside (saturates at
    ``sigma^2``: the body is not pulled out to loose clothing). C1 at 0 (both branches ``~ s^2``).
    In the least-squares problems it is one residual block with the engine's signed robust kind
    ``Robust("signed_gm", sigma)`` (:mod:`~shellfit.fitting.clothing.terms`).

    Parameters
    ----------
    s : (...) float tensor
    sigma : float
        Scale (same units as ``s``), > 0.

    Returns
    -------
    (...) float tensor
    """
    if not sigma > 0:
        raise ValueError(f"sigma: expected > 0, got {sigma}")
    return torch.where(s < 0, s * s, geman_mcclure(s, sigma, "sigma2"))


def pose_points(x: torch.Tensor, M: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pose canonical points with per-point blended maps: ``M x + b`` (``x (N, 3)``, ``M (N, 3, 3)``, ``b (N, 3)``)."""
    return (M @ x[..., None])[..., 0] + b


def unpose_points(y: torch.Tensor, M: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`pose_points`: ``M^{-1} (y - b)`` (shapes as there)."""
    if y.shape != b.shape or M.shape != y.shape + (3,):
        raise ValueError(f"y/M/b: expected (N, 3), (N, 3, 3), (N, 3), got {tuple(y.shape)}, {tuple(M.shape)}, "
                         f"{tuple(b.shape)}")
    return torch.linalg.solve(M, (y - b)[..., None])[..., 0]


def surface_query(points: np.ndarray, verts: np.ndarray, faces: np.ndarray):
    """Signed distance (pseudonormal sign, negative inside), closest face, barycentric
    coordinates and the unit direction ``n`` with ``s n = p - c`` (face normal when ``p = c``).

    Returns
    -------
    s : (N,) array
    face : (N,) int array
    bary : (N, 3) array
    n : (N, 3) array
    """
    import igl
    s, face, c, _ = igl.signed_distance(points, verts, faces, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)
    face = np.asarray(face, dtype=np.int64)
    tri = verts[faces[face]]                                  # (N, 3, 3)
    a, bb, cc = tri[:, 0], tri[:, 1], tri[:, 2]
    # barycentric coordinates of the closest points (closed form, clipped for round-off)
    e0, e1, e2 = bb - a, cc - a, c - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (e2 * e0).sum(1), (e2 * e1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.stack([1 - v - w, v, w], 1).clip(0, None)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-300)
    fn = np.cross(e0, e1)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
    d = points - c
    big = np.abs(s) > 1e-7
    n = np.where(big[:, None], d / np.where(big, s, 1.0)[:, None], fn)
    return np.asarray(s), face, bary, n


def skin_face_mask(num_faces: int, skin_faces):
    """``skin_faces`` as an ``(F,)`` bool array, or ``None`` when it is ``None`` or marks no face."""
    if skin_faces is None:
        return None
    skin_faces = np.asarray(skin_faces, dtype=bool).reshape(-1)
    if len(skin_faces) != num_faces:
        raise ValueError(f"skin_faces: expected {num_faces} flags, got {len(skin_faces)}")
    return skin_faces if skin_faces.any() else None


def retract_rotations(value: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Axis-angle local rotations after a local increment: ``log(exp(value) exp(delta))``."""
    return matrix_to_axis_angle(axis_angle_to_matrix(value) @ axis_angle_to_matrix(delta))


class Posed:
    """A batch of posed frames (:meth:`SkinnedBody.pose_frames`).

    Attributes
    ----------
    A : (T, J, 3, 4) skinning transforms; M (T, V, 3, 3), b (T, V, 3) blended maps;
    world_rot : (T, J, 3, 3); joints : (T, J, 3) posed joints with translation.
    """

    def __init__(self, A, M, b, world_rot, joints):
        self.A, self.M, self.b, self.world_rot, self.joints = A, M, b, world_rot, joints

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """Posed ``(T, V, 3)`` of canonical vertices ``x (V, 3)`` or ``(T, V, 3)``."""
        return (self.M @ x[..., None].expand(self.M.shape[:-1] + (1,)))[..., 0] + self.b


class SkinnedBody:
    """A body model with the bookkeeping of the clothing fits (set-up once per model).

    Parameters
    ----------
    model : BodyModel
        Without pose correctives (``posedirs``), as the bundled Anny body; Anny models use
        phenotype logits as shape parameters, others their betas.
    frozen : tuple of str
        Keywords of joint names whose rotation is not estimated (kept as given).
    """

    def __init__(self, model, frozen=("eye",)):
        if model.posedirs is not None:
            raise ValueError("model: pose correctives (posedirs) are not supported by the clothing pipeline")
        self.model = model
        self.faces = model.faces
        self.faces_np = np.ascontiguousarray(model.faces.numpy(), dtype=np.int64)
        self.anny = is_anny_model(model)
        self.num_shape = len(model.extras["anny_phenotype_labels"]) if self.anny else model.num_betas
        J = model.num_joints
        names = [n.lower() for n in model.joint_names]
        act = [j for j in range(J) if j == 0 or not any(k in names[j] for k in frozen)]
        self.active = torch.as_tensor(act, dtype=torch.long)
        parents = model.parents
        desc = torch.zeros(J, J, dtype=torch.float64)
        for d in range(J):
            a = d
            while a >= 0:
                desc[a, d] = 1.0
                a = parents[a]
        self.desc = desc[self.active]                         # (Ja, J)
        self.idx = model.skin_indices                          # (V, k)
        self.w = model.skin_weights.to(torch.float64)          # (V, k)
        self.desc_vk = self.desc[:, self.idx]                  # (Ja, V, k)
        self.wsub = torch.einsum("cvk,vk->vc", self.desc_vk, self.w)   # (V, Ja) subtree weights
        grp = []
        for j in act:
            n = names[j]
            grp.append(0 if j == 0 else 3 if any(k in n for k in _FINE) else 2 if any(k in n for k in _LIMB) else 1)
        self.group = torch.as_tensor(grp)                      # 0 root, 1 torso/proximal, 2 distal, 3 fine
        self.fine = self.group == 3
        self.stiff = torch.as_tensor([j != 0 and any(k in names[j] for k in _STIFF) for j in act])

    @property
    def num_active(self) -> int:
        return int(self.active.numel())

    @property
    def num_vertices(self) -> int:
        return int(self.model.num_vertices)

    # ------------------------------------------------------------------ shape
    def betas(self, z: torch.Tensor) -> torch.Tensor:
        """Betas ``(1, K)`` of the shape parameters ``z (P,)`` (Anny: phenotype logits)."""
        if self.anny:
            return phenotype_to_betas(self.model, torch.sigmoid(z[None])).to(z.dtype)
        return z[None]

    def rest(self, z: torch.Tensor):
        """Shaped rest vertices ``(V, 3)`` and joints ``(J, 3)``."""
        rs = self.model.rest_shape(self.betas(z), cache=False)
        return rs.vertices[0], rs.joints[0]

    def rest_jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """Jacobian ``(V, 3, P)`` of the rest vertices w.r.t. ``z`` (forward-mode autograd)."""
        return self.shape_jacobian(z, lambda rv, rj: rv)

    def betas_jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """``dbeta/dz (K, P)`` (vectorised forward-mode autograd through the shape layer; cached per value)."""
        z = z.detach()
        c = getattr(self, "_jb", None)
        if c is not None and torch.equal(c[0], z):
            return c[1]
        if self.anny:
            Jb = torch.autograd.functional.jacobian(lambda u: self.betas(u)[0], z, vectorize=True,
                                                    strategy="forward-mode")
        else:
            Jb = torch.eye(z.numel(), dtype=z.dtype)
        self._jb = (z.clone(), Jb)
        return Jb

    def rest_tangents(self, z: torch.Tensor):
        """Tangents ``(P, V, 3)`` and ``(P, J, 3)`` of the rest vertices and joints along each shape
        parameter: both are affine in the betas, so their tangents are the linear part applied to
        the columns of :meth:`betas_jacobian` (cached per value of ``z``)."""
        z = z.detach()
        c = getattr(self, "_tangents", None)
        if c is not None and torch.equal(c[0], z):
            return c[1], c[2]
        Jb = self.betas_jacobian(z)
        lin = self.model.rest_shape(Jb.T.contiguous(), cache=False)
        zero = self.model.rest_shape(torch.zeros_like(Jb.T[:1]), cache=False)
        self._tangents = (z.clone(), lin.vertices - zero.vertices, lin.joints - zero.joints)
        return self._tangents[1], self._tangents[2]

    def rest_jacobian(self, z: torch.Tensor) -> torch.Tensor:
        """Jacobian ``(V, 3, P)`` of the rest vertices w.r.t. ``z``."""
        return torch.movedim(self.rest_tangents(z)[0], 0, -1)

    def posed_shape_jacobian(self, z: torch.Tensor, posed: "Posed", moving: bool = True) -> torch.Tensor:
        """Shape Jacobian ``(T, V, 3, P)`` of posed vertices (closed form through the kinematic chain).

        With ``dr`` the rest-joint tangent, the posed joints move by
        ``dp_c = sum_{a <= c} G_{parent(a)} (dr_a - dr_{parent(a)})`` (ancestors ``a`` of ``c``, itself
        included), the translation of ``A_c`` by ``dp_c - G_c dr_c``; a vertex moves by ``M_i dx_i``
        (``moving``: its canonical point is ``T(z)`` or ``T(z) + D``; else fixed) plus the blend of those.
        """
        tv, tj = self.rest_tangents(z)                                            # (P, V, 3), (P, J, 3)
        parents = torch.as_tensor([max(p, 0) for p in self.model.parents], dtype=torch.long)
        root = torch.as_tensor([p < 0 for p in self.model.parents])
        e = tj - torch.where(root[None, :, None], torch.zeros_like(tj), tj[:, parents])     # (P, J, 3)
        Gp = posed.world_rot[:, parents].clone()                                  # (T, J, 3, 3)
        Gp[:, root] = torch.eye(3, dtype=Gp.dtype)
        u = torch.einsum("tjab,pjb->tpja", Gp, e)
        dp = torch.einsum("ac,tpai->tpci", self._ancestors(), u)                  # (T, P, J, 3)
        dA = dp - torch.einsum("tjab,pjb->tpja", posed.world_rot, tj)
        dv = (self.w[None, None, :, :, None] * dA[:, :, self.idx]).sum(3)        # (T, P, V, 3)
        if moving:
            dv = dv + torch.einsum("tvab,pvb->tpva", posed.M, tv)
        return dv.permute(0, 2, 3, 1)

    def _ancestors(self) -> torch.Tensor:
        """``(J, J)``: entry ``(a, c)`` is 1 when ``a`` is ``c`` or an ancestor of it."""
        if not hasattr(self, "_anc"):
            J = self.model.num_joints
            anc = torch.zeros(J, J, dtype=torch.float64)
            for c in range(J):
                a = c
                while a >= 0:
                    anc[a, c] = 1.0
                    a = self.model.parents[a]
            self._anc = anc
        return self._anc

    # ------------------------------------------------------------------ pose
    def pose_frames(self, rest_j: torch.Tensor, R: torch.Tensor, transl: torch.Tensor) -> Posed:
        """Blended maps of ``T`` frames: local rotations ``R (T, J, 3, 3)``, ``transl (T, 3)``."""
        T = R.shape[0]
        rj = rest_j[None].expand(T, -1, -1)
        wr, wp = lbs.forward_kinematics(R, rj, self.model.tree)
        A = lbs.skinning_transforms(wr, wp, rj, transl)[:, :, :3]                 # (T, J, 3, 4)
        blend = (self.w[None, :, :, None, None].to(A.dtype) * A[:, self.idx]).sum(2)          # (T, V, 3, 4)
        return Posed(A, blend[..., :3], blend[..., 3], wr, wp + transl[:, None])

    def pose(self, rest_v: torch.Tensor, rest_j: torch.Tensor, R: torch.Tensor, transl: torch.Tensor) -> dict:
        """One frame: ``verts (V, 3)``, ``M (V, 3, 3)``, ``b (V, 3)``, ``world_rot (J, 3, 3)``,
        ``joints (J, 3)`` (posed, with translation), ``A (J, 3, 4)``."""
        p = self.pose_frames(rest_j, R[None], transl[None])
        return {"verts": p.apply(rest_v)[0], "M": p.M[0], "b": p.b[0], "world_rot": p.world_rot[0],
                "joints": p.joints[0], "A": p.A[0]}

    def moment_arms(self, x: torch.Tensor, posed: Posed, cols: torch.Tensor) -> torch.Tensor:
        """``y (T, V, nc, 3)`` of the estimated active joints ``cols`` for canonical vertices ``x (V, 3)``."""
        A = posed.A[:, self.idx]                                                  # (T, V, k, 3, 4)
        X = (A[..., :3] @ x[None, :, None, :, None])[..., 0] + A[..., 3]          # (T, V, k, 3)
        S = torch.einsum("cvk,vk,tvkx->tvcx", self.desc_vk[cols], self.w, X)
        return S - self.wsub[None, :, cols, None] * posed.joints[:, self.active[cols]][:, None]

    def vertex_jacobian(self, x: torch.Tensor, posed: Posed, cols: torch.Tensor, arms=None) -> torch.Tensor:
        """Pose Jacobian ``(T, V, 3, 3 nc)`` of the posed vertices w.r.t. local increments of the
        joints ``cols`` (closed form, module docstring); ``arms``: precomputed :meth:`moment_arms`."""
        y = self.moment_arms(x, posed, cols) if arms is None else arms            # (T, V, nc, 3)
        G = posed.world_rot[:, self.active[cols]]                                 # (T, nc, 3, 3)
        # d v = (G d) x y: column b of joint c is g = G_c e_b, (g x y)_a = g_{a+1} y_{a+2} - g_{a+2} y_{a+1}
        g = G.transpose(-1, -2)[:, None]                                           # (T, 1, nc, 3b, 3)
        yy = y[:, :, :, None, :]                                                   # (T, V, nc, 1, 3)
        T, V, nc = y.shape[:3]
        out = torch.empty(T, V, 3, nc, 3, dtype=y.dtype)
        for a in range(3):
            b, c = (a + 1) % 3, (a + 2) % 3
            torch.sub(g[..., b] * yy[..., c], g[..., c] * yy[..., b], out=out[:, :, a])
        return out.reshape(T, V, 3, -1)                                            # (T, V, 3, 3 nc)

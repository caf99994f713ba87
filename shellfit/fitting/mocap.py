r"""Motion-capture fitting with a skinned body model, MoSh-style (Loper, Mahmood, Black, SIGGRAPH Asia 2014).

Markers are *latent points attached to the body*: marker ``m`` sits at a barycentric point of a
rest-shape triangle, slides tangentially by ``s_m`` (two coordinates in the triangle's frame) and
is pushed out along the interpolated normal by ``d_m`` (default 9.5 mm, skin plus marker radius):

.. math:: \bar m_m(\beta) = \sum_k b_{mk} \bar v_{f_{mk}}(\beta) + s_{m1} u_{m1} + s_{m2} u_{m2} + d_m n_m(\beta),

and follows the body by linear blend skinning with the barycentric blend of its triangle's vertex
weights, ``m_m = (\sum_c w_{mc} A_c(\theta, \beta)) \bar m_m``. Only the markers are skinned (not
the mesh), and joints that carry no marker motion (fingers, toes, eyes by default) are folded
into their nearest kept ancestor, which is exact while their rotations are zero; so a frame costs a
forward-kinematics pass over a few dozen joints and ``M`` skinned points.

Stage I (a subset of frames): body shape (Anny phenotypes through a sigmoid, or betas with an L2
prior for other models), the marker placements (normal offset with a Gaussian prior around its
nominal value, tangential slide with a zero-mean prior) and the poses of those frames, with a
pose prior; staged: rigid, then pose, then everything. Stage II (every frame, in short windows
warm-started from the previous window): pose and translation with the shape and markers fixed,
temporal smoothness to the previous frames, a robust Geman–McClure marker term (``sigma^2 r^2 /
(r^2 + sigma^2)``, label swaps and outliers stop pulling beyond ``sigma``) and missing (NaN)
markers masked.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.anny import is_anny_model, phenotype_to_betas
from shellfit.body.markers import MarkerSet, match_labels, vertex_normals
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.losses import l2_prior, marker_loss, marker_residuals, temporal_smoothness
from shellfit.fitting.trainer import Stage, Trainer

__all__ = ["MocapConfig", "MarkerBody", "MocapFit", "MocapFitter", "fit_mocap", "rigid_init", "gauss_newton_poses",
           "DEFAULT_FROZEN"]

log = logging.getLogger(__name__)

DEFAULT_FROZEN = ("finger", "metacarpal", "toe", "eye", "thumb", "jaw")
_TORSO = ("C7", "CLAV", "STRN", "T10", "LFWT", "RFWT", "LBWT", "RBWT", "LSHO", "RSHO", "RBAC", "LFHD", "RFHD",
          "LBHD", "RBHD")


@dataclass(frozen=True)
class MocapConfig:
    """Settings of :class:`MocapFitter` (lengths in metres, angles in radians).

    Attributes
    ----------
    offset, offset_std : float
        Nominal marker distance from the skin and the std of its prior (0: fixed at ``offset``).
    slide_std : float
        Std of the tangential marker slide prior (0: no slide).
    shape_frames : int
        Frames used by stage I (spread evenly over the selected frames).
    sigma : float
        Geman–McClure scale of the marker term (``"sigma2"`` scaling).
    noise : float
        Marker noise level that normalises the data term (residuals are measured in units of it).
    pose_prior, shape_prior, smooth : float
        Weights of the pose L2 prior (non-root joints), the shape prior and the first-order temporal
        smoothness (stage II, pose and translation to the previous frames).
    beta_std : float
        Anny models: std (in units of the phenotype-induced spread of each beta) of the free beta
        correction added to the phenotype shape (0 would forbid it; not used for other models).
    stage1_rounds : int
        Stage I alternations of per-frame poses (Levenberg–Marquardt) and shape + marker placement (L-BFGS).
    stage1_iters, stage2_iters : int
        L-BFGS iterations of each stage I step / of each stage II window (robust term).
    stage2_l2_iters : int
        Stage II iterations with a squared marker term before the robust one (0: none).
    history : int
        L-BFGS history of stage II.
    solver : {"gn", "lbfgs"}
        Stage II solver: Levenberg–Marquardt (:func:`gauss_newton_poses`) or L-BFGS on the terms.
    gn_iters, gn_l2_iters : int
        Levenberg–Marquardt iterations per window, the first ``gn_l2_iters`` with a squared marker term.
    window : int
        Frames optimised jointly in stage II.
    frozen : tuple of str
        Joint-name keywords of joints kept at zero rotation (folded into their parents).
    seed : int
    """

    offset: float = 0.0095
    offset_std: float = 0.003
    slide_std: float = 0.02
    shape_frames: int = 12
    sigma: float = 0.05
    noise: float = 0.005
    pose_prior: float = 0.05
    shape_prior: float = 0.1
    beta_std: float = 0.0
    smooth: float = 2.0
    stage1_iters: int = 60
    stage1_rounds: int = 5
    stage2_iters: int = 30
    stage2_l2_iters: int = 30
    solver: str = "gn"
    gn_iters: int = 12
    gn_l2_iters: int = 3
    history: int = 20
    window: int = 8
    frozen: tuple = DEFAULT_FROZEN
    seed: int = 0


class MarkerBody:
    """Markers attached to a body model, skinned on their own (set-up once per model and marker set).

    Parameters
    ----------
    model : BodyModel
    markers : MarkerSet
        On ``model.faces``.
    frozen : tuple of str
        Keywords of joint names to fold away (kept at zero rotation); a joint with a kept
        descendant is always kept.
    dtype : torch dtype
    """

    def __init__(self, model, markers: MarkerSet, frozen=DEFAULT_FROZEN, dtype=torch.float64):
        if int(markers.faces.max()) >= model.faces.shape[0]:
            raise ValueError(f"markers: refer to face {int(markers.faces.max())} but the model has "
                             f"{model.faces.shape[0]} faces")
        self.model, self.markers, self.dtype = model, markers, dtype
        J = model.num_joints
        parents = list(model.parents)
        keep = np.array([not any(k in n.lower() for k in frozen) for n in model.joint_names])
        keep[0] = True
        changed = True
        while changed:                                       # keep ancestors of kept joints
            changed = False
            for j in range(1, J):
                if keep[j] and not keep[parents[j]]:
                    keep[parents[j]] = True
                    changed = True
        kept = np.flatnonzero(keep)
        target = np.arange(J)
        for j in range(J):                                   # nearest kept ancestor
            a = j
            while not keep[a]:
                a = parents[a]
            target[j] = a
        pos = {int(j): i for i, j in enumerate(kept)}
        self.kept = torch.as_tensor(kept, dtype=torch.long)
        self.tree = lbs.build_kinematic_tree([-1] + [pos[int(target[parents[j]])] for j in kept[1:]])
        faces = model.faces
        tri = faces[markers.faces]                           # (M, 3)
        near = torch.isin(faces, tri.unique()).any(1)        # faces touching a marker triangle's vertex
        sub = faces[near].unique()                           # (S,) vertices needed for the normals
        remap = torch.full((model.num_vertices,), -1, dtype=torch.long)
        remap[sub] = torch.arange(sub.numel())
        self.vertices = sub
        self.sub_faces = remap[faces[near]]                  # (Fs, 3) into the subset
        self.tri = remap[tri]                                # (M, 3) into the subset
        self.bary = markers.bary.to(dtype)                   # (M, 3)
        fold = torch.zeros(J, len(kept), dtype=dtype)
        fold[torch.arange(J), torch.as_tensor([pos[int(t)] for t in target])] = 1.0
        self.weights = model.weights.to(dtype)[sub] @ fold   # (S, Jr)
        self.marker_weights = (self.weights[self.tri] * self.bary[:, :, None]).sum(1)   # (M, Jr)
        rp = self.tree.parents
        desc = torch.eye(len(kept), dtype=dtype)            # desc[c, d] = 1 if d is in the subtree of c
        for d in range(1, len(kept)):
            a = rp[d]
            while a >= 0:
                desc[a, d] = 1.0
                a = rp[a]
        self.descendants = desc
        self.anny = is_anny_model(model)

    @property
    def num_joints(self) -> int:
        """Joints of the reduced kinematic tree."""
        return int(self.kept.numel())

    @property
    def num_markers(self) -> int:
        return len(self.markers)

    def betas(self, shape: torch.Tensor, delta: torch.Tensor | None = None) -> torch.Tensor:
        """Betas ``(B, K)`` of shape parameters ``(B, P)`` (Anny: phenotype logits, plus an optional
        free correction ``delta (B, K)`` of the betas; otherwise the betas themselves)."""
        if self.anny:
            b = phenotype_to_betas(self.model, torch.sigmoid(shape)).to(shape.dtype)
            return b if delta is None else b + delta
        return shape

    def beta_std(self) -> torch.Tensor:
        """Per-coefficient spread of the betas (Anny: std over 256 seeded random phenotypes; else 1)."""
        if not self.anny:
            return torch.ones(self.model.num_betas, dtype=self.dtype)
        g = torch.Generator().manual_seed(0)
        P = len(self.model.extras["anny_phenotype_labels"])
        b = phenotype_to_betas(self.model, torch.rand(256, P, generator=g, dtype=self.dtype))
        return b.std(0).clamp_min(1e-4)

    def rest(self, betas: torch.Tensor):
        """Rest-pose subset vertices and reduced rest joints.

        Parameters
        ----------
        betas : (1, K) float tensor

        Returns
        -------
        vertices : (S, 3) float tensor
            The vertices :attr:`vertices` of the shaped rest mesh.
        joints : (Jr, 3) float tensor
        """
        rs = self.model.rest_shape(betas, cache=False)
        return rs.vertices[0, self.vertices], rs.joints[0, self.kept]

    def marker_positions(self, verts: torch.Tensor, normal_offsets: torch.Tensor,
                         slide: torch.Tensor | None = None) -> torch.Tensor:
        r"""Markers on (posed) subset vertices, as :meth:`MarkerSet.positions` plus a tangential slide
        ``s_1 u_1 + s_2 u_2`` (``u_1`` the triangle's first edge projected off the normal, ``u_2 = n x u_1``).

        Parameters
        ----------
        verts : (B, S, 3) float tensor
        normal_offsets : (M,) float tensor
        slide : (M, 2) float tensor or None

        Returns
        -------
        (B, M, 3) float tensor
        """
        b = self.bary.to(verts)
        p = (verts[:, self.tri] * b[:, :, None]).sum(2)      # (B, M, 3)
        n = vertex_normals(verts, self.sub_faces)[:, self.tri]
        n = (n * b[:, :, None]).sum(2)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        p = p + normal_offsets[:, None] * n
        if slide is not None:
            e = verts[:, self.tri[:, 1]] - verts[:, self.tri[:, 0]]
            e = e - (e * n).sum(-1, keepdim=True) * n
            u1 = e / e.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            u2 = torch.linalg.cross(n, u1, dim=-1)
            p = p + slide[:, :1] * u1 + slide[:, 1:] * u2
        return p

    def pose(self, rest_verts: torch.Tensor, rest_joints: torch.Tensor, orient: torch.Tensor,
             pose: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        """Posed subset vertices (LBS with the folded weights; pose correctives when the model has them).

        Parameters
        ----------
        rest_verts : (S, 3) float tensor
        rest_joints : (Jr, 3) float tensor
        orient : (B, 3) float tensor
            Root rotation (axis-angle) about the root joint.
        pose : (B, Jr - 1, 3) float tensor
            Axis-angle local rotations of the kept non-root joints.
        transl : (B, 3) float tensor

        Returns
        -------
        (B, S, 3) float tensor
        """
        B = orient.shape[0]
        R = axis_angle_to_matrix(torch.cat([orient[:, None], pose], 1))          # (B, Jr, 3, 3)
        j = rest_joints.expand(B, -1, -1)
        v = rest_verts.expand(B, -1, -1)
        if self.model.posedirs is not None:
            full = torch.eye(3, dtype=R.dtype).repeat(B, self.model.num_joints, 1, 1)
            full[:, self.kept] = R
            pd = self.model.posedirs.to(R)[:, self.vertices]                      # (P, S, 3)
            v = v + (lbs.pose_feature(full) @ pd.reshape(pd.shape[0], -1)).reshape(B, -1, 3)
        wr, wp = lbs.forward_kinematics(R, j, self.tree)
        A = lbs.skinning_transforms(wr, wp, j, transl)[:, :, :3, :]              # (B, Jr, 3, 4)
        blend = (self.weights.to(A) @ A.reshape(B, -1, 12)).reshape(B, -1, 3, 4)  # (B, S, 3, 4)
        return blend[..., 3] + blend[..., 0] * v[..., 0:1] + blend[..., 1] * v[..., 1:2] + blend[..., 2] * v[..., 2:3]

    def markers_at(self, rest_verts, rest_joints, orient, pose, transl, normal_offsets, slide=None):
        """Posed markers ``(B, M, 3)`` (:meth:`pose` then :meth:`marker_positions`)."""
        return self.marker_positions(self.pose(rest_verts, rest_joints, orient, pose, transl), normal_offsets, slide)

    def full_pose(self, orient: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Axis-angle pose of all model joints (root first; folded joints zero).

        Returns
        -------
        (B, J, 3) float tensor
        """
        B = orient.shape[0]
        full = torch.zeros(B, self.model.num_joints, 3, dtype=orient.dtype, device=orient.device)
        full[:, self.kept] = torch.cat([orient[:, None], pose], 1)
        return full


def rigid_init(body: MarkerBody, rest_markers: torch.Tensor, rest_joints: torch.Tensor, obs: torch.Tensor,
               names=None):
    """Root rotation and translation of each frame by Procrustes of the rest markers onto the
    visible observed markers (torso markers when at least 4 are visible).

    Parameters
    ----------
    obs : (T, M, 3) float tensor with NaN

    Returns
    -------
    orient : (T, 3) float tensor
    transl : (T, 3) float tensor
    """
    from shellfit.mesh.rigid import procrustes
    names = names or body.markers.names
    torso = torch.tensor([n in _TORSO for n in names])
    T = obs.shape[0]
    orient = torch.zeros(T, 3, dtype=rest_markers.dtype)
    transl = torch.zeros(T, 3, dtype=rest_markers.dtype)
    j0 = rest_joints[0]
    for t in range(T):
        vis = ~torch.isnan(obs[t]).any(-1)
        use = vis & torso if int((vis & torso).sum()) >= 4 else vis
        if int(use.sum()) < 3:
            if t:
                orient[t], transl[t] = orient[t - 1], transl[t - 1]
            continue
        R, tr, _ = procrustes(rest_markers[use], obs[t, use])
        orient[t] = matrix_to_axis_angle(R)
        transl[t] = tr + R @ j0 - j0
    return orient, transl


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(v.shape + (3,))


def gauss_newton_poses(body: MarkerBody, rest_v, rest_j, normal, slide, orient, pose, transl, obs, *,
                       scale: float, sigma: float, pose_prior: float, smooth: float, prev=None,
                       iterations: int = 8, l2_iterations: int = 2, lam: float = 1e-3):
    r"""Levenberg–Marquardt on the marker residuals of a window of frames (in place).

    The update of each joint is a world-frame rotation increment ``omega_c`` of its subtree about
    the joint; the Jacobian of a marker is ``dm/d omega_c = -[y_c]_x`` with
    ``y_c = sum_k b_k sum_{d in subtree(c)} w_{kd} (A_d v_k - j_c) + W_c o_m`` (triangle corners
    ``v_k``, ``W_c`` the marker's weight in the subtree, ``o_m`` its current offset from the surface,
    assumed to rotate with the skin), an approximation (the normal is not differentiated) used only
    for the step direction: the robust cost (Geman–McClure ``sigma2`` via IRLS weights
    ``sigma^4 / (r^2 + sigma^2)^2``, after ``l2_iterations`` plain least-squares ones), pose prior and
    first-order smoothness (to ``prev`` and the neighbouring frames, block-Jacobi) are evaluated exactly
    and a step is kept only if it lowers the cost.

    Parameters
    ----------
    orient : (n, 3), pose : (n, Jr - 1, 3), transl : (n, 3) float tensors
        Initial values, updated in place.
    obs : (n, M, 3) float tensor with NaN
    prev : (1, 3 Jr + 3) float tensor or None
        The frame before the window as ``[orient, pose, 10 transl]``.

    Returns
    -------
    int
        Cost evaluations.
    """
    n, Jr, M = orient.shape[0], body.num_joints, body.num_markers
    vis = ~torch.isnan(obs).any(-1)                          # (n, M)
    obs0 = torch.nan_to_num(obs)
    wm = body.marker_weights.to(obs)                         # (M, Jr)
    desc = body.descendants.to(obs)                          # (Jr, Jr)
    Wc = wm @ desc.T                                         # (M, Jr) subtree weight of each joint
    v_tri = rest_v[body.tri]                                 # (M, 3, 3) rest triangle corners
    wk = body.weights.to(obs)[body.tri] * body.bary.to(obs)[:, :, None]   # (M, 3, Jr) b_k w_kd
    Wkc = torch.einsum("mkd,cd->mc", wk, desc)               # (M, Jr)
    tscale = torch.ones(3 * Jr + 3, dtype=obs.dtype)
    tscale[-3:] = 10.0

    def vec(o, p, t):
        return torch.cat([o, p.reshape(o.shape[0], -1), 10.0 * t], 1)

    def cost(o, p, t, robust):
        pred = body.markers_at(rest_v, rest_j, o, p, t, normal, slide)
        r2 = (((pred - obs0) ** 2).sum(-1)) * vis
        data = (sigma ** 2 * r2 / (r2 + sigma ** 2)).sum() if robust else r2.sum()
        v = vec(o, p, t)
        sm = temporal_smoothness(v, 1, prev)
        return scale * data + pose_prior * (p ** 2).sum() + smooth * sm, pred

    evals = 0
    with torch.no_grad():
        c0, pred = cost(orient, pose, transl, l2_iterations <= 0)
        evals += 1
        for it in range(iterations):
            robust = it >= l2_iterations
            if it == l2_iterations:
                c0, pred = cost(orient, pose, transl, True)
                evals += 1
            R = axis_angle_to_matrix(torch.cat([orient[:, None], pose], 1))      # (n, Jr, 3, 3)
            jr = rest_j.expand(n, -1, -1)
            wr, wp = lbs.forward_kinematics(R, jr, body.tree)
            A = lbs.skinning_transforms(wr, wp, jr, transl)[:, :, :3]           # (n, Jr, 3, 4)
            jw = wp + transl[:, None]                                            # world joints
            # posed triangle corners per bone, then the subtree sums of each joint
            Pv = torch.einsum("bdxy,mky->bdmkx", A[..., :3], v_tri) + A[:, :, None, None, :, 3]  # (n, Jr, M, 3, 3)
            y = torch.einsum("mkd,bdmkx,cd->bmcx", wk, Pv, desc) - Wkc[None, :, :, None] * jw[:, None]
            p_surf = torch.einsum("mkd,bdmkx->bmx", wk, Pv)                    # interpolated surface point
            y = y + Wc[None, :, :, None] * (pred - p_surf)[:, :, None]         # offset follows the rotation
            Jrot = -_skew(y)                                                     # (n, M, Jr, 3, 3) d m / d omega
            Jt = wm.sum(1)[None, :, None, None] * torch.eye(3, dtype=obs.dtype)  # (1, M, 3, 3)
            Jfull = torch.cat([Jrot.permute(0, 1, 3, 2, 4).reshape(n, M, 3, 3 * Jr),
                               Jt.expand(n, M, 3, 3)], -1).reshape(n, 3 * M, 3 * Jr + 3)
            e = (pred - obs0) * vis[..., None]                                   # (n, M, 3)
            r2 = (e * e).sum(-1)
            w = (sigma ** 4 / (r2 + sigma ** 2) ** 2 if robust else torch.ones_like(r2)) * vis
            w3 = w.repeat_interleave(3, 1)                                       # (n, 3M)
            H = scale * torch.einsum("bri,br,brj->bij", Jfull, w3, Jfull)
            g = scale * torch.einsum("bri,br->bi", Jfull, w3 * e.reshape(n, -1))
            # priors in omega coordinates: delta theta_c ~ Rw_parent^T omega_c
            Rp = torch.cat([torch.eye(3, dtype=obs.dtype).expand(n, 1, 3, 3),
                            wr[:, list(body.tree.parent_index[1:].tolist())]], 1)   # (n, Jr, 3, 3)
            th = torch.cat([torch.zeros_like(orient)[:, None], pose], 1)          # (n, Jr, 3) (root: no prior)
            gp = torch.einsum("bcij,bcj->bci", Rp, th)                             # Rp theta
            pmask = torch.ones(Jr, dtype=obs.dtype)
            pmask[0] = 0.0
            diag = torch.cat([(pose_prior * pmask)[:, None].expand(Jr, 3).reshape(-1),
                              torch.zeros(3, dtype=obs.dtype)])
            g = g + 2 * 0.5 * torch.cat([(pose_prior * gp).reshape(n, -1), torch.zeros(n, 3, dtype=obs.dtype)], 1)
            if smooth > 0:
                v = vec(orient, pose, transl)                                    # (n, D)
                left = torch.cat([prev.to(v) if prev is not None else v[:1], v[:-1]], 0)
                right = torch.cat([v[1:], v[-1:]], 0)
                dv = (v - left) + (v - right)                                    # (n, D)
                cnt = torch.ones(n, 1, dtype=v.dtype) * 2
                cnt[-1] = 1.0
                if prev is None:
                    cnt[0] -= 1.0
                dvr = dv[:, :3 * Jr].reshape(n, Jr, 3)
                gs = torch.cat([torch.einsum("bcij,bcj->bci", Rp, dvr).reshape(n, -1), dv[:, 3 * Jr:] * 10.0], 1)
                g = g + smooth * gs
                H = H + smooth * torch.diag_embed(cnt * tscale ** 2)
            H = H + torch.diag_embed(diag.expand(n, -1))
            # LM step, accepted only when the cost drops
            for _ in range(4):
                Hd = H + lam * torch.diag_embed(torch.diagonal(H, dim1=1, dim2=2) + 1e-9)
                step = -torch.linalg.solve(Hd, g[..., None])[..., 0]             # (n, D)
                om = step[:, :3 * Jr].reshape(n, Jr, 3)
                E = axis_angle_to_matrix(om)
                Rn = Rp.transpose(-1, -2) @ E @ Rp @ R                            # new local rotations
                aa = matrix_to_axis_angle(Rn)
                o1, p1, t1 = aa[:, 0], aa[:, 1:], transl + step[:, 3 * Jr:]
                c1, pred1 = cost(o1, p1, t1, robust)
                evals += 1
                if c1 <= c0:
                    orient.copy_(o1)
                    pose.copy_(p1)
                    transl.copy_(t1)
                    c0, pred = c1, pred1
                    lam = max(lam / 3.0, 1e-7)
                    break
                lam *= 5.0
            else:
                break
    return evals


class _ShapeParams(torch.nn.Module):
    def __init__(self, shape, M, orient, transl, nj, offset, nb):
        super().__init__()
        self.shape = torch.nn.Parameter(shape.clone())
        # marker placement, whitened by its prior: normal = offset + offset_std * u, slide = slide_std * w
        self.u = torch.nn.Parameter(torch.zeros(M, dtype=shape.dtype))
        self.w = torch.nn.Parameter(torch.zeros(M, 2, dtype=shape.dtype))
        self.orient = torch.nn.Parameter(orient.clone())
        self.transl = torch.nn.Parameter(transl.clone())
        self.pose = torch.nn.Parameter(torch.zeros(orient.shape[0], nj - 1, 3, dtype=shape.dtype))
        self.dbeta = torch.nn.Parameter(torch.zeros(nb, dtype=shape.dtype))


class _PoseParams(torch.nn.Module):
    def __init__(self, W, nj, dtype):
        super().__init__()
        self.orient = torch.nn.Parameter(torch.zeros(W, 3, dtype=dtype))
        self.transl = torch.nn.Parameter(torch.zeros(W, 3, dtype=dtype))
        self.pose = torch.nn.Parameter(torch.zeros(W, nj - 1, 3, dtype=dtype))


@dataclass
class MocapFit:
    """Result of :meth:`MocapFitter.fit`.

    Attributes
    ----------
    betas : (1, K) float64 tensor
    shape : (P,) float64 tensor
        The optimised shape parameters (Anny phenotype logits, or betas).
    pose : (T, J, 3) float64 tensor
        Axis-angle, all joints, root first.
    transl : (T, 3) float64 tensor
    markers : MarkerSet
        Fitted placement (faces/bary of the layout, fitted normal offsets; the slide is in
        ``slide``).
    slide : (M, 2) float64 tensor
    residuals : (T, M) float64 array
        Marker distances (metres), NaN where missing.
    frames : (T,) int array
        Frame indices fitted.
    timings : dict
        ``stage1_s``, ``stage2_s``, ``fps`` (stage II frames per second).
    """

    betas: torch.Tensor
    shape: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    markers: MarkerSet
    slide: torch.Tensor
    residuals: np.ndarray
    frames: np.ndarray
    timings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """``rms_mm, mean_mm, max_mm`` over all visible marker observations, ``frames``, per-frame RMS."""
        r = self.residuals[~np.isnan(self.residuals)] * 1000.0
        per = np.sqrt(np.nanmean(self.residuals ** 2, axis=1)) * 1000.0 if self.residuals.size else np.zeros(0)
        return {"rms_mm": float(np.sqrt(np.mean(r ** 2))) if r.size else float("nan"),
                "mean_mm": float(r.mean()) if r.size else float("nan"),
                "max_mm": float(r.max()) if r.size else float("nan"),
                "median_frame_rms_mm": float(np.nanmedian(per)) if per.size else float("nan"),
                "frames": int(len(self.frames)), **self.timings}


class MocapFitter:
    """MoSh-style fitting of a body model to marker trajectories (set-up once, :meth:`fit` per sequence).

    Parameters
    ----------
    model : BodyModel
    markers : MarkerSet
        Nominal layout on ``model.faces`` (offsets are replaced by ``config.offset``).
    config : MocapConfig
    callbacks : sequence of Callback
        Passed to the stage II :class:`~shellfit.fitting.trainer.Trainer`.
    """

    def __init__(self, model, markers: MarkerSet, config: MocapConfig = MocapConfig(), callbacks=()):
        if config.solver not in ("gn", "lbfgs"):
            raise ValueError(f"config.solver: expected 'gn' or 'lbfgs', got {config.solver!r}")
        if config.window < 1 or config.shape_frames < 1:
            raise ValueError(f"config: window and shape_frames must be >= 1, got {config.window}, {config.shape_frames}")
        self.model, self.config, self.callbacks = model, config, list(callbacks)
        self.layout = markers
        self.dtype = torch.float64

    def _body(self, names):
        ms = self.layout.subset(names)
        return MarkerBody(self.model, ms, self.config.frozen, self.dtype)

    def fit(self, points, labels, frames=None, checkpoint=None, shape=None) -> MocapFit:
        """Fit a sequence.

        Parameters
        ----------
        points : (T, N, 3) float array
            Marker positions (metres), NaN where missing.
        labels : sequence of str, length N
            C3D labels (``Subject:`` prefixes allowed); labels not in the layout are ignored
            (and logged).
        frames : slice, sequence of int or None
            Frames to fit (default all).
        checkpoint : path or None
            Stage II checkpoint (resume an interrupted fit).
        shape : (P,) float tensor or None
            Known shape parameters (Anny: phenotype logits; otherwise betas), kept fixed; stage I
            then estimates only the marker placement and the poses.

        Returns
        -------
        MocapFit
        """
        cfg = self.config
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 3 or pts.shape[2] != 3:
            raise ValueError(f"points: expected shape (T, N, 3), got {pts.shape}")
        if len(labels) != pts.shape[1]:
            raise ValueError(f"labels: expected {pts.shape[1]} labels, got {len(labels)}")
        idx = np.arange(pts.shape[0])
        if frames is not None:
            idx = idx[frames] if isinstance(frames, slice) else np.asarray(frames, dtype=np.int64)
        if len(idx) == 0:
            raise ValueError("frames: selects no frame")
        match = match_labels(labels, self.layout.names)
        if len(match.marker_index) < 4:
            raise ValueError(f"labels: only {len(match.marker_index)} labels match the marker layout "
                             f"({list(self.layout.names)[:6]}...)")
        names = [self.layout.names[i] for i in match.marker_index.tolist()]
        body = self._body(names)
        obs = torch.as_tensor(pts[idx][:, match.label_index.numpy()], dtype=self.dtype)   # (T, M, 3)
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        shape, dbeta, normal, slide, first = self._stage1(body, obs, names, shape)
        t1 = time.perf_counter()
        with torch.no_grad():
            betas = body.betas(shape[None], None if dbeta is None else dbeta[None])
            rest_v, rest_j = body.rest(betas)
        orient, pose, transl = self._stage2(body, obs, rest_v, rest_j, normal, slide, first, checkpoint)
        t2 = time.perf_counter()
        with torch.no_grad():
            pred = body.markers_at(rest_v, rest_j, orient, pose, transl, normal, slide)
            dist, vis = marker_residuals(pred, obs)
            res = torch.where(vis, dist, torch.full_like(dist, float("nan"))).numpy()
            full = body.full_pose(orient, pose)
        placed = MarkerSet(tuple(names), body.markers.faces, body.markers.bary, normal.detach().clone())
        T = len(idx)
        return MocapFit(betas=betas.detach(), shape=shape.detach(), pose=full, transl=transl.detach(),
                        markers=placed, slide=slide.detach(), residuals=res, frames=idx,
                        timings={"stage1_s": t1 - t0, "stage2_s": t2 - t1, "fps": T / max(t2 - t1, 1e-9)})

    # ------------------------------------------------------------------ stage I
    def _initial_shape(self):
        if is_anny_model(self.model):
            return torch.zeros(len(self.model.extras["anny_phenotype_labels"]), dtype=self.dtype)
        return torch.zeros(self.model.num_betas, dtype=self.dtype)

    def _stage1(self, body: MarkerBody, obs: torch.Tensor, names, known=None):
        cfg = self.config
        T = obs.shape[0]
        nvis = (~torch.isnan(obs).any(-1)).sum(1)
        K = min(cfg.shape_frames, T)
        cand = np.linspace(0, T - 1, K).round().astype(int)
        sel = torch.as_tensor(np.unique(cand))
        sub = obs[sel]
        shape0 = self._initial_shape() if known is None else torch.as_tensor(known, dtype=self.dtype).reshape(-1)
        with torch.no_grad():
            v0, j0 = body.rest(body.betas(shape0[None]))
            m0 = body.marker_positions(v0[None], torch.full((body.num_markers,), cfg.offset, dtype=self.dtype))[0]
        o0, t0 = rigid_init(body, m0, j0, sub, names)
        prm = _ShapeParams(shape0, body.num_markers, o0, t0, body.num_joints, cfg.offset,
                           self.model.num_betas if body.anny and cfg.beta_std > 0 else 0)
        bstd = body.beta_std() * cfg.beta_std if prm.dbeta.numel() else None
        scale = 1.0 / (cfg.noise ** 2)
        n_frames = float(len(sel))

        def placement(p):
            return cfg.offset + cfg.offset_std * p.u, cfg.slide_std * p.w

        def data(p):
            rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
            pred = body.markers_at(rv, rj, p.orient, p.pose, p.transl, *placement(p))
            return scale * marker_loss(pred, sub, "gm", cfg.sigma)

        def data_l2(p):
            rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
            pred = body.markers_at(rv, rj, p.orient, p.pose, p.transl, *placement(p))
            return scale * marker_loss(pred, sub, "squared")

        terms = {
            "data": data,
            "data_l2": data_l2,
            "pose": lambda p: l2_prior(p.pose),
            "shape": lambda p: l2_prior(p.shape) + (l2_prior(p.dbeta, 0.0, bstd) if p.dbeta.numel() else 0.0),
            "offset": lambda p: l2_prior(p.u) + l2_prior(p.w),
        }
        pw = cfg.pose_prior * 10
        it = cfg.stage1_iters
        pp = cfg.pose_prior * n_frames
        free_all = ("orient", "transl", "pose", "shape", "dbeta") + (("u",) if cfg.offset_std > 0 else ()) + \
            (("w",) if cfg.slide_std > 0 else ())
        reg = {"pose": pp, "shape": cfg.shape_prior, "offset": 1.0}
        if known is not None:
            free_all = tuple(k for k in free_all if k not in ("shape", "dbeta"))
        free_shape = tuple(k for k in free_all if k not in ("orient", "transl", "pose"))

        def gn_poses(robust):
            def solve(trainer, stage, weights):
                p = trainer.params
                with torch.no_grad():
                    rv, rj = body.rest(body.betas(p.shape[None], p.dbeta[None] if p.dbeta.numel() else None))
                    nrm, sld = placement(p)
                return gauss_newton_poses(body, rv, rj, nrm, sld, p.orient.data, p.pose.data, p.transl.data, sub,
                                          scale=scale, sigma=cfg.sigma, pose_prior=cfg.pose_prior, smooth=0.0,
                                          iterations=cfg.gn_iters, l2_iterations=0 if robust else cfg.gn_iters)
            return solve

        stages = [Stage("rigid", it, {"data_l2": 1.0}, free=("orient", "transl"))]
        for r in range(cfg.stage1_rounds):                   # block coordinate descent: poses (LM), shape + markers
            robust = r == cfg.stage1_rounds - 1
            key = "data" if robust else "data_l2"
            stages.append(Stage(f"poses-{r}", cfg.gn_iters, {key: 1.0, "pose": pp},
                                free=("orient", "transl", "pose"), solver=gn_poses(robust)))
            if free_shape:
                stages.append(Stage(f"shape-{r}", it, {key: 1.0, **reg}, free=free_shape))
        stages.append(Stage("all-robust", 2 * it, {"data": 1.0, **reg}, free=free_all))
        Trainer(prm, terms, stages, seed=cfg.seed).fit()
        log.info("stage I: %d frames, shape %s", len(sel), prm.shape.detach().numpy().round(3))
        first = {k: getattr(prm, k)[:1].detach().clone() for k in ("orient", "pose", "transl")}   # frame 0
        normal, slide = (t.detach() for t in placement(prm))
        return prm.shape.detach(), prm.dbeta.detach() if prm.dbeta.numel() else None, normal, slide, first

    # ------------------------------------------------------------------ stage II
    def _stage2(self, body: MarkerBody, obs: torch.Tensor, rest_v, rest_j, normal, slide, first, checkpoint):
        cfg = self.config
        T, W = obs.shape[0], max(1, int(cfg.window))
        starts = list(range(0, T, W))
        prm = _PoseParams(W, body.num_joints, self.dtype)
        scale = 1.0 / (cfg.noise ** 2)
        state = {"obs": obs[:W], "prev": None, "n": W}
        with torch.no_grad():                                # warm start: stage I's fit of frame 0
            for k, v in first.items():
                getattr(prm, k)[:] = v

        def data(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "gm", cfg.sigma)

        def vec(p, n):
            return torch.cat([p.orient[:n], p.pose[:n].reshape(n, -1), p.transl[:n] * 10.0], 1)

        def smooth(p):
            return temporal_smoothness(vec(p, state["n"]), 1, state["prev"])

        def data_l2(p):
            n = state["n"]
            pred = body.markers_at(rest_v, rest_j, p.orient[:n], p.pose[:n], p.transl[:n], normal, slide)
            return scale * marker_loss(pred, state["obs"], "squared")

        terms = {"data": data, "data_l2": data_l2, "pose": lambda p: l2_prior(p.pose[:state["n"]]), "smooth": smooth}
        reg = {"pose": cfg.pose_prior, "smooth": cfg.smooth}
        it, l2 = int(cfg.stage2_iters), int(cfg.stage2_l2_iters)
        if cfg.solver == "gn":
            def solve(trainer, stage, weights):
                n = state["n"]
                return gauss_newton_poses(body, rest_v, rest_j, normal, slide, prm.orient.data[:n], prm.pose.data[:n],
                                          prm.transl.data[:n], state["obs"], scale=scale, sigma=cfg.sigma,
                                          pose_prior=cfg.pose_prior, smooth=cfg.smooth, prev=state["prev"],
                                          iterations=cfg.gn_iters, l2_iterations=cfg.gn_l2_iters)
            stages = [Stage("pose-gn", cfg.gn_iters, {"data": 1.0, **reg}, solver=solve)]
        elif cfg.solver == "lbfgs":
            stages = ([Stage("pose-l2", l2, {"data_l2": 1.0, **reg}, history=cfg.history)] if l2 else []) + \
                [Stage("pose-robust", it, {"data": 1.0, **reg}, history=cfg.history)]
        else:
            raise ValueError(f"config.solver: expected 'gn' or 'lbfgs', got {cfg.solver!r}")

        def prepare(i, p):
            s = starts[i]
            n = min(W, T - s)
            state.update(obs=obs[s:s + n], n=n)
            if i > 0:
                with torch.no_grad():
                    last = min(W, T - starts[i - 1]) - 1     # last frame of the previous window
                    state["prev"] = vec(p, last + 1)[last:last + 1].detach().clone()
                    for t in (p.orient, p.pose, p.transl):  # warm start: the last fitted frame
                        t[:] = t[last:last + 1].clone()

        trainer = Trainer(prm, terms, stages, callbacks=self.callbacks, seed=cfg.seed)

        def collect(i, p):
            n = state["n"]
            return {k: getattr(p, k)[:n].detach().clone() for k in ("orient", "pose", "transl")}

        res = trainer.fit_sequence(len(starts), prepare, collect, checkpoint=checkpoint)
        cat = {k: torch.cat([o[k] for o in res.outputs], 0) for k in ("orient", "pose", "transl")}
        return cat["orient"], cat["pose"], cat["transl"]


def fit_mocap(points, labels, model=None, markers: MarkerSet | None = None, frames=None,
              config: MocapConfig = MocapConfig(), checkpoint=None) -> MocapFit:
    """One-shot :class:`MocapFitter` (default: the bundled body and the CMU layout on it).

    Returns
    -------
    MocapFit
    """
    if model is None:
        from shellfit.body import BodyModel
        model = BodyModel.default(dtype=torch.float64)
    if markers is None:
        markers = MarkerSet.default_cmu(config.offset)
    return MocapFitter(model, markers, config).fit(points, labels, frames=frames, checkpoint=checkpoint)

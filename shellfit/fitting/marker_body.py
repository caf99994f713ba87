"""Markers attached to a skinned body, skinned on their own, and a Levenberg–Marquardt pose solver.

Used by :mod:`shellfit.fitting.mocap` (see there for the marker model, MoSh-style).
"""
from __future__ import annotations

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.anny import is_anny_model, phenotype_to_betas
from shellfit.body.markers import MarkerSet, vertex_normals
from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.losses import temporal_smoothness

__all__ = ["MarkerBody", "rigid_init", "gauss_newton_poses", "DEFAULT_FROZEN"]

DEFAULT_FROZEN = ("finger", "metacarpal", "toe", "eye", "thumb", "jaw")
_TORSO = ("C7", "CLAV", "STRN", "T10", "LFWT", "RFWT", "LBWT", "RBWT", "LSHO", "RSHO", "RBAC", "LFHD", "RFHD",
          "LBHD", "RBHD")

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

r"""Latent markers attached to a skinned body, skinned on their own, with an exact analytic Jacobian.

A marker is a point of the *rest* body (a barycentric point of a triangle, pushed out along the
interpolated rest normal and slid tangentially, :meth:`MarkerBody.marker_positions`) that follows the
body: its surface point by linear blend skinning of the triangle's corners, its offset by the
barycentric blend of the corners' bone rotations (MoSh, Loper et al. 2014). Only the markers are skinned, on a kinematic tree reduced to the joints that
carry marker motion, so a frame costs one forward-kinematics pass and ``M`` blended transforms, and
the Jacobian with respect to the pose is available in closed form (:meth:`MarkerBody.skin_jacobian`),
which the engine's frame residuals take instead of autograd.
"""
from __future__ import annotations

import copy

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.anny import is_anny_model, phenotype_to_betas
from shellfit.body.markers import MarkerSet, vertex_normals
from shellfit.body.rotations import axis_angle_to_matrix, left_jacobian, matrix_to_axis_angle

__all__ = ["MarkerBody", "rigid_init", "left_jacobian", "DEFAULT_FROZEN"]

DEFAULT_FROZEN = ("finger", "metacarpal", "toe", "eye", "thumb", "jaw", "upperleg02", "lowerleg02", "upperarm02",
                  "lowerarm02")
"""Joints folded by default: those that carry no marker motion (fingers, toes, eyes, jaw) and the second bone
of each limb segment of Anny's rig (thigh, shin, upper arm, forearm), which the markers do not separate
from the first (chosen on the development file 05_03: held-out marker error 34.4 -> 25.5 mm at 8 folds,
held-out frames 24 -> 6.2 mm, fit residual 3.4 -> 4.8 mm)."""
_TORSO = ("C7", "CLAV", "STRN", "T10", "LFWT", "RFWT", "LBWT", "RBWT", "LSHO", "RSHO", "RBAC", "LFHD", "RFHD",
          "LBHD", "RBHD")

def _rigid_corners(corner: torch.Tensor, bary: torch.Tensor, rows: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Corner weights ``(M, 3, Jr)`` with the markers ``rows`` rigid on ``bones``: corner ``c`` of such a marker
    weighs its barycentric coordinate ``b_c`` on its bone and nothing elsewhere (``corner`` itself without rows)."""
    if not rows.numel():
        return corner
    corner = corner.clone()
    corner[rows] = 0.0
    corner[rows[:, None], torch.arange(3)[None], bones[:, None]] = bary[rows]
    return corner


class MarkerBody:
    """Markers attached to a body model, skinned on their own (set-up once per model and marker set).

    Parameters
    ----------
    model : BodyModel
    markers : MarkerSet
        On ``model.faces``.
    frozen : tuple of str
        Keywords of joint names to fold away (kept at zero rotation): a folded joint's skinning
        weights go to its nearest kept ancestor and its kept descendants hang from that ancestor,
        which is exact while the folded joint does not rotate (the root is always kept).
    dtype : torch dtype
    rigid : tuple of (tuple of str, str)
        Rigid bindings ``(keywords, bone)``: a marker whose most weighted bone (by the model's skinning weights)
        has a name containing one of ``keywords`` is skinned *rigidly with* the kept joint named ``bone``, every
        weight of its triangle's corners moved to that bone (its rest point moves by the bone's rigid transform,
        :meth:`skin`); the first matching binding wins, a ``bone`` the reduced tree lacks binds nothing. E.g.
        ``((("spine05", "spine04"), "root"), (("spine02", "spine01"), "spine01"))`` for Anny's pelvis and thorax
        skin (:attr:`~shellfit.fitting.mocap.config.MocapConfig.rigid`); ``()``: the model's weights.
        :attr:`rigid_bone` holds each marker's bone (-1: none); :meth:`segments` uses the model's weights.
    """

    def __init__(self, model, markers: MarkerSet, frozen=DEFAULT_FROZEN, dtype=torch.float64, rigid=()):
        if int(markers.faces.max()) >= model.faces.shape[0]:
            raise ValueError(f"markers: refer to face {int(markers.faces.max())} but the model has "
                             f"{model.faces.shape[0]} faces")
        _validate_rigid(rigid)
        self.model, self.markers, self.dtype = model, markers, dtype
        J = model.num_joints
        parents = list(model.parents)
        keep = np.array([not any(k in n.lower() for k in frozen) for n in model.joint_names])
        keep[0] = True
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
        self.weights = model.weights.to(dtype)[sub] @ fold   # (S, Jr) the model's (folded) skinning weights
        corner = self.weights[self.tri] * self.bary[:, :, None]                  # (M, 3, Jr) b_c w_cd
        self.skin_weights = corner.sum(1)                                        # (M, Jr) before ``rigid``
        kept_names = [model.joint_names[int(j)].lower() for j in kept]
        top = self.skin_weights.argmax(1).tolist()
        bone = torch.full((len(top),), -1, dtype=torch.long)
        for keys, target in rigid:                           # the first matching binding wins
            if target.lower() not in kept_names:
                continue
            hit = torch.tensor([any(k.lower() in kept_names[d] for k in keys) for d in top], dtype=torch.bool)
            bone[hit & (bone < 0)] = kept_names.index(target.lower())
        self.rigid_bone = bone                                                   # (M,) -1: skinned as the model
        r = torch.nonzero(bone >= 0).flatten()
        corner = _rigid_corners(corner, self.bary, r, bone[r])                  # a rigid marker: b_c on its bone
        self.corner_weights = corner                                             # (M, 3, Jr)
        self.marker_weights = corner.sum(1)                                      # (M, Jr)
        rp = self.tree.parents
        desc = torch.eye(len(kept), dtype=dtype)            # desc[c, d] = 1 if d is in the subtree of c
        for d in range(1, len(kept)):
            a = rp[d]
            while a >= 0:
                desc[a, d] = 1.0
                a = rp[a]
        self.descendants = desc
        self._sparse_layout()
        self.anny = is_anny_model(model)

    def with_rigid(self, columns, bones) -> "MarkerBody":
        """A copy in which markers ``columns`` are skinned rigidly with the kept joints ``bones`` (-1: as this body).

        Parameters
        ----------
        columns : (H,) int sequence
            Markers (columns of this body).
        bones : (H,) int sequence
            Their bones (indices into the reduced tree, :attr:`kept`), or -1 to keep a marker's skinning.

        Returns
        -------
        MarkerBody
            Every other marker, the tree and the folded weights are shared with this body; the bound markers' corners
            weigh their barycentric coordinates on their bone (as :attr:`MocapConfig.rigid` binds them).
        """
        cols, bones = [int(c) for c in columns], [int(b) for b in bones]
        if len(cols) != len(bones):
            raise ValueError(f"bones: expected {len(cols)} bones, one per column, got {len(bones)}")
        bad = [(c, b) for c, b in zip(cols, bones) if not (0 <= c < self.num_markers and -1 <= b < self.num_joints)]
        if bad:
            raise ValueError(f"columns, bones: {bad} are not (marker, bone) pairs of {self.num_markers} markers and "
                             f"{self.num_joints} joints")
        out = copy.copy(self)
        pairs = [(c, b) for c, b in zip(cols, bones) if b >= 0]
        r = torch.tensor([c for c, _ in pairs], dtype=torch.long)
        d = torch.tensor([b for _, b in pairs], dtype=torch.long)
        bone = self.rigid_bone.clone()
        bone[r] = d
        corner = _rigid_corners(self.corner_weights, self.bary, r, d)
        out.corner_weights, out.marker_weights, out.rigid_bone = corner, corner.sum(1), bone
        out._sparse_layout()
        return out

    def _sparse_layout(self) -> None:
        """Index sets of the sparse skinning: marker ``m`` moves with the few bones ``slot_bone[m]``
        that weigh on its triangle's corners (``K`` slots, padding weighs 0), and depends on the joints
        of ``P`` (marker, joint) pairs: the joints whose subtree holds one of its bones."""
        wk = self.corner_weights                                                  # (M, 3, Jr)
        used = (wk != 0).any(1)                                                  # (M, Jr)
        K = max(1, int(used.sum(1).max()))
        bone = torch.argsort((~used).to(torch.int8), dim=1, stable=True)[:, :K]  # (M, K) used bones first
        valid = torch.gather(used, 1, bone).to(self.dtype)                        # (M, K)
        self.slot_bone = bone
        self.slot_corner_weights = torch.gather(wk, 2, bone[:, None].expand(-1, 3, -1)) * valid[:, None]   # (M, 3, K)
        self.slot_weights = self.slot_corner_weights.sum(1)                     # (M, K) marker weight of the bone
        pm, pc = torch.nonzero(used.to(self.dtype) @ self.descendants.T > 0, as_tuple=True)   # (P,) pairs
        inside = self.descendants[pc[:, None], bone[pm]] * valid[pm]             # (P, K) bone in subtree(c)
        self.pair_marker, self.pair_joint = pm, pc
        self.pair_weight = (inside * self.slot_weights[pm]).sum(1)              # (P,) marker weight of subtree(c)
        ip, ik = torch.nonzero(inside, as_tuple=True)                           # (N,) slots inside a pair's subtree
        self._inside = (ip, pm[ip] * K + ik)                                     # pair, flat (marker, slot)
        Jr, x = self.num_joints, torch.arange(3)
        # flat offsets of the pairs' 3 x 3 blocks in one frame's (M, 3, Jr, 3) Jacobian
        self._pair_dest = (pm[:, None, None] * (9 * Jr) + x[None, :, None] * (3 * Jr) + 3 * pc[:, None, None]
                           + x[None, None, :]).reshape(-1)

    def segments(self) -> np.ndarray:
        """Body segment (limb) of every marker ``(M,) int64``: the branch of the reduced kinematic tree
        that holds the marker's most weighted bone, named by the joint just below the branching joint
        it hangs from (a leg, an arm, the head, the torso); the root's own markers form segment 0. The bone is
        the most weighted by the model's skinning weights (:attr:`skin_weights`, before ``rigid``), so the
        segments, and the held-out folds made from them, do not depend on that binding."""
        parents = self.tree.parents
        children = np.bincount(np.asarray(parents[1:], dtype=np.int64), minlength=len(parents))
        seg = []
        for d in self.skin_weights.argmax(1).tolist():
            while d > 0 and children[parents[d]] < 2:        # up to the child of a branching joint
                d = parents[d]
            seg.append(d)
        return np.asarray(seg, dtype=np.int64)

    def joint_weights(self, keywords, factor: float) -> torch.Tensor:
        """``(Jr,)`` multipliers: ``factor`` for the kept joints whose name contains one of ``keywords``, else 1."""
        names = [self.model.joint_names[int(j)].lower() for j in self.kept]
        return torch.tensor([float(factor) if any(k in n for k in keywords) else 1.0 for n in names], dtype=self.dtype)

    def hinge_axes(self, twist=()) -> tuple:
        """Allowed rotation axes of the hinge and twist joints of the reduced tree, from the rest skeleton
        (zero betas; world-aligned local frames at rest, where these axis-angles live).

        Knees (``lowerleg01``) and elbows (``lowerarm01``) flex about the normal of the plane of their two
        bones (the knee's: thigh and foot direction, the leg being straight at rest); the split bones of
        the limbs (``upperleg02``, ``lowerleg02``, ``upperarm02``, ``lowerarm02``) only twist, about their
        bone. Joints whose names or neighbours are absent are skipped.

        Parameters
        ----------
        twist : tuple of str
            Keywords of hinge joints that may also twist about their distal bone (an elbow that pronates the
            forearm: ``("lowerarm01",)``); their second allowed axis is that bone's direction made orthogonal
            to the flexion axis.

        Returns
        -------
        joints : (H,) int64 tensor
            Indices into the reduced tree.
        axes : (H, 3) float tensor
            Unit axes.
        twist_axes : (H, 3) float tensor
            Second allowed unit axes (orthogonal to ``axes``), zero rows where there is none.
        """
        names = list(self.model.joint_names)
        with torch.no_grad():
            J = self.model.rest_shape(torch.zeros(1, self.model.num_betas, dtype=self.dtype), cache=False).joints[0]
        kept = {names[int(j)]: i for i, j in enumerate(self.kept)}

        def at(n):
            return J[names.index(n)] if n in names else None

        rules = []
        for side in ("L", "R"):
            def nm(b):
                return f"{b}.{side}"
            hip, knee, foot, toe = at(nm("upperleg01")), at(nm("lowerleg01")), at(nm("foot")), at(nm("toe1-1"))
            if None not in (hip, knee, foot, toe):
                rules.append((nm("lowerleg01"), torch.linalg.cross(knee - hip, toe - foot, dim=-1), foot - knee))
            sh, el, wr = at(nm("upperarm01")), at(nm("lowerarm01")), at(nm("wrist"))
            if None not in (sh, el, wr):
                rules.append((nm("lowerarm01"), torch.linalg.cross(el - sh, wr - el, dim=-1), wr - el))
            for bone, child in (("upperleg02", "lowerleg01"), ("lowerleg02", "foot"), ("upperarm02", "lowerarm01"),
                                ("lowerarm02", "wrist")):
                a, b = at(nm(bone)), at(nm(child))
                if a is not None and b is not None:
                    rules.append((nm(bone), b - a, None))
        out = []
        for n, v, bone in rules:
            if n not in kept or not float(v.norm()) > 0:
                continue
            a = v / v.norm()
            t = torch.zeros_like(a)
            if bone is not None and any(k in n.lower() for k in twist):
                t = bone - (bone @ a) * a
                t = t / t.norm() if float(t.norm()) > 0 else torch.zeros_like(a)
            out.append((kept[n], a, t))
        if not out:
            z = torch.zeros(0, 3, dtype=self.dtype)
            return torch.zeros(0, dtype=torch.long), z, z.clone()
        return (torch.tensor([j for j, _, _ in out], dtype=torch.long), torch.stack([a for _, a, _ in out]).to(self.dtype),
                torch.stack([t for _, _, t in out]).to(self.dtype))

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

    def rest_markers(self, rest_verts: torch.Tensor, normal_offsets: torch.Tensor,
                     slide: torch.Tensor | None = None) -> torch.Tensor:
        """Latent markers on the rest (shaped, zero-pose) body: their triangle corners and offset.

        Parameters
        ----------
        rest_verts : (S, 3) float tensor
        normal_offsets : (M,) float tensor
        slide : (M, 2) float tensor or None

        Returns
        -------
        (M, 4, 3) float tensor
            Rows 0-2: the rest triangle corners; row 3: the offset of the marker from its surface
            point (normal offset plus slide, :meth:`marker_positions`).
        """
        corners = rest_verts[self.tri]                                            # (M, 3, 3)
        surf = (corners * self.bary.to(rest_verts)[:, :, None]).sum(1)
        off = self.marker_positions(rest_verts[None], normal_offsets, slide)[0] - surf
        return torch.cat([corners, off[:, None]], 1)

    def transforms(self, rest_joints: torch.Tensor, rot: torch.Tensor, transl: torch.Tensor):
        """Skinning transforms of the reduced tree and the world joints.

        Parameters
        ----------
        rest_joints : (Jr, 3) float tensor
        rot : (B, Jr, 3) float tensor
            Axis-angle local rotations, root first.
        transl : (B, 3) float tensor

        Returns
        -------
        A : (B, Jr, 3, 4) float tensor
        world_rot : (B, Jr, 3, 3) float tensor
        world_joints : (B, Jr, 3) float tensor
        """
        B = rot.shape[0]
        R = axis_angle_to_matrix(rot)                                             # (B, Jr, 3, 3)
        j = rest_joints.expand(B, -1, -1)
        wr, wp = lbs.forward_kinematics(R, j, self.tree)
        A = lbs.skinning_transforms(wr, wp, j, transl)[:, :, :3, :]              # (B, Jr, 3, 4)
        return A, wr, wp + transl[:, None]

    def _slot_parts(self, rest_markers: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
        """Per-slot contributions ``q_mk = R_d p_mk + w_md t_d`` ``(B, M, K, 3)`` of the bones
        ``d = slot_bone[m, k]``, with ``p_mk = sum_c b_c w_cd v_c + w_md o_m`` in the rest frame."""
        corners, off = rest_markers[:, :3], rest_markers[:, 3]
        w = self.slot_weights.to(A)                                               # (M, K)
        p = torch.einsum("mck,mcx->mkx", self.slot_corner_weights.to(A), corners) + w[..., None] * off[:, None]
        Ag = A[:, self.slot_bone]                                                 # (B, M, K, 3, 4)
        return (Ag[..., :3] @ p[..., None])[..., 0] + w[..., None] * Ag[..., 3]

    def skin(self, rest_markers: torch.Tensor, rest_joints: torch.Tensor, rot: torch.Tensor,
             transl: torch.Tensor) -> torch.Tensor:
        r"""Posed markers ``(B, M, 3)`` of rest markers ``(M, 4, 3)`` (:meth:`rest_markers`).

        The surface point is skinned exactly (linear blend skinning of the triangle corners,
        barycentric interpolation), the offset rotates with the marker's blended rotation:

        .. math:: m = \sum_k b_k \sum_d w_{kd} A_d v_k + \sum_d w_{md} R_d o_m .
        """
        A = self.transforms(rest_joints, rot, transl)[0]
        return self._slot_parts(rest_markers, A).sum(2)

    def skin_jacobian(self, rest_markers: torch.Tensor, rest_joints: torch.Tensor, rot: torch.Tensor,
                      transl: torch.Tensor, mask: torch.Tensor | None = None):
        r"""Posed markers and their exact Jacobian with respect to the local axis-angles and the translation.

        A rotation ``omega_c`` of the subtree of joint ``c`` about the world joint ``j_c`` moves marker
        ``m`` by ``-[y_{mc}]_\times omega_c`` with ``y_{mc} = sum_{d in subtree(c)} (q_{dm} - w_{md} j_c)``
        (``q_d`` the bone's part of the marker, :meth:`skin`). Only the bones that weigh on the marker
        enter (its slots) and only the joints whose subtree holds one of them (the precomputed
        (marker, joint) pairs, about a quarter of all): the Jacobian is assembled from those blocks. A change ``delta`` of the local
        axis-angle ``theta_c`` is the world rotation ``omega_c = W_{p(c)} J_l(theta_c) delta``
        (``W_p`` the parent's world rotation, ``J_l`` the left Jacobian of SO(3)), so

        .. math:: \frac{\partial m}{\partial \theta_c} = -[y_{mc}]_\times W_{p(c)} J_l(\theta_c),
                  \qquad \frac{\partial m}{\partial t} = \Big(\sum_c w_{mc}\Big) I .

        Parameters
        ----------
        rest_markers : (M, 4, 3) float tensor
        rest_joints : (Jr, 3) float tensor
        rot : (B, Jr, 3) float tensor
        transl : (B, 3) float tensor
        mask : (B, M) float tensor or None
            Multiplies the Jacobian rows of every marker (0: a missing marker).

        Returns
        -------
        markers : (B, M, 3) float tensor
        d_rot : (B, M, 3, Jr, 3) float tensor
        d_transl : (B, M, 3, 3) float tensor
        """
        A, wr, jw = self.transforms(rest_joints, rot, transl)
        B, Jr, M = A.shape[0], A.shape[1], self.num_markers
        q = self._slot_parts(rest_markers, A)                                     # (B, M, K, 3)
        m = q.sum(2)
        pm, pc = self.pair_marker, self.pair_joint                                # (P,) (marker, joint) pairs
        ip, islot = self._inside
        y = (-self.pair_weight.to(A))[None, :, None] * jw[:, pc]                 # (B, P, 3)
        y = y.index_add_(1, ip, q.reshape(B, -1, 3)[:, islot])                    # + sum of the subtree's bones
        par = self.tree.parent_index.to(rot.device)
        Wp = torch.cat([torch.eye(3, dtype=A.dtype).expand(B, 1, 3, 3), wr[:, par[1:]]], 1)   # (B, Jr, 3, 3)
        G = (Wp @ left_jacobian(rot))[:, pc]                                      # (B, P, 3, 3)
        blk = torch.linalg.cross(G, y[..., None].expand_as(G), dim=-2)            # -[y]_x G, column by column
        d_tr = self.marker_weights.to(A).sum(1)[None, :, None, None] * torch.eye(3, dtype=A.dtype)   # (1, M, 3, 3)
        if mask is not None:
            blk = blk * mask.to(A)[:, pm, None, None]
            d_tr = d_tr * mask.to(A)[:, :, None, None]
        d_rot = A.new_zeros(B, M * 9 * Jr).index_copy_(1, self._pair_dest, blk.reshape(B, -1))
        return m, d_rot.view(B, M, 3, Jr, 3), d_tr.expand(B, -1, 3, 3)

    def markers_at(self, rest_verts, rest_joints, orient, pose, transl, normal_offsets, slide=None):
        """Posed markers ``(B, M, 3)``: :meth:`rest_markers` skinned by :meth:`skin`."""
        return self.skin(self.rest_markers(rest_verts, normal_offsets, slide), rest_joints,
                         torch.cat([orient[:, None], pose], 1), transl)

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
    body : MarkerBody
    rest_markers : (M, 3) float tensor
    rest_joints : (Jr, 3) float tensor
    obs : (T, M, 3) float tensor with NaN
    names : sequence of str or None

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


def _validate_rigid(rigid) -> None:
    """``rigid``: a tuple of ``(keywords, bone)`` pairs, ``keywords`` a tuple of strings and ``bone`` a string."""
    ok = isinstance(rigid, (tuple, list)) and all(
        isinstance(g, (tuple, list)) and len(g) == 2 and isinstance(g[1], str) and isinstance(g[0], (tuple, list))
        and all(isinstance(k, str) for k in g[0]) for g in rigid)
    if not ok:
        raise ValueError(f"rigid: expected a tuple of (joint-name keywords, bone name) pairs, got {rigid!r}")

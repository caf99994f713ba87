r"""Pure functions of linear blend skinning (LBS) and dual-quaternion skinning (DQS).

The model (Loper et al., "SMPL: A Skinned Multi-Person Linear Model", SIGGRAPH Asia 2015):

.. math::
    \bar v(\beta) = \bar T + S \beta, \qquad
    j(\beta) = \mathcal J(\bar v(\beta)) \text{ (regressed) or } \bar j + S_J \beta \text{ (blend-shaped)},

    v_p = \bar v(\beta) + P\,\mathrm{vec}(R_{1:} - I), \qquad
    G_c = G_{p(c)} \begin{bmatrix} R_c & j_c - j_{p(c)} \\ 0 & 1 \end{bmatrix},\ G_0 = \begin{bmatrix} R_0 & j_0 \\ 0 & 1\end{bmatrix},

    A_c = G_c \begin{bmatrix} I & -j_c \\ 0 & 1 \end{bmatrix}, \qquad
    v_i' = \sum_c w_{ic} A_c\, v_{p,i} + t.

The rotations ``R_c`` are relative to the parent, expressed in the world axes of the rest pose
(``R_c = I`` for every ``c`` leaves the shaped rest mesh unchanged). The kinematic chain is
evaluated one depth level at a time (one batched product per level, not per joint).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from shellfit.body.rotations import matrix_to_quaternion, quaternion_multiply

__all__ = [
    "KinematicTree",
    "build_kinematic_tree",
    "blend_shapes",
    "forward_kinematics",
    "skinning_transforms",
    "linear_blend_skinning",
    "linear_blend_skinning_sparse",
    "csr_row_blocks",
    "dual_quaternion_skinning",
    "pose_feature",
]


@dataclass(frozen=True)
class KinematicTree:
    """A kinematic tree sorted by depth.

    Attributes
    ----------
    parents : tuple of int, length J
        Parent of each joint, ``-1`` for the root (joint 0).
    levels : tuple of (LongTensor, LongTensor)
        For each depth >= 1: the joints of that depth and the positions of their parents within
        the previous depth level.
    order : (J,) LongTensor
        Joints sorted by depth (root first).
    inverse : (J,) LongTensor
        Position of each joint in ``order``.
    parent_index : (J,) LongTensor
        ``parents`` with the root mapped to itself.
    """

    parents: tuple
    levels: tuple
    order: torch.Tensor
    inverse: torch.Tensor
    parent_index: torch.Tensor

    @property
    def num_joints(self) -> int:
        return len(self.parents)


def build_kinematic_tree(parents) -> KinematicTree:
    """Group the joints of a tree by depth.

    Parameters
    ----------
    parents : sequence of int, length J
        ``parents[0] < 0`` (the root); every other joint's parent must be a valid joint index and
        the parent graph must be acyclic.

    Returns
    -------
    KinematicTree

    Examples
    --------
    >>> tree = build_kinematic_tree([-1, 0, 1, 1])
    >>> tree.num_joints, len(tree.levels)
    (4, 2)
    """
    parents = [int(p) for p in parents]
    J = len(parents)
    if J == 0 or parents[0] >= 0:
        raise ValueError(f"parents: expected joint 0 to be the root (parent -1), got {parents[:1]}")
    if any(p < 0 or p >= J for p in parents[1:]):
        raise ValueError(f"parents: expected one root at index 0 and parents in [0, {J}), got {parents}")
    children = [[] for _ in range(J)]
    for c in range(1, J):
        children[parents[c]].append(c)
    order, levels, prev = [0], [], [0]
    while True:
        pos = {j: i for i, j in enumerate(prev)}
        cur = [c for j in prev for c in children[j]]
        if not cur:
            break
        levels.append((torch.tensor(cur, dtype=torch.long), torch.tensor([pos[parents[c]] for c in cur], dtype=torch.long)))
        order += cur
        prev = cur
    if len(order) != J:
        raise ValueError("parents: the kinematic tree has a cycle or joints not connected to the root")
    order_t = torch.tensor(order, dtype=torch.long)
    return KinematicTree(parents=tuple(parents), levels=tuple(levels), order=order_t, inverse=torch.argsort(order_t),
                         parent_index=torch.tensor([0] + parents[1:], dtype=torch.long))


def blend_shapes(coeffs: torch.Tensor, template: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    r"""Linear blend shapes ``template + sum_k coeffs_k dirs_k``.

    Parameters
    ----------
    coeffs : (B, K) float tensor
    template : (N, 3) float tensor
    dirs : (K, N, 3) float tensor

    Returns
    -------
    (B, N, 3) float tensor

    Examples
    --------
    >>> blend_shapes(torch.ones(1, 2), torch.zeros(3, 3), torch.ones(2, 3, 3))[0, 0].tolist()
    [2.0, 2.0, 2.0]
    """
    K, N = dirs.shape[0], dirs.shape[1]
    if K == 0:
        return template.expand(coeffs.shape[0], N, 3)
    return template + (coeffs @ dirs.reshape(K, N * 3)).reshape(-1, N, 3)


def pose_feature(rotmats: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-corrective feature ``vec(R_c - I)`` for the non-root joints.

    Parameters
    ----------
    rotmats : (B, J, 3, 3) float tensor

    Returns
    -------
    (B, 9 (J - 1)) float tensor
    """
    eye = torch.eye(3, dtype=rotmats.dtype, device=rotmats.device)
    return (rotmats[:, 1:] - eye).reshape(rotmats.shape[0], -1)


def forward_kinematics(rotmats: torch.Tensor, joints: torch.Tensor, tree: KinematicTree):
    """World rotations and positions of the joints, one batched product per depth level.

    Parameters
    ----------
    rotmats : (B, J, 3, 3) float tensor
        Local rotations (joint 0: the global orientation).
    joints : (B, J, 3) float tensor
        Rest joint positions.
    tree : KinematicTree

    Returns
    -------
    world_rot : (B, J, 3, 3) float tensor
    world_pos : (B, J, 3) float tensor
        Posed joint positions (before the global translation).

    Examples
    --------
    >>> tree = build_kinematic_tree([-1, 0])
    >>> R = torch.eye(3).expand(1, 2, 3, 3)
    >>> world_R, world_t = forward_kinematics(R, torch.tensor([[[0.0, 0, 0], [0, 1, 0]]]), tree)
    >>> world_t[0, 1].tolist()
    [0.0, 1.0, 0.0]
    """
    B, J = rotmats.shape[:2]
    dev = joints.device
    rel = joints - joints[:, tree.parent_index.to(dev)]
    rel = torch.cat([joints[:, :1], rel[:, 1:]], 1)          # (B, J, 3), root: its position
    L = torch.cat([rotmats, rel[..., None]], -1)             # (B, J, 3, 4) local [R | j_c - j_p]
    bottom = torch.zeros(1, 1, 1, 4, dtype=L.dtype, device=dev)
    bottom[..., 3] = 1.0
    L = torch.cat([L, bottom.expand(B, J, 1, 4)], -2)        # (B, J, 4, 4)
    L = L[:, tree.order.to(dev)]                             # depth order
    G = [L[:, :1]]                                           # per level (B, n, 4, 4)
    first = 1
    for idx, par in tree.levels:
        n = idx.shape[0]
        G.append(G[-1][:, par.to(dev)] @ L[:, first:first + n])
        first += n
    G = torch.cat(G, 1)[:, tree.inverse.to(dev), :3]         # (B, J, 3, 4) joint order
    return G[..., :3], G[..., 3]


def skinning_transforms(world_rot: torch.Tensor, world_pos: torch.Tensor, joints: torch.Tensor,
                        transl: torch.Tensor | None = None) -> torch.Tensor:
    """Rest-to-posed rigid transforms ``A_c = G_c [I | -j_c]`` (plus the global translation).

    Parameters
    ----------
    world_rot : (B, J, 3, 3) float tensor
    world_pos : (B, J, 3) float tensor
    joints : (B, J, 3) float tensor
        Rest joint positions.
    transl : (B, 3) float tensor or None

    Returns
    -------
    (B, J, 4, 4) float tensor

    Examples
    --------
    >>> tree = build_kinematic_tree([-1])
    >>> j = torch.zeros(1, 1, 3)
    >>> A = skinning_transforms(*forward_kinematics(torch.eye(3).expand(1, 1, 3, 3), j, tree), j)
    >>> bool(torch.equal(A[0, 0], torch.eye(4)))
    True
    """
    t = world_pos - (world_rot @ joints[..., None])[..., 0]  # (B, J, 3)
    if transl is not None:
        t = t + transl[:, None]
    top = torch.cat([world_rot, t[..., None]], -1)          # (B, J, 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def _apply_blend(blend: torch.Tensor, verts: torch.Tensor) -> torch.Tensor:
    """``blend[..., :3] @ v + blend[..., 3]`` for ``blend (B, V, 3, 4)``, elementwise (no tiny matmuls)."""
    return blend[..., 3] + blend[..., 0] * verts[..., 0:1] + blend[..., 1] * verts[..., 1:2] \
        + blend[..., 2] * verts[..., 2:3]


def linear_blend_skinning(verts: torch.Tensor, weights, transforms: torch.Tensor) -> torch.Tensor:
    r"""LBS ``v' = (\sum_c w_c A_c) v``: one (sparse or dense) matrix product for the blend.

    Parameters
    ----------
    verts : (B, V, 3) float tensor
    weights : (V, J) float tensor (strided or sparse CSR), or a list of ``(start, stop, csr)``
        row blocks covering ``0..V`` (see :func:`csr_row_blocks`); blocks keep the ``(rows, B, 12)``
        blended transforms small enough to stay in cache for large batches.
    transforms : (B, J, 4, 4) float tensor

    Returns
    -------
    (B, V, 3) float tensor

    Examples
    --------
    >>> A = torch.eye(4).repeat(1, 2, 1, 1)
    >>> A[0, 1, :3, 3] = torch.tensor([0.0, 0.0, 2.0])           # joint 1 lifts by 2
    >>> v = linear_blend_skinning(torch.zeros(1, 1, 3), torch.tensor([[0.5, 0.5]]), A)
    >>> v[0, 0].tolist()
    [0.0, 0.0, 1.0]
    """
    B, J = transforms.shape[:2]
    A = transforms[:, :, :3, :].reshape(B, J, 12)
    if isinstance(weights, (list, tuple)):
        A2 = A.transpose(0, 1).reshape(J, B * 12)
        vt = verts.transpose(0, 1)                           # (V, B, 3)
        outs = []
        for start, stop, block in weights:
            blend = (block @ A2).reshape(stop - start, B, 3, 4)
            outs.append(_apply_blend(blend, vt[start:stop]))
        return torch.cat(outs, 0).transpose(0, 1)
    if weights.layout == torch.sparse_csr:
        blend = (weights @ A.transpose(0, 1).reshape(J, B * 12)).reshape(-1, B, 3, 4).transpose(0, 1)
    else:
        blend = (weights @ A).reshape(B, -1, 3, 4)
    return _apply_blend(blend, verts)


def csr_row_blocks(weights: torch.Tensor, rows: int) -> list:
    """Split dense ``(V, J)`` weights into sparse CSR row blocks of ``rows`` rows.

    Returns
    -------
    list of (start, stop, (stop - start, J) sparse CSR tensor)
    """
    import warnings
    V = weights.shape[0]
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # "sparse CSR support is in beta"
        for s in range(0, V, rows):
            e = min(s + rows, V)
            out.append((s, e, weights[s:e].to_sparse_csr()))
    return out


def linear_blend_skinning_sparse(verts: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor,
                                 transforms: torch.Tensor) -> torch.Tensor:
    """LBS with at most ``k`` influences per vertex (gathered, no dense ``(V, J)`` matrix).

    Parameters
    ----------
    verts, transforms : as :func:`linear_blend_skinning`
    indices : (V, k) long tensor
        The joints that influence each vertex.
    weights : (V, k) float tensor
        Their weights (rows sum to 1).

    Returns
    -------
    (B, V, 3) float tensor

    Examples
    --------
    >>> A = torch.eye(4).repeat(1, 2, 1, 1)  # two joints
    >>> A[0, 1, :3, 3] = torch.tensor([0.0, 0.0, 2.0])
    >>> linear_blend_skinning_sparse(torch.zeros(1, 1, 3), torch.tensor([[1]]), torch.tensor([[1.0]]), A)[0, 0].tolist()
    [0.0, 0.0, 2.0]
    """
    A = transforms[:, :, :3, :][:, indices]                  # (B, V, k, 3, 4)
    blend = (weights[None, :, :, None, None] * A).sum(2)     # (B, V, 3, 4)
    return _apply_blend(blend, verts)


def dual_quaternion_skinning(verts: torch.Tensor, indices: torch.Tensor, weights: torch.Tensor,
                             transforms: torch.Tensor) -> torch.Tensor:
    r"""Dual-quaternion skinning (Kavan et al., "Skinning with Dual Quaternions", I3D 2007).

    Each transform becomes a unit dual quaternion ``q + eps q_t``, ``q_t = (t/2, 1) q`` (Hamilton
    product, quaternions ``(x, y, z, w)``); a vertex blends its influences after flipping each to
    the hemisphere of its first influence (sign of the 8D dot product), normalises by ``|q|``
    and applies the resulting rigid motion. This follows ``anny.skinning.dual_quaternion_skinning``.

    Arguments and result as :func:`linear_blend_skinning_sparse` (``verts (B, V, 3)``, ``indices``
    and ``weights (V, k)``, ``transforms (B, J, 4, 4)``; returns ``(B, V, 3)``).

    Examples
    --------
    >>> A = torch.eye(4).repeat(1, 2, 1, 1)
    >>> A[0, 1, :3, 3] = torch.tensor([0.0, 0.0, 2.0])
    >>> v = dual_quaternion_skinning(torch.zeros(1, 1, 3), torch.tensor([[0, 1]]), torch.tensor([[0.5, 0.5]]), A)
    >>> [round(x, 6) for x in v[0, 0].tolist()]
    [0.0, 0.0, 1.0]
    """
    q = matrix_to_quaternion(transforms[..., :3, :3])        # (B, J, 4)
    t = transforms[..., :3, 3]
    tq = torch.cat([0.5 * t, torch.ones_like(t[..., :1])], -1)
    qt = quaternion_multiply(tq, q)                          # (B, J, 4)
    qv, qtv = q[:, indices], qt[:, indices]                  # (B, V, k, 4)
    dot = (qv * qv[:, :, :1]).sum(-1, keepdim=True) + (qtv * qtv[:, :, :1]).sum(-1, keepdim=True)
    sign = (dot >= 0).to(q.dtype) * 2.0 - 1.0
    w = weights[None, :, :, None] * sign
    qb = (w * qv).sum(2)                                     # (B, V, 4)
    qtb = (w * qtv).sum(2)
    n = qb.norm(dim=-1, keepdim=True)
    qb, qtb = qb / n, qtb / n
    conj = torch.cat([-qb[..., :3], qb[..., 3:]], -1)
    tr = 2.0 * quaternion_multiply(qtb, conj)[..., :3]
    # rotate: v' = v + 2 w (u x v) + 2 u x (u x v)
    u, s = qb[..., :3], qb[..., 3:]
    uv = torch.linalg.cross(u, verts, dim=-1)
    return verts + 2.0 * s * uv + 2.0 * torch.linalg.cross(u, uv, dim=-1) + tr

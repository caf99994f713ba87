"""The differentiable SMPL-like body layer.

``BodyModel`` holds the constants of a skinned body model as buffers and takes every variable in
``forward`` (shape coefficients, pose, translation). The maths lives in :mod:`shellfit.body.lbs`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.rotations import to_rotation_matrix

__all__ = ["BodyModel", "BodyOutput", "RestShape", "DEFAULT_MODEL_PATH"]

log = logging.getLogger(__name__)

DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "assets" / "anny_lowres.npz"


@dataclass(frozen=True)
class RestShape:
    """A shaped, unposed body: the result of :meth:`BodyModel.rest_shape`.

    Attributes
    ----------
    vertices : (B, V, 3) float tensor
    joints : (B, J, 3) float tensor
    betas : (B, K) float tensor
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    betas: torch.Tensor


@dataclass(frozen=True)
class BodyOutput:
    """Output of :meth:`BodyModel.forward`.

    Attributes
    ----------
    vertices : (B, V, 3) float tensor
        Posed vertices (translation included).
    joints : (B, J, 3) float tensor
        Posed joint positions (translation included).
    transforms : (B, J, 4, 4) float tensor
        Per-joint rigid transforms mapping the (pose-corrected) rest mesh to the posed mesh.
    rest_vertices : (B, V, 3) float tensor
        Shaped rest vertices (before pose correctives).
    rest_joints : (B, J, 3) float tensor
    rotmats : (B, J, 3, 3) float tensor
        Local joint rotations used (joint 0: global orientation).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor
    rest_vertices: torch.Tensor
    rest_joints: torch.Tensor
    rotmats: torch.Tensor


def _as_tensor(x, dtype):
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype).contiguous()
    return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype).contiguous()


class BodyModel(torch.nn.Module):
    r"""SMPL-like linear blend skinning layer (Loper et al. 2015).

    Parameters
    ----------
    v_template : (V, 3) array
        Template vertices.
    faces : (F, 3) int array
    parents : (J,) int array
        Kinematic tree, ``parents[0] = -1``.
    shapedirs : (K, V, 3) array or None
        Shape blend shapes (note the leading ``K``; SMPL files store ``(V, 3, K)`` and are
        converted by the loader).
    weights : (V, J) array, or (V, k) with ``skin_indices``
        Skinning weights, dense or sparse (``k`` influences per vertex).
    skin_indices : (V, k) int array or None
        Bone indices of sparse weights.
    J_regressor : (J, V) array (dense or scipy sparse) or None
        Joints regressed from the shaped rest vertices.
    joint_template, joint_shapedirs : (J, 3) and (K, J, 3) arrays or None
        Blend-shaped joints ``joint_template + sum_k beta_k joint_shapedirs_k`` (used when
        ``J_regressor`` is None).
    posedirs : (P, V, 3) array or None
        Pose-corrective blend shapes driven by ``vec(R_c - I)``, ``P = 9 (J - 1)``.
    joint_names, beta_names : list of str or None
    skinning : {"lbs", "dqs"}
        Linear blend skinning or dual-quaternion skinning (needs sparse weights or builds them).
    dtype : torch dtype
        Storage dtype of the buffers. ``forward`` computes in the dtype and on the device of its
        inputs (buffers are cast on demand and the cast is cached).
    meta : dict or None
        Free-form metadata (name, units, licence, pose convention).
    extras : dict of arrays or None
        Model-specific data kept alongside (e.g. the ``anny_*`` arrays used by
        :mod:`shellfit.body.anny`).

    Notes
    -----
    Pose convention: the local rotation of joint ``c`` is relative to its parent and expressed
    in the world axes of the rest pose, so the zero pose gives the shaped rest mesh; joint 0's
    rotation is the global orientation, about the root joint; ``transl`` is added last.
    """

    def __init__(self, v_template, faces, parents, weights, shapedirs=None, skin_indices=None,
                 J_regressor=None, joint_template=None, joint_shapedirs=None, posedirs=None,
                 joint_names=None, beta_names=None, skinning: str = "lbs",
                 dtype: torch.dtype = torch.float32, meta: dict | None = None, extras: dict | None = None):
        super().__init__()
        from shellfit.body.io import validate_model_arrays
        arrays = validate_model_arrays(dict(
            v_template=v_template, faces=faces, parents=parents, weights=weights, shapedirs=shapedirs,
            skin_indices=skin_indices, J_regressor=J_regressor, joint_template=joint_template,
            joint_shapedirs=joint_shapedirs, posedirs=posedirs))
        if skinning not in ("lbs", "dqs"):
            raise ValueError(f"skinning: expected 'lbs' or 'dqs', got {skinning!r}")
        self.skinning = skinning
        self.meta = dict(meta or {})
        self.extras = dict(extras or {})
        V = arrays["v_template"].shape[0]
        J = len(arrays["parents"])
        self.tree = lbs.build_kinematic_tree(arrays["parents"])
        self.joint_names = list(joint_names) if joint_names is not None else [f"joint{i}" for i in range(J)]
        K = 0 if arrays["shapedirs"] is None else arrays["shapedirs"].shape[0]
        self.beta_names = list(beta_names) if beta_names is not None else [f"beta{i}" for i in range(K)]
        self.register_buffer("v_template", _as_tensor(arrays["v_template"], dtype))
        self.register_buffer("faces", torch.as_tensor(np.asarray(arrays["faces"]), dtype=torch.long))
        sd = arrays["shapedirs"] if arrays["shapedirs"] is not None else np.zeros((0, V, 3))
        self.register_buffer("shapedirs", _as_tensor(sd, dtype))
        # skinning weights: keep the sparse form when given (and dense for LBS when affordable)
        w = arrays["weights"]
        if arrays["skin_indices"] is not None:
            idx = torch.as_tensor(np.asarray(arrays["skin_indices"]), dtype=torch.long)
            wv = _as_tensor(w, dtype)
            dense = torch.zeros(V, J, dtype=dtype).scatter_add_(1, idx, wv)
        else:
            dense = _as_tensor(w, dtype)
            k = int((dense != 0).sum(1).max().item()) if V else 1
            k = max(k, 1)
            wv, idx = torch.topk(dense, k, dim=1)
        self.register_buffer("weights", dense)
        self.register_buffer("skin_indices", idx)
        self.register_buffer("skin_weights", wv)
        # joints
        if arrays["J_regressor"] is not None:
            self.joint_mode = "regressor"
            self.register_buffer("J_regressor", _as_tensor(arrays["J_regressor"], dtype))
            self.joint_template = None
            self.joint_shapedirs = None
        else:
            self.joint_mode = "blendshape"
            self.J_regressor = None
            self.register_buffer("joint_template", _as_tensor(arrays["joint_template"], dtype))
            jsd = arrays["joint_shapedirs"] if arrays["joint_shapedirs"] is not None else np.zeros((K, J, 3))
            self.register_buffer("joint_shapedirs", _as_tensor(jsd, dtype))
        if arrays["posedirs"] is not None:
            self.register_buffer("posedirs", _as_tensor(arrays["posedirs"], dtype))
        else:
            self.posedirs = None
        self._cast_cache: dict = {}
        self._rest_cache = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_file(cls, path, dtype: torch.dtype = torch.float32, skinning: str = "lbs") -> "BodyModel":
        """Load a model file (our ``.npz``, or an SMPL/SMPL-H ``.npz``/``.pkl``); see :mod:`shellfit.body.io`."""
        from shellfit.body.io import load_body_model
        return load_body_model(path, dtype=dtype, skinning=skinning)

    @classmethod
    def default(cls, dtype: torch.dtype = torch.float32, skinning: str = "lbs") -> "BodyModel":
        """The bundled open body model: Anny (NAVER LABS, Apache-2.0; MakeHuman CC0 data) at low
        resolution (topology ``notoes_collapse10pc``, 1229 vertices), exported by
        ``data_tools/export_anny.py``. Works offline without the ``anny`` package."""
        if not DEFAULT_MODEL_PATH.is_file():
            raise FileNotFoundError(f"bundled body model not found at {DEFAULT_MODEL_PATH}")
        return cls.from_file(DEFAULT_MODEL_PATH, dtype=dtype, skinning=skinning)

    # ------------------------------------------------------------------ sizes
    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_joints(self) -> int:
        return self.tree.num_joints

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[0])

    @property
    def parents(self) -> tuple:
        return self.tree.parents

    def extra_repr(self) -> str:
        return (f"vertices={self.num_vertices}, joints={self.num_joints}, betas={self.num_betas}, "
                f"joint_mode={self.joint_mode}, posedirs={self.posedirs is not None}, skinning={self.skinning}")

    # ------------------------------------------------------------------ helpers
    def _buf(self, name: str, ref: torch.Tensor) -> torch.Tensor:
        t = getattr(self, name)
        if t is None or (t.dtype == ref.dtype and t.device == ref.device) or not t.is_floating_point():
            return t if t is None or t.device == ref.device else t.to(ref.device)
        key = (name, ref.dtype, ref.device, t.data_ptr(), t._version)
        hit = self._cast_cache.get(key)
        if hit is None:
            self._cast_cache = {k: v for k, v in self._cast_cache.items() if k[0] != name or k[1:3] != key[1:3]}
            hit = t.to(device=ref.device, dtype=ref.dtype)
            self._cast_cache[key] = hit
        return hit

    def _weights_blocks(self, ref: torch.Tensor, batch: int) -> list:
        """Skinning weights as sparse CSR row blocks in ``ref``'s dtype/device (cached); the block
        size keeps the ``(rows, batch, 12)`` blended transforms under about 1 MB."""
        rows = max(256, int(1_000_000 // (batch * 12 * ref.element_size())))
        rows = min(rows, self.num_vertices)
        w = self.weights
        key = ("weights_csr", ref.dtype, ref.device, rows, w.data_ptr(), w._version)
        hit = self._cast_cache.get(key)
        if hit is None:
            hit = lbs.csr_row_blocks(w.detach().to(device=ref.device, dtype=ref.dtype), rows)
            stale = [k for k in self._cast_cache if k[0] == "weights_csr"]
            for k in stale[:-3]:                           # keep a few block sizes
                del self._cast_cache[k]
            self._cast_cache[key] = hit
        return hit

    def _ref(self, *tensors) -> torch.Tensor:
        for t in tensors:
            if isinstance(t, torch.Tensor) and t.is_floating_point():
                return t
        return self.v_template

    # ------------------------------------------------------------------ shape
    def rest_shape(self, betas: torch.Tensor | None = None, cache: bool = True) -> RestShape:
        r"""Shaped rest vertices and joints, ``v = T + S beta`` and ``j = J(v)`` or ``j_T + S_J beta``.

        The last result is cached (keyed on the tensor's identity and version) when ``betas``
        does not require grad, so fitting many frames of one subject pays for it once.

        Parameters
        ----------
        betas : (B, K) or (K,) float tensor or None
            Shape coefficients (zeros when None; fewer than ``K`` columns are zero-padded).
        cache : bool

        Returns
        -------
        RestShape
        """
        ref = self._ref(betas)
        if betas is None:
            betas = torch.zeros(1, self.num_betas, dtype=ref.dtype, device=ref.device)
        betas = self._validate_betas(betas)
        key = None
        if cache and not betas.requires_grad:
            key = (id(betas), betas._version, tuple(betas.shape), betas.dtype, betas.device)
            if self._rest_cache is not None and self._rest_cache[0] == key \
                    and torch.equal(self._rest_cache[1].betas, betas):
                return self._rest_cache[1]
        verts = lbs.blend_shapes(betas, self._buf("v_template", betas), self._buf("shapedirs", betas))
        if self.joint_mode == "regressor":
            joints = torch.einsum("jv,bvd->bjd", self._buf("J_regressor", betas), verts)
        else:
            joints = lbs.blend_shapes(betas, self._buf("joint_template", betas), self._buf("joint_shapedirs", betas))
        out = RestShape(vertices=verts, joints=joints, betas=betas)
        if key is not None:
            self._rest_cache = (key, out)
        return out

    def _validate_betas(self, betas: torch.Tensor) -> torch.Tensor:
        if not isinstance(betas, torch.Tensor):
            raise ValueError(f"betas: expected a float tensor, got {type(betas).__name__}")
        if betas.dim() == 1:
            betas = betas[None]
        if betas.dim() != 2 or betas.shape[1] > self.num_betas:
            raise ValueError(f"betas: expected shape (B, <= {self.num_betas}), got {tuple(betas.shape)}")
        if betas.shape[1] < self.num_betas:
            betas = torch.nn.functional.pad(betas, (0, self.num_betas - betas.shape[1]))
        return betas

    # ------------------------------------------------------------------ pose
    def _parse_pose(self, pose, global_orient, pose_repr: str, ref: torch.Tensor) -> torch.Tensor:
        J = self.num_joints
        if pose is not None and not isinstance(pose, torch.Tensor):
            raise ValueError(f"pose: expected a float tensor, got {type(pose).__name__}")
        if pose is not None and pose.dim() == 2 and pose_repr in ("auto", "axis_angle") \
                and pose.shape[1] in (3 * (J - 1), 3 * J) and not (pose.shape[1] == 3 and J in (1, 2)):
            pose = pose.reshape(pose.shape[0], -1, 3)
        if pose is not None and pose.dim() == 2 and pose_repr == "rot6d" and pose.shape[1] in (6 * (J - 1), 6 * J):
            pose = pose.reshape(pose.shape[0], -1, 6)
        if pose is None:
            R = None
        else:
            R = to_rotation_matrix(pose, pose_repr, "pose")
            if R.dim() != 4 or R.shape[1] not in (J - 1, J):
                raise ValueError(f"pose: expected (B, {J - 1} or {J}, 3|6|3x3) rotations, got {tuple(pose.shape)}")
        if R is not None and R.shape[1] == J:
            if global_orient is not None:
                raise ValueError(f"global_orient: must be None when pose has all {J} joints (root included)")
            return R
        if global_orient is not None:
            if not isinstance(global_orient, torch.Tensor):
                raise ValueError("global_orient: expected a float tensor")
            G = to_rotation_matrix(global_orient, pose_repr, "global_orient")
            if G.dim() == 2:
                G = G[None]
            if G.dim() != 3:
                raise ValueError(f"global_orient: expected (B, 3|6|3x3), got {tuple(global_orient.shape)}")
            G = G[:, None]
        else:
            B = R.shape[0] if R is not None else 1
            G = torch.eye(3, dtype=ref.dtype, device=ref.device).expand(B, 1, 3, 3)
        if R is None:
            R = torch.eye(3, dtype=ref.dtype, device=ref.device).expand(G.shape[0], J - 1, 3, 3)
        B = max(R.shape[0], G.shape[0])
        return torch.cat([G.expand(B, 1, 3, 3), R.expand(B, J - 1, 3, 3)], 1)

    def forward(self, betas: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                transl: torch.Tensor | None = None, global_orient: torch.Tensor | None = None, *,
                rest: RestShape | None = None, pose_repr: str = "auto") -> BodyOutput:
        r"""Posed vertices and joints.

        Parameters
        ----------
        betas : (B, K) or (K,) float tensor or None
            Shape coefficients; ignored when ``rest`` is given.
        pose : float tensor or None
            Local joint rotations as axis-angle ``(B, n, 3)`` (or flat ``(B, 3n)``), 6D
            ``(B, n, 6)`` or matrices ``(B, n, 3, 3)``, with ``n = J - 1`` (body joints; the root's
            rotation is ``global_orient``) or ``n = J`` (root first). None: zero pose.
        transl : (B, 3) or (3,) float tensor or None
            Global translation, added last.
        global_orient : (B, 3), (B, 6) or (B, 3, 3) float tensor or None
            Root rotation about the root joint.
        rest : RestShape or None
            Precomputed :meth:`rest_shape` (one subject, many frames).
        pose_repr : {"auto", "axis_angle", "rot6d", "matrix"}

        Returns
        -------
        BodyOutput

        Notes
        -----
        Batch sizes broadcast: a batch-1 shape with a batch-T pose gives T bodies.
        """
        ref = self._ref(betas, pose, global_orient, transl)
        if rest is None:
            if betas is None:
                betas = torch.zeros(1, self.num_betas, dtype=ref.dtype, device=ref.device)
            rest = self.rest_shape(betas)
        R = self._parse_pose(pose, global_orient, pose_repr, rest.vertices)
        B = max(R.shape[0], rest.vertices.shape[0])
        if rest.vertices.shape[0] not in (1, B) or R.shape[0] not in (1, B):
            raise ValueError(f"betas/pose: batch sizes {rest.vertices.shape[0]} and {R.shape[0]} do not broadcast")
        R = R.expand(B, -1, -1, -1).to(rest.vertices.dtype)
        v_rest = rest.vertices.expand(B, -1, -1)
        j_rest = rest.joints.expand(B, -1, -1)
        if transl is not None:
            if not isinstance(transl, torch.Tensor) or transl.shape[-1] != 3 or transl.dim() > 2:
                raise ValueError(f"transl: expected shape (B, 3) or (3,), got {tuple(getattr(transl, 'shape', ()))}")
            transl = transl.reshape(-1, 3).expand(B, 3)
        v_posed = v_rest
        if self.posedirs is not None:
            pd = self._buf("posedirs", v_rest)
            v_posed = v_rest + (lbs.pose_feature(R) @ pd.reshape(pd.shape[0], -1)).reshape(B, -1, 3)
        world_R, world_t = lbs.forward_kinematics(R, j_rest, self.tree)
        A = lbs.skinning_transforms(world_R, world_t, j_rest, transl)
        if self.skinning == "dqs":
            verts = lbs.dual_quaternion_skinning(v_posed, self.skin_indices.to(v_rest.device),
                                                 self._buf("skin_weights", v_rest), A)
        else:
            verts = lbs.linear_blend_skinning(v_posed, self._weights_blocks(v_rest, B), A)
        joints = world_t if transl is None else world_t + transl[:, None]
        return BodyOutput(vertices=verts, joints=joints, transforms=A, rest_vertices=v_rest,
                          rest_joints=j_rest, rotmats=R)

"""The differentiable SMPL-like body layer.

``BodyModel`` holds the constants of a skinned body model as buffers and takes every variable in
``forward`` (shape coefficients, pose, translation). The maths lives in :mod:`shellfit.body.lbs`.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shellfit.body import lbs
from shellfit.body.io import FORMAT, read_model_arrays, save_body_model, validate_model_arrays
from shellfit.body.pose import as_tensor, canonical_pose_repr, interpret_rotations

__all__ = ["BodyModel", "BodyOutput", "RestShape", "DEFAULT_MODEL_PATH", "load_body_model"]

log = logging.getLogger(__name__)

_HAND_JOINTS = 15                                             # per hand, SMPL-H / MANO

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
    """Output of :meth:`BodyModel.forward`; the attribute names follow smplx's ``SMPLOutput``.

    Attributes
    ----------
    vertices : (B, V, 3) float tensor, or None with ``return_verts=False``
        Posed vertices (translation included).
    joints : (B, J, 3) float tensor
        Posed joint positions (translation included); the model's own ``J`` joints (smplx's
        SMPL appends extra joints picked from vertices; compare ``joints[:, :J]``).
    transforms : (B, J, 4, 4) float tensor
        Per-joint rigid transforms mapping the (pose-corrected) rest mesh to the posed mesh.
    rest_vertices : (B, V, 3) float tensor
        Shaped rest vertices (before pose correctives); smplx's ``v_shaped``.
    rest_joints : (B, J, 3) float tensor
    rotmats : (B, J, 3, 3) float tensor
        Local joint rotations used (joint 0: global orientation).
    full_pose : (B, 3J) or (B, J, 3, 3) float tensor or None
        Root first: flat axis-angle when every rotation argument was axis-angle, else ``rotmats``.
    betas : (B, K) float tensor or None
    transl : (B, 3) float tensor or None
    """

    vertices: torch.Tensor | None  # (B, V, 3) posed
    joints: torch.Tensor  # (B, J, 3) posed
    transforms: torch.Tensor  # (B, J, 4, 4) rest -> posed
    rest_vertices: torch.Tensor  # (B, V, 3) shaped, unposed
    rest_joints: torch.Tensor  # (B, J, 3) shaped, unposed
    rotmats: torch.Tensor  # (B, J, 3, 3) local
    full_pose: torch.Tensor | None = None  # (B, 3J) axis-angle or (B, J, 3, 3)
    betas: torch.Tensor | None = None  # (B, K)
    transl: torch.Tensor | None = None  # (B, 3)

    @property
    def v_shaped(self) -> torch.Tensor:
        """smplx's name of :attr:`rest_vertices`."""
        return self.rest_vertices

    @property
    def global_orient(self) -> torch.Tensor:
        """Root rotation, ``(B, 3)`` axis-angle or ``(B, 1, 3, 3)``, sliced from :attr:`full_pose`."""
        return self.full_pose[:, :3] if self.full_pose.dim() == 2 else self.full_pose[:, :1]

    @property
    def body_pose(self) -> torch.Tensor:
        """Non-root rotations, ``(B, 3(J-1))`` axis-angle or ``(B, J-1, 3, 3)``, from :attr:`full_pose`."""
        return self.full_pose[:, 3:] if self.full_pose.dim() == 2 else self.full_pose[:, 1:]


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

    Examples
    --------
    A one-bone model: the bone's rotation about its joint carries the vertex it fully weighs.

    >>> import math
    >>> m = BodyModel(v_template=[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]], faces=[[0, 1, 2]], parents=[-1, 0],
    ...               weights=[[1.0, 0], [0.5, 0.5], [0, 1.0]], joint_template=[[0.0, 0, 0], [1, 0, 0]],
    ...               dtype=torch.float64)
    >>> out = m(body_pose=torch.tensor([[0.0, 0.0, math.pi / 2]], dtype=torch.float64))
    >>> [round(x, 6) + 0.0 for x in out.vertices[0, 2].tolist()]
    [1.0, 1.0, 0.0]
    """

    def __init__(self, v_template, faces, parents, weights, shapedirs=None, skin_indices=None,
                 J_regressor=None, joint_template=None, joint_shapedirs=None, posedirs=None,
                 joint_names=None, beta_names=None, skinning: str = "lbs",
                 dtype: torch.dtype = torch.float32, meta: dict | None = None, extras: dict | None = None):
        super().__init__()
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
        """Load a model file: our ``.npz``, or an SMPL/SMPL-H ``.npz``/``.pkl`` (read by
        :func:`shellfit.body.io.read_model_arrays`, chumpy not needed).

        Parameters
        ----------
        path : str or Path
        dtype : torch dtype
            Storage dtype of the buffers.
        skinning : {"lbs", "dqs"}

        Examples
        --------
        >>> m = BodyModel.from_file(DEFAULT_MODEL_PATH)
        >>> m.num_vertices
        1229
        """
        kw, meta, extras = read_model_arrays(path)
        return cls(**kw, dtype=dtype, skinning=skinning, meta=meta, extras=extras)

    def to_arrays(self) -> dict:
        """The arrays of this model in the file layout of :mod:`shellfit.body.io` (numpy, SMPL axis
        order ``(V, 3, K)``), ready for :func:`shellfit.body.io.save_body_model`."""
        def npy(t):
            return t.detach().cpu().numpy()
        out = {"format": np.asarray(FORMAT), "v_template": npy(self.v_template), "faces": npy(self.faces),
               "parents": np.asarray(self.parents, dtype=np.int64),
               "skin_indices": npy(self.skin_indices), "weights": npy(self.skin_weights),
               "shapedirs": np.moveaxis(npy(self.shapedirs), 0, 2),
               "joint_names": np.asarray(self.joint_names), "beta_names": np.asarray(self.beta_names),
               "meta": np.asarray(json.dumps(self.meta))}
        if self.joint_mode == "regressor":
            out["J_regressor"] = npy(self.J_regressor)
        else:
            out["joint_template"] = npy(self.joint_template)
            out["joint_shapedirs"] = np.moveaxis(npy(self.joint_shapedirs), 0, 2)
        if self.posedirs is not None:
            out["posedirs"] = np.moveaxis(npy(self.posedirs), 0, 2)
        out.update(self.extras)
        return out

    def save(self, path, compressed: bool = True) -> Path:
        """Write this model in our ``.npz`` format (atomically); read back by :meth:`from_file`.

        Examples
        --------
        >>> import tempfile, os
        >>> m = BodyModel.default()
        >>> with tempfile.TemporaryDirectory() as d:
        ...     m2 = BodyModel.from_file(m.save(os.path.join(d, "body.npz")))
        >>> bool(torch.equal(m2.v_template, m.v_template))
        True
        """
        return save_body_model(path, self.to_arrays(), compressed=compressed)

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
        """K, the number of shape coefficients (rows of ``shapedirs``); shorter ``betas`` are
        zero-padded to K."""
        return int(self.shapedirs.shape[0])

    @property
    def parents(self) -> tuple:
        """Parent index of every joint, ``-1`` for the root (joint 0)."""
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
        betas : (B, K) or (K,) float tensor or array, or None
            Shape coefficients (zeros when None; fewer than ``K`` columns are zero-padded; numpy
            arrays compute in their float dtype).
        cache : bool

        Returns
        -------
        RestShape

        Examples
        --------
        >>> m = BodyModel.default()
        >>> rest = m.rest_shape(torch.zeros(1, 2))
        >>> rest.vertices.shape == (1, m.num_vertices, 3), rest.betas.shape == (1, m.num_betas)
        (True, True)
        """
        if betas is not None and not isinstance(betas, torch.Tensor):
            arr = np.asarray(betas) if isinstance(betas, np.ndarray) else None
            dt = torch.float32 if arr is not None and arr.dtype == np.float32 else torch.float64
            betas = as_tensor(betas, "betas", None, dt, self.v_template.device)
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
    def _rotation_parts(self, pose, body_pose, global_orient, left_hand_pose, right_hand_pose,
                        rep: str, ref: torch.Tensor):
        """Local rotations ``(B, J, 3, 3)`` (root first) and the axis-angle full pose, or None when
        some part was not given as axis-angle."""
        J = self.num_joints
        hands = left_hand_pose is not None or right_hand_pose is not None
        if pose is not None and body_pose is not None:
            raise ValueError("body_pose: give either pose or body_pose, not both")
        if hands and J != 1 + 21 + 2 * _HAND_JOINTS:
            raise ValueError(f"left_hand_pose/right_hand_pose: need a SMPL-H layout (52 joints: root, 21 body, "
                             f"2 x {_HAND_JOINTS} hand joints), the model has {J}")
        if pose is not None and not hands:
            R, _, aa = interpret_rotations(pose, "pose", (J - 1, J), rep)
            if R.shape[1] == J:
                if global_orient is not None:
                    raise ValueError(f"global_orient: must be None when pose has all {J} joints (root included)")
                return R.to(ref.dtype), (aa.to(ref.dtype) if aa is not None else None), R.shape[0]
            body = (R, aa)
        else:
            if pose is not None:
                body_pose = pose
            counts = (21,) if hands else ((J - 1, 21) if J == 52 else (J - 1,))
            body = interpret_rotations(body_pose, "body_pose", counts, rep)[::2] if body_pose is not None else None
        glob = interpret_rotations(global_orient, "global_orient", (1,), rep)[::2] \
            if global_orient is not None else None
        nb = J - 1 if body is None else body[0].shape[1]
        seq = [("global_orient", glob, 1), ("body_pose", body, nb)]
        if nb < J - 1:
            for name, x in (("left_hand_pose", left_hand_pose), ("right_hand_pose", right_hand_pose)):
                seq.append((name, interpret_rotations(x, name, (_HAND_JOINTS,), rep)[::2] if x is not None else None,
                            _HAND_JOINTS))
        given = [p[1][0].shape[0] for p in seq if p[1] is not None]
        B = max(given, default=1)
        if any(b not in (1, B) for b in given):
            raise ValueError(f"pose: batch sizes {given} of the rotation arguments do not broadcast")
        Rs, aas, all_aa = [], [], True
        for name, part, n in seq:
            if part is None:
                Rs.append(torch.eye(3, dtype=ref.dtype, device=ref.device).expand(B, n, 3, 3))
                aas.append(torch.zeros(B, n, 3, dtype=ref.dtype, device=ref.device))
                continue
            R, aa = part
            Rs.append(R.expand(B, -1, -1, -1).to(ref.dtype))
            all_aa = all_aa and aa is not None
            aas.append(aa.expand(B, -1, -1).to(ref.dtype) if aa is not None else None)
        R = torch.cat(Rs, 1)
        return R, (torch.cat(aas, 1) if all_aa else None), B

    def forward(self, betas=None, pose=None, transl=None, global_orient=None, *, body_pose=None,
                left_hand_pose=None, right_hand_pose=None, rest: RestShape | None = None,
                pose_repr: str = "auto", pose2rot: bool | None = None, return_verts: bool = True,
                return_full_pose: bool = True) -> BodyOutput:
        r"""Posed vertices and joints; accepts our call style and smplx's keywords.

        Parameters
        ----------
        betas : (B, K) or (K,) float tensor or array, or None
            Shape coefficients (fewer than ``K`` are zero-padded); ignored when ``rest`` is given.
        pose : float tensor or array, or None
            Local joint rotations of ``n = J - 1`` body joints (the root's is ``global_orient``)
            or of all ``n = J`` joints, root first; see :mod:`shellfit.body.pose` for the shapes of
            each representation. None: zero pose.
        transl : (B, 3) or (3,) float tensor or array, or None
            Global translation, added last.
        global_orient : float tensor or array, or None
            Root rotation about the root joint: axis-angle ``(B, 3)``, matrices ``(B, 3, 3)``, 6D
            ``(B, 6)`` (or with a joint axis of length 1).
        body_pose : float tensor or array, or None
            smplx's name for a pose of the ``J - 1`` non-root joints (exclusive with ``pose``).
        left_hand_pose, right_hand_pose : float tensors or arrays, or None
            SMPL-H models (52 joints) only: 15 rotations each; ``body_pose`` then holds the 21 body
            joints (smplx ``SMPLH(use_pca=False, flat_hand_mean=True)``).
        rest : RestShape or None
            Precomputed :meth:`rest_shape` (one subject, many frames).
        pose_repr : {"auto", "axis_angle", "rotmat", "rot6d"}
            Representation of every rotation argument. ``"auto"`` reads it from the shape only
            when exactly one reading fits, and raises ``ValueError`` when the shape is ambiguous
            (e.g. a ``global_orient`` of shape ``(3, 3)``).
        pose2rot : bool or None
            smplx's flag: True means ``pose_repr="axis_angle"``, False ``"rotmat"``.
        return_verts : bool
            False skips the skinning (``vertices`` is None), as in smplx.
        return_full_pose : bool
            Accepted for smplx compatibility; ``full_pose`` is always returned.

        Returns
        -------
        BodyOutput
            ``vertices``, ``joints`` (the model's ``J`` joints; smplx appends extra vertex joints),
            ``full_pose``: ``(B, 3J)`` axis-angle when every rotation was given as axis-angle
            (smplx ``SMPL``), else ``(B, J, 3, 3)`` matrices (smplx ``SMPLLayer``).

        Notes
        -----
        Positional arguments keep this library's order ``(betas, pose, transl, global_orient)``,
        which differs from smplx's ``(betas, body_pose, global_orient, transl)``: pass smplx-style
        arguments by keyword. Batch sizes broadcast: a batch-1 shape with a batch-T pose gives T
        bodies. Computation follows the dtype/device of the first tensor given (numpy inputs take
        it too; numpy-only calls compute in the arrays' dtype).

        Examples
        --------
        >>> import numpy as np
        >>> m = BodyModel.default()
        >>> out = m(betas=np.zeros((2, 4)), body_pose=np.zeros((2, 3 * (m.num_joints - 1))),
        ...         global_orient=np.zeros((2, 3)), transl=np.zeros((2, 3)))
        >>> out.vertices.shape == (2, m.num_vertices, 3), out.full_pose.shape == (2, 3 * m.num_joints)
        (True, True)
        """
        rep = canonical_pose_repr(pose_repr, pose2rot)
        args = dict(betas=betas, pose=pose, transl=transl, global_orient=global_orient, body_pose=body_pose,
                    left_hand_pose=left_hand_pose, right_hand_pose=right_hand_pose)
        ref = next((t for t in args.values() if isinstance(t, torch.Tensor) and t.is_floating_point()), None)
        if ref is None and rest is not None:
            ref = rest.vertices
        if ref is None:                                       # numpy-only call: the arrays' float dtype
            arr = next((t for t in args.values() if isinstance(t, np.ndarray)
                        and np.issubdtype(t.dtype, np.floating)), None)
            dtype = self.v_template.dtype if arr is None else \
                (torch.float64 if arr.dtype == np.float64 else torch.float32)
            ref = torch.zeros((), dtype=dtype, device=self.v_template.device)
        args = {k: as_tensor(v, k, ref, ref.dtype, ref.device) for k, v in args.items()}
        if rest is None:
            b = args["betas"]
            if b is None:
                b = torch.zeros(1, self.num_betas, dtype=ref.dtype, device=ref.device)
            rest = self.rest_shape(b)
        R, aa, Bp = self._rotation_parts(args["pose"], args["body_pose"], args["global_orient"],
                                         args["left_hand_pose"], args["right_hand_pose"], rep, rest.vertices)
        transl = args["transl"]
        if transl is not None:
            if transl.shape[-1:] != (3,) or transl.dim() > 2:
                raise ValueError(f"transl: expected shape (B, 3) or (3,), got {tuple(transl.shape)}")
            transl = transl.reshape(-1, 3).to(rest.vertices.dtype)
        sizes = [rest.vertices.shape[0], Bp] + ([transl.shape[0]] if transl is not None else [])
        B = max(sizes)
        if any(s not in (1, B) for s in sizes):
            raise ValueError(f"betas/pose/transl: batch sizes {sizes} do not broadcast")
        R = R.expand(B, -1, -1, -1)
        v_rest = rest.vertices.expand(B, -1, -1)
        j_rest = rest.joints.expand(B, -1, -1)
        if transl is not None:
            transl = transl.expand(B, 3)
        world_R, world_t = lbs.forward_kinematics(R, j_rest, self.tree)
        A = lbs.skinning_transforms(world_R, world_t, j_rest, transl)
        verts = None
        if return_verts:
            v_posed = v_rest
            if self.posedirs is not None:
                pd = self._buf("posedirs", v_rest)
                v_posed = v_rest + (lbs.pose_feature(R) @ pd.reshape(pd.shape[0], -1)).reshape(B, -1, 3)
            if self.skinning == "dqs":
                verts = lbs.dual_quaternion_skinning(v_posed, self.skin_indices.to(v_rest.device),
                                                     self._buf("skin_weights", v_rest), A)
            else:
                verts = lbs.linear_blend_skinning(v_posed, self._weights_blocks(v_rest, B), A)
        joints = world_t if transl is None else world_t + transl[:, None]
        full_pose = aa.expand(B, -1, -1).reshape(B, -1) if aa is not None else R
        return BodyOutput(vertices=verts, joints=joints, transforms=A, rest_vertices=v_rest,
                          rest_joints=j_rest, rotmats=R, full_pose=full_pose, betas=rest.betas, transl=transl)


def load_body_model(path, dtype: torch.dtype = torch.float32, skinning: str = "lbs") -> BodyModel:
    """One-shot :meth:`BodyModel.from_file`: our ``.npz`` or an SMPL/SMPL-H ``.npz``/``.pkl``.

    Examples
    --------
    >>> load_body_model(DEFAULT_MODEL_PATH, dtype=torch.float64).v_template.dtype
    torch.float64
    """
    return BodyModel.from_file(path, dtype=dtype, skinning=skinning)

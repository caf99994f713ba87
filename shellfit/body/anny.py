r"""Anny-specific parts of an exported Anny model: phenotypes and Anny's own pose parameters.

An Anny model (Brégier et al., "Human Mesh Modeling for Anny Body", 2025; NAVER LABS, Apache-2.0,
MakeHuman CC0 data) exported by ``data_tools/export_anny.py`` is an ordinary LBS model for
:class:`~shellfit.body.BodyModel`: template + linear shape blend shapes, blend-shaped joints (the
bone heads), sparse skinning weights, no pose correctives. Two things are not linear and are kept
here, as functions of the ``anny_*`` arrays stored in the file:

**Phenotypes -> betas.** Anny's shape is driven by phenotype values in [0, 1] (``gender, age,
muscle, weight, height, proportions``; age 0.5 is a young adult). Each phenotype ``p`` with anchors
``a_1 < ... < a_n`` gets piecewise-linear interpolation weights ``w_i(p)`` (hat functions on the
anchors, clamped outside); each of Anny's 624 phenotype blend shapes is a *product* of the weights
of the variations it combines (its row of ``anny_phenotype_mask``), and the coefficients of our
linear basis are those products times ``anny_phenotype_projection``:

.. math:: \beta = \Big(\prod_{v} \big(m_{rv}\, w_v(p) + 1 - m_{rv}\big)\Big)_r \, P

The ethnicity weights (african, asian, caucasian) are the normalised values (1/3 each by default).

**Anny's pose parameters.** Anny's ``local-ref`` parameterisation takes per-bone 4x4 deltas
``[D_c | d_c]`` relative to a *reference* orientation ``U_c`` (``anny_reference_orientations``),
while its rest orientations ``R_c(beta)`` are the rotations nearest to
``M_c(beta) = M_c + sum_k beta_k M_{kc}`` (``anny_orient_template``, ``anny_orient_dirs``).
With ``A_c = U_c R_c^T`` (``A_0 = I`` for the root) the same skinning transforms are produced by
our local rotations, global orientation and translation

.. math:: L_c = A_{p(c)}^T D_c A_c,\quad G = U_0^T D_0,\quad t = U_0^T d_0 - j_0,

and conversely ``D_c = A_{p(c)} L_c A_c^T``, ``D_0 = U_0 G``, ``d_0 = U_0 (t + j_0)``
(``j_0`` the rest root joint). This holds when the root bone carries no skinning weight and its
reference and rest orientations coincide, which is the case for the exported models (checked at
export). Per-bone translations ``d_c`` of non-root bones are not representable and must be zero.
Our zero pose is Anny's rest mesh; Anny's identity deltas give its reference pose with the root
at the origin.
"""
from __future__ import annotations

import numpy as np
import torch

from shellfit.body.rotations import special_procrustes

__all__ = [
    "ANNY_PHENOTYPES",
    "phenotype_to_betas",
    "rest_orientations",
    "anny_pose_to_local",
    "local_to_anny_pose",
    "is_anny_model",
]

ANNY_PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")

_REQUIRED = ("anny_phenotype_mask", "anny_variation_feature", "anny_variation_anchor", "anny_phenotype_labels")


def is_anny_model(model) -> bool:
    """Whether ``model`` carries the ``anny_*`` arrays of an exported Anny model."""
    return all(k in model.extras for k in _REQUIRED)


def _extra(model, key, ref):
    if key not in model.extras:
        raise ValueError(f"model: missing {key!r}; not a model exported by data_tools/export_anny.py")
    cache = model.__dict__.setdefault("_anny_cache", {})
    ck = (key, ref.dtype, ref.device)
    if ck not in cache:
        cache[ck] = torch.as_tensor(np.asarray(model.extras[key]), dtype=ref.dtype, device=ref.device)
    return cache[ck]


def _variation_layout(model, feats, order, anchor):
    """Per variation column: index of its feature's value, clamp range and anchor spacing."""
    cache = model.__dict__.setdefault("_anny_cache", {})
    key = ("layout", anchor.dtype, anchor.device)
    if key not in cache:
        a = anchor.detach().cpu().double().numpy()
        col, lo, hi, step = [], [], [], []
        for i, f in enumerate(feats):
            if f == "race":
                col.append(len(order) + sum(1 for g in feats[:i] if g == "race"))
                lo.append(0.0), hi.append(1.0), step.append(1.0)
                continue
            idx = [j for j, g in enumerate(feats) if g == f]
            gaps = np.diff(a[idx])
            if not np.allclose(gaps, gaps[0]):
                raise ValueError(f"model: anchors of {f!r} are not evenly spaced")
            col.append(order.index(f))
            lo.append(a[idx].min()), hi.append(a[idx].max()), step.append(gaps[0])
        t = lambda x: torch.tensor(x, dtype=anchor.dtype, device=anchor.device)  # noqa: E731
        cache[key] = (torch.tensor(col, device=anchor.device), t(lo), t(hi), t(step))
    return cache[key]


def phenotype_to_betas(model, phenotypes=None, dtype: torch.dtype | None = None, **values) -> torch.Tensor:
    """Linear shape coefficients of an exported Anny model from phenotype values.

    Parameters
    ----------
    model : BodyModel
        An exported Anny model (see :func:`is_anny_model`).
    phenotypes : (B, P) float tensor, dict of name -> float/(B,) tensor, or None
        Values in [0, 1] for ``model.extras['anny_phenotype_labels']`` (default order
        ``gender, age, muscle, weight, height, proportions``); missing names default to 0.5.
        Keyword arguments (``age=0.3``) are merged into a dict.
    dtype : torch dtype or None
        Output dtype for non-tensor input (default float64).

    Returns
    -------
    (B, K) float tensor
        Differentiable with respect to tensor phenotype values.

    Examples
    --------
    >>> from shellfit.body import BodyModel
    >>> m = BodyModel.default()
    >>> phenotype_to_betas(m, age=0.3).shape == (1, m.num_betas)
    True
    """
    labels = [str(s) for s in model.extras.get("anny_phenotype_labels", [])]
    if phenotypes is None:
        phenotypes = {}
    if isinstance(phenotypes, dict):
        phenotypes = {**phenotypes, **values}
        unknown = sorted(set(phenotypes) - set(labels) - {"cupsize", "firmness", "african", "asian", "caucasian"})
        if unknown:
            raise ValueError(f"phenotypes: unknown name(s) {unknown}; expected {labels}")
        ref = next((v for v in phenotypes.values() if isinstance(v, torch.Tensor)),
                   torch.zeros((), dtype=dtype or torch.float64))
        cols = {k: torch.as_tensor(v, dtype=ref.dtype, device=ref.device).reshape(-1) for k, v in phenotypes.items()}
        B = max([c.shape[0] for c in cols.values()] + [1])
        get = {k: c.expand(B) for k, c in cols.items()}
    else:
        if not isinstance(phenotypes, torch.Tensor) or phenotypes.dim() != 2 or phenotypes.shape[1] != len(labels):
            raise ValueError(f"phenotypes: expected a (B, {len(labels)}) tensor for {labels}, "
                             f"got {tuple(getattr(phenotypes, 'shape', ()))}")
        ref = phenotypes
        B = phenotypes.shape[0]
        get = {k: phenotypes[:, i] for i, k in enumerate(labels)}
    half = torch.full((B,), 0.5, dtype=ref.dtype, device=ref.device)
    mask = _extra(model, "anny_phenotype_mask", ref)                   # (R, N)
    anchor = _extra(model, "anny_variation_anchor", ref)               # (N,)
    feats = [str(s) for s in model.extras["anny_variation_feature"]]   # (N,)
    extrapolate = bool(model.meta.get("anny_extrapolate_phenotypes", False))
    race_names = ("african", "asian", "caucasian")
    order = list(dict.fromkeys(f for f in feats if f != "race"))
    names = order + list(race_names)
    vals = torch.stack([get.get(n, half) for n in names], 1)           # (B, n_names)
    col, lo, hi, step = _variation_layout(model, feats, order, anchor)
    P = vals[:, col]                                                   # (B, N) value of each variation's feature
    if extrapolate:
        raise ValueError("model: phenotype extrapolation is not supported by this export")
    P = torch.minimum(torch.maximum(P, lo), hi)
    phens = torch.clamp(1.0 - (P - torch.nan_to_num(anchor)).abs() / step, min=0.0)  # hat functions = linear interp.
    race = torch.tensor([f == "race" for f in feats], device=ref.device)
    if race.any():
        rv = vals[:, len(order):]
        rw = torch.nan_to_num(rv / rv.sum(1, keepdim=True), 1 / 3, 1 / 3, 1 / 3)   # (B, 3)
        race_cols = torch.zeros(B, len(feats), dtype=ref.dtype, device=ref.device)
        race_cols[:, race] = rw
        phens = torch.where(race, race_cols, phens)
    coeffs = torch.prod(phens[:, None, :] * mask[None] + (1 - mask[None]), dim=-1)  # (B, R)
    if "anny_phenotype_projection" in model.extras:
        coeffs = coeffs @ _extra(model, "anny_phenotype_projection", ref)
    return coeffs


def rest_orientations(model, betas: torch.Tensor) -> torch.Tensor:
    """Anny's rest bone orientations ``R_c(beta)`` (nearest rotations to ``M_c(beta)``).

    Parameters
    ----------
    model : BodyModel
    betas : (B, K) float tensor

    Returns
    -------
    (B, J, 3, 3) float tensor
    """
    M0 = _extra(model, "anny_orient_template", betas)                   # (J, 3, 3)
    dM = _extra(model, "anny_orient_dirs", betas)                       # (K, J, 3, 3)
    betas = model._validate_betas(betas)
    M = M0 + torch.einsum("bk,kjxy->bjxy", betas, dM)
    R = special_procrustes(M)
    if model.meta.get("anny_root_identity_orientation", False):
        R = torch.cat([torch.eye(3, dtype=R.dtype, device=R.device).expand(R.shape[0], 1, 3, 3), R[:, 1:]], 1)
    return R


def _frames(model, betas):
    R = rest_orientations(model, betas)                                  # (B, J, 3, 3)
    if "anny_reference_orientations" in model.extras:
        U = _extra(model, "anny_reference_orientations", betas).expand_as(R)
    else:
        U = R
    A = U @ R.transpose(-1, -2)
    A = torch.cat([torch.eye(3, dtype=A.dtype, device=A.device).expand(A.shape[0], 1, 3, 3), A[:, 1:]], 1)
    parents = torch.tensor([0] + list(model.parents[1:]), device=betas.device)
    return U, A, A[:, parents]


def anny_pose_to_local(model, betas: torch.Tensor, deltas: torch.Tensor):
    """Convert Anny ``local-ref`` deltas to our ``(pose, transl)``.

    Parameters
    ----------
    model : BodyModel
        An exported Anny model.
    betas : (B, K) float tensor
    deltas : (B, J, 4, 4) float tensor
        Anny's ``pose_parameters`` (``pose_parameterization="local-ref"``).

    Returns
    -------
    pose : (B, J, 3, 3) float tensor
        Local rotations, root first (pass as ``pose`` with ``global_orient=None``).
    transl : (B, 3) float tensor

    Examples
    --------
    >>> from shellfit.body import BodyModel
    >>> m = BodyModel.default(dtype=torch.float64)
    >>> b = phenotype_to_betas(m)
    >>> pose = torch.eye(3, dtype=torch.float64).expand(1, m.num_joints, 3, 3)
    >>> p2, t2 = anny_pose_to_local(m, b, local_to_anny_pose(m, b, pose))
    >>> bool(torch.allclose(p2, pose, atol=1e-6)), bool(torch.allclose(t2, torch.zeros(1, 3, dtype=torch.float64), atol=1e-6))
    (True, True)
    """
    betas = model._validate_betas(betas)
    if deltas.dim() != 4 or deltas.shape[1:] != (model.num_joints, 4, 4):
        raise ValueError(f"deltas: expected shape (B, {model.num_joints}, 4, 4), got {tuple(deltas.shape)}")
    if deltas.shape[1] > 1 and deltas[:, 1:, :3, 3].abs().max() > 1e-9:
        raise ValueError("deltas: non-root bone translations are not representable by local rotations")
    U, A, Ap = _frames(model, betas)
    B = max(betas.shape[0], deltas.shape[0])
    D = deltas[..., :3, :3].expand(B, -1, -1, -1)
    d0 = deltas[:, 0, :3, 3].expand(B, 3)
    A, Ap, U = A.expand(B, -1, -1, -1), Ap.expand(B, -1, -1, -1), U.expand(B, -1, -1, -1)
    L = Ap.transpose(-1, -2) @ D @ A
    G = U[:, 0].transpose(-1, -2) @ D[:, 0]
    j0 = model.rest_shape(betas, cache=False).joints[:, 0].expand(B, 3)
    t = (U[:, 0].transpose(-1, -2) @ d0[..., None])[..., 0] - j0
    return torch.cat([G[:, None], L[:, 1:]], 1), t


def local_to_anny_pose(model, betas: torch.Tensor, pose: torch.Tensor, transl: torch.Tensor | None = None):
    """Convert our local rotations (root first) and translation to Anny ``local-ref`` deltas.

    Parameters
    ----------
    model : BodyModel
    betas : (B, K) float tensor
    pose : (B, J, 3, 3) float tensor
    transl : (B, 3) float tensor or None

    Returns
    -------
    (B, J, 4, 4) float tensor
        Anny's ``local-ref`` bone deltas (the root carries the translation).

    Examples
    --------
    >>> from shellfit.body import BodyModel
    >>> m = BodyModel.default(dtype=torch.float64)
    >>> pose = torch.eye(3, dtype=torch.float64).expand(1, m.num_joints, 3, 3)
    >>> local_to_anny_pose(m, phenotype_to_betas(m), pose).shape == (1, m.num_joints, 4, 4)
    True
    """
    betas = model._validate_betas(betas)
    U, A, Ap = _frames(model, betas)
    B = max(betas.shape[0], pose.shape[0])
    L = pose.expand(B, -1, -1, -1)
    A, Ap, U = A.expand(B, -1, -1, -1), Ap.expand(B, -1, -1, -1), U.expand(B, -1, -1, -1)
    D = Ap @ L @ A.transpose(-1, -2)
    D0 = U[:, 0] @ L[:, 0]
    j0 = model.rest_shape(betas, cache=False).joints[:, 0].expand(B, 3)
    t = torch.zeros_like(j0) if transl is None else transl.reshape(-1, 3).expand(B, 3)
    d0 = (U[:, 0] @ (t + j0)[..., None])[..., 0]
    D = torch.cat([D0[:, None], D[:, 1:]], 1)
    out = torch.zeros(B, D.shape[1], 4, 4, dtype=D.dtype, device=D.device)
    out[..., :3, :3] = D
    out[:, 0, :3, 3] = d0
    out[..., 3, 3] = 1.0
    return out

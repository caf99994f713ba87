r"""The motion-capture pose problem on the engine: per-frame rotations and translations.

Blocks (per frame): ``rot (T, Jr, 3)`` (axis-angle local rotations of the reduced tree, root
first) and ``transl (T, 3)``. Residual blocks:

* ``data``: ``m_t(rot_t, transl_t) - o_t`` per visible marker (3-vectors, missing markers masked),
  weight ``1 / noise^2``, Geman-McClure (``"sigma2"``) or squared; analytic Jacobian
  (:meth:`~shellfit.fitting.mocap.body.MarkerBody.skin_jacobian`);
* ``pose``: the non-root rotations (L2 prior), weight ``pose_prior`` (times a per-joint multiplier);
* ``hinge``: the rotation of hinge and twist joints off their allowed axis (or two), weight ``hinge_prior``;
* ``learned``: ``W (theta - mu)`` of the non-root rotations, a Gaussian pose prior learned from other fits
  (:mod:`shellfit.fitting.mocap.prior`), weight ``learned_prior``;
* ``smooth``: first differences of ``[rot, 10 transl]`` between consecutive frames (a pair
  residual: the per-frame system is block tridiagonal), weight ``smooth``;
* ``prev``: the difference of the first frame to the frame before the window, or of every frame to
  its own fixed reference (a tracked predecessor, a neighbour held fixed), weight ``smooth``;
* ``next``: the difference of every frame to a fixed reference of its successor, weight ``smooth``
  (with ``prev``: the two-sided smoothness of a frame whose neighbours are held, a Jacobi step of
  the temporal coupling that keeps the frames separable).

The objective is ``scale sum rho(|m - o|^2) + pose_prior |theta|^2 + smooth sum |x_t - x_{t-1}|^2``,
the stage II / stage I pose objective of :mod:`shellfit.fitting.mocap.fitter`.
"""
from __future__ import annotations

import torch

from shellfit.fitting.engine import Block, Problem, Residual, Robust

__all__ = ["pose_problem", "TRANSL_SCALE"]

TRANSL_SCALE = 10.0


def _vec(rot: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
    return torch.cat([rot.reshape(rot.shape[0], -1), TRANSL_SCALE * transl], 1)


def pose_problem(body, rest_markers, rest_joints, obs, rot, transl, *, scale: float, sigma: float | None,
                 pose_prior: float, smooth: float = 0.0, prev: torch.Tensor | None = None,
                 max_step: float | None = None, prev_mask: torch.Tensor | None = None,
                 next: torch.Tensor | None = None, next_mask: torch.Tensor | None = None,
                 consecutive: bool = True, joint_prior: torch.Tensor | None = None,
                 hinge: tuple | None = None, hinge_prior: float = 0.0,
                 pair_mask: torch.Tensor | None = None, learned: tuple | None = None,
                 learned_prior: float = 0.0) -> Problem:
    """The pose problem of a window of frames.

    Parameters
    ----------
    body : MarkerBody
    rest_markers : (M, 3) float tensor
    rest_joints : (Jr, 3) float tensor
    obs : (T, M, 3) float tensor with NaN where missing
    rot : (T, Jr, 3) float tensor
    transl : (T, 3) float tensor
        Initial values.
    scale : float
        Weight of the marker term (``1 / noise^2``).
    sigma : float or None
        Geman-McClure scale (None: squared marker term).
    pose_prior, smooth : float
    prev : (1, 3 Jr + 3) or (T, 3 Jr + 3) float tensor or None
        The frame before the window as ``[rot, 10 transl]`` (one row: a reference of the first frame
        only), or a fixed reference of every frame's predecessor (``T`` rows).
    prev_mask, next_mask : (T,) float tensor or None
        Which frames have a reference (None: every frame with ``T`` rows).
    next : (T, 3 Jr + 3) float tensor or None
        Fixed references of every frame's successor.
    joint_prior : (Jr,) float tensor or None
        Per-joint multipliers of ``pose_prior`` (the root's is ignored; None: all 1), e.g. a stronger
        prior on split bones that the markers do not separate from their neighbours.
    hinge : (joints (H,) int64 tensor, axes (H, 3) float tensor[, twist_axes (H, 3) float tensor]) or None
        Joints that should turn about one axis only, or about two orthogonal ones where a ``twist_axes`` row is
        non-zero (:meth:`MarkerBody.hinge_axes`).
    hinge_prior : float
        Weight of ``|theta_j - (theta_j . a_j) a_j - (theta_j . b_j) b_j|^2`` over the ``hinge`` joints (the rotation off the
        allowed axis): a knee or elbow that flexes, a split limb bone that twists.
    consecutive : bool
        The ``T`` frames are consecutive (the ``smooth`` pair residual couples them); False: a batch
        of separate frames (no pair residual; the problem stays frame-separable).
    pair_mask : (T - 1,) float tensor or None
        ``consecutive``: 1 where frames ``t`` and ``t + 1`` are consecutive, 0 between two runs of frames
        (separate windows solved together; None: all 1).
    max_step : float or None
        Trust radius of the rotations: no joint turns by more than this (radians) in one LM step.
    learned : (mean (3 (Jr - 1),) float tensor, factor (3 (Jr - 1), 3 (Jr - 1)) float tensor) or None
        A Gaussian prior of the non-root rotations (:meth:`GaussianPosePrior.restrict`).
    learned_prior : float
        Weight of ``|W (theta - mu)|^2`` (0: none).

    Returns
    -------
    Problem
    """
    T, Jr = rot.shape[:2]
    vis = (~torch.isnan(obs).any(-1)).to(obs.dtype)                        # (T, M)
    obs0 = torch.nan_to_num(obs)
    loss = Robust() if sigma is None else Robust("gm", sigma, "sigma2")

    def data(p, d):
        return (body.skin(rest_markers, rest_joints, p["rot"], p["transl"]) - d["obs"]) * d["vis"][..., None]

    def data_jac(p, d):
        m, dr, dt = body.skin_jacobian(rest_markers, rest_joints, p["rot"], p["transl"], mask=d["vis"])
        n = m.shape[0]
        return (m - d["obs"]) * d["vis"][..., None], {"rot": dr.reshape(n, -1, 3 * Jr), "transl": dt.reshape(n, -1, 3)}

    D = 3 * Jr + 3
    dg = torch.cat([torch.ones(3 * Jr, dtype=rot.dtype), torch.full((3,), TRANSL_SCALE, dtype=rot.dtype)])   # (D,)
    jp = torch.ones(Jr, dtype=rot.dtype) if joint_prior is None else torch.as_tensor(joint_prior, dtype=rot.dtype)
    if jp.shape != (Jr,) or not bool((jp >= 0).all()):
        raise ValueError(f"joint_prior: expected {Jr} non-negative multipliers, got shape {tuple(jp.shape)}")
    pmask = torch.cat([torch.zeros(3, dtype=rot.dtype), jp[1:].sqrt().repeat_interleave(3),
                       torch.zeros(3, dtype=rot.dtype)])                       # non-root rotations

    def prior(p, d):
        return (_vec(p["rot"], p["transl"]) * pmask)[:, :, None]              # (T, D, 1)

    def prior_jac(p, d):
        return prior(p, d), {"diagonal": pmask.expand(p["rot"].shape[0], D)}

    res = {"data": Residual(data, "frame", loss, scale, {"obs": obs0, "vis": vis}, jacobian=data_jac)}
    if pose_prior > 0:
        res["pose"] = Residual(prior, "frame", weight=pose_prior, jacobian=prior_jac)
    if smooth > 0 and T > 1 and consecutive:
        cut = torch.ones(T - 1, 1, dtype=rot.dtype) if pair_mask is None else \
            torch.as_tensor(pair_mask, dtype=rot.dtype).reshape(T - 1, 1)

        def diff(c, q, d):
            return ((_vec(c["rot"], c["transl"]) - _vec(q["rot"], q["transl"])) * d["cut"])[:, :, None]  # (T - 1, D, 1)

        def diff_jac(c, q, d):
            return diff(c, q, d), {"diagonal": (dg * d["cut"], -dg * d["cut"])}
        res["smooth"] = Residual(diff, "pair", weight=smooth, data={"cut": cut}, jacobian=diff_jac)
    if hinge_prior > 0 and hinge is not None and len(hinge[0]):
        res["hinge"] = _hinge(hinge[0], hinge[1].to(rot.dtype), Jr, hinge_prior,
                              hinge[2].to(rot.dtype) if len(hinge) > 2 else None)
    if learned_prior > 0 and learned is not None:
        res["learned"] = _learned(learned[0].to(rot.dtype), learned[1].to(rot.dtype), Jr, learned_prior)
    for name, ref, mask in (("prev", prev, prev_mask), ("next", next, next_mask)):
        if smooth > 0 and ref is not None:
            res[name] = _reference(name, ref, mask, T, rot.dtype, smooth, dg)
    return Problem({"rot": Block(rot.detach().clone(), per_frame=True, max_step=max_step),
                    "transl": Block(transl.detach().clone(), per_frame=True)}, res)


def _reference(name, ref, mask, T, dtype, smooth, dg) -> Residual:
    """The residual ``x_t - ref_t`` (``[rot, 10 transl]``) of the frames with a reference, weight ``smooth``."""
    ref = torch.as_tensor(ref, dtype=dtype)
    if ref.dim() != 2 or ref.shape[0] not in (1, T) or ref.shape[1] != dg.shape[0]:
        raise ValueError(f"{name}: expected shape (1 or {T}, {dg.shape[0]}), got {tuple(ref.shape)}")
    if mask is None:
        mask = torch.zeros(T, dtype=dtype)
        mask[:ref.shape[0]] = 1.0                                            # one row: the first frame
    mask = torch.as_tensor(mask, dtype=dtype).reshape(T, 1)
    ref = ref.expand(T, -1) if ref.shape[0] == 1 else ref

    def fn(p, d):
        return ((_vec(p["rot"], p["transl"]) - d["ref"]) * d["mask"])[:, :, None]

    def jac(p, d):
        return fn(p, d), {"diagonal": dg * d["mask"]}
    return Residual(fn, "frame", weight=smooth, data={"ref": ref, "mask": mask}, jacobian=jac)


def hinge_projectors(axes, twist=None) -> torch.Tensor:
    """``(H, 3, 3)`` projectors ``I - a a^T - b b^T`` off the allowed axes ``a`` (and ``b``, a second axis
    orthogonal to ``a`` or zero) of the hinge joints (:meth:`MarkerBody.hinge_axes`)."""
    P = torch.eye(3, dtype=axes.dtype) - axes[:, :, None] * axes[:, None, :]
    if twist is not None:
        P = P - twist[:, :, None] * twist[:, None, :]
    return P


def _hinge(joints, axes, Jr, weight, twist=None) -> Residual:
    """``(I - a a^T - b b^T) theta_j`` of the hinge joints (:func:`hinge_projectors`); the Gauss-Newton
    model is exact (a projector, linear)."""
    P = hinge_projectors(axes, twist)                                             # (H, 3, 3)
    n = 3 * Jr + 3
    H = torch.zeros(n, n, dtype=axes.dtype)
    for j, Pj in zip(joints.tolist(), P):
        H[3 * j:3 * j + 3, 3 * j:3 * j + 3] = Pj                                  # P^T P = P

    def fn(p, d):
        return torch.einsum("hxy,thy->thx", P, p["rot"][:, joints])               # (T, H, 3)

    def jac(p, d):
        x = _vec(p["rot"], p["transl"])                                            # (T, n)
        return fn(p, d), {"normal": (H.expand(x.shape[0], n, n), x @ H)}
    return Residual(fn, "frame", weight=weight, jacobian=jac)


def _learned(mean, W, Jr, weight) -> Residual:
    """``W (theta_{1:} - mu)`` (flattened non-root rotations); linear, so the Gauss-Newton model is exact."""
    k = 3 * (Jr - 1)
    if mean.shape != (k,) or W.shape != (k, k):
        raise ValueError(f"learned: expected a mean ({k},) and a factor ({k}, {k}), got {tuple(mean.shape)} and "
                         f"{tuple(W.shape)}")
    n = 3 * Jr + 3
    H = torch.zeros(n, n, dtype=W.dtype)
    H[3:3 + k, 3:3 + k] = W.T @ W                                                  # J^T J, J = [0 W 0]
    shift = torch.zeros(n, dtype=W.dtype)
    shift[3:3 + k] = H[3:3 + k, 3:3 + k] @ mean

    def fn(p, d):
        return ((p["rot"][:, 1:].reshape(p["rot"].shape[0], k) - mean) @ W.T)[:, :, None]   # (T, k, 1)

    def jac(p, d):
        x = _vec(p["rot"], p["transl"])                                            # (T, n)
        return fn(p, d), {"normal": (H.expand(x.shape[0], n, n), x @ H - shift)}
    return Residual(fn, "frame", weight=weight, jacobian=jac)

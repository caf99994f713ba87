r"""Marker placement re-estimated against given poses (the held-out markers of a held-out evaluation).

A marker's posed position is affine in its rest offset (:meth:`~shellfit.fitting.mocap.body.MarkerBody.skin`:
the surface point is skinned, the offset ``o_m`` rotates with the marker's blended rotation ``R_m``), and the
offset is affine in the placement, a normal offset ``d`` and a tangential slide ``(s_1, s_2)``
(:meth:`~shellfit.fitting.mocap.body.MarkerBody.marker_positions`):

.. math:: m_{km} = b_{km} + R_{km} (d_m n_m + s_{m1} u_{m1} + s_{m2} u_{m2}) = b_{km} + G_{km} x_m,

with the frame ``k``'s skinned surface point ``b_{km}`` and ``G_{km} = R_{km} [n_m\ u_{m1}\ u_{m2}]``. Given the
poses of ``K`` frames, :func:`refit_placement` fits ``x_m`` of the chosen markers to their observations in those
frames with stage I's objective for the placement (:mod:`shellfit.fitting.mocap.fitter`): a Geman–McClure marker
term in units of the noise and the Gaussian placement prior, whitened as ``d = d_0 + \sigma_d u`` and
``s = s_0 + \sigma_s w``,

.. math:: \min_{u, w}\ \frac{1}{\nu^2} \sum_k \rho_\sigma(|m_{km} - o_{km}|) + u_m^2 + |w_m|^2 ,

one small separable problem per marker, solved by the engine's Levenberg–Marquardt (IRLS for the robust term).

In a held-out evaluation (:attr:`MocapConfig.holdout_placement`) the poses are stage II's poses of the stage I
frames, fitted *without* the held-out markers, so each held-out marker is placed where the body that the other
markers give puts it: its placement is estimated from the shape frames (as the protocol allows), while no pose is
informed by it.
"""
from __future__ import annotations

import torch

from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, Robust, solve_least_squares
from shellfit.fitting.losses import robust

__all__ = ["binding_candidates", "placement_basis", "refit_binding", "refit_placement"]


def placement_basis(body, rest_verts, rest_joints, rot, transl, columns):
    """The affine map from the placement ``x = (d, s_1, s_2)`` to the posed markers (module docstring).

    Parameters
    ----------
    body : MarkerBody
    rest_verts : (S, 3) float tensor
    rest_joints : (Jr, 3) float tensor
    rot : (K, Jr, 3) float tensor
    transl : (K, 3) float tensor
    columns : (H,) int sequence
        Markers (columns of ``body``).

    Returns
    -------
    base : (H, K, 3) float tensor
        ``b_km``: the posed marker with a zero offset.
    G : (H, K, 3, 3) float tensor
        ``G_km``: its columns are the posed normal and the two slide directions.
    """
    cols = torch.as_tensor(list(columns), dtype=torch.long)
    M = body.num_markers
    dt = rest_verts.dtype
    zero_n, zero_s = torch.zeros(M, dtype=dt), torch.zeros(M, 2, dtype=dt)
    rm0 = body.rest_markers(rest_verts, zero_n, zero_s)                           # (M, 4, 3), offset row 0
    dirs = [body.rest_markers(rest_verts, zero_n + 1.0, zero_s)[:, 3]]           # n (M, 3)
    for k in range(2):
        s = zero_s.clone()
        s[:, k] = 1.0
        dirs.append(body.rest_markers(rest_verts, zero_n, s)[:, 3])              # u1, u2
    base = body.skin(rm0, rest_joints, rot, transl)[:, cols]                      # (K, H, 3)
    cols_G = []
    for d in dirs:                                                                # the skin is affine in the offset
        rm = rm0.clone()
        rm[:, 3] = d
        cols_G.append(body.skin(rm, rest_joints, rot, transl)[:, cols] - base)
    G = torch.stack(cols_G, -1)                                                   # (K, H, 3, 3)
    return base.transpose(0, 1).contiguous(), G.transpose(0, 1).contiguous()


def refit_placement(body, rest_verts, rest_joints, rot, transl, obs, columns, normal, slide, *, offset: float,
                    offset_std: float, slide_std: float, noise: float, sigma: float, iterations: int = 20,
                    return_cost: bool = False):
    """Placements of some markers fitted to their observations in frames of known pose (module docstring).

    Parameters
    ----------
    body, rest_verts, rest_joints, rot, transl
        The body, its rest shape and the poses of the ``K`` frames, as :func:`placement_basis`.
    obs : (K, M, 3) float tensor
        Observed markers of those frames (all ``M`` columns of ``body``), NaN where missing.
    columns : (H,) int sequence
        Markers to place; the others keep theirs.
    normal : (M,) float tensor
    slide : (M, 2) float tensor
        Current placements (normal offsets and slides, metres).
    offset, offset_std, slide_std : float
        The placement prior: normal offset ``offset`` with std ``offset_std``, slide 0 with std ``slide_std``
        (:class:`MocapConfig`; a std of 0 keeps that part fixed at its prior mean).
    noise : float
        Marker noise (the data term is in units of it).
    sigma : float
        Geman–McClure scale of the marker term.
    iterations : int
        Levenberg–Marquardt iterations.

    return_cost : bool
        Also return each marker's objective at its placement.

    Returns
    -------
    normal : (M,) float tensor
    slide : (M, 2) float tensor
        Copies with the ``columns`` re-estimated (a marker never observed in the frames gets the prior mean).
    cost : (H,) float tensor
        With ``return_cost``: the objective of each of the ``columns`` at its placement.
    """
    K = rot.shape[0]
    if rot.dim() != 3 or rot.shape[2] != 3 or transl.shape != (K, 3):
        raise ValueError(f"rot, transl: expected shapes (K, Jr, 3) and (K, 3), got {tuple(rot.shape)} and "
                         f"{tuple(transl.shape)}")
    if obs.shape != (K, body.num_markers, 3):
        raise ValueError(f"obs: expected shape ({K}, {body.num_markers}, 3), got {tuple(obs.shape)}")
    if normal.shape != (body.num_markers,) or slide.shape != (body.num_markers, 2):
        raise ValueError(f"normal, slide: expected shapes ({body.num_markers},) and ({body.num_markers}, 2), got "
                         f"{tuple(normal.shape)} and {tuple(slide.shape)}")
    for k, v in (("offset_std", offset_std), ("slide_std", slide_std)):
        if not v >= 0:
            raise ValueError(f"{k}: expected >= 0, got {v!r}")
    for k, v in (("noise", noise), ("sigma", sigma)):
        if not v > 0:
            raise ValueError(f"{k}: expected a positive number, got {v!r}")
    cols = list(columns)
    normal, slide = normal.detach().clone(), slide.detach().clone()
    if not cols:
        return (normal, slide, torch.zeros(0, dtype=normal.dtype)) if return_cost else (normal, slide)
    bad = [c for c in cols if not 0 <= int(c) < body.num_markers]
    if bad:
        raise ValueError(f"columns: {bad} are not markers of the body (0..{body.num_markers - 1})")
    dt = rest_verts.dtype
    with torch.no_grad():
        base, G = placement_basis(body, rest_verts, rest_joints, rot.detach(), transl.detach(), cols)  # (H, K, ...)
    o = obs[:, cols].transpose(0, 1).to(dt)                                        # (H, K, 3)
    vis = (~torch.isnan(o).any(-1)).to(dt)                                         # (H, K)
    o = torch.nan_to_num(o)
    H = len(cols)
    std = torch.tensor([offset_std, slide_std, slide_std], dtype=dt)               # (3,)
    x0 = torch.tensor([offset, 0.0, 0.0], dtype=dt)
    J = G * std                                                                   # d m / d (u, w1, w2)

    def data(p, d):
        z = torch.cat([p["u"], p["w"]], 1)                                         # (H, 3) whitened
        x = x0 + std * z
        return (d["base"] + torch.einsum("hkxy,hy->hkx", d["G"], x) - d["obs"]) * d["vis"][..., None]

    def data_jac(p, d):
        Jm = d["J"] * d["vis"][..., None, None]                                    # (H, K, 3, 3)
        Jm = Jm.reshape(Jm.shape[0], -1, 3)
        return data(p, d), {"u": Jm[..., :1], "w": Jm[..., 1:]}

    def prior_u(p, d):
        return p["u"][:, :, None]                                                  # (H, 1, 1)

    def prior_w(p, d):
        return p["w"][:, :, None]                                                  # (H, 2, 1)

    def eye(n):
        return torch.eye(n, dtype=dt).expand(H, n, n)

    res = {"data": Residual(data, "frame", Robust("gm", sigma, "sigma2"), 1.0 / noise ** 2,
                            {"base": base, "G": G, "J": J, "obs": o, "vis": vis}, jacobian=data_jac),
           "prior_u": Residual(prior_u, "frame", jacobian=lambda p, d: (prior_u(p, d), {"u": eye(1)})),
           "prior_w": Residual(prior_w, "frame", jacobian=lambda p, d: (prior_w(p, d), {"w": eye(2)}))}
    blocks = {"u": Block(torch.zeros(H, 1, dtype=dt), per_frame=True),
              "w": Block(torch.zeros(H, 2, dtype=dt), per_frame=True)}
    free = [k for k, s in (("u", offset_std), ("w", slide_std)) if s > 0]
    if free:
        sol = solve_least_squares(Problem(blocks, res), free=free, config=LMConfig(iterations=int(iterations))).values
    else:
        sol = {k: b.value for k, b in blocks.items()}
    idx = torch.as_tensor(cols, dtype=torch.long)
    normal[idx] = offset + offset_std * sol["u"][:, 0].to(normal)
    slide[idx] = slide_std * sol["w"].to(slide)
    if not return_cost:
        return normal, slide
    with torch.no_grad():                                                         # the objective per marker
        z = torch.cat([sol["u"], sol["w"]], 1)
        r = (base + torch.einsum("hkxy,hy->hkx", G, x0 + std * z) - o).norm(dim=-1)
        cost = (robust(r, "gm", sigma, "sigma2") * vis).sum(1) / noise ** 2 + (z ** 2).sum(1)
    return normal, slide, cost


def binding_candidates(body, column: int, top: int = 3, min_weight: float = 0.05) -> list:
    """Bindings a marker may get (:func:`refit_binding`): -1 (the body's skinning) and each of its ``top`` most
    weighted bones (the model's skinning weights, :attr:`MarkerBody.skin_weights`) that weighs at least
    ``min_weight``, as a rigid binding (:meth:`MarkerBody.with_rigid`).

    Returns
    -------
    list of int
        ``[-1, bone, ...]`` (indices into the reduced tree), without the marker's current rigid bone.
    """
    w = body.skin_weights[int(column)]                                            # (Jr,)
    order = torch.argsort(w, descending=True)[:int(top)].tolist()
    current = int(body.rigid_bone[int(column)])
    return [-1] + [int(b) for b in order if float(w[b]) >= min_weight and int(b) != current]


def refit_binding(body, rest_verts, rest_joints, rot, transl, obs, columns, normal, slide, *, top: int = 3,
                  min_weight: float = 0.05, **placement):
    r"""Placement *and* skinning of some markers, chosen on their observations in frames of known pose.

    For every marker of ``columns`` and every binding of :func:`binding_candidates` (the body's skinning, or rigid
    with one of the bones the model's skin gives it), the placement is fitted by :func:`refit_placement`; the binding
    with the lowest placement objective is kept. Each candidate has the same three placement unknowns, so the
    objectives compare like for like. A marker's binding moves only its own prediction.

    Parameters
    ----------
    body, rest_verts, rest_joints, rot, transl, obs, columns, normal, slide
        As :func:`refit_placement`.
    top, min_weight : int, float
        The candidates (:func:`binding_candidates`).
    **placement
        ``offset, offset_std, slide_std, noise, sigma`` (and ``iterations``) of :func:`refit_placement`.

    Returns
    -------
    body : MarkerBody
        ``body`` with the chosen rigid bindings (:meth:`MarkerBody.with_rigid`; ``body`` itself when none is chosen).
    normal : (M,) float tensor
    slide : (M, 2) float tensor
        The placements, ``columns`` re-estimated with their chosen binding.
    bones : (H,) int64 tensor
        The chosen binding of each of ``columns`` (-1: the body's skinning).
    """
    cols = [int(c) for c in columns]
    normal, slide = normal.detach().clone(), slide.detach().clone()
    chosen = []
    for c in cols:
        best = None
        for b in binding_candidates(body, c, top, min_weight):
            cand = body if b < 0 else body.with_rigid([c], [b])
            n, s, cost = refit_placement(cand, rest_verts, rest_joints, rot, transl, obs, [c], normal, slide,
                                         return_cost=True, **placement)
            if best is None or float(cost[0]) < best[0]:
                best = (float(cost[0]), b, n[c], s[c])
        chosen.append(best[1])
        normal[c], slide[c] = best[2], best[3]
    bones = torch.as_tensor(chosen, dtype=torch.long)
    bound = [(c, b) for c, b in zip(cols, chosen) if b >= 0]
    out = body.with_rigid([c for c, _ in bound], [b for _, b in bound]) if bound else body
    return out, normal, slide, bones

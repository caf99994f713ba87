r"""Least-squares problems as residual blocks over named parameter blocks.

A :class:`Problem` holds

* **parameter blocks** (:class:`Block`): *shared* blocks (body shape, marker placement, model
  weights) and *per-frame* blocks (pose and translation of every frame, leading dimension ``T``);
* **residual blocks** (:class:`Residual`), each a function of the blocks with a robust loss
  (:class:`~shellfit.fitting.engine.robust.Robust`) and a weight:

  - ``kind="frame"``: ``fn(p, data) -> (T, G, k)``, evaluated on all frames at once (batched);
    frame ``t``'s residuals depend on the per-frame blocks of frame ``t`` and the shared blocks;
  - ``kind="pair"``: ``fn(p_cur, p_prev, data) -> (T - 1, G, k)``, coupling frames ``t`` and
    ``t - 1`` (temporal terms), ``p_cur``/``p_prev`` holding frames ``1..T-1`` / ``0..T-2``;
  - ``kind="shared"``: ``fn(p) -> (G, k)``, shared blocks only (priors).

The objective is ``F = sum_b weight_b sum_g rho_b(|r_bg|^2)``. Its Gauss-Newton / IRLS linearisation
(:meth:`Problem.linearize`) has the *block-arrow* structure of bundle adjustment: a block-diagonal
(block-tridiagonal with pair residuals) per-frame part ``H_ff``, a shared part ``H_ss`` and the
coupling ``H_fs`` (:mod:`shellfit.fitting.engine.linear` solves it through the Schur complement of
the shared block).

Jacobians are taken by forward-mode autograd with ``torch.func.jacfwd``, ``vmap``-ed over frames,
with respect to an update ``delta`` at 0 of every free block, ``x -> retract(x, delta)``
(``x + delta`` by default; a block on a manifold, e.g. rotations, supplies its own retraction).
A frame residual may instead supply an analytic ``jacobian``. Nothing uses finite differences.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

import torch
from torch.func import jacfwd, vmap

from shellfit.fitting.engine.robust import SQUARED, Robust

__all__ = ["Block", "Residual", "Problem", "Linearization"]

_KINDS = ("frame", "pair", "shared")


@dataclass
class Block:
    """A named parameter block.

    Attributes
    ----------
    value : float tensor
        Shared: any shape. Per-frame: ``(T, ...)``.
    per_frame : bool
    lower, upper : float, tensor broadcastable to ``value``, or None
        Box bounds, enforced by projection after every step (additive blocks only).
    retract : callable(value, delta) -> value or None
        Update rule for a step ``delta`` (same shape as ``value``); None: ``value + delta``.
    max_step : float or None
        Trust radius of a per-frame block: a frame's step is scaled down so that no row (last
        dimension) of it is longer than ``max_step`` (e.g. radians per joint for axis-angle
        rotations); a projection like the bounds, so the gain ratio uses the step taken. On a
        retracted block the tangent step ``delta`` is scaled before the retraction.
    """

    value: torch.Tensor
    per_frame: bool = False
    lower: object = None
    upper: object = None
    retract: Callable | None = None
    max_step: float | None = None

    def __post_init__(self):
        if not isinstance(self.value, torch.Tensor) or not self.value.is_floating_point():
            raise ValueError(f"value: expected a float tensor, got {type(self.value).__name__}")
        if self.per_frame and self.value.dim() < 1:
            raise ValueError("value: a per-frame block needs a leading frame dimension")
        if self.retract is not None and (self.lower is not None or self.upper is not None):
            raise ValueError("lower/upper: bounds need an additive block (retract None)")
        if self.max_step is not None and (not self.per_frame or self.value.dim() < 2 or not float(self.max_step) > 0):
            raise ValueError(f"max_step: expected a positive number on a per-frame block of shape "
                             f"(T, ..., k), got {self.max_step!r} on shape {tuple(self.value.shape)}")

    @property
    def size(self) -> int:
        """Unknowns of the block (of one frame for a per-frame block)."""
        return self.value[0].numel() if self.per_frame else self.value.numel()

    def update(self, value: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """``retract(value, delta)`` (``value + delta``), not projected: Jacobians are taken through it,
        so that an unknown at its bound keeps its derivative."""
        return value + delta if self.retract is None else self.retract(value, delta)

    def scale_step(self, delta: torch.Tensor) -> torch.Tensor:
        """``delta`` with every frame's step scaled so that no row is longer than ``max_step`` (unchanged
        without ``max_step``)."""
        if self.max_step is None:
            return delta
        longest = delta.norm(dim=-1).reshape(delta.shape[0], -1).amax(-1)                  # (T,)
        f = torch.clamp(float(self.max_step) / longest.clamp_min(1e-300), max=1.0)
        return delta * f.reshape(-1, *[1] * (delta.dim() - 1))

    def apply(self, value: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """``retract(value, delta)`` projected onto the box (``delta`` first scaled to ``max_step``)."""
        out = self.update(value, self.scale_step(delta))
        if self.lower is not None or self.upper is not None:
            lo = None if self.lower is None else torch.as_tensor(self.lower, dtype=out.dtype)
            hi = None if self.upper is None else torch.as_tensor(self.upper, dtype=out.dtype)
            out = torch.clamp(out, lo, hi)
        return out


@dataclass
class Residual:
    """A residual block (see the module docstring for ``kind`` and the signature of ``fn``).

    Attributes
    ----------
    fn : callable
    kind : {"frame", "pair", "shared"}
    loss : Robust
    weight : float
        Non-negative multiplier of the block's objective.
    data : mapping str -> tensor
        Per-frame data (leading ``T``; ``T - 1`` for pair residuals), passed sliced to ``fn``.
    jacobian : callable or None
        Analytic Jacobian with respect to the block updates (missing blocks: zero); None: autograd.
        Frame residuals: ``jacobian(p, data) -> (r (T, G, k), {block: (T, G k, n_block)})``; pair
        residuals (per-frame blocks only): ``jacobian(p_cur, p_prev, data) -> (r, {block: (J_cur, J_prev)})``,
        or ``(r, {"diagonal": (d_cur, d_prev)})`` with ``(T - 1, nf)`` diagonals when ``r (T - 1, nf, 1)``
        is a diagonal map of the concatenated free per-frame blocks (temporal differences); likewise
        a frame residual ``r (T, nf, 1)`` may return ``{"diagonal": d (T, nf)}`` (priors). Shared
        residuals: ``jacobian(p) -> (r (G, k), {block: (G k, n_block)})`` over shared blocks, or
        ``(r, {"normal": (H (ns, ns), g (ns,))})`` over the concatenated free shared blocks. A frame
        residual with the squared loss may instead return its Gauss-Newton model directly,
        ``(r, {"normal": (H (T, nf, nf), g (T, nf))})`` over the concatenated free per-frame blocks
        (no free shared block), meaning ``|r(x + d)|^2 ~ |r(x)|^2 + 2 g.d + d^T H d`` (``H = J^T J``,
        ``g = J^T r`` for a true residual): an energy ``E`` enters as ``r = sqrt(E)`` with a model
        of its Hessian, e.g. ``J^T (d^2 E) J / 2`` through a layer's Jacobian ``J``.
    group_weight : str or None
        Name of an entry of ``data`` holding non-negative per-group weights of the same leading
        shape as the residual's groups (``(T, G)`` for a frame residual): the block's objective is
        then ``weight sum_g group_weight_g rho(|r_g|^2)`` (per-point weights that differ between
        frames, zero for padding). None: every group weighs 1.
    """

    fn: Callable
    kind: str = "frame"
    loss: Robust = SQUARED
    weight: float = 1.0
    data: Mapping = field(default_factory=dict)
    jacobian: Callable | None = None
    group_weight: str | None = None

    def __post_init__(self):
        if self.kind not in _KINDS:
            raise ValueError(f"kind: expected one of {_KINDS}, got {self.kind!r}")
        if not float(self.weight) >= 0:
            raise ValueError(f"weight: expected >= 0, got {self.weight!r}")
        if self.group_weight is not None and self.group_weight not in self.data:
            raise ValueError(f"group_weight: {self.group_weight!r} is not an entry of data")

    def group_weights(self, s: torch.Tensor):
        """``weight`` times the per-group weights (broadcast to the squared norms ``s``)."""
        if self.group_weight is None:
            return self.weight
        gw = self.data[self.group_weight]
        if gw.shape != s.shape:
            raise ValueError(f"group_weight: expected shape {tuple(s.shape)}, got {tuple(gw.shape)}")
        return self.weight * gw


@dataclass
class Linearization:
    """IRLS / Gauss-Newton system at a point (``g`` is half the gradient of ``F``).

    Attributes
    ----------
    cost : () tensor, or (T,) per frame when the problem is frame-separable
    terms : dict str -> float
    Hff : (T, nf, nf) or None
    Hoff : (T - 1, nf, nf) or None
        Block ``(t + 1, t)`` of the per-frame part (pair residuals).
    Hfs : (T, nf, ns) or None
    Hss : (ns, ns) or None
    gf : (T, nf) or None
    gs : (ns,) or None
    """

    cost: torch.Tensor
    terms: dict
    Hff: torch.Tensor | None = None
    Hoff: torch.Tensor | None = None
    Hfs: torch.Tensor | None = None
    Hss: torch.Tensor | None = None
    gf: torch.Tensor | None = None
    gs: torch.Tensor | None = None


def _flat_jac(jac, lead: int) -> torch.Tensor:
    """Concatenate Jacobian leaves ``(lead dims..., m, *shape)`` to ``(..., m, n)``."""
    return torch.cat([j.reshape(*j.shape[:lead + 1], -1) for j in jac], -1)


class Problem:
    """Residual blocks over named parameter blocks (see the module docstring).

    Parameters
    ----------
    blocks : mapping str -> Block
    residuals : mapping str -> Residual
    """

    def __init__(self, blocks: Mapping[str, Block], residuals: Mapping[str, Residual]):
        if not blocks:
            raise ValueError("blocks: expected at least one Block")
        if not residuals:
            raise ValueError("residuals: expected at least one Residual")
        self.blocks, self.residuals = dict(blocks), dict(residuals)
        T = {b.value.shape[0] for b in self.blocks.values() if b.per_frame}
        if len(T) > 1:
            raise ValueError(f"blocks: per-frame blocks disagree on the number of frames {sorted(T)}")
        self.num_frames = T.pop() if T else 0
        for name, r in self.residuals.items():
            if r.kind != "shared" and not self.num_frames:
                raise ValueError(f"residuals: {name!r} is a {r.kind} residual but no block is per-frame")
            if r.kind == "pair" and self.num_frames < 2:
                raise ValueError(f"residuals: pair residual {name!r} needs >= 2 frames")

    # ------------------------------------------------------------------ values
    def values(self) -> dict:
        """Copies of the current block values."""
        return {k: b.value.detach().clone() for k, b in self.blocks.items()}

    def split(self, free):
        """Free per-frame and free shared block names (in block order)."""
        free = list(self.blocks) if free is None else list(free)
        unknown = set(free) - set(self.blocks)
        if unknown:
            raise ValueError(f"free: unknown block(s) {sorted(unknown)}; blocks are {sorted(self.blocks)}")
        ff = [k for k in self.blocks if k in free and self.blocks[k].per_frame]
        fs = [k for k in self.blocks if k in free and not self.blocks[k].per_frame]
        return ff, fs

    def separable(self, free) -> bool:
        """True when frames decouple: no free shared block and no pair residual."""
        ff, fs = self.split(free)
        return not fs and not any(r.kind == "pair" for r in self.residuals.values())

    def step(self, values: dict, free, dxf: torch.Tensor | None, dxs: torch.Tensor | None) -> dict:
        """Values after the step (per-frame ``dxf (T, nf)``, shared ``dxs (ns,)``)."""
        ff, fs = self.split(free)
        out = dict(values)
        o = 0
        for k in ff:
            b = self.blocks[k]
            n = b.size
            out[k] = b.apply(values[k], dxf[:, o:o + n].reshape(values[k].shape))
            o += n
        o = 0
        for k in fs:
            b = self.blocks[k]
            n = b.size
            out[k] = b.apply(values[k], dxs[o:o + n].reshape(values[k].shape))
            o += n
        return out

    def flat_delta(self, old: dict, new: dict, free, dxf, dxs):
        """The step actually taken (bounds projected) in the update coordinates."""
        ff, fs = self.split(free)

        def diff(keys, dx, lead):
            if dx is None:
                return None
            parts, o = [], 0
            for k in keys:
                b = self.blocks[k]
                n = b.size
                if b.retract is None:
                    parts.append((new[k] - old[k]).reshape(*new[k].shape[:lead], -1))
                elif b.max_step is not None:          # the scaled tangent step (per-frame blocks only)
                    d = dx[..., o:o + n].reshape(old[k].shape)
                    parts.append(b.scale_step(d).reshape(*new[k].shape[:lead], -1))
                else:
                    parts.append(dx[..., o:o + n])
                o += n
            return torch.cat(parts, -1)
        return diff(ff, dxf, 1), diff(fs, dxs, 0)

    def flat_bounds(self, values: dict, keys):
        """Lower and upper bounds ``(n,)`` of the concatenated shared blocks ``keys`` (+-inf where none)."""
        lo, hi = [], []
        for k in keys:
            b, v = self.blocks[k], values[k]
            lo.append(torch.full_like(v, -torch.inf) if b.lower is None
                      else torch.as_tensor(b.lower, dtype=v.dtype).expand_as(v))
            hi.append(torch.full_like(v, torch.inf) if b.upper is None
                      else torch.as_tensor(b.upper, dtype=v.dtype).expand_as(v))
        return torch.cat([x.reshape(-1) for x in lo]), torch.cat([x.reshape(-1) for x in hi])

    def active_bounds(self, values: dict, free, gf, gs):
        """Unknowns held at their bound in the next step (active set of a projected Newton step,
        Bertsekas 1982): at the lower bound with a gradient pushing below it, or at the upper bound
        with one pushing above it. Returns ``(mask_f (T, nf) or None, mask_s (ns,) or None)``, or
        ``(None, None)`` when no free block has bounds."""
        ff, fs = self.split(free)
        if not any(self.blocks[k].lower is not None or self.blocks[k].upper is not None for k in ff + fs):
            return None, None

        def at(k, bound, lead, cmp):
            v = values[k]
            m = torch.zeros_like(v, dtype=torch.bool) if bound is None else cmp(v, torch.as_tensor(bound, dtype=v.dtype))
            return m.reshape(*v.shape[:lead], -1)

        def masks(keys, g, lead):
            if g is None:
                return None
            lo = torch.cat([at(k, self.blocks[k].lower, lead, torch.le) for k in keys], -1)
            hi = torch.cat([at(k, self.blocks[k].upper, lead, torch.ge) for k in keys], -1)
            return (lo & (g > 0)) | (hi & (g < 0))
        return masks(ff, gf, 1), masks(fs, gs, 0)

    # ------------------------------------------------------------------ evaluation
    def _inputs(self, values: dict):
        pf = {k: v for k, v in values.items() if self.blocks[k].per_frame}
        ps = {k: v for k, v in values.items() if not self.blocks[k].per_frame}
        return pf, ps

    def residual_values(self, values: dict) -> dict:
        """Residuals ``(T, G, k)`` / ``(T - 1, G, k)`` / ``(G, k)`` of every block (no gradient)."""
        pf, ps = self._inputs(values)
        out = {}
        with torch.no_grad():
            for name, r in self.residuals.items():
                if r.weight == 0:
                    continue
                if r.kind == "frame":
                    out[name] = r.fn({**pf, **ps}, dict(r.data))
                elif r.kind == "pair":
                    cur = {**{k: v[1:] for k, v in pf.items()}, **ps}
                    prev = {**{k: v[:-1] for k, v in pf.items()}, **ps}
                    out[name] = r.fn(cur, prev, dict(r.data))
                else:
                    out[name] = r.fn(ps)
        return out

    def cost(self, values: dict, per_frame: bool = False):
        """Objective ``F`` (``per_frame``: ``(T,)`` costs of a separable problem) and per-term floats."""
        terms, total = {}, None
        for name, res in self.residual_values(values).items():
            r = self.residuals[name]
            sq = _sq(res)
            c = r.group_weights(sq) * r.loss.rho(sq, _sign(r, res))
            c = c.reshape(c.shape[0], -1).sum(1) if (per_frame and r.kind == "frame") else c.sum()
            terms[name] = float(c.sum())
            total = c if total is None else total + c
        return total, terms

    # ------------------------------------------------------------------ linearisation
    def linearize(self, values: dict, free=None, per_frame: bool = False) -> Linearization:
        """IRLS / Gauss-Newton system at ``values`` over the ``free`` blocks (None: all)."""
        ff, fs = self.split(free)
        T = self.num_frames
        nf = sum(self.blocks[k].size for k in ff)
        ns = sum(self.blocks[k].size for k in fs)
        dt = next(iter(values.values())).dtype
        Hff = torch.zeros(T, nf, nf, dtype=dt) if ff else None
        gf = torch.zeros(T, nf, dtype=dt) if ff else None
        Hfs = torch.zeros(T, nf, ns, dtype=dt) if ff and fs else None
        Hss = torch.zeros(ns, ns, dtype=dt) if fs else None
        gs = torch.zeros(ns, dtype=dt) if fs else None
        Hoff = None
        total, terms = None, {}
        for name, r in self.residuals.items():
            if r.weight == 0:
                continue
            if r.kind == "frame":
                res, Jf, Js = self._jac_frame(r, values, ff, fs)
            elif r.kind == "pair":
                res, Jf, Js = self._jac_pair(r, values, ff, fs)
            else:
                res, Jf, Js = self._jac_shared(r, values, fs)
            s = _sq(res)                                                   # (..., G)
            sign = _sign(r, res)
            c = r.group_weights(s) * r.loss.rho(s, sign)
            c = c.reshape(c.shape[0], -1).sum(1) if (per_frame and r.kind == "frame") else c.sum()
            terms[name] = float(c.sum())
            total = c if total is None else total + c
            w = (r.group_weights(s) * r.loss.weight(s, sign)).repeat_interleave(res.shape[-1], -1)   # (..., G k)
            w = w.reshape(*res.shape[:-2], -1) if r.kind != "shared" else w.reshape(-1)
            e = res.reshape(w.shape)
            if r.kind == "frame" and isinstance(Jf, tuple) and Jf[0] == "normal":   # supplied model
                if r.loss.kind != "squared":
                    raise ValueError(f"jacobian: residual {name!r} supplies a Gauss-Newton model and needs the "
                                     f"squared loss, got {r.loss.kind!r}")
                if fs:
                    raise ValueError(f"jacobian: residual {name!r} supplies a per-frame Gauss-Newton model; "
                                     f"free shared blocks {fs} are not supported with it")
                Hff += r.weight * Jf[1]
                gf += r.weight * Jf[2]
            elif r.kind == "frame" and isinstance(Jf, tuple):             # diagonal Jacobian (T, nf)
                d = Jf[1]
                if d.shape[-1] != e.shape[-1]:
                    raise ValueError(f"jacobian: a diagonal frame Jacobian needs {d.shape[-1]} residuals per frame, "
                                     f"got {e.shape[-1]}")
                Hff += torch.diag_embed(w * d * d)
                gf += w * d * e
            elif r.kind == "frame":
                if Jf is not None:
                    WJ = Jf * w[..., None]
                    Hff += WJ.transpose(1, 2) @ Jf
                    gf += (WJ.transpose(1, 2) @ e[..., None])[..., 0]
                    if Js is not None:
                        Hfs += WJ.transpose(1, 2) @ Js
                if Js is not None:
                    WJs = Js * w[..., None]
                    Hss += (WJs.transpose(1, 2) @ Js).sum(0)
                    gs += (WJs.transpose(1, 2) @ e[..., None])[..., 0].sum(0)
            elif r.kind == "pair":
                Hoff = self._add_pair(Hff, Hoff, Hfs, Hss, gf, gs, Jf, Js, w, e, nf, dt)
            elif isinstance(Jf, tuple) and Jf[0] == "normal":                    # supplied shared model
                if r.loss.kind != "squared":
                    raise ValueError(f"jacobian: residual {name!r} supplies a Gauss-Newton model and needs the "
                                     f"squared loss, got {r.loss.kind!r}")
                Hss += r.weight * Jf[1]
                gs += r.weight * Jf[2]
            elif Js is not None:
                WJs = Js * w[:, None]
                Hss += WJs.T @ Js
                gs += WJs.T @ e
        if total is None:
            raise ValueError("residuals: every residual has weight 0")
        return Linearization(total, terms, Hff, Hoff, Hfs, Hss, gf, gs)

    @staticmethod
    def _add_pair(Hff, Hoff, Hfs, Hss, gf, gs, Jf, Js, w, e, nf, dt):
        T1 = e.shape[0]
        if Jf is not None and Jf[0] == "diagonal":
            dc, dp = Jf[1], Jf[2]                                          # (T - 1, nf)
            if dc.shape[-1] != nf or e.shape[-1] != nf:
                raise ValueError(f"jacobian: a diagonal pair Jacobian needs {nf} residuals per pair, got {e.shape[-1]}")
            Hff[1:] += torch.diag_embed(w * dc * dc)
            Hff[:-1] += torch.diag_embed(w * dp * dp)
            Hoff = torch.diag_embed(w * dc * dp) if Hoff is None else Hoff + torch.diag_embed(w * dc * dp)
            gf[1:] += w * dc * e
            gf[:-1] += w * dp * e
            return Hoff
        if Jf is not None:
            Jc, Jp = Jf
            WJc, WJp = Jc * w[..., None], Jp * w[..., None]
            Hff[1:] += WJc.transpose(1, 2) @ Jc
            Hff[:-1] += WJp.transpose(1, 2) @ Jp
            if Hoff is None:
                Hoff = torch.zeros(T1, nf, nf, dtype=dt)
            Hoff += WJc.transpose(1, 2) @ Jp
            gf[1:] += (WJc.transpose(1, 2) @ e[..., None])[..., 0]
            gf[:-1] += (WJp.transpose(1, 2) @ e[..., None])[..., 0]
            if Js is not None:
                Hfs[1:] += WJc.transpose(1, 2) @ Js
                Hfs[:-1] += WJp.transpose(1, 2) @ Js
        if Js is not None:
            WJs = Js * w[..., None]
            Hss += (WJs.transpose(1, 2) @ Js).sum(0)
            gs += (WJs.transpose(1, 2) @ e[..., None])[..., 0].sum(0)
        return Hoff

    def _zeros(self, keys, values, lead):
        return tuple(torch.zeros_like(values[k][0] if lead else values[k]) for k in keys)

    def _jac_frame(self, r: Residual, values, ff, fs):
        pf, ps = self._inputs(values)
        if r.jacobian is not None:
            res, jac = r.jacobian({**pf, **ps}, dict(r.data))
            T, m = res.shape[0], res[0].numel()
            if "diagonal" in jac:
                return res, ("diagonal", jac["diagonal"]), None
            if "normal" in jac:
                return res, ("normal",) + tuple(jac["normal"]), None
            z = res.new_zeros

            def cat(keys):
                return torch.cat([jac[k].reshape(T, m, -1) if k in jac else z(T, m, self.blocks[k].size)
                                  for k in keys], -1) if keys else None
            return res, cat(ff), cat(fs)
        fixed_f = {k: v for k, v in pf.items() if k not in ff}
        fixed_s = {k: v for k, v in ps.items() if k not in fs}
        xf = tuple(pf[k] for k in ff)
        xs = tuple(ps[k] for k in fs)
        blocks = self.blocks

        def single(d, xf1, fix1, data1):
            df, ds = d[:len(ff)], d[len(ff):]
            p = dict(fixed_s)
            p.update({k: blocks[k].update(x, dd) for k, x, dd in zip(fs, xs, ds)})
            p.update({k: v[None] for k, v in fix1.items()})
            p.update({k: blocks[k].update(x, dd)[None] for k, x, dd in zip(ff, xf1, df)})
            out = r.fn(p, {k: v[None] for k, v in data1.items()})[0]
            return out.reshape(-1), out

        d0 = tuple(torch.zeros_like(x[0]) for x in xf) + self._zeros(fs, values, False)
        jac, res = vmap(jacfwd(single, has_aux=True), in_dims=(None, 0, 0, 0))(d0, xf, fixed_f, dict(r.data))
        Jf = _flat_jac(jac[:len(ff)], 1) if ff else None
        Js = _flat_jac(jac[len(ff):], 1) if fs else None
        return res, Jf, Js

    def _jac_pair(self, r: Residual, values, ff, fs):
        pf, ps = self._inputs(values)
        if r.jacobian is not None:
            cur = {**{k: v[1:] for k, v in pf.items()}, **ps}
            prev = {**{k: v[:-1] for k, v in pf.items()}, **ps}
            res, jac = r.jacobian(cur, prev, dict(r.data))
            T1, m = res.shape[0], res[0].numel()
            if "diagonal" in jac:
                return res, ("diagonal",) + tuple(jac["diagonal"]), None

            def cat(i):
                return torch.cat([jac[k][i].reshape(T1, m, -1) if k in jac else res.new_zeros(T1, m, self.blocks[k].size)
                                  for k in ff], -1)
            Js = torch.cat([res.new_zeros(T1, m, self.blocks[k].size) for k in fs], -1) if fs else None
            return res, ((cat(0), cat(1)) if ff else None), Js
        fixed_s = {k: v for k, v in ps.items() if k not in fs}
        xs = tuple(ps[k] for k in fs)
        cur = {k: v[1:] for k, v in pf.items()}
        prev = {k: v[:-1] for k, v in pf.items()}
        blocks = self.blocks

        def frame_dict(x1, d):
            return {k: (blocks[k].update(v, d[k]) if k in d else v)[None] for k, v in x1.items()}

        n = len(ff)

        def single(d, c1, p1, data1):
            dc, dp, ds = d[:n], d[n:2 * n], d[2 * n:]
            sh = dict(fixed_s)
            sh.update({k: blocks[k].update(x, dd) for k, x, dd in zip(fs, xs, ds)})
            pc = {**frame_dict(c1, dict(zip(ff, dc))), **sh}
            pp = {**frame_dict(p1, dict(zip(ff, dp))), **sh}
            out = r.fn(pc, pp, {k: v[None] for k, v in data1.items()})[0]
            return out.reshape(-1), out

        d0 = tuple(torch.zeros_like(pf[k][0]) for k in ff)
        d0 = d0 + d0 + self._zeros(fs, values, False)
        jac, res = vmap(jacfwd(single, has_aux=True), in_dims=(None, 0, 0, 0))(d0, cur, prev, dict(r.data))
        Jf = (_flat_jac(jac[:n], 1), _flat_jac(jac[n:2 * n], 1)) if ff else None
        Js = _flat_jac(jac[2 * n:], 1) if fs else None
        return res, Jf, Js

    def _jac_shared(self, r: Residual, values, fs):
        _, ps = self._inputs(values)
        if r.jacobian is not None:
            res, jac = r.jacobian(ps)
            if "normal" in jac:
                return res, ("normal",) + tuple(jac["normal"]), None
            m = res.numel()
            Js = torch.cat([jac[k].reshape(m, -1) if k in jac else res.new_zeros(m, self.blocks[k].size)
                            for k in fs], -1) if fs else None
            return res, None, Js
        fixed_s = {k: v for k, v in ps.items() if k not in fs}
        xs = tuple(ps[k] for k in fs)
        blocks = self.blocks

        def f(ds):
            p = dict(fixed_s)
            p.update({k: blocks[k].update(x, d) for k, x, d in zip(fs, xs, ds)})
            out = r.fn(p)
            return out.reshape(-1), out

        if not fs:
            with torch.no_grad():
                return r.fn(ps), None, None
        jac, res = jacfwd(f, has_aux=True)(self._zeros(fs, values, False))
        return res, None, _flat_jac(jac, 0)


def _sign(r: Residual, res: torch.Tensor):
    """The signed scalar residuals ``(..., G)`` of a block with a signed loss (None otherwise)."""
    if not r.loss.signed:
        return None
    if res.shape[-1] != 1:
        raise ValueError(f"loss: a signed loss needs scalar residual groups (last dimension 1), got {tuple(res.shape)}")
    return res[..., 0]


def _sq(res: torch.Tensor) -> torch.Tensor:
    """Squared norms over the last dimension."""
    return (res * res).sum(-1)

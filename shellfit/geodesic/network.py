"""Energies that are weighted sums of shell energies between shapes.

Every variational problem of the time-discrete geodesic calculus is of the form

.. math:: E(x) = \\sum_{(a, b, w)} w \\, W[y_a, y_b]

over a list of shapes ``y`` made of free shapes ``x`` (the unknowns) followed by fixed shapes:
the discrete path energy (``K W[s_{k-1}, s_k]`` along a chain), the elastic average
(``a_i W[s_i, s]``), the geodesic spider of the Fréchet mean. :class:`ShellNetwork` evaluates
such an energy, its gradient and its exact sparse Hessian (block structure given by the edges).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from ..shell import DiscreteShell

__all__ = ["ShellNetwork", "Edge"]


@dataclass(frozen=True)
class Edge:
    """One term ``weight * W[y[ref], y[deformed]]`` (indices into free-then-fixed shapes)."""

    ref: int
    deformed: int
    weight: float


class ShellNetwork:
    """Weighted sum of shell energies between free and fixed shapes.

    Parameters
    ----------
    shell : DiscreteShell
    fixed : (M, V, 3) float tensor
        Fixed shapes, indexed ``num_free .. num_free + M - 1`` in the edges.
    num_free : int
    edges : list of Edge or (ref, deformed, weight) tuples

    Examples
    --------
    >>> from shellfit.geodesic import ShellNetwork
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> net = ShellNetwork(shell, end[None], 1, [(1, 0, 2.0)])  # 2 W[end, x]
    >>> e, g = net.energy_grad(end[None])
    >>> e, float(g.abs().max()) < 1e-12, net.hessian(end[None]).shape
    (0.0, True, (126, 126))
    """

    def __init__(self, shell: DiscreteShell, fixed: torch.Tensor, num_free: int, edges):
        self.shell = shell
        self.fixed = fixed
        self.num_free = int(num_free)
        self.edges = [e if isinstance(e, Edge) else Edge(int(e[0]), int(e[1]), float(e[2])) for e in edges]
        n_all = self.num_free + (0 if fixed is None else fixed.shape[0])
        for e in self.edges:
            if not (0 <= e.ref < n_all and 0 <= e.deformed < n_all) or e.ref == e.deformed:
                raise ValueError(f"edges: invalid edge {e} for {n_all} shapes")
        self.nv = shell.num_verts
        self._ia = torch.tensor([e.ref for e in self.edges], dtype=torch.long)
        self._ib = torch.tensor([e.deformed for e in self.edges], dtype=torch.long)
        self._w = torch.tensor([e.weight for e in self.edges], dtype=torch.float64)

    @property
    def num_dofs(self) -> int:
        return 3 * self.nv * self.num_free

    def shapes(self, x: torch.Tensor) -> torch.Tensor:
        """All shapes ``(num_free + M, V, 3)`` for free shapes ``x (num_free, V, 3)``."""
        if self.fixed is None or self.fixed.shape[0] == 0:
            return x
        return torch.cat([x, self.fixed.to(dtype=x.dtype, device=x.device)], 0)

    def energy(self, x: torch.Tensor) -> float:
        y = self.shapes(x)
        parts = self.shell.energy_parts(y[self._ia], y[self._ib])["total"]
        return float((parts * self._w.to(parts)).sum())

    def energy_terms(self, x: torch.Tensor) -> torch.Tensor:
        """Unweighted ``W`` of every edge, ``(num_edges,)``."""
        y = self.shapes(x)
        return self.shell.energy_parts(y[self._ia], y[self._ib])["total"]

    def energy_grad(self, x: torch.Tensor):
        """Energy (float) and gradient ``(num_free, V, 3)``."""
        y = self.shapes(x)
        e, (gr, gd) = self.shell.energy_and_grad(y[self._ia], y[self._ib], "both")
        w = self._w.to(e)
        g = torch.zeros_like(y)
        g.index_add_(0, self._ia.to(g.device), gr * w[:, None, None])
        g.index_add_(0, self._ib.to(g.device), gd * w[:, None, None])
        return float((e * w).sum()), g[: self.num_free]

    def _block_plan(self):
        """Which element-Hessian blocks go where (built once per network): for each block type
        the edges needing it and the instance (diagonal block or coupling) they add to."""
        if getattr(self, "_plan", None) is not None:
            return self._plan
        nf = self.num_free
        pairs, plan = {}, {"rr": ([], []), "dd": ([], []), "rd": ([], [])}
        for k, e in enumerate(self.edges):
            a, b = e.ref, e.deformed
            if a < nf:
                plan["rr"][0].append(k), plan["rr"][1].append(a)
            if b < nf:
                plan["dd"][0].append(k), plan["dd"][1].append(b)
            if a < nf and b < nf:
                if (b, a) in pairs:  # stored as the transpose of the (b, a) coupling
                    plan.setdefault("dr", ([], []))
                    plan["dr"][0].append(k), plan["dr"][1].append(nf + pairs[(b, a)])
                    continue
                pairs.setdefault((a, b), len(pairs))
                plan["rd"][0].append(k), plan["rd"][1].append(nf + pairs[(a, b)])
        couplings = sorted(pairs, key=pairs.get)
        self._plan = ({blk: (torch.tensor(ks, dtype=torch.long), torch.tensor(ins, dtype=torch.long))
                       for blk, (ks, ins) in plan.items() if ks}, _multi_pattern(self.shell, nf, couplings))
        return self._plan

    def _diagonal_terms(self):
        """Per free shape ``i``: the edges where it is the deformed shape (their references and
        weights) and where it is the reference (their deformed shapes and weights), built once."""
        if getattr(self, "_diag", None) is None:
            diag = []
            for i in range(self.num_free):
                dd = [(e.ref, e.weight) for e in self.edges if e.deformed == i]
                rr = [(e.deformed, e.weight) for e in self.edges if e.ref == i]
                diag.append((torch.tensor([a for a, _ in dd], dtype=torch.long),
                             torch.tensor([w for _, w in dd], dtype=torch.float64),
                             torch.tensor([b for b, _ in rr], dtype=torch.long),
                             torch.tensor([w for _, w in rr], dtype=torch.float64)))
            self._diag = diag
        return self._diag

    def hessian(self, x: torch.Tensor, projection: str | None = None) -> sp.csr_matrix:
        """Exact (or element-wise projected) Hessian ``(3 V num_free)^2`` (dof order: shape, vertex,
        coordinate).

        All element Hessians of one block type (``d2/dS2``, ``d2/dS~2``, mixed) are evaluated in
        one batched kernel call over the edges and summed into a cached block pattern.

        Parameters
        ----------
        x : (num_free, V, 3) float tensor
        projection : {None, "clamp", "abs"}
            ``None``: the exact Hessian. Otherwise every element's Hessian with respect to the free
            shapes it touches (a face or hinge of one energy term; ``3c x 3c`` for one free side,
            ``6c x 6c`` jointly over reference and deformed when both are free) is replaced by its
            positive semi-definite projection ``Q max(L, 0) Q^T`` ("clamp") or ``Q |L| Q^T``
            ("abs"). The sum is positive semi-definite with the rigid motions of every shape in its
            null space (projected Newton; Teran et al. 2005, Chen et al. 2024).
        """
        from ..shell.discrete_shell import batched_element_hessians

        y = self.shapes(x)
        plan, mp = self._block_plan()
        if projection is not None:
            if projection not in ("clamp", "abs"):
                raise ValueError(f"projection: expected None, 'clamp' or 'abs', got {projection!r}")
            return mp.assemble(self._projected_contributions(y, plan, projection), dtype=y.dtype, device=y.device)
        if y.device.type == "cpu":
            # one assembly per diagonal block (DiscreteShell.hessian_sum: all terms of a free shape
            # in one pass over the elements) and one per coupling term (the native kernels write
            # CSR values directly): no (3, 3, k, k, E, N) element tensors
            tperm = mp.transpose_perm.numpy()
            vals = np.empty((mp.num_instances, mp.pattern.nnz))
            for i, (ra, rw, db, dw) in enumerate(self._diagonal_terms()):
                vals[i] = self.shell.hessian_sum(y[i], y[ra], rw, y[db], dw).data
            vals[self.num_free:] = 0.0
            for blk in ("rd", "dr"):
                if blk not in plan:
                    continue
                for k, i in zip(plan[blk][0].tolist(), plan[blk][1].tolist()):
                    e = self.edges[k]
                    v = self.shell.hessian(y[e.ref], y[e.deformed], "rd").data
                    vals[i] += e.weight * (v[tperm] if blk == "dr" else v)  # "dr": transpose of the (b, a) coupling
            return mp.matrix(vals)
        w = self._w.to(device=y.device, dtype=y.dtype)
        contrib = []
        for blk, (ks, inst) in plan.items():
            ks_d = ks.to(y.device)
            ya, yb = y[self._ia.to(y.device)[ks_d]], y[self._ib.to(y.device)[ks_d]]  # (E, V, 3)
            kb = "rd" if blk == "dr" else blk
            for s, h in batched_element_hessians(self.shell, ya, yb, kb):
                h = h * w[ks_d].reshape(1, 1, 1, 1, -1, 1)
                if blk == "dr":  # d2W/dS~ dS of the reversed pair: transpose corners and coordinates
                    h = h.permute(1, 0, 3, 2, 4, 5)
                contrib.append((s, inst, h))
        return mp.assemble(contrib, dtype=y.dtype, device=y.device)


    def _projected_contributions(self, y, plan, mode):
        """Element blocks of the projected Hessian (see :meth:`hessian`)."""
        from ..shell.discrete_shell import batched_element_hessians

        w = self._w.to(device=y.device, dtype=y.dtype)
        inst = {blk: dict(zip(ks.tolist(), ins.tolist())) for blk, (ks, ins) in plan.items()}
        rr, dd = inst.get("rr", {}), inst.get("dd", {})
        cp = {k: (i, False) for k, i in inst.get("rd", {}).items()}
        cp.update({k: (i, True) for k, i in inst.get("dr", {}).items()})
        ia, ib = self._ia.to(y.device), self._ib.to(y.device)
        out = []

        def batch(ks, blk):
            kt = torch.tensor(ks, dtype=torch.long, device=y.device)
            return kt, batched_element_hessians(self.shell, y[ia[kt]], y[ib[kt]], blk)

        for blk, table in (("rr", rr), ("dd", dd)):
            ks = [k for k in table if (k not in dd if blk == "rr" else k not in rr)]
            if not ks:
                continue
            kt, hs = batch(ks, blk)
            ins = torch.tensor([table[k] for k in ks], dtype=torch.long)
            for s, h in hs:
                h = h * w[kt].reshape(1, 1, 1, 1, -1, 1)
                out.append((s, ins, _project_blocks([h], mode)[0][0]))
        both = [k for k in rr if k in dd]
        if both:
            kt, hrr = batch(both, "rr")
            _, hdd = batch(both, "dd")
            _, hrd = batch(both, "rd")
            i_r = torch.tensor([rr[k] for k in both], dtype=torch.long)
            i_d = torch.tensor([dd[k] for k in both], dtype=torch.long)
            i_c = torch.tensor([cp[k][0] for k in both], dtype=torch.long)
            tr = torch.tensor([cp[k][1] for k in both], dtype=torch.bool)
            for (s, a), (_, b), (_, c) in zip(hrr, hdd, hrd):
                sc = w[kt].reshape(1, 1, 1, 1, -1, 1)
                (pa, pb), pc = _project_blocks([a * sc, b * sc], mode, c * sc)
                out += [(s, i_r, pa), (s, i_d, pb)]
                if tr.any():  # coupling stored as d2W/dS~ dS of the reversed pair: transpose
                    pc = torch.where(tr.to(pc.device).reshape(1, 1, 1, 1, -1, 1), pc.permute(1, 0, 3, 2, 4, 5), pc)
                out.append((s, i_c, pc))
        return out


def _project_blocks(diag, mode, coupling=None):
    """PSD projection of element Hessians given as blocks ``(3, 3, c, c, E, N)``: one diagonal
    block, or two diagonal blocks ``[A, B]`` and their coupling ``C`` (the joint matrix
    ``[[A, C], [C^T, B]]``). Returns the projected diagonal blocks and coupling."""
    c, E, N = diag[0].shape[2], diag[0].shape[4], diag[0].shape[5]
    m = 3 * c

    def to_mat(h):  # (3, 3, c, c, E, N) -> (E N, 3c, 3c), rows (corner, coordinate)
        return h.permute(4, 5, 2, 0, 3, 1).reshape(E * N, m, m)

    def to_blk(M):
        return M.reshape(E, N, c, 3, c, 3).permute(3, 5, 2, 4, 0, 1)

    if coupling is None:
        J = to_mat(diag[0])
    else:
        A, B, C = to_mat(diag[0]), to_mat(diag[1]), to_mat(coupling)
        J = torch.cat([torch.cat([A, C], 2), torch.cat([C.transpose(1, 2), B], 2)], 1)
    J = 0.5 * (J + J.transpose(1, 2))
    lam, Q = torch.linalg.eigh(J)
    lam = lam.clamp(min=0) if mode == "clamp" else lam.abs()
    P = (Q * lam[:, None, :]) @ Q.transpose(1, 2)
    if coupling is None:
        return [to_blk(P)], None
    return [to_blk(P[:, :m, :m]), to_blk(P[:, m:, m:])], to_blk(P[:, :m, m:])


def _multi_pattern(shell: DiscreteShell, nf: int, couplings):
    """The :class:`~shellfit.shell.assembly.MultiBlockPattern` of ``nf`` shapes with the given
    couplings, cached on the shell (a few structures recur: paths, averages, spiders)."""
    from ..shell.assembly import MultiBlockPattern

    cache = shell.__dict__.setdefault("_multi_patterns", {})
    key = (nf, tuple(couplings))
    mp = cache.get(key)
    if mp is None:
        if len(cache) >= 8:
            cache.pop(next(iter(cache)))
        mp = cache[key] = MultiBlockPattern(shell.pattern(), nf, couplings)
    return mp

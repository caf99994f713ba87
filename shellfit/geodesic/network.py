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

    def hessian(self, x: torch.Tensor) -> sp.csr_matrix:
        """Exact Hessian ``(3 V num_free)^2`` (dof order: shape, vertex, coordinate)."""
        y = self.shapes(x)
        nf = self.num_free
        pattern = self.shell.pattern()
        diag = [[] for _ in range(nf)]
        off = {}
        for e in self.edges:
            a, b, w = e.ref, e.deformed, e.weight
            ya, yb = y[a], y[b]
            if a < nf:
                diag[a] += [(s, w * h) for s, h in self.shell.element_hessians(ya, yb, "rr")]
            if b < nf:
                diag[b] += [(s, w * h) for s, h in self.shell.element_hessians(ya, yb, "dd")]
            if a < nf and b < nf:
                hm = pattern.assemble([(s, w * h) for s, h in self.shell.element_hessians(ya, yb, "rd")])
                off[(a, b)] = off[(a, b)] + hm if (a, b) in off else hm
        if nf == 1:
            return pattern.assemble(diag[0]) if diag[0] else sp.csr_matrix((3 * self.nv, 3 * self.nv))
        blocks = [[None] * nf for _ in range(nf)]
        for i in range(nf):
            blocks[i][i] = pattern.assemble(diag[i]) if diag[i] else None
        for (a, b), hm in off.items():
            blocks[a][b] = hm if blocks[a][b] is None else blocks[a][b] + hm
            ht = hm.T.tocsr()
            blocks[b][a] = ht if blocks[b][a] is None else blocks[b][a] + ht
        n = 3 * self.nv
        for i in range(nf):
            if blocks[i][i] is None:
                blocks[i][i] = sp.csr_matrix((n, n))
        return sp.bmat(blocks, format="csr")

"""Sparse assembly of element Hessians into global ``3V x 3V`` matrices.

The sparsity pattern (all vertex pairs that share a stencil) is computed once per topology;
each assembly is then one ``index_add_`` of the element blocks into the block values and one
gather into CSR order. Degree-of-freedom ordering: coordinate ``c`` of vertex ``i`` is row
``3 * i + c`` (row-major flattening of ``(V, 3)``).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

__all__ = ["BlockPattern"]


class BlockPattern:
    """Block-sparse pattern of the Hessian of a sum of stencil energies.

    Parameters
    ----------
    num_verts : int
    stencils : list of (N_s, k_s) long tensors
        Vertex indices of every element of each stencil type (e.g. faces ``(F, 3)`` and hinges
        ``(H, 4)``).
    device : torch device for the scatter indices.
    """

    def __init__(self, num_verts: int, stencils: list[torch.Tensor], device=None):
        self.num_verts = int(num_verts)
        nv = self.num_verts
        keys = []
        for st in stencils:
            s = st.cpu().numpy().astype(np.int64)
            k = s.shape[1]
            rows = np.repeat(s[:, :, None], k, axis=2)  # (N, k, k): a
            cols = np.repeat(s[:, None, :], k, axis=1)  # (N, k, k): b
            keys.append((rows * nv + cols).transpose(1, 2, 0).reshape(-1))  # order (a, b, N)
        ukeys = np.unique(np.concatenate(keys + [np.arange(nv) * (nv + 1)]))
        self.block_rows = ukeys // nv
        self.block_cols = ukeys % nv
        self.num_blocks = int(ukeys.size)
        self.slots = [torch.as_tensor(np.searchsorted(ukeys, kk), dtype=torch.long, device=device)
                      for kk in keys]

        # scalar CSR layout
        nb = self.num_blocks
        rowptr = np.zeros(nv + 1, dtype=np.int64)
        np.add.at(rowptr, self.block_rows + 1, 1)
        rowptr = np.cumsum(rowptr)
        per_row = np.diff(rowptr)
        rank = np.arange(nb) - rowptr[self.block_rows]
        c = np.arange(3)[:, None, None]
        d = np.arange(3)[None, :, None]
        b = np.arange(nb)[None, None, :]
        r = self.block_rows[b]
        pos = 9 * rowptr[r] + c * 3 * per_row[r] + 3 * rank[b] + d  # (3, 3, nb)
        src = (3 * c + d) * nb + b
        perm = np.empty(9 * nb, dtype=np.int64)
        perm[pos.reshape(-1)] = src.reshape(-1)
        indices = np.empty(9 * nb, dtype=np.int32 if 3 * nv < 2**31 else np.int64)
        indices[pos.reshape(-1)] = (3 * self.block_cols[b] + d + 0 * c).reshape(-1)
        indptr = (9 * rowptr[:-1, None] + np.arange(3)[None, :] * 3 * per_row[:, None]).reshape(-1)
        self.indptr = np.append(indptr, 9 * nb).astype(indices.dtype)
        self.indices = indices
        self.perm = torch.as_tensor(perm, device=device)
        self._torch_index = {}

    @property
    def nnz(self) -> int:
        return 9 * self.num_blocks

    def block_values(self, contributions, dtype, device) -> torch.Tensor:
        """Sum element blocks into ``(9, num_blocks)`` block values.

        contributions : list of ``(stencil_index, H)`` with ``H : (3, 3, k, k, N)``.
        """
        data = torch.zeros(9, self.num_blocks, dtype=dtype, device=device)
        for s, h in contributions:
            slot = self.slots[s]
            if slot.device != h.device:
                slot = self.slots[s] = slot.to(h.device)
            data.index_add_(1, slot, h.reshape(9, -1))
        return data

    def to_csr_values(self, data: torch.Tensor) -> torch.Tensor:
        if self.perm.device != data.device:
            self.perm = self.perm.to(data.device)
        return data.reshape(-1)[self.perm]

    def assemble(self, contributions, dtype=torch.float64, device=None, layout: str = "scipy"):
        """Assemble element Hessians.

        Parameters
        ----------
        contributions : list of ``(stencil_index, H (3, 3, k, k, N))``
        layout : {"scipy", "torch"}
            ``scipy.sparse.csr_matrix`` (CPU, float64 numpy) or a ``torch.sparse_csr_tensor`` on
            the device of the inputs.
        """
        vals = self.to_csr_values(self.block_values(contributions, dtype, device))
        n = 3 * self.num_verts
        if layout == "torch":
            key = vals.device
            if key not in self._torch_index:
                self._torch_index[key] = (torch.as_tensor(self.indptr.astype(np.int64), device=key),
                                          torch.as_tensor(self.indices.astype(np.int64), device=key))
            crow, col = self._torch_index[key]
            return torch.sparse_csr_tensor(crow, col, vals, size=(n, n), check_invariants=False)
        if layout != "scipy":
            raise ValueError(f"layout: expected 'scipy' or 'torch', got {layout!r}")
        m = sp.csr_matrix((n, n), dtype=np.float64)
        m.data = vals.detach().cpu().numpy()
        m.indices = self.indices
        m.indptr = self.indptr
        return m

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

__all__ = ["BlockPattern", "MultiBlockPattern"]


class BlockPattern:
    """Block-sparse pattern of the Hessian of a sum of stencil energies.

    Parameters
    ----------
    num_verts : int
    stencils : list of (N_s, k_s) long tensors
        Vertex indices of every element of each stencil type (e.g. faces ``(F, 3)`` and hinges
        ``(H, 4)``).
    device : torch device for the scatter indices.

    Examples
    --------
    >>> from shellfit.mesh import build_topology, icosphere
    >>> v, f = icosphere(0)
    >>> t = build_topology(f)
    >>> P = BlockPattern(12, [t.faces, t.hinge_verts])
    >>> P.num_blocks  # 12 diagonal blocks, 2 x 30 edges, 2 x 30 hinge diagonals
    132
    >>> P.nnz
    1188
    """

    def __init__(self, num_verts: int, stencils: list[torch.Tensor], device=None):
        self.num_verts = int(num_verts)
        nv = self.num_verts
        keys = []
        self._stencil_sizes = [int(st.shape[1]) for st in stencils]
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
        self._rowptr, self._rank, self._per_row = rowptr, rank, per_row
        self._positions = None

    def csr_positions(self):
        """Direct CSR scatter pattern for element blocks, computed once.

        Returns
        -------
        positions : list of (N_s, k_s, k_s) int64 tensors
            CSR position of entry ``(c, d) = (0, 0)`` of the ``(a, b)`` corner block of every
            element; entry ``(c, d)`` of that block lies at ``position + c * row_stride[v_a] + d``.
        row_stride : (V,) int64 tensor
            Distance in the CSR value array between the scalar rows ``3 i + c`` and ``3 i + c + 1``.

        With these an assembly writes every element value straight into its CSR slot: O(nnz)
        with no sort and no intermediate block array.
        """
        if self._positions is None:
            base = 9 * self._rowptr[self.block_rows] + 3 * self._rank  # (num_blocks,)
            out = []
            for sl, kk in zip(self.slots, self._stencil_sizes):
                sl = sl.cpu().numpy().reshape(kk, kk, -1)  # (a, b, N)
                out.append(torch.as_tensor(np.ascontiguousarray(base[sl].transpose(2, 0, 1)), dtype=torch.long))
            self._positions = (out, torch.as_tensor(3 * self._per_row, dtype=torch.long))
        return self._positions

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
        if layout not in ("scipy", "torch"):
            raise ValueError(f"layout: expected 'scipy' or 'torch', got {layout!r}")
        return self.matrix(self.to_csr_values(self.block_values(contributions, dtype, device)), layout)

    def matrix(self, vals: torch.Tensor, layout: str = "scipy"):
        """The ``(3V, 3V)`` matrix with CSR values ``vals (nnz,)`` in this pattern.

        layout : {"scipy", "torch"}
            ``scipy.sparse.csr_matrix`` (its data is ``vals`` as a numpy array) or
            ``torch.sparse_csr_tensor`` on the device of ``vals``.
        """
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


class MultiBlockPattern:
    """Pattern of a symmetric block matrix whose ``(i, j)`` blocks all share one
    :class:`BlockPattern` (the Hessian of a sum of shell energies over several shapes).

    Block ``(i, i)`` is present for every ``i < num_blocks``; each coupling ``(a, b)`` (``a != b``)
    adds block ``(a, b)`` and its transpose ``(b, a)``. Values are given per *instance*: the
    diagonal blocks first (``num_blocks``), then one per coupling, in the order given; the
    transposed blocks are filled from them. The CSR structure and the gather permutation are
    computed once, so every assembly is one ``index_add_`` per stencil type and one gather.

    Parameters
    ----------
    pattern : BlockPattern
        Pattern of one block (symmetric, rows with sorted column indices).
    num_blocks : int
    couplings : list of (a, b) int pairs, ``a != b``, no pair repeated in either order.
    """

    def __init__(self, pattern: BlockPattern, num_blocks: int, couplings):
        self.pattern = pattern
        nb_ = int(num_blocks)
        self.num_blocks = nb_
        self.couplings = [(int(a), int(b)) for a, b in couplings]
        n = 3 * pattern.num_verts
        ptr = pattern.indptr.astype(np.int64)
        nnz = int(ptr[-1])
        rowlen = np.diff(ptr)
        row_of = np.repeat(np.arange(n), rowlen)  # (nnz,) scalar row of every entry
        k_of = np.arange(nnz) - ptr[row_of]  # rank of the entry within its row
        # transpose permutation of the (symmetric) pattern: CSR position of (c, r) for each (r, c)
        t = sp.csr_matrix((np.arange(nnz, dtype=np.float64), pattern.indices, ptr), shape=(n, n)).T.tocsr()
        t.sort_indices()
        self.transpose_perm = torch.as_tensor(t.data.astype(np.int64))
        npair = len(self.couplings)
        cols = [{i: i} for i in range(nb_)]  # block row -> {block col: instance}
        for p, (a, b) in enumerate(self.couplings):
            if a == b or b in cols[a]:
                raise ValueError(f"couplings: invalid or repeated pair {(a, b)}")
            cols[a][b] = nb_ + p
            cols[b][a] = nb_ + npair + p
        lens = np.array([len(c) for c in cols], dtype=np.int64)
        base = np.concatenate([[0], np.cumsum(lens * nnz)])
        total = int(base[-1])
        gperm = np.empty(total, dtype=np.int64)
        gind = np.empty(total, dtype=np.int64)
        for i in range(nb_):
            for jpos, j in enumerate(sorted(cols[i])):
                pos = base[i] + lens[i] * ptr[row_of] + jpos * rowlen[row_of] + k_of
                gperm[pos] = cols[i][j] * nnz + np.arange(nnz)
                gind[pos] = pattern.indices + n * j
        indptr = (base[:-1, None] + lens[:, None] * ptr[None, :-1]).reshape(-1)
        idt = np.int32 if max(total, n * nb_) < 2**31 else np.int64
        self.indptr = np.append(indptr, total).astype(idt)
        self.indices = gind.astype(idt)
        self.gperm = torch.as_tensor(gperm)
        self.num_instances = nb_ + npair
        self.shape = (n * nb_, n * nb_)

    def assemble(self, contributions, dtype=torch.float64, device=None) -> sp.csr_matrix:
        """Assemble the global matrix.

        contributions : list of ``(stencil_index, instance (E,) long tensor, H (3, 3, k, k, E, N))``
            Element blocks of ``E`` terms, each summed into the given instance (block).
        """
        P = self.pattern
        nb = P.num_blocks
        T = self.num_instances
        data = torch.zeros(9, T * nb, dtype=dtype, device=device)
        for s, inst, h in contributions:
            slot = P.slots[s]
            if slot.device != h.device:
                slot = P.slots[s] = slot.to(h.device)
            E = h.shape[4]
            hh = h.reshape(9, h.shape[2] * h.shape[3], E, -1).transpose(1, 2).reshape(9, -1)  # (9, E*k*k*N)
            idx = (inst.to(slot.device)[:, None] * nb + slot[None, :]).reshape(-1)
            data.index_add_(1, idx, hh)
        if P.perm.device != data.device:
            P.perm = P.perm.to(data.device)
        return self.matrix(data.reshape(9, T, nb).transpose(0, 1).reshape(T, 9 * nb)[:, P.perm])  # (T, nnz) CSR order

    def matrix(self, vals) -> sp.csr_matrix:
        """The global matrix from per-instance values ``vals (num_instances, nnz)`` (tensor or
        array), each row in the CSR order of :attr:`pattern` (the ``.data`` of a one-block
        ``scipy`` matrix of that pattern, e.g. :meth:`DiscreteShell.hessian`)."""
        nd = self.num_blocks
        if isinstance(vals, np.ndarray):
            if len(self.couplings):
                vals = np.concatenate([vals, vals[nd:][:, self.transpose_perm.numpy()]])
            out = vals.reshape(-1)[self.gperm.numpy()]
        else:
            if len(self.couplings):
                vals = torch.cat([vals, vals[nd:][:, self.transpose_perm.to(vals.device)]])
            out = vals.reshape(-1)[self.gperm.to(vals.device)].detach().cpu().numpy()
        m = sp.csr_matrix(self.shape, dtype=np.float64)
        m.data = np.ascontiguousarray(out, dtype=np.float64)
        m.indices = self.indices
        m.indptr = self.indptr
        return m

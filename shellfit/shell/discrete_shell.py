"""The discrete shell deformation energy ``W[S, S~]`` as a torch module.

.. math::
    W[S, \\tilde S] = \\sum_T |T|\\, W_m(g_T^{-1}\\tilde g_T)
        + \\eta \\sum_e \\frac{(\\theta_e - \\tilde\\theta_e)^2 |e|^2}{|T_1^e| + |T_2^e|}

(Heeren, Rumpf, Wardetzky, Wirth 2014; Zhang, Heeren, Rumpf, Smith 2015). The first argument
``S`` is the stress-free reference: areas, lengths and the reference angles are measured on it.
See :mod:`shellfit.shell.elements` for the element terms and the relation to the thesis's
``D_e = (|T_1| + |T_2|) / 3`` notation (thesis ``eta`` = 3 x ``eta`` here).

Two implementations of the same closed forms: native C++ loops over elements
(:mod:`shellfit.shell._native`, the default on CPU: gathers once per element, fuses all terms,
writes assembled Hessians straight into the precomputed CSR pattern) and vectorised torch
kernels (:mod:`shellfit.shell.kernels`: any device, autograd-differentiable, ``torch.compile``).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..mesh.topology import MeshTopology, build_topology
from ..mesh.validation import validate_faces, validate_verts
from . import _native, kernels
from .assembly import BlockPattern
from .elements import bending_stencil, membrane_stencil

__all__ = ["DiscreteShell", "shell_energy", "gather_stencils", "scatter_stencils", "batched_element_hessians"]


def gather_stencils(verts: torch.Tensor, idx_t: torch.Tensor) -> torch.Tensor:
    """Component-major stencil coordinates.

    verts : (..., V, 3) float tensor; idx_t : (k, N) long tensor (transposed element indices).
    Returns a ``(3, k, ..., N)`` view.

    Examples
    --------
    >>> from shellfit.mesh import icosphere
    >>> v, f = icosphere(0)
    >>> gather_stencils(v, f.t()).shape  # (xyz, corner, faces)
    torch.Size([3, 3, 20])
    """
    k, n = idx_t.shape
    xt = verts.movedim(-1, 0)  # (3, ..., V)
    g = xt.index_select(-1, idx_t.reshape(-1))  # (3, ..., k*N)
    g = g.reshape(*g.shape[:-1], k, n)  # (3, ..., k, N)
    return g.movedim(-2, 1)  # (3, k, ..., N)


def scatter_stencils(g: torch.Tensor, idx_t: torch.Tensor, num_verts: int, out: torch.Tensor | None = None):
    """Sum component-major corner values ``g (3, k, ..., N)`` into vertices ``(..., V, 3)``.

    Examples
    --------
    >>> import torch
    >>> from shellfit.mesh import icosphere
    >>> v, f = icosphere(0)
    >>> ones = torch.ones(3, 3, f.shape[0], dtype=v.dtype)
    >>> scatter_stencils(ones, f.t(), v.shape[0])[:, 0]  # every vertex lies in 5 faces
    tensor([5., 5., 5., 5., 5., 5., 5., 5., 5., 5., 5., 5.], dtype=torch.float64)
    """
    k, n = idx_t.shape
    batch = g.shape[2:-1]
    vals = g.movedim(1, -2).reshape(3, *batch, k * n)  # (3, ..., k*N)
    acc = torch.zeros(3, *batch, num_verts, dtype=g.dtype, device=g.device)
    acc.index_add_(acc.dim() - 1, idx_t.reshape(-1), vals)
    acc = acc.movedim(0, -1)
    return acc if out is None else out.add_(acc)


def _energy_impl(ref, deformed, ft, ht, eta: float, mu: float, lam: float):
    """(membrane, bending) energies ``(...)``; ``ht`` may be empty."""
    mem = membrane_stencil(gather_stencils(ref, ft), gather_stencils(deformed, ft), mu, lam).sum(-1)
    if ht.shape[1] == 0 or eta == 0:
        return mem, torch.zeros_like(mem)
    ben = bending_stencil(gather_stencils(ref, ht), gather_stencils(deformed, ht), eta).sum(-1)
    return mem, ben


def _grad_impl(ref, deformed, ft, ht, eta: float, mu: float, lam: float, nv: int, wrt: str):
    """Energy and analytic gradient(s) scattered to the vertices."""
    fr, fd = gather_stencils(ref, ft), gather_stencils(deformed, ft)
    em, gm = kernels.membrane_grad(fr, fd, mu, lam, wrt)
    energy = em.sum(-1)
    has_b = ht.shape[1] > 0 and eta > 0
    if has_b:
        hr, hd = gather_stencils(ref, ht), gather_stencils(deformed, ht)
        eb, gb = kernels.bending_grad(hr, hd, eta, wrt)
        energy = energy + eb.sum(-1)
    if wrt == "both":
        outs = []
        for i in range(2):
            g = scatter_stencils(gm[i], ft, nv)
            outs.append(scatter_stencils(gb[i], ht, nv, out=g) if has_b else g)
        return energy, tuple(outs)
    g = scatter_stencils(gm, ft, nv)
    if has_b:
        g = scatter_stencils(gb, ht, nv, out=g)
    return energy, g


def _hess_impl(ref, deformed, ft, ht, eta: float, mu: float, lam: float, block: str):
    """Element Hessians ``[faces (3,3,3,3,F), hinges (3,3,4,4,H)]``."""
    out = [kernels.membrane_hessian(gather_stencils(ref, ft), gather_stencils(deformed, ft), mu, lam, block)]
    if ht.shape[1] and eta > 0:
        out.append(kernels.bending_hessian(gather_stencils(ref, ht), gather_stencils(deformed, ht), eta, block))
    return out


_IMPLS = {"energy": _energy_impl, "grad": _grad_impl, "hess": _hess_impl}
_COMPILED: dict = {}


def _impl(name: str, compiled: bool):
    """The pure implementation ``name``, optionally through ``torch.compile`` (one compiled
    function per process, shared by all modules; fused loops on CPU, Triton kernels on CUDA)."""
    if not compiled:
        return _IMPLS[name]
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile(_IMPLS[name], dynamic=True)
    return _COMPILED[name]


class _ShellEnergyFn(torch.autograd.Function):
    """Energy with analytic first derivatives in the backward pass (fast autograd)."""

    @staticmethod
    def forward(ctx, ref, deformed, shell):
        ctx.shell = shell
        ctx.save_for_backward(ref, deformed)
        return shell._energy(ref, deformed)

    @staticmethod
    def backward(ctx, grad_out):
        ref, deformed = ctx.saved_tensors
        shell = ctx.shell
        need_r, need_d = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        wrt = "both" if (need_r and need_d) else ("ref" if need_r else "deformed")
        _, g = shell._energy_grad(ref, deformed, wrt)
        go = grad_out[..., None, None]
        if wrt == "both":
            return g[0] * go, g[1] * go, None
        return (g * go, None, None) if need_r else (None, g * go, None)


class DiscreteShell(nn.Module):
    """Discrete shell energy ``W[S, S~]`` for one fixed mesh topology.

    Parameters
    ----------
    faces : (F, 3) long tensor or array
        Consistently oriented, manifold triangles.
    eta : float
        Bending weight (GOAST convention, see module docstring). Default 1e-3.
    mu, lam : float
        Membrane constants (default 1, 1).
    num_verts : int, optional
        Vertex count (defaults to ``faces.max() + 1``).
    reference : (V, 3) float tensor, optional
        A default reference shape, used when ``ref=None`` is passed.
    backend : {"auto", "native", "torch"}
        Element kernels. ``"auto"`` (default): the native C++ kernels for CPU float32/float64
        tensors outside autograd graphs (built once per machine and cached, see
        :mod:`shellfit.shell._native`; a logged fallback to the torch kernels when no compiler
        exists), the torch kernels otherwise (CUDA, other dtypes, and energies that autograd
        differentiates twice). ``"native"`` requires the native kernels (``RuntimeError`` if they
        cannot be built); ``"torch"`` always uses the vectorised torch kernels. All agree to
        rounding (tested to 1e-12 relative).
    compile : bool
        Run the torch element kernels through ``torch.compile`` (implies ``backend="torch"``;
        costs a compilation of about a minute per process).

    Notes
    -----
    ``shell(ref, deformed)`` is differentiable in both arguments through autograd (analytic
    first derivatives); exact sparse Hessians come from :meth:`hessian`, :meth:`hessian_deformed`,
    :meth:`hessian_ref`, :meth:`hessian_mixed`, Hessian-vector products from :meth:`hvp`.
    Everything is batched over leading dimensions except the assembled Hessians; dtype and
    device follow the inputs.

    With a fixed reference (solvers evaluate ``W[ref, S~]`` for many ``S~``) the reference
    quantities (areas, first fundamental forms, dihedral angles, hinge weights) are computed
    once and reused while the reference's values are unchanged (an exact comparison of the
    coordinates with the cached copy, so in-place edits are always seen).

    Examples
    --------
    >>> import torch
    >>> from shellfit.mesh import icosphere
    >>> from shellfit.shell import DiscreteShell
    >>> verts, faces = icosphere(1)
    >>> shell = DiscreteShell(faces, eta=1e-3)
    >>> float(shell(verts, verts))  # zero at the reference
    0.0
    >>> e = shell(verts, 1.1 * verts)  # a uniform stretch costs membrane energy only
    >>> round(float(e), 6) == round(float(shell.energy_parts(verts, 1.1 * verts)["membrane"]), 6)
    True
    >>> shell.grad_deformed(verts, 1.1 * verts).shape
    torch.Size([42, 3])
    >>> shell.hessian_deformed(verts, verts).shape
    (126, 126)
    """

    def __init__(self, faces, eta: float = 1e-3, mu: float = 1.0, lam: float = 1.0,
                 num_verts: int | None = None, reference: torch.Tensor | None = None,
                 topology: MeshTopology | None = None, compile: bool = False, backend: str = "auto"):
        super().__init__()
        self.compiled = bool(compile)
        _validate_constant("eta", eta, positive=False)
        _validate_constant("mu", mu, positive=True)
        _validate_constant("lam", lam, positive=False)
        if backend not in ("auto", "native", "torch"):
            raise ValueError(f"backend: expected 'auto', 'native' or 'torch', got {backend!r}")
        if backend == "native" and (self.compiled or not _native.available()):
            raise RuntimeError("backend='native': the native shell kernels are not available"
                               + (" together with compile=True" if self.compiled else
                                  " (see the log for the build error)"))
        self.backend = "torch" if self.compiled else backend
        self._inferred_num_verts = False
        if topology is None:
            if num_verts is not None:
                if isinstance(num_verts, bool) or not isinstance(num_verts, (int, np.integer)) or num_verts < 1:
                    raise ValueError(f"num_verts: expected a positive int, got {num_verts!r}")
            elif reference is not None:
                num_verts = reference.shape[-2]
            validate_faces(faces, num_verts)
            self._inferred_num_verts = num_verts is None
            topology = build_topology(faces, num_verts)
        self.topology = topology
        self.eta, self.mu, self.lam = float(eta), float(mu), float(lam)
        self.num_verts = topology.num_verts
        self.register_buffer("faces_t", topology.faces.t().contiguous(), persistent=False)  # (3, F)
        self.register_buffer("hinges_t", topology.hinge_verts.t().contiguous(), persistent=False)  # (4, H)
        if reference is not None:
            validate_verts(reference, "reference", self.num_verts)
            self.register_buffer("reference", reference.detach().clone())
        else:
            self.reference = None
        self._pattern = None
        self._ref_cache = None
        self._native_index = None

    # ------------------------------------------------------------------ helpers
    @property
    def faces(self) -> torch.Tensor:
        return self.faces_t.t()

    def extra_repr(self) -> str:
        return (f"num_verts={self.num_verts}, num_faces={self.topology.num_faces}, "
                f"num_hinges={self.topology.num_hinges}, eta={self.eta}, mu={self.mu}, lam={self.lam}")

    def _prep(self, ref, deformed):
        if ref is None:
            if self.reference is None:
                raise ValueError("ref: no reference shape given and none stored in the module")
            ref = self.reference
        for name, x in (("ref", ref), ("deformed", deformed)):
            if not isinstance(x, torch.Tensor):
                raise ValueError(f"{name}: expected a float tensor of shape (..., V, 3), got {type(x).__name__}")
            if (self._inferred_num_verts and x.dim() >= 2 and x.shape[-1] == 3
                    and x.shape[-2] < self.num_verts):
                raise ValueError(
                    f"faces: vertex index {self.num_verts - 1} out of range for the {x.shape[-2]} vertices of "
                    f"{name}, shape {tuple(x.shape)} (the vertex count {self.num_verts} was taken from "
                    f"faces.max() + 1; give num_verts if the mesh has unused trailing vertices)")
            if x.dim() < 2 or x.shape[-1] != 3 or x.shape[-2] != self.num_verts:
                raise ValueError(f"{name}: expected shape (..., {self.num_verts}, 3), got {tuple(x.shape)}")
        ref = ref.to(device=deformed.device, dtype=deformed.dtype)
        if ref.shape != deformed.shape:
            ref, deformed = torch.broadcast_tensors(ref, deformed)
        return ref, deformed

    def _idx(self, device):
        if self.faces_t.device != device:
            self.faces_t, self.hinges_t = self.faces_t.to(device), self.hinges_t.to(device)
        return self.faces_t, self.hinges_t

    def pattern(self) -> BlockPattern:
        """Sparsity pattern of the Hessians (built on first use)."""
        if self._pattern is None:
            self._pattern = BlockPattern(self.num_verts, [self.topology.faces, self.topology.hinge_verts],
                                         device=self.faces_t.device)
        return self._pattern

    # ------------------------------------------------------------------ native kernels
    def _use_native(self, *tensors) -> bool:
        return self.backend != "torch" and _native.supports(*tensors)

    def _nidx(self):
        """Contiguous int64 CPU faces ``(F, 3)`` and hinges ``(H, 4)`` (no hinges when eta = 0)."""
        if self._native_index is None:
            f = self.topology.faces.detach().to("cpu", torch.long).contiguous()
            h = self.topology.hinge_verts.detach().to("cpu", torch.long).contiguous()
            if self.eta == 0:
                h = h[:0]
            self._native_index = (f, h)
        return self._native_index

    def _refdata(self, r):
        """Reference quantities of one reference ``r (V, 3)``, reused while its values are unchanged."""
        c = self._ref_cache
        if c is not None and c[0].dtype == r.dtype and torch.equal(c[0], r):
            return c[1], c[2]
        f, h = self._nidx()
        frd, hrd = _native.refdata(r, f, h)
        self._ref_cache = (r.clone(), frd, hrd)
        return frd, hrd

    def _native_energy(self, ref, deformed, grad: bool):
        f, h = self._nidx()
        lead = deformed.shape[:-2]
        B = math.prod(lead)
        r, sref = _native.flat_batch(ref)
        d, sdef = _native.flat_batch(deformed)
        frd, hrd = self._refdata(r) if sref == 0 else _native.refdata(r, f, h)
        mem, ben, g = _native.energy_def(d, sdef, B, f, h, frd, hrd, self.eta, self.mu, self.lam, grad)
        dt = deformed.dtype
        mem, ben = mem.to(dt).reshape(lead), ben.to(dt).reshape(lead)
        return mem, ben, (g.reshape(deformed.shape) if grad else None)

    def _native_grad(self, ref, deformed, wrt):
        if wrt == "deformed":
            mem, ben, g = self._native_energy(ref, deformed, True)
            return mem + ben, g
        f, h = self._nidx()
        lead = deformed.shape[:-2]
        r, sref = _native.flat_batch(ref)
        d, sdef = _native.flat_batch(deformed)
        en, gr, gd = _native.energy_grad(r, sref, d, sdef, math.prod(lead), f, h, self.eta, self.mu, self.lam,
                                         True, wrt == "both")
        en = en.to(deformed.dtype).reshape(lead)
        if wrt == "ref":
            return en, gr.reshape(deformed.shape)
        return en, (gr.reshape(deformed.shape), gd.reshape(deformed.shape))

    # ------------------------------------------------------------------ energies
    def _energy_parts(self, ref, deformed):
        if self._use_native(ref, deformed):
            return self._native_energy(ref, deformed, False)[:2]
        ft, ht = self._idx(deformed.device)
        return _impl("energy", self.compiled)(ref, deformed, ft, ht, self.eta, self.mu, self.lam)

    def _energy(self, ref, deformed):
        mem, ben = self._energy_parts(ref, deformed)
        return mem + ben

    def forward(self, ref: torch.Tensor | None, deformed: torch.Tensor) -> torch.Tensor:
        """Total energy ``W[ref, deformed]``.

        Parameters
        ----------
        ref : (..., V, 3) float tensor or None (use the stored reference)
        deformed : (..., V, 3) float tensor

        Returns
        -------
        (...) float tensor
        """
        ref, deformed = self._prep(ref, deformed)
        return _ShellEnergyFn.apply(ref, deformed, self)

    def membrane(self, ref, deformed) -> torch.Tensor:
        """Membrane part ``sum_T |T| W_m(G_T)``; ``(...)`` tensor, autograd-differentiable."""
        ref, deformed = self._prep(ref, deformed)
        ft, _ = self._idx(deformed.device)
        return membrane_stencil(gather_stencils(ref, ft), gather_stencils(deformed, ft), self.mu, self.lam).sum(-1)

    def bending(self, ref, deformed) -> torch.Tensor:
        """Bending part ``eta sum_e (theta - theta~)^2 |e|^2 / (|T1| + |T2|)``; ``(...)`` tensor."""
        ref, deformed = self._prep(ref, deformed)
        _, ht = self._idx(deformed.device)
        if ht.shape[1] == 0:
            return torch.zeros(deformed.shape[:-2], dtype=deformed.dtype, device=deformed.device)
        return bending_stencil(gather_stencils(ref, ht), gather_stencils(deformed, ht), self.eta).sum(-1)

    def energy_parts(self, ref, deformed) -> dict:
        """``{"membrane", "bending", "total"}`` as tensors (no autograd graph)."""
        with torch.no_grad():
            ref, deformed = self._prep(ref, deformed)
            mem, ben = self._energy_parts(ref, deformed)
        return {"membrane": mem, "bending": ben, "total": mem + ben}

    # ------------------------------------------------------------------ densities
    def face_energy(self, ref, deformed) -> torch.Tensor:
        """Energy per face ``(..., F)``: the membrane term of the face plus half of the bending term
        of each of its interior edges (sums to the total energy)."""
        with torch.no_grad():
            ref, deformed = self._prep(ref, deformed)
            ft, ht = self._idx(deformed.device)
            e = membrane_stencil(gather_stencils(ref, ft), gather_stencils(deformed, ft), self.mu, self.lam)
            if ht.shape[1]:
                b = 0.5 * bending_stencil(gather_stencils(ref, ht), gather_stencils(deformed, ht), self.eta)
                hf = self.topology.hinge_faces.to(deformed.device)
                e = e.index_add(e.dim() - 1, hf[:, 0], b).index_add(e.dim() - 1, hf[:, 1], b)
        return e

    def face_energy_density(self, ref, deformed) -> torch.Tensor:
        """Energy per unit reference area on each face, ``(..., F)``."""
        from ..mesh.geometry import face_areas

        ref, deformed = self._prep(ref, deformed)
        return self.face_energy(ref, deformed) / face_areas(ref, self.faces.to(ref.device))

    def vertex_energy_density(self, ref, deformed) -> torch.Tensor:
        """Energy per unit (lumped) reference area at each vertex, ``(..., V)``."""
        from ..mesh.geometry import vertex_areas

        ref, deformed = self._prep(ref, deformed)
        fe = self.face_energy(ref, deformed) / 3.0
        faces = self.faces.to(ref.device)
        out = torch.zeros(fe.shape[:-1] + (self.num_verts,), dtype=fe.dtype, device=fe.device)
        for c in range(3):
            out.index_add_(out.dim() - 1, faces[:, c], fe)
        return out / vertex_areas(ref, faces)

    # ------------------------------------------------------------------ gradients
    def _energy_grad(self, ref, deformed, wrt):
        if wrt not in ("deformed", "ref", "both"):
            raise ValueError(f"wrt: expected 'deformed', 'ref' or 'both', got {wrt!r}")
        if self._use_native(ref, deformed):
            return self._native_grad(ref, deformed, wrt)
        ft, ht = self._idx(deformed.device)
        return _impl("grad", self.compiled)(ref, deformed, ft, ht, self.eta, self.mu, self.lam,
                                            self.num_verts, wrt)

    def energy_and_grad(self, ref, deformed, wrt: str = "deformed"):
        """Energy ``(...)`` and analytic gradient(s) ``(..., V, 3)``.

        wrt : {"deformed", "ref", "both"}; for "both" the gradient is ``(d/dref, d/ddeformed)``.
        """
        with torch.no_grad():
            ref, deformed = self._prep(ref, deformed)
            return self._energy_grad(ref, deformed, wrt)

    def grad_deformed(self, ref, deformed) -> torch.Tensor:
        """``dW/dS~ (..., V, 3)``."""
        return self.energy_and_grad(ref, deformed, "deformed")[1]

    def grad_ref(self, ref, deformed) -> torch.Tensor:
        """``dW/dS (..., V, 3)``."""
        return self.energy_and_grad(ref, deformed, "ref")[1]

    # ------------------------------------------------------------------ Hessians
    def element_hessians(self, ref, deformed, block: str = "dd"):
        """Exact element Hessians: ``[(0, H_faces (3,3,3,3,F)), (1, H_hinges (3,3,4,4,H))]``."""
        return self._element_hessians(ref, deformed, block, batched=False)

    def _element_hessians(self, ref, deformed, block: str, batched: bool):
        ref, deformed = self._prep(ref, deformed)
        if batched and ref.dim() != 3:
            raise ValueError(f"ref: expected a batch of meshes (E, V, 3), got shape {tuple(ref.shape)}")
        if not batched and ref.dim() != 2:
            raise ValueError(f"Hessians are assembled for single meshes (V, 3), got shape {tuple(ref.shape)}")
        if block not in ("dd", "rr", "rd"):
            raise ValueError(f"block: expected 'dd', 'rr' or 'rd', got {block!r}")
        if self._use_native(ref, deformed):
            f, h = self._nidx()
            r, sref = _native.flat_batch(ref)
            d, sdef = _native.flat_batch(deformed)
            B = deformed.shape[0] if batched else 1
            hf, hh = _native.element_hessians(r, sref, d, sdef, B, f, h, self.eta, self.mu, self.lam, block,
                                              batched)
            return [(0, hf), (1, hh)] if h.shape[0] else [(0, hf)]
        ft, ht = self._idx(deformed.device)
        with torch.no_grad():
            hs = _impl("hess", self.compiled)(ref, deformed, ft, ht, self.eta, self.mu, self.lam, block)
        return list(enumerate(hs))

    def hessian(self, ref, deformed, block: str = "dd", layout: str = "scipy"):
        """Assembled exact Hessian block of ``W[ref, deformed]``.

        Parameters
        ----------
        ref, deformed : (V, 3) float tensors
        block : {"dd", "rr", "rd"}
            ``d2W/dS~2`` ("dd"), ``d2W/dS2`` ("rr") or the mixed ``d2W/dS dS~`` ("rd": rows are the
            reference's degrees of freedom, columns the deformed shape's).
        layout : {"scipy", "torch"}
            ``scipy.sparse.csr_matrix`` or ``torch.sparse_csr_tensor`` (on the input device).

        Returns
        -------
        (3V, 3V) sparse matrix, dof ``3 * i + c``.
        """
        if layout not in ("scipy", "torch"):
            raise ValueError(f"layout: expected 'scipy' or 'torch', got {layout!r}")
        ref, deformed = self._prep(ref, deformed)
        if self._use_native(ref, deformed):
            if ref.dim() != 2:
                raise ValueError(f"Hessians are assembled for single meshes (V, 3), got shape {tuple(ref.shape)}")
            if block not in ("dd", "rr", "rd"):
                raise ValueError(f"block: expected 'dd', 'rr' or 'rd', got {block!r}")
            P = self.pattern()
            (fpos, *hp), rstride = P.csr_positions()
            f, h = self._nidx()
            hpos = hp[0] if h.shape[0] else fpos[:0]
            vals = _native.assemble(ref.contiguous(), deformed.contiguous(), f, h, self.eta, self.mu, self.lam,
                                    block, fpos, hpos, rstride, P.nnz)
            return P.matrix(vals, layout)
        contrib = self.element_hessians(ref, deformed, block)
        return self.pattern().assemble(contrib, dtype=deformed.dtype, device=deformed.device, layout=layout)

    def hessian_deformed(self, ref, deformed, layout: str = "scipy"):
        """``d2W/dS~2`` (symmetric), see :meth:`hessian`."""
        return self.hessian(ref, deformed, "dd", layout)

    def hessian_ref(self, ref, deformed, layout: str = "scipy"):
        """``d2W/dS2`` (symmetric), see :meth:`hessian`."""
        return self.hessian(ref, deformed, "rr", layout)

    def hessian_mixed(self, ref, deformed, layout: str = "scipy"):
        """``d2W/dS dS~`` (rows: reference dofs), see :meth:`hessian`."""
        return self.hessian(ref, deformed, "rd", layout)

    def hessian_sum(self, x, refs=None, ref_weights=None, deformeds=None, deformed_weights=None):
        """Assembled ``sum_j a_j d2W/dS~2[refs_j, x] + sum_j b_j d2W/dS2[x, deformeds_j]``: the
        diagonal block of shape ``x`` in a weighted sum of energies (elastic average, path, mean).

        ``x (V, 3)``; ``refs (n, V, 3)`` with ``ref_weights (n,)``, ``deformeds (m, V, 3)`` with
        ``deformed_weights (m,)`` (either may be ``None``). Equal to the weighted sum of
        :meth:`hessian` blocks (to rounding); the native kernel makes one pass over the elements,
        summing the terms' element Hessians before one scatter and computing the angle (and
        weight) Hessian of ``x`` once per hinge. Returns a ``(3V, 3V)`` ``scipy.sparse.csr_matrix``.
        """
        x = torch.as_tensor(x)
        terms = []
        for name, S, wname, w in (("refs", refs, "ref_weights", ref_weights),
                                  ("deformeds", deformeds, "deformed_weights", deformed_weights)):
            S = torch.zeros(0, self.num_verts, 3, dtype=x.dtype) if S is None else torch.as_tensor(S).to(x.dtype)
            if S.dim() != 3 or S.shape[1:] != (self.num_verts, 3):
                raise ValueError(f"{name}: expected shape (n, {self.num_verts}, 3), got {tuple(S.shape)}")
            w = torch.ones(S.shape[0], dtype=torch.float64) if w is None else torch.as_tensor(w, dtype=torch.float64)
            if w.shape != (S.shape[0],):
                raise ValueError(f"{wname}: expected shape ({S.shape[0]},), got {tuple(w.shape)}")
            terms.append((S, w.detach().cpu().contiguous()))
        (R, wr), (D, wd) = terms
        P = self.pattern()
        if x.dim() == 2 and self._use_native(x, R, D):
            (fpos, *hp), rstride = P.csr_positions()
            f, h = self._nidx()
            vals = _native.assemble_sum(x.detach().contiguous(), R.detach().contiguous(), wr,
                                        D.detach().contiguous(), wd, f, h, self.eta, self.mu, self.lam, fpos,
                                        hp[0] if h.shape[0] else fpos[:0], rstride, P.nnz)
            return P.matrix(vals)
        vals = np.zeros(P.nnz)
        for j in range(R.shape[0]):
            vals += float(wr[j]) * self.hessian(R[j], x, "dd").data
        for j in range(D.shape[0]):
            vals += float(wd[j]) * self.hessian(x, D[j], "rr").data
        return P.matrix(torch.as_tensor(vals))

    def hvp(self, ref, deformed, v: torch.Tensor, block: str = "dd") -> torch.Tensor:
        """Matrix-free Hessian-vector product ``H v`` with ``v (V, 3)`` (no global assembly).

        For ``block="rd"`` this is ``d2W/dS dS~ v`` (``v`` a deformed-shape direction, result a
        reference-shape covector); use ``transpose=True`` semantics via ``block="dr"``.
        """
        transpose = block == "dr"
        blk = "rd" if transpose else block
        ft, ht = self._idx(deformed.device)
        out = torch.zeros_like(deformed)
        for s, h in self.element_hessians(ref, deformed, blk):
            idx = ft if s == 0 else ht
            ve = gather_stencils(v, idx)  # (3, k, N)
            if transpose:
                hv = torch.einsum("cdabn,can->dbn", h, ve)
            else:
                hv = torch.einsum("cdabn,dbn->can", h, ve)
            scatter_stencils(hv, idx, self.num_verts, out=out)
        return out


def _validate_constant(name: str, value, positive: bool) -> None:
    """A finite real material constant, ``> 0`` (``positive``) or ``>= 0``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


def batched_element_hessians(shell: DiscreteShell, ref: torch.Tensor, deformed: torch.Tensor, block: str = "dd"):
    """Element Hessians of ``E`` energies ``W[ref_e, deformed_e]`` in one kernel call.

    Parameters
    ----------
    shell : DiscreteShell
    ref, deformed : (E, V, 3) float tensors
    block : {"dd", "rr", "rd"} (see :meth:`DiscreteShell.hessian`)

    Returns
    -------
    list of ``(stencil_index, H)``: ``H (3, 3, 3, 3, E, F)`` for the faces (index 0) and
    ``(3, 3, 4, 4, E, H)`` for the hinges (index 1, absent without bending).
    """
    return shell._element_hessians(ref, deformed, block, batched=True)


def shell_energy(ref: torch.Tensor, deformed: torch.Tensor, faces, eta: float = 1e-3,
                 mu: float = 1.0, lam: float = 1.0) -> torch.Tensor:
    """One-shot ``W[ref, deformed]`` (builds the topology each call; use :class:`DiscreteShell`
    when evaluating many times). Shapes as in :meth:`DiscreteShell.forward`.

    Examples
    --------
    >>> from shellfit.mesh import hinge
    >>> (flat, faces), (bent, _) = hinge(0.0), hinge(0.4)
    >>> round(float(shell_energy(flat, bent, faces, eta=1.0)), 12)  # folding is isometric: eta * 0.4^2
    0.16
    """
    return DiscreteShell(faces, eta=eta, mu=mu, lam=lam, num_verts=ref.shape[-2])(ref, deformed)

"""Nonlinear rotation-invariant coordinates (NRIC) of a triangle mesh: an initial path for geodesics.

A shell of fixed connectivity is described, up to rigid motion, by its edge lengths ``l_e`` and
the signed dihedral angles ``theta_e`` of its interior edges (Fröhlich & Botsch 2011; Wang et al.
2012 call them the discrete fundamental forms). Both are invariant to rigid motion, and the
discrete shell energy is, to second order, a weighted squared distance in them: the membrane term
measures relative length changes weighted by area, the bending term
``eta sum_e (theta_e - theta~_e)^2 |e|^2 / (|T1_e| + |T2_e|)``. The linear blend

.. math:: z(t) = (1 - t) z_A + t z_B, \\qquad z = (l, \\theta)

is therefore a first-order approximation of the shell-space geodesic; articulated motions (a limb
rotating about a joint), which shorten the limb under the vertex blend ``(1 - t) S_A + t S_B``,
keep their edge lengths here. Angles are blended in ``(-pi, pi]`` *without* wrapping: a hinge
never passes through ``theta = +-pi`` (its two triangles folded onto each other), it unfolds
through 0. On real scans with folded hinges (FAUST) the wrapped ("short way round") blend leads
the geodesic solve into a higher local minimum.

A blended ``z(t)`` is in general not exactly realisable by an embedding; :func:`nric_reconstruct`
finds the vertices whose coordinates are closest to it in the weighted least-squares sense

.. math:: \\min_x \\tfrac12 \\sum_e w_e (l_e(x) - l^*_e)^2 + \\tfrac12 \\sum_h w_h (\\theta_h(x) - \\theta^*_h)^2

by Levenberg-Marquardt with the exact sparse Jacobian (closed-form gradients of lengths and of
dihedral angles, Bridson et al. 2003), ``w_e = (|T1_e| + |T2_e|) / l_e^2`` and
``w_h = eta |e|^2 / (|T1_e| + |T2_e|)`` (the shell energy's own weights, measured on the blend's
lengths and the linearly blended areas). :func:`nric_path` reconstructs the blends by continuation
in ``t`` (each from the previous one, the first from ``S_A``) and places every shape by the rigid
motion that best aligns it with the linear interpolation of the end points (Procrustes), so the
initial path is equivariant to a common rigid motion of the end points.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import scipy.sparse as sp
import torch

from ..linalg import NotPositiveDefiniteError, SparseSPDSolver
from ..mesh import MeshTopology

__all__ = ["nric", "nric_jacobian", "nric_blend", "nric_reconstruct", "nric_path"]

log = logging.getLogger(__name__)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _validate_verts(verts, topology: MeshTopology, name="verts") -> np.ndarray:
    x = verts.detach().cpu().numpy() if isinstance(verts, torch.Tensor) else np.asarray(verts)
    if x.ndim != 2 or x.shape != (topology.num_verts, 3):
        raise ValueError(f"{name}: expected shape ({topology.num_verts}, 3), got {tuple(x.shape)}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: contains NaN or Inf")
    return x.astype(np.float64)


def _geometry(x: np.ndarray, topology: MeshTopology):
    """Lengths (E,), angles (H,) and the pieces of their gradients."""
    e = topology.edges.numpy()
    hv = topology.hinge_verts.numpy()
    d = x[e[:, 1]] - x[e[:, 0]]  # (E, 3)
    ln = np.linalg.norm(d, axis=1)
    xi, xj, xk, xl = (x[hv[:, c]] for c in range(4))
    eh = xj - xi
    n1 = np.cross(eh, xk - xi)
    n2 = np.cross(xl - xi, eh)
    el = np.linalg.norm(eh, axis=1)
    sin = np.einsum("hc,hc->h", np.cross(n1, n2), eh) / el
    cos = np.einsum("hc,hc->h", n1, n2)
    theta = np.arctan2(sin, cos)
    return d, ln, (xi, xj, xk, xl, eh, n1, n2, el), theta


def nric(verts, topology: MeshTopology):
    """Edge lengths and signed dihedral angles of a mesh.

    Parameters
    ----------
    verts : (V, 3) float tensor or array
    topology : MeshTopology

    Returns
    -------
    lengths : (E,) float64 array, ``|x_j - x_i|`` of ``topology.edges``
    angles : (H,) float64 array, radians in ``(-pi, pi]``, of ``topology.hinge_verts``
        (the convention of :func:`shellfit.mesh.dihedral_angles`: zero when flat, positive on a
        convex fold).

    Examples
    --------
    >>> from shellfit.geodesic.nric import nric
    >>> from shellfit.mesh import build_topology, hinge
    >>> verts, faces = hinge(angle=0.5)
    >>> l, a = nric(verts, build_topology(faces))
    >>> l.shape, round(float(a[0]), 12)
    ((5,), 0.5)
    """
    x = _validate_verts(verts, topology)
    _, ln, _, theta = _geometry(x, topology)
    return ln, theta


def nric_jacobian(verts, topology: MeshTopology) -> sp.csr_matrix:
    """Exact Jacobian ``d(l, theta)/dx``, a sparse ``(E + H, 3 V)`` matrix (dof order vertex, coordinate).

    Lengths: ``dl/dx_j = -dl/dx_i = (x_j - x_i) / l``. Angles (Bridson et al. 2003, with the
    unnormalised face normals ``n1, n2`` of :func:`shellfit.mesh.dihedral_angles`):
    ``dtheta/dx_k = -|e| n1 / |n1|^2``, ``dtheta/dx_l = -|e| n2 / |n2|^2`` and the edge vertices
    ``dtheta/dx_i = -((x_k - x_j).e n1/|n1|^2 + (x_l - x_j).e n2/|n2|^2) / |e|``,
    ``dtheta/dx_j = ((x_k - x_i).e n1/|n1|^2 + (x_l - x_i).e n2/|n2|^2) / |e|``; the four sum to zero.

    Examples
    --------
    >>> from shellfit.geodesic.nric import nric_jacobian
    >>> from shellfit.mesh import build_topology, hinge
    >>> verts, faces = hinge(angle=0.5)
    >>> nric_jacobian(verts, build_topology(faces)).shape
    (6, 12)
    """
    x = _validate_verts(verts, topology)
    return _jacobian(x, topology)


def _jacobian(x, topology):
    e = topology.edges.numpy()
    hv = topology.hinge_verts.numpy()
    nE, nH, nV = e.shape[0], hv.shape[0], x.shape[0]
    d, ln, (xi, xj, xk, xl, eh, n1, n2, el), _ = _geometry(x, topology)
    u = d / ln[:, None]
    a1 = n1 / np.einsum("hc,hc->h", n1, n1)[:, None]
    a2 = n2 / np.einsum("hc,hc->h", n2, n2)[:, None]
    gk = -el[:, None] * a1
    gl = -el[:, None] * a2
    dot = lambda p, q: np.einsum("hc,hc->h", p, q)[:, None]  # noqa: E731
    gi = -(dot(xk - xj, eh) * a1 + dot(xl - xj, eh) * a2) / el[:, None]
    gj = (dot(xk - xi, eh) * a1 + dot(xl - xi, eh) * a2) / el[:, None]
    rows = np.concatenate([np.repeat(np.arange(nE), 6), nE + np.repeat(np.arange(nH), 12)])
    c3 = np.arange(3)
    cols_l = (3 * e[:, [0, 0, 0, 1, 1, 1]] + np.tile(c3, 2)).reshape(-1)
    vals_l = np.concatenate([-u, u], 1).reshape(-1)
    cols_h = (3 * hv[:, np.repeat(np.arange(4), 3)] + np.tile(c3, 4)).reshape(-1)
    vals_h = np.concatenate([gi, gj, gk, gl], 1).reshape(-1)
    return sp.csr_matrix((np.concatenate([vals_l, vals_h]), (rows, np.concatenate([cols_l, cols_h]))),
                         shape=(nE + nH, 3 * nV))


def _edge_areas(x, topology, faces):
    """``|T1_e| + |T2_e|`` per edge (one face on the boundary); ``faces`` are ``topology.faces``, whose
    edges ``topology.face_edges`` lists."""
    f = faces
    fa = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    return np.bincount(topology.face_edges.numpy().reshape(-1), weights=np.repeat(fa, 3),
                       minlength=topology.num_edges)


def nric_blend(topology: MeshTopology, start, end, t):
    """Linear blend ``z(t) = (1 - t) z_A + t z_B`` of the NRIC of two meshes.

    Angles are blended linearly in ``(-pi, pi]`` (no wrapping: a folded hinge unfolds through 0
    rather than passing through ``+-pi``; see the module docstring).

    Returns
    -------
    lengths : (T, E) array, angles : (T, H) array (for a scalar ``t``: ``(E,)`` and ``(H,)``)

    Examples
    --------
    >>> from shellfit.geodesic.nric import nric, nric_blend
    >>> from shellfit.mesh import build_topology, hinge
    >>> va, faces = hinge(angle=0.2)
    >>> vb, _ = hinge(angle=0.6)
    >>> l, a = nric_blend(build_topology(faces), va, vb, 0.5)
    >>> round(float(a[0]), 12)
    0.4
    """
    la, ta = nric(start, topology)
    lb, tb = nric(end, topology)
    ts = np.asarray(t, dtype=np.float64)
    if not np.all(np.isfinite(ts)):
        raise ValueError(f"t: expected finite values, got {ts.tolist()}")
    tt = ts.reshape(-1, 1)
    lengths = (1 - tt) * la + tt * lb
    angles = (1 - tt) * ta + tt * tb
    return (lengths[0], angles[0]) if ts.ndim == 0 else (lengths, angles)


def nric_reconstruct(topology: MeshTopology, faces, lengths, angles, init, eta: float = 1.0,
                     areas=None, max_iter: int = 30, tol: float = 1e-10, backend: str = "auto",
                     symbolic_cache: dict | None = None):
    """Vertices whose edge lengths and dihedral angles best match ``(lengths, angles)``.

    Levenberg-Marquardt on the weighted least-squares problem of the module docstring, from
    ``init``; the damping ``mu (J^T W J)_diag-mean`` also fixes the six rigid null directions.

    Parameters
    ----------
    topology : MeshTopology
    faces : (F, 3) int array or tensor
    lengths : (E,) array, target edge lengths (positive)
    angles : (H,) array, target dihedral angles
    init : (V, 3) tensor or array, the start (e.g. :func:`~shellfit.geodesic.rotation_blend`)
    eta : float
        Bending weight (the shell's ``eta``).
    areas : (E,) array, optional
        ``|T1_e| + |T2_e|`` for the weights; default: measured on ``init``.
    max_iter : int
    tol : float
        Stop when the relative decrease of the objective is below ``tol``.

    Returns
    -------
    (V, 3) float64 array, the reconstruction (in the frame of ``init``)
    """
    x = _validate_verts(init, topology, "init")
    f = faces.cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    L = np.asarray(lengths, dtype=np.float64).reshape(-1)
    A = np.asarray(angles, dtype=np.float64).reshape(-1)
    nE, nH = topology.num_edges, topology.num_hinges
    if L.shape[0] != nE or not np.all(L > 0):
        raise ValueError(f"lengths: expected {nE} positive values, got shape {L.shape}")
    if A.shape[0] != nH or not np.all(np.isfinite(A)):
        raise ValueError(f"angles: expected {nH} finite values, got shape {A.shape}")
    if not (np.isfinite(eta) and eta >= 0):
        raise ValueError(f"eta: expected a finite number >= 0, got {eta!r}")
    ar = _edge_areas(x, topology, f) if areas is None else np.asarray(areas, dtype=np.float64)
    he = topology.hinge_edges.numpy()
    w = np.concatenate([ar / L ** 2, eta * L[he] ** 2 / ar[he]])
    sw = np.sqrt(w)
    target = np.concatenate([L, A])
    cache = {} if symbolic_cache is None else symbolic_cache

    def resid(xx):
        _, ln, _, th = _geometry(xx, topology)
        r = np.concatenate([ln - L, _wrap(th - A)])
        return sw * r

    r = resid(x)
    F = 0.5 * float(r @ r)
    mu = 1e-4
    for it in range(max_iter):
        J = sp.diags(sw) @ _jacobian(x, topology)
        JtJ = (J.T @ J).tocsr()
        gr = J.T @ r
        scale = float(JtJ.diagonal().mean())
        improved = False
        for _ in range(12):
            try:
                dx = -SparseSPDSolver(JtJ + sp.identity(JtJ.shape[0], format="csr") * (mu * scale), backend,
                                      cache, mode="auto").solve(gr)
            except NotPositiveDefiniteError:
                mu *= 10
                continue
            xn = x + dx.reshape(-1, 3)
            rn = resid(xn)
            Fn = 0.5 * float(rn @ rn)
            if np.isfinite(Fn) and Fn < F:
                improved = True
                break
            mu *= 4
        if not improved:
            break
        dec = (F - Fn) / max(F, 1e-300)
        x, r, F = xn, rn, Fn
        mu = max(mu / 3, 1e-12)
        if dec < tol:
            break
    log.debug("nric_reconstruct: %d iterations, objective %.3e", it + 1, F)
    return x


def _align(x, target):
    """``x`` moved by the rigid motion minimising ``sum_v |R x_v + t - target_v|^2`` (Kabsch)."""
    cx, ct = x.mean(0), target.mean(0)
    H = (x - cx).T @ (target - ct)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return (x - cx) @ R.T + ct


def nric_path(shell, start: torch.Tensor, end: torch.Tensor, steps: int, substeps: int | None = None,
              max_iter: int = 8, times=None, angle_weight: float = 0.1) -> torch.Tensor:
    """Initial path ``(K + 1, V, 3)`` for the ``K``-step geodesic: NRIC blend, reconstructed.

    The blends :func:`nric_blend` at ``t = j / (K substeps)`` are reconstructed by
    :func:`nric_reconstruct` in order, each started from the previous reconstruction (the first
    from ``start``): a continuation in ``t`` that follows large articulations without folding
    triangles. The shapes at ``t = k / K`` are kept and rigidly aligned with the linear
    interpolation ``(1 - t) S_A + t S_B`` (least-squares rotation and translation); the end
    points are returned unchanged. Equivariant to a common rigid motion of ``start`` and ``end``;
    when ``end`` is a rigid motion of ``start`` every inner shape is one too (zero path energy).

    Parameters
    ----------
    shell : DiscreteShell
        Topology and ``eta`` (the bending weight of the reconstruction).
    start, end : (V, 3) float tensors
    steps : int
        ``K >= 1``.
    substeps : int, optional
        Continuation steps per path step; default ``ceil(4 / K)`` (at least four in all).
    max_iter : int
        Levenberg-Marquardt iterations per reconstruction.
    angle_weight : float
        The reconstruction weights the angle residuals by ``angle_weight * shell.eta`` (see
        :func:`nric_reconstruct`). 0.1 was chosen on the FAUST pairs of ``bench_core`` (K = 2
        midpoint solves of 6-10 Newton iterations; 1: 9-17; 1e-3: another, higher local minimum
        on low_reg_000 -> 003) and checked on held-out FAUST pairs (``notes``/README).
    times : sequence of floats in (0, 1], optional
        Return the reconstructions at these ``t`` instead (``(T, V, 3)``, aligned the same way;
        e.g. ``[0.5]`` for a geodesic midpoint guess); the continuation runs up to ``max(times)``
        in steps of at most ``1 / (K substeps)``.

    Returns
    -------
    (K + 1, V, 3) tensor (or ``(T, V, 3)`` with ``times``), dtype and device of ``start``.

    Examples
    --------
    >>> from shellfit.geodesic.nric import nric_path
    >>> from shellfit.shell import sphere_shell
    >>> shell, verts, end = sphere_shell()  # eta = 1e-2 on a 42-vertex sphere; end: stretched 1.3x along z
    >>> nric_path(shell, verts, end, 4).shape
    torch.Size([5, 42, 3])
    """
    K = int(steps)
    if K < 1:
        raise ValueError(f"steps: expected K >= 1, got {steps!r}")
    topo = shell.topology
    faces = shell.faces.cpu().numpy()
    a = _validate_verts(start, topo, "start")
    b = _validate_verts(end, topo, "end")
    if not (math.isfinite(angle_weight) and angle_weight >= 0):
        raise ValueError(f"angle_weight: expected a finite number >= 0, got {angle_weight!r}")
    ns = max(1, math.ceil(4 / K)) if substeps is None else int(substeps)
    if ns < 1:
        raise ValueError(f"substeps: expected a positive integer, got {substeps!r}")
    if times is None:
        keep = [k / K for k in range(1, K)]
    else:
        keep = [float(t) for t in np.asarray(times, dtype=np.float64).reshape(-1)]
        if not keep or not all(0 < t <= 1 for t in keep):
            raise ValueError(f"times: expected values in (0, 1], got {keep}")
    out = {}
    if keep:
        h = 1.0 / (K * ns)
        grid = sorted(set(np.round(np.arange(1, math.ceil(max(keep) / h - 1e-9) + 1) * h, 12).tolist())
                      | set(np.round(keep, 12).tolist()))
        grid = [t for t in grid if t <= max(keep) + 1e-12]
        L, Th = nric_blend(topo, a, b, grid)
        ar_a, ar_b = _edge_areas(a, topo, faces), _edge_areas(b, topo, faces)
        cache: dict = {}
        x = a
        for j, t in enumerate(grid):
            x = nric_reconstruct(topo, faces, L[j], Th[j], x, eta=angle_weight * float(shell.eta),
                                 areas=(1 - t) * ar_a + t * ar_b,
                                 max_iter=max_iter, symbolic_cache=cache)
            out[round(t, 12)] = x
    shapes = [_align(out[round(t, 12)], (1 - t) * a + t * b) for t in keep]
    if times is None:
        shapes = [a] + shapes + [b]
    return torch.as_tensor(np.stack(shapes), dtype=start.dtype, device=start.device)

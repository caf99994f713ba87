"""Functions on a mesh used to constrain functional maps, and their spectral coefficients.

All descriptors are computed from the Laplace–Beltrami eigenpairs of an :class:`LBBasis`:

* heat kernel signature (Sun, Ovsjanikov & Guibas 2009)
  :math:`\\mathrm{HKS}(x, t) = \\sum_k e^{-t\\lambda_k} \\phi_k(x)^2`;
* wave kernel signature (Aubry, Schlickewei & Cremers 2011)
  :math:`\\mathrm{WKS}(x, e) = \\sum_k \\phi_k(x)^2 \\exp(-(e - \\log\\lambda_k)^2 / 2\\sigma^2) / C_e`;
* landmark heat / wave kernel maps :math:`\\sum_k w_k \\phi_k(x) \\phi_k(l)` for a landmark ``l``
  (Ovsjanikov et al. 2010);
* segment indicator functions, per-vertex colour channels and any user function.

Descriptors are intrinsic: they depend on vertex order only through the order of their rows,
so a permuted mesh gives permuted descriptors.
"""
from __future__ import annotations

import numpy as np

from .laplacian import LBBasis

__all__ = [
    "heat_kernel_signature",
    "wave_kernel_signature",
    "landmark_heat_kernel",
    "landmark_wave_kernel",
    "segment_indicators",
    "color_channels",
    "default_times",
    "default_energies",
    "normalize_functions",
    "project_functions",
    "default_descriptors",
]


def _nonconstant(basis: LBBasis, k: int | None):
    k = basis.k if k is None else min(int(k), basis.k)
    ev, phi = basis.evals[:k], basis.evecs[:, :k]
    keep = ev > 1e-8 * max(ev.max(), 1e-30)
    return ev[keep], phi[:, keep]


def default_times(basis: LBBasis, n: int = 16, k: int | None = None) -> np.ndarray:
    """``n`` log-spaced diffusion times between ``4 ln 10 / lambda_max`` and ``4 ln 10 / lambda_min`` (Sun et al. 2009)."""
    ev, _ = _nonconstant(basis, k)
    if ev.size == 0:
        raise ValueError("basis: no non-constant eigenpair to build heat kernels from")
    return np.geomspace(4 * np.log(10) / ev[-1], 4 * np.log(10) / ev[0], n)


def default_energies(basis: LBBasis, n: int = 32, k: int | None = None):
    """``(energies (n,), sigma)``: log-eigenvalue grid and bandwidth of Aubry et al. 2011."""
    ev, _ = _nonconstant(basis, k)
    if ev.size == 0:
        raise ValueError("basis: no non-constant eigenpair to build wave kernels from")
    lo, hi = np.log(ev[0]), np.log(ev[-1])
    sigma = 7.0 * (hi - lo) / n
    e = np.linspace(lo + 2 * sigma, hi - 2 * sigma, n) if hi - lo > 4 * sigma else np.linspace(lo, hi, n)
    return e, sigma


def heat_kernel_signature(basis: LBBasis, times=None, k: int | None = None, scaled: bool = True) -> np.ndarray:
    """Heat kernel signature ``(V, T)``.

    Parameters
    ----------
    basis : LBBasis
    times : (T,) float array, optional (default :func:`default_times`)
    k : int, optional
        Number of eigenpairs used (all by default).
    scaled : bool
        Divide each column by its heat trace ``sum_k exp(-t lambda_k)``.
    """
    times = default_times(basis, k=k) if times is None else np.atleast_1d(np.asarray(times, dtype=np.float64))
    ev, phi = _nonconstant(basis, k)
    coef = np.exp(-np.outer(ev, times))  # (k, T)
    hks = (phi**2) @ coef  # (V, T)
    if scaled:
        hks = hks / coef.sum(0, keepdims=True)
    return hks


def wave_kernel_signature(basis: LBBasis, energies=None, sigma: float | None = None, k: int | None = None,
                          scaled: bool = True) -> np.ndarray:
    """Wave kernel signature ``(V, E)`` with log-normal band filters of width ``sigma``."""
    ev, phi = _nonconstant(basis, k)
    if energies is None:
        energies, s0 = default_energies(basis, k=k)
        sigma = s0 if sigma is None else sigma
    elif sigma is None:
        raise ValueError("sigma: required when energies are given")
    energies = np.atleast_1d(np.asarray(energies, dtype=np.float64))
    coef = np.exp(-((energies[None, :] - np.log(ev)[:, None]) ** 2) / (2 * sigma**2))  # (k, E)
    wks = (phi**2) @ coef
    if scaled:
        wks = wks / np.maximum(coef.sum(0, keepdims=True), 1e-300)
    return wks


def landmark_heat_kernel(basis: LBBasis, landmarks, times=None, k: int | None = None) -> np.ndarray:
    """Heat kernel maps ``k_t(x, l)`` for each landmark index ``l`` and time ``t``: ``(V, L * T)``
    (landmark-major columns)."""
    lm = _validate_landmarks(landmarks, basis.num_verts)
    times = default_times(basis, n=8, k=k) if times is None else np.atleast_1d(np.asarray(times, dtype=np.float64))
    ev, phi = _nonconstant(basis, k)
    coef = np.exp(-np.outer(ev, times))  # (k, T)
    out = np.einsum("vk,lk,kt->vlt", phi, phi[lm], coef)
    return out.reshape(basis.num_verts, -1)


def landmark_wave_kernel(basis: LBBasis, landmarks, energies=None, sigma: float | None = None,
                         k: int | None = None) -> np.ndarray:
    """Wave kernel maps for each landmark and energy: ``(V, L * E)`` (landmark-major columns)."""
    lm = _validate_landmarks(landmarks, basis.num_verts)
    ev, phi = _nonconstant(basis, k)
    if energies is None:
        energies, s0 = default_energies(basis, n=8, k=k)
        sigma = s0 if sigma is None else sigma
    elif sigma is None:
        raise ValueError("sigma: required when energies are given")
    energies = np.atleast_1d(np.asarray(energies, dtype=np.float64))
    coef = np.exp(-((energies[None, :] - np.log(ev)[:, None]) ** 2) / (2 * sigma**2))
    coef = coef / np.maximum(coef.sum(0, keepdims=True), 1e-300)
    out = np.einsum("vk,lk,kt->vlt", phi, phi[lm], coef)
    return out.reshape(basis.num_verts, -1)


def segment_indicators(labels, num_segments: int | None = None) -> np.ndarray:
    """Indicator functions ``(V, S)`` of integer segment labels ``(V,)`` (label ``s`` -> column ``s``)."""
    lab = np.asarray(labels)
    if lab.ndim != 1 or not np.issubdtype(lab.dtype, np.integer):
        raise ValueError(f"labels: expected a 1-D integer array, got shape {lab.shape} dtype {lab.dtype}")
    if lab.size and lab.min() < 0:
        raise ValueError(f"labels: expected non-negative labels, got {int(lab.min())}")
    s = int(lab.max()) + 1 if num_segments is None else int(num_segments)
    if lab.size and lab.max() >= s:
        raise ValueError(f"num_segments: {s} is smaller than the largest label + 1 ({int(lab.max()) + 1})")
    out = np.zeros((lab.size, s))
    out[np.arange(lab.size), lab] = 1.0
    return out


def color_channels(colors) -> np.ndarray:
    """Per-vertex colours ``(V, C)`` (uint8 or floats in [0, 1]) as float functions in [0, 1]."""
    c = np.asarray(colors)
    if c.ndim != 2:
        raise ValueError(f"colors: expected (V, C), got shape {c.shape}")
    c = c.astype(np.float64) / 255.0 if np.issubdtype(c.dtype, np.integer) else c.astype(np.float64)
    return c


def normalize_functions(basis: LBBasis, funcs: np.ndarray) -> np.ndarray:
    """Divide each column by its L2 norm in the mass inner product ``sqrt(f^T M f)``."""
    f = np.asarray(funcs, dtype=np.float64).reshape(basis.num_verts, -1)
    nrm = np.sqrt(np.einsum("vp,vp->p", f, basis.mass @ f))
    return f / np.where(nrm > 0, nrm, 1.0)


def project_functions(basis: LBBasis, funcs, k: int | None = None, normalize: bool = True) -> np.ndarray:
    """Spectral coefficients ``Phi^T M f`` of user functions ``(V,) or (V, p)`` -> ``(k, p)``."""
    f = np.asarray(funcs, dtype=np.float64)
    if f.shape[0] != basis.num_verts:
        raise ValueError(f"funcs: expected {basis.num_verts} rows, got shape {f.shape}")
    f = f.reshape(basis.num_verts, -1)
    if normalize:
        f = normalize_functions(basis, f)
    return basis.project(f, k)


def default_descriptors(basis: LBBasis, n_wks: int = 32, n_hks: int = 0, k: int | None = None,
                        every: int = 1) -> np.ndarray:
    """The default descriptor stack (WKS, optionally HKS), L2-normalised columns ``(V, p)``."""
    cols = []
    if n_wks:
        cols.append(wave_kernel_signature(basis, energies=default_energies(basis, n=n_wks, k=k)[0],
                                          sigma=default_energies(basis, n=n_wks, k=k)[1], k=k))
    if n_hks:
        cols.append(heat_kernel_signature(basis, times=default_times(basis, n=n_hks, k=k), k=k))
    if not cols:
        raise ValueError("n_wks, n_hks: at least one descriptor family is needed")
    d = np.concatenate(cols, 1)[:, ::every]
    return normalize_functions(basis, d)


def _validate_landmarks(landmarks, num_verts: int) -> np.ndarray:
    lm = np.atleast_1d(np.asarray(landmarks))
    if lm.ndim != 1 or not np.issubdtype(lm.dtype, np.integer):
        raise ValueError(f"landmarks: expected a 1-D integer array of vertex indices, got shape {lm.shape}")
    if lm.size and (lm.min() < 0 or lm.max() >= num_verts):
        raise ValueError(f"landmarks: indices must lie in [0, {num_verts}), got range [{lm.min()}, {lm.max()}]")
    return lm.astype(np.int64)

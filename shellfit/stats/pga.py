"""Shell PGA (Heeren, Zhang, Rumpf, Smith, "Principal geodesic analysis in the space of discrete
shells", Computer Graphics Forum / SGP 2018): principal geodesic analysis at the geodesic mean,
with principal variations and a nonlinear submanifold built from weighted elastic averages.
"""
from __future__ import annotations

import logging
import os
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from shellfit.mesh import apply_rigid, generalized_procrustes, procrustes

from ._base import ShapeModel, validate_n_modes, validate_shapes, warn_inconsistent_folds
from .parallel import (
    ShellSpec,
    default_settings,
    elastic_average_task,
    executor_pool,
    parallel_map,
    reflect_task,
    validate_executor,
)

__all__ = ["ShellPGA", "ProjectionCache"]

log = logging.getLogger(__name__)


@dataclass
class ProjectionCache:
    """Work shared by the projections of one shape onto a :class:`ShellPGA` model with different
    numbers of modes (made by :meth:`ShellPGA.projection_cache`).

    Attributes
    ----------
    source : (V, 3) the shape as given; verts : (V, 3) the shape rigidly aligned onto the mean
    path : (K + 1, V, 3) or None, the ``K``-step geodesic from the mean (``path[1]`` = log shell)
    fine : dict ``m -> (m K + 1, V, 3)``, the ``m K``-step geodesics (``[1]`` = scaled log shell)
    solutions : dict ``J -> (weights (2J+1,), m)``, the optimised weights per number of modes
    cpu_seconds : dict, process CPU time spent per stage
    """

    source: torch.Tensor
    verts: torch.Tensor
    path: torch.Tensor | None = None
    fine: dict = field(default_factory=dict)
    solutions: dict = field(default_factory=dict)
    cpu_seconds: dict = field(default_factory=dict)


class _WeightsConverged(Exception):
    """Raised by the objective of :meth:`ShellPGA._optimise_weights` to end L-BFGS early."""


class ShellPGA(ShapeModel):
    r"""Principal geodesic analysis in the space of discrete shells.

    Fitting (``n`` shapes, ``K`` time steps):

    1. Geodesic mean ("spider"): ``mean`` and ``n`` discrete geodesics ``(mean = s_i0, s_i1, ...,
       s_iK = s_i)`` minimising the sum of path energies ``K sum_k W[s_{i,k-1}, s_{ik}]``.
    2. Log shells ``s_i1`` (first inner shapes); the discrete logarithm is ``log_i = K (s_i1 - mean)``.
    3. Discrete Gram matrix by polarisation,

       .. math::
           D_{ii} = K^2 W[\bar s, s_{i1}], \quad
           D_{ij} = \tfrac{K^2}{2} (W[s_{i1}, s_{j1}] + W[s_{j1}, s_{i1}]), \quad
           C_{ij} = \tfrac12 (D_{ii} + D_{jj} - D_{ij}),

       so that ``C_ij ~ g(log_i, log_j)`` with the metric ``g(v, v) = 1/2 v^T Hess W v`` for which
       ``W[s, s + v] ~ g(v, v)``. The covariance is ``C / n`` (population normalisation); its
       eigenvalues ``lambda_j`` are the variances and its unit eigenvectors ``a_j`` the columns of
       ``eigenvectors``. The number of modes ``J`` is given or chosen by explained variance.
    4. Principal variations: ``p_{+j}`` is the elastic average of the log shells ``s_i1`` with
       ``a_ij > 0`` and of their geodesic reflections through the mean, ``reflect(mean, s_i1)``, for
       ``a_ij < 0``, with weights ``|a_ij| / sum_i |a_ij|``; ``p_{-j}`` swaps the roles. To first
       order ``K (p_{+j} - mean) = rho_j e_j`` with ``e_j`` the unit principal direction and
       ``rho_j = sqrt(n lambda_j) / sum_i |a_ij|``.
    5. The nonlinear submanifold ``M_J`` = weighted elastic averages of the ``2J + 1`` anchors
       ``{mean, p_{+1}, p_{-1}, ..., p_{+J}, p_{-J}}`` (weights on the simplex); shapes further away
       are reached by shooting the exponential map from the mean through a point of ``M_J``.

    Projection of a shape ``s`` (:meth:`project`): compute its log shell (first step of the
    ``K``-step geodesic from the mean); scale it down by an integer ``m`` so that its
    tangent coordinates lie in the local polyhedron ``sum_j |x_j| / rho_{+-j} < 1`` spanned by the
    anchors (the scaled log shell ``q`` is the first step of the ``m K``-step geodesic, i.e. the
    log shell scaled along the geodesic rather than linearly, which would add membrane strain);
    minimise ``W[q, x(w)]`` over the simplex weights ``w`` (softmax parametrisation, L-BFGS,
    gradients through the implicit adjoint of the elastic average); shoot ``m K`` steps from the mean
    through ``x(w*)`` to rescale. The result is the weights, model coordinates and reconstruction.
    For a curve over the number of modes (generalisation), :meth:`project_modes` computes the log
    shell once per shape and every scaled log shell once per scale ``m``, and can start each
    weight optimisation from the solution with one mode less where that is better than the
    linear prediction (:class:`ProjectionCache`).

    Parameters
    ----------
    eta, mu, lam : float
        Shell energy constants (bending weight, Lamé constants).
    steps : int
        ``K``, time steps of each geodesic from the mean.
    n_modes, variance : see :class:`~shellfit.stats.EuclideanPCA`.
    settings : shellfit.geodesic.NewtonSettings, optional
        Default ``NewtonSettings(tol=1e-6)`` (:func:`~shellfit.stats.parallel.default_settings`).
    executor : {"serial", "process", "ray"}
        Where the independent computations run: the ``N`` path solves of every sweep of the
        geodesic mean, one reflection per shape, one elastic average per principal variation.
        Results are the same for every executor.
    max_workers : int, optional
    projection_iters : int
        L-BFGS iterations of the projection onto ``M_J`` (at most).
    projection_rtol : float
        Stop the weight optimisation earlier once the best objective has decreased by less than
        ``projection_rtol`` (relative) over the last three evaluations; 0 runs all
        ``projection_iters`` iterations. Default 1e-6 (on FAUST the objective then differs from
        the 25-iteration result by ~1e-5 relative while a third of the evaluations are saved;
        ``experiments/results/bench_stats_projection*.json``).
    method : {"submanifold", "tangent"}
        Default of :meth:`project`, :meth:`reconstruct`, :meth:`shape` and :meth:`sample`: the
        nonlinear submanifold ``M_J`` (weights optimised, then shooting), or the cheaper tangent
        version (shoot ``K`` steps along the linear combination of the principal directions).
    prealign : bool
        Rigidly align the inputs (generalised Procrustes) and every projected shape (onto the
        mean) first. The model is unchanged by this, since ``W`` is invariant to rigid motions of
        either argument; it only gives the Newton solvers good linear initial guesses (rotated
        inputs otherwise cost many more iterations). Default True.

    Attributes (after :meth:`fit`)
    ------------------------------
    mean : (V, 3); log_shells : (n, V, 3); reflections : (n, V, 3)
    variations : (J, 2, V, 3), ``variations[j, 0] = p_{+j}``, ``variations[j, 1] = p_{-j}``
    gram : (n, n) polarised Gram matrix ``C``; eigenvalues (r,), eigenvectors (n, r)
    mean_energy : float, the spider's total path energy

    Examples
    --------
    >>> from shellfit.mesh import bend_cylinder, cylinder
    >>> from shellfit.stats import ShellPGA, mean_vertex_distance
    >>> tube, faces = cylinder(6, 4, length=1.0)
    >>> bent = torch.stack([bend_cylinder(tube, a) for a in (-0.6, -0.2, 0.2, 0.6)])
    >>> model = ShellPGA(eta=1e-2, steps=2).fit(bent, faces)
    >>> res = model.project(bend_cylinder(tube, 0.4), n_modes=1)  # a shape not in the data
    >>> bool(mean_vertex_distance(bend_cylinder(tube, 0.4), res["reconstruction"]) < 0.01)
    True
    """

    kind = "pga"

    def __init__(self, eta: float = 1e-3, mu: float = 1.0, lam: float = 1.0, steps: int = 4,
                 n_modes: int | None = None, variance: float | None = None, settings=None,
                 executor: str = "serial", max_workers: int | None = None, projection_iters: int = 25,
                 prealign: bool = True, method: str = "submanifold", projection_rtol: float = 1e-6):
        super().__init__(n_modes, variance)
        if not eta >= 0:
            raise ValueError(f"eta: expected a non-negative bending weight, got {eta}")
        if not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps: expected a positive integer number of time steps, got {steps!r}")
        self.eta, self.mu, self.lam, self.steps = float(eta), float(mu), float(lam), int(steps)
        self.settings = settings
        self.executor = validate_executor(executor)
        self.max_workers = max_workers
        self.projection_iters = int(projection_iters)
        if not projection_rtol >= 0:
            raise ValueError(f"projection_rtol: expected a non-negative tolerance, got {projection_rtol}")
        self.projection_rtol = float(projection_rtol)
        self.prealign = bool(prealign)
        if method not in ("submanifold", "tangent"):
            raise ValueError(f"method: expected 'submanifold' or 'tangent', got {method!r}")
        self.method = method
        self.log_shells = self.reflections = self.variations = self.gram = None
        self.mean_energy = float("nan")
        self._shell = None
        self._anchor_coords = None
        self.sample_redraws, self.sample_redraw_norms = 0, []

    # ----------------------------------------------------------------- persistence
    def _params(self):
        return {"eta": self.eta, "mu": self.mu, "lam": self.lam, "steps": self.steps,
                "projection_iters": self.projection_iters,
                "projection_rtol": self.projection_rtol, "prealign": self.prealign, "method": self.method,
                "mean_energy": float(self.mean_energy)}

    def _extra_arrays(self):
        return {"log_shells": self.log_shells, "reflections": self.reflections,
                "variations": self.variations, "gram": self.gram}

    def _restore(self, meta, arrays):
        self.eta, self.mu, self.lam = float(meta["eta"]), float(meta["mu"]), float(meta["lam"])
        self.steps = int(meta["steps"])
        self.projection_iters = int(meta.get("projection_iters", 25))
        self.projection_rtol = float(meta.get("projection_rtol", 1e-6))  # files of the first version: default
        self.mean_energy = float(meta.get("mean_energy", float("nan")))
        self.settings, self.executor, self.max_workers = None, "serial", None
        self.prealign = bool(meta.get("prealign", True))
        self.method = meta.get("method", "submanifold")
        for k in ("log_shells", "reflections", "variations"):
            setattr(self, k, torch.as_tensor(arrays[k], dtype=torch.float64))
        self.gram = np.asarray(arrays["gram"], dtype=np.float64)
        self._shell, self._anchor_coords = None, None
        self.sample_redraws, self.sample_redraw_norms = 0, []

    @property
    def spec(self) -> ShellSpec:
        return ShellSpec.of(self.faces, self.eta, self.mu, self.lam)

    @property
    def newton_settings(self):
        """The solver settings in use: ``settings`` or :func:`~shellfit.stats.parallel.default_settings`."""
        return default_settings(self.settings)

    @property
    def shell(self):
        """The :class:`~shellfit.shell.DiscreteShell` of the model's topology (built on first use)."""
        if self.faces is None:
            raise RuntimeError("ShellPGA: call fit() first")
        if self._shell is None:
            self._shell = self.spec.build()
        return self._shell

    @property
    def num_modes_available(self) -> int:
        self._check_fitted()
        return int(self.variations.shape[0])

    # ----------------------------------------------------------------- fitting
    def fit(self, verts, faces) -> "ShellPGA":
        """Build the model from ``verts (N, V, 3)`` in dense correspondence with ``faces (F, 3)``."""
        from shellfit.geodesic import geodesic_mean

        t0 = time.perf_counter()
        verts, faces = validate_shapes(verts, faces)
        warn_inconsistent_folds(verts, faces)
        if self.prealign:  # W is rigid-invariant: this only gives the solvers good linear initial guesses
            verts = generalized_procrustes(verts)[0]
        self.faces, self._shell, self._anchor_coords = faces, None, None
        with executor_pool(self.executor, self.max_workers) as pool:
            return self._fit(verts, geodesic_mean, pool, t0)

    def _fit(self, verts, geodesic_mean, pool, t0):
        n = verts.shape[0]
        workers = (self.max_workers or os.cpu_count() or 1) if self.executor == "process" else 1
        res = geodesic_mean(self.shell, verts, steps=self.steps, settings=self.newton_settings, executor=pool,
                            workers=workers)
        self.mean = torch.as_tensor(res.mean, dtype=torch.float64).detach()
        self.mean_energy = float(res.energy)
        self.log_shells = torch.as_tensor(res.paths, dtype=torch.float64)[:, 1].detach().clone()  # (n, V, 3)
        self.gram = self._polarised_gram(self.log_shells)
        self._set_spectrum(self.gram, n, abs_tol=1e-12 * float(self._mean_area()))
        t1 = time.perf_counter()
        spec = self.spec
        refl = parallel_map(reflect_task, [(spec, self.mean, s, self.newton_settings) for s in self.log_shells], pool=pool)
        self.reflections = torch.stack(refl) if refl else torch.zeros_like(self.log_shells)
        self.variations = self._principal_variations(self.n_modes, pool)
        self.fit_seconds = time.perf_counter() - t0
        self.timings = {"geodesic_mean_and_gram": t1 - t0, "reflections_and_variations": self.fit_seconds - (t1 - t0),
                        "spider_iterations": int(res.iterations), "spider_converged": bool(res.converged)}
        log.info("ShellPGA: %d shapes, %d modes: mean %.2fs, variations %.2fs", n, self.n_modes,
                 t1 - t0, self.fit_seconds - (t1 - t0))
        return self

    def _mean_area(self):
        from shellfit.mesh import mesh_area

        return mesh_area(self.mean, self.faces)

    @torch.no_grad()
    def _energy(self, ref, deformed) -> np.ndarray:
        return torch.as_tensor(self.shell(ref, deformed)).detach().double().numpy()

    def _polarised_gram(self, s1) -> np.ndarray:
        k2 = self.steps ** 2
        n = s1.shape[0]
        dii = k2 * self._energy(self.mean.expand_as(s1), s1)  # (n,)
        wij = self._energy(s1[:, None].expand(n, n, *s1.shape[1:]), s1[None].expand(n, n, *s1.shape[1:]))
        dij = 0.5 * k2 * (wij + wij.T)
        np.fill_diagonal(dij, 0.0)
        return 0.5 * (dii[:, None] + dii[None, :] - dij)

    def tangent_coordinates(self, first, n_modes: int | None = None) -> np.ndarray:
        """Coordinates ``x_j = g(K (first - mean), e_j)`` of a first-step shape ``first (..., V, 3)``
        along the unit principal directions, by polarisation against the log shells, ``(..., J)``."""
        first = torch.as_tensor(first, dtype=torch.float64)
        j = validate_n_modes(n_modes if n_modes is not None else self.eigenvalues.shape[0], self.eigenvalues.shape[0])
        batch = first.shape[:-2]
        q = first.reshape(-1, *first.shape[-2:])  # (b, V, 3)
        b, n = q.shape[0], self.log_shells.shape[0]
        k2 = self.steps ** 2
        dqq = k2 * self._energy(self.mean.expand_as(q), q)  # (b,)
        dii = np.diag(self.gram)  # (n,)
        qe = q[:, None].expand(b, n, *q.shape[1:])
        se = self.log_shells[None].expand(b, n, *q.shape[1:])
        dqi = 0.5 * k2 * (self._energy(qe, se) + self._energy(se, qe))  # (b, n)
        cqi = 0.5 * (dqq[:, None] + dii[None, :] - dqi)
        x = cqi @ self.eigenvectors[:, :j] / np.sqrt(n * self.eigenvalues[:j])
        return x.reshape(*batch, j)

    def _principal_variations(self, n_modes: int, pool=None) -> torch.Tensor:
        nv = self.mean.shape[0]
        if n_modes == 0:
            return torch.zeros(0, 2, nv, 3, dtype=torch.float64)
        tasks = []
        for j in range(n_modes):
            for sign in (1.0, -1.0):
                a = torch.as_tensor(sign * self.eigenvectors[:, j])
                shapes = torch.where((a >= 0)[:, None, None], self.log_shells, self.reflections)
                w = a.abs() / a.abs().sum()
                init = self.mean + torch.einsum("i,ivk->vk", a / a.abs().sum(), self.log_shells - self.mean)
                tasks.append((self.spec, shapes, w, init, self.newton_settings))
        out = parallel_map(elastic_average_task, tasks, pool=pool)
        return torch.stack(out).reshape(n_modes, 2, nv, 3)

    # ----------------------------------------------------------------- submanifold
    def anchors(self, n_modes: int | None = None) -> torch.Tensor:
        """``{mean, p_+1, p_-1, ..., p_+J, p_-J}`` as ``(2J + 1, V, 3)``."""
        j = validate_n_modes(n_modes if n_modes is not None else self.n_modes, self.num_modes_available)
        return torch.cat([self.mean[None], self.variations[:j].reshape(2 * j, *self.mean.shape)])

    def _radii(self, j: int) -> np.ndarray:
        """``rho (J, 2)``: tangent coordinate of ``p_{+j}`` (``> 0``) and ``-`` that of ``p_{-j}``."""
        if self._anchor_coords is None or self._anchor_coords.shape[0] < 2 * self.num_modes_available:
            pv = self.variations.reshape(-1, *self.mean.shape)
            self._anchor_coords = self.tangent_coordinates(pv, self.num_modes_available)  # (2J_all, J_all)
        idx = np.arange(j)
        rho = np.stack([self._anchor_coords[2 * idx, idx], -self._anchor_coords[2 * idx + 1, idx]], 1)
        return np.maximum(rho, 1e-12)

    def submanifold(self, n_modes: int | None = None, settings=None) -> "Submanifold":
        """``M_J`` as a :class:`~shellfit.stats.submanifold.Submanifold` (weights -> point, weight
        Jacobian, differentiable point) on :meth:`anchors`; ``settings`` of its elastic averages
        (default the model's Newton settings)."""
        from .submanifold import Submanifold

        self._check_fitted()
        return Submanifold(self.shell, self.anchors(n_modes), self.newton_settings if settings is None else settings)

    def submanifold_point(self, weights, differentiable: bool = False) -> torch.Tensor:
        """The point of ``M_J`` with simplex ``weights (2J + 1,)`` (order of :meth:`anchors`), ``(V, 3)``.

        With ``differentiable=True`` the result carries gradients w.r.t. ``weights`` (implicit
        adjoint of the elastic average). Evaluated by :meth:`submanifold`.
        """
        self._check_fitted()
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.dim() != 1 or w.shape[0] % 2 != 1:
            raise ValueError(f"weights: expected shape (2J + 1,), got {tuple(w.shape)}")
        sub = self.submanifold((w.shape[0] - 1) // 2)
        if differentiable:
            return sub.differentiable(w)
        if (w.detach() < -1e-12).any():
            raise ValueError("weights: expected non-negative weights on the simplex")
        wd = w.detach().numpy()
        return sub.point(wd / wd.sum(), init=sub.linear_guess(wd))

    def _linear_weights(self, x: np.ndarray):
        """Simplex weights ``(2J+1,)`` and integer scale ``m`` placing tangent coordinates ``x (J,)``."""
        j = x.shape[0]
        rho = self._radii(j)
        ratio = np.where(x >= 0, x / rho[:, 0], -x / rho[:, 1])
        m = max(1, int(math.ceil(ratio.sum() / 0.9))) if j else 1
        w = np.zeros(2 * j + 1)
        w[1::2] = np.where(x >= 0, ratio, 0.0) / m
        w[2::2] = np.where(x < 0, ratio, 0.0) / m
        w[0] = 1.0 - w[1:].sum()
        return w, m

    def _shoot(self, first, total_steps: int) -> torch.Tensor:
        from shellfit.geodesic import exp_map

        if total_steps == 1:
            return first
        return torch.as_tensor(exp_map(self.shell, self.mean, first, total_steps, settings=self.newton_settings)[-1]).detach()

    def shape(self, z, method: str | None = None) -> torch.Tensor:
        """Shape ``(V, 3)`` at model coordinates ``z (J,)`` (standard deviations along the modes).

        ``method="submanifold"``: the point of ``M_J`` with the linearly predicted weights, shot
        ``m K`` steps; ``"tangent"``: shoot ``K`` steps along ``sum_j z_j sqrt(lambda_j) e_j``.
        """
        self._check_fitted()
        method = self.method if method is None else method
        z = np.asarray(torch.as_tensor(z, dtype=torch.float64).detach().numpy(), dtype=np.float64).reshape(-1)
        j = validate_n_modes(z.shape[0], self.num_modes_available, name="z.shape[0]")
        x = z * np.sqrt(self.eigenvalues[:j])
        if j == 0:
            return self.mean.clone()
        if method == "tangent":
            return self._shoot(self.mean + self.tangent_direction(x), self.steps)
        if method != "submanifold":
            raise ValueError(f"method: expected 'submanifold' or 'tangent', got {method!r}")
        w, m = self._linear_weights(x)
        return self._shoot(self.submanifold_point(w), m * self.steps)

    def tangent_direction(self, x) -> torch.Tensor:
        """First-step displacement ``sum_j x_j e_j / K`` (vertex space) for tangent coordinates ``x (J,)``."""
        x = torch.as_tensor(np.asarray(x, dtype=np.float64))
        j = x.shape[0]
        n = self.log_shells.shape[0]
        a = torch.as_tensor(self.eigenvectors[:, :j] / np.sqrt(n * self.eigenvalues[:j]))  # (n, J)
        logs = self.steps * (self.log_shells - self.mean)  # (n, V, 3)
        return torch.einsum("ij,j,ivk->vk", a, x, logs) / self.steps

    def projection_cache(self, verts) -> "ProjectionCache":
        """Set-up shared by projections of one shape ``verts (V, 3)`` with different numbers of
        modes (:meth:`project` with ``cache=``, :meth:`project_modes`): the rigid pre-alignment,
        the ``K``-step geodesic from the mean (its first inner shape is the log shell), the scaled
        log shells of every scale ``m`` used so far and the weights found for every ``J``."""
        src = self._check_mesh(verts)
        v = src
        if self.prealign:
            R, t, _ = procrustes(src, self.mean)
            v = apply_rigid(src, R, t)
        return ProjectionCache(source=src.detach().clone(), verts=v.detach())

    def _log_path(self, cache: "ProjectionCache") -> torch.Tensor:
        """The ``K``-step geodesic ``(K + 1, V, 3)`` from the mean to the cached shape (computed once)."""
        from shellfit.geodesic import geodesic

        if cache.path is None:
            t0 = time.process_time()
            path = geodesic(self.shell, self.mean, cache.verts, steps=self.steps, init="hierarchical",
                            settings=self.newton_settings)
            cache.path = torch.as_tensor(path.path).detach()
            cache.cpu_seconds["log_path"] = cache.cpu_seconds.get("log_path", 0.0) + time.process_time() - t0
        return cache.path

    def _scaled_log_shell(self, cache: "ProjectionCache", m: int) -> torch.Tensor:
        """``q``: first inner shape of the ``m K``-step geodesic from the mean (computed once per ``m``).

        The path is solved in the ``"fixed"`` gauge (a few pivot coordinates of every inner shape held
        at their initial values instead of the six rigid constraints; twice as fast for the long path,
        the same shapes up to rigid motions, which ``W`` does not see) and ``q`` is rigidly aligned onto
        the mean (the inner shapes of the cached path are each aligned onto the mean). The initial
        path is the linear resampling of the finest path already computed for this shape (another
        ``m``), else the ``m``-step geodesics of the ``K`` segments of the log path
        (:func:`~shellfit.geodesic.refine_path`); a solve that does not converge from the first is
        repeated from the second.
        """
        from shellfit.geodesic import geodesic, refine_path, resample_path

        path = self._log_path(cache)
        if m == 1:
            return path[1]
        if m in cache.fine:
            return cache.fine[m][1]
        t0 = time.process_time()
        st = self.newton_settings
        fixed = replace(st, constraint="fixed")
        seg = replace(fixed, tol=max(st.tol, 1e-4), raise_on_failure=False)
        steps = m * self.steps
        inits = []
        if cache.fine:
            inits.append(lambda: resample_path(cache.fine[max(cache.fine)], steps))
        inits.append(lambda: refine_path(self.shell, path, seg, factor=m))
        for k, make in enumerate(inits):
            last = k == len(inits) - 1
            fine = geodesic(self.shell, self.mean, cache.verts, steps=steps, init=make(),
                            settings=fixed if last else replace(fixed, raise_on_failure=False))
            if fine.converged or last:
                break
            log.info("ShellPGA projection: %d-step path from the resampled finer path did not converge "
                     "(|g| = %.3g), retrying from the refined log path", steps, fine.grad_norm)
        fp = torch.as_tensor(fine.path).detach()
        R, t, _ = procrustes(fp[1:], self.mean.expand_as(fp[1:]))  # placement: W is rigid-invariant
        fp = torch.cat([fp[:1], apply_rigid(fp[1:], R, t)])
        cache.fine[m] = fp
        cache.cpu_seconds["scaled_log_shells"] = cache.cpu_seconds.get("scaled_log_shells", 0.0) + \
            time.process_time() - t0
        return fp[1]

    def project(self, verts, n_modes: int | None = None, method: str | None = None, *,
                cache: "ProjectionCache | None" = None, warm_start: bool = False) -> dict:
        """Project a shape onto the model.

        Parameters
        ----------
        verts : (V, 3) float tensor
        n_modes : int, optional (default ``n_modes``)
        method : {"submanifold", "tangent"}, optional (default ``self.method``)
        cache : ProjectionCache, optional
            From :meth:`projection_cache` of the same ``verts``: the log shell and the scaled log
            shells are computed once and reused by every call with this cache (see
            :meth:`project_modes`).
        warm_start : bool
            With a cache holding the solution for fewer modes, start the weight optimisation from
            it (weights rescaled to the new scale ``m``, new modes at their linear prediction) when
            its objective is lower than that of the linear prediction. Default False: on FAUST
            (25 iterations) it saved nothing (``experiments/results/bench_stats_projection.json``);
            ``experiments/stats_compare`` uses it with 10 iterations.

        Returns
        -------
        dict with ``weights (2J+1,)`` (simplex weights on :meth:`anchors`; linear prediction for
        ``method="tangent"``), ``coordinates (J,)`` (standard deviations), ``reconstruction (V, 3)``,
        ``log_shell (V, 3)``, ``scaled_log_shell`` (``q``, the first step of the ``m K``-step
        geodesic), ``projected (V, 3)`` (the point ``x(w*)`` of ``M_J``), ``scale`` (``m``),
        ``energy`` (``W[q, x(w*)]`` at the optimum) and ``evaluations`` (objective evaluations).
        """
        method = self.method if method is None else method
        if method not in ("submanifold", "tangent"):
            raise ValueError(f"method: expected 'submanifold' or 'tangent', got {method!r}")
        if cache is None:
            cache = self.projection_cache(verts)
        else:
            v = self._check_mesh(verts)
            if not torch.equal(v, cache.source):
                raise ValueError("cache: was made by projection_cache() for another shape than verts")
        j = validate_n_modes(n_modes if n_modes is not None else self.n_modes, self.num_modes_available)
        s1 = self._log_path(cache)[1]
        x = self.tangent_coordinates(s1, j) if j else np.zeros(0)
        sd = np.sqrt(self.eigenvalues[:j])
        if j == 0:
            return {"weights": torch.ones(1, dtype=torch.float64), "coordinates": torch.zeros(0, dtype=torch.float64),
                    "reconstruction": self.mean.clone(), "log_shell": s1, "projected": self.mean.clone(),
                    "scale": 1, "energy": float(self._energy(s1, self.mean)), "evaluations": 0}
        w0, m = self._linear_weights(x)
        if method == "tangent":
            rec = self._shoot(self.mean + self.tangent_direction(x), self.steps)
            return {"weights": torch.as_tensor(w0), "coordinates": torch.as_tensor(x / sd), "reconstruction": rec,
                    "log_shell": s1, "projected": self.mean + self.tangent_direction(x), "scale": 1,
                    "energy": float("nan"), "evaluations": 0}
        q = self._scaled_log_shell(cache, m)  # the log shell at scale 1/m: first step of the m K-step geodesic
        starts = [w0]
        prev = [k for k in cache.solutions if k < j]
        if warm_start and prev:
            wp, mp = cache.solutions[max(prev)]
            kp = (wp.shape[0] - 1) // 2
            ww = w0.copy()
            ww[1:2 * kp + 1] = wp[1:] * mp / m
            ww[0] = 1.0 - ww[1:].sum()
            if ww[0] > 0:
                starts.append(ww)
        t0 = time.process_time()
        w, p, energy, evals = self._optimise_weights(q, starts)
        cache.cpu_seconds["weights"] = cache.cpu_seconds.get("weights", 0.0) + time.process_time() - t0
        cache.solutions[j] = (w, m)
        rec = self._shoot(p, m * self.steps)
        xz = self.tangent_coordinates(p, j) * m / sd
        return {"weights": torch.as_tensor(w), "coordinates": torch.as_tensor(xz), "reconstruction": rec,
                "log_shell": s1, "scaled_log_shell": q, "projected": p, "scale": m, "energy": energy,
                "evaluations": evals}

    def projection_scale(self, cache: "ProjectionCache", n_modes: int) -> int:
        """Scale ``m`` that :meth:`project` onto ``M_J`` uses for the shape of ``cache`` with
        ``n_modes`` modes: the log shell's tangent coordinates measured against the radii of the
        principal variations; the projection then solves an ``m K``-step geodesic. Computes (and
        caches) only the ``K``-step log path, so a caller can decline a projection too large for its
        machine before paying for it.

        Parameters
        ----------
        cache : ProjectionCache, from :meth:`projection_cache`
        n_modes : int, 1 .. ``num_modes_available``
        """
        if not isinstance(cache, ProjectionCache):
            raise ValueError(f"cache: expected a ProjectionCache from projection_cache(), got {type(cache).__name__}")
        j = validate_n_modes(n_modes, self.num_modes_available)
        if j == 0:
            return 1
        x = self.tangent_coordinates(self._log_path(cache)[1], j)
        return int(self._linear_weights(x)[1])

    def project_modes(self, verts, n_modes_list, method: str | None = None, warm_start: bool = False) -> list[dict]:
        """:meth:`project` of one shape for every number of modes in ``n_modes_list`` (a
        generalisation curve), sharing one :meth:`projection_cache`: the log shell is computed
        once, every scaled log shell once per scale, and (``warm_start``, see :meth:`project`)
        each weight optimisation may start from the solution with fewer modes. Returns a list of dicts."""
        cache = self.projection_cache(verts)
        return [self.project(cache.source, int(j), method, cache=cache, warm_start=warm_start)
                for j in n_modes_list]

    def _objective(self, q, sub, w, init=None):
        """``(W[q, x(w)], x(w))`` without gradients (the elastic average from ``init``); ``sub`` a
        :class:`~shellfit.stats.submanifold.Submanifold` or its anchors ``(2J + 1, V, 3)``."""
        from .submanifold import Submanifold

        if not isinstance(sub, Submanifold):
            sub = Submanifold(self.shell, sub, self.newton_settings)
        x = sub.point(w, init=init)
        return float(self._energy(q, x)), x

    def _optimise_weights(self, q, starts):
        """``argmin_w W[q, x(w)]`` over the simplex (softmax-parametrised, L-BFGS, adjoint gradients),
        from the start of lowest objective among ``starts`` (list of ``(2J+1,)`` weight vectors).

        Returns ``(weights (2J+1,), x(w*) (V, 3), W[q, x(w*)], number of objective evaluations)``;
        ``w*`` is the best point evaluated (L-BFGS's last iterate or better).
        """
        if isinstance(starts, np.ndarray):
            starts = [starts]
        sub = self.submanifold((starts[0].shape[0] - 1) // 2)
        w_start = starts[0]
        if len(starts) > 1:  # pick the better start (one elastic average each, no gradient)
            vals = [self._objective(q, sub, np.maximum(w, 1e-4) / np.maximum(w, 1e-4).sum())[0] for w in starts]
            w_start = starts[int(np.argmin(vals))]
        theta = torch.tensor(np.log(np.maximum(w_start, 1e-4)), dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=self.projection_iters, tolerance_grad=1e-10,
                                tolerance_change=1e-14, line_search_fn="strong_wolfe")
        scale = 1.0 / max(float(self._energy(self.mean, q)), 1e-30)  # O(1) objective for the tolerances

        state = {"x": None, "best": None, "evals": 0, "history": []}  # warm start of every inner average; best point
        rtol, window = self.projection_rtol, 3

        def closure():
            opt.zero_grad()
            w = torch.softmax(theta, 0)
            x = sub.differentiable(w, init=state["x"])
            state["x"] = x.detach()
            f = self.shell(q, x) * scale
            f.backward()
            state["evals"] += 1
            fv = float(f.detach())
            if state["best"] is None or fv < state["best"][0]:
                state["best"] = (fv, w.detach().numpy().copy(), x.detach().clone())
            hist = state["history"]
            hist.append(state["best"][0])
            if rtol > 0 and len(hist) > window and hist[-1 - window] - hist[-1] <= rtol * abs(hist[-1]):
                raise _WeightsConverged  # leaves L-BFGS; the best point is kept
            return f

        try:
            opt.step(closure)
        except _WeightsConverged:
            pass
        except RuntimeError as exc:  # a failed inner solve: keep the best weights found so far
            log.warning("ShellPGA projection: weight optimisation stopped early (%s)", exc)
        if state["best"] is None:
            w = torch.softmax(theta.detach(), 0).numpy()
            p = self.submanifold_point(w)
        else:
            _, w, p = state["best"]
        return w, p, float(self._energy(q, p)), state["evals"]

    def reconstruct(self, verts, n_modes: int | None = None, method: str | None = None) -> torch.Tensor:
        """Reconstruction ``(V, 3)`` of a shape with ``n_modes`` modes (see :meth:`project`)."""
        return self.project(verts, n_modes, method)["reconstruction"]

    def sample(self, num: int, n_modes: int | None = None, generator: torch.Generator | None = None,
               method: str | None = None) -> torch.Tensor:
        """``num`` random shapes ``(num, V, 3)``: ``z ~ N(0, I_J)`` mapped by :meth:`shape`.

        A draw whose shooting diverges (far out in a tail) is redrawn, up to 10 times in a row,
        with a logged warning; the number of redraws of the call is kept in ``sample_redraws``
        (and ``sample_redraw_norms`` holds ``|z|`` of every rejected draw), so that a
        specificity estimate can report how often it happened (the accepted draws are then not
        exactly Gaussian: their tails are thinned).
        """
        self._check_fitted()
        j = validate_n_modes(n_modes if n_modes is not None else self.n_modes, self.num_modes_available)
        out = []
        self.sample_redraws, self.sample_redraw_norms = 0, []
        for _ in range(num):
            for attempt in range(10):  # the exponential map may diverge far out in a tail draw: redraw
                z = torch.randn(j, generator=generator, dtype=torch.float64)
                try:
                    out.append(self.shape(z, method))
                    break
                except RuntimeError as exc:
                    self.sample_redraws += 1
                    self.sample_redraw_norms.append(float(z.norm()))
                    log.warning("ShellPGA.sample: shooting diverged at |z| = %.2f, redrawing (%s)", float(z.norm()), exc)
            else:
                raise RuntimeError("ShellPGA.sample: shooting diverged for 10 draws in a row")
        return torch.stack(out)

    def mode_shape(self, j: int, t: float, method: str | None = None) -> torch.Tensor:
        """``t`` standard deviations along mode ``j`` (0-based), ``(V, 3)``."""
        z = torch.zeros(j + 1, dtype=torch.float64)
        z[j] = t
        return self.shape(z, method)

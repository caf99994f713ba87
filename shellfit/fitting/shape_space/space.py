r"""Fits over the Shell PGA submanifold ``M_J`` on the fitting engine.

The submanifold itself (points ``x(w)`` and the weight Jacobian ``dx/dw`` by implicit
differentiation) is :class:`shellfit.stats.Submanifold`. Two fits over its weights run as
least-squares problems of :mod:`shellfit.fitting.engine` (one Levenberg--Marquardt damping
policy, :func:`~shellfit.fitting.engine.solve_least_squares`), with the weights a parameter block
boxed at ``w >= 0`` and held on the simplex by the hard constraint ``sum w = 1`` (the engine's
KKT step). ``x(c w) = x(w)``, so the residuals see the normalised weights.

* :meth:`SubmanifoldSpace.fit_points` -- handles (model-constrained editing):

  .. math:: \min_{w \in \Delta, R, t} \sum_h \| R\, x(w)_h + t - y_h \|^2 ,

  weights, rotation (axis-angle about the Procrustes start) and translation as blocks of one
  problem (a translation only with fewer than 3 handles), all Jacobians analytic (``x(w)``'s by
  implicit differentiation, the rotation's through the SO(3) left Jacobian);
* :meth:`SubmanifoldSpace.project` -- the point of ``M_J`` nearest to a shape ``s`` in elastic
  energy, ``min_w W[s, x(w)]``: an energy, entered as the residual ``sqrt(W)`` with the
  Gauss--Newton model ``J^T d_2^2 W J`` (the engine's ``"normal"`` Jacobian form).

Every evaluation of ``x(w)`` starts from the first-order prediction ``x + J dw`` of the last
linearisation (the tangent space of ``M_J`` there) and is corrected by chord steps with that
linearisation's KKT factorisation (:meth:`SubmanifoldSpace.point`: the same elastic average to the
Newton tolerance, a full Newton solve only where the chord steps do not converge); Jacobians are
cached per weight vector (the next frame's projection starts where the last one ended and reuses it).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, left_jacobian, skew
from shellfit.fitting.engine import Block, LMConfig, Problem, Residual, solve_least_squares
from shellfit.mesh import procrustes

__all__ = ["SubmanifoldSpace", "project_simplex", "FIT_STAGE", "PROJECT_STAGE"]

FIT_STAGE = "submanifold-handles"
PROJECT_STAGE = "submanifold-projection"
CORRECT_STEPS = 10  # chord steps of SubmanifoldSpace.point before a full Newton solve


def project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection of ``v (N,)`` onto the probability simplex (sort-based, exact)."""
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    k = np.arange(1, v.shape[0] + 1)
    rho = np.nonzero(u - css / k > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1.0), 0.0)


class _Points:
    """Cache of ``x(w)`` and ``dx/dw`` for one fit (keys: the normalised weights' bytes)."""

    def __init__(self, space: "SubmanifoldSpace", w: np.ndarray, x: torch.Tensor):
        self.space = space
        self.points = {w.tobytes(): x}
        self.last = (w, x, None, None)  # last linearisation point (w, x, J, KKT factor)

    def point(self, w: np.ndarray):
        """``x(w)`` or None where it cannot be evaluated (no positive weight, failed solve)."""
        key = w.tobytes()
        if key not in self.points:
            wl, xl, Jl, Fl = self.last
            init = xl if Jl is None else self.space.predict(xl, Jl, w - wl)
            try:
                self.points[key] = self.space.point(w, init, factor=Fl)
            except RuntimeError:
                self.points[key] = None
        return self.points[key]

    def jacobian(self, w: np.ndarray, x: torch.Tensor) -> np.ndarray:
        J, F = self.space.linearisation(w, x)
        self.last = (w, x, J, F)
        return J


def _normalised(p) -> tuple[np.ndarray, float]:
    w = p["weights"].detach().numpy().astype(np.float64)
    c = float(w.sum())
    return (w / c if c > 0 else w), c


class SubmanifoldSpace:
    """The submanifold ``M_J`` of a fitted :class:`~shellfit.stats.ShellPGA`, for fitting.

    Parameters
    ----------
    model : ShellPGA
    n_modes : int, optional (default ``model.n_modes``): ``J``, giving ``2J + 1`` anchors
    tol : float, Newton tolerance of the elastic averages
    """

    def __init__(self, model, n_modes: int | None = None, tol: float = 1e-7):
        from shellfit.geodesic import NewtonSettings

        self.model = model
        self.shell = model.shell
        self.submanifold = model.submanifold(n_modes, NewtonSettings(tol=tol, max_iter=30))
        self.anchors = self.submanifold.anchors  # (N, V, 3)
        self.num_weights = self.submanifold.num_weights
        self._jacobians: dict = {}  # last few (weights bytes) -> (dx/dw, KKT factor at that point)
        self.last_result = None  # LMResult of the last fit
        self.reuse_radius = 0.0  # see jacobian()
        self.correction_steps = CORRECT_STEPS  # see point(); 0: every point by a full Newton solve
        self.corrections = 0  # points found by the factor-reusing correction

    @property
    def evaluations(self) -> int:
        return self.submanifold.evaluations

    @property
    def settings(self):
        return self.submanifold.settings

    @settings.setter
    def settings(self, value):
        self.submanifold.settings = value

    def mean_weights(self) -> np.ndarray:
        """Weights of the mean, ``(1, 0, ..., 0)``."""
        w = np.zeros(self.num_weights)
        w[0] = 1.0
        return w

    def validate_weights(self, w, name: str = "weights") -> np.ndarray:
        return self.submanifold.validate(w, name)

    def point(self, w, init: torch.Tensor | None = None, factor=None) -> torch.Tensor:
        """``x(w) (V, 3)``, the elastic average of the anchors (:meth:`shellfit.stats.Submanifold.point`).

        With ``factor``, the factorised KKT system of the averages' Newton matrix at a nearby point
        (what :meth:`linearisation` returns beside the Jacobian), the average is first sought by
        at most ``correction_steps`` stale-matrix Newton (chord) steps from ``init`` (the first-order
        prediction ``x + J dw``, whose gradient is ``O(|dw|^2)``): ``x <- x - F^{-1} g(x)`` with
        ``g = sum_a w_a d_2 W[A_a, x]`` under the rigid-gauge constraints, accepted when
        ``|g| <= settings.tol``, the stopping rule of the full Newton solve, so the same average to
        its tolerance. When ``|g|`` grows above its start (the prediction was too far: the stale
        matrix does not contract) or is not finite (an inverted triangle), or after
        ``correction_steps`` steps, the full Newton solve takes over from the best iterate."""
        w = np.asarray(w, dtype=np.float64)
        if factor is not None and self.correction_steps > 0 and init is not None and int((w > 0).sum()) > 1:
            x, done = self._correct(w, init, factor)
            if done:
                self.corrections += 1
                return x
            init = x
        return self.submanifold.point(w, init)

    def _correct(self, w: np.ndarray, x: torch.Tensor, factor):
        """Chord steps towards ``x(w)`` from ``x`` with the KKT ``factor``; ``(x, converged)``."""
        act = np.flatnonzero(w > 0)
        A = self.anchors[act]                                                       # (k, V, 3)
        wa = torch.as_tensor(w[act])[:, None, None]
        tol, best, first = float(self.settings.tol), (math.inf, x), None
        for _ in range(int(self.correction_steps) + 1):
            g = (wa * self.shell.grad_deformed(A, x.expand_as(A))).sum(0).reshape(-1).numpy()  # (3V,)
            gn = float(np.linalg.norm(g))
            first = gn if first is None else first
            if not math.isfinite(gn) or gn > first:
                break
            if gn <= tol:
                return x, True
            best = min(best, (gn, x), key=lambda b: b[0])
            x = x - torch.as_tensor(factor.solve(g)[0].reshape(x.shape))
        return best[1], False

    def jacobian(self, w, x: torch.Tensor) -> np.ndarray:
        """``dx/dw (3V, N)`` at ``x = x(w)`` (:meth:`shellfit.stats.Submanifold.jacobian`), the last
        few cached by weights. With ``reuse_radius > 0`` a cached Jacobian at weights within that
        max-norm distance is returned instead (a Gauss-Newton model with a slightly stale
        Jacobian; the engine's gain ratio still measures every step on the exact objective)."""
        return self.linearisation(w, x)[0]

    def linearisation(self, w, x: torch.Tensor):
        """``(dx/dw (3V, N), F)``: :meth:`jacobian` and the factorised KKT system ``F`` of the
        averages' Newton matrix it was solved with (:attr:`shellfit.stats.Submanifold.last_factor`)."""
        w = np.asarray(w, dtype=np.float64)
        key = w.tobytes()
        if key not in self._jacobians and self.reuse_radius > 0:
            for k, JF in reversed(list(self._jacobians.items())):
                if np.abs(np.frombuffer(k) - w).max() <= self.reuse_radius:
                    return JF
        if key not in self._jacobians:
            while len(self._jacobians) >= 4:
                self._jacobians.pop(next(iter(self._jacobians)))
            J = self.submanifold.jacobian(w, x)
            self._jacobians[key] = (J, self.submanifold.last_factor)
        return self._jacobians[key]

    def predict(self, x: torch.Tensor, J: np.ndarray, dw: np.ndarray) -> torch.Tensor:
        """First-order prediction ``x + J dw`` of ``x(w + dw)`` as a Newton start (``x`` itself if the
        prediction inverts a triangle)."""
        xp = x + torch.as_tensor((J @ dw).reshape(x.shape))
        if math.isfinite(float(self.shell.energy_parts(self.anchors[0], xp)["total"])):
            return xp
        return x

    def _start(self, w0, x0):
        w = self.validate_weights(self.mean_weights() if w0 is None else w0, "w0")
        x = self.point(w, x0)
        return w, x, _Points(self, w, x)

    def _solve(self, problem, pts: _Points, iters: int, lam: float, ftol: float, free=("weights",)):
        nf = sum(problem.blocks[k].size for k in free)
        C = torch.zeros(1, nf, dtype=torch.float64)
        C[0, :self.num_weights] = 1.0                                     # sum of the weights (first block) = 1
        res = solve_least_squares(problem, free=list(free),
                                  config=LMConfig(iterations=int(iters), lam=lam, gtol=1e-30, ftol=ftol),
                                  constraints=(C, torch.ones(1, dtype=torch.float64)))
        w, _ = _normalised(res.values)
        x = pts.point(w)
        self.last_result = res
        return w, x, res

    def project(self, shape: torch.Tensor, w0=None, x0=None, iters: int = 3, lam: float = 1e-6):
        """``argmin_{w >= 0} W[shape, x(w)]`` (the point of ``M_J`` nearest in elastic energy) on the
        engine, warm started from weights ``w0`` and their average ``x0``.

        Returns
        -------
        (weights (N,), x(w*) (V, 3), W[shape, x(w*)])
        """
        shape = shape.detach().to(torch.float64)
        w, x, pts = self._start(w0, x0)
        if iters <= 0:
            return w, x, float(self.shell.energy_parts(shape, x)["total"])

        def energy(p):
            wn, _ = _normalised(p)
            xw = pts.point(wn)
            e = float("inf") if xw is None else float(self.shell.energy_parts(shape, xw)["total"])
            return torch.full((1, 1), math.sqrt(e) if e >= 0 else float("nan"), dtype=torch.float64)

        def model(p):
            wn, c = _normalised(p)
            xw = pts.point(wn)
            J = pts.jacobian(wn, xw) / c                                       # d x / d w at the raw weights
            g = self.shell.grad_deformed(shape, xw).reshape(-1).numpy()
            H = self.shell.hessian(shape, xw, "dd")
            gm = torch.as_tensor(0.5 * (J.T @ g))                               # half gradient
            Hm = torch.as_tensor(0.5 * (J.T @ (H @ J)))                        # half Gauss-Newton Hessian
            return energy(p), {"normal": (0.5 * (Hm + Hm.T), gm)}

        problem = Problem({"weights": Block(torch.as_tensor(w), lower=0.0)},
                          {"energy": Residual(energy, "shared", jacobian=model)})
        w, x, res = self._solve(problem, pts, iters, lam, 1e-9)
        return w, x, res.cost

    def fit_points(self, handles: torch.Tensor, targets: torch.Tensor, w0=None, x0=None, iters: int = 3,
                   rigid: bool = True, lam: float = 1e-6):
        """``argmin_{w, R, t} sum_h |R x(w)_h + t - y_h|^2`` (rotation only with 3+ handles; no
        rigid motion with ``rigid=False``) on the engine: blocks ``weights`` (boxed, on the simplex),
        ``rotation`` (axis-angle ``v``, ``R = exp([v]_x) R_0``) and ``translation``, started from the
        Procrustes fit ``(R_0, t_0)`` of ``x(w0)``; ``(R, t)`` are refitted in closed form at the end.

        Returns
        -------
        (weights (N,), x(w*) (V, 3) in the model frame, R (3, 3), t (3,), residual sum of squares)
        """
        y = targets.detach().to(torch.float64)
        hi = torch.as_tensor(handles, dtype=torch.long)
        use_rot = rigid and hi.numel() >= 3
        w, x, pts = self._start(w0, x0)
        R0, t0 = _align(x[hi], y, use_rot, rigid)
        n = self.num_weights

        def residual(p):
            wn, _ = _normalised(p)
            xw = pts.point(wn)
            if xw is None:
                return torch.full((hi.numel(), 3), float("inf"), dtype=torch.float64)
            return xw[hi] @ (axis_angle_to_matrix(p["rotation"]) @ R0).T + p["translation"] - y

        def jacobian(p):  # analytic: d(R x_h)/dw = R J_h, d(R x_h)/dv = -[R x_h]_x J_l(v), d/dt = I
            wn, c = _normalised(p)
            xw = pts.point(wn)
            R = axis_angle_to_matrix(p["rotation"]) @ R0
            Jh = torch.as_tensor(pts.jacobian(wn, xw) / c).reshape(-1, 3, n)[hi]          # (h, 3, N)
            Rx = xw[hi] @ R.T                                                              # (h, 3)
            jac = {"weights": torch.einsum("ij,hjn->hin", R, Jh).reshape(-1, n)}
            if use_rot:
                jac["rotation"] = (-skew(Rx) @ left_jacobian(p["rotation"])).reshape(-1, 3)
            if rigid:
                jac["translation"] = torch.eye(3, dtype=torch.float64).expand(hi.numel(), 3, 3).reshape(-1, 3)
            return Rx + p["translation"] - y, jac

        zero = torch.zeros(3, dtype=torch.float64)
        problem = Problem({"weights": Block(torch.as_tensor(w), lower=0.0), "rotation": Block(zero.clone()),
                           "translation": Block(t0.clone())},
                          {"handles": Residual(residual, "shared", jacobian=jacobian)})
        free = ["weights"] + (["rotation"] if use_rot else []) + (["translation"] if rigid else [])
        w, x, res = self._solve(problem, pts, iters, lam, 1e-6, free)
        R, t = _align(x[hi], y, use_rot, rigid)
        return w, x, R, t, float(((x[hi] @ R.T + t - y) ** 2).sum())


def _align(p: torch.Tensor, y: torch.Tensor, use_rot: bool, rigid: bool):
    """Rigid motion ``(R, t)`` best mapping ``p (h, 3)`` onto ``y`` (Procrustes; translation only
    without ``use_rot``; identity without ``rigid``)."""
    if use_rot:
        R, t, _ = procrustes(p, y)
        return R.to(torch.float64), t.to(torch.float64)
    return torch.eye(3, dtype=torch.float64), ((y - p).mean(0) if rigid else torch.zeros(3, dtype=torch.float64))

r"""Shape-space solvers shared by Shell PGA motion-capture fitting and model-constrained editing.

Two building blocks:

* :func:`shell_anchor_solve` -- Newton's method with the exact shell Hessian for

  .. math:: E(s) = W_\text{order}(s, P) + \sum_l c_l \, \| X_l(s) - y_l \|^2, \qquad
            X_l(s) = \sum_k w_{lk} s_{v_{lk}}

  over a full shape ``s (V, 3)``, with ``W_order(s, P) = W[s, P]`` (``order="frame"``: the
  unknown is the stress-free reference, as in the thesis's per-frame mocap energy) or
  ``W[P, s]`` (``order="model"``: the model shape is the reference, the natural choice for
  editing), quadratic point anchors on vertices or linear combinations of vertices (surface points:
  a triangle and barycentric weights) and optionally fixed (eliminated) vertices.
  ``W`` is invariant to rigid motions of ``s``; the anchors or the fixed vertices fix them.
* :class:`SubmanifoldSpace` -- the Shell PGA submanifold ``M_J`` of weighted elastic averages
  ``x(w) = argmin_x sum_a w_a W[A_a, x]`` of the anchors ``A = {mean, p_{+-1..J}}``
  (Heeren, Zhang, Rumpf, Smith 2018) with its weight Jacobian by implicit differentiation,

  .. math:: H \, \frac{\partial x}{\partial w_a} = -\partial_2 W[A_a, x], \qquad
            H = \sum_a w_a \partial_2^2 W[A_a, x],

  solved under the six rigid-motion constraints of ``x`` (gauge without rigid motion), and a
  projected Levenberg--Marquardt method on the simplex for objectives of ``x(w)``: the projection
  ``argmin_w W[s, x(w)]`` (Gauss--Newton model ``J^T d_2^2 W J``) and least-squares fits of vertex
  positions ``R x(w)_h + t ~ y`` with rigid motion (Procrustes alternation). Every solve is warm
  started from the previous weights and average.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from shellfit.linalg import KKTSolver, NotPositiveDefiniteError, SparseSPDSolver
from shellfit.mesh import procrustes, rigid_constraints, rigid_pivots, vertex_areas

__all__ = ["AnchorSolveResult", "shell_anchor_solve", "anchor_energy", "anchor_weights", "SubmanifoldSpace",
           "project_simplex",
           "simplex_qp"]

log = logging.getLogger(__name__)


@dataclass
class AnchorSolveResult:
    """Outcome of :func:`shell_anchor_solve`: ``x (V, 3)``, final energy, gradient norm (free
    dofs), iterations and whether the gradient tolerance was met."""

    x: torch.Tensor
    energy: float
    grad_norm: float
    iterations: int
    converged: bool


def _validate_order(order: str) -> str:
    if order not in ("frame", "model"):
        raise ValueError(f"order: expected 'frame' (W[s, P]) or 'model' (W[P, s]), got {order!r}")
    return order


def anchor_energy(shell, prior, x, idx, targets, coef, order: str = "frame", hessian: bool = False,
                  weights=None):
    """Energy, gradient ``(V, 3)`` and optionally the exact Hessian ``(3V, 3V)`` of
    ``W_order(x, prior) + sum_l coef_l |X_l(x) - targets_l|^2``, ``X_l(x) = sum_k w_lk x[idx_lk]``.

    An anchor is a vertex (``idx (L,)``, ``X_l = x[idx_l]``) or a linear combination of vertices
    (``idx (L, K)`` with ``weights (L, K)``, e.g. a surface point: a triangle and its barycentric
    coordinates). ``X_l`` is linear in ``x``, so the anchor term's Hessian ``2 B^T C B`` (``B (L, V)``
    the weights, ``C = diag(coef)``, times the 3x3 identity) is exact and constant.

    Parameters
    ----------
    shell : DiscreteShell
    prior : (V, 3) float64 tensor, the model shape ``P``
    x : (V, 3) float64 tensor
    idx : (L,) or (L, K) long tensor, anchored vertices (repeats allowed)
    targets : (L, 3) float64 tensor (rows with ``coef == 0`` are ignored, may be NaN)
    coef : (L,) float64 tensor, non-negative weights (0 masks a missing marker)
    order : {"frame", "model"}
    weights : (L, K) float64 tensor, optional, with ``idx (L, K)``: ``X_l = sum_k w_lk x[idx_lk]``
        (default: all ones, i.e. ``K = 1`` is the vertex anchor)
    """
    order = _validate_order(order)
    idx, weights = anchor_weights(idx, weights)
    if order == "frame":
        e, g = shell.energy_and_grad(x, prior, "ref")
    else:
        e, g = shell.energy_and_grad(prior, x, "deformed")
    r = torch.einsum("lk,lkd->ld", weights, x[idx]) - torch.nan_to_num(targets)  # (L, 3)
    cr = coef[:, None] * r
    e = float(e) + float((cr * r).sum())
    g = g.clone().index_add_(0, idx.reshape(-1), (2.0 * weights[:, :, None] * cr[:, None, :]).reshape(-1, 3))
    if not hessian:
        return e, g
    H = shell.hessian(x, prior, "rr") if order == "frame" else shell.hessian(prior, x, "dd")
    nv = x.shape[0]
    L, K = idx.shape
    B = sp.csr_matrix((weights.numpy().reshape(-1), (np.repeat(np.arange(L), K), idx.numpy().reshape(-1))),
                      shape=(L, nv))
    M = (B.T @ sp.diags(2.0 * coef.numpy()) @ B).tocoo()  # (V, V); duplicates are summed
    rows = (3 * M.row[:, None] + np.arange(3)[None]).reshape(-1)
    cols = (3 * M.col[:, None] + np.arange(3)[None]).reshape(-1)
    Hm = sp.csr_matrix((np.repeat(M.data, 3), (rows, cols)), shape=(3 * nv, 3 * nv))
    return e, g, (H + Hm).tocsr()


def anchor_weights(idx, weights=None):
    """Normalise anchors to ``idx (L, K)`` long and ``weights (L, K)`` float64 tensors.

    Parameters
    ----------
    idx : (L,) or (L, K) int array or tensor
    weights : (L, K) float array or tensor, optional (required shape ``idx``'s; default ones)

    Raises
    ------
    ValueError
        ``weights`` given with a different shape from ``idx``, or not finite.
    """
    idx = torch.as_tensor(idx, dtype=torch.long)
    if idx.ndim == 1:
        idx = idx[:, None]
    if idx.ndim != 2:
        raise ValueError(f"idx: expected (L,) or (L, K) vertex indices, got shape {tuple(idx.shape)}")
    if weights is None:
        return idx, torch.ones(idx.shape, dtype=torch.float64)
    weights = torch.as_tensor(weights, dtype=torch.float64)
    if weights.ndim == 1 and idx.shape[1] == 1:
        weights = weights[:, None]
    if tuple(weights.shape) != tuple(idx.shape):
        raise ValueError(f"weights: expected shape {tuple(idx.shape)} (that of idx), got {tuple(weights.shape)}")
    if not bool(torch.isfinite(weights).all()):
        raise ValueError("weights: must be finite")
    return idx, weights


def shell_anchor_solve(shell, prior, x0, idx=None, targets=None, coef=None, order: str = "frame",
                       fixed=None, tol: float = 1e-8, max_iter: int = 30, reg_init: float = 1e-8,
                       backend: str = "auto", weights=None) -> AnchorSolveResult:
    """Minimise ``W_order(x, prior) + sum_l coef_l |X_l(x) - targets_l|^2`` by Newton's method
    (``X_l = x[idx_l]``, or ``sum_k w_lk x[idx_lk]`` with ``weights``, see :func:`anchor_energy`).

    The exact shell Hessian plus the (constant) anchor Hessian is factorised with a sparse
    Cholesky; when it is not positive definite on the free unknowns (away from the minimiser, or
    rigid motions not fixed by the anchors) it is regularised with ``tau`` times the lumped mass,
    ``tau`` raised tenfold until the factorisation succeeds and relaxed after full steps; Armijo
    backtracking (non-finite energies, i.e. inverted triangles, are rejected).

    Parameters
    ----------
    shell : DiscreteShell
    prior : (V, 3) float64 tensor
    x0 : (V, 3) float64 tensor, initial guess; the ``fixed`` vertices keep their ``x0`` values
    idx, targets, coef, weights : see :func:`anchor_energy` (optional: no anchors)
    order : {"frame", "model"}
    fixed : (V,) bool tensor, optional, vertices held at ``x0`` (hard constraints)
    tol : float, stop when the gradient norm over the free unknowns is below ``tol``
    max_iter : int

    Returns
    -------
    AnchorSolveResult
    """
    nv = x0.shape[0]
    x = x0.detach().to(torch.float64).clone()
    if idx is None:
        idx = torch.zeros(0, dtype=torch.long)
        targets = torch.zeros(0, 3, dtype=torch.float64)
        coef = torch.zeros(0, dtype=torch.float64)
    idx, weights = anchor_weights(idx, weights)
    free = np.ones(3 * nv, dtype=bool)
    if fixed is not None:
        free = ~np.repeat(torch.as_tensor(fixed, dtype=torch.bool).numpy(), 3)
    fi = np.flatnonzero(free)
    energy, g = anchor_energy(shell, prior, x, idx, targets, coef, order, weights=weights)
    gn = float(np.linalg.norm(g.reshape(-1).numpy()[fi]))
    tau, it = 0.0, 0
    symbolic: dict = {}
    while gn > tol and it < max_iter and fi.size:
        it += 1
        _, _, H = anchor_energy(shell, prior, x, idx, targets, coef, order, hessian=True, weights=weights)
        gf = g.reshape(-1).numpy()[fi]
        Hf = H[fi][:, fi]
        mass = np.repeat(vertex_areas(x, shell.faces).numpy(), 3)[fi]
        scale = float(np.abs(Hf.diagonal()).mean() / mass.mean())
        d = None
        for _ in range(40):
            A = Hf if tau == 0 else (Hf + sp.diags(tau * scale * mass)).tocsr()
            try:
                dd = SparseSPDSolver(A, backend=backend, symbolic_cache=symbolic).solve(-gf)
                if np.all(np.isfinite(dd)) and float(gf @ dd) < 0:
                    d = dd
                    break
            except NotPositiveDefiniteError:
                pass
            tau = reg_init if tau == 0 else 10 * tau
        if d is None:
            log.warning("shell_anchor_solve: no descent direction at iteration %d", it)
            break
        slope = float(gf @ d)
        full = np.zeros(3 * nv)
        full[fi] = d
        dt = torch.as_tensor(full.reshape(nv, 3))
        step, accepted = 1.0, False
        for _ in range(40):
            xn = x + step * dt
            en, gnew = anchor_energy(shell, prior, xn, idx, targets, coef, order, weights=weights)
            if math.isfinite(en) and en <= energy + 1e-4 * step * slope:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            xn = x + dt  # round-off regime: accept a full step that reduces the gradient
            en, gnew = anchor_energy(shell, prior, xn, idx, targets, coef, order, weights=weights)
            gnn = float(np.linalg.norm(gnew.reshape(-1).numpy()[fi]))
            if not (math.isfinite(en) and gnn < gn):
                log.debug("shell_anchor_solve: line search failed at iteration %d (|g| %.3g)", it, gn)
                break
        x, energy, g = xn, en, gnew
        gn = float(np.linalg.norm(g.reshape(-1).numpy()[fi]))
        if step == 1.0 and tau > 0:
            tau = 0.0 if tau <= reg_init else tau / 100
    return AnchorSolveResult(x=x, energy=energy, grad_norm=gn, iterations=it, converged=gn <= tol)


def project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection of ``v (N,)`` onto the probability simplex (sort-based, exact)."""
    u = np.sort(v)[::-1]
    css = np.cumsum(u) - 1.0
    k = np.arange(1, v.shape[0] + 1)
    rho = np.nonzero(u - css / k > 0)[0][-1]
    return np.maximum(v - css[rho] / (rho + 1.0), 0.0)


def simplex_qp(w: np.ndarray, g: np.ndarray, H: np.ndarray, iters: int = 500) -> np.ndarray:
    """``argmin_v g.(v - w) + 1/2 (v - w)^T H (v - w)`` over the simplex (``H (N, N)`` symmetric
    positive semi-definite, ``w`` on the simplex); returns ``v (N,)``.

    Primal active-set method (Nocedal & Wright, Algorithm 16.3) started at the feasible ``w``: each
    step solves the equality-constrained problem on the free weights (a ``(|F|+1)``-square KKT
    system, least squares if singular), moves to the nearest blocking bound, and frees the bound
    with the most negative multiplier once the step vanishes. Exact up to round-off in at most a
    few ``N`` steps (``iters`` caps them); the small dense solves make it far faster than a
    first-order method.
    """
    n = w.shape[0]
    v = np.maximum(np.asarray(w, dtype=np.float64), 0.0)
    v /= v.sum()
    H = 0.5 * (H + H.T)
    bound = v <= 0.0  # working set: v_i = 0
    tol = 1e-13 * max(1.0, float(np.abs(H).max()), float(np.abs(g).max()))
    for _ in range(max(int(iters), 4 * n)):
        grad = g + H @ (v - w)  # (N,)
        fr = np.flatnonzero(~bound)
        k = fr.size
        K = np.zeros((k + 1, k + 1))
        K[:k, :k] = H[np.ix_(fr, fr)]
        K[:k, k] = K[k, :k] = 1.0
        rhs = np.concatenate([-grad[fr], [0.0]])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
        p = sol[:k]
        if np.abs(p).max(initial=0.0) <= 1e-15:
            nu = -sol[k]  # free weights: grad_i = nu; bound weights: multiplier grad_i - nu >= 0
            bi = np.flatnonzero(bound)
            if bi.size == 0:
                break
            lam = grad[bi] - nu
            j = int(np.argmin(lam))
            if lam[j] >= -tol:
                break
            bound[bi[j]] = False
            continue
        neg = p < 0
        alpha, block = 1.0, -1
        if neg.any():
            ratios = -v[fr][neg] / p[neg]
            j = int(np.argmin(ratios))
            if ratios[j] < 1.0:
                alpha, block = float(ratios[j]), int(fr[neg][j])
        v[fr] += alpha * p
        if block >= 0:
            v[block] = 0.0
            bound[block] = True
        v = np.maximum(v, 0.0)
    return v / v.sum()


class SubmanifoldSpace:
    """The submanifold ``M_J`` of a fitted :class:`~shellfit.stats.ShellPGA`, for optimisation.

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
        self.anchors = model.anchors(n_modes)  # (N, V, 3)
        self.num_weights = int(self.anchors.shape[0])
        self.settings = NewtonSettings(tol=tol, max_iter=30)
        self.evaluations = 0
        self._vertex_jacobians: dict = {}  # simplex vertex a -> dx/dw (3V, N) at x = anchor a

    def mean_weights(self) -> np.ndarray:
        """Weights of the mean, ``(1, 0, ..., 0)``."""
        w = np.zeros(self.num_weights)
        w[0] = 1.0
        return w

    def validate_weights(self, w, name: str = "weights") -> np.ndarray:
        w = np.asarray(w, dtype=np.float64).reshape(-1)
        if w.shape[0] != self.num_weights or not np.all(np.isfinite(w)) or (w < -1e-12).any() or w.sum() <= 0:
            raise ValueError(f"{name}: expected {self.num_weights} non-negative finite weights, got {w.tolist()}")
        return np.maximum(w, 0.0) / w.sum()

    def point(self, w: np.ndarray, init: torch.Tensor | None = None) -> torch.Tensor:
        """``x(w) (V, 3)``, the elastic average of the anchors (warm started from ``init``)."""
        from shellfit.geodesic import elastic_average

        w = torch.as_tensor(w, dtype=torch.float64)
        if int((w > 0).sum()) == 1:  # a vertex of the simplex: the average is that anchor itself
            return self.anchors[int(w.argmax())].clone()
        if init is None:
            init = self.anchors[0] + torch.einsum("a,avk->vk", w, self.anchors - self.anchors[0])
        self.evaluations += 1
        return elastic_average(self.shell, self.anchors, w, init=init, settings=self.settings).x.detach()

    def jacobian(self, w: np.ndarray, x: torch.Tensor) -> np.ndarray:
        """``dx/dw (3V, N)`` at ``x = x(w)`` (rigid-free gauge), by one sparse factorisation.

        At a vertex of the simplex (``x`` is that anchor, e.g. the mean) the result depends on the
        model only and is cached: repeated fits started from the mean reuse it."""
        active = np.flatnonzero(w > 0)
        if active.size == 1:
            a = int(active[0])
            if a not in self._vertex_jacobians:
                self._vertex_jacobians[a] = self._jacobian(w, self.anchors[a])
            return self._vertex_jacobians[a]
        return self._jacobian(w, x)

    def _jacobian(self, w: np.ndarray, x: torch.Tensor) -> np.ndarray:
        active = np.flatnonzero(w > 0)
        contrib = []
        for a in active:
            contrib += [(s, float(w[a]) * h) for s, h in self.shell.element_hessians(self.anchors[a], x, "dd")]
        H = self.shell.pattern().assemble(contrib)
        xs = x.numpy()
        C = rigid_constraints(xs, vertex_areas(x, self.shell.faces).numpy())
        kkt = KKTSolver(H, C, rigid_pivots(xs))
        B = self.shell.grad_deformed(self.anchors, x.expand_as(self.anchors)).reshape(self.num_weights, -1)
        return np.stack([kkt.solve(-B[a].numpy())[0] for a in range(self.num_weights)], 1)

    def _lm(self, cost_fn, model_fn, w0, x0, iters: int, rel_tol: float = 1e-9):
        """Projected Levenberg--Marquardt on the simplex.

        cost_fn(x) -> float; model_fn(w, x) -> (gradient (N,), Gauss--Newton matrix (N, N)).
        """
        w = self.validate_weights(w0, "w0")
        x = self.point(w, x0)
        f = cost_fn(x)
        lam = 1e-6
        n = self.num_weights
        history = [f]
        for _ in range(iters):
            gw, Hw = model_fn(w, x)
            Hw = 0.5 * (Hw + Hw.T)
            scale = max(float(np.trace(Hw)) / n, 1e-300)
            improved = False
            for _ in range(8):
                wn = simplex_qp(w, gw, Hw + lam * scale * np.eye(n))
                if np.allclose(wn, w, atol=1e-14):
                    break
                try:
                    xn = self.point(wn, x)
                    fn = cost_fn(xn)
                except RuntimeError:
                    fn = float("inf")
                if math.isfinite(fn) and fn < f:
                    improved = True
                    break
                lam *= 10.0
            if not improved:
                break
            rel = (f - fn) / max(abs(f), 1e-300)
            w, x, f = wn, xn, fn
            history.append(f)
            lam = max(lam / 10.0, 1e-9)
            if rel < rel_tol:
                break
        return w, x, f, history

    def project(self, shape: torch.Tensor, w0=None, x0=None, iters: int = 3):
        """``argmin_w W[shape, x(w)]`` (the point of ``M_J`` nearest in elastic energy), warm
        started from weights ``w0`` and average ``x0``.

        Returns
        -------
        (weights (N,), x(w*) (V, 3), W[shape, x(w*)])
        """
        shape = shape.detach().to(torch.float64)

        def cost(x):
            return float(self.shell.energy_parts(shape, x)["total"])

        def model(w, x):
            J = self.jacobian(w, x)
            g = self.shell.grad_deformed(shape, x).reshape(-1).numpy()
            H = self.shell.hessian(shape, x, "dd")
            return J.T @ g, J.T @ (H @ J)

        w0 = self.mean_weights() if w0 is None else w0
        w, x, f, _ = self._lm(cost, model, w0, x0, iters)
        return w, x, f

    def _predict(self, x: torch.Tensor, J: np.ndarray, dw: np.ndarray) -> torch.Tensor:
        """First-order prediction ``x + J dw`` of ``x(w + dw)`` as a Newton start (``x`` itself if the
        prediction inverts a triangle)."""
        xp = x + torch.as_tensor((J @ dw).reshape(x.shape))
        if math.isfinite(float(self.shell.energy_parts(self.anchors[0], xp)["total"])):
            return xp
        return x

    def fit_points(self, handles: torch.Tensor, targets: torch.Tensor, w0=None, x0=None, iters: int = 3,
                   rigid: bool = True, inner: int = 30):
        """``argmin_{w, R, t} sum_h |R x(w)_h + t - y_h|^2`` (rotation only with 3+ handles).

        Each outer iteration linearises ``x(w + d) ~ x(w) + J d`` (one elastic average and one
        Jacobian), minimises the linearised problem over ``d`` (simplex) and ``(R, t)`` by an
        alternation of Procrustes and projected damped least squares, and accepts the new weights
        if the exact residual decreases (otherwise the damping is raised).

        Returns
        -------
        (weights (N,), x(w*) (V, 3) in the model frame, R (3, 3), t (3,), residual sum of squares)
        """
        y = targets.detach().to(torch.float64)
        hi = handles.numpy()
        yn = y.numpy()
        n = self.num_weights
        use_rot = rigid and handles.numel() >= 3

        def align(p):  # p (h, 3) numpy -> R, t
            if use_rot:
                R, t, _ = procrustes(torch.as_tensor(p), y)
                return R.numpy(), t.numpy()
            return np.eye(3), ((yn - p).mean(0) if rigid else np.zeros(3))

        def cost(p):
            R, t = align(p)
            return float(((p @ R.T + t - yn) ** 2).sum()), R, t

        w = self.validate_weights(self.mean_weights() if w0 is None else w0, "w0")
        x = self.point(w, x0)
        p = x.numpy()[hi]
        f, R, t = cost(p)
        lam = 1e-6
        for _ in range(iters):
            if f <= 1e-28:
                break
            Jfull = self.jacobian(w, x)  # (3V, N)
            J = Jfull.reshape(-1, 3, n)[hi]  # (h, 3, N)
            scale = max(float((J ** 2).sum()) / n, 1e-300)
            improved = False
            for _ in range(6):
                wl = w.copy()
                for _ in range(inner):  # linearised problem: alternate rigid fit and weights
                    pl = p + np.einsum("hcn,n->hc", J, wl - w)
                    Rl, tl = align(pl)
                    JR = np.einsum("ij,hjn->hin", Rl, J).reshape(-1, n)  # (3h, N)
                    r = (pl @ Rl.T + tl - yn).reshape(-1)
                    A = JR.T @ JR + lam * scale * np.eye(n)
                    wn = simplex_qp(wl, JR.T @ r, A)
                    if np.abs(wn - wl).max() < 1e-12:
                        wl = wn
                        break
                    wl = wn
                if np.abs(wl - w).max() < 1e-12:
                    break
                try:
                    xn = self.point(wl, self._predict(x, Jfull, wl - w))
                    fn, Rn, tn = cost(xn.numpy()[hi])
                except RuntimeError:
                    fn = float("inf")
                if math.isfinite(fn) and fn < f:
                    improved = True
                    break
                lam = max(lam, 1e-6) * 100.0
            if not improved:
                break
            rel = (f - fn) / max(f, 1e-300)
            w, x, f, R, t = wl, xn, fn, Rn, tn
            p = x.numpy()[hi]
            lam = max(lam / 100.0, 1e-9)
            if rel < 1e-6:
                break
        return w, x, torch.as_tensor(R), torch.as_tensor(t), f

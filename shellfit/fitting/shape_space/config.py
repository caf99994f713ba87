"""Settings of the Shell PGA motion-capture fit (:class:`PGAMocapConfig`)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shellfit.fitting.shape_space.space import CORRECT_STEPS

__all__ = ["PGAMocapConfig"]


@dataclass(frozen=True)
class PGAMocapConfig:
    """Settings of :class:`PGAMocapFitter`.

    Attributes
    ----------
    gamma : float
        Marker weight ``gamma`` (model frame, i.e. per squared model unit). The defaults
        (``gamma = 10``, ``bending_scale = 10``) were chosen by 5-fold held-out marker validation
        (:func:`holdout_validation`, ``experiments/fit_mocap_pga.py --validate``) with the FAUST
        502-vertex model: the least held-out error among settings fitting the markers to
        <= 25 mm RMS.
    order : {"frame", "model"}
        ``W[s_f, P]`` (the thesis's order, default) or ``W[P, s_f]``.
    n_modes : int, optional
        Modes ``J`` of the submanifold (default: the model's).
    projection_iters : int
        Levenberg--Marquardt iterations of each projection onto ``M_J`` (warm started).
    project_every : int
        Recompute ``P`` every n-th fitted frame (1: every frame; the thesis's scheme).
    first_rounds : int
        Projection/fit alternations on the first frame.
    newton_tol, newton_iters, first_newton_iters : float, int, int
        Tolerance (gradient norm) and iteration caps of the per-frame Newton solves.
    bending_scale : float
        Factor on the model's bending weight ``eta`` in the per-frame energy only (the model's
        averages and projection keep ``eta``); ``> 1`` makes the frame energy bending-dominated,
        which spreads marker pulls over the surface instead of pulling spikes.
    jacobian_reuse : float
        The projection's Gauss-Newton model reuses the weight Jacobian of an earlier frame whose
        weights are within this max-norm distance (0: a new Jacobian whenever the weights moved);
        every step is still measured on the exact objective.
    correction_steps : int
        Each point ``x(w)`` of ``M_J`` the projection evaluates is first sought by at most this
        many chord steps from its first-order prediction, with the KKT factorisation of the
        weight Jacobian's solve (:meth:`SubmanifoldSpace.point`; the same average to the Newton
        tolerance), a full Newton solve only where they do not converge; 0: always the full solve.
    extrapolate : bool
        Start each frame's Newton solve from the linear extrapolation ``2 s_{f-1} - s_{f-2}`` of
        the last two fitted shapes (False: from ``s_{f-1}``); the same minimiser to the Newton
        tolerance, fewer iterations.
    newton_preconditioner : bool
        One sparse Cholesky factorisation per frame (its first Newton system), the frame's later
        Newton systems by conjugate gradients preconditioned with it (inexact Newton, forcing
        term ``min(0.1, |g|)``; a new factorisation only when CG fails); False: a sparse Cholesky
        per Newton iteration.
    """

    gamma: float = 10.0  # marker weight, per squared model unit
    order: str = "frame"  # W[s_f, P] ("frame") or W[P, s_f] ("model")
    n_modes: int | None = None  # J; None: the model's
    projection_iters: int = 1  # LM iterations per projection onto M_J
    project_every: int = 1  # frames between projections
    first_rounds: int = 3  # projection/fit alternations on frame 0
    newton_tol: float = 1e-7  # gradient norm
    newton_iters: int = 15  # per frame
    first_newton_iters: int = 60  # on frame 0
    bending_scale: float = 10.0  # factor on eta in the frame energy only
    jacobian_reuse: float = 0.02  # max-norm weight distance that reuses a Jacobian
    newton_preconditioner: bool = True  # one Cholesky per frame, then CG preconditioned with it
    extrapolate: bool = True  # start from 2 s_{f-1} - s_{f-2}
    correction_steps: int = CORRECT_STEPS  # chord steps per submanifold point before a full Newton solve

    def __post_init__(self):
        if not (np.isfinite(self.gamma) and self.gamma > 0):
            raise ValueError(f"gamma: expected a positive marker weight, got {self.gamma}")
        if not (np.isfinite(self.bending_scale) and self.bending_scale > 0):
            raise ValueError(f"bending_scale: expected a positive factor, got {self.bending_scale}")
        if self.order not in ("frame", "model"):
            raise ValueError(f"order: expected 'frame' or 'model', got {self.order!r}")
        for name in ("projection_iters", "first_rounds", "newton_iters", "first_newton_iters", "correction_steps"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: expected a non-negative integer, got {getattr(self, name)}")
        if not (np.isfinite(self.jacobian_reuse) and self.jacobian_reuse >= 0):
            raise ValueError(f"jacobian_reuse: expected a non-negative distance, got {self.jacobian_reuse}")
        if int(self.project_every) < 1:
            raise ValueError(f"project_every: expected a positive integer, got {self.project_every}")

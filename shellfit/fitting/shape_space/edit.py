r"""Model-constrained mesh editing with a Shell PGA model.

Given handle vertices ``h`` and their targets ``y``, an edit has two parts:

1. **Model space**: the point of the model's submanifold ``M_J`` (weighted elastic averages
   ``x(w)`` of the mean and the principal variations, Heeren et al. 2018) and a rigid motion that
   best meet the handles,

   .. math:: (w^*, R, t) = \operatorname{argmin}_{w \in \Delta, R, t}
             \sum_h \| R\, x(w)_h + t - y_h \|^2 ,

   a least-squares problem on the fitting engine (Levenberg--Marquardt over the weights, boxed
   at ``w >= 0``, with weight Jacobians from implicit differentiation of the elastic average and
   the rigid motion eliminated by Procrustes: variable projection,
   :meth:`~shellfit.fitting.shape_space.space.SubmanifoldSpace.fit_points`; with fewer than 3
   handles only a translation). ``s_model = R x(w*) + t``.
2. **Elastic correction**: the shape of least elastic energy relative to the model shape that
   meets the handles,

   * ``mode="hard"``: ``s = argmin_s W[s_model, s]`` subject to ``s_h = y_h`` exactly (the KKT
     system of the handle constraints in null-space form: the handle coordinates are eliminated;
     Newton with the exact Hessian on the free vertices,
     :func:`~shellfit.fitting.shape_space.anchors.shell_anchor_solve`, started from the
     linear-elastic extension of the handle displacements);
   * ``mode="soft"``: ``s = argmin_s W[s_model, s] + weight * sum_h |s_h - y_h|^2``; as the
     weight grows the handle residual decreases monotonically towards the hard solution.

   ``W[s_model, .]`` is zero exactly at rigid copies of ``s_model``, so when the handles lie on a
   model shape (up to a rigid motion) and the model-space fit finds it, the edit returns that shape.

Handle files (``shellfit edit --handles``) are JSON objects
``{"indices": [i_0, i_1, ...], "targets": [[x, y, z], ...]}`` (0-based vertex indices of the
model's topology, distinct; one target per index, in the model's units).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from shellfit.mesh.io import read_json_file

from shellfit.fitting.engine import SOLVER_NAME

from .anchors import _SYMBOLIC, NEWTON_SOLVER, shell_anchor_solve
from .space import FIT_STAGE, SubmanifoldSpace

__all__ = ["EditResult", "ModelEditor", "edit", "load_handles", "validate_handles", "CORRECTION_STAGE",
           "CORRECTION_SOLVER"]

CORRECTION_STAGE = "elastic-correction"
CORRECTION_SOLVER = NEWTON_SOLVER

log = logging.getLogger(__name__)


@dataclass
class EditResult:
    """Result of an edit.

    Attributes
    ----------
    verts : (V, 3) float64 tensor, the edited shape
    model_verts : (V, 3) float64 tensor, the model-space shape ``R x(w*) + t``
    weights : (2J + 1,) float64 array, submanifold weights ``w*``
    rotation : (3, 3), translation : (3,) float64 tensors
    handle_error : float, max |s_h - y_h| over the handles (model units)
    model_handle_error : float, the same for ``model_verts``
    energy : float, ``W[model_verts, verts]``
    seconds : float; timings : dict (``model_fit``, ``correction``)
    mode : str; weight : float (soft mode)
    stages : list of (stage, solver) pairs, in order: the model-space fit on the engine
        (``submanifold-handles``, ``engine.levenberg_marquardt``) and the elastic correction
    """

    verts: torch.Tensor  # (V, 3) the edited shape
    model_verts: torch.Tensor  # (V, 3) the nearest model shape R x(w*) + t
    weights: np.ndarray  # (2J + 1,) submanifold weights w*
    rotation: torch.Tensor  # (3, 3) R
    translation: torch.Tensor  # (3,) t, model units
    handle_error: float  # max handle distance of verts, model units
    model_handle_error: float  # the same for model_verts
    energy: float  # W[model_verts, verts], the elastic cost of the correction
    seconds: float  # wall seconds of the whole edit
    timings: dict  # wall seconds per part: model_fit, correction
    mode: str  # "hard" (handles met exactly) or "soft"
    weight: float  # handle penalty of the soft mode
    stages: list = field(default_factory=list)  # (stage, solver) pairs, in order

    def summary(self) -> dict:
        return {"mode": self.mode, "weight": self.weight, "handle_error": self.handle_error,
                "model_handle_error": self.model_handle_error, "energy": self.energy, "seconds": self.seconds,
                "timings": dict(self.timings), "weights": [float(x) for x in self.weights],
                "solver": SOLVER_NAME, "stages": [list(s) for s in self.stages]}


def validate_handles(indices, targets, num_verts: int):
    """Check handles: ``indices (H,)`` distinct integers in ``[0, num_verts)``, ``targets (H, 3)``
    finite. Returns ``(indices long tensor, targets float64 tensor)``; raises ValueError naming the
    argument otherwise."""
    idx = np.asarray(indices)
    if idx.ndim != 1 or idx.size == 0:
        raise ValueError(f"indices: expected a non-empty list of vertex indices, got shape {idx.shape}")
    if not np.issubdtype(idx.dtype, np.integer):
        if not (np.issubdtype(idx.dtype, np.floating) and np.all(idx == np.round(idx))):
            raise ValueError(f"indices: expected integers, got {idx.dtype}")
        idx = idx.astype(np.int64)
    if idx.min() < 0 or idx.max() >= num_verts:
        raise ValueError(f"indices: must lie in [0, {num_verts}) (vertices of the model), got [{idx.min()}, {idx.max()}]")
    if np.unique(idx).size != idx.size:
        raise ValueError("indices: contains repeated vertices")
    try:
        y = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"targets: expected an (H, 3) array of numbers ({exc})") from None
    if y.shape != (idx.size, 3):
        raise ValueError(f"targets: expected shape ({idx.size}, 3) (one point per index), got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("targets: contains NaN or Inf")
    return torch.as_tensor(idx, dtype=torch.long), torch.as_tensor(y)


def load_handles(path):
    """Read a handle file ``{"indices": [...], "targets": [[x, y, z], ...]}``.

    Returns
    -------
    (indices list, targets list) -- validate against a model with :func:`validate_handles`.
    """
    path = Path(path)
    d = read_json_file(path, "handles file")
    if not isinstance(d, dict) or "indices" not in d or "targets" not in d:
        raise ValueError(f"{path}: expected a JSON object with 'indices' and 'targets'")
    return d["indices"], d["targets"]


class ModelEditor:
    """Edits of one Shell PGA model (set-up once: the anchors, the shell, warm starts).

    Parameters
    ----------
    model : ShellPGA (fitted)
    n_modes : int, optional, modes ``J`` of the submanifold (default the model's)
    fit_iters : int, Levenberg--Marquardt iterations of the model-space fit on the engine
    tol : float, gradient tolerance of the elastic correction
    warm_start : bool, start each model-space fit from the previous edit's weights (interactive
        editing); the first edit starts at the mean

    Set-up (``setup_seconds``) computes the weight Jacobian at the mean once; every fit started
    from the mean reuses it.
    """

    def __init__(self, model, n_modes: int | None = None, fit_iters: int = 2, tol: float = 1e-7,
                 warm_start: bool = True):
        if getattr(model, "kind", None) != "pga":
            raise ValueError(f"model: expected a Shell PGA model (kind 'pga'), got {getattr(model, 'kind', type(model))!r}")
        self.model = model
        self.space = SubmanifoldSpace(model, n_modes)
        self.fit_iters, self.tol, self.warm_start = int(fit_iters), float(tol), bool(warm_start)
        self._warm = None
        t0 = time.perf_counter()
        self.space.jacobian(self.space.mean_weights(), self.space.anchors[0])  # set-up: cached at the mean
        self.setup_seconds = time.perf_counter() - t0

    @property
    def num_verts(self) -> int:
        return int(self.model.mean.shape[0])

    def _initial(self, s_model, idx, y):
        """Linear-elastic extension of the handle displacements (one sparse solve)."""
        from shellfit.linalg import SparseSPDSolver
        from shellfit.mesh import vertex_areas

        shell = self.space.shell
        nv = self.num_verts
        H = shell.hessian(s_model, s_model, "dd")
        fixed = np.zeros(3 * nv, dtype=bool)
        hd = (3 * idx.numpy()[:, None] + np.arange(3)).reshape(-1)
        fixed[hd] = True
        fi = np.flatnonzero(~fixed)
        delta = (y - s_model[idx]).reshape(-1).numpy()
        mass = np.repeat(vertex_areas(s_model, shell.faces).numpy(), 3)[fi]
        Hf = H[fi][:, fi]
        reg = 1e-8 * float(np.abs(Hf.diagonal()).mean() / mass.mean())
        d = np.zeros(3 * nv)
        d[hd] = delta
        d[fi] = SparseSPDSolver((Hf + sp.diags(reg * mass)).tocsr(), symbolic_cache=_SYMBOLIC).solve(-(H[fi][:, hd] @ delta))
        return s_model + torch.as_tensor(d.reshape(nv, 3))

    def edit(self, handles, targets, mode: str = "hard", weight: float = 1e3) -> EditResult:
        """Edit the model so that vertices ``handles (H,)`` move to ``targets (H, 3)`` (see module
        docstring).

        Parameters
        ----------
        handles : (H,) int array or list
        targets : (H, 3) float array or list
        mode : {"hard", "soft"}
        weight : float, penalty weight of ``mode="soft"`` (per squared model unit)

        Returns
        -------
        EditResult
        """
        if mode not in ("hard", "soft"):
            raise ValueError(f"mode: expected 'hard' or 'soft', got {mode!r}")
        if mode == "soft" and not (math.isfinite(weight) and weight > 0):
            raise ValueError(f"weight: expected a positive soft-constraint weight, got {weight}")
        idx, y = validate_handles(handles, targets, self.num_verts)
        t0 = time.perf_counter()
        warm = self._warm if self.warm_start else None
        w, x, R, t, _ = self.space.fit_points(idx, y, w0=None if warm is None else warm[0],
                                              x0=None if warm is None else warm[1], iters=self.fit_iters)
        self._warm = (w, x)
        s_model = x @ R.T + t
        t1 = time.perf_counter()
        shell = self.space.shell
        init = self._initial(s_model, idx, y)
        alphas = [1.0]
        if not math.isfinite(float(shell.energy_parts(s_model, init)["total"])):
            alphas = [0.25, 0.5, 0.75, 1.0]  # large handle moves: continuation through inverted starts
        s = s_model.clone()
        for a in alphas:
            ya = s_model[idx] + a * (y - s_model[idx])
            if mode == "hard":
                x0 = init.clone() if len(alphas) == 1 else s.clone()
                x0[idx] = ya
                fixed = torch.zeros(self.num_verts, dtype=torch.bool)
                fixed[idx] = True
                res = shell_anchor_solve(shell, s_model, x0, order="model", fixed=fixed, tol=self.tol, max_iter=50)
            else:
                coef = torch.full((idx.numel(),), float(weight), dtype=torch.float64)
                x0 = s if len(alphas) > 1 else s_model
                res = shell_anchor_solve(shell, s_model, x0, idx, ya, coef, order="model", tol=self.tol, max_iter=50)
            s = res.x
        if not res.converged:
            log.warning("edit: elastic correction stopped at |grad| = %.3g after %d iterations", res.grad_norm,
                        res.iterations)
        t2 = time.perf_counter()
        err = float((s[idx] - y).abs().max())
        merr = float((s_model[idx] - y).abs().max())
        energy = float(shell.energy_parts(s_model, s)["total"])
        return EditResult(verts=s, model_verts=s_model, weights=w, rotation=R, translation=t, handle_error=err,
                          model_handle_error=merr, energy=energy, seconds=t2 - t0,
                          timings={"model_fit": t1 - t0, "correction": t2 - t1}, mode=mode,
                          weight=float(weight) if mode == "soft" else float("inf"),
                          stages=[(FIT_STAGE, SOLVER_NAME), (CORRECTION_STAGE, CORRECTION_SOLVER)])


def edit(model, handles, targets, mode: str = "hard", weight: float = 1e3, n_modes: int | None = None,
         fit_iters: int = 2) -> EditResult:
    """One-shot :meth:`ModelEditor.edit` (builds a :class:`ModelEditor`, starts at the mean)."""
    return ModelEditor(model, n_modes, fit_iters=fit_iters).edit(handles, targets, mode, weight)

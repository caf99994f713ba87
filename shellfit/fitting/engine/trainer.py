r"""The Trainer: one stage schedule for first-order and least-squares stages, callbacks, checkpoints.

A fit minimises ``sum_k w_k E_k(params)`` over the parameters of a :class:`torch.nn.Module`
(the optimised parameters live in ``fitting/``, never in the models). A schedule is a list of
frozen :class:`Stage` s. Each stage is one of

* a **first-order stage** (``optimizer="lbfgs"`` with a strong-Wolfe line search, or ``"adam"``)
  on the Trainer's scalar ``terms`` with the stage's weights (optionally annealed geometrically
  from ``weights`` to ``final_weights`` over ``anneal_steps`` rounds);
* a **least-squares stage** (``optimizer="lsq"``): ``problem(params, weights)`` builds a
  :class:`~shellfit.fitting.engine.problem.Problem` whose block names are parameters of ``params``
  (or the stage's ``write`` puts the result back), solved by
  :func:`~shellfit.fitting.engine.solver.solve_least_squares` (Levenberg-Marquardt).

Both report through the same :class:`~shellfit.fitting.engine.callbacks.Callback` protocol.
Randomness (Adam noise, random subsets in terms) comes from :attr:`Trainer.generator`, a local
``torch.Generator`` re-seeded at the start of every fit: the global RNG is never touched.
:meth:`Trainer.fit_sequence` fits items (frames or windows) one after the other, warm-starting each
from the previous result, and checkpoints after each item (atomic ``torch.save``) so that an
interrupted sequence resumes where it stopped with a bit-identical result.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch

from shellfit.fitting.engine.callbacks import Callback
from shellfit.fitting.engine.solver import LMConfig, solve_least_squares

__all__ = ["Stage", "Trainer", "FitResult", "freeze_except", "OPTIMIZERS"]

log = logging.getLogger(__name__)

OPTIMIZERS = ("lbfgs", "adam", "lsq")


@dataclass(frozen=True)
class Stage:
    """One stage of a schedule.

    The stage runs ``anneal_steps`` rounds in order; round ``r`` runs ``iterations`` optimiser
    iterations with the weights :meth:`weights_at` ``(r)`` on the parameters named by ``free``,
    and records one history row (losses, seconds, solver) under ``name``.

    Attributes
    ----------
    name : str
        Label of the stage in the history rows, the callbacks and the logs.
    iterations : int
        L-BFGS iterations (``max_iter`` of one ``step``), Adam steps, or Levenberg-Marquardt
        iterations, per anneal round.
    weights : mapping str -> float
        Term weights (first-order) or residual weights passed to ``problem`` (least squares).
    final_weights : mapping or None
        Weights reached at the last anneal round (geometric interpolation; linear where a weight is 0).
    anneal_steps : int
        Rounds of the stage (>= 1).
    free : tuple of str or None
        Free parameters (first-order: names or submodule prefixes; least squares: block names);
        None: all.
    optimizer : {"lbfgs", "adam", "lsq"}
    lr : float
        L-BFGS step scale or Adam learning rate.
    tolerance : float
        L-BFGS ``tolerance_grad`` and ``tolerance_change``.
    history : int
        L-BFGS history size.
    problem : callable(params, weights) -> Problem or None
        Least-squares stages: builds the residual problem at the current parameters.
    write : callable(params, values) or None
        Least-squares stages: puts the solved block values back (default: into the parameters
        of the same names, which must have the same shapes).
    lm : LMConfig or None
        Least-squares settings (``iterations`` is replaced by the stage's).
    """

    name: str = "stage"
    iterations: int = 50
    weights: Mapping[str, float] = field(default_factory=dict)
    final_weights: Mapping[str, float] | None = None
    anneal_steps: int = 1
    free: tuple | None = None
    optimizer: str = "lbfgs"
    lr: float = 1.0
    tolerance: float = 1e-10
    history: int = 20
    problem: Callable | None = None
    write: Callable | None = None
    lm: LMConfig | None = None

    def __post_init__(self):
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer: expected one of {OPTIMIZERS}, got {self.optimizer!r}")
        if int(self.iterations) < 0 or int(self.anneal_steps) < 1:
            raise ValueError(f"iterations/anneal_steps: expected >= 0 and >= 1, got {self.iterations}, {self.anneal_steps}")
        if (self.optimizer == "lsq") != (self.problem is not None):
            raise ValueError(f"problem: a least-squares stage (optimizer='lsq') needs a problem and only it takes "
                             f"one (stage {self.name!r})")

    def weights_at(self, round_index: int) -> dict:
        """Term weights of anneal round ``round_index`` (0-based)."""
        w = dict(self.weights)
        if self.final_weights is None or self.anneal_steps == 1:
            return w if self.final_weights is None else dict(self.final_weights)
        a = round_index / (self.anneal_steps - 1)
        out = {}
        for k in set(w) | set(self.final_weights):
            w0, w1 = float(w.get(k, 0.0)), float(self.final_weights.get(k, 0.0))
            out[k] = w0 ** (1 - a) * w1 ** a if w0 > 0 and w1 > 0 else (1 - a) * w0 + a * w1
        return out


@dataclass
class FitResult:
    """Outcome of :meth:`Trainer.fit` (one item) or :meth:`Trainer.fit_sequence`.

    Attributes
    ----------
    losses : dict str -> float
        Final weighted value of each term (last stage) and ``"total"``.
    history : list of dict
        Per stage round: ``stage, solver, round, evaluations, seconds`` and the terms.
    states : list of dict
        Per item of a sequence: the module's ``state_dict`` after fitting it (CPU copies).
    outputs : list
        Per item: what the ``collect`` function of :meth:`Trainer.fit_sequence` returned.
    """

    losses: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    states: list = field(default_factory=list)
    outputs: list = field(default_factory=list)

    @property
    def stages(self) -> list:
        """``(stage name, solver)`` of every round, in order."""
        return [(h["stage"], h["solver"]) for h in self.history]


def freeze_except(module: torch.nn.Module, free: Sequence[str] | None) -> list:
    """Set ``requires_grad`` so that only parameters named (or prefixed) by ``free`` are optimised.

    Returns
    -------
    list of the free parameters
    """
    out = []
    for name, p in module.named_parameters():
        on = free is None or any(name == f or name.startswith(f + ".") for f in free)
        p.requires_grad_(on)
        if on:
            out.append(p)
    return out


def _write_params(params: torch.nn.Module, values: dict) -> None:
    with torch.no_grad():
        for k, v in values.items():
            p = getattr(params, k, None)
            if not isinstance(p, torch.Tensor):
                continue
            if p.shape != v.shape:
                raise ValueError(f"problem: block {k!r} has shape {tuple(v.shape)} but the parameter has "
                                 f"{tuple(p.shape)}; give the stage a write function")
            p.copy_(v)


class Trainer:
    """Minimise weighted terms over the parameters of a module, in a schedule of stages.

    Parameters
    ----------
    params : torch.nn.Module
        Holds the optimised parameters (``nn.Parameter`` s) and possibly buffers (fixed data).
    terms : mapping str -> callable(params) -> () tensor
        Unweighted scalar terms of the first-order stages.
    stages : sequence of Stage
    callbacks : sequence of Callback
    seed : int
        Seed of :attr:`generator`, reset at the start of every fit (same seed, same result).
    device : str, torch.device or None
        Where the parameters are moved before fitting (None: leave them).
    """

    def __init__(self, params: torch.nn.Module, terms: Mapping[str, Callable], stages: Sequence[Stage],
                 callbacks: Sequence[Callback] = (), seed: int = 0, device=None):
        if not isinstance(params, torch.nn.Module):
            raise ValueError(f"params: expected a torch.nn.Module, got {type(params).__name__}")
        if not stages:
            raise ValueError("stages: expected at least one Stage")
        for s in stages:
            if not isinstance(s, Stage):
                raise ValueError(f"stages: expected Stage instances, got {type(s).__name__}")
            if s.optimizer == "lsq":
                continue
            unknown = (set(s.weights) | set(s.final_weights or {})) - set(terms)
            if unknown:
                raise ValueError(f"stages: stage {s.name!r} weights unknown term(s) {sorted(unknown)}; "
                                 f"terms are {sorted(terms)}")
        self.params = params if device is None else params.to(device)
        self.terms = dict(terms)
        self.stages = list(stages)
        self.callbacks = list(callbacks)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    # ------------------------------------------------------------------ objective
    def evaluate(self, weights: Mapping[str, float]) -> tuple:
        """Weighted total and the per-term weighted values (floats) of the scalar terms."""
        total, parts = None, {}
        for k, w in weights.items():
            if w == 0:
                continue
            v = w * self.terms[k](self.params)
            parts[k] = float(v.detach())
            total = v if total is None else total + v
        if total is None:
            raise ValueError("weights: every term has weight 0")
        return total, parts

    def _run_lsq(self, stage: Stage, weights: dict) -> dict:
        problem = stage.problem(self.params, weights)
        cfg = stage.lm or LMConfig()
        cfg = LMConfig(iterations=int(stage.iterations), lam=cfg.lam, gtol=cfg.gtol, ftol=cfg.ftol,
                       min_diag=cfg.min_diag)

        def report(it, cost, values):
            for cb in self.callbacks:
                cb.on_evaluation(self, stage, {"total": cost})
        res = solve_least_squares(problem, stage.free, cfg, callback=report if self.callbacks else None)
        (stage.write or _write_params)(self.params, res.values)
        return {**res.terms, "total": res.cost, "evaluations": res.evaluations, "solver": res.solver}

    def _run_first_order(self, stage: Stage, weights: dict, free: list) -> dict:
        n_eval = [0]

        def closure():
            opt.zero_grad(set_to_none=True)
            total, parts = self.evaluate(weights)
            if total.requires_grad:
                total.backward()
            n_eval[0] += 1
            for cb in self.callbacks:
                cb.on_evaluation(self, stage, parts)
            return total

        if free and stage.iterations:
            if stage.optimizer == "lbfgs":
                opt = torch.optim.LBFGS(free, lr=stage.lr, max_iter=int(stage.iterations),
                                        max_eval=int(stage.iterations * 5 // 4) + 5, tolerance_grad=stage.tolerance,
                                        tolerance_change=stage.tolerance, history_size=stage.history,
                                        line_search_fn="strong_wolfe")
                opt.step(closure)
            else:
                opt = torch.optim.Adam(free, lr=stage.lr)
                for _ in range(int(stage.iterations)):
                    closure()
                    opt.step()
        with torch.no_grad():
            total, parts = self.evaluate(weights)
        return {**parts, "total": float(total), "evaluations": n_eval[0], "solver": f"torch.optim.{stage.optimizer}"}

    def fit(self) -> FitResult:
        """Run every stage once on the current parameter values.

        Returns
        -------
        FitResult
        """
        self.generator.manual_seed(self.seed)
        res = FitResult()
        try:
            for stage in self.stages:
                free = freeze_except(self.params, stage.free if stage.optimizer != "lsq" else ())
                for r in range(stage.anneal_steps):
                    t0 = time.perf_counter()
                    w = stage.weights_at(r)
                    if stage.optimizer == "lsq":
                        rec = self._run_lsq(stage, w) if stage.iterations else {"total": float("nan"),
                                                                                  "evaluations": 0,
                                                                                  "solver": "none"}
                    else:
                        rec = self._run_first_order(stage, w, free)
                    rec.update(stage=stage.name, round=r, seconds=time.perf_counter() - t0)
                    res.history.append(rec)
                    for cb in self.callbacks:
                        cb.on_stage_end(self, stage, rec)
        finally:
            for p in self.params.parameters():
                p.requires_grad_(True)
        last = res.history[-1]
        res.losses = {k: v for k, v in last.items()
                      if k not in ("stage", "round", "seconds", "evaluations", "solver")}
        return res

    # ------------------------------------------------------------------ sequences
    def fit_sequence(self, num_items: int, prepare: Callable[[int, torch.nn.Module], None],
                     collect: Callable[[int, torch.nn.Module], object] | None = None,
                     checkpoint=None, stop_after: int | None = None) -> FitResult:
        """Fit items ``0 .. num_items-1`` in order, warm-starting each from the previous one.

        Parameters
        ----------
        num_items : int
        prepare : callable(index, params)
            Sets the data of item ``index`` (buffers, closure state) and, if wanted,
            re-initialises parameters; the warm start is the state left by the previous item.
            It must derive everything from ``params`` and the item index (the resumed state).
        collect : callable(index, params) -> object or None
            Result kept per item (default: None; the state dicts are kept in ``states``).
        checkpoint : str, Path or None
            File written atomically after every item (states, outputs, history); if it exists
            at the start, the fit resumes after its last item.
        stop_after : int or None
            Stop (as if interrupted) after this many items in this call.

        Returns
        -------
        FitResult
            ``states`` and ``outputs`` for all items fitted so far (resumed ones included).
        """
        if int(num_items) < 0:
            raise ValueError(f"num_items: expected >= 0, got {num_items}")
        res = FitResult()
        start = 0
        ckpt = Path(checkpoint) if checkpoint is not None else None
        if ckpt is not None and ckpt.is_file():
            data = torch.load(ckpt, weights_only=False)
            if data.get("num_items") != num_items:
                raise ValueError(f"checkpoint: {ckpt} is for {data.get('num_items')} items, not {num_items}")
            res.states, res.outputs, res.history = data["states"], data["outputs"], data["history"]
            start = len(res.states)
            if start:
                self.params.load_state_dict(res.states[-1])
            log.info("resuming %s after item %d", ckpt, start)
        done = 0
        for i in range(start, num_items):
            if stop_after is not None and done >= stop_after:
                break
            prepare(i, self.params)
            r = self.fit()
            for h in r.history:
                h["item"] = i
            res.history += r.history
            res.losses = r.losses
            res.states.append({k: v.detach().cpu().clone() for k, v in self.params.state_dict().items()})
            res.outputs.append(collect(i, self.params) if collect is not None else None)
            if ckpt is not None:
                self._save(ckpt, num_items, res)
            for cb in self.callbacks:
                cb.on_item_end(self, i, r)
            done += 1
        return res

    @staticmethod
    def _save(path: Path, num_items: int, res: FitResult) -> None:
        from shellfit.mesh.io import atomic_path
        with atomic_path(path) as tmp:
            torch.save({"num_items": num_items, "states": res.states, "outputs": copy.deepcopy(res.outputs),
                        "history": res.history}, tmp)

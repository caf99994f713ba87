r"""One optimisation engine for every fit: parameters, weighted terms, staged schedules.

A fit minimises ``sum_k w_k E_k(params)`` over the parameters of an :class:`torch.nn.Module`
(the optimised parameters live here in ``fitting/``, never in the models). A schedule is a list of
frozen :class:`Stage` s; each names the free parameters, the term weights (optionally annealed
geometrically from ``weights`` to ``final_weights`` over ``anneal_steps`` rounds), the optimiser
(L-BFGS with a strong-Wolfe line search, or Adam) and the number of iterations.

:meth:`Trainer.fit_sequence` fits a sequence of items (frames or windows of frames) one after the
other, warm-starting each from the previous result, and checkpoints after each item (atomic
``torch.save``) so an interrupted sequence resumes where it stopped with the same result.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch

__all__ = ["Stage", "Trainer", "FitResult", "Callback", "LoggingCallback", "ProgressCallback",
           "RenderCallback", "freeze_except"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Stage:
    """One stage of a schedule.

    Attributes
    ----------
    name : str
    iterations : int
        L-BFGS iterations (``max_iter`` of one ``step``) or Adam steps, per anneal round.
    weights : mapping str -> float
        Term weights; terms not listed get weight 0 (and are not evaluated).
    final_weights : mapping or None
        Weights reached at the last anneal round (geometric interpolation; linear where a weight is 0).
    anneal_steps : int
        Rounds of the stage (>= 1); with ``final_weights`` None all rounds use ``weights``.
    free : tuple of str or None
        Names of the free parameters (or of submodules, as in ``named_parameters``); None: all.
    optimizer : {"lbfgs", "adam"}
    lr : float
        L-BFGS step scale (1 is standard) or Adam learning rate.
    tolerance : float
        L-BFGS ``tolerance_grad`` and ``tolerance_change``.
    history : int
        L-BFGS history size.
    solver : callable(trainer, stage, weights) -> int or None
        A custom solver for this stage (e.g. Gauss–Newton on residuals) that updates
        ``trainer.params`` in place and returns its number of objective evaluations; replaces
        ``optimizer``.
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
    solver: Callable | None = None

    def __post_init__(self):
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer: expected 'lbfgs' or 'adam', got {self.optimizer!r}")
        if int(self.iterations) < 0 or int(self.anneal_steps) < 1:
            raise ValueError(f"iterations/anneal_steps: expected >= 0 and >= 1, got {self.iterations}, {self.anneal_steps}")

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
        Final weighted value of each term (last stage's weights) and ``"total"``.
    history : list of dict
        Per stage round: ``stage, round, evaluations, seconds`` and the terms.
    states : list of dict
        Per item of a sequence: the module's ``state_dict`` after fitting it (CPU copies).
    outputs : list
        Per item: what the ``collect`` function of :meth:`Trainer.fit_sequence` returned.
    """

    losses: dict = field(default_factory=dict)
    history: list = field(default_factory=list)
    states: list = field(default_factory=list)
    outputs: list = field(default_factory=list)


class Callback:
    """Hooks called by :class:`Trainer`; override what you need."""

    def on_evaluation(self, trainer: "Trainer", stage: Stage, terms: dict) -> None:  # noqa: D401
        """After each objective evaluation (``terms``: weighted values, floats)."""

    def on_stage_end(self, trainer: "Trainer", stage: Stage, record: dict) -> None:
        """After each stage round."""

    def on_item_end(self, trainer: "Trainer", index: int, result: FitResult) -> None:
        """After each item of a sequence (after the checkpoint is written)."""


class LoggingCallback(Callback):
    """Log each term at the end of every stage round (``logging`` at INFO)."""

    def on_stage_end(self, trainer, stage, record):
        terms = ", ".join(f"{k}={v:.4g}" for k, v in record.items() if k not in ("stage", "round"))
        log.info("stage %s round %d: %s", record["stage"], record["round"], terms)


class ProgressCallback(Callback):
    """A tqdm progress bar over the items of a sequence."""

    def __init__(self, total: int, desc: str = "fit", disable: bool | None = None):
        from tqdm.auto import tqdm
        self.bar = tqdm(total=total, desc=desc, disable=disable, leave=False)

    def on_item_end(self, trainer, index, result):
        self.bar.update(1)
        if result.losses:
            self.bar.set_postfix(total=f"{result.losses.get('total', float('nan')):.3g}")
        if self.bar.n >= self.bar.total:
            self.bar.close()


class RenderCallback(Callback):
    """Render every ``every``-th item through the optional ``viewer`` package.

    Parameters
    ----------
    out : str or Path
        Folder of the PNGs (``item_{index:05d}.png``).
    mesh_fn : callable(trainer) -> (verts (V, 3), faces (F, 3))
    every : int
    **render_kwargs
        Passed to ``viewer.render_mesh``.
    """

    def __init__(self, out, mesh_fn: Callable, every: int = 10, **render_kwargs):
        self.out, self.mesh_fn, self.every, self.kw = Path(out), mesh_fn, int(every), render_kwargs

    def on_item_end(self, trainer, index, result):
        if index % self.every:
            return
        try:
            import imageio.v2 as imageio

            import viewer
        except ImportError as exc:  # pragma: no cover - optional
            raise ImportError("periodic renders need the render extra: pip install 'shellfit[render]'") from exc
        from shellfit.mesh.io import atomic_path
        v, f = self.mesh_fn(trainer)
        img = viewer.render_mesh(v, f, **self.kw)
        with atomic_path(self.out / f"item_{index:05d}.png") as tmp:
            imageio.imwrite(tmp, img)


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


class Trainer:
    """Minimise weighted loss terms over the parameters of a module, in stages.

    Parameters
    ----------
    params : torch.nn.Module
        Holds the optimised parameters (``nn.Parameter`` s) and possibly buffers (fixed data).
    terms : mapping str -> callable(params) -> () tensor
        Unweighted loss terms.
    stages : sequence of Stage
    callbacks : sequence of Callback
    seed : int
        ``torch.manual_seed`` at the start of every fit (Adam, random subsets): same seed, same result.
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
            unknown = set(s.weights) | set(s.final_weights or {})
            unknown -= set(terms)
            if unknown:
                raise ValueError(f"stages: stage {s.name!r} weights unknown term(s) {sorted(unknown)}; "
                                 f"terms are {sorted(terms)}")
        self.params = params if device is None else params.to(device)
        self.terms = dict(terms)
        self.stages = list(stages)
        self.callbacks = list(callbacks)
        self.seed = int(seed)

    # ------------------------------------------------------------------ objective
    def evaluate(self, weights: Mapping[str, float]) -> tuple:
        """Weighted total and the per-term weighted values (floats)."""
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

    def _run_round(self, stage: Stage, weights: dict, free: list) -> dict:
        n_eval = [0]
        last = {}

        def closure():
            opt.zero_grad(set_to_none=True)
            total, parts = self.evaluate(weights)
            if total.requires_grad:
                total.backward()
            n_eval[0] += 1
            last.clear()
            last.update(parts)
            last["total"] = float(total.detach())
            for cb in self.callbacks:
                cb.on_evaluation(self, stage, parts)
            return total

        if stage.solver is not None and free and stage.iterations:
            n = stage.solver(self, stage, weights)
            with torch.no_grad():
                total, parts = self.evaluate(weights)
            return {**parts, "total": float(total), "evaluations": int(n or 0)}
        if not free or stage.iterations == 0:
            with torch.no_grad():
                total, parts = self.evaluate(weights)
            return {**parts, "total": float(total), "evaluations": 0}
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
        return {**parts, "total": float(total), "evaluations": n_eval[0]}

    def fit(self) -> FitResult:
        """Run every stage once on the current parameter values.

        Returns
        -------
        FitResult
        """
        torch.manual_seed(self.seed)
        res = FitResult()
        try:
            for stage in self.stages:
                free = freeze_except(self.params, stage.free)
                for r in range(stage.anneal_steps):
                    t0 = time.perf_counter()
                    w = stage.weights_at(r)
                    rec = self._run_round(stage, w, free)
                    rec.update(stage=stage.name, round=r, seconds=time.perf_counter() - t0)
                    res.history.append(rec)
                    for cb in self.callbacks:
                        cb.on_stage_end(self, stage, rec)
        finally:
            for p in self.params.parameters():
                p.requires_grad_(True)
        last = res.history[-1]
        res.losses = {k: v for k, v in last.items() if k not in ("stage", "round", "seconds", "evaluations")}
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
            Sets the data of item ``index`` (e.g. buffers with the observed markers, the previous
            frames for temporal terms) and, if wanted, re-initialises parameters; the warm start
            is the state left by the previous item.
        collect : callable(index, params) -> object or None
            Result kept per item (default: a CPU copy of the state dict).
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

"""The geometry-core table of issue 20 in one run: kernels, sparse factorisation, geodesics, models.

Rows (default path, no flags: ``DiscreteShell(faces)`` eager kernels, ``NewtonSettings()``):

* kernels -- energy, dW/dS~ and the assembled d2W/dS~2 of the bent icosphere of
  ``bench_shell.py`` at 10242 and 40962 vertices (median ms of ``--repeats`` calls, CPU ms);
* factorisation -- one numeric sparse Cholesky of the 4.5k-unknown FAUST path system (the
  rigid-KKT reduced Hessian of the K = 4 geodesic mean -> low_reg_003 at its solution, which is
  positive definite), per backend of :mod:`shellfit.linalg`;
* geodesics -- FAUST (502 vertices, eta 1e-4, K = 4): Shell PGA mean -> low_reg_003,
  low_reg_000 -> low_reg_003, low_reg_000 -> low_reg_007; cactus0 -> cactus1 (5261 vertices,
  eta 1e-3, K = 4; also with ``NewtonSettings(block_jacobi=0)``, the coupled factorisation, where
  the code has that setting) and one exponential step on the cactus: CPU s and wall s (median of
  ``--repeats``), Newton iterations of the final solve (``iterations``) and of the initial path
  (``init_iterations``: coarse levels and midpoint solves of the default ``init``), final energy,
  gradient norm;
* models -- FAUST 9-shape Shell PGA (wall), optionally (``--cactus-pga``) the cactus 10-pose
  Shell PGA on 2 worker processes; with the mean's energy, the spider iterations and, as a
  load-independent measure of the work, the sparse factorisations (by matrix size), assembled
  Hessian blocks (``DiscreteShell.hessian`` calls) and, in newer code, the one-pass diagonal blocks
  (``DiscreteShell.hessian_sum`` calls and the terms they sum) made in this process (summed over
  ``--repeats``; worker processes not counted).

The script measures the ``shellfit`` it imports: run it with ``PYTHONPATH=OTHER_CHECKOUT`` to time
another commit's library with the same script (``meta.library`` / ``meta.library_commit`` record it;
``meta.commit`` is the script's own checkout).

GOAST figures are the recorded single-thread C++ timings quoted in the README and in
``experiments/results/bench_shell_*.json`` / ``bench_geodesic*.json``: recorded, not measured here.
Ratios are ours / GOAST (CPU s where we have them). The machine is shared: every row records the
1-minute load average; CPU seconds (``time.process_time``, one torch/BLAS thread) are the
load-robust figure.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python experiments/benchmarks/bench_core.py [--data ../shared/data] \
        [--repeats 3] [--skip-kernels] [--cactus-pga] [--exp-only | --models-only] \
        [--json experiments/results/bench_core.json]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]

# recorded, not measured here (README; bench_shell_eager.json, bench_geodesic.json)
GOAST_KERNEL_MS = {10242: {"energy": 3.56, "grad dW/dS~": 6.65, "hessian d2W/dS~2": 210.0},
                   40962: {"energy": 14.5, "grad dW/dS~": 27.9, "hessian d2W/dS~2": 939.0}}
GOAST_S = {"cactus geodesic K=4": 61.0, "cactus exp step": 3.3}
TARGETS = {  # issue 20 (seconds; kernels as ratio to GOAST)
    "energy": 0.5, "grad dW/dS~": 0.5, "hessian d2W/dS~2": 0.25,
    "FAUST mean -> low_reg_003 K=4": 0.5, "FAUST low_reg_000 -> 003 K=4": 1.0, "FAUST low_reg_000 -> 007 K=4": 1.0,
    "cactus geodesic K=4": 4.0, "cactus exp step": 0.25, "FAUST Shell PGA (9 shapes)": 5.0,
    "cactus Shell PGA (10 poses, 2 workers)": 45.0}
TARGET_ITERS = {"FAUST mean -> low_reg_003 K=4": 8, "FAUST low_reg_000 -> 003 K=4": 10,
                "FAUST low_reg_000 -> 007 K=4": 10}
RECORDED_ENERGY = {"FAUST low_reg_000 -> 003 K=4": 0.18631760686, "FAUST low_reg_000 -> 007 K=4": 0.35758601905}


def _git_head(path):
    """The commit checked out at ``path`` (``None`` outside git)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=path, capture_output=True, text=True).stdout.strip()
    except OSError:
        return None
    return out or None


def _load():
    return os.getloadavg()[0]


def _timed(fn, repeats):
    """Median wall and CPU seconds over ``repeats`` calls, and the last result."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def bent_sphere(subdiv: int, seed: int = 0):
    """The kernel benchmark problem of ``bench_shell.py``: an ellipsoid and its smooth bend + noise."""
    from shellfit.mesh import icosphere

    v, f = icosphere(subdiv)
    ref = v * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    z = ref[:, 2]
    de = ref.clone()
    de[:, 0] = ref[:, 0] * torch.cos(0.4 * z) + 0.3 * z * z
    de[:, 1] = ref[:, 1] * (1 + 0.1 * torch.sin(2 * math.pi * ref[:, 0]))
    de = de + 1e-3 * torch.randn(de.shape, generator=g, dtype=torch.float64)
    return ref, de, f


def kernel_rows(repeats):
    from shellfit.shell import DiscreteShell

    rows = []
    for subdiv in (5, 6):
        ref, de, f = bent_sphere(subdiv)
        shell = DiscreteShell(f, eta=1e-3, num_verts=ref.shape[0])  # the default path
        V = ref.shape[0]
        jobs = {"energy": lambda: shell(ref, de), "grad dW/dS~": lambda: shell.grad_deformed(ref, de),
                "hessian d2W/dS~2": lambda: shell.hessian_deformed(ref, de)}
        for what, fn in jobs.items():
            fn()  # warm-up (pattern, lazy imports)
            wall, cpu, _ = _timed(fn, repeats)
            goast = GOAST_KERNEL_MS[V][what]
            rows.append({"group": "kernels", "problem": f"{what}, {V} vertices", "wall_ms": 1e3 * wall,
                         "cpu_ms": 1e3 * cpu, "goast_ms_recorded": goast, "ratio_cpu": 1e3 * cpu / goast,
                         "target_ratio": TARGETS[what], "load": _load()})
    return rows


def faust(data):
    from shellfit.mesh import load_meshes
    from shellfit.shell import DiscreteShell

    d = Path(data) / "faust"
    verts, faces = load_meshes([d / f"low_reg_{i:03d}.ply" for i in range(10)])
    model = ROOT / "experiments" / "results" / "stats_faust" / "model_pga.npz"
    mean = torch.as_tensor(np.load(model)["mean"], dtype=torch.float64) if model.exists() else None
    return verts, faces, mean, DiscreteShell(faces, eta=1e-4, num_verts=verts.shape[1])


def factorisation_rows(shell, mean, target, repeats):
    """One numeric factorisation of the K = 4 path system (rigid KKT reduced matrix) per backend."""
    import scipy.sparse as sp

    from shellfit.geodesic import NewtonSettings, geodesic, path_network
    from shellfit.geodesic._step import lumped_mass, rigid_system
    from shellfit.linalg import KKTSolver, SparseSPDSolver, available_backends

    g = geodesic(shell, mean, target, 4, settings=NewtonSettings(tol=1e-6))
    net = path_network(shell, mean, target, 4)
    x = g.path[1:-1]
    H = net.hessian(x)
    C, piv = rigid_system(x, lumped_mass(net, x))
    rows = []
    for backend in available_backends():
        kkt = KKTSolver(H, C, piv, backend=backend, symbolic_cache={})  # warm (analysis cached)
        cache = {}
        SparseSPDSolver(kkt.fact_matrix, backend, cache)
        w1, c1, _ = _timed(lambda: SparseSPDSolver(kkt.fact_matrix, backend, cache), repeats)
        w2, c2, _ = _timed(lambda: KKTSolver(H, C, piv, backend=backend, symbolic_cache=cache), repeats)
        A = kkt.fact_matrix
        rows.append({"group": "factorisation", "problem": f"path system n={A.shape[0]} nnz={A.nnz}, {backend}",
                     "backend": backend, "factor_cpu_ms": 1e3 * c1, "factor_wall_ms": 1e3 * w1,
                     "kkt_cpu_ms": 1e3 * c2, "kkt_wall_ms": 1e3 * w2, "load": _load()})
    return rows


def geodesic_row(name, shell, a, b, repeats, K=4, settings=None):
    from shellfit.geodesic import NewtonSettings, geodesic

    st = settings or NewtonSettings()
    wall, cpu, r = _timed(lambda: geodesic(shell, a, b, K, settings=st), repeats)
    row = {"group": "geodesic", "problem": name, "vertices": int(a.shape[0]), "wall_s": wall, "cpu_s": cpu,
           "iterations": r.iterations, "init_iterations": getattr(r, "init_iterations", 0),
           "total_iterations": r.iterations + getattr(r, "init_iterations", 0), "energy": r.energy,
           "grad_norm": r.grad_norm, "converged": r.converged,
           "target_s": TARGETS.get(name), "target_iterations": TARGET_ITERS.get(name), "load": _load()}
    if name in GOAST_S:
        row.update(goast_s_recorded=GOAST_S[name], ratio_cpu=cpu / GOAST_S[name])
    if name in RECORDED_ENERGY:
        row.update(energy_before=RECORDED_ENERGY[name],
                   energy_rel_diff=(r.energy - RECORDED_ENERGY[name]) / RECORDED_ENERGY[name])
    return row, r


class _WorkCounter:
    """Counts the sparse factorisations (by matrix size) and assembled Hessian blocks made in this
    process while active: a load-independent measure of the work of a fit (any library version)."""

    def __init__(self):
        self.factorisations, self.hessians, self.hessian_sums, self.hessian_sum_terms = {}, 0, 0, 0

    def __enter__(self):
        from shellfit.linalg import SparseSPDSolver
        from shellfit.shell import DiscreteShell

        self._saved = (SparseSPDSolver.__init__, DiscreteShell.hessian, getattr(DiscreteShell, "hessian_sum", None))
        init, hess, hsum = self._saved

        def counted_init(solver, A, *a, **k):
            n = int(A.shape[0])
            self.factorisations[n] = self.factorisations.get(n, 0) + 1
            return init(solver, A, *a, **k)

        def counted_hessian(shell, *a, **k):
            self.hessians += 1
            return hess(shell, *a, **k)

        def counted_sum(shell, x, refs=None, ref_weights=None, deformeds=None, deformed_weights=None):
            # newer code: one pass for the diagonal block of several terms (counted apart)
            self.hessian_sums += 1
            self.hessian_sum_terms += sum(0 if s is None else int(s.shape[0]) for s in (refs, deformeds))
            return hsum(shell, x, refs, ref_weights, deformeds, deformed_weights)

        SparseSPDSolver.__init__, DiscreteShell.hessian = counted_init, counted_hessian
        if hsum is not None:
            DiscreteShell.hessian_sum = counted_sum
        return self

    def __exit__(self, *exc):
        from shellfit.linalg import SparseSPDSolver
        from shellfit.shell import DiscreteShell

        SparseSPDSolver.__init__, DiscreteShell.hessian = self._saved[:2]
        if self._saved[2] is not None:
            DiscreteShell.hessian_sum = self._saved[2]


def model_row(name, verts, faces, eta, repeats, executor="serial", workers=None):
    from shellfit.stats import ShellPGA

    with _WorkCounter() as work:
        wall, cpu, m = _timed(lambda: ShellPGA(eta=eta, steps=4, variance=0.99, executor=executor,
                                               max_workers=workers).fit(verts, faces), repeats)
    timings = getattr(m, "timings", {}) or {}
    return {"group": "model", "problem": name, "shapes": int(verts.shape[0]), "vertices": int(verts.shape[1]),
            "wall_s": wall, "cpu_s_this_process": cpu, "modes": int(m.n_modes),
            "mean_energy": float(m.mean_energy), "spider_iterations": timings.get("spider_iterations"),
            "factorisations_this_process_by_size": {str(k): v for k, v in sorted(work.factorisations.items())},
            "hessian_blocks_this_process": work.hessians, "hessian_sum_calls_this_process": work.hessian_sums,
            "hessian_sum_terms_this_process": work.hessian_sum_terms, "repeats": repeats,
            "target_s": TARGETS.get(name), "load": _load()}


def _fmt(v, f="{:.3f}"):
    return "-" if v is None else (f.format(v) if isinstance(v, float) else str(v))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--skip-kernels", action="store_true")
    ap.add_argument("--skip-models", action="store_true")
    ap.add_argument("--cactus-pga", action="store_true", help="also the cactus 10-pose model (2 workers, minutes)")
    ap.add_argument("--exp-only", action="store_true",
                    help="only the cactus exponential-step rows (the cactus K=4 path is solved untimed first)")
    ap.add_argument("--models-only", action="store_true",
                    help="only the model rows (FAUST Shell PGA; with --cactus-pga also the cactus model)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    load_start = list(os.getloadavg())
    from shellfit.geodesic import NewtonSettings, geodesic
    from shellfit.mesh import load_meshes

    rows = []
    if args.exp_only:
        args.skip_kernels = args.skip_models = True
    if args.models_only:
        verts, faces, mean, shell = faust(args.data)
        geodesic(shell, verts[0], verts[3], 2, settings=NewtonSettings(max_iter=2))  # warm-up
        rows.append(model_row("FAUST Shell PGA (9 shapes)", verts[:9], faces, 1e-4, args.repeats))
        if args.cactus_pga:
            cv, cf = load_meshes([Path(args.data) / "cactus" / f"cactus{i}.ply" for i in range(10)])
            rows.append(model_row("cactus Shell PGA (10 poses, 2 workers)", cv, cf, 1e-3, 1, "process", 2))
        args.skip_kernels = True
    if not args.skip_kernels:
        rows += kernel_rows(max(args.repeats, 5))
    if not args.models_only:
        rows += _path_rows(args, verts_faces=faust(args.data))
    _report(args, rows, load_start)
    return 0


def _path_rows(args, verts_faces):
    """The factorisation, geodesic, exponential-step and (unless skipped) model rows."""
    from shellfit.geodesic import NewtonSettings, exp_step, geodesic
    from shellfit.mesh import load_meshes
    from shellfit.shell import DiscreteShell

    rows = []
    verts, faces, mean, shell = verts_faces
    geodesic(shell, verts[0], verts[3], 2, settings=NewtonSettings(max_iter=2))  # warm-up
    if args.exp_only:
        pass
    elif mean is not None:
        rows += factorisation_rows(shell, mean, verts[3], max(args.repeats, 5))
        rows.append(geodesic_row("FAUST mean -> low_reg_003 K=4", shell, mean, verts[3], args.repeats)[0])
    if not args.exp_only:
        rows.append(geodesic_row("FAUST low_reg_000 -> 003 K=4", shell, verts[0], verts[3], args.repeats)[0])
        rows.append(geodesic_row("FAUST low_reg_000 -> 007 K=4", shell, verts[0], verts[7], args.repeats)[0])
    cv, cf = load_meshes([Path(args.data) / "cactus" / f"cactus{i}.ply" for i in range(10)])
    cshell = DiscreteShell(cf, eta=1e-3, num_verts=cv.shape[1])
    row, g = geodesic_row("cactus geodesic K=4", cshell, cv[0], cv[1], 1)
    if not args.exp_only:
        rows.append(row)
    # newer code: the same path with the coupled factorisation
    if "block_jacobi" in NewtonSettings.__dataclass_fields__ and not args.exp_only:
        from dataclasses import replace

        row2, _ = geodesic_row("cactus geodesic K=4, coupled factorisation (block_jacobi=0)", cshell, cv[0], cv[1],
                               1, settings=replace(NewtonSettings(), block_jacobi=0))
        row2["target_s"] = None
        rows.append(row2)
    exp_repeats = max(args.repeats, 5)  # sub-second rows: a median of at least 5
    wall, cpu, r = _timed(lambda: exp_step(cshell, g.path[0], g.path[1]), exp_repeats)
    rows.append({"group": "geodesic", "problem": "cactus exp step", "vertices": int(cv.shape[1]), "wall_s": wall,
                 "cpu_s": cpu, "iterations": r.iterations, "energy": None, "grad_norm": r.grad_norm,
                 "converged": r.converged, "target_s": TARGETS["cactus exp step"],
                 "goast_s_recorded": GOAST_S["cactus exp step"], "ratio_cpu": cpu / GOAST_S["cactus exp step"],
                 "linear_iterations": getattr(r, "linear_iterations", None), "repeats": exp_repeats, "load": _load()})
    try:  # newer code: the step's preconditioner built once per base shape and reused (e.g. reflections)
        from shellfit.geodesic import ExpPreconditioner
    except ImportError:
        ExpPreconditioner = None
    if ExpPreconditioner is not None:
        P = ExpPreconditioner(cshell, g.path[1])
        wall, cpu, r = _timed(lambda: exp_step(cshell, g.path[0], g.path[1], preconditioner=P), exp_repeats)
        rows.append({"group": "geodesic", "problem": "cactus exp step, preconditioner reused", "vertices": int(cv.shape[1]),
                     "wall_s": wall, "cpu_s": cpu, "iterations": r.iterations, "energy": None,
                     "grad_norm": r.grad_norm, "converged": r.converged, "target_s": None,
                     "linear_iterations": r.linear_iterations, "repeats": exp_repeats, "load": _load()})
    if not args.skip_models:
        rows.append(model_row("FAUST Shell PGA (9 shapes)", verts[:9], faces, 1e-4, 1))
        if args.cactus_pga:
            rows.append(model_row("cactus Shell PGA (10 poses, 2 workers)", cv, cf, 1e-3, 1, "process", 2))
    return rows


def _report(args, rows, load_start):
    print(f"threads={torch.get_num_threads()}  (GOAST: recorded, not measured here)")
    for r in rows:
        if r["group"] == "kernels":
            print(f"{r['problem']:<42} cpu {r['cpu_ms']:9.2f} ms  wall {r['wall_ms']:9.2f} ms  GOAST {r['goast_ms_recorded']:7.2f} ms"
                  f"  ratio {r['ratio_cpu']:5.2f} (target <= {r['target_ratio']})  load {r['load']:.1f}")
        elif r["group"] == "factorisation":
            print(f"{r['problem']:<42} factor cpu {r['factor_cpu_ms']:7.1f} ms  KKT cpu {r['kkt_cpu_ms']:7.1f} ms"
                  f"  load {r['load']:.1f}")
        elif r["group"] == "geodesic":
            print(f"{r['problem']:<42} cpu {r['cpu_s']:7.2f} s  wall {r['wall_s']:7.2f} s  it {r['iterations']:3d}"
                  f" (+{r.get('init_iterations', 0)} init)"
                  f"  E {_fmt(r['energy'], '{:.11f}')}  |g| {r['grad_norm']:.1e}  target {_fmt(r['target_s'])} s"
                  f"  GOAST {_fmt(r.get('goast_s_recorded'))} s  load {r['load']:.1f}")
        else:
            print(f"{r['problem']:<42} wall {r['wall_s']:7.2f} s  cpu(this process) {r['cpu_s_this_process']:7.2f} s"
                  f"  target {_fmt(r['target_s'])} s  load {r['load']:.1f}  E {r['mean_energy']:.13f}"
                  f"  spider it {r['spider_iterations']}  factorisations {r['factorisations_this_process_by_size']}"
                  f"  Hessian blocks {r['hessian_blocks_this_process']}"
                  f" + one-pass sums {r['hessian_sum_calls_this_process']} ({r['hessian_sum_terms_this_process']} terms)")
    if args.json:
        commit = _git_head(ROOT)
        LIB = Path(__import__("shellfit").__file__).resolve().parent  # the library measured (PYTHONPATH)
        meta = {"command": " ".join([os.path.basename(sys.executable)] + sys.argv), "commit": commit,
                "threads": torch.get_num_threads(), "load_avg_at_start": load_start,
                "load_avg_at_end": list(os.getloadavg()), "process_cpu_s": time.process_time(), "cpu_count": os.cpu_count(),
                "env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")},
                "library": str(LIB), "library_commit": _git_head(LIB),
                "goast": "recorded, not measured here (README, bench_shell_eager.json, bench_geodesic.json)"}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    raise SystemExit(main())

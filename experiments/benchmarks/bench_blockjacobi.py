"""Block-Jacobi CG against the coupled factorisation in Newton, on the large real path systems.

For each pair, the K-step geodesic is solved twice in one process with the default path
(``NewtonSettings()``: block-Jacobi CG for unshifted systems of >= 20000 unknowns) and with
``NewtonSettings(block_jacobi=0)`` (one factorisation of the coupled system). Recorded per solve: CPU
seconds (``time.process_time``, one thread), wall seconds, Newton iterations of the final solve and of
the initial path, final energy, gradient norm, and, from the solver's debug log, how many Newton
systems were solved by block-Jacobi CG / lagged CG and their CG iterations.

Pairs: ``cactus0 -> cactus1`` is the development case (the one bench_core times); the three faces
pairs (7118 vertices, eta = 3 mm^2 as in ``experiments/stats_faces.py``; 64k unknowns at K = 4;
gradient tolerance 1e-6, the models' default: W is in mm^2 there, ~1.6e3, and 1e-8 lies at round-off) and
``cactus0 -> cactus5`` were not used to choose anything. Before timing, each variant runs one Newton
iteration of the same pair (kernel pattern and symbolic analyses built; both variants alike).

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python -m experiments.benchmarks.bench_blockjacobi \\
        --data ../shared/data --json experiments/results/bench_blockjacobi.json
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import time
from dataclasses import replace
from pathlib import Path

import torch

from experiments._record import Run

ROOT = Path(__file__).resolve().parents[2]
CASES = [  # (name, folder, start, end, eta, gradient tolerance, role)
    ("cactus0 -> cactus1", "cactus", "cactus0.ply", "cactus1.ply", 1e-3, 1e-8, "development"),
    ("cactus0 -> cactus5", "cactus", "cactus0.ply", "cactus5.ply", 1e-3, 1e-8, "evaluation"),
    ("faces neutral -> smile", "faces", "neutral.ply", "smile.ply", 3.0, 1e-6, "evaluation"),
    ("faces neutral -> disgust", "faces", "neutral.ply", "disgust.ply", 3.0, 1e-6, "evaluation"),
    ("faces neutral -> surprise", "faces", "neutral.ply", "surprise.ply", 3.0, 1e-6, "evaluation"),
]


class _Count(logging.Handler):
    """Counts the Newton debug lines of block-Jacobi and lagged CG solves."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.block, self.lagged, self.cg = 0, 0, 0

    def emit(self, record):
        msg = record.getMessage()
        m = re.search(r"(block-Jacobi CG|lagged factorisation), (\d+) (?:CG )?iterations \(used\)", msg)
        if m:
            self.cg += int(m.group(2))
            if m.group(1).startswith("block"):
                self.block += 1
            else:
                self.lagged += 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cases", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    run = Run()
    from shellfit.geodesic import NewtonSettings, geodesic
    from shellfit.mesh import load_meshes
    from shellfit.shell import DiscreteShell

    nlog = logging.getLogger("shellfit.geodesic.newton")
    nlog.setLevel(logging.DEBUG)
    cases = CASES if args.cases is None else [c for c in CASES if c[0] in args.cases.split(",")]
    rows = []
    for name, folder, a, b, eta, tol, role in cases:
        (va, vb), faces = load_meshes([Path(args.data) / folder / a, Path(args.data) / folder / b])
        shell = DiscreteShell(faces, eta=eta, num_verts=va.shape[0])
        variants = {"default (block-Jacobi CG)": NewtonSettings(tol=tol),
                    "coupled factorisation (block_jacobi=0)": NewtonSettings(tol=tol, block_jacobi=0)}
        for st in variants.values():  # warm-up: pattern, symbolic analyses
            geodesic(shell, va, vb, args.steps, settings=replace(st, max_iter=1))
        res = {}
        for label, st in variants.items():
            h = _Count()
            nlog.addHandler(h)
            c0, t0 = time.process_time(), time.perf_counter()
            g = geodesic(shell, va, vb, args.steps, settings=st)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
            nlog.removeHandler(h)
            res[label] = g.energy
            rows.append({"case": name, "role": role, "variant": label, "vertices": int(va.shape[0]),
                         "unknowns": 3 * int(va.shape[0]) * (args.steps - 1), "eta": eta, "steps": args.steps,
                         "tol": tol,
                         "cpu_s": cpu, "wall_s": wall, "iterations": g.iterations,
                         "init_iterations": g.init_iterations, "energy": g.energy, "grad_norm": g.grad_norm,
                         "converged": g.converged, "block_jacobi_solves": h.block, "lagged_cg_solves": h.lagged,
                         "cg_iterations": h.cg, "load": os.getloadavg()[0]})
            print(f"{name:<28} {label:<40} cpu {cpu:7.2f} s  wall {wall:7.2f} s  it {g.iterations:3d} "
                  f"(+{g.init_iterations})  E {g.energy:.12g}  |g| {g.grad_norm:.1e}  block {h.block} lagged "
                  f"{h.lagged} CG {h.cg}  load {rows[-1]['load']:.1f}", flush=True)
        e0, e1 = res.values()
        rows[-1]["energy_rel_diff_vs_default"] = (e1 - e0) / abs(e0)
    if args.json:
        run.write_json(Path(args.json), {"threads": torch.get_num_threads(), "rows": rows,
                                         "env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS",
                                                                                "OMP_NUM_THREADS")}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

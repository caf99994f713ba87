"""Assembled Hessians of the shell networks that the FAUST Shell PGA fit builds, timed one by one.

Networks (FAUST, 502 vertices, eta 1e-4; shapes ``low_reg_000 .. 008``):

* ``elastic average, 9 inputs`` -- ``sum_i W[s_i, x]`` at the inputs' vertex average (the mean's
  start and every principal-variation average: one free shape, 9 terms where it is deformed);
* ``spider mean block, 9 paths`` -- ``sum_i W[m, p_i]`` (one free shape, 9 terms where it is the
  reference), the mean block of every spider iteration;
* ``path K=2`` / ``path K=4`` -- the path network from ``low_reg_000`` to ``low_reg_003`` on the
  linear interpolation (one / three free shapes: each inner shape deformed in one term and reference
  in the next; K = 4 also has two couplings), the spider's path blocks.

Each row: median CPU and wall ms of ``--repeats`` calls of ``ShellNetwork.hessian`` (after one
warm-up), and two checks that the matrix is the same in every library version: its Frobenius norm
and ``v^T H v`` for a fixed random ``v``. The script times whatever ``shellfit`` is on
``PYTHONPATH`` (``meta.library``), so two versions are compared with the same script:

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=OTHER_CHECKOUT python experiments/benchmarks/bench_network_hessian.py \
        --data ../shared/data [--repeats 30] [--json experiments/results/bench_network_hessian.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

try:  # run as a script: its own directory is on sys.path
    from bench_core import ROOT, _git_head
except ImportError:  # python -m experiments.benchmarks.bench_network_hessian
    from experiments.benchmarks.bench_core import ROOT, _git_head


def networks(data):
    """``[(name, network, x)]`` of the four network types (see the module docstring)."""
    from shellfit.geodesic import ShellNetwork, path_network
    from shellfit.mesh import load_meshes
    from shellfit.shell import DiscreteShell

    d = Path(data) / "faust"
    verts, faces = load_meshes([d / f"low_reg_{i:03d}.ply" for i in range(9)])
    verts = verts.to(torch.float64)
    shell = DiscreteShell(faces, eta=1e-4, num_verts=verts.shape[1])
    avg = verts.mean(0)
    out = [("elastic average, 9 inputs", ShellNetwork(shell, verts, 1, [(1 + i, 0, 1.0) for i in range(9)]), avg[None]),
           ("spider mean block, 9 paths", ShellNetwork(shell, verts, 1, [(0, 1 + i, 2.0) for i in range(9)]), avg[None])]
    a, b = verts[0], verts[3]
    for K in (2, 4):
        t = torch.arange(1, K, dtype=torch.float64)[:, None, None] / K
        out.append((f"path K={K}", path_network(shell, a, b, K), a + t * (b - a)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    load_start = list(os.getloadavg())
    import shellfit

    rows = []
    for name, net, x in networks(args.data):
        H = net.hessian(x)  # warm-up: patterns, native library
        v = np.random.default_rng(0).standard_normal(H.shape[0])
        walls, cpus = [], []
        for _ in range(args.repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            H = net.hessian(x)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        rows.append({"problem": name, "unknowns": int(H.shape[0]), "nnz": int(H.nnz), "terms": len(net.edges),
                     "cpu_ms": 1e3 * statistics.median(cpus), "wall_ms": 1e3 * statistics.median(walls),
                     "frobenius": float(np.sqrt((H.data ** 2).sum())), "vHv": float(v @ (H @ v)),
                     "repeats": args.repeats, "load": os.getloadavg()[0]})
        print(f"{name:<30} n={H.shape[0]:5d}  cpu {rows[-1]['cpu_ms']:7.2f} ms  wall {rows[-1]['wall_ms']:7.2f} ms"
              f"  |H|_F {rows[-1]['frobenius']:.15g}  vHv {rows[-1]['vHv']:.15g}")
    if args.json:
        lib = Path(shellfit.__file__).resolve().parent
        meta = {"command": "python " + " ".join([os.path.relpath(sys.argv[0], ROOT)] + sys.argv[1:]),
                "commit": _git_head(ROOT), "threads": torch.get_num_threads(), "load_avg_at_start": load_start,
                "load_avg_at_end": list(os.getloadavg()), "cpu_count": os.cpu_count(),
                "env": {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")},
                "library": str(lib), "library_commit": _git_head(lib.parent)}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: groupwise correspondence of generated families of different people, cost against N and
against pyFM in the same run.

Families from ``data_tools/correspondence_family.py`` (development seed 11: timing only, no accuracy is
claimed from it). For each size N the table prints the vertex range, our compute time (median of
``--repeat`` runs; wall and process CPU seconds) from the meshes to the cycle-consistent network plus
the point maps of every shape to the reference (N > 4; the other pairs' point maps are computed on
demand, :meth:`MatchResult.p2p`) or of all ordered pairs (N <= 4, as pyFM's row), the stages, and the growth factor against the previous N. With ``--pyfm`` the
4-body row also runs pyFM (pairwise WKS fits on every ordered pair + Consistent ZoomOut) on the same
meshes in the same process, and prints the ratio. The Laplace–Beltrami stage is timed against pyFM's
``TriMesh.process`` on the same meshes.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
    python experiments/benchmarks/bench_correspondence.py --sizes 4,8,16 --vertices 9000,11000 [--pyfm]
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from shellfit.correspondence import MatchConfig, clear_basis_cache, laplace_beltrami_basis, match_shapes

ROOT = Path(__file__).resolve().parents[2]


def _experiment():
    """The experiment module (for its pyFM runner), loaded by path without touching ``sys.path``."""
    spec = importlib.util.spec_from_file_location("correspondence_groupwise", ROOT / "experiments" /
                                                  "correspondence_groupwise.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def time_ours(tc, cfg, all_pairs: bool):
    clear_basis_cache()
    w, c = time.perf_counter(), time.process_time()
    res = match_shapes(tc.verts, tc.faces, cfg)
    r = res.network.reference
    maps = res.all_p2p() if all_pairs else {i: res.p2p(i, r) for i in range(len(tc)) if i != r}
    return time.perf_counter() - w, time.process_time() - c, res, maps


def time_basis(tc, n_eigs=100):
    from pyFM.mesh import TriMesh

    ours, pyfm = [0.0, 0.0], [0.0, 0.0]
    for v, f in zip(tc.verts, tc.faces):
        w, c = time.perf_counter(), time.process_time()
        laplace_beltrami_basis(v, f, k=n_eigs, cache=False)
        ours = [ours[0] + time.perf_counter() - w, ours[1] + time.process_time() - c]
        w, c = time.perf_counter(), time.process_time()
        TriMesh(v, f, area_normalize=True).process(k=n_eigs, verbose=False)
        pyfm = [pyfm[0] + time.perf_counter() - w, pyfm[1] + time.process_time() - c]
    return ours, pyfm


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="4,8,16")
    ap.add_argument("--vertices", default="9000,11000", help="vertex range of the generated shapes")
    ap.add_argument("--seed", type=int, default=11, help="a development seed (timing only)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--pyfm", action="store_true", help="run pyFM on the 4-body family too (same run)")
    ap.add_argument("--json", default=str(ROOT / "experiments" / "results" / "correspondence" / "bench.json"))
    args = ap.parse_args(argv)
    from data_tools.correspondence_family import make_family

    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    lo, hi = (int(x) for x in args.vertices.split(","))
    cfg = MatchConfig()
    # the commit when the run starts (a commit made while it runs is not its code)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                            check=False).stdout.strip()
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        fam = make_family(n, args.seed, vertex_range=(lo, hi))
        tc = fam.collection
        runs = [time_ours(tc, cfg, all_pairs=n <= 4) for _ in range(max(1, args.repeat))]
        walls, cpus = [r[0] for r in runs], [r[1] for r in runs]
        res = runs[0][2]
        row = {"n": n, "vertices": [int(len(v)) for v in tc.verts], "ours_wall_s": statistics.median(walls),
               "ours_cpu_s": statistics.median(cpus), "stages_wall_s": {k: round(float(v), 2) for k, v in
                                                                         res.timings.items()},
               "alternatives_run": res.diagnostics.get("alternatives_run"), "load_average": list(os.getloadavg())}
        if args.pyfm and n == 4:
            exp = _experiment()
            w, c = time.perf_counter(), time.process_time()
            _, czo, _ = exp.run_pyfm(tc, czo_repeats=1)
            row["pyfm_czo_wall_s"] = czo[0][1]["total"]
            row["pyfm_czo_cpu_s"] = czo[0][1]["total_cpu"]
            (bo, bp) = time_basis(tc)
            row["basis_ours_wall_cpu_s"], row["basis_pyfm_wall_cpu_s"] = bo, bp
        rows.append(row)
        print(f"N={n:2d} vertices {min(row['vertices'])}-{max(row['vertices'])}: ours {row['ours_wall_s']:.1f} s wall "
              f"({row['ours_cpu_s']:.1f} s CPU)" + (f", pyFM CZO {row['pyfm_czo_wall_s']:.1f} s wall "
                                                  f"({row['pyfm_czo_cpu_s']:.1f} s CPU)" if "pyfm_czo_wall_s" in row
                                                  else "") + f"; stages {row['stages_wall_s']}", flush=True)
    print(f"{'N':>3s} {'vertices':>12s} {'wall s':>8s} {'CPU s':>8s} {'CPU growth':>11s} {'vs pyFM CZO (CPU)':>18s}")
    prev = None
    for r in rows:
        g = f"{r['ours_cpu_s'] / prev['ours_cpu_s']:.2f}x/{r['n'] / prev['n']:.0f}x" if prev else "-"
        p = f"{r['ours_cpu_s'] / r['pyfm_czo_cpu_s']:.2f}" if "pyfm_czo_cpu_s" in r else "-"
        print(f"{r['n']:3d} {min(r['vertices']):>5d}-{max(r['vertices']):<6d} {r['ours_wall_s']:8.1f} "
              f"{r['ours_cpu_s']:8.1f} {g:>11s} {p:>18s}")
        if "basis_ours_wall_cpu_s" in r:
            print(f"    Laplace-Beltrami (100 pairs, {r['n']} meshes): ours {r['basis_ours_wall_cpu_s'][1]:.2f} s CPU, "
                  f"pyFM TriMesh.process {r['basis_pyfm_wall_cpu_s'][1]:.2f} s CPU, ratio "
                  f"{r['basis_ours_wall_cpu_s'][1] / r['basis_pyfm_wall_cpu_s'][1]:.2f}")
        prev = r
    print(f"load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores, shared); 1 thread")
    out = {"command": " ".join(["python", "experiments/benchmarks/bench_correspondence.py", *argv]),
           "commit": commit, "seed": args.seed, "split": "development (timing only)", "settings": repr(cfg),
           "rows": rows}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Initial paths of the FAUST K = 4 geodesics: the old default (linear) against the default ``init``.

For every pair of FAUST ``low_reg`` poses listed (502 vertices, eta 1e-4, K = 4) both solves run in
one process, 1 thread: CPU seconds, Newton iterations of the final solve and of the initial path,
final energy, convergence, and the relative energy difference (default - linear) / linear. The
first three pairs are the ``bench_core`` rows (used while choosing ``nric_path``'s angle weight);
the others were not used for any choice (held out).

    OPENBLAS_NUM_THREADS=1 python -m experiments.benchmarks.bench_geodesic_init --data ../shared/data \\
        --json experiments/results/bench_geodesic_init.json

``--log-paths``: instead, the ten Shell PGA log paths (the FAUST PGA mean -> low_reg_000..009, as
``ShellPGA.project`` solves them) with ``init="hierarchical"`` (what the projection asks for) against
the default.

``--midpoint``: the default against the same start with the NRIC midpoint at K = 2 forced (the
rule before the rotation-blend test ``paths._BLEND_STRAIN``), on the development pairs, the held-out
pairs and the other nine log paths (held out too).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
DEV = [("mean", 3), (0, 3), (0, 7)]
HELD_OUT = [(0, 1), (0, 2), (0, 4), (0, 5), (0, 6), (0, 8), (1, 9), (2, 6), (4, 8), (5, 9)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--log-paths", action="store_true", help="mean -> low_reg_000..009, hierarchical vs default")
    ap.add_argument("--midpoint", action="store_true", help="default vs the NRIC midpoint forced at K = 2")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    load_start = list(os.getloadavg())
    from experiments.benchmarks.bench_core import faust
    from shellfit.geodesic import NewtonSettings, geodesic

    verts, faces, mean, shell = faust(args.data)
    geodesic(shell, verts[0], verts[3], 2, settings=NewtonSettings(max_iter=2))  # warm-up
    rows = []
    import shellfit.geodesic.paths as paths

    base = "hierarchical" if args.log_paths else "nric_midpoint" if args.midpoint else "linear"
    groups = [("log paths", [("mean", j) for j in range(10)])] if args.log_paths else \
        [("development", DEV), ("held out", HELD_OUT)]
    if args.midpoint:
        groups.append(("held out", [("mean", j) for j in range(10) if j != 3]))
    rule = paths._BLEND_STRAIN
    for group, pairs in groups:
        for i, j in pairs:
            if i == "mean" and mean is None:
                continue
            a = mean if i == "mean" else verts[i]
            row = {"pair": f"{'mean' if i == 'mean' else f'low_reg_{i:03d}'} -> low_reg_{j:03d}", "group": group}
            if args.midpoint:  # what the K = 2 rule tests: the rotation blend's midpoint strain
                mid = paths.rotation_blend(shell.topology.edges, a, verts[j], 0.5)
                row["blend_strain"] = paths._midpoint_strain(shell, a, verts[j], mid)
                row["blend_rule"] = rule
            for init in (base, "multilevel"):
                paths._BLEND_STRAIN = 0.0 if init == "nric_midpoint" else rule
                c0, t0 = time.process_time(), time.perf_counter()
                r = geodesic(shell, a, verts[j], 4, init="multilevel" if init == "nric_midpoint" else init)
                row[init] = {"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - t0,
                             "iterations": r.iterations, "init_iterations": r.init_iterations, "energy": r.energy,
                             "grad_norm": r.grad_norm, "converged": r.converged, "load": os.getloadavg()[0]}
            lin, ml = row[base], row["multilevel"]
            row["energy_rel_diff"] = (ml["energy"] - lin["energy"]) / lin["energy"]
            row["cpu_ratio"] = lin["cpu_s"] / ml["cpu_s"]
            rows.append(row)
            print(f"{row['pair']:<32} {group:<11} {base} {lin['cpu_s']:6.2f} s {lin['iterations']:3d} it  "
                  f"default {ml['cpu_s']:6.2f} s {ml['iterations']:3d} (+{ml['init_iterations']}) it  "
                  f"E {ml['energy']:.11f} rel {row['energy_rel_diff']:+.1e}  x{row['cpu_ratio']:.1f}", flush=True)
    if args.json:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                                    capture_output=True, text=True).stdout.strip())
        meta = {"command": " ".join([os.path.basename(sys.executable)] + sys.argv), "commit": commit, "dirty": dirty,
                "threads": torch.get_num_threads(), "load_avg_at_start": load_start,
                "load_avg_at_end": list(os.getloadavg()), "process_cpu_s": time.process_time()}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: groupwise correspondence of independently remeshed collections vs pyFM, same run.

Prints, per collection: sizes, our compute time (median of --repeat runs; evaluation excluded),
pyFM's Consistent ZoomOut pipeline time (basis + pairwise fits + Consistent ZoomOut + point maps)
measured in the same run as the anchor, their ratio (wall and process CPU seconds), and the
accuracy of both (mean / worst geodesic error over all ordered pairs, flipped pairs). The issue's
recorded anchor for 4 remeshed bodies is ~10 s of compute for pyFM Consistent ZoomOut. The machine
is shared: run single-threaded and read the ratios, with the load average printed at the end.

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
    python experiments/benchmarks/bench_correspondence.py [--data DIR] [--collections bodies] [--repeat 3]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

from correspondence_groupwise import build_collection, evaluate, run_ours, run_pyfm  # noqa: E402

from shellfit.correspondence import GeodesicErrors, MatchConfig  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--collections", default="bodies")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=str(ROOT / "experiments" / "results" / "correspondence" / "bench.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for name in args.collections.split(","):
        tc, sym = build_collection(name, Path(args.data))
        ev = [GeodesicErrors(v, f) for v, f in zip(tc.verts, tc.faces)]
        ours, pyfm, res, rp = [], [], None, None
        for _ in range(max(1, args.repeat)):  # alternate the two so that load changes hit both
            p2p, tm, _ = run_ours(tc, MatchConfig())
            ours.append((tm["total"], tm["total_cpu"]))
            _, czo_runs, _ = run_pyfm(tc, czo_repeats=1)
            czo, tcz, _ = czo_runs[0]
            pyfm.append((tcz["total"], tcz["total_cpu"]))
        res = evaluate(tc, sym, p2p, ev)
        rp = evaluate(tc, sym, czo, ev)
        o, p = np.median(ours, 0), np.median(pyfm, 0)
        rows.append({"collection": name, "sizes": [len(v) for v in tc.verts], "repeat": args.repeat,
                     "ours_s": float(o[0]), "ours_cpu_s": float(o[1]), "pyfm_czo_s": float(p[0]),
                     "pyfm_czo_cpu_s": float(p[1]), "ratio": float(o[0] / p[0]), "ratio_cpu": float(o[1] / p[1]),
                     "ours": {k: res[k] for k in ("mean", "worst", "flipped")},
                     "pyfm_czo": {k: rp[k] for k in ("mean", "worst", "flipped")},
                     "load_average": list(os.getloadavg())})
    print(f"{'collection':10s} {'vertices':>14s} {'ours s (cpu)':>14s} {'pyFM CZO s (cpu)':>17s} {'ratio (cpu)':>12s}  "
          f"{'ours mean/worst/flips':>22s}  {'pyFM mean/worst/flips':>22s}")
    for r in rows:
        o, p = r["ours"], r["pyfm_czo"]
        print(f"{r['collection']:10s} {min(r['sizes']):>6d}-{max(r['sizes']):<7d} {r['ours_s']:6.1f} ({r['ours_cpu_s']:5.1f}) "
              f"{r['pyfm_czo_s']:8.1f} ({r['pyfm_czo_cpu_s']:5.1f}) {r['ratio']:5.2f} ({r['ratio_cpu']:4.2f})  "
              f"{o['mean']:.4f}/{o['worst']:.4f}/{o['flipped']:<3d}      {p['mean']:.4f}/{p['worst']:.4f}/{p['flipped']}")
    print("anchor (issue, 4 remeshed bodies): pyFM Consistent ZoomOut ~10 s, mean 0.021-0.026, worst 0.043")
    print(f"load average {os.getloadavg()[0]:.2f} (2 shared cores)")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

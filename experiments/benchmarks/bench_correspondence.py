"""Benchmark: groupwise correspondence of independently remeshed collections vs pyFM, same run.

Prints, per collection: sizes, our total time (median of --repeat runs), pyFM's Consistent ZoomOut
pipeline time (basis + pairwise fits + Consistent ZoomOut) measured in the same run as the anchor,
their ratio, and the accuracy of both (mean / worst geodesic error over all ordered pairs, flipped
pairs). The issue's recorded anchor for 4 remeshed bodies is ~10 s of compute for pyFM Consistent
ZoomOut (mean 0.021-0.026, worst 0.043). The machine is shared: timings are noisy.

    python experiments/benchmarks/bench_correspondence.py [--data DIR] [--collections bodies] [--repeat 1]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

from correspondence_groupwise import build_collection, evaluate, run_ours, run_pyfm  # noqa: E402

from shellfit.correspondence import GeodesicErrors, MatchConfig  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--collections", default="bodies")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--json", default=str(ROOT / "experiments" / "results" / "correspondence_bench.json"))
    args = ap.parse_args(argv)
    rows = []
    for name in args.collections.split(","):
        tc, sym = build_collection(name, Path(args.data))
        ev = [GeodesicErrors(v, f) for v, f in zip(tc.verts, tc.faces)]
        times, res = [], None
        for _ in range(max(1, args.repeat)):
            p2p, tm, _ = run_ours(tc, MatchConfig())
            times.append(tm["total"])
            res = evaluate(tc, sym, p2p, ev)
        _, czo, tp, _ = run_pyfm(tc)
        rp = evaluate(tc, sym, czo, ev)
        t_py = tp["basis"] + tp["pairwise_fit"] + tp["consistent_zoomout"]
        rows.append({"collection": name, "sizes": [len(v) for v in tc.verts], "ours_s": float(np.median(times)),
                     "pyfm_czo_s": t_py, "ratio": float(np.median(times)) / t_py,
                     "ours": {k: res[k] for k in ("mean", "worst", "flipped")},
                     "pyfm_czo": {k: rp[k] for k in ("mean", "worst", "flipped")}})
    print(f"{'collection':10s} {'vertices':>14s} {'ours (s)':>9s} {'pyFM CZO (s)':>13s} {'ratio':>6s}  "
          f"{'ours mean/worst/flips':>22s}  {'pyFM mean/worst/flips':>22s}")
    for r in rows:
        o, p = r["ours"], r["pyfm_czo"]
        print(f"{r['collection']:10s} {min(r['sizes']):>6d}-{max(r['sizes']):<7d} {r['ours_s']:9.1f} "
              f"{r['pyfm_czo_s']:13.1f} {r['ratio']:6.2f}  {o['mean']:.4f}/{o['worst']:.4f}/{o['flipped']:<3d}      "
              f"{p['mean']:.4f}/{p['worst']:.4f}/{p['flipped']}")
    print("anchor (issue, 4 remeshed bodies): pyFM Consistent ZoomOut ~10 s, mean 0.021-0.026, worst 0.043")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

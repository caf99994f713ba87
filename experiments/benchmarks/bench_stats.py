"""Model-building and projection time of Shell PGA (and the two PCA models) on real data.

Targets from the issue (2 cores): FAUST model (9 shapes, 502 vertices, K = 4, eta = 1e-4) under
30 s, cactus model (10 shapes, 5261 vertices, K = 4, eta = 1e-3) under 5 minutes. The table gives
our median time over ``--repeats`` runs, the target (the anchor figure), and their ratio
(< 1 meets the target). The machine is shared with other jobs: timings are noisy medians.

    python experiments/benchmarks/bench_stats.py [--datasets faust cactus] [--repeats 3] [--json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "experiments"))

TARGETS = {"faust": 30.0, "cactus": 300.0}  # seconds, Shell PGA model building


def _time(fn, repeats: int):
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts, out


def bench(name: str, data: str, repeats: int, steps: int, executor: str, workers):
    from stats_common import load_dataset

    from shellfit.stats import EuclideanPCA, ShellPCA, ShellPGA

    verts, faces, test, eta, _ = load_dataset(data, name)
    rows = []
    med, ts, pga = _time(lambda: ShellPGA(eta=eta, steps=steps, variance=0.99, executor=executor,
                                          max_workers=workers).fit(verts, faces), repeats)
    rows.append({"dataset": name, "task": f"Shell PGA model (K={steps}, {pga.n_modes} modes)",
                 "shapes": int(verts.shape[0]), "vertices": int(verts.shape[1]),
                 "median_s": med, "runs_s": ts, "target_s": TARGETS[name], "ratio": med / TARGETS[name]})
    probe = test if test is not None else verts[-1]
    med, ts, _ = _time(lambda: pga.project(probe), max(1, repeats - 1))
    rows.append({"dataset": name, "task": "Shell PGA projection of one shape", "shapes": 1,
                 "vertices": int(verts.shape[1]), "median_s": med, "runs_s": ts, "target_s": None, "ratio": None})
    med, ts, _ = _time(lambda: ShellPCA(eta=eta).fit(verts, faces), repeats)
    rows.append({"dataset": name, "task": "Shell PCA model", "shapes": int(verts.shape[0]),
                 "vertices": int(verts.shape[1]), "median_s": med, "runs_s": ts, "target_s": None, "ratio": None})
    med, ts, _ = _time(lambda: EuclideanPCA().fit(verts, faces), repeats)
    rows.append({"dataset": name, "task": "Euclidean PCA model", "shapes": int(verts.shape[0]),
                 "vertices": int(verts.shape[1]), "median_s": med, "runs_s": ts, "target_s": None, "ratio": None})
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    p.add_argument("--datasets", nargs="+", default=["faust"], choices=sorted(TARGETS))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--executor", choices=["serial", "process", "ray"], default="serial")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1, see stats_common)")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    import logging

    import torch

    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("shellfit.geodesic.newton").setLevel(logging.ERROR)
    rows = []
    for name in args.datasets:
        rows += bench(name, args.data, args.repeats if name == "faust" else 1, args.steps, args.executor, args.workers)
    print(f"{'dataset':8s} {'task':42s} {'V':>6s} {'median s':>9s} {'target s':>9s} {'ratio':>6s}")
    for r in rows:
        tgt = f"{r['target_s']:.0f}" if r["target_s"] else "-"
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        print(f"{r['dataset']:8s} {r['task']:42s} {r['vertices']:6d} {r['median_s']:9.2f} {tgt:>9s} {ratio:>6s}")
    print(f"(executor={args.executor}; medians of noisy runs on a shared 2-core machine)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        import os

        meta = {"executor": args.executor, "workers": args.workers, "threads": args.threads,
                "load_average_at_end": os.getloadavg(), "note": "shared 2-core machine, other jobs running"}
        Path(args.json).write_text(json.dumps({"rows": rows, "meta": meta}, indent=2))


if __name__ == "__main__":
    main()

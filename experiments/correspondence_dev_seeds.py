"""Development runs of shellfit's groupwise matching on generated families (development seeds only):
per-pair errors, which shape carries them, and how many anchors land on the mirrored side.

Quick protocol (heat geodesics at the 64 anchors of the evaluation protocol), shellfit only (no pyFM),
one thread. Settings are overridden with ``--set name=value`` (MatchConfig fields, Python literals).
Meshes are cached under ``--cache`` (generation is deterministic in the seed).

    PYTHONPATH=. OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python experiments/correspondence_dev_seeds.py --seeds 21,22 \\
        [--n 4] [--set k_final=120] [--json out.json]
"""
from __future__ import annotations

import argparse
import ast
import json
import os
import pickle
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from shellfit.correspondence import CollectionEvaluator, MatchConfig, clear_basis_cache, match_shapes

ROOT = Path(__file__).resolve().parents[1]

N_ANCHORS = 64


def family(n: int, seed: int, cache: Path):
    import data_tools.correspondence_family as cf

    if seed not in cf.DEVELOPMENT_SEEDS:
        raise SystemExit(f"--seeds: {seed} is not a development seed {cf.DEVELOPMENT_SEEDS}")
    path = cache / f"family{n}_seed{seed}_restgt.pkl"  # anchors located in the rest pose
    if path.exists():
        return pickle.loads(path.read_bytes())
    fam = cf.make_family(n, seed, vertex_range=(3000, 10000))
    A, S = cf.anchor_vertices(fam, N_ANCHORS)
    out = {"verts": fam.collection.verts, "faces": fam.collection.faces, "A": A, "S": S,
           "describe": fam.describe()}
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
    return out


def mirrored_fraction(ev: CollectionEvaluator, p2p: dict, thresh: float = 0.08) -> dict:
    """Per ordered pair, the fraction of anchors whose prediction is off by more than ``thresh`` and
    closer (heat geodesics) to the mirrored truth than to the truth."""
    out = {}
    for (i, j), p in p2p.items():
        pred = np.asarray(p)[ev.anchors[i]]
        e_t = ev.ev_flip[j](pred, ev.anchors[j])
        e_s = ev.ev_flip[j](pred, ev.anchors_sym[j])
        out[f"{i}->{j}"] = float(((e_t > thresh) & (e_s < e_t)).mean())
    return out


def run(seed: int, n: int, cfg: MatchConfig, cache: Path) -> dict:
    fam = family(n, seed, cache)
    clear_basis_cache()
    t0, c0 = time.perf_counter(), time.process_time()
    res = match_shapes(fam["verts"], fam["faces"], cfg)
    p2p = res.all_p2p()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ev = CollectionEvaluator(fam["verts"], fam["faces"], fam["A"], fam["S"], method="heat")
    r = ev(p2p)
    mir = mirrored_fraction(ev, p2p)
    per_shape = [float(np.mean([v for k, v in r["pairs"].items() if str(i) in k.split("->")])) for i in range(n)]
    return {"seed": seed, "mean": r["mean"], "worst": r["worst"], "flipped": r["flipped"], "pairs": r["pairs"],
            "mirrored": mir, "per_shape": per_shape, "choice": list(res.choice), "cpu": cpu, "wall": wall,
            "timings": {k: v for k, v in res.timings.items()}, "diagnostics": res.diagnostics,
            "shapes": fam["describe"], "reference": res.network.reference}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="21,22,23,24,25,26,27,28,29,30")
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--set", action="append", default=[], help="MatchConfig override name=value")
    ap.add_argument("--cache", default="/tmp/shellfit_corr_dev")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    over = {}
    for s in args.set:
        k, v = s.split("=", 1)
        over[k] = ast.literal_eval(v)
    cfg = replace(MatchConfig(), **over)
    import subprocess

    # the commit when the run starts (a commit made while it runs is not its code)
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                            check=False).stdout.strip()
    load_start = list(os.getloadavg())
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        r = run(seed, args.n, cfg, Path(args.cache))
        rows.append(r)
        bad = {k: round(v, 3) for k, v in r["pairs"].items() if v > 0.03}
        mir = {k: round(v, 2) for k, v in r["mirrored"].items() if v > 0.02}
        print(f"seed {seed}: mean {r['mean']:.4f} worst {r['worst']:.4f} flip {r['flipped']} per-shape "
              f"{np.round(r['per_shape'], 4).tolist()} choice {r['choice']} ref {r['reference']} cpu {r['cpu']:.1f} "
              f"wall {r['wall']:.1f} | >0.03 {bad} | mirrored {mir}", flush=True)
    means = [r["mean"] for r in rows]
    worsts = [r["worst"] for r in rows]
    print(f"ALL: mean of means {np.mean(means):.4f}, max mean {np.max(means):.4f}, max worst {np.max(worsts):.4f}, "
          f"seeds with mean > 0.015: {sum(m > 0.015 for m in means)}, worst > 0.030: {sum(w > 0.03 for w in worsts)}, "
          f"cpu {sum(r['cpu'] for r in rows):.1f}; overrides {over}; load {os.getloadavg()[0]:.1f}", flush=True)
    if args.json:
        prov = {"command": " ".join(["python", "experiments/correspondence_dev_seeds.py", *(argv or sys.argv[1:])]),
                "commit": commit, "seed_role": "development", "geodesics": "heat (quick protocol), 64 anchors",
                "load_average_start": load_start, "load_average_end": list(os.getloadavg()), "settings": repr(cfg)}
        Path(args.json).write_text(json.dumps({"provenance": prov, "overrides": {k: repr(v) for k, v in over.items()},
                                               "runs": rows}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark: the shape-space applications (editing, Shell PGA mocap) on the fitting engine against
the previous hand-written solvers, old and new in one run, CPU, FAUST 502-vertex Shell PGA model.

Each implementation runs in its own subprocess (``--old-root``: a checkout of the previous code,
e.g. ``../main``; new: this checkout) with ``--threads`` threads, old and new alternating per repeat:

* **editing**: the 8 cold edits of ``experiments/edit_pga.py`` (4 handle sets x hard/soft, a fresh
  :class:`ModelEditor` each, set-up apart): median CPU s (``time.process_time``) and wall s per
  edit, median over repeats; the model-space residual and ``W[model, edit]`` of every edit.
  Anchor: the issue's target, 0.2 s per edit.
* **Shell PGA mocap**: ``mocap/05_03.c3d`` frames ``0:84:4`` (21 frames), markers ``spread=0.5``;
  CPU s per frame after the first = (fit of 21 frames - fit of the first frame) / 20, median over
  repeats; marker fit residual RMS (mm). Anchor: 5x the old per-frame time.

Residuals are fit residuals (all markers fitted), not accuracies.

Usage::

    python experiments/benchmarks/bench_shape_space.py --old-root ../main --threads 1 \\
        --out experiments/results/bench_shape_space.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "experiments" / "results" / "stats_faust" / "model_pga.npz"


def _edit_case(data: Path) -> dict:
    import numpy as np
    import torch

    from experiments.edit_pga import _edits
    from shellfit.fitting.edit import ModelEditor
    from shellfit.stats import load_model

    model = load_model(MODEL)
    edits, _, _ = _edits(model.mean, data)
    cpu, wall, rows = [], [], {}
    for name, spec in edits.items():
        for mode in ("hard", "soft"):
            ed = ModelEditor(model, warm_start=False)
            c0, w0 = time.process_time(), time.perf_counter()
            r = ed.edit(spec[0], spec[1], mode=mode)
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
            s = r.model_verts[torch.as_tensor(spec[0])] - torch.as_tensor(spec[1])
            rows[f"{name}/{mode}"] = {"cpu_s": cpu[-1], "energy": r.energy, "handle_error": r.handle_error,
                                      "model_rss": float((s ** 2).sum()),
                                      "stages": [list(x) for x in getattr(r, "stages", [])]}
    return {"cpu_s": float(np.median(cpu)), "wall_s": float(np.median(wall)), "edits": rows}


def _mocap_case(data: Path) -> dict:
    from experiments.fit_mocap_pga import _carry
    from shellfit.body.markers import load_marker_layout
    from shellfit.fitting.pga_mocap import PGAMocapConfig, PGAMocapFitter
    from shellfit.io.c3d import read_c3d
    from shellfit.mesh import load_mesh
    from shellfit.stats import load_model

    model = load_model(MODEL)
    src, _ = load_mesh(data / "faust" / "tr_reg_000.ply")
    dst, faces = load_mesh(data / "faust" / "low_reg_000.ply")
    lay = load_marker_layout(data / "mocap" / "markers_smpl_topology.json", "CMU")
    names, verts, wts, _ = _carry(lay, src, dst, faces, "spread=0.5")
    seq = read_c3d(data / "mocap" / "05_03.c3d")
    fitter = PGAMocapFitter(model, names, verts, PGAMocapConfig(), wts)
    c0, w0 = time.process_time(), time.perf_counter()
    fitter.fit(seq.points, seq.labels, frames=slice(0, 1))
    c1, w1 = time.process_time(), time.perf_counter()
    fit = fitter.fit(seq.points, seq.labels, frames=slice(0, 84, 4))
    c2, w2 = time.process_time(), time.perf_counter()
    n = len(fit.frames) - 1
    s = fit.summary()
    return {"frames": len(fit.frames), "markers": s["markers"], "cpu_s_per_frame": ((c2 - c1) - (c1 - c0)) / n,
            "wall_s_per_frame": ((w2 - w1) - (w1 - w0)) / n, "rms_mm": s["rms_mm"],
            "max_edge_stretch": s["max_edge_stretch"], "stages": s.get("stages")}


def worker(args) -> dict:
    import torch
    torch.set_num_threads(args.threads)
    out = {}
    if "edit" in args.cases:
        out["edit"] = _edit_case(Path(args.data))
    if "mocap" in args.cases:
        out["mocap"] = _mocap_case(Path(args.data))
    return out


def _run(root: Path, args, cases) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--old-root", args.old_root, "--threads",
           str(args.threads), "--data",
           args.data, "--cases", *cases]
    p = subprocess.run(cmd, env=env, cwd=str(root), capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"worker at {root} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _rows(res) -> list:
    rows = []
    if res["old"].get("edit"):
        o = statistics.median(r["cpu_s"] for r in res["old"]["edit"])
        n = statistics.median(r["cpu_s"] for r in res["new"]["edit"])
        rows.append({"case": "editing, median per edit", "size": "8 cold edits, 502 vertices", "unit": "CPU s",
                     "old": o, "new": n, "speedup": o / n, "anchor": 0.2,
                     "old_wall_s": statistics.median(r["wall_s"] for r in res["old"]["edit"]),
                     "new_wall_s": statistics.median(r["wall_s"] for r in res["new"]["edit"])})
    if res["old"].get("mocap"):
        o = statistics.median(r["cpu_s_per_frame"] for r in res["old"]["mocap"])
        n = statistics.median(r["cpu_s_per_frame"] for r in res["new"]["mocap"])
        rows.append({"case": "Shell PGA mocap, per frame", "size": "05_03 0:84:4, 41 markers", "unit": "CPU s",
                     "old": o, "new": n, "speedup": o / n, "anchor": 5.0,
                     "old_wall_s": statistics.median(r["wall_s_per_frame"] for r in res["old"]["mocap"]),
                     "new_wall_s": statistics.median(r["wall_s_per_frame"] for r in res["new"]["mocap"]),
                     "old_rms_mm": res["old"]["mocap"][0]["rms_mm"], "new_rms_mm": res["new"]["mocap"][0]["rms_mm"]})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    p.add_argument("--old-root", required=True, help="a checkout of the previous code")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cases", nargs="+", default=["edit", "mocap"])
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    load0 = os.getloadavg()
    res = {"old": {c: [] for c in args.cases}, "new": {c: [] for c in args.cases}}
    for _ in range(args.repeats):                               # alternate old / new per repeat and case
        for case in args.cases:
            for impl, root in (("old", Path(args.old_root).resolve()), ("new", ROOT)):
                res[impl][case].append(_run(root, args, [case])[case])
    load1 = os.getloadavg()
    rows = _rows(res)
    print(f"threads {args.threads}, load average {load0[0]:.2f} (start) {load1[0]:.2f} (end) on {os.cpu_count()} "
          f"cores; old = {args.old_root}, new = {ROOT}; medians of {args.repeats} repeats")
    print(f"{'case':28s} {'size':28s} {'unit':7s} {'old':>8s} {'new':>8s} {'x':>6s} {'anchor':>7s}")
    for r in rows:
        print(f"{r['case']:28s} {r['size']:28s} {r['unit']:7s} {r['old']:8.3f} {r['new']:8.3f} {r['speedup']:6.2f} "
              f"{r['anchor']:7.2f}  (wall {r['old_wall_s']:.3f} / {r['new_wall_s']:.3f} s)")
    if args.out:
        from shellfit.io.files import atomic_path
        with atomic_path(Path(args.out)) as tmp:
            Path(tmp).write_text(json.dumps({"threads": args.threads, "load_average": [load0, load1], "rows": rows,
                                             "raw": res, "command": sys.argv}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark: the fitting engine against the previous hand-written solvers, old and new in one run, CPU.

Each implementation runs in its own subprocess (``--old-root``: a checkout of the previous code,
default ``../main``; new: this checkout) with ``--threads`` threads, alternating old/new:

* **mocap stage II** (per-frame pose + translation, shape and markers fixed) on the first
  ``--frames`` frames of ``mocap/05_03.c3d`` with the bundled low-resolution body, after one
  stage I: frames per CPU second (``time.process_time``) and per wall second, median of
  ``--repeats`` runs; marker fit residual RMS (mm). Anchor: the issue's target, 200 frames per CPU s.
* **mocap end to end** (stage I + II) on frames ``0:600`` of ``mocap/55_01.c3d`` (CMU, 43 markers):
  CPU s and wall s of one fit, residual RMS. Anchor: <= 60 CPU s.

* **editing** (``--cases edit``): the 8 cold edits of ``experiments/edit_pga.py`` with the FAUST
  502-vertex Shell PGA model (4 handle sets x hard/soft, a fresh ``ModelEditor`` each, set-up
  apart): median CPU s and wall s per edit over the edits and ``--repeats`` runs; model-space
  residual and ``W[model, edit]`` of every edit. Anchor: 0.2 s per edit.
* **Shell PGA mocap** (``--cases pga``): ``mocap/05_03.c3d`` frames ``0:84:4``, markers
  ``spread=0.5``; CPU s per frame after the first = (fit of 21 frames - fit of the first) / 20,
  median of ``--repeats`` runs; marker fit residual RMS; the largest vertex distance between the
  old and new fitted meshes (mm, all 21 frames: the same fit?). Anchor: 5x the old per-frame time.

Residual RMS is a fit residual over every visible marker (all of them fitted), not an accuracy.

Usage::

    python experiments/benchmarks/bench_fitting.py --threads 1 --out experiments/results/bench_fitting.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _cpu_wall():
    return time.process_time(), time.perf_counter()


MODEL = ROOT / "experiments" / "results" / "stats_faust" / "model_pga.npz"


def _edit_case(data: Path) -> dict:
    """The 8 cold edits of experiments/edit_pga.py: median CPU / wall s per edit and per-edit results."""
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


def _mocap_case(data: Path, save_verts: str | None = None) -> dict:
    """Shell PGA mocap on 05_03 frames 0:84:4: CPU / wall s per frame after the first, residual RMS
    (the fitted meshes saved to ``save_verts``, a .npy path, when given)."""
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
    if save_verts:
        import numpy as np
        np.save(save_verts, fit.verts.numpy())
    return {"frames": len(fit.frames), "markers": s["markers"], "cpu_s_per_frame": ((c2 - c1) - (c1 - c0)) / n,
            "wall_s_per_frame": ((w2 - w1) - (w1 - w0)) / n, "rms_mm": s["rms_mm"],
            "max_edge_stretch": s["max_edge_stretch"], "stages": s.get("stages")}


def shape_space_worker(args, out: dict) -> None:
    """The editing and Shell PGA mocap cases (``--cases edit pga``), ``--repeats`` runs each."""
    if "edit" in args.cases:
        out["edit"] = [_edit_case(Path(args.data)) for _ in range(args.repeats)]
    if "pga" in args.cases:
        out["pga"] = [_mocap_case(Path(args.data), args.save_verts if r == 0 else None) for r in range(args.repeats)]


def shape_space_rows(res) -> list:
    """Table rows of the editing and Shell PGA mocap cases (medians over the repeats)."""
    rows = []
    for case, key, wall, extra in (
            ("edit", "cpu_s", "wall_s", {"case": "editing, median per edit", "size": "8 cold edits, 502 verts",
                                         "anchor": 0.2}),
            ("pga", "cpu_s_per_frame", "wall_s_per_frame", {"case": "Shell PGA mocap, per frame",
                                                            "size": "05_03 0:84:4, 41 markers", "anchor": 5.0})):
        if case not in res["old"]:
            continue
        med = {i: statistics.median(r[key] for r in res[i][case]) for i in ("old", "new")}
        rows.append({**extra, "unit": "CPU s", "old": med["old"], "new": med["new"], "speedup": med["old"] / med["new"],
                     "old_wall_s": statistics.median(r[wall] for r in res["old"][case]),
                     "new_wall_s": statistics.median(r[wall] for r in res["new"][case]),
                     "old_rms_mm": res["old"][case][0].get("rms_mm", float("nan")),
                     "new_rms_mm": res["new"][case][0].get("rms_mm", float("nan")),
                     **({"max_vertex_diff_mm": res["pga_max_vertex_diff_mm"]}
                        if case == "pga" and "pga_max_vertex_diff_mm" in res else {})})
    return rows


def worker(args) -> dict:
    import numpy as np
    import torch
    torch.set_num_threads(args.threads)
    from shellfit.io.c3d import read_c3d
    from shellfit.body import BodyModel
    from shellfit.body.markers import MarkerSet, match_labels
    from shellfit.fitting.mocap import MocapConfig, MocapFitter
    out = {}
    shape_space_worker(args, out)
    if not {"stage2", "e2e"} & set(args.cases):
        return out
    model = BodyModel.default(dtype=torch.float64)
    ms = MarkerSet.default_cmu()
    if "stage2" in args.cases:
        seq = read_c3d(Path(args.data) / "mocap" / "05_03.c3d")
        match = match_labels(seq.labels, ms.names)
        names = [ms.names[i] for i in match.marker_index.tolist()]
        obs = torch.as_tensor(seq.points[:args.frames][:, match.label_index.numpy()], dtype=torch.float64)
        f = MocapFitter(model, ms, MocapConfig())
        body = f._body(names)
        shape, dbeta, normal, slide, first = f._stage1(body, obs, names)
        with torch.no_grad():
            rv, rj = body.rest(body.betas(shape[None]))
        cpu, wall = [], []
        for r in range(args.repeats + 1):
            c0, w0 = _cpu_wall()
            o, ps, tr = f._stage2(body, obs, rv, rj, normal, slide, first, None)
            c1, w1 = _cpu_wall()
            if r:
                cpu.append(c1 - c0)
                wall.append(w1 - w0)
        with torch.no_grad():
            pred = body.markers_at(rv, rj, o, ps, tr, normal, slide)
            d2 = ((pred - obs) ** 2).sum(-1)
        out["stage2"] = {"frames": args.frames, "markers": len(names), "cpu_s": statistics.median(cpu),
                         "wall_s": statistics.median(wall), "rms_mm": float(torch.sqrt(torch.nanmean(d2)) * 1000),
                         "stages": sorted(map(list, getattr(f, "last_stages", [])))}
    if "e2e" in args.cases:
        seq = read_c3d(Path(args.data) / "mocap" / "55_01.c3d")
        c0, w0 = _cpu_wall()
        fit = MocapFitter(model, ms, MocapConfig()).fit(seq.points, seq.labels, frames=slice(0, 600))
        c1, w1 = _cpu_wall()
        s = fit.summary()
        out["e2e"] = {"frames": 600, "cpu_s": c1 - c0, "wall_s": w1 - w0, "rms_mm": s["rms_mm"],
                      "stage1_s": s.get("stage1_s"), "stage2_s": s.get("stage2_s"),
                      "solver": s.get("solver"), "stages": s.get("stages")}
    return out


def _commit(root: Path) -> dict:
    """``{"sha": HEAD, "dirty": uncommitted changes to tracked files?}`` of the checkout at ``root``."""
    def git(*a):
        return subprocess.run(["git", "-C", str(root), *a], capture_output=True, text=True).stdout.strip()
    return {"sha": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}


def _run(root: Path, args, cases, save_verts: str | None = None) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--threads", str(args.threads), "--data", args.data,
           "--frames", str(args.frames), "--repeats", str(args.repeats), "--cases", *cases]
    if save_verts:
        cmd += ["--save-verts", save_verts]
    p = subprocess.run(cmd, env=env, cwd=str(root), capture_output=True, text=True)
    if p.returncode:
        raise RuntimeError(f"worker at {root} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    p.add_argument("--old-root", help="a checkout of the previous code (e.g. git worktree add OLD 684a557); required")
    p.add_argument("--frames", type=int, default=240)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--cases", nargs="+", default=["stage2", "e2e"])
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--save-verts", default=None, help=argparse.SUPPRESS)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args)))
        return 0
    if not args.old_root:
        p.error("--old-root is required")
    load0 = os.getloadavg()
    res = {"old": {}, "new": {}}
    tmp = tempfile.mkdtemp(prefix="bench_fitting_")
    for case in args.cases:                                   # alternate old / new per case
        for impl, root in (("old", Path(args.old_root)), ("new", ROOT)):
            res[impl].update(_run(root, args, [case], os.path.join(tmp, f"{impl}.npy") if case == "pga" else None))
    load1 = os.getloadavg()
    if "pga" in args.cases:  # the same fit? largest vertex distance between old and new meshes (capture units: m)
        import numpy as np
        vo, vn = (np.load(os.path.join(tmp, f"{i}.npy")) for i in ("old", "new"))
        res["pga_max_vertex_diff_mm"] = float(np.linalg.norm(vo - vn, axis=-1).max() * 1000.0)
    rows = []
    if "stage2" in args.cases:
        o, n = res["old"]["stage2"], res["new"]["stage2"]
        fo, fn = o["frames"] / o["cpu_s"], n["frames"] / n["cpu_s"]
        rows.append({"case": "mocap stage II", "size": f"{n['frames']} frames x {n['markers']} markers",
                     "unit": "frames per CPU s", "old": fo, "new": fn, "speedup": fn / fo, "anchor": 200.0,
                     "old_wall_fps": o["frames"] / o["wall_s"], "new_wall_fps": n["frames"] / n["wall_s"],
                     "old_rms_mm": o["rms_mm"], "new_rms_mm": n["rms_mm"], "new_stages": n["stages"]})
    if "e2e" in args.cases:
        o, n = res["old"]["e2e"], res["new"]["e2e"]
        rows.append({"case": "mocap end to end", "size": "55_01, 600 frames", "unit": "CPU s", "old": o["cpu_s"],
                     "new": n["cpu_s"], "speedup": o["cpu_s"] / n["cpu_s"], "anchor": 60.0, "old_wall_s": o["wall_s"],
                     "new_wall_s": n["wall_s"], "old_rms_mm": o["rms_mm"], "new_rms_mm": n["rms_mm"],
                     "new_stages": n.get("stages")})
    rows += shape_space_rows(res)
    print(f"threads {args.threads}, load average {load0[0]:.2f} (start) {load1[0]:.2f} (end) on "
          f"{os.cpu_count()} cores; old = {args.old_root}, new = {ROOT}")
    print(f"{'case':18s} {'size':30s} {'unit':17s} {'old':>9s} {'new':>9s} {'x':>6s} {'anchor':>7s}  RMS old/new mm")
    for r in rows:
        print(f"{r['case']:18s} {r['size']:30s} {r['unit']:17s} {r['old']:9.2f} {r['new']:9.2f} {r['speedup']:6.2f} "
              f"{r['anchor']:7.0f}  {r['old_rms_mm']:.2f} / {r['new_rms_mm']:.2f}")
    if args.out:
        from shellfit.io.files import atomic_path
        with atomic_path(Path(args.out)) as tmp:
            Path(tmp).write_text(json.dumps({"threads": args.threads, "load_average": [load0, load1], "rows": rows,
                                             "raw": res, "command": sys.argv,
                                             "commits": {"old": _commit(Path(args.old_root)), "new": _commit(ROOT)},
                                             "cpu_count": os.cpu_count()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

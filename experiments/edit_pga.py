"""Model-constrained mesh editing with the FAUST 502-vertex Shell PGA model.

Edits (handles on the model mean, metres): raise the right hand, spread the feet, lean the head
forward, and a sparse-handle reconstruction of a FAUST pose (20 handles taken from
``low_reg_009``). Each edit in hard mode (handles met exactly) and soft mode (weight 1e3), timed
cold (a fresh :class:`~shellfit.fitting.shape_space.edit.ModelEditor`, model-space fit from the mean; the
editor's one-off set-up, the weight Jacobian at the mean, timed apart) and, for
an interactive drag of the hand in 5 steps, warm (each edit starts from the previous weights).
Writes ``fitting_edit.json`` and before/after renders with handles.

    python -m experiments.edit_pga [--data ../shared/data] [--out experiments/results]
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from experiments._record import Run

ROOT = Path(__file__).resolve().parents[1]


def _edits(mean, data):
    from shellfit.mesh import load_mesh, procrustes, apply_rigid

    x, y = mean[:, 0], mean[:, 1]
    hand_r, hand_l = int(x.argmin()), int(x.argmax())
    feet = mean[:, 1] < float(y.min()) + 0.06
    foot_l = int(torch.where(feet, x, torch.full_like(x, -1e9)).argmax())
    foot_r = int(torch.where(feet, x, torch.full_like(x, 1e9)).argmin())
    head = int(y.argmax())
    base = [foot_l, foot_r, head]
    out = {}
    t = mean[[hand_r] + base].clone()
    t[0, 1] += 0.25
    t[0, 0] -= 0.05
    out["raise_right_hand"] = ([hand_r] + base, t)
    t = mean[[foot_l, foot_r, head, hand_l, hand_r]].clone()
    t[0, 0] += 0.12
    t[1, 0] -= 0.12
    out["spread_feet"] = ([foot_l, foot_r, head, hand_l, hand_r], t)
    t = mean[base].clone()
    t[2, 2] += 0.2
    t[2, 1] -= 0.05
    out["lean_head_forward"] = (base, t)
    v9, _ = load_mesh(data / "faust" / "low_reg_009.ply")
    R, tr, _ = procrustes(v9, mean)
    v9 = apply_rigid(v9, R, tr)
    idx = list(range(0, mean.shape[0], mean.shape[0] // 20))[:20]
    out["faust_009_from_20_handles"] = (idx, v9[idx].clone(), v9)
    return out, hand_r, base


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--model", default=str(ROOT / "experiments" / "results" / "stats_faust" / "model_pga.npz"))
    ap.add_argument("--soft", type=float, default=1e3)
    args = ap.parse_args(argv)
    run = Run(argv)
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.ERROR)
    import viewer
    from shellfit.fitting.shape_space import ModelEditor
    from shellfit.stats import load_model

    data, out = Path(args.data), Path(args.out)
    figdir = out / "fitting_pga"
    figdir.mkdir(parents=True, exist_ok=True)
    model = load_model(args.model)
    faces = model.faces.numpy()
    edits, hand, base = _edits(model.mean, data)
    res = {"model": "experiments/results/stats_faust/model_pga.npz", "num_verts": int(model.mean.shape[0]),
           "load_average_start": os.getloadavg()[0], "threads": 1, "soft_weight": args.soft,
           "model_space": "Shell PGA submanifold weights (2J+1 = %d) + rigid motion" % (2 * model.n_modes + 1),
           "edits": {}}
    times, cpu, setup = [], [], []
    for name, spec in edits.items():
        idx, tgt = spec[0], spec[1]
        entry = {"handles": len(idx)}
        shapes = {}
        for mode in ("hard", "soft"):
            ed = ModelEditor(model, warm_start=False)  # set-up (Jacobian at the mean) timed apart
            setup.append(ed.setup_seconds)
            t0, c0 = time.perf_counter(), time.process_time()
            r = ed.edit(idx, tgt, mode=mode, weight=args.soft)
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            times.append(dt)
            cpu.append(dc)
            entry[mode] = {"seconds": dt, "cpu_seconds": dc, "model_fit_seconds": r.timings["model_fit"],
                           "correction_seconds": r.timings["correction"], "handle_error_max": r.handle_error,
                           "model_handle_error_max": r.model_handle_error, "energy": r.energy,
                           "model_rss": float(((r.model_verts[idx] - tgt) ** 2).sum()),
                           "stages": [list(x) for x in r.stages]}
            shapes[mode] = r
        if len(spec) > 2:  # a real shape behind the handles: full-shape error of the edit
            truth = spec[2]
            for mode in ("hard", "soft"):
                entry[mode]["vertex_error_mean_mm"] = float((shapes[mode].verts - truth).norm(dim=-1).mean() * 1e3)
            entry["model_vertex_error_mean_mm"] = float((shapes["hard"].model_verts - truth).norm(dim=-1).mean() * 1e3)
        res["edits"][name] = entry
        h = shapes["hard"]
        tg = tgt.numpy()
        imgs = [viewer.render_mesh(model.mean.numpy(), faces, size=(260, 340), points=tg,
                                   observed=model.mean[idx].numpy()),
                viewer.render_mesh(h.model_verts.numpy(), faces, size=(260, 340), points=tg),
                viewer.render_mesh(h.verts.numpy(), faces, size=(260, 340), points=tg),
                viewer.render_mesh(shapes["soft"].verts.numpy(), faces, size=(260, 340), points=tg)]
        viewer.save_image(figdir / f"edit_{name}.png", viewer.tile_images(
            imgs, 4, labels=["before (mean), handles", "model space", "hard edit", f"soft edit (w={args.soft:g})"]))
        print(f"{name}: hard {entry['hard']['seconds']:.2f} s, handle error {entry['hard']['handle_error_max']:.2e}; "
              f"soft {entry['soft']['seconds']:.2f} s, handle error {entry['soft']['handle_error_max']:.2e}", flush=True)
    # interactive drag: warm-started edits
    ed = ModelEditor(model, warm_start=True)
    idx = [hand] + base
    drag = []
    for k in range(1, 6):
        tg = model.mean[idx].clone()
        tg[0, 1] += 0.05 * k
        t0, c0 = time.perf_counter(), time.process_time()
        r = ed.edit(idx, tg)
        drag.append({"step": k, "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
                     "handle_error_max": r.handle_error})
    res["interactive_drag_warm"] = drag
    res["seconds_per_edit_cold_median"] = float(np.median(times))
    res["seconds_per_edit_warm_median"] = float(np.median([d["seconds"] for d in drag[1:]]))
    res["cpu_seconds_per_edit_cold_median"] = float(np.median(cpu))
    res["cpu_seconds_per_edit_warm_median"] = float(np.median([d["cpu_seconds"] for d in drag[1:]]))
    res["setup_seconds_median"] = float(np.median(setup))
    res["seconds_per_edit_cold_max"] = float(np.max(times))
    res["timing_note"] = ("cold: a fresh ModelEditor per edit, fit started at the mean; its one-off set-up (the "
                          "weight Jacobian at the mean, setup_seconds) is not part of the edit time. ""seconds: wall clock on a 2-core machine shared with other jobs (see load averages); "
                          "cpu_seconds: this process's CPU time (1 thread), closer to an unloaded core")
    res["target_seconds"] = 0.2  # issue 15: median per edit
    res["load_average_end"] = os.getloadavg()[0]
    from viewer.report import Report
    rep = Report("Model-constrained editing with the FAUST Shell PGA model")
    rep.add_table([{"edit": k, "handles": v["handles"], "hard s": v["hard"]["seconds"],
                    "hard handle error": v["hard"]["handle_error_max"], "soft s": v["soft"]["seconds"],
                    "soft handle error": v["soft"]["handle_error_max"]} for k, v in res["edits"].items()], "edits")
    for k in res["edits"]:
        rep.add_image(figdir / f"edit_{k}.png", f"{k}: before (handles red, start blue), model space, hard, soft")
    rep.write(figdir, "report_edit.html")
    path = out / "fitting_edit.json"
    run.write_json(path, res)
    print(f"median cold edit {res['seconds_per_edit_cold_median']:.2f} s (CPU {res['cpu_seconds_per_edit_cold_median']:.2f} s), "
          f"warm {res['seconds_per_edit_warm_median']:.2f} s (CPU {res['cpu_seconds_per_edit_warm_median']:.2f} s);"
          f" wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Shell PGA motion-capture fitting on the real C3D files (thesis chapter 6).

The FAUST 502-vertex Shell PGA model (``experiments/results/stats_faust/model_pga.npz``) is fitted
to CMU (05_03, 55_01) and MPI (50002_hips) marker sequences; markers are carried from the
6890-vertex SMPL/FAUST topology to the 502-vertex one by nearest vertex on pose 0. Reports per
file: marker RMS/mean/max (mm, all visible markers of all fitted frames), the first frame's RMS,
frames per second, and -- because the per-frame shape is free, so fitted markers say little about
the shape -- a held-out check: every 5th marker is left out of the fit and its distance to its
vertex on the fitted mesh is reported, with the max/mean edge stretch; and renders.

``--attach`` places each marker on the 502-vertex mesh: ``surface`` (closest point, a triangle and
barycentric weights, carry error 3.7 mm on FAUST), ``vertex`` (nearest vertex, 22 mm) or
``spread=S`` (Gaussian weights over the closest triangle's 1-rings); the default (``spread=0.5``) is the
held-out choice recorded in ``fitting_pga/attach_validation*.json`` (``--validate --val-attach
vertex,surface,spread=0.5 --val-out ...``).

``--validate`` chooses ``gamma`` and the bending factor by 5-fold held-out marker validation on a
few frames per file (each fitted as a first frame) and estimates the floor of the held-out error:
markers synthesised on the 6890-vertex FAUST mesh (9.5 mm skin offset) against the true
502-vertex shape (carry error + offset), with the fit's held-out error on them. The main run
takes the chosen setting from ``fitting_pga/gamma_validation.json`` unless ``--gamma``/``--bending``.

    python -m experiments.fit_mocap_pga --validate   # -> fitting_pga/gamma_validation.json
    python -m experiments.fit_mocap_pga [--data ../shared/data] [--out experiments/results]
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from experiments._record import Run

ROOT = Path(__file__).resolve().parents[1]
RUN = None  # the Run of this process (set in main)

FILES = (("05_03", "CMU"), ("55_01", "CMU"), ("50002_hips", "MPI"))
# marker attachment (fitting_pga/attach_validation*.json, frames 0 and 200 of 05_03 and 50002_hips, 5 folds,
# gamma 10, bending x10): mean held-out RMS vertex 84.0, surface 79.7, spread=0.5 77.5, spread=1 77.1 mm
DEFAULT_ATTACH = "spread=0.5"
ATTACH_RULE = ("least mean held-out RMS with fitted RMS <= 25 mm; among candidates within 1 mm of it "
               "(spread=0.5: 77.5 mm, spread=1: 77.1 mm) the one with the smaller fitted RMS "
               "(16.9/18.0 vs 20.5/21.0 mm) and max edge stretch (3.38 vs 3.94)")


def _render(fit, seq, label_index, frames_to_show, path):
    import viewer

    imgs = []
    for i in frames_to_show:
        v = fit.verts[i].numpy()
        pred = fit.marker_points(i)
        obs = seq.points[fit.frames[i]][label_index]
        vis = np.isfinite(obs).all(-1)
        imgs.append(viewer.render_mesh(v, fit.faces.numpy(), up="z", size=(260, 320), points=pred[vis],
                                       observed=obs[vis]))
    img = viewer.tile_images(imgs, len(imgs), labels=[f"frame {int(fit.frames[i])}" for i in frames_to_show])
    viewer.save_image(path, img)


def _carry(lay, src, dst, faces, attach):
    """Markers on the 502-vertex mesh: ``attach`` 'vertex' (nearest vertex), 'surface' (closest
    point: triangle + barycentric weights) or 'spread=S' (Gaussian over the closest triangle's
    1-rings, sigma = S mean edge lengths). Returns names, vertices (M, K), weights (M, K), distance."""
    from shellfit.fitting.shape_space import carry_marker_points, carry_marker_vertices

    if attach == "vertex":
        names, verts, dist = carry_marker_vertices(lay, src, dst)
        return names, verts[:, None], np.ones((len(names), 1)), dist
    if attach == "surface":
        return carry_marker_points(lay, src, dst, faces)
    if attach.startswith("spread="):
        return carry_marker_points(lay, src, dst, faces, spread=float(attach.split("=", 1)[1]))
    raise ValueError(f"--attach: expected vertex, surface or spread=S, got {attach!r}")


def _timing(model, src, dst, faces, layout_file, cfg, figdir, attach) -> int:
    """Wall-clock and CPU time per frame (after the first) on 20 frames of each file."""
    from shellfit.io.c3d import read_c3d
    from shellfit.body.markers import load_marker_layout
    from shellfit.fitting.shape_space import PGAMocapFitter

    data = Path(layout_file).parents[1]
    res = {"load_average_start": os.getloadavg()[0], "threads": 1, "frames": "0:80:4", "attach": attach,
           "files": {}}
    for name, layout in FILES:
        seq = read_c3d(data / "mocap" / f"{name}.c3d")
        names, verts, wts, _ = _carry(load_marker_layout(layout_file, layout), src, dst, faces, attach)
        fitter = PGAMocapFitter(model, names, verts, cfg, wts)
        fitter.fit(seq.points, seq.labels, frames=slice(0, 1))  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fitter.fit(seq.points, seq.labels, frames=slice(0, 80, 4))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = len(fit.frames) - 1
        res["files"][name] = {"fps_wall": n / (wall - fit.first_seconds),
                              "fps_cpu": n / max(cpu - fit.first_seconds * cpu / wall, 1e-9),
                              "wall_seconds": wall, "cpu_seconds": cpu, "rms_mm": fit.summary()["rms_mm"]}
        print(name, {k: round(v, 3) for k, v in res["files"][name].items()}, flush=True)
    res["load_average_end"] = os.getloadavg()[0]
    res["note"] = ("fps_cpu scales the first frame's wall time by the run's CPU/wall ratio; CPU time is this "
                   "process's (1 thread), closer to an unloaded core than the wall clock on the shared machine")
    RUN.write_json(figdir / "mocap_timing.json", res)
    return 0


def _synthetic_faust_markers(data, layout_file, layout, offset):
    """Markers synthesised on the 6890-vertex FAUST mesh ``tr_reg_000`` (layout vertices moved
    ``offset`` metres along the vertex normal, like markers on the skin) and the true 502-vertex
    shape ``low_reg_000`` of the same body and pose."""
    import trimesh
    from shellfit.body.markers import load_marker_layout
    from shellfit.mesh import load_mesh

    src, f = load_mesh(data / "faust" / "tr_reg_000.ply")
    dst, _ = load_mesh(data / "faust" / "low_reg_000.ply")
    lay = load_marker_layout(layout_file, layout)
    names = tuple(lay)
    n = trimesh.Trimesh(src.numpy(), f.numpy(), process=False).vertex_normals
    ids = np.asarray([lay[k] for k in names])
    pts = src.numpy()[ids] + offset * n[ids]
    return names, pts[None], dst


def _validate(args, model, src, dst, faces, layout_file, figdir) -> int:
    """k-fold held-out marker validation of gamma (and the bending weight) on a few frames per
    file, plus the floor: the held-out error of the true FAUST shape on markers synthesised from
    the FAUST mesh itself (carry error + skin offset) and the fit's held-out error on them."""
    from shellfit.io.c3d import read_c3d
    from shellfit.body.markers import load_marker_layout
    from shellfit.fitting.shape_space import PGAMocapConfig, holdout_validation, marker_positions

    data = Path(args.data)
    gammas = [float(x) for x in args.val_gammas.split(",")]
    bends = [float(x) for x in args.val_bending.split(",")]
    configs = {}
    for b in bends:
        for g in (gammas if b == bends[0] else [float(x) for x in args.val_gammas_bent.split(",")]):
            configs[f"gamma={g:g},bending={b:g}"] = PGAMocapConfig(gamma=g, bending_scale=b, order=args.order,
                                                                   first_rounds=1, first_newton_iters=30)
    attaches = args.val_attach.split(",")
    keyed = {f"{a}:{k}": (a, k) for a in attaches for k in configs}
    frames = [int(x) for x in args.val_frames.split(",")]
    res = {"load_average_start": os.getloadavg()[0], "threads": 1, "folds": args.folds, "frames": frames,
           "first_rounds": 1, "first_newton_iters": 30, "attach": attaches,
           "files": {}, "synthetic_faust": {}}

    def run_all(names, verts_of, pts, labels, frames_):
        """holdout_validation for every attachment; candidates keyed 'attach:config'."""
        merged = {"candidates": {}}
        for a in attaches:
            _, verts, wts, _ = verts_of[a]
            v = holdout_validation(model, names, verts, pts, labels, frames_, configs, folds=args.folds,
                                   weights=wts)
            merged["candidates"].update({f"{a}:{k}": c for k, c in v["candidates"].items()})
            merged.update(folds=v["folds"], frames=v["frames"], max_fitted_rms_mm=v["max_fitted_rms_mm"])
        ok = [k for k, c in merged["candidates"].items() if c["fitted_rms_mm"] <= merged["max_fitted_rms_mm"]]
        merged["best"] = min(ok or merged["candidates"], key=lambda k: merged["candidates"][k]["holdout_rms_mm"])
        return merged
    t0 = time.perf_counter()
    path = figdir / args.val_out

    def write():
        RUN.write_json(path, res)

    for layout in (() if args.no_synthetic else ("CMU", "MPI")):
        names, pts, truth = _synthetic_faust_markers(data, layout_file, layout, 0.0095)
        lay = load_marker_layout(layout_file, layout)
        carried = {a: _carry(lay, src, dst, faces, a) for a in attaches}
        v = run_all(names, carried, pts, list(names), [0])
        for a, (_, verts, wts, dist) in carried.items():
            floor = np.linalg.norm(marker_positions(truth, verts, wts).numpy() - pts[0], axis=-1) * 1e3
            v.setdefault("true_shape_rms_mm_by_attach", {})[a] = float(np.sqrt(np.mean(floor ** 2)))
            v.setdefault("true_shape_mean_mm_by_attach", {})[a] = float(floor.mean())
            v.setdefault("carry_mean_mm_by_attach", {})[a] = float(dist.mean() * 1e3)
        v["true_shape_rms_mm"] = v["true_shape_rms_mm_by_attach"][attaches[0]]
        res["synthetic_faust"][layout] = v
        write()
        print("synthetic", layout, "floor", round(v["true_shape_rms_mm"], 1),
              json.dumps({k: [round(c["fitted_rms_mm"], 1), round(c["holdout_rms_mm"], 1)]
                          for k, c in v["candidates"].items()}), flush=True)
    val_files = [fl for fl in FILES if fl[0] in args.val_files.split(",")]
    for name, layout in val_files:
        seq = read_c3d(data / "mocap" / f"{name}.c3d")
        lay = load_marker_layout(layout_file, layout)
        carried = {a: _carry(lay, src, dst, faces, a) for a in attaches}
        res["files"][name] = run_all(tuple(lay), carried, seq.points, seq.labels, frames)
        write()
        print(name, json.dumps({k: [round(v["fitted_rms_mm"], 1), round(v["holdout_rms_mm"], 1),
                                    round(v["max_edge_stretch"], 2)]
                                for k, v in res["files"][name]["candidates"].items()}), flush=True)
    # overall choice: mean held-out RMS over the real files, every file's fitted RMS <= 25 mm
    agg = {}
    for k in keyed:
        per = [res["files"][f]["candidates"][k] for f in res["files"]]
        agg[k] = {"holdout_rms_mm_mean": float(np.mean([p["holdout_rms_mm"] for p in per])),
                  "fitted_rms_mm_max": float(max(p["fitted_rms_mm"] for p in per)),
                  "max_edge_stretch": float(max(p["max_edge_stretch"] for p in per))}
    ok = [k for k in agg if agg[k]["fitted_rms_mm_max"] <= 25.0]
    best = min(ok or agg, key=lambda k: agg[k]["holdout_rms_mm_mean"])
    a_best, k_best = keyed[best]
    res.update(aggregate=agg, best=best, best_config={"gamma": configs[k_best].gamma,
                                                      "bending_scale": configs[k_best].bending_scale,
                                                      "attach": a_best},
               rule="minimise the mean held-out RMS over the validated files subject to fitted RMS <= 25 mm on each",
               seconds=time.perf_counter() - t0, load_average_end=os.getloadavg()[0])
    write()
    print(f"best {best}; wrote {path}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--model", default=str(ROOT / "experiments" / "results" / "stats_faust" / "model_pga.npz"))
    ap.add_argument("--frames", default="0:400:4", help="a:b:step per file (default 100 frames)")
    ap.add_argument("--gamma", type=float, default=None,
                    help="marker weight (default: the held-out choice in fitting_pga/gamma_validation.json)")
    ap.add_argument("--bending", type=float, default=None, help="bending_scale (default: the held-out choice)")
    ap.add_argument("--validate", action="store_true",
                    help="only run the k-fold held-out marker validation into fitting_pga/gamma_validation.json")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--no-synthetic", action="store_true", help="--validate without the synthetic-FAUST floor")
    ap.add_argument("--val-out", default="gamma_validation.json", help="--validate output name in fitting_pga/")
    ap.add_argument("--val-frames", default="0,200")
    ap.add_argument("--val-gammas", default="1,3,10,30,100")
    ap.add_argument("--val-bending", default="1,10")
    ap.add_argument("--val-gammas-bent", default="10")
    ap.add_argument("--val-attach", default="vertex,surface",
                    help="marker attachments compared by --validate (vertex, surface, spread=S; comma list)")
    ap.add_argument("--val-files", default=",".join(f for f, _ in FILES), help="files validated (comma list)")
    ap.add_argument("--attach", default=None,
                    help=f"marker attachment: vertex, surface or spread=S (default {DEFAULT_ATTACH}, "
                         "the held-out choice)")
    ap.add_argument("--sweep", default="", help="gammas for a first-MPI-frame sweep (comma list; default none, "
                                                "see --validate for the held-out choice)")
    ap.add_argument("--no-holdout", action="store_true")
    ap.add_argument("--fits", default=None, help="folder for the per-frame outputs of every file "
                    "(residuals.csv, params.npz, meshes every 25th frame, summary.json)")
    ap.add_argument("--timing", action="store_true",
                    help="only time 20 frames per file (wall and CPU seconds) into fitting_pga/mocap_timing.json")
    ap.add_argument("--order", default="frame", choices=["frame", "model"], help="W[s_f, P] or W[P, s_f]")
    ap.add_argument("--compare-order", default="",
                    help="files also fitted with the other energy order (comma list, '' for none)")
    args = ap.parse_args(argv)
    global RUN
    RUN = Run(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("shellfit.fitting.pga_mocap").setLevel(logging.INFO)

    from shellfit.io.c3d import read_c3d
    from shellfit.body.markers import load_marker_layout, match_labels
    from shellfit.cli import parse_frames
    from shellfit.fitting.shape_space import PGAMocapConfig, PGAMocapFitter, marker_positions, write_pga_mocap_fit
    from shellfit.mesh import load_mesh
    from shellfit.stats import load_model

    data, out = Path(args.data), Path(args.out)
    figdir = out / "fitting_pga"
    figdir.mkdir(parents=True, exist_ok=True)
    model = load_model(args.model)
    src, _ = load_mesh(data / "faust" / "tr_reg_000.ply")
    dst, dst_faces = load_mesh(data / "faust" / "low_reg_000.ply")
    layout_file = data / "mocap" / "markers_smpl_topology.json"
    frames = parse_frames(args.frames)
    if args.validate:
        return _validate(args, model, src, dst, dst_faces, layout_file, figdir)
    vpath = figdir / "gamma_validation.json"
    chosen = json.loads(vpath.read_text())["best_config"] if vpath.is_file() else {"gamma": 100.0, "bending_scale": 1.0}
    args.gamma = chosen["gamma"] if args.gamma is None else args.gamma
    args.bending = chosen["bending_scale"] if args.bending is None else args.bending
    apath = figdir / "attach_validation.json"  # vertex vs surface vs spread=0.3 (gamma 3/10/30)
    apath2 = figdir / "attach_validation_spread.json"  # surface vs spread=0.5 vs spread=1 (gamma 10)
    args.attach = DEFAULT_ATTACH if args.attach is None else args.attach
    cfg = PGAMocapConfig(gamma=args.gamma, order=args.order, bending_scale=args.bending)
    if args.timing:
        return _timing(model, src, dst, dst_faces, layout_file, cfg, figdir, args.attach)
    results = {"model": str(Path(args.model).relative_to(ROOT)) if Path(args.model).is_relative_to(ROOT) else args.model,
               "frames": args.frames, "gamma": args.gamma, "attach": args.attach, "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
               "load_average_start": os.getloadavg()[0], "threads": 1, "files": {}}
    for name, layout in FILES:
        seq = read_c3d(data / "mocap" / f"{name}.c3d")
        lay = load_marker_layout(layout_file, layout)
        names, verts, wts, dist = _carry(lay, src, dst, dst_faces, args.attach)
        fitter = PGAMocapFitter(model, names, verts, cfg, wts)
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fitter.fit(seq.points, seq.labels, frames=frames)
        cpu_fit = time.process_time() - c0
        s = fit.summary()
        if args.fits:  # per-frame outputs (residuals, parameters, meshes): large, kept out of the results
            write_pga_mocap_fit(Path(args.fits) / f"mocap_{name}", fit, meshes_every=25)
        m = match_labels(seq.labels, names)
        entry = {k: s[k] for k in ("rms_mm", "mean_mm", "max_mm", "frames", "seconds", "fps",
                                   "first_frame_rms_mm", "first_frame_seconds", "scale", "markers",
                                   "max_edge_stretch", "mean_edge_stretch")}
        entry["solver"], entry["stages"] = s.get("solver"), s.get("stages")  # absent before the engine port
        entry["cpu_seconds"] = cpu_fit
        entry["fps_cpu"] = (len(fit.frames) - 1) / max(cpu_fit - fit.first_seconds * cpu_fit / fit.seconds, 1e-9)
        entry.update(layout=layout, carried_mean_mm=float(dist.mean() * 1e3), carried_max_mm=float(dist.max() * 1e3),
                     per_frame_rms_mm_median=float(np.nanmedian(s["per_frame_rms_mm"])),
                     per_frame_rms_mm_max=float(np.nanmax(s["per_frame_rms_mm"])),
                     newton_iterations_mean=float(np.mean(fit.newton_iterations[1:])) if len(fit.frames) > 1 else None)
        show = [0, len(fit.frames) // 2, len(fit.frames) - 1]
        _render(fit, seq, m.label_index.numpy(), show, figdir / f"mocap_{name}.png")
        if not args.no_holdout:
            held = set(range(0, len(m.marker_index), 5))
            lab = list(seq.labels)
            held_labels = {int(m.label_index[i]) for i in held}
            masked = [f"held_out_{j}" if j in held_labels else lab[j] for j in range(len(lab))]
            fit_h = fitter.fit(seq.points, masked, frames=frames)
            hm = np.asarray([int(m.marker_index[i]) for i in sorted(held)])
            hl = np.asarray([int(m.label_index[i]) for i in sorted(held)])
            obs = seq.points[fit_h.frames][:, hl]  # (T, H, 3)
            pred = np.stack([marker_positions(v, verts[hm], wts[hm]).numpy() for v in fit_h.verts])
            r = np.linalg.norm(pred - obs, axis=-1) * 1e3
            r = r[np.isfinite(r)]
            entry["holdout"] = {"markers": len(held), "rms_mm": float(np.sqrt(np.mean(r ** 2))),
                                "mean_mm": float(r.mean()), "max_mm": float(r.max()),
                                "fitted_rms_mm": fit_h.summary()["rms_mm"],
                                "max_edge_stretch": fit_h.summary()["max_edge_stretch"],
                                "mean_edge_stretch": fit_h.summary()["mean_edge_stretch"]}
        if name in args.compare_order.split(","):
            other = "model" if args.order == "frame" else "frame"
            cfg_o = PGAMocapConfig(gamma=args.gamma, order=other)
            fo = PGAMocapFitter(model, names, verts, cfg_o, wts).fit(seq.points, seq.labels, frames=frames)
            so = fo.summary()
            entry["other_order"] = {"order": other, **{k: so[k] for k in ("rms_mm", "mean_mm", "max_mm", "fps",
                                                                          "max_edge_stretch", "mean_edge_stretch")}}
            _render(fo, seq, m.label_index.numpy(), show, figdir / f"mocap_{name}_order_{other}.png")
        entry["wall_seconds"] = time.perf_counter() - t0
        results["files"][name] = entry
        print(f"{name} ({layout}, {entry['markers']} markers): RMS {entry['rms_mm']:.2f} mm, mean {entry['mean_mm']:.2f}, "
              f"max {entry['max_mm']:.1f}, first frame {entry['first_frame_rms_mm']:.2f} mm, {entry['fps']:.2f} frames/s"
              + (f"; held-out RMS {entry['holdout']['rms_mm']:.1f} mm" if "holdout" in entry else ""), flush=True)
    # gamma sweep on the first MPI frame (the original authors: 47 mm mean, 54 mm RMS there)
    seq = read_c3d(data / "mocap" / "50002_hips.c3d")
    names, verts, wts, _ = _carry(load_marker_layout(layout_file, "MPI"), src, dst, dst_faces, args.attach)
    sweep = {}
    for g in [float(x) for x in args.sweep.split(",") if x]:
        fs = PGAMocapFitter(model, names, verts, PGAMocapConfig(gamma=g), wts).fit(seq.points, seq.labels, frames=slice(0, 1))
        ss = fs.summary()
        sweep[str(g)] = {"rms_mm": ss["rms_mm"], "mean_mm": ss["mean_mm"], "max_mm": ss["max_mm"],
                         "seconds": ss["seconds"]}
        print(f"first MPI frame, gamma {g:g}: RMS {ss['rms_mm']:.2f} mm, mean {ss['mean_mm']:.2f} mm", flush=True)
    if sweep:
        results["first_mpi_frame_gamma_sweep"] = sweep
    results["attach_validation"] = {"choice": DEFAULT_ATTACH, "rule": ATTACH_RULE}
    for key, ap_ in (("vertex_surface", apath), ("spread", apath2)):
        if ap_.is_file():
            a = json.loads(ap_.read_text())
            results["attach_validation"][key] = {
                "file": f"experiments/results/fitting_pga/{ap_.name}", "best_by_script_rule": a["best"],
                "aggregate": a["aggregate"],
                "floor_true_faust_shape_rms_mm": {k: s["true_shape_rms_mm_by_attach"]
                                                  for k, s in a["synthetic_faust"].items()}}
    if vpath.is_file():
        v = json.loads(vpath.read_text())
        results["validation"] = {"file": "experiments/results/fitting_pga/gamma_validation.json", "best": v["best"],
                                 "rule": v["rule"], "aggregate": v["aggregate"],
                                 "floor_true_faust_shape_rms_mm": {k: s["true_shape_rms_mm"]
                                                                   for k, s in v["synthetic_faust"].items()}}
    results["reference"] = {"authors_first_mpi_frame_rms_mm": 54.0, "authors_first_mpi_frame_mean_mm": 47.0,
                            "target_rms_mm": 25.0}
    results["load_average_end"] = os.getloadavg()[0]
    from viewer.report import Report
    rep = Report("Shell PGA motion-capture fitting (FAUST 502-vertex model)")
    rep.add_table([{"file": k, **{c: v[c] for c in ("layout", "markers", "frames", "rms_mm", "mean_mm", "max_mm",
                                                     "first_frame_rms_mm", "fps", "fps_cpu", "max_edge_stretch",
                                                     "mean_edge_stretch")},
                    "held-out RMS mm": v.get("holdout", {}).get("rms_mm")} for k, v in results["files"].items()],
                  "marker residuals (fitted markers) and held-out markers")
    for k in results["files"]:
        rep.add_image(figdir / f"mocap_{k}.png", f"{k}: fitted mesh, model markers and observed markers")
    rep.write(figdir, "report_mocap.html")
    path = out / "fitting_mocap_pga.json"
    RUN.write_json(path, results)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

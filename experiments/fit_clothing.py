"""Body shape under clothing on synthetic clothed sequences (tight and loose garments, several
subjects and motions), after Zhang, Pujades, Black, Pons-Moll (CVPR 2017).

Data: ``data_tools.synthetic.posed_sequences`` (seeded; each motion setting draws its own subjects
and key poses) dressed by ``clothed_scans`` (point clouds with holes, 2 mm noise, skin/cloth
labels). Method: :class:`shellfit.fitting.clothing.ShapeUnderClothing` (per-frame alignment with
free-form offsets, unposing, fusion, canonical shape, pose tracking). Error: RMS point-to-surface
distance (mm) of the true naked body's vertices to the estimated posed body, per frame and per
sequence (RMS over its frames); per-frame time = wall (and process CPU) time of the whole fit /
frames (1 thread), with the load average. Ground truth is used for evaluation only; the
diagnostic ``shape_in_true_pose_rms_mm`` poses the *estimated* shape with the *true* poses
(rest-shape error vs pose error).

Writes ``NAME.json`` (``--name``, default ``fitting_clothing``; rows written after every sequence,
with the provenance of the run) and a viewer report ``NAME/report.html`` (scan with labels,
estimated body coloured by its error, true body) to ``--out``.

``--compare OLD_ROOT`` runs every sequence twice in one run, with the previous implementation (a
checkout of the code before the engine port, e.g. ``../main``) and with this checkout, each fit in
its own subprocess (``--jobs`` at a time, 1 thread each), and writes one file with the old and the
new row of every sequence side by side (CPU s per frame, rest-shape error, posed error).

Usage::

    python -m experiments.fit_clothing --threads 1 --out experiments/results
    python -m experiments.fit_clothing --threads 1 --motions VW --only 0 --name fitting_clothing_heldout
    python -m experiments.fit_clothing --compare ../main --jobs 3 --no-report --name fitting_clothing_old_vs_new
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from experiments._record import Run

ROOT = Path(__file__).resolve().parents[1]
MOTIONS = {"A": dict(seed=7, pose_scale=0.2, num_keyposes=2), "B": dict(seed=11, pose_scale=0.3, num_keyposes=3),
           # other subjects and key poses with the settings of A and B (checks of settings chosen on A and B)
           "W": dict(seed=22, pose_scale=0.2, num_keyposes=2), "V": dict(seed=21, pose_scale=0.3, num_keyposes=3),
           # DEVELOPMENT motions: the only sequences settings may be chosen on (A, B, W, V are evaluation)
           "D": dict(seed=3, pose_scale=0.2, num_keyposes=2), "E": dict(seed=5, pose_scale=0.3, num_keyposes=3)}
DEVELOPMENT_MOTIONS = ("D", "E")


def _render_row(model, scans, res, f, style, title):
    """Scan (skin orange / cloth blue), estimated body coloured by error (mm), true body."""
    import igl

    from viewer.api import render_mesh, tile_images
    faces = model.faces.numpy()
    est = res["vertices"][f].numpy()
    gt = scans.body_vertices[f].numpy()
    d = np.sqrt(igl.point_mesh_squared_distance(est, gt, faces.astype(np.int64))[0]) * 1000
    pts = scans.points[f][:: max(1, len(scans.points[f]) // 1500)]
    lab = scans.labels[f][:: max(1, len(scans.labels[f]) // 1500)]
    col = np.where(lab[:, None] == 0, [0.95, 0.55, 0.2], [0.2, 0.45, 0.9])
    size = (260, 360)
    a = render_mesh(None, None, points=pts, point_colors=col, point_radius=0.006, up="z", size=size)
    b = render_mesh(est, faces, scalars=d, cmap="magma", vmin=0, vmax=10, colorbar_label="error mm", up="z",
                    size=size)
    c = render_mesh(gt, faces, colors=(0.75, 0.75, 0.75), up="z", size=size)
    return tile_images([a, b, c], cols=3, labels=[f"{title} scan ({style})", "estimate (error, mm)", "true body"])


def _evaluate(model, scans, res, frames) -> dict:
    """Errors of one fit against the ground truth (evaluation only)."""
    from shellfit.fitting.clothing import point_to_surface_rms
    per = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000 for b, v in zip(scans.body_vertices, res["vertices"])]
    with torch.no_grad():   # the estimated shape in the true poses
        vt = model(res["betas"].expand(frames, -1), scans.pose, scans.transl).vertices
    shape_only = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000 for b, v in zip(scans.body_vertices, vt)]
    rest_true = model.rest_shape(scans.betas[None]).vertices[0]
    rest_est = model.rest_shape(res["betas"]).vertices[0]
    return {"rms_mm": float(np.sqrt(np.mean(np.square(per)))), "per_frame_rms_mm": per,
            "max_frame_rms_mm": float(max(per)),
            "rest_shape_rms_mm": point_to_surface_rms(rest_true.numpy(), rest_est, model.faces) * 1000,
            "shape_in_true_pose_rms_mm": float(np.sqrt(np.mean(np.square(shape_only))))}


def worker(spec: dict) -> dict:
    """One fit (``spec``: motion, subject, style, frames, subjects, points) with the ``shellfit`` on
    ``PYTHONPATH`` (old flat or new nested configuration); CPU and wall seconds of the fit."""
    torch.set_num_threads(1)
    from data_tools.synthetic import clothed_scans, posed_sequences
    from shellfit.body import BodyModel
    from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing
    model = BodyModel.default(dtype=torch.float64)
    nested = hasattr(ClothingConfig, "from_flat")
    cfg = ClothingConfig.from_flat(points=spec["points"]) if nested else ClothingConfig(points=spec["points"])
    seqs = posed_sequences(model, spec["subjects"], spec["frames"], **MOTIONS[spec["motion"]])
    s = spec["subject"]
    scans = clothed_scans(model, seqs, subject=s, style=spec["style"], num_points=6000, seed=100 + s)
    t0, c0 = time.perf_counter(), time.process_time()
    res = ShapeUnderClothing(model, cfg).fit(scans.points, scans.labels)
    sec, cpu = time.perf_counter() - t0, time.process_time() - c0
    out = {**spec, **_evaluate(model, scans, res, spec["frames"]), "seconds_per_frame": sec / spec["frames"],
           "cpu_seconds_per_frame": cpu / spec["frames"], "load_average": os.getloadavg()[0],
           "stage_seconds": {k: round(v, 2) for k, v in res["stage_seconds"].items()}}
    out["stages"] = sorted({f"{a}:{b}" for a, b in res["stages"]}) if "stages" in res else None
    if spec.get("meshes"):      # for two-sided errors computed by the caller (any checkout)
        out["meshes"] = {"rest_est": model.rest_shape(res["betas"]).vertices[0].tolist(),
                         "rest_true": model.rest_shape(scans.betas[None]).vertices[0].tolist(),
                         "posed_est": res["vertices"].tolist(), "posed_true": scans.body_vertices.tolist(),
                         "faces": model.faces.tolist()}
    return out


def two_sided(row: dict) -> dict:
    """Two-sided errors (mm, :func:`shellfit.fitting.scans.surface_error`) of a worker row's meshes:
    the rest shape (zero pose; the number that matters) and the posed bodies (RMS over frames)."""
    from shellfit.fitting.scans import surface_error
    m = row.pop("meshes")
    F = np.asarray(m["faces"])
    rest = surface_error(np.asarray(m["rest_est"]), F, np.asarray(m["rest_true"]), F)
    posed = [surface_error(np.asarray(a), F, np.asarray(b), F).rms for a, b in zip(m["posed_est"], m["posed_true"])]
    return {"rest_shape_rms2_mm": rest.rms * 1000, "rest_shape_mean2_mm": rest.mean * 1000,
            "posed_rms2_mm": float(np.sqrt(np.mean(np.square(posed)))) * 1000}


def compare(args, run) -> int:
    """Old (``--compare`` root) against new (this checkout) on every sequence, one run, one file."""
    import subprocess
    import sys
    from concurrent.futures import ThreadPoolExecutor
    old_root = Path(args.compare).resolve()
    specs = [{"motion": m, "subject": s, "style": st, "frames": args.frames, "subjects": args.subjects,
              "points": args.points, "meshes": True}
             for m in args.motions for s in (range(args.subjects) if not args.only else
                                             [int(x) for x in args.only.split(",")])
             for st in args.styles.split(",")]
    roots = [("old", old_root)] + ([("older", Path(args.compare_older).resolve())] if args.compare_older else []) + \
        [("new", ROOT)]
    impls = [i for i, _ in roots]
    jobs = [(impl, root, sp) for sp in specs for impl, root in roots]

    def one(job):
        impl, root, sp = job
        env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        code = ("import importlib.util, json, sys; s = importlib.util.spec_from_file_location('fc', %r); "
                "m = importlib.util.module_from_spec(s); s.loader.exec_module(m); "
                "print(json.dumps(m.worker(json.loads(sys.argv[1]))))" % str(Path(__file__).resolve()))
        p = subprocess.run([sys.executable, "-c", code, json.dumps(sp)], env=env, cwd=str(root),
                           capture_output=True, text=True)
        if p.returncode:
            raise RuntimeError(f"{impl} worker {sp} failed:\n{p.stderr[-3000:]}")
        row = json.loads(p.stdout.strip().splitlines()[-1])
        row.update(two_sided(row))
        print(f"{impl} {sp['motion']}{sp['subject']} {sp['style']:5s}: rest (two-sided) {row['rest_shape_rms2_mm']:.2f} mm, "
              f"posed (two-sided) {row['posed_rms2_mm']:.2f} mm, {row['cpu_seconds_per_frame']:.1f} CPU s/frame",
              flush=True)
        return impl, row

    load0 = os.getloadavg()
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as ex:
        done = list(ex.map(one, jobs))
    load1 = os.getloadavg()
    rows = []
    for sp in specs:
        key = (sp["motion"], sp["subject"], sp["style"])
        pair = {impl: r for impl, r in done if (r["motion"], r["subject"], r["style"]) == key}
        rows.append({"motion": sp["motion"], "subject": sp["subject"], "style": sp["style"], "frames": sp["frames"],
                     "role": "development" if sp["motion"] in DEVELOPMENT_MOTIONS else "evaluation",
                     **{impl: pair[impl] for impl in impls}})
    summary = {}
    for st in sorted({r["style"] for r in rows}):
        rs = [r for r in rows if r["style"] == st]
        summary[st] = {f"{impl}_{k}": float(np.median([r[impl][k] for r in rs])) if "cpu" in k else
                       float(np.mean([r[impl][k] for r in rs]))
                       for impl in impls for k in ("cpu_seconds_per_frame", "rest_shape_rms2_mm", "posed_rms2_mm",
                                                   "rest_shape_rms_mm", "rms_mm", "shape_in_true_pose_rms_mm")}
        summary[st]["sequences"] = len(rs)
    run.write_json(Path(args.out) / f"{args.name}.json", {
        "rows": rows, "summary": summary, "threads": 1, "jobs": args.jobs, "points_per_frame": args.points,
        "roots": {i: str(r) for i, r in roots}, "load_average_start_end": [load0, load1], "motions": MOTIONS,
        "development_motions": list(DEVELOPMENT_MOTIONS),
        "note": "summary: mean errors (mm) and median CPU s per frame over the sequences of each style; "
                "rest_shape_rms2_mm / posed_rms2_mm: two-sided (shellfit.fitting.scans.surface_error), the rest "
                "shape in zero pose is the number that matters; rest_shape_rms_mm / rms_mm: the former one-sided "
                "point-to-surface RMS; roots: the checkout each implementation ran from (1 thread each)"})
    print("summary", json.dumps(summary, indent=1))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="unused (synthetic data)")
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    p.add_argument("--subjects", type=int, default=3)
    p.add_argument("--only", default="", help="comma-separated subject indices to run (default all; the sequences "
                   "are still drawn for --subjects subjects)")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--motions", default="AB", help="motion settings to run (A: 0.2 rad, 2 keys; B: 0.3 rad, 3 keys; "
                   "W, V: the settings of A, B with other seeds; D, E: the development motions)")
    p.add_argument("--styles", default="tight,loose")
    p.add_argument("--points", type=int, default=2500, help="scan points used per frame")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-report", action="store_true")
    p.add_argument("--name", default="fitting_clothing", help="result file OUT/NAME.json and report folder OUT/NAME/")
    p.add_argument("--compare", default=None, metavar="OLD_ROOT",
                   help="run every sequence with the checkout at OLD_ROOT and with this one (one file)")
    p.add_argument("--compare-older", default=None, metavar="OLDER_ROOT",
                   help="with --compare: a third checkout run alike (e.g. the pre-engine code)")
    p.add_argument("--jobs", type=int, default=1, help="parallel fits with --compare (1 thread each)")
    p.add_argument("--config", default="{}", help="JSON of ClothingConfig overrides, e.g. "
                   "'{\"robust_levels\": [1], \"sigma_track\": 0.005, \"skin_weight\": 3}'")
    args = p.parse_args(argv)
    run = Run(argv)
    torch.set_num_threads(args.threads)
    if args.compare:
        return compare(args, run)
    from data_tools.synthetic import clothed_scans, posed_sequences
    from shellfit.body import BodyModel
    from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing, point_to_surface_rms
    model = BodyModel.default(dtype=torch.float64)
    over = json.loads(args.config)
    over = {k: (tuple(v) if isinstance(v, list) else v) for k, v in over.items()}
    cfg = ClothingConfig.from_flat(points=args.points, **over)
    fitter = ShapeUnderClothing(model, cfg)
    out = Path(args.out)
    rows, images = [], []
    for mname in args.motions:
        seqs = posed_sequences(model, args.subjects, args.frames, **MOTIONS[mname])
        for s in (range(args.subjects) if not args.only else [int(x) for x in args.only.split(",")]):
            for style in args.styles.split(","):
                scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)
                t0, c0 = time.perf_counter(), time.process_time()
                res = fitter.fit(scans.points, scans.labels)
                sec, cpu = time.perf_counter() - t0, time.process_time() - c0
                per = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000
                       for b, v in zip(scans.body_vertices, res["vertices"])]
                with torch.no_grad():   # evaluation only: the estimated shape in the true poses
                    vt = model(res["betas"].expand(args.frames, -1), scans.pose, scans.transl).vertices
                shape_only = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000
                              for b, v in zip(scans.body_vertices, vt)]
                bj = res.get("before_joint")
                per_bj = None if bj is None else [point_to_surface_rms(b.numpy(), v, model.faces) * 1000
                                                  for b, v in zip(scans.body_vertices, bj["vertices"])]
                rest_true = model.rest_shape(scans.betas[None]).vertices[0]
                rest_est = model.rest_shape(res["betas"]).vertices[0]
                row = {"motion": mname, "subject": s, "style": style, "frames": args.frames,
                       "rms_mm": float(np.sqrt(np.mean(np.square(per)))), "per_frame_rms_mm": per,
                       "max_frame_rms_mm": float(max(per)),
                       "rest_shape_rms_mm": point_to_surface_rms(rest_true.numpy(), rest_est, model.faces) * 1000,
                       "shape_in_true_pose_rms_mm": float(np.sqrt(np.mean(np.square(shape_only)))),
                       "rms_mm_before_joint": None if per_bj is None else float(np.sqrt(np.mean(np.square(per_bj)))),
                       "per_frame_rms_mm_before_joint": per_bj,
                       "seconds_per_frame": sec / args.frames, "cpu_seconds_per_frame": cpu / args.frames,
                       "load_average": os.getloadavg()[0], "pose_prior_scale": res.get("pose_prior_scale"),
                       "stage_seconds": {k: round(v, 2) for k, v in res["stage_seconds"].items()}}
                rows.append(row)
                print(f"motion {mname} subject {s} {style:5s}: RMS {row['rms_mm']:5.2f} mm "
                      f"(before joint {row['rms_mm_before_joint']})  per frame "
                      f"{np.round(per, 2)}  rest shape {row['rest_shape_rms_mm']:.2f} mm  "
                      f"{row['seconds_per_frame']:.1f} s/frame", flush=True)
                if not args.no_report and s == 0 and len(images) < 4:
                    try:
                        images.append((f"motion {mname}, subject {s}, {style}, last frame",
                                       _render_row(model, scans, res, args.frames - 1, style, f"{mname}{s}")))
                    except Exception as exc:   # rendering must not lose the measurements
                        print(f"render failed: {exc!r}", flush=True)
                summary = _summary(rows)
                run.write_json(out / f"{args.name}.json", {
                    "rows": rows, "summary": summary, "threads": args.threads, "points_per_frame": args.points,
                    "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.flat().items()},
                    "motions": MOTIONS, "targets_mm": {"tight": 3.0, "loose": 5.0}})
    summary = _summary(rows)
    print("summary", json.dumps(summary, indent=1))
    if not args.no_report and images:
        from viewer.report import Report
        rep = Report("Body shape under clothing (synthetic sequences)")
        rep.add_text("Scan points (skin orange, cloth blue), the estimated naked body coloured by its distance "
                     "to the true body (mm, 0-10), and the true body. Method: shellfit.fitting.clothing "
                     "(Zhang et al. CVPR 2017).")
        rep.add_table([{k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()
                        if k not in ("per_frame_rms_mm", "stage_seconds", "per_frame_rms_mm_before_joint")} for r in rows], caption="per sequence")
        rep.add_table([{"style": k, **{kk: round(vv, 2) for kk, vv in v.items()}} for k, v in summary.items()],
                      caption="summary (mm, s)")
        for cap, img in images:
            rep.add_image(img, caption=cap)
        rep.write(out / args.name)
    return 0


def _summary(rows):
    out = {}
    for style in sorted({r["style"] for r in rows}):
        rs = [r for r in rows if r["style"] == style]
        frames = np.concatenate([r["per_frame_rms_mm"] for r in rs])
        out[style] = {"sequences": len(rs), "mean_sequence_rms_mm": float(np.mean([r["rms_mm"] for r in rs])),
                      "max_sequence_rms_mm": float(np.max([r["rms_mm"] for r in rs])),
                      "median_frame_rms_mm": float(np.median(frames)), "max_frame_rms_mm": float(frames.max()),
                      "mean_rest_shape_rms_mm": float(np.mean([r["rest_shape_rms_mm"] for r in rs])),
                      "mean_shape_in_true_pose_rms_mm": float(np.mean([r["shape_in_true_pose_rms_mm"] for r in rs])),
                      "mean_sequence_rms_mm_before_joint": (None if any(r.get("rms_mm_before_joint") is None for r in rs)
                                                            else float(np.mean([r["rms_mm_before_joint"] for r in rs]))),
                      "median_seconds_per_frame": float(np.median([r["seconds_per_frame"] for r in rs])),
                      "median_cpu_seconds_per_frame": float(np.median([r["cpu_seconds_per_frame"] for r in rs]))}
        for m in sorted({r["motion"] for r in rs}):
            rm = [r for r in rs if r["motion"] == m]
            out[style][f"motion_{m}_mean_sequence_rms_mm"] = float(np.mean([r["rms_mm"] for r in rm]))
            if all(r.get("rms_mm_before_joint") is not None for r in rm):
                out[style][f"motion_{m}_mean_sequence_rms_mm_before_joint"] = float(
                    np.mean([r["rms_mm_before_joint"] for r in rm]))
    return out


if __name__ == "__main__":
    raise SystemExit(main())

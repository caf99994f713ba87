"""Fit the bundled body model to the real C3D files (MoSh-style) and record marker residuals.

For each of ``mocap/05_03.c3d`` (CMU, 41 matched markers), ``mocap/55_01.c3d`` (CMU) and
``mocap/50002_hips.c3d`` (MPI layout carried from the SMPL topology, ~87 matched markers):
stage I (shape + marker placement on 12 frames) and stage II (every frame's pose and translation,
tracked along chains from the stage I frames by the engine's Levenberg–Marquardt with a Geman–McClure
marker term, then a joint solve of the frames around the seams where chains from different anchors meet,
:mod:`shellfit.fitting.mocap.tracking`). Writes ``NAME.json`` (``--name``; summary per
file: RMS/mean/max marker residuals in mm, stage timings in CPU and wall seconds, stage II frames per
second) to ``--out``, and an HTML report per file through the viewer (offscreen pyrender: a few frames
with the fitted body, the model and observed markers and the residual lines, per-frame and per-marker
RMS) to ``--out/fitting_mocap/NAME/`` plus an index ``--out/fitting_mocap/report.html`` (``--no-report``
to skip); ``--fits DIR`` also writes the full outputs (params, residuals, meshes every 50th frame) per file.

Held-out protocol (``--folds K``, default 8): every file is fitted ``K`` times, a rotating K-fold over
its markers (:meth:`~shellfit.fitting.mocap.MocapFitter.holdout_folds`: the markers of one limb dealt
to different folds, so a fold removes at most one marker of a limb with at most ``K`` markers;
``--farthest`` for the former farthest-point rounds): stage I places every marker, held-out ones
included, once per file (:meth:`~shellfit.fitting.mocap.MocapFitter.fit_folds`: it sees the same frames
and markers for every fold), stage II fits the poses without the fold, from the stage I frames' poses fitted again
without the fold (``MocapConfig.holdout_start``), and the fold's markers are then placed from their observations in
the stage I frames on stage II's poses of those frames (``MocapConfig.holdout_placement``; the skinning choice
``MocapConfig.holdout_binding`` is off by default): held-out markers inform their own placement only, never a
pose; in the same fits every
``--holdout-frames``-th frame (default 4) is fitted by neither stage and its pose is interpolated
(:func:`~shellfit.fitting.mocap.holdout.consistent_interpolation`). Per
file the JSON reports, pooled over the folds: the fit residual (fitted markers in fitted frames), the
held-out marker error (every marker held out once; RMS, mean and per marker; also without the stage I frames,
``holdout_off_stage1_*``, and without the frames within ``STAGE1_MARGIN`` of them, ``holdout_far_stage1_*``: stage I
fitted those frames' poses with every marker) and the held-out frame error (fitted markers of the interpolated
frames). ``--folds 0`` fits every marker and frame once (fit
residual only).

Pose prior (``--pose-prior others``, default): stage II of every file adds a Gaussian pose prior learned
from full fits (every marker and frame, the same settings, no learned prior) of the *other* real files
(:func:`~shellfit.fitting.mocap.learn_pose_prior`; ``MocapConfig.learned_prior``), never of the file being
evaluated; ``--pose-prior none`` for none.

Development and evaluation files are fixed: ``05_03`` is the development file (the stage II scheme,
its priors, the fold count and rule were chosen on it); ``55_01`` and ``50002_hips`` are evaluation
files, never used to choose a setting.

Usage::

    python -m experiments.fit_mocap --threads 1 --out experiments/results

Timings come from a shared 2-core machine (noisy).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import time
from pathlib import Path

import torch

from experiments._record import Run

ROOT = Path(__file__).resolve().parents[1]
DEVELOPMENT = frozenset({"05_03"})            # settings are chosen on these files only; the others evaluate
ALL_FILES = ("05_03", "55_01", "50002_hips")   # the real files; a file's pose prior is learned from the others
STAGE1_MARGIN = 5                               # frames: "far from the stage I frames" in the held-out scores


def write(run, out, args, results, complete=False) -> None:
    run.write_json(out / f"{args.name}.json", {"config": {"frames": args.frames, "folds": args.folds,
                                                         "holdout_frames": args.holdout_frames, "seed": args.seed,
                                                         "fold_rule": fold_rule(args),
                                                         "files": args.files, "development": sorted(DEVELOPMENT),
                                                         "mocap_config": overrides(args), "pose_prior": args.pose_prior},
                                              "complete": complete, "files": results})


def pooled(fits) -> dict:
    """Fit residual, held-out marker and held-out frame errors pooled over the folds (mm)."""
    import numpy as np

    def stats(parts, prefix):
        r = np.concatenate([p[~np.isnan(p)] for p in parts]) * 1000.0 if parts else np.zeros(0)
        return {} if not r.size else {f"{prefix}rms_mm": float(np.sqrt(np.mean(r ** 2))),
                                      f"{prefix}mean_mm": float(r.mean()), f"{prefix}max_mm": float(r.max())}
    out = stats([f.residuals for f in fits], "")
    per_marker = {}
    for f in fits:
        s = f.summary()
        per_marker.update(s.get("holdout_per_marker_mm", {}))
        out.setdefault("frames", s["frames"])
    held = [f.holdout_residuals[f.fitted][:, [f.markers.names.index(n) for n in f.holdout]] for f in fits if f.holdout]
    out.update(stats(held, "holdout_"))
    for width, prefix in ((0, "holdout_off_stage1_"), (STAGE1_MARGIN, "holdout_far_stage1_")):
        # the held-out markers away from the stage I frames (stage I fitted those frames' poses with every marker)
        parts = []
        for f in fits:
            if not f.holdout or f.shape_frames is None:
                continue
            near = (np.abs(np.arange(len(f.frames))[:, None] - np.asarray(f.shape_frames)[None]) <= width).any(1)
            parts.append(f.holdout_residuals[f.fitted & ~near][:, [f.markers.names.index(n) for n in f.holdout]])
        out.update(stats(parts, prefix))
    if per_marker:
        out["holdout_per_marker_mm"] = per_marker
    frames = [f.holdout_residuals[~f.fitted][:, [i for i, n in enumerate(f.markers.names) if n not in f.holdout]]
              for f in fits if f.fitted is not None and not f.fitted.all()]
    out.update(stats(frames, "holdout_frames_"))
    t = [f.timings for f in fits]
    out.update(stage1_s=float(np.median([x["stage1_s"] for x in t])), fps=float(np.median([x["fps"] for x in t])),
               stage1_cpu_s=float(t[0]["stage1_cpu_s"]), fps_cpu=float(np.median([x["fps_cpu"] for x in t])))
    return out


def overrides(args) -> dict:
    """The ``--config`` overrides of the MocapConfig defaults (lists become tuples)."""
    cfg = json.loads(args.config)
    if not isinstance(cfg, dict):
        raise ValueError(f"--config: expected a JSON object, got {args.config!r}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()}


def fold_rule(args) -> str:
    """The held-out marker rule of the run, in words."""
    if not args.folds:
        return "none"
    return (f"{args.folds}-fold over markers, seed {args.seed}, the markers of one limb dealt to different folds "
            f"({'MarkerBody.segments' if not args.farthest else 'farthest-point rounds'}); "
            f"stage I shared by the folds; stage II from the stage I frames' poses refitted without the fold, the "
            f"fold's markers placed (and skinned) on stage II's poses of the stage I frames (MocapConfig.holdout_start "
            f"/ holdout_placement / holdout_binding, see mocap_config)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    p.add_argument("--fits", default=None, help="folder for the full per-file outputs")
    p.add_argument("--files", nargs="*", default=["05_03", "55_01", "50002_hips"])
    p.add_argument("--frames", default=None, help="a:b:step for every file")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--report-frames", type=int, default=4, help="frames rendered per file")
    p.add_argument("--no-report", action="store_true", help="skip the viewer reports")
    p.add_argument("--folds", type=int, default=8, help="K-fold over markers (0: no held-out markers)")
    p.add_argument("--holdout-frames", type=int, default=4, help="every N-th frame held out (0: none)")
    p.add_argument("--seed", type=int, default=0, help="seed of the marker folds")
    p.add_argument("--farthest", action="store_true", help="folds by farthest-point rounds, not by limb")
    p.add_argument("--name", default="fitting_mocap", help="result file name (without .json)")
    p.add_argument("--config", default="{}", help="MocapConfig fields to override, as JSON (development runs on 05_03)")
    p.add_argument("--pose-prior", choices=("others", "none"), default="others",
                   help="stage II pose prior learned from full fits of the other real files (never the evaluated one)")
    args = p.parse_args(argv)
    run = Run(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    from shellfit.io.c3d import read_c3d
    from shellfit.body import BodyModel
    from shellfit.cli import parse_frames, resolve_markers, write_mocap_fit
    from shellfit.fitting.mocap import MocapConfig, MocapFitter, learn_pose_prior, render_mocap_report
    data = Path(args.data)
    model = BodyModel.default(dtype=torch.float64)
    results = {}
    out = Path(args.out)
    reports = out / "fitting_mocap"
    config = dataclasses.replace(MocapConfig(), **overrides(args))

    def load(name):
        seq = read_c3d(data / "mocap" / f"{name}.c3d")
        markers, layout = resolve_markers(model, seq.labels, "auto", data / "mocap" / "markers_smpl_topology.json",
                                          data / "faust" / "tr_reg_000.ply")
        return seq, markers, layout

    training, training_cpu = {}, {}
    if args.pose_prior == "others":                 # full fits of the other files: the pose prior's frames
        for name in [n for n in ALL_FILES if any(n != f for f in args.files)]:
            seq, markers, _ = load(name)
            c0 = time.process_time()
            fit = MocapFitter(model, markers, config).fit(seq.points, seq.labels, frames=parse_frames(args.frames))
            training[name], training_cpu[name] = fit.pose, time.process_time() - c0
            print(f"{name:12s} full fit for the pose prior: fit RMS {fit.summary()['rms_mm']:.2f} mm, "
                  f"CPU {training_cpu[name]:.0f} s", flush=True)
    for name in args.files:
        seq, markers, layout = load(name)
        others = [n for n in ALL_FILES if n != name and n in training]
        prior = learn_pose_prior([training[n] for n in others], model.joint_names) if others else None
        fitter = MocapFitter(model, markers, config, pose_prior=prior)
        folds = fitter.holdout_folds(seq.labels, folds=args.folds, seed=args.seed,
                                     by_segment=not args.farthest) if args.folds else [[]]
        c0, w0 = time.process_time(), time.perf_counter()
        fits = fitter.fit_folds(seq.points, seq.labels, folds, frames=parse_frames(args.frames),
                                holdout_frames=args.holdout_frames)       # stage I once, stage II per fold
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        for k, (fold, fit) in enumerate(zip(folds, fits)):
            s = fit.summary()
            print(f"{name:12s} fold {k}: {len(fold)} held out, fit RMS {s['rms_mm']:.2f} mm, held-out markers "
                  f"{s.get('holdout_rms_mm', float('nan')):.2f} mm, held-out frames "
                  f"{s.get('holdout_frames_rms_mm', float('nan')):.2f} mm, stage I {s['stage1_s']:.0f} s", flush=True)
        if args.fits:
            write_mocap_fit(Path(args.fits) / name, fits[0], model, meshes_every=50)
        results[name] = {**pooled(fits), "cpu_s": cpu, "wall_s": wall, "layout": layout,
                         "markers": len(fits[0].markers), "folds": args.folds, "fold_rule": fold_rule(args),
                         "fold_markers": folds,
                         "holdout_frames_every": args.holdout_frames, "threads": args.threads,
                         "role": "development" if name in DEVELOPMENT else "evaluation",
                         "pose_prior_from": others, "pose_prior_frames": 0 if prior is None else prior.frames,
                         "pose_prior_fit_cpu_s": {n: training_cpu[n] for n in others},
                         "per_fold": [f.summary() for f in fits], "load_average": list(os.getloadavg())}
        s = results[name]
        if not args.no_report:
            render_mocap_report(fits[0], model, reports / name, num_frames=args.report_frames,
                                title=f"{name}: body model fit ({layout}, {len(fits[0].markers)} markers)")
        write(run, out, args, results)                 # after every file: an interrupted run keeps what it finished
        print(f"{name:12s} {layout:4s} {s['markers']:3d} markers {s['frames']:5d} frames  fit RMS {s['rms_mm']:6.2f} mm  "
              f"held-out markers RMS {s.get('holdout_rms_mm', float('nan')):6.2f} mm  held-out frames RMS "
              f"{s.get('holdout_frames_rms_mm', float('nan')):6.2f} mm  CPU {s['cpu_s']:.0f} s ({len(fits)} fits, one stage I)",
              flush=True)
    write(run, out, args, results, complete=True)
    if not args.no_report:
        import viewer
        rep = viewer.Report("Body-model mocap fits (MoSh-style) on the real C3D files")
        rep.add_text("Marker residuals over all visible markers (mm) and stage II throughput (1 thread, "
                     "shared machine). Per-file reports: " + ", ".join(f"{n}/report.html" for n in results))
        rep.add_table([{"file": n, **{k: r.get(k) for k in ("role", "layout", "markers", "frames", "rms_mm",
                                                             "holdout_rms_mm", "holdout_frames_rms_mm", "stage1_s", "fps")}}
                       for n, r in results.items()], "summary")
        rep.write(reports)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

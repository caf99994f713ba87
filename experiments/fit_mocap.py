"""Fit the bundled body model to the real C3D files (MoSh-style) and record marker residuals.

For each of ``mocap/05_03.c3d`` (CMU, 41 matched markers), ``mocap/55_01.c3d`` (CMU) and
``mocap/50002_hips.c3d`` (MPI layout carried from the SMPL topology, ~81 matched markers):
stage I (shape + marker placement on 12 frames) and stage II (per-frame pose, windows of 8,
Levenberg–Marquardt with a Geman–McClure marker term). Writes ``fitting_mocap.json`` (summary per
file: RMS/mean/max marker residual over all visible markers in mm, median per-frame RMS, stage
timings, stage II frames per second) to ``--out``; ``--fits DIR`` also writes the full outputs
(params, residuals, meshes every 50th frame) per file.

Usage::

    python experiments/fit_mocap.py --threads 1 --out experiments/results

Timings come from a shared 2-core machine (noisy).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    p.add_argument("--fits", default=None, help="folder for the full per-file outputs")
    p.add_argument("--files", nargs="*", default=["05_03", "55_01", "50002_hips"])
    p.add_argument("--frames", default=None, help="a:b:step for every file")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    from data_tools.c3d import read_c3d
    from shellfit.body import BodyModel
    from shellfit.fitting._cli import parse_frames, resolve_markers, write_mocap_fit
    from shellfit.fitting.mocap import MocapFitter
    from shellfit.mesh.io import atomic_path
    data = Path(args.data)
    model = BodyModel.default(dtype=torch.float64)
    results = {}
    for name in args.files:
        path = data / "mocap" / f"{name}.c3d"
        seq = read_c3d(path)
        markers, layout = resolve_markers(model, seq.labels, "auto", data / "mocap" / "markers_smpl_topology.json",
                                          data / "faust" / "tr_reg_000.ply")
        fit = MocapFitter(model, markers).fit(seq.points, seq.labels, frames=parse_frames(args.frames))
        s = fit.summary()
        if args.fits:
            write_mocap_fit(Path(args.fits) / name, fit, model, meshes_every=50)
        results[name] = {**s, "layout": layout, "markers": len(fit.markers), "threads": args.threads}
        print(f"{name:12s} {layout:4s} {len(fit.markers):3d} markers {s['frames']:5d} frames  "
              f"RMS {s['rms_mm']:6.2f} mm  mean {s['mean_mm']:6.2f}  max {s['max_mm']:6.1f}  "
              f"median frame RMS {s['median_frame_rms_mm']:5.2f}  stage II {s['fps']:6.1f} frames/s")
    out = Path(args.out)
    with atomic_path(out / "fitting_mocap.json") as tmp:
        Path(tmp).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Body shape under clothing on synthetic clothed sequences (tight and loose garments, several subjects).

For each subject and style: ``data_tools.synthetic.posed_sequences`` (seeded) dressed by
``clothed_scans`` (point clouds with holes, noise 2 mm, skin/cloth labels), then
:func:`shellfit.fitting.clothing.estimate_shape`; the error is the RMS point-to-surface distance
of the true naked body's vertices to the estimated body, per frame (mm). Writes
``fitting_clothing.json`` to ``--out``.

Usage::

    python experiments/fit_clothing.py --threads 1 --out experiments/results
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="unused (synthetic data)")
    p.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    p.add_argument("--subjects", type=int, default=2)
    p.add_argument("--frames", type=int, default=4)
    p.add_argument("--pose-scale", type=float, default=0.15)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from data_tools.synthetic import clothed_scans, posed_sequences
    from shellfit.body import BodyModel
    from shellfit.fitting.clothing import estimate_shape, point_to_surface_rms
    from shellfit.mesh.io import atomic_path
    model = BodyModel.default(dtype=torch.float64)
    seqs = posed_sequences(model, args.subjects, args.frames, num_keyposes=2, pose_scale=args.pose_scale, seed=7)
    rows = []
    for s in range(args.subjects):
        for style in ("tight", "loose"):
            scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=s)
            res = estimate_shape(scans.points, scans.labels, model)
            per = [point_to_surface_rms(b.numpy(), v, model.faces) * 1000
                   for b, v in zip(scans.body_vertices, res["vertices"])]
            row = {"subject": s, "style": style, "frames": args.frames, "rms_mm": float(np.sqrt(np.mean(np.square(per)))),
                   "per_frame_rms_mm": per, "seconds_per_frame": res["seconds"] / args.frames}
            rows.append(row)
            print(f"subject {s} {style:5s}: RMS {row['rms_mm']:6.2f} mm  per frame {np.round(per, 2)}  "
                  f"{row['seconds_per_frame']:.1f} s/frame")
    summary = {s: float(np.mean([r["rms_mm"] for r in rows if r["style"] == s])) for s in ("tight", "loose")}
    print("mean RMS", summary)
    with atomic_path(Path(args.out) / "fitting_clothing.json") as tmp:
        Path(tmp).write_text(json.dumps({"rows": rows, "mean_rms_mm": summary, "threads": args.threads}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

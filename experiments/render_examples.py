"""Example images of the viewer, rendered from the real data (for the README and as a smoke test).

Writes into ``--out`` (default ``experiments/figures``):
- ``faust_poses_strip.png``: the 10 FAUST ``low_reg`` poses of one subject as a film strip (Y-up);
- ``faust_pca_modes.png``: a Euclidean PCA of those poses (numpy SVD, for the layout only):
  rows = modes, columns = -2 sigma .. +2 sigma;
- ``cactus_poses_grid.png``: the 10 cactus poses in a 2 x 5 grid with one shared camera (Z-up);
- ``face_smile_displacement.png``: the smile expression coloured by per-vertex displacement from
  the neutral face (millimetres, same vertex order), with a colour bar;
- ``faust_markers.png``: the CMU marker layout on FAUST ``tr_reg_000`` (red, on the skin), with
  the same markers pushed 5 cm out along the vertex normal (blue, a stand-in for observed
  markers) and joined by lines -- the drawing used for observed-vs-model markers;
- ``faust_turntable.png``: 8 views of FAUST ``tr_reg_000`` from one turntable;
- ``faust_poses.gif``: the 10 poses as a small animation;
- ``report.html``: all of the above with a metrics table and a displacement plot.

Usage: python experiments/render_examples.py [--data ../shared/data] [--out experiments/figures]
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

import viewer

ROOT = Path(__file__).resolve().parents[1]


def _load_all(paths):
    return [viewer.load_mesh_file(p) for p in paths]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="real data folder")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "figures"), help="output folder")
    ap.add_argument("--no-report", action="store_true", help="skip report.html")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    log = logging.getLogger("render_examples")
    data, out = Path(args.data), Path(args.out)
    if not data.is_dir():
        raise FileNotFoundError(f"data folder not found: {data}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rep = viewer.Report("shellfit viewer: examples on real data")
    metrics = {}

    # FAUST low_reg poses: film strip (Y-up, body faces +z)
    faust = _load_all(sorted((data / "faust").glob("low_reg_*.ply")))
    faces = faust[0][1]
    strip = viewer.render_strip([v for v, _ in faust], faces, labels=[f"pose {k}" for k in range(len(faust))],
                                cell_size=(150, 260), up="y", view="front", elevation=5)
    viewer.save_image(out / "faust_poses_strip.png", strip)
    rep.add_image(out / "faust_poses_strip.png", "FAUST low_reg: 10 poses of one subject (502 vertices)")
    # principal variations as a grid: rows = modes, columns = -2 sigma .. +2 sigma. A plain Euclidean
    # PCA (numpy SVD of the 10 poses) only to show the layout; the shell-based models are in shellfit.stats
    x = np.stack([v.reshape(-1) for v, _ in faust])  # (10, 3V)
    mean = x.mean(axis=0)
    _, sing, vt = np.linalg.svd(x - mean, full_matrices=False)
    sigma = sing / np.sqrt(len(x) - 1)
    grid = viewer.render_modes(mean.reshape(-1, 3), vt[:2].reshape(2, -1, 3), faces, stdevs=sigma[:2],
                               cell_size=(150, 240), up="y")
    viewer.save_image(out / "faust_pca_modes.png", grid)
    rep.add_image(out / "faust_pca_modes.png", "Euclidean PCA of the 10 FAUST poses: rows = modes, "
                                               "columns = -2\u03c3 .. +2\u03c3")
    frames = viewer.render_sequence([v for v, _ in faust], faces, size=(200, 300), up="y", view="front")
    viewer.animate(frames, out / "faust_poses.gif", fps=3)
    metrics["faust low_reg vertices"] = int(len(faust[0][0]))

    # cactus: 2 x 5 grid, Z-up, seen from the side where the arms spread
    cactus = _load_all(sorted((data / "cactus").glob("cactus*.ply"), key=lambda p: int(p.stem[6:])))
    grid = viewer.render_grid(cactus, cols=5, labels=[f"cactus{k}" for k in range(len(cactus))],
                              cell_size=(180, 220), up="z", view="right", elevation=10)
    viewer.save_image(out / "cactus_poses_grid.png", grid)
    rep.add_image(out / "cactus_poses_grid.png", "cactus: 10 bent poses, one shared camera (5261 vertices)")
    metrics["cactus vertices"] = int(len(cactus[0][0]))

    # face: displacement of the smile from the neutral face (same vertex order), millimetres
    neutral_v, face_f = viewer.load_mesh_file(data / "faces" / "neutral.ply")
    smile_v, _ = viewer.load_mesh_file(data / "faces" / "smile.ply")
    disp = np.linalg.norm(smile_v - neutral_v, axis=1)  # (V,) mm
    img = viewer.render_mesh(smile_v, face_f, scalars=disp, cmap="magma", colorbar_label="displacement (mm)",
                             up="-x", view="front", size=(640, 560))
    viewer.save_image(out / "face_smile_displacement.png", img)
    rep.add_image(out / "face_smile_displacement.png", "smile vs neutral: per-vertex displacement (mm)")
    metrics.update({"face vertices": int(len(disp)), "displacement median (mm)": float(np.median(disp)),
                    "displacement max (mm)": float(disp.max())})
    rep.add_plot(viewer.plot_cumulative_error({"smile - neutral": disp}, xlabel="displacement (mm)",
                                              title="cumulative displacement"), "cumulative displacement",
                 name="face_displacement_cdf")

    # markers on the full-resolution FAUST mesh
    body_v, body_f = viewer.load_mesh_file(data / "faust" / "tr_reg_000.ply")
    markers = json.loads((data / "mocap" / "markers_smpl_topology.json").read_text())["CMU"]
    idx = np.array(sorted(markers.values()))
    from viewer.geometry import vertex_normals
    normals = vertex_normals(body_v, body_f).astype(np.float64)
    on_skin = body_v[idx]
    lifted = on_skin + 0.05 * normals[idx]
    img = viewer.render_mesh(body_v, body_f, points=on_skin, observed=lifted, point_radius=0.01,
                             view="iso", up="y", size=(520, 640))
    viewer.save_image(out / "faust_markers.png", img)
    rep.add_image(out / "faust_markers.png", f"{len(idx)} CMU markers on FAUST tr_reg_000 (red) and "
                                             "5 cm out along the normal (blue), joined by lines")
    metrics["CMU markers"] = int(len(idx))

    # turntable, 8 views
    spin = viewer.turntable(body_v, body_f, n_frames=8, up="y", size=(150, 260), elevation=10)
    tt = viewer.tile_images(spin, cols=8)
    viewer.save_image(out / "faust_turntable.png", tt)
    rep.add_image(out / "faust_turntable.png", "turntable of FAUST tr_reg_000 (6890 vertices), 8 of 360 degrees")

    metrics["total seconds"] = round(time.perf_counter() - t0, 2)
    rep.add_table(metrics, "facts")
    if not args.no_report:
        log.info("wrote %s", rep.write(out))
    for p in sorted(out.glob("*.png")) + sorted(out.glob("*.gif")):
        log.info("%-32s %7.1f KB", p.name, p.stat().st_size / 1024)
    return 0


if __name__ == "__main__":
    sys.exit(main())

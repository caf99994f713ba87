"""``shellfit fit-mocap`` and ``shellfit estimate-shape``."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

__all__ = ["register", "parse_frames", "resolve_markers", "write_mocap_fit"]

log = logging.getLogger(__name__)

_Y_TO_Z = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))


def register(sub) -> None:
    p = sub.add_parser("fit-mocap", help="fit the body model to a C3D marker file (MoSh-style)",
                       description="Fit body shape, marker placement and per-frame pose to C3D markers. "
                                   "Writes params.npz, residuals.csv (mm), meshes/frame_*.ply, markers.npz "
                                   "and summary.json to --out.")
    p.add_argument("file", help="C3D file")
    p.add_argument("--model", default=None,
                   help="body model .npz (default: the bundled low-res Anny body) or a Shell PGA model .npz "
                        "(shellfit build-model --method pga; detected from the file)")
    p.add_argument("--gamma", type=float, default=None, help="Shell PGA fit: marker weight gamma (default 10)")
    p.add_argument("--attach", default=None,
                   help="Shell PGA fit: how markers attach to the model mesh: vertex (nearest vertex), "
                        "surface (closest point, barycentric) or spread=S (closest point, pull spread "
                        "over the 1-rings; default spread=0.5)")
    p.add_argument("--bending", type=float, default=None,
                   help="Shell PGA fit: factor on the bending weight of the per-frame energy (default 10)")
    p.add_argument("--project-every", type=int, default=None,
                   help="Shell PGA fit: project onto the model every n-th frame (default 1)")
    p.add_argument("--model-mesh", default=None,
                   help="Shell PGA fit: the model-resolution mesh of --source-mesh's pose the markers are "
                        "carried to (default: ../faust/low_reg_000.ply from FILE)")
    p.add_argument("--layout", default="auto", choices=["CMU", "MPI", "auto"], help="marker layout")
    p.add_argument("--layout-file", default=None,
                   help="layout JSON on the SMPL topology (default: markers_smpl_topology.json next to FILE)")
    p.add_argument("--source-mesh", default=None,
                   help="SMPL-topology mesh the layout is defined on (default: ../faust/tr_reg_000.ply from FILE)")
    p.add_argument("--frames", default=None, metavar="a:b:step", help="frames to fit (Python slice)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--meshes-every", type=int, default=1, help="write every n-th frame's mesh (0: none)")
    p.add_argument("--window", type=int, default=None, help="stage II frames per window")
    p.add_argument("--shape-frames", type=int, default=None, help="stage I frames (default 12)")
    p.add_argument("--stage1-rounds", type=int, default=None, help="stage I pose/shape alternations (default 5)")
    p.add_argument("--checkpoint", action="store_true", help="checkpoint stage II in --out (resumable)")
    p.add_argument("--report", action="store_true",
                   help="also write an HTML report (viewer, offscreen) with rendered frames to OUT/report/")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_fit_mocap)

    q = sub.add_parser("estimate-shape", help="body shape under clothing from a clothed scan sequence",
                       description="Estimate the naked body shape and per-frame pose from clothed scans "
                                   "(a folder written by data_tools.synthetic.save_clothed_scans: scan_XXX.ply, "
                                   "ground_truth.npz with labels_XXX; body_XXX.ply, if present, is used to "
                                   "report the error). Writes params.npz, meshes/body_XXX.ply, summary.json.")
    q.add_argument("scans", help="scan folder")
    q.add_argument("--model", default=None, help="body model .npz (default: the bundled low-res Anny body)")
    q.add_argument("--frames", default=None, metavar="a:b:step", help="frames to use")
    q.add_argument("--points", type=int, default=None, help="scan points sampled per frame (default 2500)")
    q.add_argument("--shape-frames", type=int, default=None, help="frames in the fusion scan (default 0: all)")
    q.add_argument("--iterations", type=int, default=None,
                   help="LM iterations per alignment level and per tracking pass (default 8 and 15)")
    q.add_argument("--template-rounds", type=int, default=None,
                   help="alternations of the shared clothed template and the all-frames shape fit "
                        "(0: the paper's per-frame fusion scheme; default: the config's)")
    q.add_argument("--joint-iterations", type=int, default=None,
                   help="iterations of the final joint solve of the shape with all poses (with the clothed "
                        "template; 0: none; default: the config's)")
    q.add_argument("--out", required=True, help="output folder")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_estimate_shape)

    from ._cli_pga import register_edit
    register_edit(sub)


def parse_frames(text):
    """``"a:b:step"`` (any part optional) or ``"i"`` -> slice."""
    if text is None:
        return None
    parts = str(text).split(":")
    if len(parts) > 3:
        raise ValueError(f"--frames: expected a:b:step, got {text!r}")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ValueError(f"--frames: expected integers a:b:step, got {text!r}") from None
    if len(vals) == 1:
        return slice(vals[0], vals[0] + 1)
    if len(vals) == 3 and vals[2] is not None and vals[2] <= 0:
        raise ValueError(f"--frames: step must be positive, got {vals[2]}")
    return slice(*vals)


def _load_model(path):
    import torch

    from shellfit.body import BodyModel
    return BodyModel.default(dtype=torch.float64) if path is None else BodyModel.from_file(path, dtype=torch.float64)


def resolve_markers(model, labels, layout="auto", layout_file=None, source_mesh=None, default_model=True):
    """The marker set for a C3D file's labels on ``model``.

    ``CMU`` on the bundled model uses the bundled transferred layout; otherwise the layout JSON
    (SMPL topology) is carried to the model with :func:`shellfit.body.markers.transfer_to_model`
    from ``source_mesh``. ``auto`` picks the layout matching more labels.

    Returns
    -------
    (MarkerSet, str layout name)
    """
    import numpy as np

    from shellfit.body.markers import MarkerSet, load_marker_layout, match_labels, transfer_to_model
    from shellfit.mesh import load_mesh
    layouts = {}
    if layout_file is not None and Path(layout_file).is_file():
        for name in ("CMU", "MPI"):
            try:
                layouts[name] = load_marker_layout(layout_file, name)
            except ValueError:
                pass
    if default_model:
        layouts.setdefault("CMU", None)
    if layout == "auto":
        if not layouts:
            raise FileNotFoundError("--layout auto: no layout file found (give --layout-file)")
        cmu_names = MarkerSet.default_cmu().names if default_model else list(layouts.get("CMU") or [])
        counts = {k: len(match_labels(labels, list(v) if v is not None else cmu_names).marker_index)
                  for k, v in layouts.items()}
        layout = max(counts, key=counts.get)
        log.info("layout auto: %s (matched labels %s)", layout, counts)
    if layout == "CMU" and default_model:
        return MarkerSet.default_cmu(), layout
    if layout not in layouts or layouts[layout] is None:
        raise FileNotFoundError(f"--layout {layout}: layout file not found or without {layout} "
                                f"(give --layout-file)")
    if source_mesh is None or not Path(source_mesh).is_file():
        raise FileNotFoundError(f"--source-mesh: SMPL-topology mesh not found ({source_mesh})")
    v, f = load_mesh(source_mesh)
    ms = MarkerSet.from_layout(layout_file, layout, f)
    up = str(model.meta.get("up_axis", "y")).lower()
    rot = np.asarray(_Y_TO_Z) if up == "z" else None
    return transfer_to_model(ms, v, f, model, rotation=rot), layout


def write_mocap_fit(out, fit, model, meshes_every: int = 1) -> dict:
    """Write a :class:`~shellfit.fitting.mocap.MocapFit`: ``params.npz``, ``residuals.csv`` (mm, empty
    where missing), ``markers.npz``, ``meshes/frame_XXXXX.ply`` and ``summary.json`` (all atomic).

    Returns
    -------
    dict
        The summary.
    """
    import numpy as np
    import torch

    from shellfit.mesh.io import atomic_path, save_mesh
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "params.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, betas=fit.betas.numpy(), shape=fit.shape.numpy(), pose=fit.pose.numpy(),
                     transl=fit.transl.numpy(), frames=fit.frames, offsets=fit.markers.offsets.numpy(),
                     slide=fit.slide.numpy(), marker_names=np.asarray(fit.markers.names))
    with atomic_path(out / "residuals.csv") as tmp:
        with open(tmp, "w") as fh:
            fh.write("frame," + ",".join(fit.markers.names) + "\n")
            for f, row in zip(fit.frames, fit.residuals * 1000.0):
                fh.write(f"{int(f)}," + ",".join("" if np.isnan(x) else f"{x:.3f}" for x in row) + "\n")
    fit.markers.save(out / "markers.npz")
    if meshes_every > 0:
        with torch.no_grad():
            for i in range(0, len(fit.frames), meshes_every):
                v = model(fit.betas, fit.pose[i:i + 1], fit.transl[i:i + 1]).vertices[0]
                save_mesh(out / "meshes" / f"frame_{int(fit.frames[i]):05d}.ply", v, model.faces)
    summary = fit.summary()
    with atomic_path(out / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2))
    return summary


def _fit_mocap(args) -> int:
    if args.model is not None:
        from .pga_mocap import is_stats_model_file
        if is_stats_model_file(args.model):
            from ._cli_pga import fit_mocap_pga
            return fit_mocap_pga(args)
    from data_tools.c3d import read_c3d
    from shellfit.fitting.mocap import MocapConfig, MocapFitter
    t0 = time.perf_counter()
    path = Path(args.file)
    seq = read_c3d(path)
    model = _load_model(args.model)
    layout_file = args.layout_file or path.parent / "markers_smpl_topology.json"
    source = args.source_mesh or path.parent.parent / "faust" / "tr_reg_000.ply"
    markers, layout = resolve_markers(model, seq.labels, args.layout, layout_file, source,
                                      default_model=args.model is None)
    over = {k: v for k, v in (("window", args.window), ("shape_frames", args.shape_frames),
                              ("stage1_rounds", args.stage1_rounds)) if v is not None}
    cfg = MocapConfig(**over)
    ckpt = Path(args.out) / "stage2_checkpoint.pt" if args.checkpoint else None
    fit = MocapFitter(model, markers, cfg).fit(seq.points, seq.labels, frames=parse_frames(args.frames),
                                                checkpoint=ckpt)
    summary = write_mocap_fit(args.out, fit, model, args.meshes_every)
    if args.report:
        from shellfit.fitting.mocap import render_mocap_report
        render_mocap_report(fit, model, Path(args.out) / "report", title=f"{path.name}: body model fit ({layout})")
    summary = {**summary, "layout": layout, "markers": len(fit.markers), "seconds": time.perf_counter() - t0}
    from shellfit.cli import emit
    emit(args, summary, [f"{path.name}: {summary['frames']} frames, layout {layout} ({len(fit.markers)} markers)",
                         f"marker RMS {summary['rms_mm']:.2f} mm, mean {summary['mean_mm']:.2f} mm, "
                         f"max {summary['max_mm']:.1f} mm",
                         f"stage II {summary['fps']:.1f} frames/s, total {summary['seconds']:.1f} s",
                         f"wrote {args.out}"])
    return 0


def _estimate_shape(args) -> int:
    from shellfit.cli import emit
    from shellfit.fitting.clothing import ClothingConfig, estimate_shape_from_folder
    t0 = time.perf_counter()
    model = _load_model(args.model)
    over = {k: v for k, v in (("points", args.points), ("shape_frames", args.shape_frames),
                              ("iterations", args.iterations), ("track_iterations", args.iterations),
                              ("template_rounds", args.template_rounds),
                              ("joint_iterations", args.joint_iterations))
            if v is not None}
    summary = estimate_shape_from_folder(args.scans, args.out, model=model, frames=parse_frames(args.frames),
                                         config=ClothingConfig(**over))
    summary["seconds"] = time.perf_counter() - t0
    lines = [f"{summary['frames']} frames, {summary['seconds_per_frame']:.1f} s per frame"]
    if "rms_mm" in summary:
        lines.append(f"RMS point-to-surface error to the true body: {summary['rms_mm']:.2f} mm")
    lines.append(f"wrote {args.out}")
    emit(args, summary, lines)
    return 0

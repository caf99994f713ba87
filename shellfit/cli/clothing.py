"""``shellfit estimate-shape``: body shape under clothing from a clothed scan sequence."""
from __future__ import annotations

import time
from pathlib import Path

from .common import CLIError, add_command, frames_type, log_progress, nonneg_int, out_dir, parse_frames, positive_int, ready

__all__ = ["register", "scan_paths"]


def _previous(folder: Path) -> bool:
    return (folder / "summary.json").is_file() and (folder / "params.npz").is_file()


def register(sub) -> None:
    q = add_command(sub, "estimate-shape", inputs=("scans", "model", "labels", "truth"),
                    help="body shape under clothing from raw clothed scans",
                    description="Estimate the naked body shape and per-frame pose from a sequence of clothed scans: "
                                "PLY/OBJ meshes or point clouds of any size, with holes, any winding, no normals and "
                                "any vertex order, no labels. The skin/cloth split of every scan point is estimated "
                                "with the fit. SCANS is a folder (its .ply/.obj files in natural order; scan_*.ply "
                                "only, if there are such) or a list of files. Writes shape.ply (naked body, zero "
                                "pose), meshes/body_XXX.ply, params.npz, labels_XXX.npy (0 skin, 1 cloth), "
                                "summary.json and report.html.")
    q.add_argument("scans", nargs="+", help="scan folder or scan files")
    q.add_argument("--units", choices=["m", "cm", "mm"], default=None,
                   help="units of the scans (default: detected from their size, with a warning)")
    q.add_argument("--model", default=None, help="body model .npz (default: the bundled low-res Anny body)")
    q.add_argument("--labels", default=None, metavar="NPZ",
                   help="known skin/cloth labels labels_XXX (0 skin, 1 cloth; experiments only: a generator's "
                        "ground_truth.npz); default: estimated")
    q.add_argument("--truth", default=None, metavar="NPZ",
                   help="ground truth (data_tools.clothed_scans ground_truth.npz): adds two-sided rest-shape "
                        "and posed errors and the segmentation accuracy to the summary")
    q.add_argument("--frames", type=frames_type, default=None, metavar="a:b:step",
                   help="frames to use (Python slice; negative values count from the end)")
    q.add_argument("--points", type=positive_int, default=None, help="scan points sampled per frame (default 2500)")
    q.add_argument("--shape-frames", type=nonneg_int, default=None, help="frames in the fusion scan (default 0: all)")
    q.add_argument("--iterations", type=positive_int, default=None,
                   help="LM iterations per alignment level and per tracking pass (default 8 and 15)")
    q.add_argument("--template-rounds", type=nonneg_int, default=None,
                   help="alternations of the shared clothed template and the all-frames shape fit "
                        "(0: the paper's per-frame fusion scheme; default: the config's)")
    q.add_argument("--joint-iterations", type=nonneg_int, default=None,
                   help="iterations of the final joint solve of the shape with all poses (with the clothed "
                        "template; 0: none; default: the config's)")
    q.add_argument("--out", required=True,
                   help="output folder (absent, empty or a previous estimate-shape output, unless --overwrite)")
    q.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    q.add_argument("--no-report", action="store_true", help="skip report.html and its pictures")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_estimate_shape)


def scan_paths(scans, frames=None):
    """The selected scan files and their frame numbers: ``scans`` is one folder (``scan_*.ply`` if it
    holds such files, else every ``.ply``/``.obj`` in natural order) or a list of files."""
    from shellfit.fitting.scans import scan_files

    try:
        if len(scans) == 1 and Path(scans[0]).is_dir():
            folder = Path(scans[0])
            legacy = sorted(folder.glob("scan_*.ply"))
            files = legacy if legacy else scan_files(folder)
        else:
            files = scan_files(scans)
    except ValueError as exc:
        raise CLIError(str(exc).replace("paths_or_folder: ", "")) from None
    idx = list(range(len(files)))
    if frames is not None:
        idx = idx[frames]
    if not idx:
        raise CLIError(f"--frames selects none of the {len(files)} scans")
    return [files[i] for i in idx], idx


def _estimate_shape(args) -> int:
    dest = out_dir(args, "estimate-shape", legacy=_previous)
    frames = parse_frames(args.frames)
    ready(args)

    from shellfit.fitting.clothing import ClothingConfig, estimate_shape_from_scans, read_frame_labels, read_truth
    from shellfit.fitting.scans import load_scans
    from shellfit.io.files import staged_dir, write_json

    from .body import load_body_model
    from .common import emit

    t0 = time.perf_counter()
    over = {k: v for k, v in (("points", args.points), ("shape_frames", args.shape_frames),
                              ("iterations", args.iterations), ("track_iterations", args.iterations),
                              ("template_rounds", args.template_rounds),
                              ("joint_iterations", args.joint_iterations))
            if v is not None}
    config = ClothingConfig.from_flat(**over)
    files, idx = scan_paths(args.scans, frames)
    try:   # everything read and checked before any work
        scans = load_scans(files, units=args.units)
        labels = None if args.labels is None else read_frame_labels(args.labels, idx, [s.num_points for s in scans])
        truth = None if args.truth is None else read_truth(args.truth)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    model = load_body_model(args.model)
    with log_progress(args, "estimate-shape"), staged_dir(dest) as tmp:
        summary = estimate_shape_from_scans(scans, tmp, model=model, indices=idx, config=config, labels=labels,
                                            truth=truth, report=not args.no_report)
        summary = {"command": "estimate-shape", "scans": [str(f) for f in files], "units": scans[0].units,
                   **summary, "seconds": time.perf_counter() - t0}
        write_json(tmp / "summary.json", summary)  # strict: refuses NaN (the folder is then discarded)
    lines = [f"{summary['frames']} frames, {summary['seconds_per_frame']:.1f} s per frame, labels {summary['labels']}"]
    if "rest_shape_rms_mm" in summary:
        lines.append(f"rest-shape error (two-sided RMS) to the true body: {summary['rest_shape_rms_mm']:.2f} mm")
    lines.append(f"wrote {dest}")
    emit(args, summary, lines)
    return 0

"""``shellfit estimate-shape``: body shape under clothing from a clothed scan sequence."""
from __future__ import annotations

import time
from pathlib import Path

from .common import CLIError, add_command, frames_type, log_progress, nonneg_int, out_dir, parse_frames, positive_int, ready

__all__ = ["register", "check_scan_folder"]


def _previous(folder: Path) -> bool:
    return (folder / "summary.json").is_file() and (folder / "params.npz").is_file()


def register(sub) -> None:
    q = add_command(sub, "estimate-shape", inputs=("scans", "model"), help="body shape under clothing from a clothed scan sequence",
                    description="Estimate the naked body shape and per-frame pose from clothed scans "
                                "(a folder written by data_tools.synthetic.save_clothed_scans: scan_XXX.ply, "
                                "ground_truth.npz with labels_XXX; body_XXX.ply, if present, is used to "
                                "report the error). Writes params.npz, meshes/body_XXX.ply, summary.json.")
    q.add_argument("scans", help="scan folder")
    q.add_argument("--model", default=None, help="body model .npz (default: the bundled low-res Anny body)")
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
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_estimate_shape)


def check_scan_folder(folder, frames=None) -> int:
    """Check a scan folder before any work (:func:`shellfit.fitting.load_scan_folder` validates every
    selected scan and names the bad file). Returns the number of selected frames."""
    from shellfit.fitting import load_scan_folder

    try:
        points, _, _, _ = load_scan_folder(folder, frames)
    except (ValueError, IndexError) as exc:
        raise CLIError(str(exc)) from None
    return len(points)


def _estimate_shape(args) -> int:
    dest = out_dir(args, "estimate-shape", legacy=_previous)
    frames = parse_frames(args.frames)
    ready(args)

    from shellfit.fitting import ClothingConfig, estimate_shape_from_folder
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
    check_scan_folder(args.scans, frames)
    model = load_body_model(args.model)
    with log_progress(args, "estimate-shape"), staged_dir(dest) as tmp:
        summary = estimate_shape_from_folder(args.scans, tmp, model=model, frames=frames, config=config)
        summary = {"command": "estimate-shape", "scans": str(args.scans), **summary,
                   "seconds": time.perf_counter() - t0}
        write_json(tmp / "summary.json", summary)  # strict: refuses NaN (the folder is then discarded)
    lines = [f"{summary['frames']} frames, {summary['seconds_per_frame']:.1f} s per frame"]
    if "rms_mm" in summary:
        lines.append(f"RMS point-to-surface error to the true body: {summary['rms_mm']:.2f} mm")
    lines.append(f"wrote {dest}")
    emit(args, summary, lines)
    return 0

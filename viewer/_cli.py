"""Subcommands ``render``, ``grid`` and ``report`` for ``shellfit`` and ``python -m viewer``.

Handlers import the renderer lazily so that ``--help`` stays fast. Bad input raises ValueError or
FileNotFoundError; ``shellfit``'s main (or :func:`main` here) turns it into one line and exit 2.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from shellfit.cli.common import finite as _finite, positive as _positive, positive_int as _positive_int

__all__ = ["register", "main", "build_parser"]


def _size(text: str) -> tuple[int, int]:
    try:
        parts = [int(p) for p in str(text).lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be N or WxH, got {text!r}") from None
    if len(parts) in (1, 2) and min(parts) >= 1:
        return (parts[0], parts[0]) if len(parts) == 1 else (parts[0], parts[1])
    raise argparse.ArgumentTypeError(f"size must be N or WxH with positive integers, got {text!r}")


def _view(text: str):
    """A view name, or 'x,y,z' for a direction from the object to the camera."""
    if "," in text:
        try:
            vec = tuple(_finite(p) for p in text.split(","))
        except (ValueError, argparse.ArgumentTypeError):
            raise argparse.ArgumentTypeError(f"view vector must be x,y,z finite numbers, got {text!r}") from None
        if len(vec) != 3:
            raise argparse.ArgumentTypeError(f"view vector must have 3 numbers, got {text!r}")
        return vec
    return text


def _emit(args, payload: dict, line: str) -> None:
    print(json.dumps(payload, indent=2) if getattr(args, "json", False) else line)


def _load_array(path: str, name: str):
    import numpy as np
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{name} file not found: {p}")
    try:
        return np.load(p) if p.suffix == ".npy" else np.loadtxt(p, delimiter="," if p.suffix == ".csv" else None)
    except (OSError, ValueError) as exc:
        raise ValueError(f"could not read {name} from {p}: {exc}") from exc


def _add_camera_args(p) -> None:
    p.add_argument("--view", type=_view, default="front",
                   help="front, back, left, right, top, bottom, iso (default front), or x,y,z towards the camera")
    p.add_argument("--up", default="y", choices=["y", "z", "x", "-y", "-z", "-x"],
                   help="world up axis: y (FAUST, default) or z (anny); x, -x, -y, -z for other data")
    p.add_argument("--azimuth", type=_finite, default=0.0, help="extra turn about the up axis, degrees")
    p.add_argument("--elevation", type=_finite, default=0.0, help="extra camera elevation, degrees")
    p.add_argument("--shading", default="smooth", choices=["smooth", "faceted", "none"])
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def _cmd_render(args) -> int:
    import numpy as np

    from .api import animate, load_mesh_file, render_mesh, save_image, turntable
    verts, faces = load_mesh_file(args.mesh)
    extra = {}
    if args.scalars:
        sc = np.asarray(_load_array(args.scalars, "scalars"), dtype=float).reshape(-1)
        if sc.shape[0] != len(verts):
            raise ValueError(f"--scalars must have one value per vertex ({len(verts)}), got {sc.shape[0]}")
        extra.update(scalars=sc, cmap=args.cmap, vmin=args.vmin, vmax=args.vmax,
                     colorbar_label=args.label)
    if args.points:
        extra["points"] = np.asarray(_load_array(args.points, "points"), dtype=float).reshape(-1, 3)
    if args.observed:
        if not args.points:
            raise ValueError("--observed needs --points (the model markers it is matched to)")
        extra["observed"] = np.asarray(_load_array(args.observed, "observed"), dtype=float).reshape(-1, 3)
    out = Path(args.out)
    if out.suffix.lower() in (".gif", ".mp4"):
        geometry = {k: v for k, v in extra.items() if k != "colorbar_label"}  # no colour bar on turntables
        frames = turntable(verts, faces, args.frames, view=args.view, up=args.up, size=args.size,
                           shading=args.shading, elevation=args.elevation or 10.0, **geometry)
        animate(frames, out, fps=args.fps)
        _emit(args, {"out": str(out), "frames": len(frames), "width": args.size[0], "height": args.size[1]},
              f"wrote {out} ({len(frames)} frames)")
        return 0
    img = render_mesh(verts, faces, view=args.view, up=args.up, size=args.size, azimuth=args.azimuth,
                      elevation=args.elevation, shading=args.shading, **extra)
    save_image(out, img)
    _emit(args, {"out": str(out), "width": int(img.shape[1]), "height": int(img.shape[0]),
                 "vertices": int(len(verts)), "faces": int(len(faces))},
          f"wrote {out} ({img.shape[1]}x{img.shape[0]})")
    return 0


def _cmd_grid(args) -> int:
    from .api import load_mesh_file, render_grid, save_image
    meshes = [load_mesh_file(m) for m in args.meshes]
    labels = None
    if args.labels:
        labels = [s.strip() for s in args.labels.split(",")]
        if len(labels) != len(meshes):
            raise ValueError(f"--labels must have one entry per mesh ({len(meshes)}), got {len(labels)}")
    elif not args.no_labels:
        labels = [Path(m).stem for m in args.meshes]
    if args.cols < 1:
        raise ValueError(f"--cols must be >= 1, got {args.cols}")
    img = render_grid(meshes, args.cols, labels, cell_size=args.cell_size, view=args.view, up=args.up,
                      azimuth=args.azimuth, elevation=args.elevation, shading=args.shading,
                      shared_camera=not args.separate_cameras)
    save_image(args.out, img)
    _emit(args, {"out": str(args.out), "width": int(img.shape[1]), "height": int(img.shape[0]),
                 "meshes": len(meshes)}, f"wrote {args.out} ({img.shape[1]}x{img.shape[0]}, {len(meshes)} meshes)")
    return 0


def _cmd_report(args) -> int:
    from .report import build_report
    out = build_report(args.results_dir, title=args.title)
    _emit(args, {"out": str(out)}, f"wrote {out}")
    return 0


def register(sub) -> None:
    """Add ``render``, ``grid`` and ``report`` to an argparse subparsers object."""
    p = sub.add_parser("render", help="render a mesh (optionally a scalar field or markers) to PNG, GIF or MP4",
                       description="Render MESH offscreen. With --out ending in .gif/.mp4 a turntable is written.")
    p.add_argument("mesh", help="mesh file (PLY/OBJ/OFF...), read without reordering vertices")
    p.add_argument("--scalars", help="per-vertex values (.npy, .txt or .csv) shown as a colour map")
    p.add_argument("--cmap", default="viridis", help="matplotlib colour map (default viridis)")
    p.add_argument("--vmin", type=_finite, default=None)
    p.add_argument("--vmax", type=_finite, default=None)
    p.add_argument("--label", default=None, help="colour bar title")
    p.add_argument("--points", help="(N, 3) marker positions (.npy/.txt/.csv) drawn as spheres")
    p.add_argument("--observed", help="(N, 3) observed markers matched to --points, joined by lines")
    p.add_argument("--size", type=_size, default=(800, 800), help="N or WxH pixels (default 800)")
    p.add_argument("--frames", type=_positive_int, default=36, help="turntable frames for .gif/.mp4 output")
    p.add_argument("--fps", type=_positive, default=15.0, help="frames per second for .gif/.mp4")
    p.add_argument("--out", required=True, help="output .png/.jpg, or .gif/.mp4 for a turntable")
    _add_camera_args(p)
    p.set_defaults(func=_cmd_render)

    g = sub.add_parser("grid", help="render several meshes side by side with one camera",
                       description="Render meshes in a grid (row by row) with one shared camera.")
    g.add_argument("meshes", nargs="+", help="mesh files")
    g.add_argument("--cols", type=_positive_int, default=4, help="meshes per row (default 4)")
    g.add_argument("--labels", help="comma-separated captions (default: file names)")
    g.add_argument("--no-labels", action="store_true", help="no captions")
    g.add_argument("--cell-size", type=_size, default=(320, 320), help="N or WxH pixels per cell")
    g.add_argument("--separate-cameras", action="store_true", help="frame each mesh on its own")
    g.add_argument("--out", required=True, help="output .png")
    _add_camera_args(g)
    g.set_defaults(func=_cmd_grid)

    r = sub.add_parser("report", help="build RESULTS_DIR/report.html from its PNG, JSON and CSV files",
                       description="Collect the *.png, *.json and *.csv files of a results folder into report.html.")
    r.add_argument("results_dir", help="folder written by an experiment")
    r.add_argument("--title", default=None, help="page title (default: the folder name)")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.set_defaults(func=_cmd_report)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m viewer", description="Offscreen rendering and reports.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m viewer``; errors become one line on stderr and exit code 2."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING - 10 * min(args.verbose, 2),
                        format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError, OSError, KeyError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"viewer {args.command}: error: {msg}", file=sys.stderr)
        return 2

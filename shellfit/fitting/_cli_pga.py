"""Command handlers for Shell PGA mocap fitting (``shellfit fit-mocap --model pga.npz``) and
model-constrained editing (``shellfit edit``); registered from :mod:`shellfit.fitting._cli`."""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path

__all__ = ["register_edit", "fit_mocap_pga_command", "edit_command", "resolve_pga_markers"]

log = logging.getLogger(__name__)


def register_edit(sub) -> None:
    p = sub.add_parser("edit", help="model-constrained mesh editing with a Shell PGA model",
                       description="Find the shape of a Shell PGA model (submanifold weights and rigid motion) "
                                   "nearest to the handle targets, then the least-elastic-energy correction "
                                   "W[s_model, s] meeting them exactly (default) or softly (--soft W). "
                                   'Handles JSON: {"indices": [i, ...], "targets": [[x, y, z], ...]} '
                                   "(0-based vertices of the model, model units).")
    p.add_argument("model", help="Shell PGA model .npz (shellfit stats build --method pga)")
    p.add_argument("--handles", required=True, help="handles JSON file")
    p.add_argument("--out", required=True, help="output mesh (.ply)")
    p.add_argument("--soft", type=float, default=None, metavar="W", help="soft constraints with weight W")
    p.add_argument("--modes", type=int, default=None, help="submanifold modes J (default: the model's)")
    p.add_argument("--fit-iters", type=int, default=2, help="model-space fit iterations (default 2)")
    p.add_argument("--model-out", default=None, help="also write the model-space shape (.ply)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=edit_command)


def _load_pga(path):
    from shellfit.stats import load_model

    model = load_model(path)
    if model.kind != "pga":
        raise ValueError(f"{path}: holds a {model.kind!r} model; editing needs a Shell PGA model ('pga')")
    return model


def edit_command(args) -> int:
    from shellfit.cli import CLIError, emit
    from shellfit.mesh import save_mesh

    from .edit import ModelEditor, load_handles, validate_handles

    out = Path(args.out)
    if out.suffix.lower() not in (".ply", ".obj", ".off", ".stl"):
        raise CLIError(f"--out: expected a mesh file (.ply, .obj, .off, .stl), got {out.name}")
    if args.soft is not None and not args.soft > 0:
        raise CLIError(f"--soft: expected a positive weight, got {args.soft}")
    model = _load_pga(args.model)
    idx, tg = load_handles(args.handles)
    validate_handles(idx, tg, int(model.mean.shape[0]))
    editor = ModelEditor(model, args.modes, fit_iters=args.fit_iters)
    mode = "hard" if args.soft is None else "soft"
    res = editor.edit(idx, tg, mode=mode, weight=args.soft if args.soft is not None else 1.0)
    save_mesh(out, res.verts, model.faces)
    if args.model_out:
        save_mesh(args.model_out, res.model_verts, model.faces)
    summary = {**res.summary(), "handles": len(idx), "out": str(out)}
    emit(args, summary, [f"{mode} edit with {len(idx)} handles: max handle error {res.handle_error:.3g} "
                         f"(model space {res.model_handle_error:.3g}), W[model, edit] = {res.energy:.4g}",
                         f"{res.seconds:.2f} s (model fit {res.timings['model_fit']:.2f} s, "
                         f"correction {res.timings['correction']:.2f} s)", f"wrote {out}"])
    return 0


def parse_attach(text: str):
    """``--attach`` value: ``vertex`` (None), ``surface`` (0.0) or ``spread=S`` (S >= 0)."""
    if text == "vertex":
        return None
    if text == "surface":
        return 0.0
    if text.startswith("spread="):
        try:
            s = float(text[len("spread="):])
        except ValueError:
            s = float("nan")
        if s >= 0:
            return s
    raise ValueError(f"--attach: expected vertex, surface or spread=S with S >= 0, got {text!r}")


def resolve_pga_markers(labels, layout, layout_file, source_mesh, model_mesh, spread=None):
    """Marker names and model attachments for a C3D file: the layout JSON (on the 6890-vertex
    topology of ``source_mesh``) carried to ``model_mesh`` (the same body and pose at the model's
    resolution) by nearest vertex (``spread=None``) or to the closest surface point
    (``spread >= 0``, see :func:`carry_marker_points`).

    Returns
    -------
    (names, vertices (M,) or (M, K), weights None or (M, K), carried distances (M,), layout name)
    """
    from shellfit.body.markers import load_marker_layout, match_labels
    from shellfit.mesh import load_mesh

    from .pga_mocap import carry_marker_points, carry_marker_vertices

    if layout_file is None or not Path(layout_file).is_file():
        raise FileNotFoundError(f"--layout-file: marker layout file not found ({layout_file})")
    layouts = {}
    for name in ("CMU", "MPI"):
        try:
            layouts[name] = load_marker_layout(layout_file, name)
        except ValueError:
            pass
    if layout == "auto":
        if not layouts:
            raise ValueError(f"--layout-file: {layout_file} has no CMU or MPI layout")
        counts = {k: len(match_labels(labels, list(v)).marker_index) for k, v in layouts.items()}
        layout = max(counts, key=counts.get)
        log.info("layout auto: %s (matched labels %s)", layout, counts)
    if layout not in layouts:
        raise ValueError(f"--layout {layout}: not in {layout_file}")
    for opt, p in (("--source-mesh", source_mesh), ("--model-mesh", model_mesh)):
        if p is None or not Path(p).is_file():
            raise FileNotFoundError(f"{opt}: mesh not found ({p})")
    src, _ = load_mesh(source_mesh)
    dst, dst_faces = load_mesh(model_mesh)
    if spread is None:
        names, verts, dist = carry_marker_vertices(layouts[layout], src, dst)
        return names, verts, None, dist, layout
    names, verts, weights, dist = carry_marker_points(layouts[layout], src, dst, dst_faces, spread=spread)
    return names, verts, weights, dist, layout


def fit_mocap_pga(args) -> int:
    """``shellfit fit-mocap FILE --model pga.npz``: Shell PGA fit (see :mod:`shellfit.fitting.pga_mocap`)."""
    from data_tools.c3d import read_c3d
    from shellfit.cli import emit

    from ._cli import parse_frames
    from .pga_mocap import PGAMocapConfig, PGAMocapFitter, write_pga_mocap_fit

    t0 = time.perf_counter()
    path = Path(args.file)
    seq = read_c3d(path)
    model = _load_pga(args.model)
    layout_file = args.layout_file or path.parent / "markers_smpl_topology.json"
    source = args.source_mesh or path.parent.parent / "faust" / "tr_reg_000.ply"
    target = getattr(args, "model_mesh", None) or path.parent.parent / "faust" / "low_reg_000.ply"
    spread = parse_attach(getattr(args, "attach", None) or "spread=0.5")
    names, verts, weights, dist, layout = resolve_pga_markers(seq.labels, args.layout, layout_file, source,
                                                              target, spread)
    over = {k: v for k, v in (("gamma", args.gamma), ("bending_scale", getattr(args, "bending", None)),
                                    ("project_every", getattr(args, "project_every", None)))
            if v is not None}
    fitter = PGAMocapFitter(model, names, verts, PGAMocapConfig(**over), weights=weights)
    fit = fitter.fit(seq.points, seq.labels, frames=parse_frames(args.frames))
    extra = {"layout": layout, "model": "pga", "gamma": fitter.config.gamma,
             "attach": getattr(args, "attach", None) or "spread=0.5",
             "carried_mean_mm": float(dist.mean() * 1000), "carried_max_mm": float(dist.max() * 1000)}
    summary = write_pga_mocap_fit(args.out, fit, args.meshes_every, extra)
    summary["seconds"] = time.perf_counter() - t0
    summary["fit_seconds"] = fit.seconds
    from shellfit.mesh.io import atomic_path

    with atomic_path(Path(args.out) / "summary.json") as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2))
    emit(args, {k: v for k, v in summary.items() if k != "per_frame_rms_mm"},
         [f"{path.name}: {summary['frames']} frames, layout {layout} ({summary['markers']} markers), Shell PGA model",
          f"marker RMS {summary['rms_mm']:.2f} mm, mean {summary['mean_mm']:.2f} mm, max {summary['max_mm']:.1f} mm",
          f"{summary['fps']:.2f} frames/s after the first frame, total {summary['seconds']:.1f} s",
          f"wrote {args.out}"])
    return 0


fit_mocap_pga_command = fit_mocap_pga

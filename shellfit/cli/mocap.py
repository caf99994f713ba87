"""``shellfit fit-mocap``: the body model (MoSh-style) or a Shell PGA model fitted to C3D markers.

Public helpers used by the experiments: :func:`resolve_markers`, :func:`write_mocap_fit`,
:func:`parse_attach`, :func:`resolve_pga_markers` (re-exported by :mod:`shellfit.cli`).
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

from .common import (CLIError, add_command, frames_type, log_progress, nonneg, nonneg_int, out_dir, parse_frames,
                     positive, positive_int, progress_enabled, ready)

__all__ = ["register", "resolve_markers", "write_mocap_fit", "parse_attach", "resolve_pga_markers"]

log = logging.getLogger(__name__)

_Y_TO_Z = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
CHECKPOINT = "stage2_checkpoint.pt"


def _previous_fit(folder: Path) -> bool:
    """A fit-mocap output written before summaries named their command, or an interrupted
    ``--checkpoint`` run (only its checkpoint)."""
    names = {p.name for p in folder.iterdir()}
    return {"summary.json", "params.npz", "residuals.csv"} <= names or names == {CHECKPOINT}


def register(sub) -> None:
    p = add_command(sub, "fit-mocap", imports=("torch", "trimesh", "ezc3d"),
                    inputs=("file", "model", "layout_file", "source_mesh", "model_mesh"),
                    help="fit the body model to a C3D marker file (MoSh-style)",
                    description="Fit body shape, marker placement and per-frame pose to C3D markers. "
                                "Writes params.npz, fit.npz (AMASS layout), residuals.csv (mm), meshes/frame_*.ply, "
                                "markers.npz and summary.json to --out (as a whole: a temporary sibling folder swapped in).")
    p.add_argument("file", help="C3D file")
    p.add_argument("--model", default=None,
                   help="body model .npz (default: the bundled low-res Anny body) or a Shell PGA model .npz "
                        "(shellfit build-model --method pga; detected from the file)")
    p.add_argument("--gamma", type=positive, default=None, help="Shell PGA fit: marker weight gamma (default 10)")
    p.add_argument("--attach", default=None,
                   help="Shell PGA fit: how markers attach to the model mesh: vertex (nearest vertex), "
                        "surface (closest point, barycentric) or spread=S (closest point, pull spread "
                        "over the 1-rings; default spread=0.5)")
    p.add_argument("--bending", type=nonneg, default=None,
                   help="Shell PGA fit: factor on the bending weight of the per-frame energy (default 10)")
    p.add_argument("--project-every", type=positive_int, default=None,
                   help="Shell PGA fit: project onto the model every n-th frame (default 1)")
    p.add_argument("--model-mesh", default=None,
                   help="Shell PGA fit: the model-resolution mesh of --source-mesh's pose the markers are "
                        "carried to (default: ../faust/low_reg_000.ply from FILE)")
    p.add_argument("--layout", default="auto", choices=["CMU", "MPI", "auto"], help="marker layout")
    p.add_argument("--layout-file", default=None,
                   help="layout JSON on the SMPL topology (default: markers_smpl_topology.json next to FILE)")
    p.add_argument("--source-mesh", default=None,
                   help="SMPL-topology mesh the layout is defined on (default: ../faust/tr_reg_000.ply from FILE)")
    p.add_argument("--frames", type=frames_type, default=None, metavar="a:b:step",
                   help="frames to fit (Python slice; negative values count from the end, e.g. --frames -100:)")
    p.add_argument("--out", required=True,
                   help="output folder (absent, empty or a previous fit-mocap output, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    p.add_argument("--meshes-every", type=nonneg_int, default=1, help="write every n-th frame's mesh (0: none)")
    p.add_argument("--window", type=positive_int, default=None, help="stage II frames per window")
    p.add_argument("--shape-frames", type=positive_int, default=None, help="stage I frames (default 12)")
    p.add_argument("--stage1-rounds", type=positive_int, default=None,
                   help="stage I pose/shape alternations (default 5)")
    p.add_argument("--holdout-markers", default=None, metavar="A,B,...",
                   help="held-out markers (layout names): placed by stage I, not fitted by stage II, scored "
                        "(holdout_rms_mm, holdout_mean_mm, holdout_per_marker_mm in the summary)")
    p.add_argument("--holdout", type=positive_int, default=None, metavar="K",
                   help="hold out K markers spread over the body (seeded farthest-point rule, --holdout-seed)")
    p.add_argument("--holdout-seed", type=nonneg_int, default=0, help="seed of --holdout (default 0)")
    p.add_argument("--holdout-frames", type=nonneg_int, default=0, metavar="N",
                   help="every N-th frame (N >= 2) is not fitted: its pose is interpolated (slerp) and its "
                        "markers scored (holdout_frames_rms_mm)")
    p.add_argument("--pose-prior", default=None, metavar="FILE[,FILE...]",
                   help="stage II Gaussian pose prior: a prior file (GaussianPosePrior.save) or the params.npz "
                        "of earlier fit-mocap runs of OTHER sequences, from whose poses it is learned")
    p.add_argument("--subject-prior", type=nonneg, default=None, metavar="W",
                   help="stage II weight of the Gaussian prior of the sequence's own anchor poses "
                        "(MocapConfig.subject_prior, default 0.2; 0: off)")
    p.add_argument("--checkpoint", action="store_true",
                   help=f"checkpoint stage II in OUT/{CHECKPOINT}; run again after an interrupt to resume")
    p.add_argument("--report", action="store_true",
                   help="also write an HTML report (viewer, offscreen) with rendered frames to OUT/report/")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_fit_mocap)


# ---------------------------------------------------------------- public helpers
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
        counts = {k: len(match_labels(labels, list(v) if v is not None else cmu_names, report=False).marker_index)
                  for k, v in layouts.items()}                   # silent probes: the fit reports unknown labels once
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


def write_mocap_fit(out, fit, model, meshes_every: int = 1, extra: dict | None = None,
                    mocap_framerate: float | None = None) -> dict:
    """Write a :class:`~shellfit.fitting.MocapFit` into the folder ``out``: ``params.npz``,
    ``residuals.csv`` (mm, empty where missing), ``markers.npz``, ``meshes/frame_XXXXX.ply``,
    ``summary.json`` (strict JSON: a NaN summary is refused; all files atomic) and, with a frame
    rate, ``fit.npz`` in the AMASS layout (:meth:`MocapFit.save`, read back by ``MocapFit.load``).

    Returns
    -------
    dict
        The summary (plus ``extra``).
    """
    import numpy as np
    import torch

    from shellfit.io.files import atomic_path, dumps_json, write_json
    from shellfit.mesh.io import save_mesh

    summary = {**fit.summary(), **(extra or {})}
    dumps_json(summary)  # strict JSON: raises (naming the key) on NaN before anything is written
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
    if mocap_framerate is not None and np.isfinite(mocap_framerate) and mocap_framerate > 0:
        name = getattr(model, "meta", {}).get("name", "") if isinstance(getattr(model, "meta", None), dict) else ""
        fit.save(out / "fit.npz", mocap_framerate=float(mocap_framerate), surface_model_type=str(name))
    if meshes_every > 0:
        with torch.no_grad():
            for i in range(0, len(fit.frames), meshes_every):
                v = model(fit.betas, fit.pose[i:i + 1], fit.transl[i:i + 1]).vertices[0]
                save_mesh(out / "meshes" / f"frame_{int(fit.frames[i]):05d}.ply", v, model.faces)
    write_json(out / "summary.json", summary)
    return summary


def parse_attach(text: str):
    """``--attach`` value: ``vertex`` (None), ``surface`` (0.0) or ``spread=S`` (S >= 0).

    Examples
    --------
    >>> parse_attach("vertex") is None, parse_attach("surface"), parse_attach("spread=0.5")
    (True, 0.0, 0.5)
    """
    import math

    if text == "vertex":
        return None
    if text == "surface":
        return 0.0
    if text.startswith("spread="):
        try:
            s = float(text[len("spread="):])
        except ValueError:
            s = float("nan")
        if math.isfinite(s) and s >= 0:
            return s
    raise ValueError(f"--attach: expected vertex, surface or spread=S with finite S >= 0, got {text!r}")


def resolve_pga_markers(labels, layout, layout_file, source_mesh, model_mesh, spread=None, num_verts=None):
    """Marker names and model attachments for a C3D file: the layout JSON (on the 6890-vertex
    topology of ``source_mesh``) carried to ``model_mesh`` (the same body and pose at the model's
    resolution, ``num_verts`` vertices when given) by nearest vertex (``spread=None``) or to the
    closest surface point (``spread >= 0``, see :func:`shellfit.fitting.shape_space.markers.carry_marker_points`).

    Returns
    -------
    (names, vertices (M,) or (M, K), weights None or (M, K), carried distances (M,), layout name)
    """
    from shellfit.body.markers import load_marker_layout, match_labels
    from shellfit.fitting.shape_space import carry_marker_points, carry_marker_vertices
    from shellfit.mesh import load_mesh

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
    if num_verts is not None and dst.shape[0] != num_verts:
        raise ValueError(f"--model-mesh {model_mesh}: has {dst.shape[0]} vertices, the model has {num_verts} "
                         f"(expected the model's mesh, in the pose of --source-mesh)")
    if spread is None:
        names, verts, dist = carry_marker_vertices(layouts[layout], src, dst)
        return names, verts, None, dist, layout
    names, verts, weights, dist = carry_marker_points(layouts[layout], src, dst, dst_faces, spread=spread)
    return names, verts, weights, dist, layout


# ---------------------------------------------------------------- the command
class _OnceFilter(logging.Filter):
    """Drops the library's per-call "unknown marker labels" lines (reported once by :func:`_report_unknown`)."""

    def filter(self, record):
        return not str(record.msg).startswith("unknown marker labels")


def _report_unknown(labels, names, path) -> None:
    from shellfit.body.markers import match_labels

    unknown = match_labels(labels, list(names)).unknown
    if unknown:
        show = ", ".join(unknown[:6]) + (", ..." if len(unknown) > 6 else "")
        log.info("%s: %d of %d labels match no marker of the layout (%s)", path.name, len(unknown), len(labels), show)


def check_mocap_frames(seq, frames, path) -> list:
    """Refuse (before any work) a sequence whose selected frames hold no marker: an all-NaN file,
    an empty ``--frames`` selection, or selected frames where every marker is missing.

    Returns the selected frame indices.
    """
    import numpy as np

    T = seq.num_frames
    idx = list(range(T))[frames] if frames is not None else list(range(T))
    if T == 0:
        raise CLIError(f"{path}: holds no frames")
    visible = (~np.isnan(seq.points).any(-1)).sum(-1)          # (T,)
    if not visible.any():
        raise CLIError(f"{path}: every marker is missing in every frame (all NaN); nothing to fit")
    if not idx:
        raise CLIError(f"--frames selects no frame of {path} ({T} frames)")
    empty = [i for i in idx if visible[i] == 0]
    if empty:
        show = ", ".join(str(i) for i in empty[:8]) + (" ..." if len(empty) > 8 else "")
        raise CLIError(f"{path}: {len(empty)} of the {len(idx)} selected frames have no visible marker "
                       f"(frames {show}); choose --frames without them")
    return idx


def read_pose_prior_files(text: str) -> list:
    """``--pose-prior`` files, read and checked before any work: a list of
    :class:`~shellfit.fitting.mocap.GaussianPosePrior` (one prior file) or of pose arrays ``(N, J, 3)``
    (``params.npz`` of earlier fits)."""
    import numpy as np

    from shellfit.fitting.mocap import GaussianPosePrior

    paths = [Path(t.strip()) for t in text.split(",") if t.strip()]
    if not paths:
        raise CLIError("--pose-prior: expected FILE[,FILE...]")
    parts = []
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"--pose-prior: file not found: {p}")
        try:
            with np.load(p) as z:
                keys = set(z.files)
                pose = z["pose"] if "pose" in keys else None
        except (OSError, ValueError) as e:
            raise CLIError(f"--pose-prior: {p}: not an .npz file ({e})")
        if {"joint_names", "mean", "cov"} <= keys:
            parts.append(GaussianPosePrior.load(p))
        elif pose is not None and pose.ndim == 3 and pose.shape[-1] == 3 and np.isfinite(pose).all():
            parts.append(np.asarray(pose, dtype=np.float64))
        else:
            raise CLIError(f"--pose-prior: {p}: neither a pose prior file nor a fit's params.npz "
                           f"(finite 'pose' of shape (N, J, 3))")
    if any(isinstance(x, GaussianPosePrior) for x in parts) and len(parts) > 1:
        raise CLIError("--pose-prior: give one prior file, or any number of params.npz files")
    return parts


def pose_prior_from_files(parts, model):
    """The prior of :func:`read_pose_prior_files`' result for ``model`` (poses learned with its joints)."""
    from shellfit.fitting.mocap import GaussianPosePrior, learn_pose_prior

    if len(parts) == 1 and isinstance(parts[0], GaussianPosePrior):
        return parts[0]
    J = len(model.joint_names)
    for x in parts:
        if x.shape[1] != J:
            raise CLIError(f"--pose-prior: a params.npz has poses of {x.shape[1]} joints, the model has {J}")
    if sum(x.shape[0] for x in parts) < 2:
        raise CLIError("--pose-prior: the params.npz files hold fewer than 2 frames")
    return learn_pose_prior(parts, model.joint_names)


def _fit_mocap(args) -> int:
    from shellfit.io.c3d import check_c3d_file

    dest = out_dir(args, "fit-mocap", legacy=_previous_fit)
    path = Path(args.file)
    check_c3d_file(path)
    frames = parse_frames(args.frames)
    args.pose_prior_parts = read_pose_prior_files(args.pose_prior) if args.pose_prior is not None else None
    if args.attach is not None:
        parse_attach(args.attach)
    ready(args)
    if args.model is not None:
        if not Path(args.model).is_file():
            raise FileNotFoundError(f"--model: model file not found: {args.model}")
        from shellfit.fitting.shape_space import is_stats_model_file

        if is_stats_model_file(args.model):
            for opt, off in (("holdout_markers", None), ("holdout", None), ("holdout_frames", 0),
                             ("pose_prior", None)):
                if getattr(args, opt) != off:
                    raise CLIError(f"--{opt.replace('_', '-')}: only for the body model fit, not a Shell PGA --model")
            return _fit_mocap_pga(args, dest, frames)
    for opt in ("gamma", "attach", "bending", "project_every", "model_mesh"):
        if getattr(args, opt) is not None:
            raise CLIError(f"--{opt.replace('_', '-')}: only for a Shell PGA --model (the body model fit has no "
                           f"such option)")

    from shellfit.io.c3d import read_c3d

    from .body import load_body_model

    t0 = time.perf_counter()
    seq = read_c3d(path)
    check_mocap_frames(seq, frames, path)
    model = load_body_model(args.model)
    layout_file = args.layout_file or path.parent / "markers_smpl_topology.json"
    source = args.source_mesh or path.parent.parent / "faust" / "tr_reg_000.ply"
    quiet = _OnceFilter()
    logging.getLogger("shellfit.body.markers").addFilter(quiet)
    try:
        markers, layout = resolve_markers(model, seq.labels, args.layout, layout_file, source,
                                          default_model=args.model is None)
        return _fit_body(args, seq, model, markers, layout, dest, frames, path, t0)
    finally:
        logging.getLogger("shellfit.body.markers").removeFilter(quiet)


def _fit_body(args, seq, model, markers, layout, dest, frames, path, t0) -> int:
    from shellfit.fitting import MocapConfig, MocapFitter
    from shellfit.io.files import staged_dir, write_json

    from .common import emit

    over = {k: v for k, v in (("window", args.window), ("shape_frames", args.shape_frames),
                              ("stage1_rounds", args.stage1_rounds), ("subject_prior", args.subject_prior))
            if v is not None}
    cfg = MocapConfig(**over)
    if args.holdout_markers is not None and args.holdout is not None:
        raise CLIError("--holdout-markers and --holdout: give one of them")
    if args.holdout_frames == 1:
        raise CLIError("--holdout-frames: expected 0 or N >= 2 (N = 1 would fit no frame)")
    prior = pose_prior_from_files(args.pose_prior_parts, model) if args.pose_prior_parts is not None else None
    fitter = MocapFitter(model, markers, cfg, pose_prior=prior)
    holdout = []
    if args.holdout_markers is not None:
        holdout = [n.strip() for n in args.holdout_markers.split(",") if n.strip()]
        if not holdout:
            raise CLIError("--holdout-markers: expected comma-separated marker names")
    elif args.holdout is not None:
        n = len(fitter.matched_names(seq.labels))
        if args.holdout > n - 4:
            raise CLIError(f"--holdout: {args.holdout} of the {n} matched markers leaves fewer than 4 to fit")
        holdout = fitter.holdout_folds(seq.labels, count=args.holdout, seed=args.holdout_seed)[0]
    ckpt = None
    if args.checkpoint:
        dest.mkdir(parents=True, exist_ok=True)
        ckpt = dest / CHECKPOINT
    with log_progress(args, "fit-mocap"):
        try:
            fit = fitter.fit(seq.points, seq.labels, frames=frames, checkpoint=ckpt, holdout=holdout,
                             holdout_frames=args.holdout_frames)
        except ValueError as e:
            if str(e).startswith("holdout"):
                raise CLIError(f"--{str(e).split(':')[0].replace('_', '-')}: {str(e).split(':', 1)[1].strip()}")
            raise
    from shellfit.body.labels import match_labels

    labels = match_labels(seq.labels, markers.names, report=False).summary()  # count + short list, once
    extra = {"command": "fit-mocap", "file": str(path), "layout": layout, "markers": len(fit.markers), "labels": labels}
    with staged_dir(dest, keep=(CHECKPOINT,) if ckpt is not None else ()) as tmp:
        summary = write_mocap_fit(tmp, fit, model, args.meshes_every, extra, mocap_framerate=seq.rate)
        if args.report:
            from shellfit.fitting.mocap import render_mocap_report
            render_mocap_report(fit, model, tmp / "report", title=f"{path.name}: body model fit ({layout})")
        summary["seconds"] = time.perf_counter() - t0
        write_json(tmp / "summary.json", summary)
    emit(args, summary, [f"{path.name}: {summary['frames']} frames, layout {layout} ({len(fit.markers)} markers)",
                         f"marker RMS {summary['rms_mm']:.2f} mm, mean {summary['mean_mm']:.2f} mm, "
                         f"max {summary['max_mm']:.1f} mm",
                         *([f"held-out markers ({len(fit.holdout)}): RMS {summary['holdout_rms_mm']:.2f} mm, "
                            f"mean {summary['holdout_mean_mm']:.2f} mm"] if fit.holdout else []),
                         *([f"held-out frames ({summary['holdout_frames']}): RMS {summary['holdout_frames_rms_mm']:.2f} mm"]
                           if "holdout_frames" in summary else []),
                         f"stage II {summary['fps']:.1f} frames/s, total {summary['seconds']:.1f} s",
                         f"wrote {dest}"])
    return 0


def _fit_mocap_pga(args, dest: Path, frames) -> int:
    """``shellfit fit-mocap FILE --model pga.npz``: Shell PGA fit (see :mod:`shellfit.fitting.shape_space.pga_mocap`)."""
    from shellfit.fitting import PGAMocapConfig, PGAMocapFitter
    from shellfit.fitting.shape_space import write_pga_mocap_fit
    from shellfit.io.c3d import read_c3d
    from shellfit.io.files import staged_dir, write_json
    from shellfit.stats import load_model

    from .common import emit

    if args.checkpoint:
        raise CLIError("--checkpoint: only for the body model fit (the Shell PGA fit has no checkpoints)")
    for opt in ("window", "shape_frames", "stage1_rounds", "subject_prior"):
        if getattr(args, opt) is not None:
            raise CLIError(f"--{opt.replace('_', '-')}: only for the body model fit, not a Shell PGA --model")
    from .common import naming

    t0 = time.perf_counter()
    with naming(args.model, "not a readable model file"):
        model = load_model(args.model)
    if model.kind != "pga":
        raise CLIError(f"--model {args.model}: holds a {model.kind!r} statistical model; fit-mocap needs a body "
                       f"model .npz or a Shell PGA model (shellfit build-model --method pga)")
    path = Path(args.file)
    seq = read_c3d(path)
    check_mocap_frames(seq, frames, path)
    layout_file = args.layout_file or path.parent / "markers_smpl_topology.json"
    source = args.source_mesh or path.parent.parent / "faust" / "tr_reg_000.ply"
    target = args.model_mesh or path.parent.parent / "faust" / "low_reg_000.ply"
    attach = args.attach or "spread=0.5"
    quiet = _OnceFilter()
    logging.getLogger("shellfit.body.markers").addFilter(quiet)
    try:
        names, verts, weights, dist, layout = resolve_pga_markers(seq.labels, args.layout, layout_file, source,
                                                                  target, parse_attach(attach),
                                                                  num_verts=int(model.mean.shape[0]))
        _report_unknown(seq.labels, names, path)
    finally:
        logging.getLogger("shellfit.body.markers").removeFilter(quiet)
    over = {k: v for k, v in (("gamma", args.gamma), ("bending_scale", args.bending),
                              ("project_every", args.project_every)) if v is not None}
    fitter = PGAMocapFitter(model, names, verts, PGAMocapConfig(**over), weights=weights)
    fit = fitter.fit(seq.points, seq.labels, frames=frames, progress=progress_enabled(args))
    extra = {"command": "fit-mocap", "file": str(path), "layout": layout, "model": "pga",
             "gamma": fitter.config.gamma, "attach": attach,
             "carried_mean_mm": float(dist.mean() * 1000), "carried_max_mm": float(dist.max() * 1000)}
    with staged_dir(dest) as tmp:
        summary = write_pga_mocap_fit(tmp, fit, args.meshes_every, extra)
        summary["seconds"] = time.perf_counter() - t0
        summary["fit_seconds"] = fit.seconds
        write_json(tmp / "summary.json", summary)  # strict: refuses NaN (the folder is then discarded)
    emit(args, {k: v for k, v in summary.items() if k != "per_frame_rms_mm"},
         [f"{path.name}: {summary['frames']} frames, layout {layout} ({summary['markers']} markers), Shell PGA model",
          f"marker RMS {summary['rms_mm']:.2f} mm, mean {summary['mean_mm']:.2f} mm, max {summary['max_mm']:.1f} mm",
          f"{summary['fps']:.2f} frames/s after the first frame, total {summary['seconds']:.1f} s",
          f"wrote {dest}"])
    return 0

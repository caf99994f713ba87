"""Body shape under clothing from raw scans, evaluated on the independent generator (issue 16).

Data: :mod:`data_tools.clothed_scans` (full-resolution Anny bodies or a body-model file, remeshed
sliding garments, a first-hit ray-casting scanner), ``--subjects`` seeds x ``--motions`` x
``--frames``, tight and loose. ``--role evaluation`` uses ``EVALUATION_SEEDS`` (for reported numbers
only); ``--role development`` the development seeds (for building and tuning). The scans are read
back from the written PLY files with :func:`shellfit.fitting.scans.load_scans` (no labels); the
ground truth is read only to evaluate.

Method under test: a *fitter* ``fitter(scans, segment) -> dict`` with

- ``scans``: list of :class:`shellfit.fitting.scans.Scan` of one sequence (metres);
- ``segment``: the segmentation hook ``segment(points (N, 3), body_vertices (V, 3), body_faces (F, 3))
  -> skin probability (N,)``, called by the fitter between rounds: :class:`~shellfit.fitting.scans.ScanSegmenter`
  for the method, :func:`naive_segment` (every point skin: the body is fitted to the whole scan,
  the naive baseline of Yang et al.) for the baseline;
- returns ``rest_vertices (V, 3)`` (naked body, zero pose), ``faces (F, 3)``, ``posed_vertices
  (T, V, 3)`` and optionally ``skin``: per frame the final skin probability of every scan point.

Metrics (:mod:`shellfit.fitting.scans.metrics`), all against data the method was not fitted on:
rest-shape error (two-sided, area-weighted vertex-to-surface RMS and mean, per garment region,
estimate vs true zero-pose body), posed error per frame (two-sided), segmentation accuracy, CPU
seconds per frame. ``--fitter engine`` (default) is the method: the pipeline with no labels, the
hook re-estimating them between its rounds; ``--fitter template`` returns the fitter's template body
(a do-nothing reference for the rest-shape
error only). ``--segmentation-only`` evaluates the segmentation hook against the *true* posed body
(an upper bound of that step, not a result of the method).

Usage::

    python -m experiments.fit_clothing_raw --role development --segmentation-only --data /tmp/clothed_dev
    python -m experiments.fit_clothing_raw --role evaluation --threads 1 \\
        --data /tmp/clothed_eval --out experiments/results/fitting_clothing_raw.json
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from experiments._record import Run

log = logging.getLogger(__name__)


def naive_segment(points, body_vertices, body_faces) -> np.ndarray:
    """The naive baseline's hook: every scan point is skin (the body is fitted to the whole scan)."""
    return np.ones(len(points))


def generate(data, role: str = "evaluation", subjects: int = 3, motions: int = 2, frames: int = 10,
             styles=("tight", "loose"), model_path=None, first: int = 0, seeds=None) -> list:
    """The sequence folders under ``data`` (generated when missing): the role's seeds ``first`` to
    ``first + subjects - 1`` (0-based positions in its seed list); ``seeds`` (development only): these
    generator seeds instead (never an evaluation seed)."""
    from data_tools.clothed_scans import DEVELOPMENT_SEEDS, EVALUATION_SEEDS, body_model, clothed_sequence, \
        write_sequence

    if first < 0:
        raise ValueError(f"first: expected >= 0, got {first}")
    if seeds is not None:
        bad = sorted(set(seeds) & set(EVALUATION_SEEDS))
        if role != "development" or bad:
            raise ValueError(f"seeds: only with role 'development' and never an evaluation seed; got role {role!r}, "
                             f"evaluation seeds {bad}")
    else:
        seeds = (EVALUATION_SEEDS if role == "evaluation" else DEVELOPMENT_SEEDS)[first:first + subjects]
    model = source = None
    folders = []
    for style in styles:
        for seed in seeds:
            for m in range(motions):
                folder = Path(data) / style / f"s{seed}_m{m}"
                if not (folder / "ground_truth.npz").is_file() or \
                        len(list((folder / "scans").glob("*.ply"))) != frames:
                    if model is None:
                        model, source = body_model(model_path)
                    write_sequence(folder, clothed_sequence(model, seed, m, style, frames, source=source))
                folders.append(folder)
    return folders


def evaluate_sequence(folder, fitter, segment_factory, seg_only: bool = False) -> dict:
    """Run ``fitter`` on one written sequence and measure it against the ground truth."""
    from data_tools.clothed_scans import read_ground_truth
    from shellfit.fitting.scans import load_scans, segmentation_accuracy, surface_error

    scans = load_scans(Path(folder) / "scans", units="m")
    gt = read_ground_truth(folder)
    Fb = gt["body_faces"]
    row = {"sequence": str(Path(folder).relative_to(Path(folder).parents[1])), "role": gt["meta"]["role"],
           "seed": gt["meta"]["seed"], "motion": gt["meta"]["motion"], "style": gt["meta"]["style"]["name"],
           "frames": len(scans), "points_per_frame": float(np.mean([s.num_points for s in scans])),
           "in_model": gt["meta"]["model"].get("in_model")}
    seg = segment_factory(scans)
    if seg_only:
        accs = [segmentation_accuracy(seg(s.points, gt["body_vertices"][t], Fb), gt["labels"][t]).accuracy
                for t, s in enumerate(scans)]
        row["segmentation_accuracy_true_body"] = float(np.mean(accs))
        return row
    c0, w0 = time.process_time(), time.perf_counter()
    est = fitter(scans, seg)
    row["cpu_seconds_per_frame"] = (time.process_time() - c0) / len(scans)
    row["wall_seconds_per_frame"] = (time.perf_counter() - w0) / len(scans)
    if "variants" in est:           # one fit, several joint stages: a row per variant, its own CPU seconds
        out = {}
        for name, e in est["variants"].items():
            r = {**row, "variant": name, "cpu_seconds_per_frame": e["cpu_seconds"] / len(scans)}
            r.pop("wall_seconds_per_frame")
            out[name] = _measure(r, e, gt, scans)
        return {"variants": out, "wall_seconds_per_frame": row["wall_seconds_per_frame"]}
    return _measure(row, est, gt, scans)


def _measure(row: dict, est: dict, gt: dict, scans=None) -> dict:
    """Fill ``row`` with the errors of one estimate against the ground truth ``gt`` (``scans``: also the
    per-frame segmentation detail: skin / cloth recall, the confusion counts and the median signed
    distance of the true skin and true cloth points to the estimated posed body)."""
    from shellfit.fitting.scans import body_residuals, segmentation_accuracy, surface_error

    Fb = gt["body_faces"]
    Fe = np.asarray(est["faces"])
    rest_true = gt["rest_vertices"]
    rest_est = np.asarray(est["rest_vertices"], dtype=np.float64)
    from scipy.spatial import cKDTree

    parts_est = gt["body_parts"][cKDTree(rest_true).query(rest_est)[1]]   # regions carried by proximity
    names = {0: "uncovered", 1: "upper garment", 2: "lower garment"}
    rest = surface_error(rest_est, Fe, rest_true, Fb, parts_est, gt["body_parts"], names)
    row["rest_shape"] = {"rms_mm": 1000 * rest.rms, "mean_mm": 1000 * rest.mean,
                         "parts_rms_mm": {k: 1000 * v["rms"] for k, v in rest.parts.items()}}
    if scans is not None and est.get("up") is not None:     # ground-truth-free: fitted height vs the scans' extent
        from shellfit.fitting.scans import height_check
        row["height_check"] = height_check(rest_est, [s.points for s in scans], est["up"]).as_dict()
    if est.get("posed_vertices") is not None:
        per = [surface_error(np.asarray(v), Fe, gt["body_vertices"][t], Fb)
               for t, v in enumerate(est["posed_vertices"])]
        row["posed"] = {"rms_mm": 1000 * float(np.sqrt(np.mean([e.rms ** 2 for e in per]))),
                        "mean_mm": 1000 * float(np.mean([e.mean for e in per])),
                        "per_frame_rms_mm": [1000 * e.rms for e in per]}
    if est.get("posed_vertices_before_joint") is not None:
        row["posed_before_joint_per_frame_rms_mm"] = [
            1000 * surface_error(np.asarray(v), Fe, gt["body_vertices"][t], Fb).rms
            for t, v in enumerate(est["posed_vertices_before_joint"])]
    if est.get("posed_vertices_stages"):
        row["posed_per_stage_per_frame_rms_mm"] = {
            k: [1000 * surface_error(np.asarray(v), Fe, gt["body_vertices"][t], Fb).rms for t, v in enumerate(vs)]
            for k, vs in est["posed_vertices_stages"].items()}
    if est.get("joint_info") is not None:
        row["joint_info"] = est["joint_info"]
    if est.get("stage_seconds") is not None:
        row["stage_wall_seconds"] = {k: float(v) for k, v in est["stage_seconds"].items()}
    if est.get("skin") is not None:
        row["segmentation_accuracy"] = float(np.mean([segmentation_accuracy(p, gt["labels"][t]).accuracy
                                                      for t, p in enumerate(est["skin"])]))
        if scans is not None and est.get("posed_vertices") is not None:
            detail = []
            for t, p in enumerate(est["skin"]):
                y = np.asarray(gt["labels"][t])
                sc = segmentation_accuracy(p, y)
                ps = np.asarray(p) >= 0.5
                sd, _ = body_residuals(scans[t].points, np.asarray(est["posed_vertices"][t]), Fe)
                detail.append({"skin_recall": sc.skin_recall, "cloth_recall": sc.cloth_recall,
                               "true_skin_as_skin_cloth": [int(np.sum((y == 0) & ps)), int(np.sum((y == 0) & ~ps))],
                               "true_cloth_as_skin_cloth": [int(np.sum((y == 1) & ps)), int(np.sum((y == 1) & ~ps))],
                               "signed_distance_to_fit_median_mm": {
                                   "skin": 1000 * float(np.median(sd[y == 0])) if (y == 0).any() else None,
                                   "cloth": 1000 * float(np.median(sd[y == 1])) if (y == 1).any() else None}})
            row["segmentation_detail"] = detail
    return row


def template_fitter(model):
    """The fitter's template body in zero pose: a do-nothing reference (rest-shape error only)."""
    def fit(scans, segment):
        v = model.rest_shape(torch.zeros(1, model.num_betas, dtype=torch.float64)).vertices[0].numpy()
        up = {"x": 0, "y": 1, "z": 2}[str(model.meta.get("up_axis", "y")).lower()]
        return {"rest_vertices": v, "faces": model.faces.numpy(), "posed_vertices": None, "up": up}
    return fit


def engine_fitter(model, config=None, variants=None):
    """The method: :class:`shellfit.fitting.clothing.ShapeUnderClothing` on the engine with no labels;
    the ``segment`` hook re-estimates the skin/cloth split between its rounds. The final labels of
    every scan point come from the hook against the fitted posed body.

    ``variants`` (dict name -> ClothingConfig): the fit runs once, then the joint stage of every
    variant from the same pre-joint state (:meth:`ShapeUnderClothing.joint_stage`); the fitter then
    returns ``{"variants": {name: estimate}}``, each estimate with its own ``cpu_seconds`` (the
    shared stages plus its joint stage)."""
    from shellfit.fitting.clothing import ClothingConfig, ShapeUnderClothing

    suc = ShapeUnderClothing(model, config or ClothingConfig())
    pre = ShapeUnderClothing(model, suc.config.replace_flat(joint_iterations=0))   # the stages before the joint
    F = model.faces.numpy()

    def fit(scans, segment):
        pts = [s.points for s in scans]
        if variants:
            c0 = time.process_time()
            base = pre.fit(pts, labels=None, segment=segment)
            shared = time.process_time() - c0
            out = {}
            for name, vc in variants.items():
                c1 = time.process_time()
                res = suc.joint_stage(base, vc)
                est = _estimate(suc, res, pts, segment, F)
                est["cpu_seconds"] = shared + time.process_time() - c1
                est["stage_seconds"] = {**base["stage_seconds"], **res["stage_seconds"]}
                out[name] = est
            return {"variants": out}
        return _estimate(suc, suc.fit(pts, labels=None, segment=segment), pts, segment, F)
    return fit


def _estimate(suc, res, pts, segment, F) -> dict:
    """The fitter's output dict of one pipeline result (see the module docstring)."""
    rest = suc.body.rest(res["shape"])[0].detach().numpy()
    posed = res["vertices"].detach().numpy()
    skin = [segment(p, posed[t], F) for t, p in enumerate(pts)]
    out = {"rest_vertices": rest, "faces": F, "posed_vertices": posed, "skin": skin,
           "stages": res["stages"], "stage_seconds": res["stage_seconds"], "up": suc.up}
    if res.get("before_joint") is not None:
        out["posed_vertices_before_joint"] = res["before_joint"]["vertices"].detach().numpy()
        out["posed_vertices_stages"] = {k: v["vertices"].detach().numpy()
                                        for k, v in res.get("joint_snapshots", {}).items()}
        out["joint_info"] = _plain(res.get("joint_info", {}))
    return out


def _plain(x):
    """JSON-ready copy of nested dicts / lists / tuples of numbers and strings."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (np.integer, np.floating)):
        return x.item()
    return x


def summarise(rows) -> dict:
    out = {}
    for style in sorted({r["style"] for r in rows}):
        for method in sorted({r["method"] for r in rows}):
            rs = [r for r in rows if r["style"] == style and r["method"] == method]
            if not rs:
                continue
            s = {"sequences": len(rs)}
            for key in ("rest_shape", "posed"):
                vals = [r[key]["rms_mm"] for r in rs if key in r]
                if vals:
                    s[f"mean_{key}_rms_mm"] = float(np.mean(vals))
                    s[f"max_{key}_rms_mm"] = float(np.max(vals))
            for key in ("segmentation_accuracy", "segmentation_accuracy_true_body", "cpu_seconds_per_frame"):
                vals = [r[key] for r in rs if key in r]
                if vals:
                    s[f"mean_{key}"] = float(np.mean(vals))
            out[f"{style}/{method}"] = s
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.fit_clothing_raw", description=__doc__.split("\n\n")[0])
    p.add_argument("--role", choices=["development", "evaluation"], default="development")
    p.add_argument("--data", default=None, help="sequence folder (default /tmp/clothed_scans_<role>)")
    p.add_argument("--model", default=None, help="generator body-model file (default: full-resolution Anny)")
    p.add_argument("--subjects", type=int, default=3)
    p.add_argument("--first-subject", type=int, default=0, help="position of the first seed in the role's seed list")
    p.add_argument("--seeds", default=None, help="development only: comma list of generator seeds to use instead of "
                                                 "the development seed list (never an evaluation seed)")
    p.add_argument("--motions", type=int, default=2)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--styles", default="tight,loose")
    p.add_argument("--fitter", choices=["engine", "template"], default="engine")
    p.add_argument("--segmentation-only", action="store_true")
    p.add_argument("--methods", default="ours,naive", help="comma list of ours, naive")
    p.add_argument("--config", default=None, help="JSON of ClothingConfig settings by their flat names")
    p.add_argument("--variants", default=None,
                   help="JSON {name: {flat joint_*/restart_* settings}}: ours fitted once, the joint stage of every "
                        "variant run from the same pre-joint state (rows 'ours:NAME'); the naive baseline as usual")
    p.add_argument("--segmentation", default=None,
                   help="JSON of SegmentationConfig fields of the method's segmentation hook (default: its defaults)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=None, help="results JSON (default: print only)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    torch.set_num_threads(args.threads)
    run = Run(argv)
    from shellfit.body import BodyModel
    from shellfit.fitting.scans import ScanSegmenter

    data = Path(args.data or f"/tmp/clothed_scans_{args.role}")
    folders = generate(data, args.role, args.subjects, args.motions, args.frames, args.styles.split(","), args.model,
                       args.first_subject, [int(s) for s in args.seeds.split(",")] if args.seeds else None)
    model = BodyModel.default(dtype=torch.float64)
    from shellfit.fitting.clothing import ClothingConfig
    from shellfit.fitting.clothing.config import FLAT_NAMES
    config = ClothingConfig.from_flat(**json.loads(args.config)) if args.config else ClothingConfig()
    variants = None
    if args.variants:
        variants = {k: config.replace_flat(**v) for k, v in json.loads(args.variants).items()}
        bad = sorted({n for v in json.loads(args.variants).values() for n in v
                      if FLAT_NAMES[n][0] not in ("joint", "restart")})
        if bad:
            raise ValueError(f"--variants: only joint_* / restart_* settings may differ, got {bad}")
    fit = engine_fitter(model, config, variants) if args.fitter == "engine" else template_fitter(model)
    # the naive baseline has no cloth term: never the cloth-only start
    naive_fit = engine_fitter(model, config.replace_flat(segment_inside=False)) \
        if args.fitter == "engine" and config.align.segment_inside else fit
    wanted = args.methods.split(",")
    methods = {}
    from shellfit.fitting.scans import SegmentationConfig
    seg_cfg = SegmentationConfig(**{k: tuple(v) if isinstance(v, list) else v
                                    for k, v in json.loads(args.segmentation or "{}").items()})
    if "ours" in wanted or args.segmentation_only:
        methods["ours"] = lambda scans: ScanSegmenter(seg_cfg, scans=scans)
    if "naive" in wanted and not args.segmentation_only:
        methods["naive"] = lambda scans: naive_segment
    rows = []

    def payload(done: bool) -> dict:
        return {"role": args.role, "fitter": args.fitter, "segmentation_only": args.segmentation_only,
                "config": config.flat(), "segmentation": dataclasses.asdict(seg_cfg),
                "variants": json.loads(args.variants) if args.variants else None,
                "what": ("segmentation against the TRUE posed body (upper bound of that step)" if args.segmentation_only
                         else "errors against the independent generator's ground truth"),
                "targets": {"rest_shape_rms_mm": {"tight": 5, "loose": 8}, "posed_rms_mm": {"tight": 3, "loose": 6},
                            "segmentation_accuracy": 0.95},
                "complete": done, "rows": rows, "summary": summarise(rows)}

    for folder in folders:
        for name, factory in methods.items():
            row = evaluate_sequence(folder, naive_fit if name == "naive" else fit, factory, args.segmentation_only)
            for r in (row["variants"].values() if "variants" in row else [row]):
                r["method"] = name if "variant" not in r else f"{name}:{r['variant']}"
                rows.append(r)
                log.info("%s %s: %s", r["sequence"], r["method"], {k: v for k, v in r.items() if k != "sequence"})
            if args.out:            # after every sequence (``complete`` false until the last), so a stopped run keeps its rows
                run.write_json(Path(args.out), payload(False))
    if args.out:
        run.write_json(Path(args.out), payload(True))
    for k, v in payload(True)["summary"].items():
        print(k, v)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

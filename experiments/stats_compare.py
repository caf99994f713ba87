"""Shell PGA vs Shell PCA vs Euclidean PCA: compactness, leave-one-out generalisation and
specificity, with errors as mean vertex distance after rigid alignment and as elastic energy W.

    python experiments/stats_compare.py [--datasets faust cactus faces] [--data ../shared/data]
        [--out experiments/results/stats_compare] [--workers 2] [--folds 9] [--samples 20]

Resumable: every unit of work (the model on all shapes, one leave-one-out fold, the samples of one
mode count) writes its own JSON under ``OUT/units/`` when done (a fold also after every mode
count), and fitted models are cached as ``.npz`` under ``--cache``; a rerun skips what is done.
Units run in a pool of ``--workers`` processes (one torch thread each), longest first. Every unit
records the commit it ran at (``git_commit``; a fold unit ``git_commits``, one per run that added
mode counts, and ``model_file_written`` when it reused a cached model) and whether ``shellfit/`` had
uncommitted changes; the summary counts the units per commit. ``--note`` adds sentences (which
subset was run, with which settings) to the summary and the Markdown table.

Shell PGA reconstructions and samples are evaluated two ways: ``pga`` on the nonlinear
submanifold ``M_J`` (weights optimised with adjoint gradients, then shooting; the paper's
projection) and ``pga-tangent`` (shoot ``K`` steps along the tangent-space projection).

Writes ``stats_compare_<dataset>.json``, ``stats_compare.csv`` (one row per dataset, method,
metric, error and number of modes), ``stats_compare_<dataset>.png`` (curves),
``reconstructions_<dataset>.png`` and ``report_<dataset>.html``.
"""
from __future__ import annotations

import csv
import json
import sys
import time
import zlib
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # the repository (shellfit, viewer)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from stats_common import (DATASETS, DEFAULT_DATA, UP, code_version, load_dataset, machine,  # noqa: E402
                          model_record, newton_settings_for, newton_tol, parser, setup_logging, write_json)

METHODS = ("pga", "shell-pca", "pca")
VARIANTS = {"pga": ("submanifold", "tangent"), "shell-pca": (None,), "pca": (None,)}


def label(method: str, variant) -> str:
    return "pga-tangent" if (method == "pga" and variant == "tangent") else method


# ---------------------------------------------------------------------------------------- units
def _setup_worker():
    torch.set_num_threads(1)
    import logging

    import shellfit.geodesic  # noqa: F401  (the library is loaded now: record the commit it comes from)
    import shellfit.stats  # noqa: F401

    code_version()
    logging.getLogger("shellfit.geodesic.newton").setLevel(logging.ERROR)


def _errors(faces, eta):
    from shellfit.stats import ElasticError, VertexDistance

    return {"vertex_distance": VertexDistance(), "elastic_energy": ElasticError(faces, eta)}


def _factory(cfg):
    from shellfit.stats import make_model

    kw = {}
    if cfg["method"] != "pca":
        kw["settings"] = newton_settings_for(cfg["dataset"])
    if cfg["method"] == "pga":
        kw["projection_iters"] = cfg["projection_iters"]
        kw["projection_rtol"] = cfg.get("projection_rtol", 0.0)
    return make_model(cfg["method"], eta=cfg["eta"], steps=cfg["steps"], **kw)


def _fit_or_load(cfg, verts, faces, path: Path):
    """``(model, fit seconds)``; a cached model file is reused (its recorded fit time kept)."""
    from shellfit.stats import load_model

    if path.is_file():
        model = load_model(path)
        if cfg["method"] != "pca":
            model.settings = newton_settings_for(cfg["dataset"])
        if cfg["method"] == "pga":
            model.projection_iters = cfg["projection_iters"]
            model.projection_rtol = cfg.get("projection_rtol", 0.0)
        return model, float(model.fit_seconds)
    t0 = time.perf_counter()
    model = _factory(cfg).fit(verts, faces)
    sec = time.perf_counter() - t0
    model.fit_seconds = sec
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return model, sec


def _read(path: Path):
    return json.loads(path.read_text()) if path.is_file() else None


def _read_result(path: Path):
    """A finished (or partial) unit's record; ``None`` for a missing file or a skip marker."""
    rec = _read(path)
    return None if rec is None or rec.get("placeholder") else rec


def full_unit(cfg) -> dict:
    """The model on all shapes: eigenvalues, explained variance, Gram matrix, fit time."""
    _setup_worker()
    out = Path(cfg["unit_file"])
    if (rec := _read(out)) is not None:
        return rec
    verts, faces, _, _, _ = load_dataset(cfg["data"], cfg["dataset"])
    model, sec = _fit_or_load(cfg, verts, faces, Path(cfg["model_file"]))
    rec = model_record(model, sec)
    rec["fit_seconds"] = sec
    rec.update(code_version())
    write_json(out, rec)
    return rec


def fold_unit(cfg) -> dict:
    """Leave shape ``index`` out, fit on the rest, reconstruct it with each number of modes."""
    from shellfit.mesh import atomic_path

    _setup_worker()
    out = Path(cfg["unit_file"])
    rec = _read(out) or {}
    have = rec.get("results", {}).get(cfg["label"], {}).get("n_modes", [])
    if all(j in have for j in cfg["modes"]):
        return rec
    verts, faces, _, _, _ = load_dataset(cfg["data"], cfg["dataset"])
    i = cfg["index"]
    keep = [k for k in range(verts.shape[0]) if k != i]
    mpath = Path(cfg["model_file"])
    if mpath.is_file() and "model_file_written" not in rec:  # a model fitted by an earlier run (maybe another commit)
        rec["model_file_written"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(mpath.stat().st_mtime))
    model, sec = _fit_or_load(cfg, verts[keep], faces, mpath)
    errors = _errors(faces, cfg["eta"])
    avail = int(model.num_modes_available)
    rec.update({"dataset": cfg["dataset"], "method": cfg["method"], "left_out": i, "fit_seconds": sec,
                "modes_available": avail, "eigenvalues": np.asarray(model.eigenvalues).tolist()})
    ver = code_version()  # one entry per run of this unit (a resumed unit may span commits)
    if rec.get("git_commits", [None])[-1:] != [ver["git_commit"]]:
        rec.setdefault("git_commits", []).append(ver["git_commit"])
    rec["library_modified"] = bool(rec.get("library_modified")) or bool(ver["library_modified"])
    rec.setdefault("results", {})
    recs_file = Path(cfg["recon_file"])
    for variant in (cfg["variant"],):
        name = cfg["label"]
        r = rec["results"].setdefault(name, {"n_modes": [], "seconds": [], "failed": {},
                                             **{e: [] for e in errors}})
        cache = None  # Shell PGA: log shell and scaled log shells computed once per left-out shape
        for j in cfg["modes"]:
            if j in r["n_modes"]:
                continue
            jj = min(j, avail)
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                if cfg["method"] == "pga":
                    if cache is None:
                        cache = model.projection_cache(verts[i])
                    cap = cfg.get("max_scale")
                    if variant == "submanifold" and cap:
                        sc = predicted_scale(model, cache, jj)
                        if sc > cap:  # an m K-step geodesic too large for this machine: not evaluated
                            r.setdefault("skipped_scale", {})[str(j)] = sc
                            raise _Skipped(f"skipped: scale m = {sc} > --max-scale {cap} "
                                           f"(a {sc * model.steps}-step geodesic)")
                    pr = model.project(verts[i], n_modes=jj, method=variant, cache=cache, warm_start=True)
                    recon = pr["reconstruction"]
                    r.setdefault("scale", []).append(int(pr["scale"]))
                    r.setdefault("objective_evaluations", []).append(int(pr.get("evaluations", 0)))
                    r.setdefault("projection_energy", []).append(float(pr["energy"]))
                else:
                    kw = {"method": variant} if variant else {}
                    recon = model.reconstruct(verts[i], n_modes=jj, **kw)
                vals = {e: float(fn(verts[i], recon)) for e, fn in errors.items()}
            except _Skipped as exc:
                r["failed"][str(j)] = str(exc)
                vals, recon = {e: float("nan") for e in errors}, None
            except Exception as exc:  # a diverging solve, a factorisation too large: recorded, not fatal
                r["failed"][str(j)] = f"{type(exc).__name__}: {str(exc)[:200]}"
                vals, recon = {e: float("nan") for e in errors}, None
            r["seconds"].append(time.perf_counter() - t0)
            r.setdefault("cpu_seconds", []).append(time.process_time() - c0)
            if cache is not None:
                r["cache_cpu_seconds"] = dict(cache.cpu_seconds)
            r["n_modes"].append(j)
            for e, v in vals.items():
                r[e].append(v)
            if recon is not None and j == max(cfg["modes"]):  # the most modes evaluated, for pictures
                old = dict(np.load(recs_file)) if recs_file.is_file() else {}
                old[name] = recon.detach().numpy()
                with atomic_path(recs_file) as tmp, open(tmp, "wb") as fh:
                    np.savez(fh, **old)
            write_json(out, rec)  # partial: a rerun resumes at the next mode count
    rec["done"] = True
    write_json(out, rec)
    return rec


class _Skipped(Exception):
    """A mode count that is not evaluated (recorded in the unit's ``failed`` with the reason)."""


def predicted_scale(model, cache, n_modes: int) -> int:
    """Scale ``m`` that :meth:`ShellPGA.project` onto ``M_J`` will use for the cached shape (the
    log shell's tangent coordinates against the radii of the principal variations); the projection
    then solves an ``m K``-step geodesic. Costs the ``K``-step log path (cached for the projection)."""
    x = model.tangent_coordinates(model._log_path(cache)[1], n_modes)
    return int(model._linear_weights(x)[1])


def spec_unit(cfg) -> dict:
    """``samples`` random shapes with ``J`` modes from the full model; error to the nearest training shape."""
    from shellfit.stats import load_model

    _setup_worker()
    out = Path(cfg["unit_file"])
    if (rec := _read(out)) is not None:
        return rec
    verts, faces, _, _, _ = load_dataset(cfg["data"], cfg["dataset"])
    model = load_model(cfg["model_file"])
    if cfg["method"] != "pca":
        model.settings = newton_settings_for(cfg["dataset"])
    errors = _errors(faces, cfg["eta"])
    j = min(cfg["n_modes"], model.num_modes_available)
    seed = zlib.crc32(f"{cfg['dataset']}/{cfg['label']}/{j}".encode())
    gen = torch.Generator().manual_seed(seed)
    kw = {"method": cfg["variant"]} if cfg["variant"] else {}
    t0 = time.perf_counter()
    best = {e: [] for e in errors}
    failed, redraws, redraw_norms = 0, 0, []
    c0 = time.process_time()
    for _ in range(cfg["samples"]):
        try:
            s = model.sample(1, n_modes=j, generator=gen, **kw)[0]
        except RuntimeError:
            failed += 1
            continue
        finally:  # Shell PGA redraws a draw whose shooting diverges: count how often
            redraws += int(getattr(model, "sample_redraws", 0))
            redraw_norms += list(getattr(model, "sample_redraw_norms", []))
        for e, fn in errors.items():
            best[e].append(min(float(fn(t, s)) for t in verts))
    rec = {"dataset": cfg["dataset"], "label": cfg["label"], "n_modes": j, "samples": cfg["samples"],
           "failed_samples": failed, "redraws": redraws, "redraw_z_norms": redraw_norms, "seed": seed,
           "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0, **code_version(),
           **{e: {"mean": float(np.mean(v)) if v else float("nan"), "std": float(np.std(v)) if v else float("nan"),
                  "values": v} for e, v in best.items()}}
    write_json(out, rec)
    return rec


# ---------------------------------------------------------------------------------------- driver
def plan(args, name: str):
    """All units of one data set: ``[(kind, cfg)]``; spec units depend on the full model."""
    verts, faces, _, eta, units = load_dataset(args.data, name)
    eta = args.eta if args.eta is not None else eta
    n = verts.shape[0]
    udir, cdir = Path(args.out) / "units", Path(args.cache) / name
    base = {"data": args.data, "dataset": name, "eta": eta, "steps": args.steps,
            "projection_iters": args.projection_iters, "projection_rtol": args.projection_rtol,
            "max_scale": args.max_scale,
            "dataset_rank": args.datasets.index(name)}
    modes = list(range(1, n - 1))  # LOO models have n - 1 shapes, at most n - 2 modes
    if args.max_modes:
        modes = [j for j in modes if j <= args.max_modes]
    folds = list(range(n)) if args.folds is None else list(range(min(args.folds, n)))
    sub_modes = [j for j in modes if not args.sub_modes or j in args.sub_modes]
    full, fold, spec = [], [], []
    for method in args.methods:
        mfile = str(cdir / f"{method}_all.npz")
        full.append(("full", {**base, "method": method, "model_file": mfile,
                              "unit_file": str(udir / f"{name}_{method}_all.json")}))
        folds_m = folds if (method != "pga" or args.pga_folds is None) else folds[:args.pga_folds]
        for variant in VARIANTS[method]:
            lab = label(method, variant)
            if lab not in args.loo_labels:
                continue
            for i in folds_m:
                fold.append(("fold", {**base, "method": method, "variant": variant, "label": lab, "index": i,
                                      "modes": sub_modes if lab == "pga" else modes, "model_file": str(cdir / f"{method}_fold{i}.npz"),
                                      "recon_file": str(cdir / f"recon_fold{i}_{lab}.npz"),
                                      "unit_file": str(udir / f"{name}_{lab}_fold{i}.json")}))
        spec_modes = [j for j in range(1, n) if not args.spec_modes or j in args.spec_modes]
        for variant in VARIANTS[method]:
            lab = label(method, variant)
            if lab not in args.spec_labels:
                continue
            for j in spec_modes:
                if lab == "pga" and args.sub_modes and j not in args.sub_modes:
                    continue
                spec.append(("spec", {**base, "method": method, "variant": variant, "label": lab, "n_modes": j,
                                      "samples": args.sub_samples if lab == "pga" and args.sub_samples else args.samples, "model_file": mfile,
                                      "unit_file": str(udir / f"{name}_{lab}_spec{j}.json")}))
    return full, fold, spec


def run_units(args, units_by_kind):
    full, fold, spec = units_by_kind
    fns = {"full": full_unit, "fold": fold_unit, "spec": spec_unit}
    waiting = list(spec)
    done_full = {(c["dataset"], c["method"]) for k, c in full if Path(c["model_file"]).is_file()
                 and Path(c["unit_file"]).is_file()}
    t0 = time.perf_counter()

    def ready():
        nonlocal waiting
        now = [u for u in waiting if (u[1]["dataset"], u[1]["method"]) in done_full]
        waiting = [u for u in waiting if u not in now]
        return now

    queue = []

    def push(units):  # keep the queue in priority order (stable within a priority)
        queue.extend(units)
        queue.sort(key=priority)

    push(list(full) + list(fold) + ready())
    if args.workers <= 1:
        while queue:
            kind, cfg = queue.pop(0)
            _report(kind, cfg, fns[kind](cfg), t0)
            if kind == "full":
                done_full.add((cfg["dataset"], cfg["method"]))
                push(ready())
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=args.workers, mp_context=mp.get_context("spawn"),
                             initializer=_setup_worker) as pool:
        running = {}
        while queue or running:
            while queue and len(running) < args.workers:
                kind, cfg = queue.pop(0)
                running[pool.submit(fns[kind], cfg)] = (kind, cfg)
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                kind, cfg = running.pop(fut)
                try:
                    _report(kind, cfg, fut.result(), t0)
                except Exception as exc:  # one failed unit must not stop the others
                    print(f"[{cfg['dataset']}] {kind} {cfg['method']} {cfg.get('index', '')} FAILED: {exc!r}",
                          flush=True)
                    continue
                if kind == "full":
                    done_full.add((cfg["dataset"], cfg["method"]))
                    push(ready())


def priority(unit) -> tuple:
    """Scheduling order (smaller first) on a small machine: the longest single unit (the Shell
    PGA model of the first large data set) starts at once; FAUST's cheap units (tangent, linear
    models) next, then the other full models, the cheap units of the large data sets, FAUST's
    submanifold units, and last the expensive units of the large data sets. Within a class: data
    sets in the order given, folds / mode counts in order."""
    kind, cfg = unit
    small = cfg["dataset"] == "faust"
    lab = cfg.get("label", cfg["method"])
    if kind == "fold" and small and lab == "pga" and cfg["index"] < 4:
        return (1.8, 0, cfg["index"], kind)  # a first estimate of the submanifold error before the large sets
    if kind == "full":
        p = 1.0 if small else (0.0 if (cfg["method"] == "pga" and cfg["dataset_rank"] == 1) else 2.0)
    elif kind == "fold":
        p = ({"pca": 1.0, "shell-pca": 1.0, "pga-tangent": 1.0, "pga": 4.0} if small else
             {"pca": 3.0, "shell-pca": 5.0, "pga-tangent": 5.0, "pga": 7.0})[lab]
    else:
        p = ({"pca": 1.5, "shell-pca": 1.5, "pga-tangent": 1.5, "pga": 4.5} if small else
             {"pca": 3.0, "shell-pca": 3.0, "pga-tangent": 6.0, "pga": 7.0})[lab]
    return (p, cfg.get("dataset_rank", 0), cfg.get("index", cfg.get("n_modes", 0)), kind)


def _report(kind, cfg, rec, t0):
    el = time.perf_counter() - t0
    if kind == "full":
        msg = f"model on all shapes: {rec['fit_seconds']:.1f}s, explained " + \
              " ".join(f"{x:.3f}" for x in rec["explained_variance"])
    elif kind == "fold":
        msg = f"fold {cfg['index']}: fit {rec['fit_seconds']:.1f}s; " + "; ".join(
            f"{k} v " + " ".join(f"{x:.4g}" for x in r["vertex_distance"]) for k, r in rec["results"].items())
    else:
        msg = f"{cfg['label']} J={rec['n_modes']}: {rec['vertex_distance']['mean']:.4g} ({rec['seconds']:.0f}s)"
    print(f"[{el:7.0f}s] [{cfg['dataset']}] {kind} {cfg['method']}: {msg}", flush=True)


# ---------------------------------------------------------------------------------------- summary
def shell_pca_offset(model, verts) -> dict:
    """Why Shell PCA has ``n`` modes: the displacements from the elastic average do not sum to zero.
    Their Euclidean mean ``offset`` carries ``g(offset, offset)`` of the total variance; the
    centred Gram matrix has ``n - 1`` non-zero eigenvalues (see :class:`shellfit.stats.ShellPCA`)."""
    from shellfit.mesh import generalized_procrustes

    u = model._aligned(generalized_procrustes(verts)[0]) - model.mean
    gram = model.inner(u, u)
    n = u.shape[0]
    p = np.eye(n) - 1.0 / n
    off = u.mean(0)
    ov = float(model.inner(off[None], off[None])[0, 0])
    total = float(np.trace(gram)) / n
    return {"offset_variance": ov, "total_variance": total, "offset_fraction": ov / total,
            "centred_variances": (np.linalg.eigvalsh(p @ gram @ p)[::-1] / n).tolist(),
            "offset_mean_vertex_norm": float(off.norm(dim=-1).mean()),
            "displacement_mean_vertex_norm": float(u.norm(dim=-1).mean()),
            "note": "total_variance = trace(Gram) / n = sum of centred_variances + offset_variance"}


def summarise(args, name: str, units_by_kind) -> dict:
    full, fold, spec = units_by_kind
    verts, faces, _, eta, units = load_dataset(args.data, name)
    eta = args.eta if args.eta is not None else eta
    n = verts.shape[0]
    res = {"dataset": name, "eta": eta, "steps": args.steps, "units": units, "num_shapes": n,
           "num_vertices": int(verts.shape[1]), "projection_iters": args.projection_iters,
           "newton_tol": newton_tol(name), "machine": machine(),
           "normalisation": ("eigenvalues = variances = eigenvalues of the Gram matrix C divided by n "
                             "(population covariance C / n); gram_eigenvalues = eigenvalues of C itself "
                             "(PGA: C_ij = (D_ii + D_jj - D_ij) / 2 with D_ii = K^2 W[mean, s_i1], not divided "
                             "by n). Explained variance is the same for both."),
           "errors": {"vertex_distance": f"mean vertex distance after rigid Procrustes alignment ({units})",
                      "elastic_energy": "W[true, reconstruction] with the data set's eta (mu = lambda = 1)"},
           "methods": {}}
    commits: dict = {}
    for kind, cfg in list(full) + list(fold) + list(spec):
        rec = _read_result(Path(cfg["unit_file"]))
        if rec is not None:
            for c in rec.get("git_commits") or [rec.get("git_commit", "not recorded (older unit)")]:
                commits.setdefault(c, []).append(Path(cfg["unit_file"]).stem)
    res["git_commits"] = {c: len(v) for c, v in commits.items()}
    notes = _read(Path(args.out) / f"notes_{name}.json")
    res["notes"] = notes["notes"] if notes else []
    res["units_by_commit"] = commits
    for kind, cfg in full:
        rec = _read_result(Path(cfg["unit_file"]))
        if rec is None:
            continue
        m = res["methods"].setdefault(cfg["method"], {})
        lam = np.asarray(rec["eigenvalues"])
        m["model"] = {k: v for k, v in rec.items() if k not in ("explained_variance",)}
        m["model"]["gram_eigenvalues"] = (lam * n).tolist()
        if cfg["method"] == "shell-pca" and Path(cfg["model_file"]).is_file():
            from shellfit.stats import load_model

            m["offset"] = shell_pca_offset(load_model(cfg["model_file"]), verts)
        m["compactness"] = {"n_modes": list(range(1, lam.size + 1)), "cumulative_variance": np.cumsum(lam).tolist(),
                            "explained_variance": rec["explained_variance"],
                            "modes_for_99": int(np.searchsorted(np.asarray(rec["explained_variance"]), 0.99 - 1e-12) + 1)}
    gen: dict = {}
    for kind, cfg in fold:
        rec = _read_result(Path(cfg["unit_file"]))
        if rec is None:
            continue
        for lab, r in rec["results"].items():
            g = gen.setdefault(lab, {"folds": [], "fit_seconds": [], "complete": [], "rows": {}})
            g["folds"].append(cfg["index"])
            g["fit_seconds"].append(rec["fit_seconds"])
            g["complete"].append(bool(rec.get("done")))
            g["rows"][cfg["index"]] = r
    for lab, g in gen.items():
        modes = sorted({j for r in g["rows"].values() for j in r["n_modes"]})
        out = {"n_modes": modes, "left_out": g["folds"], "folds_complete": g["complete"],
               "fold_fit_seconds": g["fit_seconds"], "median_fold_fit_seconds": float(np.median(g["fit_seconds"]))}
        secs = []
        for e in ("vertex_distance", "elastic_energy"):
            mean, std, count, per = [], [], [], {}
            for j in modes:
                vals = [r[e][r["n_modes"].index(j)] for r in g["rows"].values() if j in r["n_modes"]]
                vals = [v for v in vals if np.isfinite(v)]
                mean.append(float(np.mean(vals)) if vals else float("nan"))
                std.append(float(np.std(vals)) if vals else float("nan"))
                count.append(len(vals))
            for i, r in g["rows"].items():
                per[str(i)] = dict(zip(r["n_modes"], r[e]))
            out[e] = {"mean": mean, "std": std, "num_folds": count, "per_fold": per}
        cpus = []
        for r in g["rows"].values():
            secs += r["seconds"]
            cpus += r.get("cpu_seconds", [])
        out["median_reconstruction_seconds"] = float(np.median(secs)) if secs else float("nan")
        out["median_reconstruction_cpu_seconds"] = float(np.median(cpus)) if cpus else None
        out["total_reconstruction_cpu_seconds"] = float(np.sum(cpus)) if cpus else None
        out["failed"] = {str(i): r["failed"] for i, r in g["rows"].items() if r["failed"]}
        method = "pga" if lab.startswith("pga") else lab
        res["methods"].setdefault(method, {}).setdefault("generalisation", {})[lab] = out
    spe: dict = {}
    for kind, cfg in spec:
        rec = _read_result(Path(cfg["unit_file"]))
        if rec is None:
            continue
        s = spe.setdefault(cfg["label"], {"n_modes": [], "samples": [], "failed_samples": [], "seconds": [],
                                          "redraws": [], "cpu_seconds": [],
                                          "vertex_distance": {"mean": [], "std": []},
                                          "elastic_energy": {"mean": [], "std": []}})
        if rec["n_modes"] in s["n_modes"]:
            continue
        s["n_modes"].append(rec["n_modes"])
        for k in ("samples", "failed_samples", "seconds"):
            s[k].append(rec[k])
        for k in ("redraws", "cpu_seconds"):  # None: a unit written before these were recorded
            s[k].append(rec.get(k))
        for e in ("vertex_distance", "elastic_energy"):
            s[e]["mean"].append(rec[e]["mean"])
            s[e]["std"].append(rec[e]["std"])
    for lab, s in spe.items():
        method = "pga" if lab.startswith("pga") else lab
        res["methods"].setdefault(method, {}).setdefault("specificity", {})[lab] = s
    return res


def write_csv(path: Path, results: list[dict]):
    """One row per data set, model, metric, error and number of modes; the rows of data sets not in
    ``results`` are kept from an existing file (a run of one data set does not drop the others)."""
    from shellfit.mesh import atomic_path

    header = ["dataset", "model", "metric", "error", "n_modes", "value", "std", "num_folds_or_samples"]
    now = {res["dataset"] for res in results}
    kept = []
    if path.is_file():
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
        if rows and rows[0] == header:
            kept = [r for r in rows[1:] if r and r[0] not in now]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(kept)
        for res in results:
            for method, rec in res["methods"].items():
                comp = rec.get("compactness")
                if comp:
                    for j, e in zip(comp["n_modes"], comp["explained_variance"]):
                        w.writerow([res["dataset"], method, "compactness", "explained_variance", j, e, "", ""])
                for metric in ("generalisation", "specificity"):
                    for lab, m in rec.get(metric, {}).items():
                        for err in ("vertex_distance", "elastic_energy"):
                            cnt = m[err].get("num_folds") or m.get("samples")
                            for k, (j, v, s) in enumerate(zip(m["n_modes"], m[err]["mean"], m[err]["std"])):
                                w.writerow([res["dataset"], lab, metric, err, j, v, s, cnt[k] if cnt else ""])


def plots(out: Path, res: dict) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plots skipped: matplotlib not installed")
        return None
    scale, unit = (100.0, "cm") if res["units"] == "m" else (1.0, res["units"])
    fig, ax = plt.subplots(1, 5, figsize=(21, 3.9))
    for method, rec in res["methods"].items():
        if "compactness" in rec:
            ax[0].plot(rec["compactness"]["n_modes"], rec["compactness"]["explained_variance"], "o-", label=method)
        for k, (metric, err) in enumerate((("generalisation", "vertex_distance"), ("generalisation", "elastic_energy"),
                                           ("specificity", "vertex_distance"), ("specificity", "elastic_energy")), 1):
            for lab, m in rec.get(metric, {}).items():
                f = scale if err == "vertex_distance" else 1.0
                ax[k].plot(m["n_modes"], np.asarray(m[err]["mean"]) * f, "o-", label=lab)
                ax[k].set_title(f"{metric}: " + (f"vertex ({unit})" if err == "vertex_distance" else "W"), fontsize=10)
    ax[0].set_title("compactness (explained variance)", fontsize=10)
    for a in ax:
        a.set_xlabel("modes")
        a.legend(fontsize=7)
    for a in ax[2::2]:
        a.set_yscale("log")
    fig.suptitle(f"{res['dataset']}: Shell PGA vs Shell PCA vs Euclidean PCA")
    fig.tight_layout()
    path = out / f"stats_compare_{res['dataset']}.png"
    fig.savefig(path, dpi=70)
    plt.close(fig)
    return path


def pictures(args, res: dict, fold_units) -> list[str]:
    """Grid of left-out shapes and their reconstructions with all modes of each fold model; HTML report."""
    try:
        import viewer
    except Exception as exc:
        print(f"pictures skipped: viewer not usable ({exc})")
        return []
    name = res["dataset"]
    verts, faces, _, _, _ = load_dataset(args.data, name)
    f = faces.numpy()
    labels_order = ["pga", "pga-tangent", "shell-pca", "pca"]
    folds = sorted({c["index"] for k, c in fold_units})
    meshes, labels = [], []
    up = UP.get(name, "y")
    shown = 0
    for i in folds:
        recs = {}
        for k, c in fold_units:
            if c["index"] == i and Path(c["recon_file"]).is_file():
                recs.update(dict(np.load(c["recon_file"])))
        if not recs:
            continue
        from shellfit.mesh import apply_rigid, procrustes

        row = [("left out %d" % i, verts[i].numpy())]
        for lab in labels_order:
            if lab in recs:
                r = torch.as_tensor(recs[lab])
                R, t, _ = procrustes(r, verts[i])
                row.append((lab, apply_rigid(r, R, t).numpy()))
            else:
                row.append((f"{lab}: not run", None))
        for lab, v in row:
            meshes.append((v if v is not None else verts[i].numpy(), f))
            labels.append(lab)
        shown += 1
        if shown >= args.picture_folds:
            break
    written = []
    out = Path(args.out)
    try:
        img = viewer.render_grid(meshes, 5, labels=labels, up=up, cell_size=(200, 200))
        viewer.save_image(out / f"reconstructions_{name}.png", img)
        written.append(str(out / f"reconstructions_{name}.png"))
        rep = viewer.Report(f"{name}: Shell PGA vs Shell PCA vs Euclidean PCA")
        rep.add_text(f"{res['num_shapes']} shapes, {res['num_vertices']} vertices, eta = {res['eta']}, "
                     f"K = {res['steps']}. Errors: vertex distance after rigid alignment ({res['units']}) "
                     "and W[true, reconstruction].")
        rep.add_image(img, "leave-one-out: left-out shape and its reconstructions with all modes of the fold model "
                           "(rigidly aligned onto it)", name=f"reconstructions_{name}_grid")
        png = out / f"stats_compare_{name}.png"
        if png.is_file():
            import imageio.v3 as iio

            rep.add_image(iio.imread(png)[..., :3], "compactness, generalisation, specificity", name=f"curves_{name}")
        rep.add_table(table_rows(res), "summary")
        written.append(str(rep.write(out, filename=f"report_{name}.html")))
    except Exception as exc:
        print(f"pictures skipped: rendering failed ({exc!r})")
    return written


def table_rows(res: dict) -> list[dict]:
    scale, unit = (100.0, "cm") if res["units"] == "m" else (1.0, res["units"])
    rows = []
    for method, rec in res["methods"].items():
        labs = sorted(set(rec.get("generalisation", {})) | set(rec.get("specificity", {})) | {method})
        for lab in labs:
            row = {"model": lab}
            comp = rec.get("compactness") if lab == method else None
            if comp:
                ev = comp["explained_variance"]
                row["explained 1/3/5"] = " / ".join(f"{ev[min(k, len(ev)) - 1]:.2f}" for k in (1, 3, 5))
                row["modes 99%"] = comp["modes_for_99"]
                row["fit s"] = round(rec["model"]["fit_seconds"], 1)
            g = rec.get("generalisation", {}).get(lab)
            if g:
                row[f"LOO vertex {unit} (J=1..)"] = " ".join(f"{x * scale:.2f}" for x in g["vertex_distance"]["mean"])
                row["LOO W (J=1..)"] = " ".join(f"{x:.3g}" for x in g["elastic_energy"]["mean"])
                row["folds"] = len(g["left_out"])
                row["recon s"] = round(g["median_reconstruction_seconds"], 1)
            s = rec.get("specificity", {}).get(lab)
            if s:
                row[f"spec vertex {unit}"] = " ".join(f"{x * scale:.2f}" for x in s["vertex_distance"]["mean"])
                row["spec W"] = " ".join(f"{x:.3g}" for x in s["elastic_energy"]["mean"])
            rows.append(row)
    return rows


LABELS = (("pga", "Shell PGA (M_J)"), ("pga-tangent", "Shell PGA (tangent)"), ("shell-pca", "Shell PCA"),
          ("pca", "Euclidean PCA"))


def markdown(res: dict) -> str:
    """Markdown tables of one data set: model summary, generalisation and specificity per J."""
    scale, unit = (100.0, "cm") if res["units"] == "m" else (1.0, res["units"])
    meth = res["methods"]

    def get(lab, metric):
        m = meth.get("pga" if lab.startswith("pga") else lab, {})
        return m.get(metric, {}).get(lab)

    commits = ", ".join(f"{c[:10] if len(c) == 40 else c} ({k} units)" for c, k in res.get("git_commits", {}).items())
    lines = [f"**{res['dataset']}** ({res['num_shapes']} shapes, {res['num_vertices']} vertices, "
             f"eta = {res['eta']:g}, K = {res['steps']}; vertex errors in {unit} after rigid alignment, "
             f"W = W[true, other])", ""]
    if commits:
        lines += [f"Code: {commits}.", ""]
    for note in res.get("notes", []):
        lines += [f"Note: {note}", ""]
    lines += ["| | " + " | ".join(n for _, n in LABELS) + " |", "|---" * (len(LABELS) + 1) + "|"]
    row = {"explained variance, 1 / 3 / 5 modes": [], "modes for 99 %": [], "model on all shapes (s)": [],
           "LOO fold model, median (s)": [], "reconstruction, median (s)": [],
           "reconstruction CPU, median (s)": [], "LOO folds evaluated": []}
    for lab, _ in LABELS:
        m = meth.get("pga" if lab.startswith("pga") else lab, {})
        c = m.get("compactness")
        ev = c["explained_variance"] if c else None
        row["explained variance, 1 / 3 / 5 modes"].append(
            " / ".join(f"{ev[min(k, len(ev)) - 1]:.2f}" for k in (1, 3, 5)) if ev else "-")
        row["modes for 99 %"].append(str(c["modes_for_99"]) if c else "-")
        row["model on all shapes (s)"].append(f"{m['model']['fit_seconds']:.1f}" if "model" in m else "-")
        g = get(lab, "generalisation")
        row["LOO fold model, median (s)"].append(f"{g['median_fold_fit_seconds']:.1f}" if g else "-")
        row["reconstruction, median (s)"].append(f"{g['median_reconstruction_seconds']:.2g}" if g else "-")
        cpu = g.get("median_reconstruction_cpu_seconds") if g else None
        row["reconstruction CPU, median (s)"].append(f"{cpu:.2g}" if cpu is not None else "-")
        row["LOO folds evaluated"].append(
            ("/".join(str(x) for x in sorted(set(g["vertex_distance"]["num_folds"]))) + f" of {res['num_shapes']}")
            if g else "not run")
    lines += [f"| {k} | " + " | ".join(v) + " |" for k, v in row.items()]
    off = meth.get("shell-pca", {}).get("offset")
    if off:
        lines += ["", f"Shell PCA has {len(meth['shell-pca']['compactness']['n_modes'])} modes for "
                  f"{res['num_shapes']} shapes: the displacements from the elastic average do not sum to zero; "
                  f"their mean (|offset| = {off['offset_mean_vertex_norm'] * scale:.3g} {unit} per vertex, against "
                  f"{off['displacement_mean_vertex_norm'] * scale:.3g} {unit} for the displacements) carries "
                  f"{100 * off['offset_fraction']:.1f} % of the variance about the elastic average "
                  f"(the centred Gram matrix has {res['num_shapes'] - 1} non-zero eigenvalues)."]
    for metric, title in (("generalisation", "leave-one-out generalisation"),
                          ("specificity", "specificity (random samples to the nearest training shape)")):
        modes = sorted({j for lab, _ in LABELS if (g := get(lab, metric)) for j in g["n_modes"]})
        if not modes:
            continue
        lines += ["", f"{title}, vertex {unit} / W (number of folds or samples in brackets where not all):", "",
                  "| modes | " + " | ".join(n for _, n in LABELS) + " |", "|---" * (len(LABELS) + 1) + "|"]
        for j in modes:
            cells = []
            for lab, _ in LABELS:
                g = get(lab, metric)
                if not g or j not in g["n_modes"]:
                    cells.append("-")
                    continue
                k = g["n_modes"].index(j)
                v, w = g["vertex_distance"]["mean"][k], g["elastic_energy"]["mean"][k]
                extra = ""
                if metric == "generalisation":
                    nf = g["vertex_distance"]["num_folds"][k]
                    extra = f" ({nf})" if nf != res["num_shapes"] else ""
                else:
                    ns = g["samples"][k] - g["failed_samples"][k]
                    rd = (g.get("redraws") or [None] * len(g["n_modes"]))[k]
                    extra = f" ({ns})" if rd is None or not lab.startswith("pga") else f" ({ns}, {rd} redrawn)"
                cells.append(f"{v * scale:.3g} / {w:.3g}{extra}")
            lines.append(f"| {j} | " + " | ".join(cells) + " |")
    skipped = []
    for lab, name in LABELS:
        g = get(lab, "generalisation")
        for f, fails in sorted((g or {}).get("failed", {}).items(), key=lambda t: int(t[0])):
            for j, why in sorted(fails.items(), key=lambda t: int(t[0])):
                skipped.append(f"{name}, left out {f}, J = {j}: {why}")
    if skipped:
        lines += ["", "not evaluated (not in the means above):", ""] + [f"- {x}" for x in skipped]
    sub = get("pga", "generalisation")
    if sub and min(sub["vertex_distance"]["num_folds"], default=0) < res["num_shapes"]:
        lines += ["", "leave-one-out on the folds where Shell PGA (M_J) was evaluated (same folds for every "
                  f"model), vertex {unit} / W:", "",
                  "| modes | folds | " + " | ".join(n for _, n in LABELS) + " |", "|---" * (len(LABELS) + 2) + "|"]
        for j in sub["n_modes"]:
            folds = [f for f, r in sub["vertex_distance"]["per_fold"].items()
                     if np.isfinite(r.get(str(j), r.get(j, float("nan"))))]
            cells = []
            for lab, _ in LABELS:
                g = get(lab, "generalisation")
                vals = []
                for f in folds:
                    pv = g["vertex_distance"]["per_fold"].get(f, {}) if g else {}
                    pw = g["elastic_energy"]["per_fold"].get(f, {}) if g else {}
                    key = str(j) if str(j) in pv else j
                    if key in pv:
                        vals.append((pv[key], pw[key]))
                cells.append(f"{np.mean([a for a, _ in vals]) * scale:.3g} / {np.mean([b for _, b in vals]):.3g}"
                             if len(vals) == len(folds) else "-")
            lines.append(f"| {j} | {', '.join(sorted(folds, key=int))} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = parser(__doc__.splitlines()[0], "stats_compare")
    p.set_defaults(workers=2)
    p.add_argument("--datasets", nargs="+", default=["faust"], choices=list(DATASETS))
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--eta", type=float, default=None, help="bending weight (default: each data set's)")
    p.add_argument("--samples", type=int, default=20, help="random samples per mode count (specificity)")
    p.add_argument("--spec-modes", type=int, nargs="*", default=None, help="mode counts for specificity (default all)")
    p.add_argument("--spec-labels", nargs="+", default=["pga", "pga-tangent", "shell-pca", "pca"],
                   help="which models (and PGA variants) to sample for specificity")
    p.add_argument("--loo-labels", nargs="+", default=["pga", "pga-tangent", "shell-pca", "pca"],
                   help="which models (and PGA variants) to evaluate by leave-one-out")
    p.add_argument("--sub-modes", type=int, nargs="*", default=None,
                   help="mode counts for the Shell PGA submanifold folds and samples (default all)")
    p.add_argument("--sub-samples", type=int, default=None,
                   help="samples per mode count for the Shell PGA submanifold (default --samples)")
    p.add_argument("--max-modes", type=int, default=None, help="largest number of modes evaluated")
    p.add_argument("--projection-iters", type=int, default=10, help="L-BFGS iterations of the PGA projection")
    p.add_argument("--projection-rtol", type=float, default=0.0,
                   help="early stop of the PGA weight optimisation (default 0: all --projection-iters "
                        "iterations, as in the committed results)")
    p.add_argument("--max-scale", type=int, default=None,
                   help="Shell PGA on M_J: do not evaluate a mode count whose projection needs scale m above "
                        "this (an m K-step geodesic; cactus fold 1 at J = 5 asks for m = 17, a 68-step path "
                        "whose factorisation exceeds CHOLMOD's limits); recorded as skipped with m")
    p.add_argument("--folds", type=int, default=None, help="leave out only the first F shapes (default all)")
    p.add_argument("--pga-folds", type=int, default=None, help="fewer folds for Shell PGA than for the others")
    p.add_argument("--cache", default="/tmp/shellfit_stats_cache", help="fitted models and reconstructions")
    p.add_argument("--picture-folds", type=int, default=4, help="left-out shapes shown in the picture")
    p.add_argument("--summary-only", action="store_true", help="only collect the finished units")
    p.add_argument("--note", action="append", default=None,
                   help="a sentence written into the summary of every data set given (which subset was run, "
                        "settings); kept in OUT/notes_<dataset>.json for later summaries, replaced "
                        "by the next --note")
    args = p.parse_args(argv)
    args.data = args.data or str(DEFAULT_DATA)
    setup_logging(args.verbose, args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plans = {name: plan(args, name) for name in args.datasets}
    if args.note is not None:
        for name in args.datasets:
            write_json(out / f"notes_{name}.json", {"notes": args.note})
    if not args.summary_only:
        merged = tuple(sum((plans[n][k] for n in args.datasets), []) for k in range(3))
        run_units(args, merged)
    results = []
    for name in args.datasets:
        res = summarise(args, name, plans[name])
        write_json(out / f"stats_compare_{name}.json", res)
        if not args.no_pictures:
            plots(out, res)
            res["pictures"] = pictures(args, res, plans[name][1])
            write_json(out / f"stats_compare_{name}.json", res)
        md = markdown(res)
        (out / f"stats_compare_{name}.md").write_text(md)
        print(md)
        results.append(res)
    write_csv(out / "stats_compare.csv", results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

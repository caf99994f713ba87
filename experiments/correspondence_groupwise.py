"""Groupwise correspondence on independently remeshed collections, side by side with pyFM.

Collections:
  family4, family8, family16  generated families of 4 / 8 / 16 different people from the bundled body
          model (data_tools/correspondence_family.py: phenotypes of both sexes, children to adults,
          crossed arms, sitting, walking, ...; each remeshed to 3k-10k vertices, some with holes and
          noise). --split development (seeds 11-13 and 21-30) or evaluation (seeds 1001, 1002, 1003); settings
          were tuned on development seeds only.
  bodies  FAUST tr_reg_000 (6890 vertices) remeshed 4 ways to 4.5k-7k vertices (same pose)
  faust   FAUST low_reg poses 0-5 (502 vertices), each remeshed to ~400-550 vertices
  cactus  cactus poses 0-4 (5261 vertices), each remeshed to 60-90 %
  faces   the 4 face expressions (7118 vertices), each remeshed to 60-90 %
  bodymodel  the bundled body model (mean shape, 1229 vertices) in 5 poses, remeshed to 80-120 %
(real data from --data, default ../shared/data).

Methods: ours (shellfit.correspondence.match_shapes, then point maps of all ordered pairs), pyFM
pairwise (WKS, orientation term, ZoomOut) on every ordered pair, and pyFM Consistent ZoomOut (FMN)
started from the same pyFM pairwise maps; all on the same meshes, in one process, one thread.

Evaluation (shellfit.correspondence.CollectionEvaluator): at 64 anchor points per shape (farthest-point
samples of the underlying surface, the same physical points on every shape), geodesic distance on the
target from the predicted to the true match, exact polyhedral geodesics (igl.exact_geodesic) on meshes
up to 10k vertices and heat geodesics above, divided by sqrt(target area) (FAUST-style); mean over the
anchors of a pair, then mean and worst over ordered pairs; a pair is flipped when it is closer (heat
geodesics) to the mirrored truth. Compute time = meshes to point maps of all pairs (evaluation apart).

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
    python experiments/correspondence_groupwise.py --collections family4 --split evaluation [--no-pyfm]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from shellfit.correspondence import (
    CollectionEvaluator,
    MatchConfig,
    farthest_point_sampling,
    fmap_cycle_residual,
    make_test_collection,
    match_shapes,
    reflection_symmetry,
)
from shellfit.mesh import load_meshes

ROOT = Path(__file__).resolve().parents[1]
N_ANCHORS = 64


def build_collection(name: str, data: Path, seed: int | None = None):
    """``(TestCollection, anchors (N, M), anchors_sym (N, M), info dict)`` of a named collection."""
    if name.startswith("family"):
        from data_tools.correspondence_family import anchor_vertices, make_family

        fam = make_family(int(name[len("family"):]), seed, vertex_range=(3000, 10000))
        A, S = anchor_vertices(fam, N_ANCHORS)
        info = {"seed": fam.seed, "split": fam.split, "shapes": fam.describe()}
        return fam.collection, A, S, info
    rng = np.random.default_rng(1)
    if name == "bodies":
        V, F = load_meshes([data / "faust" / "tr_reg_000.ply"] * 4)
        targets = [4500, 5300, 6100, 7000]
    elif name == "faust":
        V, F = load_meshes([data / "faust" / f"low_reg_{i:03d}.ply" for i in range(6)])
        targets = (502 * rng.uniform(0.8, 1.1, len(V))).astype(int)
    elif name == "cactus":
        V, F = load_meshes([data / "cactus" / f"cactus{i}.ply" for i in range(5)])
        targets = (V.shape[1] * rng.uniform(0.6, 0.9, len(V))).astype(int)
    elif name == "faces":
        V, F = load_meshes([data / "faces" / f"{n}.ply" for n in ("neutral", "smile", "surprise", "disgust")])
        targets = (V.shape[1] * rng.uniform(0.6, 0.9, len(V))).astype(int)
    elif name == "bodymodel":
        V, F = body_model_poses()
        targets = (V.shape[1] * rng.uniform(0.8, 1.2, len(V))).astype(int)
    else:
        raise ValueError(f"collection: unknown name {name!r}")
    V, F = V.numpy(), F.numpy()
    tc = make_test_collection(V, F, [int(t) for t in targets], seed=7)
    sym, _ = reflection_symmetry(V[0])
    a = farthest_point_sampling(V[0], N_ANCHORS, seed=0)
    A = np.stack([cKDTree(tc.verts[j]).query(V[j][a])[1] for j in range(len(tc))])
    S = np.stack([cKDTree(tc.verts[j]).query(V[j][sym[a]])[1] for j in range(len(tc))])
    return tc, A, S, {}


# joint name -> axis-angle (radians, world axes of the rest pose; z is up, x left-right, y front-back)
BODY_POSES = [
    {},
    {"upperarm01.L": (0.0, -0.9, 0.0), "upperarm01.R": (0.0, 0.9, 0.0), "lowerleg01.L": (0.7, 0.0, 0.0)},
    {"upperarm01.L": (0.0, 0.5, 0.0), "lowerarm01.R": (0.0, 0.0, 1.2), "upperleg01.R": (-0.6, 0.0, 0.0),
     "lowerleg01.R": (0.9, 0.0, 0.0), "spine03": (0.0, 0.0, 0.4)},
    {"upperleg01.L": (-0.8, 0.0, 0.0), "lowerleg01.L": (1.1, 0.0, 0.0), "upperarm01.R": (0.0, 1.1, 0.0),
     "neck01": (0.3, 0.0, 0.3)},
    {"spine03": (0.35, 0.0, 0.0), "upperarm01.L": (0.6, -0.4, 0.0), "upperarm01.R": (0.6, 0.4, 0.0),
     "lowerarm01.L": (0.0, 0.0, -0.9), "upperleg01.R": (0.0, 0.4, 0.0)},
]


def body_model_poses():
    """The bundled body model (``BodyModel.default()``, mean shape) in the poses of :data:`BODY_POSES`
    -> ``(verts (P, V, 3) tensor, faces (F, 3) tensor)``."""
    import torch

    from shellfit.body import BodyModel

    model = BodyModel.default(dtype=torch.float64)
    names = list(model.joint_names)
    pose = torch.zeros(len(BODY_POSES), len(names), 3, dtype=torch.float64)
    for b, spec in enumerate(BODY_POSES):
        for joint, aa in spec.items():
            pose[b, names.index(joint)] = torch.tensor(aa, dtype=torch.float64)
    with torch.no_grad():
        out = model(pose=pose)
    return out.vertices.detach(), model.faces.detach().long()


class Clock:
    """Wall-clock and process CPU seconds of a block (``with Clock() as c: ...; c.wall, c.cpu``)."""

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self._w
        self.cpu = time.process_time() - self._c
        return False


def run_ours(tc, cfg: MatchConfig):
    """shellfit: match_shapes + point-to-point maps for every ordered pair (evaluation not included)."""
    from shellfit.correspondence import clear_basis_cache

    clear_basis_cache()
    with Clock() as total:
        res = match_shapes(tc.verts, tc.faces, cfg)
        with Clock() as c_p2p:
            p2p = res.all_p2p()
    timings = dict(res.timings)
    timings["p2p"] = c_p2p.wall
    timings["total"] = total.wall
    timings["total_cpu"] = total.cpu
    timings["choice"] = list(res.choice)  # initial size each shape's final map comes from
    timings["diagnostics"] = res.diagnostics  # Dirichlet ratios of the trigger, alternatives run / skipped
    return p2p, timings, fmap_cycle_residual(res.network.fmaps())


def run_pyfm(tc, k=30, k_final=80, step=5, n_eigs=100, czo_repeats=3, pairwise_zoomout=True):
    """pyFM pairwise (WKS + orientation term, then ZoomOut) on every ordered pair, and pyFM Consistent
    ZoomOut started from the same pairwise maps.

    Every mesh is processed once with ``n_eigs`` eigenpairs and ``FunctionalMapping.preprocess`` is
    given ``k_process = k_descr = n_eigs`` so that it reuses that spectrum (its default
    ``k_descr = 128`` would silently recompute eigenvectors, with other signs, on its private copies,
    and maps fitted there would not apply to the meshes handed to ``FMN``).
    Conventions (pyFM source): ``FM_12`` maps functions on mesh 1 to mesh 2; ``get_p2p`` returns the
    vertex-of-2 -> vertex-of-1 map; ``FMN.p2p[(i, j)]`` likewise gives, per vertex of ``j``, its match on ``i``.
    Consistent ZoomOut's farthest-point subsample starts at an unseeded random vertex, so it is run
    ``czo_repeats`` times from the same pairwise maps.

    Returns
    -------
    zo_p2p : dict, pairwise+ZoomOut point maps; czo : list of ``(p2p dict, timings, cycle residual)``
    per Consistent ZoomOut run; tz : timings of pairwise+ZoomOut
    """
    from pyFM.FMN import FMN
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    n = len(tc.verts)
    with Clock() as c_basis:
        meshes = [TriMesh(v, f, area_normalize=True).process(k=n_eigs) for v, f in zip(tc.verts, tc.faces)]
    pair_fm, zo_p2p = {}, {}
    t_fit = [0.0, 0.0]
    t_zo = [0.0, 0.0]
    nit = (k_final - k) // step
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            with Clock() as c:
                fm = FunctionalMapping(meshes[i], meshes[j])
                fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=n_eigs, k_descr=n_eigs)
                fm.fit(K=(k, k), w_descr=1, w_lap=1e-2, w_dcomm=1e-1, w_orient=1e-1)
                pair_fm[(i, j)] = fm.FM_12
            t_fit = [t_fit[0] + c.wall, t_fit[1] + c.cpu]
            if not pairwise_zoomout:
                continue
            with Clock() as c:
                C = fm.zoomout_refine(nit=nit, step=step)
                zo_p2p[(j, i)] = fm.get_p2p(FM=C, n_jobs=1)  # vertex of j -> vertex of i
            t_zo = [t_zo[0] + c.wall, t_zo[1] + c.cpu]
    czo_runs = []
    for _ in range(czo_repeats):  # pyFM draws the first farthest point at random (unseeded): repeat
        with Clock() as c_czo:
            net = FMN(meshes, maps_dict={key: val.copy() for key, val in pair_fm.items()})
            net.zoomout_refine(nit=nit, step=step, subsample=1000, isometric=True, weight_type="icsm", n_jobs=1)
            # zoomout_refine ends with maps of size k_final; their point-to-point maps come from the
            # CCLB of those maps, as in its own iterations
            net.set_isometries(M=net.M)
            net.set_weights(weight_type="icsm")
            net.compute_W(M=net.M)
            net.compute_CLB()
            net.compute_CCLB(int(0.9 * net.M))
            net.compute_p2p(complete=True, n_jobs=1)
            czo_p2p = {(j, i): net.p2p[(i, j)] for (i, j) in net.edges}  # vertex of j -> vertex of i
        maps = {key: net.maps[key] for key in net.edges}
        czo_runs.append((czo_p2p, c_czo, maps))
    tz = {"basis": c_basis.wall, "pairwise_fit": t_fit[0], "zoomout": t_zo[0],
          "total": c_basis.wall + t_fit[0] + t_zo[0], "total_cpu": c_basis.cpu + t_fit[1] + t_zo[1]}
    czo = []
    for czo_p2p, c_czo, maps in czo_runs:
        czo.append((czo_p2p, {"basis": c_basis.wall, "pairwise_fit": t_fit[0], "consistent_zoomout": c_czo.wall,
                              "total": c_basis.wall + t_fit[0] + c_czo.wall,
                              "total_cpu": c_basis.cpu + t_fit[1] + c_czo.cpu}, fmap_cycle_residual(maps)))
    return zo_p2p, czo, tz


def time_lb_stage(tc, k: int = 100) -> dict:
    """Laplace–Beltrami stage alone, ours (:func:`laplace_beltrami_basis`, no cache) against pyFM's
    ``TriMesh(v, f, area_normalize=True).process(k)`` on the same meshes, same ``k``: process CPU and wall
    seconds summed over the meshes, and the CPU ratio ours / pyFM."""
    from pyFM.mesh import TriMesh

    from shellfit.correspondence import laplace_beltrami_basis

    ours, pyfm = [0.0, 0.0], [0.0, 0.0]
    for v, f in zip(tc.verts, tc.faces):
        kk = min(k, len(v) - 2)
        with Clock() as c:
            laplace_beltrami_basis(v, f, k=kk, cache=False)
        ours = [ours[0] + c.wall, ours[1] + c.cpu]
        with Clock() as c:
            TriMesh(v, f, area_normalize=True).process(k=kk, verbose=False)
        pyfm = [pyfm[0] + c.wall, pyfm[1] + c.cpu]
    return {"k": k, "ours_cpu_s": ours[1], "ours_wall_s": ours[0], "pyfm_cpu_s": pyfm[1], "pyfm_wall_s": pyfm[0],
            "cpu_ratio_ours_over_pyfm": ours[1] / max(pyfm[1], 1e-12)}


def plot_curves(results: dict, path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    cols = list(results)
    fig, axes = plt.subplots(1, len(cols), figsize=(3.6 * len(cols), 3.2), squeeze=False)
    for ax, name in zip(axes[0], cols):
        for meth, r in results[name]["methods"].items():
            ax.plot(r["curve_t"], r["curve_frac"], label=f"{meth} ({r['mean']:.3f})")
        ax.set_title(name)
        ax.set_xlabel("geodesic error / sqrt(area)")
        ax.set_xlim(0, 0.25)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("fraction of correspondences")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run_collection(name: str, data: Path, cfg: MatchConfig, pyfm: bool = True, seed: int | None = None,
                   czo_repeats: int = 1, geodesics: str = "auto", pyfm_zoomout: bool = True) -> dict:
    """All methods on one collection; evaluation (geodesics) timed apart from compute."""
    tc, A, S, info = build_collection(name, data, seed)
    entry = {"collection": name, **info, "num_vertices": [len(v) for v in tc.verts], "methods": {}, "timings": {},
             "cycle_residual": {}, "load_average_start": list(os.getloadavg()),
             "seed_role": info.get("split", "real collection (remeshing seed 7 fixed; no setting tuned on it)"),
             "evaluation": f"{N_ANCHORS} anchors per shape, geodesic distance predicted -> true match on the target "
                           f"(method in 'geodesics'), divided by sqrt(target area); mean over anchors per ordered "
                           f"pair, then mean and worst over pairs"}
    with Clock() as c_ev:
        ev = CollectionEvaluator(tc.verts, tc.faces, A, S, method=geodesics)
    entry["geodesics"] = ev.methods
    outputs = {}
    p2p, tm, cyc = run_ours(tc, cfg)
    outputs["shellfit groupwise"] = (p2p, tm, cyc)
    czo_runs = []
    if pyfm:
        zo, czo_runs, tz = run_pyfm(tc, czo_repeats=czo_repeats, pairwise_zoomout=pyfm_zoomout)
        if pyfm_zoomout:
            outputs["pyFM pairwise+ZoomOut"] = (zo, tz, None)
    eval_time = c_ev.wall
    names = list(outputs)
    maps = [outputs[k][0] for k in names] + [r[0] for r in czo_runs]
    with Clock() as c:
        evs = ev.evaluate(maps)
    eval_time += c.wall
    if czo_runs:  # report the run with the median mean error, keep all in the JSON
        ce = evs[len(names):]
        order = np.argsort([e["mean"] for e in ce])
        med = int(order[len(order) // 2])
        outputs["pyFM Consistent ZoomOut"] = (czo_runs[med][0], czo_runs[med][1], czo_runs[med][2])
        names.append("pyFM Consistent ZoomOut")
        evs = evs[:len(names) - 1] + [ce[med]]
        entry["pyfm_czo_repeats"] = [{k: e[k] for k in ("mean", "worst", "flipped")} | {"total": r[1]["total"],
                                      "total_cpu": r[1]["total_cpu"]} for e, r in zip(ce, czo_runs)]
    for meth, r in zip(names, evs):
        maps_, tm, cyc = outputs[meth]
        entry["methods"][meth] = r
        entry["timings"][meth] = tm
        if cyc is not None:
            entry["cycle_residual"][meth] = cyc
        print(f"{name:9s} {meth:26s} mean {r['mean']:.4f} worst {r['worst']:.4f} flipped {r['flipped']:2d}/"
              f"{len(r['pairs'])} compute {tm['total']:6.1f} s (cpu {tm['total_cpu']:6.1f} s)  "
              + ", ".join(f"{k} {v:.1f}" if not isinstance(v, (list, dict)) else f"{k} {v}" for k, v in tm.items()
                           if not k.startswith("total")), flush=True)
    if pyfm:
        entry["lb_stage"] = time_lb_stage(tc)
        lb = entry["lb_stage"]
        print(f"{name:9s} Laplace-Beltrami stage (k {lb['k']}): ours {lb['ours_cpu_s']:.2f} s CPU, pyFM "
              f"{lb['pyfm_cpu_s']:.2f} s CPU, ratio {lb['cpu_ratio_ours_over_pyfm']:.2f}", flush=True)
    for rep in entry.get("pyfm_czo_repeats", []):
        print(f"{name:9s}   pyFM Consistent ZoomOut run: mean {rep['mean']:.4f} worst {rep['worst']:.4f} "
              f"flipped {rep['flipped']} compute {rep['total']:.1f} s (cpu {rep['total_cpu']:.1f} s)", flush=True)
    entry["evaluation_seconds"] = eval_time
    entry["load_average_end"] = list(os.getloadavg())
    return entry


def provenance(argv) -> dict:
    """Command, commit and machine of a run (written into every result file)."""
    try:
        commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                                check=False).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                                    capture_output=True, text=True, check=False).stdout.strip())
    except OSError:  # pragma: no cover
        commit, dirty = "", None
    return {"command": " ".join(["python", "experiments/correspondence_groupwise.py", *argv]), "commit": commit,
            "dirty": dirty, "cpu_count": os.cpu_count(), "threads": torch.get_num_threads(),
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


SPLITS = {"development": "DEVELOPMENT_SEEDS", "evaluation": "EVALUATION_SEEDS"}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "correspondence"))
    ap.add_argument("--collections", default="bodies,faust,cactus,faces,bodymodel")
    ap.add_argument("--split", choices=list(SPLITS), default="development",
                    help="seeds of the generated families (tune on development only)")
    ap.add_argument("--seeds", default=None, help="comma-separated subset of the split's seeds")
    ap.add_argument("--no-pyfm", action="store_true", help="skip the pyFM baselines")
    ap.add_argument("--geodesics", choices=["auto", "heat"], default="auto",
                    help="auto: exact up to 10k vertices, heat above (published numbers); heat: quick development runs")
    ap.add_argument("--no-pyfm-zoomout", action="store_true",
                    help="skip pyFM's pairwise ZoomOut (its Consistent ZoomOut still runs)")
    ap.add_argument("--czo-repeats", type=int, default=1, help="pyFM Consistent ZoomOut runs (unseeded sampling)")
    ap.add_argument("--suffix", default="", help="appended to each result file's tag (e.g. _s12: a session's rerun "
                                                 "kept beside the previous files)")
    args = ap.parse_args(argv)
    import data_tools.correspondence_family as cf

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = MatchConfig()
    torch.set_num_threads(1)
    prov = provenance(argv)
    split_seeds = getattr(cf, SPLITS[args.split])
    seeds = split_seeds if args.seeds is None else tuple(int(x) for x in args.seeds.split(","))
    if not set(seeds) <= set(split_seeds):
        raise SystemExit(f"--seeds: {seeds} are not all {args.split} seeds {split_seeds}")
    for name in args.collections.split(","):
        runs = [(seed, f"{name}_{args.split}_seed{seed}") for seed in seeds] if name.startswith("family") \
            else [(None, name)]
        for seed, tag in runs:
            tag += args.suffix
            entry = run_collection(name, Path(args.data), cfg, pyfm=not args.no_pyfm, seed=seed,
                                   czo_repeats=args.czo_repeats, geodesics=args.geodesics,
                                   pyfm_zoomout=not args.no_pyfm_zoomout)
            entry["settings"] = {"shellfit": repr(cfg)}
            entry["provenance"] = prov
            (out / f"{tag}_results.json").write_text(json.dumps({tag: entry}, indent=1))
            plot_curves({tag: entry}, out / f"{tag}_curves.png")
            print(f"{tag} evaluation (geodesics {entry['geodesics']}) {entry['evaluation_seconds']:.1f} s; load "
                  f"average {entry['load_average_start'][0]:.1f} -> {entry['load_average_end'][0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

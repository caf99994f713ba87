"""Groupwise correspondence on independently remeshed real collections, side by side with pyFM.

Collections (from --data, default ../shared/data):
  bodies  FAUST tr_reg_000 (6890 vertices) remeshed 4 ways to 4.5k-7k vertices (same pose)
  faust   FAUST low_reg poses 0-5 (502 vertices), each remeshed to ~400-550 vertices
  cactus  cactus poses 0-4 (5261 vertices), each remeshed to 60-90 %
  faces   the 4 face expressions (7118 vertices), each remeshed to 60-90 %
  bodymodel  the bundled body model (BodyModel.default(), 1229 vertices, mean shape) in 5 poses,
          each remeshed to 80-120 %

Methods: ours (shellfit groupwise Stiefel maps + consistent ZoomOut), pyFM pairwise (WKS,
orientation term, ZoomOut) on every ordered pair, and pyFM Consistent ZoomOut (FMN) started from
the same pyFM pairwise maps. Reported per method: mean geodesic error over all ordered pairs
(Kim et al. 2011, Dijkstra on the target's edge graph, / sqrt(area)), worst pair, number of
left/right-flipped pairs (a pair is flipped when its mean error is larger than that of the same map
composed with the target's intrinsic reflection symmetry, found on the original pose-0 mesh by
mirroring across its best principal plane and nearest vertices), the functional cycle residual, and
compute time per stage (wall and process CPU seconds; the evaluation's geodesic distances are timed
separately and not included). Run single-threaded, as the numbers in the results were:

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
    python experiments/correspondence_groupwise.py [--data DIR] [--out DIR] [--collections bodies,faces]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shellfit.correspondence import (  # noqa: E402
    GeodesicErrors,
    MatchConfig,
    cumulative_curve,
    fmap_cycle_residual,
    make_test_collection,
    match_shapes,
    reflection_symmetry,
)
from shellfit.mesh import load_meshes  # noqa: E402


def build_collection(name: str, data: Path):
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
    return tc, sym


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


def evaluate(tc, sym, p2p: dict, ev: list) -> dict:
    """p2p[(i, j)]: vertex of i -> vertex of j."""
    per_pair, errs_all, flips = {}, [], 0
    for (i, j), p in sorted(p2p.items()):
        e = ev[j](p, tc.gt_p2p(i, j))
        es = ev[j](p, tc.gt_p2p_sym(i, j, sym)).mean()
        per_pair[f"{i}->{j}"] = float(e.mean())
        flips += int(e.mean() > es)
        errs_all.append(e)
    allv = np.concatenate(errs_all)
    t, frac = cumulative_curve(allv)
    vals = list(per_pair.values())
    return {"mean": float(np.mean(vals)), "worst": float(np.max(vals)), "flipped": flips, "pairs": per_pair,
            "curve_t": t.tolist(), "curve_frac": frac.tolist()}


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
            p2p = res.network.all_p2p()
    timings = dict(res.timings)
    timings["p2p"] = c_p2p.wall
    timings["total"] = total.wall
    timings["total_cpu"] = total.cpu
    timings["choice"] = list(res.choice)  # initial size each shape's final map comes from
    return p2p, timings, fmap_cycle_residual(res.network.fmaps())


def run_pyfm(tc, k=30, k_final=80, step=5, n_eigs=100, czo_repeats=3):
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


def run_collection(name: str, data: Path, cfg: MatchConfig, pyfm: bool = True) -> dict:
    """All methods on one collection; evaluation (Dijkstra geodesics) timed apart from compute."""
    tc, sym = build_collection(name, data)
    entry = {"num_vertices": [len(v) for v in tc.verts], "methods": {}, "timings": {}, "cycle_residual": {},
             "load_average_start": list(os.getloadavg())}
    ev = [GeodesicErrors(v, f) for v, f in zip(tc.verts, tc.faces)]
    outputs = {}
    p2p, tm, cyc = run_ours(tc, cfg)
    outputs["shellfit groupwise"] = (p2p, tm, cyc)
    czo_runs = []
    if pyfm:
        zo, czo_runs, tz = run_pyfm(tc)
        outputs["pyFM pairwise+ZoomOut"] = (zo, tz, None)
    eval_time = 0.0
    if czo_runs:  # report the run with the median mean error, keep all in the JSON
        with Clock() as c:
            evs = [evaluate(tc, sym, r[0], ev) for r in czo_runs]
        eval_time += c.wall
        order = np.argsort([e["mean"] for e in evs])
        med = int(order[len(order) // 2])
        outputs["pyFM Consistent ZoomOut"] = (czo_runs[med][0], czo_runs[med][1], czo_runs[med][2])
        entry["pyfm_czo_repeats"] = [{k: e[k] for k in ("mean", "worst", "flipped")} | {"total": r[1]["total"],
                                      "total_cpu": r[1]["total_cpu"]} for e, r in zip(evs, czo_runs)]
    for meth, (maps, tm, cyc) in outputs.items():
        with Clock() as c:
            entry["methods"][meth] = evaluate(tc, sym, maps, ev)
        eval_time += c.wall
        entry["timings"][meth] = tm
        if cyc is not None:
            entry["cycle_residual"][meth] = cyc
        r = entry["methods"][meth]
        print(f"{name:9s} {meth:26s} mean {r['mean']:.4f} worst {r['worst']:.4f} flipped {r['flipped']:2d}/"
              f"{len(r['pairs'])} compute {tm['total']:6.1f} s (cpu {tm['total_cpu']:6.1f} s)  "
              + ", ".join(f"{k} {v:.1f}" if not isinstance(v, list) else f"{k} {v}" for k, v in tm.items()
                           if not k.startswith("total")), flush=True)
    for rep in entry.get("pyfm_czo_repeats", []):
        print(f"{name:9s}   pyFM Consistent ZoomOut run: mean {rep['mean']:.4f} worst {rep['worst']:.4f} "
              f"flipped {rep['flipped']} compute {rep['total']:.1f} s (cpu {rep['total_cpu']:.1f} s)", flush=True)
    entry["evaluation_seconds"] = eval_time
    entry["load_average_end"] = list(os.getloadavg())
    return entry


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "correspondence"))
    ap.add_argument("--collections", default="bodies,faust,cactus,faces,bodymodel")
    ap.add_argument("--no-pyfm", action="store_true", help="skip the pyFM baselines")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    cfg = MatchConfig()
    torch.set_num_threads(1)
    for name in args.collections.split(","):
        entry = run_collection(name, Path(args.data), cfg, pyfm=not args.no_pyfm)
        entry["settings"] = {"shellfit": repr(cfg)}
        results[name] = entry
        (out / f"{name}_results.json").write_text(json.dumps({name: entry}, indent=1))
        plot_curves({name: entry}, out / f"{name}_curves.png")
        print(f"{name:9s} evaluation (geodesics, all methods) {entry['evaluation_seconds']:.1f} s; load average "
              f"{entry['load_average_start'][0]:.1f} -> {entry['load_average_end'][0]:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

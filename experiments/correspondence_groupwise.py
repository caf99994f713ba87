"""Groupwise correspondence on independently remeshed real collections, side by side with pyFM.

Collections (from --data, default ../shared/data):
  bodies  FAUST tr_reg_000 (6890 vertices) remeshed 4 ways to 4.5k-7k vertices (same pose)
  faust   FAUST low_reg poses 0-5 (502 vertices), each remeshed to ~400-550 vertices
  cactus  cactus poses 0-4 (5261 vertices), each remeshed to 60-90 %
  faces   the 4 face expressions (7118 vertices), each remeshed to 60-90 %

Methods: ours (shellfit groupwise Stiefel maps + consistent ZoomOut), pyFM pairwise (WKS,
orientation term, ZoomOut) on every ordered pair, and pyFM Consistent ZoomOut (FMN) started from
the same pyFM pairwise maps. Reported per method: mean geodesic error over all ordered pairs
(Kim et al. 2011, Dijkstra on the target's edge graph, / sqrt(area)), worst pair, number of
left/right-flipped pairs (a pair is flipped when its mean error is larger than that of the same map
composed with the target's intrinsic reflection symmetry, found on the original pose-0 mesh by
mirroring across its best principal plane and nearest vertices), the functional cycle residual, and
time per stage. Usage:

    python experiments/correspondence_groupwise.py [--data DIR] [--out DIR] [--collections bodies,faces]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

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
    else:
        raise ValueError(f"collection: unknown name {name!r}")
    V, F = V.numpy(), F.numpy()
    tc = make_test_collection(V, F, [int(t) for t in targets], seed=7)
    sym, _ = reflection_symmetry(V[0])
    return tc, sym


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


def run_ours(tc, cfg: MatchConfig):
    from shellfit.correspondence import clear_basis_cache

    clear_basis_cache()
    t0 = time.perf_counter()
    res = match_shapes(tc.verts, tc.faces, cfg)
    t1 = time.perf_counter()
    p2p = res.network.all_p2p()
    timings = dict(res.timings)
    timings["p2p"] = time.perf_counter() - t1
    timings["total"] = time.perf_counter() - t0
    return p2p, timings, fmap_cycle_residual(res.network.fmaps())


def run_pyfm(tc, k=30, k_final=80, step=5):
    """pyFM pairwise (WKS + orientation term, ZoomOut) and Consistent ZoomOut from the same pairwise maps."""
    from pyFM.FMN import FMN
    from pyFM.functional import FunctionalMapping
    from pyFM.mesh import TriMesh

    n = len(tc.verts)
    t0 = time.perf_counter()
    meshes = [TriMesh(v, f, area_normalize=True).process(k=100) for v, f in zip(tc.verts, tc.faces)]
    t_basis = time.perf_counter() - t0
    pair_fm, zo_p2p = {}, {}
    t_fit = t_zo = 0.0
    nit = (k_final - k) // step
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            t0 = time.perf_counter()
            fm = FunctionalMapping(meshes[i], meshes[j])
            fm.preprocess(n_descr=100, descr_type="WKS", subsample_step=5, k_process=100)
            fm.fit(K=(k, k), w_descr=1, w_lap=1e-2, w_dcomm=1e-1, w_orient=1e-1)
            pair_fm[(i, j)] = fm.FM_12
            t_fit += time.perf_counter() - t0
            t0 = time.perf_counter()
            C = fm.zoomout_refine(nit=nit, step=step)
            zo_p2p[(j, i)] = fm.get_p2p(FM=C)  # vertex of j -> vertex of i
            t_zo += time.perf_counter() - t0
    t0 = time.perf_counter()
    net = FMN(meshes, maps_dict={key: val.copy() for key, val in pair_fm.items()})
    net.zoomout_refine(nit=nit, step=step, subsample=1000, isometric=True, weight_type="icsm")
    # the refinement ends with maps only; extract point-to-point maps from the final CCLB as its
    # own iterations do (isometries, icsm weights, CLB, CCLB of 0.9 M, nearest neighbours)
    net.set_isometries(M=net.M)
    net.set_weights(weight_type="icsm")
    net.compute_W(M=net.M)
    net.compute_CLB()
    net.compute_CCLB(int(0.9 * net.M))
    net.compute_p2p(complete=True)
    czo_p2p = {(j, i): net.p2p[(i, j)] for (i, j) in net.edges}  # stored reversed: vertex of j -> i
    t_czo = time.perf_counter() - t0
    maps = {key: net.maps[key] for key in net.edges}
    timings = {"basis": t_basis, "pairwise_fit": t_fit, "pairwise_zoomout": t_zo, "consistent_zoomout": t_czo}
    return zo_p2p, czo_p2p, timings, fmap_cycle_residual(maps)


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results" / "correspondence"))
    ap.add_argument("--collections", default="bodies,faust,cactus,faces")
    ap.add_argument("--no-pyfm", action="store_true", help="skip the pyFM baselines")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    cfg = MatchConfig()
    for name in args.collections.split(","):
        tc, sym = build_collection(name, Path(args.data))
        ev = [GeodesicErrors(v, f) for v, f in zip(tc.verts, tc.faces)]
        entry = {"num_vertices": [len(v) for v in tc.verts], "methods": {}, "timings": {}, "cycle_residual": {}}
        p2p, tm, cyc = run_ours(tc, cfg)
        entry["methods"]["shellfit groupwise"] = evaluate(tc, sym, p2p, ev)
        entry["timings"]["shellfit groupwise"] = tm
        entry["cycle_residual"]["shellfit groupwise"] = cyc
        r = entry["methods"]["shellfit groupwise"]
        print(f"{name:7s} {'shellfit groupwise':26s} mean {r['mean']:.4f} worst {r['worst']:.4f} flipped "
              f"{r['flipped']:2d}/{len(r['pairs'])} time {tm['total']:6.1f} s  stages "
              + ", ".join(f"{k} {v:.1f}" for k, v in tm.items()), flush=True)
        if not args.no_pyfm:
            zo, czo, tp, cyc_p = run_pyfm(tc)
            entry["methods"]["pyFM pairwise+ZoomOut"] = evaluate(tc, sym, zo, ev)
            entry["methods"]["pyFM Consistent ZoomOut"] = evaluate(tc, sym, czo, ev)
            entry["timings"]["pyFM pairwise+ZoomOut"] = {"basis": tp["basis"], "pairwise_fit": tp["pairwise_fit"],
                                                         "zoomout": tp["pairwise_zoomout"],
                                                         "total": tp["basis"] + tp["pairwise_fit"] + tp["pairwise_zoomout"]}
            entry["timings"]["pyFM Consistent ZoomOut"] = {"basis": tp["basis"], "pairwise_fit": tp["pairwise_fit"],
                                                           "consistent_zoomout": tp["consistent_zoomout"],
                                                           "total": tp["basis"] + tp["pairwise_fit"] + tp["consistent_zoomout"]}
            entry["cycle_residual"]["pyFM Consistent ZoomOut"] = cyc_p
        results[name] = entry
        for meth, r in list(entry["methods"].items())[1:]:
            tt = entry["timings"].get(meth, {}).get("total", float("nan"))
            print(f"{name:7s} {meth:26s} mean {r['mean']:.4f} worst {r['worst']:.4f} flipped {r['flipped']:2d}/"
                  f"{len(r['pairs'])} time {tt:6.1f} s", flush=True)
        (out / "correspondence_results.json").write_text(json.dumps(results, indent=1))
        plot_curves(results, out / "correspondence_curves.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

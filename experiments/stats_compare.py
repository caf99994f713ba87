"""Shell PGA vs Shell PCA vs Euclidean PCA: compactness, leave-one-out generalisation and
specificity, with errors as mean vertex distance after rigid alignment and as elastic energy.

    python experiments/stats_compare.py [--datasets faust cactus] [--data ../shared/data]
        [--out experiments/results/stats_compare] [--executor process]

Writes ``stats_compare_<dataset>.json``, ``stats_compare.csv`` (one row per dataset, method,
metric, error and number of modes) and plots when the viewer / matplotlib are available.
"""
from __future__ import annotations

import csv
import functools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stats_common import Timer, load_dataset, machine, parser, setup_logging, write_json  # noqa: E402

METHODS = ("pga", "shell-pca", "pca")


def evaluate(args, name: str) -> dict:
    from shellfit.stats import ElasticError, VertexDistance, compactness, generalisation, make_model, specificity

    verts, faces, _, eta, units = load_dataset(args.data, name)
    n = verts.shape[0]
    errors = {"vertex_distance": VertexDistance(), "elastic_energy": ElasticError(faces, eta)}
    modes = list(range(0, n - 1)) if args.max_modes is None else list(range(0, min(n - 1, args.max_modes + 1)))
    out = {"dataset": name, "eta": eta, "steps": args.steps, "units": units, "num_shapes": n,
           "num_vertices": int(verts.shape[1]), "machine": machine(), "methods": {}}
    for method in args.methods:
        kw = {"method": args.pga_method} if method == "pga" else {}
        factory = functools.partial(make_model, method, eta=eta, steps=args.steps, n_modes=args.max_modes, **kw)
        rec = {}
        with Timer() as t:
            model = factory().fit(verts, faces)
        rec["fit_seconds"] = t.seconds
        rec["compactness"] = compactness(model)
        with Timer() as t:
            folds = None if args.folds is None else list(range(min(args.folds, n)))
            rec["generalisation"] = generalisation(factory, verts, faces, n_modes_list=modes, errors=errors,
                                                   executor=args.executor, max_workers=args.workers,
                                                   left_out=folds)
        rec["generalisation_seconds"] = t.seconds
        out["methods"][method] = rec
        write_json(Path(args.out) / f"stats_compare_{name}.json", out)  # partial results first
        with Timer() as t:
            spec_modes = [j for j in modes if 1 <= j <= model.num_modes_available]
            try:
                rec["specificity"] = specificity(model, verts, n_modes_list=spec_modes, num_samples=args.samples,
                                                 errors=errors, seed=0)
            except RuntimeError as exc:
                print(f"[{name}] {method}: specificity failed: {exc}")
                rec["specificity"] = {"n_modes": [], "error": str(exc),
                                      **{k: {"mean": [], "std": []} for k in errors}}
        rec["specificity_seconds"] = t.seconds
        g = rec["generalisation"]["vertex_distance"]["mean"]
        print(f"[{name}] {method}: fit {rec['fit_seconds']:.1f}s, LOO {rec['generalisation_seconds']:.1f}s, "
              f"spec {rec['specificity_seconds']:.1f}s; generalisation (vertex, {units}) "
              + " ".join(f"{x:.4g}" for x in g))
    return out


def write_csv(path: Path, results: list[dict]):
    from shellfit.mesh import atomic_path

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["dataset", "method", "metric", "error", "n_modes", "value", "std"])
        for res in results:
            for method, rec in res["methods"].items():
                comp = rec["compactness"]
                for j, (c, e) in enumerate(zip(comp["cumulative_variance"], comp["explained_variance"]), 1):
                    w.writerow([res["dataset"], method, "compactness", "explained_variance", j, e, ""])
                for metric in ("generalisation", "specificity"):
                    m = rec[metric]
                    for err in ("vertex_distance", "elastic_energy"):
                        for j, v, s in zip(m["n_modes"], m[err]["mean"], m[err]["std"]):
                            w.writerow([res["dataset"], method, metric, err, j, v, s])


def plots(out: Path, res: dict):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plots skipped: matplotlib not installed")
        return
    fig, ax = plt.subplots(1, 4, figsize=(17, 3.8))
    for method, rec in res["methods"].items():
        comp = rec["compactness"]
        ax[0].plot(comp["n_modes"], comp["explained_variance"], "o-", label=method)
        for k, (metric, err) in enumerate((("generalisation", "vertex_distance"), ("generalisation", "elastic_energy"),
                                           ("specificity", "vertex_distance")), 1):
            m = rec[metric]
            ax[k].plot(m["n_modes"], m[err]["mean"], "o-", label=method)
            ax[k].set_title(f"{metric} ({err})")
    ax[0].set_title("compactness (explained variance)")
    for a in ax:
        a.set_xlabel("modes")
        a.legend()
    fig.suptitle(f"{res['dataset']}: Shell PGA vs Shell PCA vs Euclidean PCA")
    fig.tight_layout()
    fig.savefig(out / f"stats_compare_{res['dataset']}.png", dpi=90)
    plt.close(fig)


def main(argv=None):
    p = parser(__doc__.splitlines()[0], "stats_compare")
    p.add_argument("--datasets", nargs="+", default=["faust"], choices=["faust", "cactus", "faces"])
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--samples", type=int, default=10, help="random samples per mode count (specificity)")
    p.add_argument("--max-modes", type=int, default=None, help="largest number of modes evaluated")
    p.add_argument("--pga-method", choices=["submanifold", "tangent"], default="submanifold",
                   help="Shell PGA reconstruction/sampling: the submanifold M_J or tangent shooting")
    p.add_argument("--folds", type=int, default=None,
                   help="leave out only the first F shapes in the generalisation test (default all)")
    args = p.parse_args(argv)
    setup_logging(args.verbose, args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.datasets:
        res = evaluate(args, name)
        write_json(out / f"stats_compare_{name}.json", res)
        if not args.no_pictures:
            plots(out, res)
        results.append(res)
    write_csv(out / "stats_compare.csv", results)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

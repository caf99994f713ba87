"""Shell PGA of the 9 FAUST training bodies (502 vertices; K = 4, eta = 1e-4), with Shell PCA and
Euclidean PCA alongside; projection of the held-out pose 009.

Reports the Gram matrix and its eigenvalues, explained variance and wall times, and writes the
mean and principal variations as meshes (and pictures when the viewer is installed).

    python experiments/stats_faust.py [--data ../shared/data] [--out experiments/results/stats_faust]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from stats_common import (Timer, load_dataset, machine, model_record, parser, save_model_meshes,  # noqa: E402
                          setup_logging, write_json)


def run(args, name: str = "faust", eta: float | None = None):
    from shellfit.stats import ElasticError, EuclideanPCA, ShellPCA, ShellPGA, mean_vertex_distance
    from shellfit.stats.demo import render_model_report

    verts, faces, test, eta_default, units = load_dataset(args.data, name)
    eta = eta if eta is not None else (args.eta if args.eta is not None else eta_default)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"dataset": name, "num_shapes": int(verts.shape[0]), "num_vertices": int(verts.shape[1]),
           "units": units, "eta": eta, "steps": args.steps, "variance_threshold": args.variance,
           "machine": machine(), "models": {}}
    err = ElasticError(faces, eta)

    saved = out / "model_pga.npz"
    if args.reuse and saved.is_file():
        from shellfit.stats import load_model

        pga = load_model(saved)
        t = Timer()
        t.seconds = pga.fit_seconds
        print(f"[{name}] reusing {saved} (fitted in {pga.fit_seconds:.1f}s)")
    else:
        with Timer() as t:
            pga = ShellPGA(eta=eta, steps=args.steps, variance=args.variance, executor=args.executor,
                           max_workers=args.workers).fit(verts, faces)
    pga.projection_iters = args.projection_iters
    res["models"]["pga"] = model_record(pga, t.seconds)
    print(f"[{name}] Shell PGA: {t.seconds:.1f}s, {pga.n_modes} modes for {args.variance:.0%} variance")
    print("  Gram eigenvalues (C, K^2-scaled): " + " ".join(f"{x:.4g}" for x in res["models"]["pga"]["gram_eigenvalues"]))
    print("  explained variance: " + " ".join(f"{x:.3f}" for x in pga.explained_variance()))
    pga.save(out / "model_pga.npz")

    for cls, key in ((ShellPCA, "shell-pca"), (EuclideanPCA, "pca")):
        with Timer() as t:
            m = (cls(eta=eta, variance=args.variance) if cls is ShellPCA else cls(variance=args.variance)).fit(verts, faces)
        res["models"][key] = model_record(m, t.seconds)
        print(f"[{name}] {key}: {t.seconds:.2f}s, explained variance: "
              + " ".join(f"{x:.3f}" for x in m.explained_variance()))
        res["models"][key]["_model"] = m

    if test is not None:
        res["projection"] = {}
        for key, m, kw in (("pga", pga, {}), ("pga-tangent", pga, {"method": "tangent"}),
                           ("shell-pca", res["models"]["shell-pca"]["_model"], {}),
                           ("pca", res["models"]["pca"]["_model"], {})):
            with Timer() as t:
                p = m.project(test, **kw)
            rec = p["reconstruction"]
            res["projection"][key] = {
                "seconds": t.seconds, "n_modes": int(p["coordinates"].shape[0]),
                "coordinates": np.asarray(p["coordinates"]).tolist(), "weights": np.asarray(p["weights"]).tolist(),
                "vertex_error": mean_vertex_distance(test, rec), "elastic_error": err(test, rec),
                "vertex_distance_to_mean": mean_vertex_distance(test, m.mean),
                "elastic_distance_to_mean": err(test, m.mean),
            }
            if "scale" in p:
                res["projection"][key]["scale"] = int(p["scale"])
                res["projection"][key]["energy"] = float(p["energy"])
            print(f"[{name}] project held-out shape with {key}: {t.seconds:.1f}s, "
                  f"vertex error {res['projection'][key]['vertex_error']:.4g} {units}, "
                  f"W {res['projection'][key]['elastic_error']:.4g}")
    for key in ("shell-pca", "pca"):
        res["models"][key].pop("_model")
    res["meshes"] = save_model_meshes(out, pga, faces)
    write_json(out / f"stats_{name}.json", res)  # numbers first; pictures may fail or be skipped
    if not args.no_pictures:
        res["pictures"] = render_model_report(out, pga, faces, f"Shell PGA of {name}", up="y",
                                              inputs=verts, table={"wall time (s)": res["models"]["pga"]["seconds"]})
    write_json(out / f"stats_{name}.json", res)
    print(f"wrote {out / f'stats_{name}.json'}")
    return res


def main(argv=None, name="faust", description=__doc__):
    p = parser(description.splitlines()[0], f"stats_{name}")
    p.add_argument("--steps", type=int, default=4)
    p.add_argument("--eta", type=float, default=None, help="bending weight (default: the data set's)")
    p.add_argument("--variance", type=float, default=0.99)
    p.add_argument("--reuse", action="store_true", help="load OUT/model_pga.npz instead of refitting Shell PGA")
    p.add_argument("--projection-iters", type=int, default=10, help="L-BFGS iterations of the PGA projection")
    args = p.parse_args(argv)
    setup_logging(args.verbose, args.threads)
    run(args, name)


if __name__ == "__main__":
    main()

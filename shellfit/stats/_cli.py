"""``shellfit build-model``, ``shellfit project`` and ``shellfit demo``."""
from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "build-model", help="build a statistical shape model (Euclidean PCA, Shell PCA, Shell PGA) from meshes",
        description="Build a statistical shape model from meshes in dense correspondence (same vertex "
                    "order and faces) and write it as a .npz model file.")
    p.add_argument("meshes", nargs="+", help="input meshes (PLY/OBJ/OFF...), at least 2, in dense correspondence")
    p.add_argument("--method", choices=["pca", "shell-pca", "pga"], default="pga",
                   help="model: Euclidean PCA after Procrustes, Shell PCA, or Shell PGA (default)")
    p.add_argument("--steps", type=int, default=4, help="K, time steps of each geodesic (Shell PGA; default 4)")
    p.add_argument("--eta", type=float, default=1e-3, help="bending weight of the shell energy (default 1e-3)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--modes", type=int, default=None, help="number of modes J to keep")
    g.add_argument("--variance", type=float, default=None,
                   help="keep the fewest modes explaining this fraction of the variance, e.g. 0.99")
    p.add_argument("--executor", choices=["serial", "process", "ray"], default="serial",
                   help="where independent geodesic computations run (Shell PGA; default serial)")
    p.add_argument("--workers", type=int, default=None, help="processes for --executor process")
    p.add_argument("--out", required=True, help="output model file (.npz)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_build_model)

    p = sub.add_parser(
        "project", help="project a mesh onto a model: weights, coordinates and reconstruction error",
        description="Project an unseen mesh (same topology as the model) onto a statistical shape model.")
    p.add_argument("model", help="model file written by build-model (.npz)")
    p.add_argument("mesh", help="mesh to project, in correspondence with the model")
    p.add_argument("--modes", type=int, default=None, help="modes to use (default: the model's)")
    p.add_argument("--out", default=None, help="write the reconstruction to this mesh file")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_project)

    p = sub.add_parser(
        "demo", help="build a Shell PGA model of a built-in bending-tube data set and write meshes and a report",
        description="The main demo: generates a small articulated data set (a bending, bulging tube; no "
                    "download), builds a Shell PGA model, and writes the model, the mean, the principal "
                    "variations and (when rendering is installed) pictures and an HTML report.")
    p.add_argument("--out", default="shellfit_demo", help="output folder (default ./shellfit_demo)")
    p.add_argument("--method", choices=["pca", "shell-pca", "pga"], default="pga", help="model (default pga)")
    p.add_argument("--shapes", type=int, default=8, help="number of generated shapes (default 8)")
    p.add_argument("--steps", type=int, default=4, help="K, geodesic time steps (default 4)")
    p.add_argument("--dataset", choices=["tube", "body"], default="tube",
                   help="generated data: a bending, bulging tube (default) or posed bodies of the bundled "
                        "low-resolution body model")
    p.add_argument("--eta", type=float, default=None, help="bending weight (default 1e-3 tube, 1e-4 body)")
    p.add_argument("--modes", type=int, default=3, help="modes to keep (default 3)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the data set (default 0)")
    p.add_argument("--executor", choices=["serial", "process", "ray"], default="serial")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_demo)


def _build_model(args) -> int:
    from shellfit.cli import CLIError, emit
    from shellfit.mesh import load_meshes
    from shellfit.stats.io import make_model

    if len(args.meshes) < 2:
        raise CLIError(f"need at least 2 meshes to build a model, got {len(args.meshes)}")
    if not str(args.out).endswith(".npz"):
        raise CLIError(f"--out: a model file must end in .npz, got {args.out}")
    if args.steps < 1:
        raise CLIError(f"--steps: expected a positive integer, got {args.steps}")
    verts, faces = load_meshes(args.meshes)
    kwargs = {"executor": args.executor, "max_workers": args.workers} if args.method == "pga" else {}
    model = make_model(args.method, eta=args.eta, steps=args.steps, n_modes=args.modes,
                       variance=args.variance, **kwargs).fit(verts, faces)
    path = model.save(args.out)
    payload = model.summary()
    payload["out"] = str(path)
    lines = [f"{args.method} model of {verts.shape[0]} shapes ({verts.shape[1]} vertices) in {model.fit_seconds:.2f}s",
             f"modes kept: {model.n_modes}",
             "eigenvalues: " + " ".join(f"{x:.4g}" for x in model.eigenvalues),
             "explained variance: " + " ".join(f"{x:.3f}" for x in model.explained_variance()),
             f"wrote {path}"]
    emit(args, payload, lines)
    return 0


def _project(args) -> int:
    from shellfit.cli import emit
    from shellfit.mesh import load_mesh, save_mesh, validate_same_topology
    from shellfit.stats.io import load_model
    from shellfit.stats.metrics import ElasticError, mean_vertex_distance

    model = load_model(args.model)
    verts, faces = load_mesh(args.mesh)
    validate_same_topology(model.faces, faces, model.mean.shape[0], verts.shape[0],
                           names=(f"model {Path(args.model).name}", Path(args.mesh).name))
    res = model.project(verts, n_modes=args.modes)
    rec = res["reconstruction"]
    payload = {
        "kind": model.kind,
        "n_modes": int(res["coordinates"].shape[0]),
        "coordinates": [float(x) for x in res["coordinates"]],
        "weights": [float(x) for x in res["weights"]],
        "vertex_error": mean_vertex_distance(verts, rec),
    }
    if model.kind != "pca":
        payload["elastic_error"] = ElasticError(model.faces, model.eta, model.mu, model.lam)(verts, rec)
    if args.out:
        payload["out"] = str(save_mesh(args.out, rec, model.faces))
    lines = [f"projected {args.mesh} onto {model.kind} model ({payload['n_modes']} modes)",
             "coordinates (sd): " + " ".join(f"{x:+.3f}" for x in payload["coordinates"]),
             "weights: " + " ".join(f"{x:.3f}" for x in payload["weights"]),
             f"mean vertex distance after rigid alignment: {payload['vertex_error']:.6g}"]
    if "elastic_error" in payload:
        lines.append(f"elastic energy W[mesh, reconstruction]: {payload['elastic_error']:.6g}")
    if args.out:
        lines.append(f"wrote {payload['out']}")
    emit(args, payload, lines)
    return 0


def _demo(args) -> int:
    from shellfit.cli import CLIError, emit
    from shellfit.stats.demo import run_demo

    if args.shapes < 2:
        raise CLIError(f"--shapes: need at least 2, got {args.shapes}")
    s = run_demo(args.out, method=args.method, num=args.shapes, steps=args.steps, eta=args.eta,
                 n_modes=args.modes, executor=args.executor, seed=args.seed, dataset=args.dataset)
    lines = [f"built a {s['kind']} model of {s['data']['num_shapes']} generated {s['data']['dataset']} shapes ({s['data']['num_vertices']} vertices) "
             f"in {s['seconds']:.1f}s",
             "eigenvalues: " + " ".join(f"{x:.4g}" for x in s["eigenvalues"]),
             "explained variance: " + " ".join(f"{x:.3f}" for x in s["explained_variance"]),
             f"wrote model, mean and {len(s['meshes']) - 1} variation meshes to {s['out']}/"]
    if s["pictures"]:
        lines.append("pictures: " + ", ".join(s["pictures"]))
    else:
        lines.append("pictures: skipped (rendering not available)")
    emit(args, s, lines)
    return 0

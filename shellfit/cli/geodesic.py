"""``shellfit geodesic`` and ``shellfit mean``."""
from __future__ import annotations

import re

from .common import add_command, add_solver_options, mesh_out, nonneg, out_dir, positive, positive_int, progress_enabled, ready

__all__ = ["register"]


def _path_files_only(folder) -> bool:
    """A geodesic output written before ``summary.json`` existed: only ``path_XX.ply`` files."""
    names = [p.name for p in folder.iterdir()]
    return bool(names) and all(re.fullmatch(r"path_\d{2,}\.ply", n) for n in names)


def register(sub) -> None:
    p = add_command(sub, "geodesic", inputs=("a", "b"), help="discrete geodesic between two shells",
                    description="Compute the K-step discrete geodesic between meshes A and B in shell space, "
                                "write the path meshes and print path energy, iterations, gradient norm and "
                                "time. --out is written as a whole (a temporary sibling folder swapped in), "
                                "so no file of an earlier, longer path survives.")
    p.add_argument("a", help="start mesh")
    p.add_argument("b", help="end mesh (same vertex order and faces)")
    p.add_argument("--steps", "-K", type=positive_int, default=4, help="number of steps K >= 1 (default 4)")
    p.add_argument("--eta", type=nonneg, default=1e-3, help="bending weight, >= 0 (default 1e-3)")
    p.add_argument("--init", choices=["multilevel", "nric", "hierarchical", "linear"], default="multilevel",
                   help="initial path (default multilevel: the library default of shellfit.geodesic.geodesic)")
    p.add_argument("--tol", type=positive, default=1e-8, help="gradient-norm tolerance (default 1e-8)")
    p.add_argument("--max-iter", type=positive_int, default=100)
    p.add_argument("--out", default=None,
                   help="folder for path_00.ply ... path_K.ply and summary.json (absent, empty or a previous "
                        "geodesic output, unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    add_solver_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_geodesic)

    m = add_command(sub, "mean", inputs=("meshes",), help="elastic average or geodesic (Frechet) mean of shells",
                    description="Elastic average argmin_s sum_i a_i W[s_i, s] of the meshes, or with --geodesic "
                                "the geodesic mean by the geodesic spider with K steps.")
    m.add_argument("meshes", nargs="+", help="input meshes in correspondence")
    m.add_argument("--weights", type=nonneg, nargs="+", default=None, help="non-negative weights, one per mesh")
    m.add_argument("--geodesic", action="store_true", help="geodesic (Frechet) mean instead of the elastic average")
    m.add_argument("--steps", "-K", type=positive_int, default=4, help="steps of the spider paths (with --geodesic)")
    m.add_argument("--eta", type=nonneg, default=1e-3)
    m.add_argument("--tol", type=positive, default=1e-8)
    m.add_argument("--max-iter", type=positive_int, default=100)
    m.add_argument("--out", default=None, help="output mesh file for the mean (.ply, .obj, .off, .stl)")
    add_solver_options(m)
    m.add_argument("--json", action="store_true")
    m.set_defaults(func=_mean)


def _load(paths):
    from shellfit.mesh import load_meshes, validate_mesh

    verts, faces = load_meshes(paths)
    for p, v in zip(paths, verts):
        validate_mesh(v, faces, name=str(p))
    return verts, faces


def _geodesic(args) -> int:
    dest = out_dir(args, "geodesic", legacy=_path_files_only) if args.out else None
    ready(args)

    from shellfit.geodesic import NewtonSettings, geodesic
    from shellfit.io.files import staged_dir, write_json
    from shellfit.mesh import save_mesh
    from shellfit.shell import DiscreteShell

    from .common import CLIError, check_finite, emit, solver_device

    dev, solver = solver_device(args)
    verts, faces = _load([args.a, args.b])
    shell = DiscreteShell(faces, eta=args.eta, num_verts=verts.shape[1]).to(dev)
    verts = verts.to(dev)
    res = geodesic(shell, verts[0], verts[1], args.steps, init=args.init,
                   settings=NewtonSettings(tol=args.tol, max_iter=args.max_iter, progress=progress_enabled(args),
                                           linear_solver=solver))
    if not res.converged:
        raise CLIError(f"the geodesic solver did not converge: |grad| = {res.grad_norm:.3e} after "
                       f"{res.iterations} iterations (tolerance {args.tol:g}); nothing written")
    out = res.summary()
    check_finite(out, "the geodesic")
    if dest is not None:
        with staged_dir(dest) as tmp:
            for k, s in enumerate(res.path.cpu()):
                save_mesh(tmp / f"path_{k:02d}.ply", s, faces)
            write_json(tmp / "summary.json", {"command": "geodesic", "a": str(args.a), "b": str(args.b),
                                              "steps": args.steps, "eta": args.eta,
                                              "device": str(dev), "linear_solver": solver, **out})
        out["out"] = str(dest)
    emit(args, out, [f"path energy: {out['energy']:.12g}", f"iterations:  {out['iterations']}",
                     f"grad norm:   {out['grad_norm']:.3e}", f"seconds:     {out['seconds']:.3f}"]
         + ([f"wrote {out['out']}/path_00..{args.steps:02d}.ply"] if args.out else []))
    return 0


def _mean(args) -> int:
    from .common import CLIError

    if len(args.meshes) < 2:
        raise CLIError(f"meshes: expected at least two meshes, got {len(args.meshes)}")
    if args.weights is not None and len(args.weights) != len(args.meshes):
        raise CLIError(f"--weights: expected {len(args.meshes)} values, got {len(args.weights)}")
    if args.weights is not None and not sum(args.weights) > 0:
        raise CLIError("--weights: expected at least one positive weight")
    if args.out:
        mesh_out(args.out)
    ready(args)

    from shellfit.geodesic import NewtonSettings, elastic_average, geodesic_mean
    from shellfit.mesh import save_mesh
    from shellfit.shell import DiscreteShell

    from .common import check_finite, emit, solver_device

    dev, solver = solver_device(args)
    verts, faces = _load(args.meshes)
    shell = DiscreteShell(faces, eta=args.eta, num_verts=verts.shape[1]).to(dev)
    verts = verts.to(dev)
    st = NewtonSettings(tol=args.tol, max_iter=args.max_iter, progress=progress_enabled(args), linear_solver=solver)
    if args.geodesic:
        # the joint spider Newton factorises on the CPU; with CG the alternating sweeps use Newton-CG
        method = "newton" if solver == "direct" else "alternating"
        r = geodesic_mean(shell, verts, args.steps, weights=args.weights, settings=st, method=method)
        x, summ = r.mean, r.summary()
    else:
        r = elastic_average(shell, verts, weights=args.weights, settings=st)
        x, summ = r.x, r.summary()
    if not summ["converged"]:
        raise CLIError(f"the mean did not converge: |grad| = {summ['grad_norm']:.3e} after "
                       f"{summ['iterations']} iterations; nothing written")
    check_finite(summ, "the mean")
    if args.out:
        save_mesh(args.out, x.cpu(), faces)
        summ["out"] = args.out
    emit(args, summ, [f"energy:     {summ['energy']:.12g}", f"iterations: {summ['iterations']}",
                      f"grad norm:  {summ['grad_norm']:.3e}", f"seconds:    {summ['seconds']:.3f}"]
         + ([f"wrote {args.out}"] if args.out else []))
    return 0

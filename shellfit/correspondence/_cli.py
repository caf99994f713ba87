"""``shellfit match``: groupwise cycle-consistent correspondence of a collection of meshes."""
from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "match",
        help="dense cycle-consistent correspondence between meshes (groupwise functional maps)",
        description="Match two or more near-isometric meshes (any vertex counts and connectivity) with "
                    "groupwise functional maps. Writes, for every ordered pair (i, j), DIR/p2p_i_j.npy "
                    "(for each vertex of mesh i the index of its match on mesh j) and DIR/fmap_i_j.npy "
                    "(the k x k functional map from i to j), plus DIR/latent.npz and DIR/summary.json. "
                    "The folder is written in a temporary place and renamed, so it is never half-written.",
    )
    p.add_argument("meshes", nargs="+", help="mesh files (PLY/OBJ/OFF...), at least two")
    p.add_argument("--out", required=True, help="output folder (replaced if it exists)")
    p.add_argument("--k", type=int, default=30, help="size of the initial maps (default 30)")
    p.add_argument("--k-final", type=int, default=80, help="map size after ZoomOut refinement (default 80)")
    p.add_argument("--refine", choices=["zoomout", "icp", "none"], default="zoomout",
                   help="refinement: consistent ZoomOut (default), groupwise spectral ICP, or none")
    p.add_argument("--k-alternatives", default="20",
                   help="comma-separated further initial map sizes, each run through the whole pipeline, the final "
                        "maps chosen per shape by the Dirichlet energy of the point maps (default 20; 'none' off)")
    p.add_argument("--reference", default="auto", help="reference shape index or 'auto' (spectral medoid)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_match)


def _match(args) -> int:
    import json
    import os
    import shutil
    import tempfile
    import time
    from pathlib import Path

    import numpy as np

    from shellfit.cli import CLIError, emit
    from shellfit.mesh import load_mesh, validate_mesh

    from .evaluation import fmap_cycle_residual, p2p_cycle_residual
    from .pipeline import MatchConfig, match_shapes

    if len(args.meshes) < 2:
        raise CLIError(f"meshes: expected at least two mesh files, got {len(args.meshes)}")
    ref = args.reference
    if ref != "auto":
        try:
            ref = int(ref)
        except ValueError:
            raise CLIError(f"--reference: expected 'auto' or an integer, got {args.reference!r}") from None
    alt = args.k_alternatives.strip().lower()
    try:
        alts = () if alt in ("", "none") else tuple(int(a) for a in alt.split(","))
    except ValueError:
        raise CLIError(f"--k-alternatives: expected comma-separated integers or 'none', got {args.k_alternatives!r}") from None
    t0 = time.perf_counter()
    verts, faces = [], []
    for path in args.meshes:
        v, f = load_mesh(path)
        validate_mesh(v, f, name=Path(path).name)
        verts.append(v.numpy())
        faces.append(f.numpy())
    t_load = time.perf_counter() - t0
    cfg = MatchConfig(k=args.k, k_final=args.k_final, refine=args.refine, reference=ref,
                      k_start=min(20, args.k), k_alternatives=alts)
    res = match_shapes(verts, faces, cfg)
    net = res.network
    t0 = time.perf_counter()
    p2p = net.all_p2p()
    t_p2p = time.perf_counter() - t0
    fmaps = net.fmaps()
    areas = [b.area / b.scale**2 for b in net.bases]
    summary = {
        "meshes": [str(m) for m in args.meshes],
        "num_vertices": [int(len(v)) for v in verts],
        "k": net.k,
        "refine": args.refine,
        "reference": net.reference,
        "timings_s": {"load": t_load, **res.timings, "p2p": t_p2p},
        "fmap_cycle_residual": fmap_cycle_residual(fmaps),
        "p2p_cycle_residual": p2p_cycle_residual(p2p, verts, areas),
        "orthonormality_error": net.orthonormality_error(),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for (i, j), m in p2p.items():
            np.save(tmp / f"p2p_{i}_{j}.npy", m)
            np.save(tmp / f"fmap_{i}_{j}.npy", fmaps[(i, j)])
        np.savez(tmp / "latent.npz", Y=net.Y, reference=net.reference,
                 evals=np.stack([b.evals[: net.k] for b in net.bases]))
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    tm = summary["timings_s"]
    lines = [f"matched {len(verts)} meshes ({', '.join(str(n) for n in summary['num_vertices'])} vertices), "
             f"k = {net.k}, reference {net.reference}, refine = {args.refine}",
             "timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in tm.items()) + f" (total {sum(tm.values()):.2f} s)",
             f"cycle residual: functional {summary['fmap_cycle_residual']:.2e}, "
             f"point-to-point {summary['p2p_cycle_residual']:.4f} (mean 3-cycle drift / sqrt(area))",
             f"wrote {2 * len(p2p)} maps to {out}"]
    emit(args, summary, lines)
    return 0

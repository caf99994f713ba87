"""``shellfit match``: groupwise cycle-consistent correspondence of a collection of meshes."""
from __future__ import annotations

from .common import add_command, log_progress, out_dir, positive_int, ready

__all__ = ["register"]


def _legacy_match(folder) -> bool:
    """A match output written before summaries named their command."""
    import json

    try:
        d = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(d, dict) and "fmap_cycle_residual" in d and (folder / "latent.npz").is_file()


def register(sub) -> None:
    p = add_command(
        sub, "match", inputs=("meshes",),
        help="dense cycle-consistent correspondence between meshes (groupwise functional maps)",
        description="Match two or more near-isometric meshes (any vertex counts and connectivity) with "
                    "groupwise functional maps. Writes, for every ordered pair (i, j), DIR/p2p_i_j.npy "
                    "(for each vertex of mesh i the index of its match on mesh j) and DIR/fmap_i_j.npy "
                    "(the k x k functional map from i to j), plus DIR/latent.npz and DIR/summary.json. "
                    "The folder is written in a temporary place and swapped in, so it is never half-written.",
    )
    p.add_argument("meshes", nargs="+", help="mesh files (PLY/OBJ/OFF...), at least two")
    p.add_argument("--out", required=True,
                   help="output folder: absent, empty or a previous match output (else refused unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty --out folder")
    p.add_argument("--k", type=positive_int, default=30, help="size of the initial maps (default 30)")
    p.add_argument("--k-final", type=positive_int, default=None,
                   help="map size after ZoomOut refinement (default: the library's, MatchConfig.k_final)")
    p.add_argument("--refine", choices=["zoomout", "icp", "none"], default="zoomout",
                   help="refinement: consistent ZoomOut (default), groupwise spectral ICP, or none")
    p.add_argument("--k-alternatives", default="20",
                   help="comma-separated further initial map sizes, each run through the whole pipeline, the final "
                        "maps chosen per shape by the Dirichlet energy of the point maps (default 20; 'none' off)")
    p.add_argument("--reference", default="auto", help="reference shape index or 'auto' (spectral medoid)")
    p.add_argument("--strict", action="store_true",
                   help="refuse raw meshes instead of repairing them (inconsistent winding, duplicate vertices, "
                        "several components, non-manifold vertices, small holes); by default they are repaired "
                        "with a warning, vertex order kept")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_match)


def _match(args) -> int:
    from .common import CLIError

    if len(args.meshes) < 2:
        raise CLIError(f"meshes: expected at least two mesh files, got {len(args.meshes)}")
    ref = args.reference
    if ref != "auto":
        try:
            ref = int(ref)
        except ValueError:
            raise CLIError(f"--reference: expected 'auto' or an integer, got {args.reference!r}") from None
        if not 0 <= ref < len(args.meshes):
            raise CLIError(f"--reference: expected an index in [0, {len(args.meshes)}), got {ref}")
    alt = args.k_alternatives.strip().lower()
    try:
        alts = () if alt in ("", "none") else tuple(int(a) for a in alt.split(","))
    except ValueError:
        raise CLIError(f"--k-alternatives: expected comma-separated integers or 'none', "
                       f"got {args.k_alternatives!r}") from None
    if any(a < 1 for a in alts):
        raise CLIError(f"--k-alternatives: expected positive integers, got {args.k_alternatives!r}")
    out = out_dir(args, "match", legacy=_legacy_match)
    ready(args)

    import re
    import time
    import warnings
    from dataclasses import replace
    import numpy as np

    from shellfit.correspondence.evaluation import fmap_cycle_residual, p2p_cycle_residual
    from shellfit.correspondence.pipeline import MatchConfig, match_shapes
    from shellfit.io.files import staged_dir, write_json
    from shellfit.mesh import load_mesh

    from .common import check_finite, emit

    t0 = time.perf_counter()
    verts, faces = [], []
    for path in args.meshes:
        v, f = load_mesh(path)
        verts.append(v.numpy())
        faces.append(f.numpy())
    t_load = time.perf_counter() - t0
    cfg = MatchConfig(k=args.k, refine=args.refine, reference=ref, k_start=min(20, args.k), k_alternatives=alts)
    if args.k_final is not None:
        cfg = replace(cfg, k_final=args.k_final)
    with log_progress(args, "match"), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # repairs are logged by the library (stderr) and listed in the summary
        try:
            res = match_shapes(verts, faces, cfg, strict=args.strict)
        except ValueError as exc:  # a mesh that cannot be repaired (or, with --strict, one that needs it)
            msg = re.sub(r"^mesh (\d+):", lambda m: f"{args.meshes[int(m.group(1))]}:", str(exc))
            raise CLIError(msg) from None
    net = res.network
    t0 = time.perf_counter()
    p2p = res.all_p2p()  # input vertex numbering (-1 for vertices a repair dropped)
    t_p2p = time.perf_counter() - t0
    fmaps = net.fmaps()
    areas = [b.area / b.scale**2 for b in net.bases]
    working = [b.verts / b.scale for b in net.bases]  # the (repaired) meshes the maps were computed on
    summary = {
        "command": "match",
        "meshes": [str(m) for m in args.meshes],
        "num_vertices": [int(len(v)) for v in verts],
        "k": net.k,
        "refine": args.refine,
        "reference": net.reference,
        "timings_s": {"load": t_load, **res.timings, "p2p": t_p2p},
        "fmap_cycle_residual": fmap_cycle_residual(fmaps),
        "p2p_cycle_residual": p2p_cycle_residual(net.all_p2p(), working, areas),
        "repairs": [list(getattr(m, "actions", ())) for m in res.meshes],
        "orthonormality_error": net.orthonormality_error(),
    }
    check_finite(summary, "the matching")
    with staged_dir(out) as tmp:
        for (i, j), m in p2p.items():
            np.save(tmp / f"p2p_{i}_{j}.npy", m)
            np.save(tmp / f"fmap_{i}_{j}.npy", fmaps[(i, j)])
        np.savez(tmp / "latent.npz", Y=net.Y, reference=net.reference,
                 evals=np.stack([b.evals[: net.k] for b in net.bases]))
        write_json(tmp / "summary.json", summary)
    tm = summary["timings_s"]
    lines = [f"matched {len(verts)} meshes ({', '.join(str(n) for n in summary['num_vertices'])} vertices), "
             f"k = {net.k}, reference {net.reference}, refine = {args.refine}",
             "timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in tm.items()) + f" (total {sum(tm.values()):.2f} s)",
             f"cycle residual: functional {summary['fmap_cycle_residual']:.2e}, "
             f"point-to-point {summary['p2p_cycle_residual']:.4f} (mean 3-cycle drift / sqrt(area))",
             f"wrote {2 * len(p2p)} maps to {out}"]
    emit(args, summary, lines)
    return 0

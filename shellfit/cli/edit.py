"""``shellfit edit``: model-constrained mesh editing with a Shell PGA model."""
from __future__ import annotations

from .common import CLIError, add_command, mesh_out, nonneg_int, positive, positive_int, ready

__all__ = ["register"]


def register(sub) -> None:
    p = add_command(sub, "edit", inputs=("model", "handles"), help="model-constrained mesh editing with a Shell PGA model",
                    description="Find the shape of a Shell PGA model (submanifold weights and rigid motion) "
                                "nearest to the handle targets, then the least-elastic-energy correction "
                                "W[s_model, s] meeting them exactly (default) or softly (--soft W). "
                                'Handles JSON: {"indices": [i, ...], "targets": [[x, y, z], ...]} '
                                "(0-based vertices of the model, model units). Nothing is written unless "
                                "every output can be.")
    p.add_argument("model", help="Shell PGA model .npz (shellfit build-model --method pga)")
    p.add_argument("--handles", required=True, help="handles JSON file")
    p.add_argument("--out", required=True, help="output mesh (.ply, .obj, .off, .stl)")
    p.add_argument("--soft", type=positive, default=None, metavar="W", help="soft constraints with weight W > 0")
    p.add_argument("--modes", type=positive_int, default=None, help="submanifold modes J (default: the model's)")
    p.add_argument("--fit-iters", type=nonneg_int, default=2, help="model-space fit iterations, >= 0 (default 2)")
    p.add_argument("--model-out", default=None, help="also write the model-space shape (.ply)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_edit)


def _edit(args) -> int:
    out = mesh_out(args.out)
    model_out = mesh_out(args.model_out, "--model-out") if args.model_out else None
    if model_out is not None and model_out.resolve() == out.resolve():
        raise CLIError(f"--model-out {model_out}: is the same file as --out")
    ready(args)

    from shellfit.fitting import ModelEditor, load_handles
    from shellfit.fitting.shape_space import validate_handles
    from shellfit.io.files import atomic_path
    from shellfit.mesh import save_mesh
    from shellfit.stats import load_model

    from .common import check_finite, emit, naming

    with naming(args.model, "not a readable model file"):
        model = load_model(args.model)
    if model.kind != "pga":
        raise CLIError(f"{args.model}: holds a {model.kind!r} model; editing needs a Shell PGA model "
                       f"(shellfit build-model --method pga)")
    with naming(args.handles, "handles"):
        idx, tg = load_handles(args.handles)
        validate_handles(idx, tg, int(model.mean.shape[0]))
    editor = ModelEditor(model, args.modes, fit_iters=args.fit_iters)
    mode = "hard" if args.soft is None else "soft"
    res = editor.edit(idx, tg, mode=mode, weight=args.soft if args.soft is not None else 1.0)
    summary = {**res.summary(), "handles": len(idx), "out": str(out)}
    if mode == "hard":
        summary["weight"] = None  # no weight in a hard edit (the library reports NaN: not JSON)
    if model_out is not None:
        summary["model_out"] = str(model_out)
    check_finite(summary, "the edit")
    # both files or neither: temporary files renamed only when both are written
    with atomic_path(out) as t_out:
        save_mesh(t_out, res.verts, model.faces)
        if model_out is not None:
            with atomic_path(model_out) as t_model:
                save_mesh(t_model, res.model_verts, model.faces)
    emit(args, summary, [f"{mode} edit with {len(idx)} handles: max handle error {res.handle_error:.3g} "
                         f"(model space {res.model_handle_error:.3g}), W[model, edit] = {res.energy:.4g}",
                         f"{res.seconds:.2f} s (model fit {res.timings['model_fit']:.2f} s, "
                         f"correction {res.timings['correction']:.2f} s)",
                         f"wrote {out}" + (f" and {model_out}" if model_out is not None else "")])
    return 0

"""``shellfit body info|sample`` and ``shellfit c3d info``."""
from __future__ import annotations

from pathlib import Path

__all__ = ["register"]


def _floats(text: str, name: str):
    import numpy as np
    p = Path(text)
    if p.suffix in (".npy", ".txt"):
        if not p.is_file():
            raise FileNotFoundError(f"{name}: file not found: {p}")
        return np.load(p) if p.suffix == ".npy" else np.loadtxt(p)
    try:
        return np.asarray([float(x) for x in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{name}: expected comma-separated numbers or a .npy/.txt file, got {text!r}") from None


def _load(model_arg: str):
    import torch

    from shellfit.body import BodyModel
    if model_arg == "default":
        return BodyModel.default(dtype=torch.float64)
    p = Path(model_arg)
    if not p.is_file():
        raise FileNotFoundError(f"body model file not found: {p}")
    return BodyModel.from_file(p, dtype=torch.float64)


def _body_info(args) -> int:
    from shellfit.body.anny import is_anny_model
    from shellfit.cli import emit
    m = _load(args.model)
    payload = {
        "vertices": m.num_vertices, "faces": int(m.faces.shape[0]), "joints": m.num_joints, "betas": m.num_betas,
        "joint_mode": m.joint_mode, "pose_correctives": m.posedirs is not None,
        "influences_per_vertex": int(m.skin_indices.shape[1]), "name": m.meta.get("name", ""),
        "units": m.meta.get("units", ""), "license": m.meta.get("license", ""),
        "anny_phenotypes": [str(s) for s in m.extras.get("anny_phenotype_labels", [])] if is_anny_model(m) else [],
        "root_joint": m.joint_names[0],
    }
    lines = [f"{k}: {v}" for k, v in payload.items() if v not in ("", [])]
    emit(args, payload, lines)
    return 0


def _body_sample(args) -> int:
    import numpy as np
    import torch

    from shellfit.body.anny import is_anny_model, phenotype_to_betas
    from shellfit.cli import CLIError, emit
    from shellfit.mesh.io import save_mesh
    m = _load(args.model)
    if args.betas is not None and args.phenotype is not None:
        raise CLIError("give --betas or --phenotype, not both")
    if args.phenotype is not None:
        if not is_anny_model(m):
            raise CLIError("--phenotype needs a model exported from Anny")
        vals = {}
        for item in args.phenotype.split(","):
            if "=" not in item:
                raise ValueError(f"--phenotype: expected name=value pairs, got {item!r}")
            k, v = item.split("=", 1)
            vals[k.strip()] = float(v)
        betas = phenotype_to_betas(m, vals)
    elif args.betas is not None:
        betas = torch.as_tensor(_floats(args.betas, "--betas"), dtype=torch.float64).reshape(1, -1)
    else:
        betas = phenotype_to_betas(m) if is_anny_model(m) else torch.zeros(1, m.num_betas, dtype=torch.float64)
    J = m.num_joints
    if args.pose is not None:
        pose = torch.as_tensor(_floats(args.pose, "--pose"), dtype=torch.float64).reshape(-1)
        if pose.numel() not in (3 * (J - 1), 3 * J):
            raise ValueError(f"--pose: expected {3 * (J - 1)} or {3 * J} axis-angle values, got {pose.numel()}")
        pose = pose.reshape(1, -1, 3)
    else:
        g = torch.Generator().manual_seed(args.seed)
        pose = args.random_pose * torch.randn(1, J - 1, 3, dtype=torch.float64, generator=g)
    out = m(betas, pose)
    path = save_mesh(args.out, out.vertices[0], m.faces)
    emit(args, {"out": str(path), "vertices": m.num_vertices, "height": float(np.ptp(out.vertices[0].numpy(), 0).max())},
         [f"wrote {path} ({m.num_vertices} vertices)"])
    return 0


def _c3d_info(args) -> int:
    from data_tools.c3d import read_c3d
    from shellfit.cli import emit
    seq = read_c3d(args.file)
    s = seq.summary()
    payload = {k: s[k] for k in ("frames", "markers", "rate", "units", "missing_ratio", "labels")}
    payload["source_units"] = s["source_units"]
    lines = [f"frames: {s['frames']}", f"markers: {s['markers']}", f"rate: {s['rate']:g} Hz",
             f"units: {s['units']} (file: {s['source_units']})", f"missing_ratio: {s['missing_ratio']:.4f}",
             "labels: " + ", ".join(s["labels"][:12]) + (" ..." if len(s["labels"]) > 12 else "")]
    emit(args, payload, lines)
    return 0


def register(sub) -> None:
    """Add the ``body`` and ``c3d`` subcommands."""
    body = sub.add_parser("body", help="body models: inspect, sample meshes",
                          description="Inspect a body model file or write a shaped, posed mesh.")
    bsub = body.add_subparsers(dest="body_command", metavar="ACTION")
    info = bsub.add_parser("info", help="print the sizes and metadata of a body model",
                           description="Print the sizes and metadata of a body model (.npz/.pkl, or 'default').")
    info.add_argument("model", help="model file (our .npz, SMPL .npz/.pkl) or 'default'")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_body_info)
    sample = bsub.add_parser("sample", help="write a mesh for given shape and pose",
                             description="Write the mesh of a body model for given shape and pose.")
    sample.add_argument("model", help="model file or 'default'")
    sample.add_argument("--betas", default=None, help="comma-separated shape coefficients or a .npy/.txt file")
    sample.add_argument("--phenotype", default=None, help="Anny models: e.g. 'age=0.3,height=0.8,gender=1'")
    sample.add_argument("--pose", default=None, help="axis-angle values (3(J-1) or 3J) or a .npy/.txt file")
    sample.add_argument("--random-pose", type=float, default=0.0, help="std of a random axis-angle pose (radians)")
    sample.add_argument("--seed", type=int, default=0)
    sample.add_argument("--out", required=True, help="output mesh (.ply/.obj)")
    sample.add_argument("--json", action="store_true", help="print JSON")
    sample.set_defaults(func=_body_sample)
    body.set_defaults(func=lambda a: (body.print_help(), 2)[1])

    c3d = sub.add_parser("c3d", help="motion-capture C3D files", description="Inspect C3D motion-capture files.")
    csub = c3d.add_subparsers(dest="c3d_command", metavar="ACTION")
    ci = csub.add_parser("info", help="frames, markers, rate, units, missing ratio, labels",
                         description="Print frames, markers, rate, units (points in metres), missing ratio, labels.")
    ci.add_argument("file", help="a .c3d file")
    ci.add_argument("--json", action="store_true", help="print JSON")
    ci.set_defaults(func=_c3d_info)
    c3d.set_defaults(func=lambda a: (c3d.print_help(), 2)[1])

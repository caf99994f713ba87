"""Export the open Anny body model (PyPI ``anny``, NAVER LABS, Apache-2.0; MakeHuman CC0 data)
to shellfit's body-model ``.npz`` format (see :mod:`shellfit.body.io`).

What is exported, for a given Anny topology (``anny``: 13718 vertices; ``notoes_collapse10pc``:
1229 vertices, the bundled default), with Anny's default rig (104 bones), phenotypes
``gender, age, muscle, weight, height, proportions``, no local changes, no facial actions:

- ``v_template``, ``faces``, ``shapedirs`` (Anny's compact phenotype basis, K = 136);
- blend-shaped joints: the bone heads ``joint_template + joint_shapedirs @ betas``;
- sparse skinning weights (9 per vertex) and the kinematic tree;
- the nonlinear phenotype -> betas map and Anny's rest/reference bone orientations as ``anny_*``
  extras, evaluated by :mod:`shellfit.body.anny`.

Anny's own skinning is plain LBS (``warp_lbs``/``lbs``); its optional ``dqs`` is available in
:class:`shellfit.body.BodyModel` as ``skinning="dqs"``.

Usage::

    ANNY_CACHE_DIR=/tmp/anny_cache WARP_CACHE_PATH=/tmp/warp_cache \\
        python -m data_tools.export_anny --topology notoes_collapse10pc --dtype float32 \\
        --out shellfit/body/assets/anny_lowres.npz

The first build of an Anny topology takes minutes and caches about 1 GB under ``ANNY_CACHE_DIR``
(``--cache-dir`` sets it for this run).
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np
import torch

__all__ = ["build_anny", "anny_model_arrays", "export_anny", "export_default_markers", "main"]

log = logging.getLogger(__name__)

ATTRIBUTION = (
    "Anny body model (https://github.com/naver/anny, PyPI 'anny'), (c) 2025 NAVER Corp., "
    "Apache License 2.0; based on MakeHuman assets released under CC0. Exported to the shellfit "
    "format by data_tools/export_anny.py."
)


def _import_anny():
    try:
        import anny  # noqa: F401
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the Anny export needs the optional 'anny' package: pip install 'shellfit[anny]'") from exc
    return anny


def build_anny(topology: str = "notoes_collapse10pc", cache_dir: str | None = None):
    """Build (or load from Anny's cache) an ``anny.Anny`` model with plain LBS skinning.

    Parameters
    ----------
    topology : str
        Anny topology name (``"anny"`` full resolution, ``"notoes_collapse10pc"``, ...).
    cache_dir : str or None
        Anny cache folder for this process (default: ``ANNY_CACHE_DIR`` or ``~/.cache/anny``).

    Returns
    -------
    anny.Anny
    """
    anny = _import_anny()
    if cache_dir is not None:
        from anny.paths import set_anny_cache_path
        set_anny_cache_path(cache_dir)
    return anny.Anny(topology=topology, skinning_method="lbs")


def anny_model_arrays(m, dtype=np.float64, topology: str = "") -> dict:
    """The arrays of an ``anny.Anny`` model in shellfit's file layout.

    Parameters
    ----------
    m : anny.Anny
    dtype : numpy dtype
        Float dtype of the stored arrays.
    topology : str
        Recorded in the metadata.

    Returns
    -------
    dict of numpy arrays (``meta`` as a dict)
    """
    import anny
    from anny.models.model_data import PHENOTYPE_VARIATIONS
    from anny.models.phenotype import make_phenotype_anchors

    if m.bone_orientation != "cached":
        raise ValueError(f"model: only Anny's 'cached' bone orientation is supported, got {m.bone_orientation!r}")
    if m.local_change_labels or m.facial_action_labels:
        raise ValueError("model: export Anny without local changes and facial actions")

    def npy(t, dt=dtype):
        return t.detach().cpu().numpy().astype(dt)

    parents = np.asarray(m.bone_parents, dtype=np.int64)
    parents[0] = -1
    w = npy(m.vertex_bone_weights)
    idx = m.vertex_bone_indices.detach().cpu().numpy().astype(np.int64)
    # conditions under which Anny's local-ref pose maps exactly to our LBS (see shellfit.body.anny)
    root_w = float(w[idx == 0].sum())
    if root_w > 0:
        raise ValueError(f"model: the root bone carries skinning weight ({root_w}); not representable")
    anchors = make_phenotype_anchors(torch.float64)
    feats, anchor_vals = [], []
    for feature, names in PHENOTYPE_VARIATIONS.items():
        for i, _ in enumerate(names):
            feats.append(feature)
            anchor_vals.append(float("nan") if feature == "race" else float(anchors[feature][i]))
    arrays = {
        "v_template": npy(m.template_vertices),
        "faces": m.faces.detach().cpu().numpy().astype(np.int64),
        "parents": parents,
        "weights": w,
        "skin_indices": idx,
        "shapedirs": np.moveaxis(npy(m.blendshapes), 0, 2),                    # (V, 3, K)
        "joint_template": npy(m.template_bone_heads),
        "joint_shapedirs": np.moveaxis(npy(m.bone_heads_blendshapes), 0, 2),   # (J, 3, K)
        "joint_names": np.asarray(list(m.bone_labels)),
        "beta_names": np.asarray(list(m.blendshape_labels)),
        "anny_phenotype_labels": np.asarray(list(m.phenotype_labels)),
        "anny_phenotype_mask": npy(m.stacked_phenotype_blend_shapes_mask),
        "anny_variation_feature": np.asarray(feats),
        "anny_variation_anchor": np.asarray(anchor_vals, dtype=dtype),
        "anny_orient_template": npy(m.bone_template_orientation_matrices),
        "anny_orient_dirs": npy(m.bone_orientation_blendshapes),
        "anny_base_mesh_vertex_indices": m.base_mesh_vertex_indices.detach().cpu().numpy().astype(np.int64),
    }
    if m.phenotype_blendshape_projection is not None:
        arrays["anny_phenotype_projection"] = npy(m.phenotype_blendshape_projection)
    if m.reference_bone_orientations is not None:
        U0 = m.reference_bone_orientations[0].detach().cpu().numpy()
        arrays["anny_reference_orientations"] = npy(m.reference_bone_orientations)
        if not m.root_identity_orientation:
            # the root's rest orientation must equal its reference one for every shape: check on the template
            from shellfit.body.rotations import special_procrustes
            R0 = special_procrustes(m.bone_template_orientation_matrices[0].double()).numpy()
            if np.abs(R0 - U0).max() > 1e-9:
                log.warning("root rest and reference orientations differ (%.2e); the pose conversion "
                            "is then not exact", np.abs(R0 - U0).max())
    arrays["meta"] = {
        "name": f"anny-{topology}" if topology else "anny",
        "source": "anny",
        "anny_version": getattr(anny, "__version__", "unknown"),
        "anny_topology": topology,
        "units": "m",
        "up_axis": "z",
        "license": ATTRIBUTION,
        "pose_convention": "local rotations relative to the parent in rest-pose world axes; zero pose = "
                           "Anny rest mesh; see shellfit.body.anny for Anny's local-ref deltas",
        "anny_root_identity_orientation": bool(m.root_identity_orientation),
        "anny_extrapolate_phenotypes": bool(m.extrapolate_phenotypes),
        "anny_pose_parameterization": str(m.pose_parameterization),
    }
    return arrays


def export_anny(out, topology: str = "notoes_collapse10pc", dtype: str = "float32",
                cache_dir: str | None = None) -> Path:
    """Build Anny at ``topology`` and write it to ``out`` in our ``.npz`` format.

    Parameters
    ----------
    out : str or Path
    topology : str
    dtype : {"float32", "float64"}
    cache_dir : str or None

    Returns
    -------
    Path
    """
    from shellfit.body.io import save_body_model
    if dtype not in ("float32", "float64"):
        raise ValueError(f"dtype: expected 'float32' or 'float64', got {dtype!r}")
    m = build_anny(topology, cache_dir=cache_dir)
    arrays = anny_model_arrays(m, dtype=np.dtype(dtype), topology=topology)
    return save_body_model(out, arrays)


def export_default_markers(data_dir, out, layout: str = "CMU", model_path=None, iters: int = 200) -> Path:
    """Transfer a marker layout of the SMPL/FAUST topology onto the bundled Anny body.

    Fits the body (pose + phenotypes) to ``faust/tr_reg_000.ply`` (Y-up, rotated to Z-up) and
    projects the layout's markers (``mocap/markers_smpl_topology.json``) onto the fitted surface.
    Only the CMU layout is freely usable and may be bundled.

    Parameters
    ----------
    data_dir : str or Path
        The project data folder (``../shared/data``).
    out : str or Path
        Output ``.npz`` (see :meth:`shellfit.body.markers.MarkerSet.save`).
    layout : str
    model_path : str or Path or None
        Default: the bundled model.
    iters : int

    Returns
    -------
    Path
    """
    from shellfit.body import BodyModel
    from shellfit.body.markers import MarkerSet, transfer_to_model
    from shellfit.mesh import load_mesh
    data_dir = Path(data_dir)
    model = BodyModel.default(dtype=torch.float64) if model_path is None else \
        BodyModel.from_file(model_path, dtype=torch.float64)
    v, f = load_mesh(data_dir / "faust" / "tr_reg_000.ply")
    ms = MarkerSet.from_layout(data_dir / "mocap" / "markers_smpl_topology.json", layout, f)
    y_to_z = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    return transfer_to_model(ms, v, f, model, rotation=y_to_z, iters=iters).save(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_tools.export_anny", description=__doc__.split("\n\n")[0])
    p.add_argument("--topology", default="notoes_collapse10pc", help="Anny topology (anny = full resolution)")
    p.add_argument("--out", required=True, help="output .npz")
    p.add_argument("--markers-from", default=None, metavar="DATA",
                   help="instead: transfer the CMU markers of DATA/mocap onto the bundled body, write to --out")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--cache-dir", default=None, help="Anny cache folder (default: ANNY_CACHE_DIR)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    if args.markers_from:
        path = export_default_markers(args.markers_from, args.out)
        log.info("wrote %s", path)
        return 0
    path = export_anny(args.out, args.topology, args.dtype, args.cache_dir)
    log.info("wrote %s (%.1f MB)", path, path.stat().st_size / 1e6)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

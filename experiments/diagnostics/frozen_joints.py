"""What the shape-under-clothing evaluation cannot recover, and how few points the hands get.

1. Share of the body's vertices whose dominant skinning joint is a wrist or below it (the hands).
2. The floor set by the joints the fit keeps at zero (``ClothingConfig.terms.frozen``: eyes, toes,
   fingers, metacarpals): RMS point-to-surface distance (mm) of the true body to the true body
   with those joints zeroed, per frame of each sequence of ``fit_clothing.py``.
3. Scan points per hand: points whose nearest true-body vertex is a hand vertex, among the
   6,000-point scans, and the expected number per hand among the 2,500 used per frame when they
   are drawn uniformly and with the skin points first (``ClothingConfig.sampling.skin_points``).

Usage (from the repository root; about 30 s)::

    python -m experiments.diagnostics.frozen_joints [--out experiments/results/fitting_clothing/frozen_joints.json]
"""
import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

from data_tools.synthetic import clothed_scans, posed_sequences
from experiments._record import RESULTS, Run
from experiments.fit_clothing import MOTIONS
from shellfit.body import BodyModel
from shellfit.fitting.clothing import ClothingConfig, point_to_surface_rms
from shellfit.fitting.clothing import SkinnedBody
from shellfit.fitting.clothing import limb_chains


def hand_vertices(body) -> np.ndarray:
    """``(V,)`` bool: vertices whose dominant skinning joint is a wrist or one of its descendants."""
    joints = np.concatenate([js.numpy() for _, js in limb_chains(body, ("wrist.l", "wrist.r"))])
    w, idx = body.w.numpy(), body.idx.numpy()  # (V, k) sparse skinning weights and their joints
    dominant = idx[np.arange(len(w)), w.argmax(1)]  # (V,)
    return np.isin(dominant, joints)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(RESULTS / "fitting_clothing" / "frozen_joints.json"))
    args = ap.parse_args(argv)
    run = Run(argv)
    torch.set_num_threads(1)
    model = BodyModel.default(dtype=torch.float64)
    cfg = ClothingConfig()
    body = SkinnedBody(model, frozen=cfg.terms.frozen)
    names = [n.lower() for n in model.joint_names]
    frozen = [j for j, n in enumerate(names) if j > 0 and any(k in n for k in cfg.terms.frozen)]
    hand = hand_vertices(body)
    out = {"vertices": model.num_vertices, "hand_vertices": int(hand.sum()),
           "hand_vertex_share": float(hand.mean()), "frozen_joints": len(frozen), "floor_mm": {}, "hand_points": {}}
    for m in "AB":
        seqs = posed_sequences(model, 3, 6, **MOTIONS[m])
        for s in range(3):
            b = seqs.betas[s:s + 1].expand(6, -1)
            pose = seqs.pose[s].clone()
            pose[:, frozen] = 0.0
            with torch.no_grad():
                v = model(b, pose, seqs.transl[s]).vertices
            out["floor_mm"][f"{m}{s}"] = [round(point_to_surface_rms(t.numpy(), e, model.faces) * 1000, 3)
                                          for t, e in zip(seqs.vertices[s], v)]
            for style in ("tight", "loose"):
                scans = clothed_scans(model, seqs, subject=s, style=style, num_points=6000, seed=100 + s)
                rows = []
                for f in (0, 5):
                    x, lab = np.asarray(scans.points[f]), np.asarray(scans.labels[f]).reshape(-1)
                    on_hand = hand[cKDTree(scans.body_vertices[f].numpy()).query(x)[1]] & (lab == 0)
                    n_skin = int((lab == 0).sum())
                    uniform = on_hand.sum() * cfg.sampling.points / len(x) / 2
                    first = on_hand.sum() * min(1.0, cfg.sampling.skin_points / n_skin) / 2
                    rows.append({"frame": f, "scan_points": len(x), "skin_points": n_skin,
                                 "hand_points": int(on_hand.sum()), "per_hand_uniform": round(float(uniform), 1),
                                 "per_hand_skin_first": round(float(first), 1)})
                out["hand_points"][f"{m}{s}_{style}"] = rows
    path = run.write_json(Path(args.out), out)
    print(f"hand vertices {out['hand_vertices']} of {out['vertices']} ({100 * out['hand_vertex_share']:.1f} %); "
          f"wrote {path}")
    for k, v in out["floor_mm"].items():
        print(f"  frozen-joint floor, sequence {k}: {v} mm")


if __name__ == "__main__":
    main()

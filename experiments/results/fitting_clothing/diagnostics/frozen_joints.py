"""What the shape-under-clothing evaluation cannot recover, and how few points the hands get.

1. Share of the body's vertices whose dominant skinning joint is a wrist or below it (the hands).
2. The floor set by the joints the fit keeps at zero (``ClothingConfig.frozen``: eyes, toes,
   fingers, metacarpals): RMS point-to-surface distance (mm) of the true body to the true body
   with those joints zeroed, per frame of each sequence of ``fit_clothing.py``.
3. Scan points per hand: points whose nearest true-body vertex is a hand vertex, among the
   6,000-point scans, and the expected number per hand among the 2,500 used per frame when they
   are drawn uniformly and with the skin points first (``ClothingConfig.skin_points``).

Usage: python experiments/results/fitting_clothing/diagnostics/frozen_joints.py   (about 30 s;
writes frozen_joints.json next to this file)
"""
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

from data_tools.synthetic import clothed_scans, posed_sequences  # noqa: E402
from fit_clothing import MOTIONS  # noqa: E402
from shellfit.body import BodyModel  # noqa: E402
from shellfit.fitting.clothing import ClothingConfig, point_to_surface_rms  # noqa: E402
from shellfit.fitting.clothing_body import SkinnedBody  # noqa: E402
from shellfit.fitting.clothing_restart import _vertex_chain, limb_chains  # noqa: E402


def main():
    torch.set_num_threads(1)
    model = BodyModel.default(dtype=torch.float64)
    cfg = ClothingConfig()
    body = SkinnedBody(model, frozen=cfg.frozen)
    names = [n.lower() for n in model.joint_names]
    frozen = [j for j, n in enumerate(names) if j > 0 and any(k in n for k in cfg.frozen)]
    hand = _vertex_chain(body, limb_chains(body, ("wrist.l", "wrist.r"))) >= 0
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
                    uniform = on_hand.sum() * cfg.points / len(x) / 2
                    first = on_hand.sum() * min(1.0, cfg.skin_points / n_skin) / 2
                    rows.append({"frame": f, "scan_points": len(x), "skin_points": n_skin,
                                 "hand_points": int(on_hand.sum()), "per_hand_uniform": round(float(uniform), 1),
                                 "per_hand_skin_first": round(float(first), 1)})
                out["hand_points"][f"{m}{s}_{style}"] = rows
    path = Path(__file__).with_name("frozen_joints.json")
    path.write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("hand_vertices", "hand_vertex_share", "floor_mm")}, indent=1))


if __name__ == "__main__":
    main()

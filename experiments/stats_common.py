"""Helpers shared by the statistical-model experiments (``experiments/stats_*.py``)."""
from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data"

DATASETS = {
    # name: (folder, file names of the training set, held-out file or None, default eta, units)
    "faust": ("faust", [f"low_reg_{i:03d}.ply" for i in range(9)], "low_reg_009.ply", 1e-4, "m"),
    "cactus": ("cactus", [f"cactus{i}.ply" for i in range(10)], None, 1e-3, "unitless"),
    "faces": ("faces", ["neutral.ply", "smile.ply", "surprise.ply", "disgust.ply"], None, 1.0, "mm"),
}

log = logging.getLogger("experiments.stats")


def parser(description: str, out_name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--data", default=str(DEFAULT_DATA), help="data folder (default ../shared/data)")
    p.add_argument("--out", default=str(REPO / "experiments" / "results" / out_name), help="output folder")
    p.add_argument("--executor", choices=["serial", "process", "ray"], default="serial",
                   help="where independent geodesic computations run")
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--no-pictures", action="store_true", help="skip rendering")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (default 1: the sparse per-element work is too small to "
                        "gain from threads, and threads oversubscribe a shared machine)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def setup_logging(verbose: bool, threads: int | None = None):
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("shellfit.geodesic.newton").setLevel(logging.ERROR)  # line-search notes at convergence
    if threads:
        torch.set_num_threads(threads)


def load_dataset(data: str, name: str):
    """``(train verts (N, V, 3), faces, test verts (V, 3) or None, default eta, units)``."""
    from shellfit.mesh import load_mesh, load_meshes

    folder, files, test, eta, units = DATASETS[name]
    root = Path(data) / folder
    if not root.is_dir():
        raise SystemExit(f"data folder not found: {root} (pass --data)")
    verts, faces = load_meshes([root / f for f in files])
    test_v = load_mesh(root / test)[0] if test else None
    return verts, faces, test_v, eta, units


def machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "note": "shared 2-core machine; timings are noisy"}


def write_json(path: Path, payload: dict) -> Path:
    from shellfit.mesh import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2, default=_jsonable))
    return path


def _jsonable(x):
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().tolist()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return str(x)


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0
        return False


def save_model_meshes(out: Path, model, faces) -> list[str]:
    """Mean and principal variations / +-2 sd mode shapes as PLY files."""
    from shellfit.mesh import save_mesh

    paths = [str(save_mesh(out / "mean.ply", model.mean, faces))]
    for j in range(model.n_modes):
        if model.kind == "pga":
            paths.append(str(save_mesh(out / f"pv_+{j + 1}.ply", model.variations[j, 0], faces)))
            paths.append(str(save_mesh(out / f"pv_-{j + 1}.ply", model.variations[j, 1], faces)))
    return paths


def model_record(model, seconds: float) -> dict:
    """Eigenvalues, explained variance, Gram matrix (PGA) and time of one fitted model."""
    rec = {
        "kind": model.kind,
        "n_modes": int(model.n_modes),
        "eigenvalues": np.asarray(model.eigenvalues).tolist(),
        "explained_variance": model.explained_variance().tolist(),
        "seconds": float(seconds),
    }
    if model.kind == "pga":
        rec["gram"] = np.asarray(model.gram).tolist()
        rec["gram_eigenvalues"] = (np.asarray(model.eigenvalues) * model.gram.shape[0]).tolist()
        rec["mean_energy"] = float(model.mean_energy)
        rec["timings"] = getattr(model, "timings", {})
    return rec

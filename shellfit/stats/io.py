"""Loading any model file and building any model by name (used by the CLI and experiments)."""
from __future__ import annotations

from ._base import read_model_file
from .pca import EuclideanPCA
from .pga import ShellPGA
from .shell_pca import ShellPCA

__all__ = ["MODEL_CLASSES", "load_model", "make_model"]

MODEL_CLASSES = {"pca": EuclideanPCA, "shell-pca": ShellPCA, "pga": ShellPGA}


def load_model(path):
    """Read a model file written by ``model.save(path)``, whatever its kind.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not a shellfit model, another format version, or an unknown model kind.
    """
    meta, arrays = read_model_file(path)
    kind = meta.get("kind")
    if kind not in MODEL_CLASSES:
        raise ValueError(f"{path}: unknown model kind {kind!r} (expected one of {sorted(MODEL_CLASSES)})")
    return MODEL_CLASSES[kind]._from_file(meta, arrays)


def make_model(kind: str, eta: float = 1e-3, steps: int = 4, n_modes: int | None = None,
               variance: float | None = None, **kwargs):
    """An unfitted model by name: ``kind`` is ``"pca"``, ``"shell-pca"`` or ``"pga"`` (the CLI's
    ``--method``).

    ``eta`` applies to the shell models, ``steps`` to Shell PGA; other keyword arguments go to the
    model's constructor.
    """
    if kind not in MODEL_CLASSES:
        raise ValueError(f"method: expected one of {sorted(MODEL_CLASSES)}, got {kind!r}")
    if kind == "pca":
        return EuclideanPCA(n_modes=n_modes, variance=variance, **kwargs)
    if kind == "shell-pca":
        return ShellPCA(eta=eta, n_modes=n_modes, variance=variance, **kwargs)
    return ShellPGA(eta=eta, steps=steps, n_modes=n_modes, variance=variance, **kwargs)

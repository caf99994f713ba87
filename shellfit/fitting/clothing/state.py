"""The state of a clothed scan sequence fit, passed between the stages instead of long argument lists."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from shellfit.fitting.clothing.terms import ScanFrames

__all__ = ["SequenceState", "coarse_subset"]


def coarse_subset(n: int, k: int, seed: int = 0) -> np.ndarray:
    """Sorted indices of a seeded subset of ``min(n, k)`` of ``n`` points (all when ``k <= 0``)."""
    if k <= 0 or n <= k:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, k, replace=False))


@dataclass
class SequenceState:
    """Everything a stage reads and updates.

    Attributes
    ----------
    points : list of (N_f, 3) float64 arrays
        The (subsampled) scan points of every frame.
    skin : list of (N_f,) float arrays in [0, 1]
        Per-frame skin probability of every point (given labels: 1 skin, 0 cloth; otherwise the
        estimate of the ``segment`` hook, updated between rounds).
    shape : (P,) float64 tensor
    rotations : (T, J, 3, 3) float64 tensor
        Local rotations per frame.
    transl : (T, 3) float64 tensor
    offsets : (V, 3) float64 tensor
        Canonical garment displacement ``D`` of the clothed template ``T(z) + D`` (zeros before it is estimated).
    template : (V, 3) float64 tensor or None
        The fixed canonical clothed template ``C`` of the joint solve.
    skin_vertices : (V,) bool array or None
        Vertices of uncovered skin (of the clothed template's vertex labels).
    skin_faces : (F,) bool array or None
    stages : list of (stage, solver) pairs
        Every stage run on the state, with the solver that ran it.
    """

    points: list
    skin: list
    shape: torch.Tensor
    rotations: torch.Tensor
    transl: torch.Tensor
    offsets: torch.Tensor
    template: torch.Tensor | None = None
    skin_vertices: np.ndarray | None = None
    skin_faces: np.ndarray | None = None
    stages: list = field(default_factory=list)

    def __post_init__(self):
        T = len(self.points)
        if T == 0 or len(self.skin) != T:
            raise ValueError(f"points/skin: expected the same non-zero number of frames, got {T} and {len(self.skin)}")
        if self.rotations.shape[0] != T or self.transl.shape != (T, 3):
            raise ValueError(f"rotations/transl: expected {T} frames, got {tuple(self.rotations.shape)} and "
                             f"{tuple(self.transl.shape)}")
        for p, s in zip(self.points, self.skin):
            if len(p) != len(s):
                raise ValueError(f"skin: expected one value per point, got {len(s)} for {len(p)} points")

    @property
    def num_frames(self) -> int:
        return len(self.points)

    @property
    def labels(self) -> list:
        """Hard labels per frame (0 skin where the skin probability is >= 0.5, 1 cloth)."""
        return [(np.asarray(s) < 0.5).astype(np.int64) for s in self.skin]

    def frames(self, max_points: int = 0) -> ScanFrames:
        """The scan frames with the current hard labels; ``max_points > 0``: at most that many points
        per frame, a fixed seeded subset (the same on every call; the coarse stages' points)."""
        if max_points <= 0:
            return ScanFrames(self.points, self.labels)
        keep = [coarse_subset(len(p), max_points) for p in self.points]
        return ScanFrames([p[k] for p, k in zip(self.points, keep)], [lab[k] for lab, k in zip(self.labels, keep)])

    def copy(self, **changes) -> "SequenceState":
        """A copy (tensors cloned) with ``changes`` applied."""
        out = dataclasses.replace(self, rotations=self.rotations.clone(), transl=self.transl.clone(),
                                  shape=self.shape.clone(), offsets=self.offsets.clone(), stages=list(self.stages))
        return dataclasses.replace(out, **changes) if changes else out

    def record(self, stage: str, solver: str) -> None:
        self.stages.append((stage, solver))

"""Compatibility module: the shape-space solvers live in :mod:`shellfit.fitting.shape_space`
(:mod:`~shellfit.fitting.shape_space.anchors`, :mod:`~shellfit.fitting.shape_space.space`)."""
from shellfit.fitting.shape_space.anchors import AnchorSolveResult, anchor_energy, anchor_weights, shell_anchor_solve
from shellfit.fitting.shape_space.space import SubmanifoldSpace, project_simplex

__all__ = ["AnchorSolveResult", "shell_anchor_solve", "anchor_energy", "anchor_weights", "SubmanifoldSpace",
           "project_simplex"]

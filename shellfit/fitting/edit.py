"""Compatibility module: model-constrained editing lives in :mod:`shellfit.fitting.shape_space.edit`."""
from shellfit.fitting.shape_space.edit import EditResult, ModelEditor, edit, load_handles, validate_handles

__all__ = ["EditResult", "ModelEditor", "edit", "load_handles", "validate_handles"]

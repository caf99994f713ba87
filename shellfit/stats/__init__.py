"""Statistical shape models: Euclidean PCA (baseline), Shell PCA, Shell PGA, their metrics,
model files and ``nn.Module`` views.

    from shellfit.stats import ShellPGA
    model = ShellPGA(eta=1e-4, steps=4, variance=0.99).fit(verts, faces)   # verts (N, V, 3)
    model.save("model.npz"); res = model.project(new_verts)
"""
from ._base import FORMAT_VERSION, ShapeModel, gram_eigen, select_modes
from .io import MODEL_CLASSES, load_model, make_model
from .layers import LinearShapeLayer, ShellPGALayer, model_layer
from .linear import LinearShapeModel
from .metrics import (
    ElasticError,
    VertexDistance,
    compactness,
    default_errors,
    generalisation,
    mean_vertex_distance,
    reconstruction_errors,
    specificity,
    specificity_samples,
)
from .parallel import ShellSpec, parallel_map
from .pca import EuclideanPCA
from .pga import ShellPGA
from .shell_pca import ShellPCA
from .submanifold import Submanifold

__all__ = [
    "ShapeModel",
    "LinearShapeModel",
    "EuclideanPCA",
    "ShellPCA",
    "ShellPGA",
    "Submanifold",
    "FORMAT_VERSION",
    "MODEL_CLASSES",
    "load_model",
    "make_model",
    "select_modes",
    "gram_eigen",
    "LinearShapeLayer",
    "ShellPGALayer",
    "model_layer",
    "compactness",
    "generalisation",
    "specificity",
    "reconstruction_errors",
    "specificity_samples",
    "mean_vertex_distance",
    "VertexDistance",
    "ElasticError",
    "default_errors",
    "ShellSpec",
    "parallel_map",
]

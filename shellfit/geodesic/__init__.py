"""Geodesic calculus in shell space: Newton solvers, discrete geodesics, exponential and
logarithm maps, elastic average, geodesic (Fréchet) mean, implicit derivatives."""
from .exp import ExpPreconditioner, exp_map, exp_step, exponential, reflect
from .implicit import adjoint_solve, elastic_average_diff, geodesic_diff
from ._step import ConvergenceError, NewtonSettings, SolverResult
from .means import MeanResult, elastic_average, geodesic_mean
from .network import Edge, ShellNetwork
from .newton import newton
from .newton_cg import newton_cg
from .paths import (GeodesicResult, geodesic, log_map, path_energy, path_network, refine_path, resample_path,
                    rotation_blend)
from .spider import spider_network, spider_newton

__all__ = [
    "NewtonSettings",
    "SolverResult",
    "ConvergenceError",
    "newton",
    "newton_cg",
    "ShellNetwork",
    "Edge",
    "GeodesicResult",
    "geodesic",
    "path_energy",
    "path_network",
    "resample_path",
    "refine_path",
    "rotation_blend",
    "spider_newton",
    "log_map",
    "ExpPreconditioner",
    "exp_step",
    "exp_map",
    "exponential",
    "reflect",
    "elastic_average",
    "geodesic_mean",
    "MeanResult",
    "spider_network",
    "elastic_average_diff",
    "geodesic_diff",
    "adjoint_solve",
]

"""shellfit: learning non-rigid 3D shape variation with statistical, physical and geometric models.

Subpackages follow the data flow ``mesh -> shell -> geodesic -> stats -> fitting``;
``correspondence`` and ``body`` depend only on ``mesh``. Import them explicitly, e.g.
``from shellfit.shell import DiscreteShell``.
"""
__version__ = "0.1.0"

__all__ = ["__version__"]

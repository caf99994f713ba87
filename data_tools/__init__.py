"""Dataset tools: C3D motion-capture I/O, the Anny model export and synthetic data generators.

Submodules are imported on use (``from data_tools.c3d import read_c3d``) so that optional
dependencies (ezc3d, anny) are only needed by the tools that use them.
"""
__all__ = ["c3d", "export_anny", "synthetic"]

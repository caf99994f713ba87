"""Raw scans in: PLY/OBJ meshes or point clouds as a user has them, converted to metres with normals.

A scan file may be a triangle mesh or a bare point cloud, of any size, with holes, several pieces,
inconsistently wound faces, no normals and any vertex order (scan vertices carry no
correspondence). :func:`load_scan` reads one file with trimesh (``process=False``: nothing is
merged or reordered) and returns a :class:`Scan`:

- **points**: every vertex of the file, scaled to metres (see units below);
- **normals**: for a mesh, the area-weighted vertex normals of the mesh after
  :func:`shellfit.correspondence.repair.repair_mesh` (winding made consistent and outward; holes
  left open); normals stored in the file are used for a point cloud; every other point gets a PCA
  normal over its nearest neighbours, oriented consistently and outward
  (:func:`~shellfit.fitting.scans.normals.estimate_normals`, signs agreeing with the mesh normals
  where there are some);
- **faces**: the file's faces (``None`` for a point cloud), indices into ``points``.

**Units.** ``units="m"``, ``"cm"`` or ``"mm"`` scales the coordinates to metres. ``units=None``
detects them from the largest bounding-box extent ``L`` of the scans (a person is 0.3-3 m
tall): ``L < 10`` metres, ``10 <= L < 500`` centimetres, ``L >= 500`` millimetres; the detected unit
is logged as a warning and recorded in :attr:`Scan.units`, so nothing is rescaled silently.
:func:`load_scans` detects once for the whole sequence (its largest extent).

Bad files raise ``FileNotFoundError`` (missing) or ``ValueError`` naming the file (unreadable,
empty, non-finite coordinates).
"""
from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Scan", "UNIT_SCALES", "SCAN_SUFFIXES", "detect_units", "load_scan", "load_scans", "scan_files"]

log = logging.getLogger(__name__)

#: metres per unit
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
#: file suffixes taken from a folder by :func:`scan_files`
SCAN_SUFFIXES = (".ply", ".obj")


@dataclass(frozen=True)
class Scan:
    """One raw scan, in metres.

    Attributes
    ----------
    points : (N, 3) float64 array
        Every vertex of the file, in the file's order, scaled to metres.
    normals : (N, 3) float64 array
        Unit normals, oriented outward (see the module docstring for their source).
    faces : (F, 3) int64 array or None
        The file's triangles (as read, winding not changed), ``None`` for a point cloud.
    path : Path or None
    units : str
        The unit of the file (``"m"``, ``"cm"``, ``"mm"``), given or detected.
    normals_source : str
        ``"mesh"``, ``"file"``, ``"pca"`` or ``"mesh+pca"`` (mesh normals, PCA where the repaired
        mesh dropped a vertex).
    repairs : tuple of str
        What :func:`~shellfit.correspondence.repair.repair_mesh` changed to compute the mesh normals.
    """

    points: np.ndarray
    normals: np.ndarray
    faces: np.ndarray | None
    path: Path | None
    units: str
    normals_source: str
    repairs: tuple = ()

    @property
    def num_points(self) -> int:
        return len(self.points)


def _validate_units(units):
    if units is not None and units not in UNIT_SCALES:
        raise ValueError(f"units: expected one of {sorted(UNIT_SCALES)} or None, got {units!r}")


def detect_units(extent: float, name: str = "scans") -> str:
    """The unit of a person-sized object from its largest bounding-box extent (module docstring).

    Parameters
    ----------
    extent : float
        Largest side of the bounding box, in file units (positive, finite).
    name : str
        Used in messages.

    Returns
    -------
    str, ``"m"``, ``"cm"`` or ``"mm"``

    Examples
    --------
    >>> from shellfit.fitting.scans import detect_units
    >>> detect_units(1.8), detect_units(175.0), detect_units(1720.0)
    ('m', 'cm', 'mm')
    """
    extent = float(extent)
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError(f"{name}: bounding-box extent must be positive and finite, got {extent}")
    return "m" if extent < 10 else ("cm" if extent < 500 else "mm")


def _read_arrays(path: Path):
    """``(vertices (N, 3), faces (F, 3) or None, file normals (N, 3) or None)`` as read by trimesh."""
    import trimesh

    try:
        obj = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types on malformed files
        raise ValueError(f"{path}: cannot read the scan ({type(exc).__name__}: {exc})") from exc
    if isinstance(obj, trimesh.Scene):
        geoms = list(obj.geometry.values())
        if not geoms:
            raise ValueError(f"{path}: the file holds no geometry (empty scan)")
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        obj = trimesh.util.concatenate(meshes) if len(meshes) == len(geoms) else \
            trimesh.PointCloud(np.concatenate([np.asarray(g.vertices) for g in geoms]))
    v = np.asarray(getattr(obj, "vertices", np.zeros((0, 3))), dtype=np.float64)
    f = np.asarray(obj.faces, dtype=np.int64) if isinstance(obj, trimesh.Trimesh) and len(obj.faces) else None
    fn = None
    raw = getattr(obj, "metadata", {}).get("_ply_raw") if hasattr(obj, "metadata") else None
    if raw is not None and "vertex" in raw:
        data = raw["vertex"]["data"]                         # a dict of columns or a structured array
        names = tuple(data.keys()) if isinstance(data, dict) else \
            (getattr(getattr(data, "dtype", None), "names", None) or ())
        if all(c in names for c in ("nx", "ny", "nz")):
            fn = np.stack([np.asarray(data[c], dtype=np.float64).ravel() for c in ("nx", "ny", "nz")], 1)
    return v, f, fn


def _mesh_normals(v, f, name):
    """Outward vertex normals of the repaired mesh, NaN for input vertices the repair dropped."""
    from shellfit.correspondence.repair import MeshRepairWarning, repair_mesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshRepairWarning)   # logged below, not raised at the user
        rep = repair_mesh(v, f, max_hole=0.0, name=name)
    for a in rep.actions:
        log.info("%s: %s (for the normals only; the scan's points are kept)", name, a)
    from ._validate import vertex_normals_np

    vn = vertex_normals_np(rep.verts, rep.faces)
    vn[np.linalg.norm(vn, axis=1) < 0.5] = np.nan        # in no face, or its faces cancel
    out = np.full_like(v, np.nan)
    ok = rep.index >= 0
    out[ok] = vn[rep.index[ok]]
    return out, rep.actions


def load_scan(path, units: str | None = None, k: int = 12) -> Scan:
    """Read one raw scan (module docstring): points in metres, outward normals, faces if any.

    Parameters
    ----------
    path : str or Path
        A PLY or OBJ mesh or point cloud (any format trimesh reads).
    units : {"m", "cm", "mm"} or None
        Unit of the file; None detects it from this scan's extent (a warning is logged).
    k : int
        Neighbours of the PCA normals.

    Returns
    -------
    Scan

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Unreadable file, no vertices, fewer than 3 points, non-finite coordinates, bad face
        indices, or a bad ``units``; the message names the file.

    Examples
    --------
    >>> import tempfile, numpy as np, trimesh
    >>> from pathlib import Path
    >>> from shellfit.fitting.scans import load_scan
    >>> u = np.random.default_rng(0).normal(size=(400, 3))
    >>> u /= np.linalg.norm(u, axis=1, keepdims=True)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = trimesh.PointCloud(900.0 * u).export(Path(d) / "s.ply")   # millimetres, no normals
    ...     scan = load_scan(Path(d) / "s.ply", units="mm")
    >>> round(float(np.linalg.norm(scan.points, axis=1).max()), 3), scan.normals_source
    (0.9, 'pca')
    """
    _validate_units(units)
    path = Path(path)
    v, f, fn = _read_checked(path)
    if units is None:
        units = detect_units(float(np.ptp(v, axis=0).max()), name=str(path))
        log.warning("%s: no units given; detected %r from the bounding box (extent %.4g), scaled to metres",
                    path, units, float(np.ptp(v, axis=0).max()))
    return _make_scan(path, v, f, fn, units, k)


def _read_checked(path: Path):
    """:func:`_read_arrays` with the checks of :func:`load_scan` (messages name the file)."""
    if not path.is_file():
        raise FileNotFoundError(f"scan file not found: {path}")
    v, f, fn = _read_arrays(path)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"{path}: the scan has no vertices (empty file or no vertex data)")
    if len(v) < 3:
        raise ValueError(f"{path}: expected at least 3 points, got {len(v)}")
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v).all(1)).sum())
        raise ValueError(f"{path}: {bad} of {len(v)} points have NaN or Inf coordinates")
    if f is not None and (f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{path}: faces must be triangles indexing the {len(v)} vertices")
    return v, f, fn


def _make_scan(path: Path, v, f, fn, units: str, k: int) -> Scan:
    name = path.name
    v = v * UNIT_SCALES[units]
    from .normals import estimate_normals

    repairs = ()
    if f is not None:
        try:
            ref, repairs = _mesh_normals(v, f, name)
        except ValueError as exc:  # e.g. a non-orientable piece: fall back to point normals
            log.warning("%s: mesh normals unavailable (%s); using PCA normals", path, exc)
            ref = np.full_like(v, np.nan)
        known = np.isfinite(ref).all(1)
        if known.all():
            normals, source = ref, "mesh"
        else:
            est = estimate_normals(v, k=k, reference=ref)
            normals = np.where(known[:, None], ref, est)
            source = "mesh+pca" if known.any() else "pca"
    elif fn is not None and np.isfinite(fn).all() and (np.linalg.norm(fn, axis=1) > 0).all():
        normals, source = fn / np.linalg.norm(fn, axis=1, keepdims=True), "file"
    else:
        normals, source = estimate_normals(v, k=k), "pca"
    return Scan(points=v, normals=normals, faces=f, path=path, units=units, normals_source=source,
                repairs=tuple(repairs))


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def scan_files(paths_or_folder) -> list:
    """The scan files of a folder (``.ply``/``.obj``, natural order: ``s2`` before ``s10``) or a list.

    Parameters
    ----------
    paths_or_folder : str, Path or sequence of them
        A folder, one file, or files (kept in the given order).

    Returns
    -------
    list of Path

    Examples
    --------
    >>> import tempfile
    >>> from pathlib import Path
    >>> from shellfit.fitting.scans import scan_files
    >>> with tempfile.TemporaryDirectory() as d:
    ...     for n in ("s10.ply", "s2.ply", "notes.txt"):
    ...         _ = (Path(d) / n).write_text("")
    ...     [p.name for p in scan_files(d)]
    ['s2.ply', 's10.ply']
    """
    if isinstance(paths_or_folder, (str, Path)):
        p = Path(paths_or_folder)
        if p.is_dir():
            files = sorted((q for q in p.iterdir() if q.is_file() and q.suffix.lower() in SCAN_SUFFIXES),
                           key=_natural_key)
            if not files:
                raise ValueError(f"paths_or_folder: no {'/'.join(SCAN_SUFFIXES)} scan files in {p}")
            return files
        return [p]
    files = [Path(q) for q in paths_or_folder]
    if not files:
        raise ValueError("paths_or_folder: expected at least one scan file, got none")
    return files


def load_scans(paths_or_folder, units: str | None = None, k: int = 12) -> list:
    """Read a scan sequence (folder or files) with one unit for all of it.

    Parameters
    ----------
    paths_or_folder : str, Path or sequence of them
        See :func:`scan_files`.
    units : {"m", "cm", "mm"} or None
        None detects the unit once from the largest extent over all scans (a warning is logged).
    k : int
        Neighbours of the PCA normals.

    Returns
    -------
    list of Scan

    Examples
    --------
    >>> import tempfile, numpy as np, trimesh
    >>> from pathlib import Path
    >>> from shellfit.fitting.scans import load_scans
    >>> box = trimesh.creation.box((400.0, 300.0, 1700.0))   # a person-sized box in millimetres
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = box.export(Path(d) / "scan_0.obj")
    ...     scans = load_scans(d)                                # detected: mm (logged)
    >>> scans[0].units, round(float(np.ptp(scans[0].points[:, 2])), 3)
    ('mm', 1.7)
    """
    _validate_units(units)
    files = scan_files(paths_or_folder)
    raw = [_read_checked(p) for p in files]
    if units is None:
        extent = max(float(np.ptp(v, axis=0).max()) for v, _, _ in raw)
        units = detect_units(extent, name="scans")
        log.warning("no units given; detected %r from the largest bounding-box extent of %d scans (%.4g), "
                    "scaled to metres", units, len(files), extent)
    return [_make_scan(p, v, f, fn, units, k) for p, (v, f, fn) in zip(files, raw)]

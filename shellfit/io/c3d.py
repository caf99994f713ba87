"""C3D motion-capture files: read marker trajectories (in metres) and write them (with ``ezc3d``).

Before a file is handed to ezc3d its header is checked against the file size
(:func:`check_c3d_file`): ezc3d crashes the process on truncated files, and reads a file cut in
half silently as fewer frames.

Points come back as a ``(frames, markers, 3)`` float64 array in **metres** (the file's ``POINT:UNITS``
is read: ``mm``, ``cm``, ``m``), NaN where a marker is missing. Missing markers are the ones
whose residual is negative (ezc3d already gives NaN for those) and, by default, points at exactly
``(0, 0, 0)``, which many CMU files use for occlusions. Labels are read from ``POINT:LABELS`` and
the continuation groups ``LABELS2, LABELS3, ...`` used when a file has more than 255 points.
Needs the ``mocap`` extra (``pip install 'shellfit[mocap]'``).
"""
from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["MocapSequence", "read_c3d", "write_c3d", "check_c3d_file", "C3DHeader", "UNIT_SCALE"]

log = logging.getLogger(__name__)

UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "dm": 1e-1, "m": 1.0, "in": 0.0254, "inch": 0.0254, "ft": 0.3048}


def _ezc3d():
    try:
        import ezc3d
    except ImportError as exc:  # pragma: no cover - environment dependent
        raise ImportError("C3D I/O needs the optional 'ezc3d' package: pip install 'shellfit[mocap]'") from exc
    return ezc3d


@dataclass(frozen=True)
class MocapSequence:
    """Marker trajectories.

    Attributes
    ----------
    points : (T, M, 3) float64 array
        Positions in metres, NaN where missing.
    labels : tuple of str, length M
        Labels as stored in the file (``Subject:`` prefixes kept; see
        :func:`shellfit.body.markers.match_labels`).
    rate : float
        Frames per second.
    units : str
        Always ``"m"`` for :attr:`points`.
    source_units : str
        The file's ``POINT:UNITS``.
    first_frame : int
    """

    points: np.ndarray  # (T, M, 3) metres, NaN where missing
    labels: tuple  # M labels, as in the file
    rate: float  # frames per second
    units: str = "m"  # of points: "m"
    source_units: str = "m"  # the file's POINT:UNITS
    first_frame: int = 0  # the file's first frame number
    descriptions: tuple = field(default=())  # M marker descriptions, as in the file

    @property
    def num_frames(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_markers(self) -> int:
        """M, the number of marker trajectories: the second axis of :attr:`points`, one per
        entry of :attr:`labels`."""
        return int(self.points.shape[1])

    @property
    def missing(self) -> np.ndarray:
        """(T, M) bool array, True where a marker is missing."""
        return np.isnan(self.points).any(-1)

    @property
    def missing_ratio(self) -> float:
        return float(self.missing.mean()) if self.points.size else 0.0

    def summary(self) -> dict:
        """The keys printed by ``shellfit c3d info``."""
        return {"frames": self.num_frames, "markers": self.num_markers, "rate": self.rate,
                "units": self.units, "source_units": self.source_units,
                "missing_ratio": self.missing_ratio, "labels": list(self.labels)}


def _labels(point_params: dict, n: int) -> list:
    labels = list(point_params.get("LABELS", {}).get("value", []))
    k = 2
    while len(labels) < n and f"LABELS{k}" in point_params:
        labels += list(point_params[f"LABELS{k}"]["value"])
        k += 1
    labels = [str(s).strip() for s in labels[:n]]
    labels += [f"point{i}" for i in range(len(labels), n)]
    return labels


@dataclass(frozen=True)
class C3DHeader:
    """The fields of a C3D header that fix the file's size (see :func:`check_c3d_file`)."""

    points: int
    analog_per_frame: int
    first_frame: int
    last_frame: int
    data_start: int
    float_data: bool
    rate: float
    processor: str
    expected_bytes: int

    @property
    def frames(self) -> int:
        return max(0, self.last_frame - self.first_frame + 1)


_PROCESSORS = {84: "intel", 85: "dec", 86: "mips"}


def check_c3d_file(path) -> C3DHeader:
    """Read a C3D header and check that the file holds all the data it announces.

    The header gives the parameter block, the points and analog samples per frame, the first
    and last frame, the data start block and the sample format (int16 when the scale factor is
    positive, float32 when negative); the parameter section gives the byte order (processor type).
    The data need ``(data_start - 1) * 512 + frames * (4 * points + analogs) * word`` bytes.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    C3DHeader

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        Not a C3D file, or truncated (the message names the file, its size and the size needed).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"C3D file not found: {path}")
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(512)
        if len(head) < 512:
            raise ValueError(f"{path}: truncated C3D file ({size} bytes, shorter than its 512-byte header)")
        if head[1] != 0x50:
            raise ValueError(f"{path}: not a C3D file (byte 2 of the header is {head[1]:#x}, expected 0x50)")
        pblock = head[0]
        if pblock < 2:
            raise ValueError(f"{path}: not a C3D file (parameter block {pblock} < 2)")
        fh.seek((pblock - 1) * 512)
        phead = fh.read(4)
    if len(phead) < 4:
        raise ValueError(f"{path}: truncated C3D file ({size} bytes, the parameter section at block {pblock} "
                         f"is missing)")
    proc = _PROCESSORS.get(phead[3], "intel")
    end = ">" if proc == "mips" else "<"
    w = struct.unpack(f"{end}12H", head[:24])
    points, analogs, first, last, data_start = w[1], w[2], w[3], w[4], w[8]
    scale_bytes = head[12:16]
    if proc == "dec":  # DEC floats: the sign is bit 15 of the first 16-bit (little-endian) word
        float_data = bool(scale_bytes[1] & 0x80)
        rate = float("nan")
    else:
        scale, rate = struct.unpack(f"{end}f", scale_bytes)[0], struct.unpack(f"{end}f", head[20:24])[0]
        float_data = scale < 0
    word = 4 if float_data else 2
    frames = max(0, last - first + 1)
    if data_start < 2:
        raise ValueError(f"{path}: not a C3D file (data start block {data_start} < 2)")
    need = (data_start - 1) * 512 + frames * (4 * points + analogs) * word
    hdr = C3DHeader(points, analogs, first, last, data_start, float_data, float(rate), proc, need)
    if size < need:
        have = (size - (data_start - 1) * 512) // max(1, (4 * points + analogs) * word)
        raise ValueError(f"{path}: truncated C3D file ({size} bytes; the header's {frames} frames of {points} "
                         f"points need {need} bytes, only {max(0, have)} complete frames present)")
    return hdr


def read_c3d(path, zeros_as_missing: bool = True) -> MocapSequence:
    """Read the marker trajectories of a C3D file.

    Parameters
    ----------
    path : str or Path
    zeros_as_missing : bool
        Treat points at exactly the origin as missing.

    Returns
    -------
    MocapSequence
    """
    path = Path(path)
    hdr = check_c3d_file(path)  # before ezc3d, which crashes on truncated files
    ezc3d = _ezc3d()
    try:
        c = ezc3d.c3d(str(path))
    except Exception as exc:  # ezc3d raises RuntimeError/IOError variants
        raise ValueError(f"{path}: not a readable C3D file ({str(exc).strip() or type(exc).__name__})") from exc
    P = c["parameters"]["POINT"]
    pts = np.asarray(c["data"]["points"], dtype=np.float64)          # (4, M, T)
    if pts.ndim != 3 or pts.shape[0] < 3:
        raise ValueError(f"{path}: unexpected point array of shape {pts.shape}")
    xyz = np.transpose(pts[:3], (2, 1, 0)).copy()                     # (T, M, 3)
    if hdr.last_frame < 65535 and xyz.shape[0] < hdr.frames:
        raise ValueError(f"{path}: read {xyz.shape[0]} frames, the header announces {hdr.frames} (truncated file?)")
    res = c["data"].get("meta_points", {}).get("residuals")
    if res is not None and np.size(res):
        bad = np.transpose(np.asarray(res)[0], (1, 0)) < 0            # (T, M)
        xyz[bad] = np.nan
    if zeros_as_missing:
        xyz[(xyz == 0).all(-1)] = np.nan
    units_val = P.get("UNITS", {}).get("value", [])
    src_units = str(units_val[0]).strip().lower() if len(units_val) else "mm"
    if src_units not in UNIT_SCALE:
        raise ValueError(f"{path}: unknown POINT:UNITS {src_units!r}; expected one of {sorted(UNIT_SCALE)}")
    if not len(units_val):
        log.warning("%s: no POINT:UNITS, assuming millimetres", path)
    xyz *= UNIT_SCALE[src_units]
    rate_val = P.get("RATE", {}).get("value", [])
    rate = float(rate_val[0]) if len(rate_val) else float(c["header"]["points"]["frame_rate"])
    desc = tuple(str(s) for s in P.get("DESCRIPTIONS", {}).get("value", []))
    return MocapSequence(points=xyz, labels=tuple(_labels(P, xyz.shape[1])), rate=rate, units="m",
                         source_units=src_units, first_frame=int(c["header"]["points"]["first_frame"]),
                         descriptions=desc)


def write_c3d(path, points, labels, rate: float, units: str = "mm") -> Path:
    """Write marker trajectories to a C3D file (atomically).

    Parameters
    ----------
    path : str or Path
    points : (T, M, 3) float array
        Positions in metres, NaN for missing markers.
    labels : sequence of str, length M
    rate : float
        Frames per second (> 0).
    units : str
        Units stored in the file (``"mm"`` by default; the data are converted from metres).

    Returns
    -------
    Path
    """
    from .files import atomic_path
    ezc3d = _ezc3d()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points: expected shape (T, M, 3), got {pts.shape}")
    labels = [str(s) for s in labels]
    if len(labels) != pts.shape[1]:
        raise ValueError(f"labels: expected {pts.shape[1]} labels, got {len(labels)}")
    if not rate > 0:
        raise ValueError(f"rate: expected a positive frame rate, got {rate}")
    if units not in UNIT_SCALE:
        raise ValueError(f"units: expected one of {sorted(UNIT_SCALE)}, got {units!r}")
    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [float(rate)]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    data = np.ones((4, pts.shape[1], pts.shape[0]))
    data[:3] = np.transpose(pts / UNIT_SCALE[units], (2, 1, 0))
    c["data"]["points"] = data
    c.add_parameter("POINT", "UNITS", [units])
    path = Path(path)
    with atomic_path(path, suffix=".c3d") as tmp:
        c.write(str(tmp))
    return path

r"""Animated body exports that Blender imports: a ``.pc2`` point cache and a glTF binary (``.glb``)
with one morph target per frame.

**Point cache 2** (``.pc2``; 3ds Max PointCache2, read by Blender's *Mesh Cache* modifier), little
endian::

    char[12]  "POINTCACHE2\0"
    int32     file version (1)
    int32     number of points V
    float32   start frame
    float32   sample rate (frames between two samples; 1.0 = every frame)
    int32     number of samples T
    float32   T x V x 3 positions, frame by frame

It holds positions only: in Blender, import the rest mesh written beside it (``.obj``, same vertex
order; OBJ import with vertex order kept) and add a *Mesh Cache* modifier (format PC2) pointing to
the ``.pc2``. Set the scene frame rate to the capture's.

**glTF 2.0 binary** (``.glb``): frame 0 is the base mesh, frames ``1..T-1`` are morph targets
(displacements from frame 0), and an animation drives the target weights, one-hot per frame at
``t / fps`` seconds (linear interpolation between frames). Blender's glTF importer makes shape keys
with an action. glTF is Y-up: pass ``up="z"`` for Z-up data (the bundled Anny body) to rotate it.
Each frame costs ``12 V`` bytes plus ``4 T`` bytes of weights: for long captures prefer ``.pc2``.
"""
from __future__ import annotations

import json
import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shellfit.mesh.io import atomic_path, save_mesh

__all__ = ["PointCache", "write_pc2", "read_pc2", "write_gltf_animation", "read_gltf_animation",
           "export_animation"]

log = logging.getLogger(__name__)

PC2_MAGIC = b"POINTCACHE2\0"
_PC2_HEADER = struct.Struct("<12siiffi")                     # 32 bytes
_GLB_MAGIC, _JSON, _BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_Z_UP_TO_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])   # (x, y, z) -> (x, z, -y)


@dataclass(frozen=True)
class PointCache:
    """Contents of a ``.pc2`` file.

    Attributes
    ----------
    vertices : (T, V, 3) float32 array
    start_frame : float
    sample_rate : float
    """

    vertices: np.ndarray
    start_frame: float
    sample_rate: float


def _frames(vertices, name="vertices") -> np.ndarray:
    if hasattr(vertices, "detach"):                           # torch tensor
        vertices = vertices.detach().cpu().numpy()
    v = np.asarray(vertices)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[0] == 0 or v.shape[1] == 0:
        raise ValueError(f"{name}: expected shape (T, V, 3) with T, V >= 1, got {tuple(v.shape)}")
    if not np.issubdtype(v.dtype, np.number) or not np.isfinite(v).all():
        raise ValueError(f"{name}: expected finite float positions")
    return v.astype(np.float32)


def write_pc2(path, vertices, start_frame: float = 0.0, sample_rate: float = 1.0) -> Path:
    """Write a ``.pc2`` point cache (atomically).

    Parameters
    ----------
    path : str or Path
        Destination ending in ``.pc2``.
    vertices : (T, V, 3) float array or tensor
        Positions per frame (the data's units and axes; stored as float32).
    start_frame : float
    sample_rate : float
        Frames between two samples, > 0.

    Returns
    -------
    Path
        The point cache written.

    Examples
    --------
    >>> import os, tempfile
    >>> v = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     pc = read_pc2(write_pc2(os.path.join(d, "body.pc2"), v))
    >>> pc.vertices.shape, bool((pc.vertices == v).all())
    ((2, 4, 3), True)
    """
    path = Path(path)
    if path.suffix != ".pc2":
        raise ValueError(f"path: expected a .pc2 file name, got {path.name!r}")
    v = _frames(vertices)
    if not sample_rate > 0:
        raise ValueError(f"sample_rate: expected > 0, got {sample_rate!r}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(_PC2_HEADER.pack(PC2_MAGIC, 1, v.shape[1], float(start_frame), float(sample_rate), v.shape[0]))
            fh.write(v.astype("<f4").tobytes())
    return path


def read_pc2(path) -> PointCache:
    """Read a ``.pc2`` point cache (see the module docstring for the layout).

    Parameters
    ----------
    path : str or Path
        A file written by :func:`write_pc2` or by Blender's PC2 exporter.

    Returns
    -------
    PointCache
        The ``(T, V, 3)`` float32 positions with the header's start frame and sample rate.

    Examples
    --------
    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     pc = read_pc2(write_pc2(os.path.join(d, "a.pc2"), np.zeros((5, 2, 3)), start_frame=1.0))
    >>> pc.vertices.shape, pc.start_frame, pc.sample_rate
    ((5, 2, 3), 1.0, 1.0)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cache not found: {path}")
    data = path.read_bytes()
    if len(data) < _PC2_HEADER.size or data[:12] != PC2_MAGIC:
        raise ValueError(f"{path}: not a PC2 file (expected the signature {PC2_MAGIC!r})")
    _, version, V, start, rate, T = _PC2_HEADER.unpack_from(data)
    if version != 1 or V < 0 or T < 0:
        raise ValueError(f"{path}: unsupported PC2 header (version {version}, {V} points, {T} samples)")
    want = _PC2_HEADER.size + 12 * V * T
    if len(data) != want:
        raise ValueError(f"{path}: expected {want} bytes for {T} samples of {V} points, got {len(data)}")
    v = np.frombuffer(data, dtype="<f4", offset=_PC2_HEADER.size).reshape(T, V, 3).astype(np.float32)
    return PointCache(vertices=v, start_frame=float(start), sample_rate=float(rate))


def _pad4(b: bytes, fill: bytes) -> bytes:
    return b + fill * (-len(b) % 4)


def write_gltf_animation(path, vertices, faces, fps: float, up: str = "y") -> Path:
    """Write an animated mesh as a glTF 2.0 binary with one morph target per frame (atomically).

    Parameters
    ----------
    path : str or Path
        Destination ending in ``.glb``.
    vertices : (T, V, 3) float array or tensor
    faces : (F, 3) int array or tensor
    fps : float
        Frames per second, > 0 (frame ``t`` is keyed at ``t / fps`` seconds).
    up : {"y", "z"}
        The data's up axis; ``"z"`` rotates to glTF's Y-up (``(x, y, z) -> (x, z, -y)``).

    Returns
    -------
    Path
        The ``.glb`` file written.

    Examples
    --------
    >>> import os, tempfile
    >>> v = np.random.default_rng(0).random((3, 4, 3))
    >>> with tempfile.TemporaryDirectory() as d:
    ...     frames, faces, times = read_gltf_animation(write_gltf_animation(os.path.join(d, "a.glb"), v,
    ...                                                                     [[0, 1, 2], [0, 2, 3]], fps=30))
    >>> bool(np.allclose(frames, v, atol=1e-6)), bool(np.allclose(times, [0, 1 / 30, 2 / 30]))
    (True, True)
    """
    path = Path(path)
    if path.suffix != ".glb":
        raise ValueError(f"path: expected a .glb file name, got {path.name!r}")
    v = _frames(vertices).astype(np.float64)
    T, V = v.shape[:2]
    if hasattr(faces, "detach"):
        faces = faces.detach().cpu().numpy()
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected an (F, 3) integer array, got shape {tuple(f.shape)} dtype {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= V):
        raise ValueError(f"faces: indices must lie in [0, {V}), got [{f.min()}, {f.max()}]")
    if not fps > 0:
        raise ValueError(f"fps: expected > 0, got {fps!r}")
    if up not in ("y", "z"):
        raise ValueError(f"up: expected 'y' or 'z', got {up!r}")
    if up == "z":
        v = v @ _Z_UP_TO_Y_UP.T
    base = v[0].astype(np.float32)                             # (V, 3)
    deltas = (v[1:] - v[0]).astype(np.float32)                 # (T-1, V, 3)
    times = (np.arange(T) / float(fps)).astype(np.float32)     # (T,)
    weights = np.zeros((T, T - 1), dtype=np.float32)           # one-hot: frame t -> target t - 1
    weights[np.arange(1, T), np.arange(T - 1)] = 1.0
    blobs, views, accessors = [], [], []

    def add(arr: np.ndarray, target=None) -> int:
        off = sum(len(b) for b in blobs)
        raw = _pad4(np.ascontiguousarray(arr).tobytes(), b"\0")
        blobs.append(raw)
        view = {"buffer": 0, "byteOffset": off, "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        views.append(view)
        return len(views) - 1

    def accessor(view: int, count: int, kind: str, ctype: int, lo=None, hi=None, offset: int = 0) -> int:
        a = {"bufferView": view, "byteOffset": offset, "componentType": ctype, "count": count, "type": kind}
        if lo is not None:
            a["min"], a["max"] = [float(x) for x in np.atleast_1d(lo)], [float(x) for x in np.atleast_1d(hi)]
        accessors.append(a)
        return len(accessors) - 1

    i_idx = accessor(add(f.astype("<u4").reshape(-1), 34963), f.size, "SCALAR", 5125)
    i_pos = accessor(add(base.astype("<f4"), 34962), V, "VEC3", 5126, base.min(0), base.max(0))
    targets = []
    if T > 1:
        dview = add(deltas.astype("<f4"), 34962)
        for t in range(T - 1):
            d = deltas[t]
            targets.append({"POSITION": accessor(dview, V, "VEC3", 5126, d.min(0), d.max(0), offset=12 * V * t)})
    prim = {"attributes": {"POSITION": i_pos}, "indices": i_idx, "mode": 4}
    mesh = {"name": "body", "primitives": [prim]}
    gltf = {"asset": {"version": "2.0", "generator": "shellfit.body.export"}, "scene": 0,
            "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "body"}], "meshes": [mesh]}
    if targets:
        prim["targets"] = targets
        mesh["weights"] = [0.0] * (T - 1)
        mesh["extras"] = {"targetNames": [f"frame{t:05d}" for t in range(1, T)]}
        i_t = accessor(add(times.astype("<f4")), T, "SCALAR", 5126, times.min(), times.max())
        i_w = accessor(add(weights.astype("<f4").reshape(-1)), weights.size, "SCALAR", 5126)
        gltf["animations"] = [{"name": "motion", "samplers": [{"input": i_t, "output": i_w, "interpolation": "LINEAR"}],
                               "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}]}]
    binary = b"".join(blobs)
    gltf.update(buffers=[{"byteLength": len(binary)}], bufferViews=views, accessors=accessors)
    js = _pad4(json.dumps(gltf, separators=(",", ":")).encode(), b" ")
    total = 12 + 8 + len(js) + 8 + len(binary)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(struct.pack("<III", _GLB_MAGIC, 2, total))
            fh.write(struct.pack("<II", len(js), _JSON) + js)
            fh.write(struct.pack("<II", len(binary), _BIN) + binary)
    return path


def read_gltf_animation(path):
    """Read back a ``.glb`` written by :func:`write_gltf_animation`: the frames as the animation
    shows them at its key times (base plus the weighted morph targets), in glTF's Y-up axes.

    Returns
    -------
    frames : (T, V, 3) float32 array
    faces : (F, 3) int64 array
    times : (T,) float32 array

    Examples
    --------
    >>> import os, tempfile
    >>> v = np.zeros((2, 3, 3)); v[1, :, 2] = 1.0
    >>> with tempfile.TemporaryDirectory() as d:
    ...     frames, faces, times = read_gltf_animation(write_gltf_animation(os.path.join(d, "a.glb"), v, [[0, 1, 2]], 10))
    >>> frames[1, 0].tolist(), faces.tolist(), times.tolist()
    ([0.0, 0.0, 1.0], [[0, 1, 2]], [0.0, 0.10000000149011612])
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"glTF file not found: {path}")
    data = path.read_bytes()
    if len(data) < 20 or struct.unpack_from("<I", data)[0] != _GLB_MAGIC:
        raise ValueError(f"{path}: not a glTF binary (.glb)")
    jlen, jtype = struct.unpack_from("<II", data, 12)
    if jtype != _JSON:
        raise ValueError(f"{path}: first chunk is not JSON")
    gltf = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    binary = data[28 + jlen:28 + jlen + blen]
    dtypes = {5125: "<u4", 5126: "<f4"}
    width = {"SCALAR": 1, "VEC3": 3}

    def read(i: int) -> np.ndarray:
        a = gltf["accessors"][i]
        view = gltf["bufferViews"][a["bufferView"]]
        off = view.get("byteOffset", 0) + a.get("byteOffset", 0)
        n = a["count"] * width[a["type"]]
        return np.frombuffer(binary, dtype=dtypes[a["componentType"]], count=n, offset=off).reshape(a["count"], -1)

    prim = gltf["meshes"][0]["primitives"][0]
    base = read(prim["attributes"]["POSITION"])
    faces = read(prim["indices"]).reshape(-1, 3).astype(np.int64)
    targets = np.stack([read(t["POSITION"]) for t in prim.get("targets", [])]) if prim.get("targets") \
        else np.zeros((0,) + base.shape, np.float32)
    if "animations" not in gltf:
        return base[None].astype(np.float32), faces, np.zeros(1, np.float32)
    s = gltf["animations"][0]["samplers"][0]
    times = read(s["input"]).reshape(-1)
    w = read(s["output"]).reshape(len(times), len(targets))
    frames = base[None] + np.einsum("tk,kvd->tvd", w, targets)
    return frames.astype(np.float32), faces, times.astype(np.float32)


def export_animation(path, vertices, faces, fps: float, up: str = "y") -> list:
    """One-shot animated export, by the suffix of ``path``: ``.pc2`` (writes the point cache and
    the frame-0 mesh as ``.obj`` beside it) or ``.glb`` (glTF with morph targets).

    Parameters
    ----------
    path : str or Path
    vertices : (T, V, 3) float array or tensor
    faces : (F, 3) int array or tensor
    fps : float
    up : {"y", "z"}
        Used by ``.glb`` only (pc2 keeps the data's axes; set them in Blender's modifier).

    Returns
    -------
    list of Path
        The files written.

    Examples
    --------
    >>> import os, tempfile
    >>> v = np.zeros((2, 3, 3)); v[:, 1, 0] = 1.0; v[:, 2, 1] = 1.0
    >>> with tempfile.TemporaryDirectory() as d:
    ...     print([p.name for p in export_animation(os.path.join(d, "body.pc2"), v, [[0, 1, 2]], fps=120)])
    ['body.pc2', 'body.obj']
    """
    path = Path(path)
    if path.suffix == ".pc2":
        v = _frames(vertices)
        if not fps > 0:
            raise ValueError(f"fps: expected > 0, got {fps!r}")
        out = [write_pc2(path, v), save_mesh(path.with_suffix(".obj"), v[0], np.asarray(
            faces.detach().cpu().numpy() if hasattr(faces, "detach") else faces))]
        log.info("wrote %s (%d frames; set the Blender scene to %g fps) and %s", out[0], len(v), fps, out[1])
        return out
    if path.suffix == ".glb":
        return [write_gltf_animation(path, vertices, faces, fps, up=up)]
    raise ValueError(f"path: expected a .pc2 or .glb file name, got {path.name!r}")

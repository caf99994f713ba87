"""One-shot rendering functions, grids, film strips, turntables, animations and image files.

The functions share one cached :class:`~viewer.renderer.OffscreenRenderer` per process (created on
first use), so a script that renders many images pays the GL start-up once. Pass ``renderer=`` to
use your own.
"""
from __future__ import annotations

import atexit
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from .colors import draw_colorbar, draw_text, scalar_range
from .geometry import validate_mesh_arrays
from .renderer import OffscreenRenderer, validate_size

__all__ = ["render_mesh", "render_grid", "render_modes", "render_strip", "render_sequence", "turntable",
           "tile_images", "save_image", "animate", "load_mesh_file", "default_renderer"]

logger = logging.getLogger(__name__)
_DEFAULT: dict = {"renderer": None}


def default_renderer() -> OffscreenRenderer:
    """The process-wide renderer used when no ``renderer=`` is given (created on first call)."""
    if _DEFAULT["renderer"] is None:
        _DEFAULT["renderer"] = OffscreenRenderer(800)
        atexit.register(_close_default)  # free GL before interpreter teardown (avoids noisy exits)
    return _DEFAULT["renderer"]


def _close_default() -> None:
    r, _DEFAULT["renderer"] = _DEFAULT["renderer"], None
    if r is not None:
        try:
            r.close()
        except Exception:  # pragma: no cover - best effort at exit
            logger.debug("closing the default renderer at exit failed", exc_info=True)


def render_mesh(verts=None, faces=None, *, scalars=None, cmap="viridis", colors=None, view="front",
                up="y", size=(800, 800), points=None, renderer: OffscreenRenderer | None = None,
                **kwargs) -> np.ndarray:
    """Render one mesh (and/or markers) to an RGB image.

    Parameters
    ----------
    verts : (V, 3) float array
    faces : (F, 3) int array
    scalars : (V,) float array, optional
        Per-vertex field drawn with ``cmap`` and a colour bar (``colorbar=False`` to omit it,
        ``colorbar_label=`` to title it, ``vmin``/``vmax``/``symmetric`` for the range).
    colors : colour or (V, 3|4) colours, optional
        Floats in [0, 1] or integers 0..255.
    view : str or (3,) array
        ``'front'``, ``'back'``, ``'left'``, ``'right'``, ``'top'``, ``'bottom'``, ``'iso'``
        or a direction from the object to the camera (see :mod:`viewer.camera`).
    up : {'y', 'z'}
        World up axis: ``'y'`` for FAUST/SCAPE, ``'z'`` for anny.
    size : int or (width, height)
    points : (N, 3) float array, optional
        Markers as small spheres; with ``observed=`` (N, 3) the observed markers are drawn too and
        joined to ``points`` by lines.
    renderer : OffscreenRenderer, optional
    **kwargs
        Passed to :meth:`OffscreenRenderer.render` (``azimuth``, ``elevation``, ``camera``,
        ``shading``, ``point_colors``, ``point_radius``, ``observed``, ...).

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    r = renderer if renderer is not None else default_renderer()
    return r.render(verts, faces, scalars=scalars, cmap=cmap, colors=colors, view=view, up=up,
                    size=size, points=points, **kwargs)


def _as_mesh_list(meshes) -> list[tuple[np.ndarray, np.ndarray]]:
    if isinstance(meshes, (str, bytes)) or not hasattr(meshes, "__len__") or len(meshes) == 0:
        raise ValueError("meshes must be a non-empty list of (verts, faces) pairs")
    out = []
    for i, m in enumerate(meshes):
        if not isinstance(m, (tuple, list)) or len(m) != 2:
            raise ValueError(f"meshes[{i}] must be a (verts, faces) pair")
        out.append(validate_mesh_arrays(*m))
    return out


def tile_images(images, cols: int, labels=None, row_labels=None, background=(255, 255, 255),
                font_px: int | None = None) -> np.ndarray:
    """Tile equally sized images row by row, with optional captions.

    Parameters
    ----------
    images : list of (h, w, 3) uint8 arrays
    cols : int
        Images per row; the last row is padded with background.
    labels : list of str, optional
        One caption per image, written in a band above it.
    row_labels : list of str, optional
        One label per row, written in a band to the left.

    Returns
    -------
    (rows * (h + band), (cols * w) + left, 3) uint8 ndarray
    """
    if len(images) == 0:
        raise ValueError("images must not be empty")
    h, w = images[0].shape[:2]
    if any(im.shape != images[0].shape for im in images):
        raise ValueError("all images must have the same shape")
    if not isinstance(cols, (int, np.integer)) or cols < 1:
        raise ValueError(f"cols must be a positive int, got {cols!r}")
    cols = min(int(cols), len(images))
    rows = -(-len(images) // cols)
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"labels must have one entry per image ({len(images)}), got {len(labels)}")
    if row_labels is not None and len(row_labels) != rows:
        raise ValueError(f"row_labels must have one entry per row ({rows}), got {len(row_labels)}")
    font_px = font_px or max(11, min(24, h // 14))
    band = int(1.6 * font_px) if labels is not None else 0
    left = int(5 * font_px) if row_labels is not None else 0
    out = np.empty((rows * (h + band), left + cols * w, 3), dtype=np.uint8)
    out[:] = np.asarray(background, dtype=np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        y0, x0 = r * (h + band) + band, left + c * w
        out[y0:y0 + h, x0:x0 + w] = im
    for i, text in enumerate(labels or []):
        r, c = divmod(i, cols)
        out = draw_text(out, text, (left + c * w + 0.5 * w, r * (h + band) + 0.5 * band),
                        size_px=font_px, color=(20, 20, 20), anchor="mm")
    for r, text in enumerate(row_labels or []):
        out = draw_text(out, text, (0.5 * left, r * (h + band) + band + 0.5 * h), size_px=font_px,
                        color=(20, 20, 20), anchor="mm")
    return out


def render_grid(meshes, cols: int, labels=None, *, row_labels=None, scalars=None, mesh_colors=None,
                cmap="viridis",
                vmin=None, vmax=None, symmetric: bool = False, colorbar: bool | None = None,
                colorbar_label: str | None = None, cell_size=(320, 320), view="front", up="y",
                shared_camera: bool = True, renderer: OffscreenRenderer | None = None,
                **kwargs) -> np.ndarray:
    """Several meshes side by side (e.g. rows = modes, columns = -2 sigma .. +2 sigma).

    Parameters
    ----------
    meshes : list of (verts (V_i, 3), faces (F_i, 3)) pairs
    cols : int
        Cells per row.
    labels : list of str, optional
        Caption per cell.
    row_labels : list of str, optional
        Label per row (e.g. ``'mode 1'``).
    scalars : list of (V_i,) arrays, optional
        One field per mesh, drawn with one common range and one colour bar for the whole grid.
    mesh_colors : list of colours or (V_i, 3|4) arrays, optional
        One colouring per mesh (e.g. transferred colours between matched shapes, see
        :func:`viewer.colors.position_colors`).
    cell_size : int or (width, height)
    shared_camera : bool
        One camera fitted to all meshes, so sizes and positions are comparable across cells
        (``False``: each cell framed on its own).
    **kwargs
        Passed to :meth:`OffscreenRenderer.render` (``colors``, ``shading``, ``azimuth``...).

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    mesh_list = _as_mesh_list(meshes)
    r = renderer if renderer is not None else default_renderer()
    cw, ch = validate_size(cell_size)
    rng = None
    if scalars is not None:
        if len(scalars) != len(mesh_list):
            raise ValueError(f"scalars must have one field per mesh ({len(mesh_list)}), got {len(scalars)}")
        rng = scalar_range(np.concatenate([np.asarray(s, float).reshape(-1) for s in scalars]),
                           vmin, vmax, symmetric)
    if mesh_colors is not None and len(mesh_colors) != len(mesh_list):
        raise ValueError(f"mesh_colors must have one entry per mesh ({len(mesh_list)}), got {len(mesh_colors)}")
    camera = None
    if shared_camera:
        camera = r.fit(np.concatenate([v for v, _ in mesh_list]), view, up, (cw, ch),
                       azimuth=kwargs.pop("azimuth", 0.0), elevation=kwargs.pop("elevation", 0.0))
    cells = []
    for i, (v, f) in enumerate(mesh_list):
        extra = {} if rng is None else {"scalars": scalars[i], "vmin": rng[0], "vmax": rng[1]}
        if mesh_colors is not None:
            extra["colors"] = mesh_colors[i]
        cells.append(r.render(v, f, view=view, up=up, camera=camera, size=(cw, ch), cmap=cmap,
                              colorbar=False, **extra, **kwargs))
    img = tile_images(cells, cols, labels, row_labels,
                      background=tuple(int(round(255 * c)) for c in r.settings.background))
    if (colorbar if colorbar is not None else rng is not None):
        if rng is None:
            raise ValueError("colorbar=True needs scalars")
        from .colors import colorbar_width
        bar_w = colorbar_width(img.shape[0], max(60, int(0.3 * cw)), colorbar_label)
        img = np.concatenate([img, draw_colorbar(img.shape[0], bar_w, cmap, rng[0], rng[1],
                                                 colorbar_label)], axis=1)
    return img


def render_modes(mean, modes, faces, stdevs=None, steps=(-2, -1, 0, 1, 2), **kwargs) -> np.ndarray:
    """Principal variations as a grid: rows = modes, columns = ``mean + k * stdev * mode``.

    Parameters
    ----------
    mean : (V, 3) float array
        Mean shape.
    modes : (K, V, 3) float array or callable
        Unit-free directions (e.g. PCA eigenvectors) scaled by ``stdevs``; or a callable
        ``modes(m, t) -> (V, 3)`` giving the shape at ``t`` standard deviations along mode ``m``
        (for nonlinear models such as Shell PGA, whose shapes are exp maps), with ``K`` taken
        from ``stdevs``.
    faces : (F, 3) int array
    stdevs : (K,) float array, optional
        Standard deviation per mode (default 1).
    steps : sequence of float
        Columns in units of standard deviations.
    **kwargs
        Passed to :func:`render_grid` (``cell_size``, ``up``, ``view``, ``scalars``...).

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    mean = np.asarray(mean, dtype=np.float64)
    if callable(modes):
        if stdevs is None:
            raise ValueError("stdevs is needed (it gives the number of modes) when modes is a callable")
        n_modes = len(stdevs)
        shapes = [np.asarray(modes(m, float(t)), dtype=np.float64) for m in range(n_modes) for t in steps]
    else:
        d = np.asarray(modes, dtype=np.float64)
        if d.ndim != 3 or d.shape[1:] != mean.shape:
            raise ValueError(f"modes must have shape (K, {mean.shape[0]}, 3), got {d.shape}")
        n_modes = d.shape[0]
        sd = np.ones(n_modes) if stdevs is None else np.asarray(stdevs, dtype=np.float64).reshape(-1)
        if sd.shape != (n_modes,):
            raise ValueError(f"stdevs must have one entry per mode ({n_modes}), got {sd.shape}")
        shapes = [mean + t * sd[m] * d[m] for m in range(n_modes) for t in steps]
    labels = [("mean" if t == 0 else f"{t:+g}\u03c3") for t in steps] * n_modes
    kwargs.setdefault("cell_size", (180, 240))
    return render_grid([(v, faces) for v in shapes], cols=len(steps), labels=labels,
                       row_labels=[f"mode {m + 1}" for m in range(n_modes)], **kwargs)


def render_strip(verts_seq, faces, labels=None, *, cell_size=(240, 360), **kwargs) -> np.ndarray:
    """A film strip of one mesh sequence (a geodesic path, poses...) in one row.

    Parameters
    ----------
    verts_seq : (T, V, 3) float array or list of (V, 3)
    faces : (F, 3) int array
    labels : list of str, optional
    **kwargs
        Passed to :func:`render_grid`.

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    seq = [np.asarray(v) for v in verts_seq]
    return render_grid([(v, faces) for v in seq], cols=len(seq), labels=labels,
                       cell_size=cell_size, **kwargs)


def render_sequence(verts_seq, faces, *, view="front", up="y", size=(640, 640),
                    renderer: OffscreenRenderer | None = None, scalars_seq=None, **kwargs) -> list:
    """Frames of an animation with one camera fitted to every frame (no jitter).

    Parameters
    ----------
    verts_seq : (T, V, 3) float array or list of (V, 3)
    faces : (F, 3) int array
    scalars_seq : (T, V) float array, optional
        A field per frame, drawn with one common range.
    **kwargs
        Passed to :meth:`OffscreenRenderer.render`.

    Returns
    -------
    list of T (H, W, 3) uint8 arrays
    """
    seq = [validate_mesh_arrays(v, faces)[0] for v in verts_seq]
    if len(seq) == 0:
        raise ValueError("verts_seq must hold at least one frame")
    r = renderer if renderer is not None else default_renderer()
    w, h = validate_size(size)
    extra = {}
    if scalars_seq is not None:
        if len(scalars_seq) != len(seq):
            raise ValueError(f"scalars_seq must have one field per frame ({len(seq)}), got {len(scalars_seq)}")
        lo, hi = scalar_range(np.asarray(scalars_seq, float), kwargs.pop("vmin", None),
                              kwargs.pop("vmax", None), kwargs.pop("symmetric", False))
        extra = {"vmin": lo, "vmax": hi}
    bar = kwargs.get("colorbar", scalars_seq is not None)
    bar_w = r.colorbar_width(w, h, kwargs.get("colorbar_label")) if bar else 0
    camera = kwargs.pop("camera", None) or r.fit(np.concatenate(seq), view, up, (w - bar_w, h),
                                                 azimuth=kwargs.pop("azimuth", 0.0),
                                                 elevation=kwargs.pop("elevation", 0.0))
    frames = []
    for t, v in enumerate(seq):
        sc = None if scalars_seq is None else scalars_seq[t]
        frames.append(r.render(v, faces, camera=camera, size=(w, h), scalars=sc, **extra, **kwargs))
    return frames


def turntable(verts, faces, n_frames: int = 36, *, view="front", up="y", elevation: float = 10.0,
              size=(640, 640), renderer: OffscreenRenderer | None = None, shading: str = "smooth",
              **geometry) -> list:
    """Frames of the mesh turning once about the up axis (geometry uploaded once).

    Parameters
    ----------
    verts : (V, 3) float array
    faces : (F, 3) int array
    n_frames : int
        Frames per full turn.
    elevation : float
        Camera elevation in degrees.
    **geometry
        ``colors``, ``scalars``, ``points``... as in :meth:`OffscreenRenderer.set_geometry`
        (no colour bar is drawn).

    Returns
    -------
    list of n_frames (H, W, 3) uint8 arrays
    """
    if not isinstance(n_frames, (int, np.integer)) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive int, got {n_frames!r}")
    r = renderer if renderer is not None else default_renderer()
    w, h = validate_size(size)
    info = r.set_geometry(verts, faces, shading=shading, **geometry)
    pts = info["fit_points"]
    # one distance for all angles: fit from the view that needs the farthest camera
    cams = [r.fit(pts, view, up, (w, h), azimuth=360.0 * k / n_frames, elevation=elevation)
            for k in range(n_frames)]
    centre = 0.5 * (pts.min(0) + pts.max(0))
    dist = max(np.linalg.norm(c.position - centre) for c in cams)
    frames = []
    for c in cams:
        d = c.position - centre
        pose = c.pose.copy()
        pose[:3, 3] = centre + d / np.linalg.norm(d) * dist
        cam = type(c)(pose=pose, yfov=c.yfov, aspect=c.aspect, znear=min(x.znear for x in cams),
                      zfar=max(x.zfar for x in cams) + dist)
        frames.append(r.draw(cam, (w, h), shading))
    return frames


def _atomic_target(path: Path):
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def save_image(path, img) -> Path:
    """Write an ``(H, W, 3|4)`` uint8 image (PNG/JPEG by extension) atomically.

    Returns
    -------
    Path
        The written file.
    """
    path = Path(path)
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
        raise ValueError(f"img must be an (H, W, 3|4) uint8 array, got {arr.shape} {arr.dtype}")
    if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"path must end in .png, .jpg or .jpeg, got {path.name!r}")
    from PIL import Image
    tmp = _atomic_target(path)
    try:
        Image.fromarray(arr).save(tmp, optimize=True) if path.suffix.lower() == ".png" else \
            Image.fromarray(arr[..., :3]).save(tmp, quality=92)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def animate(frames, path, fps: float = 15.0, loop: int = 0) -> Path:
    """Write frames as an animated GIF or an MP4 (by extension) atomically, through imageio.

    Parameters
    ----------
    frames : list of (H, W, 3) uint8 arrays
    path : str or Path
        ``.gif`` (Pillow) or ``.mp4`` (needs the ``imageio-ffmpeg`` package).
    fps : float
    loop : int
        GIF repeat count (0 = forever).

    Returns
    -------
    Path
    """
    path = Path(path)
    if len(frames) == 0:
        raise ValueError("frames must not be empty")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    shape = np.asarray(frames[0]).shape
    if any(np.asarray(f).shape != shape for f in frames) or len(shape) != 3:
        raise ValueError("frames must all be (H, W, 3) arrays of one shape")
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"path must end in .gif or .mp4, got {path.name!r}")
    try:
        import imageio.v3 as iio
    except ImportError as exc:  # pragma: no cover
        raise RuntimeError("animations need imageio: pip install 'shellfit[render]'") from exc
    tmp = _atomic_target(path)
    try:
        stack = np.stack([np.asarray(f, dtype=np.uint8)[..., :3] for f in frames])
        if suffix == ".gif":
            iio.imwrite(tmp, stack, extension=".gif", duration=1000.0 / fps, loop=loop)
        elif suffix == ".mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError as exc:
                raise RuntimeError("MP4 output needs imageio-ffmpeg: pip install imageio-ffmpeg "
                                   "(or write a .gif)") from exc
            h, w = shape[:2]  # H.264 with yuv420p wants even sizes
            _write_mp4(tmp, stack[:, : h - h % 2, : w - w % 2], fps)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _write_mp4(tmp: Path, stack: np.ndarray, fps: float) -> None:
    import imageio.v2 as iio2
    with iio2.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=7,
                         macro_block_size=1, pixelformat="yuv420p") as writer:
        for frame in stack:
            writer.append_data(frame)


def load_mesh_file(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a mesh file with trimesh, never reordering or merging vertices.

    Returns
    -------
    verts : (V, 3) float64 ndarray, faces : (F, 3) int64 ndarray
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    import trimesh
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise ValueError(f"could not read mesh {path}: {exc}") from exc
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    if v.ndim != 2 or len(v) == 0:
        raise ValueError(f"mesh file {path} has no vertices")
    return validate_mesh_arrays(v, f.reshape(-1, 3))

"""Colour maps for per-vertex scalar fields, colour bars and text labels drawn on images."""
from __future__ import annotations

import logging

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["scalar_colors", "scalar_range", "position_colors", "draw_colorbar", "colorbar_width", "draw_text", "to_float_rgba",
           "DEFAULT_COLOR"]

DEFAULT_COLOR = (0.72, 0.76, 0.84)  # light blue-grey for plain meshes


def _matplotlib_cmap(cmap):
    try:
        import matplotlib
    except ImportError as exc:  # pragma: no cover - matplotlib is in the render extra
        raise RuntimeError("colour maps need matplotlib: pip install 'shellfit[render]'") from exc
    if not isinstance(cmap, str):
        return cmap
    try:
        return matplotlib.colormaps[cmap]
    except KeyError:
        raise ValueError(f"cmap must be a matplotlib colour map name, got {cmap!r}") from None


def to_float_rgba(colors, n: int, name: str = "colors") -> np.ndarray:
    """Colours as an ``(n, 4)`` float32 array in [0, 1].

    Parameters
    ----------
    colors : (3,) or (4,) or (n, 3) or (n, 4) array
        Floats are read as [0, 1]; integer arrays as 0..255 (and converted).
    n : int
        Number of rows wanted (a single colour is repeated).
    name : str
        Argument name for error messages.

    Returns
    -------
    (n, 4) float32 ndarray
    """
    c = np.asarray(colors)
    if c.dtype.kind in "iu":
        if c.size and c.max() <= 1:
            logger.warning("%s are integers <= 1 and are read as 0..255 (nearly black); "
                           "pass floats such as (1.0, 0.0, 0.0) for colours in [0, 1]", name)
        c = c.astype(np.float64) / 255.0
    elif c.dtype.kind != "f":
        raise ValueError(f"{name} must be numeric, got dtype {c.dtype}")
    c = c.astype(np.float64)
    if c.ndim == 1:
        if c.shape[0] not in (3, 4):
            raise ValueError(f"{name} as one colour must have 3 or 4 entries, got {c.shape[0]}")
        c = np.broadcast_to(c, (n, c.shape[0]))
    if c.ndim != 2 or c.shape[0] != n or c.shape[1] not in (3, 4):
        raise ValueError(f"{name} must be (3,), (4,), ({n}, 3) or ({n}, 4), got {c.shape}")
    if not np.all(np.isfinite(c)) or c.min() < 0.0 or c.max() > 1.0:
        raise ValueError(f"{name} as floats must lie in [0, 1] (integers are read as 0..255)")
    if c.shape[1] == 3:
        c = np.concatenate([c, np.ones((n, 1))], axis=1)
    return np.ascontiguousarray(c, dtype=np.float32)


def position_colors(verts) -> np.ndarray:
    """Colours from normalised positions, for showing a correspondence (colour transfer).

    Each coordinate is rescaled to [0.1, 0.9] over the bounding box and used as R, G, B; give the
    target of a point-to-point map ``p2p`` (target vertex -> source vertex) the colours
    ``position_colors(source_verts)[p2p]``: matched regions then share colours.

    Parameters
    ----------
    verts : (V, 3) float array

    Returns
    -------
    (V, 3) float ndarray in [0.1, 0.9]
    """
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    lo, hi = v.min(axis=0), v.max(axis=0)
    span = np.where(hi > lo, hi - lo, 1.0)
    return 0.1 + 0.8 * (v - lo) / span


def scalar_range(values, vmin=None, vmax=None, symmetric: bool = False) -> tuple[float, float]:
    """The colour-map range: given bounds, else the finite min/max (``symmetric``: +-max|v|)."""
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    if finite.size == 0:
        raise ValueError("scalars has no finite value")
    if symmetric:
        m = float(np.max(np.abs(finite)))
        lo, hi = -m, m
    else:
        lo, hi = float(finite.min()), float(finite.max())
    lo = lo if vmin is None else float(vmin)
    hi = hi if vmax is None else float(vmax)
    if hi < lo:
        raise ValueError(f"vmax ({hi}) must be >= vmin ({lo})")
    return lo, hi


def scalar_colors(values, cmap="viridis", vmin=None, vmax=None, symmetric: bool = False,
                  nan_color=(0.5, 0.5, 0.5)) -> tuple[np.ndarray, tuple[float, float]]:
    """Map scalars to colours.

    Parameters
    ----------
    values : (N,) float array
        Per-vertex scalar field (energy density, error, geodesic distance...).
    cmap : str or matplotlib colormap
    vmin, vmax : float, optional
        Range mapped to the ends of the colour map (values outside are clipped). A constant field
        (``vmin == vmax``) maps every value to the middle of the colour map.
    symmetric : bool
        Default range ``[-max|v|, max|v|]`` (for signed fields with a diverging map).
    nan_color : (3,) float
        Colour of non-finite values.

    Returns
    -------
    colors : (N, 4) float32 ndarray in [0, 1]
    (vmin, vmax) : the range used
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    lo, hi = scalar_range(v, vmin, vmax, symmetric)
    t = np.full_like(v, 0.5) if hi == lo else (v - lo) / (hi - lo)
    t = np.clip(np.nan_to_num(t, nan=0.5), 0.0, 1.0)
    rgba = np.asarray(_matplotlib_cmap(cmap)(t), dtype=np.float32)
    bad = ~np.isfinite(v)
    if bad.any():
        rgba[bad, :3] = np.asarray(nan_color, dtype=np.float32)
    rgba[:, 3] = 1.0
    return rgba, (lo, hi)


_FONTS: dict = {}


def _font(size_px: int):
    """DejaVu Sans from matplotlib's data (has Greek letters such as sigma), else Pillow's default."""
    if size_px in _FONTS:
        return _FONTS[size_px]
    from PIL import ImageFont
    font = None
    try:
        from matplotlib import font_manager
        font = ImageFont.truetype(font_manager.findfont("DejaVu Sans", fallback_to_default=True), size_px)
    except (ImportError, OSError, ValueError):
        try:
            font = ImageFont.load_default(size=size_px)
        except TypeError:  # Pillow < 10.1: fixed bitmap font
            font = ImageFont.load_default()
    _FONTS[size_px] = font
    return font


def draw_text(img: np.ndarray, text: str, xy, size_px: int = 16, color=(0, 0, 0),
              anchor: str = "la") -> np.ndarray:
    """Draw ``text`` onto an ``(H, W, 3)`` uint8 image (returns a new array).

    ``xy`` is ``(column, row)``; ``anchor`` is Pillow's text anchor (``'la'`` left-ascender,
    ``'ma'`` middle, ``'rm'`` right-middle, ...).
    """
    from PIL import Image, ImageDraw
    pil = Image.fromarray(np.ascontiguousarray(img))
    ImageDraw.Draw(pil).text(tuple(int(round(c)) for c in xy), str(text), fill=tuple(color),
                             font=_font(size_px), anchor=anchor)
    return np.asarray(pil).copy()


def _text_width(text: str, size_px: int) -> float:
    font = _font(size_px)
    try:
        return float(font.getlength(text))
    except AttributeError:  # very old Pillow
        return 0.6 * size_px * len(text)


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def colorbar_width(height: int, width_hint: int, label: str | None = None) -> int:
    """Strip width that holds the tick labels and, if given, the title at the default font."""
    font_px = max(10, min(18, height // 40))
    need = int(0.32 * width_hint + _text_width("-0.000", font_px) + 10)
    if label:
        need = max(need, int(_text_width(label, font_px) + 12))
    return max(width_hint, need)


def draw_colorbar(height: int, width: int, cmap="viridis", vmin: float = 0.0, vmax: float = 1.0,
                  label: str | None = None, background=(255, 255, 255), n_ticks: int = 5) -> np.ndarray:
    """A vertical colour bar strip with tick labels, ``vmax`` at the top.

    Parameters
    ----------
    height, width : int
        Size of the strip in pixels (the bar itself takes the left ~22% of the width).
    cmap, vmin, vmax
        Colour map and the range it spans.
    label : str, optional
        Title written above the bar.

    Returns
    -------
    (height, width, 3) uint8 ndarray
    """
    strip = np.empty((height, width, 3), dtype=np.uint8)
    strip[:] = np.asarray(background, dtype=np.uint8)
    font_px = max(10, min(18, height // 40))
    top = int(0.12 * height)
    bot = int(0.88 * height)
    x0 = int(0.10 * width)
    x1 = x0 + max(4, int(0.22 * width))
    t = np.linspace(1.0, 0.0, bot - top)  # top of the bar = vmax
    colors = (np.asarray(_matplotlib_cmap(cmap)(t))[:, :3] * 255.0 + 0.5).astype(np.uint8)
    strip[top:bot, x0:x1] = colors[:, None, :]
    strip[top - 1:bot + 1, [x0 - 1, x1]] = 60  # thin frame
    strip[[top - 1, bot], x0 - 1:x1 + 1] = 60
    ticks = np.linspace(vmax, vmin, n_ticks) if vmax > vmin else np.array([vmin])
    rows = np.linspace(top, bot - 1, n_ticks) if vmax > vmin else np.array([0.5 * (top + bot)])
    for value, row in zip(ticks, rows):
        r = int(round(row))
        strip[r, x1:x1 + 4] = 60
        strip = draw_text(strip, _fmt(value), (x1 + 6, r), size_px=font_px, color=(30, 30, 30),
                          anchor="lm")
    if label:
        px = font_px
        while px > 8 and _text_width(label, px) > 0.96 * width:
            px -= 1
        strip = draw_text(strip, label, (0.5 * width, 0.5 * top), size_px=px, color=(30, 30, 30),
                          anchor="mm")
    return strip

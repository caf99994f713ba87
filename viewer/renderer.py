"""The reusable offscreen renderer: numpy meshes, scalar fields and markers to RGB images.

A :class:`OffscreenRenderer` owns one GL context, one pyrender scene with a camera and a light rig
that moves with the camera (key, fill and rim directional lights plus ambient), and swaps the
geometry for each call. Creating it costs a few hundred milliseconds (context, shader compilation);
later frames reuse everything, which is what makes animations and grids fast.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ._backend import GL_INSTALL_HINT, gl_platform, import_pyrender
from .camera import Camera, fit_camera
from .colors import DEFAULT_COLOR, colorbar_width, draw_colorbar, scalar_colors, to_float_rgba
from .geometry import (spheres, tubes, validate_mesh_arrays, validate_points, vertex_face_incidence,
                       vertex_normals)

__all__ = ["OffscreenRenderer", "RenderSettings", "validate_size"]

logger = logging.getLogger(__name__)

SHADINGS = ("smooth", "faceted", "none")
_LIVE: set = set()  # ids of open renderers (they share one EGL display)


@dataclass(frozen=True)
class RenderSettings:
    """Appearance shared by every frame of a renderer.

    Attributes
    ----------
    background : (3,) float in [0, 1]
        Clear colour (white by default).
    yfov_deg : float
        Vertical field of view of the automatic camera, degrees.
    margin : float
        Fraction of the half-field left empty around the fitted data.
    roughness : float
        PBR roughness of surfaces in [0, 1] (metallic is 0).
    key_light, fill_light, rim_light : float
        Intensities of the three directional lights attached to the camera.
    ambient : float
        Ambient light level.
    colorbar_fraction : float
        Width of the colour bar strip as a fraction of the image width.
    msaa : int
        Multisample anti-aliasing samples (0 = off; pyrender's own choice is 4).
    msaa_max_faces : int or None
        Frames with more drawn triangles than this skip MSAA: on a software rasteriser (llvmpipe)
        4x MSAA costs about 2 microseconds per triangle at 800x800 (a 40k-vertex mesh: ~230 ms
        instead of ~90 ms per frame on 2 loaded cores, see the benchmark). ``None``: always MSAA.
    shader : {'lean', 'pbr'}
        Lit shading: the viewer's Lambert + Blinn-Phong shader (fast on llvmpipe) or pyrender's
        metallic-roughness shader.
    """

    background: tuple = (1.0, 1.0, 1.0)
    yfov_deg: float = 30.0
    margin: float = 0.06
    roughness: float = 0.7
    key_light: float = 2.8
    fill_light: float = 0.9
    rim_light: float = 0.8
    ambient: float = 0.2
    colorbar_fraction: float = 0.16
    msaa: int = 4
    msaa_max_faces: int | None = 40000
    shader: str = "lean"


def validate_size(size) -> tuple[int, int]:
    """``size`` as ``(width, height)`` ints; an int means a square image."""
    if isinstance(size, (int, np.integer)):
        size = (int(size), int(size))
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be an int or (width, height), got {size!r}") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise ValueError(f"size must be between 16 and 8192 pixels per side, got {(w, h)}")
    return w, h


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    m = np.eye(4)
    if axis == "x":
        m[1:3, 1:3] = [[c, -s], [s, c]]
    else:  # y
        m[0, 0], m[0, 2], m[2, 0], m[2, 2] = c, s, -s, c
    return m


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume of a closed triangle mesh (positive when faces wind outwards)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->", a, np.cross(b, c))) / 6.0


def _srgb_to_linear(rgba: np.ndarray) -> np.ndarray:
    """pyrender's lit shader works in linear space and applies gamma 1/2.2 at the end."""
    out = rgba.copy()
    out[:, :3] = np.power(out[:, :3], 2.2)
    return out


class OffscreenRenderer:
    """Render numpy meshes offscreen (EGL, or OSMesa as fallback), reusing one GL context.

    Parameters
    ----------
    size : int or (width, height)
        Default image size in pixels.
    settings : RenderSettings, optional
        Appearance (background, field of view, lights).

    Raises
    ------
    RuntimeError
        When no offscreen GL platform can be created (the message names the apt packages) or
        pyrender is missing (the message names the pip extra).

    Examples
    --------
    >>> with OffscreenRenderer(800) as r:                                  # doctest: +SKIP
    ...     img = r.render(verts, faces, scalars=err, view="front", up="y")
    """

    def __init__(self, size=(800, 800), settings: RenderSettings | None = None):
        self.size = validate_size(size)
        self.settings = settings if settings is not None else RenderSettings()
        if self.settings.msaa not in (0, 2, 4, 8):
            raise ValueError(f"settings.msaa must be 0, 2, 4 or 8, got {self.settings.msaa}")
        if self.settings.shader not in ("lean", "pbr"):
            raise ValueError(f"settings.shader must be 'lean' or 'pbr', got {self.settings.shader!r}")
        pyrender = import_pyrender()
        self._pr = pyrender
        try:
            self._gl = pyrender.OffscreenRenderer(*self.size)
        except Exception as exc:  # EGL/OSMesa errors come in many types
            raise RuntimeError(f"could not create an offscreen GL context with PYOPENGL_PLATFORM="
                               f"{gl_platform()} ({type(exc).__name__}: {exc}); {GL_INSTALL_HINT}") from exc
        _LIVE.add(id(self))
        s = self.settings
        self._patch()
        self._scene = pyrender.Scene(bg_color=np.r_[np.asarray(s.background, float), 1.0],
                                     ambient_light=np.full(3, s.ambient))
        self._camera = pyrender.PerspectiveCamera(yfov=np.deg2rad(s.yfov_deg), znear=0.01,
                                                  zfar=100.0, aspectRatio=1.0)
        self._cam_node = self._scene.add(self._camera, pose=np.eye(4))
        rig = [(s.key_light, _rot("y", -35.0) @ _rot("x", 30.0)),   # from upper left
               (s.fill_light, _rot("y", 45.0) @ _rot("x", -5.0)),   # from the right
               (s.rim_light, _rot("y", 160.0) @ _rot("x", 35.0))]   # from behind, above
        for intensity, rel in rig:
            if intensity > 0:
                node = pyrender.Node(light=pyrender.DirectionalLight(color=np.ones(3),
                                                                     intensity=float(intensity)),
                                     matrix=rel)
                self._scene.add_node(node, parent_node=self._cam_node)
        self._materials = {
            ds: pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0,
                                                   roughnessFactor=float(s.roughness), doubleSided=ds)
            for ds in (False, True)}
        self._nodes: list = []
        self._n_faces = 0
        self._topology_cache: dict = {}
        self._last_topology = None

    def _patch(self) -> None:
        from . import _patches
        _patches.install(self._gl._renderer, int(self.settings.msaa))
        if self.settings.shader == "lean" and not _patches.use_lean_shader(self._gl._renderer):
            logger.warning("viewer shaders not found in %s; using pyrender's PBR shader", _patches.SHADER_DIR)

    def _resize(self, w: int, h: int) -> None:
        gl = self._gl
        if (gl.viewport_width, gl.viewport_height) == (w, h):
            return
        gl.viewport_width, gl.viewport_height = w, h
        if not gl._platform.supports_framebuffers():  # OSMesa: a new context of the new size
            gl.delete()
            gl._create()
            self._patch()

    # ------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Free the GL context (the renderer cannot be used afterwards)."""
        gl = getattr(self, "_gl", None)
        if gl is None:
            return
        _LIVE.discard(id(self))
        plat = gl._platform
        if _LIVE and hasattr(plat, "_egl_display"):
            # pyrender terminates the EGL display, which all renderers of the process share:
            # destroy only this context while other renderers are alive
            def _destroy_context_only(p=plat):
                from OpenGL.EGL import eglDestroyContext
                if p._egl_context is not None:
                    eglDestroyContext(p._egl_display, p._egl_context)
                p._egl_context = p._egl_display = None
            plat.delete_context = _destroy_context_only
        gl.delete()
        self._gl = None

    def __del__(self):  # pyrender's own __del__ would terminate the EGL display shared by all renderers
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ geometry
    def _topology(self, faces: np.ndarray, verts: np.ndarray) -> dict:
        """Per-topology facts, cached on the face array's content: closedness (every edge in exactly
        two faces, so back faces can be culled), outward winding (decided once, on the first
        vertices seen) and the vertex-face incidence used for vertex normals."""
        n_verts = len(verts)
        last = self._last_topology
        if last is not None and last[0] == n_verts and last[1].shape == faces.shape \
                and np.array_equal(last[1], faces):  # the same topology as the previous frame
            return last[2]
        key = (n_verts, faces.shape, hash(faces.tobytes()))
        topo = self._topology_cache.get(key)
        if topo is None:
            e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2)
            _, counts = np.unique(e[:, 0] * np.int64(n_verts) + e[:, 1], return_counts=True)
            closed = bool(len(faces)) and bool(np.all(counts == 2))
            flip = closed and _signed_volume(verts, faces) < 0  # inward winding: flip to cull right
            f = faces[:, ::-1].copy() if flip else faces
            topo = {"closed": closed, "faces": f, "incidence": vertex_face_incidence(f, n_verts)}
            if len(self._topology_cache) > 16:
                self._topology_cache.clear()
            self._topology_cache[key] = topo
        self._last_topology = (n_verts, faces.copy(), topo)
        return topo

    def _primitive(self, verts, faces, normals, rgba, shading: str, double_sided: bool = True):
        pr = self._pr
        rgba = rgba if shading == "none" else _srgb_to_linear(rgba)
        if shading == "faceted":
            tri = verts[faces].reshape(-1, 3)  # (3F, 3)
            fn = np.cross(tri[1::3] - tri[0::3], tri[2::3] - tri[0::3])
            fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
            normals = np.repeat(fn, 3, axis=0)
            rgba = rgba[faces.reshape(-1)]
            verts, faces = tri, np.arange(len(tri)).reshape(-1, 3)
        return pr.Primitive(positions=np.ascontiguousarray(verts, dtype=np.float32),
                            normals=np.ascontiguousarray(normals, dtype=np.float32),
                            indices=np.ascontiguousarray(faces, dtype=np.uint32),
                            color_0=np.ascontiguousarray(rgba, dtype=np.float32),
                            material=self._materials[bool(double_sided)], mode=4)  # 4 = GL_TRIANGLES

    def set_geometry(self, verts=None, faces=None, *, colors=None, scalars=None, cmap="viridis",
                     vmin=None, vmax=None, symmetric: bool = False, points=None, point_colors=None,
                     point_radius: float | None = None, observed=None, observed_color=(0.15, 0.35, 0.9),
                     line_color=(0.2, 0.2, 0.2), shading: str = "smooth") -> dict:
        """Replace the scene's geometry; returns what the caller needs (range, fit points).

        Parameters
        ----------
        verts : (V, 3) float array, optional
            Mesh vertices (numpy, list or torch tensor).
        faces : (F, 3) int array, optional
            Triangles; without faces (or with ``verts=None``) only the points are drawn.
        colors : (3,), (4,), (V, 3) or (V, 4) array, optional
            Mesh colour(s); floats in [0, 1], integers 0..255. Default light blue-grey.
        scalars : (V,) float array, optional
            Per-vertex field shown through ``cmap`` (overrides ``colors``).
        cmap, vmin, vmax, symmetric
            See :func:`viewer.colors.scalar_colors`.
        points : (N, 3) float array, optional
            Markers / point cloud drawn as small spheres (rows with NaN are not drawn).
        point_colors : colour or (N, 3|4) colours, optional
            Default red.
        point_radius : float, optional
            Sphere radius in data units; default 0.8% of the bounding-box diagonal.
        observed : (N, 3) float array, optional
            Observed markers matched row by row to ``points``: drawn as spheres in
            ``observed_color`` and joined to ``points`` by thin tubes in ``line_color``
            (pairs with a NaN end are not drawn).
        shading : {'smooth', 'faceted', 'none'}
            Smooth (vertex normals), faceted (face normals) or unlit exact colours.

        Returns
        -------
        dict with ``fit_points`` ((M, 3) everything drawn) and ``range`` ((vmin, vmax) or None).
        """
        if shading not in SHADINGS:
            raise ValueError(f"shading must be one of {SHADINGS}, got {shading!r}")
        for node in self._nodes:
            self._scene.remove_node(node)
        self._nodes = []
        prims, fit, rng = [], [], None
        if verts is not None and faces is not None:
            v, f = validate_mesh_arrays(verts, faces)
            if scalars is not None:
                sc = np.asarray(scalars.detach().cpu().numpy() if hasattr(scalars, "detach") else scalars,
                                dtype=np.float64).reshape(-1)
                if sc.shape[0] != v.shape[0]:
                    raise ValueError(f"scalars must have one value per vertex ({v.shape[0]}), "
                                     f"got {sc.shape[0]}")
                rgba, rng = scalar_colors(sc, cmap, vmin, vmax, symmetric)
            else:
                rgba = to_float_rgba(DEFAULT_COLOR if colors is None else colors, len(v), "colors")
            if len(f):
                topo = self._topology(f, v)
                f = topo["faces"]
                prims.append(self._primitive(v, f, vertex_normals(v, f, topo["incidence"]), rgba, shading,
                                             double_sided=not topo["closed"]))
            fit.append(v)
        elif verts is not None:  # a point cloud given as verts without faces
            points = verts if points is None else np.concatenate([validate_points(verts, "verts"),
                                                                  validate_points(points)])
        elif faces is not None:
            raise ValueError("faces given without verts")
        pts = validate_points(points) if points is not None else np.zeros((0, 3))
        obs = validate_points(observed, "observed") if observed is not None else None
        if obs is not None and obs.shape != pts.shape:
            raise ValueError(f"observed must match points row by row: points {pts.shape}, "
                             f"observed {obs.shape}")
        finite_p = np.all(np.isfinite(pts), axis=1)
        all_pts = [pts[finite_p]] + ([obs[np.all(np.isfinite(obs), axis=1)]] if obs is not None else [])
        fit.extend(all_pts)
        fit_points = np.concatenate(fit) if fit else np.zeros((0, 3))
        if fit_points.shape[0] == 0:
            raise ValueError("nothing to render: give verts and faces, or points")
        if point_radius is None:
            diag = float(np.linalg.norm(fit_points.max(0) - fit_points.min(0)))
            point_radius = 0.008 * diag if diag > 0 else 0.01
        if not point_radius > 0:
            raise ValueError(f"point_radius must be positive, got {point_radius}")
        marker_sets = [(pts[finite_p], (0.9, 0.15, 0.1) if point_colors is None else point_colors,
                        finite_p)]
        if obs is not None:
            finite_o = np.all(np.isfinite(obs), axis=1)
            marker_sets.append((obs[finite_o], observed_color, finite_o))
            both = finite_p & finite_o
            tv, tf, tn = tubes(pts[both], obs[both], 0.3 * point_radius)
            if len(tf):
                prims.append(self._primitive(tv, tf, tn, to_float_rgba(line_color, len(tv),
                                                                       "line_color"), shading,
                                             double_sided=False))
        for centers, col, mask in marker_sets:
            if len(centers) == 0:
                continue
            sv, sf, sn = spheres(centers, point_radius)
            per = len(sv) // len(centers)
            c = np.asarray(col)
            if c.ndim == 2:  # one colour per point: keep the drawn rows, repeat per sphere vertex
                c = to_float_rgba(c, len(mask), "point_colors")[mask]
                rgba = np.repeat(c, per, axis=0)
            else:
                rgba = to_float_rgba(c, len(sv), "point_colors")
            prims.append(self._primitive(sv, sf, sn, rgba, shading, double_sided=False))
        for prim in prims:
            self._nodes.append(self._scene.add(self._pr.Mesh([prim])))
        self._n_faces = int(sum(len(p.indices) for p in prims))
        return {"fit_points": fit_points, "range": rng}

    def colorbar_width(self, width: int, height: int, label: str | None = None) -> int:
        """Pixels taken by the colour bar strip in an image of ``width`` x ``height``."""
        hint = max(48, int(round(self.settings.colorbar_fraction * width)))
        return min(colorbar_width(height, hint, label), int(0.45 * width))

    # ------------------------------------------------------------------ drawing
    def fit(self, points, view="front", up="y", size=None, *, azimuth: float = 0.0,
            elevation: float = 0.0) -> Camera:
        """A :class:`Camera` framing ``points`` for this renderer's field of view and image size."""
        w, h = validate_size(size if size is not None else self.size)
        return fit_camera(points, view, up, aspect=w / h, yfov_deg=self.settings.yfov_deg,
                          margin=self.settings.margin, azimuth=azimuth, elevation=elevation)

    def draw(self, camera: Camera, size=None, shading: str = "smooth") -> np.ndarray:
        """Render the current geometry through ``camera``.

        Returns
        -------
        (H, W, 3) uint8 ndarray
        """
        if self._gl is None:
            raise RuntimeError("this OffscreenRenderer was closed")
        w, h = validate_size(size if size is not None else self.size)
        self._camera.yfov = float(camera.yfov)
        self._camera.aspectRatio = w / h
        self._camera.znear = float(camera.znear)
        self._camera.zfar = float(camera.zfar)
        self._scene.set_pose(self._cam_node, camera.pose)
        self._resize(w, h)
        limit = self.settings.msaa_max_faces
        self._gl._renderer._viewer_samples = (
            self.settings.msaa if limit is None or self._n_faces <= limit else 0)
        flags = self._pr.RenderFlags.FLAT if shading == "none" else self._pr.RenderFlags.NONE
        color, _ = self._gl.render(self._scene, flags=flags)  # depth is not read back (_patches)
        return np.ascontiguousarray(color[..., :3])

    def render(self, verts=None, faces=None, *, view="front", up="y", azimuth: float = 0.0,
               elevation: float = 0.0, camera: Camera | None = None, size=None,
               colorbar: bool | None = None, colorbar_label: str | None = None,
               cmap="viridis", shading: str = "smooth", **geometry) -> np.ndarray:
        """Render a mesh (and/or markers) to an image.

        Parameters
        ----------
        verts, faces
            The mesh, see :meth:`set_geometry` (which also documents ``colors``, ``scalars``,
            ``vmin``, ``vmax``, ``symmetric``, ``points``, ``point_colors``, ``point_radius``,
            ``observed``, ``observed_color``, ``line_color`` passed through ``**geometry``).
        view, up, azimuth, elevation
            Automatic camera, see :func:`viewer.camera.view_direction`.
        camera : Camera, optional
            A fixed camera (e.g. shared by all frames); overrides the automatic one.
        size : int or (width, height), optional
            Image size; default the renderer's.
        colorbar : bool, optional
            Draw a colour bar strip on the right (default: when ``scalars`` is given). The 3D view
            then takes the remaining width, so the image keeps ``size``.
        colorbar_label : str, optional
        cmap : str
        shading : {'smooth', 'faceted', 'none'}

        Returns
        -------
        (H, W, 3) uint8 ndarray
        """
        w, h = validate_size(size if size is not None else self.size)
        info = self.set_geometry(verts, faces, cmap=cmap, shading=shading, **geometry)
        bar = info["range"] is not None if colorbar is None else bool(colorbar)
        if bar and info["range"] is None:
            raise ValueError("colorbar=True needs scalars")
        bar_w = self.colorbar_width(w, h, colorbar_label) if bar else 0
        if bar and bar_w >= w - 16:
            raise ValueError(f"image width {w} is too small for a colour bar")
        view_size = (w - bar_w, h)
        if camera is None:
            camera = self.fit(info["fit_points"], view, up, view_size, azimuth=azimuth,
                              elevation=elevation)
        img = self.draw(camera, view_size, shading)
        if bar:
            lo, hi = info["range"]
            bg = tuple(int(round(255 * c)) for c in self.settings.background)
            img = np.concatenate([img, draw_colorbar(h, bar_w, cmap, lo, hi, colorbar_label,
                                                     background=bg)], axis=1)
        return img

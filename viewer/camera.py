"""Automatic perspective cameras: named views, up axes and a fit to the data's extent.

Conventions
-----------
The camera looks along its local ``-z`` axis with ``+y`` up (OpenGL / pyrender). A *view* names
where the camera sits relative to the object, for the chosen world up axis:

==========  ====================  ====================
view        ``up='y'`` (FAUST)    ``up='z'`` (anny)
==========  ====================  ====================
front       on ``+z``             on ``-y``
back        on ``-z``             on ``+y``
right       on ``+x``             on ``+x``
left        on ``-x``             on ``-x``
top         on ``+y``             on ``+z``
bottom      on ``-y``             on ``-z``
iso         front turned 35 deg about up, raised 20 deg
==========  ====================  ====================

Other up axes (``'x'``, ``'-x'``, ``'-y'``, ``'-z'``) are accepted for data in other frames; their
front is ``+z`` (``-z`` for ``'-y'``, ``+y`` for ``'-z'``) and "right" is ``up x front``.

``azimuth`` (degrees, counter-clockwise about the up axis seen from above) and ``elevation``
(degrees, towards the up axis) are applied on top of the named view; a 3-vector ``view`` gives the
direction from the object to the camera directly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Camera", "fit_camera", "view_direction", "VIEWS", "UP_AXES"]

VIEWS = ("front", "back", "right", "left", "top", "bottom", "iso")

_E = np.eye(3)
_UP = {"y": _E[1], "z": _E[2], "x": _E[0], "-y": -_E[1], "-z": -_E[2], "-x": -_E[0]}
_FRONT = {"y": _E[2], "z": -_E[1], "x": _E[2], "-y": -_E[2], "-z": _E[1], "-x": _E[2]}
UP_AXES = tuple(_UP)


@dataclass(frozen=True)
class Camera:
    """A fitted perspective camera.

    Attributes
    ----------
    pose : (4, 4) float ndarray
        Camera-to-world transform (camera looks along its local ``-z``).
    yfov : float
        Vertical field of view in radians.
    aspect : float
        Width / height of the image it was fitted for.
    znear, zfar : float
        Clipping distances in the data's units.
    """

    pose: np.ndarray
    yfov: float
    aspect: float
    znear: float
    zfar: float

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.pose[:3, 3].copy()

    def project(self, points, size) -> np.ndarray:
        """Pixel coordinates of world points.

        Parameters
        ----------
        points : (N, 3) float array
        size : (width, height) ints of the image

        Returns
        -------
        (N, 2) float ndarray
            ``(column, row)`` with row 0 at the top, pixel centres at half-integers.
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        w, h = int(size[0]), int(size[1])
        rot, t = self.pose[:3, :3], self.pose[:3, 3]
        cam = (pts - t) @ rot  # (N, 3) camera coordinates
        depth = -cam[:, 2]
        f = 0.5 * h / np.tan(0.5 * self.yfov)
        col = 0.5 * w + f * cam[:, 0] / depth
        row = 0.5 * h - f * cam[:, 1] / depth
        return np.stack([col, row], axis=1)


def _unit(v) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n


def _rotate(v, axis, angle_rad) -> np.ndarray:
    """Rodrigues rotation of vector ``v`` about unit ``axis``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * np.dot(axis, v) * (1.0 - c)


def _validate_up(up) -> str:
    if up not in _UP:
        raise ValueError(f"up must be one of {UP_AXES}, got {up!r}")
    return up


def view_direction(view="front", up="y", azimuth: float = 0.0, elevation: float = 0.0) -> np.ndarray:
    """Unit direction from the object to the camera.

    Parameters
    ----------
    view : str or (3,) float array
        A name from :data:`VIEWS` or an explicit direction (need not be unit length).
    up : {'y', 'z', 'x', '-y', '-z', '-x'}
        World up axis.
    azimuth, elevation : float
        Extra rotation in degrees about the up axis, then towards it.

    Returns
    -------
    (3,) float ndarray
    """
    up = _validate_up(up)
    up_v, front = _UP[up], _FRONT[up]
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS} or a 3-vector, got {view!r}")
        right = np.cross(up_v, front)  # +x for up 'y' and 'z'
        d = {"front": front, "back": -front, "right": right, "left": -right,
             "top": up_v, "bottom": -up_v, "iso": front}[view]
        if view == "iso":
            azimuth, elevation = azimuth + 35.0, elevation + 20.0
    else:
        d = np.asarray(view, dtype=np.float64).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"view as a vector must be a finite non-zero (3,) array, got {view!r}")
    d = _unit(np.asarray(d, dtype=np.float64))
    if azimuth:
        d = _rotate(d, up_v, np.deg2rad(azimuth))
    if elevation:
        side = np.cross(up_v, d)
        if np.linalg.norm(side) > 1e-9:  # at the pole there is nothing to raise
            el = np.clip(np.arcsin(np.clip(np.dot(d, up_v), -1, 1)) + np.deg2rad(elevation),
                         -np.pi / 2, np.pi / 2)
            horiz = _unit(d - np.dot(d, up_v) * up_v)
            d = np.cos(el) * horiz + np.sin(el) * up_v
    return _unit(d)


def fit_camera(points, view="front", up="y", *, aspect: float = 1.0, yfov_deg: float = 30.0,
               margin: float = 0.06, azimuth: float = 0.0, elevation: float = 0.0) -> Camera:
    """A perspective camera that looks at ``points`` from ``view`` and frames all of them.

    The target is the centre of the axis-aligned bounding box; the distance ``d`` along the view
    direction is the smallest that keeps every point inside the frustum shrunk by ``margin``:

    .. math:: d = \\max_i \\Big( z_i + \\max\\big(\\tfrac{|x_i|}{t_x}, \\tfrac{|y_i|}{t_y}\\big) \\Big),
              \\quad t_y = (1 - m)\\tan\\tfrac{\\mathrm{fov}_y}{2},\\ t_x = a\\, t_y

    with ``(x_i, y_i, z_i)`` the points relative to the target in the camera basis.

    Parameters
    ----------
    points : (N, 3) float array
        Everything that must be visible (e.g. all frames of an animation, all cells of a grid).
    view, up, azimuth, elevation
        See :func:`view_direction`.
    aspect : float
        Image width / height.
    yfov_deg : float
        Vertical field of view in degrees, in (0, 120).
    margin : float
        Fraction of the half-field left empty at the border, in [0, 0.9].

    Returns
    -------
    Camera
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"points must be a non-empty (N, 3) array, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] == 0:
        raise ValueError("points has no finite row to fit the camera to")
    if not 0.0 < yfov_deg < 120.0:
        raise ValueError(f"yfov_deg must be in (0, 120), got {yfov_deg}")
    if not 0.0 <= margin <= 0.9:
        raise ValueError(f"margin must be in [0, 0.9], got {margin}")
    if not aspect > 0:
        raise ValueError(f"aspect must be positive, got {aspect}")
    up_v = _UP[_validate_up(up)]
    back = view_direction(view, up, azimuth, elevation)  # camera +z in world
    cam_up = up_v - np.dot(up_v, back) * back
    if np.linalg.norm(cam_up) < 1e-6:  # looking along the up axis: put the object's front down
        front = _FRONT[up]
        cam_up = -front * np.sign(np.dot(back, up_v))
    cam_up = _unit(cam_up)
    right = np.cross(cam_up, back)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre = 0.5 * (lo + hi)
    rel = pts - centre
    x, y, z = rel @ right, rel @ cam_up, rel @ back
    yfov = np.deg2rad(yfov_deg)
    ty = (1.0 - margin) * np.tan(0.5 * yfov)
    tx = aspect * ty
    d = float(np.max(z + np.maximum(np.abs(x) / tx, np.abs(y) / ty)))
    extent = float(np.linalg.norm(hi - lo))
    d = max(d, 1e-6 if extent == 0 else 1e-3 * extent)
    depth = d - z  # (N,) distances along the viewing axis
    znear = max(0.5 * float(depth.min()), 1e-4 * d)
    zfar = 2.0 * float(depth.max()) + extent
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = right, cam_up, back
    pose[:3, 3] = centre + d * back
    return Camera(pose=pose, yfov=float(yfov), aspect=float(aspect), znear=znear, zfar=zfar)

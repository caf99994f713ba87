r"""An evaluation generator of clothed scan sequences that is *not* the fitter's model.

:mod:`data_tools.synthetic` draws scans from the bundled 1229-vertex body the fitter uses, with the
garment made of that body's own vertices pushed along its normals, so the truth is exactly
representable. This module builds scans the way a scanner sees a dressed person:

1. **Bodies** from a body-model file given by path (:func:`body_model`): the full-resolution
   Anny body (13718 vertices, exported by :mod:`data_tools.export_anny` into a temporary cache)
   or any SMPL-format file. The fitter keeps its bundled model, so fine detail is not
   representable, as with real people. Without a file and without ``anny`` the bundled model is
   used and the ground truth records ``in_model = True`` (not an independent evaluation).
   Subjects (shapes) come from a seed, motions from another (:func:`data_tools.synthetic.posed_sequences`).
2. **Garments as their own meshes** (:func:`make_garments`): an upper and a lower garment. The
   covered region (torso; arms up to a sleeve length, legs up to a trouser length, both drawn per
   subject along the limb from its root joint to the wrist/ankle) of the subject's rest body is
   offset along its normals by a thickness field (a base thickness plus folds: sums of sinusoids
   in rest coordinates, thicker loose folds), then **remeshed** to its own connectivity (Loop
   subdivision and quadric decimation, :func:`shellfit.correspondence.remesh.remesh`).
   The garment is skinned with the skinning weights of its closest body point and, per frame,
   **slides tangentially** over the body (a smooth, slowly varying tangential displacement in rest
   coordinates, re-anchored to the body at the garment's own thickness) and its folds drift.
3. **A virtual scanner** (:func:`scan_meshes`): pinhole cameras on rings around the subject cast one
   ray per pixel at the scene (body and garments); only the **first hit** is kept, so occluded
   regions (armpits, crotch, between the legs) are missing. Hits are perturbed by range noise
   *along the ray*, and dropped at grazing angles, at random (dropout rate) and in a few patches.
   The ray caster is exact (Möller–Trumbore on every triangle whose projected bounding box covers
   the pixel), with no extra dependency.
4. **Ground truth** (evaluation only, in a separate file): the naked body in every frame and in zero
   pose (the subject's shape), the body's part labels, the parameters, and the true label of every
   scan point (0 skin, 1 cloth: which surface the ray hit).

:func:`write_sequence` writes ``scans/scan_XXX.ply`` (binary PLY point clouds, positions only: no
labels, no normals, no colours) and ``ground_truth.npz`` beside the folder ``scans``.

**Seeds.** :data:`DEVELOPMENT_SEEDS` are for building and tuning; :data:`EVALUATION_SEEDS` are
for the reported numbers only and were fixed before any tuning. Each seed is one subject;
``motion`` selects the motion. The role of a seed is written into the ground truth.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

__all__ = ["DEVELOPMENT_SEEDS", "EVALUATION_SEEDS", "seed_role", "GarmentStyle", "STYLES", "ScannerConfig",
           "Garment", "ClothedSequence", "body_model", "covered_regions", "make_garments", "pose_garment",
           "scan_meshes", "clothed_sequence", "write_sequence", "read_ground_truth", "generate_set", "main"]

log = logging.getLogger(__name__)

#: subjects for development and tuning
DEVELOPMENT_SEEDS = (11, 12, 13)
#: subjects for reported results only (fixed before any tuning; never tune on these)
EVALUATION_SEEDS = (101, 102, 103)


def seed_role(seed: int) -> str:
    """``"development"``, ``"evaluation"`` or ``"other"`` for a subject seed."""
    return "development" if seed in DEVELOPMENT_SEEDS else ("evaluation" if seed in EVALUATION_SEEDS else "other")


@dataclass(frozen=True)
class GarmentStyle:
    """A garment style (metres).

    Attributes
    ----------
    name : str
    thickness : (float, float)
        Base thickness of the upper and lower garment.
    folds : float
        Amplitude of the folds added to the thickness (never below ``0.3 * thickness``).
    fold_wavelength : float
    sleeve : (float, float)
        Range of the sleeve length, as a fraction of the arm from its root to the wrist.
    legs : (float, float)
        Range of the trouser-leg length, as a fraction of the leg from the hip to the ankle.
    slide : float
        Amplitude of the tangential sliding between frames.
    vertices : (int, int)
        Vertex counts of the remeshed upper and lower garment.
    """

    name: str
    thickness: tuple = (0.02, 0.025)
    folds: float = 0.012
    fold_wavelength: float = 0.12
    sleeve: tuple = (0.25, 1.0)
    legs: tuple = (0.45, 1.0)
    slide: float = 0.012
    vertices: tuple = (3000, 2500)


STYLES = {
    "tight": GarmentStyle("tight", thickness=(0.004, 0.005), folds=0.0015, fold_wavelength=0.06, slide=0.004),
    "loose": GarmentStyle("loose"),
}


@dataclass(frozen=True)
class ScannerConfig:
    """The virtual scanner (metres, radians).

    Attributes
    ----------
    azimuths : int
        Cameras per ring around the subject.
    heights : tuple of float
        Ring heights, as fractions of the subject's height above its lowest point.
    distance : float
        Horizontal distance of the cameras from the subject's centre.
    resolution : (int, int)
        Pixels (width, height) per camera.
    range_noise : float
        Std of the noise along each ray.
    dropout : float
        Fraction of hits dropped at random.
    grazing : float
        Hits with ``|cos(ray, normal)| < grazing`` are dropped.
    patches : int
        Spherical patches of missing data per frame.
    patch_radius : float
    """

    azimuths: int = 8
    heights: tuple = (0.25, 0.75, 1.15)
    distance: float = 2.5
    resolution: tuple = (120, 200)
    range_noise: float = 0.0015
    dropout: float = 0.05
    grazing: float = 0.1
    patches: int = 3
    patch_radius: float = 0.04


@dataclass(frozen=True)
class Garment:
    """A garment in the subject's rest pose, with its own connectivity.

    Attributes
    ----------
    name : str
    rest_vertices : (G, 3) float64 array
    faces : (H, 3) int64 array
    thickness : (G,) float64 array
        Distance of each rest vertex to the rest body.
    """

    name: str
    rest_vertices: np.ndarray
    faces: np.ndarray
    thickness: np.ndarray


@dataclass
class ClothedSequence:
    """A generated sequence: scans (no labels) and the ground truth, kept apart.

    Attributes
    ----------
    scans : list of (N_t, 3) float64 arrays
        Scanned points per frame.
    labels : list of (N_t,) int8 arrays
        Truth per point: 0 skin, 1 cloth (evaluation only).
    body_vertices : (T, V, 3) float64 array
        The naked body in every frame.
    rest_vertices : (V, 3) float64 array
        The naked body in zero pose (the subject's shape).
    body_faces : (F, 3) int64 array
    body_parts : (V,) int array
        0 uncovered, 1 upper garment, 2 lower garment region of the body, for per-part errors.
    garments : list of Garment
    meta : dict
        Seeds, role, style, garment lengths, scanner settings, model source.
    betas, pose, transl : arrays
    """

    scans: list
    labels: list
    body_vertices: np.ndarray
    rest_vertices: np.ndarray
    body_faces: np.ndarray
    body_parts: np.ndarray
    garments: list
    meta: dict
    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray


def body_model(path=None, cache_dir=None):
    """The body model of the generator and a description of its source.

    Parameters
    ----------
    path : str or Path or None
        A body-model file (shellfit ``.npz``, SMPL/SMPL-H ``.npz``/``.pkl``). None: the full-resolution
        Anny body exported to ``cache_dir/anny_full.npz`` (built on first use when ``anny`` is
        installed; minutes); without ``anny`` the bundled model (flagged in-model, logged).
    cache_dir : str or Path or None
        Default: ``$ANNY_CACHE_DIR`` or ``/tmp/anny_cache``.

    Returns
    -------
    model : shellfit.body.BodyModel (float64)
    source : dict with ``path``, ``name``, ``in_model`` (True when it is the fitter's bundled body)
    """
    from shellfit.body import BodyModel

    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"body model file not found: {path}")
        m = BodyModel.from_file(path, dtype=torch.float64)
        return m, {"path": str(path), "name": str(m.meta.get("name", path.stem)), "in_model": False}
    cache = Path(cache_dir or os.environ.get("ANNY_CACHE_DIR", "/tmp/anny_cache"))
    full = cache / "anny_full.npz"
    if not full.is_file():
        try:
            import anny  # noqa: F401
        except ImportError:
            log.warning("no body model file and no 'anny' package: using the fitter's bundled body -- the "
                        "evaluation is then IN-MODEL (pip install 'shellfit[anny]' or pass an SMPL-format file)")
            m = BodyModel.default(dtype=torch.float64)
            return m, {"path": None, "name": str(m.meta.get("name", "bundled")), "in_model": True}
        from data_tools.export_anny import export_anny

        cache.mkdir(parents=True, exist_ok=True)
        log.info("exporting the full-resolution Anny body to %s (first build: minutes)", full)
        export_anny(full, topology="anny", dtype="float32", cache_dir=str(cache))
    m = BodyModel.from_file(full, dtype=torch.float64)
    return m, {"path": str(full), "name": str(m.meta.get("name", "anny")), "in_model": False}


def _up(model) -> int:
    return {"x": 0, "y": 1, "z": 2}[str(model.meta.get("up_axis", "y")).lower()]


def _side(name: str):
    """``"l"``, ``"r"`` or None from a joint name (Anny ``upperarm01.L``, SMPL ``L_Shoulder``, ``left_hip``)."""
    n = name.lower()
    for side, word in (("l", "left"), ("r", "right")):
        if n.endswith("." + side) or n.startswith(side + "_") or n.startswith(word):
            return side
    return None


def _limb_chains(model):
    """``{"arm": [(root, end), ...], "leg": [...]}``: joint indices found by name, one pair per side."""
    names = [n.lower() for n in model.joint_names]

    def find(keys, side):
        return next((j for k in keys for j, n in enumerate(names) if k in n and _side(n) == side), None)

    chains = {"arm": [], "leg": []}
    for side in ("l", "r"):
        for kind, roots, ends in (("arm", ("upperarm", "shoulder"), ("wrist", "hand")),
                                  ("leg", ("upperleg", "hip", "thigh"), ("foot", "ankle"))):
            j0, j1 = find(roots, side), find(ends, side)
            if j0 is not None and j1 is not None:
                chains[kind].append((j0, j1))
    return chains


def _descendants(parents, j):
    out = {j}
    for k in range(len(parents)):   # parents precede children in the kinematic tree
        if parents[k] in out:
            out.add(k)
    return out


def covered_regions(model, rest_vertices, rest_joints, sleeve: float, legs: float) -> np.ndarray:
    """Garment region of each body vertex: 0 uncovered, 1 upper garment, 2 lower garment.

    The torso split is :func:`data_tools.synthetic.garment_regions`; arm vertices (dominant joint
    between the arm's root and its wrist) are upper garment up to ``sleeve`` of the way from the
    root joint to the wrist, leg vertices lower garment up to ``legs`` of the way to the ankle.

    Parameters
    ----------
    model : BodyModel
    rest_vertices : (V, 3) array
    rest_joints : (J, 3) array
    sleeve, legs : float in [0, 1]

    Returns
    -------
    (V,) int array
    """
    from data_tools.synthetic import garment_regions

    reg = garment_regions(model).copy()
    parents = list(model.parents)
    dom = model.weights.argmax(1).numpy()
    for kind, length, lab in (("arm", sleeve, 1), ("leg", legs, 2)):
        for root, end in _limb_chains(model)[kind]:
            limb = np.isin(dom, sorted(_descendants(parents, root) - _descendants(parents, end)))
            a, b = rest_joints[root], rest_joints[end]
            t = (rest_vertices - a) @ (b - a) / max(float((b - a) @ (b - a)), 1e-12)
            reg[limb] = np.where(t[limb] <= length, lab, 0)
    return reg


def _vertex_normals(v, f):
    from shellfit.mesh import vertex_normals

    return vertex_normals(torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(f, dtype=torch.long)).numpy()


def _folds(x, rng_state, wavelength, t=0.0):
    """Sum of sinusoids in rest coordinates, in [-1, 1] roughly, drifting with time ``t``."""
    k, phase, drift = rng_state
    return (np.sin(x @ k.T * (2 * np.pi / wavelength) + phase + drift * t)).sum(1) / np.sqrt(len(phase))


def _closest(points, V, F):
    import igl

    d2, tri, c = igl.point_mesh_squared_distance(np.ascontiguousarray(points), V, F)
    tri = np.asarray(tri, dtype=np.int64).reshape(-1)
    c = np.asarray(c)
    bary = np.asarray(igl.barycentric_coordinates(c, V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]]))
    return tri, np.clip(bary, 0, 1), c


def make_garments(rest_vertices, body_faces, regions, style: GarmentStyle, rng) -> list:
    """Upper and lower garments of a subject as their own meshes in its rest pose (module docstring).

    Parameters
    ----------
    rest_vertices : (V, 3) float array
        The subject's naked body in zero pose.
    body_faces : (F, 3) int array
    regions : (V,) int array
        From :func:`covered_regions`.
    style : GarmentStyle
    rng : numpy.random.Generator

    Returns
    -------
    list of Garment (empty regions are skipped)
    """
    from shellfit.correspondence.remesh import remesh

    V = np.asarray(rest_vertices, dtype=np.float64)
    F = np.asarray(body_faces, dtype=np.int64)
    n = _vertex_normals(V, F)
    out = []
    for lab, name, base, nv in ((1, "upper", style.thickness[0], style.vertices[0]),
                                (2, "lower", style.thickness[1], style.vertices[1])):
        fsel = F[(regions[F] == lab).all(1)]
        if len(fsel) < 20:
            continue
        used = np.unique(fsel)
        remap = np.full(len(V), -1)
        remap[used] = np.arange(len(used))
        state = (rng.normal(size=(6, 3)), rng.uniform(0, 2 * np.pi, 6), rng.normal(size=6) * 0.2)
        h = base + style.folds * _folds(V[used], state, style.fold_wavelength)
        h = np.maximum(h, 0.3 * base)
        gv, gf = remesh(V[used] + h[:, None] * n[used], remap[fsel], target_verts=nv,
                        seed=int(rng.integers(2**31)))
        tri, bary, c = _closest(gv, V, F)
        thick = np.linalg.norm(gv - c, axis=1)
        out.append(Garment(name=name, rest_vertices=gv, faces=np.asarray(gf, dtype=np.int64), thickness=thick))
    return out


def pose_garment(garment: Garment, rest_vertices, body_faces, weights, transforms, slide: float, t: float,
                 slide_state) -> np.ndarray:
    """Posed garment vertices of one frame: tangential slide in rest space, then linear blend skinning.

    Each rest garment vertex is moved tangentially (a smooth field of amplitude ``slide`` whose
    phase drifts with ``t``), re-anchored to its closest rest-body point at its own thickness, and
    skinned with the barycentric blend of that point's skinning weights.

    Parameters
    ----------
    garment : Garment
    rest_vertices : (V, 3) array
    body_faces : (F, 3) int array
    weights : (V, J) array
        Dense skinning weights of the body.
    transforms : (J, 4, 4) array
        The frame's joint transforms (rest to posed, translation included).
    slide : float
    t : float
        Frame index (time).
    slide_state : tuple
        Random frequencies, phases and drifts of the slide field.

    Returns
    -------
    (G, 3) float64 array
    """
    V = np.asarray(rest_vertices, dtype=np.float64)
    F = np.asarray(body_faces, dtype=np.int64)
    g = garment.rest_vertices
    tri, bary, c = _closest(g, V, F)
    nrm = g - c
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    k, phase, drift = slide_state
    d = slide * np.sin(g @ k.T * 2 * np.pi / 0.5 + phase + drift * t)         # (G, 3)
    d -= np.einsum("ij,ij->i", d, nrm)[:, None] * nrm                          # tangential
    tri2, bary2, c2 = _closest(g + d, V, F)
    n2 = _vertex_normals(V, F)[F[tri2]]
    n2 = (n2 * bary2[:, :, None]).sum(1)
    n2 /= np.maximum(np.linalg.norm(n2, axis=1, keepdims=True), 1e-12)
    g2 = c2 + garment.thickness[:, None] * n2
    w = (np.asarray(weights)[F[tri2]] * bary2[:, :, None]).sum(1)              # (G, J)
    A = np.einsum("gj,jab->gab", w, np.asarray(transforms)[:, :3, :])          # (G, 3, 4)
    return np.einsum("gab,gb->ga", A[:, :, :3], g2) + A[:, :, 3]


def _cameras(verts, up: int, cfg: ScannerConfig):
    lo, hi = verts.min(0), verts.max(0)
    centre = 0.5 * (lo + hi)
    height = float(hi[up] - lo[up])
    h_axes = [a for a in range(3) if a != up]
    cams = []
    for fh in cfg.heights:
        for k in range(cfg.azimuths):
            phi = 2 * np.pi * (k + 0.5 * (fh != cfg.heights[0])) / cfg.azimuths
            pos = centre.copy()
            pos[h_axes[0]] += cfg.distance * np.cos(phi)
            pos[h_axes[1]] += cfg.distance * np.sin(phi)
            pos[up] = lo[up] + fh * height
            cams.append(pos)
    return np.asarray(cams), centre, height


def _cast(origin, forward, upv, verts, faces, res, half_fov):
    """First hits of a pinhole camera's pixel rays on a triangle soup -> ``(face (M,), t (M,), dirs (M, 3))``."""
    W, H = res
    fwd = forward / np.linalg.norm(forward)
    right = np.cross(fwd, upv)
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    x = verts - origin
    z = x @ fwd
    tan_w = np.tan(half_fov[0])
    tan_h = np.tan(half_fov[1])
    u = (x @ right / np.maximum(z, 1e-9) / tan_w + 1) * 0.5 * W - 0.5     # pixel coordinates (centres at ints)
    v = (x @ up / np.maximum(z, 1e-9) / tan_h + 1) * 0.5 * H - 0.5
    tri_u, tri_v = u[faces], v[faces]
    front = (z[faces] > 1e-6).all(1)
    u0 = np.clip(np.ceil(tri_u.min(1)), 0, W - 1).astype(np.int64)
    u1 = np.clip(np.floor(tri_u.max(1)), -1, W - 1).astype(np.int64)
    v0 = np.clip(np.ceil(tri_v.min(1)), 0, H - 1).astype(np.int64)
    v1 = np.clip(np.floor(tri_v.max(1)), -1, H - 1).astype(np.int64)
    nu, nv = np.maximum(u1 - u0 + 1, 0), np.maximum(v1 - v0 + 1, 0)
    cnt = np.where(front, nu * nv, 0)
    fid = np.repeat(np.arange(len(faces)), cnt)
    if not len(fid):
        return np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
    local = np.arange(len(fid)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    pu = u0[fid] + local % nu[fid]
    pv = v0[fid] + local // nu[fid]
    d = fwd + ((pu + 0.5) / W * 2 - 1)[:, None] * tan_w * right + ((pv + 0.5) / H * 2 - 1)[:, None] * tan_h * up
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # Moller-Trumbore on every (pixel ray, candidate triangle)
    p0, p1, p2 = verts[faces[fid, 0]], verts[faces[fid, 1]], verts[faces[fid, 2]]
    e1, e2 = p1 - p0, p2 - p0
    pvec = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin - p0
    bu = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    bv = np.einsum("ij,ij->i", d, qvec) * inv
    tt = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (tt > 1e-9)
    fid, tt, d, pix = fid[hit], tt[hit], d[hit], (pv * W + pu)[hit]
    order = np.lexsort((tt, pix))                          # nearest hit first within each pixel
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]] if len(order) else order
    return fid[first], tt[first], d[first], pix[first]


def scan_meshes(meshes, up: int, config: ScannerConfig = ScannerConfig(), rng=None):
    """Virtual scan of a scene of meshes: first hits of every camera's pixel rays, with noise and dropouts.

    Parameters
    ----------
    meshes : sequence of ``(verts (V_i, 3), faces (F_i, 3))``
        The scene (e.g. body, upper garment, lower garment).
    up : int
        Up axis.
    config : ScannerConfig
    rng : numpy.random.Generator or None
        Noise and dropouts (None: ``default_rng(0)``).

    Returns
    -------
    points : (N, 3) float64 array
    mesh_index : (N,) int64 array
        Which mesh each point lies on (its true surface).

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from data_tools.clothed_scans import ScannerConfig, scan_meshes
    >>> s = trimesh.creation.icosphere(3, radius=0.5)
    >>> cfg = ScannerConfig(range_noise=0.0, dropout=0.0, patches=0, resolution=(40, 40))
    >>> p, which = scan_meshes([(s.vertices, s.faces)], up=2, config=cfg)
    >>> bool(np.all(np.abs(np.linalg.norm(p, axis=1) - 0.5) < 0.01)) and len(p) > 1000
    True
    """
    rng = np.random.default_rng(0) if rng is None else rng
    vs = [np.asarray(v, dtype=np.float64) for v, _ in meshes]
    fs, off = [], 0
    for (v, f), vv in zip(meshes, vs):
        fs.append(np.asarray(f, dtype=np.int64) + off)
        off += len(vv)
    V = np.concatenate(vs)
    F = np.concatenate(fs)
    owner = np.concatenate([np.full(len(f), i) for i, f in enumerate(fs)])
    cams, centre, height = _cameras(V, up, config)
    ext = np.ptp(V, axis=0)
    horiz = max(float(np.delete(ext, up).max()), 1e-6)
    pts, which = [], []
    upv = np.zeros(3)
    upv[up] = 1.0
    for c in cams:
        fwd = centre - c
        fwd[up] = 0.0 if np.linalg.norm(np.delete(fwd, up)) > 1e-9 else fwd[up]
        dist = float(np.linalg.norm(fwd))
        half = (np.arctan(0.75 * horiz / dist), np.arctan(0.6 * height / dist + abs(c[up] - centre[up]) / dist))
        fid, tt, d, _ = _cast(c, fwd, upv, V, F, config.resolution, half)
        if not len(fid):
            continue
        fn = np.cross(V[F[fid, 1]] - V[F[fid, 0]], V[F[fid, 2]] - V[F[fid, 0]])
        cosang = np.abs(np.einsum("ij,ij->i", fn, d)) / np.maximum(np.linalg.norm(fn, axis=1), 1e-300)
        keep = cosang >= config.grazing
        tt = tt + config.range_noise * rng.standard_normal(len(tt))     # range noise along the ray
        pts.append((c + tt[:, None] * d)[keep])
        which.append(owner[fid][keep])
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    Wh = np.concatenate(which) if which else np.zeros(0, np.int64)
    keep = rng.random(len(P)) >= config.dropout
    for _ in range(config.patches if len(P) else 0):
        cpt = P[rng.integers(len(P))]
        keep &= np.linalg.norm(P - cpt, axis=1) > config.patch_radius
    return P[keep], Wh[keep].astype(np.int64)


def _subject_betas(model, seed):
    from data_tools.synthetic import posed_sequences

    return posed_sequences(model, 1, 2, seed=seed).betas[0]


def clothed_sequence(model, seed: int, motion: int = 0, style: str = "loose", num_frames: int = 10,
                     scanner: ScannerConfig = ScannerConfig(), source: dict | None = None,
                     pose_scale: float = 0.35) -> ClothedSequence:
    """One subject (``seed``) in one motion, dressed in ``style`` and scanned every frame.

    Parameters
    ----------
    model : BodyModel (float64)
    seed : int
        The subject (shape, garment lengths, folds, slide field); see :data:`EVALUATION_SEEDS`.
    motion : int
        The motion of this subject (poses, turn and drift).
    style : {"tight", "loose"} or GarmentStyle
    num_frames : int
    scanner : ScannerConfig
    source : dict or None
        Model description from :func:`body_model` (recorded).
    pose_scale : float
        Key-pose spread of the motion (radians).

    Returns
    -------
    ClothedSequence
    """
    from data_tools.synthetic import posed_sequences

    st = STYLES.get(style) if isinstance(style, str) else style
    if st is None:
        raise ValueError(f"style: expected one of {sorted(STYLES)} or a GarmentStyle, got {style!r}")
    if num_frames < 2:
        raise ValueError(f"num_frames: expected at least 2, got {num_frames}")
    rng = np.random.default_rng([seed, 7919])                          # subject and garment
    betas = _subject_betas(model, seed).reshape(1, -1)
    motion_seq = posed_sequences(model, 1, num_frames, pose_scale=pose_scale, seed=100000 * (motion + 1) + seed)
    pose, transl = motion_seq.pose[0], motion_seq.transl[0]
    rest_out = model(betas, torch.zeros(1, model.num_joints, 3, dtype=torch.float64))
    rest_v = rest_out.vertices[0].numpy()
    rest_j = rest_out.joints[0].numpy()
    F = model.faces.numpy().astype(np.int64)
    sleeve = float(rng.uniform(*st.sleeve))
    legs = float(rng.uniform(*st.legs))
    regions = covered_regions(model, rest_v, rest_j, sleeve, legs)
    garments = make_garments(rest_v, F, regions, st, rng)
    slide_state = (rng.normal(size=(3, 3)), rng.uniform(0, 2 * np.pi, 3), rng.uniform(0.2, 0.6, 3))
    out = model(betas.expand(num_frames, -1), pose, transl)
    Wd = model.weights.double().numpy()
    up = _up(model)
    scans, labels = [], []
    scan_rng = np.random.default_rng([seed, motion, 104729, 0 if st.name == "tight" else 1])
    for t in range(num_frames):
        body_t = out.vertices[t].numpy()
        scene = [(body_t, F)]
        for g in garments:
            scene.append((pose_garment(g, rest_v, F, Wd, out.transforms[t].numpy(), st.slide, float(t), slide_state),
                          g.faces))
        P, which = scan_meshes(scene, up, scanner, scan_rng)
        scans.append(P)
        labels.append((which > 0).astype(np.int8))
    meta = {"seed": int(seed), "role": seed_role(seed), "motion": int(motion), "style": asdict(st),
            "sleeve": sleeve, "legs": legs, "num_frames": int(num_frames), "scanner": asdict(scanner),
            "model": source or {"name": str(model.meta.get("name", "")), "in_model": None},
            "units": "m", "up_axis": "xyz"[up], "labels": "0 skin, 1 cloth",
            "garment_vertices": [len(g.rest_vertices) for g in garments]}
    return ClothedSequence(scans=scans, labels=labels, body_vertices=out.vertices.numpy(), rest_vertices=rest_v,
                           body_faces=F, body_parts=regions, garments=garments, meta=meta,
                           betas=betas[0].numpy(), pose=pose.numpy(), transl=transl.numpy())


def write_sequence(folder, seq: ClothedSequence) -> Path:
    """Write ``folder/scans/scan_XXX.ply`` (points only) and ``folder/ground_truth.npz``.

    The ground truth holds ``body_vertices (T, V, 3)``, ``rest_vertices (V, 3)``, ``body_faces``,
    ``body_parts``, ``betas, pose, transl``, ``labels_XXX`` per frame (0 skin, 1 cloth), the
    garments' rest meshes and ``meta`` (JSON: seed, role, style, scanner, model source).

    Returns
    -------
    Path of ``folder``.
    """
    import trimesh

    from shellfit.mesh.io import atomic_path

    folder = Path(folder)
    (folder / "scans").mkdir(parents=True, exist_ok=True)
    for t, P in enumerate(seq.scans):
        with atomic_path(folder / "scans" / f"scan_{t:03d}.ply") as tmp:
            trimesh.PointCloud(P.astype(np.float32)).export(tmp, file_type="ply", encoding="binary")
    gt = {"body_vertices": seq.body_vertices.astype(np.float32), "rest_vertices": seq.rest_vertices,
          "body_faces": seq.body_faces, "body_parts": seq.body_parts, "betas": seq.betas, "pose": seq.pose,
          "transl": seq.transl, "meta": json.dumps(seq.meta)}
    gt.update({f"labels_{t:03d}": lab for t, lab in enumerate(seq.labels)})
    for g in seq.garments:
        gt[f"garment_{g.name}_vertices"] = g.rest_vertices
        gt[f"garment_{g.name}_faces"] = g.faces
    with atomic_path(folder / "ground_truth.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **gt)
    return folder


def read_ground_truth(folder) -> dict:
    """The ground truth written by :func:`write_sequence`: arrays by key, ``meta`` as a dict, ``labels`` a list."""
    path = Path(folder) / "ground_truth.npz"
    if not path.is_file():
        raise FileNotFoundError(f"ground truth not found: {path}")
    with np.load(path) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out["meta"]))
    out["labels"] = [out.pop(k) for k in sorted(k for k in list(out) if k.startswith("labels_"))]
    return out


def generate_set(out, model=None, source=None, seeds=EVALUATION_SEEDS, motions: int = 2, styles=("tight", "loose"),
                 num_frames: int = 10, scanner: ScannerConfig = ScannerConfig()) -> list:
    """Generate ``len(seeds) x motions x len(styles)`` sequences under ``out/<style>/s<seed>_m<motion>``.

    Parameters
    ----------
    out : str or Path
    model : BodyModel or None
        Default: :func:`body_model` ().
    source : dict or None
    seeds : sequence of int
    motions : int
    styles : sequence of str
    num_frames : int
    scanner : ScannerConfig

    Returns
    -------
    list of Path (one folder per sequence)
    """
    if model is None:
        model, source = body_model()
    folders = []
    for style in styles:
        for seed in seeds:
            for m in range(motions):
                seq = clothed_sequence(model, seed, m, style, num_frames, scanner, source)
                folders.append(write_sequence(Path(out) / style / f"s{seed}_m{m}", seq))
                log.info("wrote %s (%s, %d frames, %d points in frame 0)", folders[-1], seq.meta["role"],
                         num_frames, len(seq.scans[0]))
    return folders


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m data_tools.clothed_scans", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--role", choices=["development", "evaluation"], default="development")
    p.add_argument("--model", default=None, help="body-model file (default: full-resolution Anny)")
    p.add_argument("--motions", type=int, default=2)
    p.add_argument("--frames", type=int, default=10)
    p.add_argument("--styles", default="tight,loose")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    model, source = body_model(args.model)
    seeds = EVALUATION_SEEDS if args.role == "evaluation" else DEVELOPMENT_SEEDS
    generate_set(args.out, model, source, seeds, args.motions, args.styles.split(","), args.frames)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

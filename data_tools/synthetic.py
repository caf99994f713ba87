"""Seeded synthetic data for tests and experiments: posed body sequences, motion capture, and
BUFF-style clothed scan sequences.

Everything is generated from a :class:`shellfit.body.BodyModel` (by default the bundled Anny body)
and a seed; the same seed gives the same data (``numpy.random.default_rng(seed)`` and a seeded
``torch.Generator``; CPU, float64).

1. :func:`posed_sequences` -- several subjects (random shapes: random phenotypes for Anny models,
   Gaussian betas otherwise), each moving smoothly through random key poses: quaternion slerp
   between key poses with smoothstep easing (C1: zero velocity at the keys), a slow turn about the
   up axis and a drifting translation.
2. :func:`synthetic_mocap` -- markers of a :class:`~shellfit.body.markers.MarkerSet` on those
   bodies, with per-subject *placement* noise (each marker slides on the skin by a few mm and its
   offset varies), per-frame *measurement* noise, *occlusion gaps* (NaN runs of random length) and
   *label swaps* (two nearby markers exchange labels over a frame range). Ground truth is kept.
3. :func:`clothed_scans` -- the body inside garments made of offset layers along the normals: a
   tight layer (t-shirt/leggings, ~5 mm) or a loose one (shirt/trousers, ~2-4 cm) with wrinkles
   (sums of sinusoids in rest-pose coordinates, slowly changing over time); face, neck, hands,
   forearms and feet stay uncovered. Each frame is "scanned" as a noisy point cloud with holes
   (random spherical patches removed; skin points sampled on the naked body, cloth points on the
   garment, garment points pushed inside another body part by the offsets dropped), with per-point
   labels (0 skin, 1 cloth) and the naked
   ground-truth body saved alongside; ``as_mesh=True`` returns the clothed mesh with holes instead.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "BodySequences",
    "SyntheticMocap",
    "ClothedScans",
    "posed_sequences",
    "synthetic_mocap",
    "clothed_scans",
    "save_clothed_scans",
    "up_axis",
]

log = logging.getLogger(__name__)


def _model(model):
    if model is None:
        from shellfit.body import BodyModel
        return BodyModel.default(dtype=torch.float64)
    return model


def up_axis(model) -> int:
    """Index of the up axis of a model (``meta['up_axis']``, default ``y`` as in SMPL)."""
    return {"x": 0, "y": 1, "z": 2}[str(model.meta.get("up_axis", "y")).lower()]


def _joint_scales(names, scale):
    out = []
    for n in names:
        n = n.lower()
        if any(k in n for k in ("finger", "toe", "metacarpal", "eye")):
            out.append(0.15 * scale)
        elif any(k in n for k in ("spine", "neck", "clavicle", "pelvis", "shoulder")):
            out.append(0.3 * scale)
        else:
            out.append(scale)
    return np.asarray(out)


def _slerp(q0, q1, w):
    """Slerp of unit quaternions ``(..., 4)`` with weights ``w (...)``, shortest path."""
    dot = (q0 * q1).sum(-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(-1, 1)
    th = np.arccos(dot)
    s = np.sin(th)
    w = w[..., None]
    small = s < 1e-8
    a = np.where(small, 1 - w, np.sin((1 - w) * th) / np.where(small, 1, s))
    b = np.where(small, w, np.sin(w * th) / np.where(small, 1, s))
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _aa_to_quat(aa):
    th = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.where(th < 1e-12, 1, th)
    return np.concatenate([axis * np.sin(th / 2), np.cos(th / 2)], -1)


def _quat_to_aa(q):
    q = np.where(q[..., 3:] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    ang = 2 * np.arctan2(s, q[..., 3:])
    return q[..., :3] * np.where(s < 1e-12, 2.0, ang / np.where(s < 1e-12, 1, s))


@dataclass(frozen=True)
class BodySequences:
    """Posed body sequences of several subjects.

    Attributes
    ----------
    betas : (S, K) float64 tensor
    pose : (S, T, J, 3) float64 tensor
        Axis-angle local rotations, root first.
    transl : (S, T, 3) float64 tensor
    vertices : (S, T, V, 3) float64 tensor
    joints : (S, T, J, 3) float64 tensor
    rate : float
        Frames per second.
    phenotypes : (S, P) float64 tensor or None
        Anny phenotype values used for the shapes.
    """

    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    vertices: torch.Tensor
    joints: torch.Tensor
    rate: float
    phenotypes: torch.Tensor | None = None


def posed_sequences(model=None, num_subjects: int = 3, num_frames: int = 60, num_keyposes: int = 4,
                    pose_scale: float = 0.35, beta_scale: float = 1.0, rate: float = 30.0,
                    turn: float = 0.5, walk: float = 0.3, seed: int = 0) -> BodySequences:
    """Smoothly posed body sequences of several random subjects.

    Parameters
    ----------
    model : BodyModel or None
        Default: the bundled Anny body (float64).
    num_subjects, num_frames, num_keyposes : int
        ``num_keyposes >= 2`` key poses are spread evenly over the frames.
    pose_scale : float
        Std (radians) of the key-pose axis-angles of limb joints (spine/neck 0.3x, fingers 0.15x);
        the first key pose is the zero pose.
    beta_scale : float
        Std of Gaussian betas for non-Anny models.
    rate : float
        Frames per second (recorded only).
    turn : float
        Total rotation about the up axis over the sequence (radians).
    walk : float
        Translation drift over the sequence (model units), along a random horizontal direction.
    seed : int

    Returns
    -------
    BodySequences
    """
    from shellfit.body.anny import is_anny_model, phenotype_to_betas
    model = _model(model)
    if num_keyposes < 2 or num_frames < 2 or num_subjects < 1:
        raise ValueError(f"num_keyposes/num_frames/num_subjects: expected >= 2, >= 2, >= 1, got "
                         f"{num_keyposes}, {num_frames}, {num_subjects}")
    rng = np.random.default_rng(seed)
    J, S, T = model.num_joints, num_subjects, num_frames
    phen = None
    if is_anny_model(model):
        labels = [str(s) for s in model.extras["anny_phenotype_labels"]]
        lo = {"age": 0.4}  # adults
        phen = torch.tensor(np.stack([rng.uniform(lo.get(n, 0.1), 0.9, S) for n in labels], 1))
        betas = phenotype_to_betas(model, phen).to(torch.float64)
    else:
        betas = torch.tensor(beta_scale * rng.standard_normal((S, model.num_betas)))
    scales = _joint_scales(model.joint_names, pose_scale)
    keys = rng.standard_normal((S, num_keyposes, J, 3)) * scales[None, None, :, None]
    keys[:, :, 0] = 0.0
    keys[:, 0] = 0.0
    tk = np.linspace(0, T - 1, num_keyposes)
    t = np.arange(T)
    seg = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, num_keyposes - 2)
    u = (t - tk[seg]) / (tk[seg + 1] - tk[seg])
    u = u * u * (3 - 2 * u)                                   # smoothstep easing
    q = _aa_to_quat(keys)                                     # (S, K, J, 4)
    qt = _slerp(q[:, seg], q[:, seg + 1], np.broadcast_to(u[None, :, None], (S, T, J)))
    pose = _quat_to_aa(qt)                                    # (S, T, J, 3)
    up = up_axis(model)
    ang = turn * t / (T - 1) + rng.uniform(-np.pi, np.pi, (S, 1))
    pose[..., 0, :] = 0.0
    pose[..., 0, up] = ang
    horiz = [a for a in range(3) if a != up]
    d = rng.standard_normal((S, 2))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    transl = np.zeros((S, T, 3))
    transl[..., horiz[0]] = walk * d[:, :1] * t / (T - 1)
    transl[..., horiz[1]] = walk * d[:, 1:] * t / (T - 1)
    pose_t = torch.tensor(pose)
    transl_t = torch.tensor(transl)
    verts, joints = [], []
    for s in range(S):
        out = model(betas[s:s + 1], pose_t[s], transl_t[s])
        verts.append(out.vertices)
        joints.append(out.joints)
    return BodySequences(betas=betas, pose=pose_t, transl=transl_t, vertices=torch.stack(verts),
                         joints=torch.stack(joints), rate=rate, phenotypes=phen)


@dataclass(frozen=True)
class SyntheticMocap:
    """Synthetic marker data of one subject.

    Attributes
    ----------
    points : (T, M, 3) float64 array
        Observed positions (noise, gaps as NaN, swapped labels).
    labels : tuple of str
    rate : float
    clean : (T, M, 3) float64 array
        Positions of the (placement-perturbed) markers without measurement noise, gaps or swaps.
    markers : MarkerSet
        The perturbed placement actually used (ground truth).
    occluded : (T, M) bool array
        Missing entries of :attr:`points` (after the label swaps).
    swaps : list of (i, j, start, stop)
        Columns ``i`` and ``j`` exchanged over frames ``[start, stop)``.
    """

    points: np.ndarray
    labels: tuple
    rate: float
    clean: np.ndarray
    markers: object
    occluded: np.ndarray
    swaps: list = field(default_factory=list)


def synthetic_mocap(model, sequences: BodySequences, markers, subject: int = 0, placement_noise: float = 0.01,
                    offset: float = 0.0095, offset_noise: float = 0.002, noise: float = 0.001,
                    gaps_per_marker: float = 0.3, gap_length: tuple = (5, 30), num_swaps: int = 1,
                    swap_length: tuple = (10, 40), label_prefix: str = "", seed: int = 0) -> SyntheticMocap:
    """Markers on a posed sequence, with placement noise, measurement noise, gaps and label swaps.

    Parameters
    ----------
    model : BodyModel
        The model of ``sequences``.
    sequences : BodySequences
    markers : MarkerSet
        Nominal markers on ``model``'s topology.
    subject : int
    placement_noise : float
        Std (model units, per axis) of the marker displacement on the skin, fixed per sequence.
    offset, offset_noise : float
        Mean and std of the distance to the skin along the normal.
    noise : float
        Std of the per-frame measurement noise.
    gaps_per_marker : float
        Mean number of occlusion gaps per marker (Poisson).
    gap_length : (int, int)
        Gap length range in frames.
    num_swaps : int
        Label swaps between a marker and its nearest neighbour.
    swap_length : (int, int)
    label_prefix : str
        E.g. ``"Subject:"`` as in many C3D files.
    seed : int

    Returns
    -------
    SyntheticMocap
    """
    import igl

    from shellfit.body.markers import MarkerSet
    rng = np.random.default_rng(seed)
    faces = model.faces
    rest = model(sequences.betas[subject:subject + 1].to(torch.float64)).vertices[0]
    p0 = markers.positions(rest, faces).numpy()
    p0 = p0 + placement_noise * rng.standard_normal(p0.shape)
    V = rest.numpy().astype(np.float64)
    F = faces.numpy().astype(np.int64)
    _, tri, closest = igl.point_mesh_squared_distance(np.ascontiguousarray(p0), V, F)
    tri = np.asarray(tri).reshape(-1)
    a, b, c = (np.ascontiguousarray(V[F[tri, k]]) for k in range(3))
    bary = np.asarray(igl.barycentric_coordinates(np.ascontiguousarray(closest), a, b, c)).reshape(-1, 3).clip(0, None)
    bary /= bary.sum(1, keepdims=True)
    M = len(markers)
    offs = offset + offset_noise * rng.standard_normal(M)
    placed = MarkerSet(markers.names, torch.as_tensor(tri, dtype=torch.long), torch.as_tensor(bary),
                       torch.as_tensor(offs))
    clean = placed.positions(sequences.vertices[subject], faces).numpy()   # (T, M, 3)
    T = clean.shape[0]
    pts = clean + noise * rng.standard_normal(clean.shape)
    occ = np.zeros((T, M), dtype=bool)
    for m in range(M):
        for _ in range(rng.poisson(gaps_per_marker)):
            L = int(rng.integers(gap_length[0], gap_length[1] + 1))
            s = int(rng.integers(0, max(T - L, 1)))
            occ[s:s + L, m] = True
    pts[occ] = np.nan
    swaps = []
    if num_swaps and M >= 2:
        d = np.linalg.norm(clean[0][:, None] - clean[0][None], axis=-1) + np.eye(M) * 1e9
        for _ in range(num_swaps):
            i = int(rng.integers(M))
            j = int(d[i].argmin())
            L = int(rng.integers(swap_length[0], swap_length[1] + 1))
            s = int(rng.integers(0, max(T - L, 1)))
            pts[s:s + L, [i, j]] = pts[s:s + L, [j, i]]
            occ[s:s + L, [i, j]] = occ[s:s + L, [j, i]]
            swaps.append((i, j, s, min(s + L, T)))
    labels = tuple(label_prefix + n for n in markers.names)
    return SyntheticMocap(points=pts, labels=labels, rate=sequences.rate, clean=clean, markers=placed,
                          occluded=occ, swaps=swaps)


# ------------------------------------------------------------------------------------------ clothing
_UNCOVERED = ("head", "neck", "eye", "wrist", "finger", "metacarpal", "lowerarm", "foot", "toe")
_UPPER = ("spine", "clavicle", "shoulder", "upperarm", "breast")
_LOWER = ("root", "pelvis", "upperleg", "lowerleg")


def garment_regions(model) -> np.ndarray:
    """Per-vertex region of a model: 0 skin (uncovered), 1 upper garment, 2 lower garment.

    From the dominant skinning joint's name (``head, neck, wrist, finger, lowerarm, foot, toe``
    -> skin; ``spine, clavicle, shoulder, upperarm`` -> upper; ``pelvis, upperleg, lowerleg`` ->
    lower). Unknown names fall back to heights: top 13% skin, then upper to 50%, lower to 8%.
    """
    dom = model.weights.argmax(1).numpy()
    names = [model.joint_names[j].lower() for j in dom]
    reg = np.full(len(names), -1)
    for i, n in enumerate(names):
        if any(k in n for k in _UNCOVERED):
            reg[i] = 0
        elif any(k in n for k in _UPPER):
            reg[i] = 1
        elif any(k in n for k in _LOWER):
            reg[i] = 2
    if (reg < 0).any():
        h = model.v_template[:, up_axis(model)].numpy()
        r = (h - h.min()) / max(np.ptp(h), 1e-12)
        fallback = np.where(r > 0.87, 0, np.where(r > 0.5, 1, np.where(r > 0.08, 2, 0)))
        reg = np.where(reg < 0, fallback, reg)
    return reg


@dataclass(frozen=True)
class ClothedScans:
    """A clothed scan sequence with ground truth.

    Attributes
    ----------
    points : list of (N_t, 3) float64 arrays
        Scanned points per frame (or the clothed mesh vertices when ``as_mesh``).
    labels : list of (N_t,) int8 arrays
        0 skin, 1 cloth.
    normals : list of (N_t, 3) float64 arrays
    faces : list of (F_t, 3) int arrays or None
        Faces of the clothed meshes with holes (``as_mesh=True``), else None.
    body_vertices : (T, V, 3) float64 tensor
        The naked ground-truth body.
    body_faces : (F, 3) long tensor
    betas, pose, transl : tensors
        Ground-truth parameters.
    regions : (V,) int array
        Garment region of each body vertex.
    """

    points: list
    labels: list
    normals: list
    faces: list | None
    body_vertices: torch.Tensor
    body_faces: torch.Tensor
    betas: torch.Tensor
    pose: torch.Tensor
    transl: torch.Tensor
    regions: np.ndarray


def clothed_scans(model=None, sequences: BodySequences | None = None, subject: int = 0, style: str = "loose",
                  num_points: int = 20000, noise: float = 0.002, num_holes: int = 6, hole_radius: float = 0.06,
                  wrinkle_amplitude: float | None = None, as_mesh: bool = False, seed: int = 0) -> ClothedScans:
    """A BUFF-style clothed scan sequence of one subject.

    Parameters
    ----------
    model : BodyModel or None
    sequences : BodySequences or None
        Default: ``posed_sequences(model, 1, 20, seed=seed)``.
    subject : int
    style : {"loose", "tight"}
        Loose: shirt 2 cm / trousers 3 cm offsets, wrinkle amplitude 8 mm; tight: 4-5 mm, 1.5 mm.
    num_points : int
        Points per frame before holes (area-weighted surface samples).
    noise : float
        Std of the isotropic scanner noise (model units, metres for Anny).
    num_holes : int
        Spherical patches removed per frame (random surface centres; one always under an arm
        region if present).
    hole_radius : float
    wrinkle_amplitude : float or None
        Overrides the style's amplitude.
    as_mesh : bool
        Return the clothed meshes with the faces inside holes removed (vertices = clothed body)
        instead of point clouds.
    seed : int

    Returns
    -------
    ClothedScans
    """
    from shellfit.body.markers import vertex_normals
    from shellfit.mesh.geometry import face_areas
    model = _model(model)
    if style not in ("loose", "tight"):
        raise ValueError(f"style: expected 'loose' or 'tight', got {style!r}")
    if sequences is None:
        sequences = posed_sequences(model, 1, 20, seed=seed)
    rng = np.random.default_rng(seed)
    reg = garment_regions(model)
    thick = {"loose": (0.0, 0.02, 0.03), "tight": (0.0, 0.004, 0.005)}[style]
    amp = wrinkle_amplitude if wrinkle_amplitude is not None else {"loose": 0.008, "tight": 0.0015}[style]
    base = np.asarray(thick)[reg]                            # (V,)
    covered = reg > 0
    rest = model.v_template.numpy().astype(np.float64)
    # wrinkles: a few sinusoids in rest coordinates, phases drifting slowly in time
    K = 6
    freqs = rng.normal(size=(K, 3)) * 25.0                   # about 4 cm wavelengths
    phase0 = rng.uniform(0, 2 * np.pi, K)
    drift = rng.normal(size=K) * 0.15
    faces = model.faces
    F = faces.numpy()
    face_cov = covered[F].sum(1) >= 2                        # cloth faces
    verts_all = sequences.vertices[subject]                  # (T, V, 3)
    T = verts_all.shape[0]
    out_p, out_l, out_n, out_f = [], [], [], []
    for t in range(T):
        v = verts_all[t]
        n = vertex_normals(v, faces)
        w = (np.sin(rest @ freqs.T + phase0 + drift * t) / np.sqrt(K)).sum(1)  # (V,)
        disp = np.where(covered, base + amp * (1.0 + w), 0.0)
        vc = v.numpy() + disp[:, None] * n.numpy()
        nc = vertex_normals(torch.from_numpy(vc), faces).numpy()
        centres = vc[rng.integers(0, len(vc), num_holes)]
        if as_mesh:
            fc = vc[F].mean(1)
            keep = np.ones(len(F), dtype=bool)
            for c in centres:
                keep &= np.linalg.norm(fc - c, axis=1) > hole_radius
            pts = vc + noise * rng.standard_normal(vc.shape)
            out_p.append(pts)
            out_l.append(covered.astype(np.int8))
            out_n.append(nc)
            out_f.append(F[keep])
            continue
        areas = face_areas(torch.from_numpy(vc), faces).numpy()
        fi = rng.choice(len(F), num_points, p=areas / areas.sum())
        r1, r2 = rng.random(num_points), rng.random(num_points)
        s = np.sqrt(r1)
        bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        tri = F[fi]
        lab = face_cov[fi].astype(np.int8)
        # skin points lie on the naked body, cloth points on the garment layer
        src = np.where(lab[:, None, None] == 1, vc[tri], v.numpy()[tri])
        pts = (src * bary[:, :, None]).sum(1)
        nrm = (nc[tri] * bary[:, :, None]).sum(1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        keep = np.ones(num_points, dtype=bool)
        for c in centres:
            keep &= np.linalg.norm(pts - c, axis=1) > hole_radius
        # garment points that the normal offsets pushed into another body part (armpits, crotch,
        # touching limbs) would be hidden inside the body: drop them
        keep &= (lab == 0) | (_signed_distance(pts, v.numpy(), F) > 0.001)
        pts = pts[keep] + noise * rng.standard_normal((int(keep.sum()), 3))
        out_p.append(pts)
        out_l.append(lab[keep])
        out_n.append(nrm[keep])
    return ClothedScans(points=out_p, labels=out_l, normals=out_n, faces=out_f if as_mesh else None,
                        body_vertices=verts_all, body_faces=faces, betas=sequences.betas[subject],
                        pose=sequences.pose[subject], transl=sequences.transl[subject], regions=reg)


def _signed_distance(points, verts, faces):
    import igl
    return np.asarray(igl.signed_distance(np.ascontiguousarray(points, dtype=np.float64),
                                          np.ascontiguousarray(verts, dtype=np.float64),
                                          np.ascontiguousarray(faces, dtype=np.int64),
                                          sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0])


def save_clothed_scans(folder, scans: ClothedScans) -> Path:
    """Write a scan sequence: ``scan_{t:03d}.ply`` (points or meshes), ``body_{t:03d}.ply`` (naked
    ground truth) and ``ground_truth.npz`` (betas, pose, transl, regions, per-frame labels as
    ``labels_{t:03d}``).

    Returns
    -------
    Path of the folder.
    """
    import trimesh

    from shellfit.mesh.io import atomic_path, save_mesh
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for t, pts in enumerate(scans.points):
        if scans.faces is not None:
            save_mesh(folder / f"scan_{t:03d}.ply", torch.from_numpy(pts), torch.from_numpy(scans.faces[t]))
        else:
            with atomic_path(folder / f"scan_{t:03d}.ply") as tmp:
                trimesh.PointCloud(pts).export(tmp)
        save_mesh(folder / f"body_{t:03d}.ply", scans.body_vertices[t], scans.body_faces)
    gt = {"betas": scans.betas.numpy(), "pose": scans.pose.numpy(), "transl": scans.transl.numpy(),
          "regions": scans.regions}
    gt.update({f"labels_{t:03d}": lab for t, lab in enumerate(scans.labels)})
    with atomic_path(folder / "ground_truth.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **gt)
    return folder

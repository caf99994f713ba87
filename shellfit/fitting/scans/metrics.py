r"""Honest errors of a body estimate: two-sided vertex-to-surface distances and segmentation accuracy.

**Two-sided surface error** between meshes :math:`A` and :math:`B` (any resolutions, any
connectivities, e.g. the fitter's 1229-vertex body and a 13718-vertex ground truth):

.. math:: d_{A \to B}(a) = \min_{x \in B} |a - x| \quad (a \text{ a vertex of } A), \qquad
          \mathrm{RMS} = \sqrt{\tfrac12\big(\overline{d_{A\to B}^2} + \overline{d_{B\to A}^2}\big)},
          \quad \mathrm{mean} = \tfrac12\big(\overline{d_{A\to B}} + \overline{d_{B\to A}}\big),

where :math:`\overline{\,\cdot\,}` averages over the vertices of one side, weighted by their
barycentric vertex areas (``area_weighted=True``, so a mesh's sampling density does not weigh in)
or uniformly. Each side is averaged on its own before the two are combined, so the error is
symmetric in :math:`A, B`; a one-sided error (scan to body) would not see body parts the other
side lacks. With per-vertex part labels of both meshes the same is reported per part, each side's
vertices of that part to the *whole* other surface.

Use it for the rest-shape error (estimated vs true naked body in zero pose) and for the posed
error (per frame). The distances are in the meshes' units (metres for shellfit bodies).

**Segmentation accuracy**: the fraction of points whose thresholded skin probability agrees with
the true label (convention of the generators: 0 skin, 1 cloth), with per-class recalls.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._validate import as_faces, as_points

__all__ = ["SurfaceError", "SegmentationScore", "point_surface_distance", "surface_error", "segmentation_accuracy"]


def point_surface_distance(points, verts, faces) -> np.ndarray:
    """Unsigned distance of points to a triangle mesh (closest point on any face, libigl AABB tree).

    Parameters
    ----------
    points : (N, 3) float array or tensor
    verts : (V, 3) float array or tensor
    faces : (F, 3) integer array or tensor

    Returns
    -------
    (N,) float64 array

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import point_surface_distance
    >>> tri = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> point_surface_distance([[0.2, 0.2, 0.5], [2.0, 0, 0]], tri, [[0, 1, 2]]).tolist()
    [0.5, 1.0]
    """
    import igl

    P = as_points(points, "points")
    V = as_points(verts, "verts")
    F = as_faces(faces, len(V), "faces")
    d2 = np.asarray(igl.point_mesh_squared_distance(P, V, F)[0], dtype=np.float64).reshape(-1)
    return np.sqrt(np.maximum(d2, 0.0))


def _vertex_areas(V, F):
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    w = np.zeros(len(V))
    for c in range(3):
        np.add.at(w, F[:, c], a / 3.0)
    return w


@dataclass(frozen=True)
class SurfaceError:
    """Two-sided surface error (see the module docstring), in the meshes' units.

    Attributes
    ----------
    rms, mean : float
        Symmetric RMS and mean.
    max : float
        Largest distance of either side (Hausdorff distance over the vertices).
    a_to_b, b_to_a : (V_a,), (V_b,) float64 arrays
        Per-vertex distances (for heat maps).
    rms_a_to_b, rms_b_to_a : float
        The one-sided RMS values.
    parts : dict
        ``{part: {"rms": ..., "mean": ..., "vertices_a": ..., "vertices_b": ...}}`` when part labels
        were given (parts present on one side only use that side alone).
    """

    rms: float
    mean: float
    max: float
    a_to_b: np.ndarray
    b_to_a: np.ndarray
    rms_a_to_b: float
    rms_b_to_a: float
    parts: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """The scalar fields and per-part values (JSON-ready)."""
        return {"rms": self.rms, "mean": self.mean, "max": self.max, "rms_a_to_b": self.rms_a_to_b,
                "rms_b_to_a": self.rms_b_to_a, "parts": self.parts}


def _side_stats(d, w):
    ws = w.sum()
    return float(np.sqrt((w * d**2).sum() / ws)), float((w * d).sum() / ws)


def surface_error(verts_a, faces_a, verts_b, faces_b, parts_a=None, parts_b=None, part_names=None,
                  area_weighted: bool = True) -> SurfaceError:
    """Two-sided vertex-to-surface error between two meshes (module docstring).

    Parameters
    ----------
    verts_a : (V_a, 3) float array or tensor
    faces_a : (F_a, 3) integer array or tensor
    verts_b : (V_b, 3) float array or tensor
    faces_b : (F_b, 3) integer array or tensor
    parts_a, parts_b : (V_a,), (V_b,) integer arrays or None
        Part label of every vertex (both or neither).
    part_names : dict or sequence or None
        Names of the part labels in the report (default: the label as a string).
    area_weighted : bool
        Weight vertices by their barycentric areas (else uniformly).

    Returns
    -------
    SurfaceError
        RMS, mean and maximum over both sides, each side's distances and RMS, per-part values.

    Examples
    --------
    >>> import numpy as np, trimesh
    >>> from shellfit.fitting.scans import surface_error
    >>> a = trimesh.creation.box((1.0, 1.0, 1.0))
    >>> err = surface_error(a.vertices, a.faces, a.vertices + [0, 0, 0.01], a.faces)
    >>> round(err.rms, 6) > 0, surface_error(a.vertices, a.faces, a.vertices, a.faces).rms
    (True, 0.0)
    """
    Va, Vb = as_points(verts_a, "verts_a"), as_points(verts_b, "verts_b")
    Fa, Fb = as_faces(faces_a, len(Va), "faces_a"), as_faces(faces_b, len(Vb), "faces_b")
    if (parts_a is None) != (parts_b is None):
        raise ValueError("parts_a, parts_b: give part labels for both meshes or for neither")
    dab = point_surface_distance(Va, Vb, Fb)
    dba = point_surface_distance(Vb, Va, Fa)
    wa = _vertex_areas(Va, Fa) if area_weighted else np.ones(len(Va))
    wb = _vertex_areas(Vb, Fb) if area_weighted else np.ones(len(Vb))
    ra, ma = _side_stats(dab, wa)
    rb, mb = _side_stats(dba, wb)
    parts = {}
    if parts_a is not None:
        pa, pb = np.asarray(parts_a).reshape(-1), np.asarray(parts_b).reshape(-1)
        if pa.shape != (len(Va),) or pb.shape != (len(Vb),):
            raise ValueError(f"parts_a, parts_b: expected shapes ({len(Va)},) and ({len(Vb)},), got "
                             f"{pa.shape} and {pb.shape}")
        names = part_names if part_names is not None else {}
        for lab in np.union1d(np.unique(pa), np.unique(pb)).tolist():
            sa, sb = pa == lab, pb == lab
            sides = [_side_stats(d[m], w[m]) for d, w, m in ((dab, wa, sa), (dba, wb, sb))
                     if m.any() and w[m].sum() > 0]
            if not sides:
                continue
            key = str(names[lab]) if (isinstance(names, dict) and lab in names) or \
                (not isinstance(names, dict) and 0 <= lab < len(names)) else str(lab)
            parts[key] = {"rms": float(np.sqrt(np.mean([r**2 for r, _ in sides]))),
                          "mean": float(np.mean([m for _, m in sides])),
                          "vertices_a": int(sa.sum()), "vertices_b": int(sb.sum())}
    return SurfaceError(rms=float(np.sqrt(0.5 * (ra**2 + rb**2))), mean=0.5 * (ma + mb),
                        max=float(max(dab.max(), dba.max())), a_to_b=dab, b_to_a=dba, rms_a_to_b=ra,
                        rms_b_to_a=rb, parts=parts)


@dataclass(frozen=True)
class SegmentationScore:
    """Skin/cloth agreement of a predicted segmentation with the truth.

    Attributes
    ----------
    accuracy : float
        Fraction of points labelled correctly.
    skin_recall, cloth_recall : float
        Fraction of true skin (cloth) points labelled skin (cloth); NaN when there are none.
    num_points : int
    """

    accuracy: float
    skin_recall: float
    cloth_recall: float
    num_points: int


def segmentation_accuracy(skin_probability, labels, threshold: float = 0.5) -> SegmentationScore:
    """Accuracy of a skin probability against true labels (0 skin, 1 cloth).

    Parameters
    ----------
    skin_probability : (N,) float array in [0, 1]
        Predicted probability of skin (e.g. a segmentation hook's output); hard 0/1 labels of
        *skin* work too.
    labels : (N,) integer array
        The truth, 0 skin and 1 cloth (the generators' convention).
    threshold : float
        A point is predicted skin when its probability is at least ``threshold``.

    Returns
    -------
    SegmentationScore

    Examples
    --------
    >>> import numpy as np
    >>> from shellfit.fitting.scans import segmentation_accuracy
    >>> s = segmentation_accuracy(np.array([0.9, 0.8, 0.2, 0.6]), np.array([0, 0, 1, 1]))
    >>> s.accuracy, s.skin_recall, s.cloth_recall
    (0.75, 1.0, 0.5)
    """
    p = np.asarray(skin_probability, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1)
    if p.shape != y.shape:
        raise ValueError(f"labels: expected shape {p.shape} like skin_probability, got {y.shape}")
    if len(p) == 0:
        raise ValueError("skin_probability: expected at least one point, got 0")
    if not np.isfinite(p).all() or p.min() < 0 or p.max() > 1:
        raise ValueError("skin_probability: expected finite values in [0, 1]")
    if not np.isin(y, (0, 1)).all():
        raise ValueError(f"labels: expected 0 (skin) or 1 (cloth), got values {np.unique(y)[:5].tolist()}")
    pred_skin = p >= threshold
    true_skin = y == 0
    rec = lambda m, want: float((pred_skin[m] == want).mean()) if m.any() else float("nan")  # noqa: E731
    return SegmentationScore(accuracy=float((pred_skin == true_skin).mean()), skin_recall=rec(true_skin, True),
                             cloth_recall=rec(~true_skin, False), num_points=int(len(p)))

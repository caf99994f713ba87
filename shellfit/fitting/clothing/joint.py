r"""Joint solve of the shared body shape and all the poses of a clothed scan sequence.

Unknowns: per frame the local rotations of the estimated joints and the translation, shared the
shape parameters ``z``. The objective sums, per frame ``f``,

.. math::
    E_f = \lambda_t \Big[ \frac{1}{|S_f|} \sum_{x \in S_f} \rho_{\sigma_t}(d(x, C_f))
          + \frac{1}{|C_f|} \sum_{x \in C_f} \rho_{\sigma_t}(d(x, C_f)) \Big]
        + \frac{\lambda_s}{|S_f|} \sum_{x \in S_f} \rho_{\sigma_s}(d(x, B_f))
        + \frac{\lambda_c}{|C_f|} \sum_{x \in C_f} c_{\sigma_c}(s(x, B_f))
        + \sum_j w_j |\theta_{f,j}|^2 + \tau \sum_j |\log(\bar R_{f,j}^T R_{f,j})|^2

plus ``T lambda_z |z|^2``: ``C_f`` the clothed template (a fixed canonical surface posed with the
joints of ``T(z)``; skin points matched to its skin faces only), ``B_f`` the naked body ``T(z)``
in the same pose, ``rho`` Geman–McClure, ``c`` the clothing term, ``w_j`` the pose prior,
``\bar R_f`` the temporal target (the geodesic midpoint of the neighbours' poses at the start).

It is one engine problem (:class:`~shellfit.fitting.clothing.terms.SequenceProblem`) with
per-frame ``rot``/``transl`` blocks and the shared ``shape`` block: the Gauss–Newton matrix has the
block-arrow structure of bundle adjustment and the engine eliminates the shape by the Schur
complement of the frame blocks (:func:`shellfit.fitting.engine.solve_block_arrow`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from shellfit.body.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from shellfit.fitting.clothing.body import SkinnedBody
from shellfit.fitting.clothing.config import check_fields
from shellfit.fitting.clothing.terms import PoseTerms, ScanFrames, SequenceProblem, Surface
from shellfit.fitting.clothing.tracking import estimated_joints, prior_weights, temporal_terms
from shellfit.fitting.engine import LMConfig, solve_least_squares

__all__ = ["JointTerms", "JointResult", "joint_problem", "joint_sequence_fit", "joint_cost", "temporal_targets",
           "frame_costs", "keep_lower_frames", "pose_coverage", "keep_covered_frames"]


@dataclass(frozen=True)
class JointTerms:
    """Weights and scales (metres) of the joint objective; 0 disables a weighted term."""

    template: float = 1.0  # lambda_t, the scan-to-clothed-template term
    sigma_template: float = 0.01  # its Geman–McClure scale
    skin: float = 1.0  # lambda_s, the naked body's skin term
    cloth: float = 1.0  # lambda_c, the naked body's clothing term
    sigma_skin: float = 0.01  # Geman–McClure scale of the skin points
    sigma_cloth: float = 0.0015  # outside branch of the clothing term
    pose_prior: float = 4e-6  # |theta|^2 of the body joints
    fine_prior: float = 1e-5  # |theta|^2 of fingers and toes
    stiff_factor: float = 10.0  # pose-prior factor of the joints with a small range of motion
    shape_prior: float = 1e-7  # lambda_z, |z|^2 per frame
    temporal: float = 1e-5  # tau, the temporal prior

    def __post_init__(self):
        check_fields(self, positive=("sigma_template", "sigma_skin", "sigma_cloth"))


@dataclass
class JointResult:
    """``z (P,)``, ``R (T, J, 3, 3)``, ``transl (T, 3)``, final objective ``cost`` and the engine result."""

    z: torch.Tensor
    R: torch.Tensor
    transl: torch.Tensor
    cost: float
    result: object = None


def temporal_targets(R: torch.Tensor) -> list:
    """Geodesic midpoints ``R_{f-1} exp(log(R_{f-1}^T R_{f+1}) / 2)`` of the neighbours' local rotations
    for the interior frames (``None`` at the ends); ``R (T, J, 3, 3)``."""
    T = len(R)
    out = [None] * T
    for f in range(1, T - 1):
        rel = matrix_to_axis_angle(R[f - 1].transpose(-1, -2) @ R[f + 1])
        out[f] = R[f - 1] @ axis_angle_to_matrix(0.5 * rel)
    return out


def joint_problem(body: SkinnedBody, frames: ScanFrames, z, C, R, transl, terms: JointTerms, targets=None,
                  groups=(0, 1, 2, 3), skin_faces=None, free=("rot", "transl", "shape")) -> SequenceProblem:
    """The engine problem of the joint objective (module docstring).

    Parameters
    ----------
    body : SkinnedBody
    frames : ScanFrames
    z : (P,) tensor
    C : (V, 3) tensor or None
        Canonical clothed template (required when ``terms.template > 0``).
    R : (T, J, 3, 3) tensor
    transl : (T, 3) tensor
    terms : JointTerms
    targets : list of (J, 3, 3) tensors or None, or None
        Temporal targets (default :func:`temporal_targets` of ``R``).
    groups : tuple of int
    skin_faces : (F,) bool array or None
        Faces of uncovered skin (the template term's label-consistent matching).
    free : sequence of str
    """
    T = len(frames)
    if terms.template > 0 and C is None:
        raise ValueError("C: the clothed template is required when terms.template > 0")
    if C is not None and C.shape != (body.num_vertices, 3):
        raise ValueError(f"C: expected shape ({body.num_vertices}, 3), got {tuple(C.shape)}")
    cols = estimated_joints(body, groups)
    surfaces = [Surface("naked", mode="cloth", sigma_skin=terms.sigma_skin, sigma_cloth=terms.sigma_cloth,
                        skin=terms.skin, cloth=terms.cloth)]
    if terms.template > 0:
        surfaces.append(Surface("template", canonical="fixed", x=C, mode="gm", sigma_skin=terms.sigma_template,
                                sigma_cloth=terms.sigma_template, skin=terms.template, cloth=terms.template,
                                skin_faces=skin_faces))
    targets = temporal_targets(R) if targets is None else list(targets)
    tg, tw = temporal_terms(body, cols, targets, terms.temporal, T)
    pose = PoseTerms(prior_weights(body, cols, terms.pose_prior, terms.fine_prior, terms.stiff_factor), tg, tw,
                     T * terms.shape_prior if "shape" in free else 0.0)
    return SequenceProblem(body, frames, R, transl, z, cols, surfaces, None, pose, free)


def joint_cost(body: SkinnedBody, frames: ScanFrames, z, C, R, transl, terms: JointTerms = JointTerms(), targets=None,
               skin_faces=None, per_frame: bool = False):
    """The joint objective at the given point (``per_frame``: ``(T,)`` frame costs without the shape prior)."""
    sp = joint_problem(body, frames, z, C, R, transl, terms, targets, skin_faces=skin_faces,
                       free=("rot", "transl") if per_frame else ("rot", "transl", "shape"))
    values = sp.problem.values()
    if per_frame:
        return sp.problem.cost(values, per_frame=True)[0].numpy()
    return float(sp.problem.cost(values)[0])


def joint_sequence_fit(body: SkinnedBody, frames: ScanFrames, z, C, R, transl, terms: JointTerms = JointTerms(),
                       iterations: int = 10, targets=None, groups=(0, 1, 2, 3), skin_faces=None,
                       fix_shape: bool = False, lam: float = 1e-3, fix_poses: bool = False) -> JointResult:
    """Levenberg–Marquardt on the shared shape and all poses (module docstring) through the engine.

    ``fix_shape``: the same objective for the poses only (the frames decouple and are solved batched).
    ``fix_poses``: the same objective for the shape only (every frame's rotations and translation
    kept; the returned ``R``, ``transl`` are copies of the inputs).
    Returns a :class:`JointResult` (its ``result.solver`` is the engine's).
    """
    if fix_shape and fix_poses:
        raise ValueError("fix_shape, fix_poses: at most one of them may be True")
    free = ("rot", "transl") if fix_shape else (("shape",) if fix_poses else ("rot", "transl", "shape"))
    sp = joint_problem(body, frames, z, C, R, transl, terms, targets, groups, skin_faces, free)
    res = solve_least_squares(sp.problem, list(free), LMConfig(iterations=iterations, lam=lam, ftol=1e-6))
    R1, t1, z1 = sp.unpack(res.values)
    if fix_poses:
        R1, t1 = R.clone(), transl.clone()
    return JointResult(z1, R1, t1, float(res.cost), res)


def frame_costs(body: SkinnedBody, frames: ScanFrames, z, C, R, transl, terms: JointTerms = JointTerms(),
                skin_faces=None) -> np.ndarray:
    """``(T,)`` own objective of each frame: its data terms and pose prior at the shape ``z``, without the
    temporal prior (which couples a frame to its neighbours' poses) and the shape prior."""
    return joint_cost(body, frames, z, C, R, transl, replace(terms, temporal=0.0), skin_faces=skin_faces,
                      per_frame=True)


def _check_updates(body: SkinnedBody, T: int, R, transl, R_prev, transl_prev) -> None:
    """ValueError unless the poses after / before an update have shapes ``(T, J, 3, 3)`` and ``(T, 3)``."""
    for name, a in (("R", R), ("R_prev", R_prev)):
        if a.shape != (T, body.model.num_joints, 3, 3):
            raise ValueError(f"{name}: expected shape ({T}, {body.model.num_joints}, 3, 3), got {tuple(a.shape)}")
    for name, a in (("transl", transl), ("transl_prev", transl_prev)):
        if a.shape != (T, 3):
            raise ValueError(f"{name}: expected shape ({T}, 3), got {tuple(a.shape)}")


def _put_back(R, transl, R_prev, transl_prev, undone):
    """Copies of ``R, transl`` with the frames ``undone`` (bool ``(T,)``) replaced by the previous poses."""
    R, transl = R.clone(), transl.clone()
    m = torch.as_tensor(undone)
    R[m], transl[m] = R_prev[m], transl_prev[m]
    return R, transl


def keep_lower_frames(body: SkinnedBody, frames: ScanFrames, z, C, R, transl, R_prev, transl_prev,
                      terms: JointTerms = JointTerms(), skin_faces=None):
    """Undo the update of every frame whose own objective it increased.

    Per frame ``f`` the pose ``(R_f, t_f)`` (after an update) is kept when
    ``E_f(z, R_f, t_f) <= E_f(z, R^prev_f, t^prev_f)`` (:func:`frame_costs`, both at the same shape
    ``z``, the temporal prior left out), otherwise the previous pose is put back. Nothing here uses
    the ground truth.

    Parameters
    ----------
    body : SkinnedBody
    frames : ScanFrames
    z : (P,) tensor
        The shape after the update (shared by both evaluations).
    C : (V, 3) tensor or None
        Clothed template (see :func:`joint_problem`).
    R, R_prev : (T, J, 3, 3) tensors
        Local rotations after and before the update.
    transl, transl_prev : (T, 3) tensors
    terms : JointTerms
    skin_faces : (F,) bool array or None

    Returns
    -------
    R : (T, J, 3, 3) tensor
    transl : (T, 3) tensor
    undone : (T,) bool array
        Frames put back to their previous pose.
    costs : (T, 2) float array
        Own objective after (column 0) and before (column 1) the update.
    """
    T = len(frames)
    _check_updates(body, T, R, transl, R_prev, transl_prev)
    new = frame_costs(body, frames, z, C, R, transl, terms, skin_faces)
    old = frame_costs(body, frames, z, C, R_prev, transl_prev, terms, skin_faces)
    undone = ~(new <= old)
    return (*_put_back(R, transl, R_prev, transl_prev, undone), undone, np.stack([new, old], 1))


def pose_coverage(body: SkinnedBody, scorer, z, C, R, transl) -> np.ndarray:
    """Coverage scores ``(n,)`` (:class:`~shellfit.fitting.clothing.initialise.CoverageScore` ``scorer``
    of one scan) of ``n`` poses ``R (n, J, 3, 3)``, ``transl (n, 3)`` of the body of shape ``z``: of
    the posed clothed template ``C`` (V, 3) when given, else of the naked body ``T(z)``."""
    rv, rj = body.rest(z)
    x = rv if C is None else C
    with torch.no_grad():
        v = body.pose_frames(rj, R, transl).apply(x).numpy()
    return scorer(v)


def keep_covered_frames(body: SkinnedBody, points, z, C, R, transl, R_prev, transl_prev, tau: float,
                        reverse: float = 0.5, scorers=None):
    """Undo the update of every frame whose coverage score it increased.

    The robust objective saturates, so an update can lower a frame's objective and still move a
    limb into a wrong basin (a part of the scan no body part explains any more, a limb in empty
    space). The coverage score (:class:`~shellfit.fitting.clothing.initialise.CoverageScore`, the
    two-sided truncated distance of the scan points and the vertices of the posed clothed template
    ``C``, or of the naked body without one) sees that. Per frame ``f`` the pose after the update is
    kept when ``S_f(z, R_f, t_f) <= S_f(z, R^prev_f, t^prev_f)`` (both at the same shape ``z``),
    otherwise the previous pose is put back. Nothing here uses the ground truth.

    Parameters
    ----------
    body : SkinnedBody
    points : sequence of (N_f, 3) arrays
        The scan points of the ``T`` frames.
    z : (P,) tensor
        The shape after the update.
    C : (V, 3) tensor or None
        Clothed template.
    R, R_prev : (T, J, 3, 3) tensors
        Local rotations after and before the update.
    transl, transl_prev : (T, 3) tensors
    tau : float
        Truncation distance of the score (metres), > 0.
    reverse : float
        Weight of the body-to-scan half of the score.
    scorers : dict or None
        Cache ``frame -> CoverageScore`` (filled when given).

    Returns
    -------
    R, transl, undone
        As :func:`keep_lower_frames`.
    scores : (T, 2) float array
        Coverage score after (column 0) and before (column 1) the update.
    """
    from shellfit.fitting.clothing.initialise import CoverageScore

    T = len(points)
    if not (np.isfinite(tau) and tau > 0):
        raise ValueError(f"tau: expected a positive truncation distance, got {tau!r}")
    _check_updates(body, T, R, transl, R_prev, transl_prev)
    scorers = {} if scorers is None else scorers
    scores = np.zeros((T, 2))
    for f in range(T):
        if f not in scorers:
            scorers[f] = CoverageScore(points[f], tau=tau, reverse=reverse, num_points=0)
        scores[f] = pose_coverage(body, scorers[f], z, C, torch.stack([R[f], R_prev[f]]),
                                  torch.stack([transl[f], transl_prev[f]]))
    undone = ~(scores[:, 0] <= scores[:, 1])
    return (*_put_back(R, transl, R_prev, transl_prev, undone), undone, scores)

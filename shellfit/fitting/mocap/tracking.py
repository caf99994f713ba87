r"""Stage II of the motion-capture fit: poses tracked along chains from the stage I frames, batched.

The stage I frames (*anchors*, spread over the sequence, fitted with the shape) start stage II.
Each anchor is refitted alone (the held-out markers masked); those with every marker within the
robust scale (outlier-free: no label swap half followed in stage I) each start two
*chains*, one forward and one backward in time, that meet half-way to the neighbouring anchors
(:func:`chain_plan`). Step ``s`` fits frame ``a + s`` of every forward chain and ``a - s`` of every
backward chain together, each started from its chain predecessor (one frame away, within the
robust term's reach, so that a swapped label pair is not followed) with the smoothness to that
predecessor: one batched, frame-separable Levenberg–Marquardt solve (every frame its own damping
and acceptance) per step instead of one per frame. A sequence of ``T`` frames with ``K`` anchors
takes about ``T / (2 K)`` steps.

Where a forward chain meets the next backward one (a *seam*), the two sides come from different
anchors and can fit the markers with different splits of a redundant chain (the five spine bones, the
neck): jumps of several radians in a few joints between consecutive frames. The frames within
``seam_window`` of every seam are then solved jointly (:func:`_reconcile_seams`): the temporal
smoothness as a pair residual (block-tridiagonal normal equations, cut between windows), the frames
just outside held as references, ``seam_iters`` Levenberg–Marquardt iterations of the coupled objective

.. math:: \sum_t D_t(x_t) + s \sum_t |x_t - x_{t-1}|^2 .

Optionally ``refine`` rounds of a *Jacobi* refinement then fit all frames at once with the two-sided
temporal smoothness to their neighbours held at the current values,

.. math:: \min_{x_t}\ D_t(x_t) + s\,|x_t - \bar x_{t-1}|^2 + s\,|x_t - \bar x_{t+1}|^2,

whose fixed point is a stationary point of the same joint objective (the gradients agree).
"""
from __future__ import annotations

import numpy as np
import torch

from shellfit.fitting.engine import SOLVER_NAME, LMConfig, Stage, Trainer, solve_least_squares
from shellfit.fitting.mocap.prior import combine_gaussians, learn_pose_prior
from shellfit.fitting.mocap.problems import TRANSL_SCALE, pose_problem

__all__ = ["chain_plan", "seam_windows", "track_poses"]

_REFINE_BATCH = 256            # frames per refinement solve (bounds the Jacobian's memory)


def chain_plan(anchors, num_frames: int) -> list:
    """Frames fitted at each step of the chains from ``anchors``.

    Parameters
    ----------
    anchors : sequence of int
        Distinct frames in ``[0, num_frames)``, sorted.
    num_frames : int

    Returns
    -------
    list of (frames (n,) int64 array, rows (n,) int64 array)
        Step 0 holds the anchors (rows ``0..K-1``); step ``s >= 1`` the frames ``a_k + s`` (row ``k``)
        of the forward chains up to half-way to the next anchor (the last one to the end) and
        ``a_k - s`` (row ``K + k``) of the backward chains down to just after half-way to the previous
        one (the first one to frame 0). Every frame appears in exactly one step; the predecessor of
        a frame at step ``s`` is its row's frame at step ``s - 1``.
    """
    a = np.asarray(anchors, dtype=np.int64).reshape(-1)
    T = int(num_frames)
    if a.size == 0 or np.any(np.diff(a) <= 0) or a[0] < 0 or a[-1] >= T:
        raise ValueError(f"anchors: expected sorted distinct frames in [0, {T}), got {a.tolist()}")
    K = a.size
    fwd_end = np.append(_seams(a), T - 1)                               # (K,) last frame of each forward chain
    bwd_end = np.insert(_seams(a) + 1, 0, 0)                            # (K,) last frame of each backward chain
    steps = [(a.copy(), np.arange(K))]
    k = np.arange(K)
    for s in range(1, T):
        f, b = a + s, a - s
        af, ab = f <= fwd_end, b >= bwd_end
        if not (af.any() or ab.any()):
            break
        steps.append((np.concatenate([f[af], b[ab]]), np.concatenate([k[af], K + k[ab]])))
    return steps


def _seams(a: np.ndarray) -> np.ndarray:
    """``(K - 1,)`` last frames of the forward chains that meet a backward chain: half-way between anchors."""
    return (a[:-1] + a[1:]) // 2


class _Heads(torch.nn.Module):
    """Poses of the chain heads (forward rows ``0..K-1``, backward rows ``K..2K-1``)."""

    def __init__(self, rot: torch.Tensor, transl: torch.Tensor):
        super().__init__()
        self.rot = torch.nn.Parameter(rot.clone())
        self.transl = torch.nn.Parameter(transl.clone())


def _vec(rot, transl):
    return torch.cat([rot.reshape(rot.shape[0], -1), TRANSL_SCALE * transl], 1)


def track_poses(body, rest_markers, rest_joints, obs, anchors, rot0, transl0, cfg, callbacks=(),
                checkpoint=None, learned=None):
    """Stage II poses of every frame (see the module docstring).

    Parameters
    ----------
    body : MarkerBody
    rest_markers : (M, 4, 3) float tensor
    rest_joints : (Jr, 3) float tensor
    obs : (T, M, 3) float tensor with NaN where missing
    anchors : (K,) int array
        Sorted distinct anchor frames. Only those whose refitted markers all lie within ``sigma``
        start chains (an anchor where a marker is rejected may have followed a swap in stage I).
    rot0 : (K, Jr, 3) float tensor
    transl0 : (K, 3) float tensor
        Start poses of the anchors (stage I).
    cfg : MocapConfig
        ``sigma, noise, pose_prior, secondary, secondary_prior, hinge_prior, smooth, max_rotation_step,
        gn_iters`` (anchor iterations),
        ``track_iters`` (per chain step), ``seam_iters, seam_window`` (seam solve), ``refine`` (Jacobi rounds),
        ``lm_lambda, lm_ftol``.
    callbacks : sequence of Callback
    checkpoint : path or None
        The chain steps are checkpointed (:meth:`Trainer.fit_sequence`).
    learned : GaussianPosePrior or None
        A pose prior learned from other fits, weight ``cfg.learned_prior``, on the non-root joints of ``body``
        (``cfg.learned_min_std``; :mod:`shellfit.fitting.mocap.prior`).

    Returns
    -------
    rot : (T, Jr, 3) float tensor
    transl : (T, 3) float tensor
    stages : set of (stage, solver)
    """
    T = obs.shape[0]
    scale = 1.0 / cfg.noise ** 2
    lm = LMConfig(lam=cfg.lm_lambda, ftol=cfg.lm_ftol)

    jp = body.joint_weights(cfg.secondary, cfg.secondary_prior)
    hinge = body.hinge_axes(cfg.hinge_twist) if cfg.hinge_prior > 0 else None
    kept = [body.model.joint_names[int(j)] for j in body.kept[1:]]
    others = []                                          # (mean, factor, weight) of the learned prior
    if learned is not None and cfg.learned_prior > 0:
        others.append((*learned.restrict(kept, cfg.learned_min_std, rest_joints.dtype), cfg.learned_prior))
    use_subject = cfg.subject_prior > 0 and rot0.shape[0] >= 2
    gauss = {"prior": combine_gaussians(others)}

    def set_subject(rot):                                # the sequence's own poses at the anchors (rot (K, Jr, 3))
        sub = learn_pose_prior(rot[:, 1:].detach(), kept).restrict(kept, cfg.subject_min_std, rest_joints.dtype)
        gauss["prior"] = combine_gaussians(others + [(*sub, cfg.subject_prior)])

    def problem(o, rot, transl, consecutive=False, **refs):
        g = gauss["prior"]
        return pose_problem(body, rest_markers, rest_joints, o, rot, transl, scale=scale, sigma=cfg.sigma,
                            pose_prior=cfg.pose_prior, smooth=cfg.smooth, max_step=cfg.max_rotation_step,
                            consecutive=consecutive, joint_prior=jp, hinge=hinge,
                            hinge_prior=cfg.hinge_prior, learned=g, learned_prior=0.0 if g is None else 1.0, **refs)

    if use_subject and cfg.subject_prior_from == "stage1":
        set_subject(rot0)

    # anchors: refitted alone from their stage I poses with stage II's markers; only outlier-free ones start
    # chains (stage I's wide robust scale may have half followed a swapped label pair there)
    anchors = np.asarray(anchors, dtype=np.int64)
    sol = solve_least_squares(problem(obs[torch.as_tensor(anchors)], rot0, transl0),
                              config=LMConfig(iterations=int(cfg.gn_iters), lam=lm.lam, ftol=lm.ftol)).values
    with torch.no_grad():
        worst = torch.nan_to_num((body.skin(rest_markers, rest_joints, sol["rot"], sol["transl"])
                                  - obs[torch.as_tensor(anchors)]).norm(dim=-1), nan=0.0).amax(1)   # (K,)
    clean = worst < cfg.sigma
    if not bool(clean.any()):
        clean = worst == worst.min()
    anchors = anchors[clean.numpy()]
    sol = {k: v[clean] for k, v in sol.items()}
    if use_subject and cfg.subject_prior_from == "anchors" and len(anchors) >= 2:
        set_subject(sol["rot"])
    K = len(anchors)
    plan = chain_plan(anchors, T)
    heads = _Heads(torch.cat([sol["rot"], sol["rot"]]), torch.cat([sol["transl"], sol["transl"]]))
    rot = torch.zeros(T, *rot0.shape[1:], dtype=rot0.dtype)
    transl = torch.zeros(T, 3, dtype=rot0.dtype)
    rot[torch.as_tensor(anchors)], transl[torch.as_tensor(anchors)] = sol["rot"], sol["transl"]
    state = {}

    def prepare(i, p):
        frames, rows = plan[i + 1]
        state.update(frames=torch.as_tensor(frames), rows=torch.as_tensor(rows))

    def build(p, weights):
        rows = state["rows"]
        r, t = p.rot[rows].detach(), p.transl[rows].detach()               # the predecessors: start and reference
        return problem(obs[state["frames"]], r, t, prev=_vec(r, t))

    def write(p, values):
        with torch.no_grad():
            p.rot[state["rows"]] = values["rot"]
            p.transl[state["rows"]] = values["transl"]

    def collect(i, p):
        rows = torch.as_tensor(plan[i + 1][1])
        return {"frames": torch.as_tensor(plan[i + 1][0]), "rot": p.rot[rows].detach().clone(),
                "transl": p.transl[rows].detach().clone()}

    stages = {("pose-anchor", SOLVER_NAME)}
    if len(plan) > 1:
        step = Stage("pose-track", int(cfg.track_iters), {}, optimizer="lsq", problem=build, write=write, lm=lm)
        out = Trainer(heads, {}, [step], callbacks=callbacks, seed=cfg.seed).fit_sequence(
            len(plan) - 1, prepare, collect, checkpoint=checkpoint).outputs
        for o in out:
            rot[o["frames"]], transl[o["frames"]] = o["rot"], o["transl"]
        stages.add(("pose-track", SOLVER_NAME))
    if int(cfg.seam_iters) and K > 1:
        rot, transl = _reconcile_seams(problem, obs, rot, transl, anchors, int(cfg.seam_window), int(cfg.seam_iters),
                                       lm)
        stages.add(("pose-seams", SOLVER_NAME))
    for _ in range(int(cfg.refine) if T > 1 else 0):
        rot, transl = _refine_round(problem, obs, rot, transl)
        stages.add(("pose-refine", SOLVER_NAME))
    return rot, transl, stages


def _refine_round(problem, obs, rot, transl):
    """One Jacobi round: every frame one LM step with its neighbours' current values as references."""
    T = obs.shape[0]
    x = _vec(rot, transl)                                                    # (T, D)
    new_r, new_t = rot.clone(), transl.clone()
    one = torch.ones(T, dtype=rot.dtype)
    has_prev, has_next = one.clone(), one.clone()
    has_prev[0], has_next[-1] = 0.0, 0.0
    prev = torch.cat([x[:1], x[:-1]])
    nxt = torch.cat([x[1:], x[-1:]])
    for a in range(0, T, _REFINE_BATCH):
        b = min(T, a + _REFINE_BATCH)
        sol = solve_least_squares(problem(obs[a:b], rot[a:b], transl[a:b], prev=prev[a:b], prev_mask=has_prev[a:b],
                                          next=nxt[a:b], next_mask=has_next[a:b]),
                                  config=LMConfig(iterations=1)).values
        new_r[a:b], new_t[a:b] = sol["rot"], sol["transl"]
    return new_r, new_t


def seam_windows(anchors, num_frames: int, width: int) -> np.ndarray:
    """Frames around the seams of :func:`chain_plan` (where a forward chain meets the next backward one).

    Parameters
    ----------
    anchors : (K,) sorted distinct int array
    num_frames : int
    width : int
        Frames on each side of a seam (>= 1).

    Returns
    -------
    (n,) int64 array
        Sorted distinct frames: ``e - width + 1 .. e + width`` for every last frame ``e`` of a forward
        chain that is followed by a backward chain, clipped to the sequence (overlapping windows merge).
    """
    a = np.asarray(anchors, dtype=np.int64).reshape(-1)
    if int(width) < 1:
        raise ValueError(f"width: expected >= 1, got {width}")
    win = (_seams(a)[:, None] + np.arange(1 - int(width), int(width) + 1)[None]).reshape(-1)
    return np.unique(win[(win >= 0) & (win < int(num_frames))])


def _reconcile_seams(problem, obs, rot, transl, anchors, width, iters, lm):
    r"""Joint Levenberg–Marquardt solve of the frames around every seam, the frames beyond held.

    Where a forward and a backward chain (from different anchors) meet, the two sides can fit the markers
    with different splits of a redundant chain (spine, neck): a jump of several radians in a few joints
    between consecutive frames. The windows (:func:`seam_windows`) are solved together with the temporal
    smoothness as a pair residual (a block-tridiagonal system per window, cut between windows) and the
    frames just outside each window as fixed references, so the jump is spread over the window's frames
    as the coupled objective ``sum_t D_t + s sum_t |x_t - x_{t-1}|^2`` prefers.
    """
    T = obs.shape[0]
    idx = seam_windows(anchors, T, width)
    if idx.size == 0:
        return rot, transl
    x = _vec(rot, transl)
    start = np.ones(idx.size, dtype=bool)
    start[1:] = idx[1:] != idx[:-1] + 1                                     # first frame of a window
    end = np.ones(idx.size, dtype=bool)
    end[:-1] = start[1:]
    t = torch.as_tensor(idx)
    pm = torch.as_tensor(~start[1:], dtype=rot.dtype)                        # (n - 1,) consecutive pairs
    has_prev = torch.as_tensor(start & (idx > 0), dtype=rot.dtype)
    has_next = torch.as_tensor(end & (idx < T - 1), dtype=rot.dtype)
    prev = x[(t - 1).clamp(min=0)]
    nxt = x[(t + 1).clamp(max=T - 1)]
    sol = solve_least_squares(problem(obs[t], rot[t], transl[t], consecutive=True, pair_mask=pm, prev=prev,
                                      prev_mask=has_prev, next=nxt, next_mask=has_next),
                              config=LMConfig(iterations=iters, lam=lm.lam, ftol=lm.ftol)).values
    rot, transl = rot.clone(), transl.clone()
    rot[t], transl[t] = sol["rot"], sol["transl"]
    return rot, transl

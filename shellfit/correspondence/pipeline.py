"""One-call groupwise matching of a collection: basis -> descriptors -> pairwise maps from the
reference -> groupwise Stiefel optimisation -> consistent refinement -> point-to-point maps."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .descriptors import heat_kernel_signature, normalize_functions, wave_kernel_signature
from .fmap import FMapConfig, fit_fmap, spectral_shape
from .groupwise import FunctionalMapNetwork, GroupwiseConfig, choose_reference, optimize_groupwise
from .laplacian import laplace_beltrami_basis
from .refine import consistent_zoomout, groupwise_icp, linear_refinement, pair_graph, synchronize
from .repair import RepairedMesh, as_mesh_arrays, repair_mesh
from .selection import select_per_shape

__all__ = ["MatchConfig", "MatchResult", "match_shapes", "collection_descriptors"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MatchConfig:
    """Settings of :func:`match_shapes`.

    Attributes
    ----------
    k : int, size of the initial (pairwise and groupwise) maps
    k_final : int, size after refinement (``zoomout`` only)
    refine : {'zoomout', 'icp', 'none'}
    n_eigs : int, eigenpairs computed per shape (at least ``k_final``)
    n_descr_eigs : int, eigenpairs the descriptors are built from (the first ``min(n_descr_eigs, n_eigs)``),
        so that refining to larger sizes does not change the initial maps
    n_wks, n_hks : int, numbers of WKS / HKS descriptors (common energy / time grids for all shapes)
    n_ops : int, descriptors used for the commutativity and orientation operators
    reference : int or 'auto' (spectral medoid, :func:`choose_reference`)
    step : int, ZoomOut size increment
    step_high : ``(k_switch, step2)`` or None, increment ``step2`` above size ``k_switch``
    k_start : int or None, size the consistent ZoomOut starts from (leading block of the k x k maps)
    latent_ratio : float, fraction of the latent functions used for the point maps inside the
        consistent ZoomOut (see :func:`.refine.consistent_zoomout`)
    subsample : int, farthest-point samples per shape during refinement
    max_neighbors : int or None, limit of refinement pairs per shape (None: all pairs)
    icp_iter : int, groupwise ICP iterations (``refine='icp'``)
    init : {'sync', 'reference'}, initialisation of the groupwise solve: ``'reference'`` uses the
        ``N - 1`` pairwise maps from the reference; ``'sync'`` fits a pairwise map for every unordered
        pair and synchronises them on ``O(k)^N`` (so one bad pairwise map is outvoted), then keeps
        whichever of the two starts reaches the lower groupwise energy
    sync_max_shapes : int, above this collection size ``'sync'`` falls back to ``'reference'``
    k_alternatives : tuple of int, further initial sizes: the whole pipeline (pairwise, groupwise,
        refinement) is also run from maps of each of these sizes, and the final maps are chosen shape by
        shape among the runs by the Dirichlet ratio of their point maps (:func:`.selection.select_per_shape`,
        no ground truth); initialisations of different sizes fall into different basins (e.g. a
        swapped pair of hands on one shape), rarely the same wrong one. Used with ``refine='zoomout'`` only;
        sizes above ``k_final`` are skipped; ``()`` turns it off
    alt_trigger : float, the alternative runs are made only when the first run looks torn somewhere: when
        the largest Dirichlet ratio (:func:`.selection.dirichlet_ratio`, two-way, no ground truth) of the
        maps between a shape and the reference exceeds ``alt_trigger`` times their median, or exceeds
        ``alt_abs``; ``0`` runs them always. Saves the second run on collections matched cleanly
    alt_abs : float, see ``alt_trigger``
    k_select : int or None, with ``k_alternatives`` the runs are refined only up to this size, mixed shape by
        shape there, and the mix alone is refined on to ``k_final`` (one high-frequency refinement instead of
        one per run); None or ``>= k_final``: every run is refined to ``k_final`` and mixed at the end. With the
        second pass (``repass_k <= k_select``) the mix is not refined on orthogonally: the second pass takes it from
        its leading block to ``k_final``. Off by default: on development seed 13 the choice made at size 60 was worse
        (0.037 against 0.017), and with the second pass sizes 40 / 60 / 100 were worse on the development seeds (13 seeds:
        mean 0.0188 / 0.0193 against 0.0167 from size 150; 100 worse on the 3 seeds tried; scratch harness, not
        recorded)
    select_orient : float, weight of the orientation check in the per-shape selection (``w_orient`` of
        :func:`.selection.select_per_shape`: maps that reverse the orientation on part of a shape, i.e.
        mirrored limbs, are penalised); 0 uses the Dirichlet ratio alone
    agree_tol : float, the third and later sizes of ``k_alternatives`` are run only when the runs made so far
        disagree on some shape, i.e. when the leading ``k x k`` blocks of that shape's refined ``Y_i`` differ by
        more than ``agree_tol`` in relative Frobenius norm (:func:`_runs_agree`; the block of an orthogonal
        matrix has norm ``sqrt(k)``): two initial sizes that fall into the same basin on every shape leave
        nothing for the selection to repair. 0 runs every size
    repass_k : int or None, after the per-shape selection, a second consistent ZoomOut to ``k_final`` from the
        leading ``repass_k x repass_k`` blocks of the selected maps, with unconstrained (non-orthogonal) ``Y_i``
        (``consistent_zoomout(orthogonal=False)``): the selected mix's low frequencies are a better start than the
        groupwise maps, and without orthogonality the maps between bodies of different proportions need not
        preserve area; None (or a size >= ``k_final``) turns it off (``refine='zoomout'`` only)
    linear_iter : int, iterations of :func:`.refine.linear_refinement` after the consistent ZoomOut (``refine=
        'zoomout'`` only): the same objective at size ``k_final`` without the orthogonality of the ``Y_i``, so that
        maps between bodies of different proportions need not preserve area; 0 turns it off (orthogonal ``Y_i``
        unless the second pass ran). After the second pass the iterations change little (13 development seeds,
        scratch harness: mean 0.0168 / 0.0167 / 0.0167 after 0 / 1 / 3 iterations, 0.0166 after 12), so the default is 3
    repass_select : bool, after the second pass (and ``linear_iter``), keep for each shape either its orthogonal map
        (before the second pass) or its non-orthogonal one, whichever has the lower Dirichlet / orientation score of the
        full-size point maps to its neighbours (:func:`.selection.select_per_shape` on the two networks; both share
        ``Y_ref = I``, so any mix is cycle-consistent, ``C_ij = Y_j Y_i^{-1}``); ties keep the orthogonal map.
        Only when the orthogonal maps have size ``k_final`` (``k_select`` off). Development data (scratch harness, not
        recorded): 10 development seeds mean 0.0201 orthogonal / 0.0173 second pass / 0.0170 chosen, largest worst
        pair 0.082 / 0.047 / 0.047; the choice follows the better of the two on most seeds, on both generated
        families of different people and of one person in several poses
    fmap, group : weights of the pairwise and groupwise energies
    """

    k: int = 30  # stage: pairwise and groupwise maps
    k_final: int = 150  # stage: refinement
    refine: str = "zoomout"  # stage: refinement
    n_eigs: int = 160  # stage: basis
    n_descr_eigs: int = 100  # stage: descriptors
    n_wks: int = 50  # stage: descriptors
    n_hks: int = 0  # stage: descriptors
    n_ops: int = 25  # stage: descriptors
    reference: object = "auto"  # stage: pairwise maps
    step: int = 5  # stage: refinement (ZoomOut)
    step_high: tuple | None = (100, 10)  # stage: refinement (ZoomOut)
    k_start: int | None = 20  # stage: refinement (consistent ZoomOut)
    latent_ratio: float = 0.8  # stage: refinement (consistent ZoomOut)
    subsample: int = 2000  # stage: refinement
    max_neighbors: int | None = 4  # stage: refinement
    icp_iter: int = 10  # stage: refinement (ICP)
    init: str = "sync"  # stage: groupwise initialisation
    sync_max_shapes: int = 8  # stage: groupwise initialisation
    k_alternatives: tuple = (20, 40)  # stage: per-shape selection
    alt_trigger: float = 1.3  # stage: per-shape selection
    alt_abs: float = 3.0  # stage: per-shape selection
    k_select: int | None = None  # stage: per-shape selection
    select_orient: float = 10.0  # stage: per-shape selection
    agree_tol: float = 0.15  # stage: per-shape selection
    repass_k: int | None = 20  # stage: refinement (second pass, non-orthogonal)
    linear_iter: int = 3  # stage: refinement (linear, after the consistent ZoomOut)
    repass_select: bool = True  # stage: refinement (orthogonal or second-pass maps, per shape)
    fmap: FMapConfig = field(default_factory=FMapConfig)  # stage: pairwise maps
    group: GroupwiseConfig = field(default_factory=GroupwiseConfig)  # stage: groupwise maps


@dataclass(frozen=True)
class MatchResult:
    """Output of :func:`match_shapes`.

    Attributes
    ----------
    network : FunctionalMapNetwork, the refined cycle-consistent maps
    initial : FunctionalMapNetwork, the groupwise maps before refinement
    pairwise : dict ``{i: C_ri}``, the pairwise maps from the reference used as initialisation
    timings : dict stage -> seconds
    choice : tuple, for each shape the initial size (``k`` or one of ``k_alternatives``) of the run its
        final map comes from
    diagnostics : dict, ground-truth-free checks made on the way (the Dirichlet ratios that decided
        whether the ``k_alternatives`` runs were made)
    meshes : tuple of N :class:`.repair.RepairedMesh`, the working meshes the network's bases live on and
        their relation to the input meshes (identity for valid input)

    The network's point maps (:meth:`FunctionalMapNetwork.p2p`) index the working meshes; :meth:`p2p` and
    :meth:`all_p2p` give them in the input meshes' vertex numbering.
    """

    network: FunctionalMapNetwork
    initial: FunctionalMapNetwork
    pairwise: dict
    timings: dict
    choice: tuple = ()
    meshes: tuple = ()
    diagnostics: dict = field(default_factory=dict)

    def _to_input(self, i: int, j: int, p: np.ndarray) -> np.ndarray:
        if not self.meshes or (self.meshes[i].is_identity and self.meshes[j].is_identity):
            return p
        return self.meshes[i].map_to_input(p, self.meshes[j])

    def p2p(self, i: int, j: int) -> np.ndarray:
        """Point map ``(V_i,)`` from input mesh ``i`` to input mesh ``j`` (input vertex indices; ``-1`` for
        vertices the repair dropped)."""
        return self._to_input(i, j, self.network.p2p(i, j))

    def all_p2p(self) -> dict:
        """``{(i, j): p2p_ij}`` for every ordered pair, in input vertex indices."""
        return {key: self._to_input(*key, p) for key, p in self.network.all_p2p().items()}


def collection_descriptors(bases: list, n_wks: int = 50, n_hks: int = 0) -> list:
    """WKS/HKS descriptors ``(V_i, p)`` on a common energy / time grid (from the median spectrum), so that
    column ``c`` means the same on every shape; columns are L2-normalised per shape."""
    lam = np.median(np.stack([b.evals for b in bases]), 0)
    ev = lam[lam > 1e-8 * lam.max()]
    out = []
    for b in bases:
        cols = []
        if n_wks:
            lo, hi = np.log(ev[0]), np.log(ev[-1])
            sigma = 7.0 * (hi - lo) / n_wks
            e = np.linspace(lo + 2 * sigma, hi - 2 * sigma, n_wks)
            cols.append(wave_kernel_signature(b, energies=e, sigma=sigma))
        if n_hks:
            t = np.geomspace(4 * np.log(10) / ev[-1], 4 * np.log(10) / ev[0], n_hks)
            cols.append(heat_kernel_signature(b, times=t))
        if not cols:
            raise ValueError("n_wks, n_hks: at least one descriptor family is needed")
        out.append(normalize_functions(b, np.concatenate(cols, 1)))
    return out


def _validate_config(cfg: MatchConfig, n_verts: list) -> None:
    if cfg.init not in ("sync", "reference"):
        raise ValueError(f"init: expected 'sync' or 'reference', got {cfg.init!r}")
    if cfg.refine not in ("zoomout", "icp", "none"):
        raise ValueError(f"refine: expected 'zoomout', 'icp' or 'none', got {cfg.refine!r}")
    if cfg.k < 2:
        raise ValueError(f"k: expected >= 2, got {cfg.k}")
    try:
        alts = [int(a) for a in (cfg.k_alternatives or ())]
    except (TypeError, ValueError):
        raise ValueError(f"k_alternatives: expected a tuple of integers, got {cfg.k_alternatives!r}") from None
    if any(a < 2 for a in alts):
        raise ValueError(f"k_alternatives: expected sizes >= 2, got {tuple(alts)}")
    if isinstance(cfg.linear_iter, bool) or int(cfg.linear_iter) != cfg.linear_iter or cfg.linear_iter < 0:
        raise ValueError(f"linear_iter: expected an integer >= 0, got {cfg.linear_iter!r}")
    if cfg.repass_k is not None and (isinstance(cfg.repass_k, bool) or int(cfg.repass_k) != cfg.repass_k
                                     or cfg.repass_k < 2):
        raise ValueError(f"repass_k: expected None or an integer >= 2, got {cfg.repass_k!r}")
    if not isinstance(cfg.repass_select, (bool, np.bool_)):
        raise ValueError(f"repass_select: expected True or False, got {cfg.repass_select!r}")
    if not cfg.agree_tol >= 0:
        raise ValueError(f"agree_tol: expected a tolerance >= 0, got {cfg.agree_tol}")
    if cfg.refine == "zoomout" and cfg.k_final < cfg.k:
        raise ValueError(f"k_final: expected >= k = {cfg.k}, got {cfg.k_final}")
    need = max(cfg.k, cfg.k_final if cfg.refine == "zoomout" else cfg.k)
    if need >= min(n_verts):
        raise ValueError(f"k: maps of size {need} need more vertices than the smallest mesh has ({min(n_verts)})")


def match_shapes(verts: list, faces: list | None = None, cfg: MatchConfig = MatchConfig(),
                 descriptors: list | None = None, strict: bool = False) -> MatchResult:
    """Cycle-consistent correspondence of a collection of meshes (see :mod:`.groupwise`).

    Raw meshes are repaired first (:func:`.repair.repair_mesh`: winding, duplicate vertices, several
    components, non-manifold vertices, small holes), each repair announced by a
    :class:`.repair.MeshRepairWarning`; ``strict=True`` refuses such meshes instead.

    Parameters
    ----------
    verts : list of N (V_i, 3) float arrays or tensors, or of N mesh objects with ``.vertices`` and
        ``.faces`` (e.g. ``trimesh.Trimesh``) when ``faces`` is None
    faces : list of N (F_i, 3) integer arrays or tensors, or None
    cfg : MatchConfig
    descriptors : optional list of N (V_i, p) arrays (per input vertex), corresponding functions added to
        the WKS/HKS ones
    strict : bool
        Refuse (``ValueError``) meshes that need repair instead of repairing them.

    Returns
    -------
    MatchResult
    """
    if faces is None:
        pairs = [as_mesh_arrays(m, name=f"verts[{i}]") for i, m in enumerate(verts)]
    else:
        if len(faces) != len(verts):
            raise ValueError(f"verts, faces: expected one face array per mesh, got {len(verts)} and {len(faces)}")
        pairs = [as_mesh_arrays(None, v, f, name=f"mesh {i}") for i, (v, f) in enumerate(zip(verts, faces))]
    n = len(pairs)
    if n < 2:
        raise ValueError(f"verts: expected two or more meshes, got {n}")
    t0 = time.perf_counter()
    meshes = tuple(repair_mesh(v, f, strict=strict, name=f"mesh {i}") for i, (v, f) in enumerate(pairs))
    t_repair = time.perf_counter() - t0
    verts = [m.verts for m in meshes]
    faces = [m.faces for m in meshes]
    _validate_config(cfg, [len(v) for v in verts])
    if descriptors is not None:
        if len(descriptors) != n:
            raise ValueError(f"descriptors: expected {n} arrays, got {len(descriptors)}")
        descriptors = [np.asarray(d, dtype=np.float64).reshape(len(m.index), -1)[m.source]
                       for d, m in zip(descriptors, meshes)]
    timings = {"repair": t_repair}
    t0 = time.perf_counter()
    n_eigs = min(max(cfg.n_eigs, cfg.k_final if cfg.refine == "zoomout" else cfg.k), min(len(v) for v in verts) - 1)
    bases = [laplace_beltrami_basis(v, f, k=n_eigs) for v, f in zip(verts, faces)]
    timings["basis"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    kd = min(cfg.n_descr_eigs, n_eigs)
    descr = collection_descriptors([b.truncate(kd) for b in bases], cfg.n_wks, cfg.n_hks)
    if descriptors is not None:
        descr = [np.concatenate([d, normalize_functions(b, np.asarray(u).reshape(b.num_verts, -1))], 1)
                 for d, b, u in zip(descr, bases, descriptors)]
    ref = choose_reference(bases, cfg.k) if cfg.reference == "auto" else int(cfg.reference)
    if not 0 <= ref < n:
        raise ValueError(f"reference: expected 'auto' or an index in [0, {n}), got {cfg.reference!r}")
    timings["descriptors"] = time.perf_counter() - t0
    sizes = [cfg.k]
    if cfg.refine == "zoomout":  # the runs must end at one size to be mixed
        sizes += sorted({int(a) for a in (cfg.k_alternatives or ()) if int(a) <= cfg.k_final} - {cfg.k})
    t0 = time.perf_counter()
    full = [spectral_shape(b, d, max(sizes), n_ops=cfg.n_ops) for b, d in zip(bases, descr)]
    _add(timings, "descriptors", time.perf_counter() - t0)
    diagnostics = {}
    k_end = cfg.k_final
    if (cfg.refine == "zoomout" and len(sizes) > 1 and cfg.k_select is not None
            and max(sizes) <= cfg.k_select < cfg.k_final):
        k_end = int(cfg.k_select)  # runs stop here; the chosen mix is refined on to k_final
    runs = [_run_from_size(full, ref, sizes[0], cfg, timings, k_end)]
    if len(sizes) > 1:
        t0 = time.perf_counter()
        scores = _reference_scores(runs[0][0], cfg.k)
        worst, med = max(scores), float(np.median(scores))
        go = cfg.alt_trigger <= 0 or worst > cfg.alt_abs or (len(scores) > 1 and worst > cfg.alt_trigger * med)
        log.info("Dirichlet ratios to the reference: %s -> alternatives %s", np.round(scores, 2), "run" if go else "skipped")
        timings["alt_check"] = time.perf_counter() - t0
        diagnostics.update(reference_dirichlet_ratios=[float(x) for x in scores], alternatives_run=bool(go))
        if go:
            for r, k in enumerate(sizes[1:], start=1):
                if r >= 2 and cfg.agree_tol > 0 and _runs_agree([run[0] for run in runs], cfg.k, cfg.agree_tol):
                    log.info("runs from sizes %s agree on every shape: sizes %s skipped", sizes[:r], sizes[r:])
                    diagnostics.update(alternatives_skipped=[int(a) for a in sizes[r:]])
                    sizes = sizes[:r]
                    break
                runs.append(_run_from_size(full, ref, k, cfg, timings, k_end))
        else:
            sizes = sizes[:1]
    net, initial, pairwise = runs[0]
    choice = (cfg.k,) * n
    pairs = pair_graph(n, cfg.max_neighbors, ref) if cfg.max_neighbors is not None else None  # scored pairs
    frames = {}  # the orientation check's per-shape frames, shared by both per-shape selections
    if len(runs) > 1:
        t0 = time.perf_counter()
        net, pick = select_per_shape([r[0] for r in runs], n_dims=cfg.k, pairs=pairs, w_orient=cfg.select_orient,
                                     frames=frames)
        choice = tuple(sizes[c] for c in pick)
        timings["select"] = time.perf_counter() - t0
    repass = cfg.refine == "zoomout" and cfg.repass_k is not None and cfg.repass_k < cfg.k_final
    # the chosen mix refined on from k_select, unless the second pass redoes that from its leading block
    if cfg.refine == "zoomout" and net.k < cfg.k_final and not (repass and cfg.repass_k <= net.k):
        t0 = time.perf_counter()
        net = consistent_zoomout(net, cfg.k_final, cfg.step, cfg.subsample, cfg.max_neighbors,
                                 latent_ratio=cfg.latent_ratio, step_high=cfg.step_high)
        _add(timings, "refine", time.perf_counter() - t0)
    orth = net
    if repass:  # from the leading repass_k block to k_final (the orthogonal continuation from k_select is skipped)
        t0 = time.perf_counter()
        net = consistent_zoomout(net, cfg.k_final, cfg.step, cfg.subsample, cfg.max_neighbors, k_start=int(cfg.repass_k),
                                 latent_ratio=cfg.latent_ratio, step_high=cfg.step_high, orthogonal=False)
        timings["repass"] = time.perf_counter() - t0
    if cfg.refine == "zoomout" and cfg.linear_iter > 0:
        t0 = time.perf_counter()
        net = linear_refinement(net, int(cfg.linear_iter), cfg.subsample, cfg.max_neighbors)
        timings["linear"] = time.perf_counter() - t0
    if repass and cfg.repass_select and orth.k == net.k:
        # shape by shape, the orthogonal maps (before the second pass) or the non-orthogonal ones, by the
        # Dirichlet / orientation score of the full-size point maps; ties keep the orthogonal map
        t0 = time.perf_counter()
        net, pick = select_per_shape([orth, net], pairs=pairs, w_orient=cfg.select_orient, same_tol=0.0,
                                     frames=frames)
        diagnostics.update(repass_choice=["orthogonal" if c == 0 else "non-orthogonal" for c in pick.tolist()])
        timings["repass_select"] = time.perf_counter() - t0
    return MatchResult(net, initial, pairwise, timings, choice, meshes, diagnostics)


def _run_from_size(full, ref, k, cfg, timings, k_end=None):
    """Pairwise maps of size ``k``, groupwise solve and refinement (to ``k_end``, default ``cfg.k_final``);
    stage times added to ``timings``."""
    n = len(full)
    bases = [s.basis for s in full]
    t0 = time.perf_counter()
    cfg = replace(cfg, k=k)
    scale = float(np.median([b.evals[cfg.k - 1] for b in bases]))
    shapes = [s.truncate(cfg.k, eval_scale=scale) for s in full]
    _add(timings, "descriptors", time.perf_counter() - t0)

    t0 = time.perf_counter()
    pairwise = {i: fit_fmap(shapes[ref], shapes[i], cfg.fmap) for i in range(n) if i != ref}
    Y0 = np.stack([np.eye(cfg.k) if i == ref else polar_np(pairwise[i]) for i in range(n)])
    starts = [Y0]
    if cfg.init == "sync" and 2 < n <= cfg.sync_max_shapes:
        K = {}
        for i in range(n):
            for j in range(i + 1, n):
                P = pairwise[j] if i == ref else (pairwise[i].T if j == ref else fit_fmap(shapes[i], shapes[j], cfg.fmap))
                K[(i, j)] = polar_np(P).T  # tr(Y_i^T K_ij Y_j) is largest when Y_j Y_i^T = P_ij
        starts.append(synchronize(K, Y0, ref, n_iter=50))
    _add(timings, "pairwise", time.perf_counter() - t0)

    t0 = time.perf_counter()
    best = None
    # several starts: a short run of each, then only the lowest is continued to convergence
    short = replace(cfg.group, max_iter=min(cfg.group.max_iter, 40)) if len(starts) > 1 else cfg.group
    for Ys in starts:
        Y, res = optimize_groupwise(shapes, Ys, ref, short)
        if best is None or res.value < best[1].value:
            best = (Y, res)
    Y, res = best
    if len(starts) > 1 and res.iterations >= short.max_iter:
        Y, res = optimize_groupwise(shapes, Y, ref, cfg.group)
    initial = FunctionalMapNetwork(bases, Y, ref)
    _add(timings, "groupwise", time.perf_counter() - t0)
    log.info("groupwise: %d iterations, energy %.4g -> %.4g", res.iterations, res.history[0] if res.history else 0,
             res.value)

    t0 = time.perf_counter()
    if cfg.refine == "zoomout":
        net = consistent_zoomout(initial, cfg.k_final if k_end is None else k_end, cfg.step, cfg.subsample,
                                 cfg.max_neighbors, k_start=cfg.k_start, latent_ratio=cfg.latent_ratio, step_high=cfg.step_high)
    elif cfg.refine == "icp":
        net = groupwise_icp(initial, cfg.icp_iter, cfg.subsample, cfg.max_neighbors)
    else:
        net = initial
    _add(timings, "refine", time.perf_counter() - t0)
    return net, initial, pairwise


def _runs_agree(nets: list, n_dims: int, tol: float) -> bool:
    """Whether every network agrees with the first on every shape: ``||Y_i^a[:d, :d] - Y_i^0[:d, :d]||_F
    < tol sqrt(d)`` for all shapes ``i``, ``d = min(n_dims, K)``."""
    d = max(1, min(int(n_dims), nets[0].k))
    return all(np.linalg.norm(m.Y[i][:d, :d] - nets[0].Y[i][:d, :d]) < tol * np.sqrt(d)
               for m in nets[1:] for i in range(nets[0].n))


def _reference_scores(net: FunctionalMapNetwork, n_dims: int) -> list:
    """Two-way Dirichlet ratio of the point maps between every shape and the reference (leading
    ``n_dims`` latent dimensions)."""
    from .selection import _pair_score

    r = net.reference
    d = min(n_dims, net.k)
    E = {i: net.bases[i].evecs[:, :net.k] @ net.Y[i][:, :d] for i in range(net.n)}
    return [_pair_score(net.bases, i, r, E[i], E[r]) for i in range(net.n) if i != r]


def _add(timings: dict, key: str, dt: float) -> None:
    timings[key] = timings.get(key, 0.0) + dt


def polar_np(A: np.ndarray) -> np.ndarray:
    """Closest orthogonal matrix ``U V^T`` of a square ``A``."""
    U, _, Vt = np.linalg.svd(A)
    return U @ Vt

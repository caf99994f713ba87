"""Settings of shape under clothing, one nested dataclass per stage (metres).

:class:`ClothingConfig` groups them; :meth:`ClothingConfig.from_flat` accepts the former flat field
names (``points``, ``template_rounds``, ``joint_iterations``, ...; :data:`FLAT_NAMES`), so that
command lines and JSON overrides written for the flat configuration keep working.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

__all__ = ["SamplingConfig", "TermsConfig", "AlignConfig", "TrackConfig", "FusionConfig", "TemplateConfig",
           "JointConfig", "RestartStageConfig", "ClothingConfig", "FLAT_NAMES", "check_fields"]


def check_fields(obj, positive=(), at_least_one=()):
    """Validate the numeric fields of a settings dataclass ``obj``: finite and non-negative, those named
    in ``positive`` > 0, those in ``at_least_one`` >= 1, int fields integers (ValueError naming
    ``Class.field``). Shared by the stage sections here and the term dataclasses of the stages
    (:class:`~shellfit.fitting.clothing.tracking.TrackTerms`, :class:`~shellfit.fitting.clothing.joint.JointTerms`)."""
    name = type(obj).__name__
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            continue
        if not math.isfinite(v):
            raise ValueError(f"{name}.{f.name}: expected a finite number, got {v!r}")
        if v < 0:
            raise ValueError(f"{name}.{f.name}: expected >= 0, got {v!r}")
        if f.name in positive and not v > 0:
            raise ValueError(f"{name}.{f.name}: expected a positive robust scale, got {v!r}")
        if f.name in at_least_one and v < 1:
            raise ValueError(f"{name}.{f.name}: expected >= 1, got {v!r}")
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if f.type in ("int",) and not isinstance(v, int):
            raise ValueError(f"{name}.{f.name}: expected an integer, got {v!r}")


@dataclass(frozen=True)
class SamplingConfig:
    """Scan points per frame (seeded): ``points`` in all, up to ``skin_points`` of them skin-labelled
    first (0: uniform); ``coarse_points``: the alignment and the clothed-template tracking use a fixed
    subset of at most that many of them (0: all), the shape fits and the joint solve all of them."""

    points: int = 2500
    skin_points: int = 1500
    seed: int = 0
    coarse_points: int = 0

    def __post_init__(self):
        check_fields(self, at_least_one=("points",))


@dataclass(frozen=True)
class TermsConfig:
    """Scales (metres) and weights shared by the stages."""

    sigma_skin: float = 0.01  # Geman–McClure scale of the skin points
    sigma_align: float = 0.02  # Geman–McClure scale of the cloth points in the alignment
    sigma_track: float = 0.03  # outside branch of the clothing term in the tracking
    sigma_shape: float = 0.0015  # outside branch of the clothing term in the shape fits
    reverse: float = 0.3  # weight of the body-to-scan term
    pose_prior: float = 4e-6  # weight of |theta|^2 of the body joints
    fine_prior: float = 1e-5  # weight of |theta|^2 of fingers and toes
    shape_prior: float = 1e-7  # weight of |z|^2
    stiff_factor: float = 10.0  # pose-prior factor of pelvis, spine, clavicles, neck (template tracking, joint solve)
    skin_weight: float = 1.0  # skin term relative to the cloth term in the clothing-aware tracking
    temporal_prior: float = 1e-5  # weight of the temporal prior
    frozen: tuple = ("eye", "toe", "finger", "thumb", "metacarpal")  # keywords of joint names not estimated
    step_rotation: float = 0.0  # alignment and template tracking: trust radius (rad per joint) of a rotation step (0: none)
    step_translation: float = 0.0  # same for the translation step (metres; 0: none)

    def __post_init__(self):
        check_fields(self, positive=("sigma_skin", "sigma_align", "sigma_track", "sigma_shape"))


@dataclass(frozen=True)
class AlignConfig:
    """Initial per-frame alignment: ``iterations`` per coarse-to-fine level (frame 0:
    ``first_frame_factor`` times more), ``yaw_candidates`` for frame 0, ``robust_levels`` (levels of 4
    that treat every scan point as a surface target; several: each is tried and the lowest
    clothing-aware objective kept), ``free_shape`` (per-frame shape), ``predict`` (also start from the
    constant-velocity prediction and the mean pose)."""

    iterations: int = 8
    first_frame_factor: int = 3
    yaw_candidates: int = 12
    robust_levels: tuple = (4,)
    free_shape: bool = True
    predict: bool = True
    initialise: str = "search"  # "search": coverage-scored pose search (initialise.py) for frame 0 and lost frames; "yaw"
    init_tau: float = 0.08  # truncation distance (m) of the coverage score
    init_reverse: float = 0.5  # weight of its body-to-scan mean
    init_points: int = 500  # scan subsample of its scan-to-body mean
    init_yaws: int = 8  # orientation candidates about the up axis
    init_beams: int = 2  # best orientations searched further
    init_angles: tuple = (0.7, 1.4, 2.1)  # coarse rotation angles (rad) per searched joint
    init_steps: tuple = (0.35, 0.175, 0.09)  # refinement steps (rad)
    init_joints: tuple = ("spine03", "upperarm01", "lowerarm01", "upperleg01", "lowerleg01")  # searched, in order
    init_screen: tuple = ("upperarm01", "upperleg01")  # joints searched (coarse angles) for every orientation
    init_refine: int = 2  # search results refined by the alignment (the lowest score is kept)
    segment_after: bool = True  # labels None: segment against the aligned body (False: every point cloth until the template stage)
    segment_inside: bool = True  # labels None: before the first segmentation fit the shape with every point cloth (the
    # conservative start of BUFF: the body inside the scan instead of on the cloth). Default chosen on the development
    # seed 11 (fitting_clothing_raw_dev_s11_norestart{,_inside}.json): loose rest 22.2 -> 16.6 mm, tight 7.4 -> 8.0 mm
    lost_ratio: float = 0.0  # a warm-started frame is searched too when its coverage score exceeds lost_ratio x the previous frame's (0: every frame)
    init_heights: tuple = (1.0,)  # frame 0's pose search also starts from shapes whose rest height is these factors x the
    # scan's up extent (align.height_shape), besides the default start; () = the default start only (the template's
    # height: the alignment then stays within ~15 cm of it, so tall / short subjects fail; scans7b's diagnosis)
    inside_starts: int = 0  # random multi-start shapes of the all-cloth start (segment_inside); 0: a local fit from the
    # aligned shape (32, the former value, collapsed tall subjects to a child-sized body: the smallest body no scan point
    # penetrates wins)
    inside_shrink: float = 0.05  # the all-cloth start may lower the rest height by at most this fraction of the aligned
    # shape's (larger steps are cut back along the line to the aligned shape); >= 1: no guard

    def __post_init__(self):
        check_fields(self, at_least_one=("iterations", "init_yaws", "init_beams", "init_refine"),
                     positive=("init_tau", "inside_shrink"))
        h = self.init_heights
        if not isinstance(h, (tuple, list)) or not all(isinstance(a, (int, float)) and 0.3 <= a <= 3 for a in h):
            raise ValueError(f"AlignConfig.init_heights: expected a tuple of factors in [0.3, 3], got {h!r}")
        if self.initialise not in ("search", "yaw"):
            raise ValueError(f"AlignConfig.initialise: expected 'search' or 'yaw', got {self.initialise!r}")
        for name in ("init_angles", "init_steps"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or not all(isinstance(a, (int, float)) and a > 0 for a in v):
                raise ValueError(f"AlignConfig.{name}: expected a tuple of positive angles, got {v!r}")
        lv = self.robust_levels
        if not isinstance(lv, (tuple, list)) or not lv or not all(isinstance(k, int) and 0 <= k <= 4 for k in lv):
            raise ValueError(f"AlignConfig.robust_levels: expected a non-empty tuple of ints in [0, 4], got {lv!r}")


@dataclass(frozen=True)
class TrackConfig:
    """Pose tracking."""

    iterations: int = 15  # engine iterations per frame and pass
    offset_laplacian: float = 2.0  # Laplacian weight of the free-form offsets

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class FusionConfig:
    """The paper's per-frame scheme (``TemplateConfig.rounds == 0``): ``rounds`` shape / pose
    alternations, ``shape_frames`` frames in the fusion scan (0: all), ``source`` of the fusion
    points (``"points"`` or ``"alignments"``)."""

    rounds: int = 2
    shape_frames: int = 0
    source: str = "points"

    def __post_init__(self):
        check_fields(self, at_least_one=("rounds",))
        if self.source not in ("alignments", "points"):
            raise ValueError(f"FusionConfig.source: expected 'alignments' or 'points', got {self.source!r}")


@dataclass(frozen=True)
class TemplateConfig:
    """Clothed template ``T(z) + D``: ``rounds`` of (shared displacement, re-tracking) after the
    alignment (0: the per-frame scheme); ``shape_rounds`` posed-space shape fits, each followed by
    ``inner`` template rounds; ``sigma`` of scan points against the template; ``normal`` (``D`` a
    non-negative thickness along the rest normals); ``neighbours`` (forward/backward passes);
    ``skin_pull`` and ``lost`` (restart a frame with the skin vertices pulled to the skin points when
    their 90th-percentile gap exceeds ``lost``, in the first rounds); ``skin_faces`` (skin points to
    skin faces only); after the first rounds the pose prior is scaled by ``clip(h / prior_thickness,
    prior_min_scale, 1)`` with ``h`` the median garment thickness (``prior_thickness = 0``: off)."""

    rounds: int = 3
    shape_rounds: int = 2
    inner: int = 2
    sigma: float = 0.01
    normal: bool = True
    neighbours: bool = True
    skin_pull: bool = True
    lost: float = 0.0
    skin_faces: bool = True
    prior_thickness: float = 0.025
    prior_min_scale: float = 0.25

    def __post_init__(self):
        check_fields(self, positive=("sigma",))
        if not 0 < self.prior_min_scale <= 1:
            raise ValueError(f"TemplateConfig.prior_min_scale: expected in (0, 1], got {self.prior_min_scale!r}")


@dataclass(frozen=True)
class JointConfig:
    """Joint solve of the shape with all poses (after the template stage)."""

    iterations: int = 60  # engine iterations (0: no joint solve)
    template: float = 0.3  # weight of the clothed-template term
    skin: float = 3.0  # weight of the skin term
    guard: bool = True  # never worsen a frame: a limb restart must not raise its frame's own objective, and a
    # frame whose own objective the joint solve raised gets its previous pose back (joint.keep_lower_frames)
    shape_only: bool = False  # solve the shape only, every frame's pose kept (joint_sequence_fit(fix_poses=True))
    coverage: float = 0.0  # > 0: a frame whose coverage score (truncation in metres) the joint solve raised gets its
    # previous pose back (joint.keep_covered_frames); 0: off. Both options off by default: on the development seeds
    # 11-13 (fitting_clothing_raw_dev_s111213_joint_{tight,loose}.json, mean of 6 sequences, rest / posed RMS) the
    # full solve gave 11.1 / 17.3 mm, shape_only 14.0 / 18.3 mm, coverage 0.08 11.1 / 18.0 mm (it put back most frames)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class RestartStageConfig:
    """Limb restarts before and after the joint solve: ``gate`` (metres), ``refine`` engine iterations
    per candidate (0: off), ``hops`` (chain roots offered rotation hops).

    Off by default: on the development seed 11 of the raw-scan generator (tight and loose, 4 frames;
    ``experiments/results/fitting_clothing_raw_dev_s11_{guard,norestart}.json``) the restarts accepted
    limb moves that lowered the fit objective and made frames worse, and took about half of the time;
    without them the rest shape and the poses were as good or better at half the CPU time."""

    gate: float = 0.01
    refine: int = 0
    hops: tuple = ("wrist.l", "wrist.r")
    coverage: float = 0.0  # > 0: a restart must not raise its frame's coverage score (truncation, metres; 0: off)

    def __post_init__(self):
        check_fields(self)


@dataclass(frozen=True)
class ClothingConfig:
    """Settings of :class:`~shellfit.fitting.clothing.pipeline.ShapeUnderClothing`, one section per stage.

    Faster counts found on the development motion ``D`` of ``experiments/fit_clothing.py``
    (``track_iterations=8, joint_iterations=20, restart_refine=5, restart_hops=(), template_lost=0.01``:
    ~2x faster there at the same error) lose the pose on the evaluation sequence B0 loose, so the
    defaults stay those of the first engine port."""

    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    terms: TermsConfig = field(default_factory=TermsConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    template: TemplateConfig = field(default_factory=TemplateConfig)
    joint: JointConfig = field(default_factory=JointConfig)
    restart: RestartStageConfig = field(default_factory=RestartStageConfig)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, f.default_factory):
                raise ValueError(f"{f.name}: expected a {f.default_factory.__name__}, got {type(v).__name__}")

    @classmethod
    def from_flat(cls, **flat) -> "ClothingConfig":
        """A configuration from the former flat field names (:data:`FLAT_NAMES`)."""
        return cls().replace_flat(**flat)

    def replace_flat(self, **flat) -> "ClothingConfig":
        """A copy with settings given by their former flat names (:data:`FLAT_NAMES`)."""
        unknown = sorted(set(flat) - set(FLAT_NAMES))
        if unknown:
            raise ValueError(f"config: unknown setting(s) {unknown}; expected names of {sorted(FLAT_NAMES)}")
        sections = {}
        for k, v in flat.items():
            sec, name = FLAT_NAMES[k]
            sections.setdefault(sec, {})[name] = tuple(v) if isinstance(v, list) else v
        return dataclasses.replace(self, **{s: dataclasses.replace(getattr(self, s), **kw) for s, kw in sections.items()})

    def flat(self) -> dict:
        """The settings under their flat names (for result files)."""
        return {k: getattr(getattr(self, s), n) for k, (s, n) in FLAT_NAMES.items()}


#: Flat field name (the names of the former flat configuration) -> (section, field) of :class:`ClothingConfig`:
#: the field's own name, ``SECTION_FIELD`` in the prefixed sections, and three other names.
_SAME_NAME = {
    "sampling": ("points", "skin_points", "seed", "coarse_points"),
    "terms": ("sigma_skin", "sigma_align", "sigma_track", "sigma_shape", "reverse", "pose_prior", "fine_prior",
              "shape_prior", "stiff_factor", "step_rotation", "step_translation", "skin_weight", "temporal_prior",
              "frozen"),
    "align": ("iterations", "first_frame_factor", "yaw_candidates", "robust_levels", "predict", "initialise",
              "init_tau", "init_reverse", "init_points", "init_yaws", "init_beams", "init_angles", "init_steps",
              "init_joints", "init_screen", "init_refine", "lost_ratio",
              "segment_after", "segment_inside", "init_heights", "inside_starts", "inside_shrink"),
    "track": ("offset_laplacian",),
    "fusion": ("rounds", "shape_frames"),
    "template": ("shape_rounds", "prior_thickness", "prior_min_scale"),
}
_PREFIXED = {
    "template": ("rounds", "inner", "sigma", "normal", "neighbours", "skin_pull", "lost", "skin_faces"),
    "joint": ("iterations", "template", "skin", "guard", "shape_only", "coverage"),
    "restart": ("gate", "refine", "hops", "coverage"),
}
FLAT_NAMES = {**{n: (sec, n) for sec, names in _SAME_NAME.items() for n in names},
              **{f"{sec}_{n}": (sec, n) for sec, names in _PREFIXED.items() for n in names},
              "align_free_shape": ("align", "free_shape"), "track_iterations": ("track", "iterations"),
              "fusion": ("fusion", "source")}

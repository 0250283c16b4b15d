"""Object-state canonicalisation with a category prior (paper, "Object State Canonicalization").

:func:`canonicalise` is the entry point, :class:`CanonicalisationConfig` its
settings. For an object whose category has a prior it runs:

1. **Yaw sweep** (paper, Eq. canonical; :mod:`.yaw_sweep`): the object's
   cloud, in the gravity frame around its box centre, is rotated by each of
   ``n_yaws`` yaws over 360 degrees (180 by default, the authors' 2-degree
   steps), normalised by its extents under that yaw into the unit cube, and
   scored by the summed trilinear density of the prior grid, the density
   clipped at the prior mesh's iso level unless ``sweep_score="raw"`` (the
   paper's plain sum; see ``CanonicalisationConfig``). The best yaw puts the
   object in the prior's canonical frame (e.g. +x into the laptop's screen,
   docs/shapes.md); the box is then refit to the cloud under that yaw.
   Rotationally symmetric categories (ball, plant) skip the sweep: their yaw
   is unobservable.
2. **ICP refinement** (:func:`refine_with_icp`, the fit in :mod:`.icp`): the
   prior mesh, scaled to the box and placed at its pose (:mod:`.prior_mesh`),
   is the reference; the cloud is aligned to it by point-to-point ICP
   (``icp_backend``), the correction restricted to a yaw about up plus a
   translation (objects stay ground-parallel). It is accepted only if small
   (authors' code: translation below 15 % of the box diagonal, yaw below 30
   degrees); the box is then refit to the cloud under the corrected yaw,
   which tightens it.
3. **Hypotheses** (ours): with ``n_hypotheses > 1`` (default 4), steps 1-2
   run from each of the sweep's best separated maxima and from the half turn
   of its maximum (``flip_hypothesis``), and the result whose cloud lies
   closest to the prior mesh placed at it wins: where a small part decides
   the yaw (a display's front, a mug's handle) the sweep's runner-up is often
   the right one. The mesh is placed where the hypothesis's ICP aligned it,
   yaw and translation (``score_placement``; the ICP run a second time from
   the refit box): the prior is a mean shape, and an instance's parts sit
   elsewhere in its box than the mean's (a display's panel anywhere from 0.2
   to 0.7 of its depth), so at the box the offset alone can make the half
   turn fit better.
4. **Box hypotheses** (ours): the coarse state's own yaw (from the image
   lines, else the cloud's footprint) and its three quarter turns join the
   hypotheses. A box-like prior (a book) scores nearly every yaw alike, so
   its sweep maxima are noise, while the coarse yaw is right modulo a quarter
   turn; which turn is then decided like any hypothesis, by the mesh
   distance, after
5. **the long-side check** (ours): where the category's mean box has a long
   horizontal side (``shapes.CATEGORIES``: a book's is y, a mouse's x), a
   hypothesis whose refit box is clearly longer along the other axis is
   dropped (unless every one would be). The prior's normalised frame scales
   every box to the unit cube, so the mesh distance cannot see the aspect.
6. **Free space** (ours; :mod:`.free_space`): given the views the cloud came
   from, a hypothesis's score adds how far those views saw past the prior
   mesh placed at it. The cloud-to-mesh distance is one-sided (a partial
   cloud must not be charged for sides not yet seen), so it cannot tell a
   display from the same display turned back to front, whose stand then
   stands where the cameras saw the room behind.
7. **Ambiguity** (ours; ``ambiguity_margin``): when the best-scoring kept
   hypothesis more than ``max_yaw_deg`` from the chosen one (what ICP could
   not join to it; mostly its half turn) scores within ``ambiguity_margin``
   of it, the observations do not tell them apart under the prior, and no
   side is committed to: the result is the coarse state (``fallback:
   "coarse"``), its axes turned by a quarter turn where that puts the box's
   long side where the category's is (step 5).

The steps' public names (``canonical_yaw``, ``sweep_peaks``,
``reference_points``, ``mesh_distance``, ``state_yaw``,
``icp_yaw_translation``) are importable from this module too.

Units: metres, radians, world frame; the prior's grid and mesh live in the
normalised object frame ``[0, 1]^3`` (docs/design.md).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from prenom_warp.base.errors import InputValueError
from prenom_warp.core.mesh import DEFAULT_MESH_THRESHOLD, evenly_spread
from prenom_warp.core.rays import ObjectState
from .free_space import eroded_views, free_space_violations
from .icp import ICP_BACKENDS, icp_yaw_translation, icp_yaw_translation_batch
from .object_state import StateConfig, box_from_points, gravity_rotation, state_yaw, without_isolated, wrap_angle
from .prior_mesh import mesh_distance, reference_points
from .yaw_sweep import canonical_yaw, sweep_peaks

__all__ = [
    "CanonicalisationConfig",
    "CanonicalisationResult",
    "canonicalise",
    "refine_with_icp",
    "refine_with_icp_batch",
    "sweep_density_clip",
    "box_turns",
    "long_axis",
    "category_long_axis",
    # the steps' public names, defined in their own modules and importable from here too
    "canonical_yaw",
    "sweep_peaks",
    "mesh_distance",
    "reference_points",
    "state_yaw",
    "icp_yaw_translation",
]

SWEEP_SCORES = ("clipped", "raw")
SCORE_PLACEMENTS = ("aligned", "box")


@dataclasses.dataclass(frozen=True)
class CanonicalisationConfig:
    """Canonicalisation settings.

    Attributes:
        n_yaws: yaw samples over 360 degrees (authors: 180).
        sweep_score: what each point adds to a yaw's score. "clipped" (the
            default): the prior's density clipped at its mesh's iso level
            (``training["mesh_threshold"]``, else 2.0), so a point counts as
            "inside the prior shape" and no more; "raw": the density itself,
            the paper's Eq. (canonical). Raw densities of a meta-learned grid
            span six orders of magnitude (keyboard: up to 3e6 where the
            median is 11), and a few extreme voxels decide the raw sum: on
            rendered 360-degree clouds of 10 held-out shapes per category,
            the raw sum's maximum left 6 of 10 chairs and 10 of 10 keyboards
            more than 30 degrees off after ICP, the clipped sum's none
            (``benchmarks/eval_canonicalisation.py``).
        n_hypotheses: the sweep's best local maxima, at least
            ``hypothesis_separation_deg`` apart, that are each refit and
            ICP-refined; the one whose cloud lies closest to the prior mesh
            (mean distance of the cloud's points to the mesh placed at it)
            wins. 1: the sweep's maximum alone (the paper). A sweep's
            runner-up is often the right yaw where a small part decides it
            (a display's front vs back, a mug's handle): with 4, 21 instead
            of 41 of 90 held-out displays, mugs and mice ended more than 30
            degrees off (``benchmarks/eval_canonicalisation.py``; 23 instead
            of 43 of 180 over all six categories).
        hypothesis_separation_deg: minimum yaw between two hypotheses (the
            ICP step corrects up to ``max_yaw_deg`` anyway).
        icp: run the ICP refinement.
        icp_backend: "torch", "open3d", "numpy" or "auto": torch on the
            mapper's device when that is CUDA, else open3d if importable,
            else numpy. The torch and numpy backends compute the same 4-DoF
            fit (numpy with a KD tree on the host, torch with all pairwise
            distances on the device: a few kernels per iteration on a GPU);
            open3d fits 6-DoF and projects to a yaw (:mod:`.icp`).
        icp_iterations: maximum ICP iterations.
        icp_max_points: ICP fits a seeded random subset of at most this many
            cloud points (0: all). Three unknowns need far fewer points than
            a fused cloud's thousands, while the numpy ICP's time grows with
            them, and every hypothesis of every canonicalisation (re-checks
            included) runs one (``benchmarks/eval_canonicalisation.py``
            measures the accuracy at this setting).
        icp_max_distance: correspondences farther than this fraction of the
            box diagonal are ignored (cloud parts the prior lacks).
        max_translation: accept the correction only if the box centre moves
            less than this fraction of the box diagonal (authors: 0.15).
        max_yaw_deg: accept the correction only if the yaw changes less than
            this (authors: 30 degrees).
        n_reference_points: points sampled on the prior mesh.
        seed: seed of the reference sampling.
        recheck_every_deg: the online mapper sweeps the yaw again each time
            an object's viewpoint range has grown by this many degrees since
            its last canonicalisation (0: never; the paper canonicalises
            once). A sweep over a partial cloud can pick the wrong yaw: the
            Cube Diorama mug seen over its first 60 degrees scores its handle
            a quarter turn off, and over 150 degrees it is found
            (docs/mapping.md, "Re-checking the canonical yaw").
        recheck_until_deg: no re-check after a canonicalisation that had
            this much viewpoint range.
        box_hypotheses: add the coarse state's yaw and its three quarter
            turns to the sweep's hypotheses (step 4 of the module docstring;
            needs ``n_hypotheses > 1`` and the prior mesh).
        long_side_ratio: the long-side check (step 5): a category's mean box
            has a long horizontal side when its x / y ratio (or y / x) is at
            least this, and a hypothesis's refit box is "clearly longer along
            the other axis" at this ratio too. 0 turns the check off.
        free_space_weight: (0.25: a mean shape's thick display panel stands
            in seen space at either side of a thin one; weighted 1, the
            aligned scores turned the demo's second display back to front in
            3 of 4 ad hoc renders, docs/mapping.md.) With views given to
            :func:`canonicalise`, each
            hypothesis is scored by its cloud-to-mesh distance plus this times
            its free-space violation (:func:`.free_space.free_space_violation`, metres):
            how far the views saw past the prior mesh placed at it. The
            one-sided distance does not charge a mesh for parts where the
            cloud has nothing, so a display turned back to front (its stand
            in front of the screen, where the cameras saw the room behind)
            scores about as well as the right yaw; the violation charges
            it. 0 turns it off.
        free_space_margin: metres a view must see past a mesh point before
            it counts (depth noise, and the prior's mean shape differing
            from the instance's).
        free_space_cap: metres; a point's violation is clipped here, so the
            few mesh points that project onto a silhouette's far background
            do not outweigh the rest.
        free_space_views: at most this many views, evenly spread over those
            given.
        free_space_window: odd pixel width of the depth neighbourhood whose
            minimum a point is compared with (1: its pixel alone).
        score_placement: where a hypothesis's prior mesh is placed to be
            scored (mesh distance and free space). "aligned" (the default):
            where its accepted ICP put it, yaw and translation, the box's
            size kept (the box before the ICP refit when the ICP was
            rejected or off); "box": at the box refit to the cloud. The
            prior mesh is a category's mean shape, and an instance's parts
            sit elsewhere in its box (a display's panel anywhere from 0.2 to
            0.7 of the box's depth): at the box, the offset costs the right
            yaw as much as a half turn does, while the ICP's translation
            moves the prior's main part onto the cloud's and leaves the
            parts that break the symmetry (a display's neck, its tilt) to
            decide. The ICP runs a second time from the refit box for this
            (the first starts from a sweep peak up to 15 degrees off). On the
            10 held-out displays, 2 view arcs (seed 1), 7 of 20 ended turned
            back to front with the box placement (and free space weighted 1),
            none with the aligned one (``benchmarks/eval_canonicalisation.py``;
            docs/mapping.md).
        flip_hypothesis: the half turn of the sweep's maximum joins the
            hypotheses (unless one lies within ``max_yaw_deg`` of it), so
            that the ambiguity check below always sees the other side.
        ambiguity_margin: the chosen hypothesis must score at least this
            fraction better than every kept hypothesis more than
            ``max_yaw_deg`` from it (what the ICP step could not join to
            it): ``(runner_up - best) / best >= ambiguity_margin``, scores as
            above. Otherwise the observations do not tell the two apart
            under the prior, and the result is the coarse state, unchanged
            (``fallback: "coarse"``): the yaw from the image lines or the
            cloud's footprint, the box fitted to the cloud at it; no side is
            committed to. 0 turns the check off. 0.02 (and the free-space
            weight 0.25) were chosen on fresh procedural shapes (8 each of
            display, mug, mouse and book, seed 0, arcs of 360 and 90 degrees;
            each hypothesis's recorded mesh distance and free space
            recombined at each weight and margin, the alignment of the first
            ICP alone: no result more than 30 degrees off, 2 of 64 fallbacks,
            both books; results/cpu/eval_canonicalisation_aligned/choose) and
            reported on the held-out test shapes (docs/mapping.md).
    """

    n_yaws: int = 180
    sweep_score: str = "clipped"
    n_hypotheses: int = 4
    hypothesis_separation_deg: float = 30.0
    icp: bool = True
    icp_backend: str = "auto"
    icp_iterations: int = 50
    icp_max_points: int = 2000
    icp_max_distance: float = 0.1
    max_translation: float = 0.15
    max_yaw_deg: float = 30.0
    n_reference_points: int = 5000
    seed: int = 0
    recheck_every_deg: float = 45.0
    recheck_until_deg: float = 180.0
    box_hypotheses: bool = True
    long_side_ratio: float = 1.15
    free_space_weight: float = 0.25
    free_space_margin: float = 0.01
    free_space_cap: float = 0.05
    free_space_views: int = 16
    free_space_window: int = 5
    score_placement: str = "aligned"
    flip_hypothesis: bool = True
    ambiguity_margin: float = 0.02

    def __post_init__(self):
        if isinstance(self.n_yaws, bool) or not isinstance(self.n_yaws, int) or self.n_yaws < 1:
            raise InputValueError(f"canonicalisation.n_yaws: expected an integer >= 1, got {self.n_yaws!r}")
        if self.sweep_score not in SWEEP_SCORES:
            raise InputValueError(f"canonicalisation.sweep_score: expected one of {SWEEP_SCORES}, got {self.sweep_score!r}")
        if isinstance(self.n_hypotheses, bool) or not isinstance(self.n_hypotheses, int) or self.n_hypotheses < 1:
            raise InputValueError(f"canonicalisation.n_hypotheses: expected an integer >= 1, got {self.n_hypotheses!r}")
        sep = self.hypothesis_separation_deg
        if isinstance(sep, bool) or not isinstance(sep, (int, float)) or not 0.0 < sep <= 180.0:
            raise InputValueError(f"canonicalisation.hypothesis_separation_deg: expected degrees in (0, 180], got {sep!r}")
        if isinstance(self.icp_max_points, bool) or not isinstance(self.icp_max_points, int) or self.icp_max_points < 0:
            raise InputValueError(f"canonicalisation.icp_max_points: expected an integer >= 0, got {self.icp_max_points!r}")
        if self.icp_backend not in ICP_BACKENDS:
            raise InputValueError(f"canonicalisation.icp_backend: expected one of {ICP_BACKENDS}, got {self.icp_backend!r}")
        for name in ("icp_max_distance", "max_translation", "max_yaw_deg"):
            if not getattr(self, name) > 0:
                raise InputValueError(f"canonicalisation.{name}: expected a positive number")
        if not isinstance(self.box_hypotheses, bool):
            raise InputValueError(f"canonicalisation.box_hypotheses: expected true or false, got {self.box_hypotheses!r}")
        ratio = self.long_side_ratio
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not (ratio == 0 or ratio > 1.0):
            raise InputValueError(f"canonicalisation.long_side_ratio: expected 0 (off) or a ratio > 1, got {ratio!r}")
        for name in ("free_space_weight", "free_space_margin", "free_space_cap"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and value >= 0):
                raise InputValueError(f"canonicalisation.{name}: expected a number >= 0, got {value!r}")
        if not self.free_space_cap > 0:
            raise InputValueError(f"canonicalisation.free_space_cap: expected metres > 0, got {self.free_space_cap!r}")
        views = self.free_space_views
        if isinstance(views, bool) or not isinstance(views, int) or views < 1:
            raise InputValueError(f"canonicalisation.free_space_views: expected an integer >= 1, got {views!r}")
        window = self.free_space_window
        if isinstance(window, bool) or not isinstance(window, int) or window < 1 or window % 2 == 0:
            raise InputValueError(f"canonicalisation.free_space_window: expected an odd integer >= 1, got {window!r}")
        if self.score_placement not in SCORE_PLACEMENTS:
            raise InputValueError(f"canonicalisation.score_placement: expected one of {SCORE_PLACEMENTS}, got {self.score_placement!r}")
        if not isinstance(self.flip_hypothesis, bool):
            raise InputValueError(f"canonicalisation.flip_hypothesis: expected true or false, got {self.flip_hypothesis!r}")
        margin = self.ambiguity_margin
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not (np.isfinite(margin) and margin >= 0):
            raise InputValueError(f"canonicalisation.ambiguity_margin: expected a fraction >= 0, got {margin!r}")
        for name in ("recheck_every_deg", "recheck_until_deg"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 360.0:
                raise InputValueError(f"canonicalisation.{name}: expected degrees in [0, 360], got {value!r}")


@dataclasses.dataclass
class CanonicalisationResult:
    """The canonicalised state and what each step did.

    Attributes:
        state: the final ObjectState.
        yaw_search: whether the sweep ran (False for symmetric categories).
        sweep_yaw_deg: the object's yaw after the sweep (degrees about up).
        yaw_deg: the final yaw (after an accepted ICP correction).
        scores: (n_yaws,) sweep scores (empty when skipped).
        icp: "accepted", "rejected", "skipped" (disabled or too few points).
        icp_yaw_deg, icp_translation: the ICP correction (accepted or not).
        icp_fitness: fraction of cloud points with a correspondence at the end.
        sweep_density_clip: the density each point could add to a sweep
            score (None: the raw sum, or no sweep).
        hypotheses: one dict per yaw hypothesis tried (``source``: "sweep"
            or "box", ``sweep_yaw_deg``, ``yaw_deg``, ``icp``, ``box_size_m``,
            ``long_side``: "ok" or "conflict", ``mesh_distance_m`` and
            ``free_space_m`` (None without views): None for a dropped
            conflict; ``score_m``: what chose), the chosen one first, the
            dropped ones last; empty when only one was tried.
        margin: ``(runner_up - best) / best`` of the hypothesis scores, the
            runner-up the best-scoring kept hypothesis more than
            ``max_yaw_deg`` from the best (None: no such hypothesis, or one
            hypothesis alone).
        runner_up_yaw_deg: that runner-up's yaw (None without one).
        fallback: None, or "coarse" when the margin was below
            ``config.ambiguity_margin``: ``state`` is then the coarse state
            given to :func:`canonicalise`, ``yaw_deg`` its yaw.
        aligned_state: where the accepted ICP placed the prior mesh (the
            box's size, the ICP's yaw and translation), the placement that
            ``score_placement: "aligned"`` scores; None when no ICP was
            accepted. Not in :meth:`info`.
    """

    state: ObjectState
    yaw_search: bool
    sweep_yaw_deg: float
    yaw_deg: float
    scores: np.ndarray
    icp: str = "skipped"
    icp_yaw_deg: float = 0.0
    icp_translation: float = 0.0
    icp_fitness: float = 0.0
    sweep_density_clip: Optional[float] = None
    hypotheses: list = dataclasses.field(default_factory=list)
    margin: Optional[float] = None
    runner_up_yaw_deg: Optional[float] = None
    fallback: Optional[str] = None
    aligned_state: Optional[ObjectState] = None

    def info(self) -> dict:
        """JSON-safe summary (no arrays)."""
        return dict(
            yaw_search=self.yaw_search,
            sweep_yaw_deg=self.sweep_yaw_deg,
            yaw_deg=self.yaw_deg,
            icp=self.icp,
            icp_yaw_deg=self.icp_yaw_deg,
            icp_translation_m=self.icp_translation,
            icp_fitness=self.icp_fitness,
            sweep_density_clip=self.sweep_density_clip,
            hypotheses=[dict(h) for h in self.hypotheses],
            margin=self.margin,
            runner_up_yaw_deg=self.runner_up_yaw_deg,
            fallback=self.fallback,
        )


def sweep_density_clip(prior, config: CanonicalisationConfig):
    """The density each point may add to the sweep score: the prior mesh's iso level ("clipped"), or None ("raw")."""
    if config.sweep_score == "raw":
        return None
    training = getattr(prior, "training", None) or {}
    threshold = training.get("mesh_threshold") if isinstance(training, dict) else None
    return float(threshold) if threshold is not None and float(threshold) > 0 else DEFAULT_MESH_THRESHOLD


def _box_at(points: np.ndarray, box_points: np.ndarray, yaw: float, state_config: StateConfig) -> ObjectState:
    """box_from_points(points, yaw), fitted to ``box_points`` (``points`` less its isolated points,
    found once by the caller); the plain call where too few points are left for that (its own error
    then names them)."""
    if len(box_points) < 4:
        return box_from_points(points, yaw, state_config)
    return box_from_points(box_points, yaw, state_config, isolated_removed=True)


def refine_with_icp(
    points: np.ndarray,
    state: ObjectState,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    config: CanonicalisationConfig = CanonicalisationConfig(),
    state_config: StateConfig = StateConfig(),
    device=None,
) -> tuple[ObjectState, dict]:
    """Align the cloud to the prior mesh placed at ``state``; apply the correction if small.

    ``device``: where the torch ICP backend runs (and what "auto" picks by).

    Returns:
        (state, info) with info ``icp`` ("accepted" / "rejected"),
        ``icp_yaw_deg``, ``icp_translation`` (metres, of the box centre),
        ``icp_fitness`` and ``aligned_state``: the input box moved by the
        ICP's correction, yaw and translation (the state returned keeps the
        yaw only, its box refit to the cloud).
    """
    return refine_with_icp_batch(points, [state], mesh_vertices, mesh_faces, config, state_config, device)[0]


def refine_with_icp_batch(
    points: np.ndarray,
    states: list,
    mesh_vertices: np.ndarray,
    mesh_faces: np.ndarray,
    config: CanonicalisationConfig = CanonicalisationConfig(),
    state_config: StateConfig = StateConfig(),
    device=None,
    box_points: Optional[np.ndarray] = None,
) -> list:
    """:func:`refine_with_icp` for each of ``states`` (the same results), the ICPs run together
    (:func:`.icp.icp_yaw_translation_batch`). Returns [(state, info)] in the order of ``states``.

    ``box_points``: ``without_isolated(points, state_config)`` if the caller has it (the
    refined boxes are fitted to it; computed here otherwise)."""
    R_wg = gravity_rotation(state_config.up)
    diagonals = [float(np.linalg.norm(state.size)) for state in states]
    references = [reference_points(mesh_vertices, mesh_faces, state, config.n_reference_points, config.seed) for state in states]
    fits = icp_yaw_translation_batch(
        np.asarray(points, dtype=np.float64), references, R_wg, [config.icp_max_distance * d for d in diagonals],
        config.icp_iterations, config.icp_backend, config.icp_max_points, config.seed, device,
    )
    refined = []
    for state, diagonal, (T, fitness) in zip(states, diagonals, fits):
        # The cloud moved by T fits the reference, so the object sits at T^-1 of the box.
        T_new = np.linalg.inv(T) @ state.T_world_object
        translation = float(np.linalg.norm(T_new[:3, 3] - state.T_world_object[:3, 3]))
        yaw_change = wrap_angle(state_yaw(ObjectState(T_new, state.size), R_wg) - state_yaw(state, R_wg))
        info = dict(icp_yaw_deg=float(np.degrees(yaw_change)), icp_translation=translation, icp_fitness=fitness,
                    aligned_state=ObjectState(T_new, np.array(state.size, dtype=np.float64)))
        if translation > config.max_translation * diagonal or abs(np.degrees(yaw_change)) > config.max_yaw_deg:
            refined.append((state, dict(info, icp="rejected")))
        else:
            if box_points is None:  # once, and only if some correction is accepted
                box_points = without_isolated(points, state_config)
            box = _box_at(points, box_points, state_yaw(state, R_wg) + yaw_change, state_config)
            refined.append((box, dict(info, icp="accepted")))
    return refined


def canonicalise(
    points: np.ndarray,
    state: ObjectState,
    prior,
    config: CanonicalisationConfig = CanonicalisationConfig(),
    state_config: StateConfig = StateConfig(),
    device=None,
    views=None,
) -> CanonicalisationResult:
    """Canonicalise a coarse state with a prior (yaw sweep unless symmetric, then ICP).

    With ``config.n_hypotheses > 1`` the sweep's best separated maxima are
    each refit and refined, and the one closest to the prior mesh is
    returned (its ``hypotheses`` list what was tried); with ``views``, "closest"
    adds ``config.free_space_weight`` times the hypothesis's free-space
    violation (:func:`.free_space.free_space_violation`).

    Args:
        points: (n_points, 3) the object's fused world cloud.
        state: the coarse state (its centre seeds the sweep; its yaw is kept
            for symmetric categories).
        prior: anything with ``density_grid`` ((R, R, R) float32),
            ``mesh_vertices`` ((V, 3) in [0, 1]^3), ``mesh_faces`` and
            ``symmetric`` (priors.CategoryPrior); its ``training["mesh_threshold"]``
            if any sets the sweep's density clip.
        device: torch device of the sweep (and of the torch ICP backend).
        views: None, or the RGB-D views the cloud came from (objects with
            ``depth``, ``intrinsics``, ``T_world_camera``: a mapper's keyframe
            ``TrainingView``); at most ``config.free_space_views`` are used.
    """
    R_wg = gravity_rotation(state_config.up)
    vertices = getattr(prior, "mesh_vertices", None)
    has_mesh = vertices is not None and len(vertices) > 0 and len(points) >= 10
    yaws, sources, scores, clip = _yaw_hypotheses(points, state, prior, config, R_wg, device, has_mesh)
    searched = not prior.symmetric
    # Once for every hypothesis's boxes; without a search only an accepted ICP needs it (computed there).
    box_points = without_isolated(points, state_config) if searched else None
    candidates = [
        CanonicalisationResult(_box_at(points, box_points, yaw, state_config) if searched else state, searched,
                               float(np.degrees(yaw)), float(np.degrees(yaw)), scores, sweep_density_clip=clip)
        for yaw in yaws
    ]
    if config.icp and has_mesh:  # every hypothesis's ICP in one batched loop
        refined = refine_with_icp_batch(points, [c.state for c in candidates], vertices, prior.mesh_faces, config, state_config, device,
                                        box_points)
        for result, (refined_state, info) in zip(candidates, refined):
            result.state, result.icp = refined_state, info["icp"]
            result.icp_yaw_deg, result.icp_translation, result.icp_fitness = info["icp_yaw_deg"], info["icp_translation"], info["icp_fitness"]
            if result.icp == "accepted":
                result.yaw_deg = float(np.degrees(state_yaw(result.state, R_wg)))
                result.aligned_state = info["aligned_state"]
        accepted = [c for c in candidates if c.icp == "accepted"]
        if config.score_placement == "aligned" and len(candidates) > 1 and accepted:
            # Aligned again from the refit box: the first ICP started from a sweep peak up to half the
            # hypothesis separation off and from the box at that yaw, and stops short of the alignment
            # the scores compare (its translation within a box refit at a yaw 10-30 degrees away).
            again = refine_with_icp_batch(points, [c.state for c in accepted], vertices, prior.mesh_faces, config, state_config,
                                          device, box_points)
            for result, (_, info) in zip(accepted, again):
                if info["icp"] == "accepted":
                    result.aligned_state = info["aligned_state"]
    if len(candidates) == 1:
        return candidates[0]
    return _choose(candidates, sources, points, prior, config, device, views, state, state_config, R_wg)


def _yaw_hypotheses(points, state: ObjectState, prior, config: CanonicalisationConfig, R_wg: np.ndarray, device,
                    has_mesh: bool) -> tuple[list, list, np.ndarray, Optional[float]]:
    """The yaws (radians) to refit and refine, each one's source ("state", "sweep" or "box"), the sweep's
    scores and its density clip (steps 1, 3 and 4 of the module docstring)."""
    if prior.symmetric:
        return [state_yaw(state, R_wg)], ["state"], np.zeros(0), None
    clip = sweep_density_clip(prior, config)
    yaw, scores, angles = canonical_yaw(points, prior.density_grid, state.T_world_object[:3, 3], R_wg, config.n_yaws, device,
                                        density_clip=clip)
    yaws, sources = [yaw], ["sweep"]
    if config.n_hypotheses > 1 and has_mesh:  # choosing between hypotheses needs the prior mesh
        yaws = sweep_peaks(scores, angles, config.n_hypotheses, config.hypothesis_separation_deg) or [yaw]
        sources = ["sweep"] * len(yaws)
        if config.box_hypotheses:
            for yaw in box_turns(state_yaw(state, R_wg)):
                # Within half a sweep step counts as the same yaw (refit and ICP would repeat the work).
                if all(abs(wrap_angle(yaw - other)) > np.pi / config.n_yaws for other in yaws):
                    yaws.append(yaw)
                    sources.append("box")
        flip = wrap_angle(yaws[0] + np.pi)
        # A hypothesis within what the ICP step corrects stands for the half turn already.
        if config.flip_hypothesis and all(abs(wrap_angle(flip - other)) > np.radians(config.max_yaw_deg) for other in yaws):
            yaws.append(flip)
            sources.append("flip")
    return yaws, sources, scores, clip


def _choose(candidates: list, sources: list, points: np.ndarray, prior, config: CanonicalisationConfig, device,
            views, coarse: ObjectState, state_config: StateConfig, R_wg: np.ndarray) -> CanonicalisationResult:
    """The candidate whose cloud lies closest to the prior mesh placed at it (plus its free-space
    violation with ``views``), among those the long-side check keeps (steps 5-7); its
    ``hypotheses`` record every candidate, the chosen first, the dropped last. Where the runner-up
    more than ``max_yaw_deg`` away scores within ``ambiguity_margin`` of it, the coarse state
    instead (step 7)."""
    vertices, faces = prior.mesh_vertices, prior.mesh_faces
    category_axis = category_long_axis(getattr(prior, "category", None), config.long_side_ratio)
    conflicts = [category_axis is not None and long_axis(c.state.size, config.long_side_ratio) not in (None, category_axis)
                 for c in candidates]
    if all(conflicts):  # the check drops hypotheses, never all of them
        conflicts = [False] * len(candidates)
    kept = [i for i, conflict in enumerate(conflicts) if not conflict]
    placed = {i: _scored_state(candidates[i], config) for i in kept}
    distances, free_space = {}, {}
    used_views = []
    if views is not None and config.free_space_weight > 0:
        used_views = eroded_views(evenly_spread(list(views), config.free_space_views), config.free_space_window, device)
    for i in kept:
        distances[i] = mesh_distance(points, placed[i], vertices, faces, config.n_reference_points, config.seed)
    if used_views:  # every kept hypothesis's placed mesh against the views in one pass per view
        references = [reference_points(vertices, faces, placed[i], config.n_reference_points, config.seed) for i in kept]
        violations = free_space_violations(references, used_views, config.free_space_margin, config.free_space_cap, device,
                                           config.free_space_window)
        free_space = dict(zip(kept, violations))
    scores = {i: distances[i] + config.free_space_weight * free_space.get(i, 0.0) for i in kept}
    order = sorted(kept, key=lambda i: scores[i])  # stable: ties keep the sweep's order
    best = candidates[order[0]]
    hypotheses = [
        dict(source=sources[i], sweep_yaw_deg=candidates[i].sweep_yaw_deg, yaw_deg=candidates[i].yaw_deg, icp=candidates[i].icp,
             box_size_m=[float(v) for v in candidates[i].state.size], long_side="conflict" if conflicts[i] else "ok",
             mesh_distance_m=distances.get(i), free_space_m=free_space.get(i), score_m=scores.get(i))
        for i in order + [i for i in range(len(candidates)) if conflicts[i]]
    ]
    # The runner-up: the best of the kept hypotheses the ICP step could not have joined to the best.
    others = [i for i in order[1:] if abs(wrap_angle(np.radians(candidates[i].yaw_deg - best.yaw_deg))) > np.radians(config.max_yaw_deg)]
    margin = runner_up = None
    if others:
        runner_up = candidates[others[0]].yaw_deg
        margin = float((scores[others[0]] - scores[order[0]]) / max(scores[order[0]], 1e-12))
    if margin is not None and margin < config.ambiguity_margin:
        state = _coarse_fallback(points, coarse, category_axis, config, state_config, R_wg)
        yaw = float(np.degrees(state_yaw(state, R_wg)))
        return CanonicalisationResult(state, best.yaw_search, best.sweep_yaw_deg, yaw, best.scores,
                                      sweep_density_clip=best.sweep_density_clip, hypotheses=hypotheses, margin=margin,
                                      runner_up_yaw_deg=runner_up, fallback="coarse")
    best.hypotheses, best.margin, best.runner_up_yaw_deg = hypotheses, margin, runner_up
    return best


def _coarse_fallback(points: np.ndarray, coarse: ObjectState, category_axis: Optional[int], config: CanonicalisationConfig,
                     state_config: StateConfig, R_wg: np.ndarray) -> ObjectState:
    """The coarse state, its box's axes turned by the fewest quarter turns that put its long side where the
    category's is (the long-side check, an observation of the box's aspect; the coarse yaw is only known
    modulo a quarter turn); the coarse state itself where the category or the box has no long side."""
    if category_axis is None or long_axis(coarse.size, config.long_side_ratio) in (None, category_axis):
        return coarse
    # A quarter turn swaps the box's horizontal axes; the box is refit to the cloud there (same extents).
    return box_from_points(points, state_yaw(coarse, R_wg) + np.pi / 2.0, state_config)


def _scored_state(candidate: CanonicalisationResult, config: CanonicalisationConfig) -> ObjectState:
    """Where a hypothesis's prior mesh is placed to be scored (``config.score_placement``)."""
    if config.score_placement == "aligned" and candidate.aligned_state is not None:
        return candidate.aligned_state
    return candidate.state


def box_turns(yaw: float) -> list:
    """``yaw`` (radians) and its three quarter turns, wrapped to [-pi, pi)."""
    return [wrap_angle(yaw + k * np.pi / 2.0) for k in range(4)]


def long_axis(size, ratio: float) -> Optional[int]:
    """0 when a box's x extent is at least ``ratio`` times its y extent, 1 for the converse, None otherwise (or ratio 0)."""
    if not ratio:
        return None
    sx, sy = float(size[0]), float(size[1])
    if sx >= ratio * sy:
        return 0
    if sy >= ratio * sx:
        return 1
    return None


def category_long_axis(category, ratio: float) -> Optional[int]:
    """The long horizontal axis (0: x, 1: y) of a known category's mean box (``shapes.CATEGORIES``), else None."""
    from prenom_warp.data.shapes import CATEGORIES

    spec = CATEGORIES.get(category) if isinstance(category, str) else None
    return None if spec is None else long_axis(spec.mean_size, ratio)

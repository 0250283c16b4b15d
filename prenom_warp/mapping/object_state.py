"""Coarse 9-DoF object state (paper, "Coarse Object State Estimation").

Objects are assumed parallel to the ground: the object's z axis is the world
up axis (``+z`` by default, docs/design.md), so the pose reduces to a
position and a yaw about up. The yaw aligns image line segments (OpenCV's
line segment detector) with the edges of the object's box, as in RO-MAP:

- per keyframe, the segments near the object's mask are kept, each anchored
  at a 3D point (its midpoint back-projected at the object's depth there);
- for a candidate yaw, the box axes x, y and up are projected *at each
  anchor* (the image direction of a 3D direction depends on where it is);
  a segment scores ``length * (1 - error / threshold)`` for the axis whose
  image direction it matches best, when the angle error is below the
  threshold (an up-axis match scores too, so vertical edges are not forced
  onto x or y);
- the yaw with the highest score summed over the keyframes wins. A box is
  unchanged by a quarter turn, so yaws are searched in [-45, 45) degrees;
  objects with a prior get their canonical yaw from the canonicalisation.

Without enough line support (textureless or round objects: no segment
agrees with a box), the principal axis of the cloud seen from above is used
when the cloud is elongated enough (RO-MAP's fallback; it follows a mug's
handle), else the yaw of the smallest footprint (minimum-area box). The size is the cloud's extents in the yawed frame and the position
the centre of those extents (``fusion.fit_box``).

Conventions: metres, radians, ``T_world_camera`` camera-to-world with OpenCV
axes; pixel boxes and segments in image coordinates (docs/design.md).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np

from prenom_warp.data.datasets.fusion import fit_box, remove_isolated
from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics
from prenom_warp.core.rays import ObjectState

__all__ = [
    "StateConfig",
    "LineObservation",
    "gravity_rotation",
    "yaw_rotation",
    "state_yaw",
    "wrap_angle",
    "detect_lines",
    "object_lines",
    "line_yaw_scores",
    "footprint_yaw",
    "principal_yaw",
    "estimate_yaw",
    "box_from_points",
    "without_isolated",
    "snap_to_support",
    "coarse_state",
]


@dataclasses.dataclass(frozen=True)
class StateConfig:
    """Coarse-state settings.

    Attributes:
        up: the world up axis (objects stand on a plane perpendicular to it).
        yaw_step_deg: resolution of the line-based yaw search.
        line_threshold_deg: a segment counts for an axis whose image
            direction is within this angle (RO-MAP: 5 degrees).
        min_line_length: pixels; shorter segments are noise or texture.
        line_mask_margin: pixels; a segment belongs to the object when most of
            it lies within this distance of the object's mask (its outline
            edges lie on the mask border).
        min_line_support: fraction of a segment's samples that must lie in
            the dilated mask.
        min_line_score: total score (pixels of matched segments) below which
            the footprint fallback is used.
        min_line_contrast: the best yaw's score over the median score below
            which the footprint fallback is used: on a box the segments agree
            on one yaw (ratio 10-18 on the room's laptop and book), on round
            objects they spread over all yaws (1.2-1.4 on the cup and plant).
        extent_tail: fraction of points left out at each end of each axis
            for the extents (0: rendered depth; 0.001-0.01 for sensor depth).
        min_pca_ratio: the principal-axis fallback needs the larger
            horizontal variance to exceed the smaller by this factor. RO-MAP
            uses 1.21 on sparse map points; dense surface clouds of round
            objects are less elongated (the room's cup with its handle: 1.16,
            principal axis 1.6 degrees off the handle), hence 1.1.
        isolated_radius: metres; points with fewer than 3 neighbours within
            it are dropped before the extents (flying pixels).
        noisy_extent_tail, noisy_support_margin: where the object's support
            margin (3 sigma of its plane points' distances,
            ``Track.support``) exceeds ``noisy_support_margin`` metres, the
            depth is noisy and the extents leave ``noisy_extent_tail`` of the
            points out at each end (at least ``extent_tail``). Chosen on
            structured-light scenes (benchmarks/eval_association.py, seeds
            1-4): 0.01 halves the extent error there; clean depth keeps 0.
        support_snap: metres; a box whose bottom is within the support's
            margin above the support plane (its lowest points were cut as
            support) or within this below it (depth noise) reaches down to,
            or up to, the plane.
    """

    up: tuple = (0.0, 0.0, 1.0)
    yaw_step_deg: float = 0.5
    line_threshold_deg: float = 5.0
    min_line_length: float = 15.0
    line_mask_margin: int = 3
    min_line_support: float = 0.8
    min_line_score: float = 200.0
    min_line_contrast: float = 2.0
    extent_tail: float = 0.0
    min_pca_ratio: float = 1.1
    isolated_radius: float = 0.015
    support_snap: float = 0.01
    noisy_extent_tail: float = 0.01
    noisy_support_margin: float = 0.006

    def __post_init__(self):
        up = np.asarray(self.up, dtype=np.float64)
        if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) < 1e-9:
            raise InputValueError(f"state.up: expected a non-zero 3-vector, got {self.up!r}")
        object.__setattr__(self, "up", tuple(float(x) for x in up / np.linalg.norm(up)))
        if not 0 < self.yaw_step_deg <= 45 or not 0 < self.line_threshold_deg < 45:
            raise InputValueError("state.yaw_step_deg must be in (0, 45] and line_threshold_deg in (0, 45)")
        if not 0.0 <= self.extent_tail < 0.5 or not 0.0 <= self.min_line_support <= 1.0:
            raise InputValueError("state.extent_tail must be in [0, 0.5) and min_line_support in [0, 1]")
        if not 0.0 <= self.noisy_extent_tail < 0.5 or not self.noisy_support_margin >= 0:
            raise InputValueError("state.noisy_extent_tail must be in [0, 0.5) and noisy_support_margin >= 0")
        if not self.support_snap >= 0:
            raise InputValueError(f"state.support_snap: expected metres >= 0, got {self.support_snap!r}")


def gravity_rotation(up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 3) rotation R_world_gravity whose third column is ``up``.

    For up = +z it is the identity; otherwise the smallest rotation taking
    +z to ``up`` (a yaw of 0 then means the image of world x under it).
    """
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ up)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])  # half turn about x
    v = np.cross(z, up)
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)  # Rodrigues, axis z x up


def yaw_rotation(yaw: float, R_world_gravity: Optional[np.ndarray] = None) -> np.ndarray:
    """(3, 3) object-to-world rotation of a ground-parallel object: ``R_world_gravity @ Rz(yaw)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Rz if R_world_gravity is None else R_world_gravity @ Rz


def state_yaw(state: ObjectState, R_world_gravity: np.ndarray) -> float:
    """Yaw (radians) of a ground-parallel state's x axis about up."""
    x = R_world_gravity.T @ state.T_world_object[:3, 0]
    return float(np.arctan2(x[1], x[0]))


def wrap_angle(angle: float) -> float:
    """``angle`` (radians) wrapped to [-pi, pi)."""
    return float(np.mod(angle + np.pi, 2.0 * np.pi) - np.pi)


# --------------------------------------------------------------------------- line segments


def detect_lines(rgb: np.ndarray) -> np.ndarray:
    """Line segments of an image (OpenCV's LSD on the grey image).

    Args:
        rgb: (H, W, 3) float32 in [0, 1].

    Returns:
        (n_lines, 4) float64 ``x1, y1, x2, y2`` pixels.
    """
    import cv2

    grey = cv2.cvtColor(np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    lines = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD).detect(grey)[0]
    if lines is None:
        return np.zeros((0, 4))
    return lines.reshape(-1, 4).astype(np.float64)


@dataclasses.dataclass
class LineObservation:
    """The segments of one object in one keyframe.

    Attributes:
        anchors: (n_lines, 3) camera-frame metres, each segment's midpoint
            back-projected at the object's depth.
        angles: (n_lines,) radians, image direction of each segment (mod pi).
        lengths: (n_lines,) pixels.
        R_camera_world: (3, 3) the keyframe's world-to-camera rotation.
        fx, fy: the keyframe's focal lengths in pixels.
    """

    anchors: np.ndarray
    angles: np.ndarray
    lengths: np.ndarray
    R_camera_world: np.ndarray
    fx: float
    fy: float

    def __len__(self) -> int:
        return len(self.angles)


def object_lines(
    lines: np.ndarray,
    object_mask: np.ndarray,
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_camera: np.ndarray,
    config: StateConfig = StateConfig(),
) -> LineObservation:
    """The segments of ``lines`` that lie on one object (its mask dilated by the margin).

    Args:
        lines: (n_lines, 4) from :func:`detect_lines`.
        object_mask: (H, W) bool, the object's pixels in this frame.
        depth: (H, W) camera-z metres, 0 = invalid.
    """
    import cv2

    r = int(config.line_mask_margin)
    dilated = cv2.dilate(object_mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    h, w = object_mask.shape
    p0, p1 = lines[:, :2], lines[:, 2:]
    lengths = np.linalg.norm(p1 - p0, axis=1)
    keep = lengths >= config.min_line_length
    p0, p1, lengths = p0[keep], p1[keep], lengths[keep]
    # Sample each segment at 9 points; round to pixels inside the image.
    s = np.linspace(0.0, 1.0, 9)
    samples = p0[:, None, :] + s[None, :, None] * (p1 - p0)[:, None, :]
    cols = np.clip(np.round(samples[..., 0]).astype(int), 0, w - 1)
    rows = np.clip(np.round(samples[..., 1]).astype(int), 0, h - 1)
    support = dilated[rows, cols].mean(axis=1)
    keep = support >= config.min_line_support
    p0, p1, lengths = p0[keep], p1[keep], lengths[keep]
    mids = (p0 + p1) / 2.0
    # The object's own depth near each midpoint: an outline segment has
    # background on one side, so only the object's pixels count.
    z, seen = _window_medians(np.round(mids).astype(int), object_mask & (depth > 0), depth, r + 1)
    kept = np.flatnonzero(seen)
    mids, z = mids[kept], z[kept].astype(np.float64)
    x, y = (mids[:, 0] - intrinsics.cx) / intrinsics.fx * z, (mids[:, 1] - intrinsics.cy) / intrinsics.fy * z
    anchors = np.stack([x, y, z], axis=1)
    d = (p1 - p0)[kept] if len(kept) else np.zeros((0, 2))
    return LineObservation(
        anchors=anchors.reshape(-1, 3),
        angles=np.arctan2(d[:, 1], d[:, 0]),
        lengths=lengths[kept] if len(kept) else np.zeros(0),
        R_camera_world=np.asarray(T_world_camera, dtype=np.float64)[:3, :3].T,
        fx=float(intrinsics.fx),
        fy=float(intrinsics.fy),
    )


def _window_medians(centres: np.ndarray, valid: np.ndarray, values: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Per (column, row) pixel in ``centres`` ((n, 2) int), the median of ``values`` over the ``valid`` pixels of
    its window of rows and columns ``[c - half, c + half]`` clipped to the image, as ``np.median`` gives it
    (the mean of the two middle values in the values' dtype for an even count); and whether it had any.

    All windows at once: one gather and a sort instead of a mask, a
    selection and ``np.median`` per segment (~20 a keyframe's object, 256
    objects a room sequence: most of object_lines' time).
    """
    h, w = valid.shape
    offsets = np.arange(-half, half + 1)
    rows = (centres[:, 1, None] + offsets)[:, :, None]  # (n, k, 1)
    cols = (centres[:, 0, None] + offsets)[:, None, :]  # (n, 1, k)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    rows, cols = np.clip(rows, 0, h - 1), np.clip(cols, 0, w - 1)
    shape = (len(centres), len(offsets) ** 2)
    use = (inside & valid[rows, cols]).reshape(shape)
    window = np.where(use, values[rows, cols].reshape(shape), np.inf)  # invalid pixels sort last
    window.sort(axis=1)
    count = use.sum(axis=1)
    lower = np.take_along_axis(window, np.maximum(count - 1, 0)[:, None] // 2, axis=1)[:, 0]
    upper = np.take_along_axis(window, np.minimum(count // 2, window.shape[1] - 1)[:, None], axis=1)[:, 0]
    medians = np.where(count % 2 == 1, lower, (lower + upper) / 2)
    return medians, count > 0


def _image_directions(obs: LineObservation, directions_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image direction angles (n_lines, K) of camera-frame 3D directions (K, 3) at the anchors,
    and their foreshortening (image length per unit 3D length, relative to a fronto-parallel one)."""
    P, D = obs.anchors[:, None, :], directions_cam[None, :, :]
    z = P[..., 2]
    du = obs.fx * (D[..., 0] * z - P[..., 0] * D[..., 2]) / z**2
    dv = obs.fy * (D[..., 1] * z - P[..., 1] * D[..., 2]) / z**2
    scale = np.hypot(du, dv) / (obs.fx / z)
    return np.arctan2(dv, du), scale


def _angle_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| between undirected image directions, in [0, pi/2]."""
    d = np.mod(a - b, np.pi)
    return np.minimum(d, np.pi - d)


def line_yaw_scores(
    observations: Sequence[LineObservation],
    yaws: np.ndarray,
    R_world_gravity: np.ndarray,
    threshold_deg: float = 5.0,
) -> np.ndarray:
    """Summed segment scores of each candidate yaw (module docstring).

    Args:
        observations: the object's LineObservations (one per keyframe).
        yaws: (K,) radians about the up axis.
        R_world_gravity: (3, 3), :func:`gravity_rotation`.

    Returns:
        (K,) float64 scores in pixels of matched segment length.
    """
    yaws = np.asarray(yaws, dtype=np.float64)
    th = np.radians(threshold_deg)
    c, s = np.cos(yaws), np.sin(yaws)
    zeros = np.zeros_like(c)
    axes_g = {
        "x": np.stack([c, s, zeros], axis=1),
        "y": np.stack([-s, c, zeros], axis=1),
        "z": np.tile([0.0, 0.0, 1.0], (len(yaws), 1)),
    }
    scores = np.zeros(len(yaws))
    for obs in observations:
        if len(obs) == 0:
            continue
        R_cg = obs.R_camera_world @ R_world_gravity
        best = np.zeros((len(obs), len(yaws)))
        for d in axes_g.values():
            angle, foreshortening = _image_directions(obs, d @ R_cg.T)
            err = _angle_error(obs.angles[:, None], angle)
            # An axis seen nearly end-on has an unstable image direction: no vote.
            credit = np.where(foreshortening > 0.25, np.clip(1.0 - err / th, 0.0, None), 0.0)
            best = np.maximum(best, credit)
        scores += obs.lengths @ best
    return scores


def _gravity_xy(points: np.ndarray, R_world_gravity: np.ndarray) -> np.ndarray:
    return (points @ R_world_gravity)[:, :2]


def footprint_yaw(points: np.ndarray, R_world_gravity: np.ndarray, yaws: np.ndarray) -> float:
    """The yaw (radians, one of ``yaws``) of the smallest-area box around the cloud seen from above."""
    xy = _gravity_xy(points, R_world_gravity)
    c, s = np.cos(yaws), np.sin(yaws)
    # Object-frame coordinates x_o = Rz(-yaw) x_g for every yaw: (K, n).
    u = c[:, None] * xy[None, :, 0] + s[:, None] * xy[None, :, 1]
    v = -s[:, None] * xy[None, :, 0] + c[:, None] * xy[None, :, 1]
    area = (u.max(axis=1) - u.min(axis=1)) * (v.max(axis=1) - v.min(axis=1))
    return float(yaws[int(np.argmin(area))])


def principal_yaw(points: np.ndarray, R_world_gravity: np.ndarray) -> tuple[float, float]:
    """Yaw of the principal horizontal axis of the cloud, wrapped to [-pi/4, pi/4), and the variance ratio."""
    xy = _gravity_xy(points, R_world_gravity)
    evals, evecs = np.linalg.eigh(np.cov(xy.T))
    major = evecs[:, 1]
    yaw = np.mod(np.arctan2(major[1], major[0]) + np.pi / 4.0, np.pi / 2.0) - np.pi / 4.0
    return float(yaw), float(evals[1] / max(evals[0], 1e-18))


def _yaw_grid(step_deg: float) -> np.ndarray:
    n = int(round(90.0 / step_deg))
    return np.radians(-45.0 + step_deg * np.arange(n))


def estimate_yaw(
    points: np.ndarray,
    line_observations: Sequence[LineObservation],
    config: StateConfig = StateConfig(),
) -> tuple[float, str, float]:
    """The object's yaw in [-pi/4, pi/4) about the up axis.

    Returns:
        (yaw radians, source "lines", "pca" or "footprint", best line score).
    """
    R_wg = gravity_rotation(config.up)
    yaws = _yaw_grid(config.yaw_step_deg)
    scores = line_yaw_scores(line_observations, yaws, R_wg, config.line_threshold_deg)
    best = float(scores.max())
    contrast = best / max(float(np.median(scores)), 1e-9)
    if best >= config.min_line_score and contrast >= config.min_line_contrast:
        return float(yaws[int(np.argmax(scores))]), "lines", best
    yaw, ratio = principal_yaw(points, R_wg)
    if ratio >= config.min_pca_ratio:
        return yaw, "pca", best
    return footprint_yaw(points, R_wg, yaws), "footprint", best


def box_from_points(points: np.ndarray, yaw: float, config: StateConfig = StateConfig(), *,
                    isolated_removed: bool = False, support: Optional[tuple[float, float]] = None) -> ObjectState:
    """The ground-parallel box with ``yaw`` around the cloud: extents after yaw, centred on them.

    ``isolated_removed``: ``points`` is already :func:`without_isolated`'s
    cloud (many yaws of one cloud: its isolated points do not depend on the
    yaw, so they are found once instead of once per box).
    ``support``: (height along up, margin) of the plane the object stands on
    (``Track.support``); the frames cut the points within ``margin`` of it at
    the mask's boundary as support points (``association.observe``), so a
    box whose bottom lies within ``margin`` above the plane reaches down to
    it (:func:`snap_to_support`).
    """
    if len(points) < 4:
        raise InputValueError(f"box_from_points: needs at least 4 points, got {len(points)}")
    T = np.eye(4)
    T[:3, :3] = yaw_rotation(yaw, gravity_rotation(config.up))
    # Noisy depth (its support's margin, 3 sigma of the plane's points, shows it) leaves a fringe of
    # stray points around the fused surface that min/max extents take in: percentiles then.
    noisy = support is not None and support[1] > config.noisy_support_margin
    tail = max(config.extent_tail, config.noisy_extent_tail) if noisy else config.extent_tail
    T, size = fit_box(points, T, tail=tail, isolated_radius=None if isolated_removed else config.isolated_radius)
    # A flat cloud (a single visible face) has no thickness: keep the box non-degenerate.
    return snap_to_support(ObjectState(T, np.maximum(size, 1e-3)), support, config)


def snap_to_support(state: ObjectState, support: Optional[tuple[float, float]], config: StateConfig = StateConfig()) -> ObjectState:
    """``state`` with its bottom moved down (or up) onto the support ``(height along up, margin)``
    when it lies within ``margin`` (the height the support cut reached) above it or ``support_snap`` below it;
    else (or without a support) ``state`` unchanged. The box's z axis is up (ground-parallel states)."""
    if support is None:
        return state
    height, margin = support
    T, size = np.array(state.T_world_object, dtype=np.float64), np.array(state.size, dtype=np.float64)
    up = T[:3, 2]
    bottom, top = T[:3, 3] @ up - size[2] / 2.0, T[:3, 3] @ up + size[2] / 2.0
    # Above: only as far as the cut reached (1 mm: the kept points lie just above it), so an object whose
    # lowest visible point stands a few mm clear of its support keeps its measured bottom.
    if not (height - config.support_snap <= bottom <= height + margin + 1e-3 and top > height):
        return state
    T[:3, 3] += ((height + top) / 2.0 - T[:3, 3] @ up) * up
    size[2] = top - height
    return ObjectState(T, size)


def without_isolated(points: np.ndarray, config: StateConfig = StateConfig()) -> np.ndarray:
    """The cloud less the points :func:`box_from_points` drops as isolated (fewer than 3 others
    within ``config.isolated_radius``); a rigid motion keeps the neighbour counts, so one call
    serves boxes at every yaw (``box_from_points(..., isolated_removed=True)``)."""
    points = np.asarray(points, dtype=np.float64)
    return points if config.isolated_radius is None else remove_isolated(points, config.isolated_radius, 3)


def coarse_state(
    points: np.ndarray,
    line_observations: Sequence[LineObservation],
    config: StateConfig = StateConfig(),
    support: Optional[tuple[float, float]] = None,
) -> tuple[ObjectState, dict]:
    """The coarse 9-DoF state of an object from its fused cloud and its keyframes' segments.

    ``support``: (height along up, margin) of the plane under the object
    (``Track.support``): the box reaches down to it (:func:`snap_to_support`).

    Returns:
        (ObjectState, info) with info ``yaw_deg``, ``yaw_source``, ``line_score``,
        ``n_lines``.
    """
    yaw, source, score = estimate_yaw(points, line_observations, config)
    info = dict(yaw_deg=float(np.degrees(yaw)), yaw_source=source, line_score=score, n_lines=int(sum(len(o) for o in line_observations)))
    return box_from_points(points, yaw, config, support=support), info

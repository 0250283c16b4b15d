"""Object association (paper, "Object Association", after SQ-SLAM / Wu et al.).

Each frame's detections are independent: a detection's ``instance_id`` only
names its pixels in *that* frame's mask (frames.Detection). Association links
them to tracks (one per physical object):

1. Candidates: a track of the same category whose last box overlaps the
   detection's box (2D IoU >= ``iou_threshold``) when the track was seen in
   the previous frame, or whose 3D box projected into this frame overlaps it
   (projected IoU >= ``projected_iou_threshold``), for any earlier frame.
2. Refinement on point clouds: the detection's depth points (mask and valid
   depth) are voxel-downsampled and clustered; clusters much smaller than the
   largest are outliers (flying pixels, background bleeding through the mask)
   and are dropped. A candidate is accepted when both tests pass:
   - Wilcoxon rank-sum (``scipy.stats.ranksums``) per world axis between the
     track's cloud and the merged cloud (track + detection): a detection of
     the same object only adds surface inside the object's range, a detection
     of another object shifts the merged distribution.
   - One-sample t-test per axis of the merged cloud's centroid against the
     history of the track's centroids (a new centroid that jumps away from
     the history is another object).
3. Pairs are taken greedily by overlap score, one detection per track per
   frame; unmatched detections start new tracks.

``merge_overlapping`` joins tracks of one category whose 3D boxes overlap by
more than half the smaller box (two physical objects cannot interpenetrate):
it repairs a track split when an object was first seen from two far-apart
viewpoints. With ``trust_ids`` the dataset's instance ids are used as track
keys instead (datasets that guarantee consistent ids).

Units: metres, world frame (docs/design.md); boxes in pixels
``(x_min, y_min, x_max, y_max)`` with max exclusive.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np

from prenom_warp.data.datasets.fusion import (
    PointFusion,
    backproject,
    depth_mode_inliers,
    erode_at_depth_edges,
    fit_support_plane,
    point_bounds,
    transform_points,
    voxel_downsample,
)
from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics, Detection, RGBDFrame

__all__ = [
    "AssociationConfig",
    "Observation",
    "Track",
    "Sighting",
    "CloudTest",
    "Associator",
    "observe",
    "euclidean_clusters",
    "main_clusters",
    "box_iou",
    "project_box",
    "cloud_tests",
    "farthest_point_sample",
    "centroid_ttest",
    "ranksums_pvalues",
    "viewpoint_range_deg",
]


@dataclasses.dataclass(frozen=True)
class AssociationConfig:
    """Association settings (the paper gives no values; defaults are ours, tuned on the room).

    Attributes:
        iou_threshold: 2D box IoU that links a detection to a track seen in
            the previous frame.
        projected_iou_threshold: IoU of the detection's box with the track's
            3D box projected into the frame (any earlier frame). Lower than
            the 2D one: the projected box includes the object's hidden parts.
        voxel_size: metres, voxel of the object clouds (one point per voxel).
        cluster_tolerance: metres, neighbour distance of the Euclidean
            clustering (3 voxels: surface points of one object are connected).
        min_cluster_fraction: a cluster is kept when it has at least this
            fraction of the largest cluster's points.
        min_points: detections with fewer cloud points are ignored (too far,
            tiny or truncated masks carry no usable geometry).
        n_test_points: points per cloud in the rank-sum test (farthest-point
            samples). The test's power grows with the sample size, and
            partial views of one object do differ in distribution, so a
            moderate fixed size keeps it about "same place and spread" rather
            than "same view".
        ranksum_alpha, ttest_alpha: significance levels; a test fails when
            the smallest per-axis p-value is below it. The rank-sum level is
            low because its three axes are tested on correlated subsets (the
            room's book gave p = 0.007 once while seen from a new side).
        centroid_std_floor, centroid_std_fraction: lower bound of the
            centroid history's standard deviation in the t-test, per axis the
            larger of ``centroid_std_floor`` metres and this fraction of the
            track's extent along the axis: a history of similar views has
            almost no spread, and the centroid moves as new sides of the
            object come into view.
        min_history: the t-test needs this many centroids (and the rank-sum
            test this many observations); younger tracks accept on overlap.
        merge_overlap: ``merge_overlapping`` joins tracks whose box
            intersection exceeds this fraction of the smaller box.
        trust_ids: associate by the dataset's instance id and label instead.
        edge_jump_fraction, edge_erosion_px: mask pixels with a pixel within
            ``edge_erosion_px`` nearer by more than ``edge_jump_fraction`` of
            their depth (behind a depth edge) are dropped before
            back-projection (``fusion.erode_at_depth_edges``): a mask a few
            pixels too large reaches over the outline onto the background,
            and sensors put flying pixels there. 0.05: above a
            structured-light sensor's depth step (z^2 / (8 f b), 1.2 % of z
            at 3 m) and below the jump from an object to what is behind it.
        depth_window_mads, depth_window_min: a mask pixel is kept when its
            depth lies within ``max(depth_window_min, depth_window_mads *
            sigma)`` metres of the mask's median depth (sigma from the MAD;
            ``fusion.depth_mode_inliers``): background seen through the
            mask lies far behind the object.
        support_ring_fraction: the support plane is fitted to the pixels
            around the mask, out to this fraction of the detection box's
            smaller side (at least 5 pixels): where a segmenter's mask leaks,
            it leaks onto the support (the table under a mug).
        support_distance, support_distance_quadratic: the plane's RANSAC
            inlier distance, ``support_distance + support_distance_quadratic
            * z**2`` metres at the detection's median depth z (depth noise
            grows with z^2). Object points of the boundary band lower than
            3 sigma of the plane points' distances (their MAD), clipped to
            [support_distance, that distance], are support points.
        support_max_tilt_deg: a support's normal is within this angle of the
            up axis (when ``observe`` is given one).
        support_band_px: only mask pixels within this many pixels of the
            mask's boundary are cut as support points: a segmenter's mask
            leaks onto the support at its boundary (dilation and bleeding
            of a few pixels), while the pixels inside it are the object's,
            even the parts of it flat on the support.
    """

    iou_threshold: float = 0.5
    projected_iou_threshold: float = 0.3
    voxel_size: float = 0.005
    cluster_tolerance: float = 0.015
    min_cluster_fraction: float = 0.1
    min_points: int = 50
    n_test_points: int = 100
    ranksum_alpha: float = 0.001
    ttest_alpha: float = 0.01
    centroid_std_floor: float = 0.01
    centroid_std_fraction: float = 0.1
    min_history: int = 3
    merge_overlap: float = 0.5
    trust_ids: bool = False
    edge_jump_fraction: float = 0.05
    edge_erosion_px: int = 2
    depth_window_mads: float = 4.0
    depth_window_min: float = 0.1
    support_ring_fraction: float = 0.3
    support_distance: float = 0.002
    support_distance_quadratic: float = 0.002
    support_max_tilt_deg: float = 20.0
    support_band_px: int = 6

    def __post_init__(self):
        for name in ("iou_threshold", "projected_iou_threshold", "min_cluster_fraction", "merge_overlap", "centroid_std_fraction"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise InputValueError(f"association.{name}: expected a number in [0, 1], got {value!r}")
        for name in ("ranksum_alpha", "ttest_alpha"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise InputValueError(f"association.{name}: expected a significance level in [0, 1), got {value!r}")
        for name in ("voxel_size", "cluster_tolerance", "centroid_std_floor", "edge_jump_fraction", "depth_window_mads",
                     "depth_window_min", "support_distance"):
            if not getattr(self, name) > 0:
                raise InputValueError(f"association.{name}: expected a positive number of metres")
        for name in ("min_points", "n_test_points", "min_history"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputValueError(f"association.{name}: expected an integer >= 1, got {value!r}")
        for name in ("edge_erosion_px", "support_band_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputValueError(f"association.{name}: expected an integer >= 0, got {value!r}")
        for name in ("support_ring_fraction", "support_distance_quadratic"):
            if not getattr(self, name) >= 0:
                raise InputValueError(f"association.{name}: expected a number >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.support_max_tilt_deg <= 90.0:
            raise InputValueError(f"association.support_max_tilt_deg: expected degrees in [0, 90], got {self.support_max_tilt_deg!r}")


# --------------------------------------------------------------------------- observations


@dataclasses.dataclass
class Observation:
    """One detection in one frame, with its cleaned world cloud.

    Attributes:
        step: the mapper's frame counter (consecutive frames differ by 1,
            whatever the dataset stride).
        frame_index: the frame's position in its dataset (RGBDFrame.index).
        T_world_camera: (4, 4) the frame's camera-to-world pose.
        intrinsics: the frame's camera.
        detection: the frame's detection (its ``instance_id`` is valid in
            this frame's mask only).
        points: (n_points, 3) float64 world points, one per voxel, outlier
            clusters and support points removed. Tracks fuse them and do not
            keep them.
        support: (5,) world support plane ``(nx, ny, nz, d, margin)`` under
            the object (``points @ n + d`` is the height above it; points
            lower than ``margin`` metres were removed as support), or None
            where none was found.
    """

    step: int
    frame_index: int
    T_world_camera: np.ndarray
    intrinsics: CameraIntrinsics
    detection: Detection
    points: np.ndarray
    support: Optional[np.ndarray] = None

    @property
    def label(self) -> str:
        return self.detection.label

    @property
    def box(self) -> tuple[int, int, int, int]:
        return tuple(self.detection.box)

    @property
    def camera_centre(self) -> np.ndarray:
        return self.T_world_camera[:3, 3]


def euclidean_clusters(points: np.ndarray, tolerance: float) -> np.ndarray:
    """Connected components of the graph "closer than ``tolerance`` metres" (PCL's Euclidean clustering).

    Returns:
        (n_points,) int64 cluster labels, 0 for the largest cluster, 1 for
        the next, ... (sorted by size, descending).
    """
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(tolerance, output_type="ndarray")
    labels = _components(len(points), pairs)
    counts = np.bincount(labels)
    rank = np.empty_like(counts)
    rank[np.argsort(-counts, kind="stable")] = np.arange(len(counts))
    return rank[labels].astype(np.int64)


def _components(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) labels 0, 1, ... of the connected components of the graph on ``n`` nodes with edges ``pairs``
    ((m, 2) int), numbered in the order of each component's smallest node, as
    ``scipy.sparse.csgraph.connected_components`` numbers them.

    Union-find in a few array passes (hook each edge's larger root under the
    smaller, then jump every node to its root; 2-4 rounds for an object's
    cloud): scipy's sparse-matrix checks and conversions cost more than its
    search, for ~400 clouds a room sequence.
    """
    parent = np.arange(n)  # parent[x] <= x throughout, so a component's root is its smallest node
    i, j = pairs[:, 0], pairs[:, 1]
    while True:
        root_i, root_j = parent[i], parent[j]
        apart = root_i != root_j
        if not apart.any():
            break
        root_i, root_j = root_i[apart], root_j[apart]
        np.minimum.at(parent, np.maximum(root_i, root_j), np.minimum(root_i, root_j))
        while True:
            grandparent = parent[parent]
            if np.array_equal(grandparent, parent):
                break
            parent = grandparent
    return np.unique(parent, return_inverse=True)[1]


def main_clusters(points: np.ndarray, tolerance: float, min_fraction: float) -> np.ndarray:
    """The points of the clusters with at least ``min_fraction`` of the largest cluster's size."""
    if len(points) == 0:
        return points
    labels = euclidean_clusters(points, tolerance)
    counts = np.bincount(labels)
    keep = np.nonzero(counts >= min_fraction * counts[0])[0]
    return points[np.isin(labels, keep)]


def observe(step: int, frame: RGBDFrame, detection: Detection, config: AssociationConfig, up=None) -> Optional[Observation]:
    """The Observation of ``detection`` in ``frame``; None when its cloud has fewer than ``min_points`` points.

    The mask is cleaned before its points join a track: pixels at depth
    edges and far from the mask's depth mode are dropped, and the points on
    the support plane fitted around the mask (normal within
    ``support_max_tilt_deg`` of ``up``, world frame, when given).
    """
    if frame.instance_mask is None:
        raise InputValueError(f"frame {frame.index}: association needs instance masks")
    depth = frame.depth
    mask = erode_at_depth_edges(frame.instance_mask == detection.instance_id, depth, config.edge_jump_fraction,
                                config.edge_erosion_px)
    points = backproject(depth, frame.intrinsics, None, mask)
    # Whether each point's pixel lies in the mask's boundary band (same row-major order as the points).
    band = (mask & ~_erode(mask, config.support_band_px))[mask & (depth > 0)]
    keep = depth_mode_inliers(points[:, 2], config.depth_window_mads, config.depth_window_min)
    points, band = points[keep], band[keep]
    support = None
    if len(points) >= config.min_points:
        points, support = _remove_support(points, band, mask, frame, detection, config, up)
    points = transform_points(frame.T_world_camera, points)
    points = voxel_downsample(points, config.voxel_size)
    points = main_clusters(points, config.cluster_tolerance, config.min_cluster_fraction)
    if len(points) < config.min_points:
        return None
    return Observation(step, frame.index, frame.T_world_camera, frame.intrinsics, detection, points, support)


def _erode(mask: np.ndarray, radius: int) -> np.ndarray:
    import cv2

    if radius <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.erode(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0


def dilate_within_reach(mask: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool: the pixels within ``radius`` pixels (Euclidean) of a pixel of ``mask`` (H, W)
    bool. From OpenCV's exact distance transform on the mask's bounding box grown by the radius,
    so the cost follows the object's size and not the radius: a dilation by a disc kernel of the
    support ring's radius (tens of pixels) took 3-5 ms per detection on a 640x480 frame."""
    import cv2

    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    out = np.zeros(mask.shape, dtype=bool)
    if len(rows) == 0:
        return out
    h, w = mask.shape
    y0, y1 = max(0, rows[0] - radius), min(h, rows[-1] + radius + 1)
    x0, x1 = max(0, cols[0] - radius), min(w, cols[-1] + radius + 1)
    outside = (~mask[y0:y1, x0:x1]).astype(np.uint8)
    distance = cv2.distanceTransform(outside, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    out[y0:y1, x0:x1] = distance <= radius
    return out


def _remove_support(points: np.ndarray, band: np.ndarray, mask: np.ndarray, frame: RGBDFrame, detection: Detection,
                    config: AssociationConfig, up):
    """Camera-frame object ``points`` less those of the mask's boundary ``band`` ((n,) bool per point) on
    the support plane around ``mask``; and the world support ``(nx, ny, nz, d, margin)`` (None when no
    plane qualifies, the points then unchanged)."""
    import cv2

    x0, y0, x1, y1 = detection.box
    radius = max(5, int(round(config.support_ring_fraction * min(x1 - x0, y1 - y0))))
    ring = dilate_within_reach(mask, radius) & (frame.instance_mask != detection.instance_id)
    z = float(np.median(points[:, 2]))
    margin = config.support_distance + config.support_distance_quadratic * z * z
    surround = backproject(frame.depth, frame.intrinsics, None, ring)
    # Only the neighbourhood of the object's depth: the ring also sees the wall behind.
    surround = surround[np.abs(surround[:, 2] - z) <= max(config.depth_window_min, float(np.ptp(points[:, 2])))]
    R, t = frame.T_world_camera[:3, :3], frame.T_world_camera[:3, 3]
    up_camera = None if up is None else R.T @ np.asarray(up, dtype=np.float64)
    plane = fit_support_plane(surround, points, margin, up_camera, config.support_max_tilt_deg)
    if plane is None:
        return points, None
    # The cut follows the noise the plane's own points show (3 sigma, from their MAD), within
    # [support_distance, the RANSAC distance]: clean depth cuts 2 mm of an object's base.
    residual = surround @ plane[:3] + plane[3]
    residual = residual[np.abs(residual) <= margin]
    sigma = 1.4826 * float(np.median(np.abs(residual - np.median(residual))))
    margin = float(np.clip(3.0 * sigma, config.support_distance, margin))
    # Only the band: a mask leaks onto the support at its boundary, while its inside is the object's
    # even where it lies within the margin of the plane (a laptop's base, a display's foot).
    points = points[~band | (points @ plane[:3] + plane[3] > margin)]
    normal = R @ plane[:3]
    return points, np.array([*normal, plane[3] - normal @ t, margin])


# --------------------------------------------------------------------------- boxes


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two pixel boxes (x_min, y_min, x_max, y_max)."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
# The 12 edges of a box as pairs of corner indices (corners differing in one sign).
_BOX_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])


def box_corners(T_world_box: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(8, 3) world corners of a box with pose ``T_world_box`` and full extents ``size``."""
    return transform_points(T_world_box, _CORNER_SIGNS * np.asarray(size) / 2.0)


def project_box(
    T_world_box: np.ndarray,
    size: np.ndarray,
    T_world_camera: np.ndarray,
    intrinsics: CameraIntrinsics,
    near: float = 0.05,
) -> Optional[tuple[float, float, float, float]]:
    """The image box of a 3D box: its corners in front of the camera plus its
    edges' crossings of the near plane (``near`` metres), projected, clipped
    to the image. None if nothing of the box is in front or inside the image."""
    corners = transform_points(np.linalg.inv(T_world_camera), box_corners(T_world_box, size))
    z = corners[:, 2]
    points = [corners[z >= near]]
    a, b = corners[_BOX_EDGES[:, 0]], corners[_BOX_EDGES[:, 1]]
    crossing = (a[:, 2] - near) * (b[:, 2] - near) < 0
    if crossing.any():
        a, b = a[crossing], b[crossing]
        s = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
        points.append(a + s[:, None] * (b - a))
    points = np.concatenate(points)
    if len(points) == 0:
        return None
    u = intrinsics.fx * points[:, 0] / points[:, 2] + intrinsics.cx
    v = intrinsics.fy * points[:, 1] / points[:, 2] + intrinsics.cy
    x0, x1 = max(0.0, u.min()), min(float(intrinsics.width), u.max() + 1.0)
    y0, y1 = max(0.0, v.min()), min(float(intrinsics.height), v.max() + 1.0)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


# --------------------------------------------------------------------------- statistical tests


@dataclasses.dataclass(frozen=True)
class CloudTest:
    """Outcome of the two cloud tests: the smallest per-axis p-values and the verdict.

    ``ttest_p`` is None when the track's history is too short to test.
    """

    ranksum_p: Optional[float]
    ttest_p: Optional[float]
    passed: bool


def farthest_point_sample(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points spread over the cloud: greedy farthest-point sampling from the first point.

    Deterministic and spatially uniform (every part of the surface is
    represented however densely it was measured), as the authors' code
    samples clouds before its rank-sum test.
    """
    if len(points) <= n:
        return points
    # float32 coordinates relative to the first point (metres; the ranking of
    # distances is all that matters) and in-place ufuncs into preallocated
    # buffers: half the time of the float64 allocate-per-step loop, which ran
    # ~750 times a room sequence.
    coords = np.ascontiguousarray((points - points[0]).T, dtype=np.float32)  # (3, N)
    chosen = np.empty(n, dtype=np.int64)
    distance = np.full(coords.shape[1], np.inf, dtype=np.float32)
    diff = np.empty_like(coords)
    squared = np.empty(coords.shape[1], dtype=np.float32)
    k = 0
    for i in range(n):
        chosen[i] = k
        np.subtract(coords, coords[:, k : k + 1], out=diff)
        np.multiply(diff, diff, out=diff)
        np.add(diff[0], diff[1], out=squared)
        np.add(squared, diff[2], out=squared)
        np.minimum(distance, squared, out=distance)
        k = int(distance.argmax())
    return points[chosen]


def centroid_ttest(history: np.ndarray, centroid: np.ndarray, std_floor) -> float:
    """Smallest per-axis two-sided p-value that ``centroid`` comes from the history's Gaussian.

    A one-sample t-test of the history against the new centroid, in its
    predictive form: the new centroid is one more draw, not the population
    mean, so the standard error is ``s * sqrt(1 + 1/n)``, i.e. the statistic
    of ``scipy.stats.ttest_1samp(history, centroid)`` divided by
    ``sqrt(n + 1)``, with n - 1 degrees of freedom. The mean form's
    ``s / sqrt(n)`` shrinks as the history grows, and then the slow drift of
    the centroid as new sides of an object come into view becomes
    "significant" (on the room at full frame rate it rejected the laptop in
    70 of 100 frames). The sample standard deviation s is also raised to
    ``std_floor`` where smaller (a few near-identical views).

    Args:
        history: (n, 3) metres, n >= 2.
        centroid: (3,) metres.
        std_floor: metres, a number or (3,) per axis.
    """
    from scipy import special

    history = np.asarray(history, dtype=np.float64)
    n = len(history)
    if n < 2:
        raise InputValueError("centroid_ttest: needs at least two centroids in the history")
    s = np.maximum(history.std(axis=0, ddof=1), std_floor)
    t = (history.mean(axis=0) - np.asarray(centroid, dtype=np.float64)) / (s * np.sqrt(1.0 + 1.0 / n))
    # scipy.stats.t.sf(|t|, n - 1) is special.stdtr(n - 1, -|t|); called directly, without the
    # distribution's argument checks (a third of this function's time, ~380 calls a room sequence).
    return float((2.0 * special.stdtr(n - 1, -np.abs(t))).min())


def ranksums_pvalues(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Two-sided p-values of the Wilcoxon rank-sum test per column: ``scipy.stats.ranksums(a, b, axis=0).pvalue``.

    The same statistic and normal approximation as scipy's ranksums, on all
    columns at once and without importing scipy.stats: its ``axis`` handling
    ran the test column by column through ``np.apply_along_axis`` (2 ms of a
    cloud test's ~2.3 ms), and its import (its distributions' docstrings
    parsed) cost the room's first association about 1 s. The
    ranks, average ranks of ties, are half-integers and their sums exact in
    float64, so the p-values are scipy's bit for bit.

    Args:
        a: (n1, k), b: (n2, k), n1, n2 >= 1, no NaN.
    """
    from scipy import special

    n1, n2 = len(a), len(b)
    s = np.sum(_average_ranks(np.concatenate((a, b)))[:n1], axis=0)
    z = (s - n1 * (n1 + n2 + 1) / 2.0) / np.sqrt(n1 * n2 * (n1 + n2 + 1) / 12.0)
    return 2 * special.ndtr(-np.abs(z))


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """(n, k) float64 ranks (1 to n) of each column's values, ties sharing their mean rank
    (``scipy.stats.rankdata(x, axis=0)``)."""
    n = len(x)
    order = np.argsort(x, axis=0, kind="stable")
    ordered = np.take_along_axis(x, order, axis=0)
    position = np.broadcast_to(np.arange(n)[:, None], x.shape)
    starts = np.ones(x.shape, dtype=bool)  # where a run of equal values begins / ends, in sorted order
    starts[1:] = ordered[1:] != ordered[:-1]
    ends = np.ones(x.shape, dtype=bool)
    ends[:-1] = starts[1:]
    first = np.maximum.accumulate(np.where(starts, position, 0), axis=0)
    last = np.minimum.accumulate(np.where(ends, position, n)[::-1], axis=0)[::-1]
    ranks = np.empty(x.shape, dtype=np.float64)
    np.put_along_axis(ranks, order, 0.5 * (first + last + 2), axis=0)  # the mean of ranks first + 1 ... last + 1
    return ranks


def cloud_tests(
    track_points: np.ndarray,
    centroid_history: np.ndarray,
    new_points: np.ndarray,
    config: AssociationConfig,
) -> CloudTest:
    """The rank-sum and centroid tests of merging ``new_points`` into a track.

    Args:
        track_points: (n, 3) the track's cloud (one point per voxel).
        centroid_history: (h, 3) the track's centroid after each accepted
            observation.
        new_points: (m, 3) the detection's cloud.
    """
    merged = voxel_downsample(np.concatenate([track_points, new_points]), config.voxel_size)
    return _cloud_tests(track_points, centroid_history, merged, config)[0]


def _cloud_tests(
    track_points: np.ndarray,
    centroid_history: np.ndarray,
    merged: np.ndarray,
    config: AssociationConfig,
    track_sample: Optional[np.ndarray] = None,
) -> tuple[CloudTest, np.ndarray]:
    """cloud_tests given the merged cloud (the track's fused cloud with the new
    points) and, if known, the track cloud's farthest-point sample; returns
    the test and the merged cloud's sample (the track's sample once merged)."""
    a = farthest_point_sample(track_points, config.n_test_points) if track_sample is None else track_sample
    b = farthest_point_sample(merged, config.n_test_points)
    ranksum_p = float(ranksums_pvalues(a, b).min())  # per axis
    ttest_p = None
    if len(centroid_history) >= max(2, config.min_history):
        lo, hi = point_bounds(track_points)
        extent = hi - lo
        floor = np.maximum(config.centroid_std_floor, config.centroid_std_fraction * extent)
        ttest_p = centroid_ttest(centroid_history, merged.mean(axis=0), floor)
    passed = ranksum_p >= config.ranksum_alpha and (ttest_p is None or ttest_p >= config.ttest_alpha)
    return CloudTest(ranksum_p, ttest_p, passed), b


# --------------------------------------------------------------------------- tracks


def viewpoint_range_deg(camera_centres: np.ndarray, target: np.ndarray, up: np.ndarray) -> float:
    """Azimuth range (degrees) of the cameras around ``target`` about ``up``: 360 minus the largest gap.

    Cameras straight above the target have no azimuth and are ignored.
    """
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    d = np.asarray(camera_centres, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    d = d - np.outer(d @ up, up)
    keep = np.linalg.norm(d, axis=1) > 1e-6
    if keep.sum() < 2:
        return 0.0
    # Any in-plane basis works: the range is a difference of angles.
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    azimuth = np.sort(np.degrees(np.arctan2(d[keep] @ e2, d[keep] @ e1)))
    gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 360.0]))
    return float(360.0 - gaps.max())


@dataclasses.dataclass(frozen=True)
class Sighting:
    """What a track keeps of one observation (its cloud goes into the fused cloud)."""

    step: int
    frame_index: int
    instance_id: int
    box: tuple
    camera_centre: np.ndarray
    n_points: int


class Track:
    """One physical object as association sees it: its fused cloud, history and last detection.

    Attributes:
        id: positive track id (the output object id).
        label: the category of its detections.
        sightings: one Sighting per observation linked to it.
        centroid_history: (h, 3) the cloud centroid after each observation.
        last_step, last_box: the latest observation's frame counter and box.
        instance_id: the dataset id it was created from (``trust_ids`` key).
        box: optional (T_world_object, size) set by the mapper once the
            object state is estimated; projected IoU uses it, else the
            cloud's world-axis-aligned box.
        supports: (k, 5) the support planes of its observations that found
            one (``Observation.support``); :meth:`support` combines them.
    """

    def __init__(self, track_id: int, observation: Observation, voxel_size: float):
        self.id = track_id
        self.label = observation.label
        self.instance_id = observation.detection.instance_id
        self.sightings: list[Sighting] = []
        self._fusion = PointFusion(voxel_size)
        self._points: Optional[np.ndarray] = None
        self.clear_test_samples()
        self._centroids: list[np.ndarray] = []
        self.box: Optional[tuple[np.ndarray, np.ndarray]] = None
        self.last_step = -1
        self.last_box: tuple = observation.box
        self._supports: list[np.ndarray] = []
        self.add(observation)

    @classmethod
    def restored(cls, track_id: int, label: str, instance_id: int, sightings: Sequence[Sighting], fusion: PointFusion,
                 centroid_history: np.ndarray, box: Optional[tuple], last_step: int, last_box: tuple,
                 supports: Optional[np.ndarray] = None) -> "Track":
        """A track rebuilt from its parts (a checkpoint's, :mod:`.resume`), not from an observation:
        the attributes above, its fusion and centroid history ((h, 3), one row per observation)."""
        track = cls.__new__(cls)
        track.id, track.label, track.instance_id = int(track_id), str(label), int(instance_id)
        track.sightings = list(sightings)
        track._fusion = fusion
        track._points = None
        track.clear_test_samples()
        track._centroids = list(centroid_history)
        track.box = box
        track.last_step, track.last_box = int(last_step), tuple(last_box)
        track._supports = [np.asarray(p, dtype=np.float64) for p in (np.zeros((0, 5)) if supports is None else supports)]
        return track

    @property
    def fusion(self) -> PointFusion:
        """The fusion of the track's clouds (what a checkpoint stores of them)."""
        return self._fusion

    def add(self, observation: Observation) -> None:
        d = observation.detection
        self.sightings.append(
            Sighting(observation.step, observation.frame_index, d.instance_id, observation.box, observation.camera_centre.copy(), len(observation.points))
        )
        self._add_points(observation.points)
        if observation.support is not None:
            self._supports.append(np.asarray(observation.support, dtype=np.float64))
        if observation.step >= self.last_step:
            self.last_step, self.last_box = observation.step, observation.box

    @property
    def supports(self) -> np.ndarray:
        """(k, 5) world support planes ``(nx, ny, nz, d, margin)`` of its observations that found one."""
        return np.asarray(self._supports, dtype=np.float64).reshape(-1, 5)

    def support(self, up, max_tilt_deg: float = 20.0) -> Optional[tuple[float, float]]:
        """(height along ``up`` of the support under the cloud's centroid, margin), medians over the
        observations' planes within ``max_tilt_deg`` of ``up``; None without any.

        One height for the whole track: each frame's plane is fitted to a few
        noisy pixels; the box's bottom goes down to their median.
        """
        planes = self.supports
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        cosine = planes[:, :3] @ up
        planes, cosine = planes[cosine >= np.cos(np.radians(max_tilt_deg))], cosine[cosine >= np.cos(np.radians(max_tilt_deg))]
        if not len(planes):
            return None
        centroid = self.points().mean(axis=0)
        # The point of each plane straight below the centroid, along up: its height there.
        heights = centroid @ up - (planes[:, :3] @ centroid + planes[:, 3]) / cosine
        return float(np.median(heights)), float(np.median(planes[:, 4]))

    def _add_points(self, points: np.ndarray) -> None:
        self._fusion.add(points)
        self._points = None
        fused = self.points()
        # The last cloud test's merged cloud is the fused cloud when its points
        # were the ones added (PointFusion took the merge over): its sample is
        # the next test's track sample.
        self._test_sample = self._merged_sample if self._merged_sample[0] is fused else (None, None)
        self._merged_sample = (None, None)
        self._centroids.append(fused.mean(axis=0))

    def clear_test_samples(self) -> None:
        """Forget the farthest-point samples kept between cloud tests (they are
        recomputed when needed; a restored track starts without them)."""
        # (cloud, its farthest-point sample): of the current fused cloud, and of
        # the cloud that the last tested observation would make.
        self._test_sample: tuple = (None, None)
        self._merged_sample: tuple = (None, None)

    def cloud_test(self, observation: "Observation", config: AssociationConfig) -> CloudTest:
        """cloud_tests of merging ``observation`` into this track (its points
        against the track's fused cloud), reusing what earlier tests computed:
        the merged cloud comes from the fusion, which keeps it for the add that
        follows a passed test, and the track's farthest-point sample is the
        last passed test's merged sample. Same result as cloud_tests."""
        points = self.points()
        merged = self._fusion.merged_with(observation.points)
        sample = self._test_sample[1] if self._test_sample[0] is points else None
        test, merged_sample = _cloud_tests(points, self.centroid_history, merged, config, sample)
        self._merged_sample = (merged, merged_sample)
        return test

    def absorb(self, other: "Track") -> None:
        """Take over another track's cloud and sightings (merge_overlapping)."""
        self.sightings = sorted(self.sightings + other.sightings, key=lambda s: s.step)
        self._supports.extend(other._supports)
        self._add_points(other.points())
        if other.last_step > self.last_step:
            self.last_step, self.last_box = other.last_step, other.last_box

    def points(self) -> np.ndarray:
        """(n, 3) the fused world cloud, one point per voxel."""
        if self._points is None:
            self._points = self._fusion.points()
        return self._points

    @property
    def centroid_history(self) -> np.ndarray:
        return np.asarray(self._centroids)

    @property
    def n_observations(self) -> int:
        return len(self.sightings)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        return point_bounds(self.points())

    def box3d(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_box, size) for projected IoU: the object state's box, else the cloud's AABB."""
        if self.box is not None:
            return self.box
        lo, hi = self.aabb()
        T = np.eye(4)
        T[:3, 3] = (lo + hi) / 2.0
        return T, np.maximum(hi - lo, 1e-3)

    def viewpoint_range(self, up) -> float:
        """Azimuth range (degrees) of the cameras that saw it, about ``up``."""
        centres = np.array([s.camera_centre for s in self.sightings])
        return viewpoint_range_deg(centres, self.points().mean(axis=0), up)


def _aabb_overlap(a: Track, b: Track) -> float:
    """Intersection volume of two tracks' world AABBs over the smaller one's volume."""
    (alo, ahi), (blo, bhi) = a.aabb(), b.aabb()
    inter = np.prod(np.clip(np.minimum(ahi, bhi) - np.maximum(alo, blo), 0.0, None))
    smaller = min(np.prod(np.maximum(ahi - alo, 1e-9)), np.prod(np.maximum(bhi - blo, 1e-9)))
    return float(inter / smaller)


class Associator:
    """Links each frame's detections to tracks (module docstring).

    Attributes:
        tracks: the live tracks, by creation.
        log: per associated or rejected pair, a dict (step, track, how,
            score, tests) for diagnostics.
        next_id: the id the next new track gets.
    """

    def __init__(self, config: AssociationConfig = AssociationConfig()):
        self.config = config
        self.tracks: list[Track] = []
        self.log: list[dict] = []
        self.next_id = 1

    def _new_track(self, observation: Observation) -> Track:
        track = Track(self.next_id, observation, self.config.voxel_size)
        self.next_id += 1
        self.tracks.append(track)
        return track

    def _scores(self, observation: Observation, track: Track) -> tuple[float, str]:
        """Best overlap of a detection with a track: ("iou" | "piou", score), 0 if below both thresholds."""
        cfg = self.config
        best, how = 0.0, ""
        if track.last_step == observation.step - 1:
            iou = box_iou(observation.box, track.last_box)
            if iou >= cfg.iou_threshold:
                best, how = iou, "iou"
        T, size = track.box3d()
        projected = project_box(T, size, observation.T_world_camera, observation.intrinsics)
        if projected is not None:
            piou = box_iou(observation.box, projected)
            if piou >= cfg.projected_iou_threshold and piou > best:
                best, how = piou, "piou"
        return best, how

    def associate(self, observations: Sequence[Observation]) -> list[tuple[Observation, Track, str]]:
        """Assign one frame's observations to tracks (creating tracks as needed).

        Returns:
            (observation, track, how) per observation, ``how`` one of "iou",
            "piou" (matched by that overlap and both cloud tests), "id"
            (trust_ids), "new".
        """
        if self.config.trust_ids:
            return [self._by_id(o) for o in observations]
        candidates = []
        for i, observation in enumerate(observations):
            for track in self.tracks:
                if track.label != observation.label:
                    continue
                score, how = self._scores(observation, track)
                if score > 0:
                    candidates.append((score, i, track, how))
        candidates.sort(key=lambda c: (-c[0], c[1], c[2].id))
        assigned: dict[int, tuple[Track, str]] = {}
        used: set[int] = set()
        for score, i, track, how in candidates:
            if i in assigned or track.id in used:
                continue
            test = self._test(track, observations[i])
            self.log.append(
                dict(step=observations[i].step, track=track.id, how=how, score=score, ranksum_p=test.ranksum_p, ttest_p=test.ttest_p, passed=test.passed)
            )
            if test.passed:
                assigned[i] = (track, how)
                used.add(track.id)
        results = []
        for i, observation in enumerate(observations):
            if i in assigned:
                track, how = assigned[i]
                track.add(observation)
            else:
                track, how = self._new_track(observation), "new"
            results.append((observation, track, how))
        return results

    def _test(self, track: Track, observation: Observation) -> CloudTest:
        if track.n_observations < self.config.min_history:
            return CloudTest(None, None, True)
        return track.cloud_test(observation, self.config)

    def _by_id(self, observation: Observation) -> tuple[Observation, Track, str]:
        key = (observation.detection.instance_id, observation.label)
        for track in self.tracks:
            if (track.instance_id, track.label) == key:
                track.add(observation)
                return observation, track, "id"
        return observation, self._new_track(observation), "new"

    def merge_overlapping(self, keep: Optional[set[int]] = None) -> list[tuple[Track, Track]]:
        """Join same-category tracks whose AABBs overlap by more than ``merge_overlap``.

        The older track (smaller id) absorbs the younger, unless the younger
        one's id is in ``keep`` and the older one's is not (the mapper keeps
        tracks that already train a NeRF). Returns (kept, removed) pairs.
        """
        if self.config.trust_ids:
            return []
        keep = keep or set()
        merged = []
        changed = True
        while changed:
            changed = False
            for i, a in enumerate(self.tracks):
                for b in self.tracks[i + 1 :]:
                    if a.label != b.label or _aabb_overlap(a, b) <= self.config.merge_overlap:
                        continue
                    if a.id in keep and b.id in keep:
                        continue
                    kept, removed = (b, a) if (b.id in keep and a.id not in keep) else (a, b)
                    kept.absorb(removed)
                    self.tracks.remove(removed)
                    merged.append((kept, removed))
                    changed = True
                    break
                if changed:
                    break
        return merged

"""Back-projection of depth images and fusion of an object's points over frames.

Conventions (docs/design.md): camera-z depth in metres (0 = invalid), pixel
centre (u, v) at image coordinates (u, v), ray direction ``K^-1 [u, v, 1]``
with z-component 1 so that ``point = depth * direction``, OpenCV camera axes,
``T_world_camera`` camera-to-world. Points are float64 ``(n_points, 3)``.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Optional

import numpy as np

from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics, RGBDFrame

__all__ = [
    "camera_rays",
    "backproject",
    "frame_points",
    "transform_points",
    "voxel_downsample",
    "remove_isolated",
    "PointFusion",
    "fuse_frames",
    "point_bounds",
    "robust_bounds",
    "fit_box",
    "erode_at_depth_edges",
    "depth_mode_inliers",
    "fit_support_plane",
]


def camera_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) float64 ray directions ``K^-1 [u, v, 1]`` in the camera frame (z = 1)."""
    v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (n_points, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def backproject(
    depth: np.ndarray,
    intrinsics: CameraIntrinsics,
    T_world_camera: Optional[np.ndarray] = None,
    mask: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Points of the pixels with valid depth (and ``mask``), in the world frame.

    Args:
        depth: (H, W) camera-z depth in metres, 0 = invalid.
        intrinsics: the depth image's camera.
        T_world_camera: (4, 4) camera-to-world; None keeps camera coordinates.
        mask: optional (H, W) bool, pixels to keep.

    Returns:
        (n_points, 3) float64 in metres, in row-major pixel order.
    """
    if depth.shape != (intrinsics.height, intrinsics.width):
        raise InputValueError(f"backproject: depth {depth.shape} does not match the intrinsics' {intrinsics.height}x{intrinsics.width}")
    keep = depth > 0
    if mask is not None:
        keep &= mask
    # The same pixels in the same order as np.nonzero(keep), ~10x faster: numpy's 2-D nonzero cost
    # ~1 ms a 640 x 480 mask, most of a detection's back-projection (issue 10).
    v, u = np.divmod(np.flatnonzero(keep), keep.shape[1])
    z = depth[v, u].astype(np.float64)
    points = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=-1)
    return points if T_world_camera is None else transform_points(T_world_camera, points)


def frame_points(frame: RGBDFrame, instance_id: Optional[int] = None) -> np.ndarray:
    """World points of a frame, of one instance (``instance_mask == instance_id``) or all."""
    mask = None
    if instance_id is not None:
        if frame.instance_mask is None:
            raise InputValueError(f"frame {frame.index}: has no instance mask")
        mask = frame.instance_mask == instance_id
    return backproject(frame.depth, frame.intrinsics, frame.T_world_camera, mask)


# Voxel keys pack three 21-bit signed indices into one int64: |index| < 2^20
# voxels, i.e. +-2 km at 2 mm voxels, far beyond any indoor scene.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    idx = np.floor(points / voxel_size).astype(np.int64) + _KEY_OFFSET
    if idx.size and (idx.min() < 0 or idx.max() >= (1 << _KEY_BITS)):
        raise InputValueError(f"voxel_downsample: points span more than 2^21 voxels of {voxel_size} m")
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Keep one point (the first) per cubic voxel of side ``voxel_size`` metres.

    A kept point is a measured point, not a centroid, so extents are not
    shrunk; each surface patch counts once however many frames saw it.
    """
    if len(points) == 0:
        return points.reshape(0, 3)
    _, first = np.unique(_voxel_keys(points, voxel_size), return_index=True)
    return points[np.sort(first)]


def remove_isolated(points: np.ndarray, radius: float, min_neighbors: int) -> np.ndarray:
    """Drop points with fewer than ``min_neighbors`` others within ``radius`` metres (flying pixels)."""
    if len(points) == 0:
        return points
    from scipy.spatial import cKDTree

    # workers=-1: the per-point counts are independent, so every core counts a share
    # (same counts; the mapper refits an object's box this way at every keyframe).
    counts = cKDTree(points).query_ball_point(points, radius, return_length=True, workers=-1) - 1
    return points[counts >= min_neighbors]


class PointFusion:
    """Accumulates an object's points over frames, one point per voxel.

    The fused cloud is what ``voxel_downsample`` of all points added so far,
    in order, returns (the first point of each voxel, in the order of first
    occurrence), kept up to date incrementally: the sorted voxel keys of the
    fused cloud are kept, and an added cloud only contributes the first point
    of each voxel not yet occupied. An addition costs a sort of the new points
    and a merge, instead of re-sorting everything seen so far (association
    asks for the fused cloud after every observation; issue 10).

    ``compact_every`` is kept for checkpoints written before the incremental
    fusion (``_chunks`` then held up to that many separately downsampled
    chunks); the cloud is now always one chunk once read.
    """

    def __init__(self, voxel_size: float = 0.002, compact_every: int = 16):
        self.voxel_size = voxel_size
        self.compact_every = compact_every
        self._chunks: list[np.ndarray] = []
        self._keys: Optional[np.ndarray] = None  # sorted voxel keys of _chunks[0], when fused
        self._preview: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]] = None  # (points, fused, keys)

    @classmethod
    def from_chunks(cls, chunks, voxel_size: float = 0.002, compact_every: int = 16) -> "PointFusion":
        """A fusion holding ``chunks`` ((n_i, 3) point arrays, as :attr:`chunks` gave them; a checkpoint's),
        fused at the first use."""
        fusion = cls(voxel_size, compact_every)
        fusion._chunks = list(chunks)
        return fusion

    @property
    def chunks(self) -> list:
        """The stored point arrays (one, the fused cloud, once fused; what a checkpoint keeps)."""
        return list(self._chunks)

    def _fused(self) -> tuple[np.ndarray, np.ndarray]:
        """The fused cloud and its sorted voxel keys (fusing restored chunks first)."""
        if self._keys is None or len(self._chunks) != 1:
            points = voxel_downsample(np.concatenate(self._chunks), self.voxel_size) if self._chunks else np.zeros((0, 3))
            self._chunks = [points] if len(points) else []
            self._keys = np.sort(_voxel_keys(points, self.voxel_size)) if len(points) else np.zeros(0, dtype=np.int64)
        return (self._chunks[0] if self._chunks else np.zeros((0, 3))), self._keys

    def merged_with(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) the fused cloud as it would be after ``add(points)``, without adding them.

        Equal to ``voxel_downsample(np.concatenate([self.points(), points]))``.
        The result is remembered: adding the very same ``points`` array next
        (the same object, unmodified) takes it over instead of computing it again.
        """
        fused, keys = self._fused()
        if len(points) == 0:
            return fused
        new_keys = _voxel_keys(points, self.voxel_size)
        unique_keys, first = np.unique(new_keys, return_index=True)
        fresh = np.ones(len(unique_keys), dtype=bool)
        if len(keys):
            at = np.minimum(np.searchsorted(keys, unique_keys), len(keys) - 1)
            fresh = keys[at] != unique_keys
        order = np.sort(first[fresh])  # the new voxels' first points, in the order they came
        if not len(order):
            merged = fused
        else:  # (no concatenation with an empty float64 cloud: the dtype stays the points')
            merged = np.concatenate([fused, points[order]]) if len(fused) else points[order]
        merged_keys = np.insert(keys, np.searchsorted(keys, unique_keys[fresh]), unique_keys[fresh])
        self._preview = (points, merged, merged_keys)
        return merged

    def add(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        if self._preview is None or self._preview[0] is not points:
            self.merged_with(points)
        _, merged, merged_keys = self._preview
        self._preview = None
        self._chunks, self._keys = [merged], merged_keys

    def points(self) -> np.ndarray:
        """(n_points, 3) fused points, one per voxel (the fusion's own array: do not modify it)."""
        return self._fused()[0]


def point_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (min, max) of (n_points, 3) points, ``points.min(axis=0)`` and ``points.max(axis=0)``.

    Reduced along contiguous rows of the transposed points: numpy reduces axis
    0 of an (n, 3) array three values at a time, 20x slower for a fused cloud
    (0.6 against 0.03 ms at 8000 points; association takes a track's extent
    for every cloud test). Minima and maxima are exact, so the values are the same.
    """
    columns = np.ascontiguousarray(np.asarray(points).T)
    return columns.min(axis=1), columns.max(axis=1)


def robust_bounds(points: np.ndarray, tail: float = 0.001) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis (lo, hi) percentiles leaving a fraction ``tail`` of the points out on each side."""
    if len(points) == 0:
        raise InputValueError("robust_bounds: no points")
    if tail == 0:
        # The 0th and 100th percentiles of finite points are their extremes (np.percentile
        # interpolates there with weight 0), found without its partitions (the mapper's
        # default tail, ~200 boxes a room sequence).
        return point_bounds(points)
    lo = np.percentile(points, 100.0 * tail, axis=0)
    hi = np.percentile(points, 100.0 * (1.0 - tail), axis=0)
    return lo, hi


def fit_box(
    points_world: np.ndarray,
    T_world_frame: np.ndarray,
    *,
    tail: float = 0.0,
    isolated_radius: Optional[float] = 0.006,
    min_neighbors: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """The box of a point set with the axes of a given frame.

    The points are expressed in ``T_world_frame``'s axes, isolated points are
    dropped, and the box spans the ``tail`` / ``1 - tail`` percentiles on
    each axis. The returned pose has the frame's rotation and the box centre
    as origin (docs/design.md's object frame).

    Args:
        points_world: (n_points, 3) metres; best voxel-downsampled (PointFusion).
        T_world_frame: (4, 4) rigid; only its rotation matters for the result.
        tail: fraction of points left out at each end of each axis; 0 suits
            rendered depth, noisy sensor depth wants ~0.001-0.01.
        isolated_radius: radius in metres for remove_isolated (None: keep all).
        min_neighbors: for remove_isolated.

    Returns:
        T_world_object (4, 4) float64 and size (3,) float64 full extents in metres.
    """
    R, t = T_world_frame[:3, :3], T_world_frame[:3, 3]
    local = (points_world - t) @ R
    if isolated_radius is not None:
        local = remove_isolated(local, isolated_radius, min_neighbors)
    lo, hi = robust_bounds(local, tail)
    T = np.array(T_world_frame, dtype=np.float64, copy=True)
    T[:3, 3] = R @ ((lo + hi) / 2.0) + t
    return T, hi - lo


def fuse_frames(frames: Iterable[RGBDFrame], instance_id: int, voxel_size: float = 0.002) -> np.ndarray:
    """Fused world points of one instance id over frames (ids consistent across them)."""
    fusion = PointFusion(voxel_size)
    for frame in frames:
        if frame.instance_mask is not None:
            fusion.add(frame_points(frame, instance_id))
    return fusion.points()



# --------------------------------------------------------------------------- sensor depth clean-up


def erode_at_depth_edges(mask: np.ndarray, depth: np.ndarray, jump_fraction: float, radius: int) -> np.ndarray:
    """``mask`` less its pixels that lie behind a depth edge: those with a pixel within ``radius``
    pixels nearer by more than ``jump_fraction`` of their depth.

    A segmenter's mask boundary is a few pixels off the object's outline, and
    where the outline is a depth discontinuity the mask pixels beyond it are
    background (the wall behind) or flying pixels between the two depths:
    back-projected they stretch the object's cloud along the view ray. Only
    the far side goes: the object's own silhouette pixels (the near side)
    stay, so its extents do not shrink; edges between the object and its
    support (continuous depth) are no edges. Relative to the depth because a
    sensor's depth noise and step grow with it (z^2 for triangulation);
    invalid pixels (depth 0) are never the nearer pixel.
    """
    if radius <= 0:
        return mask
    import cv2

    if depth.shape != mask.shape:
        raise InputValueError(f"erode_at_depth_edges: depth {depth.shape} and mask {mask.shape} differ")
    finite = np.where(depth > 0, depth, np.inf).astype(np.float32)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    nearest = cv2.erode(finite, kernel, borderType=cv2.BORDER_REPLICATE)  # grey erosion: the window's minimum
    return mask & ~(depth > nearest * (1.0 + jump_fraction))


def depth_mode_inliers(z: np.ndarray, n_mads: float, min_window: float) -> np.ndarray:
    """(n,) bool: depths within ``max(min_window, n_mads * 1.4826 * MAD)`` metres of their median.

    The median of a detection's depths is the object's (it covers most of the
    mask); pixels far behind or in front of it are background seen through
    the mask or an occluder. 1.4826 * MAD is the standard deviation of a
    normal distribution, so ``n_mads`` counts sigmas.
    """
    if len(z) == 0:
        return np.zeros(0, dtype=bool)
    median = np.median(z)
    window = max(min_window, n_mads * 1.4826 * float(np.median(np.abs(z - median))))
    return np.abs(z - median) <= window


class PlaneModel:
    """A plane ``n . x + d = 0`` for scikit-image's ``measure.ransac``: fitted
    to (n, 3) points by least squares (the normal is the direction of least
    spread, from an SVD), residuals the points' distances. ``params`` is
    (4,) ``(nx, ny, nz, d)`` with a unit normal. Both of scikit-image's model
    protocols (``from_estimate``, and the older ``estimate``) are provided."""

    def __init__(self):
        self.params = None

    def estimate(self, points: np.ndarray) -> bool:
        points = np.asarray(points, dtype=np.float64)
        if len(points) < 3:
            return False
        centre = points.mean(axis=0)
        _, singular, vt = np.linalg.svd(points - centre, full_matrices=False)
        if len(singular) < 2 or not singular[1] > 1e-12:  # collinear: no plane
            return False
        normal = vt[-1]
        self.params = np.concatenate([normal, [-float(normal @ centre)]])
        return True

    @classmethod
    def from_estimate(cls, points: np.ndarray) -> "PlaneModel":
        model = cls()
        model.estimate(points)
        return model

    def __bool__(self) -> bool:
        return self.params is not None

    def residuals(self, points: np.ndarray) -> np.ndarray:
        return np.abs(np.asarray(points, dtype=np.float64) @ self.params[:3] + self.params[3])


def fit_support_plane(
    surround: np.ndarray,
    object_points: np.ndarray,
    threshold: float,
    up: Optional[np.ndarray] = None,
    max_tilt_deg: float = 20.0,
    min_inlier_fraction: float = 0.3,
    min_inliers: int = 20,
) -> Optional[np.ndarray]:
    """The plane an object stands on, from the points around it; None when there is none.

    RANSAC (scikit-image's ``measure.ransac`` with :class:`PlaneModel`,
    ``threshold`` metres, 100 trials, seeded; scikit-image rather than
    open3d so that it runs where open3d is absent, as on CUDA machines) on
    ``surround`` (points next to the object: its support shows there). The
    plane counts when it holds ``min_inlier_fraction`` of them (and
    ``min_inliers``) and its normal towards the object is within
    ``max_tilt_deg`` of ``up`` (same frame as the points); without ``up``,
    the object's median point must lie more than ``threshold`` above it
    (not the object's own face).

    Args:
        surround: (n, 3) metres.
        object_points: (m, 3) metres, the object's points, same frame.

    Returns:
        (4,) float64 ``(nx, ny, nz, d)``, unit normal towards the object:
        ``points @ n + d`` is the height above the plane.
    """
    if len(surround) < max(min_inliers, 3) or len(object_points) == 0:
        return None
    from skimage.measure import ransac

    points = np.ascontiguousarray(surround, dtype=np.float64)
    # rng 0: the same plane for the same points
    model, inliers = ransac(points, PlaneModel, min_samples=3, residual_threshold=float(threshold), max_trials=100, rng=0)
    if model is None or inliers is None or int(inliers.sum()) < max(min_inliers, min_inlier_fraction * len(surround)):
        return None
    plane = np.asarray(model.params, dtype=np.float64)
    norm = np.linalg.norm(plane[:3])
    if not norm > 0:
        return None
    plane /= norm
    if np.median(object_points @ plane[:3] + plane[3]) < 0:
        plane = -plane
    if up is not None:
        # The normal towards the object points up: not the object's own top face (its points lie
        # below that), nor a wall. A thin object (a book at 3 m) may lie within the threshold.
        up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
        return plane if plane[:3] @ up >= np.cos(np.radians(max_tilt_deg)) else None
    # Without an up axis, the object must stand clear of the plane (not its own face).
    return plane if np.median(object_points @ plane[:3] + plane[3]) > threshold else None

"""A classical peer for the mapper: per-object TSDF fusion (open3d) of the frames the mapper gets.

For every instance id that the frames' detections name (the dataset's ids
*trusted*: one object per id, consistent across frames, which favours the
peer over the mapper's own association), the depth pixels of that id's mask
are fused into a truncated signed distance field of its own and meshed by
marching cubes. Depth outside the mask, invalid depth (0) and depth beyond
``max_depth`` are left out. The poses are the frames' ``T_world_camera``
(the poses a tracker reports, noisy where the scene has pose noise), the
depth is the frames' (noisy where the scene has sensor noise) and the masks
are the frames' (the segmenter's, ragged where the scene has mask noise):
exactly what the mapper reads.

Why open3d's tensor :class:`open3d.t.geometry.VoxelBlockGrid` rather than the
legacy ``ScalableTSDFVolume``: its integration takes the truncation as a
multiple of the voxel size (``trunc_voxel_multiplier``), so the setting reads
as it is documented here, and its mesh extraction has a weight threshold
(the legacy extraction meshes every voxel observed once); both are sparse
voxel-block hash grids (memory only near the surface) with the same
projective TSDF update.

Conventions: world and camera frames as in docs/design.md (OpenCV camera
axes, camera-to-world poses, metres; the centre of pixel (u, v) at (u, v)).
open3d's integration reads the pixel under a projected voxel by truncating
its coordinates (pixel i covers [i, i + 1)), so the principal point handed
to it is ours + 0.5.

open3d is imported only when fusing; without it :func:`fuse_objects` raises
:class:`~prenom_warp.base.errors.PrenomError` saying so
(:func:`open3d_available` tells beforehand).
"""

from __future__ import annotations

import collections
import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Iterable, Optional

import numpy as np

from prenom_warp.base.errors import InputTypeError, InputValueError, PrenomError
from prenom_warp.data.datasets.fusion import backproject

__all__ = [
    "TSDFConfig",
    "TSDFObject",
    "open3d_available",
    "fuse_objects",
    "peer_records",
    "run_tsdf_peer",
]


def _positive(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not np.isfinite(value) or value <= 0:
        raise InputValueError(f"TSDFConfig.{name}: expected a finite number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class TSDFConfig:
    """Settings of the TSDF peer.

    Attributes:
        voxel_size: metres (3 mm: the peer of issue-style comparisons, about
            the depth noise of a structured-light sensor at 1 m).
        trunc_voxels: the truncation distance as a multiple of the voxel size
            (4: 12 mm at 3 mm voxels). Chosen on two design scenes (seeds 5
            and 7, a mug, a ball and two books at 320x240, ideal,
            structured-light and stereo depth), none of the benchmark suite:
            3 voxels and 4 scored within 0.01-0.04 cm of Chamfer, 5 and 8
            worse on the mug's thin wall (the truncation band of the two
            sides of a thin wall overlap), and 4 leaves more margin for the
            noisy presets' depth error at 2-3 m.
        max_depth: metres; depth beyond is not fused (4 m: the upper end of a
            Kinect v1's specified range, 0.8-4 m; the suite's cameras orbit at
            0.8-3.5 m from the table's centre).
        min_frames: voxels fused from fewer frames than this are not meshed
            (each integration adds 1 to a voxel's weight; open3d meshes the
            voxels whose weight exceeds ``weight_threshold``, here
            ``min_frames - 0.5``). 2 drops what one frame alone saw (a
            flying pixel, a one-frame mask error); on the design scenes
            above it gave a Chamfer equal to or better than 4 (open3d's
            default threshold of 3) in 7 of 8 cases, by better completion.
        block_resolution: voxels per side of one hash block (open3d's
            default 16: 4.8 cm at 3 mm).
        min_pixels: a detection with fewer valid masked depth pixels than
            this is not fused (nothing to integrate).
    """

    voxel_size: float = 0.003
    trunc_voxels: float = 4.0
    max_depth: float = 4.0
    min_frames: int = 2
    block_resolution: int = 16
    min_pixels: int = 1

    def __post_init__(self):
        for name in ("voxel_size", "trunc_voxels", "max_depth"):
            object.__setattr__(self, name, _positive(getattr(self, name), name))
        for name in ("min_frames", "block_resolution", "min_pixels"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputValueError(f"TSDFConfig.{name}: expected an integer >= 1, got {value!r}")
            object.__setattr__(self, name, int(value))

    @property
    def truncation(self) -> float:
        """The truncation distance in metres."""
        return self.voxel_size * self.trunc_voxels

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class TSDFObject:
    """One fused object.

    Attributes:
        instance_id: its pixels' value in the instance masks.
        category: the label its detections carry most often (ties: the
            first seen).
        labels: label -> number of frames it was detected with that label.
        n_frames: frames whose detection of it was fused.
        mesh: world-frame ``trimesh.Trimesh`` (metres), or None when nothing
            crossed the zero level with enough weight.
    """

    instance_id: int
    category: str
    labels: dict
    n_frames: int
    mesh: Any


def open3d_available() -> bool:
    """Whether open3d can be imported (the peer needs it; the mapper does not)."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


def _open3d():
    try:
        import open3d as o3d
    except ImportError as error:
        raise PrenomError(f"the TSDF peer needs open3d, which cannot be imported here ({error}); pip install open3d") from None
    return o3d


def _check_frame(frame, where: str):
    from prenom_warp.base.frames import RGBDFrame

    if not isinstance(frame, RGBDFrame):
        raise InputTypeError(f"{where}: expected an RGBDFrame, got {type(frame).__name__}")
    if frame.T_world_camera is None:
        raise InputValueError(f"{where}: the frame has no camera pose (the peer fuses in the world frame)")
    if frame.detections and frame.instance_mask is None:
        raise InputValueError(f"{where}: detections without an instance mask")


def _world_points(depth: np.ndarray, frame, max_depth: float) -> np.ndarray:
    """(n, 3) world points (metres) of the pixels with depth in (0, max_depth] of ``depth`` (H, W)."""
    return backproject(depth, frame.intrinsics, np.asarray(frame.T_world_camera, dtype=np.float64), depth <= max_depth)


def _grid(o3d, config: TSDFConfig):
    o3c = o3d.core
    # The CPU hash map grows as blocks are activated; 1000 is only its start.
    return o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1,), (1,)),
        config.voxel_size, config.block_resolution, 1000, o3c.Device("CPU:0"),
    )


def _mesh(o3d, grid, config: TSDFConfig):
    import trimesh

    threshold = config.min_frames - 0.5  # weights are whole frames; open3d keeps weight > threshold
    weights = grid.attribute("weight").numpy()
    if weights.size == 0 or float(weights.max()) <= threshold:
        return None  # open3d's extraction fails on an empty result rather than returning one
    try:
        mesh = grid.extract_triangle_mesh(weight_threshold=threshold)
    except RuntimeError:  # open3d: weights above the threshold but no zero crossing among them (an empty mesh)
        return None
    if "positions" not in mesh.vertex or "indices" not in mesh.triangle:
        return None
    vertices = mesh.vertex.positions.numpy().astype(np.float64)
    faces = mesh.triangle.indices.numpy().astype(np.int64)
    if len(faces) == 0:
        return None
    vertices, faces = _canonical_order(vertices, faces)
    return trimesh.Trimesh(vertices, faces, process=False)


def _canonical_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same mesh with vertices sorted by (x, y, z) and faces by their vertices.

    open3d's parallel hash map hands out blocks in an order that changes from
    run to run; the evaluation's seeded surface sampler picks triangles by
    index, so without a fixed order the same surface would score a little
    differently each time.
    """
    order = np.lexsort((vertices[:, 2], vertices[:, 1], vertices[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[faces]
    # Rotate each face to start at its smallest index (keeps its orientation), then sort the faces.
    first = np.argmin(faces, axis=1)
    faces = np.take_along_axis(faces, (first[:, None] + np.arange(3)[None]) % 3, axis=1)
    faces = faces[np.lexsort((faces[:, 2], faces[:, 1], faces[:, 0]))]
    return vertices[order], faces


def fuse_objects(frames: Iterable, config: TSDFConfig = TSDFConfig(), instance_ids: Optional[Iterable[int]] = None) -> list[TSDFObject]:
    """Fuse every detected instance of ``frames`` into a TSDF of its own and mesh it.

    Args:
        frames: RGBDFrames (depth (H, W) float32 metres, instance_mask (H, W)
            int32, detections naming the ids, T_world_camera (4, 4)
            camera-to-world); read once, in order (a dataset sequence is fine).
        config: :class:`TSDFConfig`.
        instance_ids: fuse only these ids (default: every detected id).

    Returns:
        One :class:`TSDFObject` per fused id, in order of first detection.

    Raises:
        PrenomError: open3d cannot be imported.
        InputTypeError, InputValueError: a frame that is not an RGBDFrame or
            has no pose.
    """
    if not isinstance(config, TSDFConfig):
        raise InputTypeError(f"config: expected a TSDFConfig, got {type(config).__name__}")
    o3d = _open3d()
    o3c = o3d.core
    wanted = None if instance_ids is None else {int(i) for i in instance_ids}
    grids: dict = {}
    labels: dict = collections.defaultdict(collections.Counter)
    counts: collections.Counter = collections.Counter()
    for k, frame in enumerate(frames):
        _check_frame(frame, f"frame {k}")
        detections = [d for d in frame.detections if wanted is None or int(d.instance_id) in wanted]
        if not detections:
            continue
        K = frame.intrinsics.K.copy()
        K[0, 2] += 0.5  # open3d truncates projected pixel coordinates (module docstring)
        K[1, 2] += 0.5
        intrinsic = o3c.Tensor(K)
        extrinsic = o3c.Tensor(np.linalg.inv(np.asarray(frame.T_world_camera, dtype=np.float64)))
        depth = np.asarray(frame.depth, dtype=np.float32)
        for detection in detections:
            iid = int(detection.instance_id)
            inside = frame.instance_mask == iid
            masked = np.where(inside, depth, np.float32(0.0))
            points = _world_points(masked, frame, config.max_depth)
            if len(points) < config.min_pixels:
                continue
            image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(masked)))
            grid = grids.get(iid)
            if grid is None:
                grid = grids[iid] = _grid(o3d, config)
            # The blocks to allocate from every masked pixel's point: open3d's depth-image overload samples
            # every 4th pixel, which misses the blocks of a small mask (and aborts when it touches none).
            cloud = o3d.t.geometry.PointCloud(o3c.Tensor(points.astype(np.float32)))
            blocks = grid.compute_unique_block_coordinates(cloud, config.trunc_voxels)
            grid.integrate(blocks, image, intrinsic, extrinsic, 1.0, config.max_depth, config.trunc_voxels)
            labels[iid][str(detection.label)] += 1
            counts[iid] += 1
    objects = []
    for iid, grid in grids.items():
        votes = labels[iid]
        category = max(votes, key=lambda label: votes[label])  # Counter keeps first-seen order among ties
        objects.append(TSDFObject(iid, category, dict(votes), int(counts[iid]), _mesh(o3d, grid, config)))
    return objects


def _upright_box(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_world_object (4, 4), size (3,)): the smallest box about the world z axis around ``vertices`` (n, 3)."""
    import cv2

    (cx, cy), (w, h), angle = cv2.minAreaRect(np.ascontiguousarray(vertices[:, :2], dtype=np.float32))
    yaw = np.radians(angle)
    z_lo, z_hi = float(vertices[:, 2].min()), float(vertices[:, 2].max())
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [cx, cy, 0.5 * (z_lo + z_hi)]
    return T, np.array([max(w, 1e-6), max(h, 1e-6), max(z_hi - z_lo, 1e-6)], dtype=np.float64)


def peer_records(objects: Iterable[TSDFObject]) -> tuple[list[dict], list]:
    """objects.json-style records and world meshes of fused objects, for :func:`~.evaluate.evaluate_objects`.

    Each record's box (``T_world_object``, ``size``, metres) is the smallest
    box about the world z axis (the mapper's default up) around the mesh
    (``cv2.minAreaRect`` of its vertices' x, y; z from their range); an
    object without a mesh gets none and cannot be matched (it counts as
    spurious, its ground truth as missed).

    Returns:
        (records, meshes): the records of the objects with a mesh (``id`` the
        instance id, ``category``, ``T_world_object``, ``size``, ``prior``
        False, ``n_observations``) and their meshes, in the same order.
    """
    records, meshes = [], []
    for obj in objects:
        if obj.mesh is None:
            continue
        T, size = _upright_box(np.asarray(obj.mesh.vertices))
        records.append(dict(id=int(obj.instance_id), category=obj.category, T_world_object=T.tolist(), size=size.tolist(),
                            prior=False, n_observations=int(obj.n_frames), labels=dict(obj.labels), mesh=None))
        meshes.append(obj.mesh)
    return records, meshes


def run_tsdf_peer(scene, config: TSDFConfig = TSDFConfig()) -> dict:
    """Fuse a dataset sequence's objects as the mapper would read them (``open_sequence(scene)``).

    Args:
        scene: a dataset sequence folder (any format :func:`prenom_warp.data.datasets.open_sequence` reads).

    Returns:
        ``{"records", "meshes", "objects" (the TSDFObjects, meshless ones
        included), "seconds" (fusion and meshing), "n_frames"}``.
    """
    from prenom_warp.data.datasets import open_sequence

    sequence = open_sequence(scene)
    start = time.perf_counter()
    objects = fuse_objects(sequence, config)
    records, meshes = peer_records(objects)
    return dict(records=records, meshes=meshes, objects=objects, seconds=time.perf_counter() - start, n_frames=len(sequence))

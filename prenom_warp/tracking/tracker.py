"""Camera tracking: frame-to-keyframe RGB-D odometry, keyframes by motion, keyframes aligned to the fused model.

For each frame (:meth:`Tracker.track`):

1. **Odometry** against the current keyframe: dense photometric + geometric
   alignment (:mod:`.odometry`: open3d's ``compute_rgbd_odometry`` with the
   hybrid term, or its torch twin :mod:`.dense`), coarse to fine, started
   from the constant-velocity prediction.
2. **Lost frames**: a frame is lost, reported and not given a pose when it
   has too few valid depth pixels (``min_valid_fraction``), when the
   alignment is not finite or not successful, when too few of its pixels
   find an inlier in the keyframe (``min_fitness``: the view overlaps too
   little or the optimiser converged elsewhere), or when its pose jumps
   farther from the last tracked one than a hand-held camera moves between
   frames (``max_frame_translation``, ``max_frame_rotation_deg``: the
   optimiser diverged). The next frame is tracked against the same keyframe
   from the last tracked pose.
3. **Keyframes** by motion: a tracked frame becomes the new keyframe when it
   is more than ``keyframe_translation`` metres or ``keyframe_rotation_deg``
   degrees from the keyframe, or its fitness fell below
   ``keyframe_fitness`` (the views start to separate).
4. **Frame-to-model**: a new keyframe is first aligned to the fused model of
   all keyframes so far (:mod:`.model`, point-to-plane ICP); the correction
   is taken when the ICP's fitness reaches ``min_icp_fitness`` and the
   correction stays below ``max_icp_correction_m`` / ``_deg`` (ICP's basin
   is a few centimetres). The keyframe is then fused into the model. This
   is what keeps the drift of chained odometry small.

The world frame: the first frame's pose when the recording has one (its
ground truth anchors the trajectory, so maps and annotations share a
frame), else the first camera's frame turned so that world +z is the
camera's image up (the first camera is assumed level, as ``--up
first-camera``). Frames in, poses out; :func:`track_frames` runs a tracker
on a background thread beside the consumer (the mapper).
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Optional

import numpy as np
from scipy.spatial.transform import Rotation

from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics, RGBDFrame
from .dense import OdometryConfig
from .metrics import trajectory_errors
from .model import PointModel, align_to_model, align_to_model_open3d
from .odometry import make_odometry, resolve_backend

__all__ = ["TrackingConfig", "Tracker", "track_frames", "LEVEL_CAMERA"]

# Camera-to-world rotation of a level camera looking along world +y: camera x -> world x,
# camera y (image down) -> world -z, camera z (forward) -> world +y.
LEVEL_CAMERA = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class TrackingConfig:
    """Tracker settings (module docstring); lengths in metres, angles in degrees.

    The thresholds were chosen on the dense synthetic orbit of scene seed 0
    and the real Cube Diorama room (docs/mapping.md, "Camera tracking").

    Attributes:
        backend: "auto" (torch, :func:`.odometry.resolve_backend` says why),
            "torch" (any device) or "open3d" (CPU; model ICP by open3d too).
        odometry: the alignment's levels, iterations and depth limits.
        keyframe_translation, keyframe_rotation_deg: motion from the
            keyframe that makes a new keyframe (0.1 m, 10 deg: the room's
            frames, 6 cm / 4 deg apart, give a keyframe every second frame
            or so, and each frame overlaps its keyframe by most of the view).
        keyframe_fitness: a frame whose fitness falls below this becomes a keyframe.
        min_valid_fraction: below this fraction of pixels with valid depth
            a frame is lost (nothing to align).
        min_fitness: below this inlier fraction an alignment is lost (right
            alignments of the orbit's neighbouring frames: 0.8-0.93; a view
            of the far side of the orbit, aligned from rest: 0.0-0.5).
        max_frame_translation, max_frame_rotation_deg: the largest jump from
            the last tracked pose that is not a divergence.
        model_icp: align new keyframes to the fused model.
        model_voxel, model_pixel_stride: the model's voxel (metres) and the
            keyframe pixels fused (every n-th in each direction).
        icp_max_distance, icp_iterations: the ICP's inlier distance and steps.
        min_icp_fitness, max_icp_correction_m, max_icp_correction_deg: when
            the ICP's correction is taken.
    """

    backend: str = "auto"
    odometry: OdometryConfig = OdometryConfig()
    keyframe_translation: float = 0.10
    keyframe_rotation_deg: float = 10.0
    keyframe_fitness: float = 0.7
    min_valid_fraction: float = 0.05
    min_fitness: float = 0.6
    max_frame_translation: float = 0.5
    max_frame_rotation_deg: float = 30.0
    model_icp: bool = True
    model_voxel: float = 0.01
    model_pixel_stride: int = 2
    icp_max_distance: float = 0.03
    icp_iterations: int = 10
    min_icp_fitness: float = 0.3
    max_icp_correction_m: float = 0.05
    max_icp_correction_deg: float = 3.0

    def __post_init__(self):
        for name in ("keyframe_translation", "keyframe_rotation_deg", "max_frame_translation", "max_frame_rotation_deg",
                     "model_voxel", "icp_max_distance", "max_icp_correction_m", "max_icp_correction_deg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise InputValueError(f"TrackingConfig.{name}: expected a positive number, got {value!r}")
        for name in ("keyframe_fitness", "min_valid_fraction", "min_fitness", "min_icp_fitness"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise InputValueError(f"TrackingConfig.{name}: expected a fraction in [0, 1], got {value!r}")
        if isinstance(self.odometry, dict):  # from a JSON/YAML config
            object.__setattr__(self, "odometry", OdometryConfig(**self.odometry))


def _motion(T: np.ndarray) -> tuple[float, float]:
    """Translation (metres) and rotation angle (degrees) of a rigid transform."""
    return float(np.linalg.norm(T[:3, 3])), float(np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()))


@dataclass
class _Keyframe:
    index: int
    pose: np.ndarray
    prepared: object


@dataclass
class Tracker:
    """Tracks a stream of RGB-D frames of one camera (module docstring).

    Args:
        intrinsics: the camera.
        config: TrackingConfig.
        device: torch device of the torch backend and the model ("cpu", "cuda").

    Attributes:
        backend: the backend in use ("open3d" or "torch").
        poses: frame index -> (4, 4) tracked T_world_camera.
        truth: frame index -> the frame's own pose, where it had one.
        keyframes: frame indices of the keyframes, in order.
        lost: one dict per lost frame (``frame_index``, ``reason``).
        icp: one dict per keyframe aligned to the model (``frame_index``,
            ``fitness``, ``correction_m``, ``correction_deg``, ``accepted``, ``reason``).
        seconds: time spent in :meth:`track`.
    """

    intrinsics: CameraIntrinsics
    config: TrackingConfig = TrackingConfig()
    device: str = "cpu"
    backend: str = field(init=False)
    poses: dict = field(init=False, default_factory=dict)
    truth: dict = field(init=False, default_factory=dict)
    keyframes: list = field(init=False, default_factory=list)
    lost: list = field(init=False, default_factory=list)
    icp: list = field(init=False, default_factory=list)
    seconds: float = field(init=False, default=0.0)

    def __post_init__(self):
        self.backend = resolve_backend(self.config.backend, self.device)
        self._odometry = make_odometry(self.backend, self.intrinsics, self.config.odometry, self.device)
        self._model = PointModel(self.config.model_voxel, self.config.model_pixel_stride, self.config.odometry.depth_max, self.device)
        self._keyframe: Optional[_Keyframe] = None
        self._last: Optional[np.ndarray] = None  # last tracked pose
        self._velocity = np.eye(4)  # motion between the last two tracked frames (T_prev_last)
        self._n_frames = 0

    # ---- per frame ---------------------------------------------------------------------

    def track(self, frame: RGBDFrame) -> Optional[np.ndarray]:
        """The frame's T_world_camera (4, 4) float64, or None if it is lost (then listed in :attr:`lost`)."""
        start = time.perf_counter()
        try:
            return self._track(frame)
        finally:
            self.seconds += time.perf_counter() - start

    def _track(self, frame: RGBDFrame) -> Optional[np.ndarray]:
        cfg = self.config
        self._n_frames += 1
        if frame.T_world_camera is not None:
            self.truth[frame.index] = np.asarray(frame.T_world_camera, dtype=np.float64)
        valid = float(np.count_nonzero((frame.depth > cfg.odometry.depth_min) & (frame.depth < cfg.odometry.depth_max))) / frame.depth.size
        if valid < cfg.min_valid_fraction:
            return self._lose(frame, f"too few valid depth pixels ({100 * valid:.1f} % < min_valid_fraction {100 * cfg.min_valid_fraction:.0f} %)")
        prepared = self._odometry.prepare(frame)
        if self._keyframe is None:
            pose = self.truth.get(frame.index, LEVEL_CAMERA)
            self._new_keyframe(frame, prepared, pose, refine=False)
            return self._accept(frame, pose)
        kf = self._keyframe
        predicted = self._last @ self._velocity
        init = np.linalg.inv(kf.pose) @ predicted  # T_kf_frame
        result = self._odometry.align(prepared, kf.prepared, init)
        if not result.ok:
            return self._lose(frame, result.reason)
        if result.fitness < cfg.min_fitness:
            return self._lose(frame, f"fitness {result.fitness:.2f} < min_fitness {cfg.min_fitness} against keyframe {kf.index}")
        pose = kf.pose @ result.T_target_source
        jump_m, jump_deg = _motion(np.linalg.inv(self._last) @ pose)
        if jump_m > cfg.max_frame_translation or jump_deg > cfg.max_frame_rotation_deg:
            return self._lose(frame, f"diverged: {jump_m:.2f} m / {jump_deg:.1f} deg from the last tracked frame "
                                     f"(max {cfg.max_frame_translation} m / {cfg.max_frame_rotation_deg} deg)")
        from_kf_m, from_kf_deg = _motion(result.T_target_source)
        if from_kf_m > cfg.keyframe_translation or from_kf_deg > cfg.keyframe_rotation_deg or result.fitness < cfg.keyframe_fitness:
            pose = self._new_keyframe(frame, prepared, pose, refine=cfg.model_icp)
        return self._accept(frame, pose)

    def _accept(self, frame: RGBDFrame, pose: np.ndarray) -> np.ndarray:
        if self._last is not None:
            self._velocity = np.linalg.inv(self._last) @ pose
        self._last = pose
        self.poses[frame.index] = pose
        return pose

    def _lose(self, frame: RGBDFrame, reason: str) -> None:
        self.lost.append(dict(frame_index=int(frame.index), reason=reason))
        self._velocity = np.eye(4)  # the motion since the last tracked frame is unknown
        return None

    def _new_keyframe(self, frame: RGBDFrame, prepared, pose: np.ndarray, refine: bool) -> np.ndarray:
        if refine and len(self._model):
            pose = self._refine(frame, pose)
        self._model.fuse(frame.depth, frame.intrinsics, pose)
        self._keyframe = _Keyframe(int(frame.index), pose, prepared)
        self.keyframes.append(int(frame.index))
        return pose

    def _refine(self, frame: RGBDFrame, pose: np.ndarray) -> np.ndarray:
        cfg = self.config
        align = align_to_model_open3d if self.backend == "open3d" else align_to_model
        result = align(self._model, frame.depth, frame.intrinsics, pose, cfg.icp_max_distance, cfg.icp_iterations, cfg.odometry.depth_max)
        record = dict(frame_index=int(frame.index), fitness=None, correction_m=None, correction_deg=None, accepted=False)
        if result is None:
            self.icp.append(dict(record, reason="no model point in view"))
            return pose
        moved_m, moved_deg = _motion(np.linalg.inv(pose) @ result.T_world_camera)
        record.update(fitness=result.fitness, correction_m=moved_m, correction_deg=moved_deg)
        if not np.all(np.isfinite(result.T_world_camera)):
            reason = "not finite"
        elif result.fitness < cfg.min_icp_fitness:
            reason = f"fitness {result.fitness:.2f} < min_icp_fitness {cfg.min_icp_fitness}"
        elif moved_m > cfg.max_icp_correction_m or moved_deg > cfg.max_icp_correction_deg:
            reason = f"correction {moved_m * 100:.1f} cm / {moved_deg:.2f} deg beyond the limit"
        else:
            self.icp.append(dict(record, accepted=True, reason="accepted"))
            return result.T_world_camera
        self.icp.append(dict(record, reason=reason))
        return pose

    # ---- the report ----------------------------------------------------------------------

    def report(self) -> dict:
        """JSON-safe summary: counts, lost frames and why, keyframes, the ICP's results, timing and,
        where the frames had their own poses, the tracked trajectory's errors against them."""
        tracked = sorted(self.poses)
        report = dict(
            backend=self.backend,
            device=str(self.device),
            frames=self._n_frames,
            tracked=len(tracked),
            keyframes=list(self.keyframes),
            lost=list(self.lost),
            icp=list(self.icp),
            icp_accepted=sum(r["accepted"] for r in self.icp),
            seconds=self.seconds,
            frames_per_second=self._n_frames / self.seconds if self.seconds > 0 else None,
            config=dataclasses.asdict(self.config),
        )
        paired = [i for i in tracked if i in self.truth]
        if len(paired) >= 2:
            # The first pose is the truth's (the anchor), so the frames share the world: errors without an alignment too.
            estimate = np.stack([self.poses[i] for i in paired])
            truth = np.stack([self.truth[i] for i in paired])
            report["errors"] = trajectory_errors(estimate, truth)
            report["errors"]["ate_unaligned"] = trajectory_errors(estimate, truth, align=False)["ate"]
        return report


def track_frames(frames: Iterable[RGBDFrame], tracker: Tracker, depth: int = 4) -> Iterator[RGBDFrame]:
    """Yield each tracked frame with its tracked pose, tracking on a background thread ``depth`` frames ahead.

    Tracking runs beside the consumer (the mapper's frame loop), not as a
    pass before it. Lost frames are not yielded (``tracker.lost`` says
    which and why); an error while tracking is raised at that frame's turn.
    Closing the generator stops the thread.
    """
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise InputValueError(f"depth: expected an integer >= 1, got {depth!r}")
    out: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for frame in frames:
                if stop.is_set():
                    return
                pose = tracker.track(frame)
                if pose is not None and not put(dataclasses.replace(frame, T_world_camera=pose)):
                    return
            put(done)
        except BaseException as error:  # noqa: BLE001 - handed to the consumer, raised there
            put(error)

    thread = threading.Thread(target=produce, name="tracking", daemon=True)
    thread.start()
    try:
        while True:
            item = out.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()

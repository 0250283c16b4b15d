"""The online multi-object mapper (paper, Section III-B).

RGB-D frames with poses and per-frame detections in; one canonically posed,
reconstructed object per physical object out:

1. association (:mod:`.association`) links each frame's detections to tracks
   without trusting dataset instance ids (``trust_ids`` opts in);
2. every track collects keyframes (:mod:`.keyframes`: a view is a keyframe
   of the object when the camera moved or turned enough since the object's
   last keyframe) and their line segments (:mod:`.object_state`);
3. a track is *ready* once seen ``min_observations`` times over an azimuth
   range of at least ``min_viewpoint_range_deg`` about the up axis;
4. a ready object gets its coarse 9-DoF state, is canonicalised when its
   category has a prior, and gets a trainer whose field starts from the
   prior or from a random initialisation (:mod:`.initialisation`);
5. training (:mod:`.scheduler`): in the real-time sequential setting, every
   frame grants a compute budget shared round-robin by the objects that are
   ready, so all objects advance while frames keep arriving; new keyframes
   join their trainer before its next step. In the offline mode frames are
   only associated; all objects are initialised after the last frame. Either
   way :meth:`Mapper.finish` then tops every object up to its training
   budget and extracts its mesh (:mod:`.meshing`).

The object state is frozen once training starts (RO-MAP does the same: the
NeRF's normalised frame must not move under it), unless the yaw re-check
restarts the object (:mod:`.initialisation`).

:class:`Mapper` coordinates these pieces and owns what they share: the
objects, the frame counter, the stage timings, the ``skipped`` report and
the checkpoints (:mod:`.resume`). Its settings are :class:`MapperConfig`
(:mod:`.config`); its objects are :class:`MappedObject` (:mod:`.mapped_object`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Optional

import numpy as np
import torch

from prenom_warp.base.frames import RGBDFrame
from prenom_warp.core.rays import ObjectState
from prenom_warp.core.trainer import TrainerConfig
from .association import Associator, observe
from .config import MapperConfig, MapperWarning
from .initialisation import ObjectInitialiser, lookup_prior
from .keyframes import KeyframeCollector
from .mapped_object import MappedObject
from .meshing import object_mesh
from .scheduler import StageTimer, TrainingScheduler

# MapperConfig, MappedObject, MapperWarning and lookup_prior live in their own modules; importable from here too.
__all__ = ["MapperConfig", "MappedObject", "Mapper", "MapperWarning", "lookup_prior"]


class Mapper:
    """The online mapper (module docstring).

    Args:
        config: MapperConfig.
        prior_lookup: ``category -> prior or None`` (default: :func:`lookup_prior`
            over ``config.prior_paths``; tests pass their own).
        checkpoint_path: the checkpoint file written every
            ``config.checkpoint_every`` frames (None: no checkpoints), in the
            background (:meth:`save_checkpoint`): the state is taken at that
            frame, the file is in place by the next checkpoint, by
            :meth:`wait_for_checkpoint` or when :meth:`finish` returns.
        run: JSON-safe identity of the run stored in each checkpoint (the
            sequence, its stride, ...); :meth:`from_checkpoint` refuses a
            checkpoint whose identity differs.
        warm_up: overrides ``config.warm_up`` (None: the config's): start the
            first training step's one-time work on a background thread now.

    Use :meth:`process_frame` per frame, then :meth:`finish`; or :meth:`run`.
    :meth:`from_checkpoint` continues an interrupted run at frame
    ``step_count``.

    Attributes:
        objects: track id -> MappedObject, in creation order.
        step_count: frames processed.
        finishing: True once :meth:`finish` has merged, dropped and
            initialised (a resumed finish skips that).
        state_config: the coarse-state settings in use: ``config.state``, its
            up axis taken from the first camera with ``up_from_first_pose``.
        associator, keyframe_collector, initialiser, scheduler, timer: the
            collaborators (:mod:`.association`, :mod:`.keyframes`,
            :mod:`.initialisation`, :mod:`.scheduler`).
        skipped: what was passed over, one dict per case, for run.json
            (degenerate input is reported, never dropped silently):
            ``kind="frame"`` (no detections: step, frame_index),
            ``kind="detection"`` (no usable cloud: step, frame_index,
            instance_id, label, n_mask_pixels, n_depth_pixels) and
            ``kind="track"`` (dropped at the end: id, label,
            n_observations, frame_indices); each with a ``reason``.
    """

    def __init__(
        self,
        config: MapperConfig = MapperConfig(),
        prior_lookup: Optional[Callable[[str], Any]] = None,
        *,
        checkpoint_path=None,
        run: Optional[dict] = None,
        warm_up: Optional[bool] = None,
    ):
        self.config = config
        self.checkpoint_path = checkpoint_path
        self.run_identity = dict(run or {})
        self.finishing = False
        self.device = torch.device(config.device)
        self.objects: dict[int, MappedObject] = {}
        self.step_count = 0
        self.state_config = config.state
        self.skipped: list[dict] = []
        self.associator = Associator(config.association)
        self.keyframe_collector = KeyframeCollector(config)
        self.initialiser = ObjectInitialiser(config, self.device, prior_lookup,
                                             warm_up=config.warm_up if warm_up is None else warm_up)
        self.timer = StageTimer(self.device, sync=config.sync_timings)
        self.scheduler = TrainingScheduler(config, self.timer)
        self._pending_checkpoint = None  # a PendingWrite while a checkpoint is written in the background

    @property
    def timings(self) -> dict:
        """Seconds per stage: association, keyframes, initialisation, training, meshing."""
        return self.timer.timings

    # ---- per frame ------------------------------------------------------------------

    def process_frame(self, frame: RGBDFrame) -> dict:
        """Associate one frame's detections, collect keyframes, start ready objects, train a slice.

        Returns:
            per-frame stats: ``step``, ``detections``, ``new``, ``objects``,
            ``training`` (objects that train), ``iterations`` (steps this frame).
        """
        if self.step_count == 0 and self.config.up_from_first_pose:
            up = -np.asarray(frame.T_world_camera)[:3, 1]
            self.state_config = dataclasses.replace(self.config.state, up=tuple(up))
        step = self.step_count
        self.step_count += 1
        start = time.perf_counter()
        lines = self.keyframe_collector.lines_later(frame, self.objects)
        if not frame.detections:
            self.skipped.append(dict(kind="frame", step=step, frame_index=frame.index, reason="no detections"))
        observations = []
        for detection in frame.detections:
            observation = observe(step, frame, detection, self.config.association, up=self.state_config.up)
            if observation is None:
                self.skipped.append(_skipped_detection(frame, step, detection, self.config.association.min_points))
            else:
                observations.append(observation)
        results = self.associator.associate(observations)
        self.timer.charge("association", start)
        start = time.perf_counter()
        self.keyframe_collector.collect(frame, step, results, self.objects, self.state_config, lines, digests=self._checkpoints_on())
        self._merge_tracks()
        self.timer.charge("keyframes", start)
        if not self.config.offline:
            seen = {track.id for _, track, _ in results}
            for obj in list(self.objects.values()):
                if not obj.initialised and obj.ready(self.config, self.state_config.up):
                    self._initialise(obj, reason="ready")
                elif obj.id in seen and (grown := self.initialiser.recheck_range(obj, self.state_config)) is not None:
                    start = time.perf_counter()
                    self.initialiser.recheck_yaw(obj, grown, self.step_count - 1, self.state_config)
                    self.timer.charge("initialisation", start)
        n_steps = 0 if self.config.offline else self.scheduler.train_slice(self.objects.values())
        if self.config.checkpoint_every and self.step_count % self.config.checkpoint_every == 0:
            self._checkpoint()
        return dict(
            step=step,
            detections=len(frame.detections),
            new=sum(how == "new" for _, _, how in results),
            objects=len(self.objects),
            training=sum(o.initialised for o in self.objects.values()),
            iterations=n_steps,
        )

    def _merge_tracks(self) -> None:
        keep = {i for i, o in self.objects.items() if o.initialised}
        for kept, removed in self.associator.merge_overlapping(keep):
            gone = self.objects.pop(removed.id, None)
            if gone is not None and kept.id in self.objects:
                self.objects[kept.id].absorb(gone)

    def _initialise(self, obj: MappedObject, reason: str) -> None:
        start = time.perf_counter()
        self.initialiser.initialise(obj, reason, self.step_count - 1, self.state_config)
        self.timer.charge("initialisation", start)

    # ---- an object's prior and training settings (ObjectInitialiser's) --------------------

    def prior(self, category: str):
        """The (cached) prior of a category, or None."""
        return self.initialiser.prior(category)

    def trainer_config(self, object_id: int, with_prior: bool = True) -> TrainerConfig:
        """The TrainerConfig of one object (:meth:`.ObjectInitialiser.trainer_config`)."""
        return self.initialiser.trainer_config(object_id, with_prior)

    def nerf_state(self, state: ObjectState) -> ObjectState:
        """The NeRF's box: the state's, enlarged by ``nerf_padding``."""
        return self.initialiser.nerf_state(state)

    # ---- the end ----------------------------------------------------------------------------

    def finish(self, progress: Optional[Callable[[MappedObject], None]] = None) -> list[MappedObject]:
        """Initialise the remaining objects, train each to its budget, extract meshes.

        Tracks seen fewer than ``min_output_observations`` times are dropped
        (spurious detections) and listed in :attr:`skipped`. ``progress`` is
        called after each object.

        Returns:
            The mapped objects, by id.
        """
        cfg = self.config
        if not self.finishing:  # a run resumed inside finish() did this before its checkpoint
            self._merge_tracks()
            for object_id, obj in list(self.objects.items()):
                if obj.n_observations < cfg.min_output_observations or not obj.keyframes:
                    self.skipped.append(_skipped_track(obj, cfg.min_output_observations))
                    del self.objects[object_id]
                elif not obj.initialised:
                    self._initialise(obj, reason="ready" if obj.ready(cfg, self.state_config.up) else "end of sequence")
            self.finishing = True
        for obj in self.objects.values():
            trained = self.scheduler.train_to_budget(obj)
            if trained and cfg.checkpoint_every:
                self._checkpoint()  # an interrupted finish redoes one object's training at most
            start = time.perf_counter()
            obj.mesh = object_mesh(obj, cfg)
            self.timer.charge("meshing", start)
            if progress is not None:
                progress(obj)
        self.wait_for_checkpoint()  # the last checkpoint is on disk (or its error raised) when finish returns
        return [self.objects[i] for i in sorted(self.objects)]

    def run(self, frames, progress: Optional[Callable[[dict], None]] = None) -> list[MappedObject]:
        """Map a whole sequence (an iterable of RGBDFrame): process every frame, then finish."""
        for frame in frames:
            stats = self.process_frame(frame)
            if progress is not None:
                progress(stats)
        return self.finish()

    # ---- checkpoints ------------------------------------------------------------------------

    def _checkpoints_on(self) -> bool:
        return self.checkpoint_path is not None and bool(self.config.checkpoint_every)

    def _checkpoint(self) -> None:
        if self.checkpoint_path is not None:
            # In the background: a room's checkpoint is about 90 MB, most of a second of hashing
            # and writing on a CPU, which the next frames' work no longer waits for.
            self.save_checkpoint(self.checkpoint_path, background=True)

    def save_checkpoint(self, path, background: bool = False) -> None:
        """Write the mapper's whole state atomically to ``path`` (:mod:`.resume`).

        ``background``: the state is taken now (copied), the file written on a
        background thread; :meth:`wait_for_checkpoint` (and the next
        checkpoint, and :meth:`finish`) wait for it and raise its error, if
        any. Until it is in place ``path`` holds the previous checkpoint, whole.
        """
        from .resume import save_mapper

        self.wait_for_checkpoint()  # one write at a time, in order
        if background:
            self._pending_checkpoint = save_mapper(self, path, background=True)
        else:
            save_mapper(self, path)

    def wait_for_checkpoint(self) -> None:
        """Block until a checkpoint being written in the background is on disk (re-raises a failed write's error)."""
        pending, self._pending_checkpoint = self._pending_checkpoint, None
        if pending is not None:
            pending.wait()

    @classmethod
    def from_checkpoint(
        cls,
        path,
        config: MapperConfig,
        frames: Callable[[int], RGBDFrame],
        *,
        prior_lookup: Optional[Callable[[str], Any]] = None,
        run: Optional[dict] = None,
        checkpoint_path="same",
    ) -> "Mapper":
        """The mapper of an interrupted run, to continue at frame ``step_count`` (:mod:`.resume`).

        Args:
            path: the checkpoint file.
            config: must equal the checkpoint's (``checkpoint_every`` and ``warm_up`` aside).
            frames: ``step -> RGBDFrame``, the run's ``step``-th frame (the
                keyframes' images are read back from the sequence, and checked
                against the checkpoint's digests).
            prior_lookup: as for the constructor.
            run: if given, must equal the checkpoint's run identity.
            checkpoint_path: where the resumed run checkpoints ("same": ``path``).

        Raises:
            CheckpointError: unreadable file, other settings, another sequence.
        """
        from .resume import load_mapper

        mapper = load_mapper(path, config, frames, prior_lookup=prior_lookup, run=run)
        mapper.checkpoint_path = path if checkpoint_path == "same" else checkpoint_path
        return mapper


# --------------------------------------------------------------------------- skipped input


def _skipped_detection(frame: RGBDFrame, step: int, detection, min_points: int) -> dict:
    """The ``skipped`` record of a detection whose cloud is too small to use (observe returned None)."""
    mask = frame.instance_mask == detection.instance_id
    n_pixels = int(np.count_nonzero(mask))
    n_depth = int(np.count_nonzero(mask & (frame.depth > 0)))
    if n_pixels == 0:
        reason = "empty mask"
    elif n_depth == 0:
        reason = "no valid depth under its mask"
    else:
        reason = f"fewer than min_points ({min_points}) cloud points: small, distant or truncated"
    return dict(
        kind="detection",
        step=step,
        frame_index=frame.index,
        instance_id=int(detection.instance_id),
        label=detection.label,
        n_mask_pixels=n_pixels,
        n_depth_pixels=n_depth,
        reason=reason,
    )


def _skipped_track(obj: MappedObject, min_output_observations: int) -> dict:
    """The ``skipped`` record of a track dropped at the end (seen too rarely: a spurious detection or a glimpse)."""
    if obj.n_observations < min_output_observations:
        reason = f"seen {obj.n_observations} time(s), fewer than min_output_observations ({min_output_observations})"
    else:
        reason = "no keyframe"
    return dict(
        kind="track",
        id=obj.id,
        label=obj.category,
        n_observations=obj.n_observations,
        frame_indices=[s.frame_index for s in obj.track.sightings],
        reason=reason,
    )

"""Checkpoint and resume of a mapping run: an interrupted run loses nothing.

A mapper checkpoint is one file of :mod:`prenom_warp.base.checkpoint` (safetensors
arrays + a JSON document, checksummed, written atomically; no pickle) holding
everything :meth:`Mapper.process_frame` and :meth:`Mapper.finish` read:

- the run: frames done (``step_count``), the round-robin counter
  (``scheduler.rotation``), the up axis in use, whether
  ``finish`` has started, timings, the ``skipped`` list, the caller's run
  identity (the sequence, its stride, ...);
- association: every track (id, label, sightings, the fused cloud's chunks,
  the centroid history, the last box, the state's box) in the associator's
  order, its next id and log;
- per object (in the mapper's order): its keyframes (step, frame index,
  instance id, 2D box, line segments and a SHA-256 digest of the frame's
  data), the state, the info record, the training done; once initialised
  the trainer: its field's parameters, Adam's moments and step counts, the
  iteration counter (the trainer's random draws are counter-based streams
  of its seed and iteration; a trainer with a torch generator also gets the
  generator's state), the sampling grid, and which keyframes it trains on
  or has still to receive.

The keyframes' images are not stored: they are read back from the sequence
(``frames(step)``) and must match their digests. The mapper draws no random
numbers of its own (the canonicalisation samples from its config's seed), so
the trainers' generators are its whole RNG state. Resumed at a checkpoint,
the mapper consumes every random stream in the same order as the
uninterrupted run, and on the CPU gives the same result bit for bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from typing import Any, Callable, Optional, Union

import numpy as np
import torch

from prenom_warp.base.checkpoint import (
    CheckpointError,
    PendingWrite,
    canonical_json,
    load_checkpoint,
    save_checkpoint,
    save_checkpoint_in_background,
)
from prenom_warp.data.datasets.fusion import PointFusion
from prenom_warp.base.errors import PrenomError
from prenom_warp.base.frames import RGBDFrame
from prenom_warp.core.trainer import ObjectTrainer, TrainingView, with_legacy_trainer_settings
from .association import Sighting, Track
from .mapped_object import Keyframe, MappedObject
from .object_state import LineObservation
from .output import json_safe

__all__ = ["MAPPER_CHECKPOINT_VERSION", "CHECKPOINT_NAME", "save_mapper", "load_mapper", "frame_digest"]

MAPPER_CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "mapper.safetensors"
_KIND = "mapper"
# Settings that may change between the interrupted and the resumed run (neither changes a result).
_FREE_KEYS = ("checkpoint_every", "warm_up")


def frame_digest(view: TrainingView) -> str:
    """SHA-256 of the frame data a keyframe trains on: images, mask, pose and camera."""
    h = hashlib.sha256()
    for a in (view.rgb, view.depth, view.instance_mask, view.T_world_camera, view.intrinsics.K):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode("ascii"))
        h.update(a.tobytes())
    return h.hexdigest()


def _prior_digest(prior) -> Optional[str]:
    """SHA-256 of a prior's parameters and grid (None: no prior); a resumed run must find the same prior."""
    if prior is None:
        return None
    h = hashlib.sha256()
    for name in ("parameters", "density_grid"):
        value = getattr(prior, name, None)
        if value is not None:
            h.update(np.ascontiguousarray(torch.as_tensor(value).detach().cpu().numpy()).tobytes())
    return h.hexdigest()


def _box(box) -> list:
    return [v.item() if hasattr(v, "item") else v for v in box]


# --------------------------------------------------------------------------- writing


def _track_state(track: Track, arrays: dict) -> dict:
    key = f"track{track.id}"
    chunks = track.fusion.chunks
    for k, chunk in enumerate(chunks):
        arrays[f"{key}.chunk{k}"] = chunk
    arrays[f"{key}.centroids"] = np.asarray(track.centroid_history, dtype=np.float64).reshape(-1, 3)
    arrays[f"{key}.camera_centres"] = np.asarray([s.camera_centre for s in track.sightings], dtype=np.float64).reshape(-1, 3)
    arrays[f"{key}.supports"] = track.supports
    if track.box is not None:
        arrays[f"{key}.box_T"], arrays[f"{key}.box_size"] = np.asarray(track.box[0]), np.asarray(track.box[1])
    return dict(
        id=track.id,
        label=track.label,
        instance_id=int(track.instance_id),
        sightings=[dict(step=s.step, frame_index=s.frame_index, instance_id=int(s.instance_id), box=_box(s.box), n_points=int(s.n_points))
                   for s in track.sightings],
        n_chunks=len(chunks),
        voxel_size=track.fusion.voxel_size,
        compact_every=track.fusion.compact_every,
        has_box=track.box is not None,
        last_step=track.last_step,
        last_box=_box(track.last_box),
    )


def _keyframe_state(keyframe, key: str, arrays: dict, digests: dict) -> dict:
    if keyframe.digest is None:  # once per frame, cached on the keyframe
        if keyframe.digest_future is not None:  # computed in the background (KeyframeCollector)
            keyframe.digest = keyframe.digest_future.result()
        elif keyframe.step in digests:
            keyframe.digest = digests[keyframe.step]
        else:
            keyframe.digest = frame_digest(keyframe.view)
        digests[keyframe.step] = keyframe.digest
    lines = keyframe.lines
    for name in ("anchors", "angles", "lengths", "R_camera_world"):
        arrays[f"{key}.{name}"] = np.asarray(getattr(lines, name), dtype=np.float64)
    return dict(step=keyframe.step, frame_index=int(keyframe.frame_index), instance_id=keyframe.view.object_id,
                box=list(keyframe.view.box), digest=keyframe.digest, fx=lines.fx, fy=lines.fy)


def _trainer_state(obj, key: str, arrays: dict) -> dict:
    trainer = obj.trainer
    for k, p in enumerate(trainer.field.parameters()):
        arrays[f"{key}.param{k}"] = p.detach()
    for k, state in trainer.optimizer.state_dict()["state"].items():
        for name, value in state.items():
            arrays[f"{key}.adam{k}.{name}"] = torch.as_tensor(value)
    generator = getattr(trainer, "generator", None)  # a trainer drawing from a torch generator
    if generator is not None:
        arrays[f"{key}.generator"] = generator.get_state()
    if trainer.density_grid is not None:
        arrays[f"{key}.density_grid"] = trainer.density_grid
    by_view = {id(k.view): i for i, k in enumerate(obj.keyframes)}
    return dict(
        iteration=trainer.iteration,
        views=[by_view[id(v)] for v in trainer.views],
        n_parameters=len(list(trainer.field.parameters())),
        has_grid=trainer.density_grid is not None,
    )


def _object_state(obj, arrays: dict, digests: dict) -> dict:
    key = f"object{obj.id}"
    by_view = {id(k.view): i for i, k in enumerate(obj.keyframes)}
    doc = dict(
        id=obj.id,
        keyframes=[_keyframe_state(k, f"{key}.keyframe{i}", arrays, digests) for i, k in enumerate(obj.keyframes)],
        pending=[by_view[id(v)] for v in obj.pending_views],
        iterations=obj.iterations,
        train_seconds=obj.train_seconds,
        info=json_safe(obj.info),
        prior=_prior_digest(obj.prior),
        trainer=None,
    )
    if obj.state is not None:
        arrays[f"{key}.T_world_object"], arrays[f"{key}.size"] = obj.state.T_world_object, obj.state.size
    if obj.trainer is not None:
        doc["trainer"] = _trainer_state(obj, key, arrays)
    return doc


def _config_dict(config) -> dict:
    data = config.to_dict()
    for key in _FREE_KEYS:
        data.pop(key, None)
    return data


def save_mapper(mapper, path, background: bool = False) -> Union[pathlib.Path, PendingWrite]:
    """Write ``mapper``'s state to ``path`` atomically (module docstring).

    ``background``: take the state now but write it on the checkpoint
    writer's thread (:func:`~prenom_warp.base.checkpoint.write_archive_in_background`);
    returns the PendingWrite to wait on instead of the path.
    """
    arrays: dict = {}
    digests: dict = {}
    associator = mapper.associator
    track_ids = {t.id for t in associator.tracks}
    missing = [i for i, o in mapper.objects.items() if o.track.id not in track_ids]
    if missing:  # cannot happen: merged tracks leave both lists
        raise CheckpointError(f"objects {missing} have no live track")
    document = dict(
        kind=_KIND,
        mapper_version=MAPPER_CHECKPOINT_VERSION,
        config=_config_dict(mapper.config),
        run=json_safe(mapper.run_identity),
        step_count=mapper.step_count,
        rotation=mapper.scheduler.rotation,
        finishing=mapper.finishing,
        up=list(mapper.state_config.up),
        timings=dict(mapper.timings),
        skipped=json_safe(mapper.skipped),
        associator=dict(next_id=associator.next_id, log=json_safe(associator.log),
                        tracks=[_track_state(t, arrays) for t in associator.tracks]),
        objects=[_object_state(o, arrays, digests) for o in mapper.objects.values()],
    )
    return (save_checkpoint_in_background if background else save_checkpoint)(path, arrays, document)


# --------------------------------------------------------------------------- reading


def _array(arrays: dict, name: str, dtype=None) -> np.ndarray:
    if name not in arrays:
        raise CheckpointError(f"array {name!r} is missing")
    return np.array(arrays[name], dtype=dtype)  # a writable copy


def _restore_track(doc: dict, arrays: dict) -> Track:
    key = f"track{doc['id']}"
    centres = _array(arrays, f"{key}.camera_centres")
    sightings = [
        Sighting(int(s["step"]), int(s["frame_index"]), int(s["instance_id"]), tuple(s["box"]), centres[i].copy(), int(s["n_points"]))
        for i, s in enumerate(doc["sightings"])
    ]
    chunks = [_array(arrays, f"{key}.chunk{k}") for k in range(int(doc["n_chunks"]))]
    fusion = PointFusion.from_chunks(chunks, float(doc["voxel_size"]), int(doc["compact_every"]))
    box = (_array(arrays, f"{key}.box_T"), _array(arrays, f"{key}.box_size")) if doc["has_box"] else None
    # Checkpoints written before tracks kept their support planes have none.
    supports = _array(arrays, f"{key}.supports") if f"{key}.supports" in arrays else None
    return Track.restored(doc["id"], doc["label"], doc["instance_id"], sightings, fusion, _array(arrays, f"{key}.centroids"), box,
                          doc["last_step"], doc["last_box"], supports)


class _Frames:
    """The run's frames by step, each read once, checked against the keyframes' digests."""

    def __init__(self, frames: Callable[[int], RGBDFrame]):
        self._frames, self._cache = frames, {}

    def __call__(self, step: int) -> RGBDFrame:
        if step not in self._cache:
            self._cache[step] = self._frames(step)
        return self._cache[step]

    def view(self, object_id: int, doc: dict) -> TrainingView:
        frame = self(int(doc["step"]))
        if frame.index != doc["frame_index"]:
            raise CheckpointError(
                f"object {object_id}: keyframe of step {doc['step']} was frame {doc['frame_index']} of the sequence, now frame "
                f"{frame.index}: another sequence or other --stride/--max-frames"
            )
        view = TrainingView(frame.rgb, frame.depth, frame.instance_mask, int(doc["instance_id"]), frame.intrinsics,
                            frame.T_world_camera, tuple(doc["box"]))
        if frame_digest(view) != doc["digest"]:
            raise CheckpointError(f"object {object_id}: frame {frame.index} (step {doc['step']}) differs from the one the checkpointed run saw")
        return view


def _restore_keyframe(doc: dict, key: str, arrays: dict, view: TrainingView) -> Keyframe:
    lines = LineObservation(
        anchors=_array(arrays, f"{key}.anchors").reshape(-1, 3),
        angles=_array(arrays, f"{key}.angles"),
        lengths=_array(arrays, f"{key}.lengths"),
        R_camera_world=_array(arrays, f"{key}.R_camera_world"),
        fx=float(doc["fx"]),
        fy=float(doc["fy"]),
    )
    return Keyframe(int(doc["step"]), view, lines, int(doc["frame_index"]), str(doc["digest"]))


def _restore_trainer(mapper, obj, doc: dict, key: str, arrays: dict) -> ObjectTrainer:
    field = mapper.initialiser.make_field(obj.prior, obj.id)
    parameters = list(field.parameters())
    if len(parameters) != doc["n_parameters"]:
        raise CheckpointError(f"object {obj.id}: {doc['n_parameters']} parameter tensors stored, the field has {len(parameters)}")
    with torch.no_grad():
        for k, p in enumerate(parameters):
            value = torch.from_numpy(_array(arrays, f"{key}.param{k}"))
            if value.shape != p.shape or value.dtype != p.dtype:
                raise CheckpointError(f"object {obj.id}: parameter {k} is {value.dtype} {tuple(value.shape)}, the field's {p.dtype} {tuple(p.shape)}")
            p.copy_(value)
    grid = torch.from_numpy(_array(arrays, f"{key}.density_grid")) if doc["has_grid"] else None
    views = [obj.keyframes[i].view for i in doc["views"]]
    trainer = ObjectTrainer(field, views, mapper.nerf_state(obj.state), mapper.trainer_config(obj.id, obj.prior is not None), density_grid=grid)
    state = {}
    prefix = f"{key}.adam"
    for name in arrays:
        if name.startswith(prefix):
            index, _, entry = name[len(prefix):].partition(".")
            value = torch.from_numpy(_array(arrays, name))
            # Adam's step count is 0-d; the archive stores it with one dimension (np.ascontiguousarray).
            state.setdefault(int(index), {})[entry] = value.reshape(()) if entry == "step" else value
    fresh = trainer.optimizer.state_dict()
    trainer.optimizer.load_state_dict({"state": state, "param_groups": fresh["param_groups"]})
    generator = getattr(trainer, "generator", None)
    if generator is not None:
        generator.set_state(torch.from_numpy(_array(arrays, f"{key}.generator", np.uint8)))
    trainer.restore_iteration(int(doc["iteration"]))
    return trainer


def _restore_object(mapper, doc: dict, track: Track, arrays: dict, frames: _Frames):
    from prenom_warp.core.rays import ObjectState

    obj = MappedObject(track)
    key = f"object{obj.id}"
    obj.keyframes = [
        _restore_keyframe(k, f"{key}.keyframe{i}", arrays, frames.view(obj.id, k)) for i, k in enumerate(doc["keyframes"])
    ]
    obj.pending_views = [obj.keyframes[i].view for i in doc["pending"]]
    obj.iterations, obj.train_seconds, obj.info = int(doc["iterations"]), float(doc["train_seconds"]), dict(doc["info"])
    if f"{key}.T_world_object" in arrays:
        obj.state = ObjectState(_array(arrays, f"{key}.T_world_object"), _array(arrays, f"{key}.size"))
    if doc["trainer"] is not None:
        obj.prior = mapper.prior(obj.category)
        if _prior_digest(obj.prior) != doc["prior"]:
            raise CheckpointError(f"object {obj.id} ({obj.category}): the category's prior is not the one the checkpointed run used")
        obj.trainer = _restore_trainer(mapper, obj, doc["trainer"], key, arrays)
    return obj


def _differences(saved, current, prefix: str = "") -> list:
    """Dotted keys where two nested dicts differ."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current)):
            out += _differences(saved.get(key), current.get(key), f"{prefix}{key}.")
        return out
    return [] if saved == current else [prefix.rstrip(".")]


def _check(path, document: dict, config, run: Optional[dict]) -> None:
    if document.get("kind") != _KIND:
        raise CheckpointError(f"{path}: not a mapper checkpoint (kind {document.get('kind')!r})")
    version = document.get("mapper_version")
    if not isinstance(version, int) or version > MAPPER_CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: mapper checkpoint version {version!r}; this prenom_warp reads up to {MAPPER_CHECKPOINT_VERSION}")
    # Round-trip through JSON so tuples compare equal to the stored lists.
    current = _via_json(_config_dict(config))
    saved = document.get("config")
    if isinstance(saved, dict) and "trainer" in saved:  # settings added since the checkpoint was written
        saved = {**saved, "trainer": with_legacy_trainer_settings(saved["trainer"])}
    diff = _differences(saved, current)
    if diff:
        raise CheckpointError(f"{path}: the checkpointed run had other mapper settings: {', '.join(diff)}")
    if run is not None:
        diff = _differences(document.get("run"), _via_json(json_safe(run)))
        if diff:
            raise CheckpointError(f"{path}: the checkpoint is of another run (differs in {', '.join(diff)})")


def _via_json(value):
    """``value`` as the checkpoint's JSON document holds it (tuples become lists)."""
    return json.loads(canonical_json(value))


def load_mapper(path, config, frames: Callable[[int], RGBDFrame], *, prior_lookup: Optional[Callable[[str], Any]] = None,
                run: Optional[dict] = None):
    """The Mapper saved in ``path`` (see :meth:`Mapper.from_checkpoint`)."""
    from .mapper import Mapper

    arrays, document = load_checkpoint(path)
    _check(path, document, config, run)
    # No background warm-up: restoring the trainers launches Warp kernels at once, on this thread.
    mapper = Mapper(config, prior_lookup, run=document.get("run"), warm_up=False)
    try:
        _restore(mapper, document, arrays, _Frames(frames))
    except PrenomError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: inconsistent mapper checkpoint ({type(exc).__name__}: {exc})") from exc
    return mapper


def _restore(mapper, document: dict, arrays: dict, frames: _Frames) -> None:
    mapper.step_count = int(document["step_count"])
    mapper.scheduler.rotation = int(document["rotation"])
    mapper.finishing = bool(document["finishing"])
    mapper.timings.update(document["timings"])
    mapper.skipped = list(document["skipped"])
    if mapper.config.up_from_first_pose and mapper.step_count > 0:
        up = -np.asarray(frames(0).T_world_camera)[:3, 1]  # as process_frame derived it
        mapper.state_config = dataclasses.replace(mapper.config.state, up=tuple(up))
    if list(mapper.state_config.up) != document["up"]:
        raise CheckpointError(f"the up axis {list(mapper.state_config.up)} differs from the checkpointed run's {document['up']}")
    associator = mapper.associator
    associator.next_id = int(document["associator"]["next_id"])
    associator.log = list(document["associator"]["log"])
    associator.tracks = [_restore_track(t, arrays) for t in document["associator"]["tracks"]]
    tracks = {t.id: t for t in associator.tracks}
    for doc in document["objects"]:
        obj = _restore_object(mapper, doc, tracks[int(doc["id"])], arrays, frames)
        mapper.objects[obj.id] = obj

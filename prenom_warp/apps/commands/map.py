"""``prenom map``: map the objects of an RGB-D sequence (docs/mapping.md).

Reads a sequence (Cube Diorama, ScanNet, TUM/PRENOM or TUM RGB-D layout),
takes each frame's instances from the dataset or a ``--detector``
(:mod:`prenom_warp.data.detectors`) and its pose from the dataset or the
tracker (``--poses track``, :mod:`prenom_warp.tracking`), runs the
online mapper (or the offline mode), writes the output folder
(:mod:`prenom_warp.mapping.output`) and prints a summary table; when the
dataset has ground-truth objects, also their pose and size errors.

A run checkpoints every ``--checkpoint-every`` frames (and after each
object's training at the end) into ``--work-dir`` (default ``OUT/work``);
after a crash or a kill, the same command with ``--resume`` continues from
the last checkpoint (:mod:`prenom_warp.mapping.resume`). The checkpoint goes
once the output folder is written.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

from prenom_warp.base.errors import InputValueError
from ._common import add_shared_arguments, build_config, read_config_file, resolve_device

NAME = "map"
HELP = "map the objects of an RGB-D sequence into an output folder (objects.json, objects.txt, PLY meshes)"

_FORMATS = {"cube-diorama": "cube_diorama", "cube_diorama": "cube_diorama", "scannet": "scannet", "tum": "tum",
            "tum-rgbd": "tum_rgbd", "tum_rgbd": "tum_rgbd"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=pathlib.Path, help="the sequence folder")
    parser.add_argument("--format", choices=sorted(_FORMATS), default=None, help="dataset layout (detected when omitted)")
    parser.add_argument("--priors", type=pathlib.Path, default=None, help="folder to search for category priors")
    parser.add_argument("--no-priors", action="store_true", help="default architecture and random initialisation for all")
    parser.add_argument("--label-map", type=pathlib.Path, default=None, help="JSON/YAML {dataset label: category or null}")
    parser.add_argument("--trust-ids", action="store_true", help="associate by the dataset's instance ids")
    parser.add_argument("--detector", default="dataset", metavar="dataset|python:MODULE:FUNCTION",
                        help="where instance masks come from: the dataset's own, or a Python callable frame -> instances "
                             "(MODULE a module name or a .py file; docs/mapping.md)")
    parser.add_argument("--poses", choices=("dataset", "track"), default="dataset",
                        help="camera poses: the dataset's own, or tracked from the RGB-D frames (docs/mapping.md, 'Camera tracking')")
    parser.add_argument("--tracking-backend", choices=("auto", "torch", "open3d"), default="auto",
                        help="--poses track: the odometry's implementation (auto: torch; open3d: CPU only)")
    parser.add_argument("--score-threshold", type=float, default=0.0, help="drop detections scoring below this (0 to 1)")
    parser.add_argument("--camera", default=None, metavar="FILE|freiburg1|freiburg2|freiburg3|ros-default",
                        help="tum-rgbd: the camera (JSON/YAML fx fy cx cy [width height depth_scale]) or a TUM preset")
    parser.add_argument("--intrinsics", default=None, metavar="FX,FY,CX,CY[,W,H]", help="tum-rgbd: the camera as numbers")
    parser.add_argument("--depth-scale", type=float, default=None, help="tum-rgbd: depth PNG units per metre (default 5000)")
    budget = parser.add_mutually_exclusive_group()
    budget.add_argument("--iterations", type=int, default=None, help="training iterations per object (default 500)")
    budget.add_argument("--seconds", type=float, default=None, help="training seconds per object")
    parser.add_argument("--offline", action="store_true", help="associate all frames first, then train each object")
    parser.add_argument("--frame-iterations", type=int, default=20, help="online: training steps per frame, all objects")
    parser.add_argument("--frame-seconds", type=float, default=None, help="online: training seconds per frame")
    parser.add_argument("--rays", type=int, default=4096, help="rays per training iteration (paper: 4096)")
    parser.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    parser.add_argument("--max-frames", type=int, default=None, help="stop after this many (strided) frames")
    parser.add_argument("--mesh-resolution", type=int, default=128, help="marching-cubes grid resolution")
    parser.add_argument("--up", default="0,0,1", help="world up axis 'x,y,z', or 'first-camera'")
    parser.add_argument("--checkpoint-every", type=int, default=None, metavar="FRAMES",
                        help="frames between checkpoints (default 25; 0: none)")
    parser.add_argument("--work-dir", type=pathlib.Path, default=None, help="the checkpoint's folder (default: OUT/work)")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted run from its checkpoint")
    add_shared_arguments(parser, out_required=True, out_help="output folder (replaced atomically; prenom.log, config.json)",
                         seed_help="seeds the association subsets, the fields and the trainers",
                         config_help="JSON/YAML of MapperConfig keys (association, state, canonicalisation, trainer "
                                     "sections and top-level keys; docs/mapping.md); flags given override it; "
                                     "its device is ignored (--device decides)")


def _label_map(path):
    if path is None:
        return None
    data = read_config_file(path)
    if not all(v is None or isinstance(v, str) for v in data.values()):
        raise InputValueError(f"{path}: expected a mapping of dataset labels to category names (or null)")
    return data


def _reader_options(args, fmt) -> dict:
    """The tum-rgbd reader's camera options from --camera / --intrinsics / --depth-scale (an error for another format)."""
    from prenom_warp.data.datasets import detect_format

    flags = (("--camera", args.camera), ("--intrinsics", args.intrinsics), ("--depth-scale", args.depth_scale))
    given = [flag for flag, value in flags if value is not None]
    if not given:
        return {}
    if (fmt or detect_format(args.scene)) != "tum_rgbd":
        raise InputValueError(f"{', '.join(given)}: only for --format tum-rgbd (other formats read their own calibration)")
    if args.camera is not None and args.intrinsics is not None:
        raise InputValueError("--camera and --intrinsics: give one of them")
    options = {}
    if args.depth_scale is not None:
        options["depth_scale"] = args.depth_scale
    if args.camera is not None:
        options["camera"] = args.camera
    if args.intrinsics is not None:
        try:
            values = [float(x) for x in args.intrinsics.split(",")]
        except ValueError:
            raise InputValueError(f"--intrinsics: expected 'fx,fy,cx,cy' or 'fx,fy,cx,cy,width,height', got {args.intrinsics!r}") from None
        if len(values) not in (4, 6):
            raise InputValueError(f"--intrinsics: expected 4 or 6 numbers, got {len(values)} in {args.intrinsics!r}")
        options["camera"] = dict(zip(("fx", "fy", "cx", "cy", "width", "height"), values))
    return options


def _detector_labels(args, config, sequence, label_map, detector):
    """The label map of ``detector``'s labels (None for the dataset's); checks ``--label-map`` against the detector.

    The dataset detector keeps the reader's own mapping (its labels are mapped
    when read); another detector's labels go through ``--label-map`` (default:
    the format's map), whose keys must be classes the detector declares and
    whose values categories: the shipped ones or a prior's.
    """
    from prenom_warp.data.datasets import KNOWN_CATEGORIES, LabelMap
    from prenom_warp.data.detectors import DatasetDetector, check_label_map
    from prenom_warp.priors.collection import available_priors

    if isinstance(detector, DatasetDetector):
        return None
    if label_map is not None:
        categories = set(KNOWN_CATEGORIES) | set(available_priors(config.prior_paths or None))
        check_label_map(label_map, detector, categories, source=str(args.label_map))
    mapping = LabelMap.coerce(label_map, sequence.default_labels)
    mapping.name = f"--label-map {args.label_map}" if label_map is not None else f"the {sequence.format} label map"
    return mapping


def _check_inputs(args, sequence, detector) -> None:
    """One line for a recording the mapper cannot use as it is: no instance masks, no poses."""
    from prenom_warp.data.detectors import DatasetDetector

    if isinstance(detector, DatasetDetector) and not sequence.has_instance_masks:
        raise InputValueError(
            f"{args.scene}: the {sequence.format} recording has no instance masks; map it with "
            f"--detector python:MODULE:FUNCTION (a callable frame -> instances, docs/mapping.md)"
        )
    if not sequence.has_poses and args.poses != "track":
        raise InputValueError(
            f"{args.scene}: the recording has no camera poses (no groundtruth.txt); map it with --poses track "
            f"(camera tracking) or add a groundtruth.txt (timestamp tx ty tz qx qy qz qw)"
        )
    if args.poses == "track" and args.resume:
        raise InputValueError("--resume with --poses track: the tracker's state is not checkpointed; rerun without --resume")


def _up(data: dict, text: str) -> None:
    if text == "first-camera":
        data["up_from_first_pose"] = True
        return
    try:
        up = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputValueError(f"--up: expected 'x,y,z' or 'first-camera', got {text!r}") from None
    if len(up) != 3:
        raise InputValueError(f"--up: expected three numbers, got {text!r}")
    data.setdefault("state", {})["up"] = up
    data["up_from_first_pose"] = False


# flag -> MapperConfig key (or a setter)
_FLAGS = {
    "trust_ids": "association.trust_ids",
    "up": _up,
    "rays": "trainer.n_rays",
    "no_priors": lambda data, value: data.update(use_priors=not value),
    "priors": lambda data, value: data.update(prior_paths=[str(value)] if value else []),
    "offline": "offline",
    "frame_iterations": "frame_iterations",
    "frame_seconds": "frame_seconds",
    "iterations": "iterations",
    "seconds": "seconds",
    "mesh_resolution": "mesh_resolution",
    "seed": "seed",
    "checkpoint_every": "checkpoint_every",
}


def make_config(args: argparse.Namespace):
    """The MapperConfig: defaults, then --config, then the flags given; the device is always --device's
    (a saved config may come from another machine)."""
    import dataclasses

    from prenom_warp.mapping import MapperConfig

    return dataclasses.replace(build_config(MapperConfig, args, _FLAGS), device=resolve_device(args.device))


def _source_label(label_map, category: str) -> str:
    """The dataset label the category came from, when the label map names exactly one other than the category."""
    labels = [label for label, mapped in label_map.mapping.items() if mapped == category and label != category]
    return labels[0] if len(labels) == 1 else category


def evaluate(objects, annotations) -> list[dict]:
    """Pose and size errors of mapped objects against ground truth of the same category.

    Pairing and yaw symmetry are those of ``prenom eval``
    (:func:`prenom_warp.evaluation.evaluate.match_objects` and
    :func:`~prenom_warp.evaluation.evaluate.yaw_symmetry`): the Hungarian assignment on
    centre distance per category; yaw modulo the category's symmetry when a
    prior canonicalised the object, modulo 90 degrees (a box's own symmetry)
    when it only comes from the coarse state.
    """
    from prenom_warp.evaluation.evaluate import match_objects, yaw_symmetry
    from prenom_warp.core.metrics import pose_errors

    records = [{"category": o.category, "T_world_object": o.state.T_world_object} for o in objects]
    rows = []
    for i, j in match_objects(records, annotations):
        obj, ann = objects[i], annotations[j]
        canonicalised = bool(obj.info.get("canonicalisation", {}).get("yaw_search"))
        symmetry = "continuous" if obj.info.get("symmetric") else yaw_symmetry(obj.category, canonicalised)
        errors = pose_errors(obj.state.T_world_object, obj.state.size, ann.T_world_object, ann.size, symmetry)
        rows.append(dict(id=obj.id, category=obj.category, annotation=ann.name, symmetry=symmetry, **errors))
    return rows


def _print_summary(objects, records, evaluation, out=None) -> None:
    # Resolve sys.stdout at call time, not import time (it may be redirected).
    out = out or sys.stdout
    header = f"{'id':>3} {'category':<9} {'label':<9} {'obs':>4} {'kf':>3} {'iters':>6} {'train s':>8}  {'size x, y, z (mm)':<22} {'yaw from':<10} {'prior':<5} mesh"
    print(header, file=out)
    for obj, record in zip(objects, records):
        size = ", ".join(f"{1000 * s:.0f}" for s in obj.state.size)
        canon = obj.info.get("canonicalisation")
        source = "prior" if canon and canon["yaw_search"] else obj.info["coarse"]["yaw_source"]
        print(
            f"{obj.id:>3} {obj.category:<9} {record['source_label']:<9} {obj.n_observations:>4} {len(obj.keyframes):>3} "
            f"{obj.iterations:>6} {obj.train_seconds:>8.1f}  {size:<22} {source:<10} {'yes' if obj.prior else 'no':<5} "
            f"{record['mesh'] or '-'}",
            file=out,
        )
    if evaluation:
        print("\nagainst the ground truth:", file=out)
        print(f"{'id':>3} {'category':<9} {'position (cm)':>13} {'yaw (deg)':>10} {'mod':<10} {'size (%)':>8}", file=out)
        for row in evaluation:
            print(
                f"{row['id']:>3} {row['category']:<9} {row['translation_error_cm']:>13.2f} {row['rotation_error_deg']:>10.2f} "
                f"{row['symmetry']:<10} {row['size_error_pct']:>8.2f}",
                file=out,
            )


def run(args: argparse.Namespace) -> int:
    from concurrent.futures import ThreadPoolExecutor

    from tqdm import tqdm

    from prenom_warp.data.datasets import LabelMap, open_sequence
    from prenom_warp.data.detectors import DatasetDetector, apply_detector, parse_detector
    from prenom_warp.mapping.output import versions, write_output

    start = time.perf_counter()
    config = make_config(args)
    device = config.device
    if args.stride < 1 or (args.max_frames is not None and args.max_frames < 1):
        raise InputValueError("--stride and --max-frames must be positive")
    fmt = _FORMATS[args.format] if args.format else None
    options = _reader_options(args, fmt)
    label_map = _label_map(args.label_map)
    if not 0.0 <= args.score_threshold <= 1.0:
        raise InputValueError(f"--score-threshold: expected a number in [0, 1], got {args.score_threshold}")
    detector = parse_detector(args.detector)
    # Another detector's labels are mapped once, as it reports them: the reader passes the dataset's labels unmapped.
    reader_labels = label_map if isinstance(detector, DatasetDetector) else LabelMap.identity()
    sequence = open_sequence(args.scene, fmt, stride=args.stride, label_map=reader_labels, **options)
    detector_labels = _detector_labels(args, config, sequence, label_map, detector)
    _check_inputs(args, sequence, detector)

    def detect(frame):
        return apply_detector(frame, detector, detector_labels, args.score_threshold)

    n_frames = len(sequence) if args.max_frames is None else min(len(sequence), args.max_frames)
    # The ground truth for the summary (if the scene has any) is read beside the
    # mapping, not after it: fusing a scene's instances from its frames takes
    # seconds, and file decoding and NumPy release the GIL.
    ground_truth = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ground-truth")
    # The ground truth's categories come through the label map itself, not the identity map of another detector's reader.
    truth = sequence if reader_labels is label_map else open_sequence(args.scene, fmt, stride=args.stride, label_map=label_map, **options)
    annotations_future = ground_truth.submit(lambda: truth.annotations)
    ground_truth.shutdown(wait=False)  # the thread ends with its one task
    mapper, resumed = _mapper(args, config, sequence, n_frames, detect)
    frames = sequence.prefetched(mapper.step_count, n_frames)  # the next frames load during this one's work
    tracker = None
    if args.poses == "track":
        from prenom_warp.tracking import Tracker, TrackingConfig, track_frames

        # Tracked on a background thread beside the mapping; lost frames never reach the mapper.
        tracker = Tracker(sequence.intrinsics, TrackingConfig(backend=args.tracking_backend), device=device)
        frames = track_frames(frames, tracker)
    try:
        bar = tqdm(total=n_frames, initial=mapper.step_count, desc="frames", unit="frame", file=sys.stderr)
        for frame in frames:
            stats = mapper.process_frame(detect(frame))
            bar.update(1)  # with tracking, lost frames are not mapped: the bar stops short by their number
            bar.set_postfix(objects=stats["objects"], training=stats["training"], **({} if tracker is None else {"lost": len(tracker.lost)}))
        bar.close()
        frames_seconds = time.perf_counter() - start
        with tqdm(total=len(mapper.objects), desc="finish", unit="object", file=sys.stderr) as finish_bar:
            objects = mapper.finish(progress=lambda obj: finish_bar.update(1))
    except BaseException:
        _finish_checkpoint(mapper)  # interrupted (Ctrl-C, an error): the checkpoint being written lands first
        raise
    mapping_seconds = time.perf_counter() - start
    records = []
    for obj in objects:
        record = obj.record()
        record["source_label"] = _source_label(sequence.label_map if detector_labels is None else detector_labels, obj.category)
        records.append(record)
    annotations = annotations_future.result()
    evaluation = evaluate(objects, annotations) if annotations else []
    wall = time.perf_counter() - start
    run_info = dict(
        argv=list(sys.argv),
        scene=str(args.scene),
        format=sequence.format,
        frames=n_frames,
        stride=args.stride,
        detector=args.detector,
        score_threshold=args.score_threshold,
        config=config.to_dict(),
        device=_device_info(device),
        timings=dict(mapper.timings, frames_seconds=frames_seconds, mapping_seconds=mapping_seconds, wall_seconds=wall),
        versions=versions(),
        evaluation=evaluation,
        skipped=mapper.skipped,  # degenerate frames, detections and tracks, with reasons
        resumed=resumed,
        poses=args.poses,
        # torch.optim's first use imports it (seconds of start-up); the trainers' Adam should not.
        imported_torch_dynamo="torch._dynamo" in sys.modules,
    )
    if tracker is not None:
        run_info["tracking"] = tracker.report()  # lost frames and why, keyframes, timing, errors against the dataset's poses
    written = write_output(args.out, records, [o.mesh for o in objects], run_info)
    pathlib.Path(mapper.checkpoint_path).unlink(missing_ok=True)  # gone with OUT's old content unless --work-dir is elsewhere
    _print_summary(objects, written, evaluation)
    kinds = [entry["kind"] for entry in mapper.skipped]
    if kinds:
        counts = ", ".join(f"{kinds.count(k)} {k}s" for k in sorted(set(kinds)))
        print(f"\nskipped: {counts} (reasons in run.json)")
    if tracker is not None:
        print(f"\ntracking ({tracker.backend}): {len(tracker.poses)} of {n_frames} frames tracked, {len(tracker.lost)} lost "
              f"(reasons in run.json), {len(tracker.keyframes)} keyframes")
    print(f"\n{len(objects)} objects from {n_frames} frames, mapped in {mapping_seconds:.1f} s on {device}; wrote {args.out}")
    return 0


def _finish_checkpoint(mapper) -> None:
    """Wait for a checkpoint still being written; a failed write is reported, not raised
    (the error that interrupted the run is the one to see)."""
    try:
        mapper.wait_for_checkpoint()
    except Exception as error:  # noqa: BLE001 - reported, then the interrupting error propagates
        print(f"prenom map: the last checkpoint could not be written ({error}); --resume uses the one before", file=sys.stderr)


def _mapper(args, config, sequence, n_frames: int, detect):
    """A new Mapper checkpointing into the work folder, or (--resume) the checkpointed one; and the resume record."""
    from prenom_warp.mapping import Mapper
    from prenom_warp.mapping.resume import CHECKPOINT_NAME

    checkpoint = (args.work_dir or pathlib.Path(args.out) / "work") / CHECKPOINT_NAME
    identity = dict(scene=str(pathlib.Path(args.scene).resolve()), format=sequence.format, stride=args.stride, frames=n_frames,
                    label_map=_label_map(args.label_map))
    if args.poses != "dataset":
        identity.update(poses=args.poses)
    if args.detector != "dataset" or args.score_threshold:  # a default run's identity is unchanged (older checkpoints resume)
        identity.update(detector=args.detector, score_threshold=args.score_threshold)
    if not args.resume:
        return Mapper(config, checkpoint_path=checkpoint, run=identity), None
    mapper = Mapper.from_checkpoint(checkpoint, config, lambda step: detect(sequence[step]), run=identity)
    print(f"resumed at frame {mapper.step_count} of {n_frames} from {checkpoint}", file=sys.stderr)
    return mapper, dict(checkpoint=str(checkpoint), step=mapper.step_count, finishing=mapper.finishing)


def _device_info(device: str) -> dict:
    import torch

    info = {"device": device, "torch_threads": torch.get_num_threads()}
    if device.startswith("cuda"):
        info["name"] = torch.cuda.get_device_name(torch.device(device))
    return info


__all__ = ["NAME", "HELP", "add_arguments", "run", "evaluate"]

"""Map an RGB-D recording that has no camera poses: ``prenom map --format tum-rgbd --poses track``.

Given a recording in the TUM RGB-D layout (``rgb.txt``, ``depth.txt``,
``rgb/``, ``depth/``, a ``camera.json``/``camera.yaml``; docs/datasets.md)
and a detector (``--detector python:MODULE:FUNCTION``), the example maps it
with tracked camera poses, like

    prenom map REC --format tum-rgbd --poses track --detector python:my_detector.py:detect --out OUT

and prints the mapped objects and how tracking went (run.json ``tracking``:
frames tracked, lost frames and why, keyframes, frames per second, and the
trajectory's errors where the recording has a ``groundtruth.txt``).

Without a recording it writes one first: a generated scene (a dense orbit,
``prenom_warp.data.scenes``) in the TUM RGB-D layout, its instance masks
beside it in ``masks/`` with a stand-in detector that reads them back
(``masks_detector.py``: where your segmentation network would run), and a
``groundtruth.txt`` kept only so that the tracking errors can be shown (the
tracker takes the first pose from it, as its world frame, and nothing else).

    python examples/map_recording.py [REC --detector python:my_detector.py:detect] [--device cuda] [--small] [--out build/examples/recording]
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _common import Budget, budget, example_parser, map_scene, print_table  # noqa: E402

# Tracking needs neighbouring frames: every frame (stride 1), fewer of them for --small.
DEFAULT = Budget(stride=1, rays=1024, iterations=100, frame_iterations=4, mesh_resolution=96)
SMALL = Budget(stride=1, rays=128, iterations=10, frame_iterations=2, mesh_resolution=32)

COLUMNS = [
    ("id", "id", "d"),
    ("category", "category", "s"),
    ("source_label", "label", "s"),
    ("n_observations", "obs", "d"),
    ("size_mm", "size x, y, z (mm)", "s"),
]

DETECTOR = '''"""A stand-in detector: the generated recording's instance masks, found by the frame's timestamp."""
import json, pathlib
import cv2
from prenom_warp.data.detectors import Instance

ROOT = pathlib.Path(__file__).resolve().parent / "masks"
LABELS = json.loads((ROOT / "labels.json").read_text())

def masks(frame):
    ids = cv2.imread(str(ROOT / f"{frame.timestamp:.6f}.png"), cv2.IMREAD_UNCHANGED)
    return [Instance(ids == int(i), label, 0.9) for i, label in LABELS.items() if (ids == int(i)).any()]

masks.classes = sorted(set(LABELS.values()))
'''


def write_recording(folder: pathlib.Path, small: bool, device: str) -> pathlib.Path:
    """A generated scene in the TUM RGB-D layout with masks, a stand-in detector and a groundtruth.txt."""
    import cv2
    import numpy as np
    from scipy.spatial.transform import Rotation

    from prenom_warp.data.datasets.tum_rgbd import TUM_DEPTH_SCALE
    from prenom_warp.data.scenes import SceneConfig, generate_scene

    width, height, frames = (128, 96, 12) if small else (640, 480, 150)
    scale = width / 640
    config = SceneConfig(n_objects=(3, 3), n_frames=150, width=width, height=height, focal=SceneConfig.focal * scale,
                         cx=(width - 1) / 2, cy=(height - 1) / 2)
    scene = generate_scene(1, config, device=device, categories=["mug", "book", "laptop"])
    for name in ("rgb", "depth", "masks"):
        (folder / name).mkdir(parents=True, exist_ok=True)
    rgb_lines, depth_lines, truth_lines, labels = [], [], [], {}
    for k, frame in enumerate(scene.frames[:frames]):
        t = 1000.0 + k / 30  # 30 Hz
        name = f"{t:.6f}.png"
        cv2.imwrite(str(folder / "rgb" / name), np.round(frame.rgb[:, :, ::-1] * 255).astype(np.uint8))
        cv2.imwrite(str(folder / "depth" / name), np.round(frame.depth * TUM_DEPTH_SCALE).astype(np.uint16))
        cv2.imwrite(str(folder / "masks" / name), frame.instance_mask.astype(np.uint8))
        labels.update({d.instance_id: {"mug": "cup"}.get(d.label, d.label) for d in frame.detections})  # COCO's names
        rgb_lines.append(f"{t:.6f} rgb/{name}")
        depth_lines.append(f"{t:.6f} depth/{name}")
        q = Rotation.from_matrix(frame.T_world_camera[:3, :3]).as_quat()  # x, y, z, w
        truth_lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*frame.T_world_camera[:3, 3], *q)))
    (folder / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("# timestamp filename\n" + "\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(truth_lines) + "\n")
    k = scene.intrinsics
    camera = dict(fx=k.fx, fy=k.fy, cx=k.cx, cy=k.cy, width=k.width, height=k.height, depth_scale=TUM_DEPTH_SCALE)
    (folder / "camera.json").write_text(json.dumps(camera))
    (folder / "masks" / "labels.json").write_text(json.dumps({str(i): label for i, label in labels.items()}))
    (folder / "masks_detector.py").write_text(DETECTOR)
    return folder


def tracking_rows(tracking: dict) -> list:
    errors = tracking.get("errors", {})
    ate, rpe = errors.get("ate", {}), errors.get("rpe", {})
    return [dict(
        backend=tracking["backend"], frames=tracking["frames"], tracked=tracking["tracked"], lost=len(tracking["lost"]),
        keyframes=len(tracking["keyframes"]), fps=tracking["frames_per_second"],
        ate_cm=None if not ate else 100 * ate["rmse_m"], rpe_deg=rpe.get("rotation_deg_rmse"),
        rpe_cm=None if rpe.get("translation_m_rmse") is None else 100 * rpe["translation_m_rmse"],
    )]  # fmt: skip


TRACKING_COLUMNS = [
    ("backend", "backend", "s"), ("frames", "frames", "d"), ("tracked", "tracked", "d"), ("lost", "lost", "d"),
    ("keyframes", "keyframes", "d"), ("fps", "frames/s", ".1f"), ("ate_cm", "ATE RMSE (cm)", ".2f"),
    ("rpe_deg", "RPE rot. RMSE (deg)", ".3f"), ("rpe_cm", "RPE transl. RMSE (cm)", ".2f"),
]  # fmt: skip


def main(argv=None) -> dict:
    """Map the recording; returns ``records`` (objects.json) and ``tracking`` (run.json's)."""
    parser = example_parser(__doc__, "recording")
    parser.add_argument("recording", nargs="?", type=pathlib.Path, default=None, help="a TUM RGB-D layout folder (default: generate one)")
    parser.add_argument("--detector", default=None, help="python:MODULE:FUNCTION (default: the generated recording's masks)")
    args = parser.parse_args(argv)
    recording = args.recording
    if recording is None:
        recording = write_recording(args.out / "recording", args.small, args.device or "cpu")
        detector = f"python:{recording / 'masks_detector.py'}:masks"
    elif args.detector is None:
        parser.error("a recording of your own needs --detector python:MODULE:FUNCTION (docs/mapping.md, 'Your own recording')")
    else:
        detector = args.detector
    extra = ["--format", "tum-rgbd", "--poses", "track", "--detector", detector]
    records, run, wall = map_scene(recording, args.out / "map", args, budget(args, DEFAULT, SMALL), extra)
    for record in records:
        record["size_mm"] = ", ".join(f"{1000 * s:.0f}" for s in record["size"])
    tracking = run["tracking"]
    print(f"\n{recording.name}: {len(records)} objects from {run['frames']} frames in {wall:.1f} s on {run['device']['device']}\n")
    print_table(COLUMNS, records)
    print()
    print_table(TRACKING_COLUMNS, tracking_rows(tracking))
    for entry in tracking["lost"]:
        print(f"lost frame {entry['frame_index']}: {entry['reason']}")
    return dict(records=records, tracking=tracking)


if __name__ == "__main__":
    main()

"""The TUM RGB-D benchmark layout (prenom_warp.data.datasets.tum_rgbd) and ``prenom map --format tum-rgbd``.

Tiny recordings are written in tmp: synthetic arrays for the reader's
association, interpolation, calibration and errors; a generated scene (a mug
and a book) for mapping with ground-truth poses and a ``python:`` detector.
"""

from __future__ import annotations

import json
import math
import warnings

import cv2
import numpy as np
import pytest

from prenom_warp.apps.cli import main
from prenom_warp.base.errors import DatasetError
from prenom_warp.data.datasets import TUM_CAMERAS, DatasetWarning, TUMRGBDSequence, detect_format, open_sequence
from prenom_warp.data.datasets.tum_rgbd import TUM_DEPTH_SCALE, associate, interpolate_poses, read_timestamped_list

H, W = 12, 16
CAMERA = dict(fx=20.0, fy=21.0, cx=7.5, cy=5.5, width=W, height=H)


def _quaternion_z(angle: float) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation by ``angle`` about z."""
    return 0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)


def _write_recording(root, *, rgb_times=(1.0, 1.1, 1.2, 1.3), depth_offset=0.004, groundtruth=(0.95, 1.35),
                     camera=CAMERA, depth_dtype=np.uint16, depth_size=(H, W)):
    """rgb/, depth/, rgb.txt, depth.txt, [camera.json], [groundtruth.txt from the first time to the last every 0.05 s:
    at time t, x = yaw = t - 0.95, y = 2 x]; depth 1 m + 1 cm per frame."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# color images", "# file: 'tiny.bag'", "# timestamp filename"], ["# depth maps"]
    for k, t in enumerate(rgb_times):
        rgb = np.full((H, W, 3), 40 + 10 * k, np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), rgb)
        depth = np.full(depth_size, round((1.0 + 0.01 * k) * TUM_DEPTH_SCALE) if depth_dtype == np.uint16 else 200, depth_dtype)
        cv2.imwrite(str(root / "depth" / f"{t + depth_offset:.6f}.png"), depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + depth_offset:.6f} depth/{t + depth_offset:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if groundtruth is not None:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        start, stop = groundtruth
        for t in np.arange(start, stop + 1e-9, 0.05).tolist():
            value = t - 0.95
            qx, qy, qz, qw = _quaternion_z(value)
            lines.append(f"{t:.4f} {value:.4f} {2 * value:.4f} 0.5 {qx} {qy} {qz} {qw}")
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    if camera is not None:
        (root / "camera.json").write_text(json.dumps(camera))
    return root


def test_read_timestamped_list_skips_comments_and_names_the_bad_line(tmp_path):
    path = tmp_path / "rgb.txt"
    path.write_text("# comment\n\n1.0 rgb/a.png\n  # indented comment\n2.5 rgb/b.png\n")
    times, fields, numbers = read_timestamped_list(path, 1, "'timestamp filename'")
    assert times.tolist() == [1.0, 2.5] and fields == [["rgb/a.png"], ["rgb/b.png"]] and numbers == [3, 5]
    for text, message in [
        ("1.0 a.png\n2.0\n", r"rgb.txt:2: expected 'timestamp filename', got '2.0'"),
        ("1.0 a.png\nnow b.png\n", r"rgb.txt:2: expected a timestamp in seconds, got 'now'"),
        ("nan a.png\n", r"rgb.txt:1: expected a finite timestamp"),
        ("2.0 a.png\n1.0 b.png\n", r"rgb.txt:2: timestamp 1.0 is not after the previous line's 2.0"),
        ("1.0 a.png\n1.0 b.png\n", r"rgb.txt:2: timestamp 1.0 is not after"),
        ("# only comments\n", r"rgb.txt: no entries"),
    ]:
        path.write_text(text)
        with pytest.raises(DatasetError, match=message):
            read_timestamped_list(path, 1, "'timestamp filename'")
    with pytest.raises(DatasetError, match="missing file"):
        read_timestamped_list(tmp_path / "depth.txt", 1, "'timestamp filename'")


def test_associate_takes_the_closest_pairs_first_each_timestamp_once():
    rgb = np.array([1.000, 1.033, 1.066, 1.200])
    depth = np.array([1.010, 1.030, 1.045, 1.300])
    # 1.033 takes 1.030 (3 ms), then 1.000 takes 1.010 (10 ms), 1.066 only 1.045 (21 ms > 20: none); 1.2 none.
    assert associate(rgb, depth, 0.02) == {1: 1, 0: 0}
    assert associate(rgb, depth, 0.025) == {1: 1, 0: 0, 2: 2}
    # Greedy by difference, not per colour image: 1.02 is closer to 1.03 than 1.0 is, so 1.0 loses it.
    assert associate(np.array([1.0, 1.02]), np.array([1.015]), 0.02) == {1: 0}


def test_interpolate_poses_lerps_translation_slerps_rotation_and_refuses_outside_the_range():
    times = np.array([1.0, 2.0, 2.05, 5.0])
    translations = np.array([[0.0, 0, 0], [1.0, 2, 0], [1.0, 2, 0], [9.0, 9, 9]])
    quaternions = np.array([[1.0, 0, 0, 0], [math.cos(0.5), 0, 0, math.sin(0.5)], [math.cos(0.5), 0, 0, math.sin(0.5)],
                            [1.0, 0, 0, 0]])
    poses = interpolate_poses(times, translations, quaternions, [0.9, 1.0, 1.25, 2.0, 2.05, 3.0, 5.0, 5.1], max_gap=1.5)
    assert poses[0] is None and poses[-1] is None  # before and after the ground truth
    assert poses[5] is None  # inside the 2.95 s gap between 2.05 and 5.0
    np.testing.assert_allclose(poses[1], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(poses[4][:3, 3], [1.0, 2.0, 0.0], atol=1e-12)  # a sample before a gap: its own pose
    np.testing.assert_allclose(poses[6][:3, 3], [9.0, 9.0, 9.0], atol=1e-12)  # the last ground-truth time itself
    np.testing.assert_allclose(poses[6][:3, :3], np.eye(3), atol=1e-12)
    quarter = poses[2]  # a quarter of the way: a quarter of the 1 rad turn about z
    np.testing.assert_allclose(quarter[:3, 3], [0.25, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(quarter[:2, :2], [[math.cos(0.25), -math.sin(0.25)], [math.sin(0.25), math.cos(0.25)]], atol=1e-12)
    np.testing.assert_allclose(poses[3][:2, 0], [math.cos(1.0), math.sin(1.0)], atol=1e-12)
    # q and -q are one rotation: the shorter arc, not a detour through the other side.
    flipped = interpolate_poses(times[:2], translations[:2], np.array([quaternions[0], -quaternions[1]]), [1.5], max_gap=1.0)[0]
    np.testing.assert_allclose(flipped[:2, 0], [math.cos(0.5), math.sin(0.5)], atol=1e-12)


def test_a_recording_with_ground_truth(tmp_path):
    root = _write_recording(tmp_path / "rec")
    assert detect_format(root) == "tum_rgbd"
    sequence = open_sequence(root)
    assert isinstance(sequence, TUMRGBDSequence) and sequence.has_poses and not sequence.has_instance_masks
    assert len(sequence) == 4 and sequence.unposed == [] and sequence.unmatched == []
    assert sequence.intrinsics.K.tolist() == [[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]]
    for k, frame in enumerate(sequence):
        t = 1.0 + 0.1 * k
        assert frame.timestamp == pytest.approx(t) and frame.instance_mask is None and frame.detections == []
        np.testing.assert_allclose(frame.depth, 1.0 + 0.01 * k, atol=1e-6)  # 5000 units per metre
        np.testing.assert_allclose(frame.rgb, (40 + 10 * k) / 255, atol=1e-6)
        # The ground truth's x and yaw at t are t - 0.95 (the frames lie between its samples).
        value = t - 0.95
        np.testing.assert_allclose(frame.T_world_camera[:3, 3], [value, 2 * value, 0.5], atol=1e-4)
        assert math.atan2(frame.T_world_camera[1, 0], frame.T_world_camera[0, 0]) == pytest.approx(value, abs=1e-4)


def test_frames_outside_the_ground_truth_are_reported_and_skipped(tmp_path):
    root = _write_recording(tmp_path / "rec", groundtruth=(1.05, 1.25))
    with pytest.warns(DatasetWarning, match="2 frames lie outside the ground truth's time range"):
        sequence = TUMRGBDSequence(root)
    assert sequence.unposed == [1.0, 1.3] and [f.timestamp for f in sequence] == pytest.approx([1.1, 1.2])


def test_colour_images_without_a_depth_image_are_reported_and_skipped(tmp_path):
    root = _write_recording(tmp_path / "rec")
    lines = (root / "depth.txt").read_text().splitlines()
    (root / "depth.txt").write_text("\n".join(line for line in lines if not line.startswith("1.104")) + "\n")
    with pytest.warns(DatasetWarning, match="no depth image within 0.02 s of 1 colour images"):
        sequence = TUMRGBDSequence(root)
    assert sequence.unmatched == pytest.approx([1.1]) and len(sequence) == 3
    # Each depth image pairs once: a looser tolerance does not give 1.1 a neighbour closer to its own colour image.
    with pytest.warns(DatasetWarning, match="within 0.2 s of 1 colour images"):
        assert len(TUMRGBDSequence(root, max_time_difference=0.2)) == 3


def test_a_recording_without_ground_truth_has_frames_without_poses(tmp_path):
    sequence = TUMRGBDSequence(_write_recording(tmp_path / "rec", groundtruth=None))
    assert not sequence.has_poses and len(sequence) == 4
    assert all(frame.T_world_camera is None for frame in sequence)


def test_the_camera_from_a_file_a_mapping_a_preset_or_the_folder_name(tmp_path):
    root = _write_recording(tmp_path / "rgbd_dataset_freiburg2_desk", camera=None)
    yaml_file = tmp_path / "cam.yaml"
    yaml_file.write_text("fx: 30\nfy: 31\ncx: 7.0\ncy: 5.0\ndepth_scale: 2500\n")  # no size: the images'
    from_yaml = TUMRGBDSequence(root, camera=yaml_file)
    assert (from_yaml.intrinsics.fx, from_yaml.intrinsics.width, from_yaml.intrinsics.height) == (30.0, W, H)
    assert from_yaml.depth_scale == 2500.0
    np.testing.assert_allclose(from_yaml[0].depth, 2.0, atol=1e-6)  # the same PNG at 2500 units per metre
    assert TUMRGBDSequence(root, camera=dict(CAMERA), depth_scale=10000.0).depth_scale == 10000.0
    # The folder's name says freiburg2: TUM's 640x480 camera, which these 16x12 images are not.
    preset = TUMRGBDSequence(root)
    assert preset.intrinsics.fx == 520.9
    with pytest.raises(DatasetError, match=r"must both be 640x480 \(the image size of the TUM freiburg2 camera\)"):
        preset[0]
    with pytest.raises(DatasetError, match=r"the image size of the TUM freiburg1 camera"):
        TUMRGBDSequence(root, camera="freiburg1")[0]
    assert TUM_CAMERAS["freiburg1"] == dict(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480)


def test_a_640x480_recording_named_freiburg3_takes_tums_freiburg3_camera(tmp_path):
    root = tmp_path / "rgbd_dataset_freiburg3_long_office_household"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "rgb" / "a.png"), np.zeros((480, 640, 3), np.uint8))
    cv2.imwrite(str(root / "depth" / "a.png"), np.full((480, 640), 5000, np.uint16))
    (root / "rgb.txt").write_text("1.0 rgb/a.png\n")
    (root / "depth.txt").write_text("1.001 depth/a.png\n")
    sequence = TUMRGBDSequence(root)
    k = sequence.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (535.4, 539.2, 320.1, 247.6, 640, 480)
    np.testing.assert_allclose(sequence[0].depth, 1.0)


@pytest.mark.parametrize("change, message", [
    (lambda root: (root / "rgb.txt").unlink(), r"rgb.txt: missing file"),
    (lambda root: (root / "depth.txt").write_text("1.004 depth/1.004000.png\n1.0 depth/x.png\n"), r"depth.txt:2: timestamp 1.0 is not after"),
    (lambda root: (root / "groundtruth.txt").write_text("0.9 0 0 0 0 0 0 1\n1.4 0 0 0 0 0 1\n"),
     r"groundtruth.txt:2: expected 'timestamp tx ty tz qx qy qz qw'"),
    (lambda root: (root / "groundtruth.txt").write_text("0.9 0 0 0 0 0 0 2\n"), r"groundtruth.txt:1: rotation quaternion has norm 2"),
    (lambda root: (root / "groundtruth.txt").write_text("0.9 0 0 0 0 0 0 1\n1.4 0 x 0 0 0 0 1\n"), r"groundtruth.txt:2: .*as numbers"),
    (lambda root: (root / "camera.json").unlink(), r"no camera \(expected camera.json or camera.yaml"),
    (lambda root: (root / "camera.json").write_text('{"fx": 20, "fy": 20, "cx": 7.5}'), r"camera.json: missing keys \['cy'\]"),
    (lambda root: (root / "camera.json").write_text('{"fx": 20, "fy": 20, "cx": 7.5, "cy": 5, "f": 1}'), r"camera.json: unknown keys \['f'\]"),
    (lambda root: (root / "camera.json").write_text('{"fx": "20", "fy": 20, "cx": 7.5, "cy": 5}'), r"camera.json: fx must be a finite number"),
    (lambda root: (root / "camera.json").write_text('{"fx": 20, '), r"camera.json: not valid JSON"),
])  # fmt: skip
def test_a_bad_recording_is_a_dataset_error_naming_the_file_and_line(tmp_path, change, message):
    root = _write_recording(tmp_path / "rec")
    change(root)
    with pytest.raises(DatasetError, match=message):
        TUMRGBDSequence(root)


@pytest.mark.parametrize("kind, message", [
    (dict(depth_dtype=np.uint8), r"expected a single-channel uint16 depth PNG \(TUM format\), got uint8"),
    (dict(depth_size=(H, W + 2)), r"colour 16x12 and depth 18x12 must both be 16x12"),
])
def test_a_depth_image_of_the_wrong_dtype_or_size_is_an_error_naming_it(tmp_path, kind, message):
    sequence = TUMRGBDSequence(_write_recording(tmp_path / "rec", **kind))
    with pytest.raises(DatasetError, match=message) as raised:
        sequence[0]
    assert "depth" in str(raised.value)


def test_depth_in_the_wrong_scale_is_refused(tmp_path):
    sequence = TUMRGBDSequence(_write_recording(tmp_path / "rec"), depth_scale=1.0)  # 5000 m: implausible
    with pytest.raises(DatasetError, match=r"depth scale 1 units per metre \(the depth_scale option\)"):
        sequence[0]


# --- prenom map on a TUM RGB-D recording ----------------------------------------------------


def _write_scene_recording(root, with_groundtruth=True):
    """A generated scene (a mug and a book) in the TUM layout, its instance masks beside it in masks/ for a detector."""
    from prenom_warp.data.scenes import SceneConfig, generate_scene

    scene = generate_scene(3, SceneConfig(n_frames=6, width=80, height=60, focal=111.1, cx=39.5, cy=29.5), categories=["mug", "book"])
    for name in ("rgb", "depth", "masks"):
        (root / name).mkdir(parents=True)
    rgb_lines, depth_lines, gt_lines, labels = [], [], [], {}
    for k, frame in enumerate(scene.frames):
        t = 10.0 + k / 30
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.round(frame.rgb[:, :, ::-1] * 255).astype(np.uint8))
        cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.round(frame.depth * TUM_DEPTH_SCALE).astype(np.uint16))
        cv2.imwrite(str(root / "masks" / f"{t:.6f}.png"), frame.instance_mask.astype(np.uint8))
        labels.update({d.instance_id: {"mug": "cup"}.get(d.label, d.label) for d in frame.detections})  # as a COCO model names them
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.003:.6f} depth/{t:.6f}.png")
        from scipy.spatial.transform import Rotation

        qx, qy, qz, qw = Rotation.from_matrix(frame.T_world_camera[:3, :3]).as_quat()
        gt_lines.append(f"{t:.6f} {' '.join(f'{v:.9f}' for v in frame.T_world_camera[:3, 3])} {qx:.12f} {qy:.12f} {qz:.12f} {qw:.12f}")
    (root / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("# timestamp filename\n" + "\n".join(depth_lines) + "\n")
    if with_groundtruth:
        (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")
    (root / "camera.yaml").write_text("fx: 111.1\nfy: 111.1\ncx: 39.5\ncy: 29.5\nwidth: 80\nheight: 60\n")
    (root / "masks" / "labels.json").write_text(json.dumps(labels))
    return scene


_MASK_DETECTOR = '''
import json, pathlib
import cv2
from prenom_warp.data.detectors import Instance

def masks(frame):
    """The scene's masks, found by the frame's timestamp: a stand-in for a segmentation network."""
    root = pathlib.Path(__file__).parent / "rec" / "masks"
    labels = json.loads((root / "labels.json").read_text())
    ids = cv2.imread(str(root / f"{frame.timestamp:.6f}.png"), cv2.IMREAD_UNCHANGED)
    return [Instance(ids == int(i), label, 0.9) for i, label in labels.items() if (ids == int(i)).any()]
'''

_FAST = ["--device", "cpu", "--iterations", "2", "--frame-iterations", "1", "--rays", "64", "--mesh-resolution", "16", "--no-priors"]


@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")  # 2 iterations: no surface yet
def test_map_a_tum_rgbd_recording_with_its_ground_truth_and_a_python_detector(tmp_path):
    scene = _write_scene_recording(tmp_path / "rec")
    (tmp_path / "mask_detector_37.py").write_text(_MASK_DETECTOR)
    argv = ["map", str(tmp_path / "rec"), "--format", "tum-rgbd", "--out", str(tmp_path / "out"), *_FAST,
            "--detector", f"python:{tmp_path / 'mask_detector_37.py'}:masks"]
    assert main(argv) == 0
    objects = json.loads((tmp_path / "out" / "objects.json").read_text())
    assert sorted(o["category"] for o in objects) == ["book", "mug"]  # "cup" through the COCO label map
    for obj in objects:
        truth = next(s for s in scene.objects if s.category == obj["category"])
        assert np.linalg.norm(np.array(obj["T_world_object"])[:3, 3] - truth.T_world_object[:3, 3]) < 0.03


def test_map_a_recording_without_poses_or_masks_says_what_is_missing_in_one_line(tmp_path, capsys):
    _write_scene_recording(tmp_path / "rec", with_groundtruth=False)
    (tmp_path / "mask_detector_37.py").write_text(_MASK_DETECTOR)
    out = str(tmp_path / "out")
    assert main(["map", str(tmp_path / "rec"), "--out", out, *_FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no instance masks" in err[0] and "--detector python:MODULE:FUNCTION" in err[0]
    argv = ["map", str(tmp_path / "rec"), "--out", out, *_FAST, "--detector", f"python:{tmp_path / 'mask_detector_37.py'}:masks"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the recording has no camera poses" in err[0] and "--poses track" in err[0]


def test_map_takes_the_camera_from_flags(tmp_path, capsys):
    _write_scene_recording(tmp_path / "rec")
    (tmp_path / "rec" / "camera.yaml").unlink()
    (tmp_path / "mask_detector_37.py").write_text(_MASK_DETECTOR)
    # The format is detected (rgb.txt and depth.txt).
    base = ["map", str(tmp_path / "rec"), *_FAST, "--detector", f"python:{tmp_path / 'mask_detector_37.py'}:masks",
            "--max-frames", "2"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([*base, "--out", str(tmp_path / "a"), "--intrinsics", "111.1,111.1,39.5,29.5"]) == 0
    assert json.loads((tmp_path / "a" / "run.json").read_text())["frames"] == 2
    # Without a camera: the error says where one can come from.
    argv = ["map", str(tmp_path / "rec"), "--format", "tum-rgbd", "--out", str(tmp_path / "b"), *_FAST]
    assert main(argv) == 2
    assert "no camera (expected camera.json or camera.yaml" in capsys.readouterr().err
    assert main([*argv, "--detector", f"python:{tmp_path / 'mask_detector_37.py'}:masks", "--camera", "freiburg1"]) == 2
    assert "the TUM freiburg1 camera" in capsys.readouterr().err  # 640x480 intrinsics for 80x60 images

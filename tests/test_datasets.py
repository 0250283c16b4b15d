"""Dataset readers: fixtures written in each layout (tmp_path), bad inputs, and the real Cube Diorama room.

The fixtures are rendered by a tiny ray caster (a ground plane z = 0 and one
box), so depth, masks and poses are known exactly and the readers' conversions
(axes, principal point, depth units, resampling, association) are checked
against geometry rather than against a copy of the reader's own code.
"""

from __future__ import annotations

import json
import pathlib
import warnings

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from prenom_warp.datasets import (
    CubeDioramaSequence,
    DatasetWarning,
    ScanNetSequence,
    TUMSequence,
    detect_format,
    open_sequence,
)
from prenom_warp.datasets.fusion import backproject, camera_rays, fit_box, frame_points, voxel_downsample
from prenom_warp.datasets.tum import read_opencv_yaml
from prenom_warp.errors import DatasetError
from prenom_warp.frames import CameraIntrinsics

# ----------------------------------------------------------------------------------------
# A tiny scene: ground plane z = 0 and one box standing on it.

BOX_SIZE = np.array([0.20, 0.12, 0.10])
BOX_YAW = np.radians(30.0)
FAR = 2.5  # metres


def box_pose(yaw: float = BOX_YAW) -> np.ndarray:
    """Object-to-world of the box centre (box resting on z = 0)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = (0.05, -0.03, BOX_SIZE[2] / 2)
    return T


def look_at(eye, target=(0.05, -0.03, 0.05)) -> np.ndarray:
    """Camera-to-world, OpenCV axes (z forward, y down), world +z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


CAMERA_EYES = [(0.55, -0.35, 0.45), (0.45, 0.40, 0.40), (-0.40, 0.35, 0.50), (-0.30, -0.50, 0.35)]


def render(rays_cam: np.ndarray, T_world_camera: np.ndarray, T_world_box: np.ndarray, size=BOX_SIZE):
    """Camera-z depth (H, W) and box mask of rays with z-component 1 in the camera frame."""
    R, c = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d = rays_cam @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t_plane = np.where(d[..., 2] < 0, -c[2] / d[..., 2], np.inf)
        Rb, tb = T_world_box[:3, :3], T_world_box[:3, 3]
        o_b, d_b = (c - tb) @ Rb, d @ Rb
        t1, t2 = (-size / 2 - o_b) / d_b, (size / 2 - o_b) / d_b
    t_near = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit_box = (t_near <= t_far) & (t_near > 0)
    t_box = np.where(hit_box, t_near, np.inf)
    depth = np.minimum(t_plane, t_box)
    depth[~np.isfinite(depth) | (depth > FAR)] = 0.0  # a sensor's range; fits the 3 m depth PNGs
    return depth, hit_box & (t_box <= t_plane)


def render_rgb(depth: np.ndarray, box: np.ndarray) -> np.ndarray:
    """uint8 RGB: the box red, the ground blue-grey shaded by depth."""
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    rgb[..., 2] = 150 + (40 * np.clip(depth, 0, 1)).astype(np.uint8)
    rgb[..., 1] = 90
    rgb[box] = (230, 20, 20)
    return rgb


def write_png(path: pathlib.Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def rgb_to_bgr(rgb: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(rgb[..., ::-1])


# ----------------------------------------------------------------------------------------
# Cube Diorama layout

CD_K = CameraIntrinsics(fx=150.0, fy=150.0, cx=79.5, cy=59.5, width=160, height=120)
CD_DEPTH_SCALE = 3.0 / 65535  # the real scene's integer_depth_scale
GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def write_cube_diorama(root: pathlib.Path, *, name="cup", explicit_size=False, eyes=CAMERA_EYES) -> dict:
    """A Cube Diorama scene of the box; returns the written transforms.json content."""
    rays = camera_rays(CD_K)
    T_box = box_pose()
    frames = []
    for i, eye in enumerate(eyes, start=1):
        T_cv = look_at(eye)
        depth, box = render(rays, T_cv, T_box)
        bgra = cv2.cvtColor(rgb_to_bgr(render_rgb(depth, box)), cv2.COLOR_BGR2BGRA)
        write_png(root / "images" / f"{i}.png", bgra)
        write_png(root / "images" / f"{i}.depth.png", np.round(depth / CD_DEPTH_SCALE).astype(np.uint16))
        ids = np.where(box, 150, 0).astype(np.uint8)
        write_png(root / "images" / f"{i}.instance.png", np.stack([ids] * 4, axis=-1))
        frames.append({"file_path": f"images/{i}", "depth_path": f"images/{i}.depth.png", "transform_matrix": (T_cv @ GL_FLIP).tolist()})
    # As in the real scene: X_WO at the bottom centre, bound_box a padded world AABB.
    X_WO = T_box.copy()
    X_WO[2, 3] = 0.0
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * BOX_SIZE / 2
    world = corners @ T_box[:3, :3].T + T_box[:3, 3]
    padded = [(world.min(0) - 0.01).tolist(), (world.max(0) + 0.01).tolist()]
    obj = {"name": name, "X_WO": X_WO.tolist(), "instance_id": 150, "bound_box": padded}
    if explicit_size:
        obj.update(size=BOX_SIZE.tolist(), category="mug", mesh="meshes/cup.obj")
        obj["bound_box"] = [world.min(0).tolist(), world.max(0).tolist()]
    meta = {
        "fl_x": CD_K.fx, "fl_y": CD_K.fy, "cx": CD_K.cx + 0.5, "cy": CD_K.cy + 0.5, "w": CD_K.width, "h": CD_K.height,
        "integer_depth_scale": CD_DEPTH_SCALE, "frames": frames, "objects": [obj],
    }  # fmt: skip
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta


@pytest.fixture
def cube_scene(tmp_path) -> pathlib.Path:
    write_cube_diorama(tmp_path)
    return tmp_path


def test_cube_diorama_frames(cube_scene):
    seq = open_sequence(cube_scene)
    assert isinstance(seq, CubeDioramaSequence) and len(seq) == len(CAMERA_EYES)
    # The file's principal point counts pixel centres at u + 0.5 (instant-ngp).
    assert seq.intrinsics == CD_K
    rays = camera_rays(CD_K)
    for i, frame in enumerate(seq):
        assert frame.rgb.dtype == np.float32 and frame.rgb.shape == (120, 160, 3) and frame.rgb.max() <= 1.0
        np.testing.assert_allclose(frame.T_world_camera, look_at(CAMERA_EYES[i]), atol=1e-6)  # float32 JSON round trip
        depth, box = render(rays, look_at(CAMERA_EYES[i]), box_pose())
        # Depth PNG quantisation: half a unit of 3 m / 65535.
        np.testing.assert_allclose(frame.depth, depth, atol=CD_DEPTH_SCALE / 2 + 1e-7)
        np.testing.assert_array_equal(frame.instance_mask, np.where(box, 150, 0))
        (det,) = frame.detections
        v, u = np.nonzero(box)
        assert (det.instance_id, det.label) == (150, "mug")  # cup -> mug through the default label map
        assert det.box == (u.min(), v.min(), u.max() + 1, v.max() + 1)
        assert frame.index == i


def test_cube_diorama_fused_annotation_recovers_the_box(cube_scene):
    (ann,) = open_sequence(cube_scene).annotations
    T_true = box_pose()
    assert (ann.name, ann.category, ann.instance_id) == ("cup", "mug", 150)
    np.testing.assert_allclose(ann.T_world_object[:3, :3], T_true[:3, :3], atol=1e-6)  # X_WO's rotation
    # Fused from 4 views of 160x120 px: a pixel covers ~4 mm at 0.6 m, so
    # box faces are found to within a pixel footprint or two.
    np.testing.assert_allclose(ann.T_world_object[:3, 3], T_true[:3, 3], atol=0.006)
    np.testing.assert_allclose(ann.size, BOX_SIZE, atol=0.008)


def test_cube_diorama_explicit_size_is_centred_on_bound_box(tmp_path):
    write_cube_diorama(tmp_path, explicit_size=True)
    (ann,) = open_sequence(tmp_path).annotations
    # bound_box is the exact AABB here: its centre is the box centre whatever the yaw.
    np.testing.assert_allclose(ann.T_world_object, box_pose(), atol=1e-9)
    np.testing.assert_allclose(ann.size, BOX_SIZE)
    assert ann.category == "mug" and ann.mesh_path == str(tmp_path / "meshes/cup.obj")


def test_selection_crop_and_max_depth(cube_scene):
    full = CubeDioramaSequence(cube_scene / "transforms.json")
    seq = CubeDioramaSequence(cube_scene, stride=2, frame_range=(1, None), edge_crop=5, max_depth=0.7)
    assert seq.frame_numbers == [1, 3] and len(seq) == 2
    assert (seq.intrinsics.cx, seq.intrinsics.width, seq.intrinsics.height) == (CD_K.cx - 5, 150, 110)
    a, b = full[1], seq[0]
    assert b.index == 1
    np.testing.assert_array_equal(b.rgb, a.rgb[5:-5, 5:-5])
    expected = np.where(a.depth[5:-5, 5:-5] > 0.7, 0.0, a.depth[5:-5, 5:-5])
    np.testing.assert_array_equal(b.depth, expected)
    # The cropped camera puts the same pixel on the same world point.
    kept = _crop_mask(a.instance_mask == 150, 5) & (a.depth <= 0.7)
    np.testing.assert_allclose(frame_points(b, 150), backproject(a.depth, a.intrinsics, a.T_world_camera, kept), atol=1e-12)


def _crop_mask(mask, c):
    out = np.zeros_like(mask)
    out[c:-c, c:-c] = mask[c:-c, c:-c]
    return out


def test_frames_load_lazily(cube_scene):
    for png in (cube_scene / "images").glob("*.png"):
        png.unlink()
    seq = open_sequence(cube_scene)  # the index and poses only: no image is read here
    assert len(seq) == len(CAMERA_EYES)
    with pytest.raises(DatasetError, match=r"1\.png: missing file"):
        seq[0]


def test_cube_diorama_unknown_label_warns_and_is_skipped(tmp_path):
    write_cube_diorama(tmp_path, name="teapot")
    seq = open_sequence(tmp_path)
    with pytest.warns(DatasetWarning, match="unknown label 'teapot'"):
        frame = seq[0]
    assert frame.detections == [] and not frame.instance_mask.any()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per label and map, not per frame
        seq[1]
    assert seq.annotations == []


@pytest.mark.parametrize(
    "damage, match, when",
    [
        (lambda r: (r / "transforms.json").unlink(), "transforms.json: missing file", "open"),
        (lambda r: (r / "images/1.depth.png").unlink(), r"1\.depth\.png: missing file", "frame"),
        (lambda r: _truncate(r / "images/1.png"), "truncated PNG", "frame"),
        (lambda r: (r / "images/1.instance.png").write_bytes(b"not an image"), "cannot decode", "frame"),
        (lambda r: write_png(r / "images/1.depth.png", np.zeros((120, 160), np.uint16)), "depth is zero everywhere", "frame"),
        (lambda r: write_png(r / "images/1.depth.png", np.ones((60, 80), np.uint16)), "must both be 160x120", "frame"),
        (lambda r: _edit_meta(r, lambda m: m["frames"][0]["transform_matrix"][0].__setitem__(0, 2.0)), "not a rigid", "open"),
        (lambda r: _edit_meta(r, lambda m: m.pop("integer_depth_scale")), "missing keys", "open"),
    ],
)
def test_cube_diorama_bad_inputs(cube_scene, damage, match, when):
    damage(cube_scene)
    with pytest.raises(DatasetError, match=match):
        seq = CubeDioramaSequence(cube_scene)
        assert when == "frame"
        seq[0]


def _truncate(path: pathlib.Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _edit_meta(root: pathlib.Path, edit) -> None:
    meta = json.loads((root / "transforms.json").read_text())
    edit(meta)
    (root / "transforms.json").write_text(json.dumps(meta))


# ----------------------------------------------------------------------------------------
# ScanNet layout

SN_K_DEPTH = np.array([[120.0, 0.0, 79.5], [0.0, 120.0, 59.5], [0.0, 0.0, 1.0]])
# A colour camera at about twice the resolution with its own principal point,
# as in ScanNet (1296x968 colour vs 640x480 depth).
SN_K_COLOR = np.array([[245.0, 0.0, 163.0], [0.0, 244.0, 121.5], [0.0, 0.0, 1.0]])
SN_COLOR_SIZE = (330, 246)
SN_TSV = "".join(
    "\t".join(row) + "\n"
    for row in [
        ("id", "raw_category", "category", "count", "nyu40id", "nyu40class"),
        ("1", "wall", "wall", "1", "1", "wall"),
        ("2", "floor", "floor", "1", "2", "floor"),
        ("5", "coffee mug", "mug", "1", "40", "otherprop"),
    ]
)


def _intrinsic_file(K: np.ndarray) -> str:
    K4 = np.eye(4)
    K4[:3, :3] = K
    return "\n".join(" ".join(f"{v:.6f}" for v in row) for row in K4)


def write_scannet(root: pathlib.Path, n_frames: int = 4, bad_pose: int = 2) -> None:
    T_box = box_pose()
    K_c = CameraIntrinsics(SN_K_COLOR[0, 0], SN_K_COLOR[1, 1], SN_K_COLOR[0, 2], SN_K_COLOR[1, 2], *SN_COLOR_SIZE)
    K_d = CameraIntrinsics(SN_K_DEPTH[0, 0], SN_K_DEPTH[1, 1], SN_K_DEPTH[0, 2], SN_K_DEPTH[1, 2], 160, 120)
    for sub in ("color", "depth", "pose", "intrinsic", "instance-filt", "label-filt"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "intrinsic/intrinsic_color.txt").write_text(_intrinsic_file(SN_K_COLOR))
    (root / "intrinsic/intrinsic_depth.txt").write_text(_intrinsic_file(SN_K_DEPTH))
    (root.parent / "scannetv2-labels.combined.tsv").write_text(SN_TSV)
    for i in range(n_frames):
        T = look_at(CAMERA_EYES[i % len(CAMERA_EYES)])
        depth, _ = render(camera_rays(K_d), T, T_box)
        write_png(root / f"depth/{i}.png", np.round(depth * 1000).astype(np.uint16))
        depth_c, box_c = render(camera_rays(K_c), T, T_box)
        assert cv2.imwrite(str(root / f"color/{i}.jpg"), rgb_to_bgr(render_rgb(depth_c, box_c)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        write_png(root / f"instance-filt/{i}.png", np.where(box_c, 3, 0).astype(np.uint8))
        write_png(root / f"label-filt/{i}.png", np.where(box_c, 5, 2).astype(np.uint16))
        pose = np.full((4, 4), -np.inf) if i == bad_pose else T
        (root / f"pose/{i}.txt").write_text("\n".join(" ".join(f"{v:.9f}" for v in row) for row in pose))


@pytest.fixture
def scannet_scene(tmp_path) -> pathlib.Path:
    root = tmp_path / "scans" / "scene0000_00"
    write_scannet(root)
    return root


def test_scannet_frames(scannet_scene):
    with pytest.warns(DatasetWarning, match="-inf/NaN poses"):
        seq = open_sequence(scannet_scene, label_tsv=scannet_scene.parent / "scannetv2-labels.combined.tsv")
    assert isinstance(seq, ScanNetSequence)
    assert seq.frame_numbers == [0, 1, 3]  # frame 2's pose is -inf
    # Depth camera, 10 px cropped per border as vMAP does.
    assert seq.intrinsics == CameraIntrinsics(120.0, 120.0, 69.5, 49.5, 140, 100)
    frame = seq[2]
    assert frame.index == 3 and frame.timestamp == pytest.approx(3 / 30)
    np.testing.assert_allclose(frame.T_world_camera, look_at(CAMERA_EYES[3]), atol=1e-8)
    K_d = CameraIntrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
    depth, box = render(camera_rays(K_d), look_at(CAMERA_EYES[3]), box_pose())
    np.testing.assert_allclose(frame.depth, depth[10:-10, 10:-10], atol=0.0005 + 1e-6)  # millimetre PNG
    # Labels resampled from the colour camera: nearest-neighbour resampling of
    # an edge that lies between the two cameras' pixel grids moves it by up to
    # a pixel, so compare away from the edges.
    box = box[10:-10, 10:-10]
    inner, outer = _erode(box), ~_dilate(box)
    assert np.all(frame.instance_mask[inner] == 3) and np.all(frame.instance_mask[outer] == 0)
    (det,) = frame.detections
    assert (det.instance_id, det.label) == (3, "mug")  # TSV id 5 "coffee mug" -> mug; floor -> dropped
    # Colour resampled into the depth camera lands on the same pixels: box red.
    red = frame.rgb[..., 0] > 0.6
    assert np.all(red[inner]) and not np.any(red[outer])


def _erode(mask):
    return cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _dilate(mask):
    return cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def test_scannet_finds_label_tsv_and_applies_max_depth(scannet_scene):
    with pytest.warns(DatasetWarning):
        seq = ScanNetSequence(scannet_scene, max_depth=0.6, edge_crop=0)
    frame = seq[0]
    K_d = CameraIntrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
    depth, _ = render(camera_rays(K_d), look_at(CAMERA_EYES[0]), box_pose())
    assert frame.depth.max() <= 0.6 and np.all(frame.depth[depth > 0.6005] == 0)
    assert np.any(frame.depth > 0)


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda r: (r / "intrinsic/intrinsic_depth.txt").unlink(), "intrinsic_depth.txt: missing file"),
        (lambda r: (r / "color/0.jpg").write_bytes((r / "color/0.jpg").read_bytes()[:-200]), "truncated JPEG"),
        (lambda r: (r / "pose/1.txt").write_text(_intrinsic_file(np.diag([1.0, 2.0, 1.0]))), "not a rigid"),
        (lambda r: (r.parent / "scannetv2-labels.combined.tsv").unlink(), "scannetv2-labels.combined.tsv"),
        (lambda r: (r / "label-filt/0.png").unlink(), r"label-filt/0\.png: missing file"),
    ],
)
def test_scannet_bad_inputs(scannet_scene, damage, match):
    damage(scannet_scene)
    with pytest.raises(DatasetError, match=match), warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        ScanNetSequence(scannet_scene)[0]


def _scan2cad_trs(T: np.ndarray, scale) -> dict:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
    return {"translation": T[:3, 3].tolist(), "rotation": [w, x, y, z], "scale": list(scale)}


def test_scan2cad_boxes_match_the_cad_corners(scannet_scene, tmp_path):
    M_scan = look_at((0.3, 0.2, 1.0), (0.0, 0.0, 0.0))
    M_cad = look_at((1.0, -0.5, 0.3), (0.2, 0.1, 0.3))
    center, half, scale = np.array([0.01, 0.2, -0.03]), np.array([0.3, 0.45, 0.25]), np.array([0.5, 0.4, 0.6])
    model = {"trs": _scan2cad_trs(M_cad, scale), "center": center.tolist(), "bbox": half.tolist()}
    entry = {
        "id_scan": "scene0000_00",
        "trs": _scan2cad_trs(M_scan, (1.0, 1.0, 1.0)),
        "aligned_models": [{**model, "catid_cad": "03001627", "id_cad": "abcdef0123"}, {**model, "catid_cad": "04379243", "id_cad": "table"}],
    }
    path = tmp_path / "full_annotations.json"
    path.write_text(json.dumps([entry]))
    with pytest.warns(DatasetWarning):
        seq = ScanNetSequence(scannet_scene, scan2cad=path)
    (ann,) = seq.annotations  # the table is not a prior category
    assert ann.category == "chair"
    # The CAD box corners, mapped into the scan frame, are our box's corners.
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    M = np.linalg.inv(M_scan) @ M_cad @ np.diag([*scale, 1.0])
    cad = (center + signs * half) @ M[:3, :3].T + M[:3, 3]
    ours = (signs * ann.size / 2) @ ann.T_world_object[:3, :3].T + ann.T_world_object[:3, 3]
    assert np.abs(cKDTree(ours).query(cad)[0]).max() < 1e-9
    # CAD +y (ShapeNet up) is our +z.
    up = M[:3, :3] @ [0.0, 1.0, 0.0]
    np.testing.assert_allclose(ann.T_world_object[:3, 2], up / np.linalg.norm(up), atol=1e-12)


# ----------------------------------------------------------------------------------------
# PRENOM / RO-MAP (TUM style) layout

TUM_K = CameraIntrinsics(fx=140.0, fy=138.0, cx=80.2, cy=59.7, width=160, height=120)
TUM_DEPTH_FACTOR = 5000.0
TUM_CONFIG = """%YAML:1.0
---
Camera.fx: 140.0
Camera.fy: 138.0
Camera.cx: 80.2
Camera.cy: 59.7
Camera.k1: {k1}
Camera.k2: 0.0
Camera.p1: 0.0
Camera.p2: 0.0
Camera.width: 160
Camera.height: 120
Camera.RGB: 1
DepthMapFactor: 5.0e+03
ThDepth: 1e-05
Tbc: !!opencv-matrix
   rows: 2
   cols: 2
   dt: f
   data: [1.0, 0.0, 0.0, 1.0]
"""
CUP = 41  # YOLO/COCO class id of "cup"


def write_tum(root: pathlib.Path, k1: float = 0.0, unposed_frame: int = 3) -> list[float]:
    """A PRENOM-style sequence of the box; returns the image timestamps."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "config.yaml").write_text(TUM_CONFIG.format(k1=k1))
    K = TUM_K.K
    rays = _distorted_rays(K, np.array([k1, 0, 0, 0, 0.0]), TUM_K.width, TUM_K.height)
    times = [1.0 + 0.1 * i for i in range(4)]
    lines, gt = ["# timestamp filename"], ["# timestamp tx ty tz qx qy qz qw"]
    for i, t in enumerate(times):
        name = f"{t:.6f}.png"
        T = look_at(CAMERA_EYES[i])
        depth, box = render(rays, T, box_pose())
        write_png(root / "rgb" / name, rgb_to_bgr(render_rgb(depth, box)))
        write_png(root / "depth" / name, np.round(depth * TUM_DEPTH_FACTOR).astype(np.uint16))
        classes = np.where(box, CUP, 0).astype(np.uint8)
        classes[:6, :6] = CUP  # a cup-class blob outside the detection box: not part of the instance
        write_png(root / "instance" / name, classes)
        v, u = np.nonzero(box)
        bbox = f"{CUP} {u.min() - 1} {v.min() - 1} {u.max() - u.min() + 3} {v.max() - v.min() + 3} 0.87\n"
        (root / "bbox").mkdir(exist_ok=True)
        (root / "bbox" / f"{t:.6f}.txt").write_text(bbox)
        lines.append(f"{t:.6f} {name}")
        if i != unposed_frame:
            x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
            # Ground truth 5 ms off the image clock, and a decoy pose 60 ms away.
            gt.append(f"{t + 0.005:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {x:.12f} {y:.12f} {z:.12f} {w:.12f}")
            gt.append(f"{t + 0.06:.6f} 9 9 9 0 0 0 1")
    (root / "img.txt").write_text("\n".join(lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    return times


def _distorted_rays(K: np.ndarray, dist: np.ndarray, w: int, h: int) -> np.ndarray:
    """Rays (z = 1) of the pixels of a camera with lens distortion ``dist``."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel()], axis=-1)[:, None, :]
    xy = cv2.undistortPoints(pixels, K, dist).reshape(h, w, 2)
    return np.concatenate([xy, np.ones((h, w, 1))], axis=-1)


def test_tum_frames(tmp_path):
    times = write_tum(tmp_path)
    with pytest.warns(DatasetWarning, match="no pose within"):
        seq = open_sequence(tmp_path)
    assert isinstance(seq, TUMSequence) and len(seq) == 3  # the unposed frame is skipped
    assert seq.intrinsics == TUM_K
    for k, frame in enumerate(seq):
        assert frame.timestamp == pytest.approx(times[k])
        np.testing.assert_allclose(frame.T_world_camera, look_at(CAMERA_EYES[k]), atol=1e-8)  # nearest, not the decoy
        depth, box = render(camera_rays(TUM_K), look_at(CAMERA_EYES[k]), box_pose())
        np.testing.assert_allclose(frame.depth, depth, atol=0.5 / TUM_DEPTH_FACTOR + 1e-7)
        np.testing.assert_array_equal(frame.instance_mask, box.astype(np.int32))  # blob outside the box excluded
        (det,) = frame.detections
        assert (det.label, det.score) == ("mug", pytest.approx(0.87))
        v, u = np.nonzero(box)
        assert det.box == (u.min(), v.min(), u.max() + 1, v.max() + 1)  # from the mask, not the padded bbox


def test_tum_undistorts_with_the_config_distortion(tmp_path):
    write_tum(tmp_path, k1=-0.25)
    with pytest.warns(DatasetWarning):
        frame = TUMSequence(tmp_path)[0]
    depth, _ = render(camera_rays(TUM_K), look_at(CAMERA_EYES[0]), box_pose())
    raw = cv2.imread(str(tmp_path / "depth" / "1.000000.png"), cv2.IMREAD_UNCHANGED) / TUM_DEPTH_FACTOR

    def agreement(d):
        valid = (d > 0) & (depth > 0)
        return np.mean(np.abs(d - depth)[valid] < 0.03 * depth[valid])

    # Nearest-neighbour undistortion shifts samples by up to half a pixel,
    # which on the ground plane seen at a grazing angle is a few % of depth;
    # without undistortion most of the image is off by more.
    assert agreement(frame.depth) > 0.99 and agreement(raw) < 0.9


def test_opencv_yaml_header_and_matrix(tmp_path):
    (tmp_path / "c.yaml").write_text(TUM_CONFIG.format(k1=0.0))
    config = read_opencv_yaml(tmp_path / "c.yaml")
    assert config["Camera.fx"] == 140.0 and config["Tbc"]["data"] == [1.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize(
    "damage, match",
    [
        (lambda r: (r / "config.yaml").unlink(), "config.yaml: missing file"),
        (lambda r: (r / "config.yaml").write_text(TUM_CONFIG.format(k1=0).replace("DepthMapFactor", "Depth")), "DepthMapFactor"),
        (lambda r: (r / "groundtruth.txt").write_text("1.005 0 0 0 0 0 0 2\n"), "norm 2"),
        (lambda r: (r / "bbox/1.000000.txt").unlink(), r"1\.000000\.txt: missing file"),
        (lambda r: write_png(r / "depth/1.000000.png", np.ones((60, 80), np.uint16)), "sizes differ"),
        (lambda r: write_png(r / "depth/1.000000.png", np.zeros((120, 160), np.uint16)), "zero everywhere"),
    ],
)
def test_tum_bad_inputs(tmp_path, damage, match):
    write_tum(tmp_path)
    damage(tmp_path)
    with pytest.raises(DatasetError, match=match), warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        TUMSequence(tmp_path)[0]


def test_detect_format(tmp_path, cube_scene):
    assert detect_format(cube_scene) == "cube_diorama" and detect_format(cube_scene / "transforms.json") == "cube_diorama"
    write_tum(tmp_path / "tum")
    assert detect_format(tmp_path / "tum") == "tum"
    write_scannet(tmp_path / "sn")
    assert detect_format(tmp_path / "sn") == "scannet"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        open_sequence(tmp_path / "empty")


# ----------------------------------------------------------------------------------------
# Fusion helpers


def test_fit_box_recovers_an_oriented_box_from_surface_points():
    rng = np.random.default_rng(0)
    T = box_pose()
    faces = rng.uniform(-0.5, 0.5, (20000, 3))
    axis = rng.integers(0, 3, 20000)
    faces[np.arange(20000), axis] = np.sign(faces[np.arange(20000), axis]) * 0.5
    points = (faces * BOX_SIZE) @ T[:3, :3].T + T[:3, 3]
    frame = T.copy()
    frame[:3, 3] = (1.0, 2.0, 3.0)  # only the frame's rotation matters
    fitted, size = fit_box(voxel_downsample(points, 0.002), frame, tail=0.0)
    np.testing.assert_allclose(fitted, T, atol=2e-4)  # uniform samples reach the faces to ~1e-4 m
    np.testing.assert_allclose(size, BOX_SIZE, atol=4e-4)


# ----------------------------------------------------------------------------------------
# The real Cube Diorama room (skipped where ../shared is absent)


def test_real_room_index(cube_diorama_room):
    meta = json.loads((cube_diorama_room / "transforms.json").read_text())
    seq = open_sequence(cube_diorama_room)
    assert len(seq) == 100
    k = seq.intrinsics
    assert (k.fx, k.fy, k.width, k.height) == (meta["fl_x"], meta["fl_y"], meta["w"], meta["h"])
    assert (k.cx, k.cy) == (meta["cx"] - 0.5, meta["cy"] - 0.5)  # instant-ngp pixel centres at +0.5
    assert seq.depth_scale == meta["integer_depth_scale"]
    frame = seq[0]
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.dtype == np.float32
    assert {(d.instance_id, d.label) for d in frame.detections} == {(100, "plant"), (150, "mug"), (200, "laptop"), (255, "book")}


def test_real_room_two_views_agree(cube_diorama_room):
    """Depth of frames 36 and 57 (82 deg apart) through their poses: the laptop's surfaces coincide."""
    seq = open_sequence(cube_diorama_room)
    a, b = seq[36], seq[57]
    nn = cKDTree(frame_points(b, 200)).query(frame_points(a, 200))[0]
    median = float(np.median(nn))
    print(f"real room frames 36/57 laptop: median nearest-neighbour distance {median * 1000:.3f} mm")
    assert median < 0.002
    # The check discriminates: reading depth as distance along the ray (the
    # other common convention) puts the two views apart by more than 2 mm.
    rays = np.linalg.norm(camera_rays(seq.intrinsics), axis=-1).astype(np.float32)
    wrong = [backproject(f.depth / rays, f.intrinsics, f.T_world_camera, f.instance_mask == 200) for f in (a, b)]
    assert np.median(cKDTree(wrong[1]).query(wrong[0])[0]) > 0.002


def test_real_room_annotations(cube_diorama_room):
    seq = open_sequence(cube_diorama_room, annotation_stride=2)
    meta = json.loads((cube_diorama_room / "transforms.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error", DatasetWarning)  # every box inside its bound_box
        annotations = seq.annotations
    assert [(a.name, a.category) for a in annotations] == [("book", "book"), ("laptop", "laptop"), ("cup", "mug"), ("bluebell", "plant")]
    frame = seq[60]
    for ann, obj in zip(annotations, meta["objects"]):
        R = np.asarray(obj["X_WO"])[:3, :3]
        np.testing.assert_allclose(ann.T_world_object[:3, :3], R, atol=1e-6)  # X_WO's rotation (float32)
        box = np.asarray(obj["bound_box"])
        assert np.prod(ann.size) < np.prod(box[1] - box[0])  # tighter than the loose bound_box
        # The box holds the object's points of a frame it was fused from.
        local = (frame_points(frame, ann.instance_id) - ann.T_world_object[:3, 3]) @ ann.T_world_object[:3, :3]
        inside = np.all(np.abs(local) <= ann.size / 2 + 0.002, axis=1)  # 2 mm: a pixel footprint at 1-2 m
        assert inside.mean() > 0.995
        print(f"{ann.name}: size {np.round(ann.size * 1000, 1)} mm, centre {np.round(ann.T_world_object[:3, 3], 4)}")

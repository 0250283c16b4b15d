"""Camera tracking (prenom_warp.tracking; docs/mapping.md, "Camera tracking").

A dense generated orbit (150 frames of one turn, 128x96: about 5 cm and
2.4 degrees between frames) gives pairs with a known relative motion; the
torch odometry and open3d's must recover it, a frame without depth and a
frame from the far side of the orbit must be reported lost and skipped,
and ``prenom map --poses track`` must map a few frames with the tracked
poses and say how tracking went in run.json.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from prenom_warp.base.errors import InputValueError
from prenom_warp.tracking import (
    OdometryConfig,
    RGBDPyramid,
    Tracker,
    TrackingConfig,
    absolute_trajectory_error,
    dense_odometry,
    relative_pose_errors,
    rigid_alignment,
    track_frames,
)
from prenom_warp.tracking.odometry import make_odometry

WIDTH, HEIGHT = 128, 96


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """One intra-op thread: the odometry's many small ops on a busy 2-core machine slow down
    tenfold when two threads contend (the figures of docs/mapping.md are measured the same way)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _motion(T) -> tuple[float, float]:
    """Translation (cm) and rotation (degrees) of a rigid transform."""
    return 100 * float(np.linalg.norm(T[:3, 3])), float(np.degrees(Rotation.from_matrix(T[:3, :3]).magnitude()))


@pytest.fixture(scope="module")
def orbit():
    from prenom_warp.data.scenes import SceneConfig, generate_scene

    scale = WIDTH / 640
    config = SceneConfig(n_objects=(2, 2), n_frames=150, width=WIDTH, height=HEIGHT, focal=SceneConfig.focal * scale,
                         cx=(WIDTH - 1) / 2, cy=(HEIGHT - 1) / 2)
    return generate_scene(1, config, categories=["mug", "book"])


def _relative(a, b) -> np.ndarray:
    """T_a_b: b's camera into a's."""
    return np.linalg.inv(a.T_world_camera) @ b.T_world_camera


# ---- metrics ----------------------------------------------------------------------------


def test_ate_is_zero_after_aligning_a_rigidly_moved_trajectory_and_rpe_sees_one_bad_step():
    rng = np.random.default_rng(0)
    truth = np.stack([np.eye(4)] * 20)
    truth[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (20, 3))).as_matrix()
    truth[:, :3, 3] = np.cumsum(rng.normal(0, 0.05, (20, 3)), axis=0)
    move = np.eye(4)
    move[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    move[:3, 3] = [1.0, -2.0, 0.5]
    estimate = move @ truth
    ate = absolute_trajectory_error(estimate, truth)
    assert ate["rmse_m"] < 1e-9
    np.testing.assert_allclose(np.array(ate["alignment"]) @ move, np.eye(4), atol=1e-9)
    assert absolute_trajectory_error(estimate, truth, align=False)["rmse_m"] > 0.5
    # One frame off by 1 cm along x: two relative motions see it, the rest are exact.
    estimate = truth.copy()
    estimate[7, :3, 3] += [0.01, 0.0, 0.0]
    rpe = relative_pose_errors(estimate, truth)
    errors = np.array(rpe["translation_m"])
    assert np.flatnonzero(errors > 1e-9).tolist() == [6, 7] and np.allclose(errors[[6, 7]], 0.01)
    assert rpe["rotation_deg_max"] < 1e-6
    with pytest.raises(InputValueError, match="as many poses"):
        absolute_trajectory_error(estimate[:5], truth)
    np.testing.assert_allclose(rigid_alignment(truth[:, :3, 3], truth[:, :3, 3]), np.eye(4), atol=1e-9)


# ---- odometry -------------------------------------------------------------------------------


def test_torch_odometry_recovers_a_known_motion_from_rest(orbit):
    source, target = orbit.frames[12], orbit.frames[10]  # two frames apart: about 10 cm, 5 degrees
    true = _relative(target, source)
    assert _motion(true)[0] > 5.0
    config = OdometryConfig()
    result = dense_odometry(RGBDPyramid(source.rgb, source.depth, source.intrinsics, config),
                            RGBDPyramid(target.rgb, target.depth, target.intrinsics, config), np.eye(4), config)
    error_cm, error_deg = _motion(np.linalg.inv(true) @ result.T_target_source)
    # 128x96 pixels, 1 cm each at 1.5 m: a few millimetres, a tenth of a degree (measured 0.2 cm, 0.06 deg).
    assert error_cm < 0.6 and error_deg < 0.25, (error_cm, error_deg)
    assert result.fitness > 0.7 and result.converged


def test_torch_and_open3d_odometry_agree(orbit):
    pytest.importorskip("open3d")
    source, target = orbit.frames[31], orbit.frames[30]
    true = _relative(target, source)
    config = OdometryConfig()
    estimates = {}
    for backend in ("torch", "open3d"):
        odometry = make_odometry(backend, source.intrinsics, config)
        result = odometry.align(odometry.prepare(source), odometry.prepare(target), np.eye(4))
        assert result.ok and result.fitness > 0.6, (backend, result)
        estimates[backend] = result.T_target_source
        error_cm, error_deg = _motion(np.linalg.inv(true) @ result.T_target_source)
        # open3d rounds correspondences to the nearest pixel and differentiates depth across occlusion
        # edges: at 128x96 it lands within about 1-2 cm and 1 degree (the torch twin within millimetres).
        assert error_cm < 2.5 and error_deg < 1.2, (backend, error_cm, error_deg)
    apart_cm, apart_deg = _motion(np.linalg.inv(estimates["torch"]) @ estimates["open3d"])
    assert apart_cm < 2.5 and apart_deg < 1.2


# ---- the tracker ------------------------------------------------------------------------------


def test_lost_frames_are_reported_and_skipped_never_given_a_stale_pose(orbit):
    frames = list(orbit.frames[:8])
    blind = frames[3].depth.copy()
    blind[:, 4:] = 0.0  # 3 % of the pixels keep depth
    frames[3] = dataclasses.replace(frames[3], depth=blind)
    frames[5] = dataclasses.replace(orbit.frames[75], index=frames[5].index)  # the far side of the orbit
    tracker = Tracker(frames[0].intrinsics, TrackingConfig(backend="torch"))
    posed = list(track_frames(frames, tracker, depth=2))
    assert [f.index for f in posed] == [0, 1, 2, 4, 6, 7]
    lost = {entry["frame_index"]: entry["reason"] for entry in tracker.lost}
    assert set(lost) == {3, 5}
    assert "too few valid depth pixels" in lost[3]
    assert "fitness" in lost[5] or "diverged" in lost[5], lost[5]
    for frame in posed:
        error_cm, error_deg = _motion(np.linalg.inv(orbit.frames[frame.index].T_world_camera) @ frame.T_world_camera)
        assert error_cm < 1.0 and error_deg < 0.5, (frame.index, error_cm, error_deg)
    report = tracker.report()
    assert report["tracked"] == 6 and report["frames"] == 8 and report["errors"]["ate"]["rmse_m"] < 0.01


def test_a_short_stretch_of_the_orbit_is_tracked_within_a_centimetre(orbit):
    tracker = Tracker(orbit.frames[0].intrinsics, TrackingConfig(backend="torch"))
    for frame in orbit.frames[:24]:
        assert tracker.track(frame) is not None
    report = tracker.report()
    # Keyframes by motion: the frames are 5 cm apart, a keyframe every 10 cm or 10 degrees.
    assert 5 <= len(report["keyframes"]) <= 14 and report["icp_accepted"] >= 1
    assert report["errors"]["ate"]["rmse_m"] < 0.01 and report["errors"]["rpe"]["rotation_deg_max"] < 0.5, report["errors"]


def test_the_backend_choice_is_checked():
    from prenom_warp.tracking.odometry import resolve_backend

    assert resolve_backend("torch", "cpu") == "torch" and resolve_backend("auto", "cuda") == "torch"
    with pytest.raises(InputValueError, match="CPU only"):
        resolve_backend("open3d", "cuda")
    with pytest.raises(InputValueError, match="expected one of"):
        resolve_backend("orb-slam", "cpu")


# ---- prenom map --poses track ------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")  # 2 iterations: no surface yet
def test_map_with_tracked_poses_end_to_end(orbit, tmp_path):
    from prenom_warp.apps.cli import main
    from prenom_warp.data.scenes import write_cube_diorama

    n = 10
    scene = dataclasses.replace(orbit, frames=orbit.frames[:n], true_poses=orbit.true_poses[:n])
    write_cube_diorama(scene, tmp_path / "scene")
    depth_png = tmp_path / "scene" / "images" / "5.depth.png"  # frame 4: depth in one corner only
    depth = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    depth[:, 4:] = 0
    cv2.imwrite(str(depth_png), depth)
    argv = ["map", str(tmp_path / "scene"), "--out", str(tmp_path / "out"), "--poses", "track", "--device", "cpu",
            "--iterations", "2", "--frame-iterations", "1", "--rays", "64", "--mesh-resolution", "16", "--no-priors"]
    assert main(argv) == 0
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    tracking = run["tracking"]
    assert run["poses"] == "track" and tracking["frames"] == n and tracking["tracked"] == n - 1
    assert [entry["frame_index"] for entry in tracking["lost"]] == [4]
    assert "too few valid depth pixels" in tracking["lost"][0]["reason"]
    assert tracking["backend"] == "torch" and tracking["errors"]["ate"]["rmse_m"] < 0.01
    objects = json.loads((tmp_path / "out" / "objects.json").read_text())
    assert sorted(o["category"] for o in objects) == ["book", "mug"]
    for obj in objects:
        truth = next(s for s in orbit.objects if s.category == obj["category"])
        assert np.linalg.norm(np.array(obj["T_world_object"])[:3, 3] - truth.T_world_object[:3, 3]) < 0.05

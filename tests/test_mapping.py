"""The online mapper: association, coarse state, canonicalisation, output folder, end to end.

Synthetic inputs are built here (box surfaces seen from an orbit, line
segments of projected box edges, a prior density grid made from a known
mesh, a rendered two-mug scene); the last test maps the real Cube Diorama
room through the ``prenom map`` command.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from prenom_warp.data.datasets.fusion import voxel_downsample
from prenom_warp.base.errors import InputValueError
from prenom_warp.base.frames import CameraIntrinsics, Detection
from prenom_warp.mapping import association as assoc
from prenom_warp.mapping import canonicalisation as canon
from prenom_warp.mapping import free_space, icp
from prenom_warp.mapping import object_state as ostate
from prenom_warp.mapping import output
from prenom_warp.core.metrics import pose_errors, sample_surface
from prenom_warp.data.render import look_at
from prenom_warp.core.rays import ObjectState

INTRINSICS = CameraIntrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)


def _yaw_pose(yaw_deg: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = ostate.yaw_rotation(np.radians(yaw_deg))
    T[:3, 3] = t
    return T


def _box_surface(size, n: int, seed: int = 0):
    """(n, 3) points and outward normals uniformly on a box's faces (object frame)."""
    rng = np.random.default_rng(seed)
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    axis, sign = face // 2, np.where(face % 2, 1.0, -1.0)
    points = (rng.random((n, 3)) - 0.5) * size
    points[np.arange(n), axis] = sign * size[axis] / 2
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return points, normals


def _orbit(target, radius: float, azimuths_deg, height: float = 0.4):
    target = np.asarray(target, dtype=np.float64)
    return [
        look_at(target + [radius * np.cos(np.radians(a)), radius * np.sin(np.radians(a)), height], target) for a in azimuths_deg
    ]


def _observe_box(step, T_world_box, size, T_world_camera, label="book", instance_id=1, n=6000, seed=0):
    """The Observation of a box's camera-facing faces: its world cloud and the box of its projection."""
    p, nrm = _box_surface(size, n, seed)
    world = p @ T_world_box[:3, :3].T + T_world_box[:3, 3]
    normals = nrm @ T_world_box[:3, :3].T
    visible = np.einsum("ij,ij->i", T_world_camera[:3, 3] - world, normals) > 0
    world = world[visible]
    cam = (world - T_world_camera[:3, 3]) @ T_world_camera[:3, :3]
    u = INTRINSICS.fx * cam[:, 0] / cam[:, 2] + INTRINSICS.cx
    v = INTRINSICS.fy * cam[:, 1] / cam[:, 2] + INTRINSICS.cy
    box = (int(np.floor(u.min())), int(np.floor(v.min())), int(np.ceil(u.max())) + 1, int(np.ceil(v.max())) + 1)
    points = voxel_downsample(world, 0.005)
    return assoc.Observation(step, step, T_world_camera, INTRINSICS, Detection(instance_id, label, box), points)


# --------------------------------------------------------------------------- association


def test_components_are_scipys_connected_components():
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(3)
    for _ in range(300):
        n, m = int(rng.integers(1, 50)), int(rng.integers(0, 60))
        pairs = rng.integers(0, n, (m, 2))
        graph = coo_matrix((np.ones(m, dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        # The same labels, numbered alike (by each component's smallest node), not only the same partition.
        np.testing.assert_array_equal(assoc._components(n, pairs), connected_components(graph, directed=False)[1])


def test_point_bounds_and_zero_tail_bounds_are_the_extremes():
    from prenom_warp.data.datasets.fusion import point_bounds, robust_bounds

    points = np.round(np.random.default_rng(6).normal(size=(777, 3)), 2)  # ties too
    for lo, hi in (point_bounds(points), robust_bounds(points, 0.0)):
        np.testing.assert_array_equal(lo, points.min(axis=0))
        np.testing.assert_array_equal(hi, points.max(axis=0))
    np.testing.assert_array_equal(robust_bounds(points, 0.0)[0], np.percentile(points, 0.0, axis=0))


def test_main_clusters_drop_small_outlier_clusters():
    rng = np.random.default_rng(0)
    main = rng.random((500, 3)) * 0.1
    stray = rng.random((20, 3)) * 0.01 + [0.5, 0.0, 0.0]  # flying pixels 40 cm away
    kept = assoc.main_clusters(np.concatenate([main, stray]), tolerance=0.02, min_fraction=0.1)
    assert len(kept) == 500 and kept[:, 0].max() <= 0.1


def test_farthest_point_sample_is_the_greedy_float64_sampling():
    """The float32 in-place loop picks what the plain greedy definition picks:
    each point the farthest (Euclidean, metres) from those chosen so far."""
    rng = np.random.default_rng(3)
    points = rng.random((3000, 3)) * [0.3, 0.2, 0.1] + [2.0, -1.0, 0.5]  # a cloud away from the origin
    chosen = [0]
    distance = np.linalg.norm(points - points[0], axis=1)
    for _ in range(99):
        chosen.append(int(distance.argmax()))
        distance = np.minimum(distance, np.linalg.norm(points - points[chosen[-1]], axis=1))
    np.testing.assert_array_equal(assoc.farthest_point_sample(points, 100), points[chosen])
    small = points[:50]
    np.testing.assert_array_equal(assoc.farthest_point_sample(small, 100), small)  # fewer points than asked: all


def test_box_iou_and_projected_box():
    assert assoc.box_iou((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    assert assoc.box_iou((0, 0, 10, 10), (20, 20, 30, 30)) == 0.0
    T_cam = look_at([0.0, -1.0, 0.0], [0.0, 0.0, 0.0])
    T_box, size = np.eye(4), np.array([0.2, 0.2, 0.2])
    corners = assoc.box_corners(T_box, size)
    cam = (corners - T_cam[:3, 3]) @ T_cam[:3, :3]
    u = INTRINSICS.fx * cam[:, 0] / cam[:, 2] + INTRINSICS.cx
    box = assoc.project_box(T_box, size, T_cam, INTRINSICS)
    assert box[0] == pytest.approx(u.min()) and box[2] == pytest.approx(u.max() + 1.0)
    # A box around the camera: only the part in front counts, clipped to the image.
    clipped = assoc.project_box(T_box, np.array([0.5, 3.0, 0.5]), T_cam, INTRINSICS)
    assert clipped is not None and clipped[0] >= 0 and clipped[2] <= INTRINSICS.width
    behind = assoc.project_box(_yaw_pose(0, [0, -3, 0]), size, T_cam, INTRINSICS)
    assert behind is None


def test_association_merges_views_of_one_object():
    T_box, size = _yaw_pose(20.0, [0.1, 0.0, 0.05]), np.array([0.16, 0.22, 0.04])
    poses = _orbit(T_box[:3, 3], 0.7, np.arange(0, 360, 20))
    # A gap in the steps: after it only projected IoU can link the views.
    steps = list(range(9)) + [s + 3 for s in range(9, 18)]
    associator = assoc.Associator(assoc.AssociationConfig())
    hows = [how for step, T in zip(steps, poses) for _, _, how in associator.associate([_observe_box(step, T_box, size, T, seed=step)])]
    assert len(associator.tracks) == 1 and associator.tracks[0].n_observations == len(poses)
    assert hows[0] == "new" and {"iou", "piou"} <= set(hows[1:]) and "new" not in hows[1:]
    assert associator.tracks[0].viewpoint_range((0, 0, 1)) == pytest.approx(340.0, abs=1.0)


def test_association_separates_two_nearby_objects():
    size = np.array([0.12, 0.1, 0.1])
    T_a, T_b = _yaw_pose(0.0, [-0.08, 0.0, 0.05]), _yaw_pose(10.0, [0.08, 0.0, 0.05])  # 4 cm apart
    associator = assoc.Associator(assoc.AssociationConfig())
    for step, T in enumerate(_orbit([0, 0, 0.05], 0.8, np.arange(0, 360, 30))):
        observations = [_observe_box(step, T_a, size, T, "mug", 1, seed=step), _observe_box(step, T_b, size, T, "mug", 2, seed=99 + step)]
        associator.associate(observations)
    assert sorted(t.n_observations for t in associator.tracks) == [12, 12]
    for track in associator.tracks:
        centre = track.points().mean(axis=0)
        assert min(np.linalg.norm(centre[:2] - T[:2, 3]) for T in (T_a, T_b)) < 0.02


def test_trusted_ids_associate_by_instance_id():
    size = np.array([0.12, 0.1, 0.1])
    T_a, T_b = _yaw_pose(0.0, [-0.08, 0.0, 0.05]), _yaw_pose(0.0, [0.08, 0.0, 0.05])
    associator = assoc.Associator(assoc.AssociationConfig(trust_ids=True))
    for step, T in enumerate(_orbit([0, 0, 0.05], 0.8, [0, 90, 180])):
        results = associator.associate([_observe_box(step, T_a, size, T, "mug", 7), _observe_box(step, T_b, size, T, "mug", 9)])
        assert [how for _, _, how in results] == (["new", "new"] if step == 0 else ["id", "id"])
    assert sorted((t.instance_id, t.n_observations) for t in associator.tracks) == [(7, 3), (9, 3)]
    assert associator.merge_overlapping() == []


def test_cloud_tests_reject_another_object_behind_in_view():
    """B stands 30 cm behind A on a line of sight: its box overlaps A's projected box, the clouds differ."""
    size = np.array([0.15, 0.15, 0.1])
    T_a = _yaw_pose(0.0, [0.0, 0.0, 0.05])
    poses = _orbit(T_a[:3, 3], 0.8, [-110, -100, -90, -80, -70])
    ray = T_a[:3, 3] - poses[2][:3, 3]
    T_b = _yaw_pose(0.0, T_a[:3, 3] + 0.3 * ray / np.linalg.norm(ray))
    associator = assoc.Associator(assoc.AssociationConfig())
    for step, T in enumerate(poses[:4]):
        associator.associate([_observe_box(step, T_a, size, T, "mug", seed=step)])
    # A later, non-consecutive frame: only the projected IoU can link B to A's track.
    ((_, track, how),) = associator.associate([_observe_box(10, T_b, size, poses[2], "mug", seed=7)])
    assert how == "new" and len(associator.tracks) == 2
    rejected = [entry for entry in associator.log if not entry["passed"]]
    # The overlap test passed (the pair was tested), the cloud tests failed clearly.
    assert len(rejected) == 1 and rejected[0]["how"] == "piou" and rejected[0]["score"] > 0.3
    assert rejected[0]["ranksum_p"] < associator.config.ranksum_alpha


def test_cloud_tests_accept_a_new_side_and_reject_a_touching_twin():
    size = np.array([0.12, 0.1, 0.1])
    T_a, T_b = _yaw_pose(0.0, [0.0, 0.0, 0.05]), _yaw_pose(0.0, [0.125, 0.0, 0.05])  # touching (5 mm gap)
    cfg = assoc.AssociationConfig()
    poses = _orbit([0, 0, 0.05], 0.8, np.arange(0, 360, 40))
    track = assoc.Track(1, _observe_box(0, T_a, size, poses[0]), cfg.voxel_size)
    for step in (1, 2, 3):
        track.add(_observe_box(step, T_a, size, poses[step], seed=step))
    new_side = assoc.cloud_tests(track.points(), track.centroid_history, _observe_box(4, T_a, size, poses[5]).points, cfg)
    twin = assoc.cloud_tests(track.points(), track.centroid_history, _observe_box(4, T_b, size, poses[5]).points, cfg)
    assert new_side.passed, new_side
    # Merging needs both tests; with a 4-view history the rank-sum test is the one that fires.
    assert not twin.passed and twin.ranksum_p < cfg.ranksum_alpha / 10


def test_track_cloud_test_reuses_samples_and_equals_cloud_tests():
    """Track.cloud_test (the merged cloud from the fusion, the track's sample
    kept from the last passed test) gives cloud_tests' very numbers, for
    tested-then-added observations, for a tested-but-not-added one, and for
    observations added without a test."""
    size = np.array([0.12, 0.1, 0.1])
    T_a, T_b = _yaw_pose(0.0, [0.0, 0.0, 0.05]), _yaw_pose(0.0, [0.125, 0.0, 0.05])
    cfg = assoc.AssociationConfig()
    poses = _orbit([0, 0, 0.05], 0.8, np.arange(0, 360, 30))
    track = assoc.Track(1, _observe_box(0, T_a, size, poses[0]), cfg.voxel_size)
    reused = 0
    for step in range(1, 12):
        observation = _observe_box(step, T_a, size, poses[step], seed=step)
        if step in (3, 7):  # a twin tested in between, never added
            twin = _observe_box(step, T_b, size, poses[step], seed=50 + step)
            expected = assoc.cloud_tests(track.points(), track.centroid_history, twin.points, cfg)
            assert track.cloud_test(twin, cfg) == expected
        reused += track._test_sample[0] is track.points()
        if step % 4 != 1:  # steps 1, 5, 9 are added untested
            expected = assoc.cloud_tests(track.points(), track.centroid_history, observation.points, cfg)
            assert track.cloud_test(observation, cfg) == expected
        track.add(observation)
    assert reused >= 4  # the sample was taken over after consecutive tested adds


def test_point_fusion_is_voxel_downsample_of_everything_added():
    """Incremental fusion = voxel_downsample of all added points in order
    (first point per voxel, order of first occurrence), dtype kept; merged_with
    previews without adding; restored chunks fuse the same way."""
    from prenom_warp.data.datasets.fusion import PointFusion

    rng = np.random.default_rng(5)
    base = rng.random((400, 3)) * 0.05
    clouds = [np.concatenate([base[rng.permutation(400)[:150]], rng.random((200, 3)) * 0.05 + 0.01 * k]) for k in range(6)]
    clouds.insert(2, np.zeros((0, 3)))  # an empty cloud changes nothing
    for dtype in (np.float64, np.float32):
        fusion = PointFusion(0.004)
        added = []
        for cloud in clouds:
            cloud = cloud.astype(dtype)
            before = fusion.points().copy()
            preview = fusion.merged_with(cloud)
            np.testing.assert_array_equal(fusion.points(), before)  # a preview adds nothing
            fusion.add(cloud if len(added) % 2 else cloud.copy())  # the previewed array, or an equal other one
            added.append(cloud)
            expected = voxel_downsample(np.concatenate(added), 0.004)
            np.testing.assert_array_equal(fusion.points(), expected)
            np.testing.assert_array_equal(preview, expected)
            assert fusion.points().dtype == expected.dtype
    # A checkpoint of the earlier, chunked fusion.
    restored = PointFusion.from_chunks([voxel_downsample(c, 0.004) for c in clouds[:4]], 0.004)
    restored.add(clouds[4])
    np.testing.assert_array_equal(restored.points(), voxel_downsample(np.concatenate(clouds[:5]), 0.004))


def test_centroid_ttest_is_scipys_predictive_form_above_the_floor():
    from scipy import stats

    history = np.random.default_rng(1).normal([0.1, 0.2, 0.3], 0.05, size=(8, 3))
    c = np.array([0.12, 0.18, 0.33])
    t = stats.ttest_1samp(history, c, axis=0).statistic / np.sqrt(len(history) + 1)
    expected = (2 * stats.t.sf(np.abs(t), df=len(history) - 1)).min()
    assert assoc.centroid_ttest(history, c, std_floor=1e-6) == pytest.approx(expected, rel=1e-9)
    # A new draw of the same Gaussian passes however long the history (the mean
    # form would reject it more and more often); a far centroid fails.
    long = np.random.default_rng(2).normal(0.0, 0.01, size=(400, 3))
    assert assoc.centroid_ttest(long, np.full(3, 0.01), std_floor=1e-6) > 0.2  # one sigma: p ~ 0.32 per axis
    assert assoc.centroid_ttest(long, np.array([0.06, 0.0, 0.0]), std_floor=1e-6) < 1e-6
    # Below the floor the spread is raised: a near-constant history is not over-confident.
    flat = np.tile([0.1, 0.2, 0.3], (8, 1)) + 1e-5 * np.arange(8)[:, None]
    assert assoc.centroid_ttest(flat, flat.mean(axis=0) + 0.005, std_floor=0.01) > 0.1


def test_ranksums_pvalues_are_scipys_per_column():
    from scipy import stats

    rng = np.random.default_rng(4)
    for n1, n2, decimals in ((100, 100, 8), (37, 100, 1), (1, 5, 2)):  # decimals 1: many ties
        a, b = np.round(rng.normal(size=(n1, 3)), decimals), np.round(rng.normal(0.2, 1.0, size=(n2, 3)), decimals)
        # Exact ranks and scipy's formula, all columns at once: equal, not just close.
        np.testing.assert_array_equal(assoc.ranksums_pvalues(a, b), stats.ranksums(a, b, axis=0).pvalue)


def test_viewpoint_range():
    centres = [[np.cos(a), np.sin(a), 0.5] for a in np.radians([0, 45, 90, 350])]
    assert assoc.viewpoint_range_deg(np.array(centres), np.zeros(3), (0, 0, 1)) == pytest.approx(100.0)


# --------------------------------------------------------------------------- coarse state


def test_gravity_rotation_maps_z_to_up():
    assert np.allclose(ostate.gravity_rotation((0, 0, 1)), np.eye(3))
    up = np.array([0.0, -1.0, 1.0]) / np.sqrt(2)
    R = ostate.gravity_rotation(up)
    assert np.allclose(R @ [0, 0, 1], up) and np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)


def test_box_from_points_recovers_a_yawed_box():
    size = np.array([0.3, 0.2, 0.1])
    T = _yaw_pose(17.0, [0.5, -0.2, 0.3])
    p, _ = _box_surface(size, 20000)
    state = ostate.box_from_points(p @ T[:3, :3].T + T[:3, 3], np.radians(17.0))
    # Surface samples reach the faces to within their spacing (~2 mm here).
    assert np.allclose(state.size, size, atol=3e-3) and np.allclose(state.T_world_object[:3, 3], T[:3, 3], atol=2e-3)
    assert np.allclose(state.T_world_object[:3, :3], T[:3, :3])


def test_boxes_from_a_cloud_without_its_isolated_points_are_the_boxes_from_the_cloud():
    rng = np.random.default_rng(5)
    size = np.array([0.3, 0.2, 0.1])
    T = _yaw_pose(17.0, [0.5, -0.2, 0.3])
    p, _ = _box_surface(size, 8000)
    flying = rng.uniform(-0.4, 0.4, (30, 3))  # isolated points well outside the box: they would widen it
    cloud = np.concatenate([p, flying]) @ T[:3, :3].T + T[:3, 3]
    kept = ostate.without_isolated(cloud)
    assert len(cloud) - 30 <= len(kept) < len(cloud)
    for yaw_deg in (17.0, 40.0, -75.0, 160.0):
        once = ostate.box_from_points(kept, np.radians(yaw_deg), isolated_removed=True)
        every_time = ostate.box_from_points(cloud, np.radians(yaw_deg))
        np.testing.assert_allclose(once.T_world_object, every_time.T_world_object, atol=1e-12)
        np.testing.assert_allclose(once.size, every_time.size, atol=1e-12)
    assert np.allclose(ostate.box_from_points(kept, np.radians(17.0), isolated_removed=True).size, size, atol=3e-3)


def _edge_lines(T_box, size, T_cam, rng, n_clutter=10) -> ostate.LineObservation:
    """LineObservation of a box's 12 edges seen by one camera, plus random clutter segments."""
    corners = assoc.box_corners(T_box, size)
    cam = (corners - T_cam[:3, 3]) @ T_cam[:3, :3]
    uv = np.stack([INTRINSICS.fx * cam[:, 0] / cam[:, 2] + INTRINSICS.cx, INTRINSICS.fy * cam[:, 1] / cam[:, 2] + INTRINSICS.cy], 1)
    a, b = assoc._BOX_EDGES[:, 0], assoc._BOX_EDGES[:, 1]
    anchors = (cam[a] + cam[b]) / 2
    d = uv[b] - uv[a]
    angles = np.concatenate([np.arctan2(d[:, 1], d[:, 0]), rng.uniform(-np.pi, np.pi, n_clutter)])
    lengths = np.concatenate([np.linalg.norm(d, axis=1), rng.uniform(20, 60, n_clutter)])
    anchors = np.concatenate([anchors, anchors[rng.integers(0, 12, n_clutter)]])
    return ostate.LineObservation(anchors, angles, lengths, T_cam[:3, :3].T, INTRINSICS.fx, INTRINSICS.fy)


def test_line_segments_give_the_box_yaw():
    rng = np.random.default_rng(0)
    size = np.array([0.28, 0.2, 0.05])
    for yaw in (-27.0, 8.0, 33.0):
        T_box = _yaw_pose(yaw, [0.0, 0.0, 0.025])
        lines = [_edge_lines(T_box, size, T, rng) for T in _orbit([0, 0, 0], 0.8, [0, 70, 150])]
        p, _ = _box_surface(size, 2000)
        estimate, source, _ = ostate.estimate_yaw(p @ T_box[:3, :3].T + T_box[:3, 3], lines, ostate.StateConfig())
        # The search grid is 0.5 deg; exact segments must land on the grid point nearest the yaw.
        assert source == "lines" and abs(np.degrees(estimate) - yaw) <= 0.5


def test_object_lines_keep_the_outline_of_the_object():
    import cv2

    image = np.full((240, 320, 3), 0.9, np.float32)
    quad = np.array([[100, 60], [220, 80], [200, 180], [90, 160]], np.int32)
    cv2.fillPoly(image, [quad], (0.2, 0.2, 0.2))
    cv2.line(image, (10, 220), (300, 225), (0.0, 0.0, 0.0), 2)  # a segment away from the object
    mask = np.zeros((240, 320), np.uint8)
    cv2.fillPoly(mask, [quad], 1)
    lines = ostate.detect_lines(image)
    obs = ostate.object_lines(lines, mask.astype(bool), np.full((240, 320), 1.5, np.float32), INTRINSICS, np.eye(4))
    edges = np.roll(quad, -1, axis=0) - quad
    edge_angles = np.arctan2(edges[:, 1], edges[:, 0])
    assert len(obs) >= 4
    for angle in obs.angles:
        # Every kept segment runs along one of the quad's edges (LSD: within ~1 deg).
        assert np.degrees(ostate._angle_error(angle, edge_angles).min()) < 2.0
    assert np.allclose(obs.anchors[:, 2], 1.5)


def test_window_medians_are_numpys_median_per_clipped_window():
    rng = np.random.default_rng(5)
    values = rng.uniform(0.5, 3.0, (30, 40)).astype(np.float32)
    valid = rng.uniform(size=(30, 40)) < 0.6
    valid[10:20, 10:20] = False  # windows with no valid pixel
    centres = np.array([[0, 0], [39, 29], [-3, 5], [44, 12], [15, 15], [20, 8], [7, -4], [100, 100], [22, 17]])
    medians, seen = ostate._window_medians(centres, valid, values, 2)
    for (u, v), median, any_valid in zip(centres, medians, seen):
        rows, cols = slice(max(0, v - 2), max(0, min(30, v + 3))), slice(max(0, u - 2), max(0, min(40, u + 3)))
        window = values[rows, cols][valid[rows, cols]]
        assert any_valid == (window.size > 0)
        if window.size:
            assert median == np.median(window)  # even counts too: the mean of the middle two in float32


# --------------------------------------------------------------------------- canonicalisation


def _mesh_prior(category="mug", seed=3, symmetric=False, resolution=64):
    """A prior made from a known mesh: a density grid concentrated on its surface, and the mesh itself."""
    from scipy.spatial import cKDTree

    from prenom_warp.data.shapes import make_shape

    mesh = make_shape(category, seed=seed, detail=0.5)
    lo, hi = mesh.bounds
    normalised = (mesh.vertices - lo) / (hi - lo)
    surface = sample_surface(SimpleNamespace(vertices=normalised, faces=mesh.faces), 20000, 0)
    axis = np.linspace(0.0, 1.0, resolution)
    grid_points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    distance, _ = cKDTree(surface).query(grid_points)
    grid = (100.0 * np.exp(-((distance / 0.03) ** 2))).reshape((resolution,) * 3).astype(np.float32)
    prior = SimpleNamespace(
        category=category, density_grid=grid, mesh_vertices=normalised.astype(np.float32), mesh_faces=mesh.faces, symmetric=symmetric
    )
    return prior, mesh


def _seen_cloud(mesh, T, n=4000):
    """World points of a mesh at pose T, without its bottom (never seen on a table)."""
    lo, hi = mesh.bounds
    p = sample_surface(mesh, n, 1) - (lo + hi) / 2
    p = p[p[:, 2] > p[:, 2].min() + 0.003]
    return p @ T[:3, :3].T + T[:3, 3]


def test_yaw_sweep_recovers_a_known_yaw_on_the_priors_own_mesh():
    prior, mesh = _mesh_prior()
    for yaw in (37.0, -120.0, 170.0):
        points = _seen_cloud(mesh, _yaw_pose(yaw, [0.3, -0.1, 0.5]))
        estimate, scores, angles = canon.canonical_yaw(points, prior.density_grid, points.mean(axis=0), np.eye(3), 180)
        assert scores.shape == (180,) and angles[1] == pytest.approx(np.radians(2.0))
        # 4 deg: twice the 2-degree sweep step.
        error = (np.degrees(estimate) - yaw + 180.0) % 360.0 - 180.0
        assert abs(error) < 4.0


def test_yaw_sweep_finds_the_handle_of_the_rooms_real_cup(cube_diorama_room):
    """Real depth, a category-level prior (procedural mugs): the cup's handle points along world +x (X_WO yaw 0)."""
    from prenom_warp.data.datasets import open_sequence
    from prenom_warp.data.datasets.fusion import fuse_frames

    points = fuse_frames(open_sequence(cube_diorama_room, stride=10), instance_id=150, voxel_size=0.005)
    for seed in (3, 11):
        prior, _ = _mesh_prior("mug", seed=seed, resolution=48)
        yaw, _, _ = canon.canonical_yaw(points, prior.density_grid, points.mean(axis=0), np.eye(3), 180)
        assert abs(np.degrees(yaw)) < 4.0  # twice the sweep step


def test_clipped_sweep_scores_are_the_raw_scores_of_the_clipped_grid():
    prior, mesh = _mesh_prior(resolution=32)
    points = _seen_cloud(mesh, _yaw_pose(25.0, [0, 0, 0]), n=1500)
    grid = prior.density_grid.copy()
    grid[16, 16, 16] = 1.0e6  # one extreme voxel, as meta-learned grids have
    _, clipped, _ = canon.canonical_yaw(points, grid, points.mean(axis=0), np.eye(3), 36, density_clip=2.0)
    _, expected, _ = canon.canonical_yaw(points, np.minimum(grid, 2.0), points.mean(axis=0), np.eye(3), 36)
    np.testing.assert_allclose(clipped, expected, rtol=1e-6)
    with pytest.raises(InputValueError, match="density_clip"):
        canon.canonical_yaw(points, grid, points.mean(axis=0), np.eye(3), 36, density_clip=0.0)
    with pytest.raises(InputValueError, match="sweep_score"):
        canon.CanonicalisationConfig(sweep_score="sum")
    # The clip level is the prior mesh's iso level when the prior records one.
    assert canon.sweep_density_clip(SimpleNamespace(training={"mesh_threshold": 3.5}), canon.CanonicalisationConfig()) == 3.5
    assert canon.sweep_density_clip(prior, canon.CanonicalisationConfig()) == 2.0
    assert canon.sweep_density_clip(prior, canon.CanonicalisationConfig(sweep_score="raw")) is None


def test_sweep_peaks_are_separated_local_maxima_best_first():
    angles = np.arange(36) * (2.0 * np.pi / 36)  # 10-degree steps
    scores = np.zeros(36)
    scores[[3, 4, 20, 35, 0]] = [5.0, 6.0, 4.0, 3.0, 2.5]  # 4 and 35 are maxima; 3 is not; 0 sits next to 35
    yaws = canon.sweep_peaks(scores, angles, 4, 30.0)
    # canonical_yaw's convention: yaw = -angle, wrapped into [-pi, pi)
    np.testing.assert_allclose(np.degrees(yaws), [-40.0, 160.0, 10.0], atol=1e-9)  # angles 40, 200, 350
    assert canon.sweep_peaks(scores, angles, 1, 30.0) == [yaws[0]]
    np.testing.assert_allclose(np.degrees(canon.sweep_peaks(scores, angles, 4, 150.0)), [-40.0, 160.0])  # 350 is 50 from 40
    assert canon.sweep_peaks(np.ones(36), angles, 4, 30.0) == []  # a constant sweep has no maximum
    with pytest.raises(InputValueError, match="n_hypotheses"):
        canon.CanonicalisationConfig(n_hypotheses=0)
    with pytest.raises(InputValueError, match="hypothesis_separation_deg"):
        canon.CanonicalisationConfig(hypothesis_separation_deg=0.0)
    with pytest.raises(InputValueError, match="icp_max_points"):
        canon.CanonicalisationConfig(icp_max_points=-1)


def test_hypotheses_pick_the_yaw_whose_cloud_fits_the_prior_mesh():
    """A grid that scores a wrong yaw highest (its density turned by 90 degrees, plus the true one fainter):
    the sweep's maximum is wrong, the hypothesis closest to the prior mesh is right."""
    prior, mesh = _mesh_prior(resolution=48)
    turned = np.rot90(prior.density_grid, k=1, axes=(0, 1))  # a second, stronger "mug" a quarter turn off
    decoy = SimpleNamespace(**{**vars(prior), "density_grid": np.ascontiguousarray(np.maximum(turned, 0.6 * prior.density_grid))})
    points = _seen_cloud(mesh, _yaw_pose(30.0, [0.1, 0.2, 0.3]))
    coarse = ostate.box_from_points(points, 0.0)
    single = canon.canonicalise(points, coarse, decoy, canon.CanonicalisationConfig(sweep_score="raw", n_hypotheses=1, icp=False))
    several = canon.canonicalise(points, coarse, decoy, canon.CanonicalisationConfig(sweep_score="raw", n_hypotheses=4, icp=False))
    wrap = lambda a: (a - 30.0 + 180.0) % 360.0 - 180.0  # noqa: E731
    assert abs(wrap(single.yaw_deg)) > 60.0  # the decoy wins the sweep
    assert abs(wrap(several.yaw_deg)) < 4.0 and len(several.hypotheses) >= 2
    assert several.hypotheses[0]["yaw_deg"] == several.yaw_deg
    kept = [h for h in several.hypotheses if h["long_side"] == "ok"]
    distances = [h["mesh_distance_m"] for h in kept]
    assert distances == sorted(distances) and several.info()["hypotheses"] == several.hypotheses
    assert several.hypotheses[: len(kept)] == kept  # the dropped ones come last, without a distance
    assert all(h["mesh_distance_m"] is None for h in several.hypotheses[len(kept):])
    assert single.hypotheses == []


def test_box_turns_and_long_axes():
    np.testing.assert_allclose(np.degrees(canon.box_turns(np.radians(10.0))), [10.0, 100.0, -170.0, -80.0], atol=1e-9)
    assert canon.long_axis([0.3, 0.2, 0.1], 1.15) == 0 and canon.long_axis([0.2, 0.3, 0.1], 1.15) == 1
    assert canon.long_axis([0.21, 0.2, 0.1], 1.15) is None and canon.long_axis([0.3, 0.2, 0.1], 0.0) is None
    # shapes.CATEGORIES' mean boxes: a book's long side is y, a mouse's x; a chair's box is square.
    assert canon.category_long_axis("book", 1.15) == 1 and canon.category_long_axis("mouse", 1.15) == 0
    assert canon.category_long_axis("chair", 1.15) is None and canon.category_long_axis("my_own", 1.15) is None
    with pytest.raises(InputValueError, match="long_side_ratio"):
        canon.CanonicalisationConfig(long_side_ratio=1.0)


def test_box_hypotheses_find_the_yaw_of_a_box_like_prior_up_to_a_half_turn():
    """A prior that scores every yaw alike (a solid box: what a meta-learned book grid nearly is): the sweep
    cannot choose, the coarse box's quarter turns can, and the book's long side (y) rules out two of them."""
    from prenom_warp.data.shapes import make_shape

    mesh = make_shape("book", seed=4, detail=0.5)
    lo, hi = mesh.bounds
    assert hi[1] - lo[1] > 1.15 * (hi[0] - lo[0])  # the generator's books: long side along y
    prior = SimpleNamespace(category="book", density_grid=np.full((32, 32, 32), 100.0, np.float32),
                            mesh_vertices=((mesh.vertices - lo) / (hi - lo)).astype(np.float32), mesh_faces=mesh.faces,
                            symmetric=False)
    for yaw in (70.0, -35.0, 150.0):
        points = _seen_cloud(mesh, _yaw_pose(yaw, [0.1, 0.2, 0.02]))
        coarse_yaw, _, _ = ostate.estimate_yaw(points, [])  # in [-45, 45): modulo a quarter turn
        coarse = ostate.box_from_points(points, coarse_yaw)
        half = lambda a: (a - yaw + 90.0) % 180.0 - 90.0  # noqa: E731
        sweep_only = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(box_hypotheses=False, long_side_ratio=0))
        with_box = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig())
        assert abs(half(with_box.yaw_deg)) < 4.0, (yaw, with_box.hypotheses)
        assert {"sweep", "box"} <= {h["source"] for h in with_box.hypotheses} <= {"sweep", "box", "flip"}  # flip: the half turn
        assert sum(h["long_side"] == "conflict" for h in with_box.hypotheses) >= 2
        if yaw == 70.0:  # the sweep alone keeps its constant score's first yaw (0), then ICP: far off
            assert abs(half(sweep_only.yaw_deg)) > 20.0


def test_clipped_sweep_finds_the_yaw_of_held_out_chairs_with_the_shipped_prior():
    """Clouds of two held-out chairs (surface samples without the bottom), three yaws: with the shipped
    chair prior the raw density sum ends 33-42 degrees off after ICP, the clipped sum within 2 (ad hoc
    sweep of this setting; rendered clouds: benchmarks/eval_canonicalisation.py)."""
    from prenom_warp.priors import find_prior
    from prenom_warp.data.shapes import ProceduralShapes

    prior = find_prior("chair")
    assert prior is not None
    source = ProceduralShapes("chair", n_instances=200, seed=0)
    for instance, yaw in (("chair_0006", 40.0), ("chair_0159", -75.0), ("chair_0006", 160.0)):
        mesh = source.mesh(instance)
        mesh.apply_scale(source.spec.mean_diagonal / float(np.linalg.norm(mesh.extents)))
        points = _seen_cloud(mesh, _yaw_pose(yaw, [0.2, 0.4, 0.45]), n=8000)
        coarse = ostate.box_from_points(points, 0.0)
        result = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig())  # sweep + ICP, as the mapper
        error = (result.yaw_deg - yaw + 180.0) % 360.0 - 180.0
        assert abs(error) < 6.0, (instance, error)  # three 2-degree sweep steps


def test_canonicalise_skips_the_sweep_for_symmetric_categories():
    prior, mesh = _mesh_prior(symmetric=True)
    points = _seen_cloud(mesh, _yaw_pose(50.0, [0, 0, 0]))
    coarse = ostate.box_from_points(points, np.radians(5.0))
    result = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(icp=False))
    assert not result.yaw_search and result.scores.size == 0 and result.yaw_deg == pytest.approx(5.0)


@pytest.mark.parametrize("backend", ["numpy", "torch", "open3d"])
def test_icp_refinement_improves_a_perturbed_pose(backend):
    if backend == "open3d":
        pytest.importorskip("open3d")
    prior, mesh = _mesh_prior()
    truth = _yaw_pose(37.0, [0.3, -0.1, 0.5])
    points = _seen_cloud(mesh, truth)
    perturbed = ostate.box_from_points(points, np.radians(37.0 + 8.0))
    config = canon.CanonicalisationConfig(icp_backend=backend)
    refined, info = canon.refine_with_icp(points, perturbed, prior.mesh_vertices, prior.mesh_faces, config)
    before = pose_errors(perturbed.T_world_object, perturbed.size, truth, mesh.extents)
    after = pose_errors(refined.T_world_object, refined.size, truth, mesh.extents)
    assert info["icp"] == "accepted" and info["icp_fitness"] > 0.9
    # From 8 deg off to under 1.5 deg (open3d's 6-DoF result projected to a yaw
    # is a little looser than the 4-DoF fit); the box tightens to the true size.
    assert after["rotation_error_deg"] < 1.5 < before["rotation_error_deg"]
    # The seen cloud lacks the bottom 3 mm of the 8 cm mug: 1.2 % of the mean size error.
    assert after["size_error_pct"] < before["size_error_pct"] and after["size_error_pct"] < 2.0


@pytest.mark.parametrize("max_points", [0, 300])
def test_torch_icp_computes_the_numpy_fit(device, max_points):
    prior, mesh = _mesh_prior()
    truth = _yaw_pose(37.0, [0.3, -0.1, 0.5])
    points = _seen_cloud(mesh, truth)
    start = ostate.box_from_points(points, np.radians(37.0 + 8.0))
    reference = canon.reference_points(prior.mesh_vertices, prior.mesh_faces, start, 2000, 0)
    R_wg = ostate.gravity_rotation(ostate.StateConfig().up)
    args = (points, reference, R_wg, 0.01, 50)
    T_np, fit_np = icp.icp_yaw_translation(*args, backend="numpy", max_points=max_points)
    T_torch, fit_torch = icp.icp_yaw_translation(*args, backend="torch", max_points=max_points, device=device)
    assert not np.allclose(T_np, np.eye(4), atol=1e-3)  # the fit moved the cloud
    # The same correspondences and closed-form fit: float64 summation order only.
    np.testing.assert_allclose(T_torch, T_np, atol=1e-9)
    assert fit_torch == pytest.approx(fit_np, abs=1e-12)


def test_torch_nearest_matches_the_kd_tree_in_chunks(monkeypatch):
    rng = np.random.default_rng(3)
    # Two targets of different sizes (the smaller one padded) and trimming distances, metres, away from the origin.
    targets = [rng.uniform(-0.1, 0.1, (700, 3)) + [2.0, -1.0, 0.5], rng.uniform(-0.05, 0.05, (450, 3)) + [2.1, -1.0, 0.5]]
    limits = [0.006, 0.004]
    moved = np.stack([t[rng.choice(len(t), 300)] + rng.normal(0.0, 0.004, (300, 3)) for t in targets])
    d_ref, i_ref = icp.KDTreeNearest(targets, limits)(moved, [0, 1])
    monkeypatch.setattr(icp.AllPairsNearest, "max_entries", 7 * 2 * 700)  # 43 chunks of 7 points
    nearest = icp.AllPairsNearest(targets, limits)
    d, i = nearest(moved, [0, 1])
    matched = np.isfinite(d_ref)
    assert 0.3 < matched.mean() < 0.95  # the trimming distances cut some matches and keep most
    np.testing.assert_array_equal(np.isfinite(d), matched)
    np.testing.assert_array_equal(i[matched], i_ref[matched])
    np.testing.assert_allclose(d[matched], d_ref[matched], rtol=0, atol=1e-9)
    # A subset of the loops (the others converged) against the same targets.
    d1, i1 = nearest(moved[1:], [1])
    np.testing.assert_array_equal(i1[0][matched[1]], i_ref[1][matched[1]])
    empty_d, empty_i = nearest(np.empty((2, 0, 3)), [0, 1])
    assert empty_d.shape == empty_i.shape == (2, 0)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_batched_icp_gives_each_alignment_as_alone(backend):
    prior, mesh = _mesh_prior()
    truth = _yaw_pose(37.0, [0.3, -0.1, 0.5])
    points = _seen_cloud(mesh, truth)
    # Hypotheses 8 deg off, 3 deg off, and a quarter turn (which ICP does not undo: it stays a quarter turn off).
    starts = [ostate.box_from_points(points, np.radians(37.0 + d)) for d in (8.0, -3.0, 90.0)]
    config = canon.CanonicalisationConfig(icp_backend=backend, n_reference_points=1500)
    together = canon.refine_with_icp_batch(points, starts, prior.mesh_vertices, prior.mesh_faces, config)
    alone = [canon.refine_with_icp(points, s, prior.mesh_vertices, prior.mesh_faces, config) for s in starts]
    assert [info["icp"] for _, info in together] == [info["icp"] for _, info in alone]
    assert together[0][1]["icp"] == "accepted"
    yaws = [np.degrees(canon.state_yaw(state, ostate.gravity_rotation(ostate.StateConfig().up))) for state, _ in together]
    assert abs((yaws[2] - yaws[0] + 180.0) % 360.0 - 180.0) > 45.0  # each loop kept its own hypothesis
    for (state_b, info_b), (state_a, info_a) in zip(together, alone):
        np.testing.assert_allclose(state_b.T_world_object, state_a.T_world_object, atol=1e-12)
        np.testing.assert_allclose(state_b.size, state_a.size, atol=1e-12)
        assert info_b["icp_yaw_deg"] == pytest.approx(info_a["icp_yaw_deg"], abs=1e-9)


def test_reference_points_are_sampled_once_per_mesh_and_placed_per_state():
    prior, _ = _mesh_prior()
    a_state = ObjectState(_yaw_pose(20.0, [0.1, 0.0, 0.4]), np.array([0.1, 0.12, 0.08]))
    b_state = ObjectState(_yaw_pose(80.0, [1.0, 2.0, 0.0]), np.array([0.2, 0.1, 0.3]))
    a = canon.reference_points(prior.mesh_vertices, prior.mesh_faces, a_state, 500, 0)
    again = canon.reference_points(prior.mesh_vertices, prior.mesh_faces, a_state, 500, 0)
    b = canon.reference_points(prior.mesh_vertices, prior.mesh_faces, b_state, 500, 0)
    other_seed = canon.reference_points(prior.mesh_vertices, prior.mesh_faces, a_state, 500, 1)
    np.testing.assert_array_equal(a, again)
    # The same normalised samples, placed in another box.
    to_a = np.linalg.inv(a_state.T_world_object)
    to_b = np.linalg.inv(b_state.T_world_object)
    local_a = (a @ to_a[:3, :3].T + to_a[:3, 3]) / a_state.size
    local_b = (b @ to_b[:3, :3].T + to_b[:3, 3]) / b_state.size
    np.testing.assert_allclose(local_a, local_b, atol=1e-9)
    assert not np.allclose(a, other_seed)


def test_icp_backend_auto_follows_the_device():
    assert icp.resolve_icp_backend("auto", torch.device("cuda")) == "torch"
    assert icp.resolve_icp_backend("auto", "cpu") in ("open3d", "numpy")
    assert icp.resolve_icp_backend("numpy", "cuda") == "numpy"
    with pytest.raises(InputValueError, match="icp_backend"):
        canon.CanonicalisationConfig(icp_backend="gpu")


def test_icp_correction_larger_than_allowed_is_rejected():
    prior, mesh = _mesh_prior()
    points = _seen_cloud(mesh, _yaw_pose(37.0, [0.3, -0.1, 0.5]))
    perturbed = ostate.box_from_points(points, np.radians(45.0))
    config = canon.CanonicalisationConfig(icp_backend="numpy", max_yaw_deg=2.0)
    refined, info = canon.refine_with_icp(points, perturbed, prior.mesh_vertices, prior.mesh_faces, config)
    assert info["icp"] == "rejected" and abs(info["icp_yaw_deg"]) > 2.0
    assert refined is perturbed


# --------------------------------------------------------------------------- output folder


def _records():
    T = _yaw_pose(30.0, [0.1, 0.2, 0.3])
    base = dict(n_observations=7, iterations=10, train_seconds=1.5, source_label="cup")
    return [
        dict(id=1, category="mug", T_world_object=T.tolist(), size=[0.1, 0.08, 0.09], **base),
        dict(id=2, category="book", T_world_object=np.eye(4).tolist(), size=[0.2, 0.3, 0.04], **base),
    ]


def test_quaternion_round_trip():
    from scipy.spatial.transform import Rotation

    for R in Rotation.random(20, random_state=0).as_matrix():
        q = output.rotation_to_quaternion(R)
        assert q[3] >= 0 and np.allclose(Rotation.from_quat(q).as_matrix(), R, atol=1e-12)


def test_output_folder_contract(tmp_path):
    import trimesh

    mesh = trimesh.creation.box(extents=(0.1, 0.08, 0.09))
    written = output.write_output(tmp_path / "out", _records(), [mesh, None], {"device": "cpu"})
    records = json.loads((tmp_path / "out" / "objects.json").read_text())
    assert isinstance(records, list) and len(records) == 2 and records == written
    for record in records:
        assert set(output.REQUIRED_KEYS) <= set(record)
    assert records[0]["mesh"] == "meshes/001_mug.ply" and records[1]["mesh"] is None
    assert len(trimesh.load(tmp_path / "out" / records[0]["mesh"]).vertices) == len(mesh.vertices)
    lines = (tmp_path / "out" / "objects.txt").read_text().splitlines()
    assert lines[0].startswith("# ID class tx ty tz qx qy qz qw a1 a2 a3")
    tokens = lines[1].split()
    assert len(tokens) == 12 and tokens[:2] == ["1", "mug"]
    numbers = np.array(tokens[2:], dtype=np.float64)
    assert np.allclose(numbers[:3], [0.1, 0.2, 0.3]) and np.allclose(numbers[7:], [0.05, 0.04, 0.045])
    # qz, qw of a 30 deg yaw: sin 15, cos 15.
    assert np.allclose(numbers[3:7], [0, 0, np.sin(np.radians(15)), np.cos(np.radians(15))], atol=1e-6)
    assert json.loads((tmp_path / "out" / "run.json").read_text()) == {"device": "cpu"}
    back = output.read_objects(tmp_path / "out")
    assert back[0]["T_world_object"].shape == (4, 4)


def test_output_write_is_atomic(tmp_path):
    out = tmp_path / "out"
    output.write_output(out, _records()[:1], [None], {"run": 1})

    class Broken:
        def export(self, path):
            pathlib.Path(path).write_text("partial")
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        output.write_output(out, _records(), [None, Broken()], {"run": 2})
    # The previous result is intact and nothing half-written is left beside it.
    assert json.loads((out / "run.json").read_text()) == {"run": 1}
    assert len(json.loads((out / "objects.json").read_text())) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    output.write_output(out, _records(), [None, None], {"run": 3})
    assert json.loads((out / "run.json").read_text()) == {"run": 3}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_importing_the_mapper_compiles_no_kernel_and_skips_open3d(tmp_path):
    code = (
        "import sys, json\n"
        "import prenom_warp.mapping, prenom_warp.apps.commands.map\n"
        "print(json.dumps({'open3d': 'open3d' in sys.modules}))\n"
    )
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"open3d": False}
    assert not (tmp_path / "cache").exists() or not any((tmp_path / "cache").rglob("*.o"))


# --------------------------------------------------------------------------- the mapper


def _scrambled_ids(frames, seed=0):
    """Give every frame's instances fresh random ids: nothing links them across frames."""
    rng = np.random.default_rng(seed)
    for frame in frames:
        mask = np.zeros_like(frame.instance_mask)
        for detection, new_id in zip(frame.detections, rng.permutation(np.arange(1, 200))):
            mask[frame.instance_mask == detection.instance_id] = new_id
            detection.instance_id = int(new_id)
        frame.instance_mask = mask
    return frames


def _trained_prior(category="mug", seed=11):
    """A category-level prior from another mug of the family, with a small network."""
    from prenom_warp.core.field import NeRFArchitecture, ObjectField

    prior, _ = _mesh_prior(category, seed=seed, resolution=48)
    arch = NeRFArchitecture(n_levels=8, log2_hashmap_size=12, n_neurons=16)
    parameters = ObjectField(arch, seed=1).flat_parameters()

    def make_field(device):
        field = ObjectField(arch, device=device)
        field.load_flat_parameters(parameters)
        return field

    prior.architecture, prior.parameters, prior.make_field = arch, parameters, make_field
    return prior


@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")  # 4 iterations: maybe no surface yet
@pytest.mark.parametrize("offline", [False, True])
def test_mapper_maps_two_rendered_mugs_with_a_prior(offline, tmp_path):
    from prenom_warp.mapping import Mapper, MapperConfig
    from prenom_warp.data.scenes import SceneConfig, generate_scene
    from prenom_warp.core.trainer import TrainerConfig

    scene = generate_scene(3, SceneConfig(n_frames=16, width=160, height=120, focal=222.2, cx=79.5, cy=59.5), categories=["mug", "mug"])
    prior = _trained_prior()
    config = MapperConfig(
        trainer=TrainerConfig(n_rays=256, n_samples=16, n_coarse=16),
        offline=offline,
        frame_iterations=1,
        iterations=4,
        mesh_resolution=24,
    )
    mapper = Mapper(config, prior_lookup=lambda category: prior)
    objects = mapper.run(_scrambled_ids(scene.frames))
    assert len(objects) == 2 and all(o.category == "mug" and o.prior is prior for o in objects)
    # 16 frames; a mug hidden behind the other in a frame (< min_points) is not observed there.
    assert all(14 <= o.n_observations <= 16 for o in objects)
    for obj in objects:
        truth = min(scene.objects, key=lambda g: np.linalg.norm(g.T_world_object[:3, 3] - obj.state.T_world_object[:3, 3]))
        errors = pose_errors(obj.state.T_world_object, obj.state.size, truth.T_world_object, truth.size, "none")
        assert obj.info["canonicalisation"]["yaw_search"]
        # A category-level prior (another mug of the family) and a 2-degree
        # sweep: within 10 deg of the true canonical yaw, 1 cm, 5 % in size.
        assert errors["rotation_error_deg"] < 10.0 and errors["translation_error_cm"] < 1.0 and errors["size_error_pct"] < 5.0
        assert obj.iterations == 4
        # The mesh took the prior where the keyframes saw only surfaces in front (mapper.mesh_prior_fill).
        assert 0.0 < obj.info["mesh_hidden_fraction"] < 1.0
    if not offline:
        assert all(o.info["ready"] == "ready" and o.info["ready_step"] < 15 for o in objects)


def test_mapper_config_checks_the_mesh_free_margin():
    from prenom_warp.mapping import MapperConfig

    with pytest.raises(InputValueError, match="mesh_free_margin"):
        MapperConfig(mesh_free_margin=-0.01)
    with pytest.raises(InputValueError, match="mesh_prior_fill"):
        MapperConfig(mesh_prior_fill="no")  # a YAML/JSON string must not read as true
    for bad in (-1, 1.5, True):
        with pytest.raises(InputValueError, match="mesh_fill_inset"):
            MapperConfig(mesh_fill_inset=bad)
    with pytest.raises(InputValueError, match="box_hypotheses"):
        canon.CanonicalisationConfig(box_hypotheses="off")
    with pytest.raises(InputValueError, match="sync_timings"):
        MapperConfig(sync_timings="yes")


@pytest.mark.parametrize("sync", [False, True])
def test_mapper_stage_timings_wait_for_the_device_only_when_asked(monkeypatch, sync):
    import time

    from prenom_warp.mapping import Mapper, MapperConfig

    mapper = Mapper(MapperConfig(device="cpu", sync_timings=sync))
    waits = []
    monkeypatch.setattr(mapper.timer, "synchronise", lambda: waits.append(time.perf_counter()))
    start = time.perf_counter()
    mapper.timer.charge("association", start)
    mapper.timer.charge("association", start)
    assert len(waits) == (2 if sync else 0)
    assert mapper.timings["association"] > 0.0 and mapper.timings["training"] == 0.0


def test_kernel_warm_up_is_a_validated_config_field_not_an_environment_variable(monkeypatch):
    from prenom_warp.mapping import Mapper, MapperConfig

    started = []
    monkeypatch.setattr("prenom_warp.mapping.initialisation.start_warmup",
                        lambda device: started.append(device) or SimpleNamespace(wait=lambda: None))
    monkeypatch.setenv("PRENOM_WARMUP", "1")  # no longer read
    Mapper(MapperConfig())
    assert started == []  # off unless asked
    Mapper(MapperConfig(warm_up=True))
    assert started == [torch.device("cpu")]
    Mapper(MapperConfig(warm_up=True), warm_up=False)  # the constructor's argument overrides the config
    assert len(started) == 1
    for bad in ("1", 1, None):
        with pytest.raises(InputValueError, match="warm_up"):
            MapperConfig(warm_up=bad)


@pytest.mark.slow
def test_map_command_on_the_real_room(cube_diorama_room, tmp_path, capsys):
    """The real room as detections without trusted ids: four objects, their categories, errors, meshes."""
    from prenom_warp.apps.cli import main

    out = tmp_path / "room"
    # No priors: the yaw comes from the box (line segments), defined modulo a
    # quarter turn, so only box-symmetric yaw is comparable.
    argv = ["map", str(cube_diorama_room), "--format", "cube-diorama", "--out", str(out), "--device", "cpu", "--no-priors"]
    argv += ["--stride", "4", "--rays", "256", "--iterations", "30", "--frame-iterations", "2", "--mesh-resolution", "48"]
    assert main(argv) == 0
    records = output.read_objects(out)
    assert sorted(r["category"] for r in records) == ["book", "laptop", "mug", "plant"]
    assert {r["category"]: r["source_label"] for r in records} == {"book": "book", "laptop": "laptop", "mug": "cup", "plant": "bluebell"}
    run = json.loads((out / "run.json").read_text())
    errors = {row["category"]: row for row in run["evaluation"]}
    for category, row in errors.items():
        # Rendered depth: the boxes come from the same points as the ground truth's.
        assert row["translation_error_cm"] < 1.5 and row["size_error_pct"] < 5.0, row
    # The boxy objects get their yaw from line segments (mod 90 deg without priors).
    assert errors["laptop"]["rotation_error_deg"] < 2.0 and errors["book"]["rotation_error_deg"] < 2.0
    for record in records:
        assert record["mesh"] and (out / record["mesh"]).stat().st_size > 0
    assert "against the ground truth" in capsys.readouterr().out


# --------------------------------------------------------------------------- re-checking the canonical yaw


def _mapper_with_one_mug(tmp_path, recheck_every_deg=45.0):
    """A mapper that has initialised one rendered mug (a mesh prior), and the rest of its frames."""
    from prenom_warp.mapping import Mapper, MapperConfig
    from prenom_warp.data.scenes import SceneConfig, generate_scene
    from prenom_warp.core.trainer import TrainerConfig

    scene = generate_scene(5, SceneConfig(n_frames=24, width=160, height=120, focal=222.2, cx=79.5, cy=59.5), categories=["mug"])
    config = MapperConfig(
        trainer=TrainerConfig(n_rays=128, n_samples=8, n_coarse=8),
        canonicalisation=canon.CanonicalisationConfig(icp=False, recheck_every_deg=recheck_every_deg),
        frame_iterations=1,
        iterations=3,
        mesh_resolution=16,
    )
    prior = _trained_prior()
    mapper = Mapper(config, prior_lookup=lambda category: prior)
    frames = list(scene.frames)
    while not any(o.initialised for o in mapper.objects.values()):
        mapper.process_frame(frames.pop(0))
    (obj,) = mapper.objects.values()
    return mapper, obj, frames


@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")
@pytest.mark.parametrize("moved_deg, restarts", [(12.0, False), (90.0, True)])
def test_yaw_recheck_restarts_an_object_only_when_its_yaw_moved_beyond_the_icp_range(tmp_path, monkeypatch, moved_deg, restarts):
    mapper, obj, frames = _mapper_with_one_mug(tmp_path)
    first = dict(obj.info["canonicalisation"])
    assert first["viewpoint_range_deg"] >= mapper.config.min_viewpoint_range_deg
    real = canon.canonicalise

    def moved(points, state, prior, config, state_config, device=None, views=None):  # the grown cloud's sweep finds another yaw
        result = real(points, state, prior, config, state_config, device, views)
        T = _yaw_pose(first["yaw_deg"] + moved_deg, state.T_world_object[:3, 3])
        result.state = ObjectState(T, result.state.size)
        result.yaw_deg = result.sweep_yaw_deg = first["yaw_deg"] + moved_deg
        return result

    monkeypatch.setattr("prenom_warp.mapping.initialisation.canonicalise", moved)
    trainer_before, state_before = obj.trainer, obj.state
    while "yaw_rechecks" not in obj.info:
        assert frames, "the viewpoint range never grew by recheck_every_deg"
        mapper.process_frame(frames.pop(0))
    (event,) = obj.info["yaw_rechecks"]
    assert event["restarted"] is restarts and event["change_deg"] == pytest.approx(moved_deg, abs=1e-6)
    assert event["viewpoint_range_deg"] >= first["viewpoint_range_deg"] + 45.0
    assert obj.info["canonicalisation"]["viewpoint_range_deg"] == event["viewpoint_range_deg"]
    if restarts:
        assert obj.trainer is not trainer_before and obj.info["canonicalisation"]["yaw_deg"] == pytest.approx(first["yaw_deg"] + moved_deg)
        np.testing.assert_allclose(obj.state.T_world_object[:3, :3], _yaw_pose(first["yaw_deg"] + moved_deg, [0, 0, 0])[:3, :3])
        assert event["discarded_iterations"] > 0 and obj.iterations <= 1  # the frame's slice may have stepped once since
        assert len(obj.trainer.views) == len(obj.keyframes) and not obj.pending_views
    else:
        assert obj.trainer is trainer_before and obj.state is state_before
        assert obj.info["canonicalisation"]["yaw_deg"] == first["yaw_deg"] and event["discarded_iterations"] == 0


@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")
def test_yaw_recheck_off_keeps_the_first_canonicalisation(tmp_path):
    mapper, obj, frames = _mapper_with_one_mug(tmp_path, recheck_every_deg=0.0)
    trainer = obj.trainer
    for frame in frames:
        mapper.process_frame(frame)
    assert "yaw_rechecks" not in obj.info and obj.trainer is trainer


def test_canonicalisation_config_rejects_bad_recheck_degrees():
    for bad in (-1.0, 400.0, True, "45"):
        with pytest.raises(InputValueError, match="recheck"):
            canon.CanonicalisationConfig(recheck_every_deg=bad)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning")
def test_shipped_mug_prior_finds_the_rooms_cup_handle_online(cube_diorama_room):
    """Online over the real room with the shipped mug prior: the cup (handle along world +x, X_WO yaw 0)
    ends within 10 deg of yaw 0, whatever its first, partial-view sweep said (docs/mapping.md)."""
    from prenom_warp.data.datasets import open_sequence
    from prenom_warp.mapping import Mapper, MapperConfig
    from prenom_warp.priors import find_prior
    from prenom_warp.core.trainer import TrainerConfig

    prior = find_prior("mug")
    if prior is None:
        pytest.skip("the shipped mug prior is not in the package")
    config = MapperConfig(trainer=TrainerConfig(n_rays=64, n_samples=8, n_coarse=8), frame_iterations=None, iterations=1, mesh_resolution=16)
    mapper = Mapper(config, prior_lookup=lambda category: prior if category == "mug" else None)
    sequence = open_sequence(cube_diorama_room, stride=2)
    for frame in sequence:
        frame.detections = [d for d in frame.detections if d.label == "mug"]
        mapper.process_frame(frame)
    (cup,) = [o for o in mapper.objects.values() if o.category == "mug"]
    yaw = np.degrees(canon.state_yaw(cup.state, np.eye(3)))
    assert abs(yaw) < 10.0, (yaw, cup.info)
    for event in cup.info.get("yaw_rechecks", []):
        assert event["restarted"] == (abs(event["change_deg"]) > config.canonicalisation.max_yaw_deg)


def test_objects_without_a_prior_sample_uniformly_unless_told_otherwise():
    from prenom_warp.mapping import Mapper, MapperConfig

    mapper = Mapper(MapperConfig())  # trainer default: CDF sampling
    assert mapper.config.trainer.sampling == "cdf"
    assert mapper.trainer_config(3, with_prior=True).sampling == "cdf"
    assert mapper.trainer_config(3, with_prior=False).sampling == "uniform"
    assert mapper.trainer_config(3, with_prior=False).seed == mapper.trainer_config(3).seed  # only the sampling differs
    keep = Mapper(MapperConfig(sampling_without_prior="trainer"))
    assert keep.trainer_config(3, with_prior=False).sampling == "cdf"
    with pytest.raises(InputValueError, match="sampling_without_prior"):
        MapperConfig(sampling_without_prior="cdf")


def test_eval_canonicalisation_script_runs_at_tiny_size(tmp_path):
    # benchmarks/eval_canonicalisation.py backs the sweep_score default; keep it working (one shape, small renders).
    import importlib

    bench_dir = str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks")
    sys.path.insert(0, bench_dir)
    try:
        evaluation = importlib.import_module("eval_canonicalisation")
    finally:
        sys.path.remove(bench_dir)
    argv = ["--categories", "laptop", "ball", "--instances", "1", "--arcs", "360", "--views", "4", "--width", "48",
            "--height", "36", "--out", str(tmp_path)]
    assert evaluation.main(argv) == 0
    doc = json.loads((tmp_path / "eval_canonicalisation.json").read_text())
    (result,) = doc["results"]  # the ball is symmetric: skipped
    assert result["category"] == "laptop" and {r["score"] for r in result["rows"]} == {"clipped", "raw"}
    assert {r["n_hypotheses"] for r in result["rows"]} == {1, 4}
    assert all(-180.0 <= r["error_deg"] <= 180.0 and r["n_points"] > 100 for r in result["rows"])
    assert "| laptop | 360 |" in (tmp_path / "eval_canonicalisation.md").read_text()


# --------------------------------------------------------------------------- free space against the hypotheses


def test_free_space_violation_is_how_far_a_view_saw_past_the_points():
    from prenom_warp.base.frames import CameraIntrinsics

    K = CameraIntrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)
    wall = SimpleNamespace(depth=np.full((48, 64), 2.0, np.float32), intrinsics=K, T_world_camera=np.eye(4))
    near = np.array([[0.0, 0.0, 1.9], [0.1, 0.05, 1.95]])  # 10 and 5 cm before the wall the camera saw
    assert free_space.free_space_violation(near, [wall], margin=0.01, cap=0.5) == pytest.approx((0.09 + 0.04) / 2, abs=1e-6)
    assert free_space.free_space_violation(near, [wall], margin=0.01, cap=0.06) == pytest.approx((0.06 + 0.04) / 2, abs=1e-6)
    behind = np.array([[0.0, 0.0, 2.3], [0.0, 0.0, 2.005]])  # hidden by the wall, or on it within the margin
    assert free_space.free_space_violation(behind, [wall], margin=0.01, cap=0.5) == 0.0
    outside = np.array([[5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])  # outside the image; behind the camera
    assert free_space.free_space_violation(outside, [wall], margin=0.01, cap=0.5) == 0.0
    # The largest over the views; invalid depth (0) tells nothing.
    blind = SimpleNamespace(depth=np.zeros((48, 64), np.float32), intrinsics=K, T_world_camera=np.eye(4))
    assert free_space.free_space_violation(near[:1], [blind], 0.01, 0.5) == 0.0
    assert free_space.free_space_violation(near[:1], [blind, wall], 0.01, 0.5) == pytest.approx(0.09, abs=1e-6)
    # window: the neighbourhood's smallest depth. A point on a near object's silhouette (the object's depth
    # 1.9 left of column 32, the wall's 2.0 right of it) is not seen past at the next pixel.
    edge = SimpleNamespace(depth=wall.depth.copy(), intrinsics=K, T_world_camera=np.eye(4))
    edge.depth[:, :32] = 1.9
    on_silhouette = np.array([[(32 - 31.5) / 40.0 * 1.9, 0.0, 1.9]])  # projects to column 32, the wall's
    assert free_space.free_space_violation(on_silhouette, [edge], 0.01, 0.5, window=1) == pytest.approx(0.09, abs=1e-6)
    assert free_space.free_space_violation(on_silhouette, [edge], 0.01, 0.5, window=3) == 0.0
    assert free_space.free_space_violation(np.zeros((0, 3)), [wall], 0.01, 0.5) == 0.0
    # Several sets projected together: each one's value as projected alone (empty sets 0).
    sets = [near, behind, np.zeros((0, 3)), on_silhouette, np.random.default_rng(0).uniform(-1.0, 2.5, (300, 3))]
    alone = [free_space.free_space_violation(points, [blind, edge], 0.01, 0.5, window=3) for points in sets]
    assert free_space.free_space_violations(sets, [blind, edge], 0.01, 0.5, window=3) == alone


def test_free_space_charges_the_hypotheses_whose_prior_mesh_stands_where_the_views_saw_through():
    """A mug seen from all around, its own mesh as the prior: at the right yaw the placed mesh keeps out of
    the space the views saw empty (within a pixel of the silhouettes); turned, its handle does not."""
    from prenom_warp.data.datasets.fusion import backproject
    from prenom_warp.data.render import RaycastRenderer, RenderObject, intrinsics_from_fov, look_at

    prior, mesh = _mesh_prior(resolution=48)
    lo, hi = mesh.bounds
    centred = mesh.copy()
    centred.apply_translation(-(lo + hi) / 2)
    T = _yaw_pose(30.0, [0.1, 0.2, float(mesh.extents[2]) / 2])
    poses = np.stack([look_at(T[:3, 3] + 0.4 * np.array([np.cos(a) * np.cos(0.5), np.sin(a) * np.cos(0.5), np.sin(0.5)]), T[:3, 3])
                      for a in np.radians(np.arange(0, 360, 45))])
    K = intrinsics_from_fov(128, 96, 50.0)
    render = RaycastRenderer([RenderObject(centred, T, 1, "mug")], device="cpu").render(K, poses, face_index=False)
    points = np.concatenate([backproject(render.depth[i], K, poses[i], render.instance_mask[i] == 1) for i in range(len(poses))])
    # Pixels off the mug see far (a room behind it).
    views = [SimpleNamespace(depth=np.where(render.instance_mask[i] == 1, render.depth[i], 3.0).astype(np.float32),
                             intrinsics=K, T_world_camera=poses[i]) for i in range(len(poses))]
    coarse = ostate.box_from_points(points, np.radians(120.0))  # a quarter turn off: the box turns join
    config = canon.CanonicalisationConfig(free_space_window=3)
    result = canon.canonicalise(points, coarse, prior, config, views=views)
    assert abs((result.yaw_deg - 30.0 + 180.0) % 360.0 - 180.0) < 4.0
    kept = [h for h in result.hypotheses if h["long_side"] == "ok"]
    assert [h["score_m"] for h in kept] == sorted(h["score_m"] for h in kept)
    for h in kept:
        assert h["score_m"] == pytest.approx(h["mesh_distance_m"] + config.free_space_weight * h["free_space_m"])
        wrong = abs((h["yaw_deg"] - 30.0 + 180.0) % 360.0 - 180.0) > 30.0
        # 1 mm: silhouette round-off; the turned handles stand 1.5-2.5 cm into seen space (ad hoc run).
        assert (h["free_space_m"] > 0.01) if wrong else (h["free_space_m"] < 0.001), h
    assert any(abs((h["yaw_deg"] - 30.0 + 180.0) % 360.0 - 180.0) > 30.0 for h in kept)
    # Without views nothing is charged.
    plain = canon.canonicalise(points, coarse, prior, config)
    assert all(h["free_space_m"] is None for h in plain.hypotheses)


def test_eroded_depths_are_cached_per_source_array_and_never_stale():
    from types import SimpleNamespace

    rng = np.random.default_rng(2)
    def view(depth):
        return SimpleNamespace(depth=depth, intrinsics=None, T_world_camera=np.eye(4))

    def eroded_by_hand(depth, window):
        pad = window // 2
        padded = np.pad(depth, pad, constant_values=np.inf)
        windows = np.lib.stride_tricks.sliding_window_view(padded, (window, window))
        return windows.min(axis=(2, 3))

    first = rng.uniform(0.5, 3.0, (24, 32)).astype(np.float32)
    first[5, 7] = 0.0  # an invalid pixel spreads over its 5 x 5 neighbourhood
    a = free_space.eroded_views([view(first)], 5)[0].depth
    again = free_space.eroded_views([view(first)], 5)[0].depth
    assert again is a  # the second canonicalisation of the same keyframe reuses the erosion
    np.testing.assert_array_equal(a.numpy(), eroded_by_hand(first, 5))
    assert float(a[5, 7]) == 0.0 and float(a[7, 9]) == 0.0 and float(a[8, 10]) > 0.0
    assert free_space.eroded_views([view(first)], 3)[0].depth is not a  # another window, another entry
    del first, a, again
    for _ in range(20):  # new arrays, some at a freed array's address: never the old erosion
        other = rng.uniform(0.5, 3.0, (24, 32)).astype(np.float32)
        np.testing.assert_array_equal(free_space.eroded_views([view(other)], 5)[0].depth.numpy(), eroded_by_hand(other, 5))


def test_canonicalisation_config_rejects_bad_free_space_settings():
    for bad in (dict(free_space_weight=-1.0), dict(free_space_margin=float("nan")), dict(free_space_cap=0.0),
                dict(free_space_views=0), dict(free_space_window=4), dict(free_space_window=True)):
        with pytest.raises(InputValueError, match="free_space"):
            canon.CanonicalisationConfig(**bad)

"""Association and box fitting under sensor depth and segmenter masks (no NeRF training).

Each test builds a small scene or image where one failure mode of real input
shows (masks leaking onto the table, masks reaching over a depth edge,
noisy depth inflating extents) and checks the cleaned observation or box;
each also checks that the failure is there with the fix switched off, so
that it can fail.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from prenom_warp.core.rays import ObjectState
from prenom_warp.data.datasets.fusion import depth_mode_inliers, erode_at_depth_edges, fit_support_plane
from prenom_warp.data.scenes import SceneConfig, generate_scene
from prenom_warp.data.sensors import MaskNoise, SensorNoise
from prenom_warp.mapping.association import AssociationConfig, Associator, dilate_within_reach, observe
from prenom_warp.mapping.object_state import StateConfig, box_from_points, snap_to_support

UP = (0.0, 0.0, 1.0)
MARGIN = 0.01  # metres around a true box still counted as the object (the benchmark's MARGIN_M)
# The fixes off: no edge erosion, no depth window, no support cut.
OFF = AssociationConfig(edge_erosion_px=0, depth_window_min=100.0, support_band_px=0)


def _scene(seed, noise=None, mask_noise=None, n_frames=10, size=(240, 180), categories=("mug", "book")):
    w, h = size
    config = SceneConfig(n_objects=(len(categories), len(categories)), n_frames=n_frames, width=w, height=h,
                         focal=SceneConfig.focal * w / 640.0, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0,
                         noise=noise, mask_noise=mask_noise)
    return generate_scene(seed, config, categories=list(categories))


def _outside_fraction(points, obj) -> float:
    local = (points - obj.T_world_object[:3, 3]) @ obj.T_world_object[:3, :3]
    return float(np.mean(np.any(np.abs(local) > obj.size / 2.0 + MARGIN, axis=1)))


def _observations(scene, config):
    """(observation, true object) per detection of every frame."""
    by_id = {o.instance_id: o for o in scene.objects}
    out = []
    for step, frame in enumerate(scene.frames):
        for detection in frame.detections:
            observation = observe(step, frame, detection, config, up=UP)
            if observation is not None and detection.instance_id in by_id:
                out.append((observation, by_id[detection.instance_id]))
    return out


def test_bleeding_mask_loses_its_table_points():
    # Masks dilated by 2 px and leaking 3 px more onto the table (the segmenter preset's worst case) on clean depth.
    scene = _scene(3, mask_noise=MaskNoise(offset_px=(2, 2), bleed_px=3, bleed_depth=0.02))
    fixed = [_outside_fraction(o.points, obj) for o, obj in _observations(scene, AssociationConfig())]
    raw = [_outside_fraction(o.points, obj) for o, obj in _observations(scene, OFF)]
    assert np.mean(raw) > 0.04  # the failure: table points in the object's cloud
    assert np.mean(fixed) < 0.01
    supports = [o.support for o, _ in _observations(scene, AssociationConfig())]
    heights = [-s[3] for s in supports if s is not None]  # normal ~ +z: the plane's height is -d
    assert len(heights) >= 0.8 * len(supports)
    np.testing.assert_allclose(heights, scene.support_height, atol=0.005)


def test_mask_over_a_depth_edge_keeps_the_silhouette_only():
    import cv2

    # A 20 x 20 px square at 1 m before a wall at 2 m; the mask dilated by 2 px (a disc, as MaskNoise does).
    depth = np.full((60, 60), 2.0)
    depth[20:40, 20:40] = 1.0
    true = depth < 1.2
    depth[19, 20:40] = 1.5  # a flying pixel row between the two depths
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    mask = cv2.dilate(true.astype(np.uint8), disc) > 0
    cleaned = erode_at_depth_edges(mask, depth, 0.05, 2)
    np.testing.assert_array_equal(cleaned, true)  # the square's own edge pixels stay
    assert erode_at_depth_edges(mask, depth, 0.05, 0).sum() == mask.sum()


def test_depth_mode_drops_the_background_seen_through_the_mask():
    rng = np.random.default_rng(2)
    mug = rng.normal(1.5, 0.03, 900)  # the object's depths
    wall = rng.uniform(2.6, 2.8, 100)  # the wall seen through the handle
    keep = depth_mode_inliers(np.concatenate([mug, wall]), 4.0, 0.1)
    assert keep[:900].mean() > 0.99 and not keep[900:].any()
    chair = rng.uniform(1.0, 2.0, 500)  # a deep object keeps its whole depth range (the window follows its spread)
    assert depth_mode_inliers(chair, 4.0, 0.1).all()


def test_support_plane_needs_an_upward_normal():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.3, 0.3, (400, 2)), rng.normal(0.0, 0.002, 400)]
    mug = np.c_[rng.uniform(-0.04, 0.04, (300, 2)), rng.uniform(0.0, 0.1, 300)]
    plane = fit_support_plane(table, mug, 0.006, up=np.array(UP))
    assert plane is not None and plane[2] > 0.99 and abs(plane[3]) < 0.003
    wall = np.c_[rng.normal(0.0, 0.002, 400), rng.uniform(-0.3, 0.3, (400, 2))]
    assert fit_support_plane(wall, mug + [0.2, 0.0, 0.0], 0.006, up=np.array(UP)) is None


@pytest.mark.parametrize("radius", [1, 7, 40])
def test_support_ring_is_every_pixel_within_its_radius(radius):
    """The ring's dilation on the mask's neighbourhood only equals the exact Euclidean distance test
    on the whole image (scipy), image edges included."""
    from scipy import ndimage

    rng = np.random.default_rng(radius)
    mask = np.zeros((60, 80), bool)
    mask[5:20, 60:80] = True  # touches the right edge
    mask[rng.integers(0, 60, 6), rng.integers(0, 80, 6)] = True  # scattered pixels
    want = ndimage.distance_transform_edt(~mask) <= radius
    assert np.array_equal(dilate_within_reach(mask, radius), want)
    assert not dilate_within_reach(np.zeros((60, 80), bool), radius).any()


def test_support_plane_needs_no_open3d(monkeypatch):
    """The mapper runs where open3d is absent (CUDA machines): the plane comes from scikit-image's RANSAC."""
    import sys

    monkeypatch.setitem(sys.modules, "open3d", None)  # import open3d -> ImportError
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.3, 0.3, (400, 2)), 0.7 + rng.normal(0.0, 0.001, 400)]
    clutter = rng.uniform([-0.3, -0.3, 0.7], [0.3, 0.3, 0.9], (100, 3))
    mug = np.c_[rng.uniform(-0.05, 0.05, (100, 2)), rng.uniform(0.72, 0.8, 100)]
    plane = fit_support_plane(np.r_[table, clutter], mug, 0.005, up=np.array([0.0, 0.0, 1.0]))
    assert plane is not None
    assert plane[2] > 0.999 and abs(plane[3] + 0.7) < 0.002  # z = 0.7, normal up towards the mug
    again = fit_support_plane(np.r_[table, clutter], mug, 0.005, up=np.array([0.0, 0.0, 1.0]))
    assert np.array_equal(plane, again)  # seeded


def test_box_reaches_down_to_its_support():
    rng = np.random.default_rng(1)
    # A 10 cm cube on a table at 0.75 m whose lowest 1.5 cm was cut as support points (noisy depth's margin).
    points = np.c_[rng.uniform(-0.05, 0.05, (2000, 2)), rng.uniform(0.765, 0.85, 2000)]
    state = box_from_points(points, 0.0, StateConfig(), support=(0.75, 0.015))
    assert state.T_world_object[2, 3] - state.size[2] / 2 == pytest.approx(0.75, abs=1e-9)
    assert state.size[2] == pytest.approx(0.1, abs=0.002)
    # Clean depth (a 2 mm cut) of an object whose lowest visible point stands 1.5 cm clear: its measured bottom stays.
    clear = box_from_points(points, 0.0, StateConfig(), support=(0.75, 0.002))
    assert clear.T_world_object[2, 3] - clear.size[2] / 2 == pytest.approx(points[:, 2].min(), abs=1e-9)
    floating = ObjectState(np.eye(4), np.array([0.1, 0.1, 0.1]))  # bottom at -5 cm: far above a support at -0.3 m
    assert snap_to_support(floating, (-0.3, 0.01)) is floating


def _boxes(scene, config, state_config=StateConfig()):
    """The tracks' boxes: association of every frame, merged, tracks seen at least 3 times."""
    associator = Associator(config)
    for step, frame in enumerate(scene.frames):
        observations = [o for d in frame.detections if (o := observe(step, frame, d, config, up=UP)) is not None]
        associator.associate(observations)
        associator.merge_overlapping()
    tracks = [t for t in associator.tracks if t.n_observations >= 3]
    return [(t, box_from_points(t.points(), 0.0, state_config, support=t.support(UP))) for t in tracks]


def test_noisy_scene_boxes_hold_their_objects():
    # Structured-light depth and segmenter masks (dilation/erosion, bleeding, misses, wrong labels);
    # the yaw is the truth's so that only the extents are tested.
    scene = _scene(5, SensorNoise.preset("structured_light"), MaskNoise.preset("segmenter"), n_frames=12, categories=("book",))
    obj = scene.objects[0]
    yaw = float(np.arctan2(obj.T_world_object[1, 0], obj.T_world_object[0, 0]))

    def worst_ratio(config):
        boxes = _boxes(scene, config)
        assert len(boxes) == 1  # one track for the one object
        track, _ = boxes[0]
        state = box_from_points(track.points(), yaw, StateConfig(), support=track.support(UP))
        return float(np.max(state.size[:2] / obj.size[:2]))

    # 1.3: the benchmark's "merged with the table" (TABLE_RATIO); what stays is the depth noise's
    # fringe (about 1 cm at the book's 2-3 m).
    raw, fixed = worst_ratio(OFF), worst_ratio(AssociationConfig())
    assert raw > 1.5  # the failure: the box swallows table points
    assert fixed < 1.3


def test_config_rejects_bad_values():
    from prenom_warp.base.errors import InputValueError

    for bad in (dict(edge_erosion_px=-1), dict(support_band_px=1.5), dict(support_max_tilt_deg=120.0), dict(support_distance=0.0)):
        with pytest.raises(InputValueError):
            dataclasses.replace(AssociationConfig(), **bad)
    with pytest.raises(InputValueError):
        StateConfig(noisy_extent_tail=0.6)


def test_gaps_and_wrong_labels_leave_one_track_per_object():
    # Detections missing in 30 % of the frames and wrong labels in 10 % (15x and 5x the segmenter preset's).
    scene = _scene(7, mask_noise=MaskNoise(missing_probability=0.3, wrong_label_probability=0.1), n_frames=16,
                   categories=("mug", "book", "laptop"))
    boxes = _boxes(scene, AssociationConfig())
    owners = []
    for track, _ in boxes:
        inside = [1.0 - _outside_fraction(track.points(), obj) for obj in scene.objects]
        owner = scene.objects[int(np.argmax(inside))]
        assert max(inside) > 0.9 and track.label == owner.category, (track.label, owner.category, max(inside))
        owners.append(owner.name)
    assert sorted(owners) == sorted(o.name for o in scene.objects)  # each object once: no split, no spurious track

"""Sensor, segmenter and pose error models (prenom_warp.data.sensors): each effect measured on small synthetic views.

Tolerances: a sample std of N Gaussian draws has a relative std of about
1 / sqrt(2 N); a rate estimated from N Bernoulli trials has std
sqrt(p (1 - p) / N). Every check allows 4-5 of those standard deviations
(with fixed seeds the outcome is deterministic; the margin says a correct
model passes for any seed with overwhelming probability, a wrong one by a
factor does not).
"""

from __future__ import annotations

import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from prenom_warp.base.errors import DatasetError, InputValueError
from prenom_warp.base.frames import CameraIntrinsics
from prenom_warp.data.render import RaycastRenderer, RenderObject, SensorNoise, look_at
from prenom_warp.data.sensors import (
    MASK_PRESETS,
    POSE_PRESETS,
    SENSOR_PRESETS,
    MaskNoise,
    PoseNoise,
    apply_mask_noise,
    apply_pose_noise,
    apply_sensor_noise,
    incidence_cosine,
)

K = CameraIntrinsics(100.0, 100.0, 63.5, 47.5, 128, 96)


def _plane(z: float, shape=(96, 128)) -> np.ndarray:
    return np.full(shape, z, dtype=np.float32)


def _step(shape=(96, 128), near=1.0, far=2.0, column=64) -> np.ndarray:
    depth = np.full(shape, far, dtype=np.float32)
    depth[:, :column] = near
    return depth


def _noisy(depth, noise, seed=0, mask=None, **kw):
    mask = np.zeros(depth.shape, np.int32) if mask is None else mask
    return apply_sensor_noise(depth, mask, noise, np.random.default_rng(seed), **kw)


def _only(noise: SensorNoise, **fields) -> SensorNoise:
    """``noise``'s sensor constants (baseline, focal, edge_jump) with only ``fields`` switched on."""
    keep = {k: getattr(noise, k) for k in ("baseline", "disparity_focal", "edge_jump", "speckle_px", "depth_sigma_z0")}
    return SensorNoise(**{**keep, **fields})


# --------------------------------------------------------------------------- depth


NOISY_SENSOR_PRESETS = ("structured_light", "stereo", "scannet_like")


def test_ideal_is_bit_identical_to_no_noise():
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    renderer = RaycastRenderer([RenderObject(box, None, 7, "box")], threads=1)
    T = look_at((0.8, 0.5, 0.4), (0, 0, 0))
    clean = renderer.render(K, T)
    ideal = renderer.render(K, T, noise=SensorNoise.preset("ideal"), seed=3)
    assert np.array_equal(clean.depth, ideal.depth) and np.array_equal(clean.instance_mask, ideal.instance_mask)
    assert SensorNoise.preset("ideal").is_ideal and MaskNoise.preset("ideal").is_ideal and PoseNoise.preset("exact").is_ideal
    mask = clean.instance_mask[0]
    out, labels = apply_mask_noise(mask, clean.depth[0], {7: "box"}, MaskNoise(), np.random.default_rng(0))
    assert np.array_equal(out, mask) and labels == {7: "box"}
    poses = np.stack([T, T])
    assert np.array_equal(apply_pose_noise(poses, PoseNoise(), np.random.default_rng(0)), poses)


def test_presets_by_name_and_unknown_names_list_the_presets():
    assert SensorNoise.preset("structured_light") == SensorNoise.structured_light()
    assert SensorNoise.preset("stereo").disparity_sigma == 0.08 and SensorNoise.preset("stereo").baseline == 0.05
    assert set(SENSOR_PRESETS) == {"ideal", "structured_light", "stereo", "scannet_like"}
    assert set(MASK_PRESETS) == {"ideal", "segmenter"} and set(POSE_PRESETS) == {"exact", "jitter", "drift"}
    with pytest.raises(InputValueError, match="ideal, scannet_like, stereo, structured_light"):
        SensorNoise.preset("kinect")
    with pytest.raises(InputValueError, match="ideal, segmenter"):
        MaskNoise.preset("yolo")
    with pytest.raises(InputValueError, match="drift, exact, jitter"):
        PoseNoise.preset("slam")


@pytest.mark.parametrize(
    "cls, fields",
    [
        (SensorNoise, dict(depth_sigma=-0.1)),
        (SensorNoise, dict(disparity_sigma=-1.0)),
        (SensorNoise, dict(baseline=0.0)),
        (SensorNoise, dict(grazing_angle_deg=0.0)),
        (SensorNoise, dict(grazing_angle_deg=95.0)),
        (SensorNoise, dict(flying_probability=1.5)),
        (SensorNoise, dict(speckle_fraction=-0.1)),
        (SensorNoise, dict(flying_px=1.5)),
        (SensorNoise, dict(lateral_sigma_px=float("nan"))),
        (MaskNoise, dict(offset_px=(2, -2))),
        (MaskNoise, dict(offset_px=(0.5, 1))),
        (MaskNoise, dict(bleed_px=-1)),
        (MaskNoise, dict(missing_probability=2.0)),
        (MaskNoise, dict(wrong_label_probability=-0.5)),
        (PoseNoise, dict(translation_sigma=-0.01)),
        (PoseNoise, dict(drift_per_metre=float("inf"))),
    ],
)
def test_bad_values_are_input_errors(cls, fields):
    with pytest.raises(InputValueError):
        cls(**fields)


def test_structured_light_axial_std_follows_nguyen_at_two_depths():
    sl = SensorNoise.preset("structured_light")
    axial = _only(sl, depth_sigma=sl.depth_sigma, depth_sigma_quadratic=sl.depth_sigma_quadratic)
    n = 96 * 128
    for z in (1.0, 3.0):
        noisy, _ = _noisy(_plane(z), axial, seed=int(z))
        expected = 0.0012 + 0.0019 * (z - 0.4) ** 2  # Nguyen et al. 2012, eq. 1
        measured = float(np.std(noisy - z))
        assert abs(measured / expected - 1.0) < 5.0 / math.sqrt(2 * n), (z, measured, expected)
        assert abs(float(np.mean(noisy - z))) < 5.0 * expected / math.sqrt(n)


def test_structured_light_quantises_disparity_in_eighth_pixels():
    sl = SensorNoise.preset("structured_light")
    quant = _only(sl, depth_sigma=sl.depth_sigma, depth_sigma_quadratic=sl.depth_sigma_quadratic, disparity_step=0.125)
    fb = sl.disparity_focal * sl.baseline
    for z in (1.0, 2.5):
        noisy, _ = _noisy(_plane(z), quant, seed=5)
        d = fb / noisy.astype(np.float64)
        assert np.allclose(d / 0.125, np.round(d / 0.125), atol=1e-3)  # every disparity on the 1/8 px grid
        levels = np.unique(noisy)
        steps = np.diff(levels)
        expected = z * z * 0.125 / fb  # depth step z^2 s / (f b) (Smisek et al. 2011: 2.9 mm at 1 m)
        assert len(levels) >= 3 and np.allclose(steps, expected, rtol=0.05 + 2 * expected / z)
    assert abs(1.0 * 0.125 / fb - 0.0029) < 0.0002


def test_stereo_depth_error_grows_as_z_squared_over_f_b():
    st = SensorNoise.preset("stereo")
    disparity = _only(st, disparity_sigma=st.disparity_sigma)
    n = 96 * 128
    for z in (1.0, 2.0):
        noisy, _ = _noisy(_plane(z), disparity, seed=11)
        expected = st.disparity_sigma * z * z / (st.disparity_focal * st.baseline)
        measured = float(np.std(noisy - z))
        # First-order propagation; the second-order term is sigma_d z / (f b) < 0.5 % relative here.
        assert abs(measured / expected - 1.0) < 5.0 / math.sqrt(2 * n) + 0.01, (z, measured, expected)


def test_stereo_speckle_holes_are_blobs_at_their_fraction():
    st = SensorNoise.preset("stereo")
    speckle = _only(st, speckle_fraction=st.speckle_fraction)
    depth = _plane(1.5, (192, 256))
    depth[:20] = 0.0  # no depth there to begin with: the fraction counts valid pixels only
    valid = depth > 0
    noisy, _ = _noisy(depth, speckle, seed=2)
    holes = valid & (noisy == 0)
    assert abs(holes.sum() / valid.sum() - st.speckle_fraction) < 0.002
    assert np.array_equal(noisy[valid & ~holes], depth[valid & ~holes])
    n_blobs, _ = cv2.connectedComponents(holes.astype(np.uint8), connectivity=8)
    assert holes.sum() / (n_blobs - 1) > 4.0  # clustered, not salt and pepper


def test_flying_pixels_only_at_depth_edges_with_mixed_depths():
    noise = SensorNoise(flying_px=1, flying_probability=0.5, edge_jump=0.05)
    depth = _step()
    noisy, _ = _noisy(depth, noise, seed=4)
    changed = noisy != depth
    cols = np.flatnonzero(changed.any(axis=0))
    assert set(cols) <= {63, 64}  # the two columns beside the jump
    band = 2 * depth.shape[0]
    assert abs(changed.sum() / band - 0.5) < 4 * math.sqrt(0.25 / band)
    assert np.all((noisy[changed] > 1.0) & (noisy[changed] < 2.0))  # between foreground and background
    wide = SensorNoise(flying_px=2, flying_probability=1.0)
    noisy, _ = _noisy(depth, wide, seed=4)
    assert set(np.flatnonzero((noisy != depth).any(axis=0))) <= {62, 63, 64, 65}


def test_lateral_noise_moves_edges_by_rounded_gaussian_offsets():
    sigma = 0.8
    noise = SensorNoise(lateral_sigma_px=sigma)
    depth = _step((400, 128))
    noisy, _ = _noisy(depth, noise, seed=9)
    # Column 63 (last near one) reads the far side when its rounded offset is >= 1 column: P = 1 - Phi(0.5 / sigma).
    p = 0.5 * math.erfc(0.5 / sigma / math.sqrt(2.0))
    crossed = float(np.mean(noisy[:, 63] == 2.0))
    assert abs(crossed - p) < 4 * math.sqrt(p * (1 - p) / 400)
    assert np.array_equal(noisy[:, :50], depth[:, :50]) and np.array_equal(noisy[:, 80:], depth[:, 80:])


def _floor_view():
    floor = trimesh.creation.box((40.0, 40.0, 0.02))
    floor.apply_translation((0, 0, -0.01))
    renderer = RaycastRenderer([RenderObject(floor, None, 0, "")], threads=1)
    K_tall = CameraIntrinsics(60.0, 60.0, 31.5, 47.5, 64, 96)
    T = look_at((0.0, 0.0, 0.5), (3.0, 0.0, 0.0))
    clean = renderer.render(K_tall, T)
    # Angle between each pixel's ray and the floor's normal, analytically.
    v, u = np.mgrid[0:96, 0:64]
    rays = np.stack([(u - K_tall.cx) / K_tall.fx, (v - K_tall.cy) / K_tall.fy, np.ones_like(u, float)], -1) @ T[:3, :3].T
    angle = np.degrees(np.arccos(np.abs(rays[..., 2]) / np.linalg.norm(rays, axis=-1)))
    return renderer, K_tall, T, clean, angle


def test_grazing_holes_exactly_beyond_the_angle():
    renderer, K_tall, T, clean, angle = _floor_view()
    hit = clean.depth[0] > 0
    assert angle[hit].min() < 60 and angle[hit].max() > 80  # the view spans the threshold
    noise = SensorNoise(grazing_angle_deg=70.0)
    noisy = renderer.render(K_tall, T, noise=noise).depth[0]
    dropped = hit & (noisy == 0)
    assert np.all(angle[dropped] > 70.0 - 1e-3) and np.all(angle[hit & ~dropped] <= 70.0 + 1e-3)
    assert dropped.any() and (hit & ~dropped).any()
    assert np.array_equal(noisy[hit & ~dropped], clean.depth[0][hit & ~dropped])
    # From depth alone (no renderer normals): the same holes but within a degree of the threshold.
    estimated, _ = _noisy(clean.depth[0], noise, intrinsics=K_tall)
    far_from_threshold = hit & (np.abs(angle - 70.0) > 1.0)
    assert np.array_equal((estimated == 0)[far_from_threshold], dropped[far_from_threshold])
    cos = incidence_cosine(clean.depth[0], K_tall)
    assert np.allclose(np.degrees(np.arccos(np.clip(cos[hit], 0, 1))), angle[hit], atol=1.0)
    with pytest.raises(InputValueError, match="intrinsics"):
        _noisy(clean.depth[0], noise)


def test_full_presets_run_on_a_rendered_box_and_are_seeded():
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    wall = trimesh.creation.box((4.0, 0.02, 4.0))
    wall.apply_translation((0, -1.0, 0))
    renderer = RaycastRenderer([RenderObject(box, None, 7, "box"), RenderObject(wall, None, 0, "")], threads=1)
    T = look_at((0.3, 1.2, 0.4), (0, 0, 0))
    clean = renderer.render(K, T).depth[0]
    for name in ("structured_light", "stereo"):
        preset = SensorNoise.preset(name)
        a, b, c = (renderer.render(K, T, noise=preset, seed=s).depth[0] for s in (1, 1, 2))
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        kept = (a > 0) & (clean > 0)
        assert 0.5 < kept.sum() / (clean > 0).sum() < 1.0
        assert np.median(np.abs(a[kept] - clean[kept])) < 0.01


def test_old_configs_keep_their_numbers():
    """Fields that are off draw nothing: an old config (scannet_like) gives the draws of the original model."""
    depth = _step()
    mask = np.zeros(depth.shape, np.int32)
    mask[30:60, 20:50] = 3
    noise = SensorNoise.scannet_like()
    out, _ = apply_sensor_noise(depth, mask, noise, np.random.default_rng(8))
    # The original model, written out: edge dropout, Gaussian z^2 noise, dropout, in this order of draws.
    rng = np.random.default_rng(8)
    valid = depth > 0
    edges = np.zeros_like(valid)
    edges[:, 63:65] = True
    edges = cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    idx = np.flatnonzero(valid & ~edges)
    z = depth.reshape(-1)[idx]
    z = z + rng.standard_normal(len(idx), dtype=np.float32) * (np.float32(0.0012) + np.float32(0.0019) * z * z)
    keep = (z > 0) & (rng.random(len(idx), dtype=np.float32) >= np.float32(0.02))
    expected = np.zeros_like(depth)
    expected.reshape(-1)[idx[keep]] = z[keep]
    assert np.array_equal(out, expected)


def test_task_files_store_the_new_fields():
    from prenom_warp.data.tasks import TaskConfig

    config = TaskConfig.small(noise=SensorNoise.preset("stereo"))
    again = TaskConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again.noise == SensorNoise.preset("stereo")
    old = {k: v for k, v in dataclasses.asdict(SensorNoise.scannet_like()).items()
           if k in ("depth_sigma", "depth_sigma_quadratic", "missing_fraction", "edge_missing_px", "edge_jump", "mask_erosion_px")}
    assert SensorNoise(**old) == SensorNoise.scannet_like()  # a task file written before the new fields


@pytest.mark.parametrize("preset", NOISY_SENSOR_PRESETS)
def test_reconstruction_tasks_render_with_every_sensor_preset(preset):
    """make_task applies a task's sensor noise with its camera (the grazing-angle holes need it)."""
    from prenom_warp.data.shapes import ProceduralShapes
    from prenom_warp.data.tasks import TaskConfig, make_task

    source = ProceduralShapes("book", n_instances=4, seed=0)
    config = TaskConfig(width=48, height=36, n_train_views=(3, 3), n_test_views=(1, 1))
    clean = make_task(source, source.split("train", seed=0)[0], seed=3, config=config)
    noisy = make_task(source, source.split("train", seed=0)[0], seed=3,
                      config=dataclasses.replace(config, noise=SensorNoise.preset(preset)))  # fmt: skip
    changed = [not np.array_equal(a.depth, b.depth) for a, b in zip(clean.train_views, noisy.train_views)]
    assert any(changed)


# --------------------------------------------------------------------------- masks


def _disc_scene(radius=12, shape=(64, 64)):
    mask = np.zeros(shape, np.int32)
    cv2.circle(mask, (32, 32), radius, 5, -1)
    depth = np.full(shape, 2.0, np.float32)
    depth[mask == 5] = 1.0
    return mask, depth


def test_mask_offsets_dilate_and_erode_within_the_range_uniformly():
    mask, depth = _disc_scene()
    noise = MaskNoise(offset_px=(-2, 2))
    from prenom_warp.data.sensors import _disc  # the structuring element the model uses

    own = (mask == 5).astype(np.uint8)
    areas = {r: int((cv2.dilate(own, _disc(r)) if r > 0 else cv2.erode(own, _disc(-r)) if r < 0 else own).sum())
             for r in range(-2, 3)}
    assert len(set(areas.values())) == 5
    n = 1000
    counts = {r: 0 for r in areas}
    by_area = {a: r for r, a in areas.items()}
    for i in range(n):
        out, _ = apply_mask_noise(mask, depth, {5: "mug"}, noise, np.random.default_rng([1, i]))
        counts[by_area[int((out == 5).sum())]] += 1  # KeyError: an area outside the band
    for r, c in counts.items():
        assert abs(c / n - 0.2) < 4 * math.sqrt(0.16 / n), counts
    # The band: a disc of radius R changes by about 2 pi R r pixels.
    assert areas[2] - areas[0] == pytest.approx(2 * math.pi * 12 * 2, rel=0.2)
    assert areas[0] - areas[-2] == pytest.approx(2 * math.pi * 12 * 2, rel=0.2)


def test_mask_bleeds_only_into_pixels_of_similar_depth():
    mask, depth = _disc_scene()
    depth[:, :32][mask[:, :32] == 0] = 1.01  # left: a support at the object's depth; right: 1 m behind
    out, _ = apply_mask_noise(mask, depth, {5: "mug"}, MaskNoise(bleed_px=3, bleed_depth=0.02), np.random.default_rng(0))
    grown = (out == 5) & (mask == 0)
    assert grown.any() and np.all(np.nonzero(grown)[1] < 32)
    near = cv2.dilate((mask == 5).astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) > 0
    assert np.all(near[grown])  # within 3 px
    assert np.array_equal(out[:, 32:], mask[:, 32:])


def test_missing_detections_and_wrong_labels_at_their_rates():
    mask = np.zeros((8, 8), np.int32)
    mask[1:4, 1:4], mask[5:7, 5:7] = 1, 2
    depth = np.ones((8, 8), np.float32)
    labels = {1: "mug", 2: "book"}
    categories = ("mug", "book", "laptop", "ball")
    noise = MaskNoise(missing_probability=0.1, wrong_label_probability=0.05)
    n = 3000
    missing = wrong = 0
    drawn = set()
    for i in range(n):
        out, view = apply_mask_noise(mask, depth, labels, noise, np.random.default_rng([2, i]), categories)
        for iid in (1, 2):
            if not (out == iid).any():
                missing += 1
                assert np.all(out[mask == iid] == 0)
            elif view[iid] != labels[iid]:
                wrong += 1
                drawn.add(view[iid])
                assert view[iid] in categories
    trials = 2 * n
    assert abs(missing / trials - 0.1) < 4 * math.sqrt(0.09 / trials)
    present = trials - missing
    assert abs(wrong / present - 0.05) < 4 * math.sqrt(0.05 * 0.95 / present)
    assert drawn == set(categories)  # each other category can be drawn (mug for the book, book for the mug)


# --------------------------------------------------------------------------- poses


def _line_poses(n=2000, step=0.01):
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = step * np.arange(n)
    poses[:, :3, :3] = Rotation.from_euler("z", np.linspace(0, 90, n)[:, None], degrees=True).as_matrix()
    return poses


def test_pose_jitter_has_the_stated_std():
    poses = _line_poses()
    noise = PoseNoise(translation_sigma=0.01, rotation_sigma_deg=0.5)
    noisy = apply_pose_noise(poses, noise, np.random.default_rng(0))
    n = len(poses)
    dt = noisy[:, :3, 3] - poses[:, :3, 3]
    assert np.allclose(dt.std(axis=0) / 0.01, 1.0, atol=5 / math.sqrt(2 * n))
    dr = Rotation.from_matrix(np.einsum("nji,njk->nik", poses[:, :3, :3], noisy[:, :3, :3])).as_rotvec()
    assert np.allclose(np.degrees(dr).std(axis=0) / 0.5, 1.0, atol=5 / math.sqrt(2 * n))
    # Independent per frame: no correlation between consecutive errors.
    assert abs(np.corrcoef(dt[:-1, 0], dt[1:, 0])[0, 1]) < 5 / math.sqrt(n)
    assert np.array_equal(noisy, apply_pose_noise(poses, noise, np.random.default_rng(0)))
    assert not np.array_equal(noisy, apply_pose_noise(poses, noise, np.random.default_rng(1)))


def test_pose_drift_grows_at_its_rate_per_metre_travelled():
    poses = _line_poses(200, 0.02)  # 3.98 m of travel
    noisy = apply_pose_noise(poses, PoseNoise(drift_per_metre=0.01), np.random.default_rng(3))
    travelled = 0.02 * np.arange(200)
    err = noisy[:, :3, 3] - poses[:, :3, 3]
    assert np.allclose(np.linalg.norm(err, axis=1), 0.01 * travelled, atol=1e-12)
    direction = err[1:] / np.linalg.norm(err[1:], axis=1, keepdims=True)
    assert np.allclose(direction, direction[0])  # one constant direction: a bias, not a walk
    assert np.allclose(noisy[:, :3, :3], poses[:, :3, :3])
    turning = apply_pose_noise(poses, PoseNoise(drift_deg_per_metre=0.5), np.random.default_rng(3))
    angle = np.degrees(Rotation.from_matrix(turning[:, :3, :3] @ np.transpose(poses[:, :3, :3], (0, 2, 1))).magnitude())
    assert np.allclose(angle, 0.5 * travelled, atol=1e-9)
    assert np.allclose(turning[0], poses[0])


def test_scene_reports_noisy_poses_and_keeps_the_truth(tmp_path):
    from prenom_warp.data.scenes import SceneConfig, generate_scene, noise_models, write_cube_diorama
    from prenom_warp.data.shapes import ProceduralShapes

    base = SceneConfig(n_frames=3, width=48, height=36, focal=66.7, cx=23.5, cy=17.5, shape_instances=40, room=False)
    sources = {c: ProceduralShapes(c, 40, seed=0, detail=0.5) for c in ("mug", "book")}
    clean = generate_scene(2, base, categories=["mug", "book"], sources=sources)
    models = noise_models("stereo", "segmenter", "jitter")
    noisy = generate_scene(2, dataclasses.replace(base, **models), categories=["mug", "book"], sources=sources)
    truth = np.stack([f.T_world_camera for f in clean.frames])
    assert np.array_equal(noisy.true_poses, truth) and np.array_equal(clean.true_poses, truth)
    reported = np.stack([f.T_world_camera for f in noisy.frames])
    offsets = np.linalg.norm(reported[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert np.all((offsets > 0) & (offsets < 0.1))
    for a, b in zip(clean.objects, noisy.objects):
        assert np.array_equal(a.T_world_object, b.T_world_object) and np.array_equal(a.size, b.size)
    # Views rendered at the truth: where both have depth, the stereo noise is millimetres.
    both = (clean.frames[0].depth > 0) & (noisy.frames[0].depth > 0)
    assert np.median(np.abs(clean.frames[0].depth[both] - noisy.frames[0].depth[both])) < 0.01
    write_cube_diorama(noisy, tmp_path / "scene")
    meta = json.loads((tmp_path / "scene" / "transforms.json").read_text())
    for k, entry in enumerate(meta["frames"]):
        assert np.allclose(np.array(entry["true_transform_matrix"]) @ np.diag([1.0, -1, -1, 1]), truth[k])
        assert np.allclose(np.array(entry["transform_matrix"]) @ np.diag([1.0, -1, -1, 1]), reported[k])
    # The ideal presets are no models at all: the scene is today's, bit for bit.
    assert noise_models() == dict(noise=None, mask_noise=None, pose_noise=None)
    with pytest.raises(InputValueError, match="structured_light"):
        noise_models("kinect")


def test_scene_cli_and_demo_refuse_unknown_presets(tmp_path):
    from prenom_warp.apps.cli import main as cli
    from prenom_warp.apps.demo import run_demo
    from prenom_warp.data.scenes import main

    with pytest.raises(InputValueError, match="stereo"):
        main([str(tmp_path / "suite"), "--sensor", "lidar", "--frames", "1", "--width", "32", "--height", "24"])
    with pytest.raises(InputValueError, match="segmenter"):
        run_demo(tmp_path / "demo", device="cpu", masks="sam", progress=False)
    assert cli(["demo", "--small", "--device", "cpu", "--out", str(tmp_path / "d"), "--sensor", "lidar"]) != 0
    assert not (tmp_path / "suite").exists() and not (tmp_path / "demo").exists() and not (tmp_path / "d" / "report.md").exists()


def test_wrong_labels_written_to_disk_reach_the_frames_read_back(tmp_path):
    from prenom_warp.data.datasets import open_sequence
    from prenom_warp.data.scenes import SceneConfig, generate_scene, write_cube_diorama
    from prenom_warp.data.shapes import ProceduralShapes

    base = SceneConfig(n_frames=4, width=48, height=36, focal=66.7, cx=23.5, cy=17.5, shape_instances=40, room=False)
    sources = {c: ProceduralShapes(c, 40, seed=0, detail=0.5) for c in ("mug", "book")}
    config = dataclasses.replace(base, mask_noise=MaskNoise(wrong_label_probability=0.5))
    scene = generate_scene(3, config, categories=["mug", "book"], sources=sources)
    assert any(scene.view_labels), "no frame got a wrong label at probability 0.5"
    write_cube_diorama(scene, tmp_path / "scene")
    sequence = open_sequence(tmp_path / "scene", "cube_diorama")
    category = {obj.instance_id: obj.category for obj in scene.objects}
    for k, frame in enumerate(sequence):
        for detection in frame.detections:
            expected = scene.view_labels[k].get(detection.instance_id, category[detection.instance_id])
            assert detection.label == expected
    meta = json.loads((tmp_path / "scene" / "transforms.json").read_text())
    meta["frames"][0]["labels"] = {"one": "mug"}
    (tmp_path / "scene" / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"frames\[0\]\.labels"):
        open_sequence(tmp_path / "scene", "cube_diorama")

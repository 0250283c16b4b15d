"""Reconstruction tasks: the paper's view and camera distribution, seeding, the disk cache."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from prenom_warp.base.errors import DatasetError, InputValueError
from prenom_warp.data.render import SensorNoise
from prenom_warp.data.shapes import ProceduralShapes
from prenom_warp.data.tasks import TaskConfig, iter_tasks, load_task, make_task, save_task, sphere_camera_poses

CONFIG = TaskConfig.small(width=64, height=48, n_train_views=(6, 9), n_test_views=(2, 3))


@pytest.fixture(scope="module")
def source() -> ProceduralShapes:
    # detail 0.6: coarser meshes, faster tests; the properties below do not depend on detail.
    return ProceduralShapes("mug", n_instances=40, seed=0, detail=0.6)


@pytest.fixture(scope="module")
def task(source):
    return make_task(source, source.split("train")[0], seed=11, config=CONFIG)


def test_paper_defaults():
    c = TaskConfig()
    assert (c.width, c.height, c.vertical_fov_deg) == (640, 480, 42.5)
    assert c.n_train_views == (25, 50) and c.n_test_views == (5, 11)
    assert c.radius_factor == (1.1, 2.5) and c.scale_jitter == 0.1
    assert np.isclose(c.intrinsics.fy, 240.0 / np.tan(np.radians(21.25)))
    with pytest.raises(InputValueError):
        TaskConfig(radius_factor=(0.5, 2.0))


def test_view_counts_size_and_frames(task, source):
    assert 6 <= len(task.train_views) <= 9 and 2 <= len(task.test_views) <= 3
    diag = np.linalg.norm(task.size)
    assert 0.9 * source.spec.mean_diagonal <= diag <= 1.1 * source.spec.mean_diagonal
    np.testing.assert_allclose(task.size, task.mesh.extents)
    for view in task.views:
        view.validate()
        assert view.intrinsics == CONFIG.intrinsics
        assert [d.label for d in view.detections] == ["mug"] and view.detections[0].instance_id == 1


def test_cameras_on_the_sphere_shell_looking_at_the_object(task):
    center = task.T_world_object[:3, 3]
    K = task.intrinsics
    for view in task.views:
        T = view.T_world_camera
        dist = np.linalg.norm(T[:3, 3] - center)
        # 1e-9: float64 rounding of the look-at construction.
        assert 1.1 * task.size.max() - 1e-9 <= dist <= 2.5 * task.size.max() + 1e-9
        p = T[:3, :3].T @ (center - T[:3, 3])
        u, v = K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy
        assert abs(u - K.cx) < 1e-6 and abs(v - K.cy) < 1e-6  # the centre projects to the image centre
        assert view.instance_mask.any()


def test_depth_back_projects_onto_the_object(task):
    """Camera-z depth and poses agree with the ground truth: object pixels land in its box."""
    K = task.intrinsics
    R_wo, t_wo = task.T_world_object[:3, :3], task.T_world_object[:3, 3]
    for view in task.views:
        v, u = np.nonzero(view.instance_mask == 1)
        z = view.depth[v, u]
        cam = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=1)
        world = cam @ view.T_world_camera[:3, :3].T + view.T_world_camera[:3, 3]
        local = (world - t_wo) @ R_wo
        # 1e-5 m: float32 ray casting at ~0.3 m.
        assert np.all(np.abs(local) <= task.size / 2 + 1e-5)


def test_sphere_directions_are_uniform():
    center = np.array([0.3, -0.2, 0.1])
    poses = sphere_camera_poses(center, (1.0, 2.0), 4000, np.random.default_rng(0))
    d = poses[:, :3, 3] - center
    r = np.linalg.norm(d, axis=1)
    assert r.min() >= 1.0 and r.max() <= 2.0
    u = d / r[:, None]
    # Uniform on the sphere: zero mean (std of each mean component ~ 1/sqrt(3n) = 0.009),
    # z uniform in [-1, 1] (Archimedes): P(z > 0.5) = 0.25, std 0.007.
    assert np.abs(u.mean(axis=0)).max() < 0.04
    assert abs((u[:, 2] > 0.5).mean() - 0.25) < 0.03
    np.testing.assert_allclose(-np.einsum("nij,nj->ni", poses[:, :3, :3].transpose(0, 2, 1), d)[:, :2], 0.0, atol=1e-9)


def test_seeding(source):
    a = make_task(source, source.split("train")[1], seed=5, config=CONFIG)
    b = make_task(source, source.split("train")[1], seed=5, config=CONFIG)
    c = make_task(source, source.split("train")[1], seed=6, config=CONFIG)
    np.testing.assert_array_equal(a.views[0].depth, b.views[0].depth)
    np.testing.assert_array_equal(a.size, b.size)
    assert not np.array_equal(a.views[0].T_world_camera, c.views[0].T_world_camera)


def test_stage_timings_add_up_and_do_not_change_the_task(source):
    timings: dict = {}
    a = make_task(source, source.split("train")[1], seed=5, config=CONFIG, timings=timings)
    b = make_task(source, source.split("train")[1], seed=5, config=CONFIG)
    assert set(timings) == {"shape", "cameras", "bvh", "raycast", "noise", "frames"}
    assert all(t >= 0 for t in timings.values())
    np.testing.assert_array_equal(a.views[-1].rgb, b.views[-1].rgb)


def test_noise_follows_the_task_seed(source):
    noisy = TaskConfig.small(width=64, height=48, n_train_views=(6, 9), n_test_views=(2, 3), noise=SensorNoise.scannet_like())
    a = make_task(source, source.split("train")[1], seed=5, config=noisy)
    b = make_task(source, source.split("train")[1], seed=5, config=noisy)
    clean = make_task(source, source.split("train")[1], seed=5, config=CONFIG)
    np.testing.assert_array_equal(a.views[0].depth, b.views[0].depth)
    assert not np.array_equal(a.views[0].depth, clean.views[0].depth)
    # Noise and dropout only: every depth left is a clean depth moved by a few mm (0.5 m away: sigma ~1.7 mm).
    kept = a.views[0].depth > 0
    assert np.all(clean.views[0].depth[kept] > 0)
    assert np.abs(a.views[0].depth[kept] - clean.views[0].depth[kept]).max() < 0.05
    for view in a.views:
        view.validate()


def test_iter_tasks_respects_the_split(source):
    test_ids = set(source.split("test"))
    train = list(iter_tasks(source, 4, "train", seed=1, config=CONFIG))
    assert all(t.instance_id not in test_ids for t in train)
    held_out = list(iter_tasks(source, 2, "test", seed=1, config=CONFIG))
    assert all(t.instance_id in test_ids for t in held_out)


def test_cache_round_trip(task, tmp_path: pathlib.Path):
    folder = save_task(task, tmp_path / "t0")
    assert sorted(p.name for p in folder.iterdir()) == ["mesh.ply", "task.json", "views.npz"]
    back = load_task(folder)
    assert (back.category, back.instance_id, back.seed) == (task.category, task.instance_id, task.seed)
    np.testing.assert_array_equal(back.size, task.size)
    np.testing.assert_array_equal(back.T_world_object, task.T_world_object)
    assert len(back.train_views) == len(task.train_views) and len(back.test_views) == len(task.test_views)
    for a, b in zip(task.views, back.views):
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.instance_mask, b.instance_mask)
        np.testing.assert_array_equal(a.T_world_camera, b.T_world_camera)
        assert np.abs(a.rgb - b.rgb).max() <= 0.5 / 255 + 1e-6  # uint8 storage
        assert a.detections == b.detections
    np.testing.assert_allclose(back.mesh.vertices, task.mesh.vertices, atol=1e-6)  # float32 PLY
    assert back.mesh.is_watertight


def test_cache_validation(task, tmp_path: pathlib.Path):
    folder = save_task(task, tmp_path / "t1")
    meta = json.loads((folder / "task.json").read_text())
    with pytest.raises(DatasetError):
        load_task(tmp_path / "missing")
    (folder / "task.json").write_text(json.dumps(dict(meta, version=99)))
    with pytest.raises(DatasetError):
        load_task(folder)
    (folder / "task.json").write_text(json.dumps(dict(meta, n_train_views=meta["n_train_views"] + 1)))
    with pytest.raises(DatasetError):
        load_task(folder)
    (folder / "task.json").write_text(json.dumps(meta))
    arrays = dict(np.load(folder / "views.npz"))
    np.savez(folder / "views.npz", **dict(arrays, depth=arrays["depth"].astype(np.float64)))
    with pytest.raises(DatasetError):
        load_task(folder)
    # Object arrays need pickle, which the loader refuses.
    np.savez(folder / "views.npz", **dict(arrays, rgb=np.array([None], dtype=object)))
    with pytest.raises(DatasetError):
        load_task(folder)
    (folder / "views.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError):
        load_task(folder)


# ---- shape families and leave-one-family-out splits ---------------------------------------------


def test_family_source_ids_carry_the_family_and_do_not_depend_on_the_others():
    from prenom_warp.data.tasks import FamilyShapes

    both = FamilyShapes("mug", ("barrel", "stein"), n_per_family=3, seed=2, detail=0.5)
    assert both.instance_ids == [f"mug_{f}_{i:04d}" for f in ("barrel", "stein") for i in range(3)]
    assert both.family_of("mug_stein_0001") == "stein"
    alone = FamilyShapes("mug", "stein", n_per_family=3, seed=2, detail=0.5)
    np.testing.assert_array_equal(both.mesh("mug_stein_0001").vertices, alone.mesh("mug_stein_0001").vertices)
    assert not np.array_equal(both.mesh("mug_stein_0000").vertices, both.mesh("mug_stein_0001").vertices)
    train, test = both.split("train"), both.split("test")
    assert set(train).isdisjoint(test) and len(train) + len(test) == 6 and len(test) == 1
    for bad in (("barrel", "barrel"), ("teapot",), ()):
        with pytest.raises(InputValueError):
            FamilyShapes("mug", bad)
    with pytest.raises(InputValueError):
        FamilyShapes("mug", "barrel", n_per_family=0)


def test_leave_one_family_out_never_trains_on_the_held_out_family():
    from prenom_warp.data.shapes import FAMILIES
    from prenom_warp.data.tasks import FamilySplit, family_folds, leave_one_family_out
    from prenom_warp.priors.meta_learning import TaskPool

    for category, families in FAMILIES.items():
        folds = family_folds(category)
        assert [f.test_families for f in folds] == [(f,) for f in families]  # each family held out once
        for split in folds:
            assert set(split.train_families) | set(split.test_families) == set(families)
            assert not set(split.train_families) & set(split.test_families)
            train, test = split.sources(n_per_family=4)
            trained_on = {train.family_of(i) for i in train.instance_ids}
            assert trained_on == set(split.train_families) and not trained_on & set(split.test_families)
            assert {test.family_of(i) for i in test.instance_ids} == set(split.test_families)
        assert leave_one_family_out(category).test_families == (families[-1],)  # the default: the last family
    # What meta-learning draws (a task pool over the training split) holds no held-out instance.
    split = leave_one_family_out("book", "open")
    train, _ = split.sources(n_per_family=10)
    pool = TaskPool(train, 40, split="train", seed=3, config=CONFIG)
    assert {train.family_of(instance) for instance, _ in pool.specs} == set(split.train_families)
    with pytest.raises(InputValueError, match="both"):
        FamilySplit("book", ("classic", "open"), ("open",))
    with pytest.raises(InputValueError):
        leave_one_family_out("book", "hardback")

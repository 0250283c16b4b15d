"""The TSDF peer (prenom_warp.evaluation.tsdf_peer): accurate surfaces, masks and depth limit respected, clear errors.

One small rendered scene (a ball and a book on a table, 16 frames of
128x96, exact depth, masks and poses) fused per object with open3d.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from prenom_warp.base.errors import InputTypeError, InputValueError, PrenomError
from prenom_warp.core.metrics import VMAP_MARGIN_FRAC, CropBox, reconstruction_metrics, sample_surface
from prenom_warp.evaluation.tsdf_peer import TSDFConfig, fuse_objects, open3d_available, peer_records

pytest.importorskip("open3d")

VOXEL_CM = 100 * TSDFConfig().voxel_size


@pytest.fixture(scope="module")
def scene():
    from prenom_warp.data.scenes import SceneConfig, generate_scene

    width, height = 128, 96
    config = SceneConfig(n_frames=16, width=width, height=height, focal=SceneConfig.focal * width / 640, cx=(width - 1) / 2,
                         cy=(height - 1) / 2, shape_instances=40)
    return generate_scene(3, config, "cpu", ["ball", "book"])


@pytest.fixture(scope="module")
def fused(scene):
    return fuse_objects(scene.frames)


def _world_mesh(obj):
    mesh = obj.mesh.copy()
    mesh.apply_transform(obj.T_world_object)
    return mesh


def _truth(scene, instance_id):
    return next(o for o in scene.objects if o.instance_id == instance_id)


def _distances_to(points, mesh):
    from scipy.spatial import cKDTree

    return cKDTree(sample_surface(mesh, 200_000, seed=1)).query(points)[0]


def test_one_object_per_instance_with_its_category(scene, fused):
    assert sorted(o.instance_id for o in fused) == sorted(o.instance_id for o in scene.objects)
    for obj in fused:
        truth = _truth(scene, obj.instance_id)
        assert obj.category == truth.category and obj.labels == {truth.category: obj.n_frames}
        assert 2 <= obj.n_frames <= len(scene.frames) and obj.mesh is not None and len(obj.mesh.faces) > 100


def test_fused_surface_is_accurate(scene, fused):
    # Exact depth: the zero crossing is interpolated between voxel centres, well within one voxel
    # (0.3 cm) of the surface; measured 0.12-0.14 cm. A half-pixel error in the projection convention
    # (0.5 px * z / f = 0.5 * 1.5 m / 178 px ~ 4 mm here) measured 0.19-0.27 cm: the mean bound of
    # two thirds of a voxel catches it.
    accuracies = []
    for obj in fused:
        truth = _truth(scene, obj.instance_id)
        crop = CropBox(truth.T_world_object, truth.size, margin_frac=VMAP_MARGIN_FRAC)
        m = reconstruction_metrics(obj.mesh, _world_mesh(truth), n_samples=20_000, seed=0, crop_box=crop, n_emd=None)
        assert m["accuracy_cm"] < VOXEL_CM, (truth.name, m)
        # Completion counts the underside no camera sees (on the table): measured 0.33-0.6 cm, Chamfer
        # 0.24-0.36 cm; a wrong pose or a neighbour's pixels moves a surface by centimetres.
        assert m["chamfer_cm"] < 0.5, (truth.name, m)
        accuracies.append(m["accuracy_cm"])
    assert np.mean(accuracies) < 2 * VOXEL_CM / 3, accuracies


def test_masks_keep_the_table_and_the_other_object_out(scene, fused):
    for obj in fused:
        truth = _truth(scene, obj.instance_id)
        own = _distances_to(obj.mesh.vertices, _world_mesh(truth))
        # Every vertex on its own object: within the truncation band (1.2 cm) of its surface
        # (measured at most 0.73 cm); a fragment of the table or of the neighbour lies farther.
        assert own.max() < TSDFConfig().truncation, own.max()
        other = _truth(scene, next(o.instance_id for o in scene.objects if o.instance_id != obj.instance_id))
        assert _distances_to(obj.mesh.vertices, _world_mesh(other)).min() > 0.03  # the scene keeps >= 3 cm between objects
    # Control: the ball's masks dilated by 4 px (about 3 cm here) fuse a ring of table and background too.
    import cv2

    ball = next(o for o in scene.objects if o.category == "ball")
    kernel = np.ones((9, 9), np.uint8)
    dilated = [dataclasses.replace(f, instance_mask=ball.instance_id * cv2.dilate((f.instance_mask == ball.instance_id).astype(np.uint8), kernel).astype(np.int32))
               for f in scene.frames]
    control = fuse_objects(dilated, instance_ids=[ball.instance_id])
    assert _distances_to(control[0].mesh.vertices, _world_mesh(ball)).max() > 2 * TSDFConfig().truncation


def test_depth_beyond_the_limit_is_not_fused(scene):
    nearest = min(float(f.depth[f.instance_mask > 0].min()) for f in scene.frames if (f.instance_mask > 0).any())
    assert fuse_objects(scene.frames, TSDFConfig(max_depth=0.9 * nearest)) == []
    # Between the nearest and the farthest views: fewer frames fused per object.
    farthest = max(float(f.depth[f.instance_mask > 0].max()) for f in scene.frames if (f.instance_mask > 0).any())
    some = fuse_objects(scene.frames, TSDFConfig(max_depth=0.5 * (nearest + farthest)))
    full = {o.instance_id: o.n_frames for o in fuse_objects(scene.frames)}
    assert some and all(o.n_frames <= full[o.instance_id] for o in some) and sum(o.n_frames for o in some) < sum(full.values())


def test_min_frames_and_instance_filter(scene):
    frame = next(f for f in scene.frames if len(f.detections) == 2)
    one = fuse_objects([frame], TSDFConfig(min_frames=1))
    assert len(one) == 2 and all(o.mesh is not None for o in one)
    # Seen in one frame only: below min_frames = 2, no surface.
    assert all(o.mesh is None for o in fuse_objects([frame], TSDFConfig(min_frames=2)))
    wanted = frame.detections[0].instance_id
    assert [o.instance_id for o in fuse_objects([frame], TSDFConfig(min_frames=1), instance_ids=[wanted])] == [wanted]


def test_records_box_and_evaluation_inputs(scene, fused):
    records, meshes = peer_records(fused)
    assert len(records) == len(meshes) == len(fused)
    for record, mesh in zip(records, meshes):
        truth = _truth(scene, record["id"])
        assert record["category"] == truth.category and record["prior"] is False and mesh is not None
        T = np.asarray(record["T_world_object"])
        # The upright box of the fused surface: the unseen underside and the mask's edge pixels move it
        # by millimetres, not by the centimetres of a wrong object.
        assert np.linalg.norm(T[:3, 3] - truth.T_world_object[:3, 3]) < 0.01
        assert np.allclose(sorted(record["size"]), sorted(truth.size), rtol=0.1, atol=0.005)
    # A meshless object has no record.
    empty = dataclasses.replace(fused[0], mesh=None)
    assert peer_records([empty])[0] == []


def test_missing_open3d_is_a_clear_error(scene, monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # "import open3d" raises ImportError
    assert not open3d_available()
    with pytest.raises(PrenomError, match="open3d"):
        fuse_objects(scene.frames[:1])


@pytest.mark.parametrize("changes", [dict(voxel_size=0.0), dict(trunc_voxels=-1.0), dict(max_depth=float("inf")),
                                     dict(min_frames=0), dict(min_frames=1.5), dict(block_resolution=True)])
def test_config_rejects_bad_values(changes):
    with pytest.raises(InputValueError):
        TSDFConfig(**changes)


def test_bad_inputs(scene):
    with pytest.raises(InputTypeError):
        fuse_objects(scene.frames, config={"voxel_size": 0.003})
    with pytest.raises(InputTypeError):
        fuse_objects([np.zeros((4, 4))])
    with pytest.raises(InputValueError, match="pose"):
        fuse_objects([dataclasses.replace(scene.frames[0], T_world_camera=None)])


def test_eval_peer_tsdf_scores_the_peer_as_a_mapper_run(scene, tmp_path, capsys):
    """`prenom eval RUN --gt SCENE --peer tsdf`: the peer's numbers are those of the same meshes evaluated as a run."""
    from prenom_warp.apps.cli import main
    from prenom_warp.data.scenes import write_cube_diorama
    from prenom_warp.evaluation.tsdf_peer import run_tsdf_peer
    from prenom_warp.mapping.output import write_output

    scene_dir = write_cube_diorama(scene, tmp_path / "scene")
    peer = run_tsdf_peer(scene_dir)
    records = [dict(r, iterations=0, train_seconds=0.0, source_label=r["category"]) for r in peer["records"]]
    write_output(tmp_path / "run", records, peer["meshes"], {"note": "the TSDF peer written as a mapper output folder"})
    assert main(["eval", str(tmp_path / "run"), "--gt", str(scene_dir), "--samples", "5000", "--emd-points", "0", "--peer", "tsdf"]) == 0
    run = json.loads((tmp_path / "run" / "eval.json").read_text())
    fused = json.loads((tmp_path / "run" / "tsdf" / "eval.json").read_text())
    assert fused["peer"] == "tsdf" and fused["scene"]["n_missed"] == 0 and fused["scene"]["n_objects"] == 2
    for key in ("chamfer_cm", "accuracy_cm", "completion_cm"):
        assert fused["scene"][key] == pytest.approx(run["scene"][key], rel=1e-6), key
    assert all((tmp_path / "run" / "tsdf" / o["mesh"]).is_file() for o in fused["objects"])
    assert "TSDF peer (16 frames" in capsys.readouterr().out

"""Every example in examples/ at its tiny size (--small) on the CPU, with sanity checks on what it reports.

The examples run in-process through their ``main(argv)`` (``Example`` for the
gallery), so Warp and torch initialise once. Budgets are the examples' own
--small ones (a smoke run: boxes right, meshes coarse or missing), so the
checks are on association, categories and boxes, and on the mesh metrics
only where a mesh came out.
"""

from __future__ import annotations

import importlib.util
import math
import pathlib
import sys

import cv2
import pytest

from prenom_warp.mapping import read_objects
from prenom_warp.core.metrics import pose_errors

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"

try:  # the dataset fixture writers, shared with test_datasets.py
    from _dataset_fixtures import BOX_SIZE, box_pose, write_scannet
except ImportError:
    from test_datasets import BOX_SIZE, box_pose, write_scannet

pytestmark = [
    pytest.mark.filterwarnings("ignore::prenom_warp.mapping.MapperWarning"),  # 10 iterations: maybe no surface yet
    pytest.mark.filterwarnings("ignore::prenom_warp.data.datasets.DatasetWarning"),  # the fixture's -inf pose
]


def load_example(name: str):
    """Import examples/<name>.py as a module (examples/ is not a package)."""
    sys.path.insert(0, str(EXAMPLES))  # the examples import their _common
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_example_is_tested():
    tested = {"shapes_gallery", "replay_cube_diorama", "replay_scannet", "synthetic_diorama", "map_recording"}
    assert {p.stem for p in EXAMPLES.glob("*.py") if not p.stem.startswith("_")} == tested


def test_shapes_gallery(tmp_path):
    example = load_example("shapes_gallery").Example("cpu", small=True, out_dir=tmp_path)
    sheet, frame = (cv2.imread(str(p)) for p in example.run())
    w, h = example.tile
    assert sheet.shape == (9 * h, example.n_instances * w, 3)  # one row per category
    assert frame.shape == (120, 3 * 160, 3)  # RGB | depth | mask of a quarter-size frame
    assert sheet.std() > 10 and frame.std() > 10  # something was drawn, not a flat image


def test_replay_cube_diorama_maps_the_four_real_objects(cube_diorama_room, tmp_path, capsys):
    out = tmp_path / "room"
    rows = load_example("replay_cube_diorama").main([str(cube_diorama_room), "--small", "--device", "cpu", "--out", str(out)])
    assert {r["category"]: r["source_label"] for r in rows} == {"book": "book", "laptop": "laptop", "mug": "cup", "plant": "bluebell"}
    for row in rows:
        # Rendered depth and the annotations' boxes fused from it: millimetres
        # apart (docs/mapping.md), whatever the small NeRF budget.
        assert row["translation_error_cm"] < 1.5 and row["size_error_pct"] < 5.0, row
    assert len(read_objects(out)) == 4
    table = capsys.readouterr().out
    assert all(f"| {c} |" in table for c in ("book", "laptop", "mug", "plant"))


def test_replay_scannet_on_a_scannet_layout_fixture(tmp_path, capsys):
    scene = tmp_path / "scans" / "scene0000_00"
    write_scannet(scene, n_frames=8)  # four views around one box, repeated; frame 2 has a -inf pose
    out = tmp_path / "map"
    argv = [str(scene), "--small", "--stride", "1", "--device", "cpu", "--out", str(out)]
    (row,) = load_example("replay_scannet").main(argv)
    assert row["category"] == "mug" and row["n_observations"] == 7
    errors = pose_errors(row["T_world_object"], row["size"], box_pose(), BOX_SIZE, "rot4")
    # A box fitted to millimetre depth of a 140x100 crop: a few mm per side
    # (one depth pixel is ~6 mm at 0.7 m); yaw from the cloud within degrees.
    assert errors["translation_error_cm"] < 1.0 and errors["size_error_pct"] < 5.0 and errors["rotation_error_deg"] < 5.0, errors
    assert "| mug |" in capsys.readouterr().out


def test_synthetic_diorama_scores_every_object(tmp_path):
    rows = load_example("synthetic_diorama").main(["--small", "--device", "cpu", "--out", str(tmp_path)])
    assert sorted(r["category"] for r in rows) == ["book", "laptop", "mug", "plant"]
    assert len({r["annotation"] for r in rows}) == 4  # each paired with its own ground truth
    for row in rows:
        # Rendered depth, 8 views: boxes within a couple of cm and 10 % (the
        # plant's leaves are partly seen).
        assert row["translation_error_cm"] < 2.0 and row["size_error_pct"] < 10.0, row
    scored = [r for r in rows if "accuracy_cm" in r]
    assert scored, "no mapped mesh to score"
    for row in scored:
        # A 10-iteration NeRF carries floaters; the mesh must still be about the object, not elsewhere.
        assert math.isfinite(row["accuracy_cm"]) and 0 < row["accuracy_cm"] < 10.0, row
        assert 0.0 <= row["completion_ratio_1cm"] <= 1.0
    assert (tmp_path / "scene" / "transforms.json").exists() and len(read_objects(tmp_path / "map")) == 4


def test_map_recording_tracks_and_maps_a_generated_recording_without_poses(tmp_path):
    result = load_example("map_recording").main(["--small", "--device", "cpu", "--out", str(tmp_path)])
    assert sorted(r["category"] for r in result["records"]) == ["book", "laptop", "mug"]
    tracking = result["tracking"]
    # 12 neighbouring frames of a dense orbit: every one tracked, within a centimetre (docs/mapping.md, "Camera tracking").
    assert tracking["tracked"] == tracking["frames"] == 12 and tracking["lost"] == []
    assert tracking["errors"]["ate"]["rmse_m"] < 0.01

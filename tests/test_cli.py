"""The ``prenom`` CLI as a whole: shared flags, config files, logs, exit codes, render and view.

Each command's own work is tested with it (test_demo, test_evaluation,
test_mapping, test_meta_learning, test_search, ...); here only what every
command shares, and the render/view commands. Configs are exercised with
``--save-config``, which builds the config and exits without running.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from prenom_warp.apps.cli import _command_modules, main
from prenom_warp.apps.commands._common import config_maker

COMMANDS = {m.NAME: m for m in _command_modules()}
# Commands without a config: no --config / --save-config (their module docstrings say why).
NO_CONFIG = {"info", "view", "prior-compress"}
# The arguments each command needs before its config can be built (paths are not opened for that).
REQUIRED = {
    "map": ["some_scene", "--out", "unused_out"],
    "eval": ["some_run", "--gt", "some_scene"],
    "train-prior": ["--category", "mug", "--preset", "cpu"],
    "search-arch": ["--category", "mug", "--preset", "tiny"],
    "demo": ["--small"],
    "render": ["some_mesh.ply"],
}
WITH_CONFIG = sorted(name for name, m in COMMANDS.items() if config_maker(m) is not None)


@pytest.fixture(scope="module")
def box_ply(tmp_path_factory):
    """A 20 x 30 x 10 cm box, not symmetric under a quarter turn."""
    import trimesh

    path = tmp_path_factory.mktemp("mesh") / "box.ply"
    trimesh.creation.box(extents=(0.2, 0.3, 0.1)).export(path)
    return path


def _help(name: str, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_lists_the_shared_flags_and_defaults(name, capsys):
    text = _help(name, capsys)
    flags = ["--device", "--out", "--seed"] + ([] if name in NO_CONFIG else ["--config", "--save-config"])
    for flag in flags:
        assert flag in text, f"prenom {name} --help lacks {flag}"
    assert "(default:" in text  # ArgumentDefaultsHelpFormatter shows the defaults


def test_every_command_but_the_documented_ones_has_a_config():
    assert set(COMMANDS) - set(WITH_CONFIG) == NO_CONFIG


@pytest.mark.parametrize("name", WITH_CONFIG)
def test_config_round_trip_json_and_yaml(name, tmp_path, capsys):
    """save -> load -> save gives the same file, through both formats, and the same typed config."""
    base = [name, *REQUIRED.get(name, [])]
    a, b, c = tmp_path / "a.json", tmp_path / "b.yaml", tmp_path / "c.json"
    assert main([*base, "--save-config", str(a)]) == 0
    assert main([*base, "--config", str(a), "--save-config", str(b)]) == 0
    assert main([*base, "--config", str(b), "--save-config", str(c)]) == 0
    assert json.loads(a.read_text()) == json.loads(c.read_text())
    assert "wrote" in capsys.readouterr().out
    assert not (tmp_path / "unused_out").exists()  # --save-config runs nothing


@pytest.mark.parametrize("name", WITH_CONFIG)
def test_unknown_config_key_exits_2_with_one_line(name, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("bogus_key: 1\n")
    rc = main([name, *REQUIRED.get(name, []), "--config", str(bad), "--save-config", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "Traceback" not in err
    lines = [line for line in err.strip().splitlines() if not line.startswith("Warp")]  # Warp's CUDA notice
    assert len(lines) == 1 and lines[0].startswith(f"prenom {name}: error:") and "bogus_key" in lines[0]
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_bad_device_spelling_is_a_usage_error(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, *REQUIRED.get(name, []), "--device", "gpu0"])
    assert exit_info.value.code == 2
    assert "--device" in capsys.readouterr().err


def test_flags_given_override_the_config_file_and_others_keep_it(tmp_path):
    from prenom_warp.mapping import MapperConfig

    config = tmp_path / "map.json"
    config.write_text(json.dumps({"trainer": {"n_rays": 100}, "mesh_resolution": 48}))
    saved = tmp_path / "saved.json"
    assert main(["map", "scene", "--out", "o", "--config", str(config), "--rays", "64", "--save-config", str(saved)]) == 0
    data = json.loads(saved.read_text())
    assert data["trainer"]["n_rays"] == 64 and data["mesh_resolution"] == 48
    # A flag left at its default does not undo the file: --mesh-resolution's default is 128.
    assert MapperConfig().mesh_resolution == 128


def test_render_writes_pngs_of_the_requested_size(box_ply, tmp_path, capsys):
    import cv2

    out = tmp_path / "renders"
    argv = ["render", str(box_ply), "--out", str(out), "--views", "2", "--resolution", "48x32",
            "--mode", "color", "depth", "normal", "--device", "cpu"]
    assert main(argv) == 0
    views = json.loads((out / "views.json").read_text())
    assert len(views["files"]) == 6 and len(views["T_world_camera"]) == 2
    images = {}
    for name in views["files"]:
        image = cv2.imread(str(out / name))
        assert image.shape == (32, 48, 3)
        foreground = ~(image == 255).all(axis=-1)  # the background is white
        # The box fills the middle of the view (the camera frames its bounding sphere).
        assert 0.1 < foreground.mean() < 0.9 and foreground[16, 24]
        images[name] = image
    # Two views 180 degrees apart: a box looks the same in camera-frame normals (central symmetry),
    # but the sun lights the faces seen from one side differently from the opposite ones.
    assert np.array_equal(images["box_view00_normal.png"], images["box_view01_normal.png"])
    assert not np.array_equal(images["box_view00_color.png"], images["box_view01_color.png"])
    # A normal map: a box shows at most 3 faces, so at most 3 distinct colours (antialiasing-free ray casting).
    normal = images["box_view00_normal.png"].reshape(-1, 3)
    assert len({tuple(c) for c in normal if not (c == 255).all()}) <= 3
    assert "wrote" in capsys.readouterr().out


def test_render_a_mapper_output_folder(box_ply, tmp_path):
    import trimesh

    from prenom_warp.mapping.output import write_output

    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 0.5)  # the mesh is in the world frame; the camera must find it there
    mesh = trimesh.load(box_ply, force="mesh")
    mesh.apply_transform(T)
    record = dict(id=1, category="book", T_world_object=T, size=np.array([0.2, 0.3, 0.1]), n_observations=5,
                  iterations=10, train_seconds=1.0, source_label="book")
    write_output(tmp_path / "map", [record], [mesh], {"argv": []})
    out = tmp_path / "renders"
    assert main(["render", str(tmp_path / "map"), "--out", str(out), "--resolution", "40"]) == 0
    import cv2

    image = cv2.imread(str(out / "map_view00_color.png"))
    assert image.shape == (40, 40, 3) and (~(image == 255).all(axis=-1))[20, 20]


def test_render_refuses_what_it_cannot_read(tmp_path, capsys):
    text = tmp_path / "notes.txt"
    text.write_text("not a mesh")
    assert main(["render", str(text), "--out", str(tmp_path / "r")]) == 2
    assert main(["render", str(tmp_path / "missing.ply"), "--out", str(tmp_path / "r")]) == 2
    assert main(["render", str(text), "--resolution", "big", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not a mesh file" in err and "no such file" in err and "--resolution" in err and "Traceback" not in err


def test_view_without_a_display_exits_2_suggesting_render(box_ply, monkeypatch, capsys):
    from prenom_warp.apps.commands import view

    # No display server accepts a connection (a desktop running the tests must not open a window).
    monkeypatch.setattr(view, "_display_connects", lambda *args: False)
    monkeypatch.setattr(sys, "platform", "linux")
    had_open3d = "open3d" in sys.modules
    assert main(["view", str(box_ply)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("prenom view: error: no display") and "prenom render" in err[-1]
    assert had_open3d or "open3d" not in sys.modules  # no window, no open3d import


def test_display_probe_is_false_without_a_loadable_client_library():
    from prenom_warp.apps.commands import view

    assert view._display_connects(("libprenom-no-such-library.so.0",), "XOpenDisplay", "XCloseDisplay") is False


def test_log_holds_command_device_output_and_exit(box_ply, tmp_path):
    out = tmp_path / "renders"
    assert main(["render", str(box_ply), "--out", str(out), "--resolution", "16", "--seed", "3"]) == 0
    log = (out / "prenom.log").read_text().splitlines()
    assert log[0].startswith("# prenom render") and "--seed 3" in log[0]
    assert log[1].startswith("# prenom_warp ") and any(line.startswith("# device auto -> cpu") for line in log)
    assert any("wrote" in line for line in log) and log[-1].startswith("# exit 0,")
    saved = json.loads((out / "config.json").read_text())
    assert saved["width"] == 16 and saved["height"] == 16  # the effective config, reloadable with --config


def test_log_records_a_user_error(tmp_path):
    out = tmp_path / "renders"
    assert main(["render", str(tmp_path / "missing.ply"), "--out", str(out)]) == 2
    log = (out / "prenom.log").read_text()
    assert "prenom render: error:" in log and log.rstrip().splitlines()[-1].startswith("# exit 2,")


def test_internal_error_exits_1_with_a_traceback_and_one_closing_line(box_ply, tmp_path, monkeypatch, capsys):
    import prenom_warp.evaluation.images

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(prenom_warp.evaluation.images, "render_views", broken)
    out = tmp_path / "renders"
    assert main(["render", str(box_ply), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1] == "prenom render: internal error: RuntimeError: a bug"
    log = (out / "prenom.log").read_text()
    assert "Traceback" in log and log.rstrip().splitlines()[-1].startswith("# exit 1,")


def test_info_writes_json_and_log(tmp_path, capsys):
    assert main(["info", "--out", str(tmp_path / "info"), "--device", "cpu"]) == 0
    info = json.loads((tmp_path / "info" / "info.json").read_text())
    assert info["device"] == "cpu" and "warp" in info
    assert (tmp_path / "info" / "prenom.log").read_text().rstrip().splitlines()[-1].startswith("# exit 0,")
    assert json.loads(capsys.readouterr().out) == info


def test_log_keeps_a_progress_bars_last_state(tmp_path):
    """tqdm redraws its line with carriage returns: the log keeps the final state, not every redraw."""
    from tqdm import tqdm

    from prenom_warp.apps.commands._common import RunLog

    with RunLog(tmp_path, ["prenom", "test"]):
        for _ in tqdm(range(50), desc="steps", file=sys.stderr, mininterval=0):
            pass
        print("done")
    lines = (tmp_path / "prenom.log").read_text().splitlines()
    bars = [line for line in lines if line.startswith("steps")]
    assert len(bars) == 1 and "50/50" in bars[0] and "\r" not in bars[0]
    assert "done" in lines


def test_unavailable_cuda_is_a_user_error(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("CUDA is present here")
    assert main(["render", "x.ply", "--device", "cuda:0", "--save-config", "/dev/null"]) == 0  # config needs no device
    assert main(["info", "--device", "cuda"]) == 2
    assert "no CUDA device" in capsys.readouterr().err


def test_a_second_run_appends_to_the_log(box_ply, tmp_path):
    out = tmp_path / "renders"
    for views in ("1", "2"):
        assert main(["render", str(box_ply), "--out", str(out), "--resolution", "16", "--views", views]) == 0
    log = (out / "prenom.log").read_text()
    assert log.count("# prenom render") == 2 and log.count("# exit 0,") == 2
    assert json.loads((out / "config.json").read_text())["n_views"] == 2  # the latest run's config


@pytest.mark.parametrize("argv", [
    ["map", "{missing}", "--out", "{tmp}/map", "--device", "cpu"],
    ["eval", "{missing}", "--gt", "{missing}"],
    ["render", "{missing}", "--out", "{tmp}/r"],
    ["view", "{missing}"],
], ids=lambda argv: argv[0])
def test_a_missing_input_exits_2_with_one_line(argv, tmp_path, capsys):
    argv = [a.format(missing=tmp_path / "nothing_here", tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("Warp")]
    assert len(err) == 1 and err[0].startswith(f"prenom {argv[0]}: error:") and "nothing_here" in err[0]
    assert not (tmp_path / "nothing_here").exists()  # no log folder made where the input should be


def test_building_the_parser_imports_neither_open3d_nor_warp():
    """``prenom --help`` stays fast: command modules import their heavy dependencies inside run()."""
    import subprocess

    code = ("import sys; from prenom_warp.apps.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('open3d', 'warp', 'torch') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    loaded = json.loads(result.stdout.strip().replace("'", '"'))
    assert "open3d" not in loaded and "warp" not in loaded


def test_render_a_scene_folder_draws_its_ground_truth_objects(cube_diorama_room, tmp_path):
    """The real room's annotations have no meshes: their boxes are drawn, all four in view."""
    import cv2

    out = tmp_path / "renders"
    assert main(["render", str(cube_diorama_room), "--out", str(out), "--resolution", "64x48", "--mode", "normal"]) == 0
    assert json.loads((out / "views.json").read_text())["objects"] == 4
    image = cv2.imread(str(out / "room_view00_normal.png"))
    foreground = ~(image == 255).all(axis=-1)
    # The orbit frames the bounding sphere of all objects: nothing touches the image border.
    assert foreground.any() and not (foreground[0].any() or foreground[-1].any() or foreground[:, 0].any() or foreground[:, -1].any())

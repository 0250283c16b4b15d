"""``prenom bench-recon --small`` on the CPU: Table I and Table IV files, rows, columns and numbers.

One tiny scene (a mug, whose category gets a tiny untrained prior written
here, and a book, whose category has none), one seed, a few iterations:
both the with-prior path (canonicalisation, prior field and grid) and the
no-prior fallback run, with the online mapper (the default, as ``prenom
map``) and the TSDF peer (open3d). Without open3d the peer is left out
(tested without a run) and the mapper's ICP falls back to numpy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import sys

import pytest

from prenom_warp.evaluation.bench_recon import ABLATION_ROWS, MAPPER_METHODS, SMALL, BenchReconConfig, TABLE_I_METHODS
from prenom_warp.base.errors import InputTypeError, InputValueError, PrenomError

ITERATIONS = 30
SEEDS = 1  # the spread over seeds is tested on known rows below (each seed costs a full run)
# Plausibility bound on Chamfer distances (cm) of the 10-30 cm objects: a unit
# or frame mistake moves a surface by the object's size or more (and an empty
# crop box is a failure, not a number); a 30-iteration NeRF lands at ~1 cm.
MAX_CD_CM = 3.0


def _tiny_prior(folder):
    from prenom_warp.core.field import NeRFArchitecture, ObjectField
    from prenom_warp.core.mesh import field_density_grid
    from prenom_warp.priors import build_prior, save_prior

    # Untrained and of a non-default architecture: every component differs from the baseline.
    arch = NeRFArchitecture(n_levels=4, log2_hashmap_size=10, base_resolution=4, n_neurons=16, learning_rate=3e-2)
    field = ObjectField(arch, seed=3)
    threshold = float(field_density_grid(field, 16).median())  # an untrained field's density crosses its median
    return save_prior(build_prior(field, "mug", grid_resolution=16, threshold=threshold), folder / "mug.safetensors")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from prenom_warp.evaluation.bench_recon import _scene_config
    from prenom_warp.apps.cli import main
    from prenom_warp.data.scenes import generate_scene, write_cube_diorama

    root = tmp_path_factory.mktemp("bench_recon")
    _tiny_prior(root / "priors")
    write_cube_diorama(generate_scene(5, _scene_config(SMALL), "cpu", ["mug", "book"]), root / "suite" / "s0")
    out = root / "out"
    argv = ["bench-recon", "--small", "--device", "cpu", "--out", str(out), "--priors", str(root / "priors"),
            "--suite", str(root / "suite"), "--scenes", "s0", "--seeds", str(SEEDS), "--iterations", str(ITERATIONS)]
    stdout = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(stdout):
        # Only the tiny mug prior: the shipped collection (which has a book prior) is not searched, so
        # the book takes the no-prior path whatever the package ships.
        from prenom_warp.priors import collection

        patch.setattr(collection, "DATA_DIR", root / "no_shipped_priors")
        patch.delenv("PRENOM_PRIOR_PATH", raising=False)
        assert main(argv) == 0
    return out, stdout.getvalue()


def _load(out, name):
    return json.loads((out / name).read_text())


def _check_stats(stats, where, runs=SEEDS):
    """Every metric: finite means in range, no spread from one run."""
    for key in ("chamfer_cm", "accuracy_cm", "completion_cm"):
        mean, std = stats[key]["mean"], stats[key]["std"]
        assert mean is not None and math.isfinite(mean) and 0.0 < mean < MAX_CD_CM, (where, key, mean)
        assert (std is None) == (runs == 1) and stats[key]["n"] == runs, (where, key, std)
    for key in ("completion_ratio_0.4cm", "completion_ratio_1cm"):
        assert 0.0 <= stats[key]["mean"] <= 1.0, (where, key)
    # A completion ratio can only grow with the threshold.
    assert stats["completion_ratio_1cm"]["mean"] >= stats["completion_ratio_0.4cm"]["mean"]
    # CD is the mean of accuracy and completion per object, hence of their means too.
    assert stats["chamfer_cm"]["mean"] == pytest.approx(0.5 * (stats["accuracy_cm"]["mean"] + stats["completion_cm"]["mean"]))


def test_writes_both_tables_and_a_summary(bench):
    out, stdout = bench
    # The tables, and the CLI's log and effective config; no suite (--suite gave one).
    assert {p.name for p in out.iterdir()} == {"table_i.json", "table_i.md", "table_iv.json", "table_iv.md", "prenom.log", "config.json"}
    assert "Table I (online mapper)" in stdout and "Table IV" in stdout and "prenom vs prior_free CD" in stdout
    assert "prenom vs tsdf CD" in stdout
    for name in ("table_i.json", "table_iv.json"):
        doc = _load(out, name)
        assert doc["budget"] == {"iterations": ITERATIONS, "seconds": None, "n_rays": SMALL.n_rays}
        assert doc["seeds"] == list(range(SEEDS)) and doc["device"].startswith("cpu") and doc["commit"]
        assert doc["wall_seconds"] > 0 and doc["config"]["scenes"] == ["s0"]
        assert doc["noise"] is None  # a given suite: its errors are whatever it was written with
        assert doc["config"]["mapper"] == "online"


def test_table_i_rows_columns_and_numbers(bench):
    out, _ = bench
    doc = _load(out, "table_i.json")
    assert list(doc["methods"]) == list(TABLE_I_METHODS) == ["prenom", "prior_free", "tsdf"]
    assert len(doc["runs"]) == 1 * SEEDS * 2 + 1  # scenes x seeds x mapper methods, and the peer once per scene
    for method, entry in doc["methods"].items():
        runs = SEEDS if method in MAPPER_METHODS else 1
        assert list(entry["per_scene"]) == ["s0"] and entry["runs_per_scene"] == runs
        for where, stats in (("s0", entry["per_scene"]["s0"]), ("average", entry["average_per_object"])):
            assert stats["n_objects"] == 2 * runs and stats["n_failed"] == 0 and stats["n_missed"] == 0, (method, where)
            _check_stats(stats, (method, where), runs)
    # The prior is used only by prenom, and only for the category that has one.
    for run in doc["runs"]:
        used = {o["category"]: o["prior"] for o in run["objects"]}
        assert used == ({"mug": True, "book": False} if run["method"] == "prenom" else {"mug": False, "book": False})
    # The peer: fused once, evaluated as the mapper's objects; the ratios are of the averages.
    tsdf = doc["methods"]["tsdf"]["average_per_object"]
    for method in MAPPER_METHODS:
        ratio = doc["versus_tsdf"][method]["chamfer_cm"]
        assert ratio == pytest.approx(doc["methods"][method]["average_per_object"]["chamfer_cm"]["mean"] / tsdf["chamfer_cm"]["mean"])
    assert doc["tsdf_config"]["voxel_size"] == SMALL.tsdf_voxel_size == 0.003
    # The online runs are prenom map's: the command lines are recorded.
    assert doc["mapper"] == "online" and doc["map_commands"]["prior_free"].endswith("--no-priors")
    assert all(not c["offline"] for c in doc["mapper_configs"].values())
    assert doc["priors"]["mug"]["prior"] and not doc["priors"]["mug"]["default_architecture"] and not doc["priors"]["book"]["prior"]
    assert math.isfinite(doc["chamfer_change_pct"])
    assert any("book" in note for note in doc["notes"])  # the mapper's no-prior warning is recorded
    md = (out / "table_i.md").read_text()
    assert "| Method | S0 (2 obj.) CD | S0 (2 obj.) CR | Average/obj. CD | Average/obj. CR | Time (s) |" in md
    # paper layout, per scene, average
    assert md.count("| prenom |") == 3 and md.count("| prior_free |") == 3 and md.count("| tsdf |") == 3
    assert "| S0 | tsdf | 2 / 2 |" in md and f"| S0 | prenom | {2 * SEEDS} / {2 * SEEDS} |" in md
    assert "Online mapper as `prenom map` runs it by default" in md and "`prenom` against `tsdf`" in md
    for label in ("CD (cm)", "acc. (cm)", "comp. (cm)", "CR < 0.4 cm", "CR < 1 cm", "matched / truth"):
        assert label in md


def test_table_iv_rows_columns_and_numbers(bench):
    out, _ = bench
    doc = _load(out, "table_iv.json")
    assert list(doc["rows"]) == [r.name for r in ABLATION_ROWS]
    for name, row in doc["rows"].items():
        assert row["n_objects"] == 2 * SEEDS and row["n_failed"] == 0, name
        _check_stats(row, name)
    assert doc["rows"]["baseline"]["chamfer_change_pct"] == 0.0
    # The prior's architecture is much smaller than the default one.
    assert doc["rows"]["architecture"]["parameters_mb_fp32"] < doc["rows"]["baseline"]["parameters_mb_fp32"]
    by = {(o["object"].split("_")[0], o["seed"], o["row"]): o for o in doc["objects"]}
    for seed in range(SEEDS):
        # No prior: every row is the baseline's result, trained once.
        assert all(by["book", seed, r.name]["same_as_earlier_row"] for r in ABLATION_ROWS[1:])
        assert {by["book", seed, r.name]["chamfer_cm"] for r in ABLATION_ROWS} == {by["book", seed, "baseline"]["chamfer_cm"]}
        # With the prior: four distinct trainings of the same budget.
        assert not any(by["mug", seed, r.name]["same_as_earlier_row"] for r in ABLATION_ROWS)
        assert all(by["mug", seed, r.name]["iterations"] == ITERATIONS for r in ABLATION_ROWS)
    assert any(n.startswith("book: no prior") for n in doc["notes"])
    md = (out / "table_iv.md").read_text()
    for row in ABLATION_ROWS:
        assert f"| {row.label} |" in md
    assert "| book | no prior: rows = baseline |" in md and "| mug | yes |" in md
    assert "| row | AO | ML | PS | CD (cm) |" in md


def test_spread_over_seeds_of_known_rows():
    from prenom_warp.evaluation.bench_recon import _over_seeds

    def row(seed, cd, cr=0.5):
        return {"seed": seed, "chamfer_cm": cd, "accuracy_cm": cd, "completion_cm": cd,
                "completion_ratio_0.4cm": cr, "completion_ratio_1cm": cr}

    failed = dict(row(1, None), accuracy_cm=None, completion_cm=None, **{"completion_ratio_0.4cm": None, "completion_ratio_1cm": None})
    # Seed 0: objects at 1 and 3 cm (mean 2); seed 1: 4 cm and a failure (mean 4, over the object with a surface).
    stats = _over_seeds([row(0, 1.0), row(0, 3.0), row(1, 4.0), failed], [0, 1])
    assert stats["chamfer_cm"]["mean"] == pytest.approx(3.0) and stats["chamfer_cm"]["n"] == 2
    assert stats["chamfer_cm"]["std"] == pytest.approx(2.0 ** 0.5)  # sample std (ddof 1) of 2 and 4
    assert stats["completion_ratio_0.4cm"]["std"] == 0.0
    assert (stats["n_objects"], stats["n_failed"]) == (4, 1)
    # A seed with no surface at all leaves the mean to the others.
    assert _over_seeds([row(0, 2.0), failed], [0, 1])["chamfer_cm"] == {"mean": 2.0, "std": None, "n": 1}


# ---- configuration ------------------------------------------------------------------------------


def test_config_round_trip():
    for config in (BenchReconConfig(), SMALL, BenchReconConfig(scenes=["s1", "s3"], iterations=None, seconds=2.0, suite_dir="x")):
        assert BenchReconConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert BenchReconConfig(seed=4, n_seeds=3).seeds == [4, 5, 6]


@pytest.mark.parametrize(
    "changes, error",
    [
        ({"colour": 1}, InputValueError),  # unknown key
        ({"scenes": ["s6"]}, InputValueError),
        ({"scenes": ["s0", "s0"]}, InputValueError),
        ({"scenes": "s0"}, InputTypeError),
        ({"tables": ["v"]}, InputValueError),
        ({"n_seeds": 0}, InputValueError),
        ({"iterations": None, "seconds": None}, InputValueError),
        ({"seconds": -1.0}, InputValueError),
        ({"iterations": 2.5}, InputValueError),
        ({"width": 4}, InputValueError),
        ({"icp_backend": "pcl"}, InputValueError),
        ({"mapper": "batch"}, InputValueError),
        ({"tsdf": "yes"}, InputValueError),
        ({"tsdf_voxel_size": 0.0}, InputValueError),
        ({"sensor": "kinect"}, InputValueError),
        ({"poses": "ideal"}, InputValueError),  # the pose presets are exact, jitter, drift
        ({"suite_dir": "x", "masks": "segmenter"}, InputValueError),  # a given suite is used as written
    ],
)
def test_config_rejects_bad_values(changes, error):
    with pytest.raises(error):
        BenchReconConfig.from_dict(dict(SMALL.to_dict(), **changes))


def test_command_line_precedence(tmp_path):
    import argparse

    from prenom_warp.apps.commands import bench_recon as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    path = tmp_path / "bench.yaml"
    path.write_text("iterations: 7\nscenes: [s2]\nmax_views: 5\n")
    config = command.make_config(parser.parse_args(["--small", "--config", str(path), "--seconds", "1.5", "--width", "128",
                                                    "--scenes", "s1,s4"]))
    # Preset, then the file, then the flags; a budget flag replaces the whole budget.
    assert (config.scenes, config.max_views, config.n_frames, config.height) == (("s1", "s4"), 5, SMALL.n_frames, SMALL.height)
    assert (config.iterations, config.seconds, config.width) == (None, 1.5, 128)


def test_save_config_reloads_to_the_same_config(tmp_path):
    from prenom_warp.apps.cli import main
    from prenom_warp.base.configs import config_from_dict

    saved = tmp_path / "bench.yaml"
    assert main(["bench-recon", "--small", "--seeds", "3", "--tables", "iv", "--save-config", str(saved)]) == 0
    import yaml

    config = config_from_dict(BenchReconConfig, yaml.safe_load(saved.read_text()))
    assert config == BenchReconConfig.from_dict(dict(SMALL.to_dict(), n_seeds=3, tables=["iv"]))


@pytest.mark.parametrize(
    "extra, text",
    [
        (["--scenes", "s0,s7"], "scenes"),
        (["--seeds", "0"], "n_seeds"),
        (["--tables", "ii"], "tables"),
        (["--config", "{missing}"], "No such file"),
        (["--config", "{bad_json}"], "cannot parse the config"),
        (["--config", "{unknown_key}"], "unknown keys"),
        (["--suite", "{missing}"], "no scene s0"),
    ],
)
def test_command_line_errors_exit_2(tmp_path, capsys, extra, text):
    from prenom_warp.apps.cli import main

    files = {"missing": tmp_path / "missing", "bad_json": tmp_path / "bad.json", "unknown_key": tmp_path / "unknown.json"}
    files["bad_json"].write_text("{not json")
    files["unknown_key"].write_text('{"frames": 3}')
    extra = [arg.format(**files) for arg in extra]
    assert main(["bench-recon", "--small", "--device", "cpu", "--out", str(tmp_path / "out")] + extra) == 2
    assert text in capsys.readouterr().err


# ---- the mapper mode, the noise presets, the peer without open3d -----------------------------------


@pytest.mark.parametrize("method", MAPPER_METHODS)
@pytest.mark.parametrize("budget", [dict(iterations=30), dict(iterations=None, seconds=1.5)])
def test_online_mapper_config_is_prenom_maps(tmp_path, method, budget):
    """The online run's MapperConfig equals the one `prenom map` builds from the recorded command line."""
    from prenom_warp.apps.cli import main
    from prenom_warp.evaluation.bench_recon import map_command, mapper_config

    config = dataclasses.replace(SMALL, **budget)
    priors = (str(tmp_path / "priors"),)
    saved = tmp_path / "map.json"
    argv = ["map", str(tmp_path / "scene"), "--out", str(tmp_path / "out")] + map_command(config, method, 7, "cpu", priors)
    assert main(argv + ["--save-config", str(saved)]) == 0  # prenom map's own parser and config; nothing runs
    ours = mapper_config(config, method, 7, "cpu", priors)
    assert json.loads(json.dumps(ours.to_dict())) == json.loads(saved.read_text())
    assert not ours.offline and ours.use_priors == (method == "prenom")


def test_offline_mode_and_its_flag():
    import argparse

    from prenom_warp.apps.commands import bench_recon as command
    from prenom_warp.evaluation.bench_recon import mapper_config
    from prenom_warp.mapping import MapperConfig

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    config = command.make_config(parser.parse_args(["--small", "--mapper", "offline", "--sensor", "stereo", "--masks", "segmenter",
                                                    "--poses", "jitter", "--tsdf", "off", "--tsdf-voxel", "0.004"]))
    assert (config.mapper, config.noise, config.tsdf, config.tsdf_voxel_size) == (
        "offline", {"sensor": "stereo", "masks": "segmenter", "poses": "jitter"}, "off", 0.004)
    for method, sampling in (("prenom", "cdf"), ("prior_free", "uniform")):
        offline = mapper_config(config, method, 3, "cpu")
        assert offline.offline and offline.trainer.sampling == sampling and offline.trainer.seed == 3
        assert offline.canonicalisation.icp_backend == "numpy"  # offline numbers do not depend on open3d
    online = mapper_config(dataclasses.replace(config, mapper="online"), "prenom", 3, "cpu")
    assert online.canonicalisation == MapperConfig().canonicalisation and online.frame_iterations == MapperConfig().frame_iterations
    assert dataclasses.replace(SMALL).mapper == BenchReconConfig().mapper == "online"


def test_noise_presets_reach_the_generated_scenes():
    from prenom_warp.data.sensors import MaskNoise, PoseNoise, SensorNoise
    from prenom_warp.evaluation.bench_recon import _scene_config

    clean = _scene_config(SMALL)
    assert clean.noise is None and clean.mask_noise is None and clean.pose_noise is None
    noisy = _scene_config(dataclasses.replace(SMALL, sensor="structured_light", masks="segmenter", poses="drift"))
    assert noisy.noise == SensorNoise.preset("structured_light") and noisy.mask_noise == MaskNoise.preset("segmenter")
    assert noisy.pose_noise == PoseNoise.preset("drift")
    # Only the errors change: the same cameras and suite.
    assert dataclasses.replace(noisy, noise=None, mask_noise=None, pose_noise=None) == clean


def test_tsdf_without_open3d(tmp_path, monkeypatch):
    from prenom_warp.evaluation.bench_recon import run_bench_recon, table_i_methods

    monkeypatch.setitem(sys.modules, "open3d", None)  # "import open3d" raises ImportError
    assert table_i_methods(SMALL) == list(MAPPER_METHODS)  # auto: left out (a note says so)
    assert table_i_methods(dataclasses.replace(SMALL, tsdf="off")) == list(MAPPER_METHODS)
    assert table_i_methods(dataclasses.replace(SMALL, tsdf="on"))[-1] == "tsdf"
    # on: refused before any scene is generated or mapped.
    with pytest.raises(PrenomError, match="open3d"):
        run_bench_recon(tmp_path / "out", dataclasses.replace(SMALL, tsdf="on", tables=("i",)), device="cpu", progress=False)
    assert not (tmp_path / "out" / "suite").exists()


def test_noise_flags_with_a_given_suite_exit_2(tmp_path, capsys):
    from prenom_warp.apps.cli import main

    assert main(["bench-recon", "--small", "--device", "cpu", "--out", str(tmp_path / "out"), "--suite", str(tmp_path),
                 "--sensor", "stereo"]) == 2
    assert "apply to a generated suite" in capsys.readouterr().err

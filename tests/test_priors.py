"""Prior artefacts and the prior file: build, save/load bit-identical, validation, lookup order.

Fields here are untrained (tiny architecture): their density is exp of a small
random output around 1, so a threshold at the grid's median always crosses
a (noisy) surface -- enough to exercise the artefacts and the file format.
"""

from __future__ import annotations

import json
import os
import pathlib
import struct
import subprocess
import sys

import numpy as np
import pytest
import torch

from prenom_warp.base.checkpoint import read_archive, write_archive
from prenom_warp.base.errors import InputValueError, PriorFileError
from prenom_warp.core.field import NeRFArchitecture, ObjectField
from prenom_warp.core.mesh import field_density_grid
from prenom_warp.priors import (
    PRIOR_FORMAT,
    PRIOR_FORMAT_VERSION,
    CategoryPrior,
    available_priors,
    build_prior,
    compress_prior,
    contact_sheet,
    find_prior,
    load_prior,
    parameter_counts,
    plot_curves,
    rebuild_prior_mesh,
    save_prior,
)
from prenom_warp.priors import collection
from prenom_warp.priors.prior import canonical_frame_of
from prenom_warp.priors.quantise import N_CODES, dequantise_table, quantise_table

TINY = NeRFArchitecture(
    n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4, per_level_scale=2.0,
    n_neurons=16, n_hidden_layers=1,
)
R = 16  # a small prior grid keeps files and marching cubes tiny (the default is 64)


def _field(seed: int = 3) -> ObjectField:
    return ObjectField(TINY, seed=seed)


def _median_threshold(field: ObjectField) -> float:
    return float(field_density_grid(field, R).median())


def _prior(category: str = "mug", seed: int = 3, table_dtype: str = "float32", marker: str = "") -> CategoryPrior:
    field = _field(seed)
    return build_prior(field, category, grid_resolution=R, threshold=_median_threshold(field), table_dtype=table_dtype,
                       training={"note": "test", "values": [1.5, 2]}, provenance={"marker": marker, "seed": seed})


@pytest.fixture(scope="module")
def prior() -> CategoryPrior:
    return _prior()


@pytest.fixture
def prior_file(prior, tmp_path) -> pathlib.Path:
    return save_prior(prior, tmp_path / "mug.safetensors")


# ---- artefacts ------------------------------------------------------------------------------------


def test_parameter_counts_match_the_field():
    for arch in (TINY, NeRFArchitecture(), NeRFArchitecture(log2_hashmap_size=14, per_level_scale=1.37, n_neurons=32, n_hidden_layers=2)):
        field = ObjectField(arch)
        n_table, n_mlp = parameter_counts(arch)
        assert n_table == field.encoding.params.numel()
        assert n_table + n_mlp == field.n_parameters


def test_build_prior_artefacts(prior):
    field = _field()
    assert torch.equal(prior.parameters, field.flat_parameters())
    # F_k is the prior network's density grid, exactly (same function, same parameters).
    np.testing.assert_array_equal(prior.density_grid, field_density_grid(prior.make_field(), R).numpy())
    assert prior.density_grid.shape == (R, R, R) and prior.density_grid.dtype == np.float32
    assert prior.mesh_vertices.dtype == np.float32 and prior.mesh_faces.dtype == np.int32
    assert len(prior.mesh_faces) > 0
    assert prior.mesh_vertices.min() >= 0.0 and prior.mesh_vertices.max() <= 1.0
    assert prior.symmetric is False and "+z up" in prior.canonical_frame and "handle" in prior.canonical_frame
    assert canonical_frame_of("ball")[1] is True
    assert prior.training["mesh_threshold"] == pytest.approx(_median_threshold(field))
    mesh = prior.mesh()
    np.testing.assert_array_equal(np.asarray(mesh.vertices, np.float32), prior.mesh_vertices)
    size = np.array([0.12, 0.09, 0.1])
    # Object frame: (x_n - 1/2) * size, so the mesh fits in the box.
    assert np.all(np.abs(prior.mesh(size=size).vertices) <= size / 2 + 1e-7)


def test_build_prior_needs_a_surface():
    with pytest.raises(InputValueError, match="never crosses"):
        build_prior(_field(), "mug", grid_resolution=R, threshold=100.0)


def _slab_prior(close_box_faces: bool) -> CategoryPrior:
    """A "book" whose grid is dense in all of its box but a thin layer at the top (a slab filling its box),
    with the mesh build_prior would make of that grid."""
    import dataclasses

    from prenom_warp.core.mesh import mesh_density_grid

    z = np.linspace(0.0, 1.0, R)[None, None, :]
    grid = np.broadcast_to(np.where(z < 0.8, 10.0, 0.0), (R, R, R)).astype(np.float32).copy()
    vertices, faces = mesh_density_grid(grid, 2.0, close_box_faces=close_box_faces)
    return dataclasses.replace(
        _prior("book"), density_grid=grid, mesh_vertices=vertices.astype(np.float32), mesh_faces=faces.astype(np.int32),
        training={"mesh_threshold": 2.0, "mesh_close_box_faces": close_box_faces}, provenance={"marker": "old"},
    )


def test_prior_mesh_is_closed_at_the_box_faces_by_default(prior):
    """M_k is marching cubes on F_k closed at the box's faces unless asked otherwise (session 11)."""
    from prenom_warp.core.mesh import mesh_density_grid

    assert prior.training["mesh_close_box_faces"] is True
    vertices, faces = mesh_density_grid(prior.density_grid, prior.training["mesh_threshold"], close_box_faces=True)
    np.testing.assert_array_equal(prior.mesh_vertices, vertices.astype(np.float32))
    np.testing.assert_array_equal(prior.mesh_faces, faces)
    field = _field()
    opened = build_prior(field, "mug", grid_resolution=R, threshold=_median_threshold(field), close_box_faces=False)
    assert opened.training["mesh_close_box_faces"] is False
    vertices, _ = mesh_density_grid(opened.density_grid, opened.training["mesh_threshold"], close_box_faces=False)
    np.testing.assert_array_equal(opened.mesh_vertices, vertices.astype(np.float32))


def test_rebuild_prior_mesh_closes_a_slab(tmp_path):
    """A shape that fills its tight box has its surface on the box's faces: open, the mesh is the top plane
    alone (the CPU-trained book prior of session 11 kept only its rims); rebuilt closed, a watertight slab of
    the right volume. Parameters and grid untouched, the rebuild recorded, the file round-trips."""
    opened = _slab_prior(close_box_faces=False)
    assert not opened.mesh().is_watertight and np.ptp(opened.mesh_vertices[:, 2]) < 1.0 / (R - 1)
    rebuilt = rebuild_prior_mesh(opened, note={"reason": "test"})
    mesh = rebuilt.mesh()
    assert mesh.is_watertight and mesh.volume > 0
    # The top plane lies between the grid vertices on either side of z = 0.8.
    assert 0.8 - 1.0 / (R - 1) < mesh.volume < 0.8 + 1.0 / (R - 1)
    np.testing.assert_array_equal(rebuilt.mesh_vertices, _slab_prior(close_box_faces=True).mesh_vertices)
    assert torch.equal(rebuilt.parameters, opened.parameters)
    np.testing.assert_array_equal(rebuilt.density_grid, opened.density_grid)
    assert rebuilt.training["mesh_close_box_faces"] is True
    assert rebuilt.provenance["marker"] == "old"
    assert rebuilt.provenance["mesh_rebuilds"] == [{"close_box_faces": True, "reason": "test"}]
    back = load_prior(save_prior(rebuilt, tmp_path / "book.safetensors"))
    np.testing.assert_array_equal(back.mesh_vertices, rebuilt.mesh_vertices)
    assert back.provenance["mesh_rebuilds"] == rebuilt.provenance["mesh_rebuilds"]
    again = rebuild_prior_mesh(rebuilt, close_box_faces=False)  # and back
    np.testing.assert_array_equal(again.mesh_vertices, opened.mesh_vertices)
    assert len(again.provenance["mesh_rebuilds"]) == 2
    with pytest.raises(TypeError, match="CategoryPrior"):
        rebuild_prior_mesh(opened.parameters)


def test_rebuild_script_rewrites_the_given_files(tmp_path):
    source = save_prior(_slab_prior(close_box_faces=False), tmp_path / "book.safetensors")
    script = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "rebuild_prior_meshes.py"
    done = subprocess.run([sys.executable, str(script), str(source), "--out", str(tmp_path / "closed")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rebuilt = load_prior(tmp_path / "closed" / "book.safetensors")
    assert rebuilt.mesh().is_watertight and rebuilt.provenance["mesh_rebuilds"][0]["close_box_faces"] is True
    assert load_prior(source).provenance.get("mesh_rebuilds") is None  # --out leaves the source alone


def test_float16_tables_round_trip_and_halve_the_table(tmp_path):
    p16 = _prior(table_dtype="float16")
    n_table, _ = parameter_counts(TINY)
    table = p16.parameters[:n_table]
    assert torch.equal(table.half().float(), table)  # stored values are exactly float16 numbers
    # The grid and mesh were computed from the rounded parameters: consistent with the file.
    np.testing.assert_array_equal(p16.density_grid, field_density_grid(p16.make_field(), R).numpy())
    f16 = save_prior(p16, tmp_path / "a16.safetensors")
    f32 = save_prior(_prior(), tmp_path / "a32.safetensors")
    back = load_prior(f16)
    assert back.table_dtype == "float16" and torch.equal(back.parameters, p16.parameters)
    # The meshes of the two priors may differ by a few faces; compare the table bytes only.
    saved = f32.stat().st_size - f16.stat().st_size
    mesh_bytes = lambda p: p.mesh_vertices.nbytes + p.mesh_faces.nbytes  # noqa: E731
    assert saved - (mesh_bytes(_prior()) - mesh_bytes(p16)) == pytest.approx(2 * n_table, abs=64)  # header padding
    with pytest.raises(InputValueError, match="float16"):
        CategoryPrior(**{**_fields(_prior()), "table_dtype": "float16"})


def _slices(table: np.ndarray, arch: NeRFArchitecture):
    """(level, feature, values) of every level-feature slice of a flat table."""
    layout, F = arch.hash_grid_config().layout, arch.n_features_per_level
    rows = table.reshape(-1, F)
    for level, (first, n) in enumerate(zip(layout.offsets, layout.n_entries)):
        for f in range(F):
            yield level, f, rows[first : first + n, f]


def test_uint8_tables_round_trip_within_the_quantisation_bound(tmp_path):
    p32, p8 = _prior(), _prior(table_dtype="uint8")
    n_table, _ = parameter_counts(TINY)
    q = p8.table_quantisation
    exact, stored = p32.parameters[:n_table].numpy(), p8.parameters[:n_table].numpy()
    for (level, f, a), (_, _, b) in zip(_slices(exact, TINY), _slices(stored, TINY)):
        # Rounding to the nearest of 256 codes: at most half a step, plus float32 round-off of offset + scale * code.
        assert np.abs(b - a).max() <= 0.5 * q.scale[level, f] * (1 + 1e-4) + 1e-7
        assert q.offset[level, f] == a.min() and len(np.unique(b)) <= N_CODES
        assert np.abs(b - a).max() > 0  # untrained tables are not on a 256-level grid: the test can fail
    torch.testing.assert_close(p8.parameters[n_table:], p32.parameters[n_table:], rtol=0, atol=0)  # the MLP is exact
    # The grid and mesh are those of the quantised parameters: consistent with the file.
    np.testing.assert_array_equal(p8.density_grid, field_density_grid(p8.make_field(), R).numpy())
    f8, f32 = save_prior(p8, tmp_path / "a8.safetensors"), save_prior(p32, tmp_path / "a32.safetensors")
    back = load_prior(f8)
    assert back.table_dtype == "uint8" and torch.equal(back.parameters, p8.parameters)
    assert back.table_quantisation == q
    assert save_prior(back, tmp_path / "again.safetensors").read_bytes() == f8.read_bytes()
    archive = read_archive(f8, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    assert archive.arrays["hash_table"].dtype == np.uint8 and archive.document["encoding"]["hash_table"]["dtype"] == "uint8"
    mesh_bytes = lambda p: p.mesh_vertices.nbytes + p.mesh_faces.nbytes // 2  # noqa: E731  (uint16 faces)
    saved = f32.stat().st_size - f8.stat().st_size - (mesh_bytes(p32) - mesh_bytes(p8))
    assert saved == pytest.approx(3 * n_table - 2 * 4 * TINY.n_levels * TINY.n_features_per_level, abs=600)  # + header
    with pytest.raises(InputValueError, match="uint8"):
        CategoryPrior(**{**_fields(p32), "table_dtype": "uint8", "table_quantisation": q})  # values off the codes
    with pytest.raises(InputValueError, match="table_quantisation"):
        CategoryPrior(**{**_fields(p8), "table_quantisation": None})


def test_quantise_table_per_level_and_feature():
    arch = TINY
    n_table, _ = parameter_counts(arch)
    rng = np.random.default_rng(0)
    table = rng.normal(size=n_table).astype(np.float32)
    table.reshape(-1, 2)[:, 1] *= 100.0  # feature 1 of every level a hundred times wider
    config = arch.hash_grid_config()
    layout = config.layout
    table[layout.offsets[2] * 2 : (layout.offsets[2] + layout.n_entries[2]) * 2] = 0.25  # a constant level
    codes, q = quantise_table(table, config)
    back = dequantise_table(codes, q, config)
    wide = [level for level in range(arch.n_levels) if level != 2]
    assert q.offset.shape == (arch.n_levels, 2) and np.all(q.scale[wide, 1] > 50 * q.scale[wide, 0])
    assert np.all(q.scale[2] == 1.0)  # a constant slice: every value is code 0
    for (level, f, a), (_, _, b) in zip(_slices(table, arch), _slices(back, arch)):
        assert np.abs(b - a).max() <= 0.5 * q.scale[level, f] * (1 + 1e-4) + 1e-7
    assert np.all(back.reshape(-1, 2)[layout.offsets[2] : layout.offsets[2] + layout.n_entries[2]] == 0.25)


def test_compress_prior_and_the_cli(tmp_path, capsys):
    from prenom_warp.apps.cli import main

    p16 = _prior(table_dtype="float16")
    p8 = compress_prior(p16, grid_dtype="float16", note={"why": "test"})
    assert (p8.table_dtype, p8.grid_dtype) == ("uint8", "float16")
    np.testing.assert_array_equal(p8.density_grid, p16.density_grid.astype(np.float16).astype(np.float32))
    record = p8.provenance["encodings"][-1]
    assert record["table_dtype"] == ["float16", "uint8"] and record["why"] == "test" and 0 < record["table_rms_change"]
    assert torch.equal(compress_prior(p8).parameters, p8.parameters)  # compressing again changes nothing
    np.testing.assert_array_equal(p8.mesh_vertices, p16.mesh_vertices)  # M_k kept
    hot = CategoryPrior(**{**_fields(p16), "density_grid": p16.density_grid * 0 + 1e6})
    with pytest.raises(InputValueError, match="above float16"):
        compress_prior(hot, grid_dtype="float16")
    source = save_prior(p16, tmp_path / "in" / "mug.safetensors")
    assert main(["prior-compress", str(source), "--out", str(tmp_path / "out"), "--grid-dtype", "float16"]) == 0
    assert "mug:" in capsys.readouterr().out
    back = load_prior(tmp_path / "out" / "mug.safetensors")
    assert torch.equal(back.parameters, p8.parameters) and back.grid_dtype == "float16"
    assert not (tmp_path / "out" / "prenom.log").exists()  # --out holds priors only
    assert main(["prior-compress", str(source)]) == 2  # neither --out nor --in-place


def test_version_1_files_still_load(prior, tmp_path):
    """A file as format version 1 wrote it: float16 tables, float32 grid, int32 faces, no encoding."""
    p16 = _prior(table_dtype="float16")
    n_table, _ = parameter_counts(TINY)
    flat = p16.parameters.numpy()
    arrays = {"hash_table": flat[:n_table].astype(np.float16), "mlp": flat[n_table:], "density_grid": p16.density_grid,
              "mesh_vertices": p16.mesh_vertices, "mesh_faces": p16.mesh_faces}
    document = {"category": "mug", "canonical_frame": p16.canonical_frame, "symmetric": p16.symmetric,
                "architecture": TINY.to_dict(), "table_dtype": "float16", "n_parameters": p16.n_parameters,
                "n_table_parameters": n_table, "grid_resolution": R, "training": p16.training, "provenance": p16.provenance}
    old = write_archive(tmp_path / "v1.safetensors", arrays, document, format=PRIOR_FORMAT, version=1)
    back = load_prior(old)
    assert torch.equal(back.parameters, p16.parameters) and back.mesh_faces.dtype == np.int32
    np.testing.assert_array_equal(back.density_grid, p16.density_grid)
    assert (back.table_dtype, back.grid_dtype, back.table_quantisation) == ("float16", "float32", None)
    for bad, message in (({"table_dtype": "uint8"}, "version 1"), ({"encoding": {}}, "version 1")):
        path = write_archive(tmp_path / "bad1.safetensors", arrays, {**document, **bad}, format=PRIOR_FORMAT, version=1)
        with pytest.raises(PriorFileError, match=message):
            load_prior(path)


def test_encoding_header_is_validated(tmp_path):
    p8 = compress_prior(_prior(), grid_dtype="float16")
    good = save_prior(p8, tmp_path / "p8.safetensors")
    archive = read_archive(good, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    encoding = archive.document["encoding"]
    assert encoding["mesh_faces"] == {"dtype": "uint16"} and archive.arrays["mesh_faces"].dtype == np.uint16
    assert encoding["hash_table"]["scheme"] == "affine" and encoding["density_grid"] == {"dtype": "float16"}
    table = archive.arrays["hash_table"]
    cases = {
        "no encoding": ({}, {"encoding": None}, "lacks 'encoding'"),
        "inconsistent": ({}, {"table_dtype": "float16"}, "inconsistent header"),
        "unknown dtype": ({}, {"encoding": {**encoding, "density_grid": {"dtype": "bfloat16"}}}, "density_grid"),
        "scheme": ({}, {"encoding": {**encoding, "hash_table": {**encoding["hash_table"], "per": "level"}}}, "hash_table"),
        "keys": ({}, {"encoding": {k: v for k, v in encoding.items() if k != "mesh_faces"}}, "exactly"),
        "scale": ({"hash_table_scale": -archive.arrays["hash_table_scale"]}, {}, "scale"),
        "scale shape": ({"hash_table_scale": archive.arrays["hash_table_scale"][:1]}, {}, "hash_table_scale"),
        "float table with codes' arrays": ({"hash_table": table.astype(np.float32)},
                                           {"table_dtype": "float32", "encoding": {**encoding, "hash_table": {"dtype": "float32"}}},
                                           "inconsistent file"),
        "faces dtype": ({"mesh_faces": archive.arrays["mesh_faces"].astype(np.int32)}, {}, "mesh_faces"),
    }
    for name, (arrays, document, message) in cases.items():
        out = tmp_path / f"{name}.safetensors"
        if document.get("encoding", 0) is None:
            doc = {k: v for k, v in archive.document.items() if k != "encoding"}
            write_archive(out, archive.arrays, doc, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION)
        else:
            _rewrite(good, out, arrays=arrays, document=document)
        with pytest.raises(PriorFileError, match=message) as info:
            load_prior(out)
        assert str(out) in str(info.value), name
    missing = {k: v for k, v in archive.arrays.items() if k != "hash_table_offset"}
    write_archive(tmp_path / "missing.safetensors", missing, archive.document, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION)
    with pytest.raises(PriorFileError, match="hash_table_offset"):
        load_prior(tmp_path / "missing.safetensors")


def _fields(p: CategoryPrior) -> dict:
    return {k: getattr(p, k) for k in p.__dataclass_fields__}


# ---- the file ---------------------------------------------------------------------------------


def test_save_load_bit_identical(prior, prior_file):
    back = load_prior(prior_file)
    assert back.category == prior.category and back.architecture == prior.architecture
    assert back.parameters.dtype == torch.float32 and torch.equal(back.parameters, prior.parameters)
    for name in ("density_grid", "mesh_vertices", "mesh_faces"):
        a, b = getattr(back, name), getattr(prior, name)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    assert (back.symmetric, back.canonical_frame, back.table_dtype) == (prior.symmetric, prior.canonical_frame, prior.table_dtype)
    assert back.training == prior.training and back.provenance == prior.provenance
    field = back.make_field()
    assert torch.equal(field.flat_parameters(), prior.parameters)
    # A second round trip gives the same bytes: the file is a pure function of the prior.
    again = save_prior(back, prior_file.with_name("again.safetensors"))
    assert again.read_bytes() == prior_file.read_bytes()


def test_every_corrupted_byte_is_detected(prior_file, tmp_path):
    data = prior_file.read_bytes()
    (n_header,) = struct.unpack("<Q", data[:8])
    rng = np.random.default_rng(0)
    positions = sorted(set(range(0, 8)) | set(rng.integers(8, 8 + n_header, 40).tolist())
                       | set(rng.integers(8 + n_header, len(data), 40).tolist()) | {len(data) - 1})
    bad = tmp_path / "bad.safetensors"
    for pos in positions:
        corrupted = bytearray(data)
        corrupted[pos] ^= 0xFF
        bad.write_bytes(bytes(corrupted))
        with pytest.raises(PriorFileError) as info:
            load_prior(bad)
        assert str(bad) in str(info.value), f"byte {pos}: the message must name the file"


@pytest.mark.parametrize("keep", ["empty", "4", "8", "header", "half", "last"])
def test_truncated_file_is_refused(prior_file, tmp_path, keep):
    data = prior_file.read_bytes()
    (n_header,) = struct.unpack("<Q", data[:8])
    n = {"empty": 0, "4": 4, "8": 8, "header": 8 + n_header // 2, "half": len(data) // 2, "last": len(data) - 1}[keep]
    short = tmp_path / "short.safetensors"
    short.write_bytes(data[:n])
    with pytest.raises(PriorFileError, match="truncated") as info:
        load_prior(short)
    assert str(short) in str(info.value)


def _rewrite(path: pathlib.Path, out: pathlib.Path, *, arrays=None, document=None, version=PRIOR_FORMAT_VERSION, sha=None):
    """Write a variant of a prior file (with a valid checksum unless ``sha`` is given)."""
    archive = read_archive(path, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    arrays = {**archive.arrays, **(arrays or {})}
    document = {**archive.document, **(document or {})}
    write_archive(out, arrays, document, format=PRIOR_FORMAT, version=version)
    if sha is not None:
        from safetensors.numpy import save

        raw = out.read_bytes()
        (n_header,) = struct.unpack("<Q", raw[:8])
        meta = json.loads(raw[8 : 8 + n_header])["__metadata__"]
        out.write_bytes(save(arrays, metadata={**meta, "sha256": sha}))
    return out


def test_wrong_checksum(prior_file, tmp_path):
    bad = _rewrite(prior_file, tmp_path / "sum.safetensors", sha="0" * 64)
    with pytest.raises(PriorFileError, match="checksum mismatch"):
        load_prior(bad)


def test_newer_version_is_refused(prior_file, tmp_path):
    bad = _rewrite(prior_file, tmp_path / "v.safetensors", version=PRIOR_FORMAT_VERSION + 1)
    with pytest.raises(PriorFileError, match=r"newer prenom_warp.*upgrade"):
        load_prior(bad)


def test_wrong_parameter_count(prior_file, tmp_path):
    archive = read_archive(prior_file, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    table = archive.arrays["hash_table"]
    short = _rewrite(prior_file, tmp_path / "n.safetensors", arrays={"hash_table": table[:-8]})
    with pytest.raises(PriorFileError, match="hash_table"):
        load_prior(short)
    other_arch = {**archive.document["architecture"], "n_neurons": 32}
    wrong = _rewrite(prior_file, tmp_path / "a.safetensors", document={"architecture": other_arch})
    with pytest.raises(PriorFileError, match="parameter count"):
        load_prior(wrong)


def test_other_invalid_files(prior_file, tmp_path):
    archive = read_archive(prior_file, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    cases = {
        "dtype": ({"density_grid": archive.arrays["density_grid"].astype(np.float64)}, {}, "density_grid"),
        "outside": ({"mesh_vertices": archive.arrays["mesh_vertices"] + 2.0}, {}, r"\[0, 1\]"),
        "missing key": ({}, {"symmetric": "yes"}, "symmetric"),
    }
    for name, (arrays, document, message) in cases.items():
        bad = _rewrite(prior_file, tmp_path / f"{name}.safetensors", arrays=arrays, document=document)
        with pytest.raises(PriorFileError, match=message):
            load_prior(bad)
    from prenom_warp.base.checkpoint import save_checkpoint

    not_prior = save_checkpoint(tmp_path / "ckpt.safetensors", {"theta": np.zeros(3, np.float32)}, {"step": 1})
    with pytest.raises(PriorFileError, match="not a prenom_warp.prior file"):
        load_prior(not_prior)
    with pytest.raises(PriorFileError, match="no such file"):
        load_prior(tmp_path / "absent.safetensors")


# ---- lookup ---------------------------------------------------------------------------------------


def test_find_prior_search_order(tmp_path, monkeypatch):
    folders = {name: tmp_path / name for name in ("a", "b", "env", "shipped")}
    for folder in folders.values():
        folder.mkdir()
    marked = {}

    def put(folder: str, category: str):
        path = save_prior(_prior(category, marker=folder), folders[folder] / f"{category}.safetensors")
        marked[(folder, category)] = path

    put("a", "mug"), put("b", "mug"), put("b", "ball"), put("env", "book"), put("env", "mug"), put("shipped", "mug"), put("shipped", "plant")
    monkeypatch.setattr(collection, "DATA_DIR", folders["shipped"])
    monkeypatch.setenv("PRENOM_PRIOR_PATH", str(folders["env"]))
    user = [folders["a"], folders["b"]]
    assert find_prior("mug", user).provenance["marker"] == "a"  # the caller's folders first, in order
    assert find_prior("ball", user).provenance["marker"] == "b"
    assert find_prior("book", user).provenance["marker"] == "env"  # then the environment
    assert find_prior("mug").provenance["marker"] == "env"
    assert find_prior("plant", user).provenance["marker"] == "shipped"  # the package's collection last
    assert find_prior("chair", user) is None
    assert available_priors(user) == {"mug": marked[("a", "mug")], "ball": marked[("b", "ball")],
                                      "book": marked[("env", "book")], "plant": marked[("shipped", "plant")]}
    monkeypatch.delenv("PRENOM_PRIOR_PATH")
    assert find_prior("mug").provenance["marker"] == "shipped"
    with pytest.raises(InputValueError, match="not a folder"):
        find_prior("mug", tmp_path / "typo")
    # A file under a category's name that holds another category is an error, not a silent fallback.
    os.replace(marked[("b", "ball")], folders["a"] / "chair.safetensors")
    with pytest.raises(PriorFileError, match="not 'chair'"):
        find_prior("chair", user)


def test_shipped_collection_folder_exists():
    assert collection.DATA_DIR.is_dir() and collection.DATA_DIR.name == "data"
    for path in collection.DATA_DIR.glob("*.safetensors"):  # whatever is shipped must load
        assert load_prior(path).category == path.stem


def test_shipped_priors_are_at_most_5_mb():
    """Issue 36: every shipped prior file <= 5 MB (10^6 bytes), the download a user gets per category."""
    sizes = {p.name: p.stat().st_size for p in collection.DATA_DIR.glob("*.safetensors")}
    assert sizes and all(n <= 5_000_000 for n in sizes.values()), sizes


# ---- pictures and import hygiene ------------------------------------------------------------------


def test_pictures(prior, tmp_path):
    import cv2

    curve = plot_curves(tmp_path / "c.png", [{"label": "a", "x": [0, 1, 2], "y": [1.0, None, 0.1]}], title="t", size=(200, 120))
    assert cv2.imread(str(curve)).shape == (120, 200, 3)
    sheet = contact_sheet([prior, _prior("ball")], tmp_path / "s.png", tile=(48, 36), columns=2)
    image = cv2.imread(str(sheet))
    assert image.shape == (36, 96, 3)
    assert image.std() > 5  # something was drawn: the meshes and the labels


def test_import_compiles_no_kernel(tmp_path):
    cache = tmp_path / "warp-cache"
    code = ("import sys, prenom_warp.priors, prenom_warp.priors.training, prenom_warp.priors.meta_learning, "
            "prenom_warp.base.checkpoint, prenom_warp.apps.commands.train_prior; print('open3d' in sys.modules)")
    env = dict(os.environ, WARP_CACHE_PATH=str(cache))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "False"
    compiled = [p for p in cache.rglob("*") if p.suffix in (".o", ".so", ".cubin", ".ptx")] if cache.exists() else []
    assert compiled == []


def _git(cwd: pathlib.Path, *args: str) -> str:
    env = dict(os.environ, GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t", GIT_COMMITTER_EMAIL="t@t")
    return subprocess.run(["git", *args], cwd=cwd, env=env, capture_output=True, text=True, check=True).stdout.strip()


def test_git_commit_is_the_source_tree_commit_only_in_a_checkout(tmp_path, monkeypatch):
    """A prior records the commit of the tree it was trained from: git's, when
    the package lies at the top of a checkout; "unknown" otherwise, also
    for an installed copy inside some other repository."""
    from prenom_warp.priors import training

    def package_at(root: pathlib.Path) -> None:
        (root / "prenom_warp" / "priors").mkdir(parents=True)
        monkeypatch.setattr(training, "__file__", str(root / "prenom_warp" / "priors" / "training.py"))

    package_at(tmp_path / "plain")
    assert training.git_commit() == "unknown"  # not a checkout
    outer = tmp_path / "project"
    package_at(outer / "venv" / "site-packages")
    _git(outer, "init", "-q")
    (outer / "README").write_text("x")
    _git(outer, "add", "README")
    _git(outer, "commit", "-q", "-m", "x")
    assert training.git_commit() == "unknown"  # inside a repository, but not its top level
    checkout = outer / "venv" / "site-packages"
    _git(checkout, "init", "-q")
    (checkout / "prenom_warp" / "priors" / "training.py").write_text("# a copy\n")
    _git(checkout, "add", "prenom_warp")
    _git(checkout, "commit", "-q", "-m", "x")
    head = _git(checkout, "rev-parse", "HEAD")
    assert training.git_commit() == head
    (checkout / "prenom_warp" / "priors" / "training.py").write_text("# changed\n")
    assert training.git_commit() == head + "+dirty"

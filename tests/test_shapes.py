"""Procedural shapes: watertight, varied, in size range, canonically oriented; sources and split."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from prenom_warp.base.errors import DatasetError, InputValueError
from prenom_warp.data.shapes import (
    CATEGORIES,
    CATEGORY_NAMES,
    CLASSIC,
    FAMILIES,
    check_family,
    MeshFolderShapes,
    ProceduralShapes,
    canonical_rotation,
    make_shape,
    shape_parts,
    split_instances,
)
from prenom_warp.data.shapes.sdf import mesh_parts

SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def instances() -> dict:
    """category -> [(parts, mesh)] for SEEDS (meshed once for the whole module)."""
    out = {}
    for c in CATEGORY_NAMES:
        out[c] = []
        for s in SEEDS:
            parts, voxel = shape_parts(c, np.random.default_rng(s))
            out[c].append((parts, mesh_parts(parts, voxel)))
    return out


def test_the_nine_categories_and_symmetry_flags():
    assert CATEGORY_NAMES == ("display", "laptop", "chair", "mug", "ball", "keyboard", "mouse", "book", "plant")
    assert {c for c, s in CATEGORIES.items() if s.rotationally_symmetric} == {"ball", "plant"}
    assert [s.index for s in CATEGORIES.values()] == list(range(9))


@pytest.mark.parametrize("category", CATEGORY_NAMES)
def test_meshes_are_watertight_single_solids_with_colours(instances, category):
    for _, mesh in instances[category]:
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward normals
        # One closed 2-manifold: every part is attached (no floating pieces),
        # and no hidden internal faces (the parts are unioned, not stacked).
        assert len(mesh.split(only_watertight=False)) == 1
        assert mesh.visual.kind == "face" and len(np.unique(mesh.visual.face_colors, axis=0)) >= 1
        # Canonical frame: centred on its box (metres, exact up to float rounding).
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-8)  # 10 nm: float rounding
        # Stays watertight through PLY (the cache and scene format).
        again = trimesh.load(trimesh.util.wrap_as_stream(mesh.export(file_type="ply")), file_type="ply")
        assert again.is_watertight and again.visual.kind == "face"


@pytest.mark.parametrize("category", CATEGORY_NAMES)
def test_sizes_are_around_the_category_mean_and_instances_vary(instances, category):
    mean = np.array(CATEGORIES[category].mean_size)
    extents = np.array([mesh.extents for _, mesh in instances[category]])
    # The families' spread: each dimension within 0.4-1.8x its mean (a book's
    # thickness varies most), the box diagonal within -25%..+30% of the mean's.
    assert np.all(extents > 0.4 * mean) and np.all(extents < 1.8 * mean), extents / mean
    ratio = np.linalg.norm(extents, axis=1) / np.linalg.norm(mean)
    assert np.all(ratio > 0.75) and np.all(ratio < 1.3), ratio
    volumes = [mesh.volume for _, mesh in instances[category]]
    for i in range(len(SEEDS)):
        for j in range(i + 1, len(SEEDS)):
            # Different seeds differ in shape (not only in colour): extents or volume.
            rel = max(np.abs(extents[i] - extents[j]).max() / extents[i].max(), abs(volumes[i] - volumes[j]) / volumes[i])
            assert rel > 0.01


def _faces_of_color(mesh, color):
    return np.all(mesh.visual.face_colors[:, :3] == np.asarray(color, np.uint8), axis=1)


def _area_normal(mesh, faces) -> np.ndarray:
    """Area-weighted mean normal of a face subset."""
    return (mesh.face_normals[faces] * mesh.area_faces[faces, None]).sum(axis=0) / mesh.area_faces[faces].sum()


def _decal_color(parts, k=-1):
    decals = [p for p in parts if p.role == "decal"]
    return decals[k].color


def test_laptop_screen_faces_minus_x_and_the_lid_is_at_plus_x(instances):
    for parts, mesh in instances["laptop"]:
        screen = _faces_of_color(mesh, _decal_color(parts, -1))
        assert screen.sum() > 100 and _area_normal(mesh, screen)[0] < -0.6
        top = mesh.vertices[:, 2] > mesh.bounds[1, 2] - 0.3 * mesh.extents[2]
        base = mesh.vertices[:, 2] < mesh.bounds[0, 2] + 0.05 * mesh.extents[2]
        assert mesh.vertices[top, 0].mean() > mesh.vertices[base, 0].mean()  # lid behind the keyboard


def test_display_screen_faces_minus_x(instances):
    for parts, mesh in instances["display"]:
        screen = _faces_of_color(mesh, _decal_color(parts, -1))
        assert screen.sum() > 100 and _area_normal(mesh, screen)[0] < -0.9
        assert mesh.extents[1] > mesh.extents[0] and mesh.extents[2] > mesh.extents[0]  # wide, tall, shallow


def test_mug_handle_points_along_plus_x_and_cavity_is_real(instances):
    for parts, mesh in instances["mug"]:
        x_min, x_max = mesh.bounds[:, 0]
        radius = mesh.extents[1] / 2  # the body is symmetric in y; the handle lies in y = 0
        axis = x_min + radius
        assert x_max - axis > radius + 0.015  # the handle sticks out along +x only
        # Genus 1 (the handle's loop): Euler characteristic 0.
        assert mesh.euler_number == 0
        # A real cavity: the volume is much less than that of the solid hull.
        hull = trimesh.creation.cylinder(radius=radius, height=mesh.extents[2]).volume
        assert mesh.volume < 0.6 * hull


def test_chair_backrest_at_plus_x_above_the_seat(instances):
    for _, mesh in instances["chair"]:
        high = mesh.vertices[:, 2] > mesh.bounds[0, 2] + 0.75 * mesh.extents[2]
        assert mesh.vertices[high, 0].mean() > 0.1 * mesh.extents[0]
        assert mesh.extents[2] > mesh.extents[:2].max()  # taller than wide


def test_keyboard_mouse_book_axes(instances):
    for _, mesh in instances["keyboard"]:
        ex = mesh.extents
        assert ex[1] > 2 * ex[0] > 4 * ex[2]  # long side along y, flat
    for parts, mesh in instances["mouse"]:
        assert mesh.extents[0] > mesh.extents[1] > mesh.extents[2]
        wheel = _faces_of_color(mesh, (40, 40, 40))
        assert wheel.any() and mesh.triangles_center[wheel, 0].mean() > 0  # buttons and wheel at +x
    for parts, mesh in instances["book"]:
        ex = mesh.extents
        assert ex[1] > ex[0] > ex[2]  # lying flat, long side along y
        pages = _faces_of_color(mesh, parts[1].color)
        side = pages & (np.abs(mesh.face_normals[:, 0]) > 0.9)
        # Pages show at the fore edge (+x), never at the spine (-x).
        assert side.any() and np.all(mesh.face_normals[side, 0] > 0)


def test_ball_and_plant_stand_symmetric_about_z(instances):
    for _, mesh in instances["ball"]:
        np.testing.assert_allclose(mesh.extents, mesh.extents[0], rtol=0.02)  # a sphere (2% = 1.5 voxels)
    for _, mesh in instances["plant"]:
        bottom = (mesh.face_normals[:, 2] < -0.99) & (mesh.triangles_center[:, 2] < mesh.bounds[0, 2] + 1e-3)
        assert mesh.area_faces[bottom].sum() > 1e-3  # the pot's flat foot (>= 10 cm^2) is down


def test_generation_is_deterministic_and_detail_controls_resolution():
    a, b = make_shape("mouse", seed=[4, 2]), make_shape("mouse", seed=[4, 2])
    np.testing.assert_array_equal(a.vertices, b.vertices)
    coarse = make_shape("mouse", seed=[4, 2], detail=0.5)
    assert len(coarse.faces) < 0.5 * len(a.faces)
    with pytest.raises(InputValueError):
        make_shape("teapot")


def test_split_is_seeded_disjoint_and_95_5():
    ids = [f"x{i:03d}" for i in range(200)]
    train, test = split_instances(ids, seed=3)
    assert len(test) == 10 and len(train) == 190
    assert set(train).isdisjoint(test) and set(train) | set(test) == set(ids)
    assert split_instances(ids, seed=3) == (train, test)
    assert split_instances(ids, seed=4)[1] != test
    assert len(split_instances(ids[:5], seed=0)[1]) == 1  # small collections keep one test shape
    with pytest.raises(InputValueError):
        split_instances(["a", "a"])


def test_procedural_source_ids_split_and_copies():
    src = ProceduralShapes("book", n_instances=40, seed=1)
    assert len(src) == 40 and src.instance_ids[0] == "book_0000"
    train, test = src.split("train"), src.split("test")
    assert len(test) == 2 and set(train).isdisjoint(test) and len(train) + len(test) == 40
    m = src.mesh(test[0])
    m.apply_translation([1.0, 0, 0])
    np.testing.assert_allclose(src.mesh(test[0]).bounds.mean(axis=0), 0.0, atol=1e-9)  # a copy was moved
    with pytest.raises(InputValueError):
        src.mesh("book_9999")


def test_disk_cache_returns_the_generated_mesh_exactly(tmp_path: pathlib.Path, monkeypatch):
    monkeypatch.delenv("PRENOM_SHAPE_CACHE", raising=False)
    assert ProceduralShapes("ball", n_instances=2).cache_dir is None  # no cache unless asked for
    first = ProceduralShapes("ball", n_instances=2, seed=3, detail=0.5, cache_dir=tmp_path)
    made = first.mesh("ball_0001")
    files = list((tmp_path / "ball").glob("ball_0001_s3_d0.5_*.npz"))
    assert len(files) == 1
    monkeypatch.setenv("PRENOM_SHAPE_CACHE", str(tmp_path))  # the environment variable reaches the same files
    again = ProceduralShapes("ball", n_instances=2, seed=3, detail=0.5).mesh("ball_0001")
    np.testing.assert_array_equal(again.vertices, made.vertices)
    np.testing.assert_array_equal(again.faces, made.faces)
    np.testing.assert_array_equal(again.visual.face_colors, made.visual.face_colors)
    assert again.is_watertight
    files[0].write_bytes(b"not a zip file")  # a broken cache entry is regenerated and rewritten
    redone = ProceduralShapes("ball", n_instances=2, seed=3, detail=0.5, cache_dir=tmp_path).mesh("ball_0001")
    np.testing.assert_array_equal(redone.vertices, made.vertices)
    assert np.load(files[0])["faces"].shape == made.faces.shape


def test_canonical_rotation():
    R = canonical_rotation("+y", "-z")  # ShapeNetCore v2
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0, -1], [-1, 0, 0])
    assert np.isclose(np.linalg.det(R), 1.0)
    with pytest.raises(InputValueError):
        canonical_rotation("+y", "-y")


def test_mesh_folder_loader_shapenet_and_plain_layouts(tmp_path: pathlib.Path):
    mug = make_shape("mug", seed=5, detail=0.5)
    R = canonical_rotation("+y", "-z")
    T = np.eye(4)
    T[:3, :3] = R.T  # canonical -> ShapeNet axes
    shapenet = mug.copy()
    shapenet.apply_transform(T)
    shapenet.apply_scale(1.0 / np.linalg.norm(shapenet.extents))  # ShapeNet: unit diagonal
    model = tmp_path / "03797390" / "abc123" / "models"
    model.mkdir(parents=True)
    shapenet.export(model / "model_normalized.obj")
    src = MeshFolderShapes(tmp_path, "mug")  # ShapeNetCore v2 axes by default
    assert src.instance_ids == ["abc123"]
    loaded = src.mesh("abc123")
    # Back in the canonical frame at the category's mean size (OBJ keeps 6-7 digits).
    diag = CATEGORIES["mug"].mean_diagonal
    np.testing.assert_allclose(loaded.extents, mug.extents * diag / np.linalg.norm(mug.extents), rtol=1e-4)
    assert loaded.visual.kind is not None
    # A plain folder of files already in canonical axes and metres.
    plain = tmp_path / "plain"
    (plain / "mug" / "sub").mkdir(parents=True)
    mug.export(plain / "mug" / "sub" / "a.ply")
    metres = MeshFolderShapes(plain, "mug", up="+z", front="-x", scale=None)
    assert metres.instance_ids == ["sub/a"]
    np.testing.assert_allclose(metres.mesh("sub/a").vertices, mug.vertices, atol=1e-6)  # float32 PLY
    with pytest.raises(DatasetError):
        MeshFolderShapes(tmp_path, "chair")


def test_importing_shapes_render_tasks_scenes_loads_no_warp_or_open3d(tmp_path: pathlib.Path):
    code = (
        "import sys, json\n"
        "import prenom_warp.data.shapes, prenom_warp.data.render, prenom_warp.data.tasks, prenom_warp.data.scenes\n"
        "print(json.dumps({m: m in sys.modules for m in ('warp', 'open3d', 'skimage')}))\n"
    )
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"warp": False, "open3d": False, "skimage": False}


# ---- shape families ---------------------------------------------------------------------------

# sha256 (first 16 hex digits) of make_shape(category, seed=(0, 7), detail=0.5): vertices rounded
# to 1 um (far above float noise, far below the 0.5 mm voxel), faces, face colours; computed with
# the generator before the families existed. The scenes, the tests and the shipped priors were
# made from these shapes: family=None must keep them.
CLASSIC_DIGESTS = {
    "display": "8111ae1eb021d647", "laptop": "c298d61f662e33e2", "chair": "6a16de55545ca23c",
    "mug": "79760aec00b9ab8b", "ball": "1021241507d0b157", "keyboard": "7c0032840546fcfe",
    "mouse": "af73dd87e537f508", "book": "fbfe6ed1ac863ebd", "plant": "af9ef4c8316264d3",
}
FAMILY_SEED = (3, 36)  # the seed of the family tests (the thresholds below were chosen on seeds (0..2, 36))
_FAMILY_MESHES: dict = {}


def _digest(mesh) -> str:
    import hashlib

    h = hashlib.sha256()
    h.update(np.round(np.asarray(mesh.vertices, dtype=np.float64), 6).tobytes())
    h.update(np.asarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(np.asarray(mesh.visual.face_colors, dtype=np.uint8).tobytes())
    return h.hexdigest()[:16]


def _family_meshes(category: str) -> dict:
    """family -> mesh of FAMILY_SEED (generated once per category)."""
    if category not in _FAMILY_MESHES:
        _FAMILY_MESHES[category] = {f: make_shape(category, seed=FAMILY_SEED, family=f) for f in FAMILIES[category]}
    return _FAMILY_MESHES[category]


def test_families_registry_and_names():
    assert tuple(FAMILIES) == CATEGORY_NAMES
    for category, families in FAMILIES.items():
        assert len(families) >= 4 and families[0] == CLASSIC and len(set(families)) == len(families)
        assert all(f.isidentifier() and "_" not in f for f in families)  # the family is a token of the instance ids
        assert check_family(category, None) == CLASSIC
    with pytest.raises(InputValueError, match="known: classic"):
        make_shape("mug", family="teapot")
    with pytest.raises(InputValueError):
        check_family("teapot", None)


@pytest.mark.parametrize("category", CATEGORY_NAMES)
def test_family_none_is_the_classic_generator_unchanged(category):
    mesh = make_shape(category, seed=[0, 7], detail=0.5)
    assert _digest(mesh) == CLASSIC_DIGESTS[category]
    named = make_shape(category, seed=[0, 7], detail=0.5, family=CLASSIC)
    np.testing.assert_array_equal(named.vertices, mesh.vertices)
    np.testing.assert_array_equal(named.visual.face_colors, mesh.visual.face_colors)


@pytest.mark.parametrize("category", CATEGORY_NAMES)
def test_every_family_is_a_watertight_solid_in_the_canonical_frame(category):
    mean = np.array(CATEGORIES[category].mean_size)
    for family, mesh in _family_meshes(category).items():
        where = f"{category}/{family}"
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, where
        assert len(mesh.split(only_watertight=False)) == 1, where  # one piece: every part attached
        assert mesh.visual.kind == "face", where
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-8, err_msg=where)  # centred on its box
        # Proportions differ by family (a vertical mouse is tall, a tome thick), the size stays near the
        # category's: every extent within 0.25-2.5x the mean's, the diagonal within 0.6-1.8x.
        ratio = mesh.extents / mean
        assert np.all(ratio > 0.25) and np.all(ratio < 2.5), (where, ratio)
        assert 0.6 < np.linalg.norm(mesh.extents) / np.linalg.norm(mean) < 1.8, where


def _surface_distance(a, b, n: int = 3000) -> float:
    """Symmetric mean distance between two meshes scaled to unit box diagonal: points sampled on
    each, their exact distance to the other's triangles (open3d's raycasting scene)."""
    import open3d as o3d

    meshes = [m.copy() for m in (a, b)]
    for m in meshes:
        m.apply_scale(1.0 / np.linalg.norm(m.extents))
    total = 0.0
    for src, dst in ((meshes[0], meshes[1]), (meshes[1], meshes[0])):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(dst.vertices, np.float32)), o3d.core.Tensor(np.asarray(dst.faces, np.uint32)))
        points = trimesh.sample.sample_surface(src, n, seed=0)[0].astype(np.float32)
        total += 0.5 * float(scene.compute_distance(o3d.core.Tensor(points)).numpy().mean())
    return total


@pytest.mark.parametrize("category", CATEGORY_NAMES)
def test_families_differ_in_structure(category):
    """Every two families differ in shape, not only in colour: at unit box diagonal their surfaces are
    apart, and a structural statistic (box proportions, fill of the box and of the convex hull,
    Euler number) tells most pairs apart."""
    meshes = _family_meshes(category)
    stats = {f: np.concatenate([m.extents / np.linalg.norm(m.extents),
                                [m.volume / np.prod(m.extents), m.volume / m.convex_hull.volume]]) for f, m in meshes.items()}
    euler = {f: m.euler_number for f, m in meshes.items()}
    told_apart = 0
    pairs = [(a, b) for i, a in enumerate(meshes) for b in list(meshes)[i + 1:]]
    for a, b in pairs:
        # 0.1% of the diagonal: the closest pair on seeds (0..2, 36), a classic ball against a
        # basketball (the same sphere but for its grooves), is 0.17-0.22% apart; the other categories'
        # closest pairs are 0.7% (laptop classic/gaming, keyboard lowprofile/tilted) and more; one mesh
        # against itself is 0.
        distance = _surface_distance(meshes[a], meshes[b])
        assert distance > 0.001, (category, a, b, distance)
        told_apart += euler[a] != euler[b] or np.abs(stats[a] - stats[b]).max() > 0.03
    assert told_apart >= 0.5 * len(pairs), (category, told_apart, len(pairs))


@pytest.mark.parametrize("category", ["display", "laptop", "chair", "mug", "keyboard", "book", "ball", "plant"])
def test_families_keep_the_category_frame(category):
    """The frame rule for every family: +z up, the user at -x (screens face -x, a chair's back and a
    mug's handle at +x), a keyboard's and a book's long side along y."""
    for family, mesh in _family_meshes(category).items():
        where = f"{category}/{family}"
        ex = mesh.extents
        if category in ("display", "laptop"):
            parts, _ = shape_parts(category, np.random.default_rng(FAMILY_SEED), family)
            screen = _faces_of_color(mesh, [p for p in parts if p.role == "decal"][-1].color)
            assert screen.sum() > 100 and _area_normal(mesh, screen)[0] < -0.6, where
        elif category == "chair":
            high = mesh.vertices[:, 2] > mesh.bounds[0, 2] + 0.8 * ex[2]
            assert mesh.vertices[high, 0].mean() > 0.05 * ex[0], where  # the back is at +x
        elif category == "mug" and family != "tumbler":  # the tumbler has no handle
            axis = mesh.bounds[0, 0] + ex[1] / 2
            assert mesh.bounds[1, 0] - axis > ex[1] / 2 + 0.015, where
        elif category == "keyboard":
            assert ex[1] > ex[0] > ex[2] and ex[1] > 1.4 * ex[0], where
        elif category == "book":
            assert ex[1] > ex[0] > ex[2], where
        elif category == "ball":
            assert abs(ex[0] - ex[1]) < 0.02 * ex[0], where  # symmetric about z
        elif category == "plant":
            bottom = (mesh.face_normals[:, 2] < -0.99) & (mesh.triangles_center[:, 2] < mesh.bounds[0, 2] + 1e-3)
            assert mesh.area_faces[bottom].sum() > 1e-3, where  # the pot's flat foot is down

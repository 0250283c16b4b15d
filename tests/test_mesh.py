"""field_density_grid and extract_mesh on a field fitted to an analytic ellipsoid."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from prenom_warp.errors import InputValueError
from prenom_warp.field import NeRFArchitecture, ObjectField
from prenom_warp.mesh import extract_mesh, field_density_grid, mesh_density_grid
from prenom_warp.rays import ObjectState

ARCH = NeRFArchitecture(n_levels=8, log2_hashmap_size=12, base_resolution=8, per_level_scale=1.5, n_neurons=32)
CENTRE_N = np.array([0.5, 0.45, 0.55])  # ellipsoid centre, normalised frame
RADII_N = np.array([0.3, 0.25, 0.2])


def _log_density_target(points: torch.Tensor) -> torch.Tensor:
    """A smooth log-density: ~log(150) deep inside the ellipsoid, ~log(0.05) outside."""
    q = (((points - torch.tensor(CENTRE_N, dtype=torch.float32)) / torch.tensor(RADII_N, dtype=torch.float32)) ** 2).sum(1)
    return 2.0 + 3.0 * torch.tanh(8.0 * (1.0 - q))


@pytest.fixture(scope="module")
def fitted_field() -> ObjectField:
    """A field regressed directly on the analytic log-density, colour = position."""
    field = ObjectField(ARCH, seed=0)
    opt = torch.optim.Adam(field.parameters(), lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    g = torch.Generator().manual_seed(0)
    # Adam's second moments of rarely touched hash entries go denormal, which
    # slows the CPU several-fold; flushing them to zero changes nothing here.
    torch.set_flush_denormal(True)
    try:
        for _ in range(300):
            points = torch.rand(2048, 3, generator=g)
            raw = field.raw_outputs(points)
            target = _log_density_target(points)
            loss = ((raw[:, 3] - target) ** 2).mean() + ((torch.sigmoid(raw[:, :3]) - points) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    finally:
        torch.set_flush_denormal(False)  # torch's default
    return field


def _surface_level_points(n: int) -> np.ndarray:
    """Points on the analytic surface where density = 2.0: 2 + 3 tanh(8 (1 - q)) = log 2."""
    q = 1.0 - np.arctanh((np.log(2.0) - 2.0) / 3.0) / 8.0
    p = np.random.default_rng(0).normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return CENTRE_N + np.sqrt(q) * RADII_N * p


def _state() -> ObjectState:
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, -s, 0, 1.0], [s, c, 0, -2.0], [0, 0, 1, 0.3], [0, 0, 0, 1]])
    return ObjectState(T, np.array([0.4, 0.3, 0.5]))


def test_density_grid_is_vertex_aligned_ix_iy_iz(fitted_field):
    R = 9
    grid = field_density_grid(fitted_field, R, chunk=100)  # chunk < R^3: exercises chunking
    assert grid.shape == (R, R, R) and grid.dtype == torch.float32
    for i, j, k in [(0, 0, 0), (8, 0, 0), (0, 8, 0), (0, 0, 8), (2, 5, 7), (8, 8, 8)]:
        point = torch.tensor([[i, j, k]], dtype=torch.float32) / (R - 1)
        # Same network on the same point: equal up to batching-dependent rounding.
        torch.testing.assert_close(grid[i, j, k], fitted_field.density(point)[0], rtol=1e-5, atol=1e-6)


def test_extracted_mesh_matches_the_iso_surface(fitted_field):
    mesh = extract_mesh(fitted_field, resolution=48, threshold=2.0)
    v = np.asarray(mesh.vertices)
    assert v.min() >= 0.0 and v.max() <= 1.0
    assert mesh.volume > 0  # outward normals
    samples = np.asarray(mesh.sample(4000))
    truth = _surface_level_points(4000)
    cd = 0.5 * (cKDTree(truth).query(samples)[0].mean() + cKDTree(samples).query(truth)[0].mean())
    # Grid cell 1/47 ~ 0.021; fitted network error adds a little: well under a cell.
    assert cd < 0.01, cd
    colours = np.asarray(mesh.visual.vertex_colors)
    assert colours.shape == (len(v), 4) and colours.dtype == np.uint8
    # The field's colour was fitted to the position: vertex colours follow it.
    assert np.abs(colours[:, :3] / 255.0 - v).mean() < 0.05


def test_mesh_frames_are_the_normalised_mesh_mapped(fitted_field):
    state = _state()
    normalised = extract_mesh(fitted_field, resolution=24)
    in_object = extract_mesh(fitted_field, resolution=24, state=state)
    in_world = extract_mesh(fitted_field, resolution=24, state=state, world=True)
    expected_object = (np.asarray(normalised.vertices) - 0.5) * state.size
    np.testing.assert_allclose(in_object.vertices, expected_object, rtol=0, atol=1e-12)
    R, t = state.T_world_object[:3, :3], state.T_world_object[:3, 3]
    np.testing.assert_allclose(in_world.vertices, expected_object @ R.T + t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(in_world.faces, normalised.faces)
    assert in_world.volume > 0  # a rigid map keeps the winding


def test_no_surface_is_a_clear_error():
    fresh = ObjectField(ARCH, seed=0)  # density ~ exp(0) = 1 everywhere, below 2
    with pytest.raises(InputValueError, match="never crosses"):
        extract_mesh(fresh, resolution=16)
    with pytest.raises(InputValueError, match="state"):
        extract_mesh(fresh, resolution=16, world=True)
    with pytest.raises(InputValueError, match="resolution"):
        field_density_grid(fresh, 1)


def test_density_on_every_box_face_is_no_surface_not_a_crash():
    """Dense on all six faces, empty inside: the cavity fill fills the box, which is "no surface".

    (skimage's marching cubes raised a bare ValueError here: the mapper's meshing crashed on such a field.)
    """
    field = ObjectField(ARCH, seed=0)
    field.density = lambda p: 10.0 * ((p.min(dim=1).values < 0.1) | (p.max(dim=1).values > 0.9)).float()
    with pytest.raises(InputValueError, match="fills the whole box"):
        extract_mesh(field, resolution=16, threshold=2.0)
    assert len(extract_mesh(field, resolution=16, threshold=2.0, fill_cavities=False).faces) > 0  # the faces' inner side


def test_close_box_faces_closes_an_object_that_fills_the_box_up_to_its_faces():
    """Dense below z = 0.5 (an object filling its box's lower half): open, only the top plane; closed, a
    watertight half box whose faces lie on the box's faces."""
    field = ObjectField(ARCH, seed=0)
    field.density = lambda p: 10.0 * (p[:, 2] < 0.5).float()
    open_mesh = extract_mesh(field, resolution=17, threshold=2.0)
    assert np.allclose(np.asarray(open_mesh.vertices)[:, 2], 0.5, atol=1.0 / 16)  # one plane: no box faces
    assert not open_mesh.is_watertight
    closed = extract_mesh(field, resolution=17, threshold=2.0, close_box_faces=True)
    v = np.asarray(closed.vertices)
    assert closed.is_watertight and closed.volume > 0  # outward normals
    assert v.min() == 0.0 and v[:, :2].max() == 1.0  # on the box's faces, not beyond
    # The top plane sits between the grid vertices at z = 0.5 - 1/32 and 0.5 + 1/32 (as in the open mesh).
    assert closed.volume == pytest.approx(np.asarray(open_mesh.vertices)[:, 2].mean(), abs=1e-6)


@pytest.mark.parametrize("close_box_faces", [False, True])
def test_mesh_density_grid_is_extract_meshs_geometry(close_box_faces):
    """The grid-level marching cubes (what a prior's M_k is made of) gives extract_mesh's vertices and faces."""
    field = ObjectField(ARCH, seed=0)
    field.density = lambda p: 10.0 * (p[:, 2] < 0.5).float() * (p[:, 0] < 0.7).float()
    mesh = extract_mesh(field, resolution=17, threshold=2.0, close_box_faces=close_box_faces)
    vertices, faces = mesh_density_grid(field_density_grid(field, 17).numpy(), 2.0, close_box_faces=close_box_faces)
    assert vertices.dtype == np.float64 and faces.dtype == np.int64
    np.testing.assert_array_equal(vertices, np.asarray(mesh.vertices))
    np.testing.assert_array_equal(faces, np.asarray(mesh.faces))


def test_mesh_density_grid_refuses_a_grid_that_is_not_a_cube():
    with pytest.raises(InputValueError, match=r"\(R, R, R\)"):
        mesh_density_grid(np.zeros((4, 4, 5), np.float32))
    with pytest.raises(InputValueError, match="never crosses"):
        mesh_density_grid(np.ones((4, 4, 4), np.float32), 2.0)


def _shell_grid(resolution: int, open_top: bool) -> np.ndarray:
    """A hollow spherical shell (density 10 in the wall, 0 elsewhere), optionally cut open at the top."""
    x = np.linspace(0.0, 1.0, resolution)
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    r = np.sqrt((X - 0.5) ** 2 + (Y - 0.5) ** 2 + (Z - 0.5) ** 2)
    wall = (r > 0.25) & (r < 0.35)
    if open_top:
        wall &= Z < 0.75  # a bowl: the inside now reaches the box through the top
    return np.where(wall, 10.0, 0.0).astype(np.float32)


def test_fill_enclosed_cavities_fills_a_closed_shell_and_keeps_an_open_one():
    from skimage.measure import marching_cubes

    from prenom_warp.mesh import fill_enclosed_cavities

    closed = _shell_grid(40, open_top=False)
    filled = fill_enclosed_cavities(closed, 2.0)
    centre = (20, 20, 20)
    assert closed[centre] == 0.0 and filled[centre] == 10.0  # the inside of the ball is solid now
    assert filled[0, 0, 0] == 0.0  # the outside is untouched
    np.testing.assert_array_equal(filled[closed > 2.0], closed[closed > 2.0])
    # The inner sphere is gone: every vertex of the mesh sits on the outer radius.
    v, _, _, _ = marching_cubes(filled, level=2.0, spacing=(1 / 39,) * 3)
    r = np.linalg.norm(v - 0.5, axis=1)
    assert r.min() > 0.3 and r.max() < 0.4
    v_raw, _, _, _ = marching_cubes(closed, level=2.0, spacing=(1 / 39,) * 3)
    assert np.linalg.norm(v_raw - 0.5, axis=1).min() < 0.27  # the raw grid has the inner sphere

    bowl = _shell_grid(40, open_top=True)
    np.testing.assert_array_equal(fill_enclosed_cavities(bowl, 2.0), bowl)  # its inside is seen from outside


def test_extract_mesh_fills_cavities_unless_asked_not_to(fitted_field):
    filled = extract_mesh(fitted_field, resolution=32)
    raw = extract_mesh(fitted_field, resolution=32, fill_cavities=False)
    # The fitted ellipsoid is solid: filling changes nothing there.
    np.testing.assert_allclose(filled.vertices, raw.vertices, rtol=0, atol=0)
    with pytest.raises(InputValueError, match="R, R, R"):
        from prenom_warp.mesh import fill_enclosed_cavities

        fill_enclosed_cavities(np.zeros((4, 4)), 2.0)


def test_fill_seals_pinholes_but_not_openings():
    from prenom_warp.mesh import fill_enclosed_cavities

    shell = _shell_grid(40, open_top=False)
    leaky = shell.copy()
    # A pinhole: one vertex-wide channel from the centre straight out through the wall.
    leaky[20, 20, 20:] = 0.0
    assert fill_enclosed_cavities(leaky, 2.0, seal_gaps=0)[20, 20, 15] == 0.0  # the inside reaches the border
    sealed = fill_enclosed_cavities(leaky, 2.0, seal_gaps=1)
    assert sealed[20, 20, 15] == 10.0 and sealed[20, 20, 20] == 10.0
    assert sealed[0, 0, 0] == 0.0
    bowl = _shell_grid(40, open_top=True)  # an opening much wider than two vertices stays open
    np.testing.assert_array_equal(fill_enclosed_cavities(bowl, 2.0, seal_gaps=1), bowl)
    with pytest.raises(InputValueError, match="seal_gaps"):
        fill_enclosed_cavities(shell, 2.0, seal_gaps=-1)

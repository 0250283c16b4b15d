"""Canonicalisation's choice between yaw hypotheses: where the prior mesh is scored, the half-turn
hypothesis, and the fall-back to the coarse state when the hypotheses are too close to call.

The sweep, ICP and long-side steps are tested in tests/test_mapping.py; the accuracy over many
rendered shapes is measured by benchmarks/eval_canonicalisation.py (docs/mapping.md).
"""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
import trimesh

from prenom_warp.base.errors import InputValueError
from prenom_warp.core.metrics import sample_surface
from prenom_warp.data.datasets.fusion import backproject
from prenom_warp.data.render import RaycastRenderer, RenderObject, intrinsics_from_fov, look_at
from prenom_warp.mapping import canonicalisation as canon
from prenom_warp.mapping import object_state as ostate

# The canonicalisation before scores were taken at the ICP's alignment: the prior mesh scored at the
# box refit to the cloud, no half-turn hypothesis, free space weighted 1, no ambiguity check.
BOX_PLACED = dict(score_placement="box", flip_hypothesis=False, free_space_weight=1.0, ambiguity_margin=0.0)
# The numpy ICP (the torch backend's fit), 20 iterations: a noisy cloud's trimmed ICP seldom meets the
# convergence test, and a box's fit is settled well before.
FAST_ICP = dict(icp_backend="numpy", icp_iterations=20)


def _wrap(angle_deg: float) -> float:
    return float((angle_deg + 180.0) % 360.0 - 180.0)


def _pose(yaw_deg: float, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = ostate.yaw_rotation(np.radians(yaw_deg))
    T[:3, 3] = t
    return T


def _ring_views(mesh, T, n_views=12, width=160, height=120, seed=0):
    """``mesh`` at ``T`` seen by ``n_views`` RGB-D cameras all round (as benchmarks/eval_canonicalisation.py):
    the fused world cloud and the views, pixels that miss the shape at 10 m (the room behind)."""
    rng = np.random.default_rng(seed)
    largest = float(mesh.extents.max())
    centre = T[:3, 3]
    azimuths = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(n_views) / n_views
    elevations = np.radians(rng.uniform(20.0, 45.0, n_views))
    radii = rng.uniform(1.5, 2.2, n_views) * largest
    poses = np.stack([look_at(centre + r * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]), centre)
                      for a, e, r in zip(azimuths, elevations, radii)])
    K = intrinsics_from_fov(width, height, 50.0)
    result = RaycastRenderer([RenderObject(mesh, T, 1, "object")], device="cpu").render(K, poses, face_index=False)
    seen = result.instance_mask == 1
    points = np.concatenate([backproject(result.depth[i], K, poses[i], seen[i]) for i in range(n_views)])
    views = [types.SimpleNamespace(depth=np.where(seen[i], result.depth[i], 10.0).astype(np.float32), intrinsics=K,
                                   T_world_camera=poses[i]) for i in range(n_views)]
    return points, views


def _box_prior(extents=(0.15, 0.22, 0.03), category="book"):
    """A prior that a box fits at every half turn: a constant grid and a box mesh (what a book's prior nearly is)."""
    box = trimesh.creation.box(extents=extents)
    vertices = (box.vertices - box.bounds[0]) / box.extents
    return types.SimpleNamespace(category=category, density_grid=np.full((16, 16, 16), 100.0, np.float32),
                                 mesh_vertices=vertices.astype(np.float32), mesh_faces=np.asarray(box.faces), symmetric=False), box


def test_new_settings_are_validated():
    for bad in (dict(score_placement="mesh"), dict(flip_hypothesis="yes"), dict(ambiguity_margin=-0.1),
                dict(ambiguity_margin=float("nan")), dict(ambiguity_margin=True)):
        with pytest.raises(InputValueError, match=next(iter(bad))):
            canon.CanonicalisationConfig(**bad)


def test_the_demo_display_keeps_its_front():
    """The demo's second display (display_0011, turned 98.4 degrees), seen all round: scored at the box refit to
    the cloud, the prior mesh fits it best turned back to front (its panel sits further back in its box than
    the prior's mean panel); scored where the ICP aligned it, the neck and tilt decide, and it keeps its front."""
    from prenom_warp.data.shapes import ProceduralShapes
    from prenom_warp.priors import find_prior

    prior = find_prior("display")
    if prior is None:
        pytest.skip("no display prior")
    source = ProceduralShapes("display", n_instances=40, seed=0)  # the demo's shapes
    mesh = source.mesh("display_0011")
    mesh.apply_scale(source.spec.mean_diagonal / float(np.linalg.norm(mesh.extents)))
    yaw = 98.4
    points, views = _ring_views(mesh, _pose(yaw, [0.0, 0.0, mesh.extents[2] / 2.0]))
    points = points[np.random.default_rng(0).choice(len(points), min(len(points), 8000), replace=False)]
    coarse = ostate.box_from_points(points, ostate.estimate_yaw(points, [])[0])
    before = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**BOX_PLACED, **FAST_ICP), views=views)
    after = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**FAST_ICP), views=views)
    assert abs(_wrap(before.yaw_deg - yaw)) > 150.0, before.hypotheses  # the failure this guards against
    assert after.fallback is None and abs(_wrap(after.yaw_deg - yaw)) < 10.0, after.hypotheses
    assert after.margin >= canon.CanonicalisationConfig().ambiguity_margin
    assert abs(_wrap(after.runner_up_yaw_deg - yaw)) > 150.0  # the close call was the half turn


def test_a_half_turn_tie_falls_back_to_the_coarse_state():
    """A box under a box prior: the long-side check leaves the two half turns, which score alike; no side is
    committed to, and the coarse state comes back (turned to the book's long side y where the coarse yaw had it
    along x). Without the check the first of the tied hypotheses is taken."""
    prior, box = _box_prior()
    for yaw in (30.0, -100.0):
        T = _pose(yaw, [0.2, -0.1, 0.015])
        points = sample_surface(box, 3000, 1) @ T[:3, :3].T + T[:3, 3]
        # Depth noise (3 mm): the distances then differ between the half turns by the reference samples'
        # placement alone, a fraction of a per cent (noise-free they differ by up to 2 %).
        points = points + np.random.default_rng(1).normal(0.0, 0.003, points.shape)
        coarse_yaw = ostate.estimate_yaw(points, [])[0]  # in [-45, 45): the long side along x or y
        coarse = ostate.box_from_points(points, coarse_yaw)
        result = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**FAST_ICP))
        assert result.fallback == "coarse" and result.margin < canon.CanonicalisationConfig().ambiguity_margin
        assert result.icp == "skipped" and len(result.hypotheses) >= 2
        assert result.state.size[1] > result.state.size[0]  # the book's long side, y
        # the coarse box, its axes relabelled by a quarter turn at most
        turn = _wrap(result.yaw_deg - np.degrees(coarse_yaw))
        assert min(abs(turn), abs(abs(turn) - 90.0)) < 1e-6
        np.testing.assert_allclose(np.sort(result.state.size), np.sort(coarse.size), atol=1e-6)
        np.testing.assert_allclose(result.state.T_world_object[:3, 3], coarse.T_world_object[:3, 3], atol=1e-6)
        assert abs(_wrap(result.yaw_deg - yaw + 90.0) % 180.0 - 90.0) < 5.0  # the coarse yaw's error, up to the half turn
        info = json.loads(json.dumps(result.info()))
        assert info["fallback"] == "coarse" and info["margin"] == pytest.approx(result.margin)
        committed = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**FAST_ICP, ambiguity_margin=0.0))
        assert committed.fallback is None and committed.state is not coarse and committed.margin == result.margin


def test_the_half_turn_joins_the_hypotheses():
    """With the sweep's maximum alone and no box turns, its half turn is added (source "flip"), so that the
    ambiguity check sees the other side; off, the sweep's yaw is all there is."""
    prior, box = _box_prior(category="my_own")
    T = _pose(20.0, [0.0, 0.0, 0.015])
    points = sample_surface(box, 2000, 2) @ T[:3, :3].T + T[:3, 3]
    coarse = ostate.box_from_points(points, 0.0)
    settings = dict(n_hypotheses=2, box_hypotheses=False, icp=False, ambiguity_margin=0.0)
    with_flip = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**settings))
    flips = [h for h in with_flip.hypotheses if h["source"] == "flip"]
    sweeps = [h for h in with_flip.hypotheses if h["source"] == "sweep"]
    assert len(flips) == 1 and all(abs(_wrap(flips[0]["sweep_yaw_deg"] - s["sweep_yaw_deg"])) > 30.0 for s in sweeps)
    without = canon.canonicalise(points, coarse, prior, canon.CanonicalisationConfig(**settings, flip_hypothesis=False))
    # A constant grid's sweep has no local maximum: its first yaw alone, nothing to compare it with.
    assert without.hypotheses == [] and without.margin is None


def test_the_aligned_state_is_the_icp_alignment():
    """refine_with_icp's aligned_state: the input box moved by the ICP's yaw and translation (the state it
    returns keeps the yaw, its box refit to the cloud)."""
    prior, box = _box_prior(extents=(0.3, 0.12, 0.1), category="my_own")
    T = _pose(15.0, [0.4, 0.1, 0.05])
    points = sample_surface(box, 3000, 3) @ T[:3, :3].T + T[:3, 3]
    start = ostate.box_from_points(points, np.radians(12.0))
    start = type(start)(_pose(0.0, [0.02, 0.0, 0.0]) @ start.T_world_object, start.size)  # 2 cm off along world x
    state, info = canon.refine_with_icp(points, start, prior.mesh_vertices, prior.mesh_faces,
                                        canon.CanonicalisationConfig(**FAST_ICP))
    aligned = info["aligned_state"]
    assert info["icp"] == "accepted"
    up = np.eye(3)
    assert abs(_wrap(np.degrees(ostate.state_yaw(aligned, up) - ostate.state_yaw(state, up)))) < 1e-6
    assert abs(np.degrees(ostate.state_yaw(aligned, up)) - 15.0) < 1.5
    moved = np.linalg.norm(aligned.T_world_object[:3, 3] - start.T_world_object[:3, 3])
    assert moved == pytest.approx(info["icp_translation"]) and moved > 0.01
    np.testing.assert_allclose(aligned.T_world_object[:3, 3], T[:3, 3], atol=3e-3)
    np.testing.assert_allclose(aligned.size, start.size)

"""The scenes have the documented frames, sizes, clamps and grippers; the liver rests on its support, tied along
its posterior band to its ligament, at any resolution, and a lobe lifts. A user mesh becomes a scene."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sim import dimensions as dim
from sim import geometry
from sim.io import winding_number
from sim.mesh import MeshError, barycentric, boundary_faces, closest_points_on_triangles, signed_volumes
from sim.scenes import SCENE_NAMES, make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(name) for name in SCENE_NAMES}


# ---------------------------------------------------------------------------- patch


def test_patch_frame_and_size(scenes):
    s = scenes["patch"]
    x = s.mesh.nodes
    np.testing.assert_allclose(x[:, :2].min(axis=0), [-0.05, -0.05], atol=1e-12)
    np.testing.assert_allclose(x[:, :2].max(axis=0), [0.05, 0.05], atol=1e-12)
    assert x[:, 2].min() + x[:, 2].max() == pytest.approx(0.0, abs=1e-12)  # mid-surface z = 0
    assert 1e-3 <= np.ptp(x[:, 2]) <= 5e-3  # "a few millimetres thick"
    assert s.planar and len(s.gripper_points) == 1
    assert s.support_height < x[:, 2].min() + 1e-12  # the support does not cut the patch


def test_patch_clamped_at_its_four_corners(scenes):
    s = scenes["patch"]
    corners = np.array([[sx * 0.05, sy * 0.05, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    np.testing.assert_allclose(np.sort(s.anchor_points, axis=0), np.sort(corners, axis=0))
    fixed = s.mesh.nodes[s.fixed]
    d = np.linalg.norm(fixed[:, None] - corners[None], axis=2)  # (F, 4)
    assert np.all(d.min(axis=1) <= 0.004)  # every clamped node is at a corner ...
    assert np.all(d.min(axis=0) <= 0.002)  # ... and every corner is clamped


def test_patch_gripper_on_boundary(scenes):
    s = scenes["patch"]
    p = s.gripper_points[0]
    assert max(abs(p[0]), abs(p[1])) == pytest.approx(0.05)
    grasped = s.grasped_nodes(p)
    assert len(grasped) >= 1 and not np.isin(grasped, s.fixed).any()
    lo, hi = s.workspace
    assert np.all(lo <= p) and np.all(p <= hi)


# ---------------------------------------------------------------------------- liver


def _liver_nodes(scene) -> np.ndarray:
    """Node indices of the liver (the ligament strip's follow them)."""
    assert scene.tissue_nodes is not None
    return np.asarray(scene.tissue_nodes)


@pytest.mark.parametrize("name", ["liver", "triangulation", "liver-fine"])
def test_liver_frame_and_size(scenes, name):
    s = scenes[name]
    v = s.surface_vertices
    size = np.ptp(v, axis=0)
    # about 25 x 15 x 8 cm, longest axis x
    np.testing.assert_allclose(size, [0.25, 0.15, 0.08], rtol=0.1)
    assert np.argmax(size) == 0
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    np.testing.assert_allclose(centre[:2], [0.0, 0.0], atol=1e-3)  # centred in x and y
    # its flat lower surface on the support z = 0
    assert v[:, 2].min() == pytest.approx(0.0, abs=5e-4)
    assert s.support_height == 0.0
    liver = _liver_nodes(s)
    assert s.mesh.nodes[liver, 2].min() == pytest.approx(0.0, abs=1e-12)
    # the tet mesh fills the display surface: volumes within 10%
    closed = trimesh.Trimesh(v, s.surface_faces, process=False)
    liver_tets = np.all(np.isin(s.mesh.tets, liver), axis=1)
    vol = signed_volumes(s.mesh.nodes, s.mesh.tets[liver_tets]).sum()
    assert vol == pytest.approx(closed.volume, rel=0.1)
    assert closed.is_watertight and closed.volume > 0  # outward-wound, closed display surface


def test_local_to_scene_shift_centres_the_surface():
    surf = geometry.liver_surface()
    np.testing.assert_allclose(geometry.liver_shift(surf), dim.LIVER_LOCAL_TO_SCENE, atol=1e-12)
    shipped = trimesh.load(geometry.ASSET_DIR / "liver_surface.obj", process=False, force="mesh")
    np.testing.assert_allclose(shipped.vertices, surf.vertices + dim.LIVER_LOCAL_TO_SCENE, atol=1e-8)


def test_resolution_is_a_scene_parameter(scenes):
    coarse, fine = scenes["liver"], scenes["liver-fine"]
    n_coarse = np.all(np.isin(coarse.mesh.tets, coarse.tissue_nodes), axis=1).sum()
    n_fine = np.all(np.isin(fine.mesh.tets, fine.tissue_nodes), axis=1).sum()
    assert 1200 <= n_coarse <= 2000  # the CPU cost of every rollout scales with this
    assert n_fine >= 6000  # the CUDA default: at least 6,000 liver tets
    assert (coarse.cell, fine.cell) == (dim.LIVER_CELL, dim.LIVER_FINE_CELL)
    s12 = make_scene("liver@12mm")
    assert s12.cell == pytest.approx(0.012) and s12.name == "liver@12mm"
    assert make_scene("triangulation@12mm").name == "triangulation@12mm"
    with pytest.raises(ValueError, match="out of range"):
        make_scene("liver@1mm")
    m = coarse.material
    assert (m.youngs_modulus, m.poisson_ratio, m.density) == (5e3, 0.45, 1060.0)
    assert np.all(signed_volumes(coarse.mesh.nodes, coarse.mesh.tets) > 0)


@pytest.mark.parametrize("name", ["liver", "liver-fine"])
def test_liver_display_surface_is_embedded(scenes, name):
    s = scenes[name]
    model = s.build()
    tet, w = s.embed(s.surface_vertices, model)
    rebuilt = np.einsum("pk,pki->pi", w, model.rest_positions_np[model.tets_np[tet]])
    np.testing.assert_allclose(rebuilt, s.surface_vertices, atol=1e-9)
    liver = _liver_nodes(s)
    assert np.all(np.isin(model.tets_np[tet], liver))  # embedded in the liver, not in the ligament strip
    liver_tets = np.all(np.isin(model.tets_np, liver), axis=1)
    # inside its tet or just outside: the grid's cells stair-step around the smooth surface; the affine
    # extension of the tet carries them
    assert w.min() > -0.6
    boundary = trimesh.Trimesh(model.rest_positions_np, boundary_faces(model.tets_np[liver_tets]), process=False)
    outside = winding_number(s.surface_vertices, boundary) < 0.5
    gap = np.linalg.norm(closest_points_on_triangles(s.surface_vertices[outside], boundary.triangles)
                         - s.surface_vertices[outside], axis=1)  # fmt: skip
    assert gap.max(initial=0.0) < 0.6 * s.cell


@pytest.mark.parametrize("name", ["liver", "liver-fine"])
def test_liver_clamps_and_ligament(scenes, name):
    s = scenes[name]
    x = s.mesh.nodes
    liver = _liver_nodes(s)
    clamp = np.intersect1d(s.fixed, liver)
    assert len(clamp) >= 3
    # one corner: the clamped liver nodes lie together near the tip of the left lobe (+x)
    assert np.ptp(x[clamp], axis=0).max() <= 0.05
    assert x[clamp, 0].min() > 0.08
    assert np.linalg.norm(x[clamp] - s.anchor_points[0], axis=1).max() <= dim.LIVER_CLAMP_RADIUS + 1e-9
    # the ligament strip is clamped only along its posterior (outer) edge and ends, behind the liver
    strip = np.setdiff1d(np.arange(len(x)), liver)
    held = np.intersect1d(s.fixed, strip)
    assert len(held) > 0 and len(held) < len(strip) / 2
    edge = geometry.posterior_edge_y(x[held, 0] - dim.LIVER_LOCAL_TO_SCENE[0]) + dim.LIVER_LOCAL_TO_SCENE[1]
    assert np.all(x[held, 1] >= edge - 1e-9)


@pytest.mark.parametrize("name", ["liver", "liver-fine"])
def test_liver_tied_only_along_its_posterior_band(scenes, name):
    s = scenes[name]
    a = s.attachments
    x = s.mesh.nodes
    pa = np.einsum("ak,aki->ai", a.weights_a, x[a.nodes_a])
    pb = np.einsum("ak,aki->ai", a.weights_b, x[a.nodes_b])
    np.testing.assert_allclose(pa, pb, atol=1e-9)  # coincide at rest (eq. 6)
    liver = _liver_nodes(s)
    assert np.all(np.isin(a.nodes_a, liver)) and not np.any(np.isin(a.nodes_b, liver))  # liver to strip
    np.testing.assert_allclose(pa[:, 2], 0.0, atol=1e-9)  # on the lower surface
    edge = geometry.posterior_edge_y(pa[:, 0] - dim.LIVER_LOCAL_TO_SCENE[0]) + dim.LIVER_LOCAL_TO_SCENE[1]
    assert np.all(pa[:, 1] >= edge - dim.LIGAMENT_BAND - 1e-9)  # only the posterior band is tied
    lower = np.abs(x[liver, 2]) < 1e-9
    assert 10 <= len(a) < 0.5 * lower.sum()  # most of the lower surface only rests on the support
    assert np.all(s.tet_stiffness_scale[~np.all(np.isin(s.mesh.tets, liver), axis=1)] == dim.LIGAMENT_STIFFNESS_SCALE)


def test_grippers_and_anchor_of_triangulation(scenes):
    s = scenes["triangulation"]
    assert len(s.gripper_points) == 2 and len(s.anchor_points) == 1
    liver = _liver_nodes(s)
    liver_fixed = np.intersect1d(s.fixed, liver)
    assert len(liver_fixed) == 1  # one anchor node on the liver, the rest of `fixed` is the ligament strip's edge
    np.testing.assert_allclose(s.mesh.nodes[liver_fixed[0]], s.anchor_points[0])
    assert s.anchor_points[0, 2] > 0.03  # on the upper surface
    model = s.build()
    assert model.num_grippers == 2
    g = model.grasp_gripper_np
    assert set(g.tolist()) == {0, 1}
    assert len(np.unique(model.grasp_node_np)) == len(model.grasp_node_np)  # no node held twice
    assert not np.isin(model.grasp_node_np, s.fixed).any()
    for p in s.gripper_points:  # grippers on the displayed tissue, inside the workspace
        assert np.linalg.norm(s.surface_vertices - p, axis=1).min() < 1e-9
        lo, hi = s.workspace
        assert np.all(lo <= p) and np.all(p <= hi)


@pytest.mark.parametrize("name", ["liver", "triangulation"])
def test_liver_rests_on_support_and_stays_tied(scenes, name):
    s = scenes[name]
    model = s.build()
    solver = XPBDSolver(model)
    state, control = make_state(model), make_control(model)
    for _ in range(25):  # 0.5 s under gravity
        solver.step(state, state, control, 0.02)
    x = state.positions.numpy()[0].astype(float)
    assert np.all(np.isfinite(x))
    assert x[:, 2].min() > -1e-4  # does not fall through the support plane z = 0
    a = s.attachments
    pa = np.einsum("ak,aki->ai", a.weights_a, x[a.nodes_a])
    pb = np.einsum("ak,aki->ai", a.weights_b, x[a.nodes_b])
    assert np.linalg.norm(pa - pb, axis=1).max() < 1e-3  # the band stays tied to the ligament strip
    sag = np.linalg.norm(x - model.rest_positions_np, axis=1).max()
    assert 1e-4 < sag < 0.02  # it does settle a little under its weight, and no more than 2 cm


def test_a_lobe_lifts_and_retracts_several_centimetres(scenes):
    """The default grasp lifts the right lobe 35 mm up and back toward the diaphragm; the tissue 30 mm away follows
    (it does not tent around the jaw). The tissue next to the jaw is measured: at 35 mm it is over the 0.2 limit
    (0.32 on this grid), under the 0.38 at which liver tissue fails, the jaw's own mean strain alike, at a few N."""
    from control.plant import Plant

    s = scenes["liver"]
    plant = Plant(s)
    g0 = plant.gripper_positions()[0]
    d = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    start = plant.positions()
    for k in range(1, 15):  # 35 mm at 2.5 mm per step
        plant.step(g0 + d * 0.0025 * k)
    for _ in range(10):
        plant.step(g0 + d * 0.035)
    diag = plant.diagnostics()
    tet, w = s.embed(s.surface_vertices, plant.model)
    moved = np.einsum("vk,vkj->vj", w, (plant.positions() - start)[plant.model.tets_np[tet]])
    near = np.abs(np.linalg.norm(s.surface_vertices - g0, axis=1) - 0.03) < 0.005
    assert np.median(moved[near] @ d) > 0.015  # the tissue 30 mm from the grasp moves over 15 mm with it
    assert 0.2 < diag.peak_strain < 0.38 and 0.2 < diag.max_jaw_strain < 0.38 and diag.max_force < 8.0
    c = plant.model.rest_positions_np[plant.model.tets_np[diag.peak_tet]].mean(axis=0)
    assert np.linalg.norm(c - s.gripper_points[0]) < s.jaw_radius + 0.01  # the peak lies next to the jaw


def test_grippers_hold_the_liver_not_the_ligament(scenes):
    s = scenes["liver"]
    strip = np.setdiff1d(np.arange(len(s.mesh.nodes)), _liver_nodes(s))
    behind = s.mesh.nodes[strip[np.argmax(s.mesh.nodes[strip, 1])]]  # over the strip, beyond the liver's outline
    grasped = s.grasped_nodes(behind)
    assert len(grasped) >= 1 and np.all(np.isin(grasped, _liver_nodes(s)))


# ---------------------------------------------------------------------------- user meshes


def test_scene_from_user_surface(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    ball.export(tmp_path / "ball.obj")
    s = make_scene(str(tmp_path / "ball.obj"))
    assert s.name == "ball" and len(s.fixed) > 0 and len(s.gripper_points) == 1
    model = s.build()
    solver = XPBDSolver(model)
    state, control = make_state(model), make_control(model)
    solver.step(state, state, control, 0.02)
    assert np.all(np.isfinite(state.positions.numpy()))
    tet, w = barycentric(s.surface_vertices, model.rest_positions_np, model.tets_np)
    assert len(tet) == len(ball.vertices)


def test_unknown_scene_names_allowed_values():
    with pytest.raises(ValueError, match=r"'kidney' is not one of patch, liver, liver-fine, triangulation"):
        make_scene("kidney")
    with pytest.raises(MeshError, match="does not exist"):
        make_scene("no/such/liver.obj")


def test_with_grippers(scenes):
    s = scenes["patch"].with_grippers([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    assert s.build().num_grippers == 2
    assert len(scenes["patch"].gripper_points) == 1  # the original is unchanged

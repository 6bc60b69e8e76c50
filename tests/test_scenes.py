"""The three scenes have the documented frames, sizes, clamps and grippers, and the liver rests on
its support and stays attached to its fascia bed under gravity. A user mesh becomes a scene."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from assets import generate as gen
from sim.io import load_mesh, winding_number
from sim.mesh import MeshError, barycentric, boundary_faces, closest_points_on_triangles, signed_volumes
from sim.scenes import SCENE_NAMES, make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(name) for name in SCENE_NAMES}


def _liver_nodes(scene) -> np.ndarray:
    """Node indices of the liver: the scene's first nodes, those of assets/liver.msh (the bed's follow)."""
    n = len(load_mesh(gen.ASSET_DIR / "liver.msh").nodes)
    np.testing.assert_allclose(scene.mesh.nodes[:n], load_mesh(gen.ASSET_DIR / "liver.msh").nodes)
    return np.arange(n)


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


@pytest.mark.parametrize("name", ["liver", "triangulation"])
def test_liver_frame_and_size(scenes, name):
    s = scenes[name]
    v = s.surface_vertices
    size = np.ptp(v, axis=0)
    # about 25 x 15 x 8 cm, longest axis x
    np.testing.assert_allclose(size, [0.25, 0.15, 0.08], rtol=0.1)
    assert np.argmax(size) == 0
    centre = 0.5 * (v.min(axis=0) + v.max(axis=0))
    np.testing.assert_allclose(centre[:2], [0.0, 0.0], atol=1e-3)  # centred in x and y
    # its back on the 8 mm bed, the bed's underside on the support z = 0
    assert v[:, 2].min() == pytest.approx(gen.BED_THICKNESS, abs=5e-4)
    assert s.support_height == 0.0
    assert s.mesh.nodes[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    liver = _liver_nodes(s)
    assert s.mesh.nodes[liver, 2].min() == pytest.approx(gen.BED_THICKNESS, abs=1e-9)
    # the tet mesh fills the display surface: volumes within 10%
    closed = trimesh.Trimesh(v, s.surface_faces, process=False)
    liver_tets = np.all(np.isin(s.mesh.tets, liver), axis=1)
    vol = signed_volumes(s.mesh.nodes, s.mesh.tets[liver_tets]).sum()
    assert vol == pytest.approx(closed.volume, rel=0.1)
    assert closed.is_watertight and closed.volume > 0  # outward-wound, closed display surface


def test_liver_tet_budget_and_material(scenes):
    s = scenes["liver"]
    assert 1000 <= len(s.mesh.tets) <= 1600  # the CPU cost of every rollout scales with this
    m = s.material
    assert (m.youngs_modulus, m.poisson_ratio, m.density) == (5e3, 0.45, 1060.0)
    assert np.all(signed_volumes(s.mesh.nodes, s.mesh.tets) > 0)


def test_liver_display_surface_is_embedded(scenes):
    s = scenes["liver"]
    model = s.build()
    tet, w = s.embed(s.surface_vertices, model)
    rebuilt = np.einsum("pk,pki->pi", w, model.rest_positions_np[model.tets_np[tet]])
    np.testing.assert_allclose(rebuilt, s.surface_vertices, atol=1e-9)
    liver = _liver_nodes(s)
    assert np.all(np.isin(model.tets_np[tet], liver))  # embedded in the liver, not in the bed
    liver_tets = np.all(np.isin(model.tets_np, liver), axis=1)
    # inside its tet or just outside: the grid's cells (18 mm) stair-step around the smooth surface,
    # measured up to 8.6 mm outside (min weight -0.48); the affine extension of the tet carries them
    assert w.min() > -0.6
    boundary = trimesh.Trimesh(model.rest_positions_np, boundary_faces(model.tets_np[liver_tets]), process=False)
    outside = winding_number(s.surface_vertices, boundary) < 0.5
    gap = np.linalg.norm(closest_points_on_triangles(s.surface_vertices[outside], boundary.triangles)
                         - s.surface_vertices[outside], axis=1)  # fmt: skip
    assert gap.max(initial=0.0) < 0.6 * gen.LIVER_CELL


def test_liver_clamps(scenes):
    s = scenes["liver"]
    x = s.mesh.nodes
    liver = _liver_nodes(s)
    clamp = np.intersect1d(s.fixed, liver)
    assert len(clamp) >= 3
    # one corner: the clamped liver nodes lie together near the tip of the left lobe (+x)
    assert np.ptp(x[clamp], axis=0).max() <= 0.05
    assert x[clamp, 0].min() > 0.08
    assert np.linalg.norm(x[clamp] - s.anchor_points[0], axis=1).max() <= 0.025 + 1e-9
    # the bed's rim is clamped, nothing else of the bed
    bed = np.setdiff1d(np.arange(len(x)), liver)
    rim = np.intersect1d(s.fixed, bed)
    ex, ey = gen.BED_HALF_EXTENT
    on_rim = (np.abs(np.abs(x[rim, 0]) - ex) < 1e-9) | (np.abs(np.abs(x[rim, 1]) - ey) < 1e-9)
    assert len(rim) > 0 and np.all(on_rim)


def test_liver_attachments_tie_back_to_bed(scenes):
    s = scenes["liver"]
    a = s.attachments
    assert len(a) > 20
    x = s.mesh.nodes
    pa = np.einsum("ak,aki->ai", a.weights_a, x[a.nodes_a])
    pb = np.einsum("ak,aki->ai", a.weights_b, x[a.nodes_b])
    np.testing.assert_allclose(pa, pb, atol=1e-9)  # coincide at rest
    np.testing.assert_allclose(pa[:, 2], gen.BED_THICKNESS, atol=1e-9)


def test_grippers_and_anchor_of_triangulation(scenes):
    s = scenes["triangulation"]
    assert len(s.gripper_points) == 2 and len(s.anchor_points) == 1
    liver = _liver_nodes(s)
    liver_fixed = np.intersect1d(s.fixed, liver)
    assert len(liver_fixed) == 1  # one anchor node on the liver, the rest of `fixed` is the bed rim
    np.testing.assert_allclose(s.mesh.nodes[liver_fixed[0]], s.anchor_points[0])
    assert s.anchor_points[0, 2] > gen.BED_THICKNESS + 0.02  # on the upper surface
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
def test_liver_rests_on_support_and_stays_on_bed(scenes, name):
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
    assert np.linalg.norm(pa - pb, axis=1).max() < 1e-3  # the back stays attached to the bed
    sag = np.linalg.norm(x - model.rest_positions_np, axis=1).max()
    assert 1e-4 < sag < 0.02  # it does settle a little under its weight, and no more than 2 cm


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
    with pytest.raises(ValueError, match=r"'kidney' is not one of \('patch', 'liver', 'triangulation'\)"):
        make_scene("kidney")
    with pytest.raises(MeshError, match="does not exist"):
        make_scene("no/such/liver.obj")


def test_with_grippers(scenes):
    s = scenes["patch"].with_grippers([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    assert s.build().num_grippers == 2
    assert len(scenes["patch"].gripper_points) == 1  # the original is unchanged


def test_grippers_hold_the_liver_not_the_bed(scenes):
    s = scenes["liver"]
    near_bed = np.array([-0.14, -0.09, gen.BED_THICKNESS])  # over the bed, beyond the liver's outline
    grasped = s.grasped_nodes(near_bed)
    assert len(grasped) >= 1 and np.all(np.isin(grasped, _liver_nodes(s)))

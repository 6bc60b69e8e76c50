"""The shipped scenes described with the [mesh] keys build the same plant as their builders: the same nodes, tets,
colour order, masses, fixed nodes, grasps and attachments, and bit for bit the same positions after settling on the
CPU. The patch is described by assets/patch.toml; the liver and the triangulation by assets/liver.toml,
liver_fine.toml, triangulation.toml and triangulation_fine.toml, whose tet files (the procedural liver and its
ligament strip, written by assets/make_liver.py) carry the strip as a gmsh group (``[[mesh.ties]] strip_group``)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.geometry import ASSET_DIR
from sim.mesh_scene import scene_from_description
from sim.scenes import liver_scene, patch_scene, triangulation_scene

MODEL_ARRAYS = ("rest_positions_np", "tets_np", "tet_strain_monitored_np", "tet_jaw_np", "fixed_np", "grasp_node_np",
                "grasp_gripper_np", "grasp_offset_np", "node_mass_np", "tet_colour_offsets",
                "attach_colour_offsets")  # fmt: skip
WARP_ARRAYS = ("tet_rest_inv", "tet_volume", "tet_stiffness_scale", "node_inv_mass", "attach_nodes_a",
               "attach_weights_a", "attach_nodes_b", "attach_weights_b", "youngs_modulus", "poisson_ratio",
               "damping")  # fmt: skip


@pytest.fixture(scope="module")
def pair():
    return patch_scene(), scene_from_description(ASSET_DIR / "patch.toml")


def test_patch_description_builds_the_same_model(pair):
    built, described = pair
    assert (described.planar, described.grasp_radius, described.support_friction) == (True, 0.011, 0.0)
    np.testing.assert_array_equal(np.sort(described.anchor_points, axis=0), np.sort(built.anchor_points, axis=0))
    assert_same_model(built, described)


def assert_same_model(built, described):
    """The two scenes build the same Model (every array bit for bit) and draw the same surface."""
    assert described.name == built.name
    assert (described.planar, described.grasp_radius, described.support_height, described.support_friction) == (
        built.planar, built.grasp_radius, built.support_height, built.support_friction)  # fmt: skip
    assert described.material == built.material
    np.testing.assert_array_equal(np.sort(described.fixed), np.sort(built.fixed))
    np.testing.assert_array_equal(described.gripper_points, built.gripper_points)
    if built.tissue_nodes is not None:
        np.testing.assert_array_equal(described.tissue_nodes, built.tissue_nodes)
        np.testing.assert_array_equal(described.tet_stiffness_scale, built.tet_stiffness_scale)
    for f in ("nodes_a", "weights_a", "nodes_b", "weights_b"):
        np.testing.assert_array_equal(getattr(described.attachments, f), getattr(built.attachments, f), err_msg=f)
    for a, b in zip(described.workspace, built.workspace, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(described.graspable_nodes, built.graspable_nodes)
    ma, mb = described.build(), built.build()
    for name in MODEL_ARRAYS:
        np.testing.assert_array_equal(getattr(ma, name), getattr(mb, name), err_msg=name)
    for name in WARP_ARRAYS:
        np.testing.assert_array_equal(getattr(ma, name).numpy(), getattr(mb, name).numpy(), err_msg=name)
    for name in ("gravity", "support_height", "support_friction", "density", "num_nodes", "num_tets", "num_grippers"):
        assert getattr(ma, name) == getattr(mb, name), name
    np.testing.assert_array_equal(described.surface_faces, built.surface_faces)
    np.testing.assert_array_equal(described.surface_vertices, built.surface_vertices)


def test_patch_description_settles_bit_for_bit(pair):
    from sim.settle import settle

    a, b = (settle(s, np.array([[-0.01, 0.0, 0.0]]), max_steps=60) for s in pair)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.steps == b.steps


LIVERS = {"liver": ("liver.toml", lambda: liver_scene(0.016)),
          "triangulation": ("triangulation.toml", lambda: triangulation_scene(0.016))}  # fmt: skip


@pytest.fixture(scope="module", params=sorted(LIVERS))
def liver_pair(request):
    file, build = LIVERS[request.param]
    return build(), scene_from_description(ASSET_DIR / file)


def test_liver_descriptions_build_the_same_model(liver_pair):
    built, described = liver_pair
    assert_same_model(built, described)
    assert described.cell == built.cell
    assert len(described.mesh.surface_vertices) == 2562
    if built.name == "triangulation":  # one anchor node: drawn where it is (the liver's: its corner node, below)
        np.testing.assert_array_equal(described.anchor_points, built.anchor_points)
    else:  # the clamp's drawn anchor is the mean of its 8 nodes, the procedural scene's the corner node itself
        assert np.linalg.norm(described.anchor_points - built.anchor_points) < 0.012


def test_liver_descriptions_settle_bit_for_bit(liver_pair):
    from sim.settle import settle

    offsets = np.zeros((len(liver_pair[0].gripper_points), 3))
    a, b = (settle(s, offsets, max_steps=40) for s in liver_pair)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.steps == b.steps


@pytest.mark.parametrize("name, file, build", [("liver-fine", "liver_fine.toml", liver_scene),
                         ("triangulation-fine", "triangulation_fine.toml", triangulation_scene)])  # fmt: skip
def test_fine_descriptions_build_the_same_model(name, file, build):
    assert_same_model(build(0.01, name=name), scene_from_description(ASSET_DIR / file))


def test_make_scene_builds_the_shipped_scenes_from_their_descriptions():
    from sim.scenes import DESCRIPTIONS, make_scene

    for name in ("liver", "triangulation-fine"):
        scene = make_scene(name)
        assert scene.name == name and scene.source.file.name == ("liver.msh" if name == "liver" else "liver_fine.msh")
    assert make_scene("liver@16mm").source is None  # other resolutions are built in code
    assert set(DESCRIPTIONS) == {"patch", "liver", "liver-fine", "triangulation", "triangulation-fine"}

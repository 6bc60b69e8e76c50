"""The shipped scenes described with the [mesh] keys build the same plant as their builders: the same nodes, tets,
colour order, masses, fixed nodes, grasps and attachments, and bit for bit the same positions after settling on the
CPU. (The patch is described by assets/patch.toml; the liver's ligament strip follows its analytic outline, which
the generic keys do not describe: docs/own_organ.md.)"""

from __future__ import annotations

import numpy as np
import pytest

from sim.geometry import ASSET_DIR
from sim.mesh_scene import scene_from_description
from sim.scenes import patch_scene

MODEL_ARRAYS = ("rest_positions_np", "tets_np", "fixed_np", "grasp_node_np", "grasp_gripper_np", "grasp_offset_np",
                "node_mass_np", "tet_colour_offsets", "attach_colour_offsets")  # fmt: skip
WARP_ARRAYS = ("tet_rest_inv", "tet_volume", "tet_stiffness_scale", "node_inv_mass", "attach_nodes_a",
               "attach_weights_a", "attach_nodes_b", "attach_weights_b", "youngs_modulus", "poisson_ratio",
               "damping")  # fmt: skip


@pytest.fixture(scope="module")
def pair():
    return patch_scene(), scene_from_description(ASSET_DIR / "patch.toml")


def test_patch_description_builds_the_same_model(pair):
    built, described = pair
    assert described.name == built.name
    assert (described.planar, described.grasp_radius, described.support_friction) == (True, 0.011, 0.0)
    np.testing.assert_array_equal(described.fixed, built.fixed)
    np.testing.assert_array_equal(described.gripper_points, built.gripper_points)
    for a, b in zip(described.workspace, built.workspace, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.sort(described.anchor_points, axis=0), np.sort(built.anchor_points, axis=0))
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

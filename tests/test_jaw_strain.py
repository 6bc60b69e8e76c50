"""The strain near the jaw (sim/scenes.py ``jaw_tets``, ``strain_monitored_tets``; control/plant.py ``JawStrain``):
what each jaw holds, that every other tissue tet counts in the tissue strain (the lifted column under the jaw too),
the jaw strain as a volume mean, and that mean against a finer grid."""

from __future__ import annotations

import numpy as np
import pytest

from control.plant import JawStrain, Plant
from sim.scenes import make_scene


@pytest.fixture(scope="module")
def liver():
    return make_scene("liver")


def test_a_jaw_holds_its_grasped_tissue_and_nothing_else_is_left_out(liver):
    model = liver.build()
    tets, x0 = model.tets_np, model.rest_positions_np
    centres = x0[tets].mean(axis=1)
    d = np.linalg.norm(centres - liver.gripper_points[0], axis=1)
    tissue = np.all(np.isin(tets, liver.tissue_nodes), axis=1)
    jaw = model.tet_jaw_np
    grasped = np.any(np.isin(tets, model.grasp_node_np), axis=1)
    assert np.all(jaw[grasped] == 0)  # every tet with a grasped node is in the hold region
    assert np.all(jaw[tissue & (d < liver.jaw_radius)] == 0)
    held = jaw == 0
    assert d[held].max() < liver.jaw_radius + liver.cell  # the contact patch and one ring of elements at most
    clamp_ring = np.any(np.isin(tets, liver.fixed), axis=1)
    monitored = model.tet_strain_monitored_np
    np.testing.assert_array_equal(monitored, tissue & ~held & ~clamp_ring)  # every other tissue tet counts
    column = tissue & (d > liver.jaw_radius + liver.cell) & (d < 0.05)  # the lifted tissue under and around the jaw
    assert column.sum() > 10 and monitored[column].all()


def test_the_jaw_strain_is_the_volume_mean_over_its_hold_region(liver):
    model = liver.build()
    rng = np.random.default_rng(3)
    strain = rng.uniform(0.0, 0.4, model.num_tets)
    vol = np.abs(model.tet_volume.numpy().astype(np.float64))
    held = model.tet_jaw_np == 0
    expected = (vol[held] * strain[held]).sum() / vol[held].sum()
    assert JawStrain(model)(strain)[0] == pytest.approx(expected, rel=1e-12)
    two = liver.with_grippers(np.stack([liver.gripper_points[0], liver.surface_vertices[1619]])).build()
    means = JawStrain(two)(rng.uniform(0.0, 0.4, two.num_tets))
    assert means.shape == (2,) and np.all(means > 0.0)
    assert set(np.unique(two.tet_jaw_np)) == {-1, 0, 1}


def _lift(scene, distance: float) -> tuple[float, float, int]:
    """Lift the scene's grasp straight up by ``distance`` m at 2.5 mm per step, hold 5 steps: (tissue strain, jaw
    strain, peak tet)."""
    plant = Plant(scene)
    g0 = plant.gripper_positions()[0]
    n = int(round(distance / 0.0025))
    for k in range(1, n + 6):
        plant.step((g0 + np.array([0.0, 0.0, 0.0025 * min(k, n)]))[None])
    d = plant.diagnostics()
    return d.peak_strain, d.max_jaw_strain, d.peak_tet


@pytest.mark.slow
def test_the_jaw_strain_of_a_lift_agrees_on_the_16_and_10_mm_grids(liver):
    """The mean over a region of fixed size converges where the largest tet strain next to a rigid grasp does not
    (docs/strain.md: 16, 10 and 7 mm grids); the lift's tissue strain peaks next to the jaw on both."""
    fine = make_scene("liver-fine")
    coarse_tissue, coarse_jaw, tet_c = _lift(liver, 0.02)
    fine_tissue, fine_jaw, tet_f = _lift(fine, 0.02)
    assert coarse_jaw == pytest.approx(fine_jaw, rel=0.15)
    assert coarse_tissue == pytest.approx(fine_tissue, rel=0.25)
    for scene, tet in ((liver, tet_c), (fine, tet_f)):
        model = scene.build()
        c = model.rest_positions_np[model.tets_np[tet]].mean(axis=0)
        assert np.linalg.norm(c - scene.gripper_points[0]) < scene.jaw_radius + 0.02  # next to the jaw

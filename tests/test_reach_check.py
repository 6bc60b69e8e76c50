"""The reach check before autonomy (control/reach_check.py): a reachable and an unreachable goal, what stops the
unreachable one and where, the runner's refusal, and a target's reachable region."""

from __future__ import annotations

import numpy as np
import pytest

from control.reach_check import ReachRegion, check_reach, strain_site
from control.runner import _selector, run_scenario, scenario_setup, scenario_targets
from control.scenario import parse_scenario

UNDER_GRASP = 2161  # the liver's display vertex under the scene's grasp (liver_1's target)


def _scenario(offset_mm, **sections) -> dict:
    return {"scene": "liver", "targets": [{"vertex": UNDER_GRASP, "goal_offset_mm": list(offset_mm)}],
            "safety": {"strain_limit": 0.2, "force_limit_n": 8.0}, **sections}  # fmt: skip


def _selector_of(table: dict):
    setup = scenario_setup(parse_scenario(table))
    plant = setup.settings.make_plant(setup.plant_scene)
    task = setup.settings.make_task(*scenario_targets(setup, plant))
    return _selector(setup, plant, task)


@pytest.fixture(scope="module")
def lift():
    """The point under the grasp lifted 8 mm (reachable: liver_1's direction, smaller) and 35 mm (the paper's scale:
    the tissue next to the jaw goes over the strain limit first)."""
    return _selector_of(_scenario([0.0, 5.7, 5.7])), _selector_of(_scenario([0.0, 24.7, 24.7]))


def test_a_small_lift_is_reachable_and_the_paper_scale_one_is_not(lift):
    near, far = lift
    ok = check_reach(near)
    assert ok.reachable and ok.limit == "" and ok.final_error.max() < near.task.tolerance
    assert ok.peak_strain < 0.9 * near.task.strain_limit and ok.peak_jaw < 0.9 * near.task.jaw_strain_limit
    assert "reachable" in ok.message()
    no = check_reach(far)
    assert not no.reachable and no.limit == "strain"
    assert no.where == "next to the jaw" and no.peak_strain > 0.9 * far.task.strain_limit
    assert no.final_error.max() > 0.015  # stopped well short of the 35 mm
    assert "tissue strain limit stops it next to the jaw" in no.message()


def test_strain_sites_name_the_jaw_a_clamp_the_ligament_or_the_tissue(lift):
    sel = lift[0]
    sc = sel.scene
    centres = sc.mesh.nodes[sc.mesh.tets].mean(axis=1)
    grasp = sc.gripper_points
    near_jaw = int(np.argmin(np.linalg.norm(centres - grasp[0], axis=1)))
    assert strain_site(sc, near_jaw, grasp) == "next to the jaw"
    clamp = sc.mesh.nodes[np.intersect1d(sc.fixed, sc.tissue_nodes)].mean(axis=0)  # the left lobe's clamp
    assert strain_site(sc, int(np.argmin(np.linalg.norm(centres - clamp, axis=1))), grasp) == "at a clamp"
    tied = sc.mesh.nodes[np.asarray(sc.attachments.nodes_a)[:, 0]]
    far_tie = tied[np.argmax(np.linalg.norm(tied - grasp[0], axis=1))]
    assert strain_site(sc, int(np.argmin(np.linalg.norm(centres - far_tie, axis=1))), grasp).startswith("at the lig")


def test_run_refuses_an_unreachable_goal_before_autonomy_and_says_why():
    result = run_scenario(parse_scenario(_scenario([0.0, 24.7, 24.7], run={"max_iterations": 3})))
    assert result.iterations == 0 and not result.success and result.refused
    assert result.message.startswith("refused before autonomy: out of reach with this grasp: the tissue strain limit")
    assert result.reach["reachable"] is False and result.reach["limit"] == "strain"
    assert result.error_mm[0][0] == pytest.approx(result.initial_error_mm[0])  # nothing moved


def test_a_targets_reachable_region_holds_the_small_lift_and_not_the_large_one(lift):
    near, _ = lift
    up = np.array([[0.0, 1.0, 1.0], [0.0, 0.0, 1.0], [0.0, -1.0, 1.0], [1.0, 0.0, 1.0], [-1.0, 0.0, 1.0]])
    region = ReachRegion.compute(near, directions=up)
    assert region.distance.shape == (5,) and np.all(region.distance >= 0.0)
    y0 = region.origin
    d = np.array([0.0, 1.0, 1.0]) / np.sqrt(2.0)
    small, large = y0 + 0.006 * d, y0 + 0.035 * d
    assert region.contains(small)[0]
    inside, stop = region.contains(large)
    assert not inside and stop in ("strain", "jaw")
    assert 0.006 < region.reach(large) < 0.035

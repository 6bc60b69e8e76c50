"""Scenario files: the shipped ones parse; bad input is refused with a message naming the key."""

from __future__ import annotations

import numpy as np
import pytest

from control.runner import build_scenario
from control.scenario import ScenarioError, load_scenario, parse_scenario, shipped_scenarios


def _base(**kw) -> dict:
    d = {
        "scene": "patch",
        "grippers": [{"point": [0.05, 0.0, 0.0]}],
        "targets": [{"point": [0.03, 0.0, 0.0], "goal_offset_mm": [-5.0, 0.0, 0.0]}],
    }
    d.update(kw)
    return d


def test_shipped_scenarios_parse():
    names = {p.stem for p in shipped_scenarios()}
    assert {"patch_1", "patch_2", "patch_3", "patch_4", "liver_1", "liver_2", "liver_3", "liver_4",
            "triangulation"} <= names  # fmt: skip
    for p in shipped_scenarios():
        sc = load_scenario(p)
        assert sc.targets and (sc.scene in ("patch", "liver", "triangulation") or sc.mesh is not None)
    assert load_scenario("patch_1").path.endswith("patch_1.toml")  # bare name = shipped scenario


def test_issue_example_parses(tmp_path):
    text = """
scene = "patch"
[plant]
youngs_modulus = 20000.0
poisson_ratio = 0.45
[predictor]
stiffness_scale = 0.7
[[grippers]]
point = [0.05, 0.0, 0.0]
[[targets]]
point = [0.02, 0.01, 0.0]
goal_offset_mm = [5.0, -8.0, 0.0]
[controller]
rollouts = 300
horizon = 10
[run]
tolerance_mm = 2.5
max_iterations = 200
seed = 0
device = "cpu"
"""
    f = tmp_path / "s.toml"
    f.write_text(text)
    sc = load_scenario(f)
    assert sc.controller == {"rollouts": 300, "horizon": 10}
    np.testing.assert_allclose(sc.targets[0].goal_offset, [0.005, -0.008, 0.0])
    np.testing.assert_allclose(sc.grippers, [[0.05, 0.0, 0.0]])


@pytest.mark.parametrize(
    "data, match",
    [
        (_base(sceen="patch"), "unknown key 'sceen'"),
        (_base(controller={"rolouts": 3}), r"unknown key controller.'rolouts'.*rollouts"),
        (_base(controller={"rollouts": "many"}), r"controller.rollouts must be an integer, got 'many'"),
        (_base(controller={"rollouts": 2.5}), r"controller.rollouts must be an integer"),
        (_base(controller={"rollouts": 1}), r"controller.rollouts = 1 is out of range: must be an integer in \[2"),
        (_base(plant={"poisson_ratio": 0.5}), r"plant.poisson_ratio = 0.5 is out of range: must be .* \(0, 0.49\]"),
        (_base(plant={"poisson_ratio": 0.4999999}), r"plant.poisson_ratio = 0.4999999 is out of range"),
        (
            _base(plant={"youngs_modulus": 1e300}),
            r"plant.youngs_modulus = 1e\+300 is out of range: must be .* \[10, 100000000\]",
        ),
        (_base(plant={"youngs_modulus": float("nan")}), r"plant.youngs_modulus = nan is not allowed"),
        (_base(plant={"youngs_modulus": True}), r"plant.youngs_modulus must be a number"),
        (_base(run={"device": "tpu"}), r"run.device = 'tpu' is out of range"),
        (_base(run={"tolerance_mm": -1.0}), r"run.tolerance_mm = -1.0 is out of range"),
        (_base(targets=[]), "at least one"),
        (_base(targets=[{"point": [0, 0, 0], "vertex": 3, "goal": [0, 0, 0]}]), "exactly one of point"),
        (_base(targets=[{"point": [0, 0, 0]}]), "exactly one of goal"),
        (_base(targets=[{"point": [0, 0], "goal": [0, 0, 0]}]), r"targets\[0\].point must be a list of three"),
        (_base(targets=[{"vertex": -2, "goal": [0, 0, 0]}]), r"targets\[0\].vertex must be an integer >= 0"),
        (_base(targets=[{"point": [0, 0, 0], "goal": [0, 0, 0], "colour": 1}]), r"unknown key targets\[0\].'colour'"),
        (_base(grippers=[{"pos": [0, 0, 0]}]), r"unknown key grippers\[0\].'pos'"),
        (_base(plant=3), r"\[plant\] must be a table"),
    ],
)
def test_bad_scenarios_are_refused(data, match):
    with pytest.raises(ScenarioError, match=match):
        parse_scenario(data)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="does not exist.*patch_1"):
        load_scenario(tmp_path / "nope.toml")
    f = tmp_path / "bad.toml"
    f.write_text("scene = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)


def test_far_points_are_refused_with_distance():
    far_gripper = parse_scenario(_base(grippers=[{"point": [0.05, 0.0, 0.04]}]))
    with pytest.raises(ScenarioError, match=r"grippers\[0\].point .* is 3\d.\d mm from the tissue"):
        build_scenario(far_gripper)
    far_target = parse_scenario(_base(targets=[{"point": [0.0, 0.0, 0.03], "goal": [0, 0, 0]}]))
    with pytest.raises(ScenarioError, match=r"target point 0 .* is 2\d.\d mm outside the tissue"):
        build_scenario(far_target)
    bad_vertex = parse_scenario(_base(targets=[{"vertex": 10**6, "goal": [0, 0, 0]}]))
    with pytest.raises(ScenarioError, match=r"targets\[0\].vertex = 1000000 does not exist"):
        build_scenario(bad_vertex)
    with pytest.raises(ScenarioError, match="scene"):
        build_scenario(parse_scenario(_base(scene="kidney")))


def test_overrides_are_validated():
    sc = parse_scenario(_base())
    out = sc.with_overrides(rollouts=12, seed=4, device=None)
    assert out.controller["rollouts"] == 12 and out.run["seed"] == 4 and "device" not in out.run
    assert "rollouts" not in sc.controller  # the original is untouched
    with pytest.raises(ScenarioError, match="controller.rollouts = 0 is out of range"):
        sc.with_overrides(rollouts=0)
    with pytest.raises(ScenarioError, match="cannot override 'colour'"):
        sc.with_overrides(colour=1)


def test_build_sets_goals_materials_and_variant():
    data = _base(plant={"youngs_modulus": 40000.0}, predictor={"stiffness_scale": 0.5},
                 controller={"variant": "plain", "rollouts": 6, "noise_std_mm": 0.5},
                 safety={"strain_limit": 0.3})  # fmt: skip
    scene, plant, task, cfg = build_scenario(parse_scenario(data))
    assert scene.material.youngs_modulus == 40000.0
    assert cfg.stiffness_scale == 0.5 and cfg.rollouts == 6 and cfg.noise_std == pytest.approx(0.0005)
    assert not cfg.adaptive_temperature and cfg.noise_beta == 0.0 and not cfg.zero_sample  # plain = eqs. 11-14
    assert task.strain_limit == 0.3
    start = task.points_from_positions(plant.positions(), plant.model)
    np.testing.assert_allclose(task.goals - start, [[-0.005, 0.0, 0.0]], atol=1e-9)

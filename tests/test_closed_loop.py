"""The headless closed loop: convergence, the run command's JSON, unreachable goals, plant blow-ups."""

from __future__ import annotations

import json

import numpy as np
import pytest

from control import MPPI, MPPIConfig, Plant, Task, run_scenario
from control.loop import STALL_WINDOW
from control.scenario import load_scenario, parse_scenario
from sim import make_scene

SMALL = {
    "scene": "patch",
    "grippers": [{"point": [0.05, 0.0, 0.0]}],
    "targets": [{"point": [0.035, 0.005, 0.0], "goal_offset_mm": [-5.0, 2.0, 0.0]}],
    "controller": {"rollouts": 12, "horizon": 3},
    "safety": {"strain_limit": 0.5},
    "run": {"max_iterations": 40, "seed": 1},
}
JSON_FIELDS = {"success", "iterations", "final_error_mm", "wall_time_s", "time_per_iteration_s", "peak_strain",
               "strain_limit", "peak_gripper_force_n", "error_mm", "rollouts", "horizon", "device"}  # fmt: skip


def test_small_closed_loop_converges():
    r = run_scenario(parse_scenario(SMALL))
    assert r.success, r.message
    err = np.asarray(r.error_mm)
    assert err.shape == (r.iterations + 1, 1)
    assert err[0, 0] > 4.0 and err[-1, 0] < 2.5
    assert r.peak_strain <= r.strain_limit
    assert len(r.iteration_s) == r.iterations
    assert JSON_FIELDS <= set(r.to_json())


@pytest.mark.slow
def test_shipped_patch_scenario_converges_under_mismatch():
    sc = load_scenario("patch_1").with_overrides(max_iterations=60)
    assert sc.predictor["stiffness_scale"] == 0.7
    r = run_scenario(sc)
    assert r.success, r.message
    assert max(r.final_error_mm) < 2.5
    assert r.peak_strain <= r.strain_limit


@pytest.mark.parametrize("safe", [True, False])
def test_safety_filter_keeps_the_plant_under_its_strain_limit(safe):
    """A goal far beyond what the strain limit allows: MPPI pushes for it into the band where its strain penalties
    start (0.8 x the limit) and the plant stays under the limit (rollout penalties and the safety filter); without
    safety (no filter, no penalties) the same run goes far over it, so the goal really lies beyond the limit."""
    scene = make_scene("patch").with_grippers(np.array([[0.05, 0.0, 0.0]]))
    plant = Plant(scene)
    p = np.array([[0.04, 0.0, 0.0]])
    start = Task.from_points(scene, plant.model, p, p).points_from_positions(plant.positions(), plant.model)
    task = Task.from_points(scene, plant.model, p, start + np.array([-0.025, 0.0, 0.0]), strain_limit=0.1)
    mppi = MPPI(scene, task, MPPIConfig(rollouts=16, horizon=4, seed=1, safety=safe))
    peak = 0.0
    for _ in range(40):
        plant.step(mppi.command(plant.state))
        peak = max(peak, plant.diagnostics().peak_strain)
    moved = task.errors(task.rest_points)[0] - task.errors(plant.points(task.point_tet, task.point_weights))[0]
    assert moved > 0.002  # it did push towards the goal
    if safe:
        assert 0.75 * task.strain_limit < peak <= task.strain_limit
    else:
        assert peak > 1.5 * task.strain_limit


def test_run_command_writes_json_and_plot(tmp_path):
    from app.cli import main

    toml = tmp_path / "small.toml"
    toml.write_text("""
scene = "patch"
[[grippers]]
point = [0.05, 0.0, 0.0]
[[targets]]
point = [0.035, 0.005, 0.0]
goal_offset_mm = [-5.0, 2.0, 0.0]
[safety]
strain_limit = 0.5
[controller]
rollouts = 300
""")
    out = tmp_path / "r.json"
    with pytest.raises(SystemExit) as e:
        main(["run", str(toml), "--out", str(out), "--rollouts", "12", "--horizon", "3", "--seed", "1",
              "--max-iterations", "40", "--plots", "--quiet"])  # fmt: skip
    assert e.value.code == 0
    data = json.loads(out.read_text())
    assert JSON_FIELDS <= set(data)
    assert data["rollouts"] == 12 and data["horizon"] == 3 and data["success"] is True
    assert out.with_suffix(".png").stat().st_size > 1000


def test_run_command_reports_bad_scenario(tmp_path, capsys):
    from app.cli import main

    toml = tmp_path / "bad.toml"
    toml.write_text('scene = "patch"\n[controller]\nrollouts = "lots"\n')
    with pytest.raises(SystemExit) as e:
        main(["run", str(toml), "--out", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: controller.rollouts must be an integer"), err


def test_unreachable_goal_ends_with_message():
    data = dict(SMALL, targets=[{"point": [0.035, 0.005, 0.0], "goal_offset_mm": [-40.0, 0.0, 0.0]}],
                run={"max_iterations": 3, "check_reach": False})  # fmt: skip
    r = run_scenario(parse_scenario(data))
    assert not r.success and r.iterations == 3
    assert "max_iterations = 3 reached" in r.message
    refused = run_scenario(parse_scenario(dict(data, run={"max_iterations": 3})))  # the reach check is on by default
    assert refused.iterations == 0 and refused.refused and "out of reach" in refused.message


def test_goal_beyond_the_strain_limit_stalls_early_with_message():
    """A goal the plant cannot reach within its strain limit ends once the loop is held at the limit without
    progress (``STALL_WINDOW`` iterations), long before the iteration limit, with a message naming the limit."""
    data = dict(SMALL, targets=[{"point": [0.035, 0.005, 0.0], "goal_offset_mm": [-40.0, 0.0, 0.0]}],
                safety={"strain_limit": 0.05},
                run={"max_iterations": 300, "seed": 1, "check_reach": False})  # fmt: skip
    r = run_scenario(parse_scenario(data))
    assert not r.success
    assert STALL_WINDOW < r.iterations < 300
    assert "stalled: held at the strain limit 0.05" in r.message and "out of reach" in r.message
    strain = np.asarray(r.strain)
    assert np.all(strain[-STALL_WINDOW:] >= 0.9 * 0.05)  # held at the limit ...
    assert np.asarray(r.error_mm)[-1, 0] > 20.0  # ... far from the goal


def test_a_run_without_progress_ends_after_its_patience():
    """run.patience: a run whose largest error has not come 0.5 mm closer in that many iterations ends there, with a
    message that says so (held at the strain limit it would go on for STALL_WINDOW iterations first)."""
    data = dict(SMALL, targets=[{"point": [0.035, 0.005, 0.0], "goal_offset_mm": [-40.0, 0.0, 0.0]}],
                safety={"strain_limit": 0.05},
                run={"max_iterations": 300, "seed": 1, "check_reach": False, "patience": 6})  # fmt: skip
    r = run_scenario(parse_scenario(data))
    assert not r.success and r.iterations < STALL_WINDOW
    assert "no target came 0.5 mm closer in 6 iterations (run.patience)" in r.message
    err = np.asarray(r.error_mm)[:, 0]
    assert err[-7:].min() > err[:-6].min() - 0.5  # indeed no progress over the last 6


def test_plant_blow_up_is_detected(monkeypatch):
    original = Plant.step

    def exploding(self, targets, dt=None):
        original(self, targets, dt)
        x = self.state.positions.numpy()
        x[0, 0] = np.nan
        self.state.positions.assign(x)

    monkeypatch.setattr(Plant, "step", exploding)
    r = run_scenario(parse_scenario(dict(SMALL, run={"max_iterations": 5})))
    assert not r.success and r.iterations == 1
    assert "blew up" in r.message


def test_run_plots_number_targets_and_grippers_from_1(tmp_path, monkeypatch):
    """The PNG of ``run --plots`` calls its targets what the app calls them (target 1, 2, ...)."""
    import matplotlib.pyplot as plt

    from control.plots import plot_run

    kept = []
    monkeypatch.setattr(plt, "close", kept.append)
    r = run_scenario(parse_scenario(dict(SMALL, run={"max_iterations": 2})))
    plot_run(r, tmp_path / "r.png")
    errors, grippers = kept[0].axes
    assert [t.get_text() for t in errors.get_legend().get_texts()][:1] == ["target 1"]
    assert [t.get_text() for t in grippers.get_legend().get_texts()][:2] == ["gripper 1 x", "gripper 1 y"]

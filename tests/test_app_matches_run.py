"""The web app and ``tissue-mppi run`` share one closed loop (control/loop.py): on the same scenario and seed they
take the same iterations to the same final errors and gripper positions."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from control.runner import run_scenario
from control.scenario import load_scenario


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _autonomy_to_the_end(s, max_steps: int):
    """Start autonomy in session ``s`` and step it until the run ends (at most ``max_steps``); the last snapshot."""
    ok, msg = s.start_autonomy()
    assert ok, msg
    for _ in range(max_steps):
        snap = s.step_once()
        if snap.mode != "autonomy":
            break
    return snap


@pytest.mark.parametrize("name, seed", [("patch_1", 0), ("patch_2", 1)])
def test_app_and_run_take_the_same_iterations_to_the_same_errors(name, seed, tmp_path):
    from app.serve import make_app

    scenario = load_scenario(name).with_overrides(seed=seed, device="cpu")
    result = run_scenario(scenario)
    assert result.success and result.iterations >= 2  # a run with something to compare

    path = tmp_path / f"{name}.toml"  # the same scenario, as a file the app loads
    path.write_text(Path(scenario.path).read_text().replace("seed = 0", f"seed = {seed}"))
    app = make_app(scenario=path, device="cpu", port=_free_port(), realtime=False)
    try:
        s = app.session
        assert s.settings.mppi.seed == seed
        s.step_once()
        snap = _autonomy_to_the_end(s, result.iterations + 5)
    finally:
        app.server.stop()
    assert snap.success is True and snap.iteration == result.iterations
    np.testing.assert_array_equal(snap.errors_mm, result.final_error_mm)
    np.testing.assert_array_equal(snap.grippers * 1e3, result.gripper_mm[-1])


@pytest.mark.slow
def test_default_demo_is_liver_1_and_autonomy_takes_it_there_as_run_does():
    """``tissue-mppi`` with no scene opens on the paper-scale demo (liver_1's target and goal on the device's default
    liver); Start autonomy takes the target to its goal in the iterations ``tissue-mppi run liver_1`` takes."""
    from app.serve import make_app

    result = run_scenario(load_scenario("liver_1").with_overrides(device="cpu"))
    assert result.success and result.initial_error_mm[0] > 5.0
    app = make_app(device="cpu", port=_free_port(), realtime=False)
    try:
        s = app.session
        snap = s.step_once()
        assert s.scene.name == "liver" and [t.vertex for t in s.targets] == [2161]
        np.testing.assert_allclose(snap.errors_mm, result.initial_error_mm)
        snap = _autonomy_to_the_end(s, result.iterations + 5)
    finally:
        app.server.stop()
    assert snap.success is True and snap.iteration == result.iterations
    np.testing.assert_array_equal(snap.errors_mm, result.final_error_mm)

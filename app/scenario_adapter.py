"""Scenario TOML -> what the app starts from, through the controller's own loader.

``control.load_scenario`` validates the file (unknown keys, types, ranges, far points) and
``control.runner.build_scenario`` turns it into scene, plant, task and MPPI settings; the app takes
those and maps them onto its panel settings, its initial targets (with absolute goals), and factories
that rebuild the same plant and controller (cost weights, safety limits, solver settings) when the
panel changes something.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np


@dataclasses.dataclass
class AppScenario:
    scene: object  # sim.Scene with the scenario's grippers and plant material
    settings: object  # app.session.Settings
    targets: list  # [(rest point (3,) m, goal (3,) m)]
    device: str
    plant_factory: object  # f(scene, device, youngs_modulus) -> plant
    controller_factory: object  # f(scene, plant, targets, settings) -> controller


def load_for_app(path: Path, settings, device: str | None) -> AppScenario:
    """Load and build a scenario for the app; ``SystemExit`` with the loader's message if it is refused."""
    from app import backend

    if not backend.control_available():
        raise SystemExit("error: --scenario needs the control package (MPPI), which is not available")
    from control.runner import build_scenario
    from control.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(path)
        if device is not None:
            sc = dataclasses.replace(sc, run={**sc.run, "device": device})
        scene, plant, task, config = build_scenario(sc)
    except ScenarioError as e:
        raise SystemExit(f"error: {e}") from None
    changes = dict(
        rollouts=config.rollouts, horizon=config.horizon,
        temperature=0.0 if config.adaptive_temperature else config.temperature, noise_mm=config.noise_std * 1e3,
        mismatch=config.stiffness_scale, rate_limit_mm=config.rate_limit * 1e3, tolerance_mm=task.tolerance * 1e3,
        strain_limit=task.strain_limit, force_limit_n=min(task.force_limit, 1e4),
    )  # fmt: skip
    if "max_iterations" in sc.run:
        changes["max_iterations"] = int(sc.run["max_iterations"])
    settings = dataclasses.replace(settings.validated(**changes), seed=config.seed)
    plant_kw = dict(dt=plant.dt, substeps=plant.solver.substeps, iterations=plant.solver.iterations)
    task_kw = dict(strain_margin=task.strain_margin, weights=task.weights)
    targets = list(zip(np.asarray(task.rest_points), np.asarray(task.goals), strict=True))
    return AppScenario(
        scene=scene,
        settings=settings,
        targets=targets,
        device=sc.device,
        plant_factory=functools.partial(backend.make_plant, **plant_kw),
        controller_factory=functools.partial(backend.make_controller, base_config=config, task_kw=task_kw),
    )

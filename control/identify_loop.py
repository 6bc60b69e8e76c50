"""Online identification in the closed loop: an MPPI controller whose predictor takes the identifier's estimate
(``IdentifyingController``), the simulated sensors' noise, and the ``ClosedLoop`` controller factories of the
headless runner (``identifying_controller``) and of the web app (``IdentifyingFactory``, which keeps its estimate
across controller rebuilds). The identifier itself is ``control.identify``.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from control.identify import Estimate, Identifier, IdentifyConfig, Observation, as_known
from sim.scenes import Scene
from sim.types import State


@dataclass
class ObservationNoise:
    """Noise added to what the identifier observes (a simulated camera and force sensor): ``position`` m per
    coordinate of a tracked point, ``force`` N per force component; ``seed`` of the generator."""

    position: float = 0.0005
    force: float = 0.02
    seed: int = 0


class IdentifyingController:
    """An MPPI controller whose predictor takes the identifier's estimate every iteration.

    ``command(plant_state)`` first fits the step the plant took since the last command (the plant's tracked points
    and gripper force, observed with ``noise``) and hands the estimate to the predictor, then remembers the state
    and commands the next step: the estimate is one control step old when the rollouts use it, as on a robot.
    The closed loop drives it as it drives ``MPPI`` (``command``, ``set_goals``, ``reset``, ``last_iteration_s``).

    Args:
        mppi: the controller. identifier: its identifier (same scene). plant: the plant observed (its node
            positions and gripper reaction forces). noise: observation noise (None: exact observations).
        enabled: identify (off: the plain controller, the identifier idle; the app's on/off); default the
            identifier's ``config.enabled``.
    """

    def __init__(self, mppi, identifier: Identifier, plant, noise: ObservationNoise | None = None,
                 enabled: bool | None = None) -> None:  # fmt: skip
        self.mppi, self.identifier, self.plant = mppi, identifier, plant
        self.noise = noise
        self._rng = np.random.default_rng(noise.seed if noise else 0)
        self.enabled = bool(identifier.config.enabled if enabled is None else enabled)
        self._last_command: np.ndarray | None = None
        self.last_identify_s = 0.0
        self.estimates: list[Estimate] = []
        self.forecasts: list[float] = []  # N, the identified model's force forecast of each fitted step

    @property
    def last_iteration_s(self) -> float:
        """s: the last iteration, the fit of the step before it included."""
        return self.mppi.last_iteration_s + self.last_identify_s

    @property
    def task(self):
        return self.mppi.task

    def seed_nominal(self, travel: np.ndarray) -> None:
        """``MPPI.seed_nominal``."""
        self.mppi.seed_nominal(travel)

    def observe(self) -> Observation:
        """What the robot measures of the plant now (tracked points, gripper force), with the noise."""
        n = self.noise or ObservationNoise(0.0, 0.0)
        return self.identifier.observe(self.plant.positions(), plant_force(self.plant), self._rng, n.position, n.force)

    def command(self, plant_state: State) -> np.ndarray:
        t0 = time.perf_counter()
        if self.enabled and self._last_command is not None:
            self.fit_last_step()
            self.identifier.apply(self.mppi)
        if self.enabled:
            self.identifier.remember(plant_state)
        self.last_identify_s = time.perf_counter() - t0
        cmd = self.mppi.command(plant_state)
        self._last_command = np.asarray(cmd, float).copy() if self.enabled else None
        return cmd

    def fit_last_step(self) -> Estimate:
        """Fit the step the plant took under the last command (``command`` does this before its next command)."""
        est = self.identifier.update(self._last_command, self.observe())
        self.estimates.append(est)
        f = self.identifier.last_prediction["force"]
        # the identified model's forecast of that step's largest gripper force (from the state and the command
        # before the step, with the estimate of that time)
        self.forecasts.append(float(np.linalg.norm(f, axis=1).max()) if len(f) else 0.0)
        self._last_command = None
        return est

    def finish(self) -> Estimate:
        """Fit the last step if it has not been fitted yet (the end of a run); the estimate."""
        if self.enabled and self._last_command is not None:
            return self.fit_last_step()
        return self.identifier.estimate()

    def set_goals(self, goals: np.ndarray) -> None:
        self.mppi.set_goals(goals)

    def reset(self) -> None:
        """The controller forgets its nominal sequence; the estimate stays (it describes the tissue, not the task)."""
        self.mppi.reset()
        self._last_command = None


def plant_force(plant) -> np.ndarray:
    """(G, 3) N: the plant's gripper reaction forces (what a force sensor at each gripper reads)."""
    return np.asarray(plant.diagnostics().gripper_force, float).reshape(-1, 3)


def identifying_controller(scene: Scene, config: IdentifyConfig, inclusion: tuple[np.ndarray, float] | None = None,
                           noise: ObservationNoise | None = None):  # fmt: skip
    """A ``ClosedLoop`` controller factory ``f(plant, task, mppi_config)``: MPPI on ``scene`` (the tissue as the
    controller knows it: nominal stiffness field, the plant's E times the predictor's ``stiffness_scale``) with an
    identifier watching the plant (prior: that E; ``inclusion``: the region whose factor is estimated). ``noise``:
    what the simulated sensors add (default: the noise the identifier assumes, ``config.position_noise`` and
    ``config.force_noise``). With ``config.enabled`` off the identifier stays idle (the app's switch)."""
    from control.mppi import MPPI

    params = tuple(dict.fromkeys((*config.parameters, *(("inclusion",) if inclusion is not None else ()))))
    config = dataclasses.replace(config, parameters=params)
    noise = noise or ObservationNoise(position=config.position_noise, force=config.force_noise)

    def make(plant, task, mppi_config):
        mppi = MPPI(scene, task, mppi_config, device=plant.device)
        prior = mppi_config.stiffness_scale * scene.material.youngs_modulus
        dev = plant.device
        idf = Identifier(scene, config, prior_youngs_modulus=prior, inclusion=inclusion, dt=plant.dt, device=dev)
        return IdentifyingController(mppi, idf, plant, noise=noise, enabled=config.enabled)

    return make


class IdentifyingFactory:
    """A ``ClosedLoop`` controller factory that keeps one identifier across controller rebuilds (the web app
    rebuilds its controller when a setting changes or autonomy restarts; the estimate describes the tissue and
    stays): ``f(plant, task, mppi_config)`` gives MPPI on the plant's scene, with the identifier watching the
    plant while ``config.enabled``. A new scene or grasp starts a new identifier (from the predictor's prior).
    ``controller`` is the last controller built with identification (None without). ``nominal``: the scene as the
    controller knows it, where the plant's has an inclusion it must not see (``control.identify.as_known``)."""

    def __init__(self, config: IdentifyConfig | None = None, noise: ObservationNoise | None = None) -> None:
        self.config = config or IdentifyConfig()
        self.noise = noise
        self.nominal: Scene | None = None
        self.identifier: Identifier | None = None
        self.controller: IdentifyingController | None = None
        self._key: tuple | None = None

    def __call__(self, plant, task, mppi_config):
        from control.mppi import MPPI

        scene = plant.scene if self.nominal is None else as_known(plant.scene, self.nominal)
        mppi = MPPI(scene, task, mppi_config, device=plant.device)
        if not self.config.enabled:
            self.controller = None
            return mppi
        key = (id(scene.mesh), np.asarray(scene.gripper_points).tobytes(), plant.device, self.config)
        if self.identifier is None or key != self._key:
            prior = mppi_config.stiffness_scale * scene.material.youngs_modulus
            self.identifier = Identifier(scene, self.config, prior_youngs_modulus=prior, dt=plant.dt,
                                         device=plant.device)  # fmt: skip
            self._key = key
        self.identifier.apply(mppi)  # the estimate so far, from the first rollout on
        noise = self.noise or ObservationNoise(position=self.config.position_noise, force=self.config.force_noise)
        self.controller = IdentifyingController(mppi, self.identifier, plant, noise=noise, enabled=True)
        return self.controller

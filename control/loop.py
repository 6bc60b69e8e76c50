"""The closed loop: plant + MPPI + task, one iteration at a time.

``ClosedLoop.step()`` is the only place where the controller commands the plant: the headless runner
(``control.runner.run_scenario``, and through it the experiment) and the web app's session both drive it, so
they stop on the same rule (before each iteration: every target within tolerance, or the iteration limit
reached). ``LoopSettings`` holds everything a loop is set up with besides its scene and targets, each field
described once (``control.settings``). Units are SI.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control.identify import IdentifyConfig
from control.mppi import MPPI, MPPIConfig
from control.plant import Plant, PlantConfig, PlantDiagnostics
from control.settings import Setting, describe, setting, validate
from control.task import CostWeights, Task
from sim.scenes import Scene

VARIANTS = ("improved", "plain")
# a loop is stalled, its goal out of reach, when for STALL_WINDOW iterations its largest target error has not come
# STALL_PROGRESS closer than before them while the plant's strain or gripper force stayed within STALL_NEAR of its
# limit: the controller is held at a safety limit (the safety filter scales its steps down to nothing)
STALL_WINDOW = 30
STALL_PROGRESS = 0.0005  # m
STALL_NEAR = 0.9
DEVICES = ("cpu", "cuda")
DEFAULT_MAX_ITERATIONS = 200


def _device_ok(name: str) -> bool:
    return name in DEVICES or (name.startswith("cuda:") and name[5:].isdigit())


@dataclass(frozen=True)
class RunConfig:
    """How a closed loop runs, besides the controller, the task and the plant."""

    # fmt: off
    max_iterations: int = setting(DEFAULT_MAX_ITERATIONS, "[1, 100000]", section="run", label="Max iterations",
                                  step=1, help="a run that has not converged after this many iterations stops")
    device: str = setting("cpu", section="run", check=_device_ok, allowed=f"one of {DEVICES} or 'cuda:N'",
                          help="the Warp device of the plant and the controller")
    variant: str = setting("improved", choices=VARIANTS, section="controller",
                           help="improved: the default MPPI; plain: eqs. (11)-(14) exactly (MPPIConfig.plain)")
    patience: int = setting(0, "[0, 100000]", section="run",
                            help="a run whose largest target error has not come 0.5 mm closer in this many iterations "
                                 "ends (0: never; a run held at a limit ends after 30 anyway)")
    check_reach: bool = setting(True, section="run",
                                help="before autonomy, check that the grasp reaches the goals within the limits "
                                     "(control.reach_check) and refuse with the reason if not (off: run anyway)")
    # fmt: on

    def __post_init__(self) -> None:
        validate(self, "RunConfig")


# the Task fields that are settings (its limits and tolerance); its targets come from elsewhere
TASK_SETTINGS = tuple(describe(Task))


@dataclass(frozen=True)
class LoopSettings:
    """Everything a closed loop is set up with besides its scene and targets (SI units).

    mppi: the controller (the effective one: ``MPPIConfig.plain()`` already applied for the plain variant).
    plant: the plant's material and solver. run: iteration limit, device, variant. task: the values of Task's
    settings (``TASK_SETTINGS``: tolerance, strain_limit, jaw_strain_limit, strain_margin, force_limit). weights: the
    cost.
    identify: online stiffness identification (``control.identify``; off by default).
    """

    mppi: MPPIConfig
    plant: PlantConfig = field(default_factory=PlantConfig)
    run: RunConfig = field(default_factory=RunConfig)
    task: dict = field(default_factory=dict)
    weights: CostWeights = field(default_factory=CostWeights)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)

    def __post_init__(self) -> None:
        for name, value in self.task.items():
            if name not in TASK_SETTINGS:
                raise ValueError(f"unknown task setting {name!r}; allowed: {', '.join(TASK_SETTINGS)}")
            _check(describe(Task)[name], value, name)

    @classmethod
    def for_device(cls, device: str) -> LoopSettings:
        """The defaults for ``device``: ``MPPIConfig.for_device`` and every other class's defaults."""
        return cls(mppi=MPPIConfig.for_device(device), run=RunConfig(device=device))

    # ------------------------------------------------------------------ one setting by (group, name)
    GROUPS = ("mppi", "plant", "run", "task", "identify")

    @staticmethod
    def describe(group: str, name: str) -> Setting:
        """The description of setting ``name`` of ``group`` (one of ``GROUPS``)."""
        cls = {"mppi": MPPIConfig, "plant": PlantConfig, "run": RunConfig, "task": Task, "identify": IdentifyConfig}[
            group
        ]
        return describe(cls)[name]

    def get(self, group: str, name: str):
        """The SI value of a setting (a task setting not given: Task's default)."""
        if group == "task":
            default = next(f.default for f in dataclasses.fields(Task) if f.name == name)
            return self.task.get(name, default)
        return getattr(getattr(self, group), name)

    def with_value(self, group: str, name: str, value) -> LoopSettings:
        """A copy with one setting changed (``value`` in SI); ValueError names the setting and what is allowed,
        in the units people see (mm for lengths)."""
        if group not in self.GROUPS:
            raise ValueError(f"unknown settings group {group!r}; allowed: {', '.join(self.GROUPS)}")
        try:
            spec = self.describe(group, name)
        except KeyError:
            raise ValueError(f"unknown setting {group}.{name}") from None
        _check(spec, value, spec.label or name)
        if group == "task":
            return dataclasses.replace(self, task={**self.task, name: value})
        return dataclasses.replace(self, **{group: dataclasses.replace(getattr(self, group), **{name: value})})

    # ------------------------------------------------------------------ what the settings build
    def make_plant(self, scene: Scene, *, settle: bool = True) -> Plant:
        """The plant of ``scene`` with these settings (settled under gravity unless ``settle`` is off)."""
        return Plant(scene, device=self.run.device, dt=self.mppi.dt, settle=settle, **dataclasses.asdict(self.plant))

    def make_task(self, point_tet, point_weights, goals, rest_points) -> Task:
        """A task on these targets ((P,) tets, (P, 4) weights, (P, 3) m goals and rest points) with these limits."""
        return Task(point_tet=point_tet, point_weights=point_weights, goals=goals, rest_points=rest_points,
                    weights=self.weights, **self.task)  # fmt: skip


def _check(spec: Setting, value, name: str) -> None:
    if not spec.kind_ok(value) or not spec.in_range(value):
        shown = spec.to_display(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else value
        unit = f" {spec.shown_unit}" if spec.shown_unit and isinstance(shown, (int, float)) else ""
        raise ValueError(f"{name} = {shown!r}{unit} is not allowed: must be {spec.allowed_text()}")


@dataclass(frozen=True)
class LoopStep:
    """The loop after an iteration (or before the first). ``done`` once converged, exhausted or blown up."""

    iteration: int  # iterations done so far
    targets: np.ndarray  # (P, 3) m current target positions
    errors: np.ndarray  # (P,) m distance of each target from its goal
    diagnostics: PlantDiagnostics | None  # None after a blow-up
    command: np.ndarray | None  # (G, 3) m gripper targets of this iteration (None before the first)
    iteration_s: float  # s the controller took for this iteration (nan before the first)
    converged: bool  # every target within the task's tolerance
    exhausted: bool  # not converged and the iteration limit reached
    finite: bool = True  # False once the plant's state is not finite (a numerical blow-up)
    stalled: str = ""  # "strain", "jaw" or "force": not converged, held at that limit without progress (STALL_WINDOW);
    # "progress": no progress in ``ClosedLoop.patience`` iterations

    @property
    def done(self) -> bool:
        return self.converged or self.exhausted or bool(self.stalled) or not self.finite


class Controller:
    """What ``ClosedLoop`` needs of a controller (``MPPI`` is one; tests inject simpler ones)."""

    last_iteration_s: float

    def command(self, plant_state) -> np.ndarray: ...  # (G, 3) m absolute gripper targets

    def set_goals(self, goals: np.ndarray) -> None: ...  # (P, 3) m

    def reset(self) -> None: ...  # forget what was learnt (nominal sequence, integral, rates)


ControllerFactory = Callable[[Plant, Task, MPPIConfig], Controller]


def mppi_controller(plant: Plant, task: Task, config: MPPIConfig) -> MPPI:
    """The default controller: MPPI on the plant's scene (its material: the predictor is scale x the plant's E)."""
    return MPPI(plant.scene, task, config, device=plant.device)


class ClosedLoop:
    """Plant + controller + task. ``step()``: unless done, one controller iteration from the plant's current
    state and one plant step; then the targets, errors and safety quantities are measured.

    Args:
        plant: the plant (its state is the loop's state; the caller may step it by hand between iterations).
        task: targets, goals, tolerance and limits (shared with the controller: ``set_goals`` moves both).
        config: the controller's settings.
        max_iterations: the loop is exhausted after this many iterations without converging.
        controller: ``f(plant, task, config) -> Controller``; default ``mppi_controller``.
    """

    def __init__(self, plant: Plant, task: Task, config: MPPIConfig, *, max_iterations: int = DEFAULT_MAX_ITERATIONS,
                 controller: ControllerFactory | None = None, patience: int = 0) -> None:  # fmt: skip
        self.plant = plant
        self.task = task
        self.config = config
        self.max_iterations = int(max_iterations)
        self.patience = int(patience)
        self.controller = (controller or mppi_controller)(plant, task, config)
        self.iteration = 0
        self._history: list[tuple[float, str]] = []  # per iteration: (largest error m, the limit it was near or "")
        self.last = self.measure()

    @classmethod
    def from_settings(cls, plant: Plant, task: Task, settings: LoopSettings, controller=None) -> ClosedLoop:
        return cls(plant, task, settings.mppi, max_iterations=settings.run.max_iterations, controller=controller,
                   patience=settings.run.patience)  # fmt: skip

    def measure(self, command: np.ndarray | None = None, iteration_s: float = math.nan) -> LoopStep:
        """The loop's state now (no iteration)."""
        if not self.plant.is_finite():
            nan = np.full(self.task.num_points, np.nan)
            return LoopStep(self.iteration, np.full((self.task.num_points, 3), np.nan), nan, None, command,
                            iteration_s, False, False, finite=False)  # fmt: skip
        y = self.plant.points(self.task.point_tet, self.task.point_weights)
        err = self.task.errors(y)
        converged = bool(err.max() < self.task.tolerance)
        exhausted = not converged and self.iteration >= self.max_iterations
        diag = self.plant.diagnostics()
        stalled = "" if converged or command is None else self._stalled(float(err.max()), diag)
        return LoopStep(self.iteration, y, err, diag, command, iteration_s, converged, exhausted, stalled=stalled)

    def _stalled(self, error: float, diag: PlantDiagnostics) -> str:
        """Record this iteration; the limit the loop is held at without progress (``STALL_WINDOW``), or ""."""
        near = ""
        if diag.peak_strain >= STALL_NEAR * self.task.strain_limit:
            near = "strain"
        elif diag.max_jaw_strain >= STALL_NEAR * self.task.jaw_strain_limit:
            near = "jaw"
        elif np.isfinite(self.task.force_limit) and diag.max_force >= STALL_NEAR * self.task.force_limit:
            near = "force"
        self._history.append((error, near))
        p = self.patience
        if p and len(self._history) > p and min(e for e, _ in self._history[-p:]) > (
                min(e for e, _ in self._history[:-p]) - STALL_PROGRESS):  # fmt: skip
            return "progress"
        if len(self._history) <= STALL_WINDOW:
            return ""
        before = min(e for e, _ in self._history[:-STALL_WINDOW])
        window = self._history[-STALL_WINDOW:]
        if min(e for e, _ in window) > before - STALL_PROGRESS and all(n for _, n in window):
            return window[-1][1]
        return ""

    def step(self) -> LoopStep:
        """One iteration unless the loop is done (then the last step again, unchanged)."""
        if self.last.done:
            return self.last
        cmd = np.asarray(self.controller.command(self.plant.state), float).reshape(-1, 3)
        if not np.all(np.isfinite(cmd)):
            raise FloatingPointError("the controller returned a non-finite command")
        self.plant.step(cmd)
        self.iteration += 1
        self.last = self.measure(cmd, self.controller.last_iteration_s)
        return self.last

    def set_goals(self, goals: np.ndarray) -> None:
        """New goals (P, 3) m (the controller sees them at its next iteration); the stop rule is re-evaluated."""
        goals = np.asarray(goals, float).reshape(self.task.num_points, 3)
        if not np.array_equal(goals, self.task.goals):
            for k, g in enumerate(goals):
                self.task.set_goal(k, g)
            self.controller.set_goals(goals)
            self._history.clear()  # progress is judged toward the new goals
            self.last = self.measure()

    def start_along(self, travel: np.ndarray) -> None:
        """Seed the controller's nominal sequence along a planned gripper travel (G, 3) m (the reach check's plan;
        ``MPPI.seed_nominal``), unless ``plan_seed`` is off or the controller has no nominal sequence to seed."""
        if self.config.plan_seed and hasattr(self.controller, "seed_nominal"):
            self.controller.seed_nominal(travel)

    def restart(self) -> None:
        """Hand over again from the plant's current state: the controller forgets what it learnt and the
        iteration count starts from 0."""
        self.controller.reset()
        self.iteration = 0
        self._history.clear()
        self.last = self.measure()

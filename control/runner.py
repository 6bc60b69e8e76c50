"""A scenario's closed loop, headless: its setup (scene, settings, targets) and ``run_scenario`` (``ClosedLoop``
until the targets are within tolerance), with the whole history as a ``RunResult``."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from control.feasibility import check_feasible
from control.grasp import GraspConfig, GraspSelector
from control.identify import IdentifyConfig, as_known, with_inclusion
from control.identify_loop import IdentifyingController, identifying_controller
from control.loop import STALL_PROGRESS, STALL_WINDOW, TASK_SETTINGS, ClosedLoop, LoopSettings, RunConfig
from control.mppi import MPPIConfig
from control.plant import Plant, PlantConfig
from control.reach_check import ReachVerdict, check_reach, verdict_of
from control.scenario import MAX_GRIPPER_DISTANCE, SCHEMA, Scenario, ScenarioError, TargetSpec
from control.settings import replace_from
from control.settle_check import check_settled
from control.task import CostWeights, Task
from sim.checks import InputError, check_device
from sim.mesh_scene import build_mesh_scene
from sim.scenes import Scene, make_scene


@dataclass
class RunResult:
    """Outcome of one closed-loop run. Lengths in mm where the name says so, else SI."""

    scenario: str
    success: bool
    message: str
    iterations: int
    final_error_mm: list[float]  # (P,)
    initial_error_mm: list[float]  # (P,)
    wall_time_s: float  # closed loop only (setup and plant settling excluded: setup_time_s)
    setup_time_s: float
    time_per_iteration_s: float  # median
    peak_strain: float  # plant, over the run
    strain_limit: float
    peak_gripper_force_n: float  # plant, over the run
    force_limit_n: float
    error_mm: list[list[float]]  # (iterations + 1, P): before the first command, then after each
    gripper_mm: list[list[list[float]]]  # (iterations + 1, G, 3) gripper positions
    strain: list[float]  # (iterations + 1,) plant peak strain
    iteration_s: list[float]  # (iterations,)
    rollouts: int
    horizon: int
    device: str
    seed: int
    variant: str
    stiffness_scale: float
    tolerance_mm: float
    config: dict = field(default_factory=dict)
    identification: dict = field(default_factory=dict)  # the estimate after each fitted step (identification on)
    grasp: dict = field(default_factory=dict)  # the selected grasp and the best scored sets (point = "auto")
    reach: dict = field(default_factory=dict)  # the reach check before autonomy (control.reach_check), if made
    refused: str = ""  # why the run was refused before autonomy ("" if it ran)
    complete: bool = True  # False: stopped early on request (Ctrl-C), the iterations done so far
    peak_jaw_strain: float = 0.0  # plant, over the run: the largest jaw strain (the grasped tissue's mean strain)
    jaw_strain_limit: float = 0.3

    def to_json(self) -> dict:
        return {"complete": self.complete, **dataclasses.asdict(self)}


@dataclass
class ScenarioSetup:
    """What a scenario sets up before any plant exists: the scene (with the scenario's grippers), the loop's
    settings and the target specifications (resolved against a plant by ``scenario_targets``)."""

    scene: Scene
    settings: LoopSettings
    targets: list[TargetSpec]
    name: str
    inclusion: dict | None = None  # the plant's stiff region (center m, radius m, factor), unknown to the controller
    grasp: GraspConfig = field(default_factory=GraspConfig)
    auto_grippers: list[int] = field(default_factory=list)  # grippers whose grasp is selected

    @property
    def plant_scene(self) -> Scene:
        """The scene the plant is built from: the controller's, with the inclusion."""
        return self.with_plant_inclusion(self.scene)

    def with_plant_inclusion(self, scene: Scene) -> Scene:
        """``scene`` (this setup's tissue, with any grasp) as the plant has it: with the inclusion, if any."""
        inc = self.inclusion
        return scene if inc is None else with_inclusion(scene, inc["center"], inc["radius"], inc["factor"])

    def controller(self, plant: Plant):
        """The ``ClosedLoop`` controller factory: None (plain MPPI on the plant's scene) unless the controller must
        not see the plant's scene (an inclusion) or identifies it."""
        identify = self.settings.identify
        if not identify.enabled and self.inclusion is None:
            return None
        known = as_known(plant.scene, self.scene)
        inc = self.inclusion
        region = (inc["center"], inc["radius"]) if inc is not None and identify.enabled else None
        return identifying_controller(known, identify, region)


def scenario_setup(scenario: Scenario) -> ScenarioSetup:
    """The scene and settings of a scenario (nothing is built or settled); refuses a device this machine lacks,
    an unknown scene and far grippers. The scenario's keys reach the config fields through their descriptions
    (``replace_from``)."""
    try:
        check_device(scenario.device, f"{scenario.path or 'the scenario'}: run.device")
    except InputError as e:
        raise ScenarioError(str(e)) from None
    try:
        scene = make_scene(scenario.scene) if scenario.mesh is None else build_mesh_scene(scenario.mesh)
    except (ValueError, FileNotFoundError) as e:
        raise ScenarioError(f"scene: {e}") from None
    auto = scenario.auto_grippers
    if len(scenario.grippers):
        points = np.array(scenario.grippers, float)
        for i in auto:  # "auto": selected later, from the scene's default grasp (or its first) as the start
            defaults = scene.gripper_points
            points[i] = defaults[min(i, len(defaults) - 1)]
        for i, p in enumerate(points):
            if i in auto:
                continue
            d = scene.distance_to_tissue(p)
            if d > MAX_GRIPPER_DISTANCE:
                raise ScenarioError(f"grippers[{i}].point {np.round(p * 1e3, 1).tolist()} mm is {d * 1e3:.1f} mm from "
                                    f"the tissue surface (allowed: {MAX_GRIPPER_DISTANCE * 1e3:.0f} mm)")  # fmt: skip
        scene = scene.with_grippers(points)
    settings = loop_settings({section: getattr(scenario, section) for section in SCHEMA})
    run = settings.run
    grasp = replace_from(GraspConfig.for_device(run.device), "grasp", scenario.grasp)
    return ScenarioSetup(scene, settings, list(scenario.targets), scenario.path or scenario.scene,
                         inclusion=scenario.inclusion, grasp=grasp, auto_grippers=auto)  # fmt: skip


def loop_settings(sections: dict[str, dict]) -> LoopSettings:
    """A closed loop's settings from scenario tables: section -> scenario key -> value as a scenario file (or
    ``--set``) gives them, validated (``control.scenario``), in display units; every setting not given takes the
    device's default (``MPPIConfig.for_device``) or its class's. No tables: ``LoopSettings.for_device("cpu")``."""
    table = {section: sections.get(section, {}) for section in SCHEMA}
    run = replace_from(RunConfig(), "run", table["run"])
    run = replace_from(run, "controller", table["controller"])

    def mppi(config: MPPIConfig) -> MPPIConfig:
        for section in ("controller", "predictor", "run"):
            config = replace_from(config, section, table[section])
        return config

    config = mppi(MPPIConfig.for_device(run.device))
    if run.variant == "plain":
        config = mppi(config.plain())
    task = {}
    for section in ("safety", "run"):
        for key, value in table[section].items():
            spec = SCHEMA[section][key]
            if spec.name in TASK_SETTINGS:
                task[spec.name] = spec.to_si(float(value))
    return LoopSettings(mppi=config, plant=replace_from(PlantConfig(), "plant", table["plant"]), run=run, task=task,
                        weights=replace_from(CostWeights(), "cost", table["cost"]),
                        identify=replace_from(IdentifyConfig(), "identification", table["identification"]))  # fmt: skip


def _selector(setup: ScenarioSetup, plant: Plant, task: Task) -> GraspSelector:
    """A grasp selector (and reach checker) for ``task`` from the plant's current state, with the tissue's E as the
    scenario states it (the predictor's ``stiffness_scale`` is MPPI's model mismatch, not the planner's) unless the
    grasp settings give one."""
    cfg, grasp = setup.settings.mppi, setup.grasp
    scene = as_known(plant.scene, setup.scene)  # the controller's: no plant-only inclusion
    if grasp.youngs_modulus is None:
        grasp = dataclasses.replace(grasp, youngs_modulus=scene.material.youngs_modulus)
    return GraspSelector(scene, task, plant.state, grasp, device=plant.device, rate_limit=cfg.rate_limit)


def select_grasps(setup: ScenarioSetup) -> tuple[ScenarioSetup, dict, ReachVerdict]:
    """Grasp selection for the ``point = "auto"`` grippers: a plant with the start grasp settles, the selector
    scores candidates for the targets' goals from there (``control.grasp``, the predictor's prior E), and the
    setup's scene takes the best grasp that the reach check accepts (``control.reach_check.verdict_of``), or the best
    one if none. Returns the new setup, a summary (selected points, the best sets) and that grasp's verdict."""
    plant = setup.settings.make_plant(setup.plant_scene)
    task = setup.settings.make_task(*scenario_targets(setup, plant))
    t0 = time.perf_counter()
    sel = _selector(setup, plant, task)
    ranked = sel.select(grippers=setup.auto_grippers)
    verdicts = [verdict_of(s, sel.scene, task) for s in ranked if s.refined]
    best, verdict = ranked[0], verdict_of(ranked[0], sel.scene, task)
    for s, v in zip([s for s in ranked if s.refined], verdicts, strict=True):
        if v.reachable:
            best, verdict = s, v
            break
    secs = time.perf_counter() - t0
    verdict.seconds = secs
    summary = {"selected_mm": (best.points * 1e3).round(2).tolist(), "select_s": secs,
               "sets": len(ranked), "grippers": best.num_grippers, "best": [s.to_json() for s in ranked[:5]],
               "start": next((s.to_json() for s in ranked if s.preselected), {})}  # fmt: skip
    scene = setup.scene.with_grippers(best.points)
    # the goals stay where they were set: a goal offset is from the target as the user saw it (settled on the start
    # grasp), and the selection planned toward that point; the new grasp settles the tissue differently (a lift of
    # 2.8 mm at a target near it, liver near-s0-t001), so an offset taken again there would be another goal
    targets = [dataclasses.replace(t, goal=task.goals[i].copy(), goal_offset=None) for i, t in enumerate(setup.targets)]
    return dataclasses.replace(setup, scene=scene, auto_grippers=[], targets=targets), summary, verdict


def reach_verdict(setup: ScenarioSetup, plant: Plant, task: Task) -> ReachVerdict:
    """Whether the setup's grasp reaches the task's goals within the limits (``control.reach_check``), from the
    plant's current state, as the controller knows the tissue."""
    return check_reach(_selector(setup, plant, task))


def scenario_targets(setup: ScenarioSetup, plant: Plant) -> tuple[np.ndarray, ...]:
    """The scenario's targets on ``plant`` (settled): tets (P,), barycentric weights (P, 4), goals (P, 3) m and
    rest points (P, 3) m (``LoopSettings.make_task``'s order). A goal offset is taken from the target's position
    in the plant's current state (what the user sees). Refuses a vertex that does not exist, a point far
    outside the tissue and targets or grippers that cannot work (``control.feasibility``)."""
    scene = setup.scene
    points = []
    for i, t in enumerate(setup.targets):
        if t.vertex is not None:
            V = len(scene.surface_vertices)
            if t.vertex >= V:
                raise ScenarioError(
                    f"targets[{i}].vertex = {t.vertex} does not exist: the scene has vertices 0..{V - 1}"
                )
            points.append(scene.surface_vertices[t.vertex])
        else:
            points.append(t.point)
    points = np.array(points, float)
    try:
        probe = Task.from_points(scene, plant.model, points, points)
    except ValueError as e:
        raise ScenarioError(f"targets: {e}") from None
    start = plant.points(probe.point_tet, probe.point_weights)
    goals = np.array([t.goal if t.goal is not None else start[i] + t.goal_offset for i, t in enumerate(setup.targets)])
    check_feasible(plant.scene, plant.model, points, goals, start, setup.settings.get("task", "tolerance"))
    return probe.point_tet, probe.point_weights, goals, points


def build_scenario(scenario: Scenario) -> tuple[Scene, Plant, Task, MPPIConfig]:
    """Scene (with the plant's material), plant (settled), task and controller settings of a scenario."""
    setup = scenario_setup(scenario)
    if setup.auto_grippers:
        setup, _, _ = select_grasps(setup)
    plant = setup.settings.make_plant(setup.plant_scene)
    task = setup.settings.make_task(*scenario_targets(setup, plant))
    if scenario.mesh is not None:  # a scenario's own organ must start within its limits
        check_settled(plant, task)
    scene = as_known(plant.scene, setup.scene)  # no inclusion
    return scene, plant, task, setup.settings.mppi


ProgressFn = Callable[[int, np.ndarray, float], None]


def run_scenario(
    scenario: Scenario,
    progress: ProgressFn | None = None,
    config_overrides: dict | None = None,
    should_stop: Callable[[], bool] | None = None,
    notify: Callable[[str], None] | None = None,
) -> RunResult:
    """Run the closed loop of ``scenario`` (``ClosedLoop``: measure, stop if every target is within tolerance,
    else one MPPI iteration and one plant step) for at most ``run.max_iterations`` iterations.

    ``progress(iteration, errors (P,) m, seconds of the last iteration)`` is called after each iteration.
    ``config_overrides``: ``MPPIConfig`` fields (SI units) replaced after the scenario's own settings.
    A goal out of reach ends at max_iterations with a message; a plant blow-up is detected and reported.
    ``should_stop()``, asked after each iteration: True ends the run there, ``complete=False`` (Ctrl-C).
    Unless ``run.check_reach`` is off, the reach check (``control.reach_check``; with ``point = "auto"`` the selected
    grasp's) runs before the first iteration, ``notify(line)`` is told its verdict, and a goal out of reach is refused
    there: no iteration, ``refused`` and ``message`` say which limit stops it and where.
    """
    t_setup = time.perf_counter()
    setup = scenario_setup(scenario)
    settings = setup.settings
    if config_overrides:
        settings = dataclasses.replace(settings, mppi=dataclasses.replace(settings.mppi, **config_overrides))
    setup = dataclasses.replace(setup, settings=settings)
    grasp, verdict = {}, None
    if setup.auto_grippers:
        setup, grasp, verdict = select_grasps(setup)
    plant = settings.make_plant(setup.plant_scene)
    task = settings.make_task(*scenario_targets(setup, plant))
    if scenario.mesh is not None:  # a scenario's own organ must start within its limits
        check_settled(plant, task)
    if settings.run.check_reach:
        if verdict is None:
            verdict = reach_verdict(setup, plant, task)
        if notify is not None:
            notify(f"reach check ({verdict.seconds:.1f} s): {verdict.message()}")
    loop = ClosedLoop.from_settings(plant, task, settings, controller=setup.controller(plant))
    config = loop.config
    setup_s = time.perf_counter() - t_setup
    reach = {} if verdict is None else verdict.to_json()
    if verdict is not None and settings.run.check_reach and not verdict.reachable:
        return _refused(setup, loop, task, settings, verdict, setup_s, grasp, reach, scenario.device)
    if verdict is not None and settings.run.check_reach:
        loop.start_along(verdict.travel)  # MPPI starts along the plan that the check accepted
    step = loop.last
    initial = step.errors.copy()
    errors, strains, grips, iter_s = [step.errors], [step.diagnostics.peak_strain], [plant.gripper_positions()], []
    peak_force, peak_jaw = step.diagnostics.max_force, step.diagnostics.max_jaw_strain
    message = "targets already within tolerance" if step.converged else ""
    stopped = False
    t0 = time.perf_counter()
    while not step.done:
        step = loop.step()
        iter_s.append(step.iteration_s)
        if not step.finite:
            message = f"the plant blew up (non-finite positions) at iteration {step.iteration}"
            break
        errors.append(step.errors)
        strains.append(step.diagnostics.peak_strain)
        grips.append(plant.gripper_positions())
        peak_force = max(peak_force, step.diagnostics.max_force)
        peak_jaw = max(peak_jaw, step.diagnostics.max_jaw_strain)
        if progress is not None:
            progress(step.iteration, step.errors, step.iteration_s)
        if should_stop is not None and not step.done and should_stop():
            message, stopped = f"interrupted (Ctrl-C) after {step.iteration} iterations", True
            break
    wall = time.perf_counter() - t0
    it, success = step.iteration, step.converged
    if success and not message:
        message = f"every target within {task.tolerance * 1e3:g} mm after {it} iterations"
    elif step.stalled == "progress" and not message:
        final = np.round(errors[-1] * 1e3, 2).tolist()
        message = (f"stalled: no target came {STALL_PROGRESS * 1e3:g} mm closer in {loop.patience} iterations (run."
                   f"patience), errors {final} mm after {it} iterations")  # fmt: skip
    elif step.stalled and not message:
        final = np.round(errors[-1] * 1e3, 2).tolist()
        limit = {"strain": f"strain limit {task.strain_limit:g}", "force": f"force limit {task.force_limit:g} N",
                 "jaw": f"jaw strain limit {task.jaw_strain_limit:g}"}  # fmt: skip
        limit = limit[step.stalled]
        message = (f"stalled: held at the {limit} for {STALL_WINDOW} iterations without progress, errors {final} mm "
                   f"after {it} iterations (the goal is out of reach within the limits)")  # fmt: skip
    elif not message:
        final = np.round(errors[-1] * 1e3, 2).tolist()
        message = (f"not converged: max_iterations = {loop.max_iterations} reached with errors {final} mm "
                   "(goal out of reach or too few iterations)")  # fmt: skip
    cfg = dataclasses.asdict(config)
    return RunResult(
        scenario=setup.name, success=success, message=message, iterations=it,
        final_error_mm=(errors[-1] * 1e3).tolist(), initial_error_mm=(initial * 1e3).tolist(),
        wall_time_s=wall, setup_time_s=setup_s,
        time_per_iteration_s=float(np.median(iter_s)) if iter_s else 0.0,
        peak_strain=float(np.nanmax(strains)), strain_limit=task.strain_limit,
        peak_gripper_force_n=float(peak_force), force_limit_n=float(task.force_limit),
        error_mm=[(e * 1e3).tolist() for e in errors], gripper_mm=[(g * 1e3).tolist() for g in grips],
        strain=[float(x) for x in strains], iteration_s=iter_s, rollouts=config.rollouts, horizon=config.horizon,
        device=scenario.device, seed=config.seed, variant=settings.run.variant,
        stiffness_scale=config.stiffness_scale, tolerance_mm=task.tolerance * 1e3, config=cfg,
        identification=_identification(loop.controller), grasp=grasp, complete=not stopped,
        peak_jaw_strain=float(peak_jaw), jaw_strain_limit=float(task.jaw_strain_limit), reach=reach,
    )  # fmt: skip


def _refused(setup: ScenarioSetup, loop: ClosedLoop, task: Task, settings: LoopSettings, verdict: ReachVerdict,
             setup_s: float, grasp: dict, reach: dict, device: str) -> RunResult:  # fmt: skip
    """The result of a run refused before autonomy: no iteration, the reason in ``message`` and ``refused``."""
    step, config = loop.last, loop.config
    err = (step.errors * 1e3).tolist()
    why = f"refused before autonomy: {verdict.message()}"
    return RunResult(
        scenario=setup.name, success=bool(step.converged), message=why, iterations=0, final_error_mm=err,
        initial_error_mm=err, wall_time_s=0.0, setup_time_s=setup_s, time_per_iteration_s=0.0,
        peak_strain=float(step.diagnostics.peak_strain), strain_limit=task.strain_limit,
        peak_gripper_force_n=float(step.diagnostics.max_force), force_limit_n=float(task.force_limit),
        error_mm=[err], gripper_mm=[(loop.plant.gripper_positions() * 1e3).tolist()],
        strain=[float(step.diagnostics.peak_strain)], iteration_s=[], rollouts=config.rollouts,
        horizon=config.horizon, device=device, seed=config.seed, variant=settings.run.variant,
        stiffness_scale=config.stiffness_scale, tolerance_mm=task.tolerance * 1e3, config=dataclasses.asdict(config),
        grasp=grasp, peak_jaw_strain=float(step.diagnostics.max_jaw_strain),
        jaw_strain_limit=float(task.jaw_strain_limit), reach=reach, refused=verdict.message(),
    )  # fmt: skip


def _identification(controller) -> dict:
    """The identifier's estimates over the run (empty unless it identified)."""
    if not isinstance(controller, IdentifyingController) or not controller.enabled:
        return {}
    idf = controller.identifier
    controller.finish()
    return {"parameters": list(idf.names), "estimate": [e.values for e in controller.estimates],
            "std": [e.std for e in controller.estimates], "final": idf.estimate().values,
            "final_std": idf.estimate().std}  # fmt: skip

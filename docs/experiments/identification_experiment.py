"""Online stiffness identification in the closed loop: the runs behind the identification experiment's report
(bench/results/identification_experiment/<card>-<commit>/identification.md).

Parts (each writes ``identification_<part>.json`` into ``--out``, default ``results/identification_experiment/``;
``report`` turns them into the Markdown report and its figures there):

* ``estimates``: patch_1..4 and liver_1..4 from a predictor at 0.4 x and 2.5 x the plant's E, identification on,
  20 iterations while the controller works the task (it keeps holding the goal once there), observations with
  0.5 mm / 0.02 N noise: the estimate, its uncertainty and the gripper-force forecast against the plant's.
* ``protocol``: success and iterations with identification on and off at 0.4 x, 0.7 x, 1.0 x (matched) and 2.5 x
  on the patch protocol (4 targets x ``--seeds``) and the liver scenarios (seed 0).
* ``seeds``: liver_1 over seeds 0..``--seeds`` (0.4 x on / off, matched, 2.5 x on / off).
* ``inclusion``: a liver (and a patch) whose plant has a stiff inclusion at a known place (factor 5); E, the
  attachment and the inclusion factor are identified; the predictor's deformation error at the targets (an
  open-loop replay of the run's commands) with the nominal and with the identified stiffness field.
* ``step``: the plant's E steps x 1.5 at iteration 10 of 30 (patch_2, liver_1).
* ``report``: identification.md and identification_*.png from the JSON files.

Usage: ``PYTHONPATH=. python docs/experiments/identification_experiment.py PART [--device cuda] [--quick]``
(``--quick``: a dry run with the smallest sizes, to check a GPU script on a CPU).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import warp as wp

from control.experiment_report import code_commit, load_note, machine_description
from control.identify import Identifier, IdentifyConfig, with_inclusion
from control.identify_loop import IdentifyingController, ObservationNoise
from control.mppi import MPPI
from control.plant import Plant
from control.replicas import model_tet_order
from control.runner import build_scenario
from control.scenario import load_scenario, parse_scenario
from sim import configure_warp
from sim.solver import rest_at_state
from sim.types import Control, make_state

PATCH = ["patch_1", "patch_2", "patch_3", "patch_4"]
LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]
NOISE = ObservationNoise(position=0.0005, force=0.02)
# inclusion scenarios: (scenario dict, inclusion centre m, radius m); the target, the grasp and the region
# between them: a stiff region there changes how the gripper's motion reaches the target
INCLUSIONS = {
    "liver_inclusion": (
        {"scene": "liver", "description": "a liver point 40 mm from the grasp with a 25 mm inclusion between them",
         "plant": {"youngs_modulus": 5000.0}, "predictor": {"stiffness_scale": 1.0},
         "targets": [{"vertex": 718, "goal_offset_mm": [0.0, 4.0, 6.0]}],
         "safety": {"force_limit_n": 8.0}, "run": {"max_iterations": 60}},
        [-0.040, -0.055, 0.025], 0.025,
    ),
    "patch_inclusion": (
        {"scene": "patch", "description": "patch target between the grasp and a 15 mm inclusion",
         "plant": {"youngs_modulus": 20000.0}, "predictor": {"stiffness_scale": 1.0},
         "grippers": [{"point": [0.05, 0.0, 0.0]}],
         "targets": [{"point": [0.0, 0.01, 0.0], "goal_offset_mm": [-4.0, 3.0, 0.0]}], "run": {"max_iterations": 60}},
        [0.025, 0.005, 0.0], 0.015,
    ),
}  # fmt: skip


# ---------------------------------------------------------------------------------------------------- one run
def run(
    scenario,
    *,
    prior: float,
    identify: bool,
    parameters: tuple[str, ...] = ("youngs_modulus",),
    noise: ObservationNoise | None = NOISE,
    iterations: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    inclusion: tuple[list, float, float] | None = None,
    e_step: tuple[int, float] | None = None,
    forecast: bool = False,
) -> dict:
    """One closed loop. ``scenario``: a shipped name or a scenario dict. ``prior``: the predictor's E as a factor on
    the plant's (the identifier's prior). ``iterations``: a fixed count (the controller keeps working after it
    reaches the goal) or None (stop once every target is within tolerance, at most ``run.max_iterations``).
    ``inclusion``: (centre m, radius m, factor) in the plant, known to the identifier by place. ``e_step``:
    (iteration, factor): the plant's E is multiplied then. ``forecast``: record the controller's force forecast."""
    sc = _scenario(scenario).with_overrides(seed=seed, device=device)
    scene, plant, task, cfg = build_scenario(sc)
    E = float(scene.material.youngs_modulus)  # the plant's (the scenario's) E; the scene is the nominal one
    if inclusion is not None:
        center, radius, factor = np.asarray(inclusion[0], float), float(inclusion[1]), float(inclusion[2])
        plant = Plant(with_inclusion(scene, center, radius, factor), device=device, dt=cfg.dt)
    cfg = dataclasses.replace(cfg, stiffness_scale=prior)
    mppi = MPPI(scene, task, cfg, device=device)
    idcfg = IdentifyConfig(parameters=parameters)
    region = (np.asarray(inclusion[0], float), float(inclusion[1])) if inclusion is not None else None
    idf = Identifier(scene, idcfg, prior_youngs_modulus=prior * E, inclusion=region, dt=plant.dt, device=device)
    if noise is not None:  # a noise sequence of its own for every run
        key = f"{sc.path or sc.description}|{prior}|{seed}|{identify}"
        noise = dataclasses.replace(noise, seed=int.from_bytes(key.encode(), "little") % (2**32))
    ctl = IdentifyingController(mppi, idf, plant, noise=noise, enabled=identify)
    limit = iterations or int(sc.run.get("max_iterations", 200))
    rec = {"scenario": sc.path or sc.description, "prior": prior, "identify": identify, "seed": seed,
           "parameters": list(idf.names), "true": {"youngs_modulus": E}, "tolerance_mm": task.tolerance * 1e3,
           "error_mm": [], "estimate": [], "std": [], "force_n": [], "forecast_n": [], "model_force_n": [],
           "strain": [], "iteration_s": [], "identify_s": [], "commands": [], "device": device}  # fmt: skip
    if inclusion is not None:
        rec["true"]["inclusion"] = float(inclusion[2])
        rec["inclusion"] = {"center_mm": (np.asarray(inclusion[0]) * 1e3).tolist(), "radius_mm": inclusion[1] * 1e3}
    if "attachment" in idf.names:
        rec["true"]["attachment"] = 1.0
    err = task.errors(plant.points(task.point_tet, task.point_weights))
    rec["error_mm"].append(float(err.max() * 1e3))
    success_at = None
    t0 = time.perf_counter()
    for it in range(limit):
        if iterations is None and err.max() < task.tolerance:
            break
        if e_step is not None and it == e_step[0]:
            rec["true"]["youngs_modulus"] = E * e_step[1]
            plant.model.youngs_modulus.fill_(E * e_step[1])
        cmd = ctl.command(plant.state)
        if forecast:
            rec["forecast_n"].append(mppi.forecast_force(plant.state, cmd))
        plant.step(cmd)
        force = np.linalg.norm(_force(plant), axis=1).max()
        err = task.errors(plant.points(task.point_tet, task.point_weights))
        if success_at is None and err.max() < task.tolerance:
            success_at = it + 1
        rec["error_mm"].append(float(err.max() * 1e3))
        rec["force_n"].append(float(force))
        rec["strain"].append(float(_strain(plant)))
        rec["iteration_s"].append(mppi.last_iteration_s)
        rec["identify_s"].append(ctl.last_identify_s)
        rec["commands"].append(np.asarray(cmd).tolist())
        if forecast:  # the force the controller's model gives the measured state (base of every force forecast)
            rec["model_force_n"].append(_model_force(mppi, plant))
        est = idf.estimate() if identify else None
        rec["estimate"].append(est.values if est else {})
        rec["std"].append(est.std if est else {})
    # the last command's observation is fitted too (the controller would do it at its next command)
    if identify and ctl._last_command is not None:
        est = ctl.fit_last_step()
        rec["final_estimate"], rec["final_std"] = est.values, est.std
    rec["identified_forecast_n"] = ctl.forecasts  # step k's force as the identified model forecast it
    rec["wall_s"] = time.perf_counter() - t0
    rec["iterations"] = len(rec["force_n"])
    rec["success"] = success_at is not None
    rec["success_iteration"] = success_at
    rec["peak_strain"] = max(rec["strain"], default=0.0)
    rec["strain_limit"] = task.strain_limit
    return rec


FINE = {"liver": "liver-fine", "triangulation": "triangulation-fine"}
USE_FINE = False  # --fine: the liver scenarios on the paper-scale fine liver (the CUDA default)


def _scenario(scenario):
    """A shipped name or a dict as a Scenario; with ``USE_FINE`` the liver ones on the fine liver."""
    import tomllib

    from control.scenario import SCENARIO_DIR

    if isinstance(scenario, str):
        if not USE_FINE:
            return load_scenario(scenario)
        data = tomllib.loads((SCENARIO_DIR / f"{scenario}.toml").read_text())
        name = str(SCENARIO_DIR / f"{scenario}.toml")
    else:
        data, name = dict(scenario), ""
    if USE_FINE:
        data["scene"] = FINE.get(data.get("scene", "patch"), data.get("scene", "patch"))
    return parse_scenario(data, name)


def _force(plant) -> np.ndarray:
    from control.identify_loop import plant_force

    return plant_force(plant)


def _strain(plant) -> float:
    return float(plant.diagnostics().peak_strain)


def _model_force(mppi: MPPI, plant: Plant) -> float:
    """N: the largest gripper force the controller's model (its measure model: the predictor's material) gives
    the plant's measured state."""
    f = mppi._measure_solver.compute_diagnostics(plant.state).gripper_force.numpy()[0, : mppi.num_grippers]
    return float(np.linalg.norm(f, axis=1).max())


def _log(rec: dict) -> None:
    est = rec["estimate"][-1] if rec["estimate"] and rec["estimate"][-1] else {}
    shown = {k: round(v / rec["true"][k], 3) for k, v in est.items()}
    print(f"{rec['scenario'].split('/')[-1]} prior {rec['prior']} ident {rec['identify']} seed {rec['seed']}: "
          f"{'ok' if rec['success'] else 'FAIL'} at {rec['success_iteration']} of {rec['iterations']} it, "
          f"final {rec['error_mm'][-1]:.2f} mm, estimate/true {shown}, {rec['wall_s']:.1f} s", flush=True)  # fmt: skip


# ---------------------------------------------------------------------------------------------------- parts
def part_estimates(a) -> list[dict]:
    names = (PATCH[:1] + LIVER[:1]) if a.quick else PATCH + LIVER
    names = [n for n in names if not a.scenarios or n in a.scenarios]
    out = []
    for name in names:
        for prior in (0.4, 2.5):
            rec = run(name, prior=prior, identify=True, iterations=3 if a.quick else 20, device=a.device,
                      forecast=True)  # fmt: skip
            _log(rec)
            out.append(rec)
            # the same run without identification, for the force forecast
            rec = run(name, prior=prior, identify=False, iterations=3 if a.quick else 20, device=a.device,
                      forecast=True)  # fmt: skip
            _log(rec)
            out.append(rec)
    return out


def part_protocol(a) -> list[dict]:
    patch, liver = (PATCH[:1], LIVER[:1]) if a.quick else (PATCH, LIVER)
    seeds = range(1 if a.quick else a.seeds)
    out = []
    for prior in (0.4, 0.7, 1.0, 2.5):
        for identify in (True, False):
            if prior == 1.0 and identify:
                continue  # matched: the reference
            for name in patch:
                for seed in seeds:
                    out.append(run(name, prior=prior, identify=identify, seed=seed, device=a.device))
                    _log(out[-1])
            for name in liver:
                out.append(run(name, prior=prior, identify=identify, seed=0, device=a.device))
                _log(out[-1])
    return out


def part_seeds(a) -> list[dict]:
    """liver_1 over seeds 0..``--seeds``: identification on and off at 0.4 x and 2.5 x, and the matched predictor."""
    out = []
    for seed in range(1 if a.quick else a.seeds + 1):
        for prior, identify in ((0.4, True), (0.4, False), (1.0, False), (2.5, True), (2.5, False)):
            out.append(run("liver_1", prior=prior, identify=identify, seed=seed, device=a.device))
            _log(out[-1])
    return out


def part_inclusion(a) -> list[dict]:
    out = []
    for name, (data, center, radius) in INCLUSIONS.items():
        rec = run(data, prior=1.0, identify=True, parameters=("youngs_modulus", "attachment", "inclusion"),
                  iterations=3 if a.quick else 25, device=a.device, inclusion=(center, radius, 5.0))  # fmt: skip
        rec["name"] = name
        rec["replay"] = replay_errors(data, rec, (center, radius, 5.0), a.device)
        _log(rec)
        print("  replay (mm): ", rec["replay"])
        out.append(rec)
    return out


def part_step(a) -> list[dict]:
    out = []
    for name, prior in (("patch_2", 0.4), ("liver_1", 2.5)):
        rec = run(name, prior=prior, identify=True, iterations=6 if a.quick else 30, device=a.device,
                  e_step=(3 if a.quick else 10, 1.5))  # fmt: skip
        _log(rec)
        out.append(rec)
    return out


def replay_errors(data: dict, rec: dict, inclusion, device: str) -> dict:
    """The predictor's deformation error at the targets: the run's commands replayed open loop from the plant's
    start state on the predictor (its solver, rest shape at that state, no gravity: as in the rollouts) with the
    nominal stiffness field and with the identified one, against the plant's own targets along the run; and the
    plant's own model class with each field (``*_accurate``: its solver and gravity, settled on the original rest
    shape, as the identifier's copies). Returns mm: the mean, max and final target error."""
    sc = _scenario(data).with_overrides(device=device)
    scene, plant, task, cfg = build_scenario(sc)
    plant = Plant(with_inclusion(scene, np.asarray(inclusion[0]), inclusion[1], inclusion[2]), device=device,
                  dt=cfg.dt)  # fmt: skip
    cmds = np.asarray(rec["commands"], float)
    truth = []
    for c in cmds:
        plant.step(c)
        truth.append(plant.points(task.point_tet, task.point_weights))
    truth = np.array(truth)
    plant.reset()
    out = {}
    E = rec["true"]["youngs_modulus"]
    fitted = rec.get("final_estimate", rec["estimate"][-1])
    idf = Identifier(scene, IdentifyConfig(parameters=tuple(rec["parameters"])),
                     inclusion=(np.asarray(inclusion[0]), inclusion[1]), dt=plant.dt, device=device)  # fmt: skip
    for label, values in (("nominal", {"youngs_modulus": E}), ("identified", fitted)):
        idf.theta = np.array([np.log(values.get(k, E if k == "youngs_modulus" else 1.0) / (idf.E0 if k ==
                              "youngs_modulus" else 1.0)) for k in idf.names])  # fmt: skip
        # the predictor: its solver, on the plant's start state as its rest shape, no gravity (as the rollouts)
        mppi = MPPI(scene, task, dataclasses.replace(cfg, stiffness_scale=1.0), device=device)
        idf.apply(mppi)
        y = _open_loop(mppi, plant, cmds, task)
        # the plant's own model class (its solver, gravity, settled on its original rest shape) with this field
        field = Plant(dataclasses.replace(scene, tet_stiffness_scale=idf.predictor_scale()).with_material(
            youngs_modulus=idf.youngs_modulus), device=device, dt=cfg.dt)  # fmt: skip
        y_acc = []
        for c in cmds:
            field.step(c)
            y_acc.append(field.points(task.point_tet, task.point_weights))
        for key, yy in ((label, y), (f"{label}_accurate", np.array(y_acc))):
            e = np.linalg.norm(yy - truth, axis=2).max(axis=1) * 1e3
            out[key] = {"mean_mm": float(e.mean()), "final_mm": float(e[-1]), "max_mm": float(e.max())}
    disp = np.linalg.norm(truth - plant.points(task.point_tet, task.point_weights)[None], axis=2).max(axis=1) * 1e3
    out["target_travel_mm"] = float(disp.max())
    return out


def _open_loop(mppi: MPPI, plant: Plant, cmds: np.ndarray, task) -> np.ndarray:
    """(K, P, 3) m: the targets of the predictor driven open loop by ``cmds`` from the plant's current state."""
    st = make_state(mppi.model, 1)
    st.assign(plant.state)
    rest_at_state(mppi.model, mppi._measure_model, plant.state)
    ctrl = Control(wp.zeros((1, mppi.num_grippers), dtype=wp.vec3, device=mppi.device))
    out = []
    nodes = mppi.model.tets_np
    # the task's tets are in the plant's order; map to the predictor's
    inv = np.empty(len(nodes), int)
    order_pred = model_tet_order(mppi.model, mppi.scene.mesh.tets)
    inv[order_pred] = np.arange(len(order_pred))
    tet = inv[model_tet_order(plant.model, plant.scene.mesh.tets)[task.point_tet]]
    for c in cmds:
        ctrl.gripper_targets.assign(np.asarray(c, np.float32).reshape(1, -1, 3))
        mppi.solver.step(st, st, ctrl, mppi.config.dt)
        x = st.positions.numpy()[0]
        out.append(np.einsum("pk,pkj->pj", task.point_weights, x[nodes[tet]]))
    return np.array(out)


# ---------------------------------------------------------------------------------------------------- main
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=["estimates", "protocol", "seeds", "inclusion", "step", "report"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seeds", type=int, default=3, help="patch seeds per target in the protocol")
    ap.add_argument("--quick", action="store_true", help="a dry run with the smallest sizes")
    ap.add_argument(
        "--out", type=Path, default=Path("results/identification_experiment"), help="folder of the JSON files"
    )
    ap.add_argument("--fine", action="store_true", help="the liver scenarios on liver-fine (the CUDA default)")
    ap.add_argument("--scenarios", nargs="+", choices=PATCH + LIVER, help="estimates: only these scenarios")
    a = ap.parse_args()
    global USE_FINE
    USE_FINE = a.fine
    configure_warp()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.part == "report":
        from identification_report import write_report  # next to this file

        write_report(a.out)
        return
    t0 = time.perf_counter()
    recs = {"estimates": part_estimates, "protocol": part_protocol, "seeds": part_seeds, "inclusion": part_inclusion,
            "step": part_step}[a.part](a)  # fmt: skip
    wall = time.perf_counter() - t0
    doc = {"part": a.part, "machine": machine_description(a.device), "device": a.device, "load": load_note(),
           "wall_s": wall, "commit": code_commit(), "quick": a.quick, "runs": recs}  # fmt: skip
    suffix = "_quick" if a.quick else ("" if a.device == "cpu" else f"_{a.device.split(':')[0]}")
    suffix += "_fine" if a.fine else ""
    path = a.out / f"identification_{a.part}{suffix}.json"
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path} ({wall:.0f} s)")


if __name__ == "__main__":
    main()

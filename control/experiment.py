"""The paper's protocol (section V) run on the shipped scenarios: the planned runs, a run log to resume from
(runs.jsonl), and the report at the end (``control.experiment_report``).

The protocol is the shipped sweep ``control/sweeps/paper_protocol.toml``: ``plan`` reads it, sets its groups' seeds,
iterations, rollout budgets, device and mesh from a ``Protocol`` and expands it (``control.sweep.expand``); the runs go
through the sweep's in-process engine (``control.sweep.run_each``) and its run log (``control.sweep``'s records).
``PlannedRun.key`` keeps the form of earlier runs.jsonl files, so that ``--resume`` still takes their runs."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from control.experiment_report import write_report
from control.protocol import Protocol
from control.runner import RunResult, run_scenario
from control.scenario import ScenarioError, load_scenario
from control.sweep import SweepRun, append_record, expand, finished, read_records, run_each
from control.sweep_file import SWEEP_DIR, Sweep, load_sweep

PAPER_SWEEP = SWEEP_DIR / "paper_protocol.toml"
LIVER_GROUPS = ("liver", "liver_plain", "triangulation")  # run on the protocol's liver scene (coarse or fine)


def _run(name: str, log: Callable[[str], None], config: dict | None = None, scene_variant=None, *,
         progress=None, settings: dict | None = None, **over) -> RunResult | None:  # fmt: skip
    try:
        sc = load_scenario(name).with_settings(settings or {}).with_overrides(**over)
        if scene_variant is not None:
            sc = dataclasses.replace(sc, scene=scene_variant(sc.scene))
        r = run_scenario(sc, progress=progress, config_overrides=config)
    except (ScenarioError, FloatingPointError) as e:
        log(f"{name} {over}: REFUSED: {e}")
        return None
    checks = (("strain", r.peak_strain, r.strain_limit), ("force N", r.peak_gripper_force_n, r.force_limit_n))
    over_limits = [f"{what} {v:.3g} > limit {lim:g}" for what, v, lim in checks if not v <= lim]
    log(f"{name} {over}: {'ok' if r.success else 'FAIL'} {r.iterations} it, err {np.round(r.final_error_mm, 2)} mm, "
        f"{r.wall_time_s:.1f} s, {r.time_per_iteration_s:.3f} s/it, strain {r.peak_strain:.3f}"
        + (f"; OVER THE SAFETY LIMITS: {', '.join(over_limits)}" if over_limits else ""))  # fmt: skip
    return r


@dataclass(frozen=True)
class PlannedRun:
    """One run of the protocol: the group it is reported in, the shipped scenario, MPPIConfig overrides (or
    None), scenario overrides (seed, device, ...) and settings (``Protocol.settings``). ``key`` identifies it in
    runs.jsonl."""

    group: str
    name: str
    config: dict | None
    overrides: dict
    scene: str = ""  # the liver runs: the liver scene the protocol runs them on ("liver" or "liver-fine")
    settings: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        parts = [self.group, self.name, self.config or {}, self.overrides] + ([self.scene] if self.scene else [])
        return json.dumps(parts + ([self.settings] if self.settings else []), sort_keys=True)


def protocol_sweep(p: Protocol) -> Sweep:
    """The shipped paper_protocol sweep with ``p``'s numbers: seeds per group (``repeats``, ``plain_repeats``,
    ``sweep_repeats``, ``liver_repeats``; the liver's plain runs seed 0), the patch runs' iterations, the sweep's M,
    the device, the liver's mesh and ``config``; groups ``p`` switches off (or gives no seeds) are left out."""
    sweep = load_sweep(PAPER_SWEEP)
    seeds = lambda n: tuple(range(n))
    patch_set = {"max_iterations": p.max_iterations}
    fine = {None: "cuda", True: True, False: False}[p.fine_liver]
    changes = {
        "patch": {"seeds": seeds(p.repeats), "run": patch_set},
        "patch_plain": {"seeds": seeds(p.plain_repeats), "run": patch_set},
        "sweep": {"seeds": seeds(p.sweep_repeats), "run": patch_set,
                  "vary": {"controller.rollouts": tuple(p.rollout_sweep)}},
        "liver": {"seeds": seeds(p.liver_repeats) if p.liver else (), "fine_scene": fine},
        "liver_plain": {"seeds": (0,) if p.liver and p.liver_plain else (), "fine_scene": fine},
        "triangulation": {"seeds": seeds(p.liver_repeats) if p.triangulation else (), "fine_scene": fine},
    }  # fmt: skip
    for g in sweep.groups:
        c = dict(changes[g.name])
        if not c["seeds"] or any(not v for v in c.get("vary", {}).values()):
            sweep = sweep.replace_group(g.name, remove=True)
            continue
        run = {**g.settings.get("run", {}), **c.pop("run", {}), "device": p.device}
        sweep = sweep.replace_group(g.name, settings={**g.settings, "run": run}, config=dict(p.config), **c)
    return sweep


def plan(p: Protocol) -> list[PlannedRun]:
    """Every run of the protocol in order: patch (improved), patch_plain, sweep_M, liver, liver_plain,
    triangulation (``protocol_sweep`` expanded)."""
    return [_planned(r, p) for r in expand(protocol_sweep(p))]


def _planned(run: SweepRun, p: Protocol) -> PlannedRun:
    """A sweep run as the protocol names it: group sweep_M for the sweep, the settings the protocol sets as scenario
    overrides (seed, device, iterations, variant, M), ``p.settings`` (``--set``) apart, the liver scene's tag."""
    group = f"sweep_{run.params['controller.rollouts']}" if run.group == "sweep" else run.group
    overrides = {key: value for table in run.settings.values() for key, value in table.items()}
    scene = p.liver_scene_variant("liver") if run.group in LIVER_GROUPS else ""
    return PlannedRun(group, run.name, run.config or p.config, overrides, scene, p.settings)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during the protocol; ``results`` holds the runs finished before it (grouped as run_protocol's)."""

    def __init__(self, results: dict[str, list[RunResult | None]], planned: int):
        super().__init__()
        self.results, self.planned = results, planned


def run_protocol(
    p: Protocol,
    log: Callable[[str], None] = print,
    *,
    done: dict[str, RunResult] | None = None,
    on_result: Callable[[PlannedRun, RunResult], None] | None = None,
) -> dict[str, list[RunResult | None]]:
    """Every run of the protocol, grouped: patch (improved), patch_plain, sweep_M, liver, triangulation.

    ``done``: results by ``PlannedRun.key`` (from runs.jsonl) that are taken instead of running again.
    ``on_result(run, result)`` is called after each finished run (not for refused or taken ones).
    Ctrl-C raises ``Interrupted`` with the runs finished so far.
    """
    out: dict[str, list[RunResult | None]] = {"patch": [], "patch_plain": []}
    runs = plan(p)

    def execute(r: PlannedRun, stop) -> RunResult | None:  # Ctrl-C ends the run at its next iteration (dropped)
        extra = {"scene_variant": p.liver_scene_variant} if r.scene else {}
        extra |= {"settings": r.settings} if r.settings else {}
        return _run(r.name, log, r.config, progress=lambda *_: stop.check(), **extra, **r.overrides)

    try:
        for r, result, _ in run_each(runs, execute, done=done, on_finished=on_result):
            out.setdefault(r.group, []).append(result)
    except KeyboardInterrupt:
        raise Interrupted(out, len(runs)) from None
    return out


RUNS_LOG = "runs.jsonl"


def result_from_json(d: dict) -> RunResult:
    """A RunResult from its runs.jsonl record (strict JSON: null where a number was not finite)."""
    names = {f.name for f in dataclasses.fields(RunResult)}
    kw = {k: (float("nan") if v is None and k in _FLOAT_FIELDS else v) for k, v in d.items() if k in names}
    kw.setdefault("gripper_mm", [])
    try:
        return RunResult(**kw)
    except TypeError as e:
        raise ScenarioError(f"{RUNS_LOG}: a run record of another version ({e}); use another --out-dir") from None


_FLOAT_FIELDS = {"wall_time_s", "setup_time_s", "time_per_iteration_s", "peak_strain", "strain_limit",
                 "peak_gripper_force_n", "force_limit_n", "stiffness_scale", "tolerance_mm", "peak_jaw_strain",
                 "jaw_strain_limit"}  # fmt: skip


def load_runs(out_dir: Path) -> dict[str, RunResult]:
    """Finished runs recorded in ``out_dir``/runs.jsonl, by ``PlannedRun.key``; a last line cut short (the
    process was killed while writing it) is dropped from the file."""
    return {k: result_from_json(r["result"]) for k, r in finished(read_records(out_dir)).items() if "result" in r}


@dataclass
class ExperimentOutcome:
    report: Path
    complete: bool
    finished: int  # runs with a result (run now or resumed)
    resumed: int  # of them, taken from runs.jsonl
    planned: int


def run_experiment(p: Protocol, out_dir: Path, log: Callable[[str], None] = print, *,
                   resume: bool = False) -> ExperimentOutcome:  # fmt: skip
    """Run the protocol, appending each finished run to ``out_dir``/runs.jsonl as it ends, then write the
    report. ``resume``: runs already in runs.jsonl are taken, not run again; without it an existing
    runs.jsonl with runs is refused (``ScenarioError``) so that nothing is lost. Ctrl-C writes the report of
    the runs finished so far, marked incomplete, and returns with ``complete=False``."""
    out_dir = Path(out_dir)
    done = load_runs(out_dir)
    if done and not resume:
        raise ScenarioError(f"{out_dir / RUNS_LOG} already holds {len(done)} finished runs: add --resume to continue "
                            "(runs already there are skipped), or give another --out-dir")  # fmt: skip
    planned = plan(p)
    resumed = sum(r.key in done for r in planned)
    if resumed:
        log(f"resuming: {resumed} of {len(planned)} runs taken from {out_dir / RUNS_LOG}")

    def record(run: PlannedRun, result: RunResult) -> None:  # a sweep's record (control.sweep)
        data = {k: v for k, v in result.to_json().items() if k != "gripper_mm"}
        append_record(out_dir, {"key": run.key, "group": run.group, "name": run.name, "seed": result.seed,
                                "status": "ok", "result": data})  # fmt: skip

    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    complete = True
    try:
        results = run_protocol(p, log, done=done, on_result=record)
    except Interrupted as e:
        results, complete = e.results, False
    elapsed = time.perf_counter() - t0
    finished = sum(r is not None for rs in results.values() for r in rs)
    note = (
        f"{resumed} of the runs were taken from `{RUNS_LOG}` (`--resume`); the time is this call's." if resumed else ""
    )
    if not complete:
        note = (
            f"**Interrupted (Ctrl-C) after {finished} of {len(planned)} runs**: the tables hold the finished runs "
            f"only (all of them are in `{RUNS_LOG}`); the same command with `--resume` runs the rest. {note}"
        ).strip()
    report = write_report(results, p, out_dir, elapsed, (load0, os.getloadavg()[0]), complete=complete, note=note)
    return ExperimentOutcome(report, complete, finished, resumed, len(planned))

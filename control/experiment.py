"""The paper's protocol (section V) run on the shipped scenarios: the planned runs, a run log to resume from
(runs.jsonl), and the report at the end (``control.experiment_report``)."""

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
from control.protocol import LIVER, PATCH, Protocol
from control.runner import RunResult, run_scenario
from control.scenario import ScenarioError, load_scenario
from sim.files import append_jsonl, atomic_write, dumps, read_jsonl
from sim.interrupt import graceful_sigint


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


def plan(p: Protocol) -> list[PlannedRun]:
    """Every run of the protocol in order: patch (improved), patch_plain, sweep_M, liver, liver_plain,
    triangulation."""
    runs: list[PlannedRun] = []
    common = {"device": p.device, "max_iterations": p.max_iterations}
    for name in PATCH:
        runs += [PlannedRun("patch", name, p.config, {"seed": s, **common}) for s in range(p.repeats)]
    for name in PATCH:
        runs += [PlannedRun("patch_plain", name, p.config, {"seed": s, "variant": "plain", **common})
                 for s in range(p.plain_repeats)]  # fmt: skip
    for m in p.rollout_sweep:
        runs += [PlannedRun(f"sweep_{m}", n, p.config, {"seed": s, "rollouts": m, **common})
                 for n in PATCH for s in range(p.sweep_repeats)]  # fmt: skip
    liver = {"device": p.device}
    tag = p.liver_scene_variant("liver")  # the liver runs' scene (liver or liver-fine) is part of their key
    seeds = range(p.liver_repeats)
    if p.liver:
        runs += [PlannedRun("liver", n, p.config, {"seed": s, **liver}, tag) for n in LIVER for s in seeds]
    if p.liver and p.liver_plain:  # --no-liver skips the liver's plain runs too
        runs += [PlannedRun("liver_plain", n, p.config, {"seed": 0, "variant": "plain", "max_iterations": 60,
                                                          **liver}, tag) for n in LIVER]  # fmt: skip
    if p.triangulation:
        runs += [PlannedRun("triangulation", "triangulation", p.config, {"seed": s, **liver}, tag) for s in seeds]
    return [dataclasses.replace(r, settings=p.settings) for r in runs] if p.settings else runs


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
    try:
        with graceful_sigint("Ctrl-C: stopping; the runs finished so far are kept (again: at once)") as stop:
            for r in runs:
                out.setdefault(r.group, [])
                if done is not None and r.key in done:
                    result = done[r.key]
                else:  # Ctrl-C ends the current run at its next iteration (it is dropped) and the protocol
                    extra = {"scene_variant": p.liver_scene_variant} if r.scene else {}
                    extra |= {"settings": r.settings} if r.settings else {}
                    result = _run(r.name, log, r.config, progress=lambda *_: stop.check(), **extra, **r.overrides)
                out[r.group].append(result)
                if result is not None and on_result is not None and r.key not in (done or {}):
                    on_result(r, result)
                stop.check()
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
                 "peak_gripper_force_n", "force_limit_n", "stiffness_scale", "tolerance_mm"}  # fmt: skip


def load_runs(out_dir: Path) -> dict[str, RunResult]:
    """Finished runs recorded in ``out_dir``/runs.jsonl, by ``PlannedRun.key``; a last line cut short (the
    process was killed while writing it) is dropped from the file."""
    path = Path(out_dir) / RUNS_LOG
    if not path.exists():
        return {}
    records = read_jsonl(path)
    text = "".join(dumps(r) + "\n" for r in records)
    if path.read_text(encoding="utf-8") != text:
        atomic_write(path, text)  # rewrite without the damaged last line, so that appends stay valid
    return {r["key"]: result_from_json(r["result"]) for r in records if "key" in r}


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
    log_path = out_dir / RUNS_LOG

    def record(run: PlannedRun, result: RunResult) -> None:
        data = {k: v for k, v in result.to_json().items() if k != "gripper_mm"}
        append_jsonl(log_path, {"key": run.key, "group": run.group, "name": run.name, "result": data})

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

"""A sweep's runs: the expansion of a sweep file (``control.sweep_file``) into ``SweepRun`` items, one run of one
(``execute_run``, the same function in this process and on a Ray worker), the run log (runs.jsonl: one record per
finished run, what ``--resume`` reads) and the in-process engine.

A record is a JSON object: ``key`` (the run's identity: everything that decides its result), ``group``, ``name``
(the scenario), ``params`` (the varied settings' values), ``seed``, ``repeat``, ``status`` ("ok"; "error": the run
raised, ``error`` says what; "failed": its worker died ``MAX_ATTEMPTS`` times, ``error`` says why), ``result``
(``RunResult.to_json()`` less the gripper paths, status ok), ``attempts``, ``worker`` (host:pid), ``run_s`` and
``cpu_s`` (the run's wall and CPU seconds in its process, all its threads).
``TIMING_FIELDS`` are the parts that differ between two runs of the same inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from control.scenario import SCENARIO_DIR, ScenarioError, load_scenario, parse_scenario
from control.sweep_file import ScenarioRef, Sweep, SweepError, _deep_merge
from sim.files import append_jsonl, atomic_write, dumps, read_jsonl
from sim.interrupt import StopRequest, graceful_sigint

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

RUNS_LOG = "runs.jsonl"
MAX_ATTEMPTS = 3  # a run whose worker dies is tried this many times in all (retried at most twice)
TIMING_FIELDS = {
    "record": ("run_s", "cpu_s", "worker", "attempts"),
    "result": ("wall_time_s", "setup_time_s", "time_per_iteration_s", "iteration_s"),
    "grasp": ("select_s",),
    "reach": ("seconds",),
}
DONE = ("ok", "error")  # statuses --resume takes; "failed" (the worker died) runs again


@dataclass(frozen=True)
class SweepRun:
    """One run of a sweep: a scenario table (as ``control.scenario.parse_scenario`` reads it, so that a worker on
    another node needs no file), the settings the sweep gives it (section -> key -> value, display units: fixed,
    varied and its seed), MPPIConfig overrides and the fine-mesh switch. ``key`` identifies it in runs.jsonl."""

    group: str
    name: str  # the scenario: a file's stem, a shipped name, or a suite task's name
    path: str  # the scenario's path (RunResult.scenario)
    scenario: dict
    settings: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)  # "section.key" -> value of each varied setting
    seed: int = 0  # the run's run.seed
    repeat: int = 0
    fine_scene: bool = False
    config: dict = field(default_factory=dict)
    key: str = ""

    @property
    def label(self) -> str:
        """For logs: 'group/name k=v ... seed s'."""
        parts = [f"{self.group}/{self.name}" if self.group else self.name]
        parts += [f"{k}={v}" for k, v in self.params.items()] + [f"seed {self.seed}"]
        return " ".join(parts + ([f"repeat {self.repeat}"] if self.repeat else []))


def run_device(run: SweepRun) -> str:
    """The Warp device a run asks for: the sweep's run.device, else its scenario's, else cpu."""
    return str(run.settings.get("run", {}).get("device") or run.scenario.get("run", {}).get("device") or "cpu")


def run_key(group: str, name: str, scenario: dict, settings: dict, config: dict, fine: bool, repeat: int) -> str:
    """The identity of a run: its group, scenario (name and a digest of its table), settings, config, fine mesh
    and repeat. Two runs with one key give the same result (on the CPU, to the bit)."""
    digest = hashlib.sha1(dumps(scenario, sort_keys=True).encode()).hexdigest()[:12]
    return dumps({"group": group, "scenario": name, "sha1": digest, "settings": settings, "config": config,
                  "fine_scene": fine, "repeat": repeat}, sort_keys=True)  # fmt: skip


# ------------------------------------------------------------------------------------------------ expansion
def expand(sweep: Sweep, settings: Mapping[str, Mapping] | None = None) -> list[SweepRun]:
    """Every run of ``sweep`` in order: per group, per combination of its varied values (the first varied setting
    slowest), per scenario, per seed, per repeat. ``settings`` (``--set``: section -> key -> value) go over every
    run's fixed settings; a key the group varies or seeds is refused. Each run's scenario is validated with its
    settings (an error names the run's scenario and the key)."""
    import itertools

    settings = {s: dict(t) for s, t in (settings or {}).items()}
    runs: list[SweepRun] = []
    tables: dict[ScenarioRef, list[tuple[str, str, dict]]] = {}
    for g in sweep.groups:
        for name in (f"{s}.{k}" for s, t in settings.items() for k in t):
            if name in g.vary or (name == "run.seed" and g.seeds is not None):
                what = f"group {g.name!r} " if g.name else "the sweep "
                raise SweepError(f"--set {name}: {what}varies it ({'seeds' if name == 'run.seed' else 'vary'})")
        cases = []
        for i, ref in enumerate(g.scenarios):
            try:
                cases.append(
                    tables[ref] if ref in tables else tables.setdefault(ref, scenario_tables(ref, sweep.folder))
                )
            except ScenarioError as e:
                at = f"groups[{sweep.groups.index(g)}]." if g.name else ""
                raise SweepError(f"{sweep.path or 'the sweep'}: {at}scenarios[{i}]: {e}") from None
        names = list(g.vary)
        for combo in itertools.product(*(g.vary[n] for n in names)):
            varied: dict[str, dict] = {}
            for n, v in zip(names, combo, strict=True):
                section, key = n.split(".", 1)
                varied.setdefault(section, {})[key] = v
            for name, path, table in (c for case in cases for c in case):
                for seed in g.seeds if g.seeds is not None else (None,):
                    merged = _deep_merge(_deep_merge(_deep_merge(g.settings, settings), varied),
                                         {"run": {"seed": seed}} if seed is not None else {})  # fmt: skip
                    try:
                        sc = parse_scenario(table, path).with_settings(merged)
                    except ScenarioError as e:
                        raise SweepError(f"{name} in {_where(sweep, g)}: {e}") from None
                    fine = g.fine_scene is True or (g.fine_scene == "cuda" and sc.device.startswith("cuda"))
                    for r in range(g.repeats):
                        key = run_key(g.name, name, table, merged, g.config, fine, r)
                        runs.append(SweepRun(g.name, name, path, table, merged, dict(zip(names, combo, strict=True)),
                                             int(sc.run.get("seed", 0)), r, fine, dict(g.config), key))  # fmt: skip
    keys = [r.key for r in runs]
    if len(set(keys)) != len(keys):
        twice = next(r for i, r in enumerate(runs) if r.key in keys[:i])
        raise SweepError(f"{sweep.path or 'the sweep'}: the run {twice.label} is listed twice (a scenario given "
                         "twice in one group?); every run once")  # fmt: skip
    return runs


def _where(sweep: Sweep, g) -> str:
    return f"{sweep.path or 'the sweep'}" + (f" (group {g.name!r})" if g.name else "")


def scenario_tables(ref: ScenarioRef, folder: Path) -> list[tuple[str, str, dict]]:
    """(name, path, scenario table) of a sweep's scenario entry: one for a file or shipped name (relative paths
    against the sweep file's folder first, then as given), ``count`` for a task suite."""
    if ref.suite:
        from control.user_tasks import user_tasks, with_grasp

        try:
            tasks = user_tasks(ref.scene, ref.count, ref.seed, ref.suite)
        except ValueError as e:
            raise SweepError(f"suite {ref.suite!r} on {ref.scene!r}: {e}") from None
        out = []
        for i, t in enumerate(tasks):
            name = f"{ref.suite}-{ref.scene}-s{ref.seed}-{i:03d}"
            out.append((name, name, with_grasp(t) if ref.grasp == "auto" else t))
        return out
    here = folder / ref.file
    p = here if here.is_file() else Path(ref.file)
    if not p.is_file() and not p.suffix and (SCENARIO_DIR / f"{p.name}.toml").is_file():
        p = SCENARIO_DIR / f"{p.name}.toml"
    sc = load_scenario(p if p.is_file() else ref.file)  # names the shipped scenarios where it does not exist
    return [(Path(sc.path).stem, sc.path, tomllib.loads(Path(sc.path).read_text(encoding="utf-8")))]


# ------------------------------------------------------------------------------------------------ one run
def execute_run(run: SweepRun, *, should_stop: Callable[[], bool] | None = None, progress=None) -> dict | None:
    """Run ``run`` (``control.runner.run_scenario``) and return its record; None where ``should_stop`` ended it
    early. A run that raises gives a record with status "error" and the exception's text (the sweep goes on)."""
    from control.runner import run_scenario

    t0, c0 = time.perf_counter(), time.process_time()
    try:
        sc = parse_scenario(run.scenario, run.path).with_settings(run.settings)
        if run.fine_scene:
            from sim.scenes import fine_variant

            sc = dataclasses.replace(sc, scene=fine_variant(sc.scene))
        result = run_scenario(sc, progress=progress, config_overrides=run.config or None, should_stop=should_stop)
    except Exception as e:  # the run's own failure (bad target, blow-up, a bug): a result of its inputs
        text = " ".join(f"{type(e).__name__}: {e}".split())
        return make_record(run, "error", error=text, run_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0)
    if not result.complete:
        return None
    data = {k: v for k, v in result.to_json().items() if k != "gripper_mm"}
    return make_record(run, "ok", result=data, run_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0)


def make_record(run: SweepRun, status: str, *, result: dict | None = None, error: str = "", run_s: float = 0.0,
                cpu_s: float = 0.0, attempts: int = 1, worker: str = "") -> dict:  # fmt: skip
    """A runs.jsonl record of ``run`` (module docstring)."""
    record: dict[str, Any] = {"key": run.key, "group": run.group, "name": run.name, "params": run.params,
                              "seed": run.seed, "repeat": run.repeat, "status": status}  # fmt: skip
    if result is not None:
        record["result"] = result
    if error:
        record["error"] = error
    record |= {
        "attempts": attempts,
        "worker": worker or f"{socket.gethostname()}:{os.getpid()}",
        "run_s": run_s,
        "cpu_s": cpu_s,
    }
    return record


def strip_timing(record: dict) -> dict:
    """``record`` without ``TIMING_FIELDS`` (what two runs of the same inputs share)."""
    out = {k: v for k, v in record.items() if k not in TIMING_FIELDS["record"]}
    if isinstance(out.get("result"), dict):
        result = {k: v for k, v in out["result"].items() if k not in TIMING_FIELDS["result"]}
        for part in ("grasp", "reach"):  # the grasp selection's and the reach check's own times
            if isinstance(result.get(part), dict):
                result[part] = {k: v for k, v in result[part].items() if k not in TIMING_FIELDS[part]}
        out["result"] = result
    return out


# ------------------------------------------------------------------------------------------------ the run log
def read_records(out_dir: Path) -> list[dict]:
    """The records of ``out_dir``/runs.jsonl (none if it does not exist); a last line cut short (the process was
    killed while writing it) is dropped from the file, so that appends stay valid."""
    path = Path(out_dir) / RUNS_LOG
    if not path.exists():
        return []
    records = read_jsonl(path)
    text = "".join(dumps(r) + "\n" for r in records)
    if path.read_text(encoding="utf-8") != text:
        atomic_write(path, text)
    return [r for r in records if isinstance(r, dict) and "key" in r]


def append_record(out_dir: Path, record: dict) -> None:
    """One record appended to runs.jsonl and flushed to disk."""
    append_jsonl(Path(out_dir) / RUNS_LOG, record)


def finished(records: Sequence[dict]) -> dict[str, dict]:
    """The last record of each key whose status ``--resume`` takes (``DONE``; records without one: ok)."""
    return {r["key"]: r for r in records if r.get("status", "ok") in DONE}


# ------------------------------------------------------------------------------------------------ in process
R = TypeVar("R")
T = TypeVar("T")


def run_each(runs: Sequence[R], execute: Callable[[R, StopRequest], T | None], *, done: Mapping[str, T] | None = None,
             on_finished: Callable[[R, T], None] | None = None, key: Callable[[R], str] = lambda r: r.key,
             message: str = "Ctrl-C: stopping; the runs finished so far are kept (again: at once)",
             ) -> Iterator[tuple[R, T | None, bool]]:  # fmt: skip
    """The in-process engine: each run in order in this process, yielding ``(run, outcome, taken)``. Runs in
    ``done`` (by key) are taken, not run; ``on_finished(run, outcome)`` follows each run that gave an outcome (not
    None). ``execute(run, stop)`` should end its run early once ``stop.requested`` (the first Ctrl-C); after that
    run this raises KeyboardInterrupt, the runs finished before it kept."""
    with graceful_sigint(message) as stop:
        for r in runs:
            if done is not None and key(r) in done:
                yield r, done[key(r)], True
                continue
            outcome = execute(r, stop)
            if outcome is not None and on_finished is not None:
                on_finished(r, outcome)
            yield r, outcome, False
            stop.check()


def run_in_process(runs: Sequence[SweepRun], on_record: Callable[[dict], None], log: Callable[[str], None]) -> dict:
    """Run ``runs`` one after another here; ``on_record`` gets each record as its run ends. Returns the engine's
    description (``engine``, ``workers``). Ctrl-C: KeyboardInterrupt after the current run (which is dropped)."""
    execute = lambda r, stop: execute_run(r, should_stop=lambda: stop.requested)
    for i, (run, record, _) in enumerate(run_each(runs, execute), 1):
        if record is not None:
            on_record(record)
            log(f"[{i}/{len(runs)}] {describe(run, record)}")
    return {"engine": "in process", "workers": 1}


def describe(run: SweepRun, record: dict) -> str:
    """One log line for a finished run."""
    if record["status"] != "ok":
        return f"{run.label}: {record['status'].upper()}: {record.get('error', '')}"
    r = record["result"]
    err = max(r["final_error_mm"]) if r["final_error_mm"] else float("nan")
    return (f"{run.label}: {'ok' if r['success'] else 'FAIL'} {r['iterations']} it, err {err:.2f} mm, "
            f"{r['wall_time_s']:.1f} s, strain {r['peak_strain']:.3f}, "
            f"force {r['peak_gripper_force_n']:.2f} N")  # fmt: skip


# ------------------------------------------------------------------------------------------------ a whole sweep
@dataclass
class SweepOutcome:
    """What ``run_sweep`` did: ``records`` (by key, the plan's order) of every planned run with one."""

    complete: bool
    planned: int
    records: dict[str, dict]
    taken: int  # of them, from an earlier runs.jsonl (--resume)
    elapsed_s: float
    engine: dict
    ignored: int = 0  # records of runs.jsonl that are not runs of this sweep


def run_sweep(runs: Sequence[SweepRun], out_dir: Path, *, resume: bool = False,
              engine: Callable[..., dict] = run_in_process,
              log: Callable[[str], None] = print) -> SweepOutcome:  # fmt: skip
    """Run every run of ``runs`` that ``out_dir``/runs.jsonl lacks, appending each record as its run ends.

    Without ``resume`` an existing runs.jsonl with records is refused (nothing is lost); with it, the records
    of finished runs (``DONE``) are taken and the rest run. ``engine(runs, on_record, log) -> dict`` runs them:
    ``run_in_process`` or ``control.sweep_ray.RayEngine``. Ctrl-C ends with ``complete=False``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    earlier = read_records(out_dir)
    if earlier and not resume:
        raise SweepError(f"{out_dir / RUNS_LOG} already holds {len(earlier)} records: add --resume to continue (runs "
                         "already there are skipped), or give another --out-dir")  # fmt: skip
    done = finished(earlier)
    planned = {r.key for r in runs}
    taken = {r.key: done[r.key] for r in runs if r.key in done}
    ignored = len({r["key"] for r in earlier} - planned)
    if taken or ignored:
        log(f"resuming: {len(taken)} of {len(runs)} runs taken from {out_dir / RUNS_LOG}"
            + (f" ({ignored} of its runs are not in this sweep: ignored)" if ignored else ""))  # fmt: skip
    todo = [r for r in runs if r.key not in taken]
    new: dict[str, dict] = {}

    def on_record(record: dict) -> None:
        append_record(out_dir, record)
        new[record["key"]] = record

    t0 = time.perf_counter()
    complete, info = True, {"engine": "none", "workers": 0}
    try:
        info = engine(todo, on_record, log) if todo else info
    except KeyboardInterrupt:
        complete = False
        info = getattr(engine, "info", None) or info  # what the engine did before the stop (Ray: its workers)
    elapsed = time.perf_counter() - t0
    records = {r.key: new.get(r.key, taken.get(r.key)) for r in runs if r.key in new or r.key in taken}
    complete = complete and len(records) == len(runs)  # every run has its record ("failed" ones too)
    return SweepOutcome(complete, len(runs), records, len(taken), elapsed, info, ignored)


def record_lines(records: Mapping[str, dict]) -> str:
    """The records as JSON lines, without timing (for comparisons)."""
    return "".join(json.dumps(strip_timing(r), sort_keys=True) + "\n" for r in records.values())

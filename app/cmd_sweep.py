"""``tissue-mppi sweep``: a study from a sweep file (scenarios x varied settings x seeds), in this process or on
Ray, written as runs.jsonl, a summary table and plots."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Annotated

import tyro

from app.cli_settings import keys, parse_sets, set_flag, with_settings_help

SET_KEYS = keys()


@with_settings_help(SET_KEYS, "Settings for --set SECTION.KEY=VALUE, fixed in every run over the sweep file's own "
                    "(not a key the file varies; lengths in mm where the key ends in _mm):")  # fmt: skip
def sweep_cmd(
    sweep: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SWEEP")],
    out_dir: Path | None = None,
    resume: bool = False,
    sets: set_flag("a setting (listed above) for every run, as [set] SECTION.KEY = VALUE in the sweep file") = (),
    device: str | None = None,
    ray: bool = False,
    ray_address: str | None = None,
    workers: int | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float | None = None,
    first: int | None = None,
    dry_run: bool = False,
    quiet: bool = False,
) -> int:
    """Run the study SWEEP (a sweep .toml, or a shipped one: paper_protocol, patch_mismatch_noise): every scenario
    x every combination of the varied settings x every seed; write OUT_DIR/runs.jsonl (one line per finished run,
    as it ends), OUT_DIR/summary.md (tables by each varied setting) and a plot per varied setting. docs/sweeps.md
    describes the file.

    Ctrl-C stops after the runs finished so far (they are in runs.jsonl; their summary is written, marked
    incomplete); --resume then runs only what is missing.

    Args:
        sweep: sweep TOML file, or a shipped sweep's name (control/sweeps).
        out_dir: where runs.jsonl, summary.md and the plots go (default results/sweep/<SWEEP's name>).
        resume: continue in OUT_DIR: runs already in its runs.jsonl are not run again (those whose worker died
            are).
        device: cpu, cuda or cuda:N for every run (as --set run.device=...).
        ray: run on Ray: a local Ray on this machine (all its cores; each GPU one worker) unless --ray-address.
        ray_address: join this Ray cluster (e.g. 10.0.0.5:6379, or auto) instead of starting one; implies --ray.
        workers: Ray workers (default: as many as the cluster's CPUs hold at --cpus-per-run each, or its GPUs at
            --gpus-per-run for CUDA runs).
        cpus_per_run: CPU cores of a Ray worker (its CPU threads).
        gpus_per_run: share of a GPU a Ray worker of CUDA runs takes (default 1; 0.5: two workers per card).
        first: only the first FIRST runs of the sweep (to try it; --resume later runs the rest).
        dry_run: list the runs and write nothing.
        quiet: no line per run and no tables in the terminal.
    """
    from control.experiment_report import code_commit, load_note, machine_description
    from control.sweep import expand, run_device, run_in_process, run_sweep
    from control.sweep_file import load_sweep
    from control.sweep_report import print_tables, write_summary
    from sim.checks import check_device
    from sim.files import output_dir, write_json

    use_ray = ray or ray_address is not None
    if workers is not None and workers < 1:
        raise SystemExit(f"error: --workers {workers}: give at least 1")
    if not cpus_per_run > 0:
        raise SystemExit(f"error: --cpus-per-run {cpus_per_run:g}: give a number of cores > 0")
    if gpus_per_run is not None and not 0 < gpus_per_run <= 1:
        raise SystemExit(f"error: --gpus-per-run {gpus_per_run:g}: give a share of one card in (0, 1]")
    if not use_ray and (workers is not None or gpus_per_run is not None or cpus_per_run != 1.0):
        raise SystemExit("error: --workers, --cpus-per-run and --gpus-per-run are for Ray: add --ray")
    settings = parse_sets(sets, SET_KEYS, command="tissue-mppi sweep")
    if device is not None:
        settings.setdefault("run", {})["device"] = device
    spec = load_sweep(sweep)
    if use_ray:
        from control.sweep_ray import RayEngine, import_ray

        import_ray()  # before anything runs: one line with the install command where Ray is missing
    runs = expand(spec, settings)
    if first is not None:
        if first < 1:
            raise SystemExit(f"error: --first {first}: give at least 1")
        runs = runs[:first]
    devices = sorted({run_device(r) for r in runs})
    name = Path(spec.path).stem
    if not use_ray and not dry_run:  # on Ray the workers' machines have the devices, not necessarily this one
        for d in devices:
            check_device(d, "--device" if device else "run.device")
    if dry_run:
        for i, r in enumerate(runs, 1):
            print(f"{i:5d}  {r.label}")
        print(f"{len(runs)} runs in {len(spec.groups)} group{'s' if len(spec.groups) > 1 else ''}; varied: "
              f"{', '.join(spec.varied) or 'nothing'}; devices: {', '.join(devices)}")  # fmt: skip
        return 0
    out = output_dir(out_dir if out_dir is not None else Path("results/sweep") / name, "--out-dir")
    engine = (RayEngine(address=ray_address, workers=workers, cpus_per_run=cpus_per_run, gpus_per_run=gpus_per_run)
              if use_ray else run_in_process)  # fmt: skip
    log = (lambda s: None) if quiet else (lambda s: print(s, flush=True))
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    outcome = run_sweep(runs, out, resume=resume, engine=engine, log=log)
    wall = time.perf_counter() - t0
    ran = len(outcome.records) - outcome.taken
    info = {**outcome.engine, "runs_this_call": ran, "call_s": wall, "loop_s": outcome.elapsed_s,
            "runs_per_minute": 60.0 * ran / outcome.elapsed_s if outcome.elapsed_s > 0 else None,
            "load_start": load0, "load_end": os.getloadavg()[0], "commit": code_commit()}  # fmt: skip
    statuses = [r.get("status", "ok") for r in outcome.records.values()]
    try:
        machine = machine_description(devices[0])
    except Exception:  # a driver without the workers' device (a cluster's GPUs): describe its CPU
        machine = machine_description("cpu") + " (the driver; the workers' nodes are in engine.json)"
    header = _header(spec, name, outcome, info, devices, statuses, load_note(), machine,
                     _command(sweep, out_dir, sets, device, use_ray, ray_address, workers, cpus_per_run,
                              gpus_per_run, first))  # fmt: skip
    t_report = time.perf_counter()
    summary, tables = write_summary(out, runs, outcome.records, spec.varied, header=header)
    write_json(out / "engine.json", {**info, "report_s": time.perf_counter() - t_report}, indent=1)
    if not quiet:
        print_tables(tables)
    counts = f"{statuses.count('ok')} ok, {statuses.count('error')} raised, {statuses.count('failed')} failed"
    if not outcome.complete:
        print(
            f"interrupted (Ctrl-C) after {len(outcome.records)} of {outcome.planned} runs ({counts}); wrote "
            f"{out / 'runs.jsonl'} and the partial summary {summary} (marked INCOMPLETE); --resume continues"
        )
        return 130
    took = _duration(outcome.elapsed_s)
    print(f"{outcome.planned} runs ({counts}; {outcome.taken} taken from runs.jsonl) in {took}; wrote {summary}, its "
          f"plots and {out / 'runs.jsonl'}")  # fmt: skip
    return 0


def _header(spec, name, outcome, info, devices, statuses, load, machine, command) -> list[str]:
    engine = info.get("engine", "none")
    if engine == "ray":
        share = f"{info['cpus_per_run']:g} CPU" + (f", {info['gpus_per_run']:g} GPU" if info["gpus_per_run"] else "")
        engine = (f"Ray ({info['address']}), {info['workers']} workers ({share} each) on "
                  f"{', '.join(info['nodes']) or '?'}; {info['workers_started']} started in all")  # fmt: skip
    rate = info.get("runs_per_minute")
    return [
        f"# Sweep: {name}" + ("" if outcome.complete else " (INCOMPLETE: interrupted; --resume continues)"),
        "",
        *([spec.description, ""] if spec.description else []),
        f"Machine: **{machine}**; {load}. Devices: {', '.join(devices)}.",
        f"Code: commit {info['commit']}. Engine: {engine}.",
        f"Runs: {outcome.planned} planned, {len(outcome.records)} with a record ({statuses.count('ok')} ok, "
        f"{statuses.count('error')} raised, {statuses.count('failed')} failed; {outcome.taken} taken from "
        f"runs.jsonl). This call ran {info['runs_this_call']} in {_duration(outcome.elapsed_s)}"
        + (f" ({rate:.1f} runs per minute)." if rate else "."),
        f"Command: `{command}`.",
    ]


def _duration(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _command(sweep, out_dir, sets, device, use_ray, address, workers, cpus, gpus, first) -> str:
    parts = ["tissue-mppi sweep", sweep] + ([f"--out-dir {out_dir}"] if out_dir is not None else [])
    parts += [f"--set {s}" for s in sets] + ([f"--device {device}"] if device else [])
    if use_ray:
        parts += [f"--ray-address {address}"] if address else ["--ray"]
        parts += [f"--workers {workers}"] if workers else []
        parts += [f"--cpus-per-run {cpus:g}"] if cpus != 1.0 else []
        parts += [f"--gpus-per-run {gpus:g}"] if gpus else []
    return " ".join(parts + ([f"--first {first}"] if first else []))

"""``tissue-mppi run``: one closed-loop run of a scenario TOML, headless, with a progress bar and a JSON result."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated

import tyro

from app.cli_settings import flag_help, keys, parse_sets, set_flag, with_settings_help
from app.mesh_flags import MeshArg, MeshFlags, with_mesh_flags

SET_KEYS = keys()  # every scenario key


def _shortcut(kind, section: str, key: str):
    return Annotated[
        kind | None,
        tyro.conf.arg(
            metavar=kind.__name__.upper(), help=flag_help(section, key), help_behavior_hint="(default: the scenario's)"
        ),
    ]


@with_settings_help(SET_KEYS, "Settings for --set SECTION.KEY=VALUE (the keys of a scenario file; lengths in mm where "
                    "the key ends in _mm):")  # fmt: skip
def run_cmd(
    scenario: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO")],
    out: Path = Path("result.json"),
    sets: set_flag(
        "a setting (listed above), as [SECTION] KEY = VALUE in a scenario file; it replaces the scenario's value"
    ) = (),
    device: _shortcut(str, "run", "device") = None,
    rollouts: _shortcut(int, "controller", "rollouts") = None,
    horizon: _shortcut(int, "controller", "horizon") = None,
    seed: _shortcut(int, "run", "seed") = None,
    max_iterations: _shortcut(int, "run", "max_iterations") = None,
    plots: bool = False,
    quiet: bool = False,
    mesh_flags: MeshArg = MeshFlags(),  # noqa: B008 (a frozen dataclass: tyro's flags)
) -> int:
    """Run SCENARIO (a .toml path, or the name of a shipped scenario such as patch_1) until every target
    is within tolerance or max_iterations; write the result as JSON.

    Ctrl-C stops the run after its current iteration: OUT then holds the iterations done so far (errors,
    strain, gripper positions) with "complete": false.

    Any setting of the scenario can be given with --set (listed below). Five of them have flags of their own
    that win over --set: --device, --rollouts, --horizon, --seed and --max-iterations.

    Args:
        scenario: scenario TOML file, or a shipped scenario name (patch_1..4, liver_1..4, triangulation).
        out: JSON result (complete, success, iterations, final_error_mm, wall_time_s, time_per_iteration_s,
            peak_strain, strain_limit, peak_gripper_force_n, error_mm per iteration, ...); .json is added
            when it has no extension.
        plots: also write OUT with .png: error and gripper commands against iterations.
        quiet: no progress bar.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from control.runner import run_scenario
    from control.scenario import load_scenario
    from sim.checks import check_device
    from sim.files import output_path, write_json
    from sim.interrupt import graceful_sigint

    out = output_path(out, ".json", "--out")  # before anything runs
    png = output_path(out.with_suffix(".png"), ".png", "--out (its .png for --plots)") if plots else None
    values = parse_sets(sets, SET_KEYS)  # before the scenario is read: a bad flag is named first
    sc = (
        load_scenario(scenario)
        .with_settings(values)
        .with_overrides(device=device, rollouts=rollouts, horizon=horizon, seed=seed, max_iterations=max_iterations)
    )
    sc = with_mesh_flags(sc, mesh_flags)  # --mesh FILE --unit cm ...: the scenario's [mesh] replaced
    if sc.mesh is not None and not quiet:
        from sim.mesh_scene import mesh_report

        print(mesh_report(sc.mesh), flush=True)  # what was read, its size and the tetrahedralisation's quality
    check_device(sc.device, "--device" if device else f"{sc.path or scenario}: run.device")
    max_it = int(sc.run.get("max_iterations", 200))
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("error {task.fields[err]} mm"),
        TextColumn("{task.fields[dt]} s/it"),
        TimeElapsedColumn(),
    ]
    done: list[tuple[int, list[float], float]] = []  # (iteration, errors mm, s): what a Ctrl-C keeps
    lines = not quiet and not sys.stdout.isatty()  # a log, not a terminal: one plain line per iteration
    name = Path(sc.path).stem or sc.scene
    t0 = time.perf_counter()
    with graceful_sigint() as stop, Progress(*columns, disable=quiet or lines, transient=False) as bar:
        task = bar.add_task(name, total=max_it, err="-", dt="-")

        def progress(it, err, dt):
            done.append((int(it), [float(e) * 1e3 for e in err], float(dt)))
            bar.update(task, completed=it, err=f"{err.max() * 1e3:6.2f}", dt=f"{dt:.3f}")
            if lines:
                print(f"{name}: iteration {it}/{max_it}, error {err.max() * 1e3:.2f} mm, {dt:.3f} s", flush=True)

        try:  # the first Ctrl-C ends the run after its current iteration (complete: false), a second at once
            notify = None if quiet else lambda line: bar.console.print(f"{name}: {line}")
            result = run_scenario(sc, progress=progress, should_stop=lambda: stop.requested, notify=notify)
        except KeyboardInterrupt:
            bar.stop()
            return _interrupted(out, sc, done, time.perf_counter() - t0)
    write_json(out, result.to_json(), indent=1)
    if not result.complete:
        print(f"{result.message}{breaches(result)}; errors {[round(e, 2) for e in result.final_error_mm]} mm; wrote "
              f'the partial result to {out} ("complete": false)')  # fmt: skip
        return 130
    if png is not None:
        from control.plots import plot_run

        plot_run(result, png)
    if result.refused:
        print(f"NOT run: {result.message}; wrote {out}")
        return 1
    status = "converged" if result.success else "NOT converged"
    message = result.message.removeprefix("not converged: ")
    print(f"{status}{breaches(result)}: {message}; final error {[round(e, 2) for e in result.final_error_mm]} mm, "
          f"{result.wall_time_s:.1f} s wall, {result.time_per_iteration_s:.3f} s/iteration (median), "
          f"peak strain {result.peak_strain:.3f} (limit {result.strain_limit:g}), "
          f"jaw strain {result.peak_jaw_strain:.3f} (limit {result.jaw_strain_limit:g}), "
          f"peak force {result.peak_gripper_force_n:.2f} N (limit {result.force_limit_n:g} N); wrote {out}"
          + (f" and {png}" if png else ""))  # fmt: skip
    return 0 if result.success else 1


def breaches(result) -> str:
    """'' or ' (OVER THE SAFETY LIMITS: ...)' naming each limit the plant went over (or a non-finite value)."""
    import math

    over = []
    checks = (
        ("strain", result.peak_strain, result.strain_limit, ""),
        ("jaw strain", result.peak_jaw_strain, result.jaw_strain_limit, ""),
        ("gripper force", result.peak_gripper_force_n, result.force_limit_n, " N"),
    )
    for what, value, limit, unit in checks:
        if not math.isfinite(value):
            over.append(f"{what} not finite ({value})")
        elif value > limit:
            over.append(f"{what} {value:.3g}{unit} > limit {limit:g}{unit}")
    return f" (OVER THE SAFETY LIMITS: {', '.join(over)})" if over else ""


def _interrupted(out: Path, sc, done: list, elapsed_s: float) -> int:
    """A second Ctrl-C (the first stops at the end of an iteration): write what was done, marked incomplete,
    in place of any older result; one line."""
    from sim.files import write_json

    it = done[-1][0] if done else 0
    write_json(out, {
        "complete": False, "scenario": sc.path or sc.scene,
        "message": f"interrupted (Ctrl-C) after {it} iterations", "iterations": it,
        "final_error_mm": done[-1][1] if done else None, "error_mm": [d[1] for d in done],
        "iteration_s": [d[2] for d in done], "elapsed_s": elapsed_s, "device": sc.device,
        "seed": sc.run.get("seed"),
    }, indent=1)  # fmt: skip
    print(f'interrupted (Ctrl-C) after {it} iterations; wrote the partial result to {out} ("complete": false)')
    return 130

"""``tissue-mppi run``: one closed-loop run of a scenario TOML, headless, with a progress bar and a JSON result."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import tyro


def run_cmd(
    scenario: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SCENARIO")],
    out: Path = Path("result.json"),
    device: str | None = None,
    rollouts: int | None = None,
    horizon: int | None = None,
    seed: int | None = None,
    max_iterations: int | None = None,
    plots: bool = False,
    quiet: bool = False,
) -> int:
    """Run SCENARIO (a .toml path, or the name of a shipped scenario such as patch_1) until every target
    is within tolerance or max_iterations; write the result as JSON.

    Args:
        scenario: scenario TOML file, or a shipped scenario name (patch_1..4, liver_1..4, triangulation).
        out: JSON result (success, iterations, final_error_mm, wall_time_s, time_per_iteration_s,
            peak_strain, strain_limit, peak_gripper_force_n, error_mm per iteration, ...).
        device: override run.device (cpu, cuda).
        rollouts: override controller.rollouts (M).
        horizon: override controller.horizon (Np).
        seed: override run.seed.
        max_iterations: override run.max_iterations.
        plots: also write OUT with .png: error and gripper commands against iterations.
        quiet: no progress bar.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from control.runner import run_scenario
    from control.scenario import ScenarioError, load_scenario

    try:
        sc = load_scenario(scenario).with_overrides(
            device=device, rollouts=rollouts, horizon=horizon, seed=seed, max_iterations=max_iterations
        )
    except ScenarioError as e:
        raise SystemExit(f"error: {e}") from None
    max_it = int(sc.run.get("max_iterations", 200))
    columns = [
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("error {task.fields[err]} mm"),
        TextColumn("{task.fields[dt]} s/it"),
        TimeElapsedColumn(),
    ]
    with Progress(*columns, disable=quiet, transient=False) as bar:
        task = bar.add_task(Path(sc.path).stem or sc.scene, total=max_it, err="-", dt="-")

        def progress(it, err, dt):
            bar.update(task, completed=it, err=f"{err.max() * 1e3:6.2f}", dt=f"{dt:.3f}")

        try:
            result = run_scenario(sc, progress=progress)
        except ScenarioError as e:
            raise SystemExit(f"error: {e}") from None
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result.to_json(), indent=1))
    if plots:
        from control.plots import plot_run

        plot_run(result, out.with_suffix(".png"))
    status = "converged" if result.success else "NOT converged"
    print(f"{status}: {result.message}; final error {[round(e, 2) for e in result.final_error_mm]} mm, "
          f"{result.wall_time_s:.1f} s wall, {result.time_per_iteration_s:.3f} s/iteration (median), "
          f"peak strain {result.peak_strain:.3f} (limit {result.strain_limit:g}), "
          f"peak force {result.peak_gripper_force_n:.2f} N; wrote {out}")  # fmt: skip
    return 0 if result.success else 1

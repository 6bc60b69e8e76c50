"""Merge the runs of several ``tissue-mppi experiment`` calls into one report (``experiment_report.write_report``).

A device call may split the protocol into parts (the patch with its seeds and sweep, then the liver and the
triangulation) so that each has its own timeout; each part writes ``runs.json``. For every group of runs
(patch, patch_plain, sweep_M, liver, liver_plain, triangulation) the first folder that has it wins, so give the
patch part first (the liver part's ``--repeats 1`` patch runs are then ignored)::

    python -m bench.merge_experiments bench/results/experiment/h100-da929e8 exp/patch exp/liver --device cuda \\
        --repeats 50 --plain-repeats 5 --rollout-sweep 300 500 700 --sweep-repeats 5 \\
        --machine "NVIDIA H100 80GB HBM3; Python 3.12.3, warp-lang 1.19.0, Linux" --minutes 0.8
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import control.experiment as experiment
import control.experiment_report as report
from control.runner import RunResult
from sim.warp_setup import configure_warp


def _load_average(report: Path) -> tuple[float, float]:
    """(start, end) 1-minute load average a part's README.md names (nan where it names none)."""
    text = report.read_text() if report.exists() else ""
    m = re.search(r"Load average \(1 min\) ([\d.]+) at the start and ([\d.]+)", text)
    return (float(m[1]), float(m[2])) if m else (float("nan"), float("nan"))


def main() -> None:
    configure_warp()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="folder for README.md, the PNGs and the merged runs.json")
    p.add_argument("parts", type=Path, nargs="+", help="experiment output folders, each with runs.json")
    p.add_argument("--device", default="cuda")
    p.add_argument("--repeats", type=int, required=True)
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--plain-repeats", type=int, default=0)
    p.add_argument("--rollout-sweep", type=int, nargs="*", default=[])
    p.add_argument("--sweep-repeats", type=int, default=0)
    p.add_argument("--liver-repeats", type=int, default=1)
    p.add_argument("--fine-liver", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--config", default="", help="the parts' --config (JSON), for the report's header")
    p.add_argument("--machine", required=True, help="the machine the parts ran on, as the report names it")
    p.add_argument("--minutes", type=float, required=True, help="the parts' protocol time together")
    a = p.parse_args()
    results: dict[str, list[RunResult]] = {}
    for part in a.parts:
        for key, runs in json.loads((part / "runs.json").read_text()).items():
            results.setdefault(key, [RunResult(**r, gripper_mm=[]) for r in runs])  # the first part wins
    report.machine_description = lambda device: a.machine
    protocol = experiment.Protocol(
        repeats=a.repeats, device=a.device, max_iterations=a.max_iterations, plain_repeats=a.plain_repeats,
        rollout_sweep=a.rollout_sweep, sweep_repeats=a.sweep_repeats, config=json.loads(a.config) if a.config else {},
        liver_repeats=a.liver_repeats, fine_liver=a.fine_liver,
    )  # fmt: skip
    load = (_load_average(a.parts[0] / "README.md")[0], _load_average(a.parts[-1] / "README.md")[1])
    print(report.write_report(results, protocol, a.out, elapsed_s=60.0 * a.minutes, load=load))


if __name__ == "__main__":
    main()

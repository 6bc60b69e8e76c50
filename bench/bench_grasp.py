"""Grasp-point selection time (``control.grasp.GraspSelector.select``) on the shipped scenarios.

    python -m bench.bench_grasp                                   # CPU defaults (32 candidates), the liver scenarios
    python -m bench.bench_grasp --device cuda --fine              # GPU defaults (128 + 32 candidates), liver-fine
    python -m bench.bench_grasp --scenarios patch_1 --candidates 8 --repeats 1   # a dry run

Per scenario: one selection to warm up (Warp loads or compiles its kernel modules; reported apart as
``first s``), then ``--repeats`` timed selections from the settled plant, the plant's setup excluded. Columns:
``sets`` grasp sets scored (the candidates, the preselected grasp, pairs for two grippers), ``setup s`` building
the replica models, ``select s`` the whole selection (median, wall), ``cpu s`` its process CPU time (on a CPU
shared with other jobs, wall time includes waiting), where the selection's time goes (``coarse s``: every set with
the cheap solver, ``refined s``: the best few again with the plant's; over both: ``models s`` building the replica
models, ``settle+probe s``, ``servo s`` and its ``steps``), and the best set's predicted peak strain against the
preselected grasp's. The issue's budget: at most 30 s on the 2-core CPU and 2 s on the GPU, for the liver.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import warp as wp

from control.grasp import GraspConfig, GraspSelector
from control.runner import build_scenario
from control.scenario import load_scenario
from sim import configure_warp

LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scenarios", nargs="+", default=LIVER)
    ap.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="per selection, split among the grippers (default: GraspConfig.for_device)",
    )
    ap.add_argument("--local-candidates", type=int, default=None, help="near the targets (default: for_device)")
    ap.add_argument("--refine", type=int, default=None, help="rescored at 10 x 10 (default: for_device)")
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fine", action="store_true", help="the liver scenarios on liver-fine (the CUDA default)")
    a = ap.parse_args()
    configure_warp()
    from rich.console import Console
    from rich.table import Table

    over = {k: v for k, v in (("candidates", a.candidates), ("local_candidates", a.local_candidates),
                              ("refine", a.refine), ("substeps", a.substeps), ("iterations", a.iterations))
            if v is not None}  # fmt: skip
    table = Table(title=f"grasp selection on {wp.get_device(a.device).name} ({a.device})")
    for col in ("scenario", "tets", "candidates", "refined", "sets", "solver", "first s", "setup s", "select s",
                "cpu s", "coarse s", "refined s", "models s", "settle+probe s", "servo s", "steps", "best strain",
                "preselected strain", "best reached"):  # fmt: skip
        table.add_column(col, justify="right")
    for name in a.scenarios:
        sc = load_scenario(name).with_overrides(device=a.device)
        if a.fine:
            sc = dataclasses.replace(sc, scene={"liver": "liver-fine", "triangulation": "triangulation-fine"}.get(
                sc.scene, sc.scene))  # fmt: skip
        scene, plant, task, cfg = build_scenario(sc)
        config = GraspConfig.for_device(a.device, **over)
        E = cfg.stiffness_scale * scene.material.youngs_modulus
        config = dataclasses.replace(config, youngs_modulus=E)
        sel = GraspSelector(scene, task, plant.state, config, device=a.device, rate_limit=cfg.rate_limit)
        t0 = time.perf_counter()
        sel.select()
        wp.synchronize_device(a.device)
        first = time.perf_counter() - t0
        walls, cpus, setups, phases = [], [], [], []
        for _ in range(a.repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            ranked = sel.select()
            wp.synchronize_device(a.device)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
            setups.append(sel.last_timing.get("setup_s", float("nan")))
            t = sel.last_timing
            phases.append([t["coarse_s"], t["select_s"] - t["coarse_s"], t.get("models_s", 0.0),
                           t.get("settle_probe_s", 0.0), t.get("servo_s", 0.0), t.get("servo_steps", 0)])  # fmt: skip
        best, pre = ranked[0], next(s for s in ranked if s.preselected)
        table.add_row(name, str(scene.mesh.tets.shape[0]), f"{config.candidates} + {config.local_candidates}",
                      str(config.refine), str(len(ranked)),
                      f"{config.substeps} x {config.iterations}", f"{first:.2f}", f"{np.median(setups):.2f}",
                      f"{np.median(walls):.2f}", f"{np.median(cpus):.2f}",
                      *(f"{v:.2f}" for v in np.median(phases, axis=0)[:5]), f"{np.median(phases, axis=0)[5]:.0f}",
                      f"{best.peak_strain:.3f}",
                      f"{pre.peak_strain:.3f}", str(best.reached))  # fmt: skip
        print(f"{name}: {np.median(walls):.2f} s", flush=True)
    Console(width=200).print(table)


if __name__ == "__main__":
    main()

"""Time to the reach verdict and to a grasp choice on user-like tasks (``control.reach_check``, ``control.grasp``).

    python -m bench.bench_reach [--device cpu|cuda] [--fine] [--count 6] [--seed 0] [--distribution up60]

For each task (``control.user_tasks``) from the settled plant: the reach check of the scene's grasp
(``check_reach``: one copy planned at the plant's solver settings), the target's reachable region (``ReachRegion``:
14 directions, the goal marker's colour in the app) and the grasp choice (``GraspSelector.select``, with a second
gripper where one does not reach), each timed in wall seconds after a warm-up task (Warp's kernel loads and, on
CUDA, the graphs' first capture, reported apart). Prints one row per task and the medians; per choice also the time
to its one-gripper stage's end (every single grasp scored, the best refined: the rest is the second gripper's) and the
seconds over its batches in building the copies' models, settling and probing them, and servoing them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_reach", description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--fine", action="store_true", help="the fine liver (liver-fine)")
    ap.add_argument("--count", type=int, default=6, help="tasks timed (after one warm-up task)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--distribution", default="up60")
    ap.add_argument("--batches", action="store_true", help="also a row per scoring batch of each choice")
    a = ap.parse_args()

    from control.reach_check import ReachRegion, check_reach
    from control.runner import _selector, scenario_setup, scenario_targets
    from control.scenario import parse_scenario
    from control.user_study import fine_name, task_safety
    from control.user_tasks import user_tasks
    from sim import configure_warp

    configure_warp()
    batches: list[str] = []
    if a.batches:  # time each batch of the choice: its copies, grippers, solver, and seconds per phase
        import control.grasp as grasp

        plain = grasp.run_servo

        def timed(ctx, cfg, sets, goals, substeps, iterations, phases=None):
            ph = {} if phases is None else phases
            before, t0 = dict(ph), time.perf_counter()
            res = plain(ctx, cfg, sets, goals, substeps, iterations, ph)
            d = {k: ph.get(k, 0.0) - before.get(k, 0.0) for k in ("models_s", "settle_probe_s", "servo_s")}
            batches.append(f"    batch: {sets.shape[0]} sets of {sets.shape[1]}, {substeps} x {iterations}, "
                           f"{res.steps} steps: {time.perf_counter() - t0:.3f} s (models {d['models_s']:.3f}, settle + "
                           f"probe {d['settle_probe_s']:.3f}, servo {d['servo_s']:.3f})")  # fmt: skip
            return res

        grasp.run_servo = timed
    scene = fine_name("liver") if a.fine else "liver"
    tasks = user_tasks(scene, a.count + 1, a.seed, a.distribution, a.device)
    print(
        "| task | check s | verdict | region s | choice s | one-gripper stage s | models / settle + probe / servo s "
        "| sets | choice |\n|---|---|---|---|---|---|---|---|---|"
    )
    rows = []
    for k, task in enumerate(tasks):
        sc = parse_scenario({**task, **task_safety(scene), "run": {"device": a.device}})
        setup = scenario_setup(sc)
        plant = setup.settings.make_plant(setup.plant_scene)
        t = setup.settings.make_task(*scenario_targets(setup, plant))
        t0 = time.perf_counter()
        sel = _selector(setup, plant, t)
        verdict = check_reach(sel)
        t_check = time.perf_counter() - t0
        t0 = time.perf_counter()
        ReachRegion.compute(sel)
        t_region = time.perf_counter() - t0
        t0 = time.perf_counter()
        batches.clear()
        ranked = sel.select()
        t_choice = time.perf_counter() - t0
        best = ranked[0]
        what = f"{best.num_grippers} gripper{'s' if best.num_grippers > 1 else ''}, " + (
            "reaches" if best.reached else f"{best.final_error.max() * 1e3:.1f} mm short"
        )
        label = "warm-up" if k == 0 else str(k)
        tm = sel.last_timing
        phases = " / ".join(f"{tm.get(key, 0.0):.2f}" for key in ("models_s", "settle_probe_s", "servo_s"))
        print(f"| {label} | {t_check:.2f} | {'reachable' if verdict.reachable else verdict.limit} | {t_region:.2f} | "
              f"{t_choice:.2f} | {tm.get('coarse_s', 0.0):.2f} | {phases} | {len(ranked)} | {what} |",
              flush=True)  # fmt: skip
        if batches:
            print("\n".join(batches))
        if k:
            rows.append((t_check, t_region, t_choice))
    med = np.median(np.array(rows), axis=0)
    print(
        f"\nmedians over {len(rows)} tasks ({scene}, {a.device}): check {med[0]:.2f} s, region {med[1]:.2f} s, "
        f"choice {med[2]:.2f} s"
    )


if __name__ == "__main__":
    main()

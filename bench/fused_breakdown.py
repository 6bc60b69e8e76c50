"""Where the fused step's time goes: the predictor's rollout timed at several (substeps, iterations) and fitted.

    python -m bench.fused_breakdown --device cuda --scenes liver/auto liver-fine/auto --rollouts 300 \
        --schedules fused_shared_fast fused_shared_fast:128

For each scene label (``bench.bench_mppi.bench_scene``: ``/cap`` and ``@colouring`` as there), M and fused schedule
label (``:B`` lanes per world), the predictor alone (``rollout_time``: reset and ``horizon`` fused steps without
safety peaks, one CUDA graph) is timed at each setting of ``SETTINGS``, and the medians are fitted by least squares
as T = H (a + b substeps + c substeps iterations). c is one sweep's cost, so the latency of one dependent colour
phase is measured as c / (colours + contact) rather than derived from a total: a phase's projection plus its
barrier. a holds the step's fixed cost (the shared memory's load and store, its closing barrier, the launch's
share), b a substep's (predict and grasp placement, the velocities, the lambda reset and its barrier). Then the
rollout at the GPU predictor's 1 x 2 with the safety peaks (``PEAKS``: in the step's epilogue, unscreened or screened,
and in a launch of their own): their cost per step is the difference. Prints a Markdown
table; ``--out`` writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from sim.warp_setup import configure_warp

SETTINGS = ((1, 1), (1, 2), (1, 4), (2, 1), (2, 2))  # (substeps, iterations); MPPIConfig.gpu()'s predictor is 1 x 2


def fit(times: dict[tuple[int, int], float], horizon: int) -> tuple[float, float, float, float]:
    """Least-squares (a, b, c) s of T = H (a + b S + c S I) over ``times`` {(S, I): s}, and the largest relative
    residual."""
    keys = sorted(times)
    A = np.array([[1.0, s, s * i] for s, i in keys]) * horizon
    y = np.array([times[k] for k in keys])
    (a, b, c), *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(a), float(b), float(c), float(np.max(np.abs(A @ np.array([a, b, c]) - y) / y))


def rollout_time(model, M: int, schedule: str, reps: int, horizon: int, substeps: int, iterations: int,
                 peaks: str = "none") -> float:  # fmt: skip
    """Median s of one replay of the predictor's rollout of ``model`` (M worlds: reset + ``horizon`` steps, one CUDA
    graph on CUDA); ``peaks``: none | in_step (the fused step's epilogue, every monitored tet's strain in float64:
    the default) | in_step_screened (float64 only near the float32 maximum, sessions 10-12's CUDA default) | apart
    (a launch of their own per step)."""
    import warp as wp

    from bench.bench_mppi import configure
    from bench.step_breakdown import _timed_graph
    from sim.peaks import WorldPeaks
    from sim.solver import XPBDSolver, reset_worlds
    from sim.types import make_control, make_state

    device = model.device
    solver = XPBDSolver(model, substeps=substeps, iterations=iterations)
    configure(solver, schedule)
    plant, state, ctl = make_state(model, 1), make_state(model, M), make_control(model, M)
    lists = WorldPeaks(model, screen=peaks == "in_step_screened")
    s, f = wp.zeros(M, dtype=float, device=device), wp.zeros(M, dtype=float, device=device)
    in_step = (lists, s, f) if peaks.startswith("in_step") else None

    def rollout():
        reset_worlds(plant, state)
        for _ in range(horizon):
            solver.step(state, state, ctl, 0.1, peaks=in_step)
            if peaks == "apart":
                lists.launch(state.positions, s, f)

    return _timed_graph(device, rollout, reps)


PEAKS = ("in_step", "in_step_screened", "apart")  # timed at MPPIConfig.gpu()'s 1 x 2 against no peaks


def breakdown(label: str, M: int, device: str, schedule: str, reps: int, horizon: int) -> dict:
    from bench.bench_mppi import bench_scene, predictor_model

    model = predictor_model(bench_scene(label, M), device)  # once: every setting's solver shares it
    colours = len(model.tet_colour_offsets) - 1
    contact = int(np.isfinite(model.support_height))
    largest = int((np.diff(model.tet_colour_offsets) + np.diff(model.attach_colour_offsets)).max(initial=1))
    times = {}
    for sub, it in SETTINGS:
        times[(sub, it)] = rollout_time(model, M, schedule, reps, horizon, sub, it)
        print(f"fused_breakdown: {label} M={M} {schedule} {sub}x{it}: {times[(sub, it)] * 1e3:.3f} ms",
              file=sys.stderr, flush=True)  # fmt: skip
    peaks = {k: rollout_time(model, M, schedule, reps, horizon, 1, 2, k) - times[(1, 2)] for k in PEAKS}
    a, b, c, resid = fit(times, horizon)
    return {"scene": label, "M": M, "schedule": schedule, "colours": colours, "contact": contact,
            "largest_colour": largest, "horizon": horizon, "times_s": {f"{s}x{i}": t for (s, i), t in times.items()},
            "a_s": a, "b_s": b, "c_s": c, "phase_s": c / (colours + contact), "max_rel_residual": resid,
            "peaks_s": peaks}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    configure_warp()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--scenes", nargs="+", default=["liver/auto"])
    p.add_argument("--rollouts", nargs="+", type=int, default=[300])
    p.add_argument("--schedules", nargs="+", default=["fused_shared_fast"])
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--reps", type=int, default=None, help="timed replays per setting (default 30 on CUDA, 3 on CPU)")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    import warp as wp

    reps = a.reps or (30 if wp.get_device(a.device).is_cuda else 3)
    heads = [f"{s}x{i} ms" for s, i in SETTINGS]
    print(f"device {wp.get_device(a.device).name}; the predictor alone (reset, H = {a.horizon} steps, safety peaks), "
          "fit T = H (a + b substeps + c substeps iterations)")  # fmt: skip
    print("| scene | M | schedule | colours (+contact) | largest | " + " | ".join(heads)
          + " | a us/step | b us/substep | c us/sweep | us/phase | fit residual | "
          + " | ".join(f"peaks {k} us/step" for k in PEAKS) + " |")  # fmt: skip
    print("|" + "---|" * (len(heads) + 10 + len(PEAKS)))
    rows = []
    for label in a.scenes:
        for M in a.rollouts:
            for schedule in a.schedules:
                try:
                    r = breakdown(label, M, a.device, schedule, reps, a.horizon)
                except Exception as e:  # a failing configuration is a row, the rest still runs
                    print(f"| {label} | {M} | {schedule} | FAILED: {type(e).__name__}: {str(e)[:80]} |", flush=True)
                    continue
                rows.append(r)
                cells = [f"{r['times_s'][f'{s}x{i}'] * 1e3:.3f}" for s, i in SETTINGS]
                print(f"| {label} | {M} | {schedule} | {r['colours']} (+{r['contact']}) | {r['largest_colour']} | "
                      + " | ".join(cells) + f" | {r['a_s'] * 1e6:.1f} | {r['b_s'] * 1e6:.1f} | {r['c_s'] * 1e6:.1f} "
                      f"| {r['phase_s'] * 1e6:.2f} | {100 * r['max_rel_residual']:.1f} % | "
                      + " | ".join(f"{r['peaks_s'][k] / a.horizon * 1e6:.1f}" for k in PEAKS) + " |",
                      flush=True)  # fmt: skip
                if a.out is not None:
                    a.out.write_text(json.dumps(rows, indent=1))
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())

"""Where the fused step's time goes: the predictor's rollout timed at several (substeps, iterations) and fitted.

    python -m bench.fused_breakdown --device cuda --scenes liver/auto liver-fine/auto --rollouts 300 \
        --schedules fused_shared_fast fused_shared_fast:128

For each scene label (``bench.bench_mppi.bench_scene``: ``/cap`` and ``@colouring`` as there), M and fused schedule
label (``:B`` lanes per world), the predictor alone (``bench.bench_mppi.bench_sim_case``: reset, ``horizon`` fused
steps and their safety peaks, one CUDA graph) is timed at each setting of ``SETTINGS`` and the medians are fitted by
least squares as T = H (a + b substeps + c substeps iterations). c is one sweep's cost, so the latency of one
dependent colour phase is measured as c / (colours + contact) rather than derived from a total: a phase's
projection plus its barrier. a holds the step's fixed cost (its closing barrier, the peaks, the launch's share),
b a substep's (predict and grasp placement, the velocities, the lambda reset and its barrier). Prints a Markdown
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


def breakdown(label: str, M: int, device: str, schedule: str, reps: int, horizon: int) -> dict:
    from bench.bench_mppi import accuracy_settings, bench_scene, bench_sim_case

    model = bench_scene(label, M).build(device="cpu")
    colours = len(model.tet_colour_offsets) - 1
    contact = int(np.isfinite(model.support_height))
    largest = int((np.diff(model.tet_colour_offsets) + np.diff(model.attach_colour_offsets)).max(initial=1))
    times = {}
    for sub, it in SETTINGS:
        settings = {**accuracy_settings((sub, it)), "horizon": horizon}
        row = bench_sim_case(label, M, device, schedule, reps, settings)
        times[(sub, it)] = row.median_s
        print(f"fused_breakdown: {label} M={M} {schedule} {sub}x{it}: {row.median_s * 1e3:.3f} ms", file=sys.stderr,
              flush=True)  # fmt: skip
    a, b, c, resid = fit(times, horizon)
    return {"scene": label, "M": M, "schedule": schedule, "colours": colours, "contact": contact,
            "largest_colour": largest, "horizon": horizon, "times_s": {f"{s}x{i}": t for (s, i), t in times.items()},
            "a_s": a, "b_s": b, "c_s": c, "phase_s": c / (colours + contact), "max_rel_residual": resid}  # fmt: skip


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
          + " | a us/step | b us/substep | c us/sweep | us/phase | fit residual |")  # fmt: skip
    print("|" + "---|" * (len(heads) + 10))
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
                      f"| {r['phase_s'] * 1e6:.2f} | {100 * r['max_rel_residual']:.1f} % |", flush=True)  # fmt: skip
                if a.out is not None:
                    a.out.write_text(json.dumps(rows, indent=1))
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())

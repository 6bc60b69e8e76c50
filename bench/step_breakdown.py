"""Where the predictor's time goes: a horizon of solver steps split into per-step, per-substep and per-sweep cost.

    python -m bench.step_breakdown --device cuda --scenes liver patch --rollouts 2 300 700

For each scene and M, one CUDA graph (on CUDA) of ``horizon`` solver steps is timed for several (substeps,
iterations) settings of the predictor's solver, and the times are fitted by least squares as
T = H (a + b substeps + c substeps iterations): a per control step (launch, shared-memory load / store), b per
substep (predict, grasp placement, velocities), c per sweep (the colours' projections). The rollout's safety
peaks (``XPBDSolver.world_peaks``, once per step) are timed apart, as a graph of ``horizon`` launches. Prints
a Markdown table: measured times, the fit, and the implied cost per colour phase (c / colours).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import warp as wp

from sim.warp_setup import configure_warp

SETTINGS = ((1, 1), (1, 2), (2, 1), (2, 2), (4, 2), (2, 4))  # (substeps, iterations); the GPU predictor's is (1, 2)


def _timed_graph(device: str, body, reps: int) -> float:
    """Median wall time (s) of one replay of ``body`` captured as a CUDA graph (or called directly on CPU)."""
    body()  # load modules
    wp.synchronize_device(device)
    if wp.get_device(device).is_cuda:
        with wp.ScopedCapture(device=device) as cap:
            body()

        def run():
            wp.capture_launch(cap.graph)

    else:
        run = body
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def breakdown(scene_name: str, M: int, device: str, horizon: int, dt: float, colouring: str, reps: int,
              max_colour_size: int | None = None, peaks_block_dims: tuple[int, ...] = ()) -> dict:  # fmt: skip
    from sim.scenes import make_scene
    from sim.solver import XPBDSolver
    from sim.types import make_control, make_state

    scene = dataclasses.replace(make_scene(scene_name), colouring=colouring, max_colour_size=max_colour_size)
    model = scene.build(device=device)
    state, ctl = make_state(model, M), make_control(model, M)
    times = {}
    for sub, it in SETTINGS:
        solver = XPBDSolver(model, substeps=sub, iterations=it)

        def steps(solver=solver):
            for _ in range(horizon):
                solver.step(state, state, ctl, dt)

        times[(sub, it)] = _timed_graph(device, steps, reps)
    solver = XPBDSolver(model, substeps=2, iterations=2)
    peak_s, peak_f = wp.zeros(M, dtype=float, device=device), wp.zeros(M, dtype=float, device=device)

    def peaks():
        for _ in range(horizon):
            solver.world_peaks(state, peak_s, peak_f)

    t_peaks = _timed_graph(device, peaks, reps)
    peaks_by_dim = {}
    for nb in peaks_block_dims:  # the same graph of horizon peak launches at other lanes per world
        other = XPBDSolver(model, substeps=2, iterations=2, peaks_block_dim=nb)

        def peaks_at(other=other):
            for _ in range(horizon):
                other.world_peaks(state, peak_s, peak_f)

        peaks_by_dim[nb] = _timed_graph(device, peaks_at, reps)
    A = np.array([[1.0, s, s * i] for s, i in SETTINGS]) * horizon
    (a, b, c), *_ = np.linalg.lstsq(A, np.array([times[k] for k in SETTINGS]), rcond=None)
    colours = len(model.tet_colour_offsets) - 1
    per_phase = c / (colours + int(np.isfinite(model.support_height)))
    return {"scene": scene_name, "M": M, "colours": colours, "times": times, "peaks": t_peaks, "a": a, "b": b, "c": c,
            "peaks_by_dim": peaks_by_dim, "per_phase": per_phase}  # fmt: skip


def main() -> None:
    configure_warp()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--scenes", nargs="+", default=["liver", "patch"])
    p.add_argument("--rollouts", nargs="+", type=int, default=[2, 300, 700])
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--dt", type=float, default=0.1)
    p.add_argument("--colouring", default="dsatur", help="the predictor's colouring (sim.mesh.COLOURINGS)")
    p.add_argument("--max-colour-size", type=int, default=64, help="the predictor's largest colour (0: no cap)")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument(
        "--peaks-block-dims",
        nargs="+",
        type=int,
        default=[],
        help="also time the horizon's safety peaks at these lanes per world (a second table)",
    )
    a = p.parse_args()
    head = [f"{s}x{i} ms" for s, i in SETTINGS]
    print(f"device {wp.get_device(a.device).name}, horizon {a.horizon}, colouring {a.colouring} (largest colour "
          f"{a.max_colour_size or 'uncapped'}); "
          f"fit T = H (a + b substeps + c sweeps)")  # fmt: skip
    print("| scene | M | colours | " + " | ".join(head) + " | peaks ms | a us/step | b us/substep | c us/sweep | "
          "us/phase |")  # fmt: skip
    print("|" + "---|" * (len(head) + 8))
    by_dim = []
    for scene in a.scenes:
        for M in a.rollouts:
            r = breakdown(scene, M, a.device, a.horizon, a.dt, a.colouring, a.reps, a.max_colour_size or None,
                          tuple(a.peaks_block_dims))  # fmt: skip
            by_dim.append((scene, M, r["peaks_by_dim"]))
            cells = [f"{r['times'][k] * 1e3:.3f}" for k in SETTINGS]
            print(f"| {scene} | {M} | {r['colours']} | " + " | ".join(cells) + f" | {r['peaks'] * 1e3:.3f} | "
                  f"{r['a'] * 1e6:.1f} | {r['b'] * 1e6:.1f} | {r['c'] * 1e6:.1f} | {r['per_phase'] * 1e6:.2f} |",
                  flush=True)  # fmt: skip
    if a.peaks_block_dims:
        print(f"\nsafety peaks, ms per horizon ({a.horizon} launches, one CUDA graph) by lanes per world")
        print("| scene | M | " + " | ".join(str(nb) for nb in a.peaks_block_dims) + " |")
        print("|" + "---|" * (len(a.peaks_block_dims) + 2))
        for scene, M, times in by_dim:
            print(f"| {scene} | {M} | " + " | ".join(f"{times[nb] * 1e3:.3f}" for nb in a.peaks_block_dims) + " |")


if __name__ == "__main__":
    main()

"""The web app on a GPU: mesh updates per second reaching a headless websocket client (target at least 30),
controller iterations per second, and resident and GPU memory over minutes of autonomy (flat: under 5 % growth after
the first minute), in real-time pacing and then as fast as possible.

Runs the real server in this process (``app.serve.make_app`` with no scene: the paper-scale demo, ``liver-fine`` on
CUDA; the session's loop thread, the render loop in another thread, viser's websocket server) and connects one plain
websocket client (viser's protocol, no rendering: the GPU machine has no browser) that counts the frames carrying a
tissue vertex update. A driver plays the user: whenever a run ends it moves the goal to the other end (liver_1's goal,
then back to where the target started) and presses Start autonomy again, so the controller runs all the time.
Phase 1 (``--minutes``) keeps the default pacing (the plant advances in real time); phase 2 (``--fast-minutes``)
switches "As fast as possible" on. Memory is sampled every ``--sample-s`` s: this process's RSS (/proc) and its GPU
memory (nvidia-smi's per-process figure; else the device's used memory from nvidia-smi, else Warp's free memory).
A sample table goes to stdout as it runs; the short table is printed last; ``--out`` writes the samples (JSON).
The CPU time of the session's loop thread, the render thread and the counting client's thread, and of the whole
process (/proc, as a share of one core), says whether a thread holding Python's GIL starves the others.

    python -m bench.app_cuda --minutes 10 --fast-minutes 1 --out /tmp/app_cuda.json
    python -m bench.app_cuda --device cpu --minutes 0.5 --fast-minutes 0.25 --sample-s 5    # dry run on the CPU
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.app_fps import MeshCounter
from bench.app_iteration import process_cpu, thread_cpu
from sim.warp_setup import configure_warp


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def gpu_mib(device: str) -> tuple[float, str]:
    """This process's GPU memory (MiB) and where the figure comes from."""
    if not device.startswith("cuda"):
        return float("nan"), "-"
    smi = shutil.which("nvidia-smi")
    if smi:
        try:
            out = subprocess.run([smi, "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                                 capture_output=True, text=True, timeout=20).stdout  # fmt: skip
            for line in out.splitlines():
                pid, mib = (x.strip() for x in line.split(",")[:2])
                if pid == str(os.getpid()):
                    return float(mib), "nvidia-smi, this process"
            out = subprocess.run([smi, "--query-gpu=memory.used", "--format=csv,noheader,nounits", "-i", "0"],
                                 capture_output=True, text=True, timeout=20).stdout  # fmt: skip
            return float(out.split()[0]), "nvidia-smi, the whole card"
        except (OSError, ValueError, IndexError, subprocess.TimeoutExpired):
            pass
    import warp as wp

    d = wp.get_device(device)
    return (d.total_memory - d.free_memory) / 2**20, "warp, the whole card"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Driver(threading.Thread):
    """Plays the user: a finished run gets the other goal and Start autonomy again. Counts the seconds the session
    spends in autonomy (``autonomy_s``, polled every ``POLL_S``): the gaps between runs push no mesh (the tissue is
    at rest), so the mesh rate while autonomy runs is counted over these seconds alone. ``stepping_s`` counts the
    part of them in which the controller's iterations advance (one within ``STEPPING_S`` or 1.5 iterations as the
    status line times them, whichever is longer): a run's start (the controller's hand-over and reach check) moves
    no tissue either, and short runs as fast as possible make it a large share."""

    POLL_S = 0.02
    STEPPING_S = 0.15  # s: longer than one iteration in real-time pacing (0.1 s)

    def __init__(self, session, goals: list[np.ndarray]) -> None:
        super().__init__(daemon=True)
        self.s, self.goals = session, goals
        self.runs = 0
        self.autonomy_s = 0.0
        self.stepping_s = 0.0
        self.stepping = False
        self.stop = threading.Event()

    def run(self) -> None:
        started = True
        last = time.perf_counter()
        steps, advanced = self.s.autonomy_steps, -np.inf
        while not self.stop.is_set():
            now = time.perf_counter()
            if self.s.autonomy_steps != steps:
                steps, advanced = self.s.autonomy_steps, now
            if self.s.mode == "autonomy":
                self.autonomy_s += now - last
                if self.stepping:
                    self.stepping_s += now - last
            snap = self.s.snapshot
            within = max(self.STEPPING_S, 1.5e-3 * (snap.ms_per_iteration if snap is not None else 0.0))
            self.stepping = self.s.mode == "autonomy" and now - advanced < within
            last = now
            if self.s.mode != "autonomy":
                if started:  # the last run ended: the other goal
                    self.s.set_goal(0, self.goals[self.runs % 2])
                    self.runs += 1
                    time.sleep(0.2)  # the goal reaches a snapshot before the start is judged against it
                    last = time.perf_counter()
                started = self.s.start_autonomy()[0]
            time.sleep(self.POLL_S)


def main() -> None:
    configure_warp()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--minutes", type=float, default=10.0, help="autonomy in real-time pacing (phase 1)")
    ap.add_argument("--fast-minutes", type=float, default=1.0, help="then as fast as possible (phase 2)")
    ap.add_argument("--fast-switch-ms", type=float, nargs="+", default=[0.0],
                    help="one fast phase per value: Python's GIL switch interval (sys.setswitchinterval) in it, ms; "
                         "0: the app's own")  # fmt: skip
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--settle-s", type=float, default=20.0, help="rates leave out each phase's first seconds")
    ap.add_argument("--scene", default=None, help="a scene instead of the demo's (the demo's target and goal)")
    ap.add_argument("--out", type=Path, default=None, help="JSON of the samples and the summary")
    args = ap.parse_args()

    from app.serve import make_app

    t_start = time.perf_counter()
    app = make_app(args.scene, device=args.device, port=_free_port())
    s = app.session
    if not s.targets:  # a bare --scene: the demo's target vertex
        s.add_target_vertex(2161)
    snap = s.step_once()
    start, goal = snap.targets[0].copy(), snap.goals[0].copy()
    print(f"app_cuda: scene {s.scene.name} on {s.device}, target from {np.round(start * 1e3, 1).tolist()} mm to "
          f"{np.round(goal * 1e3, 1).tolist()} mm ({snap.errors_mm[0]:.1f} mm), display {app.fps:g} frames/s, "
          f"M = {s.settings.mppi.rollouts}, Np = {s.settings.mppi.horizon}", flush=True)  # fmt: skip
    s.start()
    stop_render = threading.Event()
    render = threading.Thread(target=app.run, kwargs={"stop": stop_render}, daemon=True)
    render.start()
    driver = Driver(s, [goal, start])
    counter = MeshCounter(app.server.get_port(), gate=lambda: s.mode == "autonomy",
                          gates={"stepping": lambda: driver.stepping})  # fmt: skip
    counter.start()
    counter.connected.wait(60)
    driver.start()
    setup_s = time.perf_counter() - t_start

    samples: list[dict] = []
    # CPU seconds per thread (/proc): a thread near 100 % of a core while the others wait holds the GIL
    threads = {"loop": s._thread.native_id, "render": render.native_id, "client": counter.native_id}
    own_switch_s = sys.getswitchinterval()
    phases = [("real time", True, args.minutes, own_switch_s)]
    for ms in args.fast_switch_ms:
        name = "as fast as possible" + (f", switch {ms:g} ms" if ms > 0 else "")
        phases.append((name, False, args.fast_minutes, ms * 1e-3 if ms > 0 else own_switch_s))
    t0 = time.perf_counter()
    print(f"{'t (s)':>7} {'phase':<20} {'RSS MiB':>8} {'GPU MiB':>8} {'iterations':>10} {'mesh frames':>11} "
          f"{'Hz':>7} {'x real':>7} {'ms/it':>7} {'runs':>5}", flush=True)  # fmt: skip

    def sample(phase: str) -> None:
        snap = s.snapshot
        g, source = gpu_mib(s.device)
        row = {"t_s": time.perf_counter() - t0, "phase": phase, "rss_mib": rss_mib(), "gpu_mib": g,
               "gpu_source": source, "iterations": s.autonomy_steps, "mesh_frames": counter.mesh_frames,
               "frames": counter.frames,
               "autonomy_mesh_frames": counter.gated_mesh_frames, "autonomy_s": driver.autonomy_s,
               "stepping_mesh_frames": counter.gated["stepping"], "stepping_s": driver.stepping_s,
               "switch_ms": 1e3 * sys.getswitchinterval(), "control_hz": snap.control_hz,
               "realtime_factor": snap.realtime_factor,
               "ms_per_iteration": snap.ms_per_iteration, "runs": driver.runs, "cpu_process_s": process_cpu(),
               **{f"cpu_{name}_s": thread_cpu(tid) for name, tid in threads.items()}}  # fmt: skip
        samples.append(row)
        print(f"{row['t_s']:7.0f} {phase:<20} {row['rss_mib']:8.1f} {g:8.0f} {row['iterations']:10d} "
              f"{row['mesh_frames']:11d} {row['control_hz']:7.1f} {row['realtime_factor']:7.2f} "
              f"{row['ms_per_iteration']:7.1f} {row['runs']:5d}", flush=True)  # fmt: skip

    try:
        for phase, realtime, minutes, switch_s in phases:
            s.set_realtime(realtime)
            sys.setswitchinterval(switch_s)
            t_end = time.perf_counter() + 60.0 * minutes
            sample(phase)
            while time.perf_counter() < t_end:
                time.sleep(min(args.sample_s, max(0.0, t_end - time.perf_counter())))
                sample(phase)
                if args.out is not None:  # kept as it goes: a timeout leaves the samples so far
                    args.out.write_text(json.dumps({"samples": samples}, indent=1))
    except KeyboardInterrupt:  # (timeout --signal=INT): the summary of what was sampled
        print("app_cuda: interrupted; the summary below covers the samples so far", flush=True)
    finally:
        driver.stop.set()
        counter.stop.set()
        stop_render.set()
        s.close()
        app.stop()

    rows = []
    for phase, *_ in phases:
        ph = [r for r in samples if r["phase"] == phase]
        if not ph:
            continue
        steady = [r for r in ph if r["t_s"] - ph[0]["t_s"] >= args.settle_s] or ph[-1:]
        a, b = steady[0], ph[-1]
        per_s = {k: (b[k] - a[k]) / max(b["t_s"] - a["t_s"], 1e-9) for k in ("mesh_frames", "frames", "iterations")}
        busy = b["autonomy_s"] - a["autonomy_s"]
        per_s["autonomy_mesh"] = (b["autonomy_mesh_frames"] - a["autonomy_mesh_frames"]) / max(busy, 1e-9)
        per_s["autonomy_iterations"] = (b["iterations"] - a["iterations"]) / max(busy, 1e-9)
        stepping = b["stepping_s"] - a["stepping_s"]
        per_s["stepping_mesh"] = (b["stepping_mesh_frames"] - a["stepping_mesh_frames"]) / max(stepping, 1e-9)
        busy_frac = busy / max(b["t_s"] - a["t_s"], 1e-9)
        ran = (ph[-1]["t_s"] - ph[0]["t_s"]) / 60.0  # minutes (less than asked if interrupted)
        span = max(b["t_s"] - a["t_s"], 1e-9)
        cpu = " / ".join(f"{100 * (b[f'cpu_{k}_s'] - a[f'cpu_{k}_s']) / span:.0f}" for k in (*threads, "process"))
        rows.append((phase, ran, per_s["mesh_frames"], per_s["autonomy_mesh"], busy_frac, per_s["frames"],
                     per_s["iterations"], per_s["autonomy_iterations"],
                     float(np.median([r["control_hz"] for r in steady])),
                     float(np.median([r["realtime_factor"] for r in steady])),
                     float(np.median([r["ms_per_iteration"] for r in steady])), cpu, per_s["stepping_mesh"],
                     stepping / span))  # fmt: skip
    after = [r for r in samples if r["t_s"] >= 60.0] or samples[-1:]

    def growth(key: str) -> str:
        base, end, peak = after[0][key], after[-1][key], max(r[key] for r in after)
        if not np.isfinite(base):
            return "-"
        return (f"{base:.0f} MiB at {after[0]['t_s']:.0f} s -> {end:.0f} MiB at the end (peak {peak:.0f}): "
                f"{100 * (end - base) / base:+.2f} % (end), {100 * (peak - base) / base:+.2f} % (peak)")  # fmt: skip

    print(
        f"\n## The app on {s.device}: scene {s.scene.name}, M = {s.settings.mppi.rollouts}, Np = "
        f"{s.settings.mppi.horizon}, display {app.fps:g} frames/s; setup {setup_s:.0f} s, {driver.runs} runs, "
        f"{samples[-1]['iterations']} iterations" + (f"; client error: {counter.error}" if counter.error else "")
    )
    print(
        "| pacing | minutes | mesh updates/s at the client | the same while autonomy runs | time in autonomy | "
        "ws frames/s | controller iterations/s | the same while autonomy runs | control Hz (status) | x real time | "
        "ms/iteration | CPU % of a core: loop / render / client / process | mesh updates/s while the controller "
        "steps | time stepping |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r[0]} | {r[1]:.2f} | {r[2]:.1f} | {r[3]:.1f} | {100 * r[4]:.0f} % | {r[5]:.1f} | {r[6]:.1f} | "
            f"{r[7]:.1f} | {r[8]:.1f} | {r[9]:.2f} | {r[10]:.1f} | {r[11]} | {r[12]:.1f} | {100 * r[13]:.0f} % |"
        )
    print(f"resident memory: {growth('rss_mib')}")
    print(f"GPU memory ({samples[-1]['gpu_source']}): {growth('gpu_mib')}")
    if args.out is not None:
        args.out.write_text(json.dumps({"samples": samples, "summary": rows}, indent=1))


if __name__ == "__main__":
    main()

"""Sweep throughput: liver runs per minute in this process and on a local Ray with 1, 2, ... workers, and Ray's
overhead per run against the in-process loop.

One warm-up run fills the kernel cache (uncounted). Then the same N runs (the 4 liver configurations x seeds, on
liver-fine where the device is CUDA) go through ``control.sweep.run_sweep``: in process, then on Ray with each
``--workers`` count (a fresh set of workers each time; on the CPU each worker takes cores / workers CPU threads, on
a GPU each takes 1 / workers of the card: ``--gpus-per-run``). Per configuration: the loop's time (Ray: from the
workers' creation, so their start counts), runs per minute, the workers' start, the first run's extra setup on a
fresh worker, and the driver's latency per run beyond the worker's own time. Overhead per run: (Ray with 1 worker
and the in-process loop's threads - in process) / N, also as a share of the mean in-process run. The records of
every configuration are compared with the in-process ones (less the timing): "same" or how many differ.

    python -m bench.bench_sweep                                  # CPU: in process, Ray 1 and 2 workers, 8 runs
    python -m bench.bench_sweep --device cuda --workers 1 2 4    # one GPU shared by 1, 2, 4 workers

Writes the table (with the command, machine, commit and load) to ``--out`` (default
bench/results/sweep_throughput/<card>-<commit>.md) and the numbers beside it as JSON.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

from control.experiment_report import code_commit, load_note, machine_description
from control.sweep import SweepRun, expand, run_in_process, run_sweep, strip_timing
from control.sweep_file import parse_sweep
from sim.files import atomic_write, write_json
from sim.warp_setup import configure_warp

LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]


def bench_runs(n: int, device: str, max_iterations: int | None) -> list[SweepRun]:
    """``n`` liver runs: the 4 configurations x seeds 0, 1, ..., in that order (liver-fine on CUDA)."""
    seeds = math.ceil(n / len(LIVER))
    data = {"scenarios": LIVER, "seeds": list(range(seeds)), "fine_scene": "cuda", "set": {"run": {"device": device}}}
    if max_iterations is not None:
        data["set"]["run"]["max_iterations"] = max_iterations
    runs = expand(parse_sweep(data, "bench_sweep"))
    order = sorted(range(len(runs)), key=lambda i: (runs[i].seed, i))  # every configuration before the next seed
    return [runs[i] for i in order][:n]


def card_name(device: str) -> str:
    """cpu<cores>, or the card as h100 / h200 / the card's name."""
    if not device.startswith("cuda"):
        return f"cpu{os.cpu_count()}"
    import warp as wp

    name = wp.get_device(device).name.lower()
    return next((k for k in ("h100", "h200", "a100", "l40s", "l4") if k in name), name.replace(" ", "_"))


def one(label: str, runs, engine, ref: dict | None, out_root: Path, base_setup: dict | None = None) -> dict:
    """Run ``runs`` with ``engine`` into a fresh folder; the configuration's numbers."""
    out = Path(tempfile.mkdtemp(prefix="sweep-", dir=out_root))
    t0 = time.perf_counter()
    outcome = run_sweep(runs, out, engine=engine, log=lambda s: None)
    loop = time.perf_counter() - t0
    info = getattr(engine, "info", {}) or outcome.engine
    records = outcome.records
    run_s = [r["run_s"] for r in records.values()]
    cpu_s = [r.get("cpu_s", float("nan")) for r in records.values()]
    first_extra = []  # a fresh worker's first run's setup against the same run's in process (kernels loaded there)
    seen: set[str] = set()
    for key, r in records.items():  # the plan's order: each worker's runs in the order it got them
        if r["worker"] not in seen and base_setup and key in base_setup and "result" in r:
            first_extra.append(r["result"]["setup_time_s"] - base_setup[key])
        seen.add(r["worker"])
    same = None
    if ref is not None:
        a, b = ref, {k: strip_timing(v) for k, v in records.items()}
        same = sum(strip_timing(a[k]) != b.get(k) for k in a)
    return {
        "config": label, "runs": len(records), "loop_s": loop, "runs_per_min": 60.0 * len(records) / loop,
        "run_s_mean": statistics.fmean(run_s), "cpu_s_mean": statistics.fmean(cpu_s),
        "worker_start_s": info.get("worker_start_s", []),
        "first_run_extra_s": first_extra, "latency_s": info.get("dispatch_overhead_s", []),
        "ok": sum(r["status"] == "ok" for r in records.values()), "differ": same, "records": records,
    }  # fmt: skip


def med(xs) -> float:
    return statistics.median(xs) if xs else float("nan")


def table(rows: list[dict], overhead: dict | None) -> str:
    lines = ["| configuration | runs | loop s | runs per minute | mean run s (worker) | mean CPU s per run (worker) | "
             "worker start s (median) | "
             "first run's extra setup s | driver latency per run ms (median) | records against in process |",
             "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        differ = "-" if r["differ"] is None else ("same" if r["differ"] == 0 else f"{r['differ']} differ")
        start = f"{med(r['worker_start_s']):.2f}" if r["worker_start_s"] else "-"
        extra = f"{med(r['first_run_extra_s']):.2f}" if r["first_run_extra_s"] else "-"
        lat = f"{1e3 * med(r['latency_s']):.1f}" if r["latency_s"] else "-"
        lines.append(f"| {r['config']} | {r['runs']} | {r['loop_s']:.1f} | {r['runs_per_min']:.2f} | "
                     f"{r['run_s_mean']:.2f} | {r['cpu_s_mean']:.2f} | {start} | {extra} | {lat} | "
                     f"{differ} |")  # fmt: skip
    if overhead:
        o = overhead
        lines += ["", f"Ray's overhead per run (1 worker with {o['threads']} CPU thread(s) against in process): "
                  f"wall {o['per_run_s']:+.2f} s per run ({100 * o['fraction']:+.1f}% of the mean in-process run, "
                  f"{o['run_s']:.2f} s; the worker's start included; on a CPU shared with other jobs this difference "
                  f"is mostly theirs); CPU {o['cpu_extra_s']:+.3f} s per run ({100 * o['cpu_fraction']:+.1f}% of the "
                  f"in-process run's {o['run_cpu_s']:.2f} CPU s); the driver's latency {1e3 * o['latency_s']:.1f} ms "
                  f"per run ({100 * o['latency_s'] / o['run_s']:.2f}%) and the worker's start {o['start_s']:.2f} s, "
                  "once per worker."]  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--runs", type=int, default=None, help="liver runs per configuration (default 8 on the CPU, 16 "
                   "on CUDA)")  # fmt: skip
    p.add_argument("--workers", type=int, nargs="+", default=None, help="Ray worker counts (default 1 2 on the "
                   "CPU, 1 2 4 on CUDA)")  # fmt: skip
    p.add_argument("--max-iterations", type=int, default=None, help="cap each run (default: the scenarios' own)")
    p.add_argument("--no-in-process", action="store_true", help="Ray only (no in-process baseline, no overhead)")
    p.add_argument("--deadline-s", type=float, default=None, help="start no configuration after this many seconds "
                   "(default: none on the CPU, 180 on CUDA); the table says which were skipped")  # fmt: skip
    p.add_argument(
        "--commit",
        default=None,
        help="the code's commit for the table (default: git's; give it where the copy has no git metadata)",
    )
    p.add_argument("--out", type=Path, default=None, help="the table (default bench/results/sweep_throughput/"
                   "<card>-<commit>.md)")  # fmt: skip
    a = p.parse_args(argv)
    configure_warp()
    cuda = a.device.startswith("cuda")
    n = a.runs or (16 if cuda else 8)
    worker_counts = a.workers or ([1, 2, 4] if cuda else [1, 2])
    deadline = a.deadline_s if a.deadline_s is not None else (180.0 if cuda else math.inf)
    cores = os.cpu_count() or 1
    runs = bench_runs(n, a.device, a.max_iterations)
    load0 = os.getloadavg()
    t_start = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    print(f"warm-up: {runs[0].label} (fills the kernel cache; not counted)", flush=True)
    run_sweep(runs[:1], root / "warm", log=lambda s: None)
    rows, ref, base_setup = [], None, None
    if not a.no_in_process:
        rows.append(one("in process", runs, run_in_process, None, root))
        ref = {k: strip_timing(v) for k, v in rows[0]["records"].items()}
        base_setup = {k: v["result"]["setup_time_s"] for k, v in rows[0]["records"].items() if "result" in v}
        print(table(rows, None).splitlines()[-1], flush=True)
    import ray

    from control.sweep_ray import RayEngine

    t0 = time.perf_counter()
    from control.sweep_ray import local_gpus

    ray.init(num_cpus=cores, num_gpus=local_gpus(), include_dashboard=False, log_to_driver=False)
    ray_init_s = time.perf_counter() - t0
    skipped = []
    try:
        for w in worker_counts:
            if time.perf_counter() - t_start > deadline:
                skipped.append(w)
                continue
            if cuda:
                engine = RayEngine(workers=w, cpus_per_run=max(1, cores // max(worker_counts)), gpus_per_run=1.0 / w)
            else:
                engine = RayEngine(workers=w, cpus_per_run=max(1, cores // w))
            threads = 1 if cuda else max(1, cores // w)
            share = f"1/{w} GPU each" if cuda else f"{threads} CPU thread{'s' if threads > 1 else ''} each"
            rows.append(one(f"Ray, {w} worker{'s' if w > 1 else ''} ({share})", runs, engine, ref, root, base_setup))
            rows[-1]["workers"], rows[-1]["threads"] = w, threads
            print(table(rows, None).splitlines()[-1], flush=True)
    finally:
        ray.shutdown()
    overhead = None
    one_worker = next((r for r in rows if r.get("workers") == 1), None)
    if ref is not None and one_worker is not None:
        base = rows[0]
        per_run = (one_worker["loop_s"] - base["loop_s"]) / n
        cpu_extra = one_worker["cpu_s_mean"] - base["cpu_s_mean"]
        overhead = {"per_run_s": per_run, "fraction": per_run / base["run_s_mean"], "run_s": base["run_s_mean"],
                    "cpu_extra_s": cpu_extra, "cpu_fraction": cpu_extra / base["cpu_s_mean"],
                    "run_cpu_s": base["cpu_s_mean"], "latency_s": med(one_worker["latency_s"]),
                    "start_s": med(one_worker["worker_start_s"]), "threads": one_worker["threads"]}  # fmt: skip
    load1 = os.getloadavg()
    commit = a.commit or code_commit()
    card = card_name(a.device)
    command = "python -m bench.bench_sweep " + " ".join(shlex.quote(x) for x in (argv or sys.argv[1:]))
    text = "\n".join([
        f"# Sweep throughput: {n} liver runs{' (liver-fine)' if cuda else ''} in process and on a local Ray",
        "",
        f"Machine: **{machine_description(a.device)}**; load average {load0[0]:.1f} at the start, {load1[0]:.1f} at "
        f"the end ({load_note()}). Code: commit {commit}. Python {platform.python_version()}, Ray {ray.__version__}.",
        f"Command: `{command.strip()}`. Ray's own start (ray.init, once): {ray_init_s:.1f} s; whole benchmark "
        f"{(time.perf_counter() - t_start) / 60:.1f} min.",
        "",
        table(rows, overhead),
        *(["", f"Skipped (past --deadline-s {deadline:g}): {', '.join(f'{w} workers' for w in skipped)}."]
          if skipped else []),
        "",
        "Loop s: the configuration's runs from the start of the sweep to its last record (Ray: the workers' creation "
        "and start included, Ray's own start not). Mean run s: a run's time on its worker (setup and closed loop). "
        "Worker start: creation until it answered (process, imports, Warp's init). First run's extra setup: a fresh "
        "worker's first run's setup minus the same run's in process (its kernels loaded there by the warm-up). "
        "Driver latency: from handing a run over to its record, less the worker's time.",
    ]) + "\n"  # fmt: skip
    out = a.out or Path("bench/results/sweep_throughput") / f"{card}-{commit.replace('+changes', '')}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, text)
    write_json(out.with_suffix(".json"), {"command": command.strip(), "rows": [{k: v for k, v in r.items()
               if k != "records"} for r in rows], "overhead": overhead, "ray_init_s": ray_init_s,
               "load": [load0, load1], "commit": commit, "card": card})  # fmt: skip
    print(text)
    print(f"wrote {out} and {out.with_suffix('.json')}")


if __name__ == "__main__":
    main()

"""Sweep scaling across the GPUs of one host: one study (default control/sweeps/liver_study.toml, 200 liver runs)
through ``tissue-mppi sweep --ray`` with 1, 2, 4, 8 workers, each on a card of its own (``--gpus-per-run 1``), or
sharing one card (``--gpus-per-run 0.5``: the dry run on a one-GPU machine).

Per worker count: a fresh ``tissue-mppi sweep`` process (its own local Ray) writes OUT/w<N>/; ``nvidia-smi`` samples
every card's utilisation and memory meanwhile. The table: runs per minute (the sweep's loop, from the workers'
creation to the last record), efficiency against the first count (runs per minute / (N / N0 x the first's)), the mean
utilisation per card while the loop ran, the workers' start (process, imports, Warp and CUDA's init) and the first
run's extra setup on a fresh worker (kernel loading), Ray's own start, the time to gather the results (the driver's
latency per run beyond the worker's time; writing the summary and plots at the end), and whether the records are
the same runs to the bit as the first count's (less the timing). Counts run earlier into the same OUT are kept, and
``--time-limit-s`` stops a count's sweep (Ctrl-C: its finished runs kept) so that the same command in a later call
goes on with the rest (the table sums a count's calls; the runs in flight at the limit are dropped, their time
counted); --report rebuilds the table from OUT alone.

    python -m bench.sweep_scaling --workers 1 2 4 8                       # a host with 8 GPUs
    python -m bench.sweep_scaling --workers 1 2 --gpus-per-run 0.5        # one GPU, two workers sharing it
    python -m bench.sweep_scaling --device cpu --workers 1 2 --first 4 --set run.max_iterations=2   # a dry run here
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from control.sweep import read_records, strip_timing


def sample_gpus(path: Path) -> subprocess.Popen | None:
    """nvidia-smi writing (time, index, utilisation %, memory MiB) lines to ``path`` every 500 ms, or None."""
    try:
        return subprocess.Popen(["nvidia-smi", "--query-gpu=timestamp,index,utilization.gpu,memory.used",
                                 "--format=csv,noheader,nounits", "-lms", "500"], stdout=path.open("w"),
                                stderr=subprocess.DEVNULL)  # fmt: skip
    except (FileNotFoundError, OSError):
        return None


def utilisation(path: Path, t0: float, t1: float) -> dict[str, float]:
    """Mean utilisation % per card over samples taken between ``t0`` and ``t1`` (epoch seconds)."""
    from datetime import datetime

    per: dict[str, list[float]] = {}
    if not path.exists():
        return {}
    for line in path.read_text().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 4:
            continue
        try:
            t = datetime.strptime(parts[0], "%Y/%m/%d %H:%M:%S.%f").timestamp()
            util = float(parts[2])
        except ValueError:
            continue
        if t0 <= t <= t1:
            per.setdefault(parts[1], []).append(util)
    return {k: statistics.fmean(v) for k, v in sorted(per.items()) if v}


def run_count(a, n: int, out: Path) -> dict:
    """One ``tissue-mppi sweep --ray --workers n`` into out/w<n> (``--resume`` where an earlier call began it); at
    ``--time-limit-s`` it gets Ctrl-C (its finished runs kept, the next call goes on). Each call's numbers are
    appended to out/w<n>.calls.jsonl."""
    folder = out / f"w{n}"
    cmd = [sys.executable, "-m", "app.cli", "sweep", a.sweep, "--ray", "--workers", str(n), "--out-dir", str(folder),
           "--quiet", "--device", a.device, "--cpus-per-run", f"{a.cpus_per_run:g}"]  # fmt: skip
    cmd += [x for s in a.set for x in ("--set", s)]
    cmd += ["--gpus-per-run", f"{a.gpus_per_run:g}"] if a.device.startswith("cuda") else []
    cmd += ["--first", str(a.first)] if a.first else []
    cmd += ["--resume"] if (folder / "runs.jsonl").exists() else []
    folder.parent.mkdir(parents=True, exist_ok=True)
    smi = sample_gpus(out / f"w{n}.smi.csv") if a.device.startswith("cuda") else None
    print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        text, _ = proc.communicate(timeout=a.time_limit_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)  # the sweep stops: its finished runs are in runs.jsonl
        text, _ = proc.communicate(timeout=300)
    finally:
        if smi is not None:
            smi.terminate()
    t1 = time.time()
    with (out / f"w{n}.log").open("a") as f:
        f.write(text)
    print("  " + (text.strip().splitlines() or [""])[-1][:300], flush=True)
    eng = json.loads((folder / "engine.json").read_text()) if (folder / "engine.json").exists() else {}
    call = {"workers": n, "command": " ".join(shlex.quote(c) for c in cmd[2:]), "returncode": proc.returncode,
            "t0": t0, "t1": t1, "engine": eng}  # fmt: skip
    with (out / f"w{n}.calls.jsonl").open("a") as f:
        f.write(json.dumps(call) + "\n")
    return call


def row(out: Path, n: int) -> dict | None:
    """The numbers of the count ``n`` found in ``out``, over all its calls (None if it has not run)."""
    path = out / f"w{n}.calls.jsonl"
    calls = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    calls = [c for c in calls if c["engine"].get("elapsed_s")]
    if not calls:
        return None
    records = read_records(out / f"w{n}")
    runs = sum(c["engine"].get("runs_this_call", 0) for c in calls)
    loop = sum(c["engine"]["elapsed_s"] for c in calls)
    util: dict[str, list[float]] = {}
    for c in calls:  # the loop's window: the call's end less the summary and Ray's shutdown, back by the loop
        e = c["engine"]
        t_end = c["t1"] - e.get("report_s", 0.0) - e.get("ray_shutdown_s", 0.0)
        for card, u in utilisation(out / f"w{n}.smi.csv", t_end - e["elapsed_s"], t_end).items():
            util.setdefault(card, []).append(u)
    first_extra = []
    by_worker: dict[str, list[dict]] = {}
    for r in records:
        by_worker.setdefault(r.get("worker", "?"), []).append(r)
    for recs in by_worker.values():
        setups = [r["result"]["setup_time_s"] for r in recs if "result" in r]
        if len(setups) > 1:
            first_extra.append(setups[0] - statistics.median(setups[1:]))
    every = lambda key: [x for c in calls for x in c["engine"].get(key, [])]
    mean = lambda key: statistics.fmean(c["engine"].get(key, float("nan")) for c in calls)
    med = lambda xs: statistics.median(xs) if xs else float("nan")
    return {"workers": n, "calls": len(calls), "runs": runs, "records": records, "loop_s": loop,
            "rpm": 60.0 * runs / loop, "util": {k: statistics.fmean(v) for k, v in sorted(util.items())},
            "start_s": med(every("worker_start_s")), "first_extra_s": med(first_extra),
            "ray_init_s": mean("ray_init_s"), "latency_ms": 1e3 * med(every("dispatch_overhead_s")),
            "report_s": mean("report_s"), "commit": calls[-1]["engine"].get("commit", "?"),
            "ok": sum(r.get("status") == "ok" for r in records)}  # fmt: skip


def table(rows: list[dict], share: float | None) -> str:
    base = rows[0]
    ref = {r["key"]: strip_timing(r) for r in base["records"]}
    lines = ["| workers | GPUs | runs (calls) | ok | loop s | runs per minute | efficiency | "
             "GPU utilisation % (per card) | worker start s | first run's extra s | Ray start s | "
             "driver latency ms per run | summary s | records against the first |", "|" + "---|" * 14]  # fmt: skip
    for r in rows:
        eff = r["rpm"] / (r["workers"] / base["workers"] * base["rpm"])
        util = " ".join(f"{k}:{v:.0f}" for k, v in r["util"].items()) or "-"
        mine = {x["key"]: strip_timing(x) for x in r["records"]}
        differ = sum(mine.get(k) != v for k, v in ref.items() if k in mine)
        same = "same" if differ == 0 and set(mine) == set(ref) else f"{differ} differ of {len(set(mine) & set(ref))}"
        gpus = f"{r['workers'] * share:g}" if share else "-"
        lines.append(f"| {r['workers']} | {gpus} | {r['runs']} ({r['calls']}) | {r['ok']} | {r['loop_s']:.1f} | "
                     f"{r['rpm']:.1f} | {100 * eff:.0f}% | {util} | {r['start_s']:.1f} | {r['first_extra_s']:.2f} | "
                     f"{r['ray_init_s']:.1f} | {r['latency_ms']:.1f} | {r['report_s']:.1f} | {same} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--sweep", default="liver_study", help="the study (a sweep file or shipped name)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8], help="worker counts, the first the base")
    p.add_argument("--gpus-per-run", type=float, default=1.0, help="a worker's share of a card (0.5: two per card)")
    p.add_argument("--cpus-per-run", type=float, default=1.0, help="a worker's CPU cores")
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (a dry run)")
    p.add_argument("--first", type=int, default=None, help="only the study's first N runs (a dry run)")
    p.add_argument("--set", action="append", default=[], help="a setting for every run (tissue-mppi sweep --set)")
    p.add_argument("--out", type=Path, default=Path("/tmp/sweep_scaling"), help="results folder (default "
                   "/tmp/sweep_scaling)")  # fmt: skip
    p.add_argument("--time-limit-s", type=float, default=None, help="Ctrl-C a count's sweep after this many seconds "
                   "(its finished runs kept: the same command again goes on with the rest)")  # fmt: skip
    p.add_argument("--report", action="store_true", help="only rebuild the table from OUT")
    p.add_argument("--commit", default=None, help="the code's commit for the table (default: what the sweeps "
                   "recorded; give it where the machine's copy has no git metadata)")  # fmt: skip
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if not a.report:
        for n in a.workers:
            run_count(a, n, a.out)
    rows = [r for r in (row(a.out, n) for n in a.workers) if r is not None]
    if not rows:
        if a.report:
            raise SystemExit(f"error: no worker count has results in {a.out}")
        print(f"no worker count has finished runs in {a.out} yet: the same command again goes on")
        return
    smi = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                         text=True) if a.device.startswith("cuda") else None  # fmt: skip
    cards = (
        ", ".join(sorted(set(smi.stdout.split("\n")) - {""}))
        if smi and smi.returncode == 0
        else f"CPU ({os.cpu_count()} cores)"
    )
    text = "\n".join([
        f"# Sweep scaling: {a.sweep} through `tissue-mppi sweep --ray`", "",
        f"Cards: {cards}; {os.cpu_count()} CPU cores. Code: commit {a.commit or rows[0]['commit']}. Each worker "
        + (f"{a.gpus_per_run:g} GPU, " if a.device.startswith("cuda") else "")
        + f"{a.cpus_per_run:g} CPU. Command: `python -m bench.sweep_scaling "
        f"{' '.join(shlex.quote(x) for x in (argv or sys.argv[1:]))}`.", "",
        table(rows, a.gpus_per_run if a.device.startswith("cuda") else None), "",
        "Loop s: from the workers' creation to the last record (Ray's own start apart). Efficiency: runs per minute "
        "against the first count's, scaled by the worker ratio. Utilisation: nvidia-smi's mean per card while the "
        "loop ran. Summary s: writing summary.md and its plots at the end.",
    ]) + "\n"  # fmt: skip
    (a.out / "scaling.md").write_text(text)
    print(text)
    print(f"wrote {a.out / 'scaling.md'}")


if __name__ == "__main__":
    main()

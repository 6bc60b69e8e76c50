"""The Ray engine of a sweep: its runs on the workers of a local Ray (``--ray``: this machine's cores and GPUs) or of
a cluster (``--ray-address``).

A worker is a Ray actor (``SweepWorker``): one process, started once, with ``num_cpus`` cores (its CPU threads,
``TISSUE_MPPI_CPU_THREADS``) and ``num_gpus`` of a card (1: a card of its own; 0.5: half of one, two workers
sharing it); Ray shows it only its own card, as ``cuda``. It runs one run at a time with ``control.sweep.
execute_run`` (the function the in-process engine calls) and keeps Warp's loaded kernels for the runs it gets;
each run builds its own scene, plant and controller (about 10-90 ms for the shipped scenes on the CPU), so that nothing
of one run reaches the next. The driver hands each idle worker the next run and takes the records as runs end
(``ray.wait``), each written to runs.jsonl at once: Ctrl-C or a lost driver loses nothing that finished.

Faults: a worker that dies (killed, out of memory, its node lost) is replaced by a new one and its run tried
again, ``MAX_ATTEMPTS`` times in all; then the run is recorded as "failed" with the reason. A run that raises is
recorded by the worker with its error ("error") and the sweep goes on.
"""

from __future__ import annotations

import collections
import math
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from control.sweep import MAX_ATTEMPTS, SweepRun, execute_run, make_record, run_device
from control.sweep_file import SweepError
from sim.interrupt import StopRequest, graceful_sigint

RAY_MISSING = 'error: --ray needs Ray, which is not installed here: pip install -e ".[ray]"'
POLL_S = 0.5  # the driver looks for Ctrl-C this often while it waits on the workers


def import_ray():
    """The ``ray`` module, or a one-line ``SweepError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SweepError(RAY_MISSING) from None
    return ray


def local_gpus() -> int:
    """The CUDA devices Warp sees here (CUDA_VISIBLE_DEVICES honoured): a local Ray's GPUs, so that they do not rest
    on Ray's own detection."""
    import warp as wp

    return wp.get_cuda_device_count() if wp.is_cuda_available() else 0


class SweepWorker:
    """A Ray actor that runs sweep runs (``run``), one at a time, in one process for its life. ``status`` answers
    while a run is going (the actor has a second thread for it): the run's key and its iteration."""

    def __init__(self, threads: int) -> None:
        os.environ["TISSUE_MPPI_CPU_THREADS"] = str(max(1, int(threads)))
        from sim.warp_setup import configure_warp

        configure_warp()
        self._current: dict | None = None

    def info(self) -> dict:
        import ray

        from control.experiment_report import code_commit

        return {"host": socket.gethostname(), "pid": os.getpid(), "gpus": [str(g) for g in ray.get_gpu_ids()],
                "threads": int(os.environ["TISSUE_MPPI_CPU_THREADS"]), "commit": code_commit()}  # fmt: skip

    def status(self) -> dict | None:
        return None if self._current is None else dict(self._current)

    def run(self, run: SweepRun, attempt: int) -> dict:
        self._current = {"key": run.key, "iteration": 0}
        progress = lambda it, err, dt: self._current.update(iteration=int(it))
        try:
            record = execute_run(run, progress=progress)
        finally:
            self._current = None
        record["attempts"] = attempt
        return record


@dataclass
class Slot:
    """A worker as the driver sees it."""

    handle: object
    created: float  # time.perf_counter() at its creation
    info: dict = field(default_factory=dict)
    start_s: float = float("nan")  # creation until it answered (process start, imports, Warp's init)
    runs: int = 0
    busy_s: float = 0.0


@dataclass
class RayEngine:
    """Runs a sweep's runs on Ray (``control.sweep.run_sweep``'s ``engine``).

    address: a cluster's address (``ray start --head`` prints it; "auto": the one this machine is part of); None
    starts a local Ray on this machine's cores and GPUs, stopped at the end. workers: how many (None: as many as the
    cluster's CPUs, or its GPUs for CUDA runs, hold at ``cpus_per_run`` / ``gpus_per_run`` each). gpus_per_run: the
    share of a card a worker of CUDA runs takes (None: 1; CPU runs take none). ``on_dispatch(run, slot)`` is called as
    each run is handed to a worker; ``stop.requested`` ends the sweep as Ctrl-C does (the runs in flight are
    dropped, their workers stopped).
    """

    address: str | None = None
    workers: int | None = None
    cpus_per_run: float = 1.0
    gpus_per_run: float | None = None
    on_dispatch: Callable[[SweepRun, Slot], None] | None = None
    stop: StopRequest | None = None
    info: dict = field(default_factory=dict)

    def __call__(self, runs: Sequence[SweepRun], on_record: Callable[[dict], None], log: Callable[[str], None]) -> dict:
        ray = import_ray()
        started_here = not ray.is_initialized()
        init_s = 0.0
        if started_here:
            import logging

            t0 = time.perf_counter()
            kw = {} if self.address else {"include_dashboard": False, "num_gpus": local_gpus()}
            ray.init(address=self.address, log_to_driver=False, logging_level=logging.WARNING, **kw)
            init_s = time.perf_counter() - t0
            log(f"Ray: {'joined ' + self.address if self.address else 'started a local Ray'} in {init_s:.1f} s")
        try:
            return self._run(ray, runs, on_record, log)
        finally:
            self.info["ray_init_s"] = init_s
            if started_here:
                t0 = time.perf_counter()
                ray.shutdown()
                self.info["ray_shutdown_s"] = time.perf_counter() - t0

    def plan(self, ray, runs: Sequence[SweepRun]) -> tuple[int, float, float]:
        """(workers, cpus per worker, gpus per worker) for ``runs`` on this cluster; SweepError where it cannot."""
        res = ray.cluster_resources()
        cuda = any(run_device(r).startswith("cuda") for r in runs)
        if any(run_device(r).startswith("cuda:") for r in runs):
            raise SweepError("run.device = 'cuda:N' under --ray: each worker sees its own card as cuda; give "
                             "--device cuda")  # fmt: skip
        gpus = (self.gpus_per_run or 1.0) if cuda else 0.0  # a CPU run takes no card
        cpus = float(self.cpus_per_run)
        if cuda and res.get("GPU", 0) < max(gpus, 1e-9):
            raise SweepError(
                f"the sweep's runs use CUDA but the Ray cluster has {res.get('GPU', 0):g} GPUs "
                f"(resources: {res.get('CPU', 0):g} CPUs); run on a GPU machine or give --device cpu"
            )
        if res.get("CPU", 0) < cpus:
            raise SweepError(f"--cpus-per-run {cpus:g}: the Ray cluster has {res.get('CPU', 0):g} CPUs")
        fits = math.floor(res.get("CPU", 0) / cpus + 1e-9) if cpus > 0 else len(runs)
        if gpus > 0:
            fits = min(fits, math.floor(res.get("GPU", 0) / gpus + 1e-9))
        n = self.workers if self.workers is not None else max(1, fits)
        return max(1, min(n, len(runs))), cpus, gpus

    def _run(self, ray, runs, on_record, log) -> dict:
        from ray.exceptions import RayError, RayTaskError

        n, cpus, gpus = self.plan(ray, runs)
        actor = ray.remote(SweepWorker)
        options = {"num_cpus": cpus, "num_gpus": gpus, "max_concurrency": 2, "max_restarts": 0}

        def start() -> Slot:
            slot = Slot(actor.options(**options).remote(threads=max(1, int(cpus))), time.perf_counter())
            refs[slot.handle.info.remote()] = ("ready", slot, None, 0, 0.0)
            return slot

        log(f"Ray: {n} workers ({cpus:g} CPU{'s' if cpus != 1 else ''}" + (f", {gpus:g} GPU" if gpus else "")
            + f" each) for {len(runs)} runs")  # fmt: skip
        pending = collections.deque((r, 1) for r in runs)
        refs: dict = {}
        slots = [start() for _ in range(n)]
        started, overhead = list(slots), []
        stop = self.stop or StopRequest()
        from control.experiment_report import code_commit

        driver_commit, warned = code_commit(), set()
        t_begin, done = time.perf_counter(), 0

        def dispatch(slot: Slot) -> None:
            if pending and not stop.requested:
                run, attempt = pending.popleft()
                refs[slot.handle.run.remote(run, attempt)] = ("run", slot, run, attempt, time.perf_counter())
                if self.on_dispatch is not None:
                    self.on_dispatch(run, slot)

        def replace(dead: Slot) -> None:
            slots.remove(dead)
            ray.kill(dead.handle, no_restart=True)
            slots.append(start())
            started.append(slots[-1])

        try:
            with graceful_sigint("Ctrl-C: stopping the sweep; finished runs are in runs.jsonl (again: at once)") as sig:
                busy = lambda: pending or any(v[0] == "run" for v in refs.values())
                while busy() and not (stop.requested or sig.requested):
                    ready, _ = ray.wait(list(refs), num_returns=1, timeout=POLL_S)
                    for ref in ready:
                        kind, slot, run, attempt, t_sent = refs.pop(ref)
                        try:
                            value = ray.get(ref)
                        except RayTaskError as e:  # the actor raised outside the run (it stays up)
                            if kind == "ready":
                                raise SweepError(f"a Ray worker could not start: {_first_line(e)}") from None
                            value = make_record(run, "error", error=_first_line(e), attempts=attempt)
                        except RayError as e:  # the worker died: a new one, and the run again (or recorded failed)
                            reason = _first_line(e)
                            replace(slot)
                            if kind == "ready":
                                log(f"a worker died while starting ({reason}); started another")
                                continue
                            if attempt >= MAX_ATTEMPTS:
                                why = f"its worker died {attempt} times; last: {reason}"
                                worker = f"{slot.info.get('host', '?')}:{slot.info.get('pid', '?')}"
                                on_record(make_record(run, "failed", error=why, attempts=attempt, worker=worker))
                                done += 1
                                log(f"[{done}/{len(runs)}] {run.label}: FAILED: {why}")
                            else:
                                log(f"{run.label}: its worker died ({reason}); trying again ({attempt + 1} of "
                                    f"{MAX_ATTEMPTS})")  # fmt: skip
                                pending.appendleft((run, attempt + 1))
                            continue
                        if kind == "ready":
                            slot.info, slot.start_s = value, time.perf_counter() - slot.created
                            if value.get("commit") != driver_commit and value.get("commit") not in warned:
                                warned.add(value.get("commit"))
                                log(
                                    f"warning: a worker on {value.get('host')} runs code of commit "
                                    f"{value.get('commit')}, this driver {driver_commit}: its runs may differ"
                                )
                        else:
                            from control.sweep import describe

                            now = time.perf_counter()
                            slot.runs, slot.busy_s = slot.runs + 1, slot.busy_s + value.get("run_s", 0.0)
                            overhead.append(now - t_sent - value.get("run_s", 0.0))
                            on_record(value)
                            done += 1
                            log(f"[{done}/{len(runs)}] {describe(run, value)}")
                        dispatch(slot)
                interrupted = stop.requested or sig.requested
        finally:
            for slot in slots:
                ray.kill(slot.handle, no_restart=True)
        elapsed = time.perf_counter() - t_begin
        self.info = {
            "engine": "ray", "address": self.address or "local", "workers": n, "cpus_per_run": cpus,
            "gpus_per_run": gpus, "workers_started": len(started),
            "worker_start_s": [s.start_s for s in started if math.isfinite(s.start_s)],
            "worker_runs": [s.runs for s in started], "worker_busy_s": [s.busy_s for s in started],
            "dispatch_overhead_s": overhead, "elapsed_s": elapsed,
            "nodes": sorted({s.info.get("host", "?") for s in started if s.info}),
        }  # fmt: skip
        if interrupted:
            raise KeyboardInterrupt
        return self.info


def _first_line(e: BaseException) -> str:
    """An exception's text in one line (Ray's carry the remote traceback: its last line says what)."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    cause = next((line for line in reversed(lines) if ":" in line and not line.startswith("File ")), "")
    text = cause or (lines[0] if lines else type(e).__name__)
    return f"{type(e).__name__}: {text}"[:400]

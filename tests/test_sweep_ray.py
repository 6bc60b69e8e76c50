"""The sweep's Ray engine (control/sweep_ray.py) on a local Ray of 2 CPUs: the same records as in this process, a
worker killed mid-run (its run tried again; three deaths: recorded failed), a run that raises, and an interrupted
sweep resumed. One Ray for the module; small patch runs (tests/test_sweep_run.py's)."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from control.sweep import execute_run, expand, record_lines, run_sweep, strip_timing
from control.sweep_file import load_sweep
from sim.interrupt import StopRequest
from tests.test_sweep_run import NO_CHECK, reference, write_sweep

ray = pytest.importorskip("ray")
from control.sweep_ray import RayEngine  # noqa: E402  (after the skip: it needs nothing of Ray to import)

LIMIT_S = 300.0  # a worker's start and a run, on a loaded 2-core machine with a cold kernel cache


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def quiet(_line: str) -> None:
    pass


def test_a_sweep_on_ray_gives_the_same_records_as_in_this_process(tmp_path):
    runs = expand(load_sweep(write_sweep(tmp_path)))
    engine = RayEngine()
    outcome = run_sweep(runs, tmp_path / "out", engine=engine, log=quiet)
    assert outcome.complete and engine.info["workers"] == 2 and engine.info["workers_started"] == 2
    assert record_lines(outcome.records) == record_lines(reference())  # to the bit, less the timing
    pids = {rec["worker"] for rec in outcome.records.values()}
    assert len(pids) == 2 and f":{os.getpid()}" not in " ".join(pids)  # both workers ran runs, none here
    assert sorted(engine.info["worker_runs"]) == sorted([sum(r["worker"] == p for r in outcome.records.values())
                                                         for p in pids])  # fmt: skip


def _kill_when_running(slot, at_iteration: int = 1) -> threading.Thread:
    """Kill ``slot``'s worker process (SIGKILL, as the OOM killer does) once its run has done ``at_iteration``."""

    def watch():
        t_end = time.monotonic() + LIMIT_S
        while time.monotonic() < t_end:
            status = ray.get(slot.handle.status.remote(), timeout=LIMIT_S)
            if status is not None and status["iteration"] >= at_iteration:
                os.kill(slot.info["pid"], signal.SIGKILL)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


LONG_SWEEP = """
scenarios = ["long.toml", "patch_1"]
seeds = [0, 1]
[set]
run.max_iterations = 3
controller.rollouts = 8
"""


def _long_sweep(tmp_path):
    """long.toml with 40 iterations (time to be killed mid-run) and 3 short runs."""
    text = LONG_SWEEP + NO_CHECK
    runs = expand(load_sweep(write_sweep(tmp_path, text)))
    return [r if r.name != "long" else _with_iterations(r, 40) for r in runs]


def _with_iterations(run, n: int):
    import dataclasses

    from control.sweep import run_key

    settings = {**run.settings, "run": {**run.settings["run"], "max_iterations": n}}
    key = run_key(run.group, run.name, run.scenario, settings, run.config, run.fine_scene, run.repeat)
    return dataclasses.replace(run, settings=settings, key=key)


def test_a_worker_killed_mid_run_is_replaced_and_its_run_tried_again(tmp_path):
    runs = _long_sweep(tmp_path)
    victim = runs[0]
    threads = []

    def on_dispatch(run, slot):
        if run.key == victim.key and not threads:  # the first attempt only
            threads.append(_kill_when_running(slot, at_iteration=2))

    engine = RayEngine(on_dispatch=on_dispatch)
    outcome = run_sweep(runs, tmp_path / "out", engine=engine, log=quiet)
    assert outcome.complete and all(rec["status"] == "ok" for rec in outcome.records.values())
    killed = outcome.records[victim.key]
    assert killed["attempts"] == 2 and killed["result"]["iterations"] >= 2
    assert engine.info["workers_started"] == 3  # 2, then one in place of the killed one
    here = {r.key: execute_run(r) for r in runs}  # the same runs in this process
    assert [strip_timing(outcome.records[r.key]) for r in runs] == [strip_timing(here[r.key]) for r in runs]


def test_a_run_whose_worker_dies_three_times_is_recorded_failed_and_the_sweep_completes(tmp_path):
    runs = _long_sweep(tmp_path)
    victim = runs[0]
    attempts = []

    def on_dispatch(run, slot):
        if run.key == victim.key:
            attempts.append(_kill_when_running(slot))

    engine = RayEngine(workers=1, on_dispatch=on_dispatch)  # one worker at a time: fewer process starts
    outcome = run_sweep(runs, tmp_path / "out", engine=engine, log=quiet)
    failed = outcome.records[victim.key]
    assert len(attempts) == 3 and failed["status"] == "failed" and failed["attempts"] == 3
    assert failed["error"].startswith("its worker died 3 times; last: ") and "result" not in failed
    assert outcome.complete and all(outcome.records[r.key]["status"] == "ok" for r in runs[1:])
    # --resume tries a failed run again (its worker died: not a result of its inputs)
    again = run_sweep(runs, tmp_path / "out", resume=True, engine=RayEngine(workers=1), log=quiet)
    assert again.taken == len(runs) - 1 and again.records[victim.key]["status"] == "ok"


def test_a_run_that_raises_on_a_worker_is_recorded_and_the_sweep_goes_on(tmp_path):
    text = 'scenarios = ["far.toml", "patch_1"]\nseeds = [0]\n[set]\nrun.max_iterations = 2\ncontroller.rollouts = 8\n'
    runs = expand(load_sweep(write_sweep(tmp_path, text + NO_CHECK)))
    outcome = run_sweep(runs, tmp_path / "out", engine=RayEngine(workers=1), log=quiet)
    far, patch = (outcome.records[r.key] for r in runs)
    assert far["status"] == "error" and "outside the tissue" in far["error"] and far["attempts"] == 1
    assert patch["status"] == "ok" and outcome.complete
    assert record_lines(outcome.records) == record_lines({r.key: execute_run(r) for r in runs})


def test_an_interrupted_sweep_keeps_its_finished_runs_and_resume_runs_the_rest(tmp_path):
    runs = expand(load_sweep(write_sweep(tmp_path)))
    stop = StopRequest()
    dispatched = []

    def on_dispatch(run, slot):  # as Ctrl-C would, once the first run has finished and the second has started
        dispatched.append(run.key)
        if len(dispatched) == 2:
            stop.requested = True

    first = run_sweep(runs, tmp_path / "out", engine=RayEngine(workers=1, on_dispatch=on_dispatch, stop=stop),
                      log=quiet)  # fmt: skip
    assert not first.complete and len(first.records) == 1  # the run in flight is dropped
    ran = []
    engine = RayEngine(workers=1, on_dispatch=lambda r, s: ran.append(r.key))
    second = run_sweep(runs, tmp_path / "out", resume=True, engine=engine, log=quiet)
    assert second.complete and second.taken == len(first.records)
    assert sorted(ran) == sorted(r.key for r in runs if r.key not in first.records)  # only the missing runs
    assert record_lines(second.records) == record_lines(reference())

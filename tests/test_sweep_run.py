"""A sweep run in this process (control/sweep.py, ``tissue-mppi sweep``): its records, summary and plots, a run that
does not depend on the runs before it, a run that raises, and Ctrl-C then ``--resume``. Small patch runs (8
rollouts, 3 iterations) keep it quick; tests/test_sweep_ray.py runs the same sweep on Ray."""

from __future__ import annotations

import functools
import json
import signal
import subprocess
import sys

from control.scenario import SCHEMA
from control.sweep import execute_run, expand, read_records, record_lines, run_sweep, strip_timing
from control.sweep_file import load_sweep
from tests.test_reliability import LIMIT_S, ROOT, assert_one_line_error, cli, in_process, wait_for

# where the runner checks a goal's reach before autonomy (run.check_reach), these runs skip it: they test the sweep's
# machinery on runs that iterate, not which goals the check accepts
NO_CHECK = "run.check_reach = false\n" if "check_reach" in SCHEMA["run"] else ""
SMALL = f"""
description = "two patch targets x two mismatches x two seeds, 3 iterations each"
scenarios = ["patch_1", "patch_3"]
seeds = [0, 1]
[set]
run.max_iterations = 3
controller.rollouts = 8
controller.horizon = 3
{NO_CHECK}
[vary]
predictor.stiffness_scale = [0.7, 1.0]
"""
FAR = """
scene = "patch"
[[grippers]]
point = [0.05, 0.0, 0.0]
[[targets]]
point = [0.5, 0.0, 0.0]
goal_offset_mm = [-5.0, 0.0, 0.0]
"""
LONG = """
scene = "patch"
[[grippers]]
point = [0.05, 0.0, 0.0]
[[targets]]
point = [0.04, 0.0, 0.0]
goal_offset_mm = [-40.0, 0.0, 0.0]
[controller]
rollouts = 8
horizon = 2
[run]
max_iterations = 40
""" + NO_CHECK.removeprefix("run.")


def write_sweep(folder, text: str = SMALL, name: str = "small.toml"):
    """A sweep file (and the scenarios FAR, LONG beside it, for sweeps that name them)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "far.toml").write_text(FAR)
    (folder / "long.toml").write_text(LONG)
    path = folder / name
    path.write_text(text)
    return path


@functools.cache
def reference(text: str = SMALL) -> dict[str, dict]:
    """The records of the sweep ``text``, each run in this process in the sweep's order (by key)."""
    import tempfile
    from pathlib import Path

    folder = Path(tempfile.mkdtemp(prefix="sweep-ref-"))
    runs = expand(load_sweep(write_sweep(folder, text)))
    return run_sweep(runs, folder / "out", log=lambda s: None).records


def test_a_sweep_writes_a_record_per_run_its_summary_by_each_varied_setting_and_its_plots(tmp_path, capsys):
    path = write_sweep(tmp_path)
    out = tmp_path / "out"
    p = in_process(capsys, "sweep", str(path), "--out-dir", str(out))
    assert p.returncode == 0, p.stderr
    records = read_records(out)
    runs = expand(load_sweep(path))
    assert [r["key"] for r in records] == [r.key for r in runs] and all(r["status"] == "ok" for r in records)
    rec = records[0]
    assert rec["params"] == {"predictor.stiffness_scale": 0.7} and rec["result"]["iterations"] == 3
    assert (
        rec["result"]["stiffness_scale"] == 0.7 and rec["result"]["rollouts"] == 8 and "gripper_mm" not in rec["result"]
    )
    text = (out / "summary.md").read_text()
    assert text.startswith("# Sweep: small") and "Engine: in process" in text and "Load" not in text.split("\n")[0]
    table = text.split("## By predictor.stiffness_scale")[1].split("##")[0]
    assert "| 0.7 | 4 |" in table and "| 1 | 4 |" in table  # each value's 4 runs (2 targets x 2 seeds)
    assert "## By scenario" in text and "| patch_3 | 4 |" in text
    assert (out / "by_predictor.stiffness_scale.png").stat().st_size > 5000
    assert "By predictor.stiffness_scale" in p.stdout  # the same tables in the terminal
    assert json.loads((out / "engine.json").read_text())["runs_this_call"] == 8


def test_a_run_does_not_depend_on_the_runs_before_it_in_the_same_process(tmp_path):
    """Each run again, in the reverse order (so after other runs than the first time), in this process that has
    run others already: the same records to the bit (less the timing)."""
    ref = reference()
    runs = expand(load_sweep(write_sweep(tmp_path)))
    again = {r.key: execute_run(r) for r in reversed(runs)}
    assert [strip_timing(again[k]) for k in ref] == [strip_timing(v) for v in ref.values()]


def test_a_run_that_raises_is_recorded_with_its_error_and_the_sweep_goes_on(tmp_path, capsys):
    path = write_sweep(tmp_path, 'scenarios = ["far.toml", "patch_1"]\nseeds = [0]\n[set]\nrun.max_iterations = 2\n'
                       f"controller.rollouts = 8\n{NO_CHECK}")  # fmt: skip
    p = in_process(capsys, "sweep", str(path), "--out-dir", str(tmp_path / "out"), "--quiet")
    assert p.returncode == 0, p.stderr
    far, patch = read_records(tmp_path / "out")
    assert far["status"] == "error" and "result" not in far
    assert far["error"].startswith("ScenarioError: targets: target point 0") and "outside the tissue" in far["error"]
    assert patch["status"] == "ok" and patch["result"]["iterations"] == 2
    assert "2 runs (1 ok, 1 raised, 0 failed" in p.stdout
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "## Runs that raised or whose worker died" in summary and "far seed 0: **error**" in summary


LONGER = SMALL.replace("seeds = [0, 1]", "seeds = [0, 1, 2, 3]")  # 16 runs: time to interrupt between two


def test_ctrl_c_keeps_the_finished_runs_and_resume_runs_only_the_missing_ones(tmp_path):
    path = write_sweep(tmp_path, LONGER)
    out = tmp_path / "out"
    jsonl = out / "runs.jsonl"
    args = ["sweep", str(path), "--out-dir", str(out)]
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        wait_for(lambda: jsonl.exists() and jsonl.read_text().count("\n") >= 1, "the first run in runs.jsonl", proc)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=LIMIT_S)
    finally:
        proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr and stdout.splitlines()[-1].startswith("interrupted (Ctrl-C) after ")
    kept = read_records(out)
    assert 1 <= len(kept) < 16
    assert "INCOMPLETE" in (out / "summary.md").read_text().splitlines()[0]
    assert_one_line_error(cli(*args), "--resume")  # the same command again is refused: nothing lost
    p = cli(*args, "--resume")
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"resuming: {len(kept)} of 16 runs taken" in p.stdout and f"{len(kept)} taken from runs.jsonl" in p.stdout
    records = read_records(out)
    assert len(records) == 16 and records[: len(kept)] == kept  # the kept ones untouched, each run once
    assert json.loads((out / "engine.json").read_text())["runs_this_call"] == 16 - len(kept)
    ref = reference(LONGER)
    assert record_lines({r["key"]: r for r in records}) == record_lines(ref)
    assert "INCOMPLETE" not in (out / "summary.md").read_text()


def test_the_shipped_sweep_names_its_scenarios_and_the_protocol_runs_through_the_command(tmp_path, capsys):
    """A shipped sweep by name, with --set over its fixed settings: 2 of paper_protocol's patch runs."""
    p = in_process(capsys, "sweep", "paper_protocol", "--dry-run", "--set", "run.max_iterations=1")
    assert p.returncode == 0 and "85 runs in 6 groups; varied: controller.rollouts; devices: cpu" in p.stdout


def test_the_reach_check_and_grasp_selection_do_not_depend_on_the_runs_before_them(tmp_path):
    """A run with the runner's checks on (the reach check where the runner has one) and a patch run whose grasp is
    selected ("auto"), each run after the other in both orders in this process: the same records."""
    auto = FAR.replace("[0.05, 0.0, 0.0]", '"auto"').replace("[0.5, 0.0, 0.0]", "[0.04, 0.0, 0.0]")
    (tmp_path / "auto.toml").write_text(auto)  # patch_1's target, its grasp selected
    text = 'scenarios = ["patch_2", "auto.toml"]\nseeds = [0]\n[set]\nrun.max_iterations = 2\ncontroller.rollouts = 8\n'
    a, b = expand(load_sweep(write_sweep(tmp_path, text)))
    first = [strip_timing(execute_run(r)) for r in (a, b)]
    second = [strip_timing(execute_run(r)) for r in (b, a)][::-1]
    assert all(r["status"] == "ok" for r in first), [r.get("error") for r in first]
    assert first[1]["result"]["grasp"]["selected_mm"]  # the grasp was selected
    assert first == second

"""The experiment report: tables and figures from run results (no simulation here)."""

from __future__ import annotations

import re

import control.experiment as experiment
from control.experiment import Protocol, run_protocol
from control.experiment_report import write_report
from control.runner import RunResult


def _result(name: str, seed: int, success: bool, iterations: int, variant: str = "improved") -> RunResult:
    err = [[12.0]] + [[12.0 * 0.7 ** (k + 1)] for k in range(iterations)]
    return RunResult(
        scenario=f"/x/{name}.toml", success=success, message="", iterations=iterations, final_error_mm=err[-1],
        initial_error_mm=err[0], wall_time_s=0.5 * iterations, setup_time_s=1.0, time_per_iteration_s=0.5,
        peak_strain=0.3, strain_limit=0.5, peak_gripper_force_n=0.4, force_limit_n=5.0, error_mm=err,
        gripper_mm=[[[50.0, 0.0, 0.0]]] * (iterations + 1), strain=[0.1] * (iterations + 1),
        iteration_s=[0.5] * iterations, rollouts=32, horizon=6, device="cpu", seed=seed, variant=variant,
        stiffness_scale=0.7, tolerance_mm=2.5, config={"rollouts": 32, "horizon": 6, "temperature": 10.0},
    )  # fmt: skip


def test_report_has_tables_machine_and_figures(tmp_path):
    results = {
        "patch": [_result(f"patch_{i}", s, True, 8) for i in range(1, 5) for s in range(2)],
        "patch_plain": [_result(f"patch_{i}", 0, i != 4, 30 if i != 4 else 100, "plain") for i in range(1, 5)],
        "sweep_16": [_result("patch_1", 0, True, 12)],
        "liver": [_result(f"liver_{i}", 0, True, 40) for i in range(1, 5)],
        "triangulation": [_result("triangulation", 0, False, 150)],
    }
    p = Protocol(repeats=2, plain_repeats=1, rollout_sweep=[16], sweep_repeats=1)
    report = write_report(results, p, tmp_path, elapsed_s=60.0, load=(1.0, 2.0))
    text = report.read_text()
    assert "CPU (" in text and "Load average" in text
    # the code that ran: this checkout's commit (a hex hash, "+changes" where tracked files differ from it; "unknown"
    # outside a git checkout)
    assert re.search(r"Code: commit ([0-9a-f]{7,}(\+changes)?|unknown)\. ", text), text[:400]
    assert "| **all 8** | 8/8 (100%)" in text
    assert "| plain | 3/4 (75%)" in text
    assert "| 300 (paper, GPU) | 93% | 72 | 0.59 |" in text
    assert "| triangulation | 0 | 12.0 |" in text and "| NO |" in text
    for png in ("patch_errors.png", "patch_plain_errors.png", "liver_errors.png", "triangulation_errors.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert (tmp_path / "runs.json").exists()


def test_protocol_runs_what_it_is_asked_and_passes_the_config_to_every_run(monkeypatch):
    """--no-liver skips the liver's plain runs too; --config reaches every run (no simulation: runs recorded)."""
    calls = []
    monkeypatch.setattr(experiment, "_run", lambda name, log, config=None, **over: calls.append((name, config, over)))
    cfg = {"substeps": 1}
    out = run_protocol(Protocol(repeats=1, plain_repeats=1, rollout_sweep=[300], sweep_repeats=1, liver=False,
                                config=cfg), log=lambda s: None)  # fmt: skip
    assert set(out) == {"patch", "patch_plain", "sweep_300", "triangulation"}
    assert not any(name.startswith("liver") for name, _, _ in calls)
    assert len(calls) == 4 + 4 + 4 + 1 and all(config == cfg for _, config, _ in calls)
    calls.clear()
    out = run_protocol(Protocol(repeats=1, plain_repeats=0, rollout_sweep=[], sweep_repeats=0, triangulation=False),
                       log=lambda s: None)  # fmt: skip
    assert len(out["liver"]) == 4 and len(out["liver_plain"]) == 4
    assert [over.get("variant") for name, _, over in calls if name.startswith("liver")] == [None] * 4 + ["plain"] * 4


def test_liver_runs_on_the_fine_mesh_on_cuda_with_their_seeds(monkeypatch):
    """The fine liver is the CUDA default: on CUDA the liver scenarios and the triangulation run on liver-fine /
    triangulation-fine (the patch stays), each with --liver-repeats seeds; on the CPU on the coarse liver."""
    calls = []
    monkeypatch.setattr(experiment, "_run", lambda name, log, config=None, **over: calls.append((name, over)))
    for device, liver, tri in (("cuda", "liver-fine", "triangulation-fine"), ("cpu", "liver", "triangulation")):
        calls.clear()
        run_protocol(Protocol(repeats=1, plain_repeats=0, rollout_sweep=[], sweep_repeats=0, liver_plain=False,
                              liver_repeats=5, device=device), log=lambda s: None)  # fmt: skip
        scenes = {name: over["scene_variant"] for name, over in calls if "scene_variant" in over}
        assert scenes["liver_1"]("liver") == liver and scenes["triangulation"]("triangulation") == tri
        assert sorted(over["seed"] for name, over in calls if name == "liver_3") == [0, 1, 2, 3, 4]
        assert sum(name == "triangulation" for name, _ in calls) == 5
        assert not any("scene_variant" in over for name, over in calls if name.startswith("patch"))

"""The user study's bookkeeping (control/user_study.py) on made-up records: no simulation."""

from __future__ import annotations

from control.user_study import summarize


def _record(task: str, group: str, success: bool, refused: str = "", iterations: int = 6) -> dict:
    result = {"success": success, "refused": refused, "iterations": iterations, "peak_strain": 0.15,
              "peak_jaw_strain": 0.12, "peak_gripper_force_n": 1.5, "message": "", "grasp": None}  # fmt: skip
    return {"status": "ok", "group": group, "params": {"task": task}, "result": result}


def test_the_oracle_counts_every_task_another_strategy_solves_even_without_runs_of_its_own():
    records = [
        _record("a", "preselected", False), _record("a", "project", True, iterations=5),  # oracle skipped: solved
        _record("b", "preselected", False), _record("b", "project", False, refused="out of reach"),
        _record("b", "oracle", False), _record("b", "oracle", True, iterations=9), _record("b", "oracle", False),
        _record("c", "preselected", False), _record("c", "project", False), _record("c", "oracle", False),
    ]  # fmt: skip
    summary = summarize(records)
    tasks, totals = summary["tasks"], summary["totals"]
    assert tasks["a"]["oracle"]["solved"] and tasks["a"]["oracle"]["from"] == "project"
    assert tasks["a"]["oracle"]["runs"] == 0
    b = tasks["b"]["oracle"]
    assert b["solved"] and b["iterations"] == 9 and b["runs"] == 3
    assert not tasks["c"]["oracle"]["solved"]
    assert totals["oracle"]["tasks"] == 3 and totals["oracle"]["solved"] == 2
    assert totals["project"]["solved"] == 1 and totals["project"]["refused"] == 1
    assert totals["preselected"]["solved"] == 0
    assert totals["oracle_solved_project_not"] == 1 and totals["project_ran_and_failed"] == 1


def test_a_project_made_again_keeps_the_earlier_successes_as_oracle_runs():
    from bench.merge_user_study import merged_records

    base = [
        _record("a", "preselected", False), _record("a", "project", True, iterations=5),  # its oracle was skipped
        _record("b", "preselected", False), _record("b", "project", False, refused="out of reach"),
        _record("b", "oracle", False),
    ]  # fmt: skip
    again = [_record("a", "project", False, refused="out of reach"), _record("b", "project", True, iterations=7)]
    summary = summarize(merged_records(base, again))
    tasks, totals = summary["tasks"], summary["totals"]
    assert tasks["a"]["project"]["refused"] and tasks["a"]["oracle"]["solved"]  # the earlier choice reached it
    assert tasks["a"]["oracle"]["runs"] == 1 and tasks["a"]["oracle"]["select_s"] is None
    assert tasks["b"]["project"]["solved"] and tasks["b"]["oracle"]["solved"] and tasks["b"]["oracle"]["runs"] == 1
    assert totals["project"]["solved"] == 1 and totals["oracle"]["solved"] == 2
    assert [r["group"] for r in base] == ["preselected", "project", "preselected", "project", "oracle"]  # untouched

"""A user-like task study's report with the project's runs made again at a later commit.

The preselected grasp's and the oracle's runs do not use the reach check or the grasp choice (each runs a given grasp
closed loop, ``run.check_reach = false``), so a change to the choice or the check needs only the project's runs made
again (``tissue-mppi tasks --study --strategies project``). This report takes the preselected and oracle runs of
``BASE`` and the project's runs of ``PROJECT``; the earlier project runs of ``BASE`` that reached their goal count as
oracle runs (a grasp run closed loop that reached it; the oracle's runs of a task stopped at its first success, so
they may be the only evidence that the task can be solved)::

    python -m bench.merge_user_study study-old/runs.jsonl study-project/runs.jsonl --title "20 near tasks" \\
        --out report.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

from control.user_study import report_table, summarize, task_lines
from sim.files import read_jsonl


def merged_records(base: list[dict], project: list[dict]) -> list[dict]:
    """``base``'s preselected and oracle records, its project records that reached the goal relabelled as oracle
    runs (without their choice time), and ``project``'s project records."""
    out = []
    for r in base:
        if r["group"] == "project":
            res = r.get("result") or {}
            if not res.get("success") or res.get("refused"):
                continue
            grasp = {k: v for k, v in (res.get("grasp") or {}).items() if k != "select_s"}
            r = {**r, "group": "oracle", "params": {**r["params"], "grasp": "earlier project choice"},
                 "result": {**res, "grasp": grasp}}  # fmt: skip
        out.append(r)
    return out + [r for r in project if r["group"] == "project"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", type=Path, help="runs.jsonl(.gz) of the whole study (preselected, project, oracle)")
    p.add_argument("project", type=Path, help="runs.jsonl(.gz) of the project's runs made again")
    p.add_argument("--title", required=True)
    p.add_argument("--out", type=Path, help="write the report here (default: print it)")
    a = p.parse_args()
    summary = summarize(merged_records(read_jsonl(a.base), read_jsonl(a.project)))
    text = report_table(summary, a.title) + "\n\n" + task_lines(summary) + "\n"
    if a.out:
        a.out.write_text(text)
    else:
        print(text)


if __name__ == "__main__":
    main()

"""The user-like task study: user-like tasks (``control.user_tasks``) under three grasp strategies, each task's runs
closed loop through the sweep machinery (``control.sweep``: runs.jsonl, ``--resume``, in process or on Ray).

* ``preselected``: the scene's own grasp, run without the reach check (what autonomy does with it);
* ``project``: ``point = "auto"``: grasp selection (``control.grasp``, with a second gripper where one cannot reach)
  and the reach check (``control.reach_check``): a task with no grasp predicted to reach is refused before autonomy,
  with the reason;
* ``oracle``: a dense search of grasps, each run closed loop without the reach check: ``ORACLE_SINGLES`` single
  grasps (a farthest-point sample of the reachable surface within ``ORACLE_RADIUS`` of the target, and a few beyond)
  and ``ORACLE_PAIRS`` pairs of them; the preselected grasp's run and the project's choice count among them (so that
  the oracle solves every task either solves). A task counts as solved by the oracle if any of its runs reaches the
  goal.

``study_runs`` lists the runs; ``summarize`` turns the records into per-task outcomes and the report's table.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.grasp_candidates import candidate_points
from control.sweep import SweepRun, describe, execute_run, run_each, run_key
from control.user_tasks import user_tasks, with_grasp
from sim.scenes import make_scene

STRATEGIES = ("preselected", "project", "oracle")
ORACLE_SINGLES = 16
ORACLE_PAIRS = 6
ORACLE_RADIUS = 0.06  # m
LIVER_SAFETY = {"strain_limit": 0.2, "force_limit_n": 8.0}  # the shipped liver scenarios' limits
MAX_ITERATIONS = 60  # per run: a user-like task reached in the study takes 5 to 30 (the runner's default is 200)
PATIENCE = 15  # a run whose error has not come 0.5 mm closer in this many iterations ends (run.patience)


def fine_name(scene: str) -> str:
    """The fine mesh's scene name (``liver`` -> ``liver-fine``)."""
    return {"liver": "liver-fine", "triangulation": "triangulation-fine"}.get(scene, scene)


def task_safety(scene: str) -> dict:
    """The safety section a task on ``scene`` carries: the shipped liver scenarios' limits on a liver."""
    return {"safety": dict(LIVER_SAFETY)} if "liver" in scene or "triangulation" in scene else {}


def oracle_grasps(scene_name: str, target: np.ndarray, singles: int = ORACLE_SINGLES,
                  pairs: int = ORACLE_PAIRS) -> list[np.ndarray]:  # fmt: skip
    """The oracle's grasp sets for a target at rest point ``target`` (3,) m: ``singles`` single grasps (three
    quarters within ``ORACLE_RADIUS`` of the target; nearest the target first) and ``pairs`` pairs of the singles
    nearest the target (each (G, 3) m). The preselected grasp's and the project's runs count too (``summarize``)."""
    sc = make_scene(scene_name)
    t = np.asarray(target, float).reshape(1, 3)
    near = candidate_points(sc, singles - 3 * singles // 4, t, None, 3 * singles // 4, ORACLE_RADIUS)
    order = near[np.argsort(np.linalg.norm(near - t, axis=1), kind="stable")]  # nearest the target first
    sets = [p[None] for p in order]
    gap = 2.0 * sc.grasp_radius
    made = 0
    for i in range(len(order)):
        for j in range(i + 1, len(order)):
            if made < pairs and gap < np.linalg.norm(order[i] - order[j]) <= ORACLE_RADIUS:
                sets.append(np.stack([order[i], order[j]]))
                made += 1
    return sets


def study_runs(scene: str, count: int, seed: int, distribution: str = "up60",
               strategies: tuple[str, ...] = STRATEGIES, device: str = "cpu", fine: bool = False,
               singles: int = ORACLE_SINGLES, pairs: int = ORACLE_PAIRS) -> list[SweepRun]:  # fmt: skip
    """The runs of a study: ``count`` tasks of ``distribution`` drawn with ``seed`` on ``scene`` (the fine mesh
    with ``fine``), under ``strategies``, on ``device``. Group = strategy; a run's params name its task (and the
    oracle's grasp set)."""
    bad = [s for s in strategies if s not in STRATEGIES]
    if bad:
        raise ValueError(f"strategy {bad[0]!r} is not one of {', '.join(STRATEGIES)}")
    name = fine_name(scene) if fine else scene
    sc = make_scene(name)
    runs: list[SweepRun] = []
    for k, task in enumerate(user_tasks(name, count, seed, distribution, device)):
        task = {**task, **task_safety(name)}
        label = f"{distribution}-s{seed}-t{k:03d}"
        run = {"device": device, "max_iterations": MAX_ITERATIONS, "patience": PATIENCE}
        base = {"run": run}
        cases: list[tuple[str, dict, dict, dict]] = []
        if "preselected" in strategies:
            cases.append(("preselected", task, {"run": {**run, "check_reach": False}}, {}))
        if "project" in strategies:
            cases.append(("project", with_grasp(task, "auto"), base, {}))
        if "oracle" in strategies:
            target = sc.surface_vertices[task["targets"][0]["vertex"]]
            for j, pts in enumerate(oracle_grasps(name, target, singles, pairs)):
                cases.append(("oracle", with_grasp(task, pts), {"run": {**run, "check_reach": False}}, {"grasp": j}))
        for group, table, settings, extra in cases:
            params = {"task": label, **extra}
            key = run_key(group, label, table, settings, {}, False, 0)
            runs.append(SweepRun(group, label, label, table, settings, params, 0, 0, False, {}, key))
    return runs


def summarize(records: list[dict]) -> dict:
    """Per task and strategy the outcome (solved, refused, iterations, strain, jaw strain, force, choice time), and
    the totals per strategy."""
    tasks: dict[str, dict] = {}
    for r in records:
        if r.get("status") != "ok":
            continue
        res, label, group = r["result"], r["params"]["task"], r["group"]
        entry = tasks.setdefault(label, {})
        outcome = {"solved": bool(res["success"]) and not res.get("refused"), "refused": res.get("refused", ""),
                   "iterations": res["iterations"], "strain": res["peak_strain"],
                   "jaw": res.get("peak_jaw_strain", 0.0), "force": res["peak_gripper_force_n"],
                   "select_s": (res.get("grasp") or {}).get("select_s"), "message": res["message"],
                   "grippers": (res.get("grasp") or {}).get("grippers")}  # fmt: skip
        if group == "oracle":
            best = entry.get("oracle")
            runs = (best or {}).get("runs", 0) + 1
            if best is None or (
                outcome["solved"] and (not best["solved"] or outcome["iterations"] < best["iterations"])
            ):
                best = outcome
            entry["oracle"] = {**best, "runs": runs}
        else:
            entry[group] = outcome
    for entry in tasks.values():  # the oracle's search includes the preselected grasp and the project's choice (its
        for other in ("preselected", "project"):  # own runs stop at a task's first success, so it may have none)
            if entry.get(other, {}).get("solved") and not entry.get("oracle", {}).get("solved"):
                entry["oracle"] = {
                    **entry[other],
                    "select_s": None,
                    "runs": entry.get("oracle", {}).get("runs", 0),
                    "from": other,
                }
    totals = {}
    for s in STRATEGIES:
        rows = [t[s] for t in tasks.values() if s in t]
        solved = [o for o in rows if o["solved"]]
        totals[s] = {
            "tasks": len(rows), "solved": len(solved), "refused": sum(bool(o["refused"]) for o in rows),
            "iterations": float(np.median([o["iterations"] for o in solved])) if solved else float("nan"),
            "strain": float(np.median([o["strain"] for o in solved])) if solved else float("nan"),
            "jaw": float(np.median([o["jaw"] for o in solved])) if solved else float("nan"),
            "force": float(np.median([o["force"] for o in solved])) if solved else float("nan"),
            "select_s": float(np.median([o["select_s"] for o in rows if o["select_s"] is not None]))
            if any(o["select_s"] is not None for o in rows) else float("nan"),
        }  # fmt: skip
    project = [t for t in tasks.values() if "project" in t]
    totals["project_ran_and_failed"] = sum(not t["project"]["solved"] and not t["project"]["refused"] for t in project)
    both = [t for t in tasks.values() if "project" in t and "oracle" in t]
    totals["oracle_solved_project_not"] = sum(t["oracle"]["solved"] and not t["project"]["solved"] for t in both)
    return {"tasks": tasks, "totals": totals}


def report_table(summary: dict, title: str) -> str:
    """A Markdown section: one row per strategy."""
    t = summary["totals"]
    lines = [f"### {title}", "", "| grasp | tasks | reached | refused before autonomy | median iterations (reached) | "
             "median tissue / jaw strain | median force N | median time to choose s |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    names = {"preselected": "the scene's preselected grasp", "project": "the project's choice (`point = \"auto\"`)",
             "oracle": "oracle (a dense search, each run closed loop)"}  # fmt: skip
    for s in STRATEGIES:
        v = t.get(s)
        if not v or not v["tasks"]:
            continue
        lines.append(f"| {names[s]} | {v['tasks']} | {v['solved']} | {v['refused'] if s == 'project' else '-'} | "
                     f"{v['iterations']:.0f} | {v['strain']:.3f} / {v['jaw']:.3f} | {v['force']:.2f} | "
                     f"{v['select_s']:.1f} |".replace("nan", "-"))  # fmt: skip
    o, p = t.get("oracle", {}).get("solved", 0), t.get("project", {}).get("solved", 0)
    lines += ["", f"The project solves {p} of the {o} tasks the oracle solves"
              + (f" ({100.0 * p / o:.0f} %)" if o else "") + f"; {t.get('project_ran_and_failed', 0)} tasks it "
              "accepted ran and did not reach the goal (every other unsolved task was refused before "
              "autonomy)."]  # fmt: skip
    return "\n".join(lines)


def task_lines(summary: dict) -> str:
    """A Markdown table: one row per task, each strategy's outcome."""
    lines = ["| task | preselected | project | oracle |", "|---|---|---|---|"]

    def cell(o: dict | None) -> str:
        if o is None:
            return "-"
        if o["refused"]:
            return "refused: " + o["refused"].split(": ", 1)[-1].split(" with the targets")[0]
        what = f"reached in {o['iterations']}" if o["solved"] else "not reached"
        g = f", {o['grippers']} grippers" if o.get("grippers") == 2 else ""
        return f"{what} (strain {o['strain']:.3f}, jaw {o['jaw']:.3f}, {o['force']:.1f} N{g})"

    for label, entry in sorted(summary["tasks"].items()):
        lines.append(f"| {label} | {cell(entry.get('preselected'))} | {cell(entry.get('project'))} | "
                     f"{cell(entry.get('oracle'))} |")  # fmt: skip
    return "\n".join(lines)


def _task_records(runs: list[SweepRun]) -> list[dict]:
    """Every record of one task's runs in order, its oracle's ending once a run reaches the goal (the preselected
    grasp's and the project's count; a worker process's job: ``StudyPool``)."""
    out, solved = [], False
    for r in runs:
        if r.group == "oracle" and solved:
            continue
        record = execute_run(r)
        if record is None:
            continue
        out.append(record)
        res = record.get("result") or {}
        solved |= bool(res.get("success")) and not res.get("refused")  # any strategy's success is the oracle's
    return out


@dataclass
class StudyPool:
    """A study's engine (``control.sweep.run_sweep``'s) with ``workers`` processes of this machine, each running
    whole tasks (``_task_records``): on one GPU, processes that share the card overlap one another's host work."""

    workers: int = 2
    deadline_s: float | None = None  # after this many seconds the tasks still running are stopped (not recorded)

    def __call__(self, runs: list[SweepRun], on_record, log) -> dict:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        by_task: dict[str, list[SweepRun]] = {}
        for r in runs:
            by_task.setdefault(r.params["task"], []).append(r)
        done = 0
        ctx = multiprocessing.get_context("spawn")  # no forked Warp or CUDA state
        pool = ProcessPoolExecutor(self.workers, mp_context=ctx)
        import time
        from concurrent.futures import TimeoutError as FuturesTimeout

        t_end = None if self.deadline_s is None else time.monotonic() + self.deadline_s
        try:
            futures = {pool.submit(_task_records, rs): label for label, rs in by_task.items()}
            try:
                for f in as_completed(futures, timeout=None if t_end is None else max(0.0, t_end - time.monotonic())):
                    for record in f.result():
                        on_record(record)
                        done += 1
                    log(f"[{done}/{len(runs)}] task {futures[f]} done")
            except FuturesTimeout:
                log(f"deadline ({self.deadline_s:g} s): the tasks still running are stopped, not recorded")
                raise KeyboardInterrupt from None
        except KeyboardInterrupt:  # Ctrl-C, a timeout's SIGINT or the deadline: the finished tasks are recorded
            for p in list(getattr(pool, "_processes", {}).values()):
                p.terminate()
            raise
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
        return {"engine": f"{self.workers} processes (an oracle's task ends at its first success)",
                "workers": self.workers}  # fmt: skip


def run_study_in_process(runs: list[SweepRun], on_record, log) -> dict:
    """``control.sweep.run_in_process`` for a study: once a run of a task reaches its goal (any strategy's), the task's
    remaining oracle runs are skipped (the oracle's verdict is made; the report counts the runs made)."""
    solved: set[str] = set()

    def execute(r: SweepRun, stop):
        if r.group == "oracle" and r.params["task"] in solved:
            return None
        return execute_run(r, should_stop=lambda: stop.requested)

    for i, (run, record, _) in enumerate(run_each(runs, execute), 1):
        if record is None:
            continue
        on_record(record)
        res = record.get("result") or {}
        if res.get("success") and not res.get("refused"):  # any strategy's success is the oracle's
            solved.add(run.params["task"])
        log(f"[{i}/{len(runs)}] {describe(run, record)}")
    return {"engine": "in process (an oracle's task ends at its first success)", "workers": 1}

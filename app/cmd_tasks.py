"""``tissue-mppi tasks``: user-like tasks for a scene (random targets and goals as a user of the app sets them), written
as scenario files, or run as a study of grasp strategies (the scene's grasp, the project's choice, an oracle)."""

from __future__ import annotations

from pathlib import Path


def tasks_cmd(
    scene: str = "liver",
    count: int = 20,
    seed: int = 0,
    distribution: str = "up60",
    out_dir: Path | None = None,
    study: bool = False,
    strategies: tuple[str, ...] = ("preselected", "project", "oracle"),
    device: str = "cpu",
    fine: bool = False,
    oracle_singles: int = 16,
    oracle_pairs: int = 6,
    resume: bool = False,
    processes: int = 1,
    deadline_s: float | None = None,
    ray: bool = False,
    workers: int | None = None,
    gpus_per_run: float | None = None,
    quiet: bool = False,
) -> int:
    """Draw COUNT user-like tasks on SCENE with SEED from DISTRIBUTION and write each as a scenario file in OUT_DIR
    (run any of them with `tissue-mppi run FILE`), or with --study run them under each grasp strategy and write
    OUT_DIR/runs.jsonl and OUT_DIR/report.md (control/user_study.py; docs/user_tasks.md describes both).

    Args:
        scene: a shipped scene (liver, patch, triangulation; --fine for the fine liver).
        count: how many tasks.
        seed: the draw's seed.
        distribution: up60 (goals 15-35 mm away within 60 degrees of straight up), above (15-35 mm in any direction,
            the goal above the support) or near (as up60, 5-15 mm away).
        out_dir: where the files go (default results/user_tasks/SCENE-DISTRIBUTION-sSEED).
        study: run the tasks under --strategies instead of writing them.
        strategies: preselected (the scene's grasp, no reach check), project (point = "auto" with the reach
            check: refused before autonomy where no grasp is predicted to reach), oracle (a dense search of
            grasps, each run closed loop).
        device: cpu or cuda.
        fine: the fine mesh of the scene (liver-fine).
        oracle_singles: single grasps the oracle runs per task.
        oracle_pairs: pairs of grippers the oracle runs per task.
        resume: continue in OUT_DIR: runs already in its runs.jsonl are not run again.
        processes: worker processes of this machine, each running whole tasks (on a GPU they share the card).
        deadline_s: with --processes: after this many seconds the tasks still running are stopped (the report holds
            the finished ones; --resume runs the rest).
        ray: run on a local Ray (control/sweep_ray.py), --workers of them.
        workers: Ray workers (default: as the machine's cores or GPUs hold).
        gpus_per_run: share of a GPU per Ray worker for CUDA runs (0.125: eight workers per card).
        quiet: no line per run.
    """
    from control import user_study
    from control.user_tasks import DISTRIBUTIONS, to_toml, user_tasks
    from sim.files import atomic_write

    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"--distribution {distribution!r} is not one of {', '.join(DISTRIBUTIONS)}")
    bad = [s for s in strategies if s not in user_study.STRATEGIES]
    if bad:
        raise ValueError(f"--strategies: {bad[0]!r} is not one of {', '.join(user_study.STRATEGIES)}")
    out = out_dir or Path("results/user_tasks") / f"{scene}{'-fine' if fine else ''}-{distribution}-s{seed}"
    if not study:
        out.mkdir(parents=True, exist_ok=True)
        name = user_study.fine_name(scene) if fine else scene
        for k, task in enumerate(user_tasks(name, count, seed, distribution, device)):
            atomic_write(out / f"task_{k:03d}.toml", to_toml({**task, **user_study.task_safety(name)}))
            if not quiet:
                print(f"{out / f'task_{k:03d}.toml'}: {task['description']}")
        return 0
    from control.experiment_report import code_commit, machine_description
    from control.sweep import read_records, run_sweep

    runs = user_study.study_runs(scene, count, seed, distribution, tuple(strategies), device, fine, oracle_singles,
                                 oracle_pairs)  # fmt: skip
    engine = user_study.run_study_in_process
    if processes > 1:
        engine = user_study.StudyPool(processes, deadline_s)
    if ray:
        from control.sweep_ray import RayEngine

        engine = RayEngine(workers=workers, gpus_per_run=gpus_per_run)
    log = (lambda line: None) if quiet else print
    outcome = run_sweep(runs, out, resume=resume, engine=engine, log=log)
    summary = user_study.summarize(read_records(out))
    title = (f"{count} {distribution} tasks on {user_study.fine_name(scene) if fine else scene}, seed {seed} "
             f"({device}; {machine_description(device)}; commit {code_commit()})")  # fmt: skip
    text = user_study.report_table(summary, title) + "\n\n" + user_study.task_lines(summary) + "\n"
    atomic_write(out / "report.md", text)
    print(text)
    return 0 if outcome.complete else 130

"""The experiment's Markdown report (``write_report``) beside the paper's numbers, its error plots, and the machine,
commit and load lines that every experiment report carries (``machine_description``, ``code_commit``, ``load_note``)."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np
import warp as wp

from control.protocol import PAPER, PATCH, Protocol
from control.runner import RunResult
from sim.files import atomic_write, save_figure, write_json


def machine_description(device: str) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = wp.get_device(device)
    name = dev.name if dev.is_cuda else f"CPU ({os.cpu_count()} cores: {cpu})"
    return f"{name}; Python {platform.python_version()}, warp-lang {wp.config.version}, {platform.system()}"


def code_commit() -> str:
    """The short commit of this checkout (with "+changes" if its tracked code differs from it: Python files and
    TOML, so that one experiment part's fresh JSON does not mark the next part's code as changed), or "unknown" where
    git or the repository is missing (an installed package)."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        run = lambda *args: subprocess.run(["git", *args], capture_output=True, text=True, cwd=here, timeout=10)
        head = run("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return "unknown"
        dirty = run("status", "--porcelain", "--untracked-files=no", "--", "*.py", "*.toml").stdout.strip()
        return head.stdout.strip() + ("+changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def load_note() -> str:
    """The machine's load when a run ends (Linux load averages), for a report to say how shared the cores were."""
    try:
        one, five, fifteen = os.getloadavg()
    except OSError:
        return ""
    return f"load average {one:.1f} / {five:.1f} / {fifteen:.1f} over 1 / 5 / 15 min at the end, {os.cpu_count()} cores"


def _summary(rs: list[RunResult]) -> dict:
    if not rs:
        nan = float("nan")
        return {"runs": 0, "success": 0, "rate": 0.0, "it_median": nan, "it_mean": nan, "it_max": nan,
                "wall_median": nan, "wall_max": nan, "t_iter": nan, "err_median": nan, "err_max": nan,
                "strain_max": nan, "strain_limit": nan, "force_max": nan}  # fmt: skip
    ok = [r for r in rs if r.success]
    its = np.array([r.iterations for r in ok]) if ok else np.array([np.nan])
    return {
        "runs": len(rs), "success": len(ok), "rate": len(ok) / max(len(rs), 1),
        "it_median": float(np.median(its)), "it_mean": float(np.mean(its)), "it_max": float(np.max(its)),
        "wall_median": float(np.median([r.wall_time_s for r in ok])) if ok else float("nan"),
        "wall_max": float(np.max([r.wall_time_s for r in ok])) if ok else float("nan"),
        "t_iter": float(np.median([r.time_per_iteration_s for r in rs])),
        "err_median": float(np.median([max(r.final_error_mm) for r in rs])),
        "err_max": float(np.max([max(r.final_error_mm) for r in rs])),
        "strain_max": float(np.max([r.peak_strain for r in rs])),
        "strain_limit": float(min(r.strain_limit for r in rs)),
        "force_max": float(np.max([r.peak_gripper_force_n for r in rs])),
    }  # fmt: skip


def _row(label: str, s: dict) -> str:
    return (
        f"| {label} | {s['success']}/{s['runs']} ({100 * s['rate']:.0f}%) | {s['it_median']:g} / "
        f"{s['it_mean']:.1f} / {s['it_max']:.0f} | {s['err_median']:.2f} / {s['err_max']:.2f} | "
        f"{s['wall_median']:.2f} / {s['wall_max']:.2f} | {s['t_iter']:.3f} | {s['strain_max']:.3f} "
        f"(limit {s['strain_limit']:g}) |"
    )


HEADER = ("| runs | success (< 2.5 mm) | iterations median / mean / max (successful) | final error mm median / max |"
          " wall s median / max (successful) | s per iteration (median) | plant peak strain max |\n"
          "|---|---|---|---|---|---|---|")  # fmt: skip


def plot_errors(rs: list[RunResult], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for r in rs:
        e = np.asarray(r.error_mm)
        for p in range(e.shape[1]):
            ax.plot(e[:, p], lw=0.8, alpha=0.7)
    ax.axhline(2.5, color="k", ls="--", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("MPPI iteration")
    ax.set_ylabel("target error (mm)")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    try:
        save_figure(fig, path, dpi=80)
    finally:
        plt.close(fig)


def liver_sections(results: dict[str, list[RunResult]], out_dir: Path) -> list[str]:
    """Tables (one row per run) and error plots of the liver (improved, plain) and triangulation runs."""
    lines = []
    sections = (("liver", "Liver: 4 configurations", "liver"),
                ("liver_plain", "Liver: plain MPPI (eqs. 11-14), same configurations", "liver"),
                ("triangulation", "Triangulation", "triangulation"))  # fmt: skip
    for key, title, paper in sections:
        if not results.get(key):
            continue
        lines += [
            f"## {title}",
            "",
            "| scenario | seed | initial error mm | final error mm | success | iterations | simulated s | wall s |"
            " s per iteration | plant peak strain (limit) | peak force N |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        runs = [r for r in results[key] if r is not None]
        for r in runs:
            sim_s = r.iterations * r.config.get("dt", 0.1)
            lines.append(
                f"| {Path(r.scenario).stem} | {r.seed} | {', '.join(f'{e:.1f}' for e in r.initial_error_mm)} | "
                f"{', '.join(f'{e:.2f}' for e in r.final_error_mm)} | {'yes' if r.success else 'NO'} | {r.iterations}"
                f" | {sim_s:.1f} | {r.wall_time_s:.2f} | {r.time_per_iteration_s:.3f} |"
                f" {r.peak_strain:.3f} ({r.strain_limit:g}) | {r.peak_gripper_force_n:.2f} |"
            )  # fmt: skip
        if runs:
            ok = sum(r.success for r in runs)
            med = lambda f, runs=runs: float(np.median([f(r) for r in runs]))
            lines += ["", f"{ok} of {len(runs)} within tolerance; median final error "
                      f"{med(lambda r: max(r.final_error_mm)):.2f} mm, median {med(lambda r: r.iterations):g} "
                      f"iterations ({med(lambda r: r.iterations * r.config.get('dt', 0.1)):.1f} s simulated, "
                      f"{med(lambda r: r.wall_time_s):.1f} s wall); largest plant strain "
                      f"{max(r.peak_strain for r in runs):.3f}, force "
                      f"{max(r.peak_gripper_force_n for r in runs):.2f} N."]  # fmt: skip
        lines += ["", f"Paper: {PAPER[paper]}.", "", f"![{key}]({key}_errors.png)", ""]
        plot_errors(results[key], out_dir / f"{key}_errors.png", title)
    return lines


PNGS = ("patch_errors.png", "patch_plain_errors.png", "liver_errors.png", "liver_plain_errors.png",
        "triangulation_errors.png")  # fmt: skip


def write_report(results: dict[str, list[RunResult]], p: Protocol, out_dir: Path, elapsed_s: float,
                 load: tuple[float, float], *, complete: bool = True, note: str = "") -> Path:  # fmt: skip
    """Markdown report + PNGs + runs.json (summaries of every run) in ``out_dir``, each written atomically.

    ``complete=False`` (an interrupted protocol): the report says so in its title and ``note``, and no runs.json
    is written (an older one is removed: runs.jsonl holds the finished runs). PNGs of this report's sections are
    rewritten and those of sections it lacks removed, so nothing in ``out_dir`` is older than the report.
    """

    out_dir.mkdir(parents=True, exist_ok=True)
    results = {k: [r for r in rs if r is not None] for k, rs in results.items()}
    results.setdefault("patch", [])
    cfg = results["patch"][0].config if results["patch"] else {}
    on_gpu = p.device.startswith("cuda")
    defaults = "GPU defaults, `MPPIConfig.gpu()`" if on_gpu else "CPU defaults, `MPPIConfig()`"
    lines = [
        "# Experiments: simulator-in-the-loop MPPI, reproduced on this machine"
        + ("" if complete else " (INCOMPLETE: interrupted)"),
        "",
        *([note, ""] if note else []),
        f"Machine: **{machine_description(p.device)}**. Load average (1 min) {load[0]:.1f} at the start and "
        f"{load[1]:.1f} at the end: the CPU was shared with other jobs, so wall times are upper bounds.",
        f"Code: commit {code_commit()}. Whole protocol: {elapsed_s / 60:.1f} min. "
        f"Generated by `tissue-mppi experiment --repeats {p.repeats} "
        f"--max-iterations {p.max_iterations} --plain-repeats {p.plain_repeats} --rollout-sweep "
        f"{' '.join(map(str, p.rollout_sweep))} --sweep-repeats {p.sweep_repeats} --liver-repeats {p.liver_repeats} "
        f"--device {p.device}"
        + (" --fine-liver" if p.fine_liver else " --no-fine-liver" if p.fine_liver is False else "")
        + (f" --config '{json.dumps(p.config)}'" if p.config else "")
        + "".join(f" --set {sec}.{key}={_toml(v)}" for sec, table in p.settings.items() for key, v in table.items())
        + "`.",
        "",
        f"Controller ({defaults}): M = {cfg.get('rollouts')}, Np = {cfg.get('horizon')}, "
        f"control step {cfg.get('dt')} s, rate limit {1e3 * cfg.get('rate_limit', 0):.1f} mm/step, noise "
        f"{1e3 * cfg.get('noise_std', 0):.1f} mm/step with AR(1) correlation {cfg.get('noise_beta')}, adaptive "
        f"temperature (ESS = {cfg.get('ess_fraction')} M), nominal sequence in the batch, drift correction "
        f"(hold-still reference rollout) {cfg.get('drift_correction')}, integral gain {cfg.get('integral_gain')}, "
        f"safety filter {cfg.get('safety_filter')}; predictor XPBD "
        f"{cfg.get('substeps')} substeps x {cfg.get('iterations')} iterations with E = "
        f"{cfg.get('stiffness_scale')} x plant E (model-plant mismatch), {cfg.get('colouring')} colouring, "
        + (
            "rest shape = the plant's state every iteration (no gravity)"
            if cfg.get("rest_at_plant")
            else "on its original rest shape"
        )
        + "; plant 10 x 10.",
        "",
    ]
    if results["patch"]:
        lines += ["## Patch: 4 target points x seeds, mismatch 0.7", "", HEADER]
        s_all = _summary(results["patch"])
        lines.append(_row(f"**all {s_all['runs']}**", s_all))
        for name in PATCH:
            rs = [r for r in results["patch"] if Path(r.scenario).stem == name]
            if rs:
                lines.append(_row(name, _summary(rs)))
        lines += [
            "",
            f"Paper (GPU, M = 300): {PAPER['patch_runs']} runs, success {PAPER['patch_success']}, iterations "
            f"{PAPER['patch_iterations']}, {PAPER['patch_wall_s']} s, {PAPER['patch_t_iter_s']} s per iteration; "
            "in the M sweep 93% success and 72 iterations on average at M = 300.",
            "",
            "![patch errors](patch_errors.png)",
            "",
        ]
        plot_errors(results["patch"], out_dir / "patch_errors.png", "patch: all runs (improved MPPI)")
    if results.get("patch_plain"):
        sp = _summary(results["patch_plain"])
        same = [r for r in results["patch"] if r.seed < p.plain_repeats]
        lines += [
            "## Plain MPPI (eqs. 11-14) against the improved controller, same budget and seeds",
            "",
            "Plain: i.i.d. noise, fixed temperature lambda = "
            f"{results['patch_plain'][0].config.get('temperature')}, no nominal sample, zero-filled shift, no "
            "drift correction, no integral action, no safety filter, the predictor on its original rest shape (same "
            "cost, budget, predictor material and plant).",
            "",
            HEADER,
            _row("plain", sp),
            _row("improved (same seeds)", _summary(same)),
            "",
        ]
        plot_errors(results["patch_plain"], out_dir / "patch_plain_errors.png", "patch: plain MPPI (eqs. 11-14)")
        lines += ["![plain errors](patch_plain_errors.png)", ""]
    sweep = sorted(int(k.split("_")[1]) for k in results if k.startswith("sweep_"))
    if sweep:
        lines += [
            "## Rollout budget M" + ("" if on_gpu else " (scaled for the CPU; the paper's 300 / 500 / 700 need a GPU)"),
            "",
            "| M | success | iterations mean (successful) | s per iteration (median) | paper |",
            "|---|---|---|---|---|",
        ]
        for m in sweep:
            s = _summary(results[f"sweep_{m}"])
            lines.append(f"| {m} | {s['success']}/{s['runs']} | {s['it_mean']:.1f} | {s['t_iter']:.3f} | - |")
        for m, (rate, it, t) in PAPER["sweep"].items():
            lines.append(f"| {m} (paper, GPU) | {rate} | {it} | {t} | paper |")
        lines.append("")
    lines += liver_sections(results, out_dir)
    improved = [r for k, rs in results.items() if "plain" not in k for r in rs]
    over = [r for r in improved if r.peak_strain > r.strain_limit]
    worst = max(improved, key=lambda r: r.peak_strain / r.strain_limit) if improved else None
    lines += [
        "## Notes",
        "",
        f"- Liver scenes: {p.liver_scene_variant('liver')} and {p.liver_scene_variant('triangulation')} (the fine "
        "10 mm mesh is the CUDA default, the 16 mm one the CPU's).",
        "- Goals are reachable within the safety limits (`docs/experiments/make_goals.py`): the patch's were made by "
        "driving the plant there and stopping at strain 0.12; the liver's and the triangulation's targets and "
        "directions were fixed by a rule, and each goal is the largest from 20 mm down (liver: 7.5-10 mm, "
        "triangulation 6.4 mm) that a straight drive of the plant reaches with its tissue strain at most 0.16 and its "
        "force at most 6 N on the 16 and 10 mm liver alike, and that the reach check accepts (`control/reach.py`, "
        "`control/reach_check.py`).",
        "- Strain: the limit (0.2) applies to the maximum principal strain of every tissue tet outside the jaws' hold "
        "regions (the grasp patch and 10 mm around it: 25 mm on the liver, 21 mm on the patch) and without a clamped "
        "node; the hold region's mean strain, the jaw strain, has a limit of its own (0.3; `docs/strain.md`).",
        f"- Improved MPPI: the plant exceeded its strain limit in {len(over)} of {len(improved)} runs"
        + (f" (worst {worst.peak_strain:.3f} against {worst.strain_limit:g})." if worst is not None else "."),
        "- Wall time counts the closed loop only (plant settling and setup excluded); iteration time includes "
        "the host copy of the command.",
    ]
    written = {line.split("(")[-1].rstrip(")") for line in lines if line.startswith("![")}
    for png in PNGS:  # a section this report lacks: its old figure goes
        if png not in written and (out_dir / png).exists():
            (out_dir / png).unlink()
    report = atomic_write(out_dir / "README.md", "\n".join(lines) + "\n")
    if complete:
        summary = {k: [{key: v for key, v in r.to_json().items() if key != "gripper_mm"} for r in rs]
                   for k, rs in results.items()}  # fmt: skip
        write_json(out_dir / "runs.json", summary)
    elif (out_dir / "runs.json").exists():
        (out_dir / "runs.json").unlink()
    return report


def _toml(value) -> str:
    """A setting's value as ``--set`` takes it (true / false for booleans)."""
    return str(value).lower() if isinstance(value, bool) else str(value)

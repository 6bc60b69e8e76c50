"""The paper's protocol (section V) on the shipped scenarios, and a Markdown report beside the paper's numbers."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from control.runner import RunResult, run_scenario
from control.scenario import ScenarioError, load_scenario
from sim.files import append_jsonl, atomic_write, dumps, read_jsonl, save_figure, write_json
from sim.interrupt import graceful_sigint
from sim.scenes import fine_variant

PATCH = ["patch_1", "patch_2", "patch_3", "patch_4"]
LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]
PAPER = {  # Section V of the paper (GPU, Unity-PhysX 5 / CRESSim)
    "patch_runs": "4 targets x 50", "patch_success": "100% (< 2.5 mm)", "patch_iterations": "64 (one run shown)",
    "patch_wall_s": "37.8 (one run shown)", "patch_t_iter_s": "0.59 (M = 300)",
    "sweep": {300: ("93%", 72, 0.59), 500: ("-", 65, 1.29), 700: ("-", 56, 2.25)},
    "liver": "35 mm -> 1.7 mm in about 130 s", "triangulation": "both < 2.5 mm after about 113 s",
}  # fmt: skip


@dataclass
class Protocol:
    """What to run. ``rollout_sweep`` values replace M (same everything else). ``config``: ``MPPIConfig`` fields
    (SI units) replaced in every run after the device's defaults and the scenario's settings. ``settings``: scenario
    settings (section -> key -> value, as a scenario file gives them: ``--set``) replaced in every scenario before
    the protocol's own (seed, device, variant, M of the sweep, iterations of the patch runs)."""

    repeats: int = 10
    device: str = "cpu"
    max_iterations: int = 100
    plain_repeats: int = 3
    rollout_sweep: list[int] = field(default_factory=lambda: [16, 32, 64])
    sweep_repeats: int = 2
    liver: bool = True
    liver_plain: bool = True
    triangulation: bool = True
    config: dict = field(default_factory=dict)
    liver_repeats: int = 1  # seeds per liver configuration and for the triangulation
    fine_liver: bool | None = None  # the liver scenarios on liver-fine / triangulation-fine (None: on CUDA)
    settings: dict = field(default_factory=dict)

    @property
    def liver_scene_variant(self) -> Callable[[str], str]:
        """Maps a scenario's scene to the one this protocol runs it on (the fine liver is the CUDA default)."""
        fine = self.fine_liver if self.fine_liver is not None else str(self.device).startswith("cuda")
        return fine_variant if fine else (lambda name: name)


def _run(name: str, log: Callable[[str], None], config: dict | None = None, scene_variant=None, *,
         progress=None, settings: dict | None = None, **over) -> RunResult | None:  # fmt: skip
    try:
        sc = load_scenario(name).with_settings(settings or {}).with_overrides(**over)
        if scene_variant is not None:
            sc = dataclasses.replace(sc, scene=scene_variant(sc.scene))
        r = run_scenario(sc, progress=progress, config_overrides=config)
    except (ScenarioError, FloatingPointError) as e:
        log(f"{name} {over}: REFUSED: {e}")
        return None
    checks = (("strain", r.peak_strain, r.strain_limit), ("force N", r.peak_gripper_force_n, r.force_limit_n))
    over_limits = [f"{what} {v:.3g} > limit {lim:g}" for what, v, lim in checks if not v <= lim]
    log(f"{name} {over}: {'ok' if r.success else 'FAIL'} {r.iterations} it, err {np.round(r.final_error_mm, 2)} mm, "
        f"{r.wall_time_s:.1f} s, {r.time_per_iteration_s:.3f} s/it, strain {r.peak_strain:.3f}"
        + (f"; OVER THE SAFETY LIMITS: {', '.join(over_limits)}" if over_limits else ""))  # fmt: skip
    return r


@dataclass(frozen=True)
class PlannedRun:
    """One run of the protocol: the group it is reported in, the shipped scenario, MPPIConfig overrides (or
    None), scenario overrides (seed, device, ...) and settings (``Protocol.settings``). ``key`` identifies it in
    runs.jsonl."""

    group: str
    name: str
    config: dict | None
    overrides: dict
    scene: str = ""  # the liver runs: the liver scene the protocol runs them on ("liver" or "liver-fine")
    settings: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        parts = [self.group, self.name, self.config or {}, self.overrides] + ([self.scene] if self.scene else [])
        return json.dumps(parts + ([self.settings] if self.settings else []), sort_keys=True)


def plan(p: Protocol) -> list[PlannedRun]:
    """Every run of the protocol in order: patch (improved), patch_plain, sweep_M, liver, liver_plain,
    triangulation."""
    runs: list[PlannedRun] = []
    common = {"device": p.device, "max_iterations": p.max_iterations}
    for name in PATCH:
        runs += [PlannedRun("patch", name, p.config, {"seed": s, **common}) for s in range(p.repeats)]
    for name in PATCH:
        runs += [PlannedRun("patch_plain", name, p.config, {"seed": s, "variant": "plain", **common})
                 for s in range(p.plain_repeats)]  # fmt: skip
    for m in p.rollout_sweep:
        runs += [PlannedRun(f"sweep_{m}", n, p.config, {"seed": s, "rollouts": m, **common})
                 for n in PATCH for s in range(p.sweep_repeats)]  # fmt: skip
    liver = {"device": p.device}
    tag = p.liver_scene_variant("liver")  # the liver runs' scene (liver or liver-fine) is part of their key
    seeds = range(p.liver_repeats)
    if p.liver:
        runs += [PlannedRun("liver", n, p.config, {"seed": s, **liver}, tag) for n in LIVER for s in seeds]
    if p.liver and p.liver_plain:  # --no-liver skips the liver's plain runs too
        runs += [PlannedRun("liver_plain", n, p.config, {"seed": 0, "variant": "plain", "max_iterations": 60,
                                                          **liver}, tag) for n in LIVER]  # fmt: skip
    if p.triangulation:
        runs += [PlannedRun("triangulation", "triangulation", p.config, {"seed": s, **liver}, tag) for s in seeds]
    return [dataclasses.replace(r, settings=p.settings) for r in runs] if p.settings else runs


class Interrupted(KeyboardInterrupt):
    """Ctrl-C during the protocol; ``results`` holds the runs finished before it (grouped as run_protocol's)."""

    def __init__(self, results: dict[str, list[RunResult | None]], planned: int):
        super().__init__()
        self.results, self.planned = results, planned


def run_protocol(
    p: Protocol,
    log: Callable[[str], None] = print,
    *,
    done: dict[str, RunResult] | None = None,
    on_result: Callable[[PlannedRun, RunResult], None] | None = None,
) -> dict[str, list[RunResult | None]]:
    """Every run of the protocol, grouped: patch (improved), patch_plain, sweep_M, liver, triangulation.

    ``done``: results by ``PlannedRun.key`` (from runs.jsonl) that are taken instead of running again.
    ``on_result(run, result)`` is called after each finished run (not for refused or taken ones).
    Ctrl-C raises ``Interrupted`` with the runs finished so far.
    """
    out: dict[str, list[RunResult | None]] = {"patch": [], "patch_plain": []}
    runs = plan(p)
    try:
        with graceful_sigint("Ctrl-C: stopping; the runs finished so far are kept (again: at once)") as stop:
            for r in runs:
                out.setdefault(r.group, [])
                if done is not None and r.key in done:
                    result = done[r.key]
                else:  # Ctrl-C ends the current run at its next iteration (it is dropped) and the protocol
                    extra = {"scene_variant": p.liver_scene_variant} if r.scene else {}
                    extra |= {"settings": r.settings} if r.settings else {}
                    result = _run(r.name, log, r.config, progress=lambda *_: stop.check(), **extra, **r.overrides)
                out[r.group].append(result)
                if result is not None and on_result is not None and r.key not in (done or {}):
                    on_result(r, result)
                stop.check()
    except KeyboardInterrupt:
        raise Interrupted(out, len(runs)) from None
    return out


# ---------------------------------------------------------------------------------------------------- report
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
        f"| {label} | {s['success']}/{s['runs']} ({100 * s['rate']:.0f}%) | {s['it_median']:.0f} / "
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
                      f"{med(lambda r: max(r.final_error_mm)):.2f} mm, median {med(lambda r: r.iterations):.0f} "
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
        "driving the plant there and stopping at strain 0.15; the liver's and the triangulation's targets and "
        "directions were fixed by a rule, and each goal is the largest (liver: 30-40 mm) that a straight drive of the "
        "plant reaches with its strain at most 0.18 and its force at most 6 N (`control/reach.py`).",
        "- Strain: the limit (0.2) applies to the maximum principal strain of the tissue tets at least "
        "`Scene.strain_exclusion_radius` from grasped and clamped nodes: 20 mm on the patch, 40 mm on the liver "
        "(where its 16 and 10 mm grids agree, `docs/experiments/liver_convergence.md`).",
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


RUNS_LOG = "runs.jsonl"


def _toml(value) -> str:
    """A setting's value as ``--set`` takes it (true / false for booleans)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def result_from_json(d: dict) -> RunResult:
    """A RunResult from its runs.jsonl record (strict JSON: null where a number was not finite)."""
    names = {f.name for f in dataclasses.fields(RunResult)}
    kw = {k: (float("nan") if v is None and k in _FLOAT_FIELDS else v) for k, v in d.items() if k in names}
    kw.setdefault("gripper_mm", [])
    try:
        return RunResult(**kw)
    except TypeError as e:
        raise ScenarioError(f"{RUNS_LOG}: a run record of another version ({e}); use another --out-dir") from None


_FLOAT_FIELDS = {"wall_time_s", "setup_time_s", "time_per_iteration_s", "peak_strain", "strain_limit",
                 "peak_gripper_force_n", "force_limit_n", "stiffness_scale", "tolerance_mm"}  # fmt: skip


def load_runs(out_dir: Path) -> dict[str, RunResult]:
    """Finished runs recorded in ``out_dir``/runs.jsonl, by ``PlannedRun.key``; a last line cut short (the
    process was killed while writing it) is dropped from the file."""
    path = Path(out_dir) / RUNS_LOG
    if not path.exists():
        return {}
    records = read_jsonl(path)
    text = "".join(dumps(r) + "\n" for r in records)
    if path.read_text(encoding="utf-8") != text:
        atomic_write(path, text)  # rewrite without the damaged last line, so that appends stay valid
    return {r["key"]: result_from_json(r["result"]) for r in records if "key" in r}


@dataclass
class ExperimentOutcome:
    report: Path
    complete: bool
    finished: int  # runs with a result (run now or resumed)
    resumed: int  # of them, taken from runs.jsonl
    planned: int


def run_experiment(p: Protocol, out_dir: Path, log: Callable[[str], None] = print, *,
                   resume: bool = False) -> ExperimentOutcome:  # fmt: skip
    """Run the protocol, appending each finished run to ``out_dir``/runs.jsonl as it ends, then write the
    report. ``resume``: runs already in runs.jsonl are taken, not run again; without it an existing
    runs.jsonl with runs is refused (``ScenarioError``) so that nothing is lost. Ctrl-C writes the report of
    the runs finished so far, marked incomplete, and returns with ``complete=False``."""
    out_dir = Path(out_dir)
    done = load_runs(out_dir)
    if done and not resume:
        raise ScenarioError(f"{out_dir / RUNS_LOG} already holds {len(done)} finished runs: add --resume to continue "
                            "(runs already there are skipped), or give another --out-dir")  # fmt: skip
    planned = plan(p)
    resumed = sum(r.key in done for r in planned)
    if resumed:
        log(f"resuming: {resumed} of {len(planned)} runs taken from {out_dir / RUNS_LOG}")
    log_path = out_dir / RUNS_LOG

    def record(run: PlannedRun, result: RunResult) -> None:
        data = {k: v for k, v in result.to_json().items() if k != "gripper_mm"}
        append_jsonl(log_path, {"key": run.key, "group": run.group, "name": run.name, "result": data})

    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    complete = True
    try:
        results = run_protocol(p, log, done=done, on_result=record)
    except Interrupted as e:
        results, complete = e.results, False
    elapsed = time.perf_counter() - t0
    finished = sum(r is not None for rs in results.values() for r in rs)
    note = (
        f"{resumed} of the runs were taken from `{RUNS_LOG}` (`--resume`); the time is this call's." if resumed else ""
    )
    if not complete:
        note = (
            f"**Interrupted (Ctrl-C) after {finished} of {len(planned)} runs**: the tables hold the finished runs "
            f"only (all of them are in `{RUNS_LOG}`); the same command with `--resume` runs the rest. {note}"
        ).strip()
    report = write_report(results, p, out_dir, elapsed, (load0, os.getloadavg()[0]), complete=complete, note=note)
    return ExperimentOutcome(report, complete, finished, resumed, len(planned))

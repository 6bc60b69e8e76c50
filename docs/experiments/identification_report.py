"""identification.md and its figures from the JSON files of identification_experiment.py (``report`` part)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _load(folder: Path, part: str, suffix: str = "") -> dict | None:
    p = folder / f"identification_{part}{suffix}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _name(rec: dict) -> str:
    return rec.get("name") or Path(rec["scenario"]).stem


def _ratio(rec: dict, key: str = "youngs_modulus") -> np.ndarray:
    """(iterations,) estimate / truth after each iteration (the truth of that iteration for a stepped plant)."""
    est = np.array([e.get(key, np.nan) for e in rec["estimate"]], float)
    true = rec["true"][key]
    if key == "youngs_modulus" and rec.get("e_step_at") is not None:
        pass
    return est / true


def _within(r: np.ndarray, tol: float = 0.1) -> int | None:
    """First iteration (1-based) from which the ratio stays within 1 +- tol to the end, None if never."""
    ok = np.abs(r - 1) <= tol
    for k in range(len(ok)):
        if ok[k:].all():
            return k + 1
    return None


def matplotlib_ticker():
    import matplotlib.ticker

    return matplotlib.ticker


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def estimates_section(doc: dict, folder: Path) -> list[str]:
    runs = [r for r in doc["runs"] if r["identify"]]
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, scene in zip(axes, ("patch", "liver"), strict=True):
        for r in runs:
            if not _name(r).startswith(scene):
                continue
            ratio = np.concatenate([[r["prior"]], _ratio(r)])
            ax.plot(np.arange(len(ratio)), ratio, lw=1.0, ls="-" if r["prior"] < 1 else "--",
                    label=f"{_name(r)} from {r['prior']}x")  # fmt: skip
        ax.axhspan(0.9, 1.1, color="0.85", zorder=0)
        ax.set_yscale("log")
        ax.set_yticks([0.4, 0.7, 1.0, 1.5, 2.5])
        ax.set_yticklabels(["0.4", "0.7", "1", "1.5", "2.5"])
        ax.yaxis.set_minor_formatter(matplotlib_ticker().NullFormatter())
        ax.set_xlabel("control iteration")
        ax.set_title(f"{scene}: estimated E / plant E (grey: within 10%)", fontsize=9)
        ax.legend(fontsize=6, ncol=2)
    axes[0].set_ylabel("E estimate / true E")
    fig.tight_layout()
    fig.savefig(folder / "identification_estimates.png", dpi=90)
    plt.close(fig)
    lines = [
        "| scenario | prior (x true E) | iterations until within 10% (and staying) | estimate / true at 20 (1 sigma) | "
        "target error at 20 mm | reached 2.5 mm at |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        ratio = _ratio(r)
        std = r["std"][-1]["youngs_modulus"] / r["true"]["youngs_modulus"]
        w = _within(ratio)
        lines.append(f"| {_name(r)} | {r['prior']} | {w if w else 'not within 10%'} | {ratio[-1]:.3f} ({std:.3f}) | "
                     f"{r['error_mm'][-1]:.2f} | {r['success_iteration'] or '-'} |")  # fmt: skip
    within = [_within(_ratio(r)) for r in runs]
    never = [f"{_name(r)} from {r['prior']} x" for r, w in zip(runs, within, strict=True) if w is None]
    slowest = max((w for w in within if w is not None), default=None)
    lines += [
        "",
        f"Slowest of the {len(runs) - len(never)} runs that got there: within 10% from iteration {slowest} on"
        + (f"; not within 10% by the end: {', '.join(never)}." if never else " (all of them)."),
    ]
    return lines


def forecast_section(doc: dict) -> list[str]:
    lines = [
        "| scenario | prior | identification | controller's forecast / plant force, iterations 5-20: median (max) of "
        "abs(ratio - 1) | model force at the measured state / plant force at 20 | identified model's forecast: "
        "median (max) of abs(ratio - 1) |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["runs"]:
        f = np.array(r["force_n"])
        fc = np.array(r["forecast_n"])
        mf = np.array(r["model_force_n"])
        sel = slice(4, None)
        dev = np.abs(fc[sel] / f[sel] - 1)
        idf = np.array(r.get("identified_forecast_n") or [np.nan] * len(f))
        dev_i = np.abs(idf[sel] / f[sel] - 1) if r["identify"] else np.array([np.nan])
        ident = f"{np.median(dev_i):.3f} ({dev_i.max():.3f})" if r["identify"] else "-"
        lines.append(f"| {_name(r)} | {r['prior']} | {'on' if r['identify'] else 'off'} | {np.median(dev):.3f} "
                     f"({dev.max():.3f}) | {mf[-1] / f[-1]:.3f} | {ident} |")  # fmt: skip
    return lines


def _summary(rs: list[dict]) -> str:
    ok = [r for r in rs if r["success"]]
    its = [r["success_iteration"] for r in ok]
    med = f"{np.median(its):.0f}" if its else "-"
    mx = f"{max(its)}" if its else "-"
    strain = max(r["peak_strain"] for r in rs)
    return f"{len(ok)}/{len(rs)} | {med} | {mx} | {strain:.3f}"


def protocol_section(doc: dict) -> list[str]:
    runs = doc["runs"]
    lines = [
        "| task | prior (x true E) | identification | success (< 2.5 mm) | iterations median | max | plant peak "
        "strain max |",
        "|---|---|---|---|---|---|---|",
    ]
    for scene in ("patch", "liver"):
        for prior in (0.4, 0.7, 1.0, 2.5):
            for ident in (True, False):
                rs = [r for r in runs if _name(r).startswith(scene) and r["prior"] == prior and r["identify"] == ident]
                if rs:
                    label = "off (matched)" if prior == 1.0 else ("on" if ident else "off")
                    lines.append(f"| {scene} | {prior} | {label} | {_summary(rs)} |")
    lines += ["", "Liver, per configuration (iterations to 2.5 mm; '-' not within the run's limit):", "",
              "| prior | identification | liver_1 | liver_2 | liver_3 | liver_4 |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for prior in (0.4, 0.7, 1.0, 2.5):
        for ident in (True, False):
            rs = {_name(r): r for r in runs if _name(r).startswith("liver") and r["prior"] == prior
                  and r["identify"] == ident}  # fmt: skip
            if rs:
                cells = [str(rs[n]["success_iteration"] or "-") if n in rs else "" for n in
                         ("liver_1", "liver_2", "liver_3", "liver_4")]  # fmt: skip
                lines.append(f"| {prior} | {'on' if ident else 'off'} | " + " | ".join(cells) + " |")
    return lines


def seeds_section(doc: dict) -> list[str]:
    runs = doc["runs"]
    seeds = sorted({r["seed"] for r in runs})
    lines = ["| prior | identification | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |",
             "|---|---|" + "---|" * (len(seeds) + 1)]  # fmt: skip
    for prior, ident in ((0.4, True), (0.4, False), (1.0, False), (2.5, True), (2.5, False)):
        its = {r["seed"]: r["success_iteration"] for r in runs if r["prior"] == prior and r["identify"] == ident}
        vals = [its.get(s) for s in seeds]
        mean = np.mean([v for v in vals if v]) if any(vals) else float("nan")
        label = "off (matched)" if prior == 1.0 else ("on" if ident else "off")
        shown = f"{mean:.1f}" if np.isfinite(mean) else "-"
        lines.append(f"| {prior} | {label} | " + " | ".join(str(v or "-") for v in vals) + f" | {shown} |")
    return lines


def inclusion_section(doc: dict, folder: Path) -> list[str]:
    plt = _plt()
    runs = doc["runs"]
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 3.4))
    axes = np.atleast_1d(axes)
    lines = []
    for ax, r in zip(axes, runs, strict=True):
        for key in r["parameters"]:
            ratio = _ratio(r, key)
            ax.plot(np.arange(1, len(ratio) + 1), ratio * r["true"][key] / (r["true"][key] if key != "inclusion"
                    else 1.0), label=f"{key}" + (" (factor)" if key == "inclusion" else " / true"))  # fmt: skip
        ax.axhline(r["true"]["inclusion"], color="k", ls=":", lw=0.8, label="true inclusion factor")
        ax.axhline(1.0, color="0.5", ls=":", lw=0.8)
        ax.set_xlabel("control iteration")
        ax.set_title(_name(r), fontsize=9)
        ax.legend(fontsize=7)
        est = r.get("final_estimate", r["estimate"][-1])
        std = r.get("final_std", r["std"][-1])
        rp = r["replay"]
        lines += [
            f"**{_name(r)}** ({r['scenario']}; inclusion at {np.round(r['inclusion']['center_mm'], 1).tolist()} mm, "
            f"radius {r['inclusion']['radius_mm']:g} mm, factor {r['true']['inclusion']:g}; "
            f"{r['iterations']} iterations): estimated inclusion factor {est['inclusion']:.2f} "
            f"+- {std['inclusion']:.2f}, "
            f"E / true {est['youngs_modulus'] / r['true']['youngs_modulus']:.3f}"
            + (f", attachment factor {est['attachment']:.2f}" if "attachment" in est else "") + ".",
            "",
            "| predictor's stiffness field | target error of the open-loop replay, mean mm | max mm | at the end mm |",
            "|---|---|---|---|",
            *[f"| {label} | {rp[k]['mean_mm']:.3f} | {rp[k]['max_mm']:.3f} | {rp[k]['final_mm']:.3f} |"
              for k, label in (
                ("nominal", "predictor (2 x 2), nominal (no inclusion, prior E)"),
                ("identified", "predictor (2 x 2), identified"),
                ("nominal_accurate", "the plant's model class (10 x 10, gravity), nominal"),
                ("identified_accurate", "the plant's model class (10 x 10, gravity), identified"),
            ) if k in rp],
            "",
            f"(the targets travel up to {rp['target_travel_mm']:.1f} mm in the replay)",
            "",
        ]  # fmt: skip
    fig.tight_layout()
    fig.savefig(folder / "identification_inclusion.png", dpi=90)
    plt.close(fig)
    return lines


def step_section(doc: dict, folder: Path) -> list[str]:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.4))
    lines = ["| scenario | prior | E after the step / new true E: iteration 11, 12, 13, 15, 20, 30 | iterations until "
             "within 10% of the new E |", "|---|---|---|---|"]  # fmt: skip
    for r in doc["runs"]:
        est = np.array([e["youngs_modulus"] for e in r["estimate"]])
        E0 = r["true"]["youngs_modulus"] / 1.5
        ax.plot(np.arange(1, len(est) + 1), est / E0, label=f"{_name(r)} from {r['prior']}x")
        k = 10
        after = est[k:] / r["true"]["youngs_modulus"]
        picks = [after[i] for i in (0, 1, 2, 4, 9, 19) if i < len(after)]
        w = _within(after)
        lines.append(f"| {_name(r)} | {r['prior']} | " + ", ".join(f"{p:.3f}" for p in picks) + f" | {w} |")
    ax.step([0, 10, 10, 30], [1, 1, 1.5, 1.5], where="post", color="k", lw=0.8, ls=":", label="plant E (true)")
    ax.set_xlabel("control iteration")
    ax.set_ylabel("E / initial plant E")
    ax.set_title("the plant's E steps x 1.5 at iteration 10", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(folder / "identification_step.png", dpi=90)
    plt.close(fig)
    return lines


def write_report(folder: Path = HERE) -> Path:
    """Write ``identification.md`` (and figures) into ``folder`` from the JSON files there."""
    parts = {p: _load(folder, p) for p in ("estimates", "protocol", "seeds", "inclusion", "step")}
    out = ["# Online stiffness identification in the closed loop", "",
           "Generated by `PYTHONPATH=. python docs/experiments/identification_experiment.py report` from the "
           "`identification_*.json` files of the other parts (method: `control/identify.py` and "
           "docs/identification.md). The plant's E is the scenario's; the predictor starts at the prior factor "
           "times it and the identifier starts from that prior. The identifier observes the plant's surface nodes with "
           "0.5 mm Gaussian noise per coordinate and the gripper force with 0.02 N per component; the controller "
           "itself gets the plant's state, as everywhere in this project.", ""]  # fmt: skip
    for name, doc in parts.items():
        if doc:
            shared = f" ({doc['load']})" if doc.get("load") else ""
            out.append(
                f"- `{name}`: {doc['machine']}, commit {doc['commit']}, {doc['wall_s'] / 60:.1f} min wall{shared}."
            )
    out.append("")
    if parts["estimates"]:
        out += ["## The estimate against iterations (from 0.4 x and 2.5 x the plant's E)", "",
                "![estimates](identification_estimates.png)", ""]  # fmt: skip
        out += estimates_section(parts["estimates"], folder) + [""]
        out += ["## The gripper-force forecast", "",
                "The controller's one-step forecast of the largest gripper force (`MPPI.forecast_force`: the "
                "predictor's material on the measured state plus the change the command makes against holding "
                "still, as the rollouts compute it) against the plant's force after that step. The last column "
                "is the first term alone, the force the controller's model gives the measured state: it is off "
                "by the mismatch factor without identification.", ""]  # fmt: skip
        out += forecast_section(parts["estimates"]) + [""]
    if parts["protocol"]:
        out += ["## Success and iterations with identification on and off", ""]
        out += protocol_section(parts["protocol"]) + [""]
    if parts["seeds"]:
        out += ["### liver_1 over seeds (iterations to 2.5 mm)", ""]
        out += seeds_section(parts["seeds"]) + [""]
    if parts["inclusion"]:
        out += ["## A stiff inclusion at a known place", "", "![inclusion](identification_inclusion.png)", ""]
        out += inclusion_section(parts["inclusion"], folder) + [""]
    if parts["step"]:
        out += ["## A plant whose E steps x 1.5 mid-run", "", "![step](identification_step.png)", ""]
        out += step_section(parts["step"], folder) + [""]
    path = folder / "identification.md"
    path.write_text("\n".join(out) + "\n")
    return path

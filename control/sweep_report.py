"""A sweep's summary: tables (success, iterations, final error, strain, force, time) over all runs, by group, by
each varied setting and by scenario, as Markdown (``summary.md``) and printed with rich; plots of success and
iterations against each varied setting (matplotlib). No simulation here: records in, files out."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from control.sweep import SweepRun
from sim.files import atomic_write, save_figure

MAX_SCENARIO_ROWS = 12  # a "by scenario" table only where a sweep has at most this many scenarios
# iterations: median of the successful runs; error: each run's largest final target error, median / max over the runs;
# strain and force: the plant's peaks, max over the runs; wall: the closed loop's time, median; errors: runs that raised
# or whose worker died
COLUMNS = ("runs", "success", "iterations", "final error mm", "peak strain", "peak force N", "wall s", "s/iteration",
           "errors")  # fmt: skip
LEGEND = ("Iterations: median over the successful runs. Final error: each run's largest target error at its end, "
          "median / max. Peak strain and force: the plant's, max over the runs. Wall s: the closed loop's time per run "
          "(setup excluded), median; s/iteration: median. Errors: runs that raised or whose worker died.")  # fmt: skip


@dataclass
class Table:
    title: str
    headers: list[str]
    rows: list[list[str]]

    def markdown(self) -> str:
        lines = [f"## {self.title}", "", "| " + " | ".join(self.headers) + " |", "|" + "---|" * len(self.headers)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in self.rows]) + "\n"


def stats(records: Sequence[dict]) -> dict:
    """Summary numbers of some records: runs, ok (finished without error), success, and medians / maxima over the
    ok runs (iterations over the successful ones). NaN where there is nothing to take them over."""
    ok = [r["result"] for r in records if r.get("status", "ok") == "ok" and "result" in r]
    win = [r for r in ok if r["success"]]
    med = lambda xs: float(np.median(xs)) if len(xs) else math.nan
    top = lambda xs: float(np.max(xs)) if len(xs) else math.nan
    final = [max(r["final_error_mm"]) for r in ok if r["final_error_mm"]]
    finite = lambda xs: [x for x in xs if x is not None]
    return {
        "runs": len(records), "ok": len(ok), "success": len(win), "errors": len(records) - len(ok),
        "iterations": med([r["iterations"] for r in win]), "error_median": med(final), "error_max": top(final),
        "strain_max": top(finite([r["peak_strain"] for r in ok])),
        "force_max": top(finite([r["peak_gripper_force_n"] for r in ok])),
        "wall": med([r["wall_time_s"] for r in ok]), "t_iter": med(finite([r["time_per_iteration_s"] for r in ok])),
    }  # fmt: skip


def _num(x: float, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def _cells(s: dict) -> list[str]:
    rate = f"{s['success']}/{s['runs']} ({100 * s['success'] / s['runs']:.0f}%)" if s["runs"] else "-"
    error = f"{_num(s['error_median'], '.2f')}/{_num(s['error_max'], '.2f')}"
    return [str(s["runs"]), rate, _num(s["iterations"], ".0f"), error, _num(s["strain_max"], ".3f"),
            _num(s["force_max"], ".2f"), _num(s["wall"], ".2f"), _num(s["t_iter"], ".3f"),
            str(s["errors"])]  # fmt: skip


def _value(v) -> str:
    return str(v).lower() if isinstance(v, bool) else f"{v:g}" if isinstance(v, float) else str(v)


def tables(runs: Sequence[SweepRun], records: Mapping[str, dict], varied: Sequence[str]) -> list[Table]:
    """The summary's tables for the planned ``runs`` that have a record."""
    have = [(r, records[r.key]) for r in runs if r.key in records]
    out = [Table("All runs", ["", *COLUMNS], [["all", *_cells(stats([rec for _, rec in have]))]])]
    groups = list(dict.fromkeys(r.group for r, _ in have))
    if len(groups) > 1:
        rows = [[g, *_cells(stats([rec for r, rec in have if r.group == g]))] for g in groups]
        out.append(Table("By group", ["group", *COLUMNS], rows))
    for name in varied:
        values = list(dict.fromkeys(r.params[name] for r, _ in have if name in r.params))
        rows = [[_value(v), *_cells(stats([rec for r, rec in have if r.params.get(name) == v]))] for v in values]
        out.append(Table(f"By {name}", [name, *COLUMNS], rows))
    if len(varied) == 2:
        out.append(grid(have, *varied))
    scenarios = list(dict.fromkeys(r.name for r, _ in have))
    if 1 < len(scenarios) <= MAX_SCENARIO_ROWS:
        rows = [[n, *_cells(stats([rec for r, rec in have if r.name == n]))] for n in scenarios]
        out.append(Table("By scenario", ["scenario", *COLUMNS], rows))
    return out


def grid(have: list[tuple[SweepRun, dict]], rows_by: str, cols_by: str) -> Table:
    """Success (and median iterations of the successful runs) for each pair of values of two varied settings."""
    rv = list(dict.fromkeys(r.params[rows_by] for r, _ in have if rows_by in r.params))
    cv = list(dict.fromkeys(r.params[cols_by] for r, _ in have if cols_by in r.params))
    rows = []
    for a in rv:
        row = [_value(a)]
        for b in cv:
            s = stats([rec for r, rec in have if r.params.get(rows_by) == a and r.params.get(cols_by) == b])
            row.append(f"{s['success']}/{s['runs']} ({_num(s['iterations'], '.0f')} it)" if s["runs"] else "-")
        rows.append(row)
    title = f"Success (median iterations) by {rows_by} (rows) and {cols_by} (columns)"
    return Table(title, [f"{rows_by} \\ {cols_by}", *map(_value, cv)], rows)


def problems(runs: Sequence[SweepRun], records: Mapping[str, dict], limit: int = 20) -> list[str]:
    """Markdown list items for the runs that raised or whose worker died (at most ``limit``)."""
    bad = [(r, records[r.key]) for r in runs if r.key in records and records[r.key].get("status", "ok") != "ok"]
    lines = [f"- {r.label}: **{rec['status']}** ({rec.get('attempts', 1)} attempts): {rec.get('error', '')}"
             for r, rec in bad[:limit]]  # fmt: skip
    return lines + ([f"- ... and {len(bad) - limit} more (runs.jsonl has them all)"] if len(bad) > limit else [])


def plot_setting(runs: Sequence[SweepRun], records: Mapping[str, dict], name: str, varied: Sequence[str],
                 path: Path) -> Path:  # fmt: skip
    """Success rate and median iterations (successful runs; bars: min to max) against setting ``name``; one line
    per value of the other varied setting where there are two, else per group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    have = [(r, records[r.key]) for r in runs if r.key in records and name in r.params]
    values = list(dict.fromkeys(r.params[name] for r, _ in have))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    xs = values if numeric else list(range(len(values)))
    others = [v for v in varied if v != name]
    by = others[0] if len(others) == 1 else None
    series = list(dict.fromkeys(r.params[by] if by else r.group for r, _ in have))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.0, 3.4))
    for s in series:
        pick = [(r, rec) for r, rec in have if (r.params.get(by) if by else r.group) == s]
        rate, it, lo, hi = [], [], [], []
        for v in values:
            recs = [rec for r, rec in pick if r.params[name] == v]
            st = stats(recs)
            rate.append(100.0 * st["success"] / st["runs"] if st["runs"] else math.nan)
            its = [rec["result"]["iterations"] for rec in recs if rec.get("result", {}).get("success")]
            it.append(st["iterations"])
            lo.append(st["iterations"] - min(its) if its else 0.0)
            hi.append(max(its) - st["iterations"] if its else 0.0)
        label = f"{by} = {_value(s)}" if by else (s or None)
        a1.plot(xs, rate, "o-", label=label)
        a2.errorbar(xs, it, yerr=[lo, hi], fmt="o-", capsize=3, label=label)
    for ax, ylabel in ((a1, "success (%)"), (a2, "iterations (successful: median, min-max)")):
        ax.set_xlabel(name)
        ax.set_ylabel(ylabel, fontsize=8)
        if not numeric:
            ax.set_xticks(xs, [_value(v) for v in values])
        ax.grid(alpha=0.3)
    a1.set_ylim(-5, 105)
    if len(series) > 1 or (series and series[0]):
        a1.legend(fontsize=7)
    fig.tight_layout()
    try:
        return save_figure(fig, path, dpi=90)
    finally:
        plt.close(fig)


def plot_name(setting: str) -> str:
    """The PNG of one varied setting: ``by_predictor.stiffness_scale.png``."""
    return f"by_{setting}.png"


def write_summary(out_dir: Path, runs: Sequence[SweepRun], records: Mapping[str, dict], varied: Sequence[str], *,
                  header: Sequence[str]) -> tuple[Path, list[Table]]:  # fmt: skip
    """``out_dir``/summary.md (``header`` lines, the tables, the plots, the runs that raised) and one PNG per
    varied setting, written atomically. Returns the summary's path and its tables (to print)."""
    ts = tables(runs, records, varied)
    lines = [*header, "", LEGEND, ""]
    for t in ts:
        lines += [t.markdown()]
    for name in varied:
        png = plot_setting(runs, records, name, varied, out_dir / plot_name(name))
        lines += [f"![success and iterations against {name}]({png.name})", ""]
    bad = problems(runs, records)
    if bad:
        lines += ["## Runs that raised or whose worker died", "", *bad, ""]
    return atomic_write(out_dir / "summary.md", "\n".join(lines)), ts


def print_tables(ts: Sequence[Table], console=None) -> None:
    """The tables in the terminal (rich)."""
    from rich.console import Console
    from rich.table import Table as RichTable

    if console is None:
        console = Console()
        console = console if console.is_terminal else Console(width=160)  # a log: no wrapping at 80 columns
    for t in ts:
        rt = RichTable(title=t.title, title_justify="left", show_lines=False)
        for h in t.headers:
            rt.add_column(h, overflow="fold")
        for row in t.rows:
            rt.add_row(*row)
        console.print(rt)

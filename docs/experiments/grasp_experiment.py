"""Grasp-point selection against the scenarios' preselected grasps: the runs behind the grasp experiment's report
(bench/results/grasp_experiment/<card>-<commit>/grasp.md).

Parts (each writes ``grasp_<part>.json`` into ``--out``, default ``results/grasp_experiment/``; ``report`` writes
grasp.md and grasp_*.png there):

* ``select``: the liver scenarios and the triangulation with their shipped goals: the selector's ranking
  (``control.grasp``, CPU or GPU defaults), then the closed loop (``run_scenario``) with the preselected grasp
  and with the selected one: success, iterations, the plant's peak strain and gripper force.
* ``hidden``: liver points elsewhere than the shipped targets (``HIDDEN``), each lifted 15 mm up and toward the
  diaphragm (liver_2's direction): the selection, and the closed loop with the preselected and the selected grasp.
* ``report``: grasp.md from the JSON files.

Usage: ``PYTHONPATH=. python docs/experiments/grasp_experiment.py PART [--device cuda] [--quick]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from control.experiment_report import code_commit, load_note, machine_description
from control.grasp import GraspConfig, GraspSelector
from control.runner import build_scenario, run_scenario
from control.scenario import parse_scenario
from sim import configure_warp

USE_FINE = False  # --fine: the paper-scale fine liver (the CUDA default)
LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]


def scenario_dict(name: str, scale: float = 1.0, grippers: np.ndarray | None = None, device: str = "cpu",
                  max_iterations: int | None = None) -> dict:  # fmt: skip
    """A shipped scenario as a dict, its goal offsets scaled by ``scale``, its grippers replaced."""
    import tomllib

    from control.scenario import SCENARIO_DIR

    data = tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())
    if USE_FINE:
        data["scene"] = {"liver": "liver-fine", "triangulation": "triangulation-fine"}.get(data["scene"], data["scene"])
    for t in data["targets"]:
        t["goal_offset_mm"] = [float(v) * scale for v in t["goal_offset_mm"]]
    if grippers is not None:
        data["grippers"] = [{"point": [float(v) for v in p]} for p in np.asarray(grippers).reshape(-1, 3)]
    data.setdefault("run", {})["device"] = device
    if max_iterations:
        data["run"]["max_iterations"] = int(max_iterations)
    return data


def case(name: str, scale: float, a, data: dict | None = None) -> dict:
    """Select a grasp for scenario ``name`` with goals x ``scale`` (or the scenario ``data``); run the closed loop
    with both grasps."""
    data = data or scenario_dict(name, scale, device=a.device, max_iterations=a.max_iterations)
    sc = parse_scenario(data, name)
    scene, plant, task, cfg = build_scenario(sc)
    over = {"candidates": 4, "plan_steps": 6} if a.quick else {}
    config = GraspConfig.for_device(a.device, youngs_modulus=cfg.stiffness_scale * scene.material.youngs_modulus,
                                    **over)  # fmt: skip
    sel = GraspSelector(scene, task, plant.state, config, device=a.device, rate_limit=cfg.rate_limit)
    t0 = time.perf_counter()
    ranked = sel.select()
    select_s = time.perf_counter() - t0
    best = ranked[0]
    pre = next(s for s in ranked if s.preselected)
    start = plant.points(task.point_tet, task.point_weights)
    rec = {"scenario": name, "scale": scale, "goal_mm": float(np.linalg.norm(task.goals - start, axis=1).max() * 1e3),
           "select_s": select_s, "sets": len(ranked), "config": dataclasses.asdict(config), "best": best.to_json(),
           "preselected": pre.to_json(), "top": [s.to_json() for s in ranked[:5]],
           "all": [s.to_json() for s in ranked]}  # fmt: skip
    for label, points in (("preselected_run", None), ("selected_run", best.points)):
        if label == "selected_run" and np.allclose(best.points, scene.gripper_points):
            rec[label] = rec["preselected_run"]
            continue
        d = {**data, "grippers": [{"point": [float(v) for v in p]} for p in points]} if points is not None else data
        if a.quick:
            d = {**d, "run": {**d.get("run", {}), "max_iterations": 3}}
        r = run_scenario(parse_scenario(d, name))
        rec[label] = {"success": r.success, "iterations": r.iterations, "final_error_mm": max(r.final_error_mm),
                      "peak_strain": r.peak_strain, "peak_force_n": r.peak_gripper_force_n, "wall_s": r.wall_time_s,
                      "error_mm": [max(e) for e in r.error_mm]}  # fmt: skip
    p, s = rec["preselected_run"], rec["selected_run"]
    print(f"{name} x{scale}: goal {rec['goal_mm']:.1f} mm, selection {select_s:.1f} s; preselected "
          f"{'ok' if p['success'] else 'FAIL'} {p['iterations']} it strain {p['peak_strain']:.3f}; selected "
          f"{np.round(best.points * 1e3, 1).tolist()} {'ok' if s['success'] else 'FAIL'} {s['iterations']} it "
          f"strain {s['peak_strain']:.3f}", flush=True)  # fmt: skip
    return rec


def part_select(a) -> list[dict]:
    names = LIVER[:1] if a.quick else [*LIVER, "triangulation"]
    return [case(n, 1.0, a) for n in names]


# hidden scenarios: liver surface points elsewhere than the shipped targets (display-surface vertices, found as the
# vertices nearest (0, -60, 40), (40, -45, 35), (-100, -30, 40), (-60, 0, 60), (20, 0, 60), (-20, -60, 40) mm), each
# to be lifted 15 mm up and toward the diaphragm (the direction of the shipped liver_2 goal; 30 mm is out of reach
# of every candidate there: the CPU run at 3efa941 had no grasp, preselected or selected, converge on any of six)
HIDDEN = {"anterior_mid": 723, "left_anterior": 1460, "right_tip": 2546, "right_dome": 2325, "left_dome": 1677,
          "anterior_right": 741}  # fmt: skip
HIDDEN_GOAL_MM = [0.0, 7.5, 13.0]


def hidden_dict(vertex: int, device: str, max_iterations: int | None = None) -> dict:
    """The liver scenario of a hidden target: ``vertex`` lifted by ``HIDDEN_GOAL_MM`` (liver_2's settings)."""
    data = scenario_dict("liver_2", 1.0, device=device, max_iterations=max_iterations)
    data["targets"] = [{"vertex": int(vertex), "goal_offset_mm": list(HIDDEN_GOAL_MM)}]
    data["description"] = f"hidden: vertex {vertex} lifted {HIDDEN_GOAL_MM} mm"
    return data


def part_hidden(a) -> list[dict]:
    """Every hidden target: the selection; the closed loop with the preselected and with the selected grasp."""
    out = []
    for label, vertex in list(HIDDEN.items())[: 1 if a.quick else None]:
        rec = case(label, 1.0, a, data=hidden_dict(vertex, a.device, a.max_iterations))
        rec["vertex"] = vertex
        out.append(rec)
    return out


# ---------------------------------------------------------------------------------------------------- report
def _row(r: dict) -> str:
    p, s = r["preselected_run"], r["selected_run"]
    b, q = r["best"], r["preselected"]

    def run(x):
        return f"{'yes' if x['success'] else 'no'} ({x['iterations']} it, {x['final_error_mm']:.2f} mm)"

    pts = "; ".join(str(np.round(np.asarray(v), 1).tolist()) for v in b["points_mm"])
    label = f"{r['scenario']} (vertex {r['vertex']})" if "vertex" in r else f"{r['scenario']} x{r['scale']:g}"
    return (f"| {label} | {r['goal_mm']:.1f} | {pts} | {q['peak_strain']:.3f} / "
            f"{b['peak_strain']:.3f} | {max(q['final_error_mm']):.2f} / {max(b['final_error_mm']):.2f} | {run(p)} | "
            f"{run(s)} | {p['peak_strain']:.3f} / {s['peak_strain']:.3f} | {p['peak_force_n']:.2f} / "
            f"{s['peak_force_n']:.2f} | {r['select_s']:.1f} |")  # fmt: skip


HEADER = ("| case | goal mm | selected grasp (mm) | predicted peak strain: preselected / selected | predicted final "
          "error mm: pre / sel | plant, preselected grasp: reached (iterations, final error) | plant, selected grasp | "
          "plant peak strain: pre / sel | plant peak force N: pre / sel | selection s |\n"
          "|---|---|---|---|---|---|---|---|---|---|")  # fmt: skip


def plot_candidates(r: dict, path: Path) -> None:
    """The scored candidates of one case, seen from above, coloured by score (the preselected grasp ringed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim.scenes import make_scene

    scene = make_scene("triangulation" if r["scenario"] == "triangulation" else "liver")
    sets = [s for s in r["all"] if len(s["points_mm"]) == 1]
    pts = np.array([s["points_mm"][0] for s in sets])
    score = np.array([s["score"] for s in sets])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    v = scene.surface_vertices * 1e3
    ax.scatter(v[:, 0], v[:, 1], s=1, c="0.85")
    sc = ax.scatter(pts[:, 0], pts[:, 1], c=np.log10(np.minimum(score, 20.0)), cmap="viridis_r", s=30, edgecolor="k",
                    lw=0.3, vmin=0.0, vmax=np.log10(20.0))  # fmt: skip
    if "vertex" in r:
        t = scene.surface_vertices[r["vertex"]] * 1e3
        ax.scatter([t[0]], [t[1]], s=90, marker="X", c="red", edgecolor="k", label="target", zorder=5)
    q = np.asarray(r["preselected"]["points_mm"][0])
    b = np.asarray(r["best"]["points_mm"][0])
    ax.scatter([q[0]], [q[1]], s=140, facecolor="none", edgecolor="r", lw=1.5, label="preselected")
    ax.scatter([b[0]], [b[1]], s=140, marker="*", c="orange", edgecolor="k", label="selected")
    cb = fig.colorbar(sc, label="score (log scale; lower is better, < 2: reaches the goal)")
    ticks = [1.0, 2.0, 5.0, 10.0, 20.0]
    cb.set_ticks(np.log10(ticks))
    cb.set_ticklabels([f"{t:g}" for t in ticks])
    ax.set_aspect("equal")
    ax.set_xlabel("x mm")
    ax.set_ylabel("y mm")
    ax.legend(fontsize=7)
    ax.set_title(f"{r['scenario']} x{r['scale']:g}: candidate grasps", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _same(r: dict) -> bool:
    return bool(r["best"]["preselected"])


def _best_other(r: dict) -> float:
    """mm: the smallest predicted final error of a grasp set other than the preselected one (the refined first)."""
    return min(max(s["final_error_mm"]) for s in r["all"] if not s["preselected"] and s["refined"])


def _why_same(r: dict) -> str:
    pre = r["preselected"]
    others = [s for s in r["all"] if s["reached"] and not s["preselected"]]
    if not others:
        return f"{r['scenario']} (no other grasp predicted to reach within the limits)"
    gentler = sum(s["peak_strain"] < pre["peak_strain"] for s in others)
    return f"{r['scenario']} ({len(others)} other predicted to reach, {gentler} of them with lower peak strain)"


def write_report(folder: Path) -> Path:
    out = [
        "# Grasp-point selection against the preselected grasp",
        "",
        "Generated by `PYTHONPATH=. python docs/experiments/grasp_experiment.py report`. The selector "
        "(`control/grasp.py`) scores candidate grasps on the reachable liver surface by a short servo plan toward "
        "the goal in batched copies of the tissue with the plant's physics (gravity, the original rest shape) and "
        "the controller's prior E: 32 + 16 candidates on the CPU, 128 + 32 on a GPU (`GraspConfig.for_device`), all "
        "with a 4 x 4 solver, the best 3 (8 on a GPU) and the scenario's own grasp again at the plant's 10 x 10; "
        "then each grasp is run in the closed loop on the plant (`run_scenario`, the device's controller "
        "defaults). 'Predicted' is the selector's plan, 'plant' the closed loop.",
        "",
        "Candidates are vertices of the display surface, where the scenarios' own grasps lie "
        "(`control/grasp_candidates.py`). Until commit 73a11f4 they were tet nodes: on the CPU liver's 16 mm grid a "
        "gripper at a node holds that one node, the preselected grasp 2 (4 + 4 in the triangulation), and no node "
        "candidate was predicted to reach a shipped goal, so the preselected grasp was selected on every shipped "
        "scenario (the run at b46d46a). Where no grasp is predicted to reach the goal, the preselected one stays "
        "first unless another's predicted final error is at most half of its own (`GraspConfig.keep_margin`).",
        "",
    ]
    for part, title in (
        ("select", "The shipped goals"),
        ("hidden", "Hidden scenarios: other liver points lifted 15 mm (outside the preselected grasp's envelope?)"),
    ):
        p = folder / f"grasp_{part}.json"
        if not p.exists():
            continue
        doc = json.loads(p.read_text())
        shared = f" ({doc['load']})" if doc.get("load") else ""
        out += [f"## {title}", "", f"{doc['machine']}, commit {doc['commit']}, {doc['wall_s'] / 60:.1f} min wall"
                f"{shared}.", "", HEADER]  # fmt: skip
        out += [_row(r) for r in doc["runs"]]
        out.append("")
        if part == "select":
            runs = doc["runs"]
            other = [r for r in runs if not _same(r)]
            gentler = [r for r in other if r["selected_run"]["success"]
                       and r["selected_run"]["peak_strain"] < r["preselected_run"]["peak_strain"]]  # fmt: skip
            out += [f"Another grasp selected: {len(other)} of {len(runs)} ("
                    + ", ".join(f"{r['scenario']}: plant peak strain {r['selected_run']['peak_strain']:.3f} against "
                                f"{r['preselected_run']['peak_strain']:.3f}" for r in other)
                    + f"); it reaches the goal with lower plant peak strain in {len(gentler)} of them. The preselected "
                    "grasp itself is selected in " + (", ".join(_why_same(r) for r in runs if _same(r)) or "none")
                    + ".", ""]  # fmt: skip
        if part == "hidden":
            kept = [r for r in doc["runs"] if not any(s["reached"] for s in r["all"])]
            if kept:
                out += [
                    "No grasp predicted to reach the goal: "
                    + "; ".join(
                        f"{r['scenario']} (best other {_best_other(r):.2f} mm against the preselected "
                        f"{max(r['preselected']['final_error_mm']):.2f} mm predicted: "
                        + ("the preselected grasp kept" if _same(r) else "changed")
                        + ")"
                        for r in kept
                    )
                    + ".",
                    "",
                ]
            solved = [r for r in doc["runs"] if r["selected_run"]["success"] and not r["preselected_run"]["success"]]
            out += [f"Outside the preselected grasp's envelope (its closed loop fails) and solved by the selected "
                    f"grasp: {len(solved)} of {len(doc['runs'])} cases ("
                    + ", ".join(r["scenario"] for r in solved) + ").", ""]  # fmt: skip
            if doc["runs"]:
                r = max(doc["runs"], key=lambda r: r["selected_run"]["success"] - r["preselected_run"]["success"])
                plot_candidates(r, folder / "grasp_candidates.png")
                out += ["![candidates](grasp_candidates.png)", ""]
    path = folder / "grasp.md"
    path.write_text("\n".join(out) + "\n")
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("part", choices=["select", "hidden", "report"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-iterations", type=int, default=80)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("results/grasp_experiment"), help="folder of the JSON files")
    ap.add_argument("--fine", action="store_true", help="the liver scenarios on liver-fine (the CUDA default)")
    a = ap.parse_args()
    global USE_FINE
    USE_FINE = a.fine
    configure_warp()
    a.out.mkdir(parents=True, exist_ok=True)
    if a.part == "report":
        print(write_report(a.out))
        return
    t0 = time.perf_counter()
    recs = {"select": part_select, "hidden": part_hidden}[a.part](a)
    doc = {"part": a.part, "machine": machine_description(a.device), "device": a.device, "load": load_note(),
           "wall_s": time.perf_counter() - t0, "commit": code_commit(), "quick": a.quick, "runs": recs}  # fmt: skip
    suffix = "_quick" if a.quick else ("" if a.device == "cpu" else f"_{a.device.split(':')[0]}")
    suffix += "_fine" if a.fine else ""
    path = a.out / f"grasp_{a.part}{suffix}.json"
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()

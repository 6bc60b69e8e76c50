"""Print reachable goals for the shipped scenarios (run once; the results are in control/scenarios/).

    python -m docs.experiments.make_goals [patch|liver|triangulation]

Patch: the plant's grippers are moved by up to ``travel`` along a direction at 2.5 mm per
step, stopping once its peak strain reaches STRAIN_CAP_PATCH, and each target's displacement is its goal offset.

Liver and triangulation (the paper's scale): targets and goal directions are fixed beforehand by a rule, not searched:
four surface points at and around the default grasp (under it, 12 mm toward the free anterior edge, 12 mm medial,
12 mm lateral and up) with four retraction directions (up and toward the diaphragm, each leaning another way). For
each, the largest goal offset of 20, 17.5, ..., 5 mm (3-D) is taken that the plant reaches by a straight drive
(``control.reach.drive_to``) with its peak tissue strain at most STRAIN_CAP (0.16: 0.8 of the strain limit 0.2, where
the controller's strain penalty begins, so that it keeps its margin), its jaw strain under its limit and its gripper
force at most FORCE_CAP, on the CPU liver and on ``liver-fine`` alike, and that the project's reach check accepts on
both (``control.reach_check``; on ``liver-fine`` with the CUDA grasp budget, ``GraspConfig.gpu()``). Beyond 20 mm no
direction stays under the caps (``bench.liver_convergence``: 35 mm pulls reach 0.3-0.48). The triangulation's two
goals are scaled down together (1, 0.95, ...) until the drive of both grippers reaches them within the same caps and
the reach check accepts them, on both grids.

The tissue strain counts every tissue tet outside the jaws' hold regions (``Scene.jaw_tets``); at the previous goals
(30-40 mm, chosen when the strain 40 mm around the grasp was not measured) the tissue next to the jaw reached
0.32-0.34.
"""

from __future__ import annotations

import numpy as np

from control.grasp import GraspConfig, GraspSelector
from control.plant import Plant
from control.reach import drive_to
from control.reach_check import check_reach
from control.task import Task
from sim import configure_warp
from sim.scenes import Scene, make_scene

STRAIN_CAP_PATCH = 0.12
STRAIN_CAP = 0.16  # 0.8 x the strain limit: where the controller's strain penalty begins
STRAIN_LIMIT = 0.2
FORCE_CAP = 6.0  # N (limit 8 N)
JAW_LIMIT = 0.3  # the jaw strain limit (Task.jaw_strain_limit)
MAGNITUDES = tuple(np.arange(0.02, 0.0049, -0.0025))  # m
SCALES = tuple(np.arange(1.0, 0.19, -0.05))  # the triangulation's goal offsets, scaled together

PATCH = [  # (targets (m), gripper direction, travel m)
    ([(0.040, 0.000, 0.0)], (-1.0, 0.0, 0.0), 0.014),
    ([(0.025, 0.000, 0.0)], (0.940, 0.342, 0.0), 0.016),
    ([(0.030, -0.015, 0.0)], (-0.940, -0.342, 0.0), 0.020),
    ([(0.020, 0.010, 0.0)], (1.0, 0.0, 0.0), 0.020),
]
# liver: (where the target is, relative to the default grasp point (m), goal direction)
LIVER = [
    ((0.0, 0.0, 0.0), (0.0, 1.0, 1.0)),  # the point under the grasp: lift and retract
    ((0.0, -0.008, -0.009), (0.0, 0.5, 1.0)),  # toward the free anterior edge: mostly lift
    ((0.012, 0.0, 0.0), (0.3, 1.0, 1.0)),  # medial: lift, retract, toward the midline
    ((-0.012, 0.0, 0.006), (-0.5, 1.0, 1.0)),  # lateral and up: lift, retract, toward the right
]
# triangulation: one target 10-14 mm from each grasp, goals (m) that move both up, spreading the triangle
TRIANGULATION = [(-0.013, 0.005, 0.016), (0.0, 0.009, 0.019)]


def surface_vertex_near(scene: Scene, point: np.ndarray) -> int:
    return int(np.argmin(np.linalg.norm(scene.surface_vertices - np.asarray(point), axis=1)))


def check(scene: Scene, vertices: list[int], offsets: np.ndarray, strain_cap: float) -> tuple[bool, object]:
    """Whether the plant reaches the goals by a straight drive within the caps and the project's reach check
    (``control.reach_check``, the limits 0.2 / 0.3 / 8 N) accepts them; the drive's result."""
    plant = Plant(scene)
    tet, w = scene.embed(scene.surface_vertices[vertices], plant.model)
    goals = plant.points(tet, w) + offsets
    task = Task(point_tet=tet, point_weights=w, goals=goals, rest_points=scene.surface_vertices[vertices],
                strain_limit=STRAIN_LIMIT, jaw_strain_limit=JAW_LIMIT, force_limit=8.0)  # fmt: skip
    config = GraspConfig.gpu() if scene.name.endswith("-fine") else GraspConfig()  # the fine grids: CUDA's
    verdict = check_reach(GraspSelector(scene, task, plant.state, config))
    r = drive_to(plant, tet, w, goals, strain_limit=strain_cap, force_limit=FORCE_CAP, jaw_strain_limit=JAW_LIMIT)
    if not verdict.reachable:
        r.why = f"reach check: {verdict.message()}"
    return r.reached and verdict.reachable, r


def patch() -> None:
    scene = make_scene("patch")
    plant = Plant(scene)
    g0 = plant.gripper_positions()
    for targets, direction, travel in PATCH:
        points = np.array(targets, float)
        plant.reset()
        tet, w = scene.embed(points, plant.model)
        y0 = plant.points(tet, w)
        d = np.array(direction) / np.linalg.norm(direction)
        peak, moved, hold = 0.0, 0.0, 0
        while hold < 20:
            if peak < STRAIN_CAP_PATCH and moved < travel:
                moved = min(moved + 0.0025, travel)
            else:
                hold += 1
            plant.step(g0 + d * moved)
            peak = max(peak, plant.diagnostics().peak_strain)
        off = (plant.points(tet, w) - y0) * 1e3
        print(f"patch target {targets}: goal_offset_mm = {np.round(off[0], 1).tolist()}; peak strain {peak:.3f}")


def liver() -> None:
    coarse, fine = make_scene("liver"), make_scene("liver-fine")
    g = coarse.gripper_points[0]
    for rel, direction in LIVER:
        v = surface_vertex_near(coarse, g + np.array(rel))
        d = np.array(direction) / np.linalg.norm(direction)
        for mag in MAGNITUDES:
            offset = (d * mag)[None]
            ok, r = check(coarse, [v], offset, STRAIN_CAP)
            if not ok:
                print(f"  vertex {v} {mag * 1e3:g} mm: {r.why} (strain {r.peak_strain:.3f}, jaw {r.peak_jaw:.3f}, "
                      f"{r.peak_force:.1f} N)")  # fmt: skip
                continue
            ok_f, rf = check(fine, [v], offset, STRAIN_CAP)
            if ok_f:
                print(f"liver vertex {v} ({np.linalg.norm(coarse.surface_vertices[v] - g) * 1e3:.0f} mm from the "
                      f"grasp): goal_offset_mm = {np.round(offset[0] * 1e3, 1).tolist()} (|.| = {mag * 1e3:g} mm); "
                      f"drive: liver strain {r.peak_strain:.3f} jaw {r.peak_jaw:.3f} force {r.peak_force:.2f} N in "
                      f"{r.steps} steps, "
                      f"liver-fine strain {rf.peak_strain:.3f} force {rf.peak_force:.2f} N")  # fmt: skip
                break
            print(f"  vertex {v} {mag * 1e3:g} mm: liver-fine {rf.why} (strain {rf.peak_strain:.3f})")


def triangulation() -> None:
    for name in ("triangulation", "triangulation-fine"):
        scene = make_scene(name)
        vs = []
        for p in scene.gripper_points:
            d = np.linalg.norm(scene.surface_vertices - p, axis=1)
            vs.append(int(np.where((d > 0.010) & (d < 0.014))[0][0]))
        for k in SCALES:
            offsets = k * np.array(TRIANGULATION)
            ok, r = check(scene, vs, offsets, STRAIN_CAP)
            print(f"{name} targets {vs}: goal_offset_mm = {np.round(offsets * 1e3, 1).tolist()} "
                  f"(|.| = {np.round(np.linalg.norm(offsets, axis=1) * 1e3, 1).tolist()} mm): reached {ok} "
                  f"({r.why}), strain {r.peak_strain:.3f}, jaw {r.peak_jaw:.3f}, "
                  f"force {r.peak_force:.2f} N")  # fmt: skip
            if ok:
                break


if __name__ == "__main__":
    import argparse

    parts = {"patch": patch, "liver": liver, "triangulation": triangulation}
    ap = argparse.ArgumentParser(prog="python -m docs.experiments.make_goals", description=__doc__.splitlines()[0])
    ap.add_argument("part", nargs="?", default="liver", choices=list(parts), help="which scenarios (default: liver)")
    args = ap.parse_args()
    configure_warp()
    parts[args.part]()

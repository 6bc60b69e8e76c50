"""Mesh convergence of the liver's safety strain: the same gripper pulls on two resolutions.

    python -m bench.liver_convergence [--scenes liver liver-fine] [--distance-mm 35] [--out FILE.md]

Each pull moves the default grasp by ``--distance-mm`` along a direction at the rate limit (2.5 mm per 0.1 s step)
and holds it for 20 steps (the tissue settles); the plant is ``control.Plant`` (10 x 10). Reported per pull and
resolution: the peak maximum principal (logarithmic) strain of the liver tets whose centre is at least R from every
grasped and clamped node, for several R, over the pull and at rest after it; the gripper force; and the motion of the
display surface 15 and 30 mm from the grasp. The strain limit applies beyond ``Scene.strain_exclusion_radius``; it is
the smallest R at which both resolutions agree within 10 % on every pull (the table's last lines).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from control.plant import Plant
from sim import configure_warp
from sim.scenes import Scene, make_scene

RADII = (0.02, 0.025, 0.03, 0.035, 0.04, 0.045, 0.05)  # m
DIRECTIONS = {  # name -> unit direction of the gripper pull (scene frame: +z up, +y posterior, -x right lobe)
    "lift": (0.0, 0.0, 1.0),
    "lift + retract": (0.0, 1.0, 1.0),
    "retract": (0.0, 1.0, 0.0),
    "lift + right": (-1.0, 0.0, 1.0),
    "toward the clamp": (1.0, 0.0, 0.0),
    "lift + retract + right": (-0.5, 1.0, 1.0),
}
STEP = 0.0025  # m per control step
HOLD_STEPS = 20


def pull(scene: Scene, direction: np.ndarray, distance: float) -> dict:
    """One pull: peak strain beyond each R over the pull and at rest after it, peak force (N), surface motion (m)."""
    plant = Plant(scene)
    model = plant.model
    x0 = model.rest_positions_np
    tets = model.tets_np
    centres = x0[tets].mean(axis=1)
    tissue = np.all(np.isin(tets, scene.tissue_nodes), axis=1)
    held = np.concatenate([model.grasp_node_np, np.intersect1d(model.fixed_np, scene.tissue_nodes)])
    dist = np.min(np.linalg.norm(centres[:, None] - x0[held][None], axis=2), axis=1)
    g0 = plant.gripper_positions()[0]
    start = plant.positions()
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    n = int(round(distance / STEP))
    peak = np.zeros(len(RADII))
    force = 0.0
    for k in range(1, n + HOLD_STEPS + 1):
        plant.step(g0 + d * STEP * min(k, n))
        strain = plant.solver.compute_diagnostics(plant.state).max_strain.numpy()[0]
        force = max(force, plant.diagnostics().max_force)
        peak = np.maximum(peak, [strain[tissue & (dist >= r)].max() for r in RADII])
    rest = np.array([strain[tissue & (dist >= r)].max() for r in RADII])
    sv = scene.surface_vertices
    tet, w = scene.embed(sv, model)
    moved = np.linalg.norm(np.einsum("vk,vkj->vj", w, (plant.positions() - start)[tets[tet]]), axis=1)
    dg = np.linalg.norm(sv - g0, axis=1)
    motion = [float(np.median(moved[np.abs(dg - r) < 0.005])) for r in (0.015, 0.03)]
    return {"peak": peak, "rest": rest, "force": force, "motion": motion, "grasped": len(model.grasp_node_np)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs=2, default=["liver", "liver-fine"])
    ap.add_argument("--distance-mm", type=float, default=35.0)
    ap.add_argument("--out", default=None, help="also write the Markdown table here")
    args = ap.parse_args()
    configure_warp()
    scenes = [make_scene(s) for s in args.scenes]
    dist = args.distance_mm * 1e-3
    lines = [
        f"Pulls of {args.distance_mm:g} mm at 2.5 mm per 0.1 s step, then {HOLD_STEPS} steps held; plant 10 x 10. "
        f"Scenes {args.scenes[0]} ({len(scenes[0].mesh.tets)} tets, cell {scenes[0].cell * 1e3:g} mm) and "
        f"{args.scenes[1]} ({len(scenes[1].mesh.tets)} tets, cell {scenes[1].cell * 1e3:g} mm). Strain: peak over "
        "the pull / at rest after it, of the liver tets at least R from every grasped and clamped node.",
        "",
        "| pull | " + " | ".join(f"R = {r * 1e3:g} mm" for r in RADII) + " | force N | motion 15 / 30 mm from grasp |",
        "| --- |" + " --- |" * (len(RADII) + 2),
    ]
    worst = np.zeros(len(RADII))
    t0 = time.perf_counter()
    for name, direction in DIRECTIONS.items():
        a, b = (pull(s, np.array(direction), dist) for s in scenes)
        rel = np.maximum(np.abs(a["peak"] - b["peak"]) / b["peak"], np.abs(a["rest"] - b["rest"]) / b["rest"])
        worst = np.maximum(worst, rel)
        cells = [f"{a['peak'][i]:.3f} / {a['rest'][i]:.3f} vs {b['peak'][i]:.3f} / {b['rest'][i]:.3f} "
                 f"({rel[i] * 100:.0f} %)" for i in range(len(RADII))]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {a['force']:.2f} vs {b['force']:.2f} | "
                     f"{a['motion'][0] * 1e3:.1f} / {a['motion'][1] * 1e3:.1f} vs {b['motion'][0] * 1e3:.1f} / "
                     f"{b['motion'][1] * 1e3:.1f} mm |")  # fmt: skip
        print(lines[-1], flush=True)
    lines += ["", "Largest disagreement over the pulls (peak or rest, relative to the finer mesh): "
              + ", ".join(f"R = {r * 1e3:g} mm: {w * 100:.0f} %" for r, w in zip(RADII, worst, strict=True))
              + f". Grasped nodes: {a['grasped']} and {b['grasped']}. {time.perf_counter() - t0:.0f} s."]  # fmt: skip
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()

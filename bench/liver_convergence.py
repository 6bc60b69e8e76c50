"""Mesh convergence of the liver's safety strains: the same gripper pulls on several resolutions.

    python -m bench.liver_convergence [--scenes liver liver-fine liver@7mm] [--distance-mm 35] [--out FILE.md]

Each pull moves the default grasp by ``--distance-mm`` along a direction at the rate limit (2.5 mm per 0.1 s step)
and holds it for 15 steps; the plant is ``control.Plant`` (10 x 10). Reported per pull and resolution, as the safety
limits measure them (``Scene.jaw_tets``, ``Scene.strain_monitored_tets``): the peak tissue strain (every liver tet
outside the jaw's hold region and a clamp's first ring), the jaw strain (the volume mean over the hold region: the
grasp patch and 10 mm around it) and, for contrast, the largest tet strain inside the hold region (next to a rigid
grasp a singularity, growing as the mesh is refined), each the peak over the pull; and the gripper force. The last
lines give the largest disagreement of each against the finest grid.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from control.plant import Plant
from sim import configure_warp
from sim.scenes import Scene, make_scene

DIRECTIONS = {  # name -> unit direction of the gripper pull (scene frame: +z up, +y posterior, -x right lobe)
    "lift": (0.0, 0.0, 1.0),
    "lift + retract": (0.0, 1.0, 1.0),
    "retract": (0.0, 1.0, 0.0),
    "lift + right": (-1.0, 0.0, 1.0),
    "toward the clamp": (1.0, 0.0, 0.0),
    "lift + retract + right": (-0.5, 1.0, 1.0),
}
STEP = 0.0025  # m per control step
HOLD_STEPS = 15


def pull(scene: Scene, direction: np.ndarray, distance: float) -> dict:
    """One pull: the peaks over it of the tissue strain, the jaw strain, the largest held tet's strain and the
    gripper force (N)."""
    plant = Plant(scene)
    held = plant.model.tet_jaw_np >= 0
    g0 = plant.gripper_positions()[0]
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    n = int(round(distance / STEP))
    peak = np.zeros(4)
    for k in range(1, n + HOLD_STEPS + 1):
        plant.step((g0 + d * STEP * min(k, n))[None])
        diag = plant.diagnostics()
        now = [diag.peak_strain, diag.max_jaw_strain, diag.tet_strain[held].max(), diag.max_force]
        peak = np.maximum(peak, now)
    return {"tissue": peak[0], "jaw": peak[1], "held_max": peak[2], "force": peak[3]}


def main() -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.liver_convergence", description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["liver", "liver-fine", "liver@7mm"])
    ap.add_argument("--distance-mm", type=float, default=35.0)
    ap.add_argument("--out", default=None, help="also write the Markdown table here")
    args = ap.parse_args()
    configure_warp()
    scenes = [make_scene(s) for s in args.scenes]
    dist = args.distance_mm * 1e-3
    grids = " / ".join(f"{s.name} ({len(s.mesh.tets)} tets, {s.cell * 1e3:g} mm)" for s in scenes)
    lines = [
        f"Pulls of {args.distance_mm:g} mm at 2.5 mm per 0.1 s step, then {HOLD_STEPS} steps held; plant 10 x 10. "
        f"Each cell: the grids {grids}, in that order.",
        "",
        "| pull | tissue strain | jaw strain (hold-region mean) | largest held tet's strain | force N |",
        "| --- | --- | --- | --- | --- |",
    ]
    keys = ("tissue", "jaw", "held_max", "force")
    worst = {k: 0.0 for k in keys}
    t0 = time.perf_counter()
    for name, direction in DIRECTIONS.items():
        res = [pull(s, np.array(direction), dist) for s in scenes]
        cells = []
        for k in keys:
            vals = [r[k] for r in res]
            worst[k] = max(worst[k], max(abs(v - vals[-1]) / vals[-1] for v in vals))
            cells.append(" / ".join(f"{v:.3f}" if k != "force" else f"{v:.2f}" for v in vals))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
    lines += ["", "Largest disagreement with the finest grid over the pulls: "
              + ", ".join(f"{k.replace('_', ' ')} {w * 100:.0f} %" for k, w in worst.items())
              + f". {time.perf_counter() - t0:.0f} s."]  # fmt: skip
    text = "\n".join(lines)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()

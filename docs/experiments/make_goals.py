"""Print reachable goal offsets for the patch scenarios (run once; the results are in control/scenarios/).

A goal is made reachable by construction: the plant (true material, accurate solver) is driven by
moving its gripper ``travel`` m along ``angle`` at 2 mm per 0.1 s step and settled; the target point's
displacement is the goal offset. Printed: offset (mm), its length, and the plant's peak strain on the way.
"""

import numpy as np

from control.plant import Plant
from sim.scenes import make_scene

CONFIGS = [  # (target point m, gripper direction deg, gripper travel m)
    ((0.040, 0.000, 0.0), 180, 0.014),
    ((0.025, 0.000, 0.0), 20, 0.016),
    ((0.030, -0.015, 0.0), 200, 0.020),
    ((0.020, 0.010, 0.0), 0, 0.020),
]


def main() -> None:
    scene = make_scene("patch")
    plant = Plant(scene)
    g0 = plant.gripper_positions()
    for point, angle, travel in CONFIGS:
        plant.reset()
        tet, w = scene.embed(np.array([point]), plant.model)
        y0 = plant.points(tet, w)[0]
        d = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle)), 0.0])
        peak = 0.0
        for k in range(int(np.ceil(travel / 0.002)) + 20):
            plant.step(g0 + d * min(0.002 * (k + 1), travel))
            peak = max(peak, plant.diagnostics()[0])
        off = (plant.points(tet, w)[0] - y0) * 1e3
        print(f"point {point} gripper {angle} deg {travel * 1e3:.0f} mm: goal_offset_mm = "
              f"{np.round(off, 1).tolist()} (|.| = {np.linalg.norm(off):.1f} mm), plant peak strain {peak:.3f}")


if __name__ == "__main__":
    main()

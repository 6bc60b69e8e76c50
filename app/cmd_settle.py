"""``tissue-mppi settle``: static equilibrium of a scene with displaced grippers, written to .npz."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from app.units import parse_vector_mm


def settle_cmd(
    out: Path,
    scene: str = "patch",
    gripper_offset_mm: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    no_gravity: bool = False,
    youngs_modulus: float | None = None,
    device: str = "cpu",
    tolerance_mm: float = 1e-4,
    max_steps: int = 4000,
) -> int:
    """Settle SCENE to static equilibrium with each gripper moved by an offset; write an .npz.

    Args:
        out: output .npz (arrays rest, positions, tets, fixed, grasped, grasped_offset; scalars
            youngs_modulus, poisson_ratio, density, gravity).
        scene: patch, liver, triangulation, or a mesh path (.obj/.stl/.ply/.msh/.vtk).
        gripper_offset_mm: DX,DY,DZ in mm, once per gripper in order (missing grippers stay put).
        no_gravity: switch gravity off.
        youngs_modulus: override the scene's Young's modulus, Pa.
        device: cpu or cuda.
        tolerance_mm: stop when the largest node motion in one step is below this (mm).
        max_steps: give up after this many steps.
    """
    from sim.scenes import make_scene
    from sim.settle import settle

    sc = make_scene(scene)
    G = len(sc.gripper_points)
    if len(gripper_offset_mm) > G:
        raise SystemExit(f"error: {len(gripper_offset_mm)} gripper offsets given but scene {scene!r} has {G} grippers")
    offsets = np.zeros((G, 3))
    for g, text in enumerate(gripper_offset_mm):
        offsets[g] = parse_vector_mm(text, "--gripper-offset-mm") * 1e-3
    res = settle(sc, offsets, gravity=not no_gravity, youngs_modulus=youngs_modulus, device=device,
                 tolerance=tolerance_mm * 1e-3, max_steps=max_steps)  # fmt: skip
    res.save(str(out))
    motion_mm = res.final_motion * 1e3
    if res.converged:
        print(
            f"converged after {res.steps} steps (last step moved {motion_mm:.2e} mm < {tolerance_mm:g} mm); wrote {out}"
        )
        return 0
    print(f"did NOT converge in {res.steps} steps (last step moved {motion_mm:.2e} mm); wrote {out}")
    return 1

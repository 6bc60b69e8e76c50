"""``tissue-mppi settle``: static equilibrium of a scene with displaced grippers, written to .npz."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from app.mesh_flags import MeshArg, MeshFlags, given, mesh_scene_from_flags
from app.units import parse_vector_mm


def settle_cmd(
    out: Path,
    scene: str = "patch",
    gripper_offset_mm: Annotated[list[str], tyro.conf.UseAppendAction] = [],  # noqa: B006
    gravity: bool = True,
    youngs_modulus: float | None = None,
    device: str = "cpu",
    tolerance_mm: float = 1e-4,
    max_steps: int = 4000,
    mesh_flags: MeshArg = MeshFlags(),  # noqa: B008 (a frozen dataclass: tyro's flags)
) -> int:
    """Settle SCENE to static equilibrium with each gripper moved by an offset; write an .npz.

    Args:
        out: output .npz (arrays rest, positions, tets, fixed, grasped, grasped_offset; scalars
            youngs_modulus, poisson_ratio, density, gravity); .npz is added when it has no extension.
        scene: patch, liver, triangulation, or a mesh path (.obj/.stl/.ply/.msh/.vtk/.vtu); --mesh FILE with its
            --unit, --up, ... instead reads any organ mesh (docs/own_organ.md).
        gripper_offset_mm: DX,DY,DZ in mm, once per gripper in order (missing grippers stay put); the moved
            gripper must stay inside the scene's workspace.
        gravity: gravity on (--no-gravity switches it off).
        youngs_modulus: override the scene's Young's modulus, Pa (10 to 1e8).
        device: cpu, cuda or cuda:N.
        tolerance_mm: stop when the largest node motion in one step is below this (mm, > 0).
        max_steps: give up after this many steps (>= 1).
    """
    from sim.checks import check_device, check_in_box, check_youngs_modulus
    from sim.files import output_path

    out = output_path(out, ".npz", "--out")  # before anything runs
    check_device(device)
    if youngs_modulus is not None:
        check_youngs_modulus(youngs_modulus, "--youngs-modulus")
    if not np.isfinite(tolerance_mm) or tolerance_mm <= 0:
        raise SystemExit(f"error: --tolerance-mm must be a number > 0 (mm), got {tolerance_mm!r}")
    if max_steps < 1:
        raise SystemExit(f"error: --max-steps must be >= 1, got {max_steps}")

    from sim.scenes import make_scene
    from sim.settle import settle

    sc = mesh_scene_from_flags(mesh_flags) if given(mesh_flags) else make_scene(scene)
    if given(mesh_flags):
        from sim.mesh_scene import mesh_report

        print(mesh_report(sc.source), flush=True)  # what was read, its size and the tetrahedralisation's quality
    G = len(sc.gripper_points)
    if len(gripper_offset_mm) > G:
        raise SystemExit(f"error: {len(gripper_offset_mm)} gripper offsets given but scene {scene!r} has {G} grippers")
    offsets = np.zeros((G, 3))
    for g, text in enumerate(gripper_offset_mm):
        offsets[g] = parse_vector_mm(text, "--gripper-offset-mm") * 1e-3
        check_in_box(sc.gripper_points[g] + offsets[g], sc.workspace, f"--gripper-offset-mm {text}: gripper {g + 1} at")
    try:
        res = settle(sc, offsets, gravity=gravity, youngs_modulus=youngs_modulus, device=device,
                     tolerance=tolerance_mm * 1e-3, max_steps=max_steps)  # fmt: skip
    except FloatingPointError as e:
        raise SystemExit(f"error: {e}: the scene cannot hold this load; nothing written") from None
    res.save(out)
    motion_mm = res.final_motion * 1e3
    if res.converged:
        print(
            f"converged after {res.steps} steps (last step moved {motion_mm:.2e} mm < {tolerance_mm:g} mm); wrote {out}"
        )
        return 0
    print(f"did NOT converge in {res.steps} steps (last step moved {motion_mm:.2e} mm); wrote {out}")
    return 1

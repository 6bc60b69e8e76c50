"""The settle check of a scene made from a ``[mesh]`` description: settled under gravity with its grippers held
still, it must start within its safety limits; if it does not, ``check_settled`` refuses it (``ScenarioError``) with
one line that says which limit, where (the tet's position, the nearest fixed region, tie or gripper) and what to
change, instead of starting a run that can only stall.

Lengths in messages are mm; strain is the maximum principal true strain of the tet (``Plant.diagnostics``).
"""

from __future__ import annotations

import numpy as np

from control.scenario import ScenarioError


def _mm(p) -> list[float]:
    return [round(float(x) * 1e3, 1) + 0.0 for x in np.asarray(p, float).reshape(-1)]


def named_holds(scene) -> list[tuple[str, np.ndarray]]:
    """(name, nodes) of every fixed region and tie of a ``[mesh]`` scene (``mesh.fixed[0]``, ``mesh.ties[0]``)."""
    spec = scene.source
    if spec is None:
        return []
    from sim.mesh_scene import place_mesh

    placed = place_mesh(spec)
    out = [(f"{r.name} ({r.describe()})", r.nodes(placed.mesh.nodes, placed.groups)) for r in spec.fixed]
    out += [(f"{t.region.name} ({t.region.describe()})", t.region.nodes(placed.mesh.nodes, placed.groups))
            for t in spec.ties]  # fmt: skip
    return out


def _where(scene, model, positions: np.ndarray, tet: int) -> tuple[str, str]:
    """(where the tet is, what to change there) for the tet ``tet`` of ``model`` (its colour order)."""
    centre = positions[model.tets_np[tet]].mean(axis=0)
    at = f"at {_mm(centre)} mm"
    grips = np.asarray(scene.gripper_points, float).reshape(-1, 3)
    holds = [(name, np.linalg.norm(positions[nodes] - centre, axis=1).min()) for name, nodes in named_holds(scene)]
    near_grip = np.linalg.norm(grips - centre, axis=1) if len(grips) else np.zeros(0)
    nearest_hold = min(holds, key=lambda h: h[1]) if holds else None
    if len(near_grip) and (nearest_hold is None or near_grip.min() < nearest_hold[1]):
        g = int(np.argmin(near_grip))
        return (f"{at}, {near_grip[g] * 1e3:.0f} mm from gripper {g + 1}",
                "the gripper carries the tissue's weight there: grasp nearer a fixed region or the support, or hold "
                "more tissue (mesh.grasp_radius_mm)")  # fmt: skip
    if nearest_hold is not None:
        name, d = nearest_hold
        return (f"{at}, {d * 1e3:.0f} mm from {name}",
                "the tissue hangs from it: widen it, rest the tissue on a support under it ([mesh.support] "
                "height_mm) or tie it ([[mesh.ties]]) rather than clamp a small patch, or make the tissue stiffer "
                "(mesh.youngs_modulus)")  # fmt: skip
    return at, "fix or support more of the tissue ([[mesh.fixed]], [mesh.support]) or make it stiffer"


def check_settled(plant, task) -> None:
    """Refuse a ``[mesh]`` scene whose settled plant starts over ``task``'s strain or force limit (module
    docstring); other scenes pass unchecked. ``plant``: settled (``Plant(settle=True)``)."""
    scene = plant.scene
    if scene.source is None:
        return
    d = plant.diagnostics()
    model = plant.model
    x = plant.positions()
    problems = []
    if not plant.settled:
        problems.append("it does not come to rest under gravity (it slides or swings): fix or tie more of it, or "
                        "give the support more friction")  # fmt: skip
    if d.peak_strain > task.strain_limit:
        strain = np.where(model.tet_strain_monitored_np > 0, d.tet_strain, -np.inf)
        where, fix = _where(scene, model, x, int(np.argmax(strain)))
        problems.append(f"strain {d.peak_strain:.3g} > limit {task.strain_limit:g} {where}: {fix}")
    jaw, jaw_limit = getattr(d, "max_jaw_strain", None), getattr(task, "jaw_strain_limit", None)
    if jaw is not None and jaw_limit is not None and jaw > jaw_limit:
        problems.append(f"the grasped tissue's strain {jaw:.3g} > jaw strain limit {jaw_limit:g} under gripper "
                        f"{int(np.argmax(d.jaw_strain)) + 1}: the gripper carries the tissue's weight there: grasp "
                        "nearer a fixed region or the support, or hold more tissue (mesh.grasp_radius_mm)")  # fmt: skip
    if d.max_force > task.force_limit:
        g = int(np.argmax(np.linalg.norm(d.gripper_force, axis=1)))
        weight = float(model.node_mass_np[: len(x)].sum()) * 9.81
        problems.append(f"gripper {g + 1} at {_mm(scene.gripper_points[g])} mm holds {d.max_force:.2f} N > limit "
                        f"{task.force_limit:g} N (the tissue weighs {weight:.2f} N): grasp nearer what holds it, or "
                        "fix or support more of the tissue")  # fmt: skip
    if problems:
        raise ScenarioError(f"scene {scene.name!r} starts over its limits after settling under gravity: "
                            + "; ".join(problems))  # fmt: skip


def check_session(session) -> None:
    """The settle check of the web app's session (its plant settled, the limits of its settings): a ``[mesh]``
    scene over its limits ends ``serve`` with one line (``SystemExit``) instead of starting."""
    from types import SimpleNamespace

    from control.loop import TASK_SETTINGS

    limits = SimpleNamespace(**{name: session.settings.get("task", name) for name in TASK_SETTINGS})
    try:
        check_settled(session.plant, limits)
    except ScenarioError as e:
        raise SystemExit(f"error: {e}") from None

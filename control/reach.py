"""What the plant can reach: drive the true tissue (``control.Plant``) straight toward goals for its target points with
a resolved-rate controller and report how far it got within the strain and force limits.

This is a feasibility probe, not the controller: the grippers move by ``J^+ (goal - y)`` at the rate limit, where the
Jacobian J (target motion per gripper motion, (3P, 3G)) starts at the identity scaled by ``initial_gain`` and is
corrected by Broyden's rule from every step the plant takes. A goal counts as reached once every target is within
the tolerance of it, with the plant's monitored strain and gripper force within their limits all the way. Used to
choose the shipped goals (``docs/experiments/make_goals.py``), to draw the reachable envelope
(``docs/experiments/envelope.py``) and by the app to warn about a goal out of reach before autonomy runs into a
limit. Lengths in m, forces in N.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.plant import Plant

STALL_STEPS = 12  # steps without 0.5 mm of progress toward the goal: it is out of reach


@dataclass
class ReachResult:
    """How one drive toward goals ended. Lengths in m, forces in N."""

    reached: bool
    why: str  # "reached", "strain limit", "jaw strain limit", "force limit", "stalled", "workspace" or "steps"
    steps: int
    final_error: np.ndarray  # (P,) m, |y - goal| at the end
    peak_strain: float  # plant, monitored tets, over the drive
    peak_jaw: float  # plant, the largest jaw strain over the drive
    peak_force: float  # N, largest gripper reaction force over the drive
    gripper_travel: np.ndarray  # (G, 3) m, gripper displacement at the end
    error_history: list[float] = field(default_factory=list)  # (steps,) m, max over targets


def drive_to(
    plant: Plant,
    tet: np.ndarray,
    weights: np.ndarray,
    goals: np.ndarray,
    *,
    tolerance: float = 0.0025,
    strain_limit: float = 0.2,
    force_limit: float = np.inf,
    jaw_strain_limit: float = np.inf,
    rate_limit: float = 0.0025,
    max_steps: int = 120,
    initial_gain: float = 0.8,
    settle_steps: int = 10,
) -> ReachResult:
    """Drive ``plant`` (from its current state) until its targets (embedded: ``tet`` (P,), ``weights`` (P, 4)) are
    within ``tolerance`` of ``goals`` (P, 3) m, or a limit is reached. The plant is left where the drive ended.

    A limit counts when the plant's measured strain or force exceeds it; the step that exceeded it ends the drive
    (``reached`` False). ``settle_steps`` further steps with the grippers held check that a reached state stays.
    """
    goals = np.asarray(goals, float).reshape(-1, 3)
    P, G = len(goals), plant.num_grippers
    lo, hi = (np.asarray(b, float) for b in plant.scene.workspace)
    mask = np.array([1.0, 1.0, 0.0]) if plant.scene.planar else np.ones(3)
    J = np.zeros((3 * P, 3 * G))
    for p in range(P):  # start: every target follows every gripper a little, its own most
        for g in range(G):
            J[3 * p : 3 * p + 3, 3 * g : 3 * g + 3] = np.eye(3) * (initial_gain if (p % G) == g else 0.2 * initial_gain)
    g0 = plant.gripper_positions()
    u = g0.copy()
    y = plant.points(tet, weights)
    d0 = plant.diagnostics()
    peak_s, peak_j, peak_f = d0.peak_strain, d0.max_jaw_strain, 0.0
    best, since_best, history = np.inf, 0, []

    def result(reached: bool, why: str, steps: int) -> ReachResult:
        err = np.linalg.norm(plant.points(tet, weights) - goals, axis=1)
        return ReachResult(reached, why, steps, err, float(peak_s), float(peak_j), float(peak_f),
                           plant.gripper_positions() - g0, history)  # fmt: skip

    for step in range(1, max_steps + 1):
        e = (goals - y).reshape(-1)
        du = (np.linalg.pinv(J, rcond=1e-3) @ e).reshape(G, 3) * mask
        n = np.linalg.norm(du, axis=1, keepdims=True)
        du *= np.minimum(1.0, rate_limit / np.maximum(n, 1e-12))
        target = np.clip(u + du, lo, hi)
        du = target - u
        plant.step(target)
        u = target
        y_new = plant.points(tet, weights)
        dy = (y_new - y).reshape(-1)
        dv = du.reshape(-1)
        if dv @ dv > 1e-12:  # Broyden: J <- J + (dy - J dv) dv^T / |dv|^2
            J += np.outer(dy - J @ dv, dv) / (dv @ dv)
        y = y_new
        diag = plant.diagnostics()
        s, fmax = diag.peak_strain, diag.max_force
        peak_s, peak_j, peak_f = max(peak_s, s), max(peak_j, diag.max_jaw_strain), max(peak_f, fmax)
        err = float(np.linalg.norm(y - goals, axis=1).max())
        history.append(err)
        if s > strain_limit:
            return result(False, "strain limit", step)
        if diag.max_jaw_strain > jaw_strain_limit:
            return result(False, "jaw strain limit", step)
        if fmax > force_limit:
            return result(False, "force limit", step)
        if err < tolerance:
            for _ in range(settle_steps):  # hold still: the tissue must stay there
                plant.step(u)
                diag = plant.diagnostics()
                peak_s, peak_f = max(peak_s, diag.peak_strain), max(peak_f, diag.max_force)
                peak_j = max(peak_j, diag.max_jaw_strain)
            y = plant.points(tet, weights)
            ok = float(np.linalg.norm(y - goals, axis=1).max()) < tolerance
            if peak_s > strain_limit or peak_f > force_limit or peak_j > jaw_strain_limit:
                why = (
                    "strain limit"
                    if peak_s > strain_limit
                    else "force limit"
                    if peak_f > force_limit
                    else "jaw strain limit"
                )
                return result(False, why, step)
            if ok:
                return result(True, "reached", step)
        if err < best - 0.0005:
            best, since_best = err, 0
        else:
            since_best += 1
            if since_best >= STALL_STEPS:
                at_wall = np.any((u <= lo + 1e-6) | (u >= hi - 1e-6))
                return result(False, "workspace" if at_wall else "stalled", step)
    return result(False, "steps", max_steps)


def reach_along(
    plant: Plant,
    tet: np.ndarray,
    weights: np.ndarray,
    direction: np.ndarray,
    distances: np.ndarray,
    **limits,
) -> tuple[float, list[ReachResult]]:
    """March one target (P = 1) along ``direction`` (3,) through goal offsets ``distances`` (D,) m (increasing),
    each drive starting where the last ended. Returns the largest distance reached (0 if none) and the results."""
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    y0 = plant.points(tet, weights)[0]
    results, best = [], 0.0
    for r in np.asarray(distances, float):
        res = drive_to(plant, tet, weights, (y0 + r * d)[None], **limits)
        results.append(res)
        if not res.reached:
            break
        best = float(r)
    return best, results


class ReachProbe:
    """A shadow of a plant (same scene, material and solver, its own state) that checks whether goals are in reach
    from the plant's current state without touching it (the app asks before autonomy starts).

    Args:
        plant: the plant to shadow (read, never stepped).
    """

    def __init__(self, plant: Plant) -> None:
        self.source = plant
        self.shadow = Plant(plant.scene, device=plant.device, dt=plant.dt, substeps=plant.solver.substeps,
                            iterations=plant.solver.iterations, settle=False)  # fmt: skip

    def check(self, task, *, rate_limit: float = 0.0025, max_steps: int = 80) -> ReachResult:
        """Drive the shadow from the plant's current state toward ``task``'s goals (its tolerance and limits)."""
        self.shadow.state.assign(self.source.state)
        return drive_to(self.shadow, task.point_tet, task.point_weights, task.goals, tolerance=task.tolerance,
                        strain_limit=task.strain_limit, force_limit=task.force_limit, rate_limit=rate_limit,
                        jaw_strain_limit=task.jaw_strain_limit,
                        max_steps=max_steps, settle_steps=0)  # fmt: skip


def describe_reach(result: ReachResult, goals_mm: np.ndarray) -> str:
    """One sentence on a probe that did not reach its goals (what stopped it and how far each target was left)."""
    why = {"strain limit": "the tissue reaches the strain limit", "force limit": "the gripper force reaches its limit",
           "stalled": "the targets stop coming closer", "workspace": "a gripper reaches the workspace's edge",
           "steps": "it runs out of steps"}.get(result.why, result.why)  # fmt: skip
    left = ", ".join(f"{e * 1e3:.0f}" for e in result.final_error)
    return (
        f"driven straight toward its goal, {why} with the targets still {left} mm away "
        f"(goals {', '.join(f'{g:.0f}' for g in goals_mm)} mm from them at the start)"
    )

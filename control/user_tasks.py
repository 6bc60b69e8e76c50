"""User-like tasks: random targets and goals of the kind a user of the app sets, for a scene and a seed.

A user clicks some point of the tissue and drags its goal somewhere; the shipped scenarios were chosen for the
scene's own grasp. A suite draws ``count`` tasks from one of ``DISTRIBUTIONS``:

* ``up60``: the target is a display-surface vertex of the upper surface (outward normal within 60 degrees of +z)
  at least ``MIN_CLEARANCE`` (20 mm) from every clamped and every tied node; its goal lies 15 to 35 mm away
  (uniform) in a direction uniform on the cap within 60 degrees of straight up.
* ``above``: the same targets; the goal direction uniform on the whole sphere, kept only if the goal lies at least
  ``SUPPORT_CLEARANCE`` (5 mm) above the support and inside the workspace (a user may push, pull sideways or lift).
* ``near``: as ``up60``, the goal 5 to 15 mm away (``NEAR_DISTANCE``): what one grasp moves within the strain limit.

The distance is from the target as a user sees it: in the tissue settled on the scene's own grasp. Each task is a
scenario table (``control.scenario`` reads it: ``scene``, ``description``, ``targets`` with the vertex and the
absolute ``goal`` in m, that point plus the offset): a goal stays where it was set whatever grasp then moves the
tissue (a grasp elsewhere settles the tissue differently, and an offset taken again would be another goal). A task
names no grippers, so a run uses the scene's preselected grasp unless the caller adds ``[[grippers]] point =
"auto"`` (``with_grasp``). The draw depends only on the scene, its settled plant and the seed
(``numpy.random.default_rng(seed)``; a goal on CUDA differs from the CPU's by the settled plants' rounding).
Lengths in m inside, mm in the descriptions.
"""

from __future__ import annotations

import numpy as np

from sim import default_device
from sim.scenes import Scene, make_scene

DISTRIBUTIONS = ("up60", "above", "near")
MIN_CLEARANCE = 0.02  # m: a target keeps this far from every clamped and tied node
GOAL_DISTANCE = (0.015, 0.035)  # m: the goal's distance from the target's rest position
NEAR_DISTANCE = (0.005, 0.015)  # m: the same for ``near``
UP_CONE_DEG = 60.0  # up60: goal directions within this angle of +z; also what counts as the upper surface
SUPPORT_CLEARANCE = 0.005  # m: a goal lies at least this far above the support


def upper_surface_vertices(scene: Scene, clearance: float = MIN_CLEARANCE) -> np.ndarray:
    """(K,) int: display-surface vertices of the upper surface (outward normal within ``UP_CONE_DEG`` of +z) at
    least ``clearance`` m from every clamped node and every node tied to a support, inside the workspace."""
    import trimesh

    surf = trimesh.Trimesh(scene.surface_vertices, scene.surface_faces, process=False)
    normals = np.asarray(surf.vertex_normals)
    v = np.asarray(scene.surface_vertices, float)
    up = normals[:, 2] >= np.cos(np.radians(UP_CONE_DEG))
    att = scene.attachments
    held = np.unique(np.concatenate([np.asarray(scene.fixed, int).ravel(), np.asarray(att.nodes_a, int).ravel()]))
    far = np.ones(len(v), bool)
    if len(held):
        x = scene.mesh.nodes[held]
        for i in range(0, len(v), 512):  # (512, H) distances at a time
            far[i : i + 512] = np.linalg.norm(v[i : i + 512, None] - x[None], axis=2).min(axis=1) >= clearance
    lo, hi = (np.asarray(b, float) for b in scene.workspace)
    inside = np.all((v >= lo) & (v <= hi), axis=1)
    return np.flatnonzero(up & far & inside)


def settled_points(scene: Scene, vertices: np.ndarray, device: str = "cpu") -> np.ndarray:
    """(K, 3) m: display-surface vertices ``vertices`` (K,) where they lie in the scene's plant settled on its own
    grasp (the plant's default settings, on ``device``)."""
    from control.plant import Plant
    from control.task import Task

    plant = Plant(scene, device=device)
    vertices = np.asarray(vertices, int).reshape(-1)
    task = Task.from_vertices(scene, plant.model, vertices, np.zeros((len(vertices), 3)))
    return plant.points(task.point_tet, task.point_weights)


def _direction(rng: np.random.Generator, distribution: str) -> np.ndarray:
    """(3,) a unit vector: uniform on the cap within ``UP_CONE_DEG`` of +z (up60) or on the sphere (above)."""
    cos_min = -1.0 if distribution == "above" else np.cos(np.radians(UP_CONE_DEG))
    c = rng.uniform(cos_min, 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    s = np.sqrt(max(0.0, 1.0 - c * c))
    return np.array([s * np.cos(phi), s * np.sin(phi), c])


def user_tasks(scene: str, count: int, seed: int, distribution: str = "up60", device: str | None = None) -> list[dict]:
    """``count`` user-like tasks on the shipped scene ``scene`` (a name ``make_scene`` takes), drawn with ``seed``
    from ``distribution`` (module docstring), the plant settled on ``device`` (default: CUDA where there is a GPU,
    else the CPU). Each is a scenario table with one target; targets differ."""
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"distribution {distribution!r} is not one of {', '.join(DISTRIBUTIONS)}")
    if count < 1:
        raise ValueError(f"count = {count} must be at least 1")
    sc = make_scene(scene)
    candidates = upper_surface_vertices(sc)
    if len(candidates) < count:
        raise ValueError(f"scene {scene!r} has {len(candidates)} upper-surface vertices at least "
                         f"{MIN_CLEARANCE * 1e3:g} mm from its clamps and ties, fewer than {count}")  # fmt: skip
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, float) for b in sc.workspace)
    floor = sc.support_height + SUPPORT_CLEARANCE if np.isfinite(sc.support_height) else -np.inf
    tasks: list[dict] = []
    order = rng.permutation(candidates)
    seen = settled_points(sc, order, device or default_device())  # (K, 3) m: where the user sees each candidate
    for vertex, p in zip(order, seen, strict=True):
        for _ in range(100):  # redraw a goal outside the workspace or under the support
            offset = _direction(rng, distribution) * rng.uniform(*(NEAR_DISTANCE if distribution == "near" else
                                                                   GOAL_DISTANCE))  # fmt: skip
            goal = p + offset
            if goal[2] >= floor and np.all((goal >= lo) & (goal <= hi)):
                break
        else:
            continue
        k = len(tasks)
        off_mm = [round(float(x) * 1e3, 2) for x in offset]
        tasks.append({
            "scene": scene,
            "description": f"user-like task {k} ({distribution}, seed {seed}): vertex {int(vertex)}, goal "
                           f"{np.linalg.norm(offset) * 1e3:.1f} mm away (offset {off_mm} mm from where it rests)",
            "targets": [{"vertex": int(vertex), "goal": [round(float(x), 6) for x in goal]}],
        })  # fmt: skip
        if len(tasks) == count:
            break
    return tasks


def with_grasp(task: dict, points: list | str = "auto") -> dict:
    """``task`` with its grippers set: ``"auto"`` (grasp selection for the scene's grippers) or points (G, 3) m."""
    if isinstance(points, str):
        grippers = [{"point": points}]
    else:
        grippers = [{"point": [float(x) for x in p]} for p in np.asarray(points, float).reshape(-1, 3)]
    return {**task, "grippers": grippers}


def to_toml(task: dict) -> str:
    """A scenario file's text for one task table (the keys ``user_tasks`` and ``with_grasp`` write)."""
    lines = [f"# {task['description']}", f'scene = "{task["scene"]}"', f'description = "{task["description"]}"']
    for g in task.get("grippers", []):
        point = g["point"]
        lines += ["", "[[grippers]]", f'point = "{point}"' if isinstance(point, str) else f"point = {list(point)}"]
    for t in task["targets"]:
        lines += ["", "[[targets]]", f"vertex = {t['vertex']}"]
        lines += [f"goal = {t['goal']}"] if "goal" in t else [f"goal_offset_mm = {t['goal_offset_mm']}"]
    for section in ("safety", "run", "grasp", "controller"):
        if section in task:
            lines += ["", f"[{section}]"] + [f"{k} = {_toml_value(v)}" for k, v in task[section].items()]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    return repr(v)

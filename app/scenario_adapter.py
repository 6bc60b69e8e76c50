"""Scenario TOML -> what the app starts from (scene, panel settings, targets with goals, device).

Reads the keys of the scenario format (issue 3: ``scene``, ``[plant]``, ``[predictor]``,
``[[grippers]]``, ``[[targets]]``, ``[controller]``, ``[run]``). The controller package owns the
format and its full validation (``tissue-mppi run``); the app reads what it needs and refuses an
unknown key with a message naming it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ALLOWED = {
    "": {"scene", "plant", "predictor", "grippers", "targets", "controller", "run", "name", "description"},
    "plant": {"youngs_modulus", "poisson_ratio"},
    "predictor": {"stiffness_scale"},
    "grippers": {"point"},
    "targets": {"point", "vertex", "goal_offset_mm", "goal"},
    "controller": {"rollouts", "horizon", "temperature", "noise_std", "rate_limit", "noise_mm", "rate_limit_mm"},
    "run": {"tolerance_mm", "max_iterations", "seed", "device"},
}


def _check(table: dict, section: str, where: str) -> None:
    for k in table:
        if k not in ALLOWED[section]:
            raise SystemExit(f"error: {where}: unknown key {k!r} (allowed: {', '.join(sorted(ALLOWED[section]))})")


def _vec(value, key: str, path: Path) -> np.ndarray:
    a = np.asarray(value, float) if isinstance(value, list) else np.zeros(0)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise SystemExit(f"error: {path}: {key} must be three numbers [x, y, z], got {value!r}")
    return a


def read_scenario(path: Path) -> dict:
    """The scenario as plain Python (scene name, material, grippers (G, 3) m, targets [(point|vertex, goal)])."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SystemExit(f"error: scenario file {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise SystemExit(f"error: {path} is not valid TOML: {e}") from None
    _check(data, "", str(path))
    for sec in ("plant", "predictor", "controller", "run"):
        _check(data.get(sec, {}), sec, f"{path} [{sec}]")
    for sec in ("grippers", "targets"):
        for i, t in enumerate(data.get(sec, [])):
            _check(t, sec, f"{path} [[{sec}]] #{i + 1}")
    return data


def load_for_app(path: Path, settings, device: str | None):
    """-> (scene (name or Scene), Settings, [(rest point (3,) m, goal (3,) m)], device)."""
    import sim

    data = read_scenario(path)
    scene = sim.make_scene(str(data.get("scene", "patch")))
    if data.get("grippers"):
        scene = scene.with_grippers(np.stack([_vec(g.get("point"), "grippers.point", path) for g in data["grippers"]]))
    plant, pred, ctl, run = (data.get(k, {}) for k in ("plant", "predictor", "controller", "run"))
    changes = {}
    if "youngs_modulus" in plant:
        changes["youngs_modulus"] = float(plant["youngs_modulus"])
    if "stiffness_scale" in pred:
        changes["mismatch"] = float(pred["stiffness_scale"])
    keys = (("rollouts", "rollouts", 1), ("horizon", "horizon", 1), ("temperature", "temperature", 1.0),
            ("noise_std", "noise_mm", 1e3), ("noise_mm", "noise_mm", 1.0), ("rate_limit", "rate_limit_mm", 1e3),
            ("rate_limit_mm", "rate_limit_mm", 1.0))  # fmt: skip
    for k_file, k_set, scale in keys:
        if k_file in ctl:
            changes[k_set] = type(getattr(settings, k_set))(ctl[k_file] * scale)
    for k in ("tolerance_mm", "max_iterations", "seed"):
        if k in run:
            changes[k] = run[k]
    try:
        settings = dataclasses.replace(settings, **{k: v for k, v in changes.items() if k == "seed"})
        settings = settings.validated(**{k: v for k, v in changes.items() if k != "seed"})
    except ValueError as e:
        raise SystemExit(f"error: {path}: {e}") from None
    targets = []
    for i, t in enumerate(data.get("targets", [])):
        if "vertex" in t:
            v = int(t["vertex"])
            if not 0 <= v < len(scene.surface_vertices):
                raise SystemExit(f"error: {path}: targets #{i + 1} vertex {v} is not a surface vertex "
                                 f"(0..{len(scene.surface_vertices) - 1})")  # fmt: skip
            point = scene.surface_vertices[v]
        else:
            point = _vec(t.get("point"), f"targets #{i + 1} point", path)
        if "goal" in t:
            goal = _vec(t["goal"], f"targets #{i + 1} goal", path)
        else:
            offset = _vec(t.get("goal_offset_mm", [0.0, 0.0, 0.0]), f"targets #{i + 1} goal_offset_mm", path)
            goal = point + offset * 1e-3
        targets.append((point, goal))
    return scene, settings, targets, device or run.get("device") or sim.default_device()

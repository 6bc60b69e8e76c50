"""Scenario files: one TOML file describes one closed-loop run (scene, plant, predictor, grippers, targets).

``[[grippers]] point = "auto"`` lets grasp selection (``control.grasp``, settings in ``[grasp]``) choose that
gripper's grasp; ``[inclusion]`` (``center`` m, ``radius_mm``, ``factor``) makes a region of the plant stiffer,
unknown to the controller; ``[identification]`` (``enabled = true``) identifies the stiffness online.

Validation refuses an unknown key, a wrong type or an out-of-range value with a message naming the key
and what is allowed, and a target or gripper point far from the tissue with its distance. The keys, their
types, bounds and units are the settings of the config dataclasses (``SCHEMA``, from ``control.settings``).
Lengths in the file are m, except keys ending in ``_mm``; ``Scenario``'s sections keep the keys and values as
given, and ``control.settings.replace_from`` turns them into SI config fields; its points are SI.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from control.grasp import GraspConfig
from control.identify import IdentifyConfig
from control.loop import RunConfig
from control.mppi import MPPIConfig
from control.plant import PlantConfig
from control.settings import Setting, schema
from control.task import CostWeights, Task
from sim.scenes import SCENE_NAMES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
_NUM = (int, float)
MAX_GRIPPER_DISTANCE = 0.01  # m: a gripper point further than this from the tissue surface is refused


class ScenarioError(ValueError):
    """A scenario that cannot be run; the message names the key and what is allowed."""


# section -> scenario key -> its ``Setting`` (control/settings.py), from the config dataclasses' field metadata
SECTIONS = ("plant", "predictor", "controller", "cost", "safety", "run", "identification", "grasp")
_ALL = schema(PlantConfig, MPPIConfig, CostWeights, Task, RunConfig, IdentifyConfig, GraspConfig)
SCHEMA: dict[str, dict[str, Setting]] = {section: _ALL[section] for section in SECTIONS}
TOP_KEYS = ("scene", "mesh", "description", *SCHEMA, "grippers", "targets", "inclusion")
GRIPPER_KEYS = ("point", "point_mm")
INCLUSION_KEYS = ("center", "radius_mm", "factor")
TARGET_KEYS = ("point", "vertex", "goal", "goal_offset_mm")


@dataclass
class TargetSpec:
    point: np.ndarray | None  # (3,) m, material point at rest
    vertex: int | None  # display-surface vertex index
    goal: np.ndarray | None  # (3,) m absolute
    goal_offset: np.ndarray | None  # (3,) m relative to the target in the settled plant


@dataclass
class Scenario:
    """A validated scenario (SI units). Sections are plain dicts of the validated keys given in the file."""

    scene: str
    grippers: np.ndarray  # (G, 3) m, or (0, 3) for the scene's default grippers; NaN rows: "auto"
    targets: list[TargetSpec]
    plant: dict = field(default_factory=dict)
    predictor: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    cost: dict = field(default_factory=dict)
    safety: dict = field(default_factory=dict)
    run: dict = field(default_factory=dict)
    identification: dict = field(default_factory=dict)
    grasp: dict = field(default_factory=dict)
    description: str = ""
    path: str = ""
    inclusion: dict | None = None  # {"center": (3,) m, "radius": m, "factor": -}: a stiffer region of the plant
    mesh: object | None = None  # sim.mesh_spec.MeshSpec: the scene is the [mesh] section's (``scene`` is its name)

    @property
    def auto_grippers(self) -> list[int]:
        """Indices of the grippers whose grasp is selected (``point = "auto"``)."""
        return [i for i, p in enumerate(self.grippers) if not np.all(np.isfinite(p))]

    def with_overrides(self, **kw) -> Scenario:
        """A copy with ``run``/``controller`` keys replaced (None values are ignored), validated."""
        values: dict[str, dict] = {}
        for key, value in kw.items():
            if value is None:
                continue
            section = "run" if key in SCHEMA["run"] else "controller" if key in SCHEMA["controller"] else None
            if section is None:
                allowed = sorted({*SCHEMA["run"], *SCHEMA["controller"]})
                raise ScenarioError(f"cannot override {key!r}: allowed are {allowed}")
            values.setdefault(section, {})[key] = value
        return self.with_settings(values)

    def with_settings(self, values: dict[str, dict]) -> Scenario:
        """A copy with settings replaced: ``values`` is section -> scenario key -> value, as a scenario file gives
        them (display units: mm where the key ends in ``_mm``); each is validated by its description. None for a
        setting that may be None removes the file's value (its default applies)."""
        changed = {}
        for section, table in values.items():
            if section not in SCHEMA:
                raise ScenarioError(f"unknown section [{section}]; allowed: {', '.join(SCHEMA)}")
            merged = dict(getattr(self, section))
            for key, value in table.items():
                if key not in SCHEMA[section]:
                    raise ScenarioError(f"unknown key {section}.{key!r}; allowed in [{section}]: "
                                        f"{', '.join(SCHEMA[section])}")  # fmt: skip
                if value is None and SCHEMA[section][key].optional:
                    merged.pop(key, None)  # its default (None: it follows something else)
                else:
                    merged[key] = check_setting(section, key, value)
            changed[section] = merged
        return dataclasses.replace(self, **changed)

    @property
    def device(self) -> str:
        return self.run.get("device", "cpu")


# ---------------------------------------------------------------------------------------------------


def check_setting(section: str, key: str, value):
    """``value`` of ``section.key`` as given (display units) if its setting allows it; else a ScenarioError."""
    spec = SCHEMA[section][key]
    name = f"{section}.{key}"
    if value is None or not spec.kind_ok(value):
        kind = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}[spec.kind]
        raise ScenarioError(f"{name} must be {kind}, got {value!r} ({type(value).__name__})")
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(f"{name} = {value!r} is not allowed: must be {spec.allowed_text()}")
    if not spec.in_range(spec.to_si(value)):
        raise ScenarioError(f"{name} = {value!r} is out of range: must be {spec.allowed_text()}")
    return value


def _vector(value, name: str) -> np.ndarray:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(v, _NUM) and not isinstance(v, bool) for v in value)
    ):
        raise ScenarioError(f"{name} must be a list of three numbers [x, y, z], got {value!r}")
    arr = np.asarray(value, float)
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{name} must be finite, got {value!r}")
    return arr


def _table_list(data: dict, key: str) -> list[dict]:
    items = data.get(key, [])
    if not isinstance(items, list) or not all(isinstance(t, dict) for t in items):
        raise ScenarioError(f"{key} must be an array of tables ([[{key}]] ...), got {type(items).__name__}")
    return items


def parse_scenario(data: dict, path: str = "") -> Scenario:
    """Validate a scenario given as a dict (the parsed TOML)."""
    unknown = [k for k in data if k not in TOP_KEYS]
    if unknown:
        raise ScenarioError(f"unknown key {unknown[0]!r} at the top level; allowed: {', '.join(TOP_KEYS)}")
    mesh = _mesh(data, path)
    if mesh is not None and "scene" in data:
        raise ScenarioError("give either scene = ... or a [mesh] section, not both")
    scene = mesh.scene_name if mesh is not None else data.get("scene", "patch")
    if not isinstance(scene, str) or not scene:
        raise ScenarioError(f"scene must be a string (one of {', '.join(SCENE_NAMES)}, or a mesh path), got {scene!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ScenarioError(f"description must be a string, got {description!r}")
    sections = {}
    for section, spec in SCHEMA.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"[{section}] must be a table, got {table!r}")
        for key in table:
            if key not in spec:
                raise ScenarioError(f"unknown key {section}.{key!r}; allowed in [{section}]: {', '.join(spec)}")
        sections[section] = {key: check_setting(section, key, value) for key, value in table.items()}
    grippers = []
    for i, g in enumerate(_table_list(data, "grippers")):
        for key in g:
            if key not in GRIPPER_KEYS:
                raise ScenarioError(f"unknown key grippers[{i}].{key!r}; allowed: {', '.join(GRIPPER_KEYS)}")
        if "point_mm" in g:
            if "point" in g:
                raise ScenarioError(f"grippers[{i}] needs one of point (m) or point_mm, not both")
            grippers.append(_vector(g["point_mm"], f"grippers[{i}].point_mm") * 1e-3)
            continue
        if "point" not in g:
            raise ScenarioError(f'grippers[{i}] needs point = [x, y, z] (m), point_mm = [x, y, z] or point = "auto"')
        if g["point"] == "auto":
            grippers.append(np.full(3, np.nan))
            continue
        if isinstance(g["point"], str):
            raise ScenarioError(f'grippers[{i}].point must be [x, y, z] (m) or "auto", got {g["point"]!r}')
        grippers.append(_vector(g["point"], f"grippers[{i}].point"))
    targets = []
    raw_targets = _table_list(data, "targets")
    if not raw_targets:
        raise ScenarioError(
            "a scenario needs at least one [[targets]] table with point or vertex, and goal or goal_offset_mm"
        )
    for i, t in enumerate(raw_targets):
        for key in t:
            if key not in TARGET_KEYS:
                raise ScenarioError(f"unknown key targets[{i}].{key!r}; allowed: {', '.join(TARGET_KEYS)}")
        if ("point" in t) == ("vertex" in t):
            raise ScenarioError(f"targets[{i}] needs exactly one of point = [x, y, z] (m) or vertex = N")
        if ("goal" in t) == ("goal_offset_mm" in t):
            raise ScenarioError(
                f"targets[{i}] needs exactly one of goal = [x, y, z] (m) or goal_offset_mm = [dx, dy, dz]"
            )
        vertex = t.get("vertex")
        if vertex is not None and (not isinstance(vertex, int) or isinstance(vertex, bool) or vertex < 0):
            raise ScenarioError(f"targets[{i}].vertex must be an integer >= 0, got {vertex!r}")
        targets.append(TargetSpec(
            point=_vector(t["point"], f"targets[{i}].point") if "point" in t else None,
            vertex=vertex,
            goal=_vector(t["goal"], f"targets[{i}].goal") if "goal" in t else None,
            goal_offset=_vector(t["goal_offset_mm"], f"targets[{i}].goal_offset_mm") * 1e-3
            if "goal_offset_mm" in t else None,
        ))  # fmt: skip
    return Scenario(scene=scene, grippers=np.array(grippers, float).reshape(-1, 3), targets=targets,
                    description=description, path=path, inclusion=_inclusion(data), mesh=mesh,
                    **sections)  # fmt: skip


def _mesh(data: dict, path: str):
    """The ``[mesh]`` section as a ``sim.mesh_spec.MeshSpec`` (its file relative to the scenario's folder), or None."""
    if "mesh" not in data:
        return None
    from sim.mesh_spec import MeshSpecError, parse_mesh_spec

    try:
        return parse_mesh_spec(data["mesh"], Path(path).resolve().parent if path else None)
    except MeshSpecError as e:
        raise ScenarioError(str(e)) from None


def _inclusion(data: dict) -> dict | None:
    """The ``[inclusion]`` table (center m, radius_mm, factor) in SI, or None."""
    table = data.get("inclusion")
    if table is None:
        return None
    if not isinstance(table, dict):
        raise ScenarioError(f"[inclusion] must be a table, got {table!r}")
    for key in table:
        if key not in INCLUSION_KEYS:
            raise ScenarioError(f"unknown key inclusion.{key!r}; allowed in [inclusion]: {', '.join(INCLUSION_KEYS)}")
    missing = [k for k in INCLUSION_KEYS if k not in table]
    if missing:
        raise ScenarioError(f"[inclusion] needs {', '.join(missing)} (center = [x, y, z] m, radius_mm, factor)")
    for key, lo, hi in (("radius_mm", 0.0, 500.0), ("factor", 0.0, 1000.0)):
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, _NUM) or not lo < v <= hi:
            raise ScenarioError(f"inclusion.{key} = {v!r} is not allowed: must be a number in ({lo:g}, {hi:g}]")
    return {
        "center": _vector(table["center"], "inclusion.center"),
        "radius": float(table["radius_mm"]) * 1e-3,
        "factor": float(table["factor"]),
    }


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; a bare name (e.g. ``patch_1``) means a shipped scenario."""
    p = Path(path)
    if not p.exists() and not p.suffix and (SCENARIO_DIR / f"{p.name}.toml").exists():
        p = SCENARIO_DIR / f"{p.name}.toml"
    if not p.exists():
        shipped = ", ".join(sorted(q.stem for q in SCENARIO_DIR.glob("*.toml")))
        raise ScenarioError(f"scenario file {str(path)!r} does not exist (shipped scenarios: {shipped})")
    if not p.is_file():
        raise ScenarioError(f"scenario path {str(path)!r} is {'a directory' if p.is_dir() else 'not a file'}; "
                            "give a .toml file")  # fmt: skip
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not a text file (a scenario is a UTF-8 TOML file)") from None
    except OSError as e:
        raise ScenarioError(f"{p}: cannot be read ({e.strerror or e})") from None
    return parse_scenario(data, str(p))


def shipped_scenarios() -> list[Path]:
    """The scenario files shipped with the package."""
    return sorted(SCENARIO_DIR.glob("*.toml"))

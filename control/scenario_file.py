"""Writing a scenario file: the scene as it is (a ``[mesh]`` section, or the shipped scene's name), its grippers,
its targets and goals, and the settings that differ from the device's defaults, as TOML that ``load_scenario``
reads back to the same scene and settings (the web app's "Save scenario").

TOML is written here (the standard library reads it but does not write it): strings, numbers, booleans, lists of
them, tables and arrays of tables, which is all a scenario holds.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from control.identify import IdentifyConfig
from control.loop import LoopSettings, RunConfig
from control.mppi import MPPIConfig
from control.plant import PlantConfig
from control.settings import describe
from control.task import CostWeights, Task
from sim.files import atomic_write

_GROUPS = (("mppi", MPPIConfig), ("plant", PlantConfig), ("run", RunConfig), ("task", Task),
           ("identify", IdentifyConfig))  # fmt: skip


def settings_tables(settings: LoopSettings) -> dict[str, dict]:
    """Scenario section -> key -> value (display units: mm for ``*_mm``) of every setting that differs from
    ``LoopSettings.for_device`` of its device, and the device itself."""
    base = LoopSettings.for_device(settings.run.device)
    out: dict[str, dict] = {}
    for group, cls in _GROUPS:
        for name, spec in describe(cls).items():
            if not spec.section:
                continue
            value, default = settings.get(group, name), base.get(group, name)
            if value is None or (value == default and not (group == "run" and name == "device")):
                continue
            out.setdefault(spec.section, {})[spec.scenario_key] = _plain(spec.to_display(value))
    for name, spec in describe(CostWeights).items():
        value = getattr(settings.weights, name)
        if spec.section and value is not None and value != getattr(base.weights, name):
            out.setdefault(spec.section, {})[spec.scenario_key] = _plain(spec.to_display(value))
    return out


def _plain(v):
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


def scenario_document(scene, settings: LoopSettings, targets: list[tuple[int | None, np.ndarray, np.ndarray]],
                      folder: Path | None = None, description: str = "") -> dict:  # fmt: skip
    """The scenario of ``scene`` (its ``source`` MeshSpec as ``[mesh]``, else ``scene = name``) with its grippers,
    ``targets`` as (display vertex or None, rest point (3,) m, goal (3,) m) and ``settings``; ``folder``: where the
    file goes (the mesh file is written relative to it where it can be)."""
    doc: dict = {}
    if description:
        doc["description"] = description
    if scene.source is not None:
        doc["mesh"] = scene.source.to_toml(relative_to=folder)
    else:
        doc["scene"] = scene.name
    doc.update(settings_tables(settings))
    doc["grippers"] = [{"point_mm": [round(float(x) * 1e3, 4) for x in p]} for p in scene.gripper_points]
    doc["targets"] = []
    for vertex, rest, goal in targets:
        t = {"vertex": int(vertex)} if vertex is not None else {"point": [float(x) for x in rest]}
        t["goal"] = [round(float(x), 7) for x in goal]
        doc["targets"].append(t)
    return doc


def save_scenario(path: str | Path, doc: dict) -> Path:
    """Write ``doc`` (``scenario_document``) to ``path`` as TOML, atomically."""
    return atomic_write(path, dumps_toml(doc))


# ---------------------------------------------------------------------------------------------------- TOML
def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"a scenario cannot hold the number {v!r}")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _value(k)


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dumps_toml(doc: dict, prefix: str = "") -> str:
    """``doc`` as TOML: plain keys first, then sub-tables (``[a.b]``) and arrays of tables (``[[a.b]]``)."""
    lines = [f"{_key(k)} = {_value(v)}" for k, v in doc.items() if not isinstance(v, dict) and not _is_table_array(v)]
    blocks = []
    for k, v in doc.items():
        name = f"{prefix}{_key(k)}"
        if isinstance(v, dict):
            blocks.append(f"[{name}]\n" + dumps_toml(v, name + "."))
        elif _is_table_array(v):
            for item in v:
                blocks.append(f"[[{name}]]\n" + dumps_toml(item, name + "."))
    text = "\n".join(lines) + ("\n" if lines else "")
    return text + "".join("\n" + b for b in blocks)

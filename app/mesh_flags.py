"""``--mesh FILE --unit cm --up y ...``: a user's organ mesh from the command line of ``serve``, ``run`` and
``settle``, as the ``[mesh]`` section of a scenario has it (``sim.mesh_spec``; docs/own_organ.md).

``MeshFlags`` is one tyro argument whose fields are flags without a prefix; ``mesh_table`` turns the flags given
into ``[mesh]`` keys, laid over a scenario's own ``[mesh]`` table (``run``), or alone (``settle``, ``serve``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro


@dataclass(frozen=True)
class MeshFlags:
    """A user's organ mesh and how to read it (the [mesh] keys of a scenario; docs/own_organ.md)."""

    mesh: Path | None = None
    """an organ mesh file (.msh gmsh 1/2.2/4, .vtk, .vtu, .obj, .stl, .ply, .off): the scene (or the scenario's
    [mesh] file)"""
    unit: str | None = None
    """the mesh file's unit: m, cm, mm, or a number (metres per file unit); m where none is given"""
    up: str | None = None
    """the file's up axis: x, y, z, -x, -y, -z; it is turned to +z; z where none is given"""
    rotation_deg: tuple[float, float, float] | None = None
    """then turned by these angles about x, y and z (degrees)"""
    translation_mm: tuple[float, float, float] | None = None
    """then moved by this (mm); the mesh is first centred on x = y = 0 with its lowest point at z = 0"""
    resolution_mm: float | None = None
    """tet size for a surface file (mm); where none is given, about 1500 tets"""
    tetrahedraliser: str | None = None
    """auto (the grid, fTetWild where the surface is open), grid or ftetwild"""
    fixed_lowest_mm: float | None = None
    """clamp the nodes within this many mm of the mesh's lowest point (more regions: a scenario's [[mesh.fixed]])"""


MeshArg = Annotated[MeshFlags, tyro.conf.OmitArgPrefixes]

_KEYS = ("unit", "up", "rotation_deg", "translation_mm", "resolution_mm", "tetrahedraliser")


def given(flags: MeshFlags) -> bool:
    """Whether any mesh flag was given."""
    return any(getattr(flags, k) is not None for k in ("mesh", *_KEYS, "fixed_lowest_mm"))


def mesh_table(flags: MeshFlags, base: dict | None = None) -> dict:
    """The ``[mesh]`` table of ``flags`` laid over ``base`` (a scenario's own, or none): each flag given replaces
    its key; ``--fixed-lowest-mm`` replaces the fixed regions. Raises ``ValueError`` without ``--mesh`` or a base."""
    table = dict(base or {})
    if flags.mesh is not None:
        table["file"] = str(flags.mesh)
    elif "file" not in table:
        raise ValueError("--unit, --up and the other mesh flags need --mesh FILE (or a scenario with a [mesh] "
                         "section)")  # fmt: skip
    for key in _KEYS:
        value = getattr(flags, key)
        if value is not None:
            table[key] = list(value) if isinstance(value, tuple) else value
    if flags.unit is not None:
        try:
            table["unit"] = float(flags.unit)
        except ValueError:
            table["unit"] = flags.unit
    if flags.fixed_lowest_mm is not None:
        table["fixed"] = [{"lowest_mm": float(flags.fixed_lowest_mm)}]
    return table


def mesh_scene_from_flags(flags: MeshFlags):
    """The Scene of ``--mesh`` and its flags alone (``settle``, ``serve``)."""
    from sim.mesh_scene import build_mesh_scene
    from sim.mesh_spec import parse_mesh_spec

    return build_mesh_scene(parse_mesh_spec(mesh_table(flags), Path.cwd()))


def with_mesh_flags(scenario, flags: MeshFlags):
    """``scenario`` with its ``[mesh]`` section replaced by the flags given over it (``run``, ``serve --scenario``);
    a scenario of a shipped scene takes ``--mesh`` as its scene."""
    import dataclasses

    from control.scenario import ScenarioError
    from sim.mesh_spec import MeshSpecError, parse_mesh_spec

    if not given(flags):
        return scenario
    base = None
    if scenario.mesh is not None:
        base = scenario.mesh.to_toml()
        base["file"] = str(scenario.mesh.file.resolve())
    try:
        spec = parse_mesh_spec(mesh_table(flags, base), Path.cwd())
    except (MeshSpecError, ValueError) as e:
        raise ScenarioError(str(e)) from None
    return dataclasses.replace(scenario, mesh=spec, scene=spec.scene_name)

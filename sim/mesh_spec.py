"""The ``[mesh]`` section of a scenario: a user's organ mesh, its units and axes, material and boundary conditions.

    [mesh]
    file = "kidney.obj"          # any of sim.mesh_formats.FORMATS; relative to the scenario file's folder
    unit = "cm"                  # m, cm, mm, or a number: metres per file unit
    up = "y"                     # the file's up axis: x, y, z, -x, -y, -z (turned to +z, gravity -z)
    rotation_deg = [0, 0, 0]     # then turned about x, y, z (extrinsic, degrees)
    origin = "centred"           # "centred": bounding box centred on x = y = 0, lowest point at z = 0; "file"
    translation_mm = [0, 0, 0]   # then moved
    resolution_mm = 12           # tet size for a surface file (default: about 1500 tets); a tet file's grid spacing
    surface = "organ.obj"        # a tet file's display surface (default: its boundary), placed as the mesh is
    tetrahedraliser = "auto"     # auto, grid or ftetwild (sim.tetra)
    youngs_modulus = 5000.0      # Pa;  poisson_ratio, density (kg/m^3), damping (1/s) likewise
    grasp_radius_mm = 15         # surface nodes this close to a grasp point are held by its gripper
    workspace_mm = [x0, y0, z0, x1, y1, z1]  # the box the grippers stay in (default: the mesh's box, 3 x as wide)
    planar = false               # true: the grippers move in the xy plane only (a sheet on its support)

    [[mesh.regions]]             # a part with its own stiffness: an inclusion, a capsule
    sphere_mm = [20, 0, 15, 10]
    youngs_modulus = 25000.0     # or stiffness_factor = 5

    [[mesh.fixed]]               # clamped nodes (any number of entries; sim.regions for the selectors)
    lowest_mm = 5

    [[mesh.ties]]                # eq. 6 attachments of the selected nodes to a stiff strip whose rim is clamped
    box_mm = [-60, 0, 0, 60, 40, 5]
    thickness_mm = 6             # the strip's thickness, overhang_mm beyond the tied nodes, its E = factor x E
    overhang_mm = 20
    stiffness_factor = 2.0
    # or strip_group = "ligament": the strip is the file's tets of that gmsh group (no strip is built; clamp it
    # with [[mesh.fixed]]), stiffness_factor x E; its nodes are not tissue (not grasped, no targets in them)

    [mesh.support]               # a plane z = height_mm the tissue rests on (friction: Coulomb coefficient)
    height_mm = 0.0              # default: the mesh's lowest point; enabled = false for none
    friction = 0.1

Lengths are in mm (keys ``*_mm``) in the scene frame, that is after unit, up, rotation, origin and translation.
``parse_mesh_spec`` validates a table (``MeshSpecError``: one line naming the key and what is allowed);
``MeshSpec.to_toml`` writes it back (``Save scenario``). ``sim.mesh_scene.build_mesh_scene`` makes the Scene.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.checks import POISSON_RATIO_MAX, YOUNGS_MODULUS_RANGE
from sim.regions import Region, RegionError, parse_region, region_to_toml
from sim.tetra import RESOLUTION_RANGE_MM, TETRAHEDRALISERS

UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
ORIGINS = ("centred", "file")
MESH_KEYS = ("file", "name", "unit", "up", "rotation_deg", "origin", "translation_mm", "resolution_mm",
             "surface", "tetrahedraliser", "youngs_modulus", "poisson_ratio", "density", "damping", "grasp_radius_mm",
             "workspace_mm", "planar", "regions", "fixed", "ties", "support")  # fmt: skip
REGION_KEYS = ("youngs_modulus", "stiffness_factor")
TIE_KEYS = ("thickness_mm", "overhang_mm", "stiffness_factor", "strip_group")
SUPPORT_KEYS = ("enabled", "height_mm", "friction")
_NUM = (int, float)


class MeshSpecError(ValueError):
    """A ``[mesh]`` table that cannot be used; the message names the key and what is allowed."""


@dataclass(frozen=True)
class StiffRegion:
    region: Region
    factor: float | None = None  # E of the region / the mesh's E
    youngs_modulus: float | None = None  # Pa (either this or factor)


@dataclass(frozen=True)
class Tie:
    region: Region
    thickness: float = 0.006  # m
    overhang: float = 0.02  # m
    stiffness_factor: float = 2.0  # strip E / tissue E
    strip_group: str | None = None  # the strip is the file's tets of this group (None: a strip is built)


@dataclass(frozen=True)
class Support:
    enabled: bool = True
    height: float | None = None  # m; None: the mesh's lowest point
    friction: float = 0.1  # wet tissue surfaces slide (at 0.3 the kidney's loop stuck and slipped short of its goal)


@dataclass(frozen=True)
class MeshSpec:
    """A validated ``[mesh]`` table in SI units (module docstring); ``file`` resolved to a path."""

    file: Path
    name: str = ""
    unit: float = 1.0  # m per file unit
    unit_text: str = "m"  # as given ("cm" or the number)
    up: str = "z"
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    origin: str = "centred"
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m
    resolution: float | None = None  # m; None: about 1500 tets (a surface file), estimated (a tet file)
    surface: Path | None = None  # a tet file's display surface (None: its boundary faces)
    surface_text: str = ""  # ``surface`` as given
    tetrahedraliser: str = "auto"
    youngs_modulus: float = 5e3  # Pa
    poisson_ratio: float = 0.45
    density: float = 1060.0  # kg/m^3
    damping: float = 10.0  # 1/s
    grasp_radius: float = 0.015  # m
    workspace: tuple[np.ndarray, np.ndarray] | None = None  # (lo (3,), hi (3,)) m
    planar: bool = False  # the grippers move in the xy plane only (a thin sheet on its support)
    regions: tuple[StiffRegion, ...] = ()
    fixed: tuple[Region, ...] = ()
    ties: tuple[Tie, ...] = ()
    support: Support = field(default_factory=Support)
    file_text: str = ""  # ``file`` as given (written back as given)

    @property
    def scene_name(self) -> str:
        return self.name or self.file.stem

    def with_fixed(self, regions: list[Region]) -> MeshSpec:
        return dataclasses.replace(self, fixed=tuple(regions))

    def to_toml(self, relative_to: Path | None = None) -> dict:
        """The ``[mesh]`` table that reproduces this spec (lengths in mm; ``file`` relative to ``relative_to``, the
        folder the scenario is written to, where it can be)."""
        out: dict = {"file": _path_text(self.file, self.file_text, relative_to)}
        if self.name:
            out["name"] = self.name
        out["unit"] = self.unit_text if self.unit_text in UNITS else self.unit
        out["up"] = self.up
        if any(self.rotation_deg):
            out["rotation_deg"] = [float(a) for a in self.rotation_deg]
        out["origin"] = self.origin
        if any(self.translation):
            out["translation_mm"] = [round(t * 1e3, 6) for t in self.translation]
        if self.resolution is not None:
            out["resolution_mm"] = round(self.resolution * 1e3, 6)
        if self.surface is not None:
            out["surface"] = _path_text(self.surface, self.surface_text, relative_to)
        out["tetrahedraliser"] = self.tetrahedraliser
        out.update(youngs_modulus=self.youngs_modulus, poisson_ratio=self.poisson_ratio, density=self.density,
                   damping=self.damping, grasp_radius_mm=round(self.grasp_radius * 1e3, 6))  # fmt: skip
        if self.workspace is not None:
            out["workspace_mm"] = [round(float(x) * 1e3, 4) for x in np.concatenate(self.workspace)]
        if self.planar:
            out["planar"] = True
        if self.regions:
            out["regions"] = [{**region_to_toml(r.region), **({"youngs_modulus": r.youngs_modulus}
                               if r.youngs_modulus is not None else {"stiffness_factor": r.factor})}
                              for r in self.regions]  # fmt: skip
        if self.fixed:
            out["fixed"] = [region_to_toml(r) for r in self.fixed]
        if self.ties:
            out["ties"] = [{**region_to_toml(t.region), **({"strip_group": t.strip_group} if t.strip_group else
                            {"thickness_mm": round(t.thickness * 1e3, 6), "overhang_mm": round(t.overhang * 1e3, 6)}),
                            "stiffness_factor": t.stiffness_factor} for t in self.ties]  # fmt: skip
        s = self.support
        out["support"] = {"enabled": s.enabled, "friction": s.friction}
        if s.height is not None:
            out["support"]["height_mm"] = round(s.height * 1e3, 6)
        return out


def _path_text(path: Path, text: str, relative_to: Path | None) -> str:
    """A file key as written back: relative to ``relative_to`` where it can be, else as given (or absolute)."""
    f = path.resolve()
    if relative_to is not None:
        try:
            return str(f.relative_to(Path(relative_to).resolve()))
        except ValueError:
            return str(f)
    return text or str(f)


# ---------------------------------------------------------------------------------------------------- parsing
def _number(table: dict, key: str, name: str, lo: float, hi: float, default, *, lo_open: bool = False):
    if key not in table:
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, _NUM) or not math.isfinite(v):
        raise MeshSpecError(f"{name}.{key} must be a number, got {v!r}")
    if v < lo or v > hi or (lo_open and v == lo):
        bracket = "(" if lo_open else "["
        raise MeshSpecError(f"{name}.{key} = {v!r} is out of range: must be in {bracket}{lo:g}, {hi:g}]")
    return float(v)


def _vector(table: dict, key: str, name: str, n: int = 3):
    if key not in table:
        return None
    v = table[key]
    if not isinstance(v, list) or len(v) != n or not all(isinstance(x, _NUM) and not isinstance(x, bool) for x in v):
        raise MeshSpecError(f"{name}.{key} must be a list of {n} numbers, got {v!r}")
    if not all(math.isfinite(x) for x in v):
        raise MeshSpecError(f"{name}.{key} must be finite, got {v!r}")
    return tuple(float(x) for x in v)


def _tables(table: dict, key: str, name: str) -> list:
    items = table.get(key, [])
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list) or not all(isinstance(t, dict) for t in items):
        raise MeshSpecError(f"{name}.{key} must be an array of tables ([[{name}.{key}]] ...), got {items!r}")
    return items


def parse_unit(value, name: str = "mesh.unit") -> tuple[float, str]:
    """(metres per file unit, the text to write back) of a unit: 'm', 'cm', 'mm' or a positive number."""
    if isinstance(value, str):
        if value.lower() in UNITS:
            return UNITS[value.lower()], value.lower()
        try:
            value = float(value)
        except ValueError:
            raise MeshSpecError(f"{name} = {value!r} is not a unit: use m, cm, mm or a number (metres per file "
                                "unit, e.g. 0.0254 for inches)") from None  # fmt: skip
    if isinstance(value, bool) or not isinstance(value, _NUM) or not math.isfinite(value) or not 1e-6 <= value <= 10:
        raise MeshSpecError(f"{name} = {value!r} is not allowed: use m, cm, mm or a number in [1e-06, 10] (metres "
                            "per file unit)")  # fmt: skip
    return float(value), repr(float(value))


def resolve_file(text: str, base_dir: Path | None) -> Path:
    """A mesh path as a scenario gives it: absolute; else relative to the scenario's folder, or to the current one;
    else a file shipped in assets/."""
    from sim.geometry import ASSET_DIR

    p = Path(text).expanduser()
    if p.is_absolute():
        return p
    for root in ([base_dir] if base_dir else []) + [Path.cwd(), ASSET_DIR]:
        if (root / p).exists():
            return root / p
    return (base_dir or Path.cwd()) / p


def parse_mesh_spec(table, base_dir: Path | None = None) -> MeshSpec:
    """Validate a ``[mesh]`` table (module docstring); ``base_dir``: the scenario file's folder (relative ``file``)."""
    name = "mesh"
    if not isinstance(table, dict):
        raise MeshSpecError(f"[mesh] must be a table, got {table!r}")
    unknown = [k for k in table if k not in MESH_KEYS]
    if unknown:
        raise MeshSpecError(f"unknown key mesh.{unknown[0]!r}; allowed in [mesh]: {', '.join(MESH_KEYS)}")
    if "file" not in table or not isinstance(table["file"], str) or not table["file"]:
        raise MeshSpecError('[mesh] needs file = "path/to/organ.obj" (a .msh, .vtk, .vtu, .obj, .stl, .ply or .off)')
    unit, unit_text = parse_unit(table.get("unit", "m"))
    up = table.get("up", "z")
    if up not in UP_AXES:
        raise MeshSpecError(f"mesh.up = {up!r} is not an axis: use one of {', '.join(UP_AXES)}")
    origin = table.get("origin", "centred")
    if origin not in ORIGINS:
        raise MeshSpecError(f"mesh.origin = {origin!r} is not allowed: use one of {', '.join(ORIGINS)}")
    method = table.get("tetrahedraliser", "auto")
    if method not in TETRAHEDRALISERS:
        allowed = ", ".join(TETRAHEDRALISERS)
        raise MeshSpecError(f"mesh.tetrahedraliser = {method!r} is not allowed: use one of {allowed}")
    res = _number(table, "resolution_mm", name, *RESOLUTION_RANGE_MM, None)
    for key in ("name", "surface"):
        if key in table and not isinstance(table[key], str):
            raise MeshSpecError(f"mesh.{key} must be a string, got {table[key]!r}")
    ws = _vector(table, "workspace_mm", name, 6)
    if ws is not None:
        lo, hi = np.array(ws[:3]) * 1e-3, np.array(ws[3:]) * 1e-3
        if np.any(hi <= lo):
            raise MeshSpecError(f"mesh.workspace_mm = {list(ws)}: give [x0, y0, z0, x1, y1, z1] with x1 > x0, ...")
        ws = (lo, hi)
    planar = table.get("planar", False)
    if not isinstance(planar, bool):
        raise MeshSpecError(f"mesh.planar must be true or false, got {planar!r}")
    e_lo, e_hi = YOUNGS_MODULUS_RANGE
    try:
        regions = tuple(_stiff_region(t, f"mesh.regions[{i}]") for i, t in enumerate(_tables(table, "regions", name)))
        fixed = tuple(parse_region(t, f"mesh.fixed[{i}]") for i, t in enumerate(_tables(table, "fixed", name)))
        ties = tuple(_tie(t, f"mesh.ties[{i}]") for i, t in enumerate(_tables(table, "ties", name)))
    except RegionError as e:
        raise MeshSpecError(str(e)) from None
    return MeshSpec(
        file=resolve_file(table["file"], base_dir), file_text=table["file"], name=table.get("name", ""),
        unit=unit, unit_text=unit_text, up=up, rotation_deg=_vector(table, "rotation_deg", name) or (0.0, 0.0, 0.0),
        origin=origin, translation=tuple(np.array(_vector(table, "translation_mm", name) or (0, 0, 0)) * 1e-3),
        resolution=None if res is None else res * 1e-3, tetrahedraliser=method,
        surface=resolve_file(table["surface"], base_dir) if table.get("surface") else None,
        surface_text=table.get("surface", ""),
        youngs_modulus=_number(table, "youngs_modulus", name, e_lo, e_hi, 5e3),
        poisson_ratio=_number(table, "poisson_ratio", name, 0.0, POISSON_RATIO_MAX, 0.45, lo_open=True),
        density=_number(table, "density", name, 1.0, 1e5, 1060.0),
        damping=_number(table, "damping", name, 0.0, 1e4, 10.0),
        grasp_radius=_number(table, "grasp_radius_mm", name, 0.1, 200.0, 15.0) * 1e-3,
        workspace=ws, planar=planar, regions=regions, fixed=fixed, ties=ties,
        support=_support(table.get("support", {})),
    )  # fmt: skip


def _stiff_region(t: dict, name: str) -> StiffRegion:
    region = parse_region(t, name, REGION_KEYS)
    given = [k for k in REGION_KEYS if k in t]
    if len(given) != 1:
        raise MeshSpecError(f"{name} needs exactly one of youngs_modulus (Pa) or stiffness_factor (x the mesh's E)")
    if given[0] == "youngs_modulus":
        return StiffRegion(region, youngs_modulus=_number(t, "youngs_modulus", name, *YOUNGS_MODULUS_RANGE, None))
    return StiffRegion(region, factor=_number(t, "stiffness_factor", name, 0.0, 1000.0, None, lo_open=True))


def _tie(t: dict, name: str) -> Tie:
    region = parse_region(t, name, TIE_KEYS)
    group = t.get("strip_group")
    if group is not None:
        if not isinstance(group, str) or not group:
            raise MeshSpecError(f"{name}.strip_group must be a group name of the mesh file, got {group!r}")
        built = [k for k in ("thickness_mm", "overhang_mm") if k in t]
        if built:
            raise MeshSpecError(f"{name}: {built[0]} sizes a strip that is built; with strip_group the strip is "
                                "the file's")  # fmt: skip
        factor = _number(t, "stiffness_factor", name, 0.0, 1000.0, 2.0, lo_open=True)
        return Tie(region, stiffness_factor=factor, strip_group=group)
    return Tie(region, thickness=_number(t, "thickness_mm", name, 0.5, 100.0, 6.0) * 1e-3,
               overhang=_number(t, "overhang_mm", name, 0.0, 500.0, 20.0) * 1e-3,
               stiffness_factor=_number(t, "stiffness_factor", name, 0.0, 1000.0, 2.0, lo_open=True))  # fmt: skip


def _support(t) -> Support:
    if isinstance(t, bool):
        return Support(enabled=t)
    if not isinstance(t, dict):
        raise MeshSpecError(f"[mesh.support] must be a table (enabled, height_mm, friction), got {t!r}")
    unknown = [k for k in t if k not in SUPPORT_KEYS]
    if unknown:
        raise MeshSpecError(f"unknown key mesh.support.{unknown[0]!r}; allowed: {', '.join(SUPPORT_KEYS)}")
    enabled = t.get("enabled", True)
    if not isinstance(enabled, bool):
        raise MeshSpecError(f"mesh.support.enabled must be true or false, got {enabled!r}")
    h = _number(t, "height_mm", "mesh.support", -1e4, 1e4, None)
    friction = _number(t, "friction", "mesh.support", 0.0, 10.0, Support.friction)
    return Support(enabled, None if h is None else h * 1e-3, friction)

"""The three scenes (patch, liver, triangulation) and scenes from user meshes.

A ``Scene`` bundles the model with what a task needs to address the tissue: the display surface
(embedded in the tets), grasp candidates, gripper start points and the workspace. All in SI units;
frames and sizes are in ``sim/dimensions.py`` and README; the procedural meshes come from ``sim/geometry.py``.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from sim import dimensions as dim
from sim import geometry
from sim.builder import Attachments
from sim.io import load_mesh
from sim.mesh import TetMesh, barycentric, grid_tet_mesh
from sim.scene_types import Material, Scene

# the shipped scenes; ``liver`` is the CPU default (an interactive MPPI iteration on 2 cores), ``liver-fine`` the
# CUDA default (``default_scene``); any resolution is ``liver@<mm>mm``
SCENE_NAMES = ("patch", "liver", "liver-fine", "triangulation", "triangulation-fine")
ASSET_DIR = geometry.ASSET_DIR


# ---------------------------------------------------------------------------------------------------


def _corner_nodes(nodes: np.ndarray, corners: np.ndarray, radius: float) -> np.ndarray:
    out = [np.where(np.linalg.norm(nodes - c, axis=1) <= radius)[0] for c in corners]
    return np.unique(np.concatenate(out))


def patch_scene() -> Scene:
    """10 cm x 10 cm x 3 mm patch on a frictionless support, clamped at its four corners. ``make_scene("patch")``
    builds it from its description, assets/patch.toml (tests/test_scene_descriptions.py: the same model).

    Frame: mid-surface in the xy plane centred at the origin, corners at (+-0.05, +-0.05, 0).
    One gripper at the middle of the +x edge by default; grippers move in-plane.
    """
    mesh = _load_asset("patch.msh")
    h = dim.PATCH_SIZE / 2
    corners = np.array([[sx * h, sy * h, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    fixed = _corner_nodes(mesh.nodes, corners, radius=dim.PATCH_THICKNESS)
    return Scene(
        name="patch",
        mesh=mesh,
        material=Material(youngs_modulus=20e3, poisson_ratio=0.45, density=1070.0, damping=20.0),
        fixed=fixed,
        gripper_points=np.array([[h, 0.0, 0.0]]),
        grasp_radius=0.011,  # a 20 x 10 mm jaw: 8 nodes of the 1 cm grid
        workspace=(np.array([-0.08, -0.08, -0.01]), np.array([0.08, 0.08, 0.01])),
        planar=True,
        support_height=-dim.PATCH_THICKNESS / 2,
        support_friction=0.0,
        anchor_points=corners,
    )


def _liver_mesh(cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The liver's tet grid at ``cell`` (m) in the scene frame: nodes (N, 3) m, tets (T, 4)."""
    nodes, tets = geometry.liver_tet_mesh(cell)
    return nodes + np.asarray(dim.LIVER_LOCAL_TO_SCENE), tets


def _ligament(liver_nodes: np.ndarray, cell: float) -> tuple[np.ndarray, ...]:
    """The coronary ligament: a strip of diaphragm-like tissue under the liver's posterior band, its outer edge
    clamped, and the band's lower-surface nodes tied to it (eq. 6).

    Returns strip nodes (S, 3) m, strip tets (St, 4), the tied liver nodes (A,), the strip tets holding their
    material points (A,) and barycentric weights (A, 4), and the strip's clamped nodes (indices into the strip).
    """
    shift = np.asarray(dim.LIVER_LOCAL_TO_SCENE)
    x0, x1 = dim.LIGAMENT_X_RANGE

    def edge(x: np.ndarray) -> np.ndarray:  # posterior edge y (scene frame) at scene x
        return geometry.posterior_edge_y(np.asarray(x) - shift[0]) + shift[1]

    ys = edge(np.linspace(x0, x1, 200))
    y_lo = ys.min() - dim.LIGAMENT_BAND
    y_hi = ys.max() + dim.LIGAMENT_OVERHANG

    def keep(c: np.ndarray) -> np.ndarray:  # strip cells from the band's inner side to the overhang
        e = edge(c[:, 0])
        return (c[:, 1] >= e - dim.LIGAMENT_BAND) & (c[:, 1] <= e + dim.LIGAMENT_OVERHANG)

    nx = max(1, int(round((x1 - x0) / cell)))
    ny = max(1, int(round((y_hi - y_lo) / cell)))
    strip_nodes, strip_tets = grid_tet_mesh((nx, ny, 1), [x0, y_lo, 0.0], [x1, y_hi, dim.LIGAMENT_THICKNESS],
                                            keep_cell=keep)  # fmt: skip
    # liver nodes of the lower surface in the band, inside the strip's footprint
    e = edge(liver_nodes[:, 0])
    band = np.where((np.abs(liver_nodes[:, 2]) < 1e-9) & (liver_nodes[:, 1] >= e - dim.LIGAMENT_BAND)
                    & (liver_nodes[:, 0] >= x0) & (liver_nodes[:, 0] <= x1))[0]  # fmt: skip
    tet, w = barycentric(liver_nodes[band], strip_nodes, strip_tets)
    inside = w.min(axis=1) > -1e-6
    band, tet, w = band[inside], tet[inside], w[inside]
    # the strip's outer edge is held by the body wall: its nodes beyond the overhang's last cell
    outer = strip_nodes[:, 1] >= edge(strip_nodes[:, 0]) + dim.LIGAMENT_OVERHANG - 0.5 * cell
    ends = (strip_nodes[:, 0] <= x0 + 1e-9) | (strip_nodes[:, 0] >= x1 - 1e-9)
    clamped = np.where(outer | (ends & (strip_nodes[:, 1] >= edge(strip_nodes[:, 0]))))[0]
    return strip_nodes, strip_tets, band, tet, w, clamped


def _liver_parts(cell: float) -> tuple[TetMesh, np.ndarray, Attachments, np.ndarray, np.ndarray]:
    """Liver and its ligament strip as one mesh: mesh (display surface embedded), the strip's node indices,
    the attachments (band to strip, eq. 6), per-tet stiffness scale and the strip's clamped nodes."""
    liver_nodes, liver_tets = _liver_mesh(cell)
    strip_nodes, strip_tets, band, tet, w, strip_clamped = _ligament(liver_nodes, cell)
    n = len(liver_nodes)
    nodes = np.concatenate([liver_nodes, strip_nodes])
    tets = np.concatenate([liver_tets, strip_tets + n])
    scale = np.concatenate([np.ones(len(liver_tets)), np.full(len(strip_tets), dim.LIGAMENT_STIFFNESS_SCALE)])
    att = Attachments(
        nodes_a=np.repeat(band[:, None], 4, axis=1),
        weights_a=np.tile([1.0, 0.0, 0.0, 0.0], (len(band), 1)),
        nodes_b=strip_tets[tet] + n,
        weights_b=w,
    )
    surface = _load_surface("liver_surface.obj")
    mesh = TetMesh(nodes, tets, np.asarray(surface.vertices), np.asarray(surface.faces))
    return mesh, np.arange(n, len(nodes)), att, scale, strip_clamped + n


def _on_display_surface(mesh: TetMesh, points: np.ndarray) -> np.ndarray:
    """(G, 3) m: the display-surface vertex nearest to each of ``points`` (G, 3), so that a gripper
    is drawn touching the tissue the user sees."""
    d = np.linalg.norm(mesh.surface_vertices[None] - np.asarray(points, float)[:, None], axis=2)
    return mesh.surface_vertices[np.argmin(d, axis=1)]


def liver_scene(cell: float = dim.LIVER_CELL, name: str = "liver") -> Scene:
    """Liver (about 25 x 15 x 8 cm, E 5 kPa, nu 0.45, 1060 kg/m^3) resting on the support z = 0, held as anatomy
    holds it: clamped at the left lobe's tip (the paper's corner; the left triangular ligament) and tied (eq. 6)
    along the posterior band of its lower surface to a ligament strip (coronary ligament / bare area) whose outer
    edge is clamped. Everything else rests on the support (friction 0.3), free to lift and retract.

    ``cell``: tet grid spacing (m). Frame: ``sim.dimensions``. One gripper on the right lobe's anterior side.
    ``make_scene("liver")`` builds it from assets/liver.toml (tests/test_scene_descriptions.py: the same model).
    """
    mesh, strip, att, scale, strip_clamped = _liver_parts(cell)
    nodes = mesh.nodes
    liver_nodes = np.setdiff1d(np.arange(len(nodes)), strip)
    corner = nodes[liver_nodes[np.argmax(nodes[liver_nodes, 0] - 0.3 * nodes[liver_nodes, 1])]]
    clamp = liver_nodes[np.linalg.norm(nodes[liver_nodes] - corner, axis=1) <= dim.LIVER_CLAMP_RADIUS]
    return Scene(
        name=name,
        mesh=mesh,
        material=Material(youngs_modulus=dim.LIVER_YOUNGS_MODULUS, poisson_ratio=0.45, density=1060.0, damping=10.0),
        fixed=np.concatenate([strip_clamped, clamp]),
        gripper_points=_on_display_surface(mesh, [[-0.06, -0.06, 0.04]]),
        grasp_radius=dim.LIVER_GRASP_RADIUS,
        workspace=(np.array([-0.2, -0.15, 0.0]), np.array([0.2, 0.2, 0.2])),
        planar=False,
        support_height=0.0,
        support_friction=0.3,
        tet_stiffness_scale=scale,
        attachments=att,
        anchor_points=corner[None],
        tissue_nodes=liver_nodes,
        cell=cell,
    )


def triangulation_scene(cell: float = dim.LIVER_CELL, name: str = "triangulation") -> Scene:
    """The liver with one fixed anchor point on its upper surface and two grippers (paper Fig. 5)."""
    base = liver_scene(cell)
    nodes = base.mesh.nodes
    liver_nodes = base.tissue_nodes
    anchor_point = np.asarray(dim.TRIANGULATION_ANCHOR)
    anchor = liver_nodes[np.argmin(np.linalg.norm(nodes[liver_nodes] - anchor_point, axis=1))]
    strip_clamped = base.fixed[~np.isin(base.fixed, liver_nodes)]
    return dataclasses.replace(
        base,
        name=name,
        fixed=np.concatenate([strip_clamped, [anchor]]),
        gripper_points=_on_display_surface(base.mesh, dim.TRIANGULATION_GRIPPERS),
        anchor_points=nodes[[anchor]],
    )


def mesh_scene(path: str | Path) -> Scene:
    """A scene from a user mesh: clamped at its lowest nodes, one gripper at its highest node."""
    mesh = load_mesh(path)
    nodes = mesh.nodes
    zmin = nodes[:, 2].min()
    extent = np.ptp(nodes, axis=0)
    fixed = np.where(nodes[:, 2] <= zmin + 0.05 * extent[2] + 1e-9)[0]
    top = nodes[np.argmax(nodes[:, 2])]
    lo, hi = nodes.min(axis=0) - extent, nodes.max(axis=0) + extent
    return Scene(
        name=Path(path).stem,
        mesh=mesh,
        material=Material(youngs_modulus=5e3, poisson_ratio=0.45, density=1060.0, damping=10.0),
        fixed=fixed,
        gripper_points=top[None],
        grasp_radius=0.05 * float(extent.max()),
        workspace=(lo, hi),
        planar=False,
    )


# the shipped scenes described with the [mesh] keys (assets/*.toml; tests/test_scene_descriptions.py: the same Model
# arrays as patch_scene, liver_scene and triangulation_scene, and the same settled positions bit for bit on the CPU);
# ``liver@<mm>mm`` is built here (its tet file would have to be written for every resolution)
DESCRIPTIONS = {"patch": "patch.toml", "liver": "liver.toml", "liver-fine": "liver_fine.toml",
                "triangulation": "triangulation.toml", "triangulation-fine": "triangulation_fine.toml"}  # fmt: skip
FINE_VARIANTS = {"liver": "liver-fine", "triangulation": "triangulation-fine"}


def fine_variant(name: str) -> str:
    """The shipped scene ``name`` on its fine mesh (``liver`` -> ``liver-fine``); other names as they are."""
    return FINE_VARIANTS.get(name, name)


def default_scene(device: str) -> str:
    """The liver the app and the experiment open by default on ``device``: the fine mesh on CUDA (at least 6,000
    liver tets), the coarse one on the CPU (an interactive MPPI iteration on 2 cores)."""
    return "liver-fine" if str(device).startswith("cuda") else "liver"


def _liver_family(base: str, cell: float, name: str) -> Scene:
    return {"liver": liver_scene, "triangulation": triangulation_scene}[base](cell, name=name)


def make_scene(name_or_path: str) -> Scene:
    """A scene by name (``SCENE_NAMES``: from its description, ``DESCRIPTIONS``), a liver scene at another resolution
    (``liver@12mm``, ``triangulation@8mm``: the tet grid spacing in mm, 3 to 50), or from a mesh file path."""
    if name_or_path in DESCRIPTIONS:  # described with the [mesh] keys: the same models as the builders here
        from sim.mesh_scene import scene_from_description

        return scene_from_description(ASSET_DIR / DESCRIPTIONS[name_or_path])
    for base in ("liver", "triangulation"):
        if name_or_path == base:
            return _liver_family(base, dim.LIVER_CELL, base)
        if name_or_path == f"{base}-fine":
            return _liver_family(base, dim.LIVER_FINE_CELL, name_or_path)
        m = re.fullmatch(rf"{base}@([0-9]*\.?[0-9]+)mm", name_or_path)
        if m:
            cell_mm = float(m.group(1))
            if not 3.0 <= cell_mm <= 50.0:
                raise ValueError(f"scene {name_or_path!r}: grid spacing {cell_mm:g} mm is out of range (3 to 50 mm)")
            return _liver_family(base, cell_mm * 1e-3, name_or_path)
    p = Path(name_or_path)
    if p.suffix:
        return mesh_scene(p)
    raise ValueError(f"scene {name_or_path!r} is not one of {', '.join(SCENE_NAMES)}, a resolution such as "
                     f"'liver@12mm', nor a mesh path (.obj/.stl/.ply/.msh/.vtk/.vtu)")  # fmt: skip


def _load_asset(name: str) -> TetMesh:
    return load_mesh(ASSET_DIR / name)


def _load_surface(name: str):
    import trimesh

    return trimesh.load(ASSET_DIR / name, process=False, force="mesh")

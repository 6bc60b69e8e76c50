"""A Scene from a ``[mesh]`` description (``sim.mesh_spec``): the file read (``sim.mesh_formats``), its unit, axes
and placement applied, a surface tetrahedralised (``sim.tetra``), then the material, the stiffer regions, the fixed
nodes, the ties to their strips (eq. 6) and the support plane.

Frame: the scene's, SI, z up (gravity -z). With ``origin = "centred"`` the mesh's bounding box is centred on
x = y = 0 and its lowest point is at z = 0 (where the support plane is by default).

A tie (``[[mesh.ties]]``) is built as the shipped liver's ligament is (``sim.scenes._ligament``): a strip one cell
thick on a grid of the mesh's resolution, from the tied nodes' lowest point up by ``thickness``, over their
footprint widened by ``overhang``, ``stiffness_factor`` times the tissue's E, its rim clamped (the body wall);
each tied node is attached to the strip tet around it by an eq. 6 attachment. A tie with ``strip_group`` takes its
strip from the file instead (the tets of that gmsh group; the shipped liver's, whose strip follows the analytic
outline: assets/make_liver.py); its nodes are not tissue and ``[[mesh.fixed]]`` clamps it.

A tet file may name its display surface (``surface``: drawn, and embedded in the tets; the same unit, axes and
placement as the mesh); else its boundary faces are drawn.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from sim.mesh import (
    MeshError,
    TetMesh,
    barycentric,
    boundary_faces,
    compact,
    grid_tet_mesh,
    orient_tets,
    signed_volumes,
    validate_tet_mesh,
)
from sim.mesh_formats import RawMesh, read_mesh_file
from sim.mesh_spec import MeshSpec, MeshSpecError, Tie
from sim.regions import RegionError
from sim.tetra import TetQuality, quality, tetrahedralise

TARGET_TETS = 1500  # tets of a surface when no resolution_mm is given (the CPU cost of a rollout scales with it)
MAX_EXTENT_M = 2.0
MIN_EXTENT_M = 1e-3
_CACHE: dict = {}  # placed meshes by file and placement (the runner and the app build a scene more than once)
_CACHE_SIZE = 4


@dataclass
class PlacedMesh:
    """The tissue's tet mesh in the scene frame, its file's groups (name -> node indices of ``mesh``), the quality
    report and the resolution used (m; a tet file's: its ``resolution_mm`` as given, else None)."""

    mesh: TetMesh
    groups: dict[str, np.ndarray]
    quality: TetQuality
    resolution: float | None
    source: str  # the file's format, e.g. "gmsh 1"


def up_rotation(up: str) -> np.ndarray:
    """(3, 3) proper rotation taking the file's ``up`` axis to +z."""
    c = {"z": np.eye(3), "-z": np.diag([1.0, -1.0, -1.0])}
    c["y"] = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # +90 deg about x: y -> z, z -> -y
    c["-y"] = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    c["x"] = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # -90 deg about y: x -> z, z -> -x
    c["-x"] = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    return c[up]


def rotation(spec: MeshSpec) -> np.ndarray:
    """(3, 3): the up axis turned to +z, then ``rotation_deg`` about x, y, z (extrinsic)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", spec.rotation_deg, degrees=True).as_matrix() @ up_rotation(spec.up)


def _placement(points_m: np.ndarray, spec: MeshSpec) -> np.ndarray:
    """(3,) m added to every rotated point: the origin's shift, then the translation."""
    shift = np.zeros(3)
    if spec.origin == "centred":
        lo, hi = points_m.min(axis=0), points_m.max(axis=0)
        shift = -np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    return shift + np.asarray(spec.translation, float)


def _check_size(points_m: np.ndarray, spec: MeshSpec) -> None:
    """Refuse a mesh whose size in metres cannot be tissue, saying what it would be in the other units."""
    extent = float(np.ptp(points_m, axis=0).max())
    if MIN_EXTENT_M <= extent <= MAX_EXTENT_M:
        return
    raw = extent / spec.unit
    other = ", ".join(f"{raw * s * 100:.3g} cm as {u}" for u, s in (("m", 1.0), ("cm", 1e-2), ("mm", 1e-3)))
    fits = [u for u, s in (("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)) if 0.01 <= raw * s <= 0.6]
    hint = f"give unit = {fits[0]!r}" if fits else f"give unit = a number, e.g. {0.2 / raw:.3g} for 20 cm across"
    raise MeshSpecError(f"{spec.file.name} is {extent:.3g} m across with unit = {spec.unit_text!r}: implausible for "
                        f"tissue (1 mm to {MAX_EXTENT_M:g} m); the file is {raw:.4g} units across ({other}): "
                        f"{hint}")  # fmt: skip


def place_mesh(spec: MeshSpec) -> PlacedMesh:
    """The tissue's tet mesh in the scene frame (cached by file and placement)."""
    try:
        st = os.stat(spec.file)
        key = (str(spec.file.resolve()), st.st_mtime_ns, st.st_size, spec.unit, spec.up, spec.rotation_deg,
               spec.origin, spec.translation, spec.resolution, spec.tetrahedraliser, spec.surface)  # fmt: skip
    except OSError:
        key = None
    if key is not None and key in _CACHE:
        p = _CACHE[key]
        return dataclasses.replace(p, mesh=TetMesh(*(None if a is None else a.copy() for a in
                                                     (p.mesh.nodes, p.mesh.tets, p.mesh.surface_vertices,
                                                      p.mesh.surface_faces))))  # fmt: skip
    raw = read_mesh_file(spec.file)
    placed = _place(raw, spec)
    if key is not None:
        _CACHE[key] = placed
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.pop(next(iter(_CACHE)))
    return placed


def _place(raw: RawMesh, spec: MeshSpec) -> PlacedMesh:
    name = spec.file.name
    R = rotation(spec)
    used = np.unique(raw.tets) if raw.is_volume else np.unique(raw.triangles)
    pts = (raw.points * spec.unit) @ R.T
    _check_size(pts[used], spec)
    shift = _placement(pts[used], spec)
    pts = pts + shift
    if spec.surface is not None and not raw.is_volume:
        raise MeshSpecError(f"mesh.surface names a display surface for a tet file; {name} is a surface (it is its own)")
    if raw.is_volume:
        nodes, tets = compact(pts, raw.tets)
        remap = np.full(len(pts), -1)
        remap[used] = np.arange(len(used))
        try:
            validate_tet_mesh(nodes, tets, max_extent_m=MAX_EXTENT_M)
        except MeshError as e:
            raise MeshError(f"{name}: {e}") from None
        if np.all(signed_volumes(nodes, tets) < 0):
            tets = orient_tets(nodes, tets)
        groups = {k: remap[v][remap[v] >= 0] for k, v in raw.groups.items()}
        sv, sf = _display_surface(spec, R, shift) if spec.surface is not None else (None, None)
        return PlacedMesh(TetMesh(nodes, tets, sv, sf), groups, quality(nodes, tets, float("nan"), "file"),
                          spec.resolution, raw.format)  # fmt: skip
    verts, faces = compact(pts, raw.triangles)
    h = spec.resolution
    if h is None:
        from sim.tetra import enclosed_volume

        vol = enclosed_volume(verts, faces)
        h = round((max(vol, 1e-12) * 6.0 / TARGET_TETS) ** (1.0 / 3.0), 4)
    mesh, report = tetrahedralise(verts, faces, h, spec.tetrahedraliser, name)
    groups = {}
    if raw.groups:  # groups of a surface's vertices: the tet nodes nearest to them
        remap = np.full(len(pts), -1)
        sv = np.unique(raw.triangles)
        remap[sv] = np.arange(len(sv))
        for k, v in raw.groups.items():
            v = remap[v][remap[v] >= 0]
            d = np.linalg.norm(mesh.nodes[None] - verts[v][:, None], axis=2)
            groups[k] = np.unique(np.argmin(d, axis=1))
    return PlacedMesh(mesh, groups, report, h, raw.format)


def _display_surface(spec: MeshSpec, R: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The display surface file's vertices (V, 3) m in the scene frame (the mesh's unit, rotation ``R`` and
    placement ``shift`` (3,) m) and faces (S, 3), vertices in the file's order (not merged)."""
    import trimesh

    from sim.mesh_formats import quiet

    try:
        with quiet():
            surf = trimesh.load(spec.surface, force="mesh", process=False)
        v, f = np.asarray(surf.vertices, float), np.asarray(surf.faces, np.int64)
    except Exception as e:  # any reader failure is one line
        raise MeshSpecError(f"mesh.surface {spec.surface.name}: not a readable triangle surface ({e})") from None
    if len(v) == 0 or len(f) == 0:
        raise MeshSpecError(f"mesh.surface {spec.surface.name} has no triangles")
    return (v * spec.unit) @ R.T + shift, f


# ---------------------------------------------------------------------------------------------------- the scene
def build_mesh_scene(spec: MeshSpec):
    """The ``Scene`` of a ``[mesh]`` description (module docstring). ``MeshSpecError`` / ``MeshError`` with one line
    for anything that cannot be built (a region that selects nothing names itself and the mesh's extent)."""
    from sim.builder import Attachments
    from sim.scene_types import Scene

    placed = place_mesh(spec)
    mesh = placed.mesh
    nodes, tets = mesh.nodes, mesh.tets
    n = len(nodes)
    try:
        scale = np.ones(len(tets))
        for r in spec.regions:
            mask = r.region.tets(nodes, tets, placed.groups)
            scale[mask] = r.factor if r.factor is not None else r.youngs_modulus / spec.youngs_modulus
        fixed = [r.nodes(nodes, placed.groups) for r in spec.fixed]
        body = np.zeros(len(tets), bool)  # tets of strips in the file (not tissue)
        for t in spec.ties:
            if t.strip_group is not None:
                body |= _group_tets(tets, placed.groups, t)
        tissue = np.setdiff1d(np.arange(n), tets[body])
        strips = [_tie_strip(nodes, t.region.nodes(nodes, placed.groups), t, placed.resolution or _cell(nodes, tets),
                             t.region.name) if t.strip_group is None else
                  _file_strip(nodes, tets, placed.groups, t, t.region.nodes(nodes, placed.groups, tissue))
                  for t in spec.ties]  # fmt: skip
    except RegionError as e:
        raise MeshSpecError(str(e)) from None
    # drawn anchors: where the tissue is clamped (the mean of each fixed region's tissue nodes; not a strip's rim)
    anchors = [nodes[np.intersect1d(f, tissue)].mean(axis=0) for f in fixed if len(np.intersect1d(f, tissue))]
    all_nodes, all_tets, all_scale = [nodes], [tets], [scale]
    att = [Attachments()]
    fixed_all = list(fixed)
    offset = n
    for s_nodes, s_tets, tied, tet, w, clamped, factor in strips:
        if s_nodes is None:  # a strip of the file: s_tets (St,) bool of the mesh's tets
            scale[s_tets] = factor
            att.append(Attachments(nodes_a=np.repeat(tied[:, None], 4, axis=1),
                                   weights_a=np.tile([1.0, 0.0, 0.0, 0.0], (len(tied), 1)),
                                   nodes_b=tets[s_tets][tet], weights_b=w))  # fmt: skip
            continue
        all_nodes.append(s_nodes)
        all_tets.append(s_tets + offset)
        all_scale.append(np.full(len(s_tets), factor))
        att.append(Attachments(nodes_a=np.repeat(tied[:, None], 4, axis=1),
                               weights_a=np.tile([1.0, 0.0, 0.0, 0.0], (len(tied), 1)),
                               nodes_b=s_tets[tet] + offset, weights_b=w))  # fmt: skip
        fixed_all.append(clamped + offset)
        offset += len(s_nodes)
    attachments = Attachments(*(np.concatenate([getattr(a, f) for a in att]) for f in
                                ("nodes_a", "weights_a", "nodes_b", "weights_b")))  # fmt: skip
    fixed_nodes = np.unique(np.concatenate(fixed_all)) if fixed_all else np.zeros(0, int)
    full = TetMesh(np.concatenate(all_nodes), np.concatenate(all_tets), mesh.surface_vertices, mesh.surface_faces)
    if full.surface_vertices is None:  # a tet file: its boundary is the display surface
        faces = boundary_faces(tets)
        used, inv = np.unique(faces, return_inverse=True)
        full = dataclasses.replace(full, surface_vertices=nodes[used], surface_faces=inv.reshape(faces.shape))
    lo, hi = nodes.min(axis=0), nodes.max(axis=0)
    sup = spec.support
    height = (lo[2] if sup.height is None else sup.height) if sup.enabled else -np.inf
    if spec.workspace is not None:
        workspace = (np.asarray(spec.workspace[0], float), np.asarray(spec.workspace[1], float))
    else:
        ext = hi - lo
        workspace = (lo - ext, hi + ext)
        if sup.enabled:
            workspace[0][2] = max(workspace[0][2], height)
    scene = Scene(
        name=spec.scene_name, mesh=full,
        material=_material(spec), fixed=fixed_nodes, gripper_points=np.zeros((0, 3)), grasp_radius=spec.grasp_radius,
        workspace=workspace, planar=spec.planar, support_height=float(height),
        support_friction=float(sup.friction if sup.enabled else 0.0),
        tet_stiffness_scale=np.concatenate(all_scale) if (spec.regions or spec.ties) else None,
        attachments=attachments, anchor_points=np.array(anchors).reshape(-1, 3), tissue_nodes=tissue if spec.ties
        else None, cell=placed.resolution,
    )  # fmt: skip
    if len(scene.graspable_nodes) == 0:
        raise MeshSpecError("mesh.fixed holds every surface node of the mesh: nothing is left to grasp")
    return dataclasses.replace(scene, gripper_points=default_grasp(scene)[None], source=spec)


def _material(spec: MeshSpec):
    from sim.scene_types import Material

    return Material(youngs_modulus=spec.youngs_modulus, poisson_ratio=spec.poisson_ratio, density=spec.density,
                    damping=spec.damping)  # fmt: skip


def _cell(nodes: np.ndarray, tets: np.ndarray) -> float:
    """m: the typical edge of a tet mesh (the cube root of 6 x its median tet volume)."""
    return float(np.cbrt(6.0 * np.median(np.abs(signed_volumes(nodes, tets)))))


def default_grasp(scene) -> np.ndarray:
    """(3,) m: the display-surface vertex nearest to the highest graspable node (the top of the organ)."""
    g = scene.graspable_nodes
    top = scene.mesh.nodes[g[np.argmax(scene.mesh.nodes[g, 2])]]
    sv = scene.surface_vertices
    return sv[np.argmin(np.linalg.norm(sv - top, axis=1))].copy()


def _tie_strip(nodes: np.ndarray, tied: np.ndarray, tie: Tie, cell: float, name: str) -> tuple:
    """The strip of one tie: its nodes (S, 3) m and tets (St, 4), the tied tissue nodes (A,), the strip tets holding
    them (A,) and weights (A, 4), the strip's clamped rim (indices into the strip) and its stiffness factor."""
    p = nodes[tied]
    lo = p[:, :2].min(axis=0) - tie.overhang
    hi = p[:, :2].max(axis=0) + tie.overhang
    z0 = float(p[:, 2].min())
    z1 = max(z0 + tie.thickness, float(p[:, 2].max()) + 1e-9)
    counts = tuple(max(1, int(round((hi[a] - lo[a]) / cell))) for a in range(2)) + (1,)
    s_nodes, s_tets = grid_tet_mesh(counts, [lo[0], lo[1], z0], [hi[0], hi[1], z1])
    tet, w = barycentric(p, s_nodes, s_tets)
    inside = w.min(axis=1) > -1e-6
    if not inside.any():
        raise MeshSpecError(f"{name}: no selected node lies in its strip; select nodes near one another")
    tol = 1e-9
    rim = ((s_nodes[:, 0] <= lo[0] + tol) | (s_nodes[:, 0] >= hi[0] - tol) | (s_nodes[:, 1] <= lo[1] + tol)
           | (s_nodes[:, 1] >= hi[1] - tol))  # fmt: skip
    return s_nodes, s_tets, tied[inside], tet[inside], w[inside], np.flatnonzero(rim), tie.stiffness_factor


def _group_tets(tets: np.ndarray, groups: dict[str, np.ndarray], tie: Tie) -> np.ndarray:
    """(T,) bool: the tets of a tie's ``strip_group`` (all of whose nodes are in the group)."""
    if tie.strip_group not in groups:
        have = ", ".join(sorted(groups)) or "none"
        raise MeshSpecError(f"{tie.region.name}: strip_group {tie.strip_group!r} is not in the mesh file (its groups: "
                            f"{have})")  # fmt: skip
    mask = np.all(np.isin(tets, groups[tie.strip_group]), axis=1)
    if not mask.any():
        raise MeshSpecError(f"{tie.region.name}: strip_group {tie.strip_group!r} holds no tet of the mesh")
    return mask


def _file_strip(nodes: np.ndarray, tets: np.ndarray, groups: dict, tie: Tie, tied: np.ndarray) -> tuple:
    """A tie to a strip of the file: (None, its tets (T,) bool, the tied tissue nodes (A,) inside it, the strip tets
    holding them (A,, indices among the strip's) and weights (A, 4), None, the stiffness factor)."""
    mask = _group_tets(tets, groups, tie)
    tet, w = barycentric(nodes[tied], nodes, tets[mask])
    inside = w.min(axis=1) > -1e-6
    if not inside.any():
        raise MeshSpecError(f"{tie.region.name}: no selected node lies in strip_group {tie.strip_group!r}")
    return None, mask, tied[inside], tet[inside], w[inside], None, tie.stiffness_factor


def scene_from_description(path) -> object:
    """The Scene of a scene description: a TOML file with a ``[mesh]`` section and, optionally, ``[[grippers]]``
    ``point_mm = [x, y, z]`` or ``point = [x, y, z]`` (m) (the scene's default grasps; a scenario's own grippers
    replace them). The shipped ``assets/patch.toml`` and ``assets/liver.toml`` are ones (``sim.scenes.make_scene``)."""
    import sys
    from pathlib import Path

    from sim.mesh_spec import parse_mesh_spec

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    path = Path(path)
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    unknown = [k for k in data if k not in ("description", "mesh", "grippers")]
    if unknown or "mesh" not in data:
        raise MeshSpecError(f"{path.name}: a scene description has [mesh] and [[grippers]] (point_mm) only; "
                            f"found {', '.join(unknown) or 'no [mesh]'}")  # fmt: skip
    scene = build_mesh_scene(parse_mesh_spec(data["mesh"], path.parent))
    grippers = data.get("grippers", [])
    if grippers:
        ok = all(isinstance(g, dict) and len(g) == 1 and isinstance(g.get("point_mm", g.get("point")), list)
                 and len(g.get("point_mm", g.get("point"))) == 3 for g in grippers)  # fmt: skip
        if not ok:
            raise MeshSpecError(f"{path.name}: grippers need point_mm = [x, y, z] or point = [x, y, z] (m)")
        points = [np.array(g["point_mm"], float) * 1e-3 if "point_mm" in g else np.array(g["point"], float)
                  for g in grippers]  # fmt: skip
        scene = scene.with_grippers(np.array(points))
    return scene


def mesh_report(spec: MeshSpec) -> str:
    """One line on what was read and made of a ``[mesh]`` file: its format, size in the scene frame and the
    tetrahedralisation's quality report (``sim.tetra.TetQuality``)."""
    placed = place_mesh(spec)
    size = np.ptp(placed.mesh.nodes, axis=0) * 1e3
    tet_file = placed.quality.method == "file"
    how = "its own tets" if tet_file else f"tetrahedralised at {placed.resolution * 1e3:g} mm"
    return (f"mesh {spec.file.name} ({placed.source}, unit {spec.unit_text}, up {spec.up}): "
            f"{' x '.join(f'{s:.0f}' for s in size)} mm, {how}: {placed.quality.line()}")  # fmt: skip

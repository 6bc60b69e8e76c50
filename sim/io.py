"""Reading tissue meshes: tet meshes with meshio (.msh, .vtk, .vtu), closed surfaces with trimesh
(.obj, .stl, .ply), which are tetrahedralised here. Every failure is a ``MeshError`` that says what
is wrong (never a crash: meshio's own ``sys.exit`` on unreadable files is caught).

Units: files are read as metres. A mesh more than 2 m across is refused (its units are probably
millimetres), as is one under 1 mm.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.mesh import (
    MeshError,
    TetMesh,
    closest_points_on_triangles,
    compact,
    grid_tet_mesh,
    orient_tets,
    signed_volumes,
    snap_boundary,
    validate_tet_mesh,
)

TET_SUFFIXES = (".msh", ".vtk", ".vtu")
SURFACE_SUFFIXES = (".obj", ".stl", ".ply")
MESH_SUFFIXES = TET_SUFFIXES + SURFACE_SUFFIXES
_MESHIO_FORMATS = {".msh": ("gmsh", "ansys"), ".vtk": ("vtk",), ".vtu": ("vtu",)}  # tried in order
MAX_EXTENT_M = 2.0  # m: larger is not tissue (units probably mm)
MIN_EXTENT_M = 1e-3  # m
SNAP_MIN_VOLUME_RATIO = 0.3  # snapped tets keep >= 30% of their grid volume (volume error ~3% on a sphere)
DEFAULT_TARGET_TETS = 1500  # tets of a tetrahedralised surface when no cell size is given (drives CPU cost)


def load_mesh(path: str | Path, *, cell_size: float | None = None, target_tets: int = DEFAULT_TARGET_TETS) -> TetMesh:
    """Load a tet mesh (.msh/.vtk/.vtu), or a closed surface (.obj/.stl/.ply) and tetrahedralise it.

    Args:
        path: the file; coordinates in metres.
        cell_size: grid spacing (m) for surfaces; default: about ``target_tets`` tets inside.
        target_tets: tet count aimed at when ``cell_size`` is not given.
    Raises:
        MeshError: the file is missing, unreadable, empty, not watertight, has no/degenerate/inverted
            tets, or has an implausible size.
    """
    path = Path(path)
    if not path.exists():
        raise MeshError(f"mesh file {str(path)!r} does not exist")
    if not path.is_file():
        raise MeshError(f"mesh path {str(path)!r} is not a file")
    suffix = path.suffix.lower()
    if suffix in TET_SUFFIXES:
        return load_tet_mesh(path)
    if suffix in SURFACE_SUFFIXES:
        return tetrahedralise_surface_file(path, cell_size=cell_size, target_tets=target_tets)
    raise MeshError(f"unknown mesh format {suffix!r} of {path.name}; use one of {', '.join(MESH_SUFFIXES)}")


def load_tet_mesh(path: str | Path) -> TetMesh:
    """A tet mesh read with meshio: the ``tetra`` cells, unused nodes dropped, orientation made positive."""
    import meshio

    path = Path(path)
    formats = _MESHIO_FORMATS.get(path.suffix.lower(), (None,))
    m, errors = None, []
    for fmt in formats:
        try:
            m = meshio.read(path, file_format=fmt)
            break
        except (Exception, SystemExit) as e:  # meshio raises many types, and sys.exit()s without a format
            bare = isinstance(e, SystemExit) or not str(e)
            errors.append(f"not a valid {fmt} file" if bare else f"{fmt}: {e}")
    if m is None:
        raise MeshError(f"could not read {path.name} as a tet mesh ({'; '.join(errors)})")
    if len(m.points) == 0:
        raise MeshError(f"{path.name} is empty (no points)")
    tets = [np.asarray(c.data) for c in m.cells if c.type == "tetra"]
    if not tets:
        kinds = sorted({c.type for c in m.cells}) or ["none"]
        raise MeshError(
            f"{path.name} has no tetrahedra (cell types: {', '.join(kinds)}); give a volumetric tet mesh, "
            "or a closed surface as .obj/.stl/.ply to be tetrahedralised"
        )
    nodes = np.asarray(m.points, float)
    if nodes.ndim != 2 or nodes.shape[1] != 3:
        raise MeshError(f"{path.name} has {nodes.shape[-1]}-D points; tissue needs 3-D tetrahedra")
    tets = np.concatenate(tets).astype(np.int64)
    try:
        validate_tet_mesh(nodes, tets, max_extent_m=MAX_EXTENT_M)
    except MeshError as e:
        raise MeshError(f"{path.name}: {e}") from None
    nodes, tets = compact(nodes, tets)
    if np.all(signed_volumes(nodes, tets) < 0):
        tets = orient_tets(nodes, tets)
    return TetMesh(nodes, tets)


def tetrahedralise_surface_file(
    path: str | Path, *, cell_size: float | None = None, target_tets: int = DEFAULT_TARGET_TETS
) -> TetMesh:
    """Read a closed triangle surface with trimesh and tetrahedralise it (see ``tetrahedralise_surface``)."""
    import trimesh

    path = Path(path)
    try:
        surf = trimesh.load(path, force="mesh", process=True)
    except (Exception, SystemExit) as e:
        raise MeshError(f"could not read {path.name} as a {path.suffix} surface: {e}") from None
    vertices = np.asarray(getattr(surf, "vertices", np.zeros((0, 3))))
    faces = np.asarray(getattr(surf, "faces", np.zeros((0, 3), int)))
    return tetrahedralise_surface(vertices, faces, cell_size=cell_size, target_tets=target_tets, name=path.name)


def tetrahedralise_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    cell_size: float | None = None,
    target_tets: int = DEFAULT_TARGET_TETS,
    snap: bool = True,
    name: str = "surface",
) -> TetMesh:
    """Tet mesh of the inside of a closed surface, with the surface embedded as its display surface.

    A Kuhn grid (6 tets per cube) keeps the cells whose centre is inside (winding number > 1/2);
    with ``snap`` its boundary nodes are then moved onto the surface (closest point) as far as no tet
    keeps less than 30% of its grid volume, so the tet volume and outline match the surface's.

    Args:
        vertices: (V, 3) m. faces: (F, 3) int.
        cell_size: grid spacing (m); default ``(volume * 6 / target_tets) ** (1/3)``.
    Returns:
        TetMesh with ``surface_vertices`` / ``surface_faces`` = the (outward-wound) input surface.
    """
    import trimesh

    vertices = np.asarray(vertices, float).reshape(-1, 3)
    faces = np.asarray(faces).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise MeshError(f"{name} is empty (no vertices or faces) or not a readable surface")
    if not np.all(np.isfinite(vertices)):
        raise MeshError(f"{name} has non-finite vertex coordinates (NaN or inf)")
    surf = trimesh.Trimesh(vertices, faces, process=True)
    extent = float(np.ptp(surf.vertices, axis=0).max())
    if extent > MAX_EXTENT_M:
        raise MeshError(
            f"{name} is {extent:.3g} m across: implausible for tissue (limit {MAX_EXTENT_M} m); "
            f"if its units are millimetres it is {extent * 1e-3:.3g} m: scale the mesh by 0.001 to metres"
        )
    if extent < MIN_EXTENT_M:
        raise MeshError(f"{name} is only {extent * 1e3:.3g} mm across: implausible for tissue (at least 1 mm)")
    if not surf.is_watertight:
        open_edges = len(surf.edges) - 2 * len(surf.edges_unique) if len(surf.edges) else 0
        raise MeshError(
            f"{name} is not watertight (it has holes, open or non-manifold edges; {abs(open_edges)} edge "
            "uses unmatched); a closed surface is needed to know its inside"
        )
    if not surf.is_winding_consistent:
        raise MeshError(f"{name} has inconsistently wound faces (normals flip between neighbours); fix its winding")
    if surf.volume < 0:
        surf.invert()
    if surf.volume <= 0:
        raise MeshError(f"{name} encloses no volume")
    h = float(cell_size) if cell_size else (surf.volume * 6.0 / target_tets) ** (1.0 / 3.0)
    if not np.isfinite(h) or h <= 0:
        raise MeshError(f"cell_size must be a positive length in m, got {cell_size!r}")
    counts = tuple(int(max(1, np.ceil((surf.bounds[1, a] - surf.bounds[0, a]) / h))) for a in range(3))
    if np.prod(counts) > 2_000_000:
        raise MeshError(f"cell size {h:.3g} m gives a grid of {counts} cells for {name}: too many; use a larger cell")
    centre = surf.bounds.mean(axis=0)
    lo = centre - 0.5 * np.array(counts) * h
    hi = centre + 0.5 * np.array(counts) * h
    nodes, tets = grid_tet_mesh(counts, lo, hi, keep_cell=lambda c: winding_number(c, surf) > 0.5)
    if len(tets) == 0:
        raise MeshError(f"{name} is too thin for a tet grid of {h * 1e3:.3g} mm cells; give a smaller cell_size")
    if snap:
        tri = np.asarray(surf.triangles)
        nodes = snap_boundary(nodes, tets, lambda p, _: closest_points_on_triangles(p, tri),
                              min_volume_ratio=SNAP_MIN_VOLUME_RATIO)  # fmt: skip
    validate_tet_mesh(nodes, tets, max_extent_m=MAX_EXTENT_M)
    return TetMesh(nodes, tets, np.asarray(surf.vertices, float), np.asarray(surf.faces))


def winding_number(points: np.ndarray, surf) -> np.ndarray:
    """Generalised winding number (Jacobson et al. 2013) of a closed triangle mesh at points (P, 3):
    1 inside, 0 outside. Brute force over the faces, in chunks of 64 points."""
    tri = np.asarray(surf.triangles)  # (F, 3, 3)
    out = np.zeros(len(points))
    for chunk in np.array_split(np.arange(len(points)), max(1, len(points) // 64)):
        a = tri[None, :, 0] - points[chunk, None]
        b = tri[None, :, 1] - points[chunk, None]
        c = tri[None, :, 2] - points[chunk, None]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
               + np.einsum("pfi,pfi->pf", c, a) * lb)  # fmt: skip
        out[chunk] = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
    return out

"""Reading tissue meshes: tet meshes with meshio (.msh, .vtk, .vtu), surfaces with trimesh
(.obj, .stl, .ply), which are tetrahedralised here. Every failure is a ``MeshError`` that says what
is wrong."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.mesh import MeshError, TetMesh, grid_tet_mesh, orient_tets, signed_volumes, validate_tet_mesh

TET_SUFFIXES = (".msh", ".vtk", ".vtu")
SURFACE_SUFFIXES = (".obj", ".stl", ".ply")


def load_mesh(path: str | Path, *, cell_size: float | None = None) -> TetMesh:
    """Load a tet mesh, or a closed surface and tetrahedralise it (grid of about 12 cells across)."""
    path = Path(path)
    if not path.exists():
        raise MeshError(f"mesh file {str(path)!r} does not exist")
    suffix = path.suffix.lower()
    if suffix in TET_SUFFIXES:
        return _load_tet_mesh(path)
    if suffix in SURFACE_SUFFIXES:
        return tetrahedralise_surface_file(path, cell_size=cell_size)
    raise MeshError(f"unknown mesh format {suffix!r}; use one of {TET_SUFFIXES + SURFACE_SUFFIXES}")


def _load_tet_mesh(path: Path) -> TetMesh:
    import meshio

    try:
        m = meshio.read(path)
    except Exception as e:  # meshio raises many types
        raise MeshError(f"could not read {path.name}: {e}") from e
    tets = [c.data for c in m.cells if c.type == "tetra"]
    if not tets:
        kinds = sorted({c.type for c in m.cells}) or ["none"]
        raise MeshError(f"{path.name} has no tetrahedra (cell types: {', '.join(kinds)})")
    nodes = np.asarray(m.points, float)
    if nodes.shape[1] == 2:
        raise MeshError(f"{path.name} is a 2-D mesh; tissue needs 3-D tetrahedra")
    tets = np.concatenate(tets).astype(np.int64)
    validate_tet_mesh(nodes, tets)
    if np.all(signed_volumes(nodes, tets) < 0):
        tets = orient_tets(nodes, tets)
    return TetMesh(nodes, tets)


def tetrahedralise_surface_file(path: Path, *, cell_size: float | None = None) -> TetMesh:
    import trimesh

    try:
        surf = trimesh.load(path, force="mesh", process=True)
    except Exception as e:
        raise MeshError(f"could not read {path.name}: {e}") from e
    return tetrahedralise_surface(np.asarray(surf.vertices), np.asarray(surf.faces), cell_size=cell_size,
                                  name=path.name)  # fmt: skip


def tetrahedralise_surface(
    vertices: np.ndarray, faces: np.ndarray, *, cell_size: float | None = None, name: str = "surface"
) -> TetMesh:
    """Tet grid of the cells whose centre lies inside a closed surface, the surface embedded for display."""
    import trimesh

    if len(vertices) == 0 or len(faces) == 0:
        raise MeshError(f"{name} is empty (no vertices or faces)")
    surf = trimesh.Trimesh(vertices, faces, process=True)
    extent = float(np.ptp(surf.vertices, axis=0).max())
    if extent > 2.0:
        raise MeshError(f"{name} is {extent:.3g} m across: implausible for tissue; are the units millimetres?")
    if extent < 1e-3:
        raise MeshError(f"{name} is only {extent * 1e3:.3g} mm across: implausible for tissue")
    if not surf.is_watertight:
        raise MeshError(f"{name} is not watertight (it has holes or open edges); a closed surface is needed")
    if surf.volume <= 0:
        surf.invert()
    h = cell_size or extent / 12.0
    lo, hi = surf.bounds[0] - 1e-6, surf.bounds[1] + 1e-6
    counts = tuple(int(max(1, np.ceil((hi[a] - lo[a]) / h))) for a in range(3))
    hi = lo + np.array(counts) * h
    nodes, tets = grid_tet_mesh(counts, lo, hi, keep_cell=lambda c: winding_number(c, surf) > 0.5)
    if len(tets) == 0:
        raise MeshError(f"{name} is too thin for a tet grid of {h * 1e3:.3g} mm cells")
    validate_tet_mesh(nodes, tets)
    return TetMesh(nodes, tets, np.asarray(surf.vertices), np.asarray(surf.faces))


def winding_number(points: np.ndarray, surf) -> np.ndarray:
    """Generalised winding number of a closed triangle mesh at points (P,): 1 inside, 0 outside."""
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

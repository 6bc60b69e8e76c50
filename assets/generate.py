"""Procedural generator of the scene meshes shipped in ``assets/`` (nothing here is copied from anywhere).

    python -m assets.generate          # rewrites assets/*.msh and assets/*.obj

Frames (SI, metres):
  * patch: 10 cm x 10 cm x 3 mm slab, mid-surface z = 0, corners at (+-0.05, +-0.05, 0).
  * liver: a dome-shaped liver about 25 x 15 x 8 cm, longest axis x, centred on x = y = 0, its flat
    back resting on an 8 mm fascia layer (the "bed", 31 x 21 cm) whose underside lies on the support
    plane z = 0. Thick right lobe at -x, thin left lobe at +x.
"""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import trimesh

from sim.mesh import grid_tet_mesh

ASSET_DIR = Path(__file__).resolve().parent

PATCH_SIZE = 0.10  # m
PATCH_THICKNESS = 0.003  # m
PATCH_CELLS = (10, 10, 1)

LIVER_HALF_LENGTH = 0.125  # m, along x
LIVER_HALF_WIDTH = 0.075  # m, along y
LIVER_HEIGHT = 0.08  # m, thickest point
BED_THICKNESS = 0.008  # m
BED_HALF_EXTENT = (0.155, 0.105)  # m
LIVER_CELL = 0.02  # m, tet grid spacing of the liver
BED_CELLS = (10, 7, 1)


def liver_top(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (m) of the liver's upper surface above its flat back; <= 0 outside the outline."""
    r2 = (x / LIVER_HALF_LENGTH) ** 2 + (y / LIVER_HALF_WIDTH) ** 2
    # thick right lobe at -x tapering to the thin left lobe at +x
    lobe = 0.35 + 0.65 * np.exp(-(((x + 0.035) / 0.085) ** 2))
    return LIVER_HEIGHT * lobe * np.sqrt(np.clip(1.0 - r2, 0.0, None)) ** 0.8 - 1e-9 * (r2 >= 1.0)


def liver_inside(p: np.ndarray) -> np.ndarray:
    """(P,) bool: point inside the liver (its back at z = 0 in this local frame)."""
    return (p[:, 2] >= 0.0) & (p[:, 2] <= liver_top(p[:, 0], p[:, 1]))


def liver_surface(subdivisions: int = 4) -> trimesh.Trimesh:
    """Smooth display surface: an icosphere pushed out along rays to the liver's boundary (star-shaped)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    centre = np.array([-0.02, 0.0, 0.02])
    dirs = sphere.vertices
    lo = np.zeros(len(dirs))
    hi = np.full(len(dirs), 0.3)
    for _ in range(40):  # bisection for the boundary along each ray
        mid = 0.5 * (lo + hi)
        inside = liver_inside(centre + dirs * mid[:, None])
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    mesh = trimesh.Trimesh(centre + dirs * lo[:, None], sphere.faces, process=False)
    trimesh.smoothing.filter_taubin(mesh, iterations=10)
    return mesh


def liver_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    """Tet grid of the liver (cells whose centre is inside), back at z = 0 in the local frame."""
    counts = (
        int(np.ceil(2 * LIVER_HALF_LENGTH / LIVER_CELL)),
        int(np.ceil(2 * LIVER_HALF_WIDTH / LIVER_CELL)),
        int(np.ceil(LIVER_HEIGHT / LIVER_CELL)),
    )
    lower = np.array([-counts[0] * LIVER_CELL / 2, -counts[1] * LIVER_CELL / 2, 0.0])
    upper = lower + np.array(counts) * LIVER_CELL
    return grid_tet_mesh(counts, lower, upper, keep_cell=liver_inside)


def bed_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The fascia layer under the liver: a thin slab z in [0, BED_THICKNESS]."""
    ex, ey = BED_HALF_EXTENT
    return grid_tet_mesh(BED_CELLS, [-ex, -ey, 0.0], [ex, ey, BED_THICKNESS])


def patch_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    h = PATCH_SIZE / 2
    t = PATCH_THICKNESS / 2
    return grid_tet_mesh(PATCH_CELLS, [-h, -h, -t], [h, h, t])


def write_tet_mesh(path: Path, nodes: np.ndarray, tets: np.ndarray) -> None:
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets.astype(np.int64))]), file_format="gmsh22", binary=False)


def main() -> None:
    write_tet_mesh(ASSET_DIR / "patch.msh", *patch_tet_mesh())
    nodes, tets = liver_tet_mesh()
    write_tet_mesh(ASSET_DIR / "liver.msh", nodes + [0, 0, BED_THICKNESS], tets)
    write_tet_mesh(ASSET_DIR / "liver_bed.msh", *bed_tet_mesh())
    surf = liver_surface()
    surf.apply_translation([0, 0, BED_THICKNESS])
    surf.export(ASSET_DIR / "liver_surface.obj")
    print(f"liver: {len(nodes)} nodes, {len(tets)} tets; surface {len(surf.vertices)} vertices; "
          f"extent {np.ptp(surf.vertices, axis=0)} m")


if __name__ == "__main__":
    main()

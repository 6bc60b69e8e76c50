"""Procedural generator of the scene meshes shipped in ``assets/`` (nothing here is copied from anywhere).

    python -m assets.generate          # rewrites assets/*.msh and assets/*.obj

Frames (SI, metres):
  * patch: 10 cm x 10 cm x 3 mm slab, mid-surface z = 0, corners at (+-0.05, +-0.05, 0).
  * liver: about 25 x 15 x 8 cm (bounding box of the display surface), longest axis x, the box
    centred on x = y = 0, its flat back at z = 8 mm resting on an 8 mm fascia layer (the "bed",
    31 x 21 cm, its rim clamped) whose underside lies on the support plane z = 0. Thick, domed right
    lobe at -x tapering to the thin left lobe at +x (swept to +y, the posterior side); thicker at the
    posterior edge (+y) than at the anterior edge (-y), which has a notch between the lobes.
    Tets: a Kuhn grid of 18 mm cells (those whose centre is inside), 1188 liver + 324 bed tets; the
    smooth display surface (2562 vertices) is embedded in them.
"""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import trimesh

# sim.mesh is imported inside the functions: sim.scenes imports this module for its constants, and
# importing sim from here at module level would be circular.

ASSET_DIR = Path(__file__).resolve().parent

PATCH_SIZE = 0.10  # m
PATCH_THICKNESS = 0.003  # m
PATCH_CELLS = (10, 10, 1)

LIVER_HALF_LENGTH = 0.13  # m, along x
LIVER_HALF_WIDTH = 0.075  # m, along y
LIVER_HEIGHT = 0.08  # m, thickest point
BED_THICKNESS = 0.008  # m
BED_HALF_EXTENT = (0.155, 0.105)  # m
LIVER_CELL = 0.018  # m, tet grid spacing of the liver
BED_CELLS = (9, 6, 1)
# Snapping the liver's boundary nodes onto its display surface (sim.mesh.snap_boundary) fits the tet
# volume better (+3% unsnapped) but squashes boundary tets: max strain of the liver settled under
# gravity, measured: 0.050 unsnapped, 0.064 at a volume floor of 0.6, 0.078 at 0.4, 0.105 at 0.25;
# triangulation 0.083 / 0.105 / 0.127 / 0.145. Strain is a task constraint, so the grid is kept.
SNAP_MIN_VOLUME_RATIO: float | None = None


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def liver_outline(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Normalised radius^2 of (x, y) in the liver's outline (< 1 inside), before centring.

    An ellipse-like outline whose half-width shrinks from the broad right lobe (-x) to the tip of the
    left lobe (+x), the left lobe swept towards the posterior side (+y), with a shallow notch in the
    anterior edge (-y) between the lobes (the umbilical fissure).
    """
    left = _smoothstep((x / LIVER_HALF_LENGTH + 0.3) / 1.3)  # 0 on the right lobe, 1 at the left tip
    half_width = LIVER_HALF_WIDTH * (1.0 - 0.45 * left)
    centre_y = 0.035 * left
    v = (y - centre_y) / half_width
    r2 = (x / LIVER_HALF_LENGTH) ** 2 + v**2
    notch = 0.22 * np.exp(-(((x - 0.015) / 0.012) ** 2)) * _smoothstep(-v / 0.6)
    return r2 + notch


def liver_top(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (m) of the liver's upper surface above its flat back; <= 0 outside the outline.

    Thick right lobe (-x) tapering to the thin left lobe (+x); thicker at the posterior side (+y),
    thinning to a sharper anterior edge (-y).
    """
    r2 = liver_outline(x, y)
    lobe = 0.3 + 0.7 * np.exp(-(((x + 0.035) / 0.085) ** 2))
    left = _smoothstep((x / LIVER_HALF_LENGTH + 0.3) / 1.3)
    v = (y - 0.035 * left) / (LIVER_HALF_WIDTH * (1.0 - 0.45 * left))
    wedge = 0.8 + 0.2 * np.tanh(1.5 * v)
    return _HEIGHT_SCALE * lobe * wedge * np.clip(1.0 - r2, 0.0, None) ** 0.4 - 1e-9 * (r2 >= 1.0)


def _height_scale() -> float:
    """Scale making the thickest point LIVER_HEIGHT (found on a 1 mm grid)."""
    global _HEIGHT_SCALE
    _HEIGHT_SCALE = 1.0
    x, y = np.meshgrid(np.arange(-0.15, 0.15, 1e-3), np.arange(-0.1, 0.1, 1e-3))
    return LIVER_HEIGHT / float(liver_top(x, y).max())


_HEIGHT_SCALE = 1.0
_HEIGHT_SCALE = _height_scale()


def liver_inside(p: np.ndarray) -> np.ndarray:
    """(P,) bool: point inside the liver (its back at z = 0 in this local frame)."""
    return (p[:, 2] >= 0.0) & (p[:, 2] <= liver_top(p[:, 0], p[:, 1]))


RAY_CENTRE = np.array([-0.02, 0.0, 0.02])  # m: the liver is star-shaped about this point (local frame)


def liver_surface(subdivisions: int = 4) -> trimesh.Trimesh:
    """Smooth display surface (2562 vertices at 4 subdivisions): an icosphere pushed out along rays
    from ``RAY_CENTRE`` to the liver's boundary (bisection), Taubin-smoothed, its back kept flat at z = 0."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    dirs = sphere.vertices
    lo = np.zeros(len(dirs))
    hi = np.full(len(dirs), 0.3)
    for _ in range(40):  # bisection for the boundary along each ray
        mid = 0.5 * (lo + hi)
        inside = liver_inside(RAY_CENTRE + dirs * mid[:, None])
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    mesh = trimesh.Trimesh(RAY_CENTRE + dirs * lo[:, None], sphere.faces, process=False)
    trimesh.smoothing.filter_taubin(mesh, iterations=10)
    v = mesh.vertices.copy()
    v[:, 2] = np.maximum(v[:, 2], 0.0)  # the back rests flat on the bed
    return trimesh.Trimesh(v, sphere.faces, process=False)


def liver_tet_mesh(surface: trimesh.Trimesh | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tet grid of the liver (cells whose centre is inside), back at z = 0 in the local frame.

    With ``SNAP_MIN_VOLUME_RATIO`` set, its boundary nodes are snapped onto the display ``surface``
    (those on the back stay on z = 0, the back's rim going to the outline); by default not (see there).
    """
    counts = (
        int(np.ceil(2 * LIVER_HALF_LENGTH / LIVER_CELL)),
        int(np.ceil(2 * LIVER_HALF_WIDTH / LIVER_CELL)) + 1,
        int(np.ceil(LIVER_HEIGHT / LIVER_CELL)),
    )
    lower = np.array([-counts[0] * LIVER_CELL / 2, -counts[1] * LIVER_CELL / 2, 0.0])
    upper = lower + np.array(counts) * LIVER_CELL
    from sim.mesh import boundary_faces, closest_points_on_triangles, grid_tet_mesh, snap_boundary

    nodes, tets = grid_tet_mesh(counts, lower, upper, keep_cell=liver_inside)
    surface = liver_surface() if surface is None else surface
    tri = np.asarray(surface.triangles)
    side = tri[np.any(tri[:, :, 2] > 1e-9, axis=1)]  # all but the flat back
    faces = boundary_faces(tets)
    on_side = np.unique(faces[np.any(nodes[faces][:, :, 2] > 1e-9, axis=1)])
    rim = np.zeros(len(nodes), bool)
    rim[on_side] = True
    rim &= np.abs(nodes[:, 2]) < 1e-9

    def target(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        q = closest_points_on_triangles(p, tri)
        if rim[idx].any():  # the rim of the back goes to the outline, in the back's plane
            q[rim[idx]] = closest_points_on_triangles(p[rim[idx]], side)
        back = np.abs(p[:, 2]) < 1e-9
        q[back, 2] = 0.0  # nodes of the back slide in its plane only
        return q

    if SNAP_MIN_VOLUME_RATIO is None:
        return nodes, tets
    return snap_boundary(nodes, tets, target, min_volume_ratio=SNAP_MIN_VOLUME_RATIO), tets


def bed_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The fascia layer under the liver: a thin slab z in [0, BED_THICKNESS]."""
    from sim.mesh import grid_tet_mesh

    ex, ey = BED_HALF_EXTENT
    return grid_tet_mesh(BED_CELLS, [-ex, -ey, 0.0], [ex, ey, BED_THICKNESS])


def patch_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    from sim.mesh import grid_tet_mesh

    h = PATCH_SIZE / 2
    t = PATCH_THICKNESS / 2
    return grid_tet_mesh(PATCH_CELLS, [-h, -h, -t], [h, h, t])


def write_tet_mesh(path: Path, nodes: np.ndarray, tets: np.ndarray) -> None:
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets.astype(np.int64))]), file_format="gmsh22", binary=False)


def main() -> None:
    from sim.mesh import signed_volumes

    write_tet_mesh(ASSET_DIR / "patch.msh", *patch_tet_mesh())
    surf = liver_surface()
    nodes, tets = liver_tet_mesh(surf)
    # centre the liver's bounding box on x = y = 0, then lift it onto the bed
    shift = -0.5 * (surf.bounds[0] + surf.bounds[1]) * np.array([1.0, 1.0, 0.0]) + [0.0, 0.0, BED_THICKNESS]
    write_tet_mesh(ASSET_DIR / "liver.msh", nodes + shift, tets)
    write_tet_mesh(ASSET_DIR / "liver_bed.msh", *bed_tet_mesh())
    surf.apply_translation(shift)
    surf.export(ASSET_DIR / "liver_surface.obj")
    bed_tets = np.prod(BED_CELLS) * 6
    print(
        f"liver: {len(nodes)} nodes, {len(tets)} tets (+ {bed_tets} bed tets); tet volume "
        f"{signed_volumes(nodes, tets).sum() * 1e6:.0f} cm^3, surface volume {surf.volume * 1e6:.0f} cm^3; "
        f"surface {len(surf.vertices)} vertices, extent {np.round(np.ptp(surf.vertices, axis=0) * 100, 1)} cm"
    )


if __name__ == "__main__":
    main()

"""Procedural geometry of the shipped scenes (nothing here is copied from anywhere).

    python -m sim.geometry          # rewrites assets/patch.msh and assets/liver_surface.obj

The liver is an analytic shape (``liver_inside``); its tet mesh is a Kuhn grid of the cells whose centre is
inside, at any resolution (``liver_tet_mesh(cell)``), and its smooth display surface (``liver_surface``,
shipped as assets/liver_surface.obj) is embedded in those tets. Frames and sizes: ``sim.dimensions``.
"""

from __future__ import annotations

import functools
from pathlib import Path

import meshio
import numpy as np
import trimesh

from sim import dimensions as dim
from sim.mesh import grid_tet_mesh, signed_volumes

ASSET_DIR = Path(__file__).resolve().parents[1] / "assets"


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def liver_outline(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Normalised radius^2 of (x, y) in the liver's outline (< 1 inside), in the local (uncentred) frame.

    An ellipse-like outline whose half-width shrinks from the broad right lobe (-x) to the tip of the
    left lobe (+x), the left lobe swept towards the posterior side (+y), with a shallow notch in the
    anterior edge (-y) between the lobes (the umbilical fissure).
    """
    left = _smoothstep((x / dim.LIVER_HALF_LENGTH + 0.3) / 1.3)  # 0 on the right lobe, 1 at the left tip
    half_width = dim.LIVER_HALF_WIDTH * (1.0 - 0.45 * left)
    v = (y - 0.035 * left) / half_width
    r2 = (x / dim.LIVER_HALF_LENGTH) ** 2 + v**2
    notch = 0.22 * np.exp(-(((x - 0.015) / 0.012) ** 2)) * _smoothstep(-v / 0.6)
    return r2 + notch


def _top_unscaled(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    r2 = liver_outline(x, y)
    lobe = 0.3 + 0.7 * np.exp(-(((x + 0.035) / 0.085) ** 2))
    left = _smoothstep((x / dim.LIVER_HALF_LENGTH + 0.3) / 1.3)
    v = (y - 0.035 * left) / (dim.LIVER_HALF_WIDTH * (1.0 - 0.45 * left))
    wedge = 0.8 + 0.2 * np.tanh(1.5 * v)
    return lobe * wedge * np.clip(1.0 - r2, 0.0, None) ** 0.4 - 1e-9 * (r2 >= 1.0)


@functools.cache
def _height_scale() -> float:
    """Scale making the thickest point LIVER_HEIGHT (found on a 1 mm grid)."""
    x, y = np.meshgrid(np.arange(-0.15, 0.15, 1e-3), np.arange(-0.1, 0.1, 1e-3))
    return dim.LIVER_HEIGHT / float(_top_unscaled(x, y).max())


def liver_top(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height (m) of the liver's upper surface above its flat lower surface; <= 0 outside the outline.

    Thick right lobe (-x) tapering to the thin left lobe (+x); thicker at the posterior side (+y),
    thinning to a sharper anterior edge (-y).
    """
    return _height_scale() * _top_unscaled(x, y)


def liver_inside(p: np.ndarray) -> np.ndarray:
    """(P,) bool: point inside the liver (its lower surface at z = 0 in this local frame)."""
    return (p[:, 2] >= 0.0) & (p[:, 2] <= liver_top(p[:, 0], p[:, 1]))


RAY_CENTRE = np.array([-0.02, 0.0, 0.02])  # m: the liver is star-shaped about this point (local frame)


def liver_surface(subdivisions: int = 4) -> trimesh.Trimesh:
    """Smooth display surface in the local frame (2562 vertices at 4 subdivisions): an icosphere pushed out
    along rays from ``RAY_CENTRE`` to the liver's boundary (bisection), Taubin-smoothed, its lower surface
    kept flat at z = 0."""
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
    v[:, 2] = np.maximum(v[:, 2], 0.0)  # the lower surface rests flat on the support
    return trimesh.Trimesh(v, sphere.faces, process=False)


def liver_shift(surface: trimesh.Trimesh) -> np.ndarray:
    """(3,) m: the translation from the local frame to the scene frame (bounding box centred on x = y = 0)."""
    return -0.5 * (surface.bounds[0] + surface.bounds[1]) * np.array([1.0, 1.0, 0.0])


@functools.cache
def liver_tet_mesh(cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Tet grid of the liver in the local frame: Kuhn tets of the ``cell`` (m) cubes whose centre is inside.

    Returns nodes (N, 3) m and tets (T, 4). The grid is symmetric about x = y = 0 of the local frame and
    starts at z = 0, so the lower surface is a grid plane at every resolution.
    """
    if not 0.003 <= cell <= 0.05:
        raise ValueError(f"liver cell size {cell * 1e3:g} mm is out of range: must be in [3, 50] mm")
    counts = (
        int(np.ceil(2 * dim.LIVER_HALF_LENGTH / cell)) + 1,
        int(np.ceil(2 * dim.LIVER_HALF_WIDTH / cell)) + 1,
        int(np.ceil(dim.LIVER_HEIGHT / cell)),
    )
    lower = np.array([-counts[0] * cell / 2, -counts[1] * cell / 2, 0.0])
    upper = lower + np.array(counts) * cell
    return grid_tet_mesh(counts, lower, upper, keep_cell=liver_inside)


def posterior_edge_y(x: np.ndarray) -> np.ndarray:
    """(X,) m: y of the liver outline's posterior edge (+y) at local ``x`` (bisection on ``liver_outline``)."""
    x = np.asarray(x, float)
    lo = np.full(len(x), -0.05)
    hi = np.full(len(x), 0.2)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        inside = liver_outline(x, mid) < 1.0
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    return lo


def ligament_tet_mesh(
    cell: float, x_range: tuple[float, float], y_range: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """The ligament strip: a slab z in [0, LIGAMENT_THICKNESS] over ``x_range`` x ``y_range`` (m, local frame), one
    cell thick, with cells of about ``cell`` in x and y. Returns nodes (N, 3) and tets (T, 4)."""
    nx = max(1, int(round((x_range[1] - x_range[0]) / cell)))
    ny = max(1, int(round((y_range[1] - y_range[0]) / cell)))
    lo = [x_range[0], y_range[0], 0.0]
    hi = [x_range[1], y_range[1], dim.LIGAMENT_THICKNESS]
    return grid_tet_mesh((nx, ny, 1), lo, hi)


def patch_tet_mesh() -> tuple[np.ndarray, np.ndarray]:
    h = dim.PATCH_SIZE / 2
    t = dim.PATCH_THICKNESS / 2
    return grid_tet_mesh(dim.PATCH_CELLS, [-h, -h, -t], [h, h, t])


def write_tet_mesh(path: Path, nodes: np.ndarray, tets: np.ndarray) -> None:
    meshio.write(path, meshio.Mesh(nodes, [("tetra", tets.astype(np.int64))]), file_format="gmsh22", binary=False)


def main(argv: list[str] | None = None) -> None:
    import argparse

    argparse.ArgumentParser(prog="python -m sim.geometry", description=__doc__.splitlines()[0] + " Rewrites "
                            "assets/patch.msh and assets/liver_surface.obj.").parse_args(argv)  # fmt: skip
    write_tet_mesh(ASSET_DIR / "patch.msh", *patch_tet_mesh())
    surf = liver_surface()
    shift = liver_shift(surf)
    surf.apply_translation(shift)
    surf.export(ASSET_DIR / "liver_surface.obj")
    for cell in (dim.LIVER_CELL, dim.LIVER_FINE_CELL):
        nodes, tets = liver_tet_mesh(cell)
        print(f"liver at {cell * 1e3:g} mm: {len(nodes)} nodes, {len(tets)} tets, tet volume "
              f"{signed_volumes(nodes, tets).sum() * 1e6:.0f} cm^3")  # fmt: skip
    print(f"surface: {len(surf.vertices)} vertices, volume {surf.volume * 1e6:.0f} cm^3, "
          f"extent {np.round(np.ptp(surf.vertices, axis=0) * 100, 1)} cm")  # fmt: skip


if __name__ == "__main__":
    main()

"""Tetrahedralising a closed surface at a resolution in mm, and the quality report of a tet mesh.

Tetrahedralisers (``TETRAHEDRALISERS``); docs/own_organ.md has the measured comparison on the same surfaces
(``python -m bench.tetrahedralisers``):

- ``grid``: the project's own Kuhn grid (``sim.io.tetrahedralise_surface``): cube cells of the resolution whose
  centre is inside (winding number), boundary snapped to the surface. Measured better than fTetWild on the worst
  dihedral angle (the quality that slows an XPBD solve) on 5 of 8 surface-resolution pairs, with fewer tets at the
  same resolution and in less time; needs a closed, consistently wound surface.
- ``ftetwild``: fTetWild (Hu et al. 2020) through ``pytetwild``: robust to open, non-manifold and self-intersecting
  surfaces (it meshes the envelope of the input); target edge length = the resolution, the surface kept within
  ``FTETWILD_EPSILON`` of the bounding box diagonal; a smaller volume error than the grid at coarse resolutions.
- ``auto`` (the default): the grid, and fTetWild where the grid refuses the surface (not watertight, flipped faces).

TetGen (``tetgen`` on PyPI) was measured too and not taken: on the same surfaces, simplified to the resolution,
its worst dihedral angles were 0.1 to 1.5 degrees (boundary slivers that ``mindihedral`` did not remove) with 1.1 to
9 times fTetWild's tets, and its mesher is AGPL-licensed. gmsh's wheel (40 MB, GPL) did not load here without its
shared library; it was not measured. pytetwild is pinned below 0.3: from 0.3 on it imports pyvista (and VTK) on
import.

Quality report (``TetQuality``): element and node counts, the worst (smallest) and largest dihedral angle in
degrees, and the volume error against the enclosed volume of the surface.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from sim.mesh import MeshError, TetMesh, compact, orient_tets, signed_volumes, validate_tet_mesh

TETRAHEDRALISERS = ("auto", "grid", "ftetwild")
DEFAULT_TETRAHEDRALISER = "auto"
FTETWILD_EPSILON = 5e-3  # envelope, relative to the bounding box diagonal (fTetWild's default 1e-3 refines the
# boundary to about twice the tets at the same edge length: bench/tetrahedralisers.py)
RESOLUTION_RANGE_MM = (1.0, 100.0)


@dataclass(frozen=True)
class TetQuality:
    """What a tetrahedralisation gave: counts, angles (degrees), the volume error (fraction, signed) against the
    surface's enclosed volume (NaN where there is no surface), the method and its time (s)."""

    elements: int
    nodes: int
    worst_dihedral_deg: float  # the smallest dihedral angle of any tet
    largest_dihedral_deg: float
    volume_error: float  # (tet volume - surface volume) / surface volume
    method: str = ""
    seconds: float = 0.0

    def line(self) -> str:
        err = "n/a" if not np.isfinite(self.volume_error) else f"{self.volume_error * 100:+.2f}%"
        via = f" by {self.method}" if self.method else ""
        return (f"{self.elements} tets, {self.nodes} nodes{via}: worst dihedral angle {self.worst_dihedral_deg:.1f} "
                f"deg (largest {self.largest_dihedral_deg:.1f}), volume error {err} against the surface")  # fmt: skip

    def to_json(self) -> dict:
        return {"elements": self.elements, "nodes": self.nodes, "worst_dihedral_deg": self.worst_dihedral_deg,
                "largest_dihedral_deg": self.largest_dihedral_deg, "volume_error": self.volume_error,
                "method": self.method, "seconds": self.seconds}  # fmt: skip


def dihedral_angles(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T, 6) degrees: the interior dihedral angle at each of a tet's six edges (pi minus the angle between the
    outward normals of the two faces meeting there)."""
    x = np.asarray(nodes, float)[np.asarray(tets, int)]
    normals = []
    for k, (a, b, c) in enumerate(((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2))):
        n = np.cross(x[:, b] - x[:, a], x[:, c] - x[:, a])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-300
        away = np.sign(np.einsum("ij,ij->i", x[:, k] - x[:, a], n))  # the opposite corner is inside
        normals.append(-n * np.where(away == 0, 1.0, away)[:, None])
    cos = [np.einsum("ij,ij->i", normals[i], normals[j]) for i in range(4) for j in range(i + 1, 4)]
    return np.degrees(np.pi - np.arccos(np.clip(np.stack(cos, axis=1), -1.0, 1.0)))


def quality(nodes: np.ndarray, tets: np.ndarray, surface_volume: float = float("nan"), method: str = "",
            seconds: float = 0.0) -> TetQuality:  # fmt: skip
    """The quality report of a tet mesh (``surface_volume`` m^3: the volume the tets should fill)."""
    ang = dihedral_angles(nodes, tets)
    vol = float(np.abs(signed_volumes(np.asarray(nodes, float), np.asarray(tets, int))).sum())
    err = vol / surface_volume - 1.0 if surface_volume and np.isfinite(surface_volume) else float("nan")
    return TetQuality(int(len(tets)), int(len(np.unique(tets))), float(ang.min()), float(ang.max()), float(err),
                      method, float(seconds))  # fmt: skip


def enclosed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """m^3 enclosed by a closed triangle surface (divergence theorem; its sign made positive)."""
    v = np.asarray(vertices, float)[np.asarray(faces, int)]
    return abs(float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum()) / 6.0)


def tetrahedralise(vertices: np.ndarray, faces: np.ndarray, resolution: float, method: str = DEFAULT_TETRAHEDRALISER,
                   name: str = "surface") -> tuple[TetMesh, TetQuality]:  # fmt: skip
    """Tet mesh of the inside of a surface (vertices (V, 3) m, faces (F, 3)) at ``resolution`` (m: the target edge
    length for ``ftetwild``, the cell size for ``grid``; ``auto``: module docstring), with the surface embedded as
    its display surface, and its quality report. ``MeshError`` for a surface that cannot be meshed."""
    if method not in TETRAHEDRALISERS:
        raise MeshError(f"tetrahedraliser {method!r} is not one of {', '.join(TETRAHEDRALISERS)}")
    lo, hi = RESOLUTION_RANGE_MM
    if not np.isfinite(resolution) or not lo * 1e-3 <= resolution <= hi * 1e-3:
        raise MeshError(f"resolution {resolution * 1e3:g} mm is out of range: must be in [{lo:g}, {hi:g}] mm")
    vertices = np.asarray(vertices, float).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    surface_volume = enclosed_volume(vertices, faces)
    extent = float(np.ptp(vertices, axis=0).max()) if len(vertices) else 0.0
    if extent and resolution > extent / 2:
        raise MeshError(f"resolution {resolution * 1e3:g} mm is coarser than half of {name} "
                        f"({extent * 1e3:.0f} mm across): give a smaller resolution_mm")  # fmt: skip
    t0 = time.perf_counter()
    used = method
    if method in ("grid", "auto"):
        from sim.io import tetrahedralise_surface

        try:
            mesh = tetrahedralise_surface(vertices, faces, cell_size=resolution, name=name)
            used = "grid"
        except MeshError as e:
            if method == "grid" or not any(w in str(e) for w in ("watertight", "wound")):
                raise
            used = "ftetwild"  # an open or badly wound surface: fTetWild meshes its envelope
    if used == "ftetwild":
        mesh = _ftetwild(vertices, faces, resolution, name)
    report = quality(mesh.nodes, mesh.tets, surface_volume, used, time.perf_counter() - t0)
    return mesh, report


def _ftetwild(vertices: np.ndarray, faces: np.ndarray, resolution: float, name: str) -> TetMesh:
    """fTetWild on the surface, in a frame of millimetres (its tolerances are absolute), oriented positive."""
    try:
        import pytetwild
    except ImportError:
        raise MeshError("tetrahedraliser 'ftetwild' needs pytetwild (pip install 'pytetwild>=0.2.3,<0.3'); "
                        "or give tetrahedraliser = 'grid'") from None  # fmt: skip
    from sim.mesh_formats import quiet

    if len(faces) == 0 or len(vertices) < 4:
        raise MeshError(f"{name} has no surface to tetrahedralise")
    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
    v_mm = (vertices - centre) * 1e3
    try:
        with quiet():
            nodes, tets = pytetwild.tetrahedralize(v_mm, faces.astype(np.int32), edge_length_abs=resolution * 1e3,
                                                   epsilon=FTETWILD_EPSILON, coarsen=True, num_threads=0)  # fmt: skip
    except Exception as e:
        raise MeshError(f"fTetWild could not tetrahedralise {name}: {e}") from None
    nodes = np.asarray(nodes, float) * 1e-3 + centre
    tets = np.asarray(tets, np.int64).reshape(-1, 4)
    if len(tets) == 0:
        raise MeshError(f"fTetWild found no inside in {name}: is it a closed surface?")
    nodes, tets = compact(nodes, tets)
    tets = orient_tets(nodes, tets)
    validate_tet_mesh(nodes, tets)
    return TetMesh(nodes, tets, vertices.copy(), faces.copy())

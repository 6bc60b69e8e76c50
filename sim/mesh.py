"""Tetrahedral mesh utilities: grid tetrahedralisation, surfaces, colouring, embedding, validation.

Arrays: nodes (N, 3) float64 in m, tets (T, 4) int with positive orientation
(det[x1 - x0, x2 - x0, x3 - x0] > 0), faces (F, 3) int wound counter-clockwise seen from outside.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


class MeshError(ValueError):
    """A mesh that cannot be simulated; the message says what is wrong with it."""


@dataclass
class TetMesh:
    """A tetrahedral mesh with an optional smooth display surface embedded in it."""

    nodes: np.ndarray  # (N, 3) m
    tets: np.ndarray  # (T, 4) int
    surface_vertices: np.ndarray | None = None  # (V, 3) m, display surface at rest
    surface_faces: np.ndarray | None = None  # (F, 3) int

    def boundary_faces(self) -> np.ndarray:
        return boundary_faces(self.tets)


# Six tets per cube along the main diagonal (Kuhn / Freudenthal): conforming across neighbours.
_CUBE_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)))  # index = 4 i + 2 j + k


def _kuhn_tets() -> np.ndarray:
    out = []
    for perm in itertools.permutations(range(3)):
        corner = np.zeros(3, int)
        path = [0]
        for axis in perm:
            corner[axis] = 1
            path.append(int(corner[0] * 4 + corner[1] * 2 + corner[2]))
        out.append(path)
    return np.array(out)


_KUHN = _kuhn_tets()


def grid_tet_mesh(
    counts: tuple[int, int, int],
    lower: np.ndarray,
    upper: np.ndarray,
    keep_cell=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedralise a box grid of ``counts`` cells between ``lower`` and ``upper`` (m).

    ``keep_cell(centres (C, 3)) -> bool (C,)`` selects cells (default: all). Unused nodes are dropped.
    Returns nodes (N, 3) and positively oriented tets (T, 4).
    """
    nx, ny, nz = counts
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    gx, gy, gz = (np.linspace(lower[a], upper[a], counts[a] + 1) for a in range(3))
    nodes = np.stack(np.meshgrid(gx, gy, gz, indexing="ij"), axis=-1).reshape(-1, 3)
    ci, cj, ck = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    cells = np.stack([ci.ravel(), cj.ravel(), ck.ravel()], axis=1)
    if keep_cell is not None:
        centres = lower + (cells + 0.5) * (upper - lower) / np.array(counts)
        cells = cells[np.asarray(keep_cell(centres), bool)]
    corner_ijk = cells[:, None, :] + _CUBE_CORNERS[None]  # (C, 8, 3)
    corner_id = (corner_ijk[..., 0] * (ny + 1) + corner_ijk[..., 1]) * (nz + 1) + corner_ijk[..., 2]
    tets = corner_id[:, _KUHN].reshape(-1, 4)
    return compact(nodes, orient_tets(nodes, tets))


def compact(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop nodes no tet uses and renumber."""
    used, inverse = np.unique(tets.ravel(), return_inverse=True)
    return nodes[used], inverse.reshape(tets.shape)


def signed_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(T,) m^3: det[x1 - x0, x2 - x0, x3 - x0] / 6."""
    x = nodes[tets]
    return np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0]) / 6.0


def orient_tets(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Swap two nodes of negatively oriented tets."""
    tets = tets.copy()
    neg = signed_volumes(nodes, tets) < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(F, 3) faces that belong to exactly one tet, wound outward (for positive tets)."""
    # faces opposite node 0..3, wound so the normal points away from the opposite node
    local = np.array([[1, 3, 2], [0, 2, 3], [0, 3, 1], [0, 1, 2]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, idx, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    return faces[np.sort(idx[counts == 1])]


def colour_elements(elements: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Greedy graph colouring: no two elements of one colour share a node.

    Returns ``order`` (E,) (element indices sorted by colour) and ``offsets`` (C + 1,).
    """
    if len(elements) == 0:
        return np.zeros(0, int), np.zeros(1, int)
    node_colours: dict[int, set[int]] = {}
    colour = np.empty(len(elements), int)
    for e, nodes in enumerate(elements):
        used: set[int] = set()
        for n in nodes:
            used |= node_colours.get(int(n), set())
        c = 0
        while c in used:
            c += 1
        colour[e] = c
        for n in nodes:
            node_colours.setdefault(int(n), set()).add(c)
    order = np.argsort(colour, kind="stable")
    offsets = np.concatenate([[0], np.cumsum(np.bincount(colour))])
    return order, offsets


def barycentric(points: np.ndarray, nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Embed points in a tet mesh: for each point the containing tet (or, outside the mesh, the tet
    whose barycentric coordinates are least negative, i.e. an affine extension of the nearest tet).

    Returns tet index (P,) and weights (P, 4) summing to 1.
    """
    x = nodes[tets]  # (T, 4, 3)
    m = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # (T, 3, 3)
    minv = np.linalg.inv(m)
    centroid = x.mean(axis=1)
    out_tet = np.empty(len(points), int)
    out_w = np.empty((len(points), 4))
    for chunk in np.array_split(np.arange(len(points)), max(1, len(points) // 256)):
        p = points[chunk]
        # candidate tets: the 16 nearest centroids
        d2 = ((p[:, None, :] - centroid[None]) ** 2).sum(-1)
        cand = np.argsort(d2, axis=1)[:, : min(16, len(tets))]
        rel = p[:, None, :] - x[cand, 0]  # (P, k, 3)
        b = np.einsum("pkij,pkj->pki", minv[cand], rel)
        w = np.concatenate([1.0 - b.sum(-1, keepdims=True), b], axis=-1)  # (P, k, 4)
        best = np.argmax(w.min(axis=-1), axis=1)
        out_tet[chunk] = cand[np.arange(len(chunk)), best]
        out_w[chunk] = w[np.arange(len(chunk)), best]
    return out_tet, out_w


def validate_tet_mesh(nodes: np.ndarray, tets: np.ndarray, *, max_extent_m: float = 2.0) -> None:
    """Raise MeshError if the mesh is empty, has bad indices, degenerate/inverted tets or an implausible size."""
    nodes = np.asarray(nodes)
    tets = np.asarray(tets)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 4:
        raise MeshError(f"mesh has {len(nodes)} nodes of shape {nodes.shape}; need at least 4 nodes of 3 coordinates")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) == 0:
        raise MeshError(f"mesh has no tetrahedra (cells array of shape {tets.shape}); need (T, 4)")
    if not np.all(np.isfinite(nodes)):
        raise MeshError("mesh has non-finite node coordinates (NaN or inf)")
    if tets.min() < 0 or tets.max() >= len(nodes):
        raise MeshError(f"tet indices run from {tets.min()} to {tets.max()} but there are {len(nodes)} nodes")
    extent = float(np.ptp(nodes, axis=0).max())
    if extent > max_extent_m:
        raise MeshError(
            f"mesh is {extent:.3g} m across: implausible for tissue (limit {max_extent_m} m); "
            "are the units millimetres? scale the mesh to metres"
        )
    if extent < 1e-3:
        raise MeshError(f"mesh is only {extent * 1e3:.3g} mm across: implausible for tissue; are the units wrong?")
    vol = signed_volumes(nodes, tets)
    scale = extent**3
    bad = np.abs(vol) < 1e-12 * scale
    if np.any(bad):
        raise MeshError(f"{int(bad.sum())} degenerate (zero-volume) tetrahedra, e.g. tet {int(np.argmax(bad))}")
    neg = vol < 0
    if np.any(neg) and not np.all(neg):
        raise MeshError(
            f"{int(neg.sum())} of {len(tets)} tetrahedra are inverted (negative volume), e.g. tet {int(np.argmax(neg))}"
        )


def surface_nodes(tets: np.ndarray) -> np.ndarray:
    """Sorted indices of nodes on the boundary surface."""
    return np.unique(boundary_faces(tets))

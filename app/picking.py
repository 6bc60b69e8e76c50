"""Picking: which surface vertex is under the cursor, on the current (deformed) surface.

viser click events carry a ray (origin, direction) in world coordinates, not a hit point, so the app
ray-casts the deformed display surface itself: Moller-Trumbore against every triangle (vectorised
numpy; about 0.3 ms for the liver's 5120 triangles), nearest hit in front of the origin, then the
vertex of the hit triangle nearest to the hit point.
"""

from __future__ import annotations

import numpy as np


def ray_triangle_hits(
    origin: np.ndarray, direction: np.ndarray, vertices: np.ndarray, faces: np.ndarray, eps: float = 1e-12
) -> np.ndarray:
    """Ray parameter t of the hit with each triangle, ``inf`` where the ray misses (Moller-Trumbore).

    Args:
        origin: (3,) m, ray origin.
        direction: (3,) ray direction (any length; t is measured in units of its length).
        vertices: (V, 3) m, current vertex positions.
        faces: (S, 3) int, triangles.
        eps: determinant below which a triangle counts as parallel to the ray.

    Returns:
        (S,) t >= 0 of the hit with each triangle (both sides count), ``inf`` for a miss.
    """
    o = np.asarray(origin, float)
    d = np.asarray(direction, float)
    v0 = vertices[faces[:, 0]]
    e1 = vertices[faces[:, 1]] - v0
    e2 = vertices[faces[:, 2]] - v0
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > eps
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - v0
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    # a small barycentric tolerance, so that a ray through an edge or a vertex hits its triangles despite rounding
    hit = ok & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1.0 + 1e-9) & (t >= 0.0)
    return np.where(hit, t, np.inf)


def pick_vertex(
    origin: np.ndarray, direction: np.ndarray, vertices: np.ndarray, faces: np.ndarray
) -> tuple[int, np.ndarray] | None:
    """The surface vertex under a ray: the vertex of the nearest hit triangle closest to the hit point.

    Args:
        origin: (3,) m, ray origin (camera position).
        direction: (3,) ray direction.
        vertices: (V, 3) m, current (deformed) vertex positions.
        faces: (S, 3) int, triangles.

    Returns:
        ``(vertex index, hit point (3,) m)``, or ``None`` when the ray hits nothing.
    """
    vertices = np.asarray(vertices, float)
    faces = np.asarray(faces)
    d = np.asarray(direction, float)
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0.0:
        return None
    t = ray_triangle_hits(origin, d, vertices, faces)
    f = int(np.argmin(t))
    if not np.isfinite(t[f]):
        return None
    hit = np.asarray(origin, float) + t[f] * d
    tri = faces[f]
    k = int(np.argmin(np.linalg.norm(vertices[tri] - hit, axis=1)))
    return int(tri[k]), hit

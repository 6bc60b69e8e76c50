"""Picking: a click ray selects the vertex under the cursor on the current, deformed surface."""

import numpy as np
import pytest

from app.picking import pick_vertex, ray_triangle_hits

TRI_V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
TRI_F = np.array([[0, 1, 2]])


def test_single_triangle_hit_and_nearest_vertex():
    hit = pick_vertex(np.array([0.8, 0.1, 1.0]), np.array([0.0, 0.0, -1.0]), TRI_V, TRI_F)
    assert hit is not None
    v, p = hit
    assert v == 1  # (0.8, 0.1) is closest to vertex (1, 0)
    np.testing.assert_allclose(p, [0.8, 0.1, 0.0], atol=1e-12)


def test_miss_and_behind_and_degenerate_rays_pick_nothing():
    down = np.array([0.0, 0.0, -1.0])
    assert pick_vertex(np.array([0.8, 0.8, 1.0]), down, TRI_V, TRI_F) is None  # outside the triangle
    assert pick_vertex(np.array([0.2, 0.2, -1.0]), down, TRI_V, TRI_F) is None  # triangle behind the origin
    assert pick_vertex(np.array([0.2, 0.2, 1.0]), np.zeros(3), TRI_V, TRI_F) is None
    assert pick_vertex(np.array([0.2, 0.2, 1.0]), np.array([1.0, 0.0, 0.0]), TRI_V, TRI_F) is None  # parallel


def test_nearest_of_two_layers_wins():
    v = np.concatenate([TRI_V, TRI_V + [0.0, 0.0, 0.5]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    t = ray_triangle_hits(np.array([0.1, 0.1, 2.0]), np.array([0.0, 0.0, -1.0]), v, f)
    np.testing.assert_allclose(t, [2.0, 1.5])
    assert pick_vertex(np.array([0.1, 0.1, 2.0]), np.array([0.0, 0.0, -1.0]), v, f)[0] == 3
    assert pick_vertex(np.array([0.1, 0.1, -2.0]), np.array([0.0, 0.0, 1.0]), v, f)[0] == 0


@pytest.fixture(scope="module")
def patch_surface():
    from sim.scenes import make_scene

    sc = make_scene("patch")
    return sc.surface_vertices.copy(), sc.surface_faces.copy()


def test_pick_on_deformed_patch_follows_the_deformation(patch_surface):
    rest, faces = patch_surface
    top = np.where(rest[:, 2] > rest[:, 2].max() - 1e-9)[0]
    v = int(top[np.argmin(np.linalg.norm(rest[top, :2] - [0.01, 0.0], axis=1))])
    # deform: the whole patch slides 12 mm in +x and bulges up by a smooth bump under the vertex
    bump = 0.01 * np.exp(-np.sum((rest[:, :2] - rest[v, :2]) ** 2, axis=1) / (2 * 0.015**2))
    deformed = rest + np.stack([np.full(len(rest), 0.012), np.zeros(len(rest)), bump], axis=1)
    camera = np.array([0.0, -0.15, 0.15])
    ray = deformed[v] + [0.0004, 0.0003, 0.0] - camera  # slightly off the vertex, from an oblique camera
    hit = pick_vertex(camera, ray, deformed, faces)
    assert hit is not None and hit[0] == v
    # the same ray on the rest surface lands elsewhere: picking must use the current surface
    hit_rest = pick_vertex(camera, ray, rest, faces)
    assert hit_rest is None or hit_rest[0] != v


def test_pick_from_below_selects_bottom_vertex(patch_surface):
    rest, faces = patch_surface
    bottom = np.where(rest[:, 2] < rest[:, 2].min() + 1e-9)[0]
    v = int(bottom[np.argmin(np.linalg.norm(rest[bottom, :2] - [-0.02, 0.03], axis=1))])
    hit = pick_vertex(rest[v] - [0.0, 0.0, 0.1], np.array([0.0, 0.0, 1.0]), rest, faces)
    assert hit is not None and hit[0] == v


def test_ray_aimed_at_a_vertex_picks_it_despite_rounding():
    """A ray from an oblique camera through a vertex shared by many triangles of a thin slab (two layers, as the
    patch) picks that vertex on the near layer: rounding at the triangles' corners does not let it slip through."""
    rng = np.random.default_rng(3)
    n = 9
    axis = np.linspace(-0.05, 0.05, n)
    g = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    g += rng.normal(scale=1e-4, size=g.shape)  # awkward coordinates, as a deformed mesh has
    corners = [i * n + j for i in range(n - 1) for j in range(n - 1)]
    quads = [(k, k + n, k + n + 1, k + 1) for k in corners]
    tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    top = np.column_stack([g, np.full(len(g), 0.0015)])
    bottom = np.column_stack([g, np.full(len(g), -0.0015)])
    verts, faces = np.concatenate([top, bottom]), np.concatenate([tris, tris + len(g)])
    camera = np.array([0.0, -0.1, 0.1])
    for vertex in range(len(g)):
        hit = pick_vertex(camera, verts[vertex] - camera, verts, faces)
        assert hit is not None and hit[0] == vertex, (vertex, hit)

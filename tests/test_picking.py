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

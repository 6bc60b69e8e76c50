"""Loading user meshes: every bad mesh gets a MeshError that names the problem; good ones load and
tetrahedralise correctly. All files are generated in tmp_path (no fixtures on disk)."""

from __future__ import annotations

import meshio
import numpy as np
import pytest
import trimesh

from sim.io import load_mesh, tetrahedralise_surface, winding_number
from sim.mesh import (
    MeshError,
    barycentric,
    boundary_faces,
    closest_points_on_triangles,
    grid_tet_mesh,
    signed_volumes,
    validate_tet_mesh,
)


def _cube_tets(size: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    return grid_tet_mesh((2, 2, 2), np.zeros(3), np.full(3, size))


def _write_tets(path, nodes, tets) -> None:
    meshio.write(path, meshio.Mesh(nodes, [("tetra", np.asarray(tets))]))


# ---------------------------------------------------------------------------- tet meshes (meshio)


@pytest.mark.parametrize("suffix", [".msh", ".vtk", ".vtu"])
def test_tet_mesh_round_trip(tmp_path, suffix):
    nodes, tets = _cube_tets()
    path = tmp_path / f"cube{suffix}"
    _write_tets(path, nodes, tets)
    m = load_mesh(path)
    assert m.tets.shape == tets.shape
    np.testing.assert_allclose(m.nodes, nodes)
    # total volume of a 5 cm cube: 1.25e-4 m^3
    assert signed_volumes(m.nodes, m.tets).sum() == pytest.approx(0.05**3, rel=1e-9)


def test_negatively_oriented_file_is_reoriented(tmp_path):
    nodes, tets = _cube_tets()
    flipped = tets[:, [0, 1, 3, 2]]
    assert np.all(signed_volumes(nodes, flipped) < 0)
    _write_tets(tmp_path / "flipped.vtk", nodes, flipped)
    m = load_mesh(tmp_path / "flipped.vtk")
    assert np.all(signed_volumes(m.nodes, m.tets) > 0)


def test_unused_nodes_are_dropped(tmp_path):
    nodes, tets = _cube_tets()
    extra = np.vstack([nodes, [[0.01, 0.01, 0.2]]])  # a stray node no tet uses (massless if kept)
    _write_tets(tmp_path / "stray.vtu", extra, tets)
    m = load_mesh(tmp_path / "stray.vtu")
    assert len(m.nodes) == len(nodes)


def test_missing_file(tmp_path):
    with pytest.raises(MeshError, match="does not exist"):
        load_mesh(tmp_path / "nothing.msh")


def test_unknown_suffix(tmp_path):
    p = tmp_path / "liver.xyz"
    p.write_text("1 2 3\n")
    with pytest.raises(MeshError, match=r"unknown mesh format '\.xyz'.*\.msh"):
        load_mesh(p)


@pytest.mark.parametrize("suffix", [".msh", ".vtk", ".vtu"])
def test_unreadable_tet_file(tmp_path, suffix):
    # meshio calls sys.exit() on some garbage files: that must become a MeshError, not a dead process
    p = tmp_path / f"garbage{suffix}"
    p.write_text("this is not a mesh\n")
    with pytest.raises(MeshError, match="could not read garbage"):
        load_mesh(p)


def test_file_without_tets(tmp_path):
    tri = trimesh.creation.box([0.05, 0.05, 0.05])
    meshio.write(tmp_path / "shell.vtk", meshio.Mesh(tri.vertices, [("triangle", tri.faces)]))
    with pytest.raises(MeshError, match=r"no tetrahedra \(cell types: triangle\)"):
        load_mesh(tmp_path / "shell.vtk")


def test_degenerate_tet(tmp_path):
    nodes, tets = _cube_tets()
    nodes = np.vstack([nodes, nodes[tets[0, :3]].mean(axis=0)])  # a point in the plane of a face of tet 0
    bad = np.vstack([tets, [[tets[0, 0], tets[0, 1], tets[0, 2], len(nodes) - 1]]])
    _write_tets(tmp_path / "flat.msh", nodes, bad)
    with pytest.raises(MeshError, match="1 degenerate .*zero-volume.*tet 48"):
        load_mesh(tmp_path / "flat.msh")


def test_repeated_node_tet():
    nodes, tets = _cube_tets()
    tets = tets.copy()
    tets[5, 3] = tets[5, 0]
    with pytest.raises(MeshError, match="use a node twice, e.g. tet 5"):
        validate_tet_mesh(nodes, tets)


def test_inverted_tets(tmp_path):
    nodes, tets = _cube_tets()
    tets = tets.copy()
    tets[[3, 7]] = tets[[3, 7]][:, [0, 1, 3, 2]]
    _write_tets(tmp_path / "inverted.msh", nodes, tets)
    with pytest.raises(MeshError, match="2 of 48 tetrahedra are inverted.*tet 3"):
        load_mesh(tmp_path / "inverted.msh")


def test_millimetre_units_are_refused(tmp_path):
    nodes, tets = _cube_tets()
    _write_tets(tmp_path / "liver_mm.msh", nodes * 5000.0, tets)  # 250 "m" across: really 250 mm
    with pytest.raises(MeshError, match=r"250 m across.*millimetres.*0\.25 m.*0\.001"):
        load_mesh(tmp_path / "liver_mm.msh")


def test_microscopic_mesh_is_refused():
    nodes, tets = _cube_tets(size=1e-4)
    with pytest.raises(MeshError, match="0.1 mm across"):
        validate_tet_mesh(nodes, tets)


def test_nan_and_bad_indices():
    nodes, tets = _cube_tets()
    with pytest.raises(MeshError, match="non-finite"):
        validate_tet_mesh(np.where(np.arange(len(nodes))[:, None] == 2, np.nan, nodes), tets)
    with pytest.raises(MeshError, match=f"tet indices run from 0 to {len(nodes)}"):
        validate_tet_mesh(nodes, np.vstack([tets, [[0, 1, 2, len(nodes)]]]))
    with pytest.raises(MeshError, match="no tetrahedra"):
        validate_tet_mesh(nodes, np.zeros((0, 4), int))


# ---------------------------------------------------------------------------- surfaces (trimesh)


def test_surface_tetrahedralisation_volume_and_embedding(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    sphere.export(tmp_path / "ball.stl")
    m = load_mesh(tmp_path / "ball.stl")
    assert 800 <= len(m.tets) <= 2500  # about the default target of 1500
    vol = signed_volumes(m.nodes, m.tets)
    assert np.all(vol > 0)
    # V = 4/3 pi r^3 for the ball; the snapped grid must match the surface's volume within 5%
    assert vol.sum() == pytest.approx(sphere.volume, rel=0.05)
    # the display surface is the input surface, embedded: barycentric weights reproduce it exactly ...
    tet, w = barycentric(m.surface_vertices, m.nodes, m.tets)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    rebuilt = np.einsum("pk,pki->pi", w, m.nodes[m.tets[tet]])
    np.testing.assert_allclose(rebuilt, m.surface_vertices, atol=1e-12)
    # ... and each vertex lies in, or close outside, the tet it is embedded in (snapped boundary)
    boundary = trimesh.Trimesh(m.nodes, boundary_faces(m.tets), process=False)
    outside = winding_number(m.surface_vertices, boundary) < 0.5
    gap = np.linalg.norm(closest_points_on_triangles(m.surface_vertices[outside], boundary.triangles)
                         - m.surface_vertices[outside], axis=1)  # fmt: skip
    cell = np.cbrt(6 * vol.mean())
    assert gap.max(initial=0.0) < 0.4 * cell


def test_box_surface_is_exact():
    # a box is tiled exactly by the snapped grid: volume exact, every vertex inside (weights >= 0)
    box = trimesh.creation.box([0.10, 0.06, 0.03])
    m = tetrahedralise_surface(box.vertices, box.faces)
    assert signed_volumes(m.nodes, m.tets).sum() == pytest.approx(0.10 * 0.06 * 0.03, rel=1e-9)
    _, w = barycentric(m.surface_vertices, m.nodes, m.tets)
    assert w.min() > -1e-9


def test_snapping_makes_volume_closer_than_plain_grid():
    torus = trimesh.creation.torus(0.05, 0.02)
    plain = tetrahedralise_surface(torus.vertices, torus.faces, snap=False)
    snapped = tetrahedralise_surface(torus.vertices, torus.faces)
    err = [abs(signed_volumes(m.nodes, m.tets).sum() / torus.volume - 1) for m in (plain, snapped)]
    assert err[1] < err[0]
    assert err[1] < 0.05


def test_boundary_faces_are_wound_outward():
    nodes, tets = _cube_tets()
    faces = boundary_faces(tets)
    assert len(faces) == 6 * 2 * 4  # 6 sides of 2 x 2 squares, 2 triangles each
    closed = trimesh.Trimesh(nodes, faces, process=False)
    assert closed.volume == pytest.approx(0.05**3, rel=1e-9)  # positive: normals point out


def test_cell_size_sets_resolution():
    box = trimesh.creation.box([0.04, 0.04, 0.04])
    m = tetrahedralise_surface(box.vertices, box.faces, cell_size=0.01)
    assert len(m.tets) == 4 * 4 * 4 * 6


def test_closest_points_on_triangles_match_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    p = np.random.default_rng(0).normal(size=(200, 3)) * 0.05
    q = closest_points_on_triangles(p, np.asarray(sphere.triangles))
    d = np.linalg.norm(q - p, axis=1)
    # never farther than the nearest vertex; on the (faceted) sphere of radius 0.05 m
    assert np.all(d <= np.linalg.norm(p[:, None] - sphere.vertices[None], axis=2).min(axis=1) + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 0.05, atol=5e-4)


def test_open_surface_is_not_watertight(tmp_path):
    box = trimesh.creation.box([0.05, 0.05, 0.05])
    holed = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    holed.export(tmp_path / "open.obj")
    with pytest.raises(MeshError, match="open.obj is not watertight"):
        load_mesh(tmp_path / "open.obj")


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".ply"])
def test_unreadable_or_empty_surface(tmp_path, suffix):
    p = tmp_path / f"junk{suffix}"
    p.write_text("garbage, not a surface\n")
    with pytest.raises(MeshError, match=f"junk{suffix}"):
        load_mesh(p)
    e = tmp_path / f"empty{suffix}"
    e.write_bytes(b"")
    with pytest.raises(MeshError, match=f"empty{suffix}"):
        load_mesh(e)


def test_surface_in_millimetres_is_refused(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=2, radius=125.0)  # a 250 mm "liver" written in mm
    ball.export(tmp_path / "liver_mm.obj")
    with pytest.raises(MeshError, match=r"liver_mm.obj is 250 m across.*millimetres"):
        load_mesh(tmp_path / "liver_mm.obj")


def test_inward_wound_surface_is_accepted():
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    m = tetrahedralise_surface(ball.vertices, ball.faces[:, ::-1])
    assert signed_volumes(m.nodes, m.tets).sum() == pytest.approx(ball.volume, rel=0.08)
    assert trimesh.Trimesh(m.surface_vertices, m.surface_faces).volume > 0

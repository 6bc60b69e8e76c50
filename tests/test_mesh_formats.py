"""Every mesh format is read (files written here), with its unit and up axis applied; a bad file is refused with one
line and nothing else is printed."""

from __future__ import annotations

import subprocess
import sys

import meshio
import numpy as np
import pytest
import trimesh

from sim.mesh import MeshError, grid_tet_mesh, signed_volumes
from sim.mesh_formats import read_mesh_file
from sim.mesh_scene import build_mesh_scene, place_mesh, up_rotation
from sim.mesh_spec import MeshSpecError, parse_mesh_spec


def _cube(size: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """A cube of ``size`` file units (2 x 2 x 2 cells, 48 tets)."""
    return grid_tet_mesh((2, 2, 2), np.zeros(3), np.full(3, size))


def write_gmsh1(path, nodes, tets, phys=None) -> None:
    """The legacy gmsh format 1 ($NOD / $ELM); tets of type 4 with physical group ``phys[i]``."""
    phys = np.ones(len(tets), int) if phys is None else phys
    lines = ["$NOD", str(len(nodes))] + [f"{i + 1} {x:.9g} {y:.9g} {z:.9g}" for i, (x, y, z) in enumerate(nodes)]
    lines += ["$ENDNOD", "$ELM", str(len(tets))]
    for i, (t, p) in enumerate(zip(tets, phys, strict=True)):
        lines.append(f"{i + 1} 4 {p} 1 4 " + " ".join(str(n + 1) for n in t))
    path.write_text("\n".join(lines + ["$ENDELM", ""]))


def write_vtk_polydata(path, v, f, binary: bool, v51: bool = False) -> None:
    """A legacy VTK POLYDATA surface, ASCII or binary (big-endian), in the 4.x or the 5.1 (OFFSETS) layout."""
    version = b"5.1" if v51 else b"3.0"
    out = [b"# vtk DataFile Version " + version + b"\n", b"surface\n", b"BINARY\n" if binary else b"ASCII\n",
           b"DATASET POLYDATA\n", f"POINTS {len(v)} float\n".encode()]  # fmt: skip

    def block(a, fmt):
        a = np.asarray(a)
        return a.astype(fmt).tobytes() + b"\n" if binary else (" ".join(map(str, a.ravel().tolist())) + "\n").encode()

    out.append(block(v, ">f4"))
    if v51:
        out += [f"POLYGONS {len(f) + 1} {3 * len(f)}\n".encode(), b"OFFSETS vtktypeint64\n",
                block(np.arange(len(f) + 1) * 3, ">i8"), b"CONNECTIVITY vtktypeint64\n", block(f, ">i8")]  # fmt: skip
    else:
        out += [f"POLYGONS {len(f)} {4 * len(f)}\n".encode(), block(np.hstack([np.full((len(f), 1), 3), f]), ">i4")]
    path.write_bytes(b"".join(out))


def _ball(radius: float = 4.0) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=radius)


# ---------------------------------------------------------------------------------------------------- every format
@pytest.mark.parametrize("fmt", ["gmsh1", "gmsh22", "gmsh22-binary", "gmsh4", "vtk", "vtk-binary", "vtu"])
def test_tet_formats(tmp_path, fmt):
    nodes, tets = _cube()
    if fmt == "gmsh1":
        path = tmp_path / "cube.msh"
        write_gmsh1(path, nodes, tets)
    else:
        suffix = ".vtu" if fmt == "vtu" else ".vtk" if fmt.startswith("vtk") else ".msh"
        path = tmp_path / f"cube{suffix}"
        kw = {"file_format": {"gmsh22": "gmsh22", "gmsh22-binary": "gmsh22", "gmsh4": "gmsh"}.get(fmt, None)}
        kw = {k: v for k, v in kw.items() if v}
        meshio.write(path, meshio.Mesh(nodes, [("tetra", tets)]), binary=fmt.endswith("binary"), **kw)
    raw = read_mesh_file(path)
    assert raw.is_volume and raw.tets.shape == tets.shape
    np.testing.assert_allclose(raw.points[np.unique(raw.tets)], nodes, atol=1e-6)


@pytest.mark.parametrize("fmt", ["obj", "stl", "stl-ascii", "ply", "off", "vtk-polydata", "vtk-polydata-binary",
                                 "vtk51-polydata-binary"])  # fmt: skip
def test_surface_formats(tmp_path, fmt):
    ball = _ball()
    if fmt.startswith("vtk"):
        path = tmp_path / "ball.vtk"
        write_vtk_polydata(path, ball.vertices, ball.faces, fmt.endswith("binary"), v51=fmt.startswith("vtk51"))
    elif fmt == "stl-ascii":
        path = tmp_path / "ball.stl"
        path.write_text(trimesh.exchange.stl.export_stl_ascii(ball))
    else:
        path = tmp_path / f"ball.{fmt}"
        ball.export(path)
    raw = read_mesh_file(path)
    assert not raw.is_volume
    assert len(raw.triangles) == len(ball.faces)
    closed = trimesh.Trimesh(raw.points, raw.triangles)
    assert closed.is_watertight
    assert abs(closed.volume) == pytest.approx(ball.volume, rel=1e-4)


def test_gmsh_physical_groups_are_regions(tmp_path):
    nodes, tets = _cube(0.05)
    lower = nodes[tets].mean(axis=1)[:, 2] < 0.025
    write_gmsh1(tmp_path / "g1.msh", nodes, tets, np.where(lower, 7, 8))
    m = meshio.Mesh(nodes, [("tetra", tets)], cell_data={"gmsh:physical": [np.where(lower, 7, 8)],
                                                          "gmsh:geometrical": [np.ones(len(tets), int)]},
                    field_data={"base": np.array([7, 3]), "top": np.array([8, 3])})  # fmt: skip
    meshio.write(tmp_path / "g22.msh", m, file_format="gmsh22", binary=False)
    for name, group in (("g1.msh", "7"), ("g22.msh", "base")):
        spec = parse_mesh_spec({"file": str(tmp_path / name), "origin": "file", "fixed": [{"group": group}]})
        scene = build_mesh_scene(spec)
        assert np.all(scene.mesh.nodes[scene.fixed, 2] <= 0.025 + 1e-9)  # the lower layer's nodes only
        assert len(scene.fixed) == 18  # 3 x 3 nodes in each of the layers z = 0 and 25 mm
    with pytest.raises(MeshSpecError, match=r"group 'lid' is not in the mesh file \(its groups: base, top\)"):
        build_mesh_scene(parse_mesh_spec({"file": str(tmp_path / "g22.msh"), "fixed": [{"group": "lid"}]}))


# ---------------------------------------------------------------------------------------------------- units and axes
def test_units_and_up_axis_are_applied(tmp_path):
    nodes, tets = _cube(1.0)
    nodes = nodes * np.array([20.0, 8.0, 4.0])  # 20 x 8 x 4 cm, y is the file's 8 cm side
    meshio.write(tmp_path / "box.vtu", meshio.Mesh(nodes, [("tetra", tets)]))
    placed = place_mesh(parse_mesh_spec({"file": str(tmp_path / "box.vtu"), "unit": "cm", "up": "y"}))
    x = placed.mesh.nodes
    np.testing.assert_allclose(np.ptp(x, axis=0), [0.20, 0.04, 0.08], atol=1e-12)  # y up: the 8 cm side is z
    np.testing.assert_allclose(x.min(axis=0), [-0.10, -0.02, 0.0], atol=1e-12)  # centred, resting on z = 0
    assert np.all(signed_volumes(x, placed.mesh.tets) > 0)  # a proper rotation keeps the orientation
    moved = place_mesh(parse_mesh_spec({"file": str(tmp_path / "box.vtu"), "unit": 0.01, "up": "y",
                                        "translation_mm": [0, 0, 30], "rotation_deg": [0, 0, 90]}))  # fmt: skip
    np.testing.assert_allclose(np.ptp(moved.mesh.nodes, axis=0), [0.04, 0.20, 0.08], atol=1e-12)
    assert moved.mesh.nodes[:, 2].min() == pytest.approx(0.03)
    for up in ("x", "y", "z", "-x", "-y", "-z"):
        r = up_rotation(up)
        axis = np.zeros(3)
        axis["xyz".index(up[-1])] = -1.0 if up.startswith("-") else 1.0
        np.testing.assert_allclose(r @ axis, [0, 0, 1], atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_unitless_mesh_says_which_unit_fits(tmp_path):
    ball = _ball(radius=3.2)  # 6.4 units across, as the OBJ of the issue
    ball.export(tmp_path / "organ.obj")
    with pytest.raises(MeshSpecError, match=r"6.4 m across with unit = 'm'.*give unit = 'cm'"):
        place_mesh(parse_mesh_spec({"file": str(tmp_path / "organ.obj")}))
    placed = place_mesh(parse_mesh_spec({"file": str(tmp_path / "organ.obj"), "unit": "cm", "resolution_mm": 10}))
    assert np.ptp(placed.mesh.surface_vertices, axis=0).max() == pytest.approx(0.064, rel=1e-3)
    assert placed.quality.elements > 50 and placed.quality.worst_dihedral_deg > 5


# ---------------------------------------------------------------------------------------------------- refusals
@pytest.mark.parametrize(
    "name, content, match",
    [
        ("junk.msh", b"this is not a mesh\n", r"junk.msh is not a gmsh file"),
        ("bad1.msh", b"$NOD\n2\n1 0 0 0\n$ENDNOD\n", r"bad1.msh is not a valid gmsh 1 file"),
        (
            "junk.vtk",
            b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n0 0\n",
            r"could not read junk.vtk|junk.vtk",
        ),
        ("junk.vtu", b"<VTKFile>", r"could not read junk.vtu as a .vtu mesh"),
        ("junk.obj", b"garbage, not a surface\n", r"junk.obj has no triangles"),
        ("junk.off", b"OFF\n3 1 0\n0 0 0\n", r"junk.off"),
        ("empty.stl", b"", r"empty.stl is empty \(0 bytes\)"),
        ("organ.xyz", b"1 2 3\n", r"unknown mesh format '.xyz' of organ.xyz; use one of .msh, .vtk, .vtu, .obj"),
    ],
)
def test_bad_files_are_refused_with_one_line(tmp_path, name, content, match):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(MeshError, match=match) as e:
        read_mesh_file(tmp_path / name)
    assert "\n" not in str(e.value)


def test_cli_prints_one_line_and_nothing_else(tmp_path):
    """meshio prints its own lines on a bad VTK file: ``settle --mesh`` shows one ``error:`` line, nothing else."""
    bad = tmp_path / "organ.vtk"
    bad.write_bytes(b"# vtk DataFile Version 3.0\nx\nBINARY\nDATASET STRUCTURED_POINTS\nDIMENSIONS 2 2\n")
    out = subprocess.run([sys.executable, "-m", "app.cli", "settle", "--out", str(tmp_path / "o.npz"), "--mesh",
                          str(bad)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 2
    assert out.stdout == ""
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "organ.vtk" in lines[0], out.stderr


# ---------------------------------------------------------------------------------------------------- tetrahedralisers
def test_tetrahedralisers_and_their_quality_report():
    from sim.tetra import dihedral_angles, quality, tetrahedralise

    nodes, tets = grid_tet_mesh((1, 1, 1), np.zeros(3), np.ones(3))
    np.testing.assert_allclose([dihedral_angles(nodes, tets).min(), dihedral_angles(nodes, tets).max()], [45, 90])
    q = quality(nodes, tets, 1.0)
    assert (q.elements, q.nodes) == (6, 8) and q.volume_error == pytest.approx(0.0, abs=1e-12)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    for method in ("grid", "ftetwild"):
        mesh, q = tetrahedralise(ball.vertices, ball.faces, 0.012, method, "ball")
        assert q.method == method and q.elements == len(mesh.tets) > 100
        assert np.all(signed_volumes(mesh.nodes, mesh.tets) > 0)
        assert abs(q.volume_error) < 0.05 and q.worst_dihedral_deg > 5.0
        np.testing.assert_allclose(mesh.surface_vertices, ball.vertices)  # the input surface is the display surface
    opened = trimesh.Trimesh(ball.vertices, ball.faces[:-3], process=False)  # three faces missing: not watertight
    mesh, q = tetrahedralise(opened.vertices, opened.faces, 0.012, "auto", "holed")
    assert q.method == "ftetwild" and len(mesh.tets) > 100  # the grid refuses it; fTetWild meshes its envelope
    with pytest.raises(MeshError, match="holed is not watertight"):
        tetrahedralise(opened.vertices, opened.faces, 0.012, "grid", "holed")

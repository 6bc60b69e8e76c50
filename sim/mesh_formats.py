"""Reading a mesh file of any common format into plain arrays (``RawMesh``), in the file's own units and axes.

Formats (by suffix):

- ``.msh``: gmsh 1 (legacy ``$NOD`` / ``$ELM``, read here), gmsh 2.2 and 4 (ASCII or binary, meshio); physical
  groups become named node sets (``RawMesh.groups``).
- ``.vtk``: legacy VTK, ASCII or binary: ``UNSTRUCTURED_GRID`` (meshio) and ``POLYDATA`` (read here: ``POINTS``
  and ``POLYGONS`` or ``TRIANGLE_STRIPS``, in the 4.x layout or the 5.1 ``OFFSETS`` / ``CONNECTIVITY`` one).
- ``.vtu``: VTK XML unstructured grid (meshio).
- ``.obj``, ``.stl``, ``.ply``, ``.off``: triangle surfaces (trimesh).

A file with tetrahedra gives ``tets``; one with only triangles gives ``triangles`` (a surface, tetrahedralised by
``sim.tetra``). Every failure is a ``MeshError`` with one line naming the file and what is wrong; nothing else is
printed (meshio's and the C++ libraries' own prints are silenced at the file-descriptor level, ``quiet``).
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim.mesh import MeshError

TET_FORMATS = (".msh", ".vtk", ".vtu")
SURFACE_FORMATS = (".obj", ".stl", ".ply", ".off")
FORMATS = TET_FORMATS + SURFACE_FORMATS
MAX_FILE_BYTES = 1 << 30  # 1 GiB: larger files are refused before reading


@dataclass
class RawMesh:
    """A mesh as read, before units and axes: points (N, 3) in the file's unit, tets (T, 4) or triangles (F, 3)
    indexing them, and named node sets (gmsh physical groups: name -> node indices (k,))."""

    points: np.ndarray
    tets: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.int64))
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    groups: dict[str, np.ndarray] = field(default_factory=dict)
    format: str = ""  # what was read, e.g. "gmsh 1", "vtk polydata (binary)"

    @property
    def is_volume(self) -> bool:
        return len(self.tets) > 0


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Send everything written to stdout and stderr (Python's and the C/C++ libraries', file descriptors 1 and 2) to
    /dev/null while active: meshio, fTetWild and TetGen print their own lines."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        with open(os.devnull, "w") as out, contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)


def read_mesh_file(path: str | Path) -> RawMesh:
    """Read ``path`` (any of ``FORMATS``) as a ``RawMesh``; ``MeshError`` with one line for anything bad."""
    path = Path(path)
    if not path.exists():
        raise MeshError(f"mesh file {str(path)!r} does not exist")
    if not path.is_file():
        raise MeshError(f"mesh path {str(path)!r} is not a file")
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        shown = suffix or "(no suffix)"
        raise MeshError(f"unknown mesh format {shown!r} of {path.name}; use one of {', '.join(FORMATS)}")
    size = path.stat().st_size
    if size == 0:
        raise MeshError(f"{path.name} is empty (0 bytes)")
    if size > MAX_FILE_BYTES:
        raise MeshError(f"{path.name} is {size / 2**30:.1f} GiB: at most {MAX_FILE_BYTES >> 30} GiB is read")
    try:
        if suffix == ".msh":
            raw = _read_gmsh(path)
        elif suffix == ".vtk" and _vtk_dataset(path) == "POLYDATA":
            raw = read_vtk_polydata(path)
        elif suffix in TET_FORMATS:
            raw = _read_meshio(path, {".vtk": "vtk", ".vtu": "vtu"}[suffix])
        else:
            raw = _read_surface(path)
    except MeshError as e:
        text = str(e)
        raise MeshError(text if path.name in text else f"{path.name}: {text}") from None
    except (Exception, SystemExit) as e:  # any library's failure on a bad file: one line, never a traceback
        why = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise MeshError(f"could not read {path.name} as a {suffix} mesh ({why})") from None
    return _checked(raw, path.name)


def _checked(raw: RawMesh, name: str) -> RawMesh:
    pts = np.asarray(raw.points, float)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise MeshError(f"{name} has no points")
    if pts.shape[1] == 2:
        raise MeshError(f"{name} has 2-D points; tissue needs a 3-D mesh")
    if pts.shape[1] != 3:
        raise MeshError(f"{name} has points of {pts.shape[1]} coordinates; need 3")
    if not np.all(np.isfinite(pts)):
        raise MeshError(f"{name} has non-finite point coordinates (NaN or inf)")
    for what, cells in (("tetrahedra", raw.tets), ("triangles", raw.triangles)):
        if len(cells) and (cells.min() < 0 or cells.max() >= len(pts)):
            raise MeshError(f"{name}: its {what} index points {cells.min()}..{cells.max()} but it has {len(pts)}")
    if not raw.is_volume and len(raw.triangles) == 0:
        raise MeshError(f"{name} has neither tetrahedra nor triangles (a volume or a closed surface is needed)")
    raw.points = pts
    return raw


# ---------------------------------------------------------------------------------------------------- gmsh
def _gmsh_version(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(4096)
    if b"$NOD" in head and b"$MeshFormat" not in head:
        return "1"
    m = re.search(rb"\$MeshFormat\s+([0-9.]+)", head)
    if m is None:
        raise MeshError(f"{path.name} is not a gmsh file (no $MeshFormat nor $NOD section)")
    return m.group(1).decode()


def _read_gmsh(path: Path) -> RawMesh:
    version = _gmsh_version(path)
    if version == "1":
        return read_gmsh1(path)
    if not (version.startswith("2") or version.startswith("4")):
        raise MeshError(f"{path.name} is gmsh format {version}; read are 1, 2.2 and 4")
    raw = _read_meshio(path, "gmsh")
    raw.format = f"gmsh {version}"
    return raw


def read_gmsh1(path: str | Path) -> RawMesh:
    """The legacy gmsh format 1: ``$NOD`` (count, then ``id x y z``) and ``$ELM`` (count, then ``id type
    physical elementary n node...``); tets are type 4, triangles type 2; physical ids name the groups."""
    path = Path(path)
    words = path.read_text(encoding="latin-1").split()
    try:
        i = words.index("$NOD")
        n = int(words[i + 1])
        block = np.array(words[i + 2 : i + 2 + 4 * n], float).reshape(n, 4)
        if words[i + 2 + 4 * n] != "$ENDNOD":
            raise MeshError("its $NOD section does not end in $ENDNOD where its count says")
        ids = block[:, 0].astype(np.int64)
        index = {int(k): j for j, k in enumerate(ids)}
        j = words.index("$ELM")
        m = int(words[j + 1])
        k = j + 2
        tets, tris, tet_phys, tri_phys = [], [], [], []
        for _ in range(m):
            etype, phys, nn = int(words[k + 1]), int(words[k + 2]), int(words[k + 4])
            nodes = [index[int(w)] for w in words[k + 5 : k + 5 + nn]]
            if etype == 4:
                tets.append(nodes)
                tet_phys.append(phys)
            elif etype == 2:
                tris.append(nodes)
                tri_phys.append(phys)
            k += 5 + nn
        if words[k] != "$ENDELM":
            raise MeshError("its $ELM section does not end in $ENDELM where its count says")
    except (ValueError, IndexError, KeyError) as e:
        raise MeshError(f"{path.name} is not a valid gmsh 1 file ({type(e).__name__}: {e})") from None
    tets = np.array(tets, np.int64).reshape(-1, 4)
    tris = np.array(tris, np.int64).reshape(-1, 3)
    groups: dict[str, list] = {}
    for cells, phys in ((tets, tet_phys), (tris, tri_phys)):
        for c, p in zip(cells, phys, strict=True):
            if p > 0:
                groups.setdefault(str(p), []).extend(c.tolist())
    return RawMesh(block[:, 1:], tets, tris, {k: np.unique(v) for k, v in groups.items()}, "gmsh 1")


# ---------------------------------------------------------------------------------------------------- meshio
def _read_meshio(path: Path, fmt: str) -> RawMesh:
    import meshio

    with quiet():
        m = meshio.read(path, file_format=fmt)
    tets = [np.asarray(c.data) for c in m.cells if c.type == "tetra"]
    tris = [np.asarray(c.data) for c in m.cells if c.type == "triangle"]
    quads = [np.asarray(c.data) for c in m.cells if c.type == "quad"]
    tris += [q[:, [0, 1, 2]] for q in quads] + [q[:, [0, 2, 3]] for q in quads]
    if not tets and not tris:
        kinds = sorted({c.type for c in m.cells}) or ["none"]
        raise MeshError(f"{path.name} has no tetrahedra and no surface triangles (cell types: {', '.join(kinds)})")
    groups = _meshio_groups(m)
    raw = RawMesh(
        np.asarray(m.points, float),
        np.concatenate(tets).astype(np.int64) if tets else np.zeros((0, 4), np.int64),
        np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64),
        groups,
        fmt,
    )
    return raw


def _meshio_groups(m) -> dict[str, np.ndarray]:
    """gmsh physical groups of a meshio mesh: name (or the number, where unnamed) -> the nodes of its cells."""
    phys = m.cell_data.get("gmsh:physical")
    if phys is None:
        return {}
    names = {int(v[0]): k for k, v in (m.field_data or {}).items()}
    groups: dict[str, list] = {}
    for block, tags in zip(m.cells, phys, strict=True):
        for tag in np.unique(tags):
            if tag > 0:
                nodes = np.asarray(block.data)[np.asarray(tags) == tag].ravel()
                groups.setdefault(names.get(int(tag), str(int(tag))), []).extend(nodes.tolist())
    return {k: np.unique(np.asarray(v, np.int64)) for k, v in groups.items()}


# ---------------------------------------------------------------------------------------------------- VTK polydata
def _vtk_dataset(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(1024)
    m = re.search(rb"DATASET\s+(\w+)", head)
    return m.group(1).decode().upper() if m else ""


_VTK_TYPES = {"float": ">f4", "double": ">f8", "int": ">i4", "long": ">i8", "vtktypeint64": ">i8",
              "vtktypeint32": ">i4", "unsigned_int": ">u4", "unsigned_long": ">u8", "short": ">i2"}  # fmt: skip


class _Tokens:
    """A legacy VTK file read token by token (ASCII) or in raw big-endian blocks (binary)."""

    def __init__(self, data: bytes, binary: bool) -> None:
        self.data, self.pos, self.binary = data, 0, binary

    def word(self) -> str:
        m = re.compile(rb"\s*(\S+)").match(self.data, self.pos)
        if m is None:
            raise MeshError("the file ends early")
        self.pos = m.end()
        return m.group(1).decode("latin-1")

    def line(self) -> str:
        end = self.data.find(b"\n", self.pos)
        end = len(self.data) if end < 0 else end
        text = self.data[self.pos : end].decode("latin-1")
        self.pos = end + 1
        return text

    def array(self, count: int, vtk_type: str) -> np.ndarray:
        dtype = _VTK_TYPES.get(vtk_type.lower())
        if dtype is None:
            raise MeshError(f"data type {vtk_type!r} is not read (allowed: {', '.join(_VTK_TYPES)})")
        if not self.binary:
            return np.array([self.word() for _ in range(count)], float if "f" in dtype else np.int64)
        end = self.data.find(b"\n", self.pos)  # the block starts on the line after its header
        if end < 0 or self.data[self.pos : end].strip():
            raise MeshError("a binary block does not start on the line after its header")
        self.pos = end + 1
        nbytes = count * np.dtype(dtype).itemsize
        if self.pos + nbytes > len(self.data):
            raise MeshError("the file ends inside a binary block")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += nbytes
        return out.astype(float if "f" in dtype else np.int64)


def read_vtk_polydata(path: str | Path) -> RawMesh:
    """A legacy VTK ``POLYDATA`` file, ASCII or binary: its ``POINTS`` and its ``POLYGONS`` (fan-triangulated) or
    ``TRIANGLE_STRIPS``; ``LINES``, ``VERTICES`` and the point or cell data are skipped."""
    path = Path(path)
    data = path.read_bytes()
    t = _Tokens(data, False)
    t.line()  # "# vtk DataFile Version x.y"
    t.line()  # title
    mode = t.line().strip().upper()
    if mode not in ("ASCII", "BINARY"):
        raise MeshError(f"{path.name}: third line must be ASCII or BINARY, got {mode!r}")
    t.binary = mode == "BINARY"
    points, faces = None, []
    while True:
        try:
            key = t.word().upper()
        except MeshError:
            break
        if key == "DATASET":
            t.word()
        elif key == "POINTS":
            n, kind = int(t.word()), t.word()
            points = t.array(3 * n, kind).reshape(n, 3)
        elif key in ("POLYGONS", "TRIANGLE_STRIPS", "LINES", "VERTICES"):
            faces += _vtk_cells(t, key)
        elif key in ("POINT_DATA", "CELL_DATA", "METADATA", "FIELD"):
            break  # the geometry is read: the data sections follow it
        else:
            raise MeshError(f"{path.name}: unexpected {key!r} in a POLYDATA file")
    if points is None:
        raise MeshError(f"{path.name} has no POINTS section")
    tris = np.array(faces, np.int64).reshape(-1, 3)
    return RawMesh(points, triangles=tris, format=f"vtk polydata ({mode.lower()})")


def _vtk_cells(t: _Tokens, key: str) -> list[list[int]]:
    """The triangles of one POLYGONS / TRIANGLE_STRIPS section (4.x: size-prefixed lists; 5.1: OFFSETS and
    CONNECTIVITY arrays); LINES and VERTICES are read and dropped."""
    n, size = int(t.word()), int(t.word())
    save = t.pos
    if t.word().upper() == "OFFSETS":  # 5.1 layout: n offsets, then size connectivity entries
        offsets = t.array(n, t.word())
        if t.word().upper() != "CONNECTIVITY":
            raise MeshError(f"{key}: OFFSETS without CONNECTIVITY")
        conn = t.array(size, t.word())
        cells = [conn[offsets[i] : offsets[i + 1]] for i in range(n - 1)]
    else:
        t.pos = save
        flat = t.array(size, "int")
        cells, i = [], 0
        for _ in range(n):
            k = int(flat[i])
            cells.append(flat[i + 1 : i + 1 + k])
            i += 1 + k
    out: list[list[int]] = []
    for c in cells:
        c = [int(v) for v in c]
        if key == "POLYGONS" and len(c) >= 3:
            out += [[c[0], c[j], c[j + 1]] for j in range(1, len(c) - 1)]
        elif key == "TRIANGLE_STRIPS":
            out += [[c[j], c[j + 1], c[j + 2]] if j % 2 == 0 else [c[j + 1], c[j], c[j + 2]] for j in range(len(c) - 2)]
    return out


# ---------------------------------------------------------------------------------------------------- surfaces
def _read_surface(path: Path) -> RawMesh:
    """A triangle surface (OBJ, STL, PLY, OFF) with trimesh, corners merged (an STL is a triangle soup)."""
    import trimesh

    from sim.io import _binary_stl_count, merge_vertices, read_binary_stl

    if _binary_stl_count(path) is not None:
        v, f = read_binary_stl(path)
    else:
        with quiet():
            surf = trimesh.load(path, force="mesh", process=False)
        v = np.asarray(getattr(surf, "vertices", np.zeros((0, 3))), float)
        f = np.asarray(getattr(surf, "faces", np.zeros((0, 3), int)), np.int64)
        if len(v) == 0 or len(f) == 0:
            raise MeshError(f"{path.name} has no triangles (empty, or not a readable {path.suffix} surface)")
        v, f = merge_vertices(v, f)
    return RawMesh(v, triangles=np.asarray(f, np.int64), format=path.suffix.lower().lstrip("."))

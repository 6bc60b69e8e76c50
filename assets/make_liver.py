"""Writes assets/liver.msh and assets/liver_fine.msh: the shipped liver's tet mesh and its ligament strip, the files
that assets/liver.toml, liver_fine.toml, triangulation.toml and triangulation_fine.toml describe with the [mesh] keys.

    python -m assets.make_liver

The procedural liver (``sim.geometry``: a Kuhn grid of the analytic shape at 16 and 10 mm) and its coronary
ligament strip (``sim.scenes._ligament``: a 6 mm strip under the posterior band that follows the analytic outline)
are built in code; the [mesh] keys name a file, so both are written once, as gmsh 2.2 (ASCII, coordinates to 17
significant digits: read back bit for bit), in the scene frame (m), with four physical groups:

- ``liver`` (tets): the liver, nodes 0..n-1;
- ``ligament`` (tets): the strip, nodes n..N-1 (``[[mesh.ties]] strip_group``);
- ``band`` (points): the liver nodes tied to the strip (eq. 6; ``[[mesh.ties]] group``);
- ``ligament_rim`` (points): the strip's clamped nodes, the body wall (``[[mesh.fixed]] group``).

tests/test_scene_descriptions.py checks that the descriptions build the same models as ``sim.scenes.liver_scene``
and ``triangulation_scene``. Rerun this after changing the liver's geometry or its ligament.
"""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np

from sim import dimensions as dim
from sim.scenes import _liver_parts

ASSETS = Path(__file__).resolve().parent
FILES = {"liver.msh": dim.LIVER_CELL, "liver_fine.msh": dim.LIVER_FINE_CELL}


def write_liver(path: Path, cell: float) -> None:
    """Write the liver and its ligament strip at grid spacing ``cell`` (m) to ``path`` (module docstring)."""
    mesh, strip, att, _scale, strip_clamped = _liver_parts(cell)
    n = int(strip[0])
    tets = mesh.tets.astype(np.int64)
    liver_tets = tets[np.all(tets < n, axis=1)]
    strip_tets = tets[np.all(tets >= n, axis=1)]
    assert len(liver_tets) + len(strip_tets) == len(tets)
    band = att.nodes_a[:, 0].astype(np.int64)
    rim = np.asarray(strip_clamped, np.int64)
    cells = [("tetra", liver_tets), ("tetra", strip_tets), ("vertex", band[:, None]), ("vertex", rim[:, None])]
    tags = [np.full(len(c[1]), k + 1, np.int32) for k, c in enumerate(cells)]
    names = {"liver": [1, 3], "ligament": [2, 3], "band": [3, 0], "ligament_rim": [4, 0]}
    m = meshio.Mesh(mesh.nodes, cells, cell_data={"gmsh:physical": tags, "gmsh:geometrical": tags},
                    field_data={k: np.array(v) for k, v in names.items()})  # fmt: skip
    meshio.write(path, m, file_format="gmsh22", binary=False)
    print(f"{path.name}: {n} liver nodes, {len(liver_tets)} liver tets, {len(mesh.nodes) - n} strip nodes, "
          f"{len(strip_tets)} strip tets, {len(band)} tied, {len(rim)} clamped on the rim")  # fmt: skip


def main() -> None:
    for name, cell in FILES.items():
        write_liver(ASSETS / name, cell)


if __name__ == "__main__":
    main()

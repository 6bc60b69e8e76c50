"""Writes assets/kidney_cm_yup.obj: a kidney-like closed surface that is not one of the project's own scenes, in
the conventions of a game-engine or another simulator's asset: y up, in centimetres.

    python -m assets.make_kidney

A bean: an ellipsoid 11 x 4 x 6 cm (x long, y up: the thickness, z wide) whose medial side (+z) is pressed in
around its middle (the hilum), smoothed. Procedural; nothing is copied from anywhere.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

OUT = Path(__file__).resolve().parent / "kidney_cm_yup.obj"
HALF_AXES_CM = (5.5, 2.0, 3.0)  # x (long), y (up: thickness), z (width)


def kidney_surface(subdivisions: int = 3) -> trimesh.Trimesh:
    """The kidney-like surface in centimetres, y up (642 vertices, 1280 faces at 3 subdivisions)."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = s.vertices * np.array(HALF_AXES_CM)
    # the hilum: the medial side (+z) pressed in by up to 1.6 cm around x = 0
    dent = 1.6 * np.exp(-((v[:, 0] / 2.2) ** 2)) * np.clip(v[:, 2] / HALF_AXES_CM[2], 0.0, None) ** 2
    v[:, 2] -= dent
    # the lower pole a little broader than the upper one
    v[:, 2] *= 1.0 + 0.06 * v[:, 0] / HALF_AXES_CM[0]
    mesh = trimesh.Trimesh(v, s.faces, process=False)
    trimesh.smoothing.filter_taubin(mesh, iterations=5)
    return mesh


def main() -> None:
    mesh = kidney_surface()
    assert mesh.is_watertight and mesh.volume > 0
    text = mesh.export(file_type="obj", digits=4, include_normals=False, include_texture=False)
    body = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    OUT.write_text("# kidney-like organ surface, y up, units: centimetres (assets/make_kidney.py)\n" + body + "\n")
    print(f"{OUT.name}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
          f"{np.round(np.ptp(mesh.vertices, axis=0), 2)} cm, {mesh.volume:.0f} cm^3")  # fmt: skip


if __name__ == "__main__":
    main()

"""The tetrahedralisers on the same closed surfaces at the same resolutions: tets, worst dihedral angle, volume
error against the surface, time (docs/own_organ.md keeps the table).

    python -m bench.tetrahedralisers [--resolutions-mm 10 15] [--out table.md]

Methods: ``grid`` (the project's own snapped Kuhn grid), ``ftetwild`` (pytetwild), and ``tetgen`` where the
``tetgen`` package is installed (not a dependency: measured for the choice only; its input surface is first
simplified to about the resolution with fast-simplification, since TetGen keeps every surface vertex).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from sim.geometry import ASSET_DIR
from sim.tetra import enclosed_volume, quality, tetrahedralise


def surfaces() -> dict[str, trimesh.Trimesh]:
    kidney = trimesh.load(ASSET_DIR / "kidney_cm_yup.obj", process=False, force="mesh")
    kidney.apply_scale(0.01)
    return {
        "sphere r 40 mm": trimesh.creation.icosphere(subdivisions=4, radius=0.04),
        "torus 50/20 mm": trimesh.creation.torus(0.05, 0.02),
        "liver (display surface)": trimesh.load(ASSET_DIR / "liver_surface.obj", process=False, force="mesh"),
        "kidney (assets, cm to m)": kidney,
    }


def _tetgen(v: np.ndarray, f: np.ndarray, h: float):
    import fast_simplification
    import tetgen

    from sim.mesh_formats import quiet

    area = trimesh.Trimesh(v, f, process=False).area
    target = max(50, int(area / (h * h * np.sqrt(3) / 4)))
    if target < len(f):
        v, f = fast_simplification.simplify(v, f, target_count=target)
    t0 = time.perf_counter()
    with quiet():
        nodes, tets = tetgen.TetGen(np.asarray(v, float) * 1e3, np.asarray(f, np.int32)).tetrahedralize(
            quality=True, minratio=1.5, mindihedral=10.0, maxvolume=(h * 1e3) ** 3 / (6 * np.sqrt(2))
        )[:2]
    return np.asarray(nodes) * 1e-3, np.asarray(tets), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolutions-mm", type=float, nargs="+", default=[10.0, 15.0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    try:
        import tetgen  # noqa: F401

        methods = ("grid", "ftetwild", "tetgen")
    except ImportError:
        methods = ("grid", "ftetwild")
    rows = ["| surface | resolution | method | tets | worst dihedral (deg) | largest (deg) | volume error | time (s) |",
            "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, s in surfaces().items():
        v, f = np.asarray(s.vertices, float), np.asarray(s.faces)
        vol = enclosed_volume(v, f)
        for h_mm in args.resolutions_mm:
            for method in methods:
                if method == "tetgen":
                    nodes, tets, dt = _tetgen(v, f, h_mm * 1e-3)
                    q = quality(nodes, tets, vol, "tetgen", dt)
                else:
                    _, q = tetrahedralise(v, f, h_mm * 1e-3, method, name)
                angles = f"{q.worst_dihedral_deg:.1f} | {q.largest_dihedral_deg:.1f}"
                rows.append(f"| {name} | {h_mm:g} mm | {method} | {q.elements} | {angles} | "
                            f"{q.volume_error * 100:+.2f}% | {q.seconds:.2f} |")  # fmt: skip
                print(rows[-1], flush=True)
    table = "\n".join(rows)
    if args.out:
        from sim.files import atomic_write

        atomic_write(args.out, table + "\n")


if __name__ == "__main__":
    main()

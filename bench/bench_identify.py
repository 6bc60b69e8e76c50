"""Online identification's replay time (``control.identify.Identifier``): one replay and one update per control
iteration, by scene, estimated parameters and CPU threads.

    python -m bench.bench_identify                                  # the patch and the liver, 1 thread and all
    python -m bench.bench_identify --device cuda --scenes liver liver-fine --threads 1
    python -m bench.bench_identify --scenes patch --repeats 2       # a dry run

Per row: the plant is pulled for a few steps (a scripted move of its first gripper), then the identifier replays
the last step (``predict``: the R hypotheses from the remembered state through the command, every hypothesis at
its own parameters) and updates from a prior E of 2.5 x the plant's (``update``: up to
``gauss_newton_iterations`` replays and the fit). The first
replay of a row is left out (Warp loads its kernel modules). Columns: ``R`` hypotheses (1 + parameters + probes),
``chunks`` the pieces they replay in (E alone: R worlds of one model, whose step splits the worlds among the CPU
threads; E with a region: R copies in one world, one chunk per thread), ``replay ms`` and ``update ms``
(median), ``replays`` per update (median; the fit stops once the estimate moves by less than
``RELINEARIZE_TOL``). A parameter the scene lacks (the patch's attachment) is left out: the column names those
estimated. Threads: ``TISSUE_MPPI_CPU_THREADS`` per row (``sim.cpu_threads``).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import warp as wp

from control import Plant
from control.identify import Identifier, IdentifyConfig
from sim import configure_warp, make_scene
from sim.cpu_threads import ENV, cpu_threads

SHORT = {"youngs_modulus": "E", "attachment": "attachment", "inclusion": "region"}
# per scene: a region of its own for the inclusion hypothesis (centre m, radius m), where the grasp's pull reaches
REGIONS = {"patch": ([0.03, 0.0, 0.0], 0.015), "liver": ([-0.040, -0.055, 0.025], 0.025),
           "liver-fine": ([-0.040, -0.055, 0.025], 0.025)}  # fmt: skip
PARAMETERS = {"E": ("youngs_modulus",), "E+region": ("youngs_modulus", "inclusion"),
              "E+attachment+region": ("youngs_modulus", "attachment", "inclusion")}  # fmt: skip


def _row(scene_name: str, params: str, threads: int, repeats: int, device: str) -> dict:
    os.environ[ENV] = str(threads)
    scene = make_scene(scene_name)
    plant = Plant(scene, device=device)
    region = REGIONS.get(scene_name, REGIONS["liver"])
    prior = 2.5 * scene.material.youngs_modulus
    idf = Identifier(scene, IdentifyConfig(parameters=PARAMETERS[params]), inclusion=(np.array(region[0]),
                     region[1]), prior_youngs_modulus=prior, dt=plant.dt, device=device)  # fmt: skip
    step = np.zeros((plant.model.num_grippers, 3))
    step[0] = (-2e-3, 0.5e-3, 1e-3)
    for _ in range(3):
        cmd = plant.gripper_positions() + step
        idf.remember(plant.state)
        plant.step(cmd)
    obs = idf.observe(plant.positions(), plant.diagnostics().gripper_force)
    thetas = np.tile(idf.theta, (idf.hypotheses, 1))
    idf.predict(cmd, thetas)  # loads the kernel modules; the first threaded call runs in one piece
    idf.predict(cmd, thetas)
    replay, update, replays, calls = [], [], [], []
    predict = idf.predict
    idf.predict = lambda *args: (calls.append(1), predict(*args))[1]  # counts update's replays
    for _ in range(repeats):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        idf.predict(cmd, thetas)
        replay.append(time.perf_counter() - t0)
        idf.reset()  # from the prior again: the same remembered step, fitted from 2.5 x the plant's E
        idf._has_prev = True
        calls.clear()
        t0 = time.perf_counter()
        idf.update(cmd, obs)
        update.append(time.perf_counter() - t0)
        replays.append(len(calls))
    names = "+".join(SHORT[n] for n in idf.names)
    return {"scene": scene_name, "tets": len(scene.mesh.tets), "parameters": names, "R": idf.hypotheses,
            "chunks": 1 if idf.replicas is None else len(idf.replicas), "threads": threads,
            "replay ms": 1e3 * float(np.median(replay)), "update ms": 1e3 * float(np.median(update)),
            "replays": int(np.median(replays))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scenes", nargs="+", default=["patch", "liver"])
    ap.add_argument("--parameters", nargs="+", default=list(PARAMETERS), choices=list(PARAMETERS))
    ap.add_argument("--threads", nargs="+", type=int, default=None, help="default: 1 and all (sim.cpu_threads)")
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    configure_warp()
    from rich.console import Console
    from rich.table import Table

    threads = a.threads or sorted({1, cpu_threads()})
    rows = [_row(s, p, n, a.repeats, a.device) for s in a.scenes for p in a.parameters for n in threads]
    table = Table(title=f"identification replay on {wp.get_device(a.device).name} ({a.device})")
    for col in rows[0]:
        table.add_column(col, justify="left" if col in ("scene", "parameters") else "right")
    for r in rows:
        table.add_row(*(f"{v:.1f}" if isinstance(v, float) else str(v) for v in r.values()))
    Console(width=160).print(table)


if __name__ == "__main__":
    main()

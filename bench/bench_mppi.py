"""Time per MPPI iteration against the number of rollouts M, on the patch and the liver, CPU or CUDA.

    python -m bench.bench_mppi --device cuda --scenes patch liver --rollouts 1 300 500 700 1000 4096
    tissue-mppi bench --device cuda                       (same thing, through the CLI)

Two modes, both with the accuracy runs' solver settings (``control.mppi.MPPIConfig.gpu()``: predictor
substeps, iterations, control step, horizon Np):
  * ``mppi``: one whole ``MPPI.command(plant_state)`` per iteration (reset, sampling, Np steps of the
    batched solver with costs, weights, update, shift; the host reads back the command), on CUDA
    captured once as a CUDA graph and replayed;
  * ``sim``: the predictor alone (reset + Np solver steps + the per-step safety peaks of the rollout,
    ``XPBDSolver.world_peaks``), a CUDA graph on CUDA: what the controller adds on top of the simulator.
Each row reports the first call (module load / compile) and the graph capture apart from the steady
state (median of ``reps`` iterations, p10-p90 beside it), the work (tet projections, FLOPs counted from
the source) and the achieved fraction of the card's FP32 rate; on CUDA the card's FP32 rate and copy
bandwidth are measured first (``ceilings``) and used as the limits. Prints a table; ``--out`` writes
JSON (all fields) and a Markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from bench.roofline import (
    BYTES_PER_TET_PROJECTION,
    FLOP_PER_TET_DIAGNOSTIC,
    FLOP_PER_TET_PROJECTION,
    FLOP_PER_TET_STRAIN,
    card_name,
    datasheet_limits,
    measure_ceilings,
    phases_per_iteration,
)
from sim.warp_setup import configure_warp

SCHEDULES = ("serial", "parallel", "fused", "fused_shared", "fused_fast", "fused_shared_fast")
DEFAULT_ROLLOUTS_CUDA = (2, 300, 500, 700, 1000, 4096)  # M = 2: the latency floor (MPPI needs M >= 2)
DEFAULT_ROLLOUTS_CPU = (8, 32)


@dataclass
class Row:
    scene: str
    mode: str  # "mppi" | "sim"
    device: str  # the card / processor
    schedule: str  # solver schedule: serial | parallel | fused
    graph: bool
    rollouts: int
    horizon: int
    substeps: int
    iterations: int
    nodes: int
    tets: int
    barrier_phases: int  # fused schedule: block-wide phases per iteration (the critical path)
    first_s: float  # first iteration (module load / compile)
    capture_s: float  # graph capture, apart (nan without a graph)
    median_s: float  # steady state, per iteration (wall clock)
    median_cpu_s: float  # the same iterations' process CPU time (on a shared CPU: the time without contention)
    p10_s: float
    p90_s: float
    reps: int
    tet_projections: float  # per iteration
    gflop: float  # per iteration (counted)
    achieved_tflops: float
    fraction_of_fp32: float  # achieved / the card's FP32 limit (measured if available)
    bound_s: float  # the arithmetic floor: counted FLOPs over the FP32 limit
    fraction_of_bandwidth: float = float("nan")  # projections x BYTES_PER_TET_PROJECTION / time / DRAM bandwidth
    error: str = ""


# ---------------------------------------------------------------------------------------------------
def accuracy_settings(predictor: tuple[int, int] | None = None, peaks_apart: bool = False,
                      peaks_in_step: bool = False, peaks_block_dim: int | None = None) -> dict:  # fmt: skip
    """Solver settings of the accuracy runs: the controller's GPU configuration (M set per row); ``predictor``:
    (substeps, iterations) instead of its own (``--predictor``); where the rollouts' safety peaks are computed
    (``--peaks-apart`` / ``--peaks-in-step``, see ``run``)."""
    try:
        from control.mppi import MPPIConfig

        cfg = MPPIConfig.gpu()
        settings = {"horizon": cfg.horizon, "substeps": cfg.substeps, "iterations": cfg.iterations, "dt": cfg.dt,
                    "peaks_in_step": cfg.peaks_in_step, "source": "control.mppi.MPPIConfig.gpu()"}  # fmt: skip
    except ImportError:
        settings = {"horizon": 10, "substeps": 2, "iterations": 2, "dt": 0.1, "peaks_in_step": False,
                    "source": "fallback (no control/)"}  # fmt: skip
    if predictor:
        note = f"with the predictor {predictor[0]} x {predictor[1]} (--predictor)"
        settings.update(substeps=int(predictor[0]), iterations=int(predictor[1]), source=f"{settings['source']} {note}")
    if peaks_apart or peaks_in_step:
        note = (
            "with the safety peaks in the fused step's epilogue"
            if peaks_in_step
            else f"with the safety peaks in a launch of their own ({peaks_block_dim or 'default'} lanes per world)"
        )
        settings.update(peaks_in_step=bool(peaks_in_step), peaks_block_dim=peaks_block_dim,
                        source=f"{settings['source']} {note}")  # fmt: skip
    from sim.peaks import WorldPeaks

    settings["peaks_screened"] = WorldPeaks.SCREEN is not False  # (None: on CUDA)
    if WorldPeaks.SCREEN is not False:
        settings["source"] += ", the strain peaks screened in float32 (--peaks-screened)"
    return settings


def bench_scene(label: str, rollouts: int | None = None):
    """The predictor's scene of a bench label: a scene name, optionally ``@colouring`` (``sim.mesh.COLOURINGS``;
    default the MPPI predictor's, ``MPPIConfig.colouring``) and ``/cap`` (the largest colour,
    ``MPPIConfig.max_colour_size``; an integer, ``none``, or ``auto``: ``sim.solver_gpu.choose_colour_cap`` for
    the mesh and M; default the predictor's), e.g. ``liver@separate`` for
    the tets' and attachments' colours apart or ``liver/none`` for DSATUR's colours uncapped. The colouring is the
    predictor's (the rollouts are what is timed); the plant state the bench starts from is in the scene's own."""
    from sim.mesh import COLOURINGS
    from sim.scenes import make_scene

    rest, _, cap_text = label.partition("/")
    name, _, colouring = rest.partition("@")
    if colouring and colouring not in COLOURINGS:
        raise ValueError(f"colouring {colouring!r} in scene label {label!r} is not one of {COLOURINGS}")
    scene = make_scene(name)
    try:
        from control.mppi import MPPIConfig

        colouring, cap = colouring or MPPIConfig.colouring, MPPIConfig.max_colour_size
    except ImportError:  # the sim mode runs without control/ (the scene's own colouring then)
        colouring, cap = colouring or scene.colouring, scene.max_colour_size
    if cap_text == "auto":  # the cap sim.solver_gpu.choose_colour_cap picks for this mesh and M
        from sim.solver_gpu import choose_colour_cap, colour_plan

        att = scene.attachments
        nodes = np.hstack([att.nodes_a, att.nodes_b]) if len(att) else np.zeros((0, 8), int)
        cap = choose_colour_cap(colour_plan(scene.mesh.tets, nodes, colouring=colouring), rollouts or 300)
    elif cap_text:
        if cap_text != "none" and not (cap_text.isdigit() and int(cap_text) >= 1):
            raise ValueError(f"colour cap {cap_text!r} in scene label {label!r} must be an integer >= 1, 'none' or "
                             "'auto'")  # fmt: skip
        cap = None if cap_text == "none" else int(cap_text)
    return dataclasses.replace(scene, colouring=colouring, max_colour_size=cap)


def bench_task(scene, model):
    """A valid task: the surface vertex nearest the first gripper, goal 10 mm away (in-plane on the patch)."""
    from control.task import Task

    v = scene.surface_vertices
    p = v[np.argmin(np.linalg.norm(v - scene.gripper_points[0], axis=1))]
    return Task.from_points(scene, model, p[None], (p + np.array([0.0, 0.01, 0.0]))[None])


def parse_schedule(label: str) -> tuple[str, bool, bool, int | None, int | None, str | None]:
    """A bench label -> (solver schedule, shared positions, fast math, block dim, register cap, dynamic shared).

    Labels: one of SCHEDULES; a fused one may add ':B' (B threads per world, 1..1024), '@R' (at most R registers
    per thread, 16..255) and a shared one '+all' or '+x' (a dynamic shared buffer sized to the world's positions and
    XPBD multipliers, or to its positions alone, instead of the static 24 kB one), e.g. 'fused_shared_fast:128+all'."""
    rest, _, dyn = label.partition("+")
    rest, _, regs = rest.partition("@")
    name, _, bd = rest.partition(":")
    ok = name in SCHEDULES and (not (bd or regs or dyn) or name.startswith("fused"))
    ok = (
        ok
        and (not bd or (bd.isdigit() and 1 <= int(bd) <= 1024))
        and (not regs or (regs.isdigit() and 16 <= int(regs) <= 255))
        and (not dyn or (dyn in ("all", "x") and "_shared" in name))
    )
    if not ok:
        raise ValueError(f"schedule {label!r}: allowed {SCHEDULES}; a fused one may add ':B' (1 <= B <= 1024) "
                         f"and '@R' (16 <= R <= 255), a shared one '+all' or '+x', e.g. 'fused_shared:96@112', "
                         f"'fused_shared_fast:128+all'")  # fmt: skip
    return (name.split("_")[0], "_shared" in name, name.endswith("_fast"), int(bd) if bd else None,
            int(regs) if regs else None, dyn or None)  # fmt: skip


def configure(solver, label: str) -> None:
    """Set a solver's schedule from a bench label (``XPBDSolver.set_schedule``, before its first step)."""
    from sim.solver_gpu import shared_bytes_needed

    schedule, shared, fast, block_dim, regs, dyn = parse_schedule(label)
    if schedule == "fused":
        nbytes = None if dyn is None else shared_bytes_needed(solver.model, multipliers=dyn == "all")
        solver.set_schedule(schedule, fused_block_dim=block_dim, fused_shared=shared, fused_fast_math=fast,
                            fused_max_registers=regs, fused_shared_bytes=nbytes)  # fmt: skip
    else:
        solver.set_schedule(schedule)


_CPU_TIMES: list[float] = []  # process CPU time of the last _times() call, s per rep


def _times(fn, reps: int) -> list[float]:
    """Wall time of each of ``reps`` calls (and their process CPU time into _CPU_TIMES)."""
    out = []
    _CPU_TIMES.clear()
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
        _CPU_TIMES.append(time.process_time() - c0)
    return out


def _work(model, M, settings, safety=True) -> tuple[float, float]:
    H, S, it = settings["horizon"], settings["substeps"], settings["iterations"]
    from sim.peaks import grasp_pairs

    proj = float(M) * H * S * it * model.num_tets
    strain = float(M) * H * np.count_nonzero(model.tet_strain_monitored_np) if safety else 0.0
    pairs = float(M) * H * len(grasp_pairs(model)[0]) if safety else 0.0
    flop = proj * FLOP_PER_TET_PROJECTION + strain * FLOP_PER_TET_STRAIN + pairs * FLOP_PER_TET_DIAGNOSTIC
    return proj, flop * 1e-9


def bench_mppi_case(scene_name: str, M: int, device: str, schedule: str, reps: int, settings: dict,
                    graph: bool | None = None) -> tuple[Row, object]:  # fmt: skip
    """One MPPI configuration: build, first call, capture, then ``reps`` timed iterations."""
    from control.mppi import MPPI, MPPIConfig
    from sim.types import make_state

    scene = bench_scene(scene_name, M)
    cfg = MPPIConfig.gpu(rollouts=M, horizon=settings["horizon"], substeps=settings["substeps"],
                         iterations=settings["iterations"], dt=settings["dt"], use_cuda_graph=graph,
                         colouring=scene.colouring, max_colour_size=scene.max_colour_size,
                         colour_cap_auto=False,  # the label's cap (bench_scene resolved '/auto' already)
                         peaks_block_dim=settings.get("peaks_block_dim"),
                         peaks_in_step=settings["peaks_in_step"])  # fmt: skip
    probe = scene.build(device="cpu")
    mppi = MPPI(scene, bench_task(scene, probe), cfg, device=device)
    configure(mppi.solver, schedule)
    plant = make_state(mppi.model, 1)
    t_first = _times(lambda: mppi.command(plant), 1)[0]
    t_second = _times(lambda: mppi.command(plant), 1)[0]  # on CUDA: capture + first replay
    times = _times(lambda: mppi.command(plant), reps)
    med = statistics.median(times)
    use_graph = bool(mppi._use_graph)
    return _row(scene_name, "mppi", device, schedule, use_graph, mppi.model, M, settings, t_first,
                (t_second - med) if use_graph else float("nan"), times), mppi  # fmt: skip


def predictor_model(scene, device: str):
    """The GPU predictor's model of ``scene`` as ``MPPI`` builds it: with ``rest_at_plant`` (``MPPIConfig.gpu()``'s
    default) the rest shape is the plant's state, which carries gravity, so the predictor has none (before a5269c5
    the ``sim`` rows and ``fused_breakdown`` stepped the scene with gravity, a longer rollout than MPPI's own)."""
    from control.mppi import MPPIConfig

    return scene.build(device=device, gravity=not MPPIConfig.gpu().rest_at_plant)


def bench_sim_case(scene_name: str, M: int, device: str, schedule: str, reps: int, settings: dict) -> Row:
    """The predictor alone: reset + horizon solver steps + safety peaks, a CUDA graph on CUDA."""
    from sim.solver import XPBDSolver, reset_worlds
    from sim.types import make_control, make_state

    model = predictor_model(bench_scene(scene_name, M), device)
    solver = XPBDSolver(model, substeps=settings["substeps"], iterations=settings["iterations"])
    configure(solver, schedule)
    plant, state, ctl = make_state(model, 1), make_state(model, M), make_control(model, M)
    H, dt = settings["horizon"], settings["dt"]
    peak_strain = wp.zeros(M, dtype=float, device=device)
    peak_force = wp.zeros(M, dtype=float, device=device)

    def rollout():
        reset_worlds(plant, state)
        for _ in range(H):
            solver.step(state, state, ctl, dt)
            solver.world_peaks(state, peak_strain, peak_force)

    is_cuda = wp.get_device(device).is_cuda

    def once():
        rollout()
        wp.synchronize_device(device)

    t_first = _times(once, 1)[0]
    capture = float("nan")
    if is_cuda:
        t0 = time.perf_counter()
        with wp.ScopedCapture(device=device) as cap:
            rollout()
        capture = time.perf_counter() - t0
        graph = cap.graph

        def once():
            wp.capture_launch(graph)
            wp.synchronize_device(device)

        once()
    times = _times(once, reps)
    return _row(scene_name, "sim", device, schedule, is_cuda, model, M, settings, t_first, capture, times)


_LIMITS: dict = {}
_COLOURINGS: dict = {}  # (method, cap, tets bytes, attachments bytes) -> colour_constraints result


def _memoize_colouring() -> None:
    """Colour each mesh once per process: MPPI builds three models per row (plant, measurement, predictor), and
    DSATUR on a paper-scale liver takes seconds of host time per colouring; the result depends on its inputs only."""
    import sim.builder as builder
    from sim.mesh import colour_constraints

    if builder.colour_constraints is not colour_constraints:
        return  # already wrapped

    def memoized(tets, attachment_nodes, method="dsatur", max_colour_size=None):
        t, a = np.ascontiguousarray(tets), np.ascontiguousarray(attachment_nodes)
        key = (method, max_colour_size, t.shape, t.tobytes(), a.shape, a.tobytes())
        if key not in _COLOURINGS:
            _COLOURINGS[key] = colour_constraints(t, a, method, max_colour_size)
        return tuple(np.array(r, copy=True) for r in _COLOURINGS[key])

    builder.colour_constraints = memoized


def _row(scene, mode, device, schedule, graph, model, M, settings, t_first, capture, times) -> Row:
    proj, gflop = _work(model, M, settings)
    med = statistics.median(times)
    tflops = gflop / med * 1e-3
    nan = float("nan")
    peak = _LIMITS.get("fp32_tflops", nan)
    return Row(
        scene=scene, mode=mode, device=card_name(device), schedule=schedule, graph=bool(graph), rollouts=M,
        horizon=settings["horizon"], substeps=settings["substeps"], iterations=settings["iterations"],
        nodes=model.num_nodes, tets=model.num_tets,
        barrier_phases=phases_per_iteration(model, settings["horizon"], settings["substeps"], settings["iterations"]),
        first_s=t_first, capture_s=capture, median_s=med, median_cpu_s=statistics.median(_CPU_TIMES),
        p10_s=float(np.percentile(times, 10)),
        p90_s=float(np.percentile(times, 90)), reps=len(times), tet_projections=proj, gflop=gflop,
        achieved_tflops=tflops, fraction_of_fp32=tflops / peak if peak == peak else float("nan"),
        bound_s=gflop / (peak * 1e3) if peak == peak else float("nan"),
        fraction_of_bandwidth=proj * BYTES_PER_TET_PROJECTION / med / (_LIMITS.get("bandwidth_tbs", nan) * 1e12),
    )  # fmt: skip


def blank_row(**kw) -> Row:
    """A row with every number unknown (nan / 0) except the fields given."""
    empty = {"str": "?", "bool": False, "int": 0, "float": float("nan")}
    return Row(**{f.name: kw.get(f.name, empty[str(f.type)]) for f in dataclasses.fields(Row)})


def _failed(scene, mode, device, schedule, M, settings, err: BaseException) -> Row:
    return blank_row(scene=scene, mode=mode, device=card_name(device), schedule=schedule, rollouts=M,
                     horizon=settings["horizon"], substeps=settings["substeps"], iterations=settings["iterations"],
                     error=f"{type(err).__name__}: {err}"[:300])  # fmt: skip


# ---------------------------------------------------------------------------------------------------
def run(scenes=("patch", "liver"), rollouts=None, device="cpu", schedules=None, modes=("mppi", "sim"),
        reps=None, out: Path | None = None, quiet=False,
        predictor: tuple[int, int] | None = None, peaks_block_dim: int | None = None,
        peaks_apart: bool = False, peaks_in_step: bool = False) -> list[Row]:  # fmt: skip
    """Benchmark every (scene, mode, schedule, M); failures become rows with ``error`` set, not crashes.
    ``predictor``: (substeps, iterations) instead of the accuracy runs' (``MPPIConfig.gpu()``);
    ``peaks_apart``: the rollouts' safety peaks in a launch of their own per step (``MPPIConfig.peaks_in_step``
    off), with ``peaks_block_dim`` lanes per world (``MPPIConfig.peaks_block_dim``); ``peaks_in_step``: in the fused
    step's epilogue (on); neither: the config's default."""
    _memoize_colouring()
    is_cuda = wp.get_device(device).is_cuda
    rollouts = tuple(rollouts or (DEFAULT_ROLLOUTS_CUDA if is_cuda else DEFAULT_ROLLOUTS_CPU))
    schedules = tuple(schedules or (("parallel", "fused", "fused_shared") if is_cuda else ("serial",)))
    for label in schedules:
        parse_schedule(label)  # refuse a bad label before any work
    reps = int(reps or (30 if is_cuda else 3))
    settings = accuracy_settings(predictor, peaks_apart, peaks_in_step, peaks_block_dim)
    have_mppi = True
    try:
        import control.mppi  # noqa: F401
    except ImportError:
        have_mppi = False
    _LIMITS.clear()
    fp32, bw = datasheet_limits(device)
    _LIMITS.update(fp32_tflops=fp32, bandwidth_tbs=bw, limits_source="datasheet")
    if is_cuda:
        measured = measure_ceilings(device)
        if measured:
            _LIMITS.update(measured, limits_source="measured")
    rows: list[Row] = []
    for scene in scenes:
        for mode in modes:
            if mode == "mppi" and not have_mppi:
                continue
            for schedule in schedules:
                for M in rollouts:
                    try:
                        if mode == "mppi":
                            row, _ = bench_mppi_case(scene, M, device, schedule, reps, settings)
                        else:
                            row = bench_sim_case(scene, M, device, schedule, reps, settings)
                    except Exception as e:  # a failing configuration is reported, the rest still runs
                        row = _failed(scene, mode, device, schedule, M, settings, e)
                    rows.append(row)
                    if not quiet:  # progress on stderr; the table is printed once, at the end
                        print(_progress(row), file=sys.stderr, flush=True)
                    if out is not None:  # after every row: a run cut short by a timeout keeps its rows
                        write(rows, out, settings)
    return rows


HEADER = ("scene", "mode", "sched", "graph", "M", "first s", "capture ms", "ms/iter", "p10-p90 ms", "cpu ms/iter",
          "M tet proj/s", "TFLOP/s", "% FP32", "% DRAM", "floor ms")  # fmt: skip


def _cells(r: Row) -> list[str]:
    if r.error:
        return [r.scene, r.mode, r.schedule, "-", str(r.rollouts), "FAILED", r.error[:60], *([""] * 8)]
    ms = r.median_s * 1e3
    return [r.scene, r.mode, r.schedule, "yes" if r.graph else "no", str(r.rollouts), f"{r.first_s:.2f}",
            "-" if r.capture_s != r.capture_s else f"{r.capture_s * 1e3:.1f}", f"{ms:.3f}" if ms < 10 else f"{ms:.1f}",
            f"{r.p10_s * 1e3:.3g}-{r.p90_s * 1e3:.3g}", f"{r.median_cpu_s * 1e3:.4g}",
            f"{r.tet_projections / r.median_s * 1e-6:.4g}",
            f"{r.achieved_tflops:.3f}", "-" if r.fraction_of_fp32 != r.fraction_of_fp32 else
            f"{100 * r.fraction_of_fp32:.1f}", _pct(r.fraction_of_bandwidth),
            "-" if r.bound_s != r.bound_s else f"{r.bound_s * 1e3:.3f}"]  # fmt: skip


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f}"


def _progress(r: Row) -> str:
    """One line per finished row (stderr, while the benchmark runs)."""
    head = f"bench_mppi: {r.scene} {r.mode} {r.schedule} M={r.rollouts}:"
    if r.error:
        return f"{head} FAILED {r.error[:100]}"
    return f"{head} {r.median_s * 1e3:.3f} ms per iteration (first {r.first_s:.2f} s)"


def table(rows: list[Row]) -> str:
    """Markdown table of the rows."""
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in rows]
    return "\n".join(lines)


def write(rows: list[Row], out: Path, settings: dict) -> None:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"settings": settings, "limits": dict(_LIMITS), "flop_per_tet_projection": FLOP_PER_TET_PROJECTION,
            "flop_per_tet_strain": FLOP_PER_TET_STRAIN, "flop_per_tet_diagnostic": FLOP_PER_TET_DIAGNOSTIC,
            "warp": wp.__version__, "machine": platform.platform()}  # fmt: skip
    (out / "bench_mppi.json").write_text(json.dumps({"meta": meta, "rows": [dataclasses.asdict(r) for r in rows]},
                                                    indent=1, default=float))  # fmt: skip
    (out / "bench_mppi.md").write_text(describe(rows, settings) + "\n\n" + table(rows) + "\n")


def merge(paths: list[Path]) -> tuple[list[Row], dict]:
    """Rows and the first file's metadata from several bench_mppi.json files (e.g. one process per
    schedule, so that a device fault in one cannot take the others down)."""
    rows, meta = [], {}
    for p in paths:
        p = Path(p)
        p = p / "bench_mppi.json" if p.is_dir() else p
        if not p.exists():
            rows.append(blank_row(schedule=p.parent.name, error=f"no results: {p} missing (crashed or timed out)"))
            continue
        d = json.loads(p.read_text())
        meta = meta or d["meta"]
        rows += [Row(**r) for r in d["rows"]]
    return rows, meta


def describe(rows: list[Row], settings: dict, limits: dict | None = None) -> str:
    dev = rows[0].device if rows else "?"
    lim = limits or _LIMITS
    fp32, bw = lim.get("fp32_tflops", float("nan")), lim.get("bandwidth_tbs", float("nan"))
    limits_text = (f"FP32 limit {fp32:.1f} TFLOP/s, copy bandwidth {bw:.2f} TB/s ({lim.get('limits_source', '?')})"
                   if fp32 == fp32 else "no FP32 or bandwidth limit for this device (GPU cards only)")  # fmt: skip
    return (f"MPPI iteration benchmark on {dev} (warp {wp.__version__}); solver settings from {settings['source']}: "
            f"horizon {settings['horizon']}, substeps {settings['substeps']}, iterations {settings['iterations']}, "
            f"dt {settings['dt']} s. {limits_text}. Work counted: "
            f"{FLOP_PER_TET_PROJECTION} FLOP per tet projection, {FLOP_PER_TET_STRAIN} per monitored tet's strain and "
            f"{FLOP_PER_TET_DIAGNOSTIC} per grasped tet's forces per step; "
            f"'floor' = counted FLOPs / FP32 limit (the arithmetic bound). '% DRAM' = projections x "
            f"{BYTES_PER_TET_PROJECTION} B (every operand from memory) / time / copy bandwidth: the state of M <= 1000 "
            f"worlds fits in L2, so the memory bound does not apply there.")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    configure_warp()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--scenes",
        nargs="+",
        default=["patch", "liver"],
        help="scene names, each optionally @COLOURING (sim.mesh.COLOURINGS) and /CAP (largest colour or 'none'), "
        "e.g. liver@separate, liver/none",
    )
    p.add_argument("--rollouts", nargs="+", type=int, default=None)
    p.add_argument("--schedules", nargs="+", default=None,
                   help=f"solver schedules {SCHEDULES}; fused ones may end in ':B' (threads per world)")  # fmt: skip
    p.add_argument("--modes", nargs="+", default=["mppi", "sim"], choices=["mppi", "sim"])
    p.add_argument("--reps", type=int, default=None)
    p.add_argument(
        "--predictor", default=None, help="SUBSTEPSxITERATIONS of the predictor (default MPPIConfig.gpu()'s)"
    )
    peaks = p.add_mutually_exclusive_group()
    peaks.add_argument(
        "--peaks-apart",
        action="store_true",
        help="the rollouts' safety peaks in a launch of their own per step (the default before f00101c)",
    )
    peaks.add_argument(
        "--peaks-in-step",
        action="store_true",
        help="the rollouts' safety peaks in the fused step's epilogue (MPPIConfig.gpu()'s peaks_in_step)",
    )
    p.add_argument(
        "--peaks-block-dim",
        type=int,
        default=None,
        help="with --peaks-apart: their lanes per world (default sim.peaks.default_block_dim)",
    )
    screen = p.add_mutually_exclusive_group()
    screen.add_argument(
        "--peaks-unscreened",
        action="store_true",
        help="the strain peaks' float64 value for every monitored tet (sim.peaks.WorldPeaks.SCREEN off: the default)",
    )
    screen.add_argument(
        "--peaks-screened",
        action="store_true",
        help="the float64 strain only near each world's largest float32 estimate (WorldPeaks.SCREEN on; sessions 10-12"
        " default on CUDA)",
    )
    p.add_argument("--out", type=Path, default=None)
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=None,
        help="merge the bench_mppi.json files of earlier runs into --out and print them; nothing is run",
    )
    a = p.parse_args(argv)
    if a.merge:
        rows, meta = merge(a.merge)
        if a.out is not None:
            _LIMITS.update(meta.get("limits", {}))
            write(rows, a.out, meta.get("settings", accuracy_settings()))
        print(describe(rows, meta.get("settings", accuracy_settings()), meta.get("limits")))
        print(table(rows))
        return 1 if any(r.error for r in rows) else 0
    for label in a.schedules or ():
        try:
            parse_schedule(label)
        except ValueError as e:
            p.error(str(e))
    predictor = None
    if a.predictor:
        try:
            predictor = tuple(int(v) for v in a.predictor.lower().split("x"))
            assert len(predictor) == 2 and min(predictor) >= 1
        except (ValueError, AssertionError):
            p.error(f"--predictor must be SUBSTEPSxITERATIONS, e.g. 1x2, got {a.predictor!r}")
    if a.peaks_unscreened or a.peaks_screened:
        from sim.peaks import WorldPeaks

        WorldPeaks.SCREEN = bool(a.peaks_screened)
    if a.peaks_block_dim is not None and not 1 <= a.peaks_block_dim <= 1024:
        p.error(f"--peaks-block-dim must lie in [1, 1024], got {a.peaks_block_dim}")
    if a.peaks_block_dim is not None and not a.peaks_apart:
        p.error("--peaks-block-dim needs --peaks-apart (in the step the peaks use the step's lanes)")
    rows = run(
        a.scenes,
        a.rollouts,
        a.device,
        a.schedules,
        a.modes,
        a.reps,
        a.out,
        predictor=predictor,
        peaks_block_dim=a.peaks_block_dim,
        peaks_apart=a.peaks_apart,
        peaks_in_step=a.peaks_in_step,
    )
    print()
    print(describe(rows, accuracy_settings(predictor, a.peaks_apart, a.peaks_in_step, a.peaks_block_dim)))
    print(table(rows))
    return 1 if any(r.error for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())

"""The short plan of grasp scoring and the reach check: a batch of tissue copies servoed toward their goals.

Every copy of a batch is one grasp set (G points) with its own goals for the task's P targets, simulated side by
side in replica models (``control.replicas``, stepped in chunks by ``control.grasp_batch``) with the physics and
material of ``ServoContext``. The plan (``run_servo``):

1. probe: from the start state, each gripper axis is moved by ``probe`` in a world of its own; the target
   displacements give each copy's Jacobian J (3P x 3G) of targets on gripper positions;
2. servo: up to ``plan_steps`` control steps, each moving the grippers by the damped least-squares step
   J^T (J J^T + mu I)^-1 (goal - y), shortened to the rate limit and clipped to the workspace; J follows the
   response by Broyden's rank-one update. A copy slows down over the last quarter of its tissue strain, jaw strain
   or force limit and stops at ``stop_fraction`` of it; it holds its grippers from then on once its targets are
   within half the tolerance, its step falls below ``hold_speed`` of the rate limit, or its largest target error
   has not fallen by a twentieth of the tolerance in ``patience`` steps;
3. settle: ``settle_steps`` steps holding still.

Each copy's outcome (``ServoResult``) is taken where a closed loop would end, at the first step with every target
within ``REACH_MARGIN`` of the tolerance, or else ``settle_steps`` after it last moved: its final target errors, the
peaks of tissue strain, jaw strain and gripper force over the plan (strain as the safety limits measure it:
``Scene.jaw_tets``, ``Scene.strain_monitored_tets``), why it stopped and, where a strain limit stopped it, the tet
of its peak. Lengths in m, forces in N.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import warp as wp

from control.grasp_batch import CopyChunk, each_chunk
from control.replicas import CopyGrasp, Replicas, copy_chunks
from sim.scenes import Scene
from sim.types import Model, State

STOPS = ("reached", "strain", "jaw", "force", "stalled", "workspace", "steps")
PROBE_IN_STATE_MAX = 128  # copies x probe worlds up to which a CUDA batch probes in its servo's graph
REACH_MARGIN = 0.8  # a plan's outcome is taken once every target is within this fraction of the tolerance


class ServoConfig(Protocol):
    """The plan's settings (``control.grasp.GraspConfig`` has them)."""

    plan_steps: int | None
    settle_steps: int
    probe: float
    damping: float
    stop_fraction: float
    hold_speed: float
    patience: int
    max_copies: int


@dataclass
class ServoContext:
    """What a batch is simulated with: the scene (its grasp radius and hold regions), the copies' physics model and
    the model that measures strain and force (the same object with gravity: the plant's physics with the controller's
    material), the start state (a state of the plant's model, one world), the targets' tets in the physics model's
    order and their weights, the limits, the workspace, the rate limit (m per control step), the device."""

    scene: Scene
    sim: Model
    measure: Model
    start: State
    point_tet: np.ndarray  # (P,) tets of ``sim``'s order
    point_weights: np.ndarray  # (P, 4)
    order: np.ndarray  # (T,) mesh tet of each of ``sim``'s tets (``model_tet_order``)
    tolerance: float
    strain_limit: float
    jaw_strain_limit: float
    force_limit: float
    rate_limit: float
    device: str
    gravity: bool = True  # each copy settles on its own grasp first

    def __post_init__(self) -> None:
        self.masks = HoldMasks(self.scene, self.order)


@dataclass
class ServoResult:
    """The outcomes of a batch of C copies (P targets, G grippers); lengths in m, forces in N."""

    final_error: np.ndarray  # (C, P)
    final_points: np.ndarray  # (C, P, 3) the targets at the end
    start_points: np.ndarray  # (C, P, 3) the targets before the plan
    peak_strain: np.ndarray  # (C,) tissue strain
    peak_jaw: np.ndarray  # (C,) jaw strain
    peak_force: np.ndarray  # (C,)
    stop: list[str]  # (C,) one of ``STOPS``: why the copy stopped moving
    site_tet: np.ndarray  # (C,) mesh tet (``Scene.mesh.tets``) of the tissue strain's peak at the end
    displacement: np.ndarray  # (C, G, 3) gripper travel
    steps: int  # servo steps the batch ran
    timing: dict

    def within_limits(self, strain_limit: float, jaw_strain_limit: float, force_limit: float) -> np.ndarray:
        """(C,) bool: no peak over its limit."""
        strain, jaw = self.peak_strain <= strain_limit, self.peak_jaw <= jaw_strain_limit
        return strain & jaw & (self.peak_force <= force_limit)


class HoldMasks:
    """Per grasp set, the tets the tissue strain is measured on and each jaw's hold region (``Scene.jaw_tets``,
    ``Scene.strain_monitored_tets``), in a model's tet order; the parts that do not change between sets (tet
    centres, tissue tets, the clamps' first ring) computed once."""

    def __init__(self, scene: Scene, order: np.ndarray) -> None:
        self.scene, self.order = scene, order
        tets = scene.mesh.tets
        self._centres = scene.mesh.nodes[tets].mean(axis=1)
        self._tissue = scene.tissue_tets()
        self._free = self._tissue & ~np.any(np.isin(tets, scene.fixed), axis=1)
        vol = np.abs(np.linalg.det(np.stack([scene.mesh.nodes[tets[:, k]] - scene.mesh.nodes[tets[:, 0]]
                                             for k in (1, 2, 3)], axis=2))) / 6.0  # fmt: skip
        self.volume = vol[order]  # (T,) m^3 in the model's order

    def __call__(self, points: np.ndarray, grasped: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(monitored (T,) bool, jaw (T,) int) in the model's order for grippers at ``points`` (G, 3) m holding
        ``grasped`` nodes."""
        jaw = self.scene.jaw_tets(points, grasped, centres=self._centres, tissue=self._tissue)
        monitored = self._free & (jaw < 0)
        if not monitored.any():
            monitored = self._tissue
        return monitored[self.order], jaw[self.order]


def grasp_nodes(scene: Scene, points: np.ndarray) -> list[np.ndarray]:
    """The nodes each gripper at ``points`` (G, 3) m holds (an earlier gripper's nodes are not held twice)."""
    nodes, taken = [], set()
    for p in np.asarray(points, float).reshape(-1, 3):
        n = np.array([k for k in scene.grasped_nodes(p) if k not in taken], int)
        taken |= set(n.tolist())
        nodes.append(n)
    return nodes


def run_servo(ctx: ServoContext, cfg: ServoConfig, sets: np.ndarray, goals: np.ndarray, substeps: int,
              iterations: int, phases: dict | None = None) -> ServoResult:  # fmt: skip
    """Servo copies with grasp sets ``sets`` (C, G, 3) m toward their ``goals`` (C, P, 3) m (module docstring),
    the copies simulated with ``substeps`` x ``iterations`` XPBD sweeps. ``phases`` collects seconds per phase."""
    phases = {} if phases is None else phases

    def add(key: str, value: float) -> None:
        phases[key] = phases.get(key, 0.0) + value

    t0 = time.perf_counter()
    sets = np.asarray(sets, float)
    C, G = sets.shape[:2]
    sc = ctx.scene
    goals = np.asarray(goals, float).reshape(C, -1, 3)
    P = goals.shape[1]
    grasps, monitored, jaws = [], [], []
    for s in sets:
        nodes = grasp_nodes(sc, s)
        grasps.append(CopyGrasp(nodes=nodes, positions=s))
        mon, jaw = ctx.masks(s, nodes)
        monitored.append(mon)
        jaws.append(jaw)
    mon = np.array(monitored)
    jaw_of = np.array(jaws)  # (C, T)
    vol = ctx.masks.volume
    axes = np.eye(3)[:2] if sc.planar else np.eye(3)
    D = len(axes)
    Wp = 1 + G * D  # the probe's worlds
    worlds = Wp if probe_in_state(ctx.device, C * Wp) else 1
    chunks = [CopyChunk(ctx.sim, ctx.measure, grasps, mon, b, sets, substeps, iterations, ctx.device, worlds=worlds)
              for b in copy_chunks(C, ctx.device)]  # fmt: skip
    lo, hi = (np.asarray(b, float) for b in sc.workspace)
    setup_s = time.perf_counter() - t0
    add("models_s", setup_s)

    for ch in chunks:  # every copy starts from the start state (the plant's), its grippers at its grasp
        ch.start(ctx.start)

    def settle(ch: CopyChunk) -> None:  # with gravity each copy settles on its own grasp first
        for _ in range(cfg.settle_steps if ctx.gravity else 0):
            ch.step()

    each_chunk(chunks, settle, "settle")
    # 1. probe: world 0 holds, world 1 + g * D + a moves gripper g along axis a
    targets = np.tile(sets[None], (Wp, 1, 1, 1))  # (W, C, G, 3)
    for g in range(G):
        for a in range(D):
            targets[1 + g * D + a, :, g] += cfg.probe * axes[a]
    y = np.concatenate([_points(ctx, ch.rep, ch.probe(targets)) for ch in chunks], axis=1)  # (W, C, P, 3)
    t_servo = time.perf_counter()
    add("settle_probe_s", t_servo - t0 - setup_s)
    J = np.zeros((C, 3 * P, 3 * G))
    for g in range(G):
        for a in range(D):
            J[:, :, g * 3 + np.argmax(axes[a])] = (y[1 + g * D + a] - y[0]).reshape(C, 3 * P) / cfg.probe

    # 2. servo and 3. settle, one world
    grip = sets.copy()
    y = np.concatenate([_points(ctx, ch.rep, ch.st1)[0] for ch in chunks])
    y_start = y.copy()
    limits = np.array([ctx.strain_limit, ctx.jaw_strain_limit, ctx.force_limit])
    speed = np.ones((C, 3))  # per copy, the step's scale from its tissue strain, jaw strain and force
    dist = float(np.linalg.norm(goals - y, axis=2).max())
    plan_steps = cfg.plan_steps or min(40, int(np.ceil(3.0 * dist / ctx.rate_limit)) + 4)
    last_move = np.full(C, -1)
    held = np.zeros(C, bool)
    stop = np.array(["steps"] * C, dtype=object)
    e_hist: list[np.ndarray] = []
    y_hist, g_hist, peak_hist, site_hist = [], [], [], []
    k = 0
    while k < plan_steps + cfg.settle_steps:
        err = (goals - y).reshape(C, 3 * P)
        e_now = np.linalg.norm(err.reshape(C, P, 3), axis=2).max(axis=1)
        if k < plan_steps:
            JJt = J @ np.swapaxes(J, 1, 2) + cfg.damping * np.eye(3 * P)[None]
            d = (np.swapaxes(J, 1, 2) @ np.linalg.solve(JJt, err[..., None]))[..., 0].reshape(C, G, 3)
            if sc.planar:
                d[..., 2] = 0.0
            rate = ctx.rate_limit * speed.min(axis=1)[:, None, None]
            norm = np.linalg.norm(d, axis=2, keepdims=True)
            d *= np.minimum(1.0, rate / np.maximum(norm, 1e-12))
            done = e_now < 0.5 * ctx.tolerance
            d[done] = 0.0
        else:
            d = np.zeros((C, G, 3))
        new = np.clip(grip + d, lo, hi)
        at_wall = np.any(np.abs(new - (grip + d)) > 1e-9, axis=(1, 2))
        d = new - grip
        if k < plan_steps:  # creeping toward a limit, stuck or not getting closer: the rest changes little
            creeping = (np.linalg.norm(d, axis=2).max(axis=1) < cfg.hold_speed * ctx.rate_limit) & ~done
            e_hist.append(e_now)
            stale = np.zeros(C, bool)
            if cfg.patience and k >= cfg.patience:
                stale = e_hist[-1] > e_hist[-1 - cfg.patience] - 0.05 * ctx.tolerance
            newly = ~held & (creeping | stale | done)
            why = np.where(done, "reached", np.where(at_wall, "workspace", "stalled")).astype(object)
            slowed = speed.min(axis=1) < 1.0  # the limit that slowed it down named as the reason
            why[slowed & ~done] = np.array(["strain", "jaw", "force"], dtype=object)[np.argmin(speed, axis=1)][
                slowed & ~done
            ]
            stop[newly] = why[newly]
            held |= creeping | stale
            d[held] = 0.0
            new = grip + d
        last_move[np.abs(d).reshape(C, -1).max(axis=1) > 1e-7] = k

        def advance(ch: CopyChunk, new: np.ndarray = new) -> tuple[np.ndarray, ...]:
            ch.move(new)
            return (_points(ctx, ch.rep, ch.st1)[0], *_peaks(ch, jaw_of, vol))

        out = each_chunk(chunks, advance, "servo")
        y_new, s, j, f, site = (np.concatenate(part) for part in zip(*out, strict=True))
        if k < plan_steps:  # Broyden: J += (dy - J d) d^T / |d|^2
            dd = d.reshape(C, 3 * G)
            dy = (y_new - y).reshape(C, 3 * P)
            n2 = (dd * dd).sum(axis=1)
            ok = n2 > 1e-12
            corr = (dy - (J @ dd[..., None])[..., 0])[:, :, None] * dd[:, None, :]
            J[ok] += (corr / np.maximum(n2, 1e-12)[:, None, None])[ok]
        grip, y = new, y_new
        y_hist.append(y)
        g_hist.append(grip)
        values = np.stack([s, j, f], axis=1)  # (C, 3)
        peak_hist.append(values)
        site_hist.append(site)
        speed = np.minimum(speed, np.clip((cfg.stop_fraction * limits - values) / (0.25 * limits), 0.0, 1.0))
        k += 1
        if k - 1 - int(last_move.max()) >= cfg.settle_steps:  # every copy has settled after its last move
            break
    add("servo_s", time.perf_counter() - t_servo)
    add("servo_steps", k)
    end = np.minimum(last_move + cfg.settle_steps, k - 1)  # (C,) the step whose state counts for each copy
    # a closed loop ends at its first measurement with every target within the tolerance: a copy that got within
    # REACH_MARGIN of it counts from that step, with the peaks up to it (going on toward half the tolerance strains
    # the tissue more: liver near-s0-t016, a plan at 0.199 of strain where the closed loop ended at 0.181); the
    # margin is for the model-plant mismatch the closed loop corrects (plans that just crossed the tolerance, at
    # 2.2-2.3 mm, stalled 3-7 mm short in the plant: liver-fine near-s0-t004 and s1-t006, one H100)
    ys = np.array(y_hist)  # (k, C, P, 3)
    inside = np.linalg.norm(goals[None] - ys, axis=3).max(axis=2) < REACH_MARGIN * ctx.tolerance  # (k, C)
    first = np.where(inside.any(axis=0), inside.argmax(axis=0), k)
    stop[first < end] = "reached"
    end = np.minimum(end, first)
    c_idx = np.arange(C)
    y = ys[end, c_idx]
    upto = (np.arange(k)[:, None] <= end[None, :])[..., None]  # (k, C, 1)
    peaks = np.where(upto, np.array(peak_hist), -np.inf).max(axis=0)  # (C, 3)
    return ServoResult(
        final_error=np.linalg.norm(goals - y, axis=2), final_points=y, start_points=y_start,
        peak_strain=peaks[:, 0], peak_jaw=peaks[:, 1], peak_force=peaks[:, 2], stop=[str(x) for x in stop],
        site_tet=ctx.order[np.array(site_hist)[end, c_idx]], displacement=np.array(g_hist)[end, c_idx] - sets, steps=k,
        timing={"setup_s": setup_s, "total_s": time.perf_counter() - t0, "copies": C, "steps": k},
    )  # fmt: skip


def probe_in_state(device: str, copy_worlds: int) -> bool:
    """Whether a batch holds its probe's worlds in its state (``CopyChunk``, ``worlds``): on CUDA, with at most
    ``PROBE_IN_STATE_MAX`` copies times worlds (every world steps through the servo; the refined batches, not the
    first one of 113 sets x 4 worlds)."""
    return wp.get_device(device).is_cuda and copy_worlds <= PROBE_IN_STATE_MAX


def _points(ctx: ServoContext, rep: Replicas, st: State) -> np.ndarray:
    """(W, C, P, 3) m: the targets in every copy."""
    return rep.points(st.positions.numpy(), ctx.point_tet, ctx.point_weights)


def _peaks(ch: CopyChunk, jaw_of: np.ndarray, volume: np.ndarray) -> tuple[np.ndarray, ...]:
    """This chunk's copies now: tissue strain, jaw strain (the largest jaw's volume mean), force (N) and the tet
    (the measure model's order) of the tissue strain's peak, each (c,)."""
    strain, safety, force = ch.fields()
    c = slice(ch.c0, ch.c1)
    jaw, s = jaw_of[c], strain  # (c, T)
    G = int(jaw.max()) + 1 if jaw.size else 0
    jaw_strain = np.zeros(len(s))
    for g in range(G):
        w = np.where(jaw == g, volume[None], 0.0)
        jaw_strain = np.maximum(jaw_strain, (w * s).sum(axis=1) / np.maximum(w.sum(axis=1), 1e-30))
    return safety.max(axis=1), jaw_strain, force, np.argmax(safety, axis=1)

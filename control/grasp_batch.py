"""One grasp-scoring batch's copies in chunks: their replica models, solvers, state and step.

A batch's copies never interact, and each is projected in the base model's own Gauss-Seidel order
(``control.replicas``), so a batch split into chunks computes what it computes whole, copy for copy. On the CPU
the chunks step on threads of their own (``sim.cpu_threads.in_parallel``: one serial kernel per world would leave
the other cores idle); on CUDA a batch is one chunk (one launch per colour over every copy).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import warp as wp

from control.replicas import CopyGrasp, Replicas
from sim.cpu_threads import in_parallel
from sim.solver import XPBDSolver, reset_worlds
from sim.types import Control, Model, State, make_state


class CopyChunk:
    """Copies ``c0..c1`` of a batch (of G grippers each): the replica model ``rep`` of the copies' physics and
    ``rep_m`` of the material that measures strain and force (the same object when they agree), their solvers, the
    state ``st1`` and its gripper targets ``ctrl1``, and ``step`` (one control step of ``dt`` in place, replayed from a
    CUDA graph on CUDA). ``st1`` is one world, or with ``worlds`` > 1 the probe's worlds too, each a copy of world 0
    but while probing: the probe then replays the servo's graph instead of one step of about 5800 launches from Python
    at the plant's 10 x 10 (a refined batch's settle and probe took 0.30-0.34 s instead of 0.42 s on an H100), at the
    price of stepping every world throughout. World 0 is the servo's."""

    def __init__(self, sim_model: Model, measure_model: Model, grasps: Sequence[CopyGrasp], monitored: np.ndarray,
                 bounds: tuple[int, int], grip0: np.ndarray, substeps: int, iterations: int, device: str,
                 dt: float = 0.1, worlds: int = 1) -> None:  # fmt: skip
        self.c0, self.c1 = bounds
        C, self.G = self.c1 - self.c0, grip0.shape[1]
        self.device, self.W = device, int(worlds)
        part = slice(self.c0, self.c1)
        self.rep = Replicas(sim_model, C, grasps=grasps[part], strain_monitored=monitored[part])
        self.rep_m = self.rep
        if measure_model is not sim_model:
            self.rep_m = Replicas(measure_model, C, grasps=grasps[part], strain_monitored=monitored[part])
        schedule = "parallel" if wp.get_device(device).is_cuda else None
        self.solver = XPBDSolver(self.rep.model, substeps=substeps, iterations=iterations, schedule=schedule)
        self.meas = XPBDSolver(self.rep_m.model, substeps=1, iterations=1, schedule=schedule)
        self.st1 = make_state(self.rep.model, self.W)
        self._hold = self._worlds(self._flat(grip0))
        self.ctrl1 = Control(wp.array(self._hold, dtype=wp.vec3, device=device))
        # one control array for the settle, the probe (with worlds) and the servo: their steps share one CUDA graph
        self.step = _GraphStep(self.solver, self.st1, self.ctrl1, dt)
        self._peak_strain = wp.zeros((self.W, C), dtype=float, device=device)
        self._base_order: np.ndarray | None = None
        self._dt = dt

    def _flat(self, grips: np.ndarray) -> np.ndarray:
        """(..., C_batch, G, 3) -> this chunk's (W, C * G, 3) float32 (a missing world axis is one world)."""
        g = np.asarray(grips)[..., self.c0 : self.c1, :, :]
        return g.reshape(-1, (self.c1 - self.c0) * self.G, 3).astype(np.float32)

    def _worlds(self, flat: np.ndarray) -> np.ndarray:
        """(1, n, 3) -> (W, n, 3): the same in every world of ``st1``."""
        return np.ascontiguousarray(np.broadcast_to(flat, (self.W, *flat.shape[1:])))

    def start(self, src: State) -> None:
        """Every copy (in every world) := world 0 of the base-model state ``src``, the grippers at the copies' grasp."""
        self.rep.tile(src, self.st1)
        self.st1.gripper_positions.assign(self._worlds(np.asarray(self.rep.gripper_positions0, np.float32)[None]))

    def probe(self, targets: np.ndarray) -> State:
        """From world 0 of ``st1``, one control step in each of the W worlds toward gripper targets ``targets`` (W,
        C_batch, G, 3) m; returns the W-world state (``st1`` as it was before)."""
        flat = self._flat(targets)
        if self.W == 1:
            st = make_state(self.rep.model, targets.shape[0])
            reset_worlds(self.st1, st)
            self.solver.step(st, st, Control(wp.array(flat, dtype=wp.vec3, device=self.device)), self._dt)
            return st
        if flat.shape[0] != self.W:
            raise ValueError(f"{flat.shape[0]} probe worlds for a chunk of {self.W}")
        before = make_state(self.rep.model, 1)
        reset_worlds(self.st1, before)  # world 0 before the probe
        self.ctrl1.gripper_targets.assign(flat)
        self.step()
        st = State(positions=wp.clone(self.st1.positions), velocities=wp.clone(self.st1.velocities),
                   gripper_positions=wp.clone(self.st1.gripper_positions))  # fmt: skip
        reset_worlds(before, self.st1)
        self.ctrl1.gripper_targets.assign(self._hold)
        return st

    def move(self, grips: np.ndarray) -> None:
        """One control step of ``st1`` with the grippers going to ``grips`` (C_batch, G, 3) m (in every world)."""
        self.ctrl1.gripper_targets.assign(self._worlds(self._flat(grips)))
        self.step()

    def fields(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each copy now, in the base model's tet order: (c, T) max principal strain of every tet, (c, T) the same on
        the monitored tets (-1 elsewhere), and (c,) the largest gripper force (N)."""
        diag = self.meas.compute_diagnostics(self.st1)
        if self._base_order is None:  # replica tet index of (copy, base tet), once
            C, T = self.c1 - self.c0, self.rep.T
            self._base_order = self.rep.tet_index(np.tile(np.arange(T), C), np.repeat(np.arange(C), T))
        C = self.c1 - self.c0
        strain = diag.max_strain.numpy()[0][self._base_order].reshape(C, -1).astype(np.float64)
        safety = diag.safety_strain.numpy()[0][self._base_order].reshape(C, -1).astype(np.float64)
        f = diag.gripper_force.numpy()[0].reshape(C, self.G, 3)
        return strain, safety, np.linalg.norm(f, axis=2).max(axis=1).astype(np.float64)

    def peaks(self) -> tuple[np.ndarray, np.ndarray]:
        """(c,) peak monitored strain and (c,) largest gripper force (N) of each copy in ``st1``."""
        diag = self.meas.compute_diagnostics(self.st1)
        self.rep.copy_peak_strain(diag.safety_strain, self._peak_strain)
        s = self._peak_strain.numpy()[0].astype(np.float64)
        f = diag.gripper_force.numpy()[0].reshape(self.c1 - self.c0, self.G, 3)
        return s, np.linalg.norm(f, axis=2).max(axis=1).astype(np.float64)


def each_chunk(chunks: Sequence[CopyChunk], fn: Callable[[CopyChunk], object], key: str) -> list:
    """``[fn(chunk) for chunk in chunks]``, the chunks on threads of their own (``in_parallel``)."""
    return in_parallel(chunks, fn, ("grasp", key))


class _GraphStep:
    """``solver.step(state, state, control, dt)`` in place: the settle's and the servo's step. On CUDA it is captured
    into a graph on its second call (the first loads every kernel module) and replayed from then on: the parallel
    schedule launches one kernel per colour and sweep (about 5800 per step at the plant's 10 x 10 on the fine liver),
    and Python's launch overhead, not the GPU, bounded the selection (10-12 s on an H100 for 97 or 321 grasp sets
    alike). The state and control arrays stay the same, so the graph's pointers stay valid; a failed capture falls
    back to plain launches. Only the first step of a device runs uncaptured: a later batch (the refined one, with the
    same kernels at the plant's settings: one uncaptured step there was about 5900 launches from Python) captures on
    its first call."""

    graphs = True  # off: plain launches on CUDA too (the test that compares the two)
    _warm_devices: set[str] = set()  # devices where a step ran uncaptured: its kernel modules are loaded

    def __init__(self, solver: XPBDSolver, state: State, control: Control, dt: float) -> None:
        self._solver, self._args = solver, (state, state, control, dt)
        self._device = state.positions.device
        self._capture = self.graphs and self._device.is_cuda
        self._graph = None

    def __call__(self) -> None:
        if self._graph is not None:
            wp.capture_launch(self._graph)
            return
        if self._capture and str(self._device) in self._warm_devices:  # (the first step loads the modules)
            try:
                with wp.ScopedCapture(device=self._device) as capture:
                    self._solver.step(*self._args)
            except Exception:  # launches inside a failed capture did not run: step without a graph from now on
                self._capture = False
            else:
                self._graph = capture.graph
                wp.capture_launch(self._graph)
                return
        self._solver.step(*self._args)
        self._warm_devices.add(str(self._device))

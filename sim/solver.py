"""The batched XPBD solver: one ``step(state_in, state_out, control, dt)`` advances all worlds.

Scheme (PhysX 5 style, "many substeps, few iterations"): each control step of length ``dt`` is cut
into ``substeps`` substeps of ``h = dt / substeps``; each substep predicts positions, places the
grasped nodes on the moving grippers, runs ``iterations`` sweeps of the tet, attachment and contact
constraints, and derives velocities from the position change (XPBD, Macklin et al. 2016).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import warp as wp

from sim import kernels
from sim.cpu_threads import cut_with_worlds, over_worlds
from sim.launch import kernel_inputs
from sim.peaks import WorldPeaks
from sim.points import EmbeddedPoints
from sim.types import Control, Model, State

SOLVER_METHODS = ("gauss_seidel", "jacobi")
# the serial step kernel's per-world arrays (W, ...): a chunk of worlds gets views of their rows
_PER_WORLD = ("gripper_start", "gripper_end", "x", "v", "x_prev", "lambdas")
_MATERIAL = ("youngs", "poisson")  # W entries: cut with the worlds too (cut_with_worlds)
SCHEDULES = ("serial", "parallel", "fused")


@dataclass
class _Scratch:
    """Per-world-count work buffers."""

    x_prev: wp.array  # (W, N) vec3, m: positions at the start of the substep
    lambdas: wp.array  # (W, T) vec2: XPBD multipliers (deviatoric, hydrostatic) of the substep
    delta: wp.array  # (W, N) vec3, m: summed corrections (Jacobi only)
    gripper_start: wp.array  # (W, G) vec3, m: gripper positions at the start of the control step
    max_strain: wp.array  # (W, T) float: max principal true strain
    safety_strain: wp.array  # (W, T) float: max_strain on monitored tets, -1 elsewhere
    node_force: wp.array  # (W, N) vec3, N: elastic nodal forces
    gripper_force: wp.array  # (W, G) vec3, N: force of the tissue on each gripper


@dataclass(frozen=True)
class Diagnostics:
    """What ``XPBDSolver.compute_diagnostics`` measures on a state of W worlds (the solver's own buffers,
    overwritten by its next call for the same W)."""

    max_strain: wp.array  # (W, T) float: per-tet maximum principal true strain ln(sigma_max)
    safety_strain: wp.array  # (W, T) float: max_strain on the monitored tets (Model.tet_strain_monitored), -1
    # elsewhere; its maximum over the tets is the peak strain the safety limit of eq. (1f) applies to
    gripper_force: wp.array  # (W, G) vec3, N: force of the tissue on each gripper


class XPBDSolver:
    """Batched XPBD for fixed-corotated tetrahedra (eq. 4) with grasp, attachment and support constraints.

    Args:
        model: the static scene.
        substeps: substeps per control step.
        iterations: constraint sweeps per substep.
        method: ``"gauss_seidel"`` (graph-coloured, default) or ``"jacobi"`` (averaged, relaxed).
        relaxation: Jacobi over-relaxation factor omega (ignored by Gauss-Seidel).
        schedule: one of ``SCHEDULES``: ``"serial"`` (one thread per world runs the whole step: no launch
            overhead, the default on CPU), ``"parallel"`` (one thread per element and colour; Jacobi always) or
            ``"fused"`` (the default on CUDA: one launch per control step, one thread block per world, barriers
            between colours; ``sim/solver_gpu.py``). All three give the same Gauss-Seidel order.
        fused_block_dim: threads (lanes) per world of the fused schedule, 1..1024; None:
            ``sim.solver_gpu.default_block_dim`` (the largest colour rounded up to a warp on CUDA).
        fused_shared: the fused schedule keeps each world's positions (and its XPBD multipliers where they fit)
            in the block's shared memory; None: on CUDA wherever a world fits (``solver_gpu.fits_shared``).
        fused_fast_math: the fused kernels compiled with fast math (approximate division and square roots);
            None: on CUDA.
        fused_max_registers: a cap on the registers per thread of the fused kernel (16..255); None: no cap.
        fused_shared_bytes: with ``fused_shared``, a dynamic shared buffer of this many bytes per block (positions,
            then multipliers where they fit; ``solver_gpu.shared_bytes_needed``) instead of the static 24 kB one,
            for worlds that do not fit it; None: the static buffer.
        peaks_block_dim: lanes per world of ``world_peaks``; None: ``sim.peaks.default_block_dim``.
    """

    def __init__(
        self,
        model: Model,
        *,
        substeps: int = 10,
        iterations: int = 2,
        method: str = "gauss_seidel",
        relaxation: float = 1.0,
        schedule: str | None = None,
        fused_block_dim: int | None = None,
        fused_shared: bool | None = None,
        fused_fast_math: bool | None = None,
        fused_max_registers: int | None = None,
        fused_shared_bytes: int | None = None,
        peaks_block_dim: int | None = None,
    ) -> None:
        if method not in SOLVER_METHODS:
            raise ValueError(f"solver method {method!r} is not one of {SOLVER_METHODS}")
        if substeps < 1 or iterations < 1:
            raise ValueError("substeps and iterations must be >= 1")
        if peaks_block_dim is not None and not 1 <= peaks_block_dim <= 1024:
            raise ValueError(f"peaks_block_dim must lie in [1, 1024], got {peaks_block_dim}")
        self.model = model
        self.substeps = int(substeps)
        self.iterations = int(iterations)
        self.method = method
        self.relaxation = float(relaxation)
        self.peaks_block_dim = peaks_block_dim
        self._peaks = None  # sim.peaks.WorldPeaks, built on the first world_peaks call
        self._fused = None  # sim.solver_gpu.FusedStepper of the fused schedule
        self._scratch: dict[int, _Scratch] = {}
        self._gravity = wp.vec3(*model.gravity)
        self._tet_offsets = wp.array(np.asarray(model.tet_colour_offsets, np.int32), dtype=int, device=model.device)
        self._attach_offsets = wp.array(
            np.asarray(model.attach_colour_offsets, np.int32), dtype=int, device=model.device
        )
        counts = np.bincount(model.tets_np.ravel(), minlength=model.num_nodes).astype(np.float32)
        self._node_constraint_count = wp.array(counts, dtype=float, device=model.device)
        self.set_schedule(
            schedule,
            fused_block_dim=fused_block_dim,
            fused_shared=fused_shared,
            fused_fast_math=fused_fast_math,
            fused_max_registers=fused_max_registers,
            fused_shared_bytes=fused_shared_bytes,
        )

    def set_schedule(
        self,
        schedule: str | None = None,
        *,
        fused_block_dim: int | None = None,
        fused_shared: bool | None = None,
        fused_fast_math: bool | None = None,
        fused_max_registers: int | None = None,
        fused_shared_bytes: int | None = None,
    ) -> None:
        """Choose the schedule and the fused schedule's options (the constructor's arguments of the same names,
        with the same defaults); for a solver built elsewhere, e.g. an MPPI predictor's, before its first step."""
        from sim.solver_gpu import FusedStepper, fits_shared

        m = self.model
        on_cpu = wp.get_device(m.device).is_cpu
        if schedule is None:
            # fused is the faster on CUDA at every measured world count (bench/README.md)
            schedule = "parallel" if self.method != "gauss_seidel" else ("serial" if on_cpu else "fused")
        if schedule not in SCHEDULES or (schedule != "parallel" and self.method != "gauss_seidel"):
            raise ValueError(f"schedule {schedule!r} not available with method {self.method!r}: "
                             f"one of {SCHEDULES} ('fused' and 'serial' need gauss_seidel)")  # fmt: skip
        self.schedule = schedule
        self.fused_block_dim = None if fused_block_dim is None else int(fused_block_dim)
        if fused_shared is None:  # a dynamic buffer asks for shared memory; else the static one on CUDA where it fits
            fused_shared = fused_shared_bytes is not None or (not on_cpu and fits_shared(m))
        self.fused_shared = bool(fused_shared)
        self.fused_fast_math = bool(not on_cpu if fused_fast_math is None else fused_fast_math)
        self.fused_max_registers = None if fused_max_registers is None else int(fused_max_registers)
        self.fused_shared_bytes = None if fused_shared_bytes is None else int(fused_shared_bytes)
        self._fused = None
        if schedule == "fused":
            self._fused = FusedStepper(
                m,
                block_dim=self.fused_block_dim,
                shared=self.fused_shared,
                fast_math=self.fused_fast_math,
                max_registers=self.fused_max_registers,
                shared_bytes=self.fused_shared_bytes,
            )

    # ------------------------------------------------------------------ buffers
    def scratch(self, num_worlds: int) -> _Scratch:
        s = self._scratch.get(num_worlds)
        if s is None:
            m, d, W = self.model, self.model.device, num_worlds
            s = _Scratch(
                x_prev=wp.zeros((W, m.num_nodes), dtype=wp.vec3, device=d),
                lambdas=wp.zeros((W, m.num_tets), dtype=wp.vec2, device=d),
                delta=wp.zeros((W, m.num_nodes), dtype=wp.vec3, device=d),
                gripper_start=wp.zeros((W, max(m.num_grippers, 1)), dtype=wp.vec3, device=d),
                max_strain=wp.zeros((W, m.num_tets), dtype=float, device=d),
                safety_strain=wp.zeros((W, m.num_tets), dtype=float, device=d),
                node_force=wp.zeros((W, m.num_nodes), dtype=wp.vec3, device=d),
                gripper_force=wp.zeros((W, max(m.num_grippers, 1)), dtype=wp.vec3, device=d),
            )
            self._scratch[num_worlds] = s
        return s

    def step_arguments(self, h: float, s: _Scratch, grip_end: wp.array, x: wp.array, v: wp.array) -> dict:
        """The arguments of a whole-control-step kernel by name (``kernels.step_worlds_serial`` and the fused
        kernels of ``sim/solver_gpu.py`` share them; ``sim.launch.kernel_inputs`` orders them for each)."""
        m = self.model
        use_support = bool(np.isfinite(m.support_height))
        return dict(
            # Model:
            inv_mass=m.node_inv_mass, damping=m.damping, gravity=self._gravity, grasp_node=m.grasp_node,
            grasp_gripper=m.grasp_gripper, grasp_offset=m.grasp_offset, tets=m.tets,
            tet_colour_offsets=self._tet_offsets, rest_inv=m.tet_rest_inv, volume=m.tet_volume,
            stiffness_scale=m.tet_stiffness_scale, youngs=m.youngs_modulus, poisson=m.poisson_ratio,
            nodes_a=m.attach_nodes_a, weights_a=m.attach_weights_a, nodes_b=m.attach_nodes_b,
            weights_b=m.attach_weights_b, attach_colour_offsets=self._attach_offsets,
            support_height=m.support_height if use_support else 0.0, support_friction=m.support_friction,
            use_support=int(use_support),
            # In:
            h=h, substeps=self.substeps, iterations=self.iterations,
            # Data in:
            gripper_start=s.gripper_start, gripper_end=grip_end,
            # Data out:
            x=x, v=v, x_prev=s.x_prev, lambdas=s.lambdas,
        )  # fmt: skip

    # ------------------------------------------------------------------ stepping
    def step(self, state_in: State, state_out: State, control: Control | None, dt: float,
             peaks: tuple[WorldPeaks, wp.array, wp.array] | None = None,
             points: tuple[EmbeddedPoints, wp.array] | None = None) -> None:  # fmt: skip
        """Advance every world by ``dt`` seconds; grippers move linearly to ``control.gripper_targets``.

        ``state_out`` may be ``state_in`` (in-place). ``peaks``: ``(lists, peak_strain, peak_force)`` to also write
        the safety peaks of the new positions (as ``world_peaks``, with the lists of ``peak_lists()`` of a solver of
        a model with the same nodes and tets) into ``peak_strain`` (W,) and ``peak_force`` (W,) N; the fused
        schedule computes them at the end of its step (no launch of their own). ``points``: ``(points, out)`` to also
        write the embedded points (``sim.points.EmbeddedPoints``) of the new positions into ``out`` (W, P) vec3, m,
        likewise. No host synchronisation: safe to capture in a CUDA graph.
        """
        m = self.model
        W = state_in.num_worlds
        s = self.scratch(W)
        if state_out is not state_in:
            state_out.assign(state_in)
        x, v = state_out.positions, state_out.velocities
        if not (x.is_contiguous and s.lambdas.is_contiguous):
            raise ValueError("XPBDSolver.step needs contiguous state arrays (the tet projection indexes them flat)")
        grip_end = control.gripper_targets if control is not None else state_out.gripper_positions
        h = dt / self.substeps
        args = self.step_arguments(h, s, grip_end, x, v)
        if self.schedule == "fused":
            # the kernel reads the grippers' start from the state and writes their end there last: no copies
            args.update(gripper_start=state_out.gripper_positions, gripper_out=state_out.gripper_positions,
                        num_grippers_out=int(m.num_grippers))  # fmt: skip
            self._fused.launch(W, args, peaks[0].inputs(*peaks[1:]) if peaks else None,
                               points[0].inputs(points[1]) if points else None)  # fmt: skip
            return
        if m.num_grippers:
            wp.copy(s.gripper_start, state_out.gripper_positions)
        if self.schedule == "serial":  # one thread per world; on the CPU the worlds split among the cores
            serial = kernels.step_worlds_serial
            # a material per world (identification's hypotheses: W entries) is cut with the worlds; one entry is
            # every world's; any other count (world w takes entry w % P) runs in one piece
            cut = cut_with_worlds([args[k].shape[0] for k in _MATERIAL], W)
            per_world = _PER_WORLD + (tuple(k for k, c in zip(_MATERIAL, cut, strict=True) if c) if cut else ())

            def launch(w0: int, w1: int) -> None:
                # (an empty array, e.g. no grippers, is passed whole: Warp refuses to slice it, and nothing reads it)
                part = {k: (a[w0:w1] if k in per_world and a.size else a) for k, a in args.items()}
                wp.launch(serial, dim=w1 - w0, inputs=kernel_inputs(serial, **part), device=m.device)

            if cut is not None and wp.get_device(m.device).is_cpu:  # (CUDA launches are asynchronous)
                over_worlds(W, launch, ("step_worlds_serial", str(m.device)))
            else:
                launch(0, W)
        else:
            self._step_parallel(W, h, s, grip_end, x, v)
        if peaks:
            peaks[0].launch(x, *peaks[1:])
        if points:
            points[0].launch(x, points[1])
        if m.num_grippers:
            wp.copy(state_out.gripper_positions, grip_end)

    def _step_parallel(self, W, h, s, grip_end, x, v) -> None:
        m = self.model
        dev = m.device
        inv_h2 = 1.0 / (h * h)
        for sub in range(self.substeps):
            wp.launch(
                kernels.integrate_nodes, dim=(W, m.num_nodes),
                inputs=[m.node_inv_mass, m.damping, self._gravity, h, x, v, s.x_prev], device=dev,
            )  # fmt: skip
            if m.grasp_node.shape[0]:
                wp.launch(
                    kernels.place_grasped_nodes, dim=(W, m.grasp_node.shape[0]),
                    inputs=[m.grasp_node, m.grasp_gripper, m.grasp_offset, s.gripper_start, grip_end,
                            (sub + 1) / self.substeps, x], device=dev,
                )  # fmt: skip
            s.lambdas.zero_()
            for _ in range(self.iterations):
                if self.method == "gauss_seidel":
                    self._sweep_colours(W, x, s, inv_h2)
                else:
                    self._sweep_tets_jacobi(W, x, s, inv_h2)
                    self._sweep_attachments(W, x)
                if np.isfinite(m.support_height):
                    wp.launch(
                        kernels.support_contact, dim=(W, m.num_nodes),
                        inputs=[m.node_inv_mass, m.support_height, m.support_friction, s.x_prev, x],
                        device=dev,
                    )  # fmt: skip
            wp.launch(kernels.update_velocities, dim=(W, m.num_nodes), inputs=[1.0 / h, x, s.x_prev, v], device=dev)

    def _tet_arguments(self, inv_h2: float, x: wp.array, s: _Scratch) -> dict:
        """The arguments the tet projection kernels share, by name."""
        m = self.model
        return dict(tets=m.tets, rest_inv=m.tet_rest_inv, volume=m.tet_volume, stiffness_scale=m.tet_stiffness_scale,
                    inv_mass=m.node_inv_mass, youngs=m.youngs_modulus, poisson=m.poisson_ratio, inv_h2=inv_h2, x=x,
                    lambdas=s.lambdas)  # fmt: skip

    def _sweep_colours(self, W: int, x: wp.array, s: _Scratch, inv_h2: float) -> None:
        """Gauss-Seidel: colour by colour, the colour's tets, then its attachments (one launch each)."""
        m = self.model
        kernel = kernels.solve_tetrahedra_gauss_seidel
        args = self._tet_arguments(inv_h2, x, s)
        t_offs, a_offs = m.tet_colour_offsets, m.attach_colour_offsets
        for c in range(len(t_offs) - 1):
            n = int(t_offs[c + 1] - t_offs[c])
            if n:
                wp.launch(kernel, dim=(W, n), inputs=kernel_inputs(kernel, tet_offset=int(t_offs[c]), **args),
                          device=m.device)  # fmt: skip
            self._launch_attachments(W, x, int(a_offs[c]), int(a_offs[c + 1] - a_offs[c]))

    def _sweep_tets_jacobi(self, W: int, x: wp.array, s: _Scratch, inv_h2: float) -> None:
        m = self.model
        kernel = kernels.solve_tetrahedra_jacobi
        wp.launch(kernel, dim=(W, m.num_tets), inputs=kernel_inputs(kernel, delta=s.delta,
                  **self._tet_arguments(inv_h2, x, s)), device=m.device)  # fmt: skip
        wp.launch(
            kernels.apply_jacobi, dim=(W, m.num_nodes),
            inputs=[self._node_constraint_count, self.relaxation, s.delta, x], device=m.device,
        )  # fmt: skip

    def _sweep_attachments(self, W: int, x: wp.array) -> None:
        """Jacobi tets: the attachments after them, colour by colour (Gauss-Seidel among themselves)."""
        offs = self.model.attach_colour_offsets
        for c in range(len(offs) - 1):
            self._launch_attachments(W, x, int(offs[c]), int(offs[c + 1] - offs[c]))

    def _launch_attachments(self, W: int, x: wp.array, offset: int, n: int) -> None:
        m = self.model
        if n:
            wp.launch(
                kernels.solve_attachments, dim=(W, n),
                inputs=[m.attach_nodes_a, m.attach_weights_a, m.attach_nodes_b, m.attach_weights_b,
                        m.node_inv_mass, offset, x], device=m.device,
            )  # fmt: skip

    # ------------------------------------------------------------------ outputs
    def compute_diagnostics(self, state: State) -> Diagnostics:
        """Per-tet max principal true strain, the strain the safety limit applies to, and the per-gripper tissue
        reaction force of every world of ``state`` (``Diagnostics``: the solver's own buffers, overwritten by the
        next call). No host synchronisation (capturable)."""
        m = self.model
        W = state.num_worlds
        s = self.scratch(W)
        s.node_force.zero_()
        s.gripper_force.zero_()
        strain = kernels.tet_strain_and_forces
        args = dict(tets=m.tets, rest_inv=m.tet_rest_inv, volume=m.tet_volume, stiffness_scale=m.tet_stiffness_scale,
                    youngs=m.youngs_modulus, poisson=m.poisson_ratio, x=state.positions,
                    strain_monitored=m.tet_strain_monitored, max_strain=s.max_strain, safety_strain=s.safety_strain,
                    node_force=s.node_force)  # fmt: skip
        wp.launch(strain, dim=(W, m.num_tets), inputs=kernel_inputs(strain, **args), device=m.device)
        if m.grasp_node.shape[0]:
            wp.launch(
                kernels.gripper_reaction, dim=(W, m.grasp_node.shape[0]),
                inputs=[m.grasp_node, m.grasp_gripper, m.node_mass, self._gravity, s.node_force,
                        s.gripper_force], device=m.device,
            )  # fmt: skip
        return Diagnostics(max_strain=s.max_strain, safety_strain=s.safety_strain, gripper_force=s.gripper_force)

    def world_peaks(self, state: State, peak_strain: wp.array, peak_force: wp.array) -> None:
        """Per world, in one launch (sim/peaks.py): ``peak_strain`` (W,) the max of ``Diagnostics.safety_strain``
        over the tets and ``peak_force`` (W,) the largest |gripper force| (N) of ``compute_diagnostics``, without
        computing the per-tet fields; ``peaks_block_dim`` lanes per world. No host synchronisation (capturable)."""
        self.peak_lists().launch(state.positions, peak_strain, peak_force)

    def peak_lists(self) -> WorldPeaks:
        """This model's safety-peak lists (``sim.peaks.WorldPeaks``, built on first use), for ``world_peaks`` and
        for ``step(..., peaks=...)`` of a solver whose model has the same nodes and tets."""
        if self._peaks is None:
            self._peaks = WorldPeaks(self.model, self.peaks_block_dim)
        return self._peaks


def with_own_rest_shape(model: Model) -> Model:
    """A copy of ``model`` with its own rest-shape arrays (``tet_rest_inv``, ``tet_volume``), for ``rest_at_state``."""
    return dataclasses.replace(model, tet_rest_inv=wp.clone(model.tet_rest_inv), tet_volume=wp.clone(model.tet_volume))


def rest_at_state(model: Model, reference: Model, state: State, world: int = 0, min_volume_ratio: float = 0.2) -> None:
    """Make world ``world`` of ``state`` the rest shape of ``model`` (its ``tet_rest_inv`` and ``tet_volume``, which
    must not be ``reference``'s arrays: see ``with_own_rest_shape``); tets flattened below ``min_volume_ratio`` of
    ``reference``'s volume keep ``reference``'s rest shape. No host synchronisation (capturable)."""
    if model.tet_rest_inv.ptr == reference.tet_rest_inv.ptr or model.tet_volume.ptr == reference.tet_volume.ptr:
        raise ValueError("rest_at_state would overwrite the reference's rest shape: give the model its own arrays")
    wp.launch(
        kernels.rest_at_positions, dim=model.num_tets,
        inputs=[model.tets, reference.tet_rest_inv, reference.tet_volume, float(min_volume_ratio), state.positions,
                int(world)],
        outputs=[model.tet_rest_inv, model.tet_volume], device=model.device,
    )  # fmt: skip


def reset_worlds(src: State, dst: State, src_world: int = 0) -> None:
    """Copy world ``src_world`` of ``src`` into every world of ``dst``, on the device (the MPPI reset)."""
    W = dst.num_worlds
    dev = dst.positions.device
    n = dst.positions.shape[1]
    wp.launch(kernels.broadcast_world, dim=(W, n), inputs=[src.positions, src_world, dst.positions], device=dev)
    wp.launch(kernels.broadcast_world, dim=(W, n), inputs=[src.velocities, src_world, dst.velocities], device=dev)
    g = dst.gripper_positions.shape[1]
    if g:
        wp.launch(
            kernels.broadcast_world, dim=(W, g),
            inputs=[src.gripper_positions, src_world, dst.gripper_positions], device=dev,
        )  # fmt: skip

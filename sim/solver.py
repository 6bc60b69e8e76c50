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
from sim.types import Control, Model, State

SOLVER_METHODS = ("gauss_seidel", "jacobi")


@dataclass
class _Scratch:
    """Per-world-count work buffers."""

    x_prev: wp.array  # (W, N) vec3
    lambdas: wp.array  # (W, T) vec2
    delta: wp.array  # (W, N) vec3 (Jacobi only)
    gripper_start: wp.array  # (W, G) vec3
    max_strain: wp.array  # (W, T) float
    safety_strain: wp.array  # (W, T) float: max_strain on monitored tets, -1 elsewhere
    node_force: wp.array  # (W, N) vec3
    gripper_force: wp.array  # (W, G) vec3


class XPBDSolver:
    """Batched XPBD for fixed-corotated tetrahedra (eq. 4) with grasp, attachment and support constraints.

    Args:
        model: the static scene.
        substeps: substeps per control step.
        iterations: constraint sweeps per substep.
        method: ``"gauss_seidel"`` (graph-coloured, default) or ``"jacobi"`` (averaged, relaxed).
        relaxation: Jacobi over-relaxation factor omega (ignored by Gauss-Seidel).
        schedule: ``"serial"`` (one thread per world runs the whole step: no launch overhead, the
            default on CPU), ``"parallel"`` (one thread per element and colour; Jacobi always) or
            ``"fused"`` (the default on CUDA: one launch per control step, one thread block per world,
            barriers between colours, positions in shared memory; ``sim/solver_gpu.py``). All three
            give the same Gauss-Seidel order.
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
    ) -> None:
        if method not in SOLVER_METHODS:
            raise ValueError(f"solver method {method!r} is not one of {SOLVER_METHODS}")
        if substeps < 1 or iterations < 1:
            raise ValueError("substeps and iterations must be >= 1")
        self.model = model
        self.substeps = int(substeps)
        self.iterations = int(iterations)
        self.method = method
        self.relaxation = float(relaxation)
        on_cpu = wp.get_device(model.device).is_cpu
        if schedule is None:
            # measured on an H100 (bench/README.md): fused is 2-3x faster than parallel at 300-1000 worlds
            schedule = "parallel" if method != "gauss_seidel" else ("serial" if on_cpu else "fused")
        if schedule not in ("serial", "parallel", "fused") or (schedule != "parallel" and method != "gauss_seidel"):
            raise ValueError(f"schedule {schedule!r} not available with method {method!r}")
        self.schedule = schedule
        # fused-schedule options (sim/solver_gpu.py): positions in shared memory where a world fits
        from sim.solver_gpu import SHARED_NODE_CAPACITY

        self.fused_shared = not on_cpu and model.num_nodes <= SHARED_NODE_CAPACITY
        # fast math on CUDA (approximate division and square roots): 37% off the liver MPPI iteration on an
        # H100 (bench/results), results within rounding of the IEEE kernels (tests/test_gpu_path.py)
        self.fused_fast_math = not on_cpu
        self._scratch: dict[int, _Scratch] = {}
        self._gravity = wp.vec3(*model.gravity)
        self._tet_offsets = wp.array(np.asarray(model.tet_colour_offsets, np.int32), dtype=int, device=model.device)
        self._attach_offsets = wp.array(
            np.asarray(model.attach_colour_offsets, np.int32), dtype=int, device=model.device
        )
        counts = np.bincount(model.tets_np.ravel(), minlength=model.num_nodes).astype(np.float32)
        self._node_constraint_count = wp.array(counts, dtype=float, device=model.device)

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

    # ------------------------------------------------------------------ stepping
    def step(self, state_in: State, state_out: State, control: Control | None, dt: float) -> None:
        """Advance every world by ``dt`` seconds; grippers move linearly to ``control.gripper_targets``.

        ``state_out`` may be ``state_in`` (in-place). No host synchronisation: safe to capture in a
        CUDA graph.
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
        if m.num_grippers:
            wp.copy(s.gripper_start, state_out.gripper_positions)
        h = dt / self.substeps
        inv_h2 = 1.0 / (h * h)
        if self.schedule == "serial":
            self._step_serial(W, h, s, grip_end, x, v)
        elif self.schedule == "fused":
            from sim.solver_gpu import step_fused

            step_fused(self, W, h, s, grip_end, x, v)
        else:
            self._step_parallel(W, h, inv_h2, s, grip_end, x, v)
        if m.num_grippers:
            wp.copy(state_out.gripper_positions, grip_end)

    def _step_serial(self, W, h, s, grip_end, x, v) -> None:
        m = self.model
        wp.launch(
            kernels.step_worlds_serial, dim=W,
            inputs=[m.node_inv_mass, m.damping, self._gravity, m.grasp_node, m.grasp_gripper, m.grasp_offset,
                    m.tets, self._tet_offsets, m.tet_rest_inv, m.tet_volume, m.tet_stiffness_scale, m.youngs_modulus,
                    m.poisson_ratio, m.attach_nodes_a, m.attach_weights_a, m.attach_nodes_b,
                    m.attach_weights_b, self._attach_offsets,
                    m.support_height if np.isfinite(m.support_height) else 0.0,
                    m.support_friction, int(np.isfinite(m.support_height)), h, self.substeps,
                    self.iterations, s.gripper_start, grip_end, x, v, s.x_prev, s.lambdas],
            device=m.device,
        )  # fmt: skip

    def _step_parallel(self, W, h, inv_h2, s, grip_end, x, v) -> None:
        m = self.model
        dev = m.device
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

    def _sweep_colours(self, W: int, x: wp.array, s: _Scratch, inv_h2: float) -> None:
        """Gauss-Seidel: colour by colour, the colour's tets, then its attachments (one launch each)."""
        m = self.model
        common = [m.tets, m.tet_rest_inv, m.tet_volume, m.tet_stiffness_scale, m.node_inv_mass,
                  m.youngs_modulus, m.poisson_ratio]  # fmt: skip
        t_offs, a_offs = m.tet_colour_offsets, m.attach_colour_offsets
        for c in range(len(t_offs) - 1):
            n = int(t_offs[c + 1] - t_offs[c])
            if n:
                wp.launch(
                    kernels.solve_tetrahedra_gauss_seidel, dim=(W, n),
                    inputs=[*common, int(t_offs[c]), inv_h2, x, s.lambdas], device=m.device,
                )  # fmt: skip
            self._launch_attachments(W, x, int(a_offs[c]), int(a_offs[c + 1] - a_offs[c]))

    def _sweep_tets_jacobi(self, W: int, x: wp.array, s: _Scratch, inv_h2: float) -> None:
        m = self.model
        common = [m.tets, m.tet_rest_inv, m.tet_volume, m.tet_stiffness_scale, m.node_inv_mass,
                  m.youngs_modulus, m.poisson_ratio]  # fmt: skip
        wp.launch(
            kernels.solve_tetrahedra_jacobi, dim=(W, m.num_tets),
            inputs=[*common, inv_h2, x, s.lambdas, s.delta], device=m.device,
        )  # fmt: skip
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
    def compute_diagnostics(self, state: State) -> tuple[wp.array, wp.array]:
        """Per-tet max principal true strain (W, T) and per-gripper tissue reaction force (W, G) vec3, N.

        The arrays are the solver's own buffers, overwritten by the next call. The strain the safety
        limit applies to (monitored tets only) is in ``safety_strain(state)`` after this call.
        """
        m = self.model
        W = state.num_worlds
        s = self.scratch(W)
        s.node_force.zero_()
        s.gripper_force.zero_()
        wp.launch(
            kernels.tet_strain_and_forces, dim=(W, m.num_tets),
            inputs=[m.tets, m.tet_rest_inv, m.tet_volume, m.tet_stiffness_scale, m.youngs_modulus,
                    m.poisson_ratio, state.positions, m.tet_strain_monitored, s.max_strain, s.safety_strain,
                    s.node_force], device=m.device,
        )  # fmt: skip
        if m.grasp_node.shape[0]:
            wp.launch(
                kernels.gripper_reaction, dim=(W, m.grasp_node.shape[0]),
                inputs=[m.grasp_node, m.grasp_gripper, m.node_mass, self._gravity, s.node_force,
                        s.gripper_force], device=m.device,
            )  # fmt: skip
        return s.max_strain, s.gripper_force

    def safety_strain(self, state: State) -> wp.array:
        """(W, T): per-tet strain of the last ``compute_diagnostics(state)`` on the monitored tets
        (``Model.tet_strain_monitored``), -1 elsewhere; its maximum is the peak strain of eq. (1f)."""
        return self.scratch(state.num_worlds).safety_strain

    def world_peaks(self, state: State, peak_strain: wp.array, peak_force: wp.array) -> None:
        """Per world, in one launch (sim/peaks.py): ``peak_strain`` (W,) the max of ``safety_strain`` over the
        tets and ``peak_force`` (W,) the largest |gripper force| (N) of ``compute_diagnostics``, without
        computing the per-tet fields. No host synchronisation (capturable). Optional attribute
        ``peaks_block_dim``: lanes per world (default ``sim.peaks.default_block_dim``)."""
        from sim.peaks import WorldPeaks, default_block_dim

        key = (id(self.model), getattr(self, "peaks_block_dim", None) or default_block_dim(self.model.device))
        if getattr(self, "_peaks_key", None) != key:
            self._peaks = WorldPeaks(self.model, key[1])
            self._peaks_key = key
        self._peaks.launch(state.positions, peak_strain, peak_force)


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

"""Solver determinism and method agreement on CPU (newton's determinism-test style)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sim import elements
from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state


def _roll(method: str, schedule: str | None, steps: int = 5, scene: str = "patch"):
    """Three worlds of ``scene`` pulled in different directions; returns positions, velocities, strain, force."""
    model = make_scene(scene).build()
    solver = XPBDSolver(model, substeps=4, iterations=3, method=method, relaxation=1.5 if method == "jacobi" else 1.0,
                        schedule=schedule)  # fmt: skip
    state = make_state(model, 3)
    control = make_control(model, 3)
    targets = control.gripper_targets.numpy() + np.array([[[3e-3, 0, 0]], [[0, 4e-3, 0]], [[-2e-3, 2e-3, 1e-3]]])
    control.gripper_targets.assign(targets.astype(np.float32))
    for _ in range(steps):
        solver.step(state, state, control, 0.01)
    d = solver.compute_diagnostics(state)
    strain, force = d.max_strain, d.gripper_force
    return state.positions.numpy(), state.velocities.numpy(), strain.numpy(), force.numpy()


@pytest.mark.parametrize("method, schedule", [("gauss_seidel", "serial"), ("gauss_seidel", "parallel"),
                                              ("jacobi", "parallel")])  # fmt: skip
def test_same_inputs_give_bitwise_same_outputs(method, schedule):
    a = _roll(method, schedule)
    b = _roll(method, schedule)  # a second, separate model + solver + state
    for x, y in zip(a, b, strict=True):
        assert np.all(np.isfinite(x))
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("scene", ["liver", "liver-fine"])
def test_liver_meshes_give_bitwise_same_outputs(scene):
    """Determinism on the paper-scale liver meshes (ligament attachments, support contact with friction)."""
    a = _roll("gauss_seidel", "serial", steps=2, scene=scene)
    b = _roll("gauss_seidel", "serial", steps=2, scene=scene)
    for x, y in zip(a, b, strict=True):
        assert np.all(np.isfinite(x))
        np.testing.assert_array_equal(x, y)


def test_serial_and_parallel_gauss_seidel_agree():
    # the serial kernel sweeps tets in colour order, so it computes what the per-colour launches compute
    a = _roll("gauss_seidel", "serial")
    b = _roll("gauss_seidel", "parallel")
    np.testing.assert_allclose(a[0], b[0], atol=1e-7)


def test_worlds_are_independent():
    # world 1 alone must not depend on what the other worlds do
    model = make_scene("patch").build()
    solver = XPBDSolver(model, substeps=4, iterations=3)
    runs = []
    for other in (1e-3, -3e-3):
        state = make_state(model, 2)
        control = make_control(model, 2)
        t = control.gripper_targets.numpy()
        t[0, 0, 0] += other
        t[1, 0, 1] += 2e-3
        control.gripper_targets.assign(t)
        for _ in range(3):
            solver.step(state, state, control, 0.01)
        runs.append(state.positions.numpy()[1])
    np.testing.assert_array_equal(runs[0], runs[1])


@wp.kernel
def _polar_kernel(f: wp.array(dtype=wp.mat33), r: wp.array(dtype=wp.mat33)):
    i = wp.tid()
    r[i] = elements.polar_rotation(f[i])


@wp.kernel
def _stretch_kernel(f: wp.array(dtype=wp.mat33), s: wp.array(dtype=float)):
    i = wp.tid()
    s[i] = elements.max_log_stretch(f[i])


def test_max_log_stretch_matches_the_largest_singular_value():
    """The closed-form strain ln(sigma_max) of the safety limit, against a float64 SVD: stretches in [0.5, 2],
    inverted elements, near-isotropic F, pure rotations and two equal largest stretches (its ill-conditioned case,
    acos near -1, hence computed in float64: 5e-5 off in float32) to the float32 rounding of F."""
    rng = np.random.default_rng(1)
    n = 4000
    stretch = rng.uniform(0.5, 2.0, size=(n, 3))
    stretch[: n // 8, 2] *= -1.0  # inverted
    stretch[n // 8 : n // 4] = 1.0 + rng.normal(0.0, 1e-4, size=(n // 8, 3))  # nearly isotropic
    stretch[n // 4 : n // 4 + 50] = 1.0  # rotations
    stretch[n // 4 + 50 : n // 4 + 100, :2] = 1.3  # two equal largest stretches
    f = _random_rotations(rng, n) @ (stretch[:, :, None] * _random_rotations(rng, n))
    ref = np.log(np.linalg.svd(f, compute_uv=False)[:, 0])
    s_wp = wp.zeros(n, dtype=float, device="cpu")
    wp.launch(_stretch_kernel, dim=n, inputs=[wp.array(f.astype(np.float32), dtype=wp.mat33, device="cpu"), s_wp],
              device="cpu")  # fmt: skip
    err = np.abs(s_wp.numpy() - ref)
    double = np.zeros(n, bool)
    double[n // 4 + 50 : n // 4 + 100] = True
    assert err[~double].max() < 2e-6, (
        f"off by {err[~double].max():.1e} at stretch {stretch[~double][np.argmax(err[~double])]}"
    )
    assert err[double].max() < 1e-4


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]  # proper rotations


def test_polar_rotation_matches_svd_rotation():
    """The tet solver's rotation (scaled Newton; SVD for flat or inverted tets) is the rotation of the
    polar decomposition, checked against a float64 SVD in any orientation: to float32 rounding for stretches
    in [0.67, 1.5] (twice the tissue's strain limit), within 5e-5 for stretches in [0.5, 2], and for inverted
    elements (one negative stretch: the closest proper rotation U V^T)."""
    rng = np.random.default_rng(0)
    n = 4000
    stretch = rng.uniform(0.5, 2.0, size=(n, 3))
    stretch[n // 2 :] = rng.uniform(0.67, 1.5, size=(n - n // 2, 3))
    stretch[: n // 4, 2] *= -1.0  # inverted elements
    f = _random_rotations(rng, n) @ (stretch[:, :, None] * _random_rotations(rng, n))
    u, _, vt = np.linalg.svd(f)
    d = np.ones((n, 3))
    d[:, 2] = np.sign(np.linalg.det(u @ vt))  # proper U V^T
    r_ref = (u * d[:, None, :]) @ vt
    f_wp = wp.array(f.astype(np.float32), dtype=wp.mat33, device="cpu")
    r_wp = wp.zeros(n, dtype=wp.mat33, device="cpu")
    wp.launch(_polar_kernel, dim=n, inputs=[f_wp, r_wp], device="cpu")
    err = np.abs(r_wp.numpy() - r_ref).max(axis=(1, 2))
    assert err[n // 4 : n // 2].max() < 5e-5, f"Newton polar off by {err[n // 4 : n // 2].max():.1e} in [0.5, 2]"
    assert err[n // 2 :].max() < 2e-6, f"Newton polar off by {err[n // 2 :].max():.1e} in [0.67, 1.5]"
    assert np.quantile(err[: n // 4], 0.99) < 1e-3, "SVD branch (inverted elements) off"


@wp.kernel
def _stretch_estimate_kernel(f: wp.array(dtype=wp.mat33), e: wp.array(dtype=float)):
    i = wp.tid()
    e[i] = elements.max_stretch_squared_estimate(f[i])


def test_the_screening_estimate_of_sigma_max_squared_is_well_inside_its_margin():
    """The float32 estimate that screens the rollout's strain peaks (sim/peaks.py) against a float64 SVD, on the
    cases of the test above (two equal largest stretches the worst): its error must stay far below SCREEN_MARGIN,
    or a tet of the largest strain could be screened out."""
    from sim.peaks import SCREEN_MARGIN

    rng = np.random.default_rng(2)
    n = 4000
    stretch = rng.uniform(0.5, 2.0, size=(n, 3))
    stretch[: n // 8, 2] *= -1.0
    stretch[n // 8 : n // 4] = 1.0 + rng.normal(0.0, 1e-4, size=(n // 8, 3))
    stretch[n // 4 : n // 4 + 200, :2] = rng.uniform(0.7, 2.0, size=(200, 1))  # two equal largest stretches
    stretch[n // 4 + 200 : n // 4 + 400, 1] = stretch[n // 4 + 200 : n // 4 + 400, 0] * (1 + 1e-5)  # nearly equal
    f = _random_rotations(rng, n) @ (stretch[:, :, None] * _random_rotations(rng, n))
    ref = np.linalg.svd(f, compute_uv=False)[:, 0] ** 2
    e = wp.zeros(n, dtype=float, device="cpu")
    wp.launch(_stretch_estimate_kernel, dim=n, inputs=[wp.array(f.astype(np.float32), dtype=wp.mat33), e],
              device="cpu")  # fmt: skip
    rel = np.abs(e.numpy() - ref) / (1.0 + ref)
    assert rel.max() < 0.05 * float(SCREEN_MARGIN), f"estimate off by {rel.max():.1e} of (1 + sigma^2)"

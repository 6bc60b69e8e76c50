"""Warp kernels of the MPPI iteration: sampling, costs, weights, update and shift, all on the device.

Shapes: ``M`` rollouts (predictor worlds), ``H`` horizon steps, ``G`` grippers, ``P`` target points,
``T`` tets. Controls are gripper displacements per control step (m); positions are in m. Every kernel
reads and writes preallocated buffers only and takes no host decision, so one MPPI iteration can be
captured once as a CUDA graph and replayed. Kernel arguments are grouped as in ``sim/kernels.py``: ``# Model:``,
``# In:`` (scalars of the launch), ``# Data in:`` and ``# Data out:`` (written, and read too where updated).
"""

from __future__ import annotations

from enum import IntEnum

import warp as wp

from sim.points import embedded_point


class Stat(IntEnum):
    """Entries of the MPPI iteration's stats vector (``MPPI._stats``: (len(Stat),) float on the device)."""

    COST_MIN = 0  # lowest usable rollout cost
    COST_MEAN = 1  # mean cost of the usable rollouts
    TEMPERATURE = 2  # lambda of eq. (13) this iteration used
    ESS = 3  # effective sample size (sum w)^2 / sum w^2
    INVALID_ROLLOUTS = 4  # rollouts with a non-finite or sentinel cost
    COST_SAMPLE0 = 5  # cost of rollout 0 (the nominal sequence with zero_sample)
    FILTER_SCALE = 6  # the safety filter's scale of the applied step, in [0, 1]
    STRAIN_RATE_BOUND = 7  # L_s, 1/m: the measured bound on strain per metre of gripper travel


# the same indices as kernel constants
STAT_COST_MIN = wp.constant(int(Stat.COST_MIN))
STAT_COST_MEAN = wp.constant(int(Stat.COST_MEAN))
STAT_TEMPERATURE = wp.constant(int(Stat.TEMPERATURE))
STAT_ESS = wp.constant(int(Stat.ESS))
STAT_INVALID_ROLLOUTS = wp.constant(int(Stat.INVALID_ROLLOUTS))
STAT_COST_SAMPLE0 = wp.constant(int(Stat.COST_SAMPLE0))
STAT_FILTER_SCALE = wp.constant(int(Stat.FILTER_SCALE))
STAT_STRAIN_RATE_BOUND = wp.constant(int(Stat.STRAIN_RATE_BOUND))


@wp.func
def clamp_norm(v: wp.vec3, limit: float) -> wp.vec3:
    """v scaled down to length ``limit`` if longer (the rate limit, m per control step)."""
    n = wp.length(v)
    if n > limit:
        return v * (limit / n)
    return v


@wp.func
def clamp_box(p: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.vec3:
    return wp.vec3(wp.clamp(p[0], lo[0], hi[0]), wp.clamp(p[1], lo[1], hi[1]), wp.clamp(p[2], lo[2], hi[2]))


@wp.kernel
def sample_controls(
    # Model:
    workspace_lo: wp.vec3,
    workspace_hi: wp.vec3,
    axis_mask: wp.vec3,
    # In:
    seed: int,
    noise_std: float,
    noise_beta: float,
    rate_limit: float,
    zero_sample: int,
    hold_world: int,
    rate_weight: float,
    smooth_weight: float,
    # Data in:
    counter: wp.array(dtype=int),
    nominal: wp.array2d(dtype=wp.vec3),
    last_control: wp.array(dtype=wp.vec3),
    gripper_start: wp.array2d(dtype=wp.vec3),
    # Data out:
    eps: wp.array3d(dtype=wp.vec3),
    targets: wp.array3d(dtype=wp.vec3),
    cost: wp.array(dtype=float),
):
    """Sample one perturbed control sequence per (rollout m, gripper g) and clamp it to the bounds.

    Noise (eq. 11): n_t ~ N(0, sigma^2 I) per axis, time-correlated as an AR(1) process
    e_t = beta e_{t-1} + sqrt(1 - beta^2) n_t (beta = 0: i.i.d., the plain algorithm); rollout 0 has
    e = 0 when ``zero_sample`` (the nominal sequence itself is in the batch).
    Control v_t = u_t + e_t, masked to the allowed axes, clamped to |v_t| <= rate_limit, and the
    gripper path p_t = p_{t-1} + v_t clamped to the workspace box. The perturbation actually applied,
    eps_t = v_t - u_t, is stored for the update (eq. 14); the gripper targets p_t for the rollout.
    Control-rate cost: rate_weight |v_t|^2 + smooth_weight |v_t - v_{t-1}|^2 (v_{-1} the last applied).
    """
    m, g = wp.tid()
    horizon = nominal.shape[0]
    rng = wp.rand_init(seed, (counter[0] * eps.shape[0] + m) * eps.shape[2] + g)
    p = gripper_start[0, g]
    e = wp.vec3()
    v_prev = last_control[g]
    c = wp.float32(0.0)
    innov = wp.sqrt(wp.max(1.0 - noise_beta * noise_beta, 0.0))
    for t in range(horizon):
        n = wp.vec3(wp.randn(rng), wp.randn(rng), wp.randn(rng)) * noise_std
        if t == 0:
            e = n
        else:
            e = e * noise_beta + n * innov
        if zero_sample != 0 and m == 0:
            e = wp.vec3()
        u = nominal[t, g]
        v = wp.cw_mul(u + e, axis_mask)
        v = clamp_norm(v, rate_limit)
        if m == hold_world:
            v = wp.vec3()
        p_next = clamp_box(p + v, workspace_lo, workspace_hi)
        v = p_next - p
        eps[m, t, g] = v - u
        targets[t, m, g] = p_next
        dv = v - v_prev
        c += rate_weight * wp.dot(v, v) + smooth_weight * wp.dot(dv, dv)
        v_prev = v
        p = p_next
    wp.atomic_add(cost, m, c)


@wp.func
def safety_penalty(
    s: float, f: float, strain_soft: float, strain_limit: float, strain_weight: float, force_soft: float,
    force_limit: float, force_weight: float, hard_penalty: float,
) -> float:  # fmt: skip
    """Safety g(x) <= 0 (eq. 1f) as a penalty on one step's worst tet strain ``s`` and gripper force ``f`` (N):
    w_s (max(0, s - s_soft) / s_lim)^2 + w_f (max(0, f - f_soft) / f_lim)^2, plus ``hard_penalty`` (and the same
    quadratic growth) when s > s_lim or f > f_lim."""
    c = wp.float32(0.0)
    if s > strain_soft:
        r = (s - strain_soft) / strain_limit
        c += strain_weight * r * r
    if s > strain_limit:
        c += hard_penalty * (1.0 + (s - strain_limit) / strain_limit)
    if force_weight > 0.0:
        if f > force_soft:
            r = (f - force_soft) / force_limit
            c += force_weight * r * r
        if f > force_limit:
            c += hard_penalty * (1.0 + (f - force_limit) / force_limit)
    return c


@wp.kernel
def horizon_cost(
    # In:
    tracking_weight: float,
    terminal_weight: float,
    hold_world: int,
    safety: int,
    strain_soft: float,
    strain_limit: float,
    strain_weight: float,
    force_soft: float,
    force_limit: float,
    force_weight: float,
    hard_penalty: float,
    record: int,
    # Data in:
    goals: wp.array(dtype=wp.vec3),
    y_plant: wp.array(dtype=wp.vec3),
    y: wp.array3d(dtype=wp.vec3),
    step_strain: wp.array2d(dtype=float),
    step_force: wp.array2d(dtype=float),
    strain_bias: wp.array(dtype=float),
    plant_strain: wp.array(dtype=float),
    # Data out:
    peak_strain: wp.array(dtype=float),
    peak_force: wp.array(dtype=float),
    cost: wp.array(dtype=float),
    recorded_strain: wp.array(dtype=float),
):
    """Rollout m's state costs over the horizon, from what its steps recorded: the target points ``y`` (H, M, P)
    m and, with ``safety``, the worst strain and gripper force (H, M) of every step.

    Tracking (eq. 1a): J[m] += w_t |y_p - y*_p|^2 per step (+ ``terminal_weight`` at the last). Drift correction
    (``hold_world`` >= 0): y_p <- y_plant,p + (y_p[m] - y_p[hold]), i.e. the predictor supplies only the effect of
    the controls relative to holding still, and the plant's measured target positions the baseline. This removes
    the predictor's free drift (gravity sag of a mismatched, truncated-solve model, relaxation towards its own
    equilibrium) from every rollout alike.

    Safety (``safety_penalty``) per step on s = the predicted strain minus ``strain_bias[0]`` (the predictor's
    measured over-estimate, 0 when not corrected); with drift correction s <- s_plant + max(0, s[m] - s[hold]),
    the strain the controls add to the plant's, relative to holding still, and the force f likewise.
    ``peak_*`` track the horizon maxima. With ``record``, world 0's uncorrected first-step s is written to
    ``recorded_strain[0]``.
    """
    m = wp.tid()
    H = y.shape[0]
    c = wp.float32(0.0)
    for t in range(H):
        weight = tracking_weight
        if t == H - 1:
            weight += terminal_weight
        for p in range(y.shape[2]):
            yp = y[t, m, p]
            if hold_world >= 0:
                yp = y_plant[p] + (yp - y[t, hold_world, p])
            d = yp - goals[p]
            c += weight * wp.dot(d, d)
        if safety != 0:
            s = step_strain[t, m]
            f = step_force[t, m]
            if record != 0 and m == 0 and t == 0:
                recorded_strain[0] = s
            s = s - strain_bias[0]
            if hold_world >= 0:
                s = plant_strain[0] + wp.max(step_strain[t, m] - step_strain[t, hold_world], 0.0)
                f = plant_strain[1] + wp.max(step_force[t, m] - step_force[t, hold_world], 0.0)
            peak_strain[m] = wp.max(peak_strain[m], s)
            peak_force[m] = wp.max(peak_force[m], f)
            c += safety_penalty(s, f, strain_soft, strain_limit, strain_weight, force_soft, force_limit,
                                force_weight, hard_penalty)  # fmt: skip
    cost[m] = cost[m] + c


@wp.kernel
def world_peaks(
    # Data in:
    strain_now: wp.array2d(dtype=float),
    force_now: wp.array2d(dtype=wp.vec3),
    # Data out:
    strain_out: wp.array(dtype=float),
    force_out: wp.array(dtype=float),
):
    """Per world: the worst tet's max principal strain and the largest gripper force (N) of this step."""
    m = wp.tid()
    s = wp.float32(-1.0e30)
    for t in range(strain_now.shape[1]):
        s = wp.max(s, strain_now[m, t])
    f = wp.float32(0.0)
    for g in range(force_now.shape[1]):
        f = wp.max(f, wp.length(force_now[m, g]))
    strain_out[m] = s
    force_out[m] = f


@wp.kernel
def update_strain_bias(
    # In:
    rate: float,
    # Data in:
    plant_strain: wp.array2d(dtype=float),
    predicted: wp.array(dtype=float),
    counter: wp.array(dtype=int),
    # Data out:
    bias: wp.array(dtype=float),
):
    """Offset correction of the predictor's strain (one thread): b <- (1 - r) b + r (s_pred - s_plant), with
    s_pred world 0's (the nominal sequence's) predicted peak strain one step ahead, made at the previous
    iteration, and s_plant the plant's peak strain now. A truncated XPBD solve over-estimates local strain
    near moving grasps; b removes that systematic part so that the penalty acts on the plant's scale."""
    s = wp.float32(-1.0e30)
    for t in range(plant_strain.shape[1]):
        s = wp.max(s, plant_strain[0, t])
    if counter[0] > 0:
        bias[0] = (1.0 - rate) * bias[0] + rate * (predicted[0] - s)


@wp.kernel
def integrate_goal_offset(
    # Model:
    tets: wp.array2d(dtype=int),
    point_tet: wp.array(dtype=int),
    point_weights: wp.array(dtype=wp.vec4),
    # In:
    gain: float,
    radius: float,
    cap: float,
    # Data in:
    goals: wp.array(dtype=wp.vec3),
    x_plant: wp.array2d(dtype=wp.vec3),
    # Data out:
    offset: wp.array(dtype=wp.vec3),
    # Data out:
    goals_eff: wp.array(dtype=wp.vec3),
    y_plant: wp.array(dtype=wp.vec3),
):
    """Integral action against model-plant mismatch, one thread per target p.

    The predictor's equilibrium differs from the plant's (softer material, truncated solve), which leaves
    a steady offset. With e = y*_p - y_p(plant): o_p <- o_p + gain e once |e| < radius, |o_p| <= cap; the
    rollouts track y*_p + o_p. gain = 0 leaves the goals as they are. Also writes the plant's y_p.
    """
    p = wp.tid()
    y = embedded_point(tets, point_tet, point_weights, x_plant, 0, p)
    y_plant[p] = y
    e = goals[p] - y
    o = offset[p]
    if gain > 0.0 and wp.length(e) < radius:
        o = clamp_norm(o + e * gain, cap)
    offset[p] = o
    goals_eff[p] = goals[p] + o


@wp.kernel
def update_nominal(
    # In:
    rate_limit: float,
    # Data in:
    weights: wp.array(dtype=float),
    eps: wp.array3d(dtype=wp.vec3),
    # Data out:
    nominal: wp.array2d(dtype=wp.vec3),
):
    """u_t <- u_t + sum_m w_m eps_t^(m) (eq. 14), clamped to the rate limit; one thread per (t, g)."""
    t, g = wp.tid()
    du = wp.vec3()
    for m in range(weights.shape[0]):
        du += eps[m, t, g] * weights[m]
    nominal[t, g] = clamp_norm(nominal[t, g] + du, rate_limit)


@wp.kernel
def update_sensitivity(
    # In:
    min_step: float,
    memory: float,
    strain_drift0: float,
    force_drift0: float,
    # Data in:
    plant_peaks: wp.array(dtype=float),
    gripper_now: wp.array2d(dtype=wp.vec3),
    counter: wp.array(dtype=int),
    # Data out:
    sensitivity: wp.array(dtype=float),
    gripper_prev: wp.array(dtype=wp.vec3),
):
    """Online affine bound on how much the plant's peak strain and gripper force grow in one step (one thread).

    Model: s_next - s <= L_s d + c_s, with d = sqrt(sum_g |p_g - p_g,prev|^2) the grippers' actual displacement
    over the step (m; whatever moved them) and s the plant's measured peak strain (``plant_peaks`` = [s, f N]
    now; the previous values are kept here). Each iteration, with ds = s - s_prev:
    L_s <- max(memory L_s, max(0, ds) / d) from steps with d >= ``min_step`` (else L_s <- memory L_s), then
    c_s <- max(c0, memory c_s, ds - L_s d): the rate (1/m) is learnt from real moves, the additive part
    (the plant's own relaxation, the peak moving to another tet) from what the rate does not explain;
    c0 = ``strain_drift0`` is its floor. Force likewise (N/m, N). Upper envelopes that forget at ``memory``
    per iteration. ``sensitivity`` = [s_prev, f_prev, L_s, L_f, c_s, c_f]; nothing is learnt while ``counter``
    is 0 (the first iteration after a reset).
    """
    d2 = wp.float32(0.0)
    for g in range(gripper_prev.shape[0]):
        dp = gripper_now[0, g] - gripper_prev[g]
        d2 += wp.dot(dp, dp)
        gripper_prev[g] = gripper_now[0, g]
    d = wp.sqrt(d2)
    s = plant_peaks[0]
    f = plant_peaks[1]
    if counter[0] > 0:
        ds = s - sensitivity[0]
        df = f - sensitivity[1]
        ls = memory * sensitivity[2]
        lf = memory * sensitivity[3]
        if d >= min_step:
            ls = wp.max(ls, wp.max(ds, 0.0) / d)
            lf = wp.max(lf, wp.max(df, 0.0) / d)
        sensitivity[2] = ls
        sensitivity[3] = lf
        sensitivity[4] = wp.max(wp.max(strain_drift0, memory * sensitivity[4]), ds - ls * d)
        sensitivity[5] = wp.max(wp.max(force_drift0, memory * sensitivity[5]), df - lf * d)
    sensitivity[0] = s
    sensitivity[1] = f


@wp.func
def barrier_scale(gap: float, rate: float, sensitivity: float, drift: float, step: float) -> float:
    """Largest a in [0, 1] with sensitivity * a * step + drift <= rate * gap (0 if even holding still is not)."""
    room = rate * gap - drift
    if room < 0.0:
        return 0.0
    grow = sensitivity * step
    if grow <= room:
        return 1.0
    return room / grow


@wp.kernel
def safety_filter(
    # Model:
    workspace_lo: wp.vec3,
    workspace_hi: wp.vec3,
    # In:
    rate: float,
    strain_limit: float,
    force_limit: float,
    use_force: int,
    # Data in:
    plant_peaks: wp.array(dtype=float),
    sensitivity: wp.array(dtype=float),
    gripper_start: wp.array2d(dtype=wp.vec3),
    nominal: wp.array2d(dtype=wp.vec3),
    # Data out:
    scale: wp.array(dtype=float),
    stats: wp.array(dtype=float),
):
    """Safety filter on the applied control (one thread): a discrete-time barrier on the strain and force limits.

    With h = s_lim - s the plant's remaining strain margin and the step u_0 (all grippers, after the workspace
    clamp, length d in m), the step is scaled by the largest a in [0, 1] with L_s a d + c_s <= rate h, where
    s_next - s <= L_s d + c_s is the measured bound of ``update_sensitivity``. While the bound holds,
    h_next >= (1 - rate) h: the strain approaches s_lim - c_s / rate geometrically and holding still there
    (a = 0) stays under the limit; a rate above the bound has a factor 1 / rate of headroom. Force likewise
    (``use_force``). Writes a to ``scale[0]`` and to ``stats`` (``Stat.FILTER_SCALE``), and L_s
    (``Stat.STRAIN_RATE_BOUND``).
    """
    d2 = wp.float32(0.0)
    for g in range(nominal.shape[1]):
        p = gripper_start[0, g]
        u = clamp_box(p + nominal[0, g], workspace_lo, workspace_hi) - p
        d2 += wp.dot(u, u)
    d = wp.sqrt(d2)
    a = barrier_scale(strain_limit - plant_peaks[0], rate, sensitivity[2], sensitivity[4], d)
    if use_force != 0:
        a = wp.min(a, barrier_scale(force_limit - plant_peaks[1], rate, sensitivity[3], sensitivity[5], d))
    scale[0] = a
    stats[STAT_FILTER_SCALE] = a
    stats[STAT_STRAIN_RATE_BOUND] = sensitivity[2]


@wp.kernel
def command_and_shift(
    # Model:
    workspace_lo: wp.vec3,
    workspace_hi: wp.vec3,
    # In:
    fill_last: int,
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    scale: wp.array(dtype=float),
    # Data out:
    nominal: wp.array2d(dtype=wp.vec3),
    # Data out:
    command: wp.array(dtype=wp.vec3),
    last_control: wp.array(dtype=wp.vec3),
    counter: wp.array(dtype=int),
):
    """Apply u_0 (Nc = 1): command = clamp(p + u_0) to the workspace, the step scaled by ``scale[0]`` (the
    safety filter's a; 1: as planned); shift u_t <- u_{t+1} (warm start), the last entry kept (``fill_last``)
    or zeroed. Gripper 0's thread advances the sampling counter."""
    g = wp.tid()
    p = gripper_start[0, g]
    target = clamp_box(p + nominal[0, g], workspace_lo, workspace_hi)
    a = scale[0]
    if a < 1.0:
        target = p + (target - p) * a
    command[g] = target
    last_control[g] = target - p
    horizon = nominal.shape[0]
    for t in range(horizon - 1):
        nominal[t, g] = nominal[t + 1, g]
    if fill_last == 0:
        nominal[horizon - 1, g] = wp.vec3()
    if g == 0:
        counter[0] = counter[0] + 1

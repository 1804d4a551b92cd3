"""Vehicle model: Fiala tyre law, state derivative, RK4, the simulator's grip limit and low-speed blend, and
the JAX/NumPy/CasADi agreement."""

import math

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from jaxrace import backend, vehicle

P = vehicle.ego_params()


def random_states(n, rng):
    """States spanning the racing envelope and beyond (low speed, large slip, full steering, hard braking)."""
    x = np.zeros((n, 8))
    x[:, 0:2] = rng.uniform(-500, 500, (n, 2))
    x[:, 2] = rng.uniform(-math.pi, math.pi, n)
    x[:, 3] = rng.uniform(0.0, 40.0, n)
    x[:, 4] = rng.uniform(-5.0, 5.0, n)
    x[:, 5] = rng.uniform(-1.5, 1.5, n)
    x[:, 6] = rng.uniform(-0.4, 0.4, n)
    x[:, 7] = rng.uniform(-13.0, 5.0, n)
    u = np.stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-35, 35, n)], axis=-1)
    return x, u


def envelope_states(n, rng, p):
    """States inside the model's envelope: 0 <= vx <= v_max, |vy| <= 3 m/s, |r| <= 1 rad/s, |delta| <=
    steer_max, ax_min <= ax <= ax_max."""
    x = np.zeros((n, 8))
    x[:, 2] = rng.uniform(-math.pi, math.pi, n)
    x[:, 3] = rng.uniform(0.0, p.v_max, n)
    x[:, 4] = rng.uniform(-3.0, 3.0, n)
    x[:, 5] = rng.uniform(-1.0, 1.0, n)
    x[:, 6] = rng.uniform(-p.steer_max, p.steer_max, n)
    x[:, 7] = rng.uniform(p.ax_min, p.ax_max, n)
    return x


def straight_braking_grip(p):
    """Deceleration [m/s^2] at which both axles of a car braking in a straight line use all their grip:
    ``a = (mu_f Fz_f + mu_r Fz_r) / m`` with the loads of that deceleration, ``Fz_f = m (g lr + a h) / L``,
    ``Fz_r = m (g lf - a h) / L``, solved for ``a``."""
    g, L = vehicle.GRAVITY, p.wheelbase
    return g * (p.mu_f * p.lr + p.mu_r * p.lf) / (L + p.h_cg * (p.mu_r - p.mu_f))


# --- Fiala tyre --------------------------------------------------------------------------------------------


def test_fiala_slope_at_zero_slip_is_minus_cornering_stiffness():
    # The |tan a| tan a term is odd and O(a^2): a central difference sees it as C^2/(3 Fm) h, so h is tiny.
    h = 1e-10
    fy = vehicle.fiala_lateral_force(np.array([-h, h]), P.c_alpha_f, 9000.0)
    assert (fy[1] - fy[0]) / (2 * h) == pytest.approx(-P.c_alpha_f, rel=1e-6)


def test_fiala_saturates_beyond_sliding_angle_and_is_odd():
    fy_max = 8000.0
    a_sl = vehicle.sliding_angle(P.c_alpha_f, fy_max)
    alpha = np.linspace(a_sl, 1.2, 50)
    np.testing.assert_allclose(vehicle.fiala_lateral_force(alpha, P.c_alpha_f, fy_max), -fy_max, rtol=1e-12)
    alpha = np.linspace(-1.5, 1.5, 1001)
    fy = vehicle.fiala_lateral_force(alpha, P.c_alpha_f, fy_max)
    np.testing.assert_allclose(fy, -vehicle.fiala_lateral_force(-alpha, P.c_alpha_f, fy_max), atol=1e-9)
    # Continuous with zero slope where it meets saturation (C^1), monotone below it.
    below = vehicle.fiala_lateral_force(a_sl - 1e-7, P.c_alpha_f, fy_max)
    assert below == pytest.approx(-fy_max, rel=1e-9)
    inside = alpha[(alpha > 0) & (alpha < a_sl)]
    assert np.all(np.diff(vehicle.fiala_lateral_force(inside, P.c_alpha_f, fy_max)) < 0)


def test_lateral_force_never_exceeds_friction_circle():
    x, _ = random_states(20_000, np.random.default_rng(0))
    t = vehicle.tire_state(x, P)
    assert np.all(np.abs(t.fy_f) <= P.mu_f * t.fz_f * (1 + 1e-12))
    assert np.all(np.abs(t.fy_r) <= P.mu_r * t.fz_r * (1 + 1e-12))
    # Whenever Fx leaves the lateral floor of the derated curve, the combined force stays inside the circle
    # (utilisation <= 1); only in the regularised band |Fx| > sqrt(1 - floor^2) mu Fz may it exceed 1.
    util_f, util_r = vehicle.friction_utilization(x, P)
    band = math.sqrt(1 - P.fy_floor**2)
    inside_f = np.abs(t.fx_f) <= band * P.mu_f * t.fz_f
    inside_r = np.abs(t.fx_r) <= band * P.mu_r * t.fz_r
    assert inside_f.mean() > 0.5 and inside_r.mean() > 0.5
    assert np.all(util_f[inside_f] <= 1 + 1e-12)
    assert np.all(util_r[inside_r] <= 1 + 1e-12)


def test_axle_loads_and_force_split():
    x = np.zeros((3, 8))
    x[:, 3] = 20.0
    x[:, 7] = [0.0, 3.0, -8.0]
    t = vehicle.tire_state(x, P)
    L = P.lf + P.lr
    np.testing.assert_allclose(t.fz_f + t.fz_r, P.m * vehicle.GRAVITY, rtol=1e-12)
    assert t.fz_f[0] == pytest.approx(P.m * vehicle.GRAVITY * P.lr / L)
    assert t.fz_f[2] > t.fz_f[0] > t.fz_f[1]  # braking loads the front axle
    np.testing.assert_allclose(t.fx_f + t.fx_r, P.m * x[:, 7], rtol=1e-12)
    assert t.fx_f[1] == 0.0  # drive on the rear axle only
    assert t.fx_f[2] / t.fx_r[2] == pytest.approx(t.fz_f[2] / t.fz_r[2])  # braking by load


# --- State derivative -----------------------------------------------------------------------------------------


def test_straight_line_kinematics():
    x = np.array([1.0, 2.0, 0.3, 25.0, 0.0, 0.0, 0.0, 2.0])
    xd = vehicle.dynamics(x, np.array([0.05, -4.0]), P)
    np.testing.assert_allclose(
        xd, [25 * math.cos(0.3), 25 * math.sin(0.3), 0, 2.0, 0, 0, 0.05, -4.0], atol=1e-12
    )


def test_no_nan_at_standstill_and_for_extreme_inputs():
    rng = np.random.default_rng(1)
    x, u = random_states(2000, rng)
    x[:500, 3] = 0.0
    x[500:1000, 3:6] = 0.0
    x[1000:1100, 3] = -3.0  # rolling backwards
    x[1100:1200, 7] = -1e3
    x[1200:1300, 4] = 1e3
    u[1300:] *= 1e3
    for xs in (x, jnp.asarray(x, jnp.float32)):
        xd = vehicle.dynamics(xs, u, P)
        assert np.all(np.isfinite(np.asarray(xd)))
        assert np.all(np.isfinite(np.asarray(vehicle.rk4_step(xs, u, P, 0.1, 2))))


def test_gradients_are_finite_at_standstill_and_through_a_rollout():
    def rollout_cost(u_seq, x0):
        def body(x, u):
            x = vehicle.rk4_step(x, u, P, 0.1)
            return x, x

        _, xs = jax.lax.scan(body, x0, u_seq)
        return jnp.sum(xs[:, 1] ** 2) + jnp.sum(xs[:, 3])

    x0 = jnp.zeros(8)
    grad = jax.jit(jax.grad(rollout_cost))
    g = grad(jnp.ones((30, 2)) * 0.1, x0)
    assert jnp.all(jnp.isfinite(g))
    g = grad(jnp.ones((30, 2)) * 0.1, x0.at[3].set(30.0))
    assert jnp.all(jnp.isfinite(g)) and jnp.any(g != 0)
    jac = jax.jacfwd(lambda x: vehicle.dynamics(x, jnp.zeros(2), P))(jnp.zeros(8))
    assert jnp.all(jnp.isfinite(jac))


def test_batched_equals_unbatched():
    x, u = random_states(16, np.random.default_rng(2))
    x, u = jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)
    step = jax.jit(lambda a, b: vehicle.rk4_step(a, b, P, 0.1, 2))
    batched = step(x, u)
    vmapped = jax.vmap(step)(x, u)
    looped = jnp.stack([step(x[i], u[i]) for i in range(16)])
    np.testing.assert_allclose(batched, looped, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(vmapped, looped, rtol=1e-6, atol=1e-5)


def test_params_are_a_vmappable_pytree():
    params = jax.tree_util.tree_map(
        lambda a, b: jnp.stack([a, b]), vehicle.ego_params(), vehicle.opponent_params()
    )
    x = jnp.array([0, 0, 0, 25.0, 0, 0.2, 0.08, 0.0])
    out = jax.vmap(lambda p: vehicle.dynamics(x, jnp.zeros(2), p))(params)
    assert out.shape == (2, 8)
    np.testing.assert_allclose(
        out[1], vehicle.dynamics(x, jnp.zeros(2), vehicle.opponent_params()), rtol=1e-6
    )


def test_rk4_converges_at_fourth_order():
    x0 = np.array([0, 0, 0, 25.0, 0.3, 0.3, 0.08, -2.0])
    u = np.array([0.1, 5.0])
    ref = vehicle.rk4_step(x0, u, P, 0.5, 256)
    e1 = np.abs(vehicle.rk4_step(x0, u, P, 0.5, 8) - ref).max()
    e2 = np.abs(vehicle.rk4_step(x0, u, P, 0.5, 16) - ref).max()
    assert 10 < e1 / e2 < 24  # 2^4 = 16


# --- One source, three backends -------------------------------------------------------------------------------


def test_jax_numpy_and_casadi_agree_to_round_off():
    x, u = random_states(1000, np.random.default_rng(3))
    xs, us = ca.SX.sym("x", 8), ca.SX.sym("u", 2)
    f = ca.Function(
        "f",
        [xs, us],
        [vehicle.dynamics(xs, us, P), vehicle.rk4_step(xs, us, P, 0.1, 2), vehicle.plant_dynamics(xs, us, P)],
    )
    fmap = f.map(len(x))
    ca_out = [np.asarray(v).T for v in fmap(x.T, u.T)]
    np_out = [vehicle.dynamics(x, u, P), vehicle.rk4_step(x, u, P, 0.1, 2), vehicle.plant_dynamics(x, u, P)]
    with jax.enable_x64(True):
        xj, uj = jnp.asarray(x), jnp.asarray(u)
        assert xj.dtype == jnp.float64
        jx_out = [
            np.asarray(v)
            for v in (
                vehicle.dynamics(xj, uj, P),
                vehicle.rk4_step(xj, uj, P, 0.1, 2),
                vehicle.plant_dynamics(xj, uj, P),
            )
        ]
    for ref, ca_v, jx_v in zip(np_out, ca_out, jx_out):
        scale = np.abs(ref) + 1.0
        for other in (ca_v, jx_v):
            assert np.max(np.abs(other - ref) / scale) < 1e-9


def test_backend_dispatch():
    assert backend.of(1.0, np.zeros(2)) is backend.NUMPY
    assert backend.of(np.zeros(2), jnp.zeros(2)) is backend.JAX
    assert backend.of(jnp.zeros(2), ca.SX.sym("a")) is backend.CASADI
    with pytest.raises(ValueError, match="last axis of length 8"):
        vehicle.dynamics(np.zeros(7), np.zeros(2), P)


# --- Steady-state cornering -----------------------------------------------------------------------------------


def _steady_state(p, vx, radius):
    """Solve f(x, 0) = 0 for (vy, r, delta, ax) on a circle of ``radius`` at forward speed ``vx``."""
    r = vx / radius  # approximate; refined by the solve below through the exact path radius

    def residual(z):
        vy, r, delta, ax = z
        x = np.array([0, 0, 0, vx, vy, r, delta, ax])
        xd = vehicle.dynamics(x, np.zeros(2), p)
        speed = math.hypot(vx, vy)
        return [xd[3], xd[4], xd[5], speed / r - radius]

    return optimize.fsolve(residual, [0.0, r, p.wheelbase / radius, 0.0], xtol=1e-13)


def test_steady_state_cornering_matches_linear_understeer_gradient():
    # Small lateral acceleration (0.5 m/s^2): the Fiala curve is linear to within ~1e-3 there, and the
    # classical result is delta = L / R + K_us * a_y, K_us = m / L * (lr / C_f - lf / C_r).
    p = P.replace(h_cg=0.0)
    radius, vx = 200.0, 10.0
    vy, r, delta, ax = _steady_state(p, vx, radius)
    L = p.wheelbase
    k_us = p.m / L * (p.lr / p.c_alpha_f - p.lf / p.c_alpha_r)
    delta_linear = L / radius + k_us * vx**2 / radius
    assert delta == pytest.approx(delta_linear, rel=5e-3)
    assert k_us > 0  # Table I's car understeers
    # Rear slip-angle kinematics: vy = lr r + vx tan(alpha_r), alpha_r = -F_yr / C_r in the linear regime.
    fy_r = p.m * vx * r * p.lf / L
    assert vy == pytest.approx(p.lr * r - vx * fy_r / p.c_alpha_r, rel=5e-3)


def test_steady_state_lateral_acceleration_is_capped_by_friction():
    p = P.replace(h_cg=0.0)
    radius = 60.0
    a_cap = min(p.mu_f, p.mu_r) * vehicle.GRAVITY
    v_ok = math.sqrt(0.95 * a_cap * radius)
    vy, r, delta, ax = _steady_state(p, v_ok, radius)
    x = np.array([0, 0, 0, v_ok, vy, r, delta, ax])
    assert np.max(np.abs(vehicle.dynamics(x, np.zeros(2), p)[3:6])) < 1e-6
    uf, ur = vehicle.friction_utilization(x, p)
    assert 0.9 < max(uf, ur) <= 1.0


def test_plant_brakes_to_a_standstill_and_never_reverses():
    """Full braking held (the rate inputs at 0) stops the car at vx = 0 instead of driving it backwards; the
    NumPy plant (eval) and the JAX plant (training env) agree; the actuators saturate."""
    p = vehicle.ego_params()
    x = np.array([0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0, p.ax_min])
    xs = [x]
    for _ in range(20):
        x, _ = vehicle.plant_step(x, np.zeros(2), p, 0.1, 10, backend.NUMPY)
        xs.append(x)
    xs = np.array(xs)
    assert np.all(xs[:, 3] >= 0.0) and xs[-1, 3] == 0.0 and xs[-1, 7] == 0.0
    travelled = xs[-1, 0]
    # ax_min asks for more than the ego's grip: it stops at the grip's deceleration, in v^2 / 2a.
    assert -p.ax_min > straight_braking_grip(p)
    assert travelled == pytest.approx(3.0**2 / (2 * straight_braking_grip(p)), rel=0.02)
    assert np.all(np.diff(xs[:, 0]) >= 0.0)  # never backwards
    xj, uj = jax.jit(vehicle.plant_step, static_argnums=(2, 3, 4))(
        jnp.asarray(xs[0], jnp.float32), jnp.array([1.0, -100.0], jnp.float32), p, 0.1, 10
    )
    xn, un = vehicle.plant_step(xs[0], np.array([1.0, -100.0]), p, 0.1, 10, backend.NUMPY)
    np.testing.assert_allclose(np.asarray(uj), [p.steer_rate_max, -p.jerk_max], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(xj), xn, rtol=1e-4, atol=1e-4)
    assert abs(xn[6]) <= p.steer_max and p.ax_min <= xn[7] <= p.ax_max


# --- The simulator: grip limit, low-speed blend, stability ----------------------------------------------------


def test_plant_braking_saturates_at_the_grip():
    """At 30 m/s a braking command of -12 m/s^2 (beyond the ego's grip) decelerates the simulated ego at the
    grip of both axles with load transfer, the analytic ``straight_braking_grip``, and at most max(mu) g;
    the opponent's grip covers the command, so it gets all of it. The prediction model applies the whole
    command either way (the MPC plans inside its friction constraint)."""
    for p, grip_binds in ((vehicle.ego_params(), True), (vehicle.opponent_params(), False)):
        x = np.array([0.0, 0.0, 0.0, 30.0, 0.0, 0.0, 0.0, -12.0])
        x1, _ = vehicle.plant_step(x, np.zeros(2), p, 0.1, 10, backend.NUMPY)
        decel = (x[3] - x1[3]) / 0.1
        assert decel <= max(p.mu_f, p.mu_r) * vehicle.GRAVITY
        expected = straight_braking_grip(p) if grip_binds else 12.0
        assert decel == pytest.approx(expected, rel=1e-6)
        assert -vehicle.plant_dynamics(x, np.zeros(2), p)[3] == pytest.approx(expected, rel=1e-6)
        assert vehicle.dynamics(x, np.zeros(2), p)[3] == pytest.approx(-12.0, rel=1e-12)
        util = np.array(vehicle.friction_utilization(x, p, plant=True))
        if grip_binds:
            np.testing.assert_allclose(util, 1.0, atol=1e-9)  # both axles on the circle
            assert min(vehicle.friction_utilization(x, p)) > 1.1  # the prediction model's overdraw
        else:
            assert np.all(util < 1.0)


def test_plant_traction_saturates_on_the_driven_axle():
    """Drive goes to the rear axle only: on a low-grip rear (mu_r = 0.3) full throttle delivers
    ``a = mu_r Fz_r(a) / m``, ``Fz_r(a) = m (g lf + a h) / L``, i.e. ``a = mu_r g lf / (L - mu_r h)``, with the
    load transfer of the delivered acceleration (to the fixed point's tolerance), not of the command."""
    p = vehicle.ego_params(mu_r=0.3)
    x = np.array([0.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0, p.ax_max])
    a = p.mu_r * vehicle.GRAVITY * p.lf / (p.wheelbase - p.mu_r * p.h_cg)
    assert vehicle.plant_dynamics(x, np.zeros(2), p)[3] == pytest.approx(a, rel=1e-3)
    t = vehicle.plant_tire_state(x, p)
    assert t.fx_f == 0.0 and t.fx_r == pytest.approx(p.mu_r * t.fz_r, rel=1e-12)
    assert t.fz_r < vehicle.tire_state(x, p).fz_r  # less load transfer than the command's


def test_plant_friction_use_never_exceeds_one():
    """Over random states of the envelope (and far beyond it) the simulator's tyres never use more than their
    grip, while the prediction model overdraws where a braking command exceeds it."""
    rng = np.random.default_rng(4)
    for p in (vehicle.ego_params(), vehicle.opponent_params()):
        for x in (envelope_states(4000, rng, p), random_states(4000, rng)[0]):
            util = np.maximum(*vehicle.friction_utilization(x, p, plant=True))
            assert util.max() <= 1.0 + 1e-9
    x = envelope_states(4000, rng, P)
    assert np.sum(np.maximum(*vehicle.friction_utilization(x, P)) > 1.0 + 1e-9) > 100


def test_plant_equals_prediction_model_where_the_grip_limit_does_not_bind():
    """Above v_blend and with every axle's commanded force inside the prediction model's circle (where the
    MPC keeps its plan), the simulator's derivative is the prediction model's, to round-off."""
    x, u = random_states(4000, np.random.default_rng(6))
    t = vehicle.tire_state(x, P)
    band = math.sqrt(1 - P.fy_floor**2)
    inside = (
        (x[:, 3] >= P.v_blend)
        & (np.abs(t.fx_f) <= band * P.mu_f * t.fz_f)
        & (np.abs(t.fx_r) <= band * P.mu_r * t.fz_r)
    )
    assert inside.mean() > 0.5
    ref = vehicle.dynamics(x[inside], u[inside], P)
    got = vehicle.plant_dynamics(x[inside], u[inside], P)
    assert np.max(np.abs(got - ref) / (np.abs(ref) + 1.0)) < 1e-12


def test_parked_car_with_steering_stays_put():
    """A car at rest with its wheels turned (delta = 0.1) and no drive does not creep or yaw in 1 s, also while
    the wheel turns; the prediction model's guarded slip angles alone would push it sideways. A lateral or
    yaw velocity it carries at rest dies out."""
    for u in (np.zeros(2), np.array([P.steer_rate_max, 0.0])):
        x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0])
        for _ in range(10):
            x, _ = vehicle.plant_step(x, u, P, 0.1, 10, backend.NUMPY)
        assert math.hypot(x[0], x[1]) < 1e-3 and abs(x[2]) < 1e-4
        assert np.all(x[3:6] == 0.0)
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.0])
    for _ in range(10):
        x = vehicle.rk4_step(x, np.zeros(2), P, 0.1)
    assert math.hypot(x[0], x[1]) > 1e-3  # what the blend removes
    # A lateral and yaw velocity left at rest die out in tau_kin: the car yaws r0 tau_kin, then stands.
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.05, 0.1, 0.1, 0.0])
    for _ in range(10):
        x, _ = vehicle.plant_step(x, np.zeros(2), P, 0.1, 10, backend.NUMPY)
    assert x[2] == pytest.approx(0.1 * P.tau_kin, rel=0.05) and np.all(np.abs(x[3:6]) < 1e-12)


def test_plant_is_kinematic_below_v_low_and_continuous_across_the_blend():
    """Below v_low the simulator is the kinematic single-track model: a car driving off from rest with
    delta = 0.1 keeps ``r = vx tan(delta) / L`` and ``vy = lr r``. The blend weight runs 0 -> 1 over
    [v_low, v_blend] and the derivative is continuous at both ends and equal to the dynamic one above."""
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1, 0.8])
    for _ in range(10):
        x, _ = vehicle.plant_step(x, np.zeros(2), P, 0.1, 10, backend.NUMPY)
    assert x[3] == pytest.approx(0.8, rel=1e-9) and x[3] < P.v_low
    r_kin = x[3] * math.tan(0.1) / P.wheelbase
    assert x[5] == pytest.approx(r_kin, rel=1e-9) and x[4] == pytest.approx(P.lr * r_kin, rel=1e-9)
    w = vehicle.kinematic_blend_weight(
        np.array([0.0, P.v_low, 0.5 * (P.v_low + P.v_blend), P.v_blend, 30.0]), P
    )
    np.testing.assert_allclose(w, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-15)
    rng = np.random.default_rng(7)
    base = envelope_states(200, rng, P)
    u = np.stack([rng.uniform(-0.15, 0.15, 200), rng.uniform(-30, 30, 200)], axis=-1)
    eps = 1e-7
    for v in (P.v_low, P.v_blend):
        lo, hi = base.copy(), base.copy()
        lo[:, 3], hi[:, 3] = v - eps, v + eps
        jump = np.abs(vehicle.plant_dynamics(hi, u, P) - vehicle.plant_dynamics(lo, u, P))
        assert jump.max() < 1e-3  # O(eps) times the slope (the stiff lateral rows: ~1e3 per m/s)
    hi[:, 3] = P.v_blend
    t = vehicle.plant_tire_state(hi, P)
    np.testing.assert_array_equal(
        vehicle.plant_dynamics(hi, u, P)[:, 3],
        (t.fx_f + t.fx_r) / P.m - t.fy_f * np.sin(hi[:, 6]) / P.m + hi[:, 4] * hi[:, 5],
    )


def _sign_changes(a, tol=1e-12):
    d = np.diff(a)
    d = d[np.abs(d) > tol]
    return int(np.sum(np.sign(d[1:]) != np.sign(d[:-1])))


def test_integrators_are_stable_at_low_speed():
    """At low speed the lateral modes are stiff (about -281 1/s at v_low). The simulator at its 0.01 s step
    and rk4_step's default sub-steps at dt = 0.1 s follow a fine reference without oscillating, at 0.5, 2 and
    5 m/s; one RK4 step of 0.1 s does not (the defect the default avoids)."""
    speeds = np.array([0.5, 2.0, 5.0])
    x0 = np.zeros((3, 8))
    x0[:, 3], x0[:, 4], x0[:, 5], x0[:, 6] = speeds, 0.1 * speeds, 0.1, 0.05
    u = np.zeros((3, 2))

    def run(step, n):
        xs = [x0]
        for _ in range(n):
            xs.append(step(xs[-1]))
        return np.array(xs)  # (n + 1, 3, 8)

    plant = run(lambda x: vehicle.plant_step(x, u, P, 0.01, 1, backend.NUMPY)[0], 300)  # 3 s, every 0.01 s
    fine = run(lambda x: vehicle.plant_step(x, u, P, 0.1, 50, backend.NUMPY)[0], 30)  # every 0.1 s
    ref = run(lambda x: vehicle.rk4_step(x, u, P, 0.1, 200), 30)
    default = run(lambda x: vehicle.rk4_step(x, u, P, 0.1), 30)
    single = run(lambda x: vehicle.rk4_step(x, u, P, 0.1, 1), 30)
    for i in range(3):
        assert np.abs(plant[::10, i, 3:6] - fine[:, i, 3:6]).max() < 1e-4
        assert np.abs(default[:, i, 3:6] - ref[:, i, 3:6]).max() < 1e-5
        for xs in (plant, default):
            assert _sign_changes(xs[:, i, 4]) <= 1 and _sign_changes(xs[:, i, 5]) <= 1
        first, last = (np.abs(plant[k + 1, i, 3:6] - plant[k, i, 3:6]).max() for k in (0, -2))
        assert last < 1e-3 * first  # the transient decays, it does not grow
        assert np.abs(single[:, i, 3:6] - ref[:, i, 3:6]).max() > 1e-2
    assert _sign_changes(single[:, 2, 4]) > 10  # one step of 0.1 s oscillates at 5 m/s


def test_plant_jax_and_numpy_agree_to_round_off():
    """The simulator on JAX (jit, batched and vmapped; the training env) and on NumPy (eval) agree in float64,
    over states that brake beyond the grip, stand still and drive in the blend."""
    rng = np.random.default_rng(8)
    x = envelope_states(64, rng, P)
    x[:8, 3:6] = 0.0
    x[8:16, 3] = rng.uniform(0.0, P.v_blend, 8)
    x[16:24, 7] = P.ax_min
    u = np.stack([rng.uniform(-0.2, 0.2, 64), rng.uniform(-35, 35, 64)], axis=-1)
    xn, un = vehicle.plant_step(x, u, P, 0.1, 10, backend.NUMPY)
    with jax.enable_x64(True):
        step = jax.jit(lambda a, b: vehicle.plant_step(a, b, P, 0.1, 10))
        xj, uj = step(jnp.asarray(x), jnp.asarray(u))
        xv, _ = jax.vmap(step)(jnp.asarray(x), jnp.asarray(u))
        assert xj.dtype == jnp.float64
    for other in (np.asarray(xj), np.asarray(xv)):
        assert np.max(np.abs(other - xn) / (np.abs(xn) + 1.0)) < 1e-9
    np.testing.assert_array_equal(np.asarray(uj), un)

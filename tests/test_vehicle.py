"""Vehicle model: Fiala tyre law, state derivative, RK4 and the JAX/NumPy/CasADi agreement."""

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
    f = ca.Function("f", [xs, us], [vehicle.dynamics(xs, us, P), vehicle.rk4_step(xs, us, P, 0.1, 2)])
    fmap = f.map(len(x))
    ca_xd, ca_next = (np.asarray(v).T for v in fmap(x.T, u.T))
    np_xd = vehicle.dynamics(x, u, P)
    np_next = vehicle.rk4_step(x, u, P, 0.1, 2)
    with jax.enable_x64(True):
        jx_xd = np.asarray(vehicle.dynamics(jnp.asarray(x), jnp.asarray(u), P))
        jx_next = np.asarray(vehicle.rk4_step(jnp.asarray(x), jnp.asarray(u), P, 0.1, 2))
        assert jnp.asarray(x).dtype == jnp.float64
    scale = np.abs(np_xd) + 1.0
    for other in (ca_xd, jx_xd):
        assert np.max(np.abs(other - np_xd) / scale) < 1e-9
    scale = np.abs(np_next) + 1.0
    for other in (ca_next, jx_next):
        assert np.max(np.abs(other - np_next) / scale) < 1e-9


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
    assert travelled == pytest.approx(3.0**2 / (2 * -p.ax_min), rel=0.1)  # v^2 / 2a
    assert np.all(np.diff(xs[:, 0]) >= 0.0)  # never backwards
    xj, uj = jax.jit(vehicle.plant_step, static_argnums=(2, 3, 4))(
        jnp.asarray(xs[0], jnp.float32), jnp.array([1.0, -100.0], jnp.float32), p, 0.1, 10
    )
    xn, un = vehicle.plant_step(xs[0], np.array([1.0, -100.0]), p, 0.1, 10, backend.NUMPY)
    np.testing.assert_allclose(np.asarray(uj), [p.steer_rate_max, -p.jerk_max], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(xj), xn, rtol=1e-4, atol=1e-4)
    assert abs(xn[6]) <= p.steer_max and p.ax_min <= xn[7] <= p.ax_max

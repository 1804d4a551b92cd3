"""iLQR (jaxrace.solvers.ilqr): its penalty, its invariants and closed-loop behaviour.

Every test compares against a reference with a tolerance: the quadratic penalty written out, the merit of
the returned plan, the bounds of the problem, the friction-limited speed sqrt(mu g R).
All solves share one compiled real-time configuration (3 iterations); a cold start is that solver called
repeatedly. The training configuration (SQP), batched and unbatched, is tests/test_solvers_sqp.py's; the problem both solve,
tests/test_solvers_core.py's.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc, solvers, vehicle
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()
SOLVER = solvers.core.realtime_config()
N = CFG.horizon
HALF_WIDTH = 6.0
R_CIRCLE = 80.0
COLD_CALLS = 8  # solver calls (3 iterations each) for a cold start, re-projecting the frames in between
plant = jax.jit(vehicle.rk4_step, static_argnums=(3, 4))


def straight_track():
    return track_lib.from_curvature(jnp.zeros(3001), 1.0, HALF_WIDTH, HALF_WIDTH, name="straight")


def circle_track():
    th = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    w = np.full(th.shape, HALF_WIDTH)
    return track_lib.from_centerline(R_CIRCLE * np.cos(th), R_CIRCLE * np.sin(th), w, w, closed=True)


@jax.jit
def make_params(track, x0, u_prev, X_guess, s_guess, ref):
    """The problem as the env poses it: frames and the terminal speed limit from mpc.problem_frames."""
    lin, v_term = mpc.problem_frames(track, X_guess, s_guess, VP, CFG)
    other = jnp.zeros((N + 1, mpc.OTHER_DIM), jnp.float32)
    return mpc.MPCParams(x0=x0, u_prev=u_prev, lin=lin, other=other, ref=ref, v_term=v_term)


NO_REF = jnp.zeros((CFG.num_refs, mpc.REF_DIM), jnp.float32)


def state(x, y, psi, v):
    return jnp.array([x, y, psi, v, 0.0, 0.0, 0.0, 0.0], jnp.float32)


def cold_start(track, x0, ref=NO_REF):
    """Zero inputs, then COLD_CALLS solver calls, each with frames re-projected from the last plan."""
    U = jnp.zeros((N, 2), jnp.float32)
    X = solvers.core.rollout(x0, U, VP, CFG)
    s0, _ = track_lib.cartesian_to_frenet(track, x0[0], x0[1], None, None)
    s_guess = s0 + jnp.arange(N + 1) * CFG.dt * x0[3]
    sols = []
    for _ in range(COLD_CALLS):
        p = make_params(track, x0, jnp.zeros(2, jnp.float32), X, s_guess, ref)
        sol = solvers.solve_jit(p, U, VP, CFG, SOLVER)
        U, X, s_guess = sol.U, sol.X, p.lin[:, 4]
        sols.append(sol)
    return p, sols


def closed_loop(track, x0, steps):
    """Receding horizon: apply U[0] through the RK4 plant, warm start by mpc.shift."""
    p, sols = cold_start(track, x0)
    sol = sols[-1]
    xs, sol_log, param_log = [], [], []
    x, u_applied = x0, jnp.zeros(2, jnp.float32)
    for t in range(steps):
        if t > 0:
            X_guess, s_guess = mpc.shift(sol.X), mpc.shift(p.lin[:, 4])
            p = make_params(track, x, u_applied, X_guess, s_guess, NO_REF)
            sol = solvers.solve_jit(p, mpc.shift(sol.U), VP, CFG, SOLVER)
        u_applied = sol.U[0]
        x = plant(x, u_applied, VP, CFG.dt, CFG.substeps)
        xs.append(x)
        sol_log.append(sol)
        param_log.append(p)
    return jnp.stack(xs), sol_log, param_log


@pytest.fixture(scope="module")
def circle_run():
    track = circle_track()
    xs, sols, params = closed_loop(track, state(R_CIRCLE, 0.0, math.pi / 2, 20.0), 60)
    return track, xs, sols, params


@pytest.fixture(scope="module")
def straight_run():
    track = straight_track()
    xs, sols, params = closed_loop(track, state(10.0, 0.0, 0.0, 20.0), 60)
    return track, xs, sols, params


# --- solver invariants ------------------------------------------------------------------------------------


def test_cold_start_lowers_merit_monotonically_and_respects_input_bounds():
    _, sols = cold_start(circle_track(), state(R_CIRCLE, 0.0, math.pi / 2, 20.0))
    history = np.concatenate([np.asarray(s.merit_history) for s in sols])
    merits = [float(s.cost + s.penalty) for s in sols]
    for s in sols:
        h = np.asarray(s.merit_history)
        assert np.all(np.diff(h) <= 0.0), h
        assert float(h[-1]) == pytest.approx(float(s.cost + s.penalty), rel=1e-6)
    assert merits[-1] < history[0] - 10.0  # progress gained from a zero-input start
    for s in sols:
        U, X = np.asarray(s.U), np.asarray(s.X)
        assert np.all(np.abs(U[:, 0]) <= VP.steer_rate_max) and np.all(np.abs(U[:, 1]) <= VP.jerk_max)
        # The integrator states are kept in bounds exactly by the input projection.
        assert np.all(np.abs(X[:, 6]) <= VP.steer_max + 1e-6)
        assert np.all((X[:, 7] >= VP.ax_min - 1e-5) & (X[:, 7] <= VP.ax_max + 1e-5))
        assert bool(s.finite)


def test_non_finite_inputs_are_contained():
    track = straight_track()
    x0 = state(10.0, 0.0, 0.0, 20.0)
    X = solvers.core.rollout(x0, jnp.zeros((N, 2)), VP, CFG)
    p = make_params(track, x0, jnp.zeros(2), X, 10.0 + 2.0 * jnp.arange(N + 1), NO_REF)
    U_bad = jnp.zeros((N, 2)).at[3, 0].set(jnp.nan).at[7, 1].set(jnp.inf)
    sol = solvers.solve_jit(p, U_bad, VP, CFG, SOLVER)
    assert bool(sol.finite) and np.all(np.isfinite(sol.U))
    sol = solvers.solve_jit(p.replace(x0=x0.at[4].set(jnp.nan)), jnp.zeros((N, 2)), VP, CFG, SOLVER)
    assert not bool(sol.finite)
    assert np.all(np.isfinite(sol.U)) and np.all(
        np.abs(np.asarray(sol.U)) <= [VP.steer_rate_max, VP.jerk_max]
    )


def test_compiles_once_for_different_params(straight_run):
    track, xs, sols, params = straight_run
    solvers.solve_jit(params[0], sols[0].U, VP, CFG, SOLVER)
    size = solvers.solve_jit._cache_size()
    for p, s in zip(params[1:4], sols[1:4]):
        p2 = p.replace(x0=p.x0 + 0.1, ref=p.ref.at[:, 4].set(1.0))
        solvers.solve_jit(p2, s.U, vehicle.ego_params(mu_f=1.2), CFG, SOLVER)
    assert solvers.solve_jit._cache_size() == size


def test_cost_and_penalty_are_the_merit_of_the_returned_plan(straight_run):
    """``cost, penalty`` are :func:`jaxrace.solvers.merit_terms` of the plan (the iLQR's quadratic penalty
    without multipliers)."""
    _, _, sols, params = straight_run
    scale = solvers.core.input_scale(VP)
    merit = jax.jit(lambda X, V, p: solvers.merit_terms(X, V, p, VP, CFG, SOLVER))
    for i in (0, 10, 30):
        s = sols[i]
        J, P = merit(s.X, s.U / scale, params[i])
        assert float(J) == pytest.approx(float(s.cost), rel=1e-5, abs=1e-3)
        assert float(P) == pytest.approx(float(s.penalty), rel=1e-4, abs=1e-3)


# --- closed loop -------------------------------------------------------------------------------------------


def test_straight_accelerates_to_v_max_inside_the_tube(straight_run):
    track, xs, sols, _ = straight_run
    fr = track_lib.frenet_state(track, xs)
    v = np.asarray(xs[:, 3])
    assert v[-1] > 0.97 * VP.v_max and np.all(v <= VP.v_max * 1.01)
    assert np.all(np.abs(np.asarray(fr["d"])) + 0.5 * VP.width <= HALF_WIDTH)
    assert all(bool(s.finite) for s in sols)


def test_circle_runs_at_the_friction_limited_speed(circle_run):
    track, xs, sols, _ = circle_run
    fr = track_lib.frenet_state(track, xs)
    v_limit = math.sqrt(min(VP.mu_f, VP.mu_r) * vehicle.GRAVITY * R_CIRCLE)  # 28.4 m/s
    speed = np.hypot(np.asarray(xs[:, 3]), np.asarray(xs[:, 4]))
    v_steady = speed[-20:].mean()
    # Near v_limit: the car moves towards the inner edge, which maximises progress; the terminal speed limit
    # (J_term, terminal_grip 0.85 of mu_f g) keeps the horizon's end a little below it.
    assert abs(v_steady / v_limit - 1.0) < 0.10, (v_steady, v_limit)
    assert np.all(np.abs(np.asarray(fr["d"])) + 0.5 * VP.width <= HALF_WIDTH)
    util_f, util_r = vehicle.friction_utilization(xs, VP)
    assert float(jnp.max(util_f)) <= 1.0 + 1e-3 and float(jnp.max(util_r)) <= 1.0 + 1e-3
    assert float(jnp.max(util_f)) > 0.9  # the limit is really used
    assert max(float(s.max_violation) for s in sols) < 0.05
    assert all(bool(s.finite) for s in sols)


def test_reference_points_pull_the_car_sideways():
    track = straight_track()
    x0 = state(10.0, 0.0, 0.0, 25.0)
    d_ref = 3.0
    s_ref = 10.0 + 25.0 * CFG.dt * jnp.asarray(CFG.ref_nodes, jnp.float32)
    px, py = track_lib.frenet_to_cartesian(track, s_ref, jnp.full(s_ref.shape, d_ref))
    ref = jnp.stack([px, py, jnp.zeros_like(px), jnp.ones_like(px), jnp.ones_like(px)], axis=-1)
    # Active references with lambda_ref > 0 versus the same problem with them switched off (= lambda_ref 0).
    _, with_ref = cold_start(track, x0, ref)
    _, without = cold_start(track, x0, ref.at[:, 4].set(0.0))
    nodes = np.asarray(CFG.ref_nodes)
    y_with = np.asarray(with_ref[-1].X[nodes, 1])
    y_without = np.asarray(without[-1].X[nodes, 1])
    assert np.all(np.abs(y_without) < 0.3)
    assert np.all(np.abs(y_with - d_ref) < 0.5 * np.abs(y_without - d_ref)), (y_with, y_without)


@pytest.mark.slow  # ~80 s on 2 cores; the augmented Lagrangian is the iLQR's, not the training MPC's
def test_multipliers_drive_a_violated_constraint_towards_zero_where_the_penalty_alone_does_not():
    """Augmented Lagrangian (SolverConfig.multipliers): the same problem solved repeatedly, multipliers
    carried from call to call. A weak penalty alone settles at a violating plan; the multipliers grow on the
    violated rows and bring the violation down. With lam = 0 the first call is the penalty solve."""
    track = circle_track()
    v0 = 26.0  # below sqrt(mu g R) = 28.4 m/s: progress pulls the plan past the friction limit
    x0 = jnp.array(
        [R_CIRCLE, 0.0, 0.5 * np.pi, v0, 0.0, v0 / R_CIRCLE, math.atan(VP.wheelbase / R_CIRCLE), 0.0]
    )
    x0 = x0.astype(jnp.float32)
    s_guess = jnp.arange(N + 1) * CFG.dt * v0
    X_guess = jax.vmap(
        lambda s: jnp.concatenate([jnp.stack(track_lib.frenet_to_cartesian(track, s, 0.0)), x0[2:]])
    )(s_guess)
    params = make_params(track, x0, jnp.zeros(2, jnp.float32), X_guess, s_guess, NO_REF)
    weak = solvers.core.SolverConfig(w_penalty=10.0)
    al = solvers.core.SolverConfig(w_penalty=10.0, multipliers=True)
    solve_weak = jax.jit(lambda U: solvers.solve(params, U, VP, CFG, weak))
    solve_al = jax.jit(lambda U, lam: solvers.solve(params, U, VP, CFG, al, lam))
    U_w = U_a = jnp.zeros((N, 2), jnp.float32)
    lam = jnp.zeros((N, solvers.core.NUM_CONSTRAINTS), jnp.float32)
    for i in range(16):
        sw, sa = solve_weak(U_w), solve_al(U_a, lam)
        if i == 0:
            m_a, m_w = float(sa.cost + sa.penalty), float(sw.cost + sw.penalty)
            assert abs(m_a - m_w) <= 1e-3 * (1.0 + abs(m_w)), (m_a, m_w)  # equal up to float32 rounding
        U_w, U_a, lam = sw.U, sa.U, sa.multipliers
        assert bool(sw.finite) and bool(sa.finite)
    lam = np.asarray(lam)
    assert np.all(lam >= 0.0) and np.all(lam <= al.lam_max) and lam.max() > 0.0
    assert float(sw.max_violation) > 0.05, float(sw.max_violation)  # the weak penalty leaves a real violation
    # (measured: 0.081 rad of slip-angle violation against 0.021 with the multipliers)
    assert float(sa.max_violation) < 0.5 * float(sw.max_violation), (
        float(sa.max_violation),
        float(sw.max_violation),
    )
    assert np.all(np.asarray(solve_weak(U_w).multipliers) == 0.0)  # off: zeros


def test_friction_weight_scales_only_the_friction_rows_of_the_penalty():
    x = state(0.0, 0.0, 0.0, 30.0).at[4].set(6.0)  # a sideslip: slip-angle rows violated
    lin = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5], jnp.float32)  # edges 0.5 m away: edge rows violated
    g = solvers.core.constraint_values(x, lin, VP, CFG)
    assert (
        float(jnp.max(g[: solvers.core.NUM_FRICTION])) > 0
        and float(jnp.max(g[solvers.core.NUM_FRICTION :])) > 0
    )
    p1 = solvers.ilqr.constraint_penalty(x, lin, VP, CFG, solvers.core.SolverConfig())
    p10 = solvers.ilqr.constraint_penalty(x, lin, VP, CFG, solvers.core.SolverConfig(friction_weight=10.0))
    viol = np.maximum(np.asarray(g), 0.0)
    fric, rest = (
        np.sum(viol[: solvers.core.NUM_FRICTION] ** 2),
        np.sum(viol[solvers.core.NUM_FRICTION :] ** 2),
    )
    w = solvers.core.SolverConfig().w_penalty
    np.testing.assert_allclose(float(p1), w * (fric + rest), rtol=1e-5)
    np.testing.assert_allclose(float(p10), w * (100.0 * fric + rest), rtol=1e-5)

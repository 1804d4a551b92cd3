"""The problem both JAX solvers see (jaxrace.solvers.core): its objective and its prediction model's Jacobians.

References: mpc.total_cost (the problem's one definition), central differences of vehicle.rk4_step.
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
N = CFG.horizon
R_CIRCLE = 80.0


def circle_track():
    th = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    w = np.full(th.shape, 6.0)
    return track_lib.from_centerline(R_CIRCLE * np.cos(th), R_CIRCLE * np.sin(th), w, w, closed=True)


def state(x, y, psi, v):
    return jnp.array([x, y, psi, v, 0.0, 0.0, 0.0, 0.0], jnp.float32)


# --- the problem ------------------------------------------------------------------------------------------


def test_merit_equals_total_cost_with_every_term_active():
    cfg = mpc.ego_config(avoid_nodes=12)
    track = circle_track()
    rng = np.random.default_rng(0)
    x0 = state(R_CIRCLE - 1.0, 2.0, math.pi / 2, 24.0)
    U = jnp.asarray(rng.uniform(-1, 1, (N, 2)) * [0.15, 30.0], jnp.float32)
    X = solvers.core.rollout(x0, U, VP, cfg)
    lin = mpc.track_frames(track, X, jnp.linspace(0.0, 70.0, N + 1))
    # The other car sits on the plan (avoidance active at early and late nodes; only <= 12 count).
    other = jnp.concatenate([X[:, :3] + jnp.array([1.0, 0.5, 0.0]), jnp.ones((N + 1, 1))], axis=1)
    ref = jnp.stack([jnp.array([X[k, 0] + 2.0, X[k, 1] - 1.0, 1.0, 1.0, 1.0]) for k in cfg.ref_nodes])
    # v_term below the terminal speed: the terminal speed penalty J_term is active too.
    v_term = jnp.asarray(float(X[N, 3]) - 3.0, jnp.float32)
    p = mpc.MPCParams(x0=x0, u_prev=jnp.array([0.05, -3.0]), lin=lin, other=other, ref=ref, v_term=v_term)
    V = U / solvers.core.input_scale(VP)
    J = jax.jit(solvers.core.objective, static_argnums=(4,))(X, V, p, VP, cfg)
    expected = jax.jit(mpc.total_cost, static_argnums=(4,))(X, U, p, VP, cfg)
    assert float(J) == pytest.approx(float(expected), rel=1e-5, abs=1e-3)
    # ... and the avoidance, reference and terminal terms really contributed.
    p_off = p.replace(other=other.at[:, 3].set(0.0), ref=ref.at[:, 4].set(0.0), v_term=None)
    assert (
        abs(float(expected) - float(jax.jit(mpc.total_cost, static_argnums=(4,))(X, U, p_off, VP, cfg))) > 1.0
    )
    # Each method's merit adds its constraint price to this J.
    for solver in (solvers.core.realtime_config(), solvers.core.training_config()):
        J_m, P = jax.jit(solvers.merit_terms, static_argnums=(4, 5))(X, V, p, VP, cfg, solver)
        assert float(J_m) == pytest.approx(float(J), rel=1e-6) and float(P) >= 0.0


def test_lambda_ref_is_a_runtime_value_of_the_solve():
    """``MPCParams.lambda_ref`` overrides ``MPCConfig.lambda_ref`` in the objective, the solvers and
    ``mpc.total_cost`` alike: one compiled solver serves any J_ref weight."""
    track = circle_track()
    x0 = state(R_CIRCLE, 0.0, math.pi / 2, 20.0)
    U = jnp.zeros((N, 2), jnp.float32)
    X = solvers.core.rollout(x0, U, VP, CFG)
    lin = mpc.track_frames(track, X, jnp.linspace(0.0, 60.0, N + 1))
    other = jnp.zeros((N + 1, 4))
    ref = jnp.stack([jnp.array([X[k, 0] - 3.0, X[k, 1] + 1.0, 1.0, 1.0, 1.0]) for k in CFG.ref_nodes])
    p = mpc.MPCParams(x0=x0, u_prev=jnp.zeros(2), lin=lin, other=other, ref=ref)
    V = U / solvers.core.input_scale(VP)
    obj = jax.jit(solvers.core.objective, static_argnums=(4,))
    half = mpc.ego_config(lambda_ref=0.5)
    for lam, cfg in ((0.0, CFG), (2.0, half)):
        want = obj(X, V, p, VP, mpc.ego_config(lambda_ref=lam))
        got = obj(X, V, p.replace(lambda_ref=jnp.asarray(lam, jnp.float32)), VP, cfg)
        assert float(got) == pytest.approx(float(want), rel=1e-6)
        total = mpc.total_cost(X, U, p.replace(lambda_ref=jnp.asarray(lam)), VP, cfg)
        assert float(total) == pytest.approx(float(want), rel=1e-5)
    # The SQP's and iLQR's local model (gradients and Hessians of the costs) takes the same weight.
    solver = solvers.core.training_config()
    scale = solvers.core.input_scale(VP)
    model = jax.jit(solvers.core.local_model, static_argnums=(4, 5, 6))
    a = model(X, V, p.replace(lambda_ref=jnp.asarray(0.25, jnp.float32)), scale, VP, CFG, solver)
    b = model(X, V, p, scale, VP, mpc.ego_config(lambda_ref=0.25), solver)
    for name in ("gs", "hs", "gN", "hN"):
        np.testing.assert_allclose(
            np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), rtol=1e-5, atol=1e-5
        )


def test_rk4_jacobian_matches_finite_differences_of_rk4_step():
    """Chain-rule Jacobian (float32 JAX) against central differences of vehicle.rk4_step in float64 NumPy."""
    rng = np.random.default_rng(1)
    jac = jax.jit(lambda x, u: solvers.core.rk4_jacobian(x, u, VP, CFG))
    stages = jax.jit(lambda x, u: solvers.core.rk4_stages(x, u, VP, CFG)[0])
    h = 1e-6
    for _ in range(4):
        x = np.array([0.0, 0.0, 0.3, rng.uniform(5, 35), rng.uniform(-1, 1), rng.uniform(-0.4, 0.4),
                      rng.uniform(-0.1, 0.1), rng.uniform(-8, 3)])  # fmt: skip
        u = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-30, 30)])
        w = np.concatenate([x, u])

        def step(w):
            return vehicle.rk4_step(w[:8], w[8:], VP, CFG.dt, CFG.substeps)

        fd = np.stack([(step(w + h * e) - step(w - h * e)) / (2 * h) for e in np.eye(10)], axis=1)
        A, B = jac(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32))
        np.testing.assert_allclose(np.concatenate([A, B], axis=1), fd, rtol=2e-3, atol=2e-4)
        # The stage-point integrator is vehicle.rk4_step.
        np.testing.assert_allclose(stages(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)),
                                   step(w), rtol=1e-5, atol=1e-4)  # fmt: skip


def test_filter_acceptance_never_trades_feasibility_for_merit():
    """``acceptance="filter"``: a candidate that lowers the merit by raising the violation above
    ``max(theta, filter_tol)`` is refused where ``"merit"`` takes it; a restoration step is taken when no
    candidate lowers the merit within the filter; a non-finite candidate never wins."""
    f = solvers.core.SolverConfig(method="sqp", acceptance="filter", filter_tol=0.01)
    X = jnp.zeros((3, 4, 8))
    V = jnp.zeros((3, 3, 2))
    # The iterate: J = 10, P = 0, theta = 0. Candidate 0 trades: merit 8 at theta 0.5; candidate 1 merit 9.5,
    # theta 0.005 (inside the tolerance); candidate 2 no better than the iterate.
    Jc, Pc, Tc = jnp.array([3.0, 9.0, 10.0]), jnp.array([5.0, 0.5, 0.5]), jnp.array([0.5, 0.005, 0.0])
    best, ok = solvers.core.choose(X, V, Jc, Pc, 10.0, 0.0)
    assert (int(best), bool(ok)) == (0, True)
    best, ok = solvers.core.filter_choose(X, V, Jc, Pc, Tc, 10.0, 0.0, 0.0, f)
    assert (int(best), bool(ok)) == (1, True)
    # Infeasible iterate (theta 2): nothing lowers the merit, candidate 2 restores (theta 1.5 < 0.9 * 2).
    Jc, Pc, Tc = jnp.array([30.0, 31.0, 32.0]), jnp.array([5.0, 4.0, 3.0]), jnp.array([2.5, 1.9, 1.5])
    best, ok = solvers.core.filter_choose(X, V, Jc, Pc, Tc, 10.0, 20.0, 2.0, f)
    assert (int(best), bool(ok)) == (2, True)
    # Neither lowers the merit nor restores by a tenth: the iterate stays.
    Tc = jnp.array([2.5, 1.9, 1.85])
    assert not bool(solvers.core.filter_choose(X, V, Jc, Pc, Tc, 10.0, 20.0, 2.0, f)[1])
    # A non-finite candidate is never taken, however low its merit.
    Xn = X.at[0, 1, 0].set(jnp.nan)
    Jc, Pc, Tc = jnp.array([1.0, 9.0, 10.0]), jnp.zeros(3), jnp.zeros(3)
    assert int(solvers.core.filter_choose(Xn, V, Jc, Pc, Tc, 10.0, 0.0, 0.0, f)[0]) == 1
    with pytest.raises(ValueError, match="acceptance"):
        solvers.core.SolverConfig(method="sqp", acceptance="armijo")
    with pytest.raises(ValueError, match="needs method='sqp'"):
        solvers.core.SolverConfig(method="ilqr", acceptance="filter")

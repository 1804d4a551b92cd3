"""SQP real-time iteration (jaxrace.solvers.sqp): its convexification, its condensed model, its QP solver and the
closed loop it drives.

References: numpy's eigendecomposition, finite differences of the RK4 rollout, jax.grad of the objective, a
slack formulation of the QP solved by qpOASES (CasADi), the friction-limited speed sqrt(mu g R).
"""

import dataclasses
import math

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import duel, mpc, solvers, vehicle
from jaxrace import env as env_lib
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()
SOLVER = solvers.core.training_config()
N = CFG.horizon
HALF_WIDTH = 6.0
R_CIRCLE = 80.0
plant = jax.jit(vehicle.rk4_step, static_argnums=(3, 4))


def circle_track():
    th = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)
    w = np.full(th.shape, HALF_WIDTH)
    return track_lib.from_centerline(R_CIRCLE * np.cos(th), R_CIRCLE * np.sin(th), w, w, closed=True)


@jax.jit
def make_params(track, x0, u_prev, X_guess, s_guess):
    lin, v_term = mpc.problem_frames(track, X_guess, s_guess, VP, CFG)
    other = jnp.zeros((N + 1, mpc.OTHER_DIM), jnp.float32)
    ref = jnp.zeros((CFG.num_refs, mpc.REF_DIM), jnp.float32)
    return mpc.MPCParams(x0=x0, u_prev=u_prev, lin=lin, other=other, ref=ref, v_term=v_term)


def circle_state(v):
    return jnp.array(
        [R_CIRCLE, 0.0, math.pi / 2, v, 0.0, v / R_CIRCLE, math.atan(VP.wheelbase / R_CIRCLE), 0.0]
    )


@pytest.fixture(scope="module")
def circle_loop():
    """120 control steps on the circle from 20 m/s, warm-started as the env does (plan, frames and duals
    shifted), the first solve from the neutral guess of :func:`jaxrace.duel.initial_guess`."""
    track = circle_track()
    x = circle_state(20.0)
    U, X, s_guess = duel.initial_guess(track, x, track_lib.frenet_state(track, x), N, CFG.dt)
    lam = jnp.zeros((N, solvers.core.num_multipliers(SOLVER)), jnp.float32)
    u_prev = jnp.zeros(2, jnp.float32)
    xs, sols, params = [], [], []
    for _ in range(120):
        p = make_params(track, x, u_prev, X, s_guess)
        sol = solvers.solve_jit(p, U, VP, CFG, SOLVER, lam)
        u_prev = sol.U[0]
        x = plant(x, u_prev, VP, CFG.dt, CFG.substeps)
        U, X, s_guess, lam = (
            mpc.shift(sol.U),
            mpc.shift(sol.X),
            mpc.shift(p.lin[:, 4]),
            env_lib.next_multipliers(sol),
        )
        xs.append(x)
        sols.append(sol)
        params.append(p)
    return track, jnp.stack(xs), sols, params


def warm_starts(circle_loop, steps):
    """``(params, U_warm, lam)`` of the circle loop's problems: the cold first one from the neutral guess of
    :func:`jaxrace.duel.initial_guess` with zero duals, then those of ``steps``, warm-started as the loop did."""
    track, _, sols, params = circle_loop
    x = circle_state(20.0)
    U0, _, _ = duel.initial_guess(track, x, track_lib.frenet_state(track, x), N, CFG.dt)
    starts = [(params[0], U0, jnp.zeros((N, solvers.core.NUM_DUALS)))]
    return starts + [
        (params[i], mpc.shift(sols[i - 1].U), env_lib.next_multipliers(sols[i - 1])) for i in steps
    ]


# --- pieces -----------------------------------------------------------------------------------------------


def test_psd2_is_the_projection_onto_the_psd_cone():
    rng = np.random.default_rng(0)
    for _ in range(50):
        a = rng.normal(size=(2, 2)) * rng.choice([0.01, 1.0, 100.0])
        h = a + a.T
        w, v = np.linalg.eigh(h)
        want = (v * np.maximum(w, 0.0)) @ v.T
        got = np.asarray(solvers.sqp.psd2(jnp.asarray(h, jnp.float32)))
        np.testing.assert_allclose(got, want, atol=1e-4 * max(1.0, np.abs(h).max()))


def test_convexify_touches_only_the_position_block_and_vx():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(12, 12))
    h = jnp.asarray(a + a.T, jnp.float32)
    out = np.asarray(solvers.sqp.convexify(h))
    mask = np.ones((12, 12), bool)
    mask[0:2, 0:2] = False
    mask[3, 3] = False
    np.testing.assert_allclose(out[mask], np.asarray(h)[mask], rtol=1e-6)
    assert np.linalg.eigvalsh(out[0:2, 0:2]).min() >= -1e-5 and out[3, 3] >= 0.0


def test_condensed_model_is_the_linearisation_of_the_rollout(circle_loop):
    track, _, sols, params = circle_loop
    p, sol = params[60], sols[59]
    scale = solvers.core.input_scale(VP)
    V = mpc.shift(sol.U) / scale
    X = solvers.core.rollout(p.x0, V * scale, VP, CFG)
    H, g, Ca, c = jax.jit(lambda X, V: solvers.sqp.linearise(X, V, p, scale, VP, CFG, SOLVER))(X, V)
    assert np.linalg.eigvalsh(np.asarray(H, np.float64)).min() > -1e-3 * float(jnp.max(jnp.diag(H)))
    # g is the exact gradient of the objective in the scaled inputs.
    grad = jax.jit(
        jax.grad(
            lambda V: solvers.core.objective(solvers.core.rollout(p.x0, V * scale, VP, CFG), V, p, VP, CFG)
        )
    )(V)
    np.testing.assert_allclose(np.asarray(g), np.asarray(grad).reshape(-1), rtol=2e-3, atol=1e-2)
    # The constraint rows predict the rollout's constraint change to first order.
    dv = jnp.asarray(np.random.default_rng(2).normal(size=(N, 2)) * 1e-2, jnp.float32)
    w = solvers.core.row_weights(SOLVER)

    @jax.jit
    def cons(V):
        Xn = solvers.core.rollout(p.x0, V * scale, VP, CFG)
        return w * jax.vmap(lambda x, ln: solvers.core.constraint_values(x, ln, VP, CFG))(Xn[1:], p.lin[1:])

    actual = cons(V + dv) - cons(V)
    predicted = jnp.einsum("kji,i->kj", Ca, dv.reshape(-1))
    assert float(jnp.max(jnp.abs(actual - predicted))) < 0.05 * float(jnp.max(jnp.abs(actual)))


def test_structured_condensed_hessian_equals_the_dense_product(circle_loop):
    """``condensed_hessian`` uses the stage Hessians' structure (positions and inputs only, no cross terms);
    it must equal the dense ``sum_k T_k^T h_k T_k`` on real problems, and the structure must hold."""
    track, _, sols, params = circle_loop
    scale = solvers.core.input_scale(VP)
    for i in (20, 60):
        p, sol = params[i], sols[i - 1]
        V = mpc.shift(sol.U) / scale
        X = solvers.core.rollout(p.x0, V * scale, VP, CFG)
        node = solvers.core.take(solvers.core.node_data(p, CFG), slice(0, N))
        W = solvers.core.stage_inputs(X, V, p.u_prev / scale)

        def stage_hessian(w, nd, ref):
            stage = lambda w_, nd_: solvers.core.stage_cost(w_, nd_, ref, scale, VP, CFG)  # noqa: E731
            return solvers.sqp.convexify(jax.hessian(stage)(w, nd))

        hs = np.asarray(jax.jit(jax.vmap(stage_hessian, (0, 0, None)))(W, node, p.ref))
        # The structure: curvature only in (px, py) and the inputs, no cross terms between them.
        mask = np.zeros((12, 12), bool)
        mask[0:2, 0:2] = True
        mask[8:12, 8:12] = True
        assert np.abs(hs[:, ~mask]).max() == 0.0
        assert np.abs(hs[:, 0:2, 0:2]).max() > 0.0
        # The product against the dense one, with the sensitivities of the rollout.
        Ax, Bx = jax.jit(jax.vmap(lambda x, v: solvers.core.rk4_jacobian(x, v * scale, VP, CFG)))(X[:N], V)
        S = np.zeros((N + 1, solvers.core.AUG_DIM, 2 * N))
        for k in range(N):
            S[k + 1, :8] = np.asarray(Ax[k], np.float64) @ S[k, :8]
            S[k + 1, :8, 2 * k : 2 * k + 2] += np.asarray(Bx[k] * scale, np.float64)
            S[k + 1, 8:, 2 * k : 2 * k + 2] = np.eye(2)
        E = np.eye(2 * N).reshape(N, 2, 2 * N)
        T = np.concatenate([S[:N], E], axis=1)
        dense = np.einsum("kai,kab,kbj->ij", T, hs.astype(np.float64), T)
        got = np.asarray(
            solvers.sqp.condensed_hessian(jnp.asarray(S, jnp.float32), jnp.asarray(hs)), np.float64
        )
        np.testing.assert_allclose(got, dense, rtol=1e-4, atol=1e-5 * np.abs(dense).max())


def _reference_qp(H, g, A, c, lo, hi, solver):
    """The QP of :func:`jaxrace.solvers.sqp.qp_admm` with slacks ``t >= c + A x``, ``t >= 0``, solved exactly by the
    active-set solver qpOASES (CasADi's ``conic``) in the variables ``y = x / D`` (``D = diag(H)^-1/2``).
    (SLSQP stopped with "Positive directional derivative for linesearch" at this optimum on an AMD EPYC,
    though it passed on a Xeon: its verdict differed between the two CPUs.)"""
    n, m = H.shape[0], A.shape[0]
    D = 1.0 / np.sqrt(np.diag(H))
    Hs, gs, As = D[:, None] * H * D[None, :], D * g, A * D[None, :]
    Hb = np.zeros((n + m, n + m))
    Hb[:n, :n], Hb[n:, n:] = Hs, solver.w_penalty * np.eye(m)
    gb = np.concatenate([gs, np.full(m, solver.l1_weight)])
    Ab = np.hstack([-As, np.eye(m)])  # t - A y >= c
    qp = ca.conic("reference", "qpoases", {"h": ca.DM(Hb).sparsity(), "a": ca.DM(Ab).sparsity()},
                  {"printLevel": "none", "error_on_fail": False})  # fmt: skip
    r = qp(h=Hb, g=gb, a=Ab, lba=c, uba=np.inf, lbx=np.concatenate([lo / D, np.zeros(m)]),
           ubx=np.concatenate([hi / D, np.full(m, np.inf)]))  # fmt: skip
    assert qp.stats()["success"], qp.stats()["return_status"]
    return D * np.asarray(r["x"]).ravel()[:n], float(r["cost"])


def _random_qp(infeasible):
    rng = np.random.default_rng(3 + infeasible)
    n, m = 8, 12
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.1 * np.eye(n)
    H *= np.logspace(0, 2, n)[:, None] * np.logspace(0, 2, n)[None, :] / 10.0  # badly scaled, like the MPC's
    g = rng.normal(size=n) * 10.0
    A = rng.normal(size=(m, n))
    c = -np.abs(rng.normal(size=m))
    if infeasible:  # two rows that cannot both hold: a_1 x <= -1 and -a_1 x <= -1
        A[1] = -A[0]
        c[0] = c[1] = 1.0
    return H, g, A, c, -np.ones(n), np.ones(n)


def _qp(qp_solver, iterations, H, g, A, c, lo, hi):
    """``(dv, residual)`` of :func:`jaxrace.solvers.sqp.qp_admm` (converged settings, zero duals) or
    :func:`jaxrace.solvers.sqp.qp_ipm` with ``iterations`` iterations, in float32."""
    args = tuple(jnp.asarray(a, jnp.float32) for a in (H, g, A, c, lo, hi))
    if qp_solver == "admm":
        solver = dataclasses.replace(SOLVER, qp_iterations=iterations, admm_rho=1.0)
        x, _, _, res = solvers.sqp.qp_admm(
            *args, jnp.zeros(len(c), jnp.float32), jnp.zeros(len(g), jnp.float32), solver
        )
    else:
        solver = dataclasses.replace(SOLVER, qp_solver="ipm", ipm_iterations=iterations)
        x, _, _, res = solvers.sqp.qp_ipm(*args, solver)
    return np.asarray(x, np.float64), float(res)


@pytest.mark.parametrize("infeasible", [False, True])
@pytest.mark.parametrize(("qp_solver", "iterations"), [("admm", 400), ("ipm", SOLVER.ipm_iterations)])
def test_qp_solvers_solve_the_qp_a_reference_solver_solves(qp_solver, iterations, infeasible):
    """The ADMM converged (400 iterations, not its real-time budget) and the interior point method at its
    default budget reach qpOASES's optimum; the residual each reports is small there and over 100x larger after
    three iterations."""
    H, g, A, c, lo, hi = _random_qp(infeasible)
    x, res = _qp(qp_solver, iterations, H, g, A, c, lo, hi)
    x_ref, f_ref = _reference_qp(H, g, A, c, lo, hi, SOLVER)

    def obj(x):
        r = np.maximum(c + A @ x, 0.0)
        return 0.5 * x @ H @ x + g @ x + SOLVER.l1_weight * r.sum() + 0.5 * SOLVER.w_penalty * r @ r

    assert np.all(x >= lo - 1e-6) and np.all(x <= hi + 1e-6)
    assert obj(x) == pytest.approx(f_ref, rel=1e-3, abs=1e-3)
    np.testing.assert_allclose(x, x_ref, atol=2e-2)
    if not infeasible:
        assert np.max(c + A @ x) < 1e-3  # every row held
        assert res < 1e-3  # converged: no residual left
        _, res3 = _qp(qp_solver, 3, H, g, A, c, lo, hi)
        assert res3 > 100 * res  # three iterations are far from it, and the residual says so


@jax.jit
def _qp_objectives(p, U, lam):
    """The condensed QP of :func:`jaxrace.solvers.sqp.solve`'s first iteration from the warm start ``(U, lam)``, solved
    by 4,000 ADMM iterations (the reference optimum), the 50 of the default (warm-started from ``lam``'s duals,
    as in the solve) and the interior point method: ``(objectives (3,), ipm's dv, ipm's row duals, box lo,
    box hi)``."""
    ncon = solvers.core.NUM_CONSTRAINTS
    scale = solvers.core.input_scale(VP)
    V = jnp.clip(U / scale, -1.0, 1.0)
    X = solvers.core.rollout(p.x0, V * scale, VP, CFG)
    H, g, Ca, c = solvers.sqp.linearise(X, V, p, scale, VP, CFG, SOLVER)
    H = H + SOLVER.sqp_reg * jnp.eye(2 * N) + SOLVER.sqp_reg_rel * jnp.diag(jnp.diag(H))
    A, c = Ca.reshape(N * ncon, -1), c.reshape(-1)
    lo, hi = (-1.0 - V).reshape(-1), (1.0 - V).reshape(-1)
    zr, zb = jnp.zeros(N * ncon), jnp.zeros(2 * N)

    def obj(dv):
        return g @ dv + 0.5 * dv @ H @ dv + jnp.sum(solvers.sqp.exact_penalty(c + A @ dv, SOLVER))

    ref = solvers.sqp.qp_admm(
        H, g, A, c, lo, hi, zr, zb, dataclasses.replace(SOLVER, qp_iterations=4000, admm_rho=10.0)
    )
    y_rows, y_box = jnp.clip(lam[:, :ncon], 0.0, None).reshape(-1), lam[:, ncon:].reshape(-1)
    admm = solvers.sqp.qp_admm(H, g, A, c, lo, hi, y_rows, y_box, SOLVER)
    dv, y, _, _ = solvers.sqp.qp_ipm(H, g, A, c, lo, hi, dataclasses.replace(SOLVER, qp_solver="ipm"))
    return jnp.stack([obj(ref[0]), obj(admm[0]), obj(dv)]), dv, y, lo, hi


def test_ipm_reaches_the_optimum_the_real_time_admm_stops_short_of(circle_loop):
    """On the circle loop's condensed QPs (the cold first one, and warm-started ones), the interior point
    method at its default budget ends within 1e-3 (relative) of the QP's optimum, taken from 4,000 ADMM
    iterations, in float32; the 50-iteration ADMM of the default does not, on at least one of them."""
    admm_gaps = []
    for p, U, lam in warm_starts(circle_loop, (1, 40, 80)):
        (f_ref, f_admm, f_ipm), dv, y, lo, hi = (np.asarray(v, np.float64) for v in _qp_objectives(p, U, lam))
        assert np.all(dv >= lo - 1e-5) and np.all(dv <= hi + 1e-5)
        assert np.all(y >= 0.0)
        assert f_ipm <= f_ref + 1e-3 * (1.0 + abs(f_ref)), (f_ipm, f_ref)
        admm_gaps.append((f_admm - f_ref) / (1.0 + abs(f_ref)))
    assert max(admm_gaps) > 1e-3, admm_gaps


# --- the solver -------------------------------------------------------------------------------------------


def test_solve_keeps_its_invariants(circle_loop):
    _, xs, sols, _ = circle_loop
    for s in sols:
        h = np.asarray(s.merit_history)
        assert np.all(np.diff(h) <= 0.0), h
        U, X = np.asarray(s.U), np.asarray(s.X)
        assert np.all(np.abs(U[:, 0]) <= VP.steer_rate_max * (1 + 1e-6))
        assert np.all(np.abs(U[:, 1]) <= VP.jerk_max * (1 + 1e-6))
        assert np.all(np.abs(X[:, 6]) <= VP.steer_max + 1e-6)
        assert bool(s.finite) and s.multipliers.shape == (N, solvers.core.NUM_DUALS)
        assert np.all(np.asarray(s.multipliers[:, : solvers.core.NUM_CONSTRAINTS]) >= -1e-3)


def test_cost_and_penalty_are_the_merit_of_the_returned_plan(circle_loop):
    """``cost, penalty`` are :func:`jaxrace.solvers.merit_terms` of the plan (the SQP's exact penalty), the
    merit the env ranks the opponent's candidates by."""
    _, _, sols, params = circle_loop
    scale = solvers.core.input_scale(VP)
    merit = jax.jit(lambda X, V, p: solvers.merit_terms(X, V, p, VP, CFG, SOLVER))
    for i in (0, 30, 90):
        s = sols[i]
        J, P = merit(s.X, s.U / scale, params[i])
        assert float(J) == pytest.approx(float(s.cost), rel=1e-5, abs=1e-3)
        assert float(P) == pytest.approx(float(s.penalty), rel=1e-4, abs=1e-3)


@pytest.mark.slow  # ~45 s compiling a second solver; the IPM is opt-in, its QP is tested above
def test_solve_with_the_interior_point_qp_keeps_the_invariants(circle_loop):
    """``qp_solver="ipm"`` through :func:`jaxrace.solvers.solve`, three SQP iterations from the circle loop's
    warm starts: the merit never rises and falls on the cold start, the inputs stay in their box, the duals of
    the rows are non-negative, the reported duality gap is finite and non-negative."""
    ipm = dataclasses.replace(SOLVER, qp_solver="ipm", iterations=3)
    for k, (p, U, lam) in enumerate(warm_starts(circle_loop, (1, 80))):
        s = solvers.solve_jit(p, U, VP, CFG, ipm, lam)
        h = np.asarray(s.merit_history)
        assert np.all(np.diff(h) <= 0.0), h
        if k == 0:
            assert h[-1] < h[0]
        assert bool(s.finite)
        assert np.all(np.abs(np.asarray(s.U)) <= np.array([VP.steer_rate_max, VP.jerk_max]) * (1 + 1e-6))
        assert s.multipliers.shape == (N, solvers.core.NUM_DUALS)
        assert np.all(np.asarray(s.multipliers[:, : solvers.core.NUM_CONSTRAINTS]) >= 0.0)
        assert 0.0 <= float(s.qp_residual) < np.inf


def test_vmap_equals_unbatched(circle_loop):
    """The training env's solver batched by ``jax.vmap`` (as the env runs it, duals included) equals the
    unbatched solve of the circle loop lane by lane."""
    starts = warm_starts(circle_loop, (5, 20, 40))[1:]
    P, Uw, L = (jax.tree_util.tree_map(lambda *a: jnp.stack(a), *part) for part in zip(*starts))
    batched = jax.jit(jax.vmap(solvers.solve, in_axes=(0, 0, None, None, None, 0)), static_argnums=(3, 4))
    out = batched(P, Uw, VP, CFG, SOLVER, L)
    for b, (p, U, lam) in enumerate(starts):
        single = solvers.solve_jit(p, U, VP, CFG, SOLVER, lam)
        np.testing.assert_allclose(out.U[b], single.U, rtol=1e-3, atol=1e-4 * 30.0)
        np.testing.assert_allclose(out.multipliers[b], single.multipliers, rtol=1e-3, atol=1e-3)
        assert float(out.cost[b] + out.penalty[b]) == pytest.approx(
            float(single.cost + single.penalty), abs=1e-3
        )


@pytest.mark.slow  # ~45 s compiling a second solver; the soft step choice is opt-in (default 0)
def test_soft_step_choice_keeps_the_invariants_and_moves_the_step_continuously(circle_loop):
    """``step_blend`` from the circle loop's warm starts: the merit never rises, the inputs stay in their box;
    and the step it takes moves by a small amount under a small change of the problem (a 1e-4 change of the
    speed)."""
    soft = dataclasses.replace(SOLVER, step_blend=0.5)
    for p, U, lam in warm_starts(circle_loop, (1, 40, 80)):
        s = solvers.solve_jit(p, U, VP, CFG, soft, lam)
        assert np.all(np.diff(np.asarray(s.merit_history)) <= 0.0)
        assert bool(s.finite)
        assert np.all(np.abs(np.asarray(s.U)) <= np.array([VP.steer_rate_max, VP.jerk_max]) * (1 + 1e-6))
        moved = p.replace(x0=p.x0.at[3].add(1e-4))
        s2 = solvers.solve_jit(moved, U, VP, CFG, soft, lam)
        assert float(jnp.max(jnp.abs(s2.U - s.U))) < 0.05 * float(jnp.max(jnp.abs(s.U - U)) + 1e-6)


@pytest.mark.slow  # ~45 s compiling a second solver; trust scales are opt-in (default (1.0,))
def test_more_trust_scales_never_end_at_a_higher_merit(circle_loop):
    """The QPs of trust scales (1, 30) hold the candidates of the single QP of scale 1, so from the same warm
    start the winner's merit can only be lower or equal, and on some of the circle loop's problems the QP of
    scale 30 wins outright."""
    wide = dataclasses.replace(SOLVER, trust_scales=(1.0, 30.0))
    gains = []
    for p, U, lam in warm_starts(circle_loop, (1, 40, 80)):
        one = solvers.solve_jit(p, U, VP, CFG, SOLVER, lam)
        two = solvers.solve_jit(p, U, VP, CFG, wide, lam)
        m1, m2 = float(one.cost + one.penalty), float(two.cost + two.penalty)
        assert m2 <= m1 + 1e-4 * (1.0 + abs(m1)), (m1, m2)
        assert np.all(np.diff(np.asarray(two.merit_history)) <= 0.0)
        gains.append(m1 - m2)
    assert max(gains) > 0.0, gains
    with pytest.raises(ValueError, match="trust_scales"):
        solvers.core.SolverConfig(trust_scales=(1.0, 0.0))


def test_circle_runs_at_the_friction_limited_speed_on_the_track(circle_loop):
    track, xs, sols, _ = circle_loop
    fr = track_lib.frenet_state(track, xs)
    v_limit = math.sqrt(min(VP.mu_f, VP.mu_r) * vehicle.GRAVITY * R_CIRCLE)  # 28.4 m/s
    v_steady = np.hypot(np.asarray(xs[-30:, 3]), np.asarray(xs[-30:, 4])).mean()
    assert abs(v_steady / v_limit - 1.0) < 0.10, (v_steady, v_limit)
    assert np.all(np.abs(np.asarray(fr["d"])) + 0.5 * VP.width <= HALF_WIDTH)
    util_f, util_r = vehicle.friction_utilization(xs, VP)
    assert float(jnp.max(util_f)) <= 1.0 + 1e-3 and float(jnp.max(util_r)) <= 1.0 + 1e-3
    assert float(jnp.max(util_f)) > 0.9


def test_non_finite_state_is_contained():
    track = circle_track()
    x = circle_state(20.0)
    U, X, s_guess = duel.initial_guess(track, x, track_lib.frenet_state(track, x), N, CFG.dt)
    p = make_params(track, x, jnp.zeros(2), X, s_guess)
    # Duals as the circle loop passes them: its compiled solve.
    lam = jnp.zeros((N, solvers.core.NUM_DUALS), jnp.float32)
    sol = solvers.solve_jit(p.replace(x0=x.at[4].set(jnp.nan)), U.at[3, 0].set(jnp.nan), VP, CFG, SOLVER, lam)
    assert not bool(sol.finite)
    assert np.all(np.isfinite(sol.U)) and np.all(
        np.abs(np.asarray(sol.U)) <= [VP.steer_rate_max, VP.jerk_max]
    )
    assert np.all(np.isfinite(sol.multipliers))


def test_wrong_multiplier_shape_and_bad_config_are_refused():
    track = circle_track()
    x = circle_state(20.0)
    U, X, s_guess = duel.initial_guess(track, x, track_lib.frenet_state(track, x), N, CFG.dt)
    p = make_params(track, x, jnp.zeros(2), X, s_guess)
    with pytest.raises(ValueError, match="NUM_DUALS"):
        solvers.sqp.solve(p, U, VP, CFG, SOLVER, jnp.zeros((N, solvers.core.NUM_CONSTRAINTS)))
    with pytest.raises(ValueError, match="method"):
        solvers.core.SolverConfig(method="newton")
    with pytest.raises(ValueError, match="admm_alpha"):
        solvers.core.SolverConfig(admm_alpha=2.5)
    with pytest.raises(ValueError, match="qp_iterations"):
        solvers.core.SolverConfig(qp_iterations=0)
    with pytest.raises(ValueError, match="qp_solver"):
        solvers.core.SolverConfig(qp_solver="qpoases")
    with pytest.raises(ValueError, match="ipm_iterations"):
        solvers.core.SolverConfig(ipm_iterations=0)
    with pytest.raises(ValueError, match="step_blend must be >= 0"):
        solvers.core.SolverConfig(method="sqp", step_blend=-1.0)
    with pytest.raises(ValueError, match="only with method='sqp' and one trust scale"):
        solvers.core.SolverConfig(step_blend=0.5)  # the iLQR
    with pytest.raises(ValueError, match="only with method='sqp' and one trust scale"):
        solvers.core.SolverConfig(method="sqp", step_blend=0.5, trust_scales=(1.0, 30.0))


def test_env_carries_duals_of_the_sqp_width():
    from benchmarks import standin

    cfg = dataclasses.replace(standin.env_config(), ego_solver=SOLVER, opp_solver=SOLVER)
    env = env_lib.RaceEnv(cfg, solve_fn=standin.solve, track_fn=standin.track)
    s = jax.jit(env.reset)(jax.random.PRNGKey(0))
    for car in (s.info["race"].ego, s.info["race"].opp):
        assert car.lam_warm.shape == (cfg.ego_mpc.horizon, solvers.core.NUM_DUALS)

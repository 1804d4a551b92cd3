"""The exact IPOPT MPC of ``eval``: constraint satisfaction, cost consistency with ``jaxrace.mpc``, warm-start
shifting, and the real-time fallback rules (by fault injection)."""

import copy
import dataclasses

import jax
import numpy as np
import pytest

from eval import closed_loop, ocp
from eval import planner as planner_lib
from jaxrace import backend, mpc, vehicle
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()
# Generous limits: the tests check the solutions, not the real-time budget, and must not depend on load.
OPTS = ocp.SolverOptions(codegen=False, max_wall_time_s=30.0, init_wall_time_s=30.0)


def _oval():
    """A 200 m x 60 m-radius stadium, 12 m wide (analytic points, resampled by from_centerline)."""
    pts = []
    R, L = 60.0, 200.0
    for t in np.linspace(0, 1, 100, endpoint=False):
        pts.append((t * L, -R))
    for a in np.linspace(-np.pi / 2, np.pi / 2, 60, endpoint=False):
        pts.append((L + R * np.cos(a), R * np.sin(a)))
    for t in np.linspace(0, 1, 100, endpoint=False):
        pts.append((L - t * L, R))
    for a in np.linspace(np.pi / 2, 3 * np.pi / 2, 60, endpoint=False):
        pts.append((R * np.cos(a), R * np.sin(a)))
    pts = np.array(pts)
    w = np.full(len(pts), 6.0)
    return track_lib.from_centerline(pts[:, 0], pts[:, 1], w, w, closed=True, name="oval")


@pytest.fixture(scope="module")
def setup():
    with jax.enable_x64(True):
        track = _oval()
        o = ocp.build_ocp(VP, CFG, OPTS)
        yield track, o


def _problem(track, o, s0=150.0, d0=0.0, speed=25.0, other_s=None):
    """Start 50 m before the first bend; optionally a car ``other_s`` m ahead, on the centre line."""
    x0 = closed_loop.steady_state(track, s0, d0, speed, VP)
    if other_s is None:
        other = np.zeros((CFG.horizon + 1, mpc.OTHER_DIM))
    else:
        fr = closed_loop.frenet(track, closed_loop.steady_state(track, s0 + other_s, 0.0, 15.0, VP))
        fr = {k: jax.numpy.asarray(v) for k, v in fr.items()}
        other = np.asarray(mpc.with_activity(mpc.predict_constant_speed(track, fr, CFG.horizon, CFG.dt)))
    return x0, other


def test_solution_satisfies_every_constraint_and_matches_the_shared_cost(setup):
    with jax.enable_x64(True):
        track, o = setup
        x0, other = _problem(track, o, other_s=25.0)
        planner = planner_lib.Planner(o, track)
        sol = planner.step(x0, np.zeros(2), other, np.zeros((CFG.num_refs, mpc.REF_DIM)), 0.0)
        assert sol.success, sol.status
        params = mpc.MPCParams(
            x0=x0,
            u_prev=np.zeros(2),
            lin=sol.lin,
            other=other,
            ref=np.zeros((CFG.num_refs, 5)),
            v_term=planner.terminal_speed(sol.lin[-1, 4]),
        )
        res = o.constraint_residuals(sol.X, sol.U, params)
        # IPOPT stops at tol 1e-4 on its scaled KKT error (or at its acceptable level); the unscaled
        # multiple-shooting gaps then stay below 1 mm / 1 mm/s / 1 mrad.
        assert res["dynamics"].max() < 1e-3
        assert res["initial"].max() < 1e-9
        assert res["path"].max() < 1e-6  # friction: |alpha| <= alpha_sl, |Fx| <= mu Fz
        assert res["state_bounds"].max() < 1e-6
        assert res["input_bounds"].max() < 1e-6
        # The NLP's objective is jaxrace.mpc.total_cost (NumPy backend) of the same trajectory: exactly, with
        # the slacks of the soft nodes at 0, and up to their exact penalty for the reported cost (150 slacks of
        # order 1e-8 at IPOPT's interior-point solution, weight 1e3: a few 1e-3 in all).
        cfg0 = dataclasses.replace(CFG, lambda_ref=0.0)
        ref_cost = float(mpc.total_cost(sol.X, sol.U, params, VP, cfg0, backend.NUMPY))
        p = ocp.flatten_params(params, 0.0, CFG)
        assert float(o.cost_fn(o.pack(sol.X, sol.U), p)) == pytest.approx(ref_cost, rel=1e-12, abs=1e-9)
        assert sol.cost == pytest.approx(ref_cost, abs=5e-3)
        # The plan respects the car ahead: never inside its avoidance ellipse by more than a sliver.
        pen = [
            float(mpc.avoidance_penalty(sol.X[k, 0], sol.X[k, 1], other[k], CFG, backend.NUMPY))
            for k in range(31)
        ]
        assert max(pen) < 0.05


def test_reference_cost_enters_with_lambda_ref(setup):
    with jax.enable_x64(True):
        track, o = setup
        x0, other = _problem(track, o)
        planner = planner_lib.Planner(o, track)
        sol0 = planner.step(x0, np.zeros(2), other, np.zeros((CFG.num_refs, 5)), 0.0)
        # Reference points 4 m to the left of the centre line at the reference nodes' nominal arc lengths.
        fr = closed_loop.frenet(track, x0)
        s_pts = fr["s"] + 25.0 * CFG.dt * np.asarray(CFG.ref_nodes)
        xs, ys = (np.asarray(v) for v in track_lib.frenet_to_cartesian(track, s_pts, np.full(3, 4.0)))
        psi = np.asarray(track_lib.interp(track, s_pts)["psi"])
        ref = np.stack([xs, ys, psi, np.ones(3), np.ones(3)], axis=-1)
        planner.reset()
        sol1 = planner.step(x0, np.zeros(2), other, ref, 1.0)
        assert sol0.success and sol1.success
        d0 = [
            float(mpc.local_frenet(sol0.X[k, 0], sol0.X[k, 1], sol0.lin[k], backend.NUMPY)[1])
            for k in CFG.ref_nodes
        ]
        d1 = [
            float(mpc.local_frenet(sol1.X[k, 0], sol1.X[k, 1], sol1.lin[k], backend.NUMPY)[1])
            for k in CFG.ref_nodes
        ]
        assert np.mean(d1) > np.mean(d0) + 1.0  # J_ref pulls the plan towards the points on the left


def test_shift_duals_moves_each_stage_block_by_one():
    N = 4
    stage = ocp.NX + ocp.NU
    n_sigma = 3 * 5  # a slack block of either layout (3 soft nodes, 5 slacks each)
    lam_x = np.arange(N * stage + ocp.NX + n_sigma, dtype=float)
    lam_g = np.arange(ocp.NX + N * (ocp.NX + ocp.NH), dtype=float)
    lx, lg = planner_lib.shift_duals(lam_x, lam_g, N)
    assert lx.shape == lam_x.shape and lg.shape == lam_g.shape
    np.testing.assert_array_equal(lx[:stage], lam_x[stage : 2 * stage])  # (x0,u0) <- old (x1,u1)
    x_N = slice(N * stage, N * stage + ocp.NX)
    np.testing.assert_array_equal(lx[x_N], lam_x[x_N])  # x_N repeated
    np.testing.assert_array_equal(lx[(N - 1) * stage : (N - 1) * stage + ocp.NX], lam_x[x_N])
    np.testing.assert_array_equal(lx[-n_sigma:], lam_x[-n_sigma:])  # the slacks' multipliers kept
    blk = ocp.NX + ocp.NH
    np.testing.assert_array_equal(lg[: ocp.NX], lam_g[ocp.NX : 2 * ocp.NX])  # init <- old first gap
    np.testing.assert_array_equal(lg[ocp.NX : ocp.NX + blk], lam_g[ocp.NX + blk : ocp.NX + 2 * blk])
    X, U = np.arange(5 * 8.0).reshape(5, 8), np.arange(4 * 2.0).reshape(4, 2)
    Xs, Us = planner_lib.shift_primal(X, U)
    np.testing.assert_array_equal(Xs[:-1], X[1:])
    np.testing.assert_array_equal(Xs[-1], X[-1])
    np.testing.assert_array_equal(Us[:-1], U[1:])


def test_injected_failure_applies_the_shifted_previous_plan(setup):
    with jax.enable_x64(True):
        track, _ = setup
        # Solves 0 and 1 are the initialisation and its re-projection; solve 2 (step 1) fails.
        o = ocp.build_ocp(
            VP,
            CFG,
            ocp.SolverOptions(codegen=False, max_wall_time_s=30.0, init_wall_time_s=30.0, fail_solves=(2,)),
        )
        x0, other = _problem(track, o)
        planner = planner_lib.Planner(o, track)
        ref = np.zeros((CFG.num_refs, 5))
        sol0 = planner.step(x0, np.zeros(2), other, ref, 0.0)
        assert sol0.success and not sol0.fallback
        x1 = closed_loop.plant_step(x0, sol0.U[0], VP, closed_loop.SimConfig())
        sol1 = planner.step(x1, sol0.U[0], other, ref, 0.0)
        assert sol1.fallback and not sol1.success and sol1.status == "injected_failure"
        np.testing.assert_array_equal(sol1.U[0], sol0.U[1])  # the next input of the previous plan
        np.testing.assert_array_equal(sol1.U[:-1], sol0.U[1:])
        np.testing.assert_array_equal(sol1.X[:-1], sol0.X[1:])
        assert planner.num_fallbacks == 1
        # The next solve recovers (warm-started from the shifted plan) and counts no further fallback.
        x2 = closed_loop.plant_step(x1, sol1.U[0], VP, closed_loop.SimConfig())
        sol2 = planner.step(x2, sol1.U[0], other, ref, 0.0)
        assert sol2.success and planner.num_fallbacks == 1


def test_failure_without_any_plan_applies_the_neutral_input(setup):
    with jax.enable_x64(True):
        track, _ = setup
        o = ocp.build_ocp(
            VP,
            CFG,
            ocp.SolverOptions(codegen=False, max_wall_time_s=30.0, init_wall_time_s=30.0, fail_solves=(0,)),
        )
        x0, other = _problem(track, o)
        x0 = np.array(x0)
        x0[7] = -4.0  # braking at 4 m/s^2
        planner = planner_lib.Planner(o, track)
        sol = planner.step(x0, np.zeros(2), other, np.zeros((CFG.num_refs, 5)), 0.0)
        assert sol.fallback and not sol.has_plan
        # Hold the wheel, release the brake as fast as the jerk bound allows (30 m/s^3: 0.1 s, 0.033 s).
        np.testing.assert_array_equal(sol.U[:, 0], 0.0)
        ax = x0[7] + np.cumsum(sol.U[:, 1]) * CFG.dt
        np.testing.assert_allclose(ax[1:], 0.0, atol=1e-12)
        assert sol.U[0, 1] == VP.jerk_max and np.all(np.abs(sol.U[:, 1]) <= VP.jerk_max)
        assert sol.status.endswith("/neutral")
        assert planner.num_fallbacks == 1 and planner.plan is None


def test_an_out_of_budget_iterate_is_applied_only_when_nearly_feasible(setup):
    """A solve stopped by its budget (here 2 iterations) applies IPOPT's last iterate when no constraint is
    violated by more than ``iterate_max_violation``, counted as ``partial`` (neither a success nor a
    fallback); otherwise, or with the option off, the shifted previous plan applies as before."""
    with jax.enable_x64(True):
        track, _ = setup
        o = ocp.build_ocp(VP, CFG, dataclasses.replace(OPTS, max_iter=2))
        x0, other = _problem(track, o)
        ref = np.zeros((CFG.num_refs, 5))
        planner = planner_lib.Planner(o, track)
        sol0 = planner.step(x0, np.zeros(2), other, ref, 0.0)  # the initialisation solve: no such limit
        assert sol0.success
        x1 = np.array(closed_loop.plant_step(x0, sol0.U[0], VP, closed_loop.SimConfig()))
        x1[1] += 0.5  # pushed 0.5 m sideways (the straight runs along X): two iterations cannot converge
        runs = {}
        for name, limit in (("inf", np.inf), ("off", None)):
            o.opts = dataclasses.replace(OPTS, max_iter=2, iterate_max_violation=limit)
            p = copy.copy(planner)  # the same state after step 0 for every variant
            runs[name] = (p, p.step(x1, sol0.U[0], other, ref, 0.0))
        p, part = runs["inf"]
        assert part.status == "Maximum_Iterations_Exceeded"
        assert part.partial and not part.success and not part.fallback and np.isfinite(part.cost)
        assert 0.0 < part.violation < np.inf
        np.testing.assert_array_equal(part.U, part.guess.U)  # the iterate itself
        assert not np.allclose(part.U[0], sol0.U[1])  # ... not the shifted previous plan
        assert p.plan[1] is part.U and p.plan_age == 0 and p.num_fallbacks == 0
        p, fb = runs["off"]
        assert fb.fallback and not fb.partial and fb.status == "Maximum_Iterations_Exceeded"
        np.testing.assert_array_equal(fb.U[0], sol0.U[1])
        assert fb.violation == part.violation and p.num_fallbacks == 1
        # A bound below the iterate's violation rejects it.
        o.opts = dataclasses.replace(OPTS, max_iter=2, iterate_max_violation=0.5 * part.violation)
        strict = copy.copy(planner).step(x1, sol0.U[0], other, ref, 0.0)
        assert strict.fallback and not strict.partial
        np.testing.assert_array_equal(strict.U[0], sol0.U[1])
    with pytest.raises(ValueError, match="iterate_max_violation"):
        ocp.SolverOptions(iterate_max_violation=-1.0)


def test_violation_is_the_largest_unscaled_row_or_bound_violation(setup):
    _, o = setup
    w = 0.5 * (np.where(np.isfinite(o.lbw), o.lbw, -1.0) + np.where(np.isfinite(o.ubw), o.ubw, 1.0))
    g = np.where(np.isfinite(o.lbg), o.lbg, o.ubg - 1.0)  # equalities met, inequalities strictly inside
    assert o.violation(w, g) == 0.0
    g2 = g.copy()
    g2[3] += 0.3  # a gap in the initial-state equality
    assert o.violation(w, g2) == pytest.approx(0.3)
    ineq = int(np.flatnonzero(~np.isfinite(o.lbg))[0])
    g3 = g.copy()
    g3[ineq] = o.ubg[ineq] + 0.7  # a path row over its limit
    assert o.violation(w, g3) == pytest.approx(0.7)
    w2 = w.copy()
    k = int(np.flatnonzero(np.isfinite(o.ubw))[0])
    w2[k] = o.ubw[k] + 0.2  # a variable past its bound
    assert o.violation(w2, g) == pytest.approx(0.2)


def test_nan_parameters_are_rejected_at_the_boundary(setup):
    with jax.enable_x64(True):
        track, o = setup
        x0, other = _problem(track, o)
        x0 = x0.copy()
        x0[3] = np.nan
        warm = planner_lib.roll_forward_guess(track, np.nan_to_num(x0, nan=25.0), VP, CFG)
        lin = np.zeros((CFG.horizon + 1, 7))
        params = mpc.MPCParams(x0=x0, u_prev=np.zeros(2), lin=lin, other=other, ref=np.zeros((3, 5)))
        with pytest.raises(ValueError, match="x0"):
            o.solve(params, warm, 0.0)


@pytest.mark.parametrize("shared_slacks", [False, True], ids=["slack-per-row", "slack-per-pair"])
def test_structured_derivatives_equal_casadis_automatic_ones(setup, shared_slacks):
    """The interval-block Jacobian and Hessian handed to IPOPT (``structured_derivatives``, with the exact
    penalty Hessian) equal CasADi's automatic derivatives of the same NLP: same sparsity, same values at the
    solution and at random points (including the J_ref and slack terms outside the intervals), with one
    slack per path row and with one per pair of rows; and the slack columns relax exactly the rows of
    :data:`eval.ocp.SHARED_SLACK_OF_ROW` (or each its own row)."""
    with jax.enable_x64(True):
        track, _ = setup
        exact = dataclasses.replace(OPTS, penalty_hessian="exact", shared_slacks=shared_slacks)
        o = ocp.build_ocp(VP, CFG, exact)
        auto = ocp.build_ocp(VP, CFG, dataclasses.replace(exact, structured_derivatives=False))
        x0, other = _problem(track, o, other_s=25.0)
        sol = planner_lib.Planner(o, track).step(
            x0, np.zeros(2), other, np.zeros((CFG.num_refs, mpc.REF_DIM)), 0.0
        )
        assert sol.success, sol.status
        rng = np.random.default_rng(3)
        ja, jb = (s.solver.get_function("nlp_jac_g") for s in (auto, o))
        ha, hb = (s.solver.get_function("nlp_hess_l") for s in (auto, o))
        assert ja.sparsity_out(1) == jb.sparsity_out(1)
        assert ha.sparsity_out(0) == hb.sparsity_out(0)
        points = [rng.normal(size=o.n_w) for _ in range(3)]
        for w in points:
            w[o.x_idx[:, 3]] = 10.0 + np.abs(w[o.x_idx[:, 3]])  # positive speeds
        params = [rng.normal(size=ja.size1_in(1)) for _ in points]
        for p in params:
            p[-2] = 1.0  # lambda_ref: J_ref active
        # J_ref active: reference points 1 m beside the plan's nodes k_i (X, Y, psi_c, weight, active)
        ref = np.array(
            [[sol.X[k, 0] + 1.0, sol.X[k, 1] - 0.5, sol.lin[k, 2], 1.0, 1.0] for k in CFG.ref_nodes]
        )
        real = mpc.MPCParams(x0=x0, u_prev=np.zeros(2), lin=sol.lin, other=other, ref=ref, v_term=20.0)
        points.append(o.pack(sol.X, sol.U))
        params.append(ocp.flatten_params(real, 1.0, CFG))
        for w, p in zip(points, params):
            lam_f, lam_g = 0.7, rng.normal(size=ha.size1_in(3))
            g_a, J_a = ja(w, p)
            g_b, J_b = jb(w, p)
            np.testing.assert_allclose(np.asarray(g_b), np.asarray(g_a), rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.asarray(J_b.full()), np.asarray(J_a.full()), rtol=1e-12, atol=1e-10)
            H_a, H_b = ha(w, p, lam_f, lam_g).full(), hb(w, p, lam_f, lam_g).full()
            np.testing.assert_allclose(H_b, H_a, rtol=1e-10, atol=1e-9 * np.abs(H_a).max())
        # The slack block: d(h_k,r - sigma)/d(sigma) = -1 for node k's row r and its own slack only.
        n_slack = 5 if shared_slacks else ocp.NH
        of_row = ocp.SHARED_SLACK_OF_ROW if shared_slacks else range(ocp.NH)
        n_soft = min(OPTS.soft_nodes, CFG.horizon)
        first = CFG.horizon * (ocp.NX + ocp.NU) + ocp.NX
        assert o.n_w == first + n_soft * n_slack
        want = np.zeros((o.n_g, n_soft * n_slack))
        for k in range(n_soft):
            for r, j in enumerate(of_row):
                want[ocp.NX + k * (ocp.NX + ocp.NH) + ocp.NX + r, k * n_slack + j] = -1.0
        np.testing.assert_array_equal(J_b.full()[:, first:], want)


def test_gauss_newton_penalty_hessian_drops_only_the_penalties_curvature(setup):
    """``penalty_hessian="gauss-newton"`` (the default) differs from the exact Hessian of the Lagrangian by
    exactly ``lam_f sum_k sum_j 2 r_j Hess(r_j)`` over the state penalties' residuals of every node (computed
    here node by node from :func:`jaxrace.mpc.node_residuals`), on a plan driven into the other car's
    ellipse and over the track's edge; and both Hessians lead IPOPT to the same optimum."""
    import casadi as ca

    with jax.enable_x64(True):
        track, o = setup
        exact = ocp.build_ocp(VP, CFG, dataclasses.replace(OPTS, penalty_hessian="exact"))
        x0, other = _problem(track, o, other_s=12.0)
        planner = planner_lib.Planner(o, track)
        refs = np.zeros((CFG.num_refs, mpc.REF_DIM))
        sol = planner.step(x0, np.zeros(2), other, refs, 0.0)
        assert sol.success, sol.status
        # A plan through the other car's predicted positions (0.8 m beside them) and one 1 m past the edge.
        X = np.array(sol.X)
        X[1:, 0], X[1:, 1] = other[1:, 0] + 0.3, other[1:, 1] + 0.8
        X[5, :2] += 7.0 * np.array([-np.sin(sol.lin[5, 2]), np.cos(sol.lin[5, 2])])
        real = mpc.MPCParams(x0=x0, u_prev=np.zeros(2), lin=sol.lin, other=other, ref=refs, v_term=20.0)
        w, p = o.pack(X, sol.U), ocp.flatten_params(real, 0.0, CFG)
        rng = np.random.default_rng(5)
        lam_f, lam_g = 0.7, rng.normal(size=o.n_g)
        h_gn = o.solver.get_function("nlp_hess_l")(w, p, lam_f, lam_g).full()
        h_ex = exact.solver.get_function("nlp_hess_l")(w, p, lam_f, lam_g).full()

        px, py = ca.SX.sym("px"), ca.SX.sym("py")
        want = np.zeros_like(h_ex)
        active = 0
        for k in range(1, CFG.horizon + 1):
            xk = ca.vertcat(px, py, ca.SX.zeros(6))
            lin_k, other_k = ca.DM(sol.lin[k]), ca.DM(other[k])
            rs = ca.vertcat(*mpc.node_residuals(xk, lin_k, other_k, VP, CFG, backend.CASADI))
            # sum_j 2 r_j Hess(r_j) = Hess(sum_j r_j^2) - 2 J_r' J_r, with sum_j r_j^2 the node's cost (the
            # right side stays finite where a residual's own curvature is not, at the smoothed hinge's foot)
            pxy = ca.vertcat(px, py)
            cost_k = mpc.node_cost(xk, lin_k, other_k, VP, CFG, backend.CASADI)
            J_r = ca.jacobian(rs, pxy)
            curv = ca.hessian(cost_k, pxy)[0] - 2.0 * ca.mtimes(J_r.T, J_r)
            f = ca.Function("c", [px, py], [curv, rs])
            c, r_val = f(X[k, 0], X[k, 1])
            active += int(np.any(np.asarray(r_val) > 0))
            i = o.x_idx[k][:2]
            want[np.ix_(i, i)] += lam_f * np.asarray(c.full())
        assert active >= 10  # the avoidance (and the tube at node 5) is active along the plan
        np.testing.assert_allclose(np.triu(h_ex - h_gn), np.triu(want), atol=1e-9 * np.abs(h_ex).max())
        assert np.abs(want).max() > 1.0  # the dropped curvature is not negligible here

        # Same KKT points: both reach the same optimum from the same warm start.
        costs = []
        for solver in (o, exact):
            res = planner_lib.Planner(solver, track).step(x0, np.zeros(2), other, refs, 0.0)
            assert res.success, res.status
            costs.append(res.cost)
        assert costs[0] == pytest.approx(costs[1], rel=1e-4, abs=1e-3)


def test_gauss_newton_needs_the_structured_derivatives():
    with pytest.raises(ValueError, match="structured_derivatives=True"):
        ocp.SolverOptions(structured_derivatives=False)
    with pytest.raises(ValueError, match="penalty_hessian must be one of"):
        ocp.SolverOptions(penalty_hessian="bfgs")


def test_shared_slacks_reach_the_per_row_optimum(setup):
    """One slack per pair of path rows (``SolverOptions.shared_slacks``) and one per row give the same optimum
    (plan, objective, constraint multipliers) from the same cold start, also where the current state forces
    path rows over their limits so that the slacks are active: a car ahead, a start 0.5 m outside the left
    edge, a start sliding sideways (slip angles over the sliding angle).

    Tight tolerance, no time limit, and IPOPT's bound relaxation off: by default IPOPT relaxes each bound by
    1e-8, every inactive slack then ends 1e-8 below 0 and lowers the objective by ``soft_weight * 1e-8``,
    9e-4 for the 90 slacks fewer."""
    with jax.enable_x64(True):
        track, _ = setup
        tight = dataclasses.replace(
            OPTS, tol=1e-9, acceptable_tol=1e-9, ipopt_extra=(("bound_relax_factor", 0.0),)
        )
        per_row, per_pair = (
            ocp.build_ocp(VP, CFG, dataclasses.replace(tight, shared_slacks=s)) for s in (0, 1)
        )
        assert per_row.n_w - per_pair.n_w == CFG.horizon * (ocp.NH - 5)
        ahead = _problem(track, per_row, other_s=25.0)
        x_off, _ = _problem(track, per_row, d0=6.5)  # body 1.46 m over the edge of the 6 m half-width
        x_slide, alone = _problem(track, per_row)
        x_slide = np.array(x_slide)
        x_slide[4] = 0.2 * x_slide[3]  # vy: slip angles of about 0.2 rad, over alpha_sl (0.14 / 0.11 rad)
        refs = np.zeros((CFG.num_refs, mpc.REF_DIM))
        violated = {}
        for name, (x0, other) in {"ahead": ahead, "off": (x_off, alone), "slide": (x_slide, alone)}.items():
            a, b = (
                planner_lib.Planner(o, track, reproject_first=False).step(x0, np.zeros(2), other, refs, 0.0)
                for o in (per_row, per_pair)
            )
            assert a.success and b.success, (name, a.status, b.status)
            assert b.cost == pytest.approx(a.cost, rel=1e-8), name
            np.testing.assert_allclose(b.X, a.X, rtol=0, atol=1e-7, err_msg=name)
            np.testing.assert_allclose(b.U, a.U, rtol=0, atol=1e-6, err_msg=name)
            lam = np.abs(a.guess.lam_g).max()
            np.testing.assert_allclose(b.guess.lam_g, a.guess.lam_g, rtol=0, atol=1e-8 * lam, err_msg=name)
            params = mpc.MPCParams(x0=x0, u_prev=np.zeros(2), lin=a.lin, other=other, ref=refs)
            violated[name] = per_row.constraint_residuals(a.X, a.U, params)["path"]
        assert violated["ahead"].max() == 0.0
        assert violated["off"][0, 6] > 10.0  # node 1 past the left edge (units of edge_scale, 0.1 m)
        assert violated["slide"][0, 0] > 1e-3 and violated["slide"][0, 2] > 1e-3  # front and rear slip
    with pytest.raises(ValueError, match="alpha_margin"):
        ocp.build_ocp(
            VP, dataclasses.replace(CFG, alpha_margin=-0.1), dataclasses.replace(OPTS, shared_slacks=True)
        )

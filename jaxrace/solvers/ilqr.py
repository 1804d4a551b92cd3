"""Single-shooting iterative LQR (DDP without the dynamics' second derivatives) for the Spatial Envelope MPC:
``SolverConfig(method="ilqr")`` of :func:`jaxrace.solvers.solve`.

The problem and its pieces are :mod:`jaxrace.solvers.core`'s; this module prices the constraints and steps:

* **Penalty.** The path constraints and state bounds enter the merit as the quadratic penalty
  ``P(x_k) = w_pen sum_j max(0, w_j g_j(x_k))^2`` at nodes 1..N (:func:`constraint_penalty`) or, with
  :attr:`~jaxrace.solvers.core.SolverConfig.multipliers`, an augmented Lagrangian whose multipliers the
  caller carries from control step to control step (the env shifts them with the plan,
  :attr:`jaxrace.env.CarState.lam_warm`); the friction rows are weighted by
  :attr:`~jaxrace.solvers.core.SolverConfig.friction_weight`. Both are off in ``SolverConfig``'s defaults and
  on in :func:`jaxrace.solvers.core.ilqr_training_config`.
* **Quadratic model.** The smooth terms enter the backward pass with their full Hessians (``jax.hessian``,
  12 x 12, :func:`jaxrace.solvers.core.local_model`); the linear terminal progress term and the non-convex
  tube/avoidance terms make them indefinite, which the Levenberg–Marquardt shift on ``Q_vv`` absorbs. The
  penalty enters in Gauss–Newton form ``2 w_pen G^T diag(g > -margin) G`` (``G = dg/dx``), counting
  constraints within ``hessian_margin`` of activation so a step does not run blindly into a constraint the
  model cannot see.
* **Input bounds** exactly, by projection: the backward pass fixes an input component whose Newton step
  leaves the box at the bound and re-solves for the other (box-DDP on a 2-D box); the forward pass clips
  (:func:`jaxrace.solvers.core.forward`).
* **Backward pass** (Riccati recursion of the quadratic model, ``V'`` the next node's value)::

      Q_z  = l_z + A^T V'_z          Q_v  = l_v + B^T V'_z
      Q_zz = l_zz + A^T V'_zz A      Q_vv = l_vv + B^T V'_zz B      Q_vz = l_vz + B^T V'_zz A
      H    = Q_vv + (mu + max(0, eps - lambda_min(Q_vv))) I              (positive definite)
      k    = -H^-1 Q_v,  K = -H^-1 Q_vz                                 (box-projected, see above)
      V_z  = Q_z + K^T H k + K^T Q_v + Q_vz^T k
      V_zz = Q_zz + K^T H K + K^T Q_vz + Q_vz^T K

* **Forward pass / line search.** ``v_k = clip(v̄_k + alpha k_k + K_k (z_k - z̄_k), -1, 1)`` rolled out with
  RK4 for every ``alpha`` of :attr:`~jaxrace.solvers.core.SolverConfig.line_search` at once (``vmap``); the
  best finite candidate is taken if it lowers the merit ``J + P`` (:func:`jaxrace.solvers.core.choose`),
  otherwise the iterate is kept and ``mu`` grows. The merit of the returned solution is therefore never
  above the warm start's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrace import mpc, vehicle
from jaxrace.solvers import core


def constraint_penalty(
    x_k, lin_k, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig, solver: core.SolverConfig, lam_k=None
):
    """``P(x_k) = 1/(2 rho) sum_j (max(0, lam_j + rho w_j g_j(x_k))^2 - lam_j^2)``, ``rho = 2 w_pen`` [-];
    with ``lam_k = None`` (or 0) the quadratic penalty ``w_pen sum_j max(0, w_j g_j)^2``."""
    c = core.row_weights(solver, x_k.dtype) * core.constraint_values(x_k, lin_k, vp, cfg)
    if lam_k is None:
        viol = jnp.maximum(c, 0.0)
        return solver.w_penalty * jnp.sum(viol * viol)
    rho = 2.0 * solver.w_penalty
    m = jnp.maximum(lam_k + rho * c, 0.0)
    return jnp.sum(m * m - lam_k * lam_k) / (2.0 * rho)


def merit_terms(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig, lam=None):
    """``(J, P)`` of a trajectory: J, :func:`jaxrace.solvers.core.objective`, and the constraint penalty P
    over nodes 1..N (:func:`constraint_penalty`, multipliers ``lam`` (N, ``NUM_CONSTRAINTS``) or None for
    zeros). ``X`` (N+1, 8), ``V`` (N, 2) scaled inputs."""
    J = core.objective(X, V, params, vp, cfg)
    if lam is None:
        lam = jnp.zeros((cfg.horizon, core.NUM_CONSTRAINTS), X.dtype)
    P = jnp.sum(
        jax.vmap(lambda x, ln, lk: constraint_penalty(x, ln, vp, cfg, solver, lk))(X[1:], params.lin[1:], lam)
    )
    return J, P


def _derivatives(X, V, params, scale, vp, cfg, solver, lam):
    """The quadratic model of the merit along the nominal trajectory, in the augmented coordinates
    ``z = [x, v_prev]``: :func:`jaxrace.solvers.core.local_model` with the penalty in Gauss–Newton form
    ``rho G^T diag(lam + rho c > -margin) G`` with ``c = w g``, ``G = dc/dx``, ``rho = 2 w_pen`` (exact
    gradient ``G^T max(0, lam + rho c)``; ``lam = 0`` without multipliers).

    Returns ``A`` (N, 10, 10), ``B`` (N, 10, 2), ``lz`` (N, 10), ``lv`` (N, 2), ``lzz`` (N, 10, 10),
    ``lvz`` (N, 2, 10), ``lvv`` (N, 2, 2), terminal ``lz_N`` (10,), ``lzz_N`` (10, 10), and the input-box
    data ``lo, hi`` (N, 2), ``dlo, dhi`` (N, 2, 10).
    """
    N = cfg.horizon
    nx, nu, d = vehicle.STATE_DIM, vehicle.INPUT_DIM, core.AUG_DIM
    dtype = X.dtype
    m = core.local_model(X, V, params, scale, vp, cfg, solver)
    g, h = m.gs, m.hs

    # Gauss-Newton penalty at nodes 1..N.
    rho = 2.0 * solver.w_penalty
    shifted = m.c + lam / rho if solver.multipliers else m.c  # lam / rho + c: the penalty's argument
    viol = jnp.maximum(shifted, 0.0)
    active = (shifted > -solver.hessian_margin).astype(dtype)
    pen_g = rho * jnp.einsum("kjx,kj->kx", m.G, viol)
    pen_h = rho * jnp.einsum("kjx,kj,kjy->kxy", m.G, active, m.G)
    zero_g = jnp.zeros((1, nx), dtype)
    zero_h = jnp.zeros((1, nx, nx), dtype)
    pen_g_st = jnp.concatenate([zero_g, pen_g[: N - 1]], axis=0)  # stage k carries node k (k = 0..N-1)
    pen_h_st = jnp.concatenate([zero_h, pen_h[: N - 1]], axis=0)

    lz = g[:, :d].at[:, :nx].add(pen_g_st)
    lzz = h[:, :d, :d].at[:, :nx, :nx].add(pen_h_st)
    lz_N = jnp.zeros(d, dtype).at[:nx].set(m.gN + pen_g[N - 1])
    lzz_N = jnp.zeros((d, d), dtype).at[:nx, :nx].set(m.hN + pen_h[N - 1])

    def box(x):
        return jnp.stack(core.input_box(x, vp, cfg))

    lohi = jax.vmap(box)(X[:N])  # (N, 2, 2)
    dlohi = jax.vmap(jax.jacfwd(box))(X[:N])  # (N, 2, 2, 8)
    dlohi = jnp.concatenate([dlohi, jnp.zeros((N, 2, nu, nu), dtype)], axis=-1)  # w.r.t. z
    return (
        m.A, m.B, lz, g[:, d:], lzz, h[:, d:, :d], h[:, d:, d:], lz_N, lzz_N,
        lohi[:, 0], lohi[:, 1], dlohi[:, 0], dlohi[:, 1],
    )  # fmt: skip


def _sym2_min_eig(H):
    """Smallest eigenvalue of a symmetric 2 x 2 matrix (closed form)."""
    a, b, c = H[0, 0], 0.5 * (H[0, 1] + H[1, 0]), H[1, 1]
    return 0.5 * (a + c) - jnp.sqrt(0.25 * (a - c) ** 2 + b * b)


def _inv2(H):
    """Inverse of a 2 x 2 matrix (closed form; H is positive definite here)."""
    a, b, c, d = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
    det = a * d - b * c
    return jnp.stack([jnp.stack([d, -b]), jnp.stack([-c, a])]) / det


def _box_gains(H, q_v, Q_vz, v_bar, lo, hi, dlo, dhi):
    """Feed-forward ``k`` (2,) and gain ``K`` (2, 10) of ``min_dv 1/2 dv^T H dv + q_v^T dv`` subject to
    ``lo(z) <= v_bar + dv <= hi(z)`` (box-DDP on a 2-D box).

    A component whose Newton step leaves the box is clamped to the bound it crosses and follows that bound
    in closed loop (its row of K is the bound's gradient ``dlo``/``dhi`` (2, 10), zero for the fixed input
    bounds); the free component is re-solved with the clamped one as data:
    ``k_f = -H_ff^-1 (q_f + H_fc k_c)``, ``K_f = -H_ff^-1 (Q_vz,f + H_fc K_c)``.
    """
    mm = core.small_mm
    k_unc = -mm(_inv2(H), q_v)
    target = v_bar + k_unc
    at_hi, at_lo = target > hi, target < lo
    free = 1.0 - (at_hi | at_lo).astype(H.dtype)
    k_c = (1.0 - free) * (jnp.clip(target, lo, hi) - v_bar)
    K_c = jnp.where(at_hi[:, None], dhi, jnp.where(at_lo[:, None], dlo, 0.0))
    H_f = H * jnp.outer(free, free) + jnp.diag(1.0 - free)
    Hinv_f = _inv2(H_f)
    k = free * (-mm(Hinv_f, free * (q_v + mm(H, k_c)))) + k_c
    K = free[:, None] * (-mm(Hinv_f, free[:, None] * (Q_vz + mm(H, K_c)))) + K_c
    return k, K


def _backward(derivs, V_bar, mu, solver: core.SolverConfig):
    """Riccati recursion of the module docstring. Returns gains ``k`` (N, 2), ``K`` (N, 2, 10) and the
    model-predicted merit change of a full step ``(dV1, dV2)``: ``dV1 = sum k^T Q_v``,
    ``dV2 = sum 1/2 k^T H k``."""
    A, B, lz, lv, lzz, lvz, lvv, lz_N, lzz_N, lo, hi, dlo, dhi = derivs
    eye = jnp.eye(vehicle.INPUT_DIM, dtype=lz.dtype)
    mm = core.small_mm

    def step(carry, inp):
        Vz, Vzz = carry
        A_k, B_k, lz_k, lv_k, lzz_k, lvz_k, lvv_k, v_k, lo_k, hi_k, dlo_k, dhi_k = inp
        Qz = lz_k + mm(Vz, A_k)
        Qv = lv_k + mm(Vz, B_k)
        VA = mm(Vzz, A_k)
        Qzz = lzz_k + mm(A_k.T, VA)
        Qvv = lvv_k + mm(B_k.T, mm(Vzz, B_k))
        Qvz = lvz_k + mm(B_k.T, VA)
        Qvv = 0.5 * (Qvv + Qvv.T)
        # Levenberg-Marquardt: shift Q_vv to an eigenvalue floor, then by mu.
        shift = mu + jnp.maximum(solver.eig_floor - _sym2_min_eig(Qvv), 0.0)
        H = Qvv + shift * eye
        k, K = _box_gains(H, Qv, Qvz, v_k, lo_k, hi_k, dlo_k, dhi_k)
        Vz_new = Qz + mm(K.T, mm(H, k) + Qv) + mm(k, Qvz)
        KtQ = mm(K.T, Qvz)
        Vzz_new = Qzz + mm(K.T, mm(H, K)) + KtQ + KtQ.T
        Vzz_new = 0.5 * (Vzz_new + Vzz_new.T)
        dv = jnp.stack([jnp.sum(k * Qv), 0.5 * jnp.sum(k * mm(H, k))])
        return (Vz_new, Vzz_new), (k, K, dv)

    inputs = (A, B, lz, lv, lzz, lvz, lvv, V_bar, lo, hi, dlo, dhi)
    _, (k, K, dv) = jax.lax.scan(step, (lz_N, lzz_N), inputs, reverse=True)
    return k, K, jnp.sum(dv, axis=0)


def solve(
    params: mpc.MPCParams,
    U_warm: jax.Array,
    vp: vehicle.VehicleParams,
    cfg: mpc.MPCConfig,
    solver: core.SolverConfig,
    lam: jax.Array | None = None,
) -> core.JSolution:
    """:func:`jaxrace.solvers.solve` with ``solver.iterations`` iLQR iterations (module docstring). ``lam``:
    augmented-Lagrangian multipliers (N, ``NUM_CONSTRAINTS``) when ``solver.multipliers``, e.g.
    ``mpc.shift`` of the previous solution's :attr:`~jaxrace.solvers.core.JSolution.multipliers`; None for
    zeros. Ignored (taken as zeros) without ``solver.multipliers``; non-finite or negative entries are taken
    as 0."""
    with jax.named_scope("ilqr_solve"):
        N = cfg.horizon
        scale, v_prev, X0, V0 = core.warm_start(params, U_warm, vp, cfg)
        dtype = params.x0.dtype
        x0 = params.x0
        J0, P0 = merit_terms(X0, V0, params, vp, cfg, solver, lam)
        n_con = (N, core.NUM_CONSTRAINTS)
        if lam is None or not solver.multipliers:
            lam = jnp.zeros(n_con, dtype)
        elif lam.shape != n_con:
            raise ValueError(f"lam has shape {lam.shape}, expected (horizon, NUM_CONSTRAINTS) = {n_con}")
        else:
            lam = jnp.clip(jnp.where(jnp.isfinite(lam), lam, 0.0).astype(dtype), 0.0, solver.lam_max)
        alphas = jnp.asarray(solver.line_search, dtype)
        inf = jnp.asarray(jnp.inf, dtype)

        def iteration(carry, _):
            X, V, J, P, mu, n_acc, _ = carry
            derivs = _derivatives(X, V, params, scale, vp, cfg, solver, lam)
            k, K, dv = _backward(derivs, V, mu, solver)
            Xc, Vc = jax.vmap(lambda a: core.forward(a, X, V, k, K, x0, v_prev, scale, vp, cfg))(alphas)
            Jc, Pc = jax.vmap(lambda Xa, Va: merit_terms(Xa, Va, params, vp, cfg, solver, lam))(Xc, Vc)
            best, accept = core.choose(Xc, Vc, Jc, Pc, J, P)
            X_new = jnp.where(accept, Xc[best], X)
            V_new = jnp.where(accept, Vc[best], V)
            J_new = jnp.where(accept, Jc[best], J)
            P_new = jnp.where(accept, Pc[best], P)
            mu_new = jnp.where(accept, mu / solver.mu_factor, mu * solver.mu_factor)
            mu_new = jnp.clip(mu_new, solver.mu_min, solver.mu_max)
            expected = -(dv[0] + dv[1])
            expected = jnp.where(jnp.isfinite(expected), expected, inf)
            carry = (X_new, V_new, J_new, P_new, mu_new, n_acc + accept.astype(jnp.int32), expected)
            return carry, J_new + P_new

        init = (X0, V0, J0, P0, jnp.asarray(solver.mu_init, dtype), jnp.zeros((), jnp.int32), inf)
        (X, V, J, P, _, n_acc, expected), merits = jax.lax.scan(
            iteration, init, None, length=solver.iterations
        )
        g_sol = core.node_constraints(X, params, vp, cfg)
        if solver.multipliers:
            lam_new = lam + 2.0 * solver.w_penalty * core.row_weights(solver, dtype) * g_sol
            lam_new = jnp.clip(jnp.where(jnp.isfinite(lam_new), lam_new, 0.0), 0.0, solver.lam_max)
        else:
            lam_new = jnp.zeros(n_con, dtype)
        history = jnp.concatenate([(J0 + P0)[None], merits])
        return core.package(
            X, V, J, P, g_sol, scale, n_acc, expected, history, lam_new, jnp.zeros((), dtype), solver
        )

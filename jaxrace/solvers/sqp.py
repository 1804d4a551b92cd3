"""SQP real-time iteration for the Spatial Envelope MPC: condensed QP, solved by ADMM or an interior point
method; ``SolverConfig(method="sqp")`` of :func:`jaxrace.solvers.solve`, the training env's solver.

The problem and its pieces are :mod:`jaxrace.solvers.core`'s. Where the iLQR (:mod:`jaxrace.solvers.ilqr`)
prices the constraints by a penalty, each SQP iteration here solves a QP that holds their linearisation:

* **Linearise** along the rollout ``X̄`` of the warm start ``V̄`` (scaled inputs ``v = u / u_max``,
  :func:`jaxrace.solvers.core.local_model`): the augmented dynamics ``z_{k+1} = A_k z_k + B_k v_k``
  (``z = [x, v_prev]``), the stage costs' gradients and Hessians (``jax.hessian``), the constraints
  ``c_k + G_k dx_k <= 0`` at nodes 1..N (rows weighted as in :func:`jaxrace.solvers.core.row_weights`).
* **Convexify.** Every cost term depends on the position ``(px, py)`` (tube, avoidance, progress, J_ref),
  on ``vx`` (terminal speed, a ``max(0, .)^2``) or on the inputs (quadratic). The position block of each
  node's Hessian is projected onto the PSD cone in closed form (eigenvalues clipped at 0), the ``vx`` entry
  clipped at 0: the rest of the Hessian is already convex. A Levenberg-Marquardt term
  ``sqp_reg I + sqp_reg_rel diag(H)`` on the condensed Hessian keeps the step inside the region where the
  linearisation holds (the relative part scales with each input's own curvature: with the absolute term
  alone the late inputs, whose curvature is small, barely move and the plan's tail stays infeasible).
* **Condense** onto the ``2N`` input increments: ``dz_k = S_k dv`` with ``S_0 = 0``,
  ``S_{k+1} = A_k S_k + B_k E_k`` (``E_k`` selects ``dv_k``); the condensed Hessian is assembled from the
  stage Hessians' structure (:func:`condensed_hessian`: curvature in the positions and the inputs only), so
  the QP is::

      min_dv  1/2 dv^T H dv + g^T dv + sum_rows phi(c_j + a_j^T dv)    s.t.  -1 - v̄ <= dv <= 1 - v̄

  with ``phi(r) = l1 max(0, r) + q/2 max(0, r)^2`` (an exact penalty: for ``l1`` above the multipliers the
  QP holds every constraint it can hold, and it stays solvable when the linearisation is infeasible).
* **ADMM** (OSQP's splitting, ``z = A dv`` with ``A = [a_j^T rows normalised to unit length; I]``): the
  matrix ``H + sigma I + rho A^T A`` is factored once per SQP iteration and ``qp_iterations`` cheap
  iterations follow (over-relaxation ``admm_alpha``); the ``z``-update is the proximal map of ``phi`` on a
  constraint row and the projection onto the box on an input row. The dual variables of the constraint rows
  are returned in :attr:`~jaxrace.solvers.core.JSolution.multipliers` (per unit of the weighted constraint)
  and, shifted with the plan as the env does, warm-start the next solve.
* **or an interior point method** (``SolverConfig(qp_solver="ipm")``, :func:`qp_ipm`): Mehrotra's
  predictor-corrector on the QP with one elastic variable per row, ``ipm_iterations`` Newton steps with one
  ``2N x 2N`` Cholesky factor each. Dearer per QP than the ADMM's budget, but at its optimum on the problems
  where 50 ADMM iterations stop far from it (README, Benchmarks); it takes no warm start.
* **Step.** The QP's ``dv`` is applied as ``v̄ + alpha dv`` for every ``alpha`` of
  :attr:`~jaxrace.solvers.core.SolverConfig.line_search` and rolled out through the nonlinear RK4 model
  (inputs clipped to :func:`jaxrace.solvers.core.input_box`, :func:`jaxrace.solvers.core.clipped_rollout`);
  the candidate with the lowest merit ``J + sum phi(c)`` wins if it lowers the merit
  (:func:`jaxrace.solvers.core.choose`), otherwise the iterate stays; with ``acceptance="filter"`` only among
  the candidates that do not raise the constraint violation (:func:`jaxrace.solvers.core.filter_choose`). With
  :attr:`~jaxrace.solvers.core.SolverConfig.step_blend` the length is a softmin-weighted mean of the candidates'
  lengths instead (:func:`_blend`), continuous in the problem where the best one jumps. With several
  :attr:`~jaxrace.solvers.core.SolverConfig.trust_scales` the QP is solved once per scale of the
  Levenberg-Marquardt term (``vmap``) and the candidates of all of them compete. ``iterations`` SQP
  iterations per call (1 is the classical real-time iteration).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxrace import mpc, vehicle
from jaxrace.solvers import core

NX, NU = vehicle.STATE_DIM, vehicle.INPUT_DIM


def exact_penalty(c, solver: core.SolverConfig):
    """``phi(c) = l1 max(0, c) + q/2 max(0, c)^2`` elementwise, the QP's and the merit's constraint price."""
    viol = jnp.maximum(c, 0.0)
    return solver.l1_weight * viol + 0.5 * solver.w_penalty * viol * viol


def merit_parts(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig):
    """``(J, P, theta)``: :func:`jaxrace.solvers.core.objective`, the exact penalty ``sum phi(w_j g_j)`` and
    the weighted l1 violation ``theta = sum max(0, w_j g_j)``, over nodes 1..N. ``X`` (N+1, 8), ``V`` (N, 2)
    scaled inputs."""
    J = core.objective(X, V, params, vp, cfg)
    c = core.row_weights(solver, X.dtype) * core.node_constraints(X, params, vp, cfg)
    return J, jnp.sum(exact_penalty(c, solver)), jnp.sum(jnp.maximum(c, 0.0))


def merit_terms(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig):
    """``(J, P)`` of :func:`merit_parts`: the objective and the exact penalty, the merit ``J + P``."""
    return merit_parts(X, V, params, vp, cfg, solver)[:2]


def psd2(h):
    """Projection of a symmetric 2 x 2 matrix onto the PSD cone (eigenvalues clipped at 0), in closed form:
    with eigenvalues ``l1 >= l2``, ``h - l2 I = (l1 - l2) v1 v1^T``, so for ``l2 < 0 < l1`` the projection
    ``l1 v1 v1^T`` is ``l1 (h - l2 I) / (l1 - l2)``."""
    a, b, c = h[0, 0], 0.5 * (h[0, 1] + h[1, 0]), h[1, 1]
    mean, rad = 0.5 * (a + c), jnp.sqrt(0.25 * (a - c) ** 2 + b * b)
    l1, l2 = mean + rad, mean - rad
    hs = jnp.stack([jnp.stack([a, b]), jnp.stack([b, c])])
    eye = jnp.eye(2, dtype=h.dtype)
    rank1 = l1 * (hs - l2 * eye) / jnp.maximum(l1 - l2, 1e-30)
    return jnp.where(l2 >= 0.0, hs, jnp.where(l1 <= 0.0, jnp.zeros_like(hs), rank1))


def convexify(h):
    """The stage Hessian ``h`` (state first) with its position block ``[0:2, 0:2]`` projected onto the PSD cone
    and its ``vx`` entry clipped at 0 (module docstring)."""
    h = 0.5 * (h + h.T)
    h = h.at[0:2, 0:2].set(psd2(h[0:2, 0:2]))
    return h.at[3, 3].set(jnp.maximum(h[3, 3], 0.0))


STAGE_CURVED_STATES = 2  # the stage costs' state curvature sits in (px, py): module docstring, Convexify


def condensed_hessian(S, hs):
    """``sum_k T_k^T h_k T_k`` over the stages k = 0..N-1, ``T_k = d w_k / d dv = [S_k; E_k]``, from the
    sensitivities ``S`` (N+1, 10, 2N) and the stage Hessians ``hs`` (N, 12, 12) in ``w_k = [x_k, v_{k-1},
    v_k]``, using their structure (cheaper than the dense 12-row triple product):

    * every stage cost is a state cost plus :func:`jaxrace.mpc.input_cost`, so ``h_k`` has no state-input
      cross terms, and its state block is nonzero in ``(px, py)`` only (the tube, avoidance and J_ref terms;
      ``vx`` enters at the terminal node only): the state part is ``S_k[:2]^T h_k[:2, :2] S_k[:2]``;
    * ``v_{k-1}`` is ``dv_{k-1}`` itself (``S_k[8:10] = E_{k-1}``, and ``S_0 = 0``: ``u_prev`` is given),
      so the input part is block-tridiagonal: diagonal block ``j`` is ``h_j[vv] + h_{j+1}[v_prev v_prev]``,
      the block right of it ``h_{j+1}[v_prev v]``.

    ``tests/test_solvers_sqp.py`` checks it against the dense product on real problems."""
    N = hs.shape[0]
    p = STAGE_CURVED_STATES
    Sp = S[:N, :p]  # (N, 2, 2N)
    H = jnp.einsum("kai,kab,kbj->ij", Sp, hs[:, :p, :p], Sp)
    a = hs[:, NX : NX + NU, NX : NX + NU]  # v_{k-1} v_{k-1}
    b = hs[:, NX : NX + NU, NX + NU :]  # v_{k-1} v_k
    cc = hs[:, NX + NU :, NX + NU :]  # v_k v_k
    diag = cc + jnp.concatenate([a[1:], jnp.zeros_like(a[:1])], axis=0)  # (N, 2, 2)
    # Row j of ``upper``: block (j, j+1) = h_{j+1}[v_prev v].
    upper = jnp.concatenate([b[1:], jnp.zeros_like(b[:1])], axis=0)
    D = jnp.einsum("jab,jk->jakb", diag, jnp.eye(N, dtype=hs.dtype)).reshape(N * NU, N * NU)
    Up = jnp.einsum("jab,jk->jakb", upper, jnp.eye(N, k=1, dtype=hs.dtype)).reshape(N * NU, N * NU)
    Hin = D + Up + Up.T
    return H + Hin


def linearise(X, V, params: mpc.MPCParams, scale, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig):
    """The condensed QP at (X, V) (module docstring): ``H`` (2N, 2N), ``g`` (2N,), constraint rows ``Ca``
    (N, 14, 2N) and values ``c`` (N, 14) (weighted), for nodes 1..N."""
    N = cfg.horizon
    d = core.AUG_DIM
    dtype = X.dtype
    with jax.named_scope("sqp_linearise"):
        m = core.local_model(X, V, params, scale, vp, cfg, solver, curvature=convexify)
    with jax.named_scope("sqp_condense"):
        return _condense(m, N, d, dtype)


def _condense(m: core.LocalModel, N: int, d: int, dtype):
    """:func:`linearise`'s condensing of the local model ``m`` onto the input increments."""
    # Sensitivities S_k = d z_k / d dv (N+1, 10, 2N).
    n = NU * N
    E = jnp.eye(n, dtype=dtype).reshape(N, NU, n)  # E_k selects dv_k

    def sens(S, inp):
        A_k, B_k, E_k = inp
        S_next = A_k @ S + B_k @ E_k
        return S_next, S_next

    _, S_rest = jax.lax.scan(sens, jnp.zeros((d, n), dtype), (m.A, m.B, E))
    S = jnp.concatenate([jnp.zeros((1, d, n), dtype), S_rest], axis=0)

    T = jnp.concatenate([S[:N], E], axis=1)  # (N, 12, 2N): d w_k / d dv
    H = condensed_hessian(S, m.hs) + S[N, :NX].T @ m.hN @ S[N, :NX]
    g = jnp.einsum("kai,ka->i", T, m.gs) + S[N, :NX].T @ m.gN
    Ca = jnp.einsum("kjx,kxi->kji", m.G, S[1:, :NX])  # (N, 14, 2N)
    return 0.5 * (H + H.T), g, Ca, m.c


def qp_admm(H, g, Ca, c, lo, hi, y_rows, y_box, solver):
    """ADMM on the condensed QP (module docstring). ``Ca`` (m, n) constraint rows with values ``c`` (m,)
    (``c + Ca dv <= 0`` priced by :func:`exact_penalty`), box ``lo <= dv <= hi`` (n,), warm-start duals
    ``y_rows`` (m,) per unit of ``c`` and ``y_box`` (n,). Returns ``(dv, y_rows, y_box, residual)``:
    ``residual`` is the ADMM's primal residual on the constraint rows (OSQP's convergence measure): the
    largest gap between a row's linearised value at the returned ``dv`` and the split variable at which its
    price was taken, in the row's weighted units (edge rows: multiples of ``edge_scale``). It vanishes as the
    iterations converge; a large one says the fixed budget stopped short, and the step may cross rows the
    QP's solution holds. (On a QP whose rows cannot all hold it falls slowly, while the multipliers of the
    violated rows build up.)"""
    dtype = H.dtype
    n = H.shape[0]
    # Jacobi scaling of the variables (dv = D x): unit diagonal of the Hessian; boxes stay boxes.
    D = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(H), 1e-9))
    Hs = D[:, None] * H * D[None, :]
    gs = D * g
    Cs = Ca * D[None, :]
    lo, hi = lo / D, hi / D
    norms = jnp.sqrt(jnp.sum(Cs * Cs, axis=1))
    nrm = jnp.maximum(norms, 1e-6)
    As = Cs / nrm[:, None]  # unit rows
    b = -c / nrm  # scaled: As x <= b
    # phi in scaled units: l1 * nrm * t + q/2 * nrm^2 * t^2
    a1 = solver.l1_weight * nrm
    q2 = solver.w_penalty * nrm * nrm
    rho = solver.admm_rho
    sigma = 1e-6
    K = Hs + (sigma + rho) * jnp.eye(n, dtype=dtype) + rho * As.T @ As
    L = jnp.linalg.cholesky(K)
    Linv = jax.scipy.linalg.solve_triangular(L, jnp.eye(n, dtype=dtype), lower=True)
    Kinv = Linv.T @ Linv
    al = solver.admm_alpha
    g = gs

    yr0 = y_rows * nrm
    x0 = jnp.zeros(n, dtype)
    zr0 = jnp.zeros_like(b)
    zb0 = jnp.clip(x0, lo, hi)
    y_box = y_box * D  # the duals of the box on x = dv / D

    def it(carry, _):
        x, zr, zb, yr, yb = carry
        rhs = sigma * x - g + As.T @ (rho * zr - yr) + (rho * zb - yb)
        xt = Kinv @ rhs
        zr_t, zb_t = As @ xt, xt
        x_new = al * xt + (1.0 - al) * x
        zr_rel = al * zr_t + (1.0 - al) * zr
        zb_rel = al * zb_t + (1.0 - al) * zb
        vr = zr_rel + yr / rho
        soft = jnp.maximum(b, (rho * vr + q2 * b - a1) / (q2 + rho))
        zr_new = jnp.where(vr <= b, vr, soft)
        zb_new = jnp.clip(zb_rel + yb / rho, lo, hi)
        yr_new = yr + rho * (zr_rel - zr_new)
        yb_new = yb + rho * (zb_rel - zb_new)
        return (x_new, zr_new, zb_new, yr_new, yb_new), None

    (x, zr, zb, yr, yb), _ = jax.lax.scan(it, (x0, zr0, zb0, yr0, y_box), None, length=solver.qp_iterations)
    x = jnp.clip(x, lo, hi)
    residual = jnp.max(nrm * jnp.abs(As @ x - zr))
    return D * x, yr / nrm, yb / D, residual


def qp_ipm(H, g, Ca, c, lo, hi, solver):
    """Mehrotra's predictor-corrector primal-dual interior point method on the same QP as :func:`qp_admm`,
    for ``solver.qp_solver == "ipm"``: ``solver.ipm_iterations`` iterations, two solves with one Cholesky
    factor each. The exact penalty is written with elastic variables ``t`` (one per row)::

        min  1/2 x^T H x + g^T x + sum_j (l1 t_j + q/2 t_j^2)   s.t.  c + Ca x <= t,  t >= 0,  lo <= x <= hi

    in the Jacobi-scaled variables of :func:`qp_admm` (rows unnormalised: in the units of the weighted
    constraint). The ``t``, the rows' slacks and their duals enter the Newton system diagonally, so each
    iteration solves one ``n x n`` system ``(H + Ca^T M Ca + Z_box / S_box) dx = r``, ``M`` diagonal. An
    interior point method does not warm-start, so it takes no duals; it reaches the QP's optimum in a fixed,
    small number of iterations where the ADMM's fixed budget can stop far from it on the hard problems (README,
    Benchmarks). Returns ``(dv, y_rows, y_box, gap)`` as :func:`qp_admm`, with the duality gap (the sum of
    the complementarity products) in place of the ADMM's residual: in units of the QP's objective, it bounds
    how far the objective is above its optimum once the linear residuals have vanished (each iteration shrinks
    them by its step's ``1 - alpha``; the primal residual says nothing here, it is ~1e-5 after 8 iterations
    on the Thunderhill problems whose objective is still far off). A step that would make the iterate
    non-finite is not taken."""
    dtype = H.dtype
    n, m = H.shape[0], Ca.shape[0]
    D = 1.0 / jnp.sqrt(jnp.maximum(jnp.diag(H), 1e-9))
    Hs = D[:, None] * H * D[None, :]
    gs = D * g
    A = Ca * D[None, :]
    b = -c
    lo, hi = lo / D, hi / D
    l1 = jnp.asarray(solver.l1_weight, dtype)
    q = jnp.asarray(solver.w_penalty, dtype)
    eta = jnp.asarray(0.99, dtype)  # fraction to the boundary
    eye = jnp.eye(n, dtype=dtype)

    # Start: inputs a quarter of the box inside it, every row's slack and elastic variable at least 1, the
    # elastic duals splitting the row's price (l1 + q t), so the t-rows of the KKT system hold.
    width = hi - lo
    x = jnp.clip(jnp.zeros(n, dtype), lo + 0.25 * width, hi - 0.25 * width)
    r0 = A @ x - b
    t = jnp.maximum(r0, 0.0) + 1.0
    s = t - r0
    z = 0.5 * (l1 + q * t)
    y = z
    zl = jnp.ones(n, dtype)
    zh = jnp.ones(n, dtype)
    n_comp = 2 * (m + n)

    def max_step(v, dv):
        ratio = jnp.where(dv < 0.0, -v / jnp.where(dv < 0.0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio))

    def it(carry, _):
        x, t, s, z, y, zl, zh = carry
        sl, sh = x - lo, hi - x
        rx = Hs @ x + gs + A.T @ z - zl + zh
        rt = l1 + q * t - z - y
        rp = A @ x - t + s - b
        W = z / s
        Qd = q + y / t
        M = W * Qd / (Qd + W)
        K = Hs + A.T @ (M[:, None] * A) + jnp.diag(zl / sl + zh / sh) + 1e-9 * eye
        L = jnp.linalg.cholesky(K)

        def direction(rsz, rty, rl, rh):
            e = W * rp + rsz / s - rt + rty / t
            f = W * rp + rsz / s - W * e / (Qd + W)
            rhs = -rx - A.T @ f + rl / sl - rh / sh
            dx = jax.scipy.linalg.cho_solve((L, True), rhs)
            Adx = A @ dx
            dt = (W * Adx + e) / (Qd + W)
            dz = W * (Adx - dt + rp) + rsz / s
            ds = (rsz - s * dz) / z
            dy = (rty - y * dt) / t
            dzl = (rl - zl * dx) / sl
            dzh = (rh + zh * dx) / sh
            return dx, dt, ds, dz, dy, dzl, dzh

        def step_length(d):
            dx, dt, ds, dz, dy, dzl, dzh = d
            prim = jnp.minimum(jnp.minimum(max_step(s, ds), max_step(t, dt)),
                               jnp.minimum(max_step(sl, dx), max_step(sh, -dx)))  # fmt: skip
            dual = jnp.minimum(jnp.minimum(max_step(z, dz), max_step(y, dy)),
                               jnp.minimum(max_step(zl, dzl), max_step(zh, dzh)))  # fmt: skip
            return jnp.minimum(prim, dual)

        mu = (s @ z + t @ y + sl @ zl + sh @ zh) / n_comp
        aff = direction(-s * z, -t * y, -sl * zl, -sh * zh)
        a_aff = step_length(aff)
        dx, dt, ds, dz, dy, dzl, dzh = aff
        mu_aff = ((s + a_aff * ds) @ (z + a_aff * dz) + (t + a_aff * dt) @ (y + a_aff * dy)
                  + (sl + a_aff * dx) @ (zl + a_aff * dzl) + (sh - a_aff * dx) @ (zh + a_aff * dzh)) / n_comp  # fmt: skip
        sm = (mu_aff / mu) ** 3 * mu
        d = direction(
            sm - s * z - ds * dz, sm - t * y - dt * dy, sm - sl * zl - dx * dzl, sm - sh * zh + dx * dzh
        )
        a = eta * step_length(d)
        new = tuple(v + a * dv for v, dv in zip(carry, d))
        ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in new]))
        return tuple(jnp.where(ok, v_new, v) for v_new, v in zip(new, carry)), None

    (x, t, s, z, y, zl, zh), _ = jax.lax.scan(it, (x, t, s, z, y, zl, zh), None, length=solver.ipm_iterations)
    gap = s @ z + t @ y + (x - lo) @ zl + (hi - x) @ zh
    x = jnp.clip(x, lo, hi)
    return D * x, z, (zh - zl) / D, gap


def _blend(dv, alphas, Xc, Vc, Jc, Pc, Tc, M, best, accept, cand, merit_of, solver):
    """:attr:`~jaxrace.solvers.core.SolverConfig.step_blend`'s soft choice of the step length among the
    candidates ``(Xc, Vc, Jc, Pc, Tc)`` of the step ``dv`` at the lengths ``alphas``, the iterate's merit
    ``M``, the hard choice ``(best, accept)``. The blended step is appended as one more candidate; returns
    the candidates and ``(best, accept)`` among them: the blend if it lowers ``M``, else the hard choice."""
    Mc = Jc + Pc
    good = jnp.isfinite(Mc)
    m_best = jnp.min(jnp.where(good, Mc, jnp.inf))
    gain = jnp.maximum(M - m_best, 1e-12)
    logits = jnp.where(good, -(Mc - m_best) / (solver.step_blend * gain), -jnp.inf)
    w = jax.nn.softmax(logits)
    a = jnp.sum(jnp.where(good, w * alphas, 0.0))
    Xb, Vb = cand(dv, a)
    Jb, Pb, Tb = merit_of(Xb, Vb)
    take = jnp.isfinite(Jb + Pb) & (Jb + Pb < M) & jnp.all(jnp.isfinite(Vb))
    cat = lambda c, b: jnp.concatenate([c, b[None]], axis=0)  # noqa: E731
    Xc, Vc, Jc, Pc, Tc = cat(Xc, Xb), cat(Vc, Vb), cat(Jc, Jb), cat(Pc, Pb), cat(Tc, Tb)
    n = alphas.shape[0]
    return Xc, Vc, Jc, Pc, Tc, jnp.where(take, n, best), take | accept


def solve(
    params: mpc.MPCParams, U_warm, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig, lam=None
) -> core.JSolution:
    """:func:`jaxrace.solvers.solve` with ``solver.iterations`` SQP iterations (module docstring). ``lam``:
    (N, ``NUM_DUALS``) QP duals of the previous solve (shifted), or None for zeros; non-finite entries are
    taken as 0."""
    with jax.named_scope("sqp_solve"):
        N = cfg.horizon
        scale, v_prev, X0, V0 = core.warm_start(params, U_warm, vp, cfg)
        dtype = params.x0.dtype
        x0 = params.x0
        J0, P0, T0 = merit_parts(X0, V0, params, vp, cfg, solver)
        shape = (N, core.NUM_DUALS)
        if lam is None:
            lam = jnp.zeros(shape, dtype)
        elif lam.shape != shape:
            raise ValueError(f"lam has shape {lam.shape}, expected (horizon, NUM_DUALS) = {shape}")
        lam = jnp.where(jnp.isfinite(lam), lam, 0.0).astype(dtype)
        alphas = jnp.asarray(solver.line_search, dtype)
        trust = jnp.asarray(solver.trust_scales, dtype)
        inf = jnp.asarray(jnp.inf, dtype)
        ncon = core.NUM_CONSTRAINTS

        def iteration(carry, _):
            X, V, J, P, T, lam, n_acc, _, res = carry
            H, g, Ca, c = linearise(X, V, params, scale, vp, cfg, solver)
            eye = jnp.eye(H.shape[0], dtype=dtype)
            reg = solver.sqp_reg * eye + solver.sqp_reg_rel * jnp.diag(jnp.diag(H))
            lo = (-1.0 - V).reshape(-1)
            hi = (1.0 - V).reshape(-1)
            y_rows = jnp.clip(lam[:, :ncon], 0.0, None).reshape(-1)
            y_box = lam[:, ncon:].reshape(-1)

            def qp(t):
                args = (H + t * reg, g, Ca.reshape(N * ncon, -1), c.reshape(-1), lo, hi)
                if solver.qp_solver == "ipm":
                    return qp_ipm(*args, solver)
                return qp_admm(*args, y_rows, y_box, solver)

            # One QP per trust scale. A single one is called directly: under an outer vmap (the env's lanes)
            # a vmap over a size-1 axis made the ADMM's matrix-vector products markedly slower on XLA:CPU.
            with jax.named_scope("sqp_qp"):
                if trust.shape[0] == 1:
                    dvs, yrs, ybs, ress = (a[None] for a in qp(trust[0]))
                else:
                    dvs, yrs, ybs, ress = jax.vmap(qp)(trust)

            def cand(dv, a):
                return core.clipped_rollout(X, V + a * dv.reshape(N, NU), x0, v_prev, scale, vp, cfg)

            # Candidates (trust scale, step length), flattened trust-major, in one vmap.
            na = alphas.shape[0]
            with jax.named_scope("sqp_line_search"):
                Xc, Vc = jax.vmap(cand)(jnp.repeat(dvs, na, axis=0), jnp.tile(alphas, trust.shape[0]))

                def merit_of(Xa, Va):
                    return merit_parts(Xa, Va, params, vp, cfg, solver)

                Jc, Pc, Tc = jax.vmap(merit_of)(Xc, Vc)
                if solver.acceptance == "filter":
                    best, accept = core.filter_choose(Xc, Vc, Jc, Pc, Tc, J, P, T, solver)
                else:
                    best, accept = core.choose(Xc, Vc, Jc, Pc, J, P)
                if solver.step_blend > 0:  # one QP (checked in SolverConfig): a soft choice of its step
                    Xc, Vc, Jc, Pc, Tc, best, accept = _blend(
                        dvs[0], alphas, Xc, Vc, Jc, Pc, Tc, J + P, best, accept, cand, merit_of, solver
                    )
            q = jnp.minimum(
                best // na, trust.shape[0] - 1
            )  # the winning candidate's QP (a blend: the one QP)
            dv, yr, yb = dvs[q], yrs[q], ybs[q]
            lam_new = jnp.concatenate([yr.reshape(N, ncon), yb.reshape(N, NU)], axis=1)
            Hq = H + trust[q] * reg
            pred = g @ dv + 0.5 * dv @ (Hq @ dv)
            carry = (
                jnp.where(accept, Xc[best], X),
                jnp.where(accept, Vc[best], V),
                jnp.where(accept, Jc[best], J),
                jnp.where(accept, Pc[best], P),
                jnp.where(accept, Tc[best], T),
                jnp.where(jnp.isfinite(lam_new), lam_new, 0.0),
                n_acc + accept.astype(jnp.int32),
                jnp.where(jnp.isfinite(pred), -pred, inf),
                jnp.maximum(res, jnp.where(jnp.isfinite(ress[q]), ress[q], inf)),
            )
            return carry, carry[2] + carry[3]

        init = (X0, V0, J0, P0, T0, lam, jnp.zeros((), jnp.int32), inf, jnp.zeros((), dtype))
        (X, V, J, P, _, lam_out, n_acc, expected, qp_res), merits = jax.lax.scan(
            iteration, init, None, length=solver.iterations, unroll=solver.iterations == 1
        )
        g_sol = core.node_constraints(X, params, vp, cfg)
        history = jnp.concatenate([(J0 + P0)[None], merits])
        return core.package(
            X, V, J, P, g_sol, scale, n_acc, jnp.abs(expected), history, lam_out, qp_res, solver
        )

"""Fixed-iteration JAX solver for the Spatial Envelope MPC of :mod:`jaxrace.mpc` (training's MPC, both cars).

The problem is exactly :func:`jaxrace.mpc.total_cost` subject to the RK4 single-track model, the path
constraints of :func:`jaxrace.mpc.path_constraints` and the state / input bounds of
:func:`jaxrace.mpc.state_bounds` / :func:`jaxrace.mpc.input_bounds`. It is solved by single-shooting
iterative LQR (DDP without the dynamics' second derivatives):

* **Decision variables** are the inputs scaled by their bounds, ``v_k = u_k / u_max`` in ``[-1, 1]^2``
  (``u_max = [steer_rate_max, jerk_max]``), so both inputs share one regularisation scale.
* **Augmented state.** ``J_smooth`` couples ``u_k`` to ``u_{k-1}``; the previous (scaled) input rides along
  in the state, ``z_k = [x_k, v_{k-1}]`` (10,), ``z_{k+1} = [RK4(x_k, u_k), v_k]``, ``v_{-1} = u_prev/u_max``.
* **Stage costs** ``l_k(z_k, v_k)`` for k = 0..N-1 and ``l_N(z_N)`` regroup the terms of
  :func:`jaxrace.mpc.total_cost` per node (``node_cost`` and ``reference_cost`` at x_k for k >= 1,
  ``input_cost`` of interval k, ``progress_cost`` and, with ``v_term``, ``terminal_cost`` at N) plus the constraint penalty
  ``P(x_k) = w_pen sum_j max(0, g_j(x_k))^2`` at nodes 1..N; :func:`merit` sums them and a test checks the
  sum against :func:`jaxrace.mpc.total_cost`. The smooth terms enter the backward pass with their full
  Hessians (``jax.hessian``, 12 x 12); the linear terminal progress term and the non-convex tube/avoidance
  terms make them indefinite, which the Levenberg–Marquardt shift on ``Q_vv`` absorbs. The penalty enters
  in Gauss–Newton form ``2 w_pen G^T diag(g > -margin) G`` (``G = dg/dx``), counting constraints within
  ``hessian_margin`` of activation so a step does not run blindly into a constraint the model cannot see.
* **Dynamics Jacobians** come from the chain rule through the RK4 stage points (:func:`rk4_jacobian`,
  tested against finite differences of :func:`jaxrace.vehicle.rk4_step`): the same numbers as
  ``jax.jacfwd`` of the integrator, compiling about 4x faster.
* **Constraints.** Input bounds exactly, by projection: the backward pass fixes an input component whose
  Newton step leaves the box at the bound and re-solves for the other (box-DDP on a 2-D box); the forward
  pass clips. Path constraints and state bounds as quadratic penalties, each ``g`` in normalised units
  (path constraints as :func:`jaxrace.mpc.path_constraints` returns them: slip angles in rad, Fx in m g,
  track edges in ``edge_scale``;
  state bounds divided by the bound's magnitude). Opt-in (:attr:`SolverConfig.multipliers`): an augmented
  Lagrangian whose multipliers the caller carries from control step to control step (the env shifts them
  with the plan, :attr:`jaxrace.env.CarState.lam_warm`), and a weight on the friction rows
  (:attr:`SolverConfig.friction_weight`). Both are off in :class:`SolverConfig`'s defaults and on in
  :func:`training_config`, the training env's solver.
* **Backward pass** (Riccati recursion of the quadratic model, ``V'`` the next node's value)::

      Q_z  = l_z + A^T V'_z          Q_v  = l_v + B^T V'_z
      Q_zz = l_zz + A^T V'_zz A      Q_vv = l_vv + B^T V'_zz B      Q_vz = l_vz + B^T V'_zz A
      H    = Q_vv + (mu + max(0, eps - lambda_min(Q_vv))) I              (positive definite)
      k    = -H^-1 Q_v,  K = -H^-1 Q_vz                                 (box-projected, see above)
      V_z  = Q_z + K^T H k + K^T Q_v + Q_vz^T k
      V_zz = Q_zz + K^T H K + K^T Q_vz + Q_vz^T K

* **Forward pass / line search.** ``v_k = clip(v̄_k + alpha k_k + K_k (z_k - z̄_k), -1, 1)`` rolled out with
  RK4 for every ``alpha`` of :attr:`SolverConfig.line_search` at once (``vmap``); the best finite candidate
  is taken if it lowers the merit ``J + P``, otherwise the iterate is kept and ``mu`` grows. The merit of the
  returned solution is therefore never above the warm start's.

``SolverConfig(method="sqp")`` solves the same problem by the SQP real-time iteration of :mod:`jaxrace.sqp`
instead (a condensed QP per iteration that holds the linearised constraints, solved by ADMM), behind the same
:func:`solve`; :func:`training_config`, the training env's solver, uses it.

Everything is pure JAX with fixed shapes: :func:`solve` is one problem (``jax.vmap`` it over envs) and
:data:`solve_jit` is ``jax.jit(solve, static_argnames=("cfg", "solver"))``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jaxrace import backend, mpc, vehicle

XP = backend.JAX  # the backend namespace of jaxrace.mpc / jaxrace.vehicle for JAX arrays

AUG_DIM = vehicle.STATE_DIM + vehicle.INPUT_DIM  # z = [x (8), v_prev (2)]
# len(constraint_values(...)): the path constraints, then 6 state bounds
NUM_CONSTRAINTS = mpc.NUM_PATH_CONSTRAINTS + 6
NUM_FRICTION = 6  # the first rows of mpc.path_constraints: 4 slip angle, 2 Fx


METHODS = ("ilqr", "sqp")


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Iteration budget, regularisation, line search and penalties of :func:`solve` (hashable, static).

    Attributes:
      iterations: iLQR iterations per call (fixed: the graph is a ``lax.scan`` of this length). 3 suffices
        warm-started from the shifted previous plan (real-time iteration); use 20+ from a cold start.
      line_search: step sizes ``alpha`` tried in parallel in every forward pass (best one wins).
      mu_init: initial Levenberg–Marquardt shift of ``Q_vv`` in scaled-input units [-].
      mu_min, mu_max: bounds of the shift [-].
      mu_factor: factor by which the shift shrinks after an accepted step and grows after a rejected one.
      eig_floor: smallest eigenvalue ``eps`` kept in ``Q_vv`` before the shift [-].
      w_penalty: weight ``w_pen`` of the quadratic constraint penalty ``w_pen max(0, g)^2`` [-].
      hessian_margin: constraints with ``g > -hessian_margin`` (normalised units) get Gauss–Newton curvature
        although inactive; a trust region along constraint normals. 0.01 improves 3-iteration solves (mean
        gap 1.05 -> 0.69 on a circle closed loop) but slows the last digits of long solves, so
        :func:`cold_config` uses 0.
      tol: relative tolerance for :attr:`JSolution.converged`: the last model-predicted decrease is at most
        ``tol (1 + |J + P|)``.
      multipliers: augmented Lagrangian instead of the pure quadratic penalty. The penalty becomes
        ``P = 1/(2 rho) sum (max(0, lam + rho c)^2 - lam^2)`` (``rho = 2 w_pen``, ``c = w_j g_j`` the weighted
        constraint) with multipliers ``lam`` (N, :data:`NUM_CONSTRAINTS`) for nodes 1..N passed in by the
        caller; after the iterations they take one first-order step ``lam <- clip(lam + rho c, 0,
        lam_max)`` (:attr:`JSolution.multipliers`). Carried from control step to control step (shifted with
        the plan, as the env does), a constraint that stays violated builds up its multiplier, so the
        constraint is met without the huge ``w_pen`` that makes 3-iteration steps stiff. With ``lam = 0``
        the penalty equals the quadratic one.
      lam_max: upper bound of a multiplier [-] (a bounded price for an infeasible plan).
      friction_weight: weight ``w_j`` of the 6 friction rows (slip angles, Fx) against the track-edge and
        state-bound rows (weight 1) in the penalty; the feasible set is unchanged. The rows come in
        different units (rad, m g, ``edge_scale``), so with weight 1 a 0.05 rad slip violation costs what a
        0.5 cm edge violation does.
      method: ``"ilqr"`` (this module) or ``"sqp"`` (:mod:`jaxrace.sqp`: one condensed QP per iteration,
        ``iterations`` of them per call). The fields below apply to ``"sqp"`` only; ``line_search``,
        ``w_penalty``, ``friction_weight`` and ``tol`` to both.
      qp_iterations: ADMM iterations per QP (fixed).
      admm_rho: ADMM penalty parameter on the Jacobi-scaled QP (unit Hessian diagonal) [-]; 0.1 converged
        fastest on Thunderhill problems.
      admm_alpha: ADMM over-relaxation in (0, 2).
      l1_weight: ``l1`` of the exact penalty ``l1 max(0, c) + w_penalty/2 max(0, c)^2`` of each weighted
        constraint row ``c`` in the QP and the merit [-].
      sqp_reg: Levenberg term ``sqp_reg I`` added to the condensed Hessian [-].
      sqp_reg_rel: Marquardt term ``sqp_reg_rel diag(H)`` added to it [-]: damps every input in proportion to
        its own curvature (an absolute term alone freezes the late inputs, whose curvature is small, and
        the horizon's tail then cannot leave a violated limit).
      trust_scales: factors ``t`` by which the Levenberg-Marquardt term is multiplied in the QPs one SQP
        iteration solves side by side (``vmap``): one QP per factor, each step tried at every ``line_search``
        length, and the candidate of lowest merit wins. A larger factor is a smaller trust region, bent
        towards the diagonally scaled gradient; a line search only shortens the Newton step, whose
        direction the linearisation gets wrong when the warm start is far from feasible. ``(1.0,)`` is one QP.
      qp_solver: ``"admm"`` (:func:`jaxrace.sqp.qp_admm`: ``qp_iterations`` cheap iterations, warm-started
        from the previous solve's duals) or ``"ipm"`` (:func:`jaxrace.sqp.qp_ipm`: ``ipm_iterations``
        interior point iterations with one Cholesky factor each, no warm start, to the QP's optimum).
      ipm_iterations: interior point iterations per QP (fixed).
    """

    iterations: int = 3
    line_search: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03)
    mu_init: float = 1.0
    mu_min: float = 1e-6
    mu_max: float = 1e4
    mu_factor: float = 4.0
    eig_floor: float = 1e-6
    w_penalty: float = 1e3
    hessian_margin: float = 0.01
    tol: float = 1e-4
    multipliers: bool = False
    lam_max: float = 1e4
    friction_weight: float = 1.0
    method: str = "ilqr"
    qp_iterations: int = 50
    admm_rho: float = 0.1
    admm_alpha: float = 1.6
    l1_weight: float = 100.0
    sqp_reg: float = 0.01
    sqp_reg_rel: float = 1.0
    trust_scales: tuple[float, ...] = (1.0,)
    qp_solver: str = "admm"
    ipm_iterations: int = 20

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError(f"SolverConfig.iterations must be >= 1, got {self.iterations}")
        if not self.line_search or any(not 0.0 < a <= 1.0 for a in self.line_search):
            raise ValueError(f"SolverConfig.line_search must be step sizes in (0, 1], got {self.line_search}")
        if not 0.0 < self.mu_min <= self.mu_init <= self.mu_max:
            raise ValueError(
                f"SolverConfig needs 0 < mu_min <= mu_init <= mu_max, got {self.mu_min}, {self.mu_init}, "
                f"{self.mu_max}"
            )
        if self.mu_factor <= 1.0:
            raise ValueError(f"SolverConfig.mu_factor must be > 1, got {self.mu_factor}")
        if self.w_penalty < 0 or self.eig_floor < 0 or self.tol < 0:
            raise ValueError("SolverConfig.w_penalty, eig_floor and tol must be >= 0")
        if self.multipliers and not self.w_penalty > 0:
            raise ValueError(f"SolverConfig.multipliers needs w_penalty > 0, got {self.w_penalty}")
        if self.method not in METHODS:
            raise ValueError(f"SolverConfig.method must be one of {METHODS}, got {self.method!r}")
        if self.qp_solver not in ("admm", "ipm"):
            raise ValueError(f"SolverConfig.qp_solver must be 'admm' or 'ipm', got {self.qp_solver!r}")
        if self.ipm_iterations < 1:
            raise ValueError(f"SolverConfig.ipm_iterations must be >= 1, got {self.ipm_iterations}")
        if self.qp_iterations < 1:
            raise ValueError(f"SolverConfig.qp_iterations must be >= 1, got {self.qp_iterations}")
        if not self.admm_rho > 0 or not 0.0 < self.admm_alpha < 2.0:
            raise ValueError(
                f"SolverConfig needs admm_rho > 0 and 0 < admm_alpha < 2, got {self.admm_rho}, {self.admm_alpha}"
            )
        if (
            self.l1_weight < 0
            or self.sqp_reg < 0
            or self.sqp_reg_rel < 0
            or not self.sqp_reg + self.sqp_reg_rel > 0
        ):
            raise ValueError(
                "SolverConfig needs l1_weight, sqp_reg, sqp_reg_rel >= 0 and sqp_reg + sqp_reg_rel > 0, got "
                f"{self.l1_weight}, {self.sqp_reg}, {self.sqp_reg_rel}"
            )
        if not self.trust_scales or any(not t > 0 for t in self.trust_scales):
            raise ValueError(f"SolverConfig.trust_scales must be factors > 0, got {self.trust_scales}")
        if not self.lam_max > 0 or not self.friction_weight > 0:
            raise ValueError(
                f"SolverConfig.lam_max and friction_weight must be > 0, got {self.lam_max}, {self.friction_weight}"
            )


def realtime_config(**overrides) -> SolverConfig:
    """Warm-started real-time iteration: 3 iterations per control step."""
    return SolverConfig(**overrides)


def training_config(**overrides) -> SolverConfig:
    """The training env's solver (:class:`jaxrace.env.EnvConfig` default, both cars): the SQP real-time
    iteration of :mod:`jaxrace.sqp` (one condensed QP per control step, 50 ADMM iterations, its duals carried
    from control step to control step). Chosen on Thunderhill closed loops without an opponent against the
    3-iteration iLQR with the augmented Lagrangian (:func:`ilqr_training_config`, the previous default); the
    measurements are in the README (Benchmarks, fidelity)."""
    return SolverConfig(**{"method": "sqp", "iterations": 1, **overrides})


def ilqr_training_config(**overrides) -> SolverConfig:
    """The 3-iteration iLQR real-time iteration with the augmented Lagrangian (multipliers carried from
    control step to control step) and the friction rows weighted 30: the training solver of the policies
    before ``paper_v9``."""
    return SolverConfig(**{"multipliers": True, "friction_weight": 30.0, **overrides})


def cold_config(**overrides) -> SolverConfig:
    """A cold start (zero inputs, first step of an episode): 25 iterations."""
    return SolverConfig(**{"iterations": 30, "hessian_margin": 0.0, **overrides})


def num_multipliers(solver: SolverConfig) -> int:
    """Width of the multiplier array :func:`solve` takes and returns per node: :data:`NUM_CONSTRAINTS` for
    the iLQR, the constraint rows and the two input-box rows (:data:`jaxrace.sqp.NUM_DUALS`) for the SQP."""
    return NUM_CONSTRAINTS + (vehicle.INPUT_DIM if solver.method == "sqp" else 0)


@struct.dataclass
class JSolution:
    """Result of one :func:`solve`.

    Attributes:
      U: optimised inputs (N, 2) ``[delta_dot (rad/s), jx (m/s^3)]``, inside the input bounds.
      X: their RK4 rollout from ``x0`` (N+1, 8).
      cost: :func:`jaxrace.mpc.total_cost` of (X, U) [-], without the penalty.
      penalty: constraint penalty ``w_pen sum max(0, g)^2`` over nodes 1..N [-].
      max_violation: largest normalised constraint violation ``max(0, g)`` over nodes 1..N [-].
      iters: number of iterations whose step was accepted.
      converged: the last iteration's model-predicted decrease was below ``tol (1 + |J + P|)``.
      finite: all of X, U, cost and penalty are finite (False only for a non-finite ``x0``/params; U is then
        still finite and inside the input bounds: the warm start, non-finite entries zeroed, clipped).
      merit_history: ``J + P`` of the warm start and after each iteration (iterations + 1,), non-increasing.
      multipliers: the updated augmented-Lagrangian multipliers (N, :data:`NUM_CONSTRAINTS`) for nodes 1..N
        (:attr:`SolverConfig.multipliers`; zeros without it), finite and in ``[0, lam_max]``.
      qp_residual: ``method="sqp"``: how far the fixed budget of QP iterations stopped from the QP's
        solution, the largest over the SQP iterations (of each iteration's QP whose step was tried). With
        ``qp_solver="admm"`` the ADMM's primal residual in weighted constraint units
        (:func:`jaxrace.sqp.qp_admm`); with ``"ipm"`` the interior point method's duality gap in units of the
        QP's objective (:func:`jaxrace.sqp.qp_ipm`). 0 for the iLQR, which solves no QP.
    """

    U: jax.Array
    X: jax.Array
    cost: jax.Array
    penalty: jax.Array
    max_violation: jax.Array
    iters: jax.Array
    converged: jax.Array
    finite: jax.Array
    merit_history: jax.Array
    multipliers: jax.Array
    qp_residual: jax.Array

    @property
    def ok(self):
        """``finite & converged``."""
        return jnp.logical_and(self.finite, self.converged)

    @property
    def stalled(self):
        """``finite & (iters == 0)``: no iteration was accepted (every step length raised the merit), so the
        warm start was kept and its first input is applied; the real-time iteration's silent fallback, counted
        by the env (``mpc_stall_*``) and the benchmark (``stalled_steps_pct``)."""
        return jnp.logical_and(self.finite, jnp.asarray(self.iters) == 0)


# --------------------------------------------------------------------------------------------------------
# The problem, per node (all terms through jaxrace.mpc)
# --------------------------------------------------------------------------------------------------------


def input_scale(vp: vehicle.VehicleParams):
    """``u_max = [steer_rate_max, jerk_max]`` (2,): physical input = scaled input * u_max."""
    return jnp.stack([jnp.asarray(vp.steer_rate_max), jnp.asarray(vp.jerk_max)]).astype(jnp.float32)


def constraint_values(x_k, lin_k, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """Normalised inequalities ``g(x_k) <= 0`` of one node (14,): the eight path constraints of
    :func:`jaxrace.mpc.path_constraints` (friction, and the track edges of the node's frame ``lin_k``), then ``vx >= v_min``, ``vx <= v_max``, ``|delta| <= steer_max``
    (two), ``ax >= ax_min``, ``ax <= ax_max``, divided by v_max, steer_max, |ax_min|, ax_max [-]."""
    g_path = mpc.path_constraints(x_k, lin_k, vp, cfg, XP)
    lo, hi = mpc.state_bounds(vp, cfg)
    # Scales: v_max for both speed bounds (v_min may be 0), the bound itself for steering and acceleration.
    scales = {3: (vp.v_max, vp.v_max), 6: (vp.steer_max, vp.steer_max), 7: (-vp.ax_min, vp.ax_max)}
    g_box = []
    for i, (s_lo, s_hi) in scales.items():
        g_box.append((lo[i] - x_k[i]) / s_lo)
        g_box.append((x_k[i] - hi[i]) / s_hi)
    return jnp.stack([jnp.asarray(g, x_k.dtype) for g in g_path + g_box])


def row_weights(solver: SolverConfig, dtype=jnp.float32):
    """Penalty weights ``w_j`` (:data:`NUM_CONSTRAINTS`,) of the rows of :func:`constraint_values`."""
    w = [solver.friction_weight] * NUM_FRICTION + [1.0] * (NUM_CONSTRAINTS - NUM_FRICTION)
    return jnp.asarray(w, dtype)


def constraint_penalty(
    x_k, lin_k, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig, solver: SolverConfig, lam_k=None
):
    """``P(x_k) = 1/(2 rho) sum_j (max(0, lam_j + rho w_j g_j(x_k))^2 - lam_j^2)``, ``rho = 2 w_pen`` [-];
    with ``lam_k = None`` (or 0) the quadratic penalty ``w_pen sum_j max(0, w_j g_j)^2``."""
    c = row_weights(solver, x_k.dtype) * constraint_values(x_k, lin_k, vp, cfg)
    if lam_k is None:
        viol = jnp.maximum(c, 0.0)
        return solver.w_penalty * jnp.sum(viol * viol)
    rho = 2.0 * solver.w_penalty
    m = jnp.maximum(lam_k + rho * c, 0.0)
    return jnp.sum(m * m - lam_k * lam_k) / (2.0 * rho)


def input_box(x_k, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """Bounds ``(lo, hi)`` (2,) of the scaled input ``v_k`` at state ``x_k``: the input box ``[-1, 1]^2``
    intersected with the inputs that keep the integrator states inside their bounds one interval later.

    ``delta`` and ``ax`` are pure integrators of the inputs (``delta' = delta_dot``, ``ax' = jx``), which RK4
    integrates exactly, so ``|delta_{k+1}| <= steer_max`` and ``ax_min <= ax_{k+1} <= ax_max`` hold exactly
    iff ``(bound - state_k) / (dt u_max)`` bounds ``v_k``. A state already outside its bound gets the input
    that returns it fastest (the clip keeps ``lo <= hi`` and the input box has priority).
    """
    lo_x, hi_x = mpc.state_bounds(vp, cfg)
    scale = input_scale(vp).astype(x_k.dtype)
    idx = (6, 7)  # delta, ax
    state = jnp.stack([x_k[i] for i in idx])
    lo_s = jnp.stack([jnp.asarray(lo_x[i], x_k.dtype) for i in idx])
    hi_s = jnp.stack([jnp.asarray(hi_x[i], x_k.dtype) for i in idx])
    lo = jnp.clip((lo_s - state) / (cfg.dt * scale), -1.0, 1.0)
    hi = jnp.clip((hi_s - state) / (cfg.dt * scale), -1.0, 1.0)
    return lo, hi


def _node_tables(cfg: mpc.MPCConfig):
    """Static per-node masks for nodes 0..N: (N+1,) state cost on (k >= 1), (N+1,) avoidance on
    (1 <= k <= avoid_nodes), (N+1, N_p) weight ``w_i`` where node k carries reference point i."""
    N = cfg.horizon
    n_avoid = N if cfg.avoid_nodes is None else cfg.avoid_nodes
    k = jnp.arange(N + 1)
    state_on = (k >= 1).astype(jnp.float32)
    avoid_on = ((k >= 1) & (k <= n_avoid)).astype(jnp.float32)
    ref_w = jnp.zeros((N + 1, max(cfg.num_refs, 1)), jnp.float32)
    for i, (kn, w) in enumerate(zip(cfg.ref_nodes, cfg.ref_weights)):
        ref_w = ref_w.at[kn, i].add(w)
    return state_on, avoid_on, ref_w


def _state_cost(x_k, node, ref, vp, cfg):
    """``node_cost + lambda_ref sum_i w_i reference_cost`` at one node; ``node`` = (lin_k, other_k,
    state_on, avoid_on, ref_w_k) from :func:`_node_data`."""
    lin_k, other_k, state_on, avoid_on, ref_w_k = node
    # Nodes beyond ``avoid_nodes`` switch the avoidance term off through the other car's activity column,
    # so node_cost keeps its one definition.
    other_masked = other_k.at[3].multiply(avoid_on)
    cost = mpc.node_cost(x_k, lin_k, other_masked, vp, cfg, XP, avoid=True)
    for i in range(cfg.num_refs):
        cost = cost + cfg.lambda_ref * mpc.reference_cost(x_k, ref[i], ref_w_k[i], cfg, XP)
    return state_on * cost


def _stage_cost(w_k, node, ref, scale, vp, cfg):
    """Smooth part of ``l_k`` (no penalty), k = 0..N-1, of ``w_k = [x_k, v_{k-1}, v_k]`` (12,): the state
    terms at node k plus ``input_cost`` of interval k."""
    nx, nu = vehicle.STATE_DIM, vehicle.INPUT_DIM
    x_k, vprev_k, v_k = w_k[:nx], w_k[nx : nx + nu], w_k[nx + nu :]
    cost = _state_cost(x_k, node, ref, vp, cfg)
    return cost + mpc.input_cost(v_k * scale, vprev_k * scale, vp, cfg, XP)


def _terminal_cost(x_N, node_N, x_0, lin_0, ref, v_term, vp, cfg):
    """Smooth part of ``l_N``: the state terms at node N plus ``progress_cost`` and, when ``v_term`` is
    given, the terminal speed penalty ``terminal_cost``."""
    cost = _state_cost(x_N, node_N, ref, vp, cfg)
    cost = cost + mpc.progress_cost(x_N, node_N[0], x_0, lin_0, cfg, XP)
    if v_term is not None:
        cost = cost + mpc.terminal_cost(x_N, v_term, cfg, XP)
    return cost


def _node_data(params: mpc.MPCParams, cfg: mpc.MPCConfig):
    """Per-node cost data for nodes 0..N, each with a leading (N+1) axis."""
    state_on, avoid_on, ref_w = _node_tables(cfg)
    return (params.lin, params.other, state_on, avoid_on, ref_w)


def _take(node, sl):
    return tuple(a[sl] for a in node)


def _stage_inputs(X, V, v_prev):
    """``w_k = [x_k, v_{k-1}, v_k]`` (N, 12) from X (N+1, 8), V (N, 2), v_{-1} (2,)."""
    Vprev = jnp.concatenate([v_prev[None], V[:-1]], axis=0)
    return jnp.concatenate([X[:-1], Vprev, V], axis=-1)


def merit_terms(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig, solver: SolverConfig, lam=None):
    """``(J, P)`` of a trajectory: J, the objective of :func:`jaxrace.mpc.total_cost` summed node by node
    (vectorised over nodes), and the constraint penalty P over nodes 1..N (:func:`constraint_penalty`,
    multipliers ``lam`` (N, :data:`NUM_CONSTRAINTS`) or None). ``X`` (N+1, 8), ``V`` (N, 2) scaled inputs."""
    scale = input_scale(vp).astype(X.dtype)
    N = cfg.horizon
    node = _node_data(params, cfg)
    W = _stage_inputs(X, V, params.u_prev / scale)
    stage = jax.vmap(lambda w, nd: _stage_cost(w, nd, params.ref, scale, vp, cfg))
    J = jnp.sum(stage(W, _take(node, slice(0, N)))) + _terminal_cost(
        X[N], _take(node, N), X[0], params.lin[0], params.ref, params.v_term, vp, cfg
    )
    if lam is None:
        lam = jnp.zeros((N, NUM_CONSTRAINTS), X.dtype)
    P = jnp.sum(
        jax.vmap(lambda x, ln, lk: constraint_penalty(x, ln, vp, cfg, solver, lk))(X[1:], params.lin[1:], lam)
    )
    return J, P


def _rk4_stages(x, u, vp, cfg):
    """One interval of :func:`jaxrace.vehicle.rk4_step` (``cfg.substeps`` classical RK4 steps), also
    returning its stage points: ``(x_next (8,), points (substeps, 4, 8))`` with points ``x, x + h/2 k1,
    x + h/2 k2, x + h k3`` of every sub-step (``h = dt / substeps``)."""
    h = cfg.dt / cfg.substeps

    def f(x_s):
        return vehicle.dynamics(x_s, u, vp, XP)

    def sub(x_s, _):
        k1 = f(x_s)
        p2 = x_s + 0.5 * h * k1
        k2 = f(p2)
        p3 = x_s + 0.5 * h * k2
        k3 = f(p3)
        p4 = x_s + h * k3
        k4 = f(p4)
        return x_s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), jnp.stack([x_s, p2, p3, p4])

    return jax.lax.scan(sub, x, None, length=cfg.substeps)


def rk4_jacobian(x, u, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """Jacobians ``(A, B)`` = ``(d x_next / d x (8, 8), d x_next / d u (8, 2))`` of one RK4 interval.

    Equal to ``jax.jacfwd(vehicle.rk4_step)`` but built by the chain rule through the stage points, from
    the Jacobians of the continuous dynamics ``(F_x, F_u)`` at the 4 points of each sub-step::

        dk1 = F_x1 M + F_u1 E,   dk2 = F_x2 (M + h/2 dk1) + F_u2 E,   dk3 = F_x3 (M + h/2 dk2) + F_u3 E,
        dk4 = F_x4 (M + h dk3) + F_u4 E,   M <- M + h/6 (dk1 + 2 dk2 + 2 dk3 + dk4)

    with ``M = [dx/dx0, dx/du]`` (8, 10) starting at ``[I, 0]`` and ``E = [0, I]`` (2, 10). The Jacobians of
    all stage points are one vectorised evaluation, which compiles several times faster than forward-mode
    differentiation through the unrolled integrator and costs the same to run.
    """
    nx, nu = vehicle.STATE_DIM, vehicle.INPUT_DIM
    h = cfg.dt / cfg.substeps
    _, pts = _rk4_stages(x, u, vp, cfg)
    jac = jax.jacfwd(lambda p, uu: vehicle.dynamics(p, uu, vp, XP), argnums=(0, 1))
    fx, fu = jax.vmap(jax.vmap(jac, (0, None)), (0, None))(pts, u)  # (substeps, 4, 8, 8), (.., 8, 2)
    E = jnp.concatenate([jnp.zeros((nu, nx), x.dtype), jnp.eye(nu, dtype=x.dtype)], axis=1)
    M = jnp.concatenate([jnp.eye(nx, dtype=x.dtype), jnp.zeros((nx, nu), x.dtype)], axis=1)
    for s in range(cfg.substeps):
        Fx, Fu = fx[s], fu[s]
        dk1 = _mm(Fx[0], M) + _mm(Fu[0], E)
        dk2 = _mm(Fx[1], M + 0.5 * h * dk1) + _mm(Fu[1], E)
        dk3 = _mm(Fx[2], M + 0.5 * h * dk2) + _mm(Fu[2], E)
        dk4 = _mm(Fx[3], M + h * dk3) + _mm(Fu[3], E)
        M = M + (h / 6.0) * (dk1 + 2.0 * dk2 + 2.0 * dk3 + dk4)
    return M[:, :nx], M[:, nx:]


def rollout(x0, U, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """RK4 rollout (N+1, 8) of physical inputs ``U`` (N, 2) from ``x0`` (8,), the MPC's prediction model."""

    def step(x, u):
        x_next = vehicle.rk4_step(x, u, vp, cfg.dt, cfg.substeps, XP)
        return x_next, x_next

    _, xs = jax.lax.scan(step, x0, U)
    return jnp.concatenate([x0[None], xs], axis=0)


# --------------------------------------------------------------------------------------------------------
# iLQR pieces
# --------------------------------------------------------------------------------------------------------


def _derivatives(X, V, params, scale, vp, cfg, solver, lam):
    """Dynamics Jacobians and stage-cost gradients/Hessians along the nominal trajectory, in the augmented
    coordinates ``z = [x, v_prev]``.

    The smooth cost terms get their full Hessians (``jax.hessian``); the penalty its Gauss–Newton form
    ``rho G^T diag(lam + rho c > 0) G`` with ``c = w g``, ``G = dc/dx``, ``rho = 2 w_pen`` (exact gradient
    ``G^T max(0, lam + rho c)``; ``lam = 0`` without multipliers).

    Returns ``A`` (N, 10, 10), ``B`` (N, 10, 2), ``lz`` (N, 10), ``lv`` (N, 2), ``lzz`` (N, 10, 10),
    ``lvz`` (N, 2, 10), ``lvv`` (N, 2, 2), terminal ``lz_N`` (10,), ``lzz_N`` (10, 10), and the input-box
    data ``lo, hi`` (N, 2), ``dlo, dhi`` (N, 2, 10).
    """
    N = cfg.horizon
    nx, nu, d = vehicle.STATE_DIM, vehicle.INPUT_DIM, AUG_DIM
    dtype = X.dtype
    node = _node_data(params, cfg)

    Ax, Bx = jax.vmap(lambda x, v: rk4_jacobian(x, v * scale, vp, cfg))(X[:N], V)
    Bx = Bx * scale  # d x_next / d v = (d x_next / d u) diag(u_max)
    # z_{k+1} = [f(x_k, v_k), v_k]: the previous-input block has no dynamics of its own.
    A = jnp.zeros((N, d, d), dtype).at[:, :nx, :nx].set(Ax)
    B = jnp.concatenate([Bx, jnp.broadcast_to(jnp.eye(nu, dtype=dtype), (N, nu, nu))], axis=1)

    W = _stage_inputs(X, V, params.u_prev / scale)

    def stage(w, nd):
        return _stage_cost(w, nd, params.ref, scale, vp, cfg)

    nodes = _take(node, slice(0, N))
    g = jax.vmap(jax.grad(stage))(W, nodes)
    h = jax.vmap(jax.hessian(stage))(W, nodes)

    def term(x):
        return _terminal_cost(x, _take(node, N), X[0], params.lin[0], params.ref, params.v_term, vp, cfg)

    gx_N = jax.grad(term)(X[N])
    hx_N = jax.hessian(term)(X[N])

    # Gauss-Newton penalty at nodes 1..N.
    w = row_weights(solver, dtype)

    def cons(x, ln):
        return w * constraint_values(x, ln, vp, cfg)

    gval = jax.vmap(cons)(X[1:], params.lin[1:])
    G = jax.vmap(jax.jacfwd(cons))(X[1:], params.lin[1:])  # (N, 14, 8)
    rho = 2.0 * solver.w_penalty
    shifted = gval + lam / rho if solver.multipliers else gval  # lam / rho + c: the penalty's argument
    viol = jnp.maximum(shifted, 0.0)
    active = (shifted > -solver.hessian_margin).astype(dtype)
    pen_g = rho * jnp.einsum("kjx,kj->kx", G, viol)
    pen_h = rho * jnp.einsum("kjx,kj,kjy->kxy", G, active, G)
    zero_g = jnp.zeros((1, nx), dtype)
    zero_h = jnp.zeros((1, nx, nx), dtype)
    pen_g_st = jnp.concatenate([zero_g, pen_g[: N - 1]], axis=0)  # stage k carries node k (k = 0..N-1)
    pen_h_st = jnp.concatenate([zero_h, pen_h[: N - 1]], axis=0)

    lz = g[:, :d].at[:, :nx].add(pen_g_st)
    lzz = h[:, :d, :d].at[:, :nx, :nx].add(pen_h_st)
    lz_N = jnp.zeros(d, dtype).at[:nx].set(gx_N + pen_g[N - 1])
    lzz_N = jnp.zeros((d, d), dtype).at[:nx, :nx].set(hx_N + pen_h[N - 1])

    def box(x):
        return jnp.stack(input_box(x, vp, cfg))

    lohi = jax.vmap(box)(X[:N])  # (N, 2, 2)
    dlohi = jax.vmap(jax.jacfwd(box))(X[:N])  # (N, 2, 2, 8)
    dlohi = jnp.concatenate([dlohi, jnp.zeros((N, 2, nu, nu), dtype)], axis=-1)  # w.r.t. z
    return (
        A, B, lz, g[:, d:], lzz, h[:, d:, :d], h[:, d:, d:], lz_N, lzz_N,
        lohi[:, 0], lohi[:, 1], dlohi[:, 0], dlohi[:, 1],
    )  # fmt: skip


def _mm(a, b):
    """Matrix product of small matrices/vectors as a broadcast multiply-and-sum. On CPU under ``vmap`` this
    fuses into one elementwise loop, where ``a @ b`` becomes one tiny GEMM call per batch element."""
    if b.ndim == 1:
        return jnp.sum(a * b, axis=-1)
    if a.ndim == 1:
        return jnp.sum(a[:, None] * b, axis=0)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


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
    k_unc = -_mm(_inv2(H), q_v)
    target = v_bar + k_unc
    at_hi, at_lo = target > hi, target < lo
    free = 1.0 - (at_hi | at_lo).astype(H.dtype)
    k_c = (1.0 - free) * (jnp.clip(target, lo, hi) - v_bar)
    K_c = jnp.where(at_hi[:, None], dhi, jnp.where(at_lo[:, None], dlo, 0.0))
    H_f = H * jnp.outer(free, free) + jnp.diag(1.0 - free)
    Hinv_f = _inv2(H_f)
    k = free * (-_mm(Hinv_f, free * (q_v + _mm(H, k_c)))) + k_c
    K = free[:, None] * (-_mm(Hinv_f, free[:, None] * (Q_vz + _mm(H, K_c)))) + K_c
    return k, K


def _backward(derivs, V_bar, mu, solver: SolverConfig):
    """Riccati recursion of the module docstring. Returns gains ``k`` (N, 2), ``K`` (N, 2, 10) and the
    model-predicted merit change of a full step ``(dV1, dV2)``: ``dV1 = sum k^T Q_v``,
    ``dV2 = sum 1/2 k^T H k``."""
    A, B, lz, lv, lzz, lvz, lvv, lz_N, lzz_N, lo, hi, dlo, dhi = derivs
    eye = jnp.eye(vehicle.INPUT_DIM, dtype=lz.dtype)

    def step(carry, inp):
        Vz, Vzz = carry
        A_k, B_k, lz_k, lv_k, lzz_k, lvz_k, lvv_k, v_k, lo_k, hi_k, dlo_k, dhi_k = inp
        Qz = lz_k + _mm(Vz, A_k)
        Qv = lv_k + _mm(Vz, B_k)
        VA = _mm(Vzz, A_k)
        Qzz = lzz_k + _mm(A_k.T, VA)
        Qvv = lvv_k + _mm(B_k.T, _mm(Vzz, B_k))
        Qvz = lvz_k + _mm(B_k.T, VA)
        Qvv = 0.5 * (Qvv + Qvv.T)
        # Levenberg-Marquardt: shift Q_vv to an eigenvalue floor, then by mu.
        shift = mu + jnp.maximum(solver.eig_floor - _sym2_min_eig(Qvv), 0.0)
        H = Qvv + shift * eye
        k, K = _box_gains(H, Qv, Qvz, v_k, lo_k, hi_k, dlo_k, dhi_k)
        Vz_new = Qz + _mm(K.T, _mm(H, k) + Qv) + _mm(k, Qvz)
        KtQ = _mm(K.T, Qvz)
        Vzz_new = Qzz + _mm(K.T, _mm(H, K)) + KtQ + KtQ.T
        Vzz_new = 0.5 * (Vzz_new + Vzz_new.T)
        dv = jnp.stack([jnp.sum(k * Qv), 0.5 * jnp.sum(k * _mm(H, k))])
        return (Vz_new, Vzz_new), (k, K, dv)

    inputs = (A, B, lz, lv, lzz, lvz, lvv, V_bar, lo, hi, dlo, dhi)
    _, (k, K, dv) = jax.lax.scan(step, (lz_N, lzz_N), inputs, reverse=True)
    return k, K, jnp.sum(dv, axis=0)


def _forward(alpha, X_bar, V_bar, k, K, x0, v_prev, scale, vp, cfg):
    """Closed-loop rollout ``v_k = clip(v̄_k + alpha k_k + K_k (z_k - z̄_k), lo(x_k), hi(x_k))`` with
    :func:`input_box`. Returns (X (N+1, 8), V (N, 2))."""
    Z_bar = jnp.concatenate([X_bar, jnp.concatenate([v_prev[None], V_bar], axis=0)], axis=-1)

    def step(carry, inp):
        x, vprev_k = carry
        z_bar, v_bar, k_k, K_k = inp
        z = jnp.concatenate([x, vprev_k])
        lo, hi = input_box(x, vp, cfg)
        # A non-finite state (NaN x0) must not leak into the inputs: fall back to the plain input box.
        lo = jnp.where(jnp.isfinite(lo), lo, -1.0)
        hi = jnp.where(jnp.isfinite(hi), hi, 1.0)
        dz = jnp.where(jnp.isfinite(z - z_bar), z - z_bar, 0.0)
        v = jnp.clip(v_bar + alpha * k_k + _mm(K_k, dz), lo, hi)
        x_next = vehicle.rk4_step(x, v * scale, vp, cfg.dt, cfg.substeps, XP)
        return (x_next, v), (x_next, v)

    _, (xs, V) = jax.lax.scan(step, (x0, v_prev), (Z_bar[: cfg.horizon], V_bar, k, K))
    return jnp.concatenate([x0[None], xs], axis=0), V


# --------------------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------------------


def solve(
    params: mpc.MPCParams,
    U_warm: jax.Array,
    vp: vehicle.VehicleParams,
    cfg: mpc.MPCConfig,
    solver: SolverConfig = SolverConfig(),
    lam: jax.Array | None = None,
) -> JSolution:
    """Solve one MPC problem with ``solver.iterations`` iLQR iterations from the warm start ``U_warm``.

    Args:
      params: the problem data (x0 (8,), u_prev (2,), lin (N+1, 7), other (N+1, 4), ref (N_p, 5)).
      U_warm: initial inputs (N, 2) [rad/s, m/s^3], e.g. ``mpc.shift`` of the previous solution's U;
        non-finite entries are replaced by 0 and the result projected onto :func:`input_box` along its
        rollout.
      vp: the car's parameters (a pytree; may be traced).
      cfg: the car's MPC configuration (static).
      solver: iteration budget and numerics (static).
      lam: augmented-Lagrangian multipliers (N, :data:`NUM_CONSTRAINTS`) when ``solver.multipliers``, e.g.
        ``mpc.shift`` of the previous solution's :attr:`JSolution.multipliers`; None for zeros. Ignored
        (taken as zeros) without ``solver.multipliers``; non-finite or negative entries are taken as 0.
    Returns:
      :class:`JSolution`; its merit ``cost + penalty`` is never above the (projected) warm start's.
    """
    if solver.method == "sqp":
        from jaxrace import sqp

        return sqp.solve(params, U_warm, vp, cfg, solver, lam)
    with jax.named_scope("jmpc_solve"):
        N = cfg.horizon
        if U_warm.shape != (N, vehicle.INPUT_DIM):
            raise ValueError(f"U_warm has shape {U_warm.shape}, expected (horizon, 2) = ({N}, 2)")
        dtype = params.x0.dtype
        scale = input_scale(vp).astype(dtype)
        x0 = params.x0
        v_prev = params.u_prev.astype(dtype) / scale
        V_warm = jnp.where(jnp.isfinite(U_warm), U_warm, 0.0).astype(dtype) / scale
        zeros_k = jnp.zeros((N, vehicle.INPUT_DIM), dtype)
        zeros_K = jnp.zeros((N, vehicle.INPUT_DIM, AUG_DIM), dtype)
        X_nan = jnp.zeros((N + 1, vehicle.STATE_DIM), dtype)
        X0, V0 = _forward(0.0, X_nan, V_warm, zeros_k, zeros_K, x0, v_prev, scale, vp, cfg)
        J0, P0 = merit_terms(X0, V0, params, vp, cfg, solver, lam)
        n_con = (N, NUM_CONSTRAINTS)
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
            Xc, Vc = jax.vmap(lambda a: _forward(a, X, V, k, K, x0, v_prev, scale, vp, cfg))(alphas)
            Jc, Pc = jax.vmap(lambda Xa, Va: merit_terms(Xa, Va, params, vp, cfg, solver, lam))(Xc, Vc)
            Mc = Jc + Pc
            good = (
                jnp.isfinite(Mc)
                & jnp.all(jnp.isfinite(Xc), axis=(1, 2))
                & jnp.all(jnp.isfinite(Vc), axis=(1, 2))
            )
            Mc = jnp.where(good, Mc, inf)
            best = jnp.argmin(Mc)
            accept = Mc[best] < J + P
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
        U = V * scale
        g_sol = jax.vmap(lambda x, ln: constraint_values(x, ln, vp, cfg))(X[1:], params.lin[1:])
        viol = jnp.max(jnp.maximum(g_sol, 0.0))
        if solver.multipliers:
            lam_new = lam + 2.0 * solver.w_penalty * row_weights(solver, dtype) * g_sol
            lam_new = jnp.clip(jnp.where(jnp.isfinite(lam_new), lam_new, 0.0), 0.0, solver.lam_max)
        else:
            lam_new = jnp.zeros(n_con, dtype)
        finite = jnp.isfinite(J) & jnp.isfinite(P) & jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(U))
        converged = finite & (expected <= solver.tol * (1.0 + jnp.abs(J + P)))
        return JSolution(
            U=U,
            X=X,
            cost=J,
            penalty=P,
            max_violation=viol,
            iters=n_acc,
            converged=converged,
            finite=finite,
            merit_history=jnp.concatenate([(J0 + P0)[None], merits]),
            multipliers=lam_new,
            qp_residual=jnp.zeros((), dtype),
        )


solve_jit = jax.jit(solve, static_argnames=("cfg", "solver"))
"""``jax.jit(solve, static_argnames=("cfg", "solver"))`` — compiles once per (cfg, solver, shapes)."""

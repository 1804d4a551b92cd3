"""What the two JAX MPC methods share: their configuration and result, the problem's JAX evaluation, the warm
start, the choice among candidate steps and the packaging of the result.

The problem is exactly :func:`jaxrace.mpc.total_cost` subject to the RK4 single-track model, the path
constraints of :func:`jaxrace.mpc.path_constraints` and the state / input bounds of
:func:`jaxrace.mpc.state_bounds` / :func:`jaxrace.mpc.input_bounds`. Both methods (:mod:`jaxrace.solvers.ilqr`,
:mod:`jaxrace.solvers.sqp`) see it through this module:

* **Decision variables** are the inputs scaled by their bounds, ``v_k = u_k / u_max`` in ``[-1, 1]^2``
  (``u_max = [steer_rate_max, jerk_max]``, :func:`input_scale`), so both inputs share one regularisation
  scale.
* **Augmented state.** ``J_smooth`` couples ``u_k`` to ``u_{k-1}``; the previous (scaled) input rides along
  in the state, ``z_k = [x_k, v_{k-1}]`` (10,), ``z_{k+1} = [RK4(x_k, u_k), v_k]``, ``v_{-1} = u_prev/u_max``.
* **Stage costs** ``l_k(w_k)`` of ``w_k = [x_k, v_{k-1}, v_k]`` (12,) for k = 0..N-1 (:func:`stage_cost`) and
  ``l_N(x_N)`` (:func:`terminal_cost`) regroup the terms of :func:`jaxrace.mpc.total_cost` per node
  (``node_cost`` and ``reference_cost`` at x_k for k >= 1, ``input_cost`` of interval k, ``progress_cost``
  and, with ``v_term``, ``terminal_cost`` at N); :func:`objective` sums them and a test checks the sum
  against :func:`jaxrace.mpc.total_cost`.
* **Constraints** ``g(x_k) <= 0`` at nodes 1..N (:func:`constraint_values`, 14 rows in normalised units:
  path constraints as :func:`jaxrace.mpc.path_constraints` returns them, slip angles in rad, Fx in m g,
  track edges in ``edge_scale``; state bounds divided by the bound's magnitude), each row weighted by
  :func:`row_weights`; each method prices them its own way (the iLQR by a penalty, the SQP in its QP). The
  input bounds hold exactly: every rollout clips ``v_k`` to :func:`input_box` (:func:`forward`).
* **Dynamics Jacobians** come from the chain rule through the RK4 stage points (:func:`rk4_jacobian`,
  tested against finite differences of :func:`jaxrace.vehicle.rk4_step`): the same numbers as
  ``jax.jacfwd`` of the integrator, compiling about 4x faster. :func:`local_model` gathers them with the
  stage costs' gradients and Hessians and the constraints' Jacobians along a trajectory, the data both
  methods build their step from.
* **One iteration's frame.** :func:`warm_start` projects the warm start onto the input box along its rollout;
  :func:`choose` keeps the candidate step of lowest merit if it lowers the merit; :func:`package` builds the
  :class:`JSolution`.

Everything is pure JAX with fixed shapes, single-problem code (``jax.vmap`` it over envs).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from jaxrace import backend, mpc, vehicle

XP = backend.JAX  # the backend namespace of jaxrace.mpc / jaxrace.vehicle for JAX arrays

AUG_DIM = vehicle.STATE_DIM + vehicle.INPUT_DIM  # z = [x (8), v_prev (2)]
# len(constraint_values(...)): the path constraints, then 6 state bounds
NUM_CONSTRAINTS = mpc.NUM_PATH_CONSTRAINTS + 6
NUM_FRICTION = 6  # the first rows of mpc.path_constraints: 4 slip angle, 2 Fx
# The SQP's duals per node: the constraint rows, then the two input-box rows.
NUM_DUALS = NUM_CONSTRAINTS + vehicle.INPUT_DIM
ACCEPTANCE = ("merit", "filter")  # SolverConfig.acceptance

METHODS = ("ilqr", "sqp")


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Method, iteration budget, regularisation, line search and penalties of :func:`jaxrace.solvers.solve`
    (hashable, static).

    Attributes:
      iterations: iterations per call (fixed: the graph is a ``lax.scan`` of this length). 3 iLQR iterations
        suffice warm-started from the shifted previous plan (real-time iteration); use 20+ from a cold start.
      line_search: step sizes ``alpha`` tried in parallel in every iteration (best one wins).
      mu_init: initial Levenberg–Marquardt shift of ``Q_vv`` in scaled-input units [-].
      mu_min, mu_max: bounds of the shift [-].
      mu_factor: factor by which the shift shrinks after an accepted step and grows after a rejected one.
      eig_floor: smallest eigenvalue ``eps`` kept in ``Q_vv`` before the shift [-].
      w_penalty: weight ``w_pen`` of the quadratic constraint penalty ``w_pen max(0, g)^2`` [-].
      hessian_margin: constraints with ``g > -hessian_margin`` (normalised units) get Gauss–Newton curvature
        although inactive; a trust region along constraint normals. It improves 3-iteration solves but slows
        the last digits of long solves, so :func:`cold_config` uses 0.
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
      method: ``"ilqr"`` (:mod:`jaxrace.solvers.ilqr`) or ``"sqp"`` (:mod:`jaxrace.solvers.sqp`: one condensed
        QP per iteration, ``iterations`` of them per call). The fields below apply to ``"sqp"`` only;
        ``line_search``, ``w_penalty``, ``friction_weight`` and ``tol`` to both.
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
      qp_solver: ``"admm"`` (:func:`jaxrace.solvers.sqp.qp_admm`: ``qp_iterations`` cheap iterations,
        warm-started from the previous solve's duals) or ``"ipm"`` (:func:`jaxrace.solvers.sqp.qp_ipm`:
        ``ipm_iterations`` interior point iterations with one Cholesky factor each, no warm start, to the
        QP's optimum).
      ipm_iterations: interior point iterations per QP (fixed).
      acceptance: how the SQP takes a step among its line-search candidates. ``"merit"``: the candidate of
        lowest merit ``J + P`` if it lowers the iterate's (:func:`choose`). ``"filter"``
        (:func:`filter_choose`): the same, but only among candidates whose constraint violation ``theta``
        (the weighted l1 violation ``sum max(0, w_j g_j)`` over nodes 1..N) stays at most
        ``max(theta, filter_tol)``; when none lowers the merit so, the one that lowers ``theta`` most (by at
        least a tenth) is taken, a restoration step. A step can then never buy progress with a violation
        the plan did not have; the merit alone can, wherever a row's multiplier exceeds ``l1_weight``.
      filter_tol: the violation ``theta`` [-] (normalised row units, summed) below which ``"filter"`` lets a
        step raise the violation: the plan's linearisation error that a full step may leave.
      step_blend: with ``method="sqp"``, the temperature ``T`` of a soft choice of the step length: instead
        of the best candidate, the step ``alpha = sum_i w_i alpha_i`` with ``w = softmax(-(M_i - M_best) /
        (T (M - M_best)))`` over the line-search candidates' merits ``M_i`` (``M`` the iterate's), rolled out
        once more and taken if it lowers the merit (else the best candidate, as ``"merit"`` would). The step
        then varies continuously with the problem where the best candidate jumps between lengths. 0: off.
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
    acceptance: str = "merit"
    filter_tol: float = 0.01
    step_blend: float = 0.0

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
        if self.acceptance not in ACCEPTANCE:
            raise ValueError(f"SolverConfig.acceptance must be one of {ACCEPTANCE}, got {self.acceptance!r}")
        if self.acceptance == "filter" and self.method != "sqp":
            raise ValueError(
                f"SolverConfig.acceptance='filter' needs method='sqp', got method={self.method!r}"
            )
        if not self.filter_tol >= 0:
            raise ValueError(f"SolverConfig.filter_tol must be >= 0, got {self.filter_tol}")
        if self.ipm_iterations < 1:
            raise ValueError(f"SolverConfig.ipm_iterations must be >= 1, got {self.ipm_iterations}")
        if self.step_blend < 0 or (
            self.step_blend > 0 and (self.method != "sqp" or len(self.trust_scales) != 1)
        ):
            raise ValueError(
                "SolverConfig.step_blend must be >= 0, and > 0 only with method='sqp' and one trust scale, got "
                f"{self.step_blend} ({self.method!r}, trust_scales {self.trust_scales})"
            )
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
    """The iLQR's warm-started real-time iteration: 3 iterations per control step."""
    return SolverConfig(**overrides)


def training_config(**overrides) -> SolverConfig:
    """The training env's solver (:class:`jaxrace.env.EnvConfig` default, both cars): the SQP real-time
    iteration of :mod:`jaxrace.solvers.sqp` (one condensed QP per control step, 50 ADMM iterations, its duals
    carried from control step to control step). Chosen over :func:`ilqr_training_config` on Thunderhill
    closed loops without an opponent; the measurements are in the README (Benchmarks, fidelity)."""
    return SolverConfig(**{"method": "sqp", "iterations": 1, **overrides})


def ilqr_training_config(**overrides) -> SolverConfig:
    """The 3-iteration iLQR real-time iteration with the augmented Lagrangian (multipliers carried from
    control step to control step) and the friction rows weighted 30: the training solver of the policies
    before ``paper_v9``."""
    return SolverConfig(**{"multipliers": True, "friction_weight": 30.0, **overrides})


def cold_config(**overrides) -> SolverConfig:
    """An iLQR cold start (zero inputs, first step of an episode): 30 iterations, no Hessian margin."""
    return SolverConfig(**{"iterations": 30, "hessian_margin": 0.0, **overrides})


def num_multipliers(solver: SolverConfig) -> int:
    """Width of the multiplier array :func:`jaxrace.solvers.solve` takes and returns per node:
    :data:`NUM_CONSTRAINTS` for the iLQR, :data:`NUM_DUALS` (the constraint rows and the two input-box rows)
    for the SQP."""
    return NUM_DUALS if solver.method == "sqp" else NUM_CONSTRAINTS


@struct.dataclass
class JSolution:
    """Result of one :func:`jaxrace.solvers.solve`.

    Attributes:
      U: optimised inputs (N, 2) ``[delta_dot (rad/s), jx (m/s^3)]``, inside the input bounds.
      X: their RK4 rollout from ``x0`` (N+1, 8).
      cost: :func:`jaxrace.mpc.total_cost` of (X, U) [-], without the penalty.
      penalty: the method's constraint price over nodes 1..N [-] (the iLQR's penalty
        :func:`jaxrace.solvers.ilqr.constraint_penalty`, the SQP's exact penalty
        :func:`jaxrace.solvers.sqp.exact_penalty`).
      max_violation: largest normalised constraint violation ``max(0, g)`` over nodes 1..N [-].
      iters: number of iterations whose step was accepted.
      converged: the last iteration's model-predicted decrease was below ``tol (1 + |J + P|)``.
      finite: all of X, U, cost and penalty are finite (False only for a non-finite ``x0``/params; U is then
        still finite and inside the input bounds: the warm start, non-finite entries zeroed, clipped).
      merit_history: ``J + P`` of the warm start and after each iteration (iterations + 1,), non-increasing.
      multipliers: (N, :func:`num_multipliers`) for nodes 1..N, finite: the iLQR's updated
        augmented-Lagrangian multipliers in ``[0, lam_max]`` (:attr:`SolverConfig.multipliers`; zeros without
        it), or the SQP's QP duals (constraint rows, then input-box rows).
      qp_residual: ``method="sqp"``: how far the fixed budget of QP iterations stopped from the QP's
        solution, the largest over the SQP iterations (of each iteration's QP whose step was tried). With
        ``qp_solver="admm"`` the ADMM's primal residual in weighted constraint units
        (:func:`jaxrace.solvers.sqp.qp_admm`); with ``"ipm"`` the interior point method's duality gap in units
        of the QP's objective (:func:`jaxrace.solvers.sqp.qp_ipm`). 0 for the iLQR, which solves no QP.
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
    :func:`jaxrace.mpc.path_constraints` (friction, and the track edges of the node's frame ``lin_k``), then
    ``vx >= v_min``, ``vx <= v_max``, ``|delta| <= steer_max`` (two), ``ax >= ax_min``, ``ax <= ax_max``,
    divided by v_max, steer_max, |ax_min|, ax_max [-]."""
    g_path = mpc.path_constraints(x_k, lin_k, vp, cfg, XP)
    lo, hi = mpc.state_bounds(vp, cfg)
    # Scales: v_max for both speed bounds (v_min may be 0), the bound itself for steering and acceleration.
    scales = {3: (vp.v_max, vp.v_max), 6: (vp.steer_max, vp.steer_max), 7: (-vp.ax_min, vp.ax_max)}
    g_box = []
    for i, (s_lo, s_hi) in scales.items():
        g_box.append((lo[i] - x_k[i]) / s_lo)
        g_box.append((x_k[i] - hi[i]) / s_hi)
    return jnp.stack([jnp.asarray(g, x_k.dtype) for g in g_path + g_box])


def node_constraints(X, params: mpc.MPCParams, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """:func:`constraint_values` at nodes 1..N of ``X`` (N+1, 8), in their frames ``params.lin[1:]``:
    (N, :data:`NUM_CONSTRAINTS`)."""
    return jax.vmap(lambda x, ln: constraint_values(x, ln, vp, cfg))(X[1:], params.lin[1:])


def row_weights(solver: SolverConfig, dtype=jnp.float32):
    """Weights ``w_j`` (:data:`NUM_CONSTRAINTS`,) of the rows of :func:`constraint_values`: the friction rows
    ``friction_weight``, the others 1."""
    w = [solver.friction_weight] * NUM_FRICTION + [1.0] * (NUM_CONSTRAINTS - NUM_FRICTION)
    return jnp.asarray(w, dtype)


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


def node_tables(cfg: mpc.MPCConfig):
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


def node_data(params: mpc.MPCParams, cfg: mpc.MPCConfig):
    """Per-node cost data for nodes 0..N, each with a leading (N+1) axis: ``(lin, other, state_on, avoid_on,
    ref_w)`` (:func:`node_tables`)."""
    state_on, avoid_on, ref_w = node_tables(cfg)
    return (params.lin, params.other, state_on, avoid_on, ref_w)


def take(node, sl):
    """The nodes ``sl`` (an index or a slice) of :func:`node_data`'s tuple."""
    return tuple(a[sl] for a in node)


def jref_block(params: mpc.MPCParams, cfg: mpc.MPCConfig):
    """The reference block (N_p, 5) with J_ref's weight of the solve (:func:`jaxrace.mpc.jref_weight`, a
    runtime value) folded into its weight column, as :func:`state_cost` takes it."""
    lam = mpc.jref_weight(params, cfg)
    return params.ref.at[:, 3].multiply(jnp.asarray(lam, params.ref.dtype))


def state_cost(x_k, node, ref, vp, cfg):
    """``node_cost + sum_i w_i reference_cost`` at one node; ``node`` = (lin_k, other_k, state_on, avoid_on,
    ref_w_k), one node of :func:`node_data`; ``ref`` is :func:`jref_block` (J_ref's weight folded in)."""
    lin_k, other_k, state_on, avoid_on, ref_w_k = node
    # Nodes beyond ``avoid_nodes`` switch the avoidance term off through the other car's activity column,
    # so node_cost keeps its one definition.
    other_masked = other_k.at[3].multiply(avoid_on)
    cost = mpc.node_cost(x_k, lin_k, other_masked, vp, cfg, XP, avoid=True)
    for i in range(cfg.num_refs):
        cost = cost + mpc.reference_cost(x_k, ref[i], ref_w_k[i], cfg, XP)
    return state_on * cost


def stage_cost(w_k, node, ref, scale, vp, cfg):
    """Smooth stage cost ``l_k`` (no constraint price), k = 0..N-1, of ``w_k = [x_k, v_{k-1}, v_k]`` (12,):
    the state terms at node k plus ``input_cost`` of interval k [-]."""
    nx, nu = vehicle.STATE_DIM, vehicle.INPUT_DIM
    x_k, vprev_k, v_k = w_k[:nx], w_k[nx : nx + nu], w_k[nx + nu :]
    cost = state_cost(x_k, node, ref, vp, cfg)
    return cost + mpc.input_cost(v_k * scale, vprev_k * scale, vp, cfg, XP)


def terminal_cost(x_N, node_N, x_0, lin_0, ref, v_term, vp, cfg):
    """Smooth terminal cost ``l_N``: the state terms at node N plus ``progress_cost`` and, when ``v_term`` is
    given, the terminal speed penalty ``terminal_cost`` [-]."""
    cost = state_cost(x_N, node_N, ref, vp, cfg)
    cost = cost + mpc.progress_cost(x_N, node_N[0], x_0, lin_0, cfg, XP)
    if v_term is not None:
        cost = cost + mpc.terminal_cost(x_N, v_term, cfg, XP)
    return cost


def stage_inputs(X, V, v_prev):
    """``w_k = [x_k, v_{k-1}, v_k]`` (N, 12) from X (N+1, 8), V (N, 2), v_{-1} (2,)."""
    Vprev = jnp.concatenate([v_prev[None], V[:-1]], axis=0)
    return jnp.concatenate([X[:-1], Vprev, V], axis=-1)


def objective(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig):
    """``J = sum_k l_k(w_k) + l_N(x_N)``, the objective of :func:`jaxrace.mpc.total_cost` summed node by node
    (vectorised over nodes) [-]. ``X`` (N+1, 8), ``V`` (N, 2) scaled inputs."""
    scale = input_scale(vp).astype(X.dtype)
    N = cfg.horizon
    node = node_data(params, cfg)
    W = stage_inputs(X, V, params.u_prev / scale)
    ref = jref_block(params, cfg)
    stage = jax.vmap(lambda w, nd: stage_cost(w, nd, ref, scale, vp, cfg))
    return jnp.sum(stage(W, take(node, slice(0, N)))) + terminal_cost(
        X[N], take(node, N), X[0], params.lin[0], ref, params.v_term, vp, cfg
    )


# --------------------------------------------------------------------------------------------------------
# The prediction model: RK4, its Jacobians, rollouts
# --------------------------------------------------------------------------------------------------------


def small_mm(a, b):
    """Matrix product of small matrices/vectors as a broadcast multiply-and-sum. On CPU under ``vmap`` this
    fuses into one elementwise loop, where ``a @ b`` becomes one tiny GEMM call per batch element."""
    if b.ndim == 1:
        return jnp.sum(a * b, axis=-1)
    if a.ndim == 1:
        return jnp.sum(a[:, None] * b, axis=0)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def rk4_stages(x, u, vp, cfg):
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
    _, pts = rk4_stages(x, u, vp, cfg)
    jac = jax.jacfwd(lambda p, uu: vehicle.dynamics(p, uu, vp, XP), argnums=(0, 1))
    fx, fu = jax.vmap(jax.vmap(jac, (0, None)), (0, None))(pts, u)  # (substeps, 4, 8, 8), (.., 8, 2)
    E = jnp.concatenate([jnp.zeros((nu, nx), x.dtype), jnp.eye(nu, dtype=x.dtype)], axis=1)
    M = jnp.concatenate([jnp.eye(nx, dtype=x.dtype), jnp.zeros((nx, nu), x.dtype)], axis=1)
    for s in range(cfg.substeps):
        Fx, Fu = fx[s], fu[s]
        dk1 = small_mm(Fx[0], M) + small_mm(Fu[0], E)
        dk2 = small_mm(Fx[1], M + 0.5 * h * dk1) + small_mm(Fu[1], E)
        dk3 = small_mm(Fx[2], M + 0.5 * h * dk2) + small_mm(Fu[2], E)
        dk4 = small_mm(Fx[3], M + h * dk3) + small_mm(Fu[3], E)
        M = M + (h / 6.0) * (dk1 + 2.0 * dk2 + 2.0 * dk3 + dk4)
    return M[:, :nx], M[:, nx:]


def rollout(x0, U, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """RK4 rollout (N+1, 8) of physical inputs ``U`` (N, 2) from ``x0`` (8,), the MPC's prediction model."""

    def step(x, u):
        x_next = vehicle.rk4_step(x, u, vp, cfg.dt, cfg.substeps, XP)
        return x_next, x_next

    _, xs = jax.lax.scan(step, x0, U)
    return jnp.concatenate([x0[None], xs], axis=0)


def forward(alpha, X_bar, V_bar, k, K, x0, v_prev, scale, vp, cfg):
    """Closed-loop rollout ``v_k = clip(v̄_k + alpha k_k + K_k (z_k - z̄_k), lo(x_k), hi(x_k))`` with
    :func:`input_box`, from ``x0`` (8,) and ``v_{-1} = v_prev`` (2,): nominal ``X_bar`` (N+1, 8), ``V_bar``
    (N, 2), feed-forward ``k`` (N, 2), gains ``K`` (N, 2, 10), step size ``alpha``. Returns
    (X (N+1, 8), V (N, 2))."""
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
        v = jnp.clip(v_bar + alpha * k_k + small_mm(K_k, dz), lo, hi)
        x_next = vehicle.rk4_step(x, v * scale, vp, cfg.dt, cfg.substeps, XP)
        return (x_next, v), (x_next, v)

    _, (xs, V) = jax.lax.scan(step, (x0, v_prev), (Z_bar[: cfg.horizon], V_bar, k, K))
    return jnp.concatenate([x0[None], xs], axis=0), V


def clipped_rollout(X_bar, V, x0, v_prev, scale, vp, cfg):
    """:func:`forward` without feedback: the scaled inputs ``V`` (N, 2), each clipped to :func:`input_box`
    along the rollout from ``x0``. Returns (X (N+1, 8), V (N, 2))."""
    N = cfg.horizon
    dtype = V.dtype
    zeros_k = jnp.zeros((N, vehicle.INPUT_DIM), dtype)
    zeros_K = jnp.zeros((N, vehicle.INPUT_DIM, AUG_DIM), dtype)
    return forward(0.0, X_bar, V, zeros_k, zeros_K, x0, v_prev, scale, vp, cfg)


# --------------------------------------------------------------------------------------------------------
# The local model both methods step from
# --------------------------------------------------------------------------------------------------------


@struct.dataclass
class LocalModel:
    """The problem's derivatives along a trajectory (X (N+1, 8), V (N, 2)), in the augmented coordinates.

    Attributes:
      A: ``d z_{k+1} / d z_k`` (N, 10, 10) of ``z_{k+1} = [RK4(x_k, v_k u_max), v_k]``.
      B: ``d z_{k+1} / d v_k`` (N, 10, 2).
      gs: gradients of :func:`stage_cost` in ``w_k = [x_k, v_{k-1}, v_k]`` (N, 12).
      hs: their Hessians (N, 12, 12), after the caller's ``curvature`` map.
      gN: gradient of :func:`terminal_cost` in ``x_N`` (8,).
      hN: its Hessian (8, 8), after the ``curvature`` map.
      c: weighted constraints ``w_j g_j(x_k)`` at nodes 1..N (N, 14) (:func:`row_weights`).
      G: their Jacobians ``d c / d x_k`` (N, 14, 8).
    """

    A: jax.Array
    B: jax.Array
    gs: jax.Array
    hs: jax.Array
    gN: jax.Array
    hN: jax.Array
    c: jax.Array
    G: jax.Array


def local_model(
    X, V, params: mpc.MPCParams, scale, vp, cfg: mpc.MPCConfig, solver: SolverConfig,
    curvature: Callable = lambda h: h,
) -> LocalModel:  # fmt: skip
    """:class:`LocalModel` at (X, V): dynamics Jacobians (:func:`rk4_jacobian`, ``B`` in scaled inputs:
    ``d x_next / d v = (d x_next / d u) diag(u_max)``), the smooth costs' gradients and full Hessians
    (``jax.grad``, ``jax.hessian``; ``curvature`` maps each Hessian, e.g. onto a convex one), and the
    weighted constraints with their Jacobians (``jax.jacfwd``)."""
    N = cfg.horizon
    nx, nu, d = vehicle.STATE_DIM, vehicle.INPUT_DIM, AUG_DIM
    dtype = X.dtype
    node = node_data(params, cfg)

    with jax.named_scope("lin_dynamics"):
        Ax, Bx = jax.vmap(lambda x, v: rk4_jacobian(x, v * scale, vp, cfg))(X[:N], V)
    Bx = Bx * scale
    # z_{k+1} = [f(x_k, v_k), v_k]: the previous-input block has no dynamics of its own.
    A = jnp.zeros((N, d, d), dtype).at[:, :nx, :nx].set(Ax)
    B = jnp.concatenate([Bx, jnp.broadcast_to(jnp.eye(nu, dtype=dtype), (N, nu, nu))], axis=1)

    W = stage_inputs(X, V, params.u_prev / scale)

    ref = jref_block(params, cfg)

    def stage(w, nd):
        return stage_cost(w, nd, ref, scale, vp, cfg)

    nodes = take(node, slice(0, N))

    def term(x):
        return terminal_cost(x, take(node, N), X[0], params.lin[0], ref, params.v_term, vp, cfg)

    with jax.named_scope("lin_costs"):
        gs = jax.vmap(jax.grad(stage))(W, nodes)
        hs = jax.vmap(lambda w, nd: curvature(jax.hessian(stage)(w, nd)))(W, nodes)
        gN = jax.grad(term)(X[N])
        hN = curvature(jax.hessian(term)(X[N]))

    w = row_weights(solver, dtype)

    def cons(x, ln):
        return w * constraint_values(x, ln, vp, cfg)

    with jax.named_scope("lin_constraints"):
        c = jax.vmap(cons)(X[1:], params.lin[1:])
        G = jax.vmap(jax.jacfwd(cons))(X[1:], params.lin[1:])
    return LocalModel(A=A, B=B, gs=gs, hs=hs, gN=gN, hN=hN, c=c, G=G)


# --------------------------------------------------------------------------------------------------------
# One solve's frame: warm start, choice of the step, result
# --------------------------------------------------------------------------------------------------------


def warm_start(params: mpc.MPCParams, U_warm, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig):
    """The warm start both methods iterate from: ``U_warm`` (N, 2) [rad/s, m/s^3] with non-finite entries
    replaced by 0, scaled and clipped to :func:`input_box` along its rollout (:func:`clipped_rollout`), in the
    dtype of ``params.x0``. Returns ``(scale (2,), v_prev (2,), X0 (N+1, 8), V0 (N, 2))``."""
    N = cfg.horizon
    if U_warm.shape != (N, vehicle.INPUT_DIM):
        raise ValueError(f"U_warm has shape {U_warm.shape}, expected (horizon, 2) = ({N}, 2)")
    dtype = params.x0.dtype
    scale = input_scale(vp).astype(dtype)
    v_prev = params.u_prev.astype(dtype) / scale
    V_warm = jnp.where(jnp.isfinite(U_warm), U_warm, 0.0).astype(dtype) / scale
    X_nan = jnp.zeros((N + 1, vehicle.STATE_DIM), dtype)
    X0, V0 = clipped_rollout(X_nan, V_warm, params.x0, v_prev, scale, vp, cfg)
    return scale, v_prev, X0, V0


def choose(Xc, Vc, Jc, Pc, J, P):
    """The candidate step to take: ``(best, accept)``, the index of the candidate (Xc (m, N+1, 8), Vc (m, N,
    2), merit terms Jc, Pc (m,)) of lowest merit ``Jc + Pc`` among the finite ones, and whether its merit is
    below the iterate's ``J + P``."""
    Mc = Jc + Pc
    good = jnp.isfinite(Mc) & jnp.all(jnp.isfinite(Xc), axis=(1, 2)) & jnp.all(jnp.isfinite(Vc), axis=(1, 2))
    Mc = jnp.where(good, Mc, jnp.asarray(jnp.inf, Mc.dtype))
    best = jnp.argmin(Mc)
    return best, Mc[best] < J + P


FILTER_RESTORE = 0.9  # a restoration step must bring the violation below this fraction of the iterate's


def filter_choose(Xc, Vc, Jc, Pc, Tc, J, P, T, solver: SolverConfig):
    """:func:`choose` with the feasibility filter of ``SolverConfig(acceptance="filter")``: ``(best,
    accept)`` among the candidates (violations ``Tc`` (m,)) given the iterate's merit terms ``J, P`` and
    violation ``T``. First choice: the candidate of lowest merit among the finite ones that lower the merit and
    keep ``Tc <= max(T, filter_tol)``; else the one of lowest ``Tc`` if ``Tc < FILTER_RESTORE * T``
    (restoration); else none (the iterate stays)."""
    inf = jnp.asarray(jnp.inf, Jc.dtype)
    Mc = Jc + Pc
    good = (
        jnp.isfinite(Mc)
        & jnp.isfinite(Tc)
        & jnp.all(jnp.isfinite(Xc), axis=(1, 2))
        & jnp.all(jnp.isfinite(Vc), axis=(1, 2))
    )
    ok = good & (Mc < J + P) & (Tc <= jnp.maximum(T, solver.filter_tol))
    restore = good & (Tc < FILTER_RESTORE * T)
    best_ok = jnp.argmin(jnp.where(ok, Mc, inf))
    best_rs = jnp.argmin(jnp.where(restore, Tc, inf))
    any_ok = jnp.any(ok)
    return jnp.where(any_ok, best_ok, best_rs), any_ok | jnp.any(restore)


def package(
    X, V, J, P, g, scale, iters, decrease, merit_history, multipliers, qp_residual, solver
) -> JSolution:
    """The :class:`JSolution` of the final iterate (X (N+1, 8), V (N, 2) scaled, merit terms J, P) with its
    constraints ``g`` (N, 14) (:func:`node_constraints`), ``iters`` accepted iterations and the last
    iteration's model-predicted merit ``decrease``: converged when ``decrease <= tol (1 + |J + P|)``."""
    U = V * scale
    viol = jnp.max(jnp.maximum(g, 0.0))
    finite = jnp.isfinite(J) & jnp.isfinite(P) & jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(U))
    converged = finite & (decrease <= solver.tol * (1.0 + jnp.abs(J + P)))
    return JSolution(
        U=U,
        X=X,
        cost=J,
        penalty=P,
        max_violation=viol,
        iters=iters,
        converged=converged,
        finite=finite,
        merit_history=merit_history,
        multipliers=multipliers,
        qp_residual=qp_residual,
    )

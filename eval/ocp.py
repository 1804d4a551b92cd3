"""The exact Spatial Envelope MPC as a CasADi NLP solved by IPOPT — the paper's eq. (15)–(16).

Built from :mod:`jaxrace.mpc`'s backend-agnostic terms evaluated on CasADi ``SX`` symbols, so the exact solver
and the JAX solver optimise the identical problem.

Layout (stage-ordered, the order FATROP would also need)::

    w = [x_0, u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N]              (8 (N+1) + 2 N,)
    g = [x_0 - x_init,                                                 (8,)     == 0
         x_1 - F(x_0, u_0), h(x_1),                                    (8 + 8,) == 0, <= 0
         ...,
         x_N - F(x_{N-1}, u_{N-1}), h(x_N)]
    p = [x_init (8), u_prev (2), lin (N+1, 7), other (N+1, 4), ref (N_p, 5), lambda_ref, v_term]   (row-major)

``F`` is :func:`jaxrace.vehicle.rk4_step` with ``cfg.substeps`` sub-steps, ``h`` is
:func:`jaxrace.mpc.path_constraints` (slip angles inside the sliding angle, Fx inside the friction circle,
the body inside the track edges),
the objective is ``J_prog + sum_k (J_input + J_smooth)(u_k) + sum_{k>=1} (J_safe + J_avoid)(x_k) +
lambda_ref J_ref + J_term(x_N)`` exactly as :func:`jaxrace.mpc.total_cost` sums it (``J_term`` the soft
terminal speed limit of :func:`jaxrace.mpc.terminal_cost`, with ``v_term`` from
:func:`jaxrace.mpc.terminal_speed_limit` at the warm start's last frame), plus the exact penalty of the slacks
that soften the path constraints (friction, track edges) of the first ``SolverOptions.soft_nodes`` nodes (appended to ``w`` after
the stage-ordered block, node by node: one per row, or one per pair of rows, ``SolverOptions.shared_slacks``). ``lambda_ref`` is a parameter, so the
benchmark (0) and the proposed controller share one compiled solver.

Derivatives: IPOPT gets the exact objective gradient, the exact constraint Jacobian assembled per interval
(``SolverOptions.structured_derivatives``), and the Hessian of the Lagrangian, also per interval, with the squared state penalties (J_safe, J_avoid) by their Gauss-Newton part
(``SolverOptions.penalty_hessian``): the same KKT points, without the avoidance term's negative curvature.

Real-time rules (the paper's Sec. IV-A): every solve is warm-started from the shifted previous solution (primal and
dual) and bounded to ``SolverOptions.max_wall_time_s``; when IPOPT fails, times out or returns a non-finite
point, the shifted previous plan is kept and its next input applied (a *fallback*); with no plan at all the
neutral input of :func:`neutral_input` (hold the wheel, release the pedals) is applied.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time

import casadi as ca
import numpy as np

from jaxrace import backend, mpc, vehicle

NX = vehicle.STATE_DIM
NU = vehicle.INPUT_DIM
NH = mpc.NUM_PATH_CONSTRAINTS  # path constraints per node (jaxrace.mpc.path_constraints)
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
# A solve that ran out of its budget (time or iterations) before converging; its last iterate may be applied
# (``SolverOptions.iterate_max_violation``).
OUT_OF_BUDGET_STATUSES = (
    "Maximum_CpuTime_Exceeded",
    "Maximum_WallTime_Exceeded",
    "Maximum_Iterations_Exceeded",
)


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """IPOPT settings of one MPC.

    Attributes:
      max_wall_time_s: time limit of one solve [s] (the paper's 0.1 s control interval), on ``limit_clock``.
      limit_clock: ``"cpu"`` bounds each solve by its process CPU time (IPOPT ``max_cpu_time``), ``"wall"``
        by wall-clock time (``max_wall_time``). On a dedicated core the two agree; on a shared machine CPU
        time keeps the closed loop independent of what else runs there, so ``"cpu"`` is the default. Both
        clocks are recorded for every solve.
      max_iter: IPOPT iteration limit per solve.
      tol: IPOPT's convergence tolerance on the scaled KKT error.
      acceptable_tol: IPOPT's "acceptable" tolerance (a solve that stalls there still counts as solved).
      acceptable_iter: consecutive acceptable iterations before IPOPT stops there.
      mu_init: initial barrier parameter of the warm-started solves; small because the shifted primal-dual
        warm start is already near-optimal. Measured on 150 solo steps of Thunderhill West: 1e-3 -> 15.3
        iterations (mean), 1e-4 -> 8.2, 1e-5 -> 6.2 (median 5), with the identical closed loop. The
        initialisation solve (cold) uses IPOPT's default 0.1.
      mu_strategy: IPOPT's barrier update, ``"adaptive"`` (Nocedal, Wächter & Waltz's free mode with a
        globalising monotone fallback) or ``"monotone"`` (Fiacco–McCormick, IPOPT's default). The parameters
        change every step (the other car moves, the policy's reference points move), so a warm start is
        close in the primal but not always in the complementarity, and a monotone barrier decreasing from a
        tiny ``mu_init`` stalls there. Measured with ``python -m eval --workers 2`` (9 segments, same
        policy), monotone -> adaptive: proposed 22.9 -> 15.4 IPOPT iterations, 44.5 -> 35.0 ms mean
        solve, 34.6 -> 12.6 fallbacks per run; benchmark 11.8 -> 10.5 iterations, 10.3 -> 13.8 fallbacks.
      warm_start: primal-dual warm start (``warm_start_init_point``); False gives cold starts.
      bound_push: IPOPT's ``warm_start_bound_push`` / ``warm_start_mult_bound_push`` [-].
      init_wall_time_s: wall-clock limit of the initialisation solve [s]: the first solve of a run, made
        before the clock starts (a car on the grid has its first plan ready), so it is not bound to the
        control interval. It is recorded but kept out of the per-step solve-time statistics.
      init_max_iter: iteration limit of the initialisation solve.
      soft_nodes: the path constraints (friction, track edges) of nodes 1..soft_nodes get slacks
        ``sigma >= 0`` with the exact penalty ``soft_weight (sum sigma + sum sigma^2)`` (in the constraints'
        normalised units: 1e4 per metre of track-edge violation). With a feasible problem the slacks are 0
        and the solution is that of the hard one; without them the NLP is infeasible whenever the current
        state cannot keep every node inside (after a disturbance, or a car pushed wide), and IPOPT then fails
        step after step. The default, 30, softens every node of the default horizon. Measured with
        ``python -m eval --controllers benchmark`` (9 segments, monotone barrier): slacks on nodes 1-2 only
        gave 78 and 113 off-track steps with 140 fallbacks in two segments (a cascade of failed solves).
      soft_weight: the slacks' penalty weight [-] (well above the constraints' multipliers).
      shared_slacks: one slack per soft node for each pair of path-constraint rows that bound one quantity
        from both sides (the front slip angle, the rear one, the lateral offset between the two track edges)
        and one for each Fx row (:data:`SHARED_SLACK_OF_ROW`): 5 slacks per node instead of 8. Exact: the two
        rows of a pair sum to ``-2 alpha_margin alpha_sl <= 0`` (slip) or ``(2 b - w_left - w_right) /
        edge_scale`` (edges, ``b`` the body's half-width plus ``edge_clearance``), so where that sum is not
        positive at most one row of the pair is violated, the cheapest shared slack is that row's violation,
        and the penalty as a function of the states and inputs is the per-row one at every point: the same
        optima, with the same multipliers of the constraint rows. The condition is ``alpha_margin >= 0``
        (checked) and every track frame at least ``2 b`` wide (the shipped tracks: 7.4 m or more against
        1.92 m). The smaller KKT system makes an IPOPT iteration a little cheaper, at about the same iteration
        counts (measured on recorded ego problems: docs/notes.md, "Shared slacks"). False: one slack per row.
      codegen: compile the NLP's functions to C (once per vehicle/MPC configuration, cached in
        ``cache_dir`` by the hash of the generated code) instead of running them in CasADi's SX virtual
        machine: about 2.5x less time per IPOPT iteration here. Falls back to the virtual machine when
        ``compiler`` is not installed.
      compiler, compiler_flags: the C compiler and its flags (``-O1``: ~40 s to build, most of ``-O2``'s
        speed).
      cache_dir: folder of the compiled libraries (``build/`` is git-ignored).
      fail_solves: indices (0-based, counted per :class:`Ocp`) of solves to report as failed without
        calling IPOPT: the fault injection of the fallback tests. Empty in every real run.
      structured_derivatives: hand IPOPT the constraint Jacobian and the Hessian of the Lagrangian
        assembled from symbolic per-interval blocks (:func:`_stage_derivatives`) instead of CasADi's
        automatic derivatives of the mapped graph. The same matrices (a test compares them); measured on
        8 s of the segment-1 duel, compiled: 0.29 instead of 0.62 ms per Hessian, 0.19 instead of 0.32 ms
        per Jacobian, 1.72 instead of 2.18 ms per IPOPT iteration in all.
      penalty_hessian: how the squared-penalty state terms ``J_safe`` and ``J_avoid`` (``sum_j r_j^2``,
        :func:`jaxrace.mpc.node_residuals`) enter the Hessian of the Lagrangian: ``"gauss-newton"`` keeps
        their Gauss-Newton part ``2 J_r' J_r`` (positive semidefinite) and drops ``2 r_j Hess(r_j)``;
        ``"exact"`` keeps both. The objective, its gradient and the constraints are exact either way, so
        IPOPT's KKT points, and its optimum, are the same; only the Newton model differs. The dropped part is
        the negative curvature of the avoidance ellipse's hill (``Hess(1 - e)`` is negative definite), which
        made IPOPT correct the Hessian's inertia on about a third of its iterations wherever the other car's
        prediction crosses the plan, and those were the solves that ran out of the 100 ms budget. Measured on
        495 recorded ego problems of five Thunderhill duels (docs/notes.md, "Gauss-Newton penalty
        Hessian"). Needs ``structured_derivatives``.
      ipopt_extra: further IPOPT options as ``(name, value)`` pairs (they override the ones above).
      iterate_max_violation: when a real-time solve runs out of its budget (:data:`OUT_OF_BUDGET_STATUSES`),
        apply IPOPT's last iterate instead of the shifted previous plan if it is finite and no constraint
        row is violated by more than this (unscaled: state units for the dynamics gaps, the normalised units
        of :func:`jaxrace.mpc.path_constraints` for the path rows, which the slacks relax). Such a step is
        not converged and not a fallback: :attr:`Solution.partial` marks it and eval counts it apart.
        ``None`` disables it (every out-of-budget solve falls back). Why: an interior-point iterate after
        15-30 iterations is usually much closer to the converged solution than the plan of 0.1 s ago
        (measurements: docs/notes.md, "Out-of-budget solves").
    """

    max_wall_time_s: float = 0.1
    limit_clock: str = "cpu"
    max_iter: int = 100
    tol: float = 1e-4
    acceptable_tol: float = 1e-2
    acceptable_iter: int = 5
    mu_init: float = 1e-5
    mu_strategy: str = "adaptive"
    warm_start: bool = True
    bound_push: float = 1e-6
    init_wall_time_s: float = 5.0
    init_max_iter: int = 500
    soft_nodes: int = 30
    soft_weight: float = 1e3
    shared_slacks: bool = True
    codegen: bool = True
    compiler: str = "gcc"
    compiler_flags: tuple[str, ...] = ("-O1",)
    cache_dir: str = os.path.join(
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "build", "casadi"
    )
    fail_solves: tuple[int, ...] = ()
    structured_derivatives: bool = True
    penalty_hessian: str = "gauss-newton"
    ipopt_extra: tuple[tuple[str, object], ...] = ()
    iterate_max_violation: float | None = 0.1

    def __post_init__(self):
        if self.iterate_max_violation is not None and not self.iterate_max_violation >= 0:
            raise ValueError(
                "SolverOptions.iterate_max_violation must be None or >= 0 (a constraint violation), "
                f"got {self.iterate_max_violation}"
            )
        if not self.max_wall_time_s > 0:
            raise ValueError(f"SolverOptions.max_wall_time_s must be > 0 s, got {self.max_wall_time_s}")
        if self.limit_clock not in ("cpu", "wall"):
            raise ValueError(f"SolverOptions.limit_clock must be 'cpu' or 'wall', got {self.limit_clock!r}")
        if self.mu_strategy not in ("adaptive", "monotone"):
            raise ValueError(
                f"SolverOptions.mu_strategy must be 'adaptive' or 'monotone', got {self.mu_strategy!r}"
            )
        if self.penalty_hessian not in PENALTY_HESSIANS:
            raise ValueError(
                f"SolverOptions.penalty_hessian must be one of {PENALTY_HESSIANS}, got {self.penalty_hessian!r}"
            )
        if self.penalty_hessian == "gauss-newton" and not self.structured_derivatives:
            raise ValueError(
                "SolverOptions.penalty_hessian='gauss-newton' needs structured_derivatives=True (the "
                "Gauss-Newton blocks are assembled per interval); use penalty_hessian='exact' without them"
            )
        if self.max_iter < 1:
            raise ValueError(f"SolverOptions.max_iter must be >= 1, got {self.max_iter}")


PENALTY_HESSIANS = ("gauss-newton", "exact")
# The slack of each path-constraint row (jaxrace.mpc.path_constraints) with SolverOptions.shared_slacks: the
# two front slip rows, the two rear slip rows and the two edge rows share one; the Fx rows have their own.
SHARED_SLACK_OF_ROW = (0, 0, 1, 1, 2, 3, 4, 4)


def slacks_per_node(opts: SolverOptions) -> int:
    """Slack variables per soft node: 5 with :attr:`SolverOptions.shared_slacks`, else one per row (8)."""
    return max(SHARED_SLACK_OF_ROW) + 1 if opts.shared_slacks else NH


@dataclasses.dataclass
class WarmStart:
    """Initial guess of one solve.

    Attributes:
      X: states (N+1, 8); U: inputs (N, 2).
      lam_x: bound multipliers (n_w,) or None; lam_g: constraint multipliers (n_g,) or None.
      is_plan: True when ``X, U`` is a (shifted) optimal plan that a fallback may apply; False for the
        roll-forward guess before the first solve (a fallback then applies the neutral input).
      s_bar: arc lengths (N+1,) [m] seeding the projection of ``X`` onto the centre line.
    """

    X: np.ndarray
    U: np.ndarray
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    is_plan: bool = False
    s_bar: np.ndarray | None = None


@dataclasses.dataclass
class Solution:
    """Result of one MPC step.

    Attributes:
      X: planned states (N+1, 8); U: planned inputs (N, 2); ``U[0]`` is the input to apply.
      cost: objective value (NaN on a fallback).
      success: IPOPT converged (to tolerance or to the acceptable level) with a finite point.
      status: IPOPT's return status, ``"injected_failure"`` or ``"neutral"``.
      partial: the plan is the last iterate of a solve that ran out of its budget, applied because it met
        ``SolverOptions.iterate_max_violation`` (``success`` and ``fallback`` are both False).
      violation: the largest constraint violation of IPOPT's returned point (inf for a non-finite point, NaN
        when IPOPT did not run).
      iters: IPOPT iterations (summed over the solves of this step).
      solve_ms: wall time of this step's solves [ms].
      cpu_ms: process CPU time of this step's solves [ms].
      fallback: the shifted previous plan (or the neutral input) is applied instead of a new solution.
      lin: the track frames (N+1, 7) the solve used (None on a fallback).
      guess: primal-dual point to warm-start the next solve from (before shifting): the solution, or on a
        failure IPOPT's last finite iterate (applied only when ``partial``).
      has_plan: ``X, U`` is an optimal (possibly shifted) plan; False while only the neutral input exists.
      guided_failed: (a two-stage step, :meth:`eval.planner.Planner.step` with ``guide``) the guided solve
        failed and the benchmark solution of the same step is applied (not a fallback: that plan is new).
    """

    X: np.ndarray
    U: np.ndarray
    cost: float
    success: bool
    status: str
    iters: int
    solve_ms: float
    fallback: bool
    cpu_ms: float = 0.0
    lin: np.ndarray | None = None
    guess: WarmStart | None = None
    has_plan: bool = True
    partial: bool = False
    violation: float = float("nan")
    guided_failed: bool = False


# --------------------------------------------------------------------------------------------------------
# Parameter vector
# --------------------------------------------------------------------------------------------------------


def param_size(cfg: mpc.MPCConfig) -> int:
    """Length of the flattened parameter vector ``p``."""
    n1 = cfg.horizon + 1
    return NX + NU + n1 * mpc.LIN_DIM + n1 * mpc.OTHER_DIM + cfg.num_refs * mpc.REF_DIM + 2


def flatten_params(params: mpc.MPCParams, lambda_ref: float, cfg: mpc.MPCConfig) -> np.ndarray:
    """``MPCParams`` + ``lambda_ref`` -> ``p`` (float64), in the layout of the module docstring."""
    n1 = cfg.horizon + 1
    shapes = {
        "x0": (NX,),
        "u_prev": (NU,),
        "lin": (n1, mpc.LIN_DIM),
        "other": (n1, mpc.OTHER_DIM),
        "ref": (cfg.num_refs, mpc.REF_DIM),
    }
    parts = []
    for name, shape in shapes.items():
        v = np.asarray(getattr(params, name), np.float64)
        if v.shape != shape:
            raise ValueError(f"MPCParams.{name} has shape {v.shape}, expected {shape}")
        parts.append(v.reshape(-1))
    parts.append(np.array([float(lambda_ref)]))
    # v_term: no terminal limit (the penalty vanishes) when the caller gives none
    v_term = 1e3 if params.v_term is None else float(params.v_term)
    parts.append(np.array([v_term]))
    p = np.concatenate(parts)
    if not np.all(np.isfinite(p)):
        bad = [n for n in shapes if not np.all(np.isfinite(np.asarray(getattr(params, n))))]
        raise ValueError(f"MPCParams fields {bad} contain NaN or inf")
    return p


# --------------------------------------------------------------------------------------------------------
# NLP
# --------------------------------------------------------------------------------------------------------


class Ocp:
    """One car's compiled MPC (build it with :func:`build_ocp`). ``solve`` is stateless; the warm-start
    bookkeeping across steps lives in :class:`eval.planner.Planner`."""

    def __init__(
        self, vp, cfg, opts, solver, init_solver, n_w, n_g, lbw, ubw, lbg, ubg, x_idx, u_idx, cost_fn
    ):
        self.vp = vp
        self.cfg = cfg
        self.opts = opts
        self.solver = solver
        self.init_solver = init_solver
        self.n_w, self.n_g = n_w, n_g
        self.lbw, self.ubw, self.lbg, self.ubg = lbw, ubw, lbg, ubg
        self.x_idx, self.u_idx = x_idx, u_idx  # (N+1, 8), (N, 2) indices into w
        self.cost_fn = cost_fn  # CasADi Function (w, p) -> J, for checks
        self.num_solves = 0

    # -- packing -------------------------------------------------------------------------------------
    def pack(self, X, U) -> np.ndarray:
        """``(X (N+1, 8), U (N, 2)) -> w``."""
        w = np.zeros(self.n_w)  # slacks (after the stage-ordered block) start at 0
        w[self.x_idx] = X
        w[self.u_idx] = U
        return w

    def unpack(self, w):
        """``w -> (X (N+1, 8), U (N, 2))``."""
        w = np.asarray(w, np.float64).reshape(-1)
        return w[self.x_idx], w[self.u_idx]

    # -- one solve -----------------------------------------------------------------------------------
    def solve(
        self,
        params: mpc.MPCParams,
        warm: WarmStart,
        lambda_ref: float | None = None,
        fallback_plan: tuple[np.ndarray, np.ndarray] | None = None,
        init: bool = False,
    ) -> Solution:
        """Solve once from ``warm``; on failure apply ``fallback_plan`` or the neutral input.

        Args:
          params: this step's parameters (NumPy arrays of the shapes of :class:`jaxrace.mpc.MPCParams`).
          warm: initial guess (primal, and dual if it has multipliers).
          lambda_ref: weight of J_ref (default ``params.lambda_ref``, else ``cfg.lambda_ref``); 0 is the
            benchmark.
          fallback_plan: ``(X, U)`` kept on a failure, its ``U[0]`` applied (the shifted previous plan);
            default ``(warm.X, warm.U)`` when ``warm.is_plan``, else none (the neutral input).
          init: use the initialisation solver (``SolverOptions.init_wall_time_s``), for the first solve of a
            run, before the clock starts.
        """
        lam_ref = float(mpc.jref_weight(params, self.cfg)) if lambda_ref is None else lambda_ref
        p = flatten_params(params, lam_ref, self.cfg)
        if fallback_plan is None and warm.is_plan:
            fallback_plan = (warm.X, warm.U)
        index = self.num_solves
        self.num_solves += 1
        w0 = self.pack(warm.X, warm.U)
        w0[self.x_idx[0]] = np.asarray(params.x0, np.float64)
        lin = np.asarray(params.lin, np.float64)
        if index in self.opts.fail_solves:
            return self._fallback(fallback_plan, warm, "injected_failure", 0, 0.0, None)
        args = {"x0": w0, "p": p, "lbx": self.lbw, "ubx": self.ubw, "lbg": self.lbg, "ubg": self.ubg}
        if self.opts.warm_start and warm.lam_x is not None and warm.lam_g is not None:
            args["lam_x0"] = warm.lam_x
            args["lam_g0"] = warm.lam_g
        solver = self.init_solver if init else self.solver
        t0, c0 = time.perf_counter(), time.process_time()
        res = solver(**args)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        cpu_ms = 1e3 * (time.process_time() - c0)
        stats = solver.stats()
        status = str(stats["return_status"])
        iters = int(stats["iter_count"])
        w = np.asarray(res["x"]).reshape(-1)
        lam_x = np.asarray(res["lam_x"]).reshape(-1)
        lam_g = np.asarray(res["lam_g"]).reshape(-1)
        cost = float(res["f"])
        finite = bool(np.all(np.isfinite(w)) and np.isfinite(cost))
        X, U = self.unpack(w)
        violation = self.violation(w, np.asarray(res["g"]).reshape(-1)) if finite else float("inf")
        # The latest iterate warm-starts the next solve even when it is not applied (it is usually closer to
        # the optimum than the shifted old plan); a non-finite one is discarded.
        iterate = (
            WarmStart(X=X, U=U, lam_x=lam_x, lam_g=lam_g, is_plan=False, s_bar=lin[:, 4]) if finite else None
        )
        partial = (
            not init
            and status in OUT_OF_BUDGET_STATUSES
            and self.opts.iterate_max_violation is not None
            and violation <= self.opts.iterate_max_violation
        )
        if (status not in SUCCESS_STATUSES and not partial) or not finite:
            sol = self._fallback(fallback_plan, warm, status, iters, solve_ms, iterate, cpu_ms)
            sol.violation = violation
            return sol
        iterate.is_plan = True
        return Solution(
            X=X,
            U=U,
            cost=cost,
            success=not partial,
            status=status,
            iters=iters,
            solve_ms=solve_ms,
            cpu_ms=cpu_ms,
            fallback=False,
            lin=lin,
            guess=iterate,
            partial=partial,
            violation=violation,
        )

    def violation(self, w: np.ndarray, g: np.ndarray) -> float:
        """The largest violation of a point ``w`` with constraint values ``g``: of the constraint rows
        (``lbg <= g <= ubg``) and of the variable bounds, unscaled."""
        rows = np.maximum(np.maximum(self.lbg - g, g - self.ubg), 0.0)
        bounds = np.maximum(np.maximum(self.lbw - w, w - self.ubw), 0.0)
        return float(max(rows.max(initial=0.0), bounds.max(initial=0.0)))

    def _fallback(self, plan, warm: WarmStart, status, iters, solve_ms, iterate, cpu_ms=0.0) -> Solution:
        if plan is not None:
            X, U = np.array(plan[0]), np.array(plan[1])
            has_plan = True
        else:
            # No plan exists: the neutral input, and the guess as the nominal prediction.
            X, U = np.array(warm.X), neutral_input(warm.X[0], self.vp, self.cfg.dt, warm.U.shape[0])
            has_plan = False
            status = f"{status}/neutral"
        return Solution(
            X=X,
            U=U,
            cost=float("nan"),
            success=False,
            status=status,
            iters=iters,
            solve_ms=solve_ms,
            cpu_ms=cpu_ms,
            fallback=True,
            lin=None,
            guess=iterate if iterate is not None else dataclasses.replace(warm, is_plan=False),
            has_plan=has_plan,
        )

    # -- checks --------------------------------------------------------------------------------------
    def constraint_residuals(self, X, U, params: mpc.MPCParams) -> dict:
        """Violations of every constraint at ``(X, U)`` (all >= 0; 0 means satisfied).

        Returns ``{"dynamics": (N, 8) |x_{k+1} - F(x_k, u_k)|, "initial": (8,), "path": (N, 8)
        max(h, 0) (friction and track edges, normalised as :func:`jaxrace.mpc.path_constraints` gives them), "state_bounds": (N+1, 8), "input_bounds": (N, 2)}``.
        """
        N = self.cfg.horizon
        X, U = np.asarray(X, np.float64), np.asarray(U, np.float64)
        lin = np.asarray(params.lin, np.float64)
        x_next = np.stack(
            [vehicle.rk4_step(X[k], U[k], self.vp, self.cfg.dt, self.cfg.substeps) for k in range(N)]
        )
        path = np.array(
            [
                [float(h) for h in mpc.path_constraints(X[k], lin[k], self.vp, self.cfg, backend.NUMPY)]
                for k in range(1, N + 1)
            ]
        )
        lo, hi = mpc.state_bounds(self.vp, self.cfg)
        ulo, uhi = mpc.input_bounds(self.vp)
        lo, hi, ulo, uhi = map(np.asarray, (lo, hi, ulo, uhi))
        return {
            "dynamics": np.abs(X[1:] - x_next),
            "initial": np.abs(X[0] - np.asarray(params.x0)),
            "path": np.maximum(path, 0.0),
            "state_bounds": np.maximum(np.maximum(lo - X[1:], X[1:] - hi), 0.0),
            "input_bounds": np.maximum(np.maximum(ulo - U, U - uhi), 0.0),
        }


def neutral_input(x0, vp: vehicle.VehicleParams, dt: float, n: int) -> np.ndarray:
    """The input sequence (n, 2) applied when no plan exists: hold the wheel (``delta_dot = 0``) and release
    the pedals (the jerk that brings the acceleration command ``ax`` to 0 as fast as ``|jx| <= jerk_max``
    allows, then 0). The paper's "neutral control input"; with inputs that are rates, ``u = 0`` would instead
    hold whatever braking the last plan commanded, down to a standstill."""
    U = np.zeros((n, NU))
    ax = float(x0[7])
    for k in range(n):
        U[k, 1] = np.clip(-ax / dt, -vp.jerk_max, vp.jerk_max)
        ax += U[k, 1] * dt
    return U


def _stage_function(vp: vehicle.VehicleParams, cfg: mpc.MPCConfig) -> ca.Function:
    """One interval of the NLP as an SX Function (so the NLP is N calls of it, mapped):

    ``(x_k, u_k, x_{k+1}, u_{k-1}, lin_{k+1}, other_{k+1}) -> (gap (8,), h(x_{k+1}) (8,), cost, cost_u, r)``
    with ``gap = x_{k+1} - RK4(x_k, u_k)`` (``cfg.substeps`` sub-steps of eq. (3)), ``h`` the path
    constraints (friction, track edges), ``cost = (J_input + J_smooth)(u_k) + (J_safe + J_avoid)(x_{k+1})``,
    ``cost_u = (J_input + J_smooth)(u_k)`` and ``r`` the weighted residuals of the state penalties
    (:func:`jaxrace.mpc.node_residuals`), ``cost = cost_u + r'r``; the last two serve the Gauss-Newton
    Hessian (:func:`_stage_derivatives`).
    """
    xp = backend.CASADI
    x, u, xn = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("xn", NX)
    ul, ln, on = ca.SX.sym("ul", NU), ca.SX.sym("lin", mpc.LIN_DIM), ca.SX.sym("other", mpc.OTHER_DIM)
    gap = xn - vehicle.rk4_step(x, u, vp, cfg.dt, cfg.substeps, xp)  # multiple-shooting gap
    h = ca.vertcat(*mpc.path_constraints(xn, ln, vp, cfg, xp))  # friction and track edges (eq. (16))
    cost_u = mpc.input_cost(u, ul, vp, cfg, xp)
    cost = cost_u + mpc.node_cost(xn, ln, on, vp, cfg, xp, True)
    r = ca.vertcat(*mpc.node_residuals(xn, ln, on, vp, cfg, xp, True))
    return ca.Function("stage", [x, u, xn, ul, ln, on], [gap, h, cost, cost_u, r])


def _stage_derivatives(
    stage: ca.Function, penalty_hessian: str = "exact"
) -> tuple[ca.Function, tuple, ca.Function, tuple]:
    """Symbolic (SX) derivatives of one interval with respect to its variables ``z = (x_k, u_k, x_{k+1},
    u_{k-1})``: the Jacobian of its constraints ``(gap, h)`` and the Hessian of its Lagrangian
    ``lam_f cost + lam_gap' gap + lam_h' h``; with ``penalty_hessian="gauss-newton"`` the state penalties'
    part ``lam_f Hess(r'r)`` is replaced by its Gauss-Newton part ``2 lam_f J_r' J_r``
    (:attr:`SolverOptions.penalty_hessian`).

    Each is returned as a Function of the interval's inputs giving the block's structural non-zeros as one
    column, with the block's (row, column) pattern. IPOPT's exact derivatives of the whole NLP are these blocks
    scattered to the variables' indices, plus the derivatives of the few terms outside the intervals
    (:func:`_structured_derivatives`). Differentiating one SX interval symbolically gives much less work per
    call than CasADi's colouring of the mapped MX graph (measured: 2.2x less Hessian time)."""
    x, u, xn, ul = (ca.SX.sym(n, stage.size1_in(i)) for i, n in enumerate(("x", "u", "xn", "ul")))
    ln, on = ca.SX.sym("lin", stage.size1_in(4)), ca.SX.sym("other", stage.size1_in(5))
    lf, lgap, lh = ca.SX.sym("lf"), ca.SX.sym("lgap", NX), ca.SX.sym("lh", NH)
    gap, h, cost, cost_u, r = stage(x, u, xn, ul, ln, on)
    z = ca.vertcat(x, u, xn, ul)
    jac = ca.jacobian(ca.vertcat(gap, h), z)
    constraints = ca.dot(lgap, gap) + ca.dot(lh, h)
    if penalty_hessian == "gauss-newton":
        J_r = ca.jacobian(r, z)
        hess = ca.hessian(lf * cost_u + constraints, z)[0] + 2.0 * lf * ca.mtimes(J_r.T, J_r)
    else:
        hess = ca.hessian(lf * cost + constraints, z)[0]
    inputs = [x, u, xn, ul, ln, on]
    jac_fn = ca.Function("stage_jac", inputs, [ca.vertcat(*jac.nonzeros())])
    hess_fn = ca.Function("stage_hess", [*inputs, lf, lgap, lh], [ca.vertcat(*hess.nonzeros())])
    return jac_fn, jac.sparsity().get_triplet(), hess_fn, hess.sparsity().get_triplet()


def _scatter(blocks: ca.MX, pattern: tuple, row_of, col_of, shape: tuple[int, int]) -> ca.MX:
    """Sum of the interval blocks as one sparse ``shape`` matrix: ``blocks`` (nnz, N) holds each interval's
    non-zeros in ``pattern`` (rows, cols); ``row_of(k, r)`` / ``col_of(k, c)`` give interval ``k``'s global
    index of a local row / column, or -1 where it is no variable (then the entry is dropped)."""
    ra, cb = pattern
    nnz, N = len(ra), blocks.shape[1]
    rows, cols = [], []
    for k in range(N):
        for j, (r, c) in enumerate(zip(ra, cb)):
            i_r, i_c = row_of(k, r), col_of(k, c)
            if i_r >= 0 and i_c >= 0:
                rows.append(i_c * shape[0] + i_r)  # column-major position in the (shape) matrix
                cols.append(k * nnz + j)
    scatter = ca.DM(ca.Sparsity.triplet(shape[0] * shape[1], N * nnz, rows, cols), [1.0] * len(rows))
    return ca.reshape(ca.mtimes(scatter, ca.vec(blocks)), *shape)


def _compiled_library(nlp: dict, name: str, opts: SolverOptions, extra: dict | None = None) -> str | None:
    """Generate C code for the NLP's functions, compile it once (cached by the hash of the code) and return
    the shared library's path; None where no C compiler is available."""
    import hashlib
    import shutil
    import subprocess
    import tempfile

    cc = shutil.which(opts.compiler)
    if cc is None:
        return None
    extra = extra or {}
    cache = os.path.abspath(opts.cache_dir)
    os.makedirs(cache, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        probe = ca.nlpsol(name, "ipopt", nlp, {"print_time": False, **extra})
        # The functions IPOPT calls, by the names nlpsol looks up in a library (a custom ``hess_lag`` is not
        # among what ``generate_dependencies`` writes, so the generator is driven here).
        gen = ca.CodeGenerator(f"{name}.c")
        gen.add(probe.oracle())
        for fn in ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_grad"):
            gen.add(probe.get_function(fn))
        gen.add(extra.get("jac_g") or probe.get_function("nlp_jac_g"))
        gen.add(extra.get("hess_lag") or probe.get_function("nlp_hess_l"))
        gen.generate(tmp + os.sep)
        src = os.path.join(tmp, f"{name}.c")
        with open(src, "rb") as f:
            digest = hashlib.sha256(f.read() + " ".join(opts.compiler_flags).encode()).hexdigest()[:16]
        lib = os.path.join(cache, f"{name}_{digest}.so")
        if not os.path.isfile(lib):
            out = os.path.join(tmp, "lib.so")
            subprocess.run([cc, "-fPIC", "-shared", *opts.compiler_flags, src, "-o", out], check=True)
            os.replace(out, lib)  # atomic: parallel workers never load a half-written library
            for stale in os.listdir(cache):  # older builds of this configuration (unlinking is safe on POSIX)
                if stale.startswith(f"{name}_") and stale.endswith(".so") and stale != os.path.basename(lib):
                    with contextlib.suppress(OSError):
                        os.remove(os.path.join(cache, stale))
    return lib


def build_ocp(vp: vehicle.VehicleParams, cfg: mpc.MPCConfig, solver_opts: SolverOptions | None = None) -> Ocp:
    """Build one car's NLP (module docstring) and its IPOPT solvers.

    The NLP is written in CasADi MX as ``N`` mapped calls of one SX stage function (:func:`_stage_function`)
    plus the progress and reference terms; with ``solver_opts.codegen`` its functions (objective,
    constraints, Jacobian, Hessian of the Lagrangian) are compiled to C once and cached, otherwise they are
    expanded to SX (``expand=True``) and run in CasADi's virtual machine. Both evaluate the same expressions.

    Args:
      vp: vehicle parameters of the car (Python floats).
      cfg: its MPC configuration (horizon, weights, margins).
      solver_opts: IPOPT settings; default :class:`SolverOptions`.
    """
    opts = solver_opts or SolverOptions()
    if opts.shared_slacks and cfg.alpha_margin < 0:
        raise ValueError(
            f"SolverOptions.shared_slacks needs MPCConfig.alpha_margin >= 0 (then the two slip rows of an axle "
            f"are never violated together), got {cfg.alpha_margin}"
        )
    xp = backend.CASADI
    N = cfg.horizon
    n_avoid = N if cfg.avoid_nodes is None else cfg.avoid_nodes
    stage = NX + NU

    # ---- decision variables, stage-ordered: w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N] ----
    n_soft = min(opts.soft_nodes, N)
    n_slack = slacks_per_node(opts)
    w = ca.MX.sym("w", N * stage + NX + n_soft * n_slack)
    body = ca.reshape(w[: N * stage], stage, N)
    X = ca.horzcat(body[:NX, :], w[N * stage : N * stage + NX])  # (8, N+1)
    slack = ca.reshape(w[N * stage + NX :], n_slack, n_soft)  # (n_slack, n_soft) >= 0, after the stage block
    # each row's slack (NH, n_soft): a pair of rows shares one (SolverOptions.shared_slacks)
    slack_of_row = slack[list(SHARED_SLACK_OF_ROW), :] if opts.shared_slacks else slack
    U = body[NX:, :]  # (2, N)
    x_idx = np.array([[k * stage + i for i in range(NX)] for k in range(N + 1)])
    u_idx = np.array([[k * stage + NX + i for i in range(NU)] for k in range(N)])

    # ---- parameters p = [x_init, u_prev, lin, other, ref, lambda_ref] ----
    P = ca.MX.sym("p", param_size(cfg))
    n1 = N + 1
    i0 = NX + NU
    x_init, u_prev = P[:NX], P[NX:i0]
    lin = ca.reshape(P[i0 : i0 + n1 * mpc.LIN_DIM], mpc.LIN_DIM, n1)  # column k = lin_k (row-major input)
    i1 = i0 + n1 * mpc.LIN_DIM
    other = ca.reshape(P[i1 : i1 + n1 * mpc.OTHER_DIM], mpc.OTHER_DIM, n1)
    i2 = i1 + n1 * mpc.OTHER_DIM
    ref = ca.reshape(P[i2 : i2 + cfg.num_refs * mpc.REF_DIM], mpc.REF_DIM, cfg.num_refs)
    lam_ref = P[i2 + cfg.num_refs * mpc.REF_DIM]
    v_term = P[i2 + cfg.num_refs * mpc.REF_DIM + 1]
    # Avoidance only on nodes 1..n_avoid: the activity column of `other`, masked.
    mask = ca.DM([[1.0 if k < n_avoid else 0.0 for k in range(N)]])
    other_next = ca.vertcat(other[:3, 1:], other[3, 1:] * mask)

    # ---- the N intervals: gaps, path constraints (friction, track edges), J_input + J_smooth + J_safe + J_avoid ----
    u_last = ca.horzcat(u_prev, U[:, : N - 1])
    stage_fn = _stage_function(vp, cfg)
    gaps, hs, costs, _, _ = stage_fn.map(N)(X[:, :N], U, X[:, 1:], u_last, lin[:, 1:], other_next)
    J_stages = ca.sum2(costs)
    J = J_stages
    if n_soft:
        # Friction constraints of the first nodes are soft (exact L1 penalty): the current state alone may
        # violate them after a disturbance, which would make the NLP infeasible.
        hs = ca.horzcat(hs[:, :n_soft] - slack_of_row, hs[:, n_soft:])
        J += opts.soft_weight * ca.sum1(ca.sum2(slack)) + opts.soft_weight * ca.sum1(ca.sum2(slack * slack))
    J += mpc.progress_cost(X[:, N], lin[:, N], X[:, 0], lin[:, 0], cfg, xp)  # J_prog
    for i, (k, wt) in enumerate(zip(cfg.ref_nodes, cfg.ref_weights)):
        J += lam_ref * mpc.reference_cost(X[:, k], ref[:, i], wt, cfg, xp)  # lambda_ref J_ref, eq. (15)
    J += mpc.terminal_cost(X[:, N], v_term, cfg, xp)  # soft terminal speed limit

    # ---- constraints, stage-ordered: [x_0 - x_init, gap_0, h_1, gap_1, h_2, ...] ----
    g = ca.vertcat(X[:, 0] - x_init, ca.vec(ca.vertcat(gaps, hs)))
    lbg = np.concatenate([np.zeros(NX), np.tile(np.concatenate([np.zeros(NX), np.full(NH, -np.inf)]), N)])
    ubg = np.zeros(NX + N * (NX + NH))

    # ---- bounds: state bounds on x_1..x_N (x_0 is fixed by its equality), input bounds on every u_k ----
    xlo, xhi = mpc.state_bounds(vp, cfg)
    ulo, uhi = mpc.input_bounds(vp)
    lbw, ubw = np.full(w.shape[0], -np.inf), np.full(w.shape[0], np.inf)
    for k in range(1, N + 1):
        lbw[x_idx[k]], ubw[x_idx[k]] = xlo, xhi
    for k in range(N):
        lbw[u_idx[k]], ubw[u_idx[k]] = ulo, uhi
    lbw[N * stage + NX :] = 0.0  # slacks

    ipopt = {
        "print_level": 0,
        "sb": "yes",
        "tol": opts.tol,
        "acceptable_tol": opts.acceptable_tol,
        "acceptable_iter": opts.acceptable_iter,
        "mu_init": opts.mu_init,
        "mu_strategy": opts.mu_strategy,
        "linear_solver": "mumps",
        **dict(opts.ipopt_extra),
    }
    if opts.warm_start:
        ipopt.update(
            {
                "warm_start_init_point": "yes",
                "warm_start_bound_push": opts.bound_push,
                "warm_start_mult_bound_push": opts.bound_push,
                "warm_start_slack_bound_push": opts.bound_push,
            }
        )
    nlp = {"x": w, "p": P, "f": J, "g": g}
    solver_extra = {}
    if opts.structured_derivatives:
        slack_part = ca.horzcat(-slack_of_row, ca.MX(NH, N - n_soft)) if n_soft else ca.MX(NH, N)
        g_rest = ca.vertcat(X[:, 0] - x_init, ca.vec(ca.vertcat(ca.MX(NX, N), slack_part)))
        solver_extra = _structured_derivatives(
            w,
            P,
            g,
            g_rest,
            J - J_stages,
            stage_fn,
            (X, U, u_last, lin, other_next),
            x_idx,
            u_idx,
            opts.penalty_hessian,
        )
    # One tag per layout and Hessian (a build deletes the older libraries of its own tag only).
    layout = "_paired" if opts.shared_slacks else ""
    tag = f"mpc_{_fingerprint(vp, cfg)}{layout}_{'gn' if opts.penalty_hessian == 'gauss-newton' else 'exact'}"
    lib = _compiled_library(nlp, tag, opts, solver_extra) if opts.codegen else None

    def make(name, limit_s, iters, warm_start):
        limit = "max_cpu_time" if opts.limit_clock == "cpu" else "max_wall_time"
        o = dict(ipopt, max_iter=iters, **{limit: limit_s})
        if not warm_start:
            for key in [k for k in o if k.startswith("warm_start")]:
                del o[key]
            del o["mu_init"]  # a cold start: IPOPT's default barrier start
        # calc_lam_p off: the multipliers of the parameters are never used, and their gradient (the Lagrangian's
        # with respect to p) would be one more evaluation per solve, NaN where the other car is inactive (the
        # avoidance residual's sqrt(w_avoid a) has an infinite slope at a = 0)
        common = {
            "print_time": False,
            "error_on_fail": False,
            "calc_lam_p": False,
            "ipopt": o,
            **solver_extra,
        }
        if lib is not None:
            return ca.nlpsol(name, "ipopt", lib, {k: v for k, v in common.items() if k not in solver_extra})
        return ca.nlpsol(name, "ipopt", nlp, {**common, "expand": True})

    solver = make("mpc", opts.max_wall_time_s, opts.max_iter, opts.warm_start)
    # The initialisation solve starts from a guess without multipliers: IPOPT's default (cold) start.
    init_solver = make("mpc_init", opts.init_wall_time_s, opts.init_max_iter, False)
    cost_fn = ca.Function("J", [w, P], [J])
    o = Ocp(
        vp, cfg, opts, solver, init_solver, w.shape[0], g.shape[0], lbw, ubw, lbg, ubg, x_idx, u_idx, cost_fn
    )
    o.compiled = lib
    return o


def _structured_derivatives(
    w, P, g, g_rest, J_rest, stage_fn, nodes, x_idx, u_idx, penalty_hessian: str = "exact"
) -> dict:
    """IPOPT's ``jac_g`` ``(w, p) -> (g, dg/dw)`` and ``hess_lag`` ``(w, p, lam_f, lam_g) -> triu(Hessian of
    the Lagrangian)``, assembled from the interval blocks of :func:`_stage_derivatives` plus the MX
    derivatives of ``g_rest`` (the constraints' parts outside the intervals: the initial-state equality and
    the slacks, both linear) and ``J_rest`` (the objective terms outside them: progress, J_ref, terminal,
    slacks). With ``penalty_hessian="exact"`` the same derivatives as CasADi's automatic ones (a test compares
    them), with less work per call; with ``"gauss-newton"`` the intervals' state penalties enter the Hessian by
    their Gauss-Newton part (:func:`_stage_derivatives`).
    """
    X, U, u_last, lin, other_next = nodes
    N = U.shape[1]
    n_w, n_g = w.shape[0], g.shape[0]
    args = (X[:, :N], U, X[:, 1:], u_last, lin[:, 1:], other_next)
    jac_fn, jac_pat, hess_fn, hess_pat = _stage_derivatives(stage_fn, penalty_hessian)

    def var(k, i):  # interval k's local variable i -> index in w (-1: u_{-1} is the parameter u_prev)
        if i < NX + NU:
            return int(x_idx[k][i]) if i < NX else int(u_idx[k][i - NX])
        if i < 2 * NX + NU:
            return int(x_idx[k + 1][i - NX - NU])
        return int(u_idx[k - 1][i - 2 * NX - NU]) if k else -1

    def con(k, r):  # interval k's local constraint r -> row in g
        return NX + k * (NX + NH) + r

    jac = _scatter(jac_fn.map(N)(*args), jac_pat, con, var, (n_g, n_w)) + ca.jacobian(g_rest, w)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_g)
    lam = ca.reshape(lam_g[NX:], NX + NH, N)
    blocks = hess_fn.map(N)(*args, lam_f, lam[:NX, :], lam[NX:, :])
    hess = _scatter(blocks, hess_pat, var, var, (n_w, n_w)) + ca.hessian(lam_f * J_rest, w)[0]
    return {
        "jac_g": ca.Function("nlp_jac_g", [w, P], [g, jac], ["x", "p"], ["g", "jac_g_x"]),
        "hess_lag": ca.Function(
            "nlp_hess_l",
            [w, P, lam_f, lam_g],
            [ca.triu(hess)],
            ["x", "p", "lam_f", "lam_g"],
            ["triu_hess_gamma_x_x"],
        ),
    }


def _fingerprint(vp, cfg) -> str:
    import hashlib

    return hashlib.sha256(repr((vp, cfg)).encode()).hexdigest()[:8]

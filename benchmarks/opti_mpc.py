"""The ego MPC's NLP written the straightforward way, with CasADi's ``Opti`` — the baselines of the solve-time
benchmark.

The problem is the one :func:`eval.ocp.build_ocp` builds — the same :mod:`jaxrace.mpc` cost terms (including
the soft terminal speed limit ``J_term`` with its parameter ``v_term``) and path constraints, the same :func:`jaxrace.vehicle.rk4_step` gaps, the same bounds and the same soft friction
constraints on the first ``SolverOptions.soft_nodes`` nodes (slack ``sigma >= 0`` with the exact penalty
``soft_weight (sum sigma + sum sigma^2)``, one per row or, with ``SolverOptions.shared_slacks``, one per pair of
rows) — so every formulation has the same optimum. What differs is how it
is handed to the solver:

* **naive** — ``Opti`` on MX symbols, no ``expand``, every bound a general constraint, IPOPT's default
  options apart from the tolerances (``tol``/``acceptable_tol``/``acceptable_iter`` equal to the tuned
  solver's, so both stop at the same accuracy) and a cold start: the primal guess is the roll-forward guess
  of a first solve (:func:`eval.planner.roll_forward_guess`), no multipliers, IPOPT's default barrier start.
* **fatrop** — the same ``Opti`` problem with ``expand=True`` and FATROP with ``structure_detection="auto"``.
  FATROP needs the variables in stage order ``[x_0, u_0, x_1, u_1, sigma_1, ..., x_N]`` and the
  constraints in stage order ``[gap_0, stage-0 constraints, gap_1, stage-1 constraints, ..., gap_{N-1},
  stage-(N-1) constraints, stage-N constraints]`` with ``gap_k = x_{k+1} - F(x_k, u_k)`` (its structure
  detection starts a stage at each gap; a slack is a "control" of the node whose path constraints it
  relaxes), which is the order :func:`build` declares them in.

``Opti`` orders decision variables and constraints as they are declared, so one builder serves both.
"""

from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np

from eval import ocp as ocp_lib
from jaxrace import backend, mpc, vehicle

NX, NU = vehicle.STATE_DIM, vehicle.INPUT_DIM
NO_TERMINAL_LIMIT = 1e3  # [m/s] the v_term of a problem without one (eval.ocp.flatten_params' choice)


@dataclasses.dataclass
class OptiResult:
    """One solve of an :class:`OptiMPC`.

    Attributes:
      X: states (N+1, 8); U: inputs (N, 2) (the solver's last iterate, also on a failure).
      cost: objective value, including the soft-constraint penalty (the tuned solver's ``Solution.cost``).
      success: the solver reported success and the point is finite.
      status: the solver's return status.
      iters: iterations.
      solve_ms: wall time of the ``opti.solve()`` call [ms] (including Opti's own per-call work; the first
        call of an :class:`OptiMPC` also builds the solver and its derivatives: make an untimed one first).
      solver_ms: wall time the solver itself reports (``t_wall_total``) [ms], NaN if it does not.
    """

    X: np.ndarray
    U: np.ndarray
    cost: float
    success: bool
    status: str
    iters: int
    solve_ms: float
    solver_ms: float


class OptiMPC:
    """The ego MPC NLP as an ``Opti`` problem (module docstring); build with :func:`build`."""

    def __init__(self, opti, X, U, slacks, p, cfg, solver_name):
        self.opti, self.X, self.U, self.slacks, self.p = opti, X, U, slacks, p
        self.cfg = cfg
        self.solver_name = solver_name

    def solve(self, params: mpc.MPCParams, lambda_ref: float, X0, U0) -> OptiResult:
        """Solve with parameters ``params`` from the primal guess ``(X0 (N+1, 8), U0 (N, 2))`` (slacks 0, no
        multipliers)."""
        o, p = self.opti, self.p
        o.set_value(p["x_init"], np.asarray(params.x0, np.float64))
        o.set_value(p["u_prev"], np.asarray(params.u_prev, np.float64))
        o.set_value(p["lin"], np.asarray(params.lin, np.float64).T)
        o.set_value(p["other"], np.asarray(params.other, np.float64).T)
        o.set_value(p["ref"], np.asarray(params.ref, np.float64).T)
        o.set_value(p["lambda_ref"], float(lambda_ref))
        # As eval.ocp.flatten_params: without a v_term the terminal penalty vanishes.
        v_term = getattr(params, "v_term", None)
        o.set_value(p["v_term"], NO_TERMINAL_LIMIT if v_term is None else float(v_term))
        X0 = np.asarray(X0, np.float64).copy()
        X0[0] = np.asarray(params.x0, np.float64)
        for k, xk in enumerate(self.X):
            o.set_initial(xk, X0[k])
        for k, uk in enumerate(self.U):
            o.set_initial(uk, np.asarray(U0, np.float64)[k])
        for s in self.slacks:
            o.set_initial(s, np.zeros(s.shape[0]))
        t0 = time.perf_counter()
        try:
            sol = o.solve()
            value, stats = sol.value, sol.stats()
        except RuntimeError:  # Opti raises when the solver reports failure; read the last iterate instead
            value, stats = o.debug.value, o.stats()
        solve_ms = 1e3 * (time.perf_counter() - t0)
        X = np.stack([np.asarray(value(x), np.float64).reshape(-1) for x in self.X])
        U = np.stack([np.asarray(value(u), np.float64).reshape(-1) for u in self.U])
        cost = float(value(o.f))
        status = str(stats.get("return_status", "unknown"))
        finite = bool(np.all(np.isfinite(X)) and np.all(np.isfinite(U)) and math.isfinite(cost))
        success = bool(stats.get("success", False)) and finite
        iters = int(stats.get("iter_count", -1))
        solver_ms = 1e3 * float(stats["t_wall_total"]) if "t_wall_total" in stats else float("nan")
        return OptiResult(X, U, cost, success, status, iters, solve_ms, solver_ms)


def build(
    vp: vehicle.VehicleParams,
    cfg: mpc.MPCConfig,
    solver: str = "ipopt",
    opts: ocp_lib.SolverOptions | None = None,
    max_iter: int = 500,
    expand: bool | None = None,
    time_limit_s: float | None = None,
) -> OptiMPC:
    """Build the ego MPC NLP with ``Opti`` and attach ``solver`` (``"ipopt"``: the naive baseline, MX without
    expand; ``"fatrop"``: expanded, structure detection ``auto``).

    Args:
      vp, cfg: the car and its MPC configuration (those of :func:`eval.ocp.build_ocp`).
      opts: the tuned solver's options, for the soft-constraint settings and the tolerances.
      max_iter: the solver's iteration limit (the tuned initialisation solve's default).
      expand: override the default (False for IPOPT, True for FATROP).
      time_limit_s: IPOPT's ``max_cpu_time`` [s] (a safety net; None: IPOPT's default).
    """
    opts = opts or ocp_lib.SolverOptions()
    xp = backend.CASADI
    N = cfg.horizon
    n_avoid = N if cfg.avoid_nodes is None else cfg.avoid_nodes
    n_soft = min(opts.soft_nodes, N)
    n_slack = ocp_lib.slacks_per_node(opts)
    o = ca.Opti()

    # ---- parameters ----
    p = {
        "x_init": o.parameter(NX),
        "u_prev": o.parameter(NU),
        "lin": o.parameter(mpc.LIN_DIM, N + 1),  # column k = lin_k
        "other": o.parameter(mpc.OTHER_DIM, N + 1),
        "ref": o.parameter(mpc.REF_DIM, cfg.num_refs),
        "lambda_ref": o.parameter(),
        "v_term": o.parameter(),  # terminal speed limit of J_term
    }

    # ---- decision variables in stage order: x_k, u_k, then the slack of node k's path constraints ----
    X, U, slacks, slack_of = [], [], [], {}
    for k in range(N + 1):
        X.append(o.variable(NX))
        if k < N:
            U.append(o.variable(NU))
        if 1 <= k <= n_soft:
            slack_of[k] = o.variable(n_slack)
            slacks.append(slack_of[k])

    xlo, xhi = mpc.state_bounds(vp, cfg)
    ulo, uhi = mpc.input_bounds(vp)

    def bounded(v, lo, hi):
        # Only the finite bounds become constraints (the straightforward way: as general constraints).
        for i, (a, b) in enumerate(zip(lo, hi)):
            if math.isfinite(a) and math.isfinite(b):
                o.subject_to(o.bounded(a, v[i], b))
            elif math.isfinite(a):
                o.subject_to(v[i] >= a)
            elif math.isfinite(b):
                o.subject_to(v[i] <= b)

    # ---- constraints in stage order: [gap_k, stage-k constraints] for k = 0..N-1, then stage N ----
    # (FATROP's structure detection wants every stage's constraints right after the gap that ends it.)
    J = 0

    def stage_constraints(k):
        nonlocal J
        if k == 0:
            o.subject_to(X[0] == p["x_init"])  # initial state
        else:
            h = ca.vertcat(
                *mpc.path_constraints(X[k], p["lin"][:, k], vp, cfg, xp)
            )  # friction, edges, eq. (16)
            if k in slack_of:
                # soft on the first nodes; each row's slack (a pair of rows may share one)
                of_row = slack_of[k][list(ocp_lib.SHARED_SLACK_OF_ROW)] if opts.shared_slacks else slack_of[k]
                o.subject_to(h - of_row <= 0)
                o.subject_to(slack_of[k] >= 0)
                J += opts.soft_weight * (ca.sum1(slack_of[k]) + ca.sumsqr(slack_of[k]))
            else:
                o.subject_to(h <= 0)
            bounded(X[k], xlo, xhi)  # state bounds on x_1..x_N
        if k < N:
            bounded(U[k], ulo, uhi)  # input bounds

    for k in range(N):
        o.subject_to(X[k + 1] == vehicle.rk4_step(X[k], U[k], vp, cfg.dt, cfg.substeps, xp))  # gap_k
        stage_constraints(k)
    stage_constraints(N)

    # ---- objective: exactly jaxrace.mpc.total_cost's terms (plus the soft-constraint penalty above) ----
    u_last = p["u_prev"]
    for k in range(N):
        J += mpc.input_cost(U[k], u_last, vp, cfg, xp)  # J_input + J_smooth
        u_last = U[k]
        J += mpc.node_cost(X[k + 1], p["lin"][:, k + 1], p["other"][:, k + 1], vp, cfg, xp, k < n_avoid)
    J += mpc.progress_cost(X[N], p["lin"][:, N], X[0], p["lin"][:, 0], cfg, xp)  # J_prog
    for i, (k, w) in enumerate(zip(cfg.ref_nodes, cfg.ref_weights)):
        J += p["lambda_ref"] * mpc.reference_cost(X[k], p["ref"][:, i], w, cfg, xp)  # lambda_ref J_ref
    J += mpc.terminal_cost(X[N], p["v_term"], cfg, xp)  # J_term, the soft terminal speed limit
    o.minimize(J)

    if solver == "ipopt":
        ipopt = {
            "print_level": 0,
            "sb": "yes",
            "tol": opts.tol,
            "acceptable_tol": opts.acceptable_tol,
            "acceptable_iter": opts.acceptable_iter,
            "max_iter": max_iter,
            "linear_solver": "mumps",
        }
        if time_limit_s is not None:
            ipopt["max_cpu_time"] = float(time_limit_s)
        common = {"print_time": False, "record_time": True}
        o.solver("ipopt", {**common, "expand": bool(expand) if expand is not None else False}, ipopt)
    elif solver == "fatrop":
        o.solver(
            "fatrop",
            {
                "expand": True if expand is None else bool(expand),
                "structure_detection": "auto",
                "print_time": False,
                "record_time": True,
                "fatrop": {"print_level": 0, "tol": opts.tol, "max_iter": max_iter},
            },
        )
    else:
        raise ValueError(f"solver {solver!r}: expected 'ipopt' or 'fatrop'")
    return OptiMPC(o, X, U, slacks, p, cfg, solver)

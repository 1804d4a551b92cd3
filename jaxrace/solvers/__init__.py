"""Fixed-iteration JAX solvers for the Spatial Envelope MPC of :mod:`jaxrace.mpc` (training's MPC, both cars).

One entry point, :func:`solve`, and one merit, :func:`merit_terms`, for both methods; the method is
``solver.method`` of the :class:`jaxrace.solvers.core.SolverConfig`:

* ``"sqp"`` (:mod:`jaxrace.solvers.sqp`): the SQP real-time iteration, a condensed QP per iteration that
  holds the linearised constraints, solved by ADMM or an interior point method;
  :func:`jaxrace.solvers.core.training_config`, the training env's solver.
* ``"ilqr"`` (:mod:`jaxrace.solvers.ilqr`): single-shooting iterative LQR with the constraints priced by a
  penalty or an augmented Lagrangian; :func:`jaxrace.solvers.core.realtime_config`,
  :func:`~jaxrace.solvers.core.ilqr_training_config`, :func:`~jaxrace.solvers.core.cold_config`.

:mod:`jaxrace.solvers.core` holds what both share: the configuration and :class:`~jaxrace.solvers.core.JSolution`,
the problem's JAX evaluation, the warm start, the choice of the step and the packaging of the result.

Everything is pure JAX with fixed shapes: :func:`solve` is one problem (``jax.vmap`` it over envs) and
:data:`solve_jit` is ``jax.jit(solve, static_argnames=("cfg", "solver"))``.
"""

from __future__ import annotations

import jax

from jaxrace import mpc, vehicle
from jaxrace.solvers import core, ilqr, sqp


def solve(
    params: mpc.MPCParams,
    U_warm: jax.Array,
    vp: vehicle.VehicleParams,
    cfg: mpc.MPCConfig,
    solver: core.SolverConfig,
    lam: jax.Array | None = None,
) -> core.JSolution:
    """Solve one MPC problem with ``solver.iterations`` iterations of ``solver.method`` from the warm start
    ``U_warm``.

    Args:
      params: the problem data (x0 (8,), u_prev (2,), lin (N+1, 7), other (N+1, 4), ref (N_p, 5)).
      U_warm: initial inputs (N, 2) [rad/s, m/s^3], e.g. ``mpc.shift`` of the previous solution's U;
        non-finite entries are replaced by 0 and the result projected onto
        :func:`jaxrace.solvers.core.input_box` along its rollout.
      vp: the car's parameters (a pytree; may be traced).
      cfg: the car's MPC configuration (static).
      solver: method, iteration budget and numerics (static).
      lam: the multipliers (N, :func:`jaxrace.solvers.core.num_multipliers`) the previous solve returned,
        shifted with the plan (:attr:`~jaxrace.solvers.core.JSolution.multipliers`); None for zeros. The
        iLQR's augmented-Lagrangian multipliers (used with ``solver.multipliers`` only) or the SQP's QP
        duals; non-finite entries are taken as 0.
    Returns:
      :class:`~jaxrace.solvers.core.JSolution`; its merit ``cost + penalty`` (:func:`merit_terms`) is never
      above the (projected) warm start's.
    """
    if solver.method == "sqp":
        return sqp.solve(params, U_warm, vp, cfg, solver, lam)
    return ilqr.solve(params, U_warm, vp, cfg, solver, lam)


solve_jit = jax.jit(solve, static_argnames=("cfg", "solver"))
"""``jax.jit(solve, static_argnames=("cfg", "solver"))`` — compiles once per (cfg, solver, shapes)."""


def merit_terms(X, V, params: mpc.MPCParams, vp, cfg: mpc.MPCConfig, solver: core.SolverConfig, lam=None):
    """``(J, P)`` of a trajectory (X (N+1, 8), scaled inputs V (N, 2)) by the merit ``solver.method`` ranks
    its steps with: J is :func:`jaxrace.solvers.core.objective`, P the method's constraint price over nodes
    1..N — the SQP's exact penalty (:func:`jaxrace.solvers.sqp.merit_terms`; ``lam`` unused), the iLQR's
    penalty (:func:`jaxrace.solvers.ilqr.merit_terms`) with the multipliers ``lam`` (N,
    ``NUM_CONSTRAINTS``) when ``solver.multipliers``, else the quadratic one."""
    if solver.method == "sqp":
        return sqp.merit_terms(X, V, params, vp, cfg, solver)
    return ilqr.merit_terms(X, V, params, vp, cfg, solver, lam if solver.multipliers else None)

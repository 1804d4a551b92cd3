"""The exact MPC across control steps: warm starts shifted from one solve to the next, the first guess, and
:class:`Planner`, one car's receding-horizon loop around the NLP of :mod:`eval.ocp`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eval.ocp import NH, NU, NX, Ocp, Solution, WarmStart
from jaxrace import duel, mpc, vehicle
from jaxrace import track as track_lib


def shift_primal(X, U):
    """Shift a plan by one interval: drop the first node, repeat the last (input and state)."""
    return np.concatenate([X[1:], X[-1:]]), np.concatenate([U[1:], U[-1:]])


def shift_duals(lam_x, lam_g, N: int):
    """Shift multipliers of the stage-ordered layout by one stage (the last stage is repeated).

    ``lam_x``: blocks ``[x_0 u_0 | x_1 u_1 | ... | x_N | slacks]`` (the slacks' multipliers are kept); ``lam_g``: ``[init | gap_0 h_1 | ... |
    gap_{N-1} h_N]``; the new initial-state multiplier takes the old first gap's.
    """
    if lam_x is None or lam_g is None:
        return None, None
    stage = NX + NU
    lx = np.asarray(lam_x).copy()
    body = lx[: N * stage].reshape(N, stage)
    new_body = np.concatenate([body[1:], body[-1:]])
    new_lx = np.concatenate([new_body.reshape(-1), lx[N * stage :]])  # x_N and the slacks' block kept
    new_lx[(N - 1) * stage : (N - 1) * stage + NX] = lx[N * stage : N * stage + NX]  # x_{N-1} <- old x_N
    lg = np.asarray(lam_g)
    blocks = lg[NX:].reshape(N, NX + NH)
    new_blocks = np.concatenate([blocks[1:], blocks[-1:]])
    new_lg = np.concatenate([blocks[0, :NX], new_blocks.reshape(-1)])
    return new_lx, new_lg


_problem_frames = jax.jit(mpc.problem_frames, static_argnames=("cfg",))
_frenet = jax.jit(track_lib.frenet_state, static_argnames=("window",))
_v_term = jax.jit(mpc.terminal_speed_limit, static_argnames=("cfg", "samples"))


@jax.jit
def _roll_forward(track, s0, d0, v, t):
    """Centre-line samples ``s0 + v t`` at offset ``d0``: ``(s, x, y, psi_c, kappa)``, each shaped like t."""
    s = s0 + v * t
    x, y = track_lib.frenet_to_cartesian(track, s, jnp.broadcast_to(d0, s.shape))
    c = track_lib.interp(track, s)
    return s, x, y, c["psi"], c["kappa"]


def roll_forward_guess(track: track_lib.Track, x0, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig, s0=None):
    """The warm start before the first solve: constant speed ``vx0`` along the centre line at the current
    lateral offset, steering on the kinematic curvature ``delta = (lf + lr) kappa``, yaw rate ``v kappa``.

    Returns a :class:`WarmStart` (``is_plan=False``) with ``X`` (N+1, 8), ``U = 0`` (N, 2), ``s_bar`` (N+1,).
    """
    x0 = np.asarray(x0, np.float64)
    fr = _frenet(
        track, jnp.asarray(x0), None if s0 is None else jnp.asarray(s0), window=None if s0 is None else 40
    )
    v = max(float(x0[3]), cfg.v_min)
    t = np.arange(cfg.horizon + 1) * cfg.dt
    s, x, y, psi, kappa = (
        np.asarray(a, np.float64) for a in _roll_forward(track, fr["s"], fr["d"], v, jnp.asarray(t))
    )
    X = np.zeros((cfg.horizon + 1, NX))
    X[:, 0], X[:, 1] = x, y
    X[:, 2] = x0[2] + np.unwrap(psi - psi[0])  # continuous heading, starting from the car's own
    X[:, 3] = v
    X[:, 5] = v * kappa
    X[:, 6] = np.clip(vp.wheelbase * kappa, -vp.steer_max, vp.steer_max)
    X[0] = x0
    return WarmStart(X=X, U=np.zeros((cfg.horizon, NU)), is_plan=False, s_bar=s)


class Planner:
    """The stateful MPC loop of one car.

    Per step: the warm start is the previous step's solution (or, after a failure, IPOPT's last finite
    iterate) shifted by one interval, primal and dual; the track frames are projected from it; on a failure
    the previous *plan*, shifted, is kept and its next input applied (a fallback). A solve that ran out of
    its budget with a nearly feasible iterate (:attr:`Solution.partial`) replaces the plan like a success.

    Args:
      ocp: the compiled NLP.
      track: the track (JAX pytree; float64 leaves).
      reproject_first: after the initialisation solve, recompute the frames along its solution and solve
        once more, so the first plan is not linearised about the crude roll-forward guess.

    The frames and ``v_term`` come from :func:`jaxrace.mpc.problem_frames`, the function the training env
    calls (projection window and step bound in :class:`jaxrace.mpc.MPCConfig`).
    """

    def __init__(
        self,
        ocp: Ocp,
        track: track_lib.Track,
        reproject_first: bool = True,
        warm_from_iterate: bool = True,
    ):
        self.warm_from_iterate = warm_from_iterate
        self.ocp = ocp
        self.track = track
        self.reproject_first = reproject_first
        self.reset()

    def reset(self):
        """Forget the previous plan and guess (start of a run)."""
        self.plan: tuple[np.ndarray, np.ndarray] | None = None  # last applied plan (X, U)
        self.plan_age = 0  # fallbacks since the plan was computed
        self.guess: WarmStart | None = None  # point to warm-start from (before shifting)
        self.num_fallbacks = 0
        self.num_steps = 0

    def frames(self, X, s_guess) -> tuple[np.ndarray, float]:
        """Local track frames (N+1, 7) along ``X`` and ``v_term`` at the last one
        (:func:`jaxrace.mpc.problem_frames`)."""
        lin, v_term = _problem_frames(
            self.track, jnp.asarray(X), jnp.asarray(s_guess), self.ocp.vp, cfg=self.ocp.cfg
        )
        return np.asarray(lin, np.float64), float(v_term)

    def terminal_speed(self, s_N) -> float:
        """:func:`jaxrace.mpc.terminal_speed_limit` at the warm start's last frame [m/s]."""
        return float(_v_term(self.track, jnp.asarray(s_N), self.ocp.vp, cfg=self.ocp.cfg))

    def _shifted_guess(self, x0) -> WarmStart:
        N = self.ocp.cfg.horizon
        if self.guess is None:
            return roll_forward_guess(self.track, x0, self.ocp.vp, self.ocp.cfg)
        X, U = shift_primal(self.guess.X, self.guess.U)
        lam_x, lam_g = shift_duals(self.guess.lam_x, self.guess.lam_g, N)
        sb = self.guess.s_bar
        s_bar = np.concatenate([sb[1:], sb[-1:] + (sb[-1] - sb[-2])])
        return WarmStart(X=X, U=U, lam_x=lam_x, lam_g=lam_g, is_plan=False, s_bar=s_bar)

    def warm_plan(self, x0) -> tuple[np.ndarray, np.ndarray]:
        """The plan the next :meth:`step` from ``x0`` starts from: the shifted previous solution (or the
        roll-forward guess before the first solve), ``(X (N+1, 8), s_bar (N+1,))``; the residual reference
        mapping offsets the policy's points from it."""
        warm = self._shifted_guess(np.asarray(x0, np.float64))
        return np.asarray(warm.X), np.asarray(warm.s_bar)

    def step(self, x0, u_prev, other, ref, lambda_ref: float | None = None, guide=None) -> Solution:
        """One MPC step from state ``x0`` (8,); ``Solution.U[0]`` is the input to apply.

        Args:
          u_prev: input applied in the previous interval (2,).
          other: the other car's predicted pose per node (N+1, 4).
          ref: reference points (N_p, 5) (inactive rows for the benchmark).
          lambda_ref: J_ref weight (None: ``cfg.lambda_ref``).
          guide: a two-stage step (:attr:`jaxrace.references.ReferenceConfig.nominal` ``"solution"``):
            ``ref`` and ``lambda_ref`` are the benchmark's (J_ref off), and once its solve has a new plan,
            ``guide(X (N+1, 8), s (N+1,)) -> (ref, lambda_ref) or None`` gives the points offset from it; the
            step then solves again from the benchmark solution (primal and dual) with them. None (a closed
            gate) keeps the benchmark solution. Times and iterations are the two solves' sums; a failed
            guided solve applies the benchmark solution (:attr:`Solution.guided_failed`).
        """
        x0 = np.asarray(x0, np.float64)
        init = self.num_steps == 0
        warm = self._shifted_guess(x0)
        warm.X = np.array(warm.X)
        warm.X[0] = x0
        plan = None
        if self.plan is not None and self.plan_age < self.ocp.cfg.horizon - 1:
            # The previous plan, shifted; once its inputs are used up (N - 1 fallbacks in a row) there is no
            # plan left and the neutral input applies.
            plan = shift_primal(*self.plan)
        lin, v_term = self.frames(warm.X, warm.s_bar)
        lam = self.ocp.cfg.lambda_ref if lambda_ref is None else lambda_ref
        params = duel.car_problem(
            self.track,
            x0,
            u_prev,
            None,
            None,
            other,
            ref,
            lam,
            self.ocp.vp,
            self.ocp.cfg,
            frames=(lin, v_term),
        )
        sol = self.ocp.solve(params, warm, lambda_ref, fallback_plan=plan, init=init)
        if init and self.reproject_first and sol.success:
            # Re-linearise the frames about the first solution and solve again (one extra solve per run).
            lin2, v_term2 = self.frames(sol.X, lin[:, 4])
            params2 = dataclasses.replace(params, lin=lin2, v_term=v_term2)
            sol2 = self.ocp.solve(params2, sol.guess, lambda_ref, init=True)
            sol2.solve_ms += sol.solve_ms
            sol2.cpu_ms += sol.cpu_ms
            sol2.iters += sol.iters
            if not sol2.success:
                sol2 = dataclasses.replace(sol, solve_ms=sol2.solve_ms, cpu_ms=sol2.cpu_ms, iters=sol2.iters)
            sol = sol2
        if guide is not None and (sol.success or sol.partial):
            sol = self._guided(sol, params, guide)
        self.num_steps += 1
        self.num_fallbacks += int(sol.fallback)
        if sol.success or sol.partial:
            self.plan, self.plan_age = (sol.X, sol.U), 0
        elif sol.has_plan:
            self.plan, self.plan_age = (sol.X, sol.U), self.plan_age + 1
        else:
            self.plan, self.plan_age = None, 0
        if sol.success or self.warm_from_iterate or self.plan is None:
            self.guess = sol.guess
        else:
            # Warm-start the next solve from the applied (shifted) plan and its multipliers.
            self.guess = (
                dataclasses.replace(self.guess, X=sol.X, U=sol.U) if self.guess is not None else sol.guess
            )
        return sol

    def _guided(self, sol: Solution, params, guide) -> Solution:
        """The second solve of a two-stage step, from the benchmark solution ``sol`` (see :meth:`step`)."""
        g = guide(sol.X, sol.lin[:, 4])
        if g is None:
            return sol
        ref, lam = g
        params2 = dataclasses.replace(params, ref=np.asarray(ref, np.float64))
        sol2 = self.ocp.solve(params2, sol.guess, lam, fallback_plan=(sol.X, sol.U))
        total = {"solve_ms": sol.solve_ms + sol2.solve_ms, "cpu_ms": sol.cpu_ms + sol2.cpu_ms}
        total["iters"] = sol.iters + sol2.iters
        if sol2.success or sol2.partial:
            return dataclasses.replace(sol2, **total)
        return dataclasses.replace(
            sol, **total, guided_failed=True, status=f"{sol.status}/guided:{sol2.status}"
        )

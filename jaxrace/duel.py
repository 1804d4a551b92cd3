"""The per-step wiring of a duel, one definition for both worlds: the opponent's configuration and each car's
MPC problem of a control step.

The training env (:class:`jaxrace.env.RaceEnv`, JAX solvers) and ``eval``'s closed loop (CasADi / IPOPT)
pose the same problems through these functions:

* the ego: J_ref from the policy's action (:func:`jaxrace.references.references_for`, the residual mapping
  offsets the points from the ego's shifted plan), the opponent predicted at constant Frenet speed
  (:func:`jaxrace.mpc.predict_constant_speed`) — :func:`ego_problem`;
* the opponent: the first ``OpponentConfig.preview_s`` of the ego's latest plan, then constant speed
  (:func:`jaxrace.mpc.preview_prediction`), and, within the attack window, the passing-side bias points of
  :func:`jaxrace.references.passing_references` weighed by ``PassingConfig.bias_lambda`` —
  :func:`opponent_problem`;
* both: track frames and the terminal speed limit along the guess (:func:`jaxrace.mpc.problem_frames`),
  assembled by :func:`car_problem`, the one constructor of :class:`jaxrace.mpc.MPCParams` outside tests.

Which candidate plans the opponent solves within the attack window is :attr:`OpponentConfig.candidates`, the
one field in which the two worlds deliberately differ (:data:`CANDIDATES`); every candidate is scored by its
*unbiased* objective and the best one is applied, so the opponent passes when a pass is better for its own
progress, never because of the bias.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import mpc, references, vehicle
from jaxrace import track as track_lib

#: The opponent's candidate sets within its attack window (outside it, it follows: one solve, no bias).
CANDIDATES = {
    "follow": "never attack: one solve, no bias",
    "side": "the biased solve alone, on the side references.passing_side picks (training env only)",
    "follow+side": "follow, and the biased solve on the side references.passing_side picks; the lower "
    "unbiased cost wins (the training env's default: two solves per step)",
    "follow+both": "follow, and one biased solve per side; the lowest unbiased cost wins (eval's default: "
    "three solves per step, each with its own warm-start chain)",
}


@dataclasses.dataclass(frozen=True)
class OpponentConfig:
    """How the attacking car predicts the ego and chooses its plan, in the training env and in ``eval``.

    Attributes:
      preview_s: how much of the ego's latest plan the opponent sees [s] (the paper: 1.0 s), then constant
        Frenet speed from the last previewed node.
      candidates: the plans it solves within the attack window, one of :data:`CANDIDATES`: ``follow+both``
        (the default, ``eval``'s opponent) or ``follow+side`` (the training env's: one passing side instead of
        two, a third fewer solves; with both sides the training opponent made more contact, docs/notes.md).
      passing: the attack window and the bias points (:class:`jaxrace.references.PassingConfig`).
    """

    preview_s: float = 1.0
    candidates: str = "follow+both"
    passing: references.PassingConfig = references.PassingConfig()

    def __post_init__(self):
        if self.candidates not in CANDIDATES:
            raise ValueError(
                f"OpponentConfig.candidates={self.candidates!r}; expected one of {', '.join(CANDIDATES)}"
            )
        if not self.preview_s >= 0:
            raise ValueError(f"OpponentConfig.preview_s must be >= 0 s, got {self.preview_s}")

    @property
    def attacks(self) -> bool:
        """Whether it ever solves a biased candidate."""
        return self.candidates != "follow"

    def preview_steps(self, dt: float) -> int:
        """``preview_s`` in control intervals of ``dt``."""
        return int(round(self.preview_s / dt))

    def sides(self, heuristic_side=None) -> tuple:
        """The candidates within the attack window, in order: ``0`` for the follow solve, ``+1`` / ``-1`` for
        a biased solve on the left / right, and ``heuristic_side`` (an array, :func:`references.passing_side`)
        for ``side`` and ``follow+side``."""
        return {
            "follow": (0,),
            "side": (heuristic_side,),
            "follow+side": (0, heuristic_side),
            "follow+both": (0, +1, -1),
        }[self.candidates]


#: The training env's opponent (:attr:`jaxrace.env.EnvConfig.opponent`).
TRAINING_OPPONENT = OpponentConfig(candidates="follow+side")


def car_problem(
    track: track_lib.Track,
    x0,
    u_prev,
    X_guess,
    s_guess,
    other,
    ref,
    lambda_ref,
    vp: vehicle.VehicleParams,
    cfg: mpc.MPCConfig,
    frames=None,
) -> mpc.MPCParams:
    """One car's MPC problem: state ``x0`` (8,), last input ``u_prev`` (2,), the other car's poses ``other``
    (N+1, 4), reference rows ``ref`` (N_p, 5) with J_ref weight ``lambda_ref`` (a number or ()), and the
    track frames and terminal speed of :func:`jaxrace.mpc.problem_frames` along the guess ``X_guess``,
    ``s_guess`` — or ``frames = (lin, v_term)`` computed by the caller (``eval`` computes them once per guess;
    ``v_term`` None leaves the terminal penalty out). Every array takes the array type and dtype of ``x0``
    (JAX in the env, float64 NumPy in ``eval``)."""
    if frames is None:
        frames = mpc.problem_frames(track, X_guess, s_guess, vp, cfg)
    lin, v_term = frames
    xp, dtype = (jnp if isinstance(x0, jax.Array) else np), x0.dtype
    return mpc.MPCParams(
        x0=x0,
        u_prev=xp.asarray(u_prev, dtype),
        lin=xp.asarray(lin, dtype),
        other=xp.asarray(other, dtype),
        ref=xp.asarray(ref, dtype),
        v_term=None if v_term is None else xp.asarray(v_term, dtype),
        lambda_ref=xp.asarray(lambda_ref, dtype),
    )


def initial_guess(track: track_lib.Track, x0, fr: dict, horizon: int, dt: float):
    """A neutral warm start for a car with no previous plan: zero inputs and the constant-Frenet-speed
    prediction of :func:`jaxrace.mpc.predict_constant_speed` as the trajectory guess.

    Returns ``(U (N, 2), X (N+1, 8), s (N+1,))``.
    """
    poses = mpc.predict_constant_speed(track, fr, horizon, dt)
    X = jnp.broadcast_to(x0, (horizon + 1, vehicle.STATE_DIM)).at[:, :3].set(poses)
    s = fr["s"] + jnp.maximum(fr["v_s"], 0.0) * jnp.arange(horizon + 1) * dt
    return jnp.zeros((horizon, vehicle.INPUT_DIM), x0.dtype), X, track_lib.wrap_s(track, s)


def ego_problem(
    track: track_lib.Track,
    x0,
    u_prev,
    X_guess,
    s_guess,
    ego_frenet: dict,
    opp_frenet: dict,
    action,
    mpc_cfg: mpc.MPCConfig,
    ref_cfg: references.ReferenceConfig,
    vp: vehicle.VehicleParams,
):
    """The ego's MPC problem of one control step: the policy's action as J_ref reference points, the
    opponent predicted at constant Frenet speed.

    Args:
      x0: ego state (8,); u_prev: its last input (2,).
      X_guess, s_guess: trajectory guess (N+1, 8) and its arc lengths (N+1,) for the track frames (the
        shifted previous plan, or :func:`initial_guess`).
      ego_frenet, opp_frenet: :func:`jaxrace.track.frenet_state` of both cars now.
      action: the policy's action (:func:`jaxrace.references.action_dim`,) in [-1, 1]; the residual mapping
        offsets the points from the plan ``X_guess`` (the shifted previous plan).
    Returns:
      ``(params, refs)``: :class:`jaxrace.mpc.MPCParams` and the dict of
      :func:`jaxrace.references.references_for`.
    """
    refs = references.references_for(action, ego_frenet, track, X_guess, s_guess, mpc_cfg, ref_cfg, vp)
    other = mpc.predict_constant_speed(track, opp_frenet, mpc_cfg.horizon, mpc_cfg.dt)
    params = car_problem(
        track, x0, u_prev, X_guess, s_guess, mpc.with_activity(other), refs["ref"], mpc_cfg.lambda_ref, vp,
        mpc_cfg,
    )  # fmt: skip
    return params, refs


def opponent_references(track, other, on, side, cfg: references.PassingConfig, mpc_cfg, vp):
    """The opponent's reference block (N_p, 5): the passing-side bias points of
    :func:`jaxrace.references.passing_references` beside the ego's prediction ``other`` (N+1, >= 2), weight
    1, active when ``on``; the solve weighs them by ``bias_lambda`` (its runtime ``lambda_ref``)."""
    ref = references.passing_references(track, other, side, mpc_cfg, vp, cfg)
    on = jnp.asarray(on, ref.dtype)
    return ref.at[:, 4].set(on)


def opponent_problem(
    track: track_lib.Track,
    x0,
    u_prev,
    X_guess,
    s_guess,
    ego_plan_X,
    mpc_cfg: mpc.MPCConfig,
    preview_steps: int,
    vp: vehicle.VehicleParams,
    attack=None,
):
    """The opponent's MPC problem of one control step: the ego predicted by the first ``preview_steps``
    nodes of its latest plan ``ego_plan_X`` (N+1, 8), then at constant Frenet speed; J_ref carries the
    passing-side bias ``attack = (on, side, passing_cfg)`` (:func:`opponent_references`, weighed by
    ``passing_cfg.bias_lambda`` as the solve's runtime ``lambda_ref``), or nothing when ``attack`` is None."""
    other = mpc.preview_prediction(track, ego_plan_X, mpc_cfg.horizon, mpc_cfg.dt, preview_steps)
    if attack is None:
        ref, lam = references.no_references(mpc_cfg, x0.dtype), 0.0
    else:
        ref = opponent_references(track, other, *attack, mpc_cfg, vp)
        lam = attack[2].bias_lambda
    return car_problem(track, x0, u_prev, X_guess, s_guess, mpc.with_activity(other), ref, lam, vp, mpc_cfg)


@dataclasses.dataclass(frozen=True)
class BrakeGuard:
    """A rear-end guard on the training opponent (:attr:`jaxrace.env.EnvConfig.opp_guard`): a backup brake that
    overrides the opponent's planned jerk when the plan's first input would leave it unable to stop behind the
    ego.

    The check (:func:`brake_guard`) is a backup-controller test along the track. With the opponent behind the
    ego and the two in one lane (lateral gap below the half-widths plus ``lateral_margin_m``, now or within ``lateral_s``), it predicts both
    cars over ``horizon_s``: the ego holding its current deceleration (``min(ax, 0)``: a car ahead that
    accelerates is assumed to hold its speed), the opponent applying its plan's jerk for one control step and
    then braking at the full jerk bound down to ``decel``. Where that prediction brings the bumpers closer than
    ``gap_m``, the guard brakes now (jerk ``-jerk_max``; the steering rate stays the plan's).

    Why the training world has it: one real-time SQP iteration brakes too gently behind a braking car, and the
    bounded avoidance cost lets an optimum accept overlap (docs/notes.md, "Why the training world's duels end
    in contact"). Without the guard, 28 % of the benchmark's held-out training episodes ended in a contact,
    most of them the opponent running into the ego's tail, against 2 of 27 of eval's runs; a policy trained
    there learns to avoid contacts it cannot prevent by letting the opponent by. ``eval``'s opponent, IPOPT
    solved to convergence over three candidates, has no guard.

    Attributes:
      enabled: apply the guard (the training env's default; a policy file written before the guard existed
        records ``False``).
      decel: the braking the prediction counts on [m/s^2] (positive): below the opponent's grip (mu g is about
        12.7 m/s^2 for Table I's opponent), so that it is there in a corner too; the applied brake builds to
        what the tyres give.
      gap_m: the bumper-to-bumper gap along the track the prediction must keep [m].
      lateral_margin_m: clearance beyond the two half-widths below which the cars count as in one lane [m].
      horizon_s: how far the prediction looks [s].
      lateral_s: the cars also count as in one lane where their current lateral rates (``v_d``) bring them
        within that clearance inside this time [s]: an opponent beside and behind the ego that closes on it
        sideways brakes too, instead of running into its flank.
      check_dt: the prediction's time step [s].
    """

    enabled: bool = True
    decel: float = 8.0
    gap_m: float = 1.0
    lateral_margin_m: float = 0.3
    horizon_s: float = 3.0
    check_dt: float = 0.05
    lateral_s: float = 0.5

    def __post_init__(self):
        for name in ("decel", "horizon_s", "check_dt"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BrakeGuard.{name} must be > 0, got {getattr(self, name)}")
        for name in ("gap_m", "lateral_margin_m", "lateral_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"BrakeGuard.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def check_steps(self) -> int:
        """Time steps of the prediction."""
        return max(int(np.ceil(self.horizon_s / self.check_dt - 1e-9)), 1)


def _travel(v0, a0, a, h):
    """Distance travelled at the sampled accelerations ``a`` (..., n) (times ``h``, ``2h``, ...) from speed ``v0``
    and acceleration ``a0`` at time 0 [m]: trapezoidal, exact for a piecewise-linear acceleration but at its
    kinks; the speed floored at zero (a braking car stops, it does not reverse)."""
    a = jnp.concatenate([jnp.broadcast_to(a0, a.shape[:-1] + (1,)), a], axis=-1)
    v = jnp.maximum(v0 + jnp.cumsum(0.5 * (a[..., 1:] + a[..., :-1]) * h, axis=-1), 0.0)
    v = jnp.concatenate([jnp.broadcast_to(v0, v.shape[:-1] + (1,)), v], axis=-1)
    return jnp.cumsum(0.5 * (v[..., 1:] + v[..., :-1]) * h, axis=-1)


def brake_guard(
    u,
    x_o,
    x_e,
    jx_e,
    fr_o: dict,
    fr_e: dict,
    gap,
    vp_o: vehicle.VehicleParams,
    vp_e: vehicle.VehicleParams,
    dt: float,
    guard: BrakeGuard,
):
    """The opponent's input after :class:`BrakeGuard`: ``u`` (2,) (steering rate, jerk), its state ``x_o`` and
    Frenet state ``fr_o`` (:func:`jaxrace.track.frenet_state`), the ego's ``x_e``, its last applied jerk ``jx_e``
    [m/s^3] (a brake still building is extrapolated) and ``fr_e``, ``gap`` the
    ego's lead ``s_e - s_o`` [m] (:func:`jaxrace.track.delta_s`), ``dt`` the control step. Returns
    ``(u_applied, active)``, ``active`` True where the guard braked. Vmappable, differentiable almost
    everywhere."""
    dtype = jnp.result_type(u, jnp.float32)
    n, h = guard.check_steps, guard.check_dt
    t = h * jnp.arange(1, n + 1, dtype=dtype)
    # The ego: its deceleration (never an acceleration), still building at its last jerk where that brakes,
    # down to its grip; stopped at zero speed.
    a_e0 = jnp.minimum(x_e[..., 7], 0.0)[..., None]
    j_e = jnp.minimum(jnp.asarray(jx_e, dtype), 0.0)[..., None]
    a_e = jnp.maximum(a_e0 + j_e * t, jnp.minimum(a_e0, -vehicle.GRAVITY * jnp.minimum(vp_e.mu_f, vp_e.mu_r)))
    # The opponent: the plan's jerk for one control step, then the full brake jerk down to -decel.
    ax0 = x_o[..., 7][..., None]
    jx = jnp.clip(u[..., 1], -vp_o.jerk_max, vp_o.jerk_max)[..., None]
    ax_dt = jnp.clip(ax0 + jx * dt, vp_o.ax_min, vp_o.ax_max)
    ax_nom = jnp.where(t <= dt, ax0 + jx * t, ax_dt - vp_o.jerk_max * (t - dt))
    floor = jnp.minimum(-guard.decel, jnp.minimum(ax0, ax_dt))
    ax = jnp.clip(ax_nom, floor, vp_o.ax_max)
    s_e = _travel(jnp.maximum(fr_e["v_s"], 0.0)[..., None], a_e0, a_e, h)
    s_o = _travel(jnp.maximum(fr_o["v_s"], 0.0)[..., None], ax0, ax, h)
    free = jnp.asarray(gap, dtype) - 0.5 * (vp_o.length + vp_e.length) - guard.gap_m
    # One lane now, or within lateral_s at the two cars' current lateral rates.
    dd0 = jnp.asarray(fr_e["d"] - fr_o["d"], dtype)
    dd1 = dd0 + guard.lateral_s * jnp.asarray(fr_e.get("v_d", 0.0) - fr_o.get("v_d", 0.0), dtype)
    crosses = jnp.sign(dd0) != jnp.sign(dd1)
    closest = jnp.where(crosses, 0.0, jnp.minimum(jnp.abs(dd0), jnp.abs(dd1)))
    same_lane = closest < 0.5 * (vp_o.width + vp_e.width) + guard.lateral_margin_m
    short = jnp.min(free[..., None] + s_e - s_o, axis=-1) < 0.0
    active = (gap > 0) & same_lane & short
    if not guard.enabled:
        active = jnp.zeros_like(active)
    u_out = jnp.stack([u[..., 0], jnp.where(active, -vp_o.jerk_max, u[..., 1]).astype(u.dtype)], axis=-1)
    return u_out, active

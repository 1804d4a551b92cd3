"""The two-car defence environment (the paper's Sec. III-C, IV-A) as a brax ``Env``. Its per-step wiring,
policy action -> reference points -> both cars' MPC problems, is :mod:`jaxrace.duel`'s, which ``eval`` shares.

One control step (``dt = 0.1 s``) of :meth:`RaceEnv.step`::

    ξ_t --policy--> μ_t                                             (the action, outside the env)
    ego: MPC without J_ref (the benchmark), other car = constant-speed prediction      -> X^b
    R   = references.references_for(μ_t, ego Frenet state, X^b)     (N_p points and the gate; with
                                                                      refs.nominal "plan": the shifted
                                                                      previous plan, and no first solve)
    ego: MPC with J_ref(R) from X^b (primal and dual), the same prediction             -> U^e, X^e
    opp: its own MPC (no J_ref), other car = 1.0 s preview of X^e, then constant speed -> U^o, X^o
         (within the attack window: duel.OpponentConfig.candidates, by default a follow and a
         passing-side-biased solve; the lower unbiased cost wins)
    both cars: u = U[0] held for dt, integrated by vehicle.plant_step (RK4) at sim_dt = 0.01 s
    reward (jaxrace.rewards: the overtake time's share, or eq. (12)-(14)), termination, ξ_{t+1}

Termination (``done = 1``): collision (``metrics.body_overlap``, penalised by who is to blame), the ego's centre off the
track (``metrics.off_track``, penalised), a sustained loss of the lead — the opponent ahead by more than
``MetricConfig.ds_pass`` for ``t_hold`` (the definition of ``metrics.overtake_time``; the paper's reward
adds ``overtake_penalty``), the opponent off the track (no penalty), either car at the end of the open track
(no penalty), and any non-finite value in the state, reward or observation (no reward, counted in
``metrics["nan"]``; see :class:`jaxrace.wrappers.FreshResetWrapper` for how such a step is kept out of learning). The
200-step limit is brax's ``EpisodeWrapper``'s (truncation, not termination).

Every episode runs on a NEW procedurally generated track (:func:`jaxrace.trackgen.generate`) from NEW
initial conditions (:class:`InitConfig`): brax's ``AutoResetWrapper`` restores each lane's first state
forever, so :func:`jaxrace.wrappers.wrap_for_training` uses its own :class:`~jaxrace.wrappers.FreshResetWrapper`.

Everything is pure JAX with fixed shapes (the track is a pytree of fixed-size arrays in ``state.info``),
so one compiled step serves every track and episode.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from flax import struct

from jaxrace import backend, duel, metrics, mpc, observation, references, rewards, solvers, vehicle
from jaxrace import track as track_lib
from jaxrace import trackgen as trackgen_lib

# --------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class InitConfig:
    """Random initial conditions of an episode (the paper's Sec. IV-A: "arc-length positions of both vehicles are
    randomly sampled while maintaining a bounded relative distance"). All draws are uniform.

    Attributes:
      start_s_range: the ego's initial arc length on the generated (open) track [m]; the upper end must
        leave room for a full episode at top speed plus the MPC horizon and the preview (checked).
      gap_range: the ego starts this far ahead of the opponent in arc length [m] (> one body length, so
        the cars never start overlapping; <= 25 m keeps them interacting).
      ego_speed_range: the ego's initial speed [m/s] before the curvature cap.
      opp_speed_ratio_range: the opponent's initial speed as a multiple of the ego's [-] (it is the faster
        car: 23 % more grip).
      lateral_fraction: lateral offsets are ``U(-1, 1) * lateral_fraction * usable half-width`` with the
        usable half-width ``w - width/2 - ReferenceConfig.edge_margin`` [-].
      heading_noise: heading error ``U(-h, h)`` relative to the centre line [rad].
      corner_speed_factor: initial speeds are capped at ``factor * sqrt(mu_f g / kappa_max)`` with
        ``kappa_max`` the largest curvature within ``corner_lookahead`` ahead, so no episode starts at a speed
        no car can take the next bend at [-].
      corner_lookahead: distance ahead scanned for that cap [m].
    """

    start_s_range: tuple[float, float] = (60.0, 650.0)
    gap_range: tuple[float, float] = (8.0, 25.0)
    ego_speed_range: tuple[float, float] = (12.0, 28.0)
    opp_speed_ratio_range: tuple[float, float] = (1.0, 1.15)
    lateral_fraction: float = 0.7
    heading_noise: float = 0.05
    corner_speed_factor: float = 0.85
    corner_lookahead: float = 80.0

    def __post_init__(self):
        for name in ("start_s_range", "gap_range", "ego_speed_range", "opp_speed_ratio_range"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"InitConfig.{name}={getattr(self, name)!r}: expected 0 < low <= high")
        if not 0 <= self.lateral_fraction <= 1:
            raise ValueError(f"InitConfig.lateral_fraction must lie in [0, 1], got {self.lateral_fraction}")
        if self.heading_noise < 0 or not 0 < self.corner_speed_factor <= 1 or self.corner_lookahead < 0:
            raise ValueError(
                "InitConfig: need heading_noise >= 0, 0 < corner_speed_factor <= 1, corner_lookahead >= 0; got "
                f"{self.heading_noise}, {self.corner_speed_factor}, {self.corner_lookahead}"
            )


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The duel environment (frozen; one nested config per concern).

    Attributes:
      episode_steps: control steps per episode (the paper's Table I: 200 steps = 20 s).
      sim_dt: integration step of the simulator [s] (0.01: ten RK4 sub-steps per 0.1 s control step).
      opponent: how the opponent predicts the ego and which candidate plans it solves
        (:class:`jaxrace.duel.OpponentConfig`, the class ``eval``'s opponent takes too); the training env's
        default, :data:`jaxrace.duel.TRAINING_OPPONENT`, solves follow and one passing side (the side
        :func:`jaxrace.references.passing_side` picks) and applies the plan whose **unbiased** cost ``J + P``
        (:func:`jaxrace.solvers.merit_terms`, J_ref inactive) is lower. With the biased solve alone it is
        pulled into an ego that blocks the chosen side; without the bias a warm-started gradient MPC behind
        the ego mostly follows it, and the policy learns that a slow ego is never passed.
      opp_own_chains: each passing candidate of the opponent keeps its own warm-start chain across steps (its own
        shifted plan and QP duals, :attr:`RaceState.opp_alt`; reset to the applied plan outside the attack
        window), as ``eval``'s opponent does; off, every candidate starts from the applied plan, so a passing
        candidate that lost the previous step starts again from the follow plan.
      opp_guard: the training opponent's rear-end guard (:class:`jaxrace.duel.BrakeGuard`): a backup brake
        where the opponent's planned input would leave it unable to stop behind the ego; counted per step by
        the metric ``opp_guard_per_step``. ``eval``'s opponent has none.
      terminate_on_opp_off_track: end the episode (without penalty) when the opponent's centre leaves the
        track.
      track_end_margin: an episode ends (without penalty) when a car comes this close to the end of the
        open track [m]; never reached with the default ranges, a guard for custom ones.
      reward: eq. (12)-(14) coefficients.
      init: initial-condition ranges.
      obs: observation layout and scales.
      refs: action -> reference points scaling.
      metric: overtake / collision thresholds (shared with ``eval``).
      trackgen: the procedural track generator.
      ego_mpc, opp_mpc: the two cars' MPC problems (the opponent's has ``lambda_ref = 0``).
      ego_solver, opp_solver: the JAX MPC's method, iteration budget and numerics per control step
        (warm-started; :func:`jaxrace.solvers.core.training_config`: the SQP real-time iteration of
        :mod:`jaxrace.solvers.sqp`, its QP duals carried in :attr:`CarState.lam_warm`).
      ego_guided_solves: solves of the ego's guided problem per control step, each warm-started from the
        last (:meth:`RaceEnv._plan`); with a two-stage reference (the default) they follow the benchmark
        solve, and the points stay offsets from the benchmark solve's plan throughout. One real-time
        iteration follows a lateral reference by a twentieth of what the converged (IPOPT) plan does
        (``make bench``'s ``fidelity.details.jref_on.response``); more solves follow it further. With J_ref
        off (``jref_scale`` 0, or the gate at 0) they are further solves of the benchmark problem, so the
        benchmark and the gate-0 policy stay one controller.
      opp_choice_blend: the temperature ``T`` of a soft choice among the opponent's candidates (0, the
        default, is ``eval``'s hard choice: the plan of the lowest unbiased cost). Above 0 the opponent applies
        the mean of its candidates' plans (inputs, rollouts and QP duals) weighted by
        ``softmax(-(m_i - min m) / (T (1 + |min m|)))`` over their unbiased merits ``m_i``: a candidate clearly
        worse (by much more than ``T`` of the merit) gets no weight, and where two cross the applied input moves
        continuously from one to the other instead of jumping, which a millimetre could decide.
      ego_vehicle, opp_vehicle: the two cars (the paper's Table I).
    """

    episode_steps: int = 200
    sim_dt: float = 0.01
    opponent: duel.OpponentConfig = duel.TRAINING_OPPONENT
    opp_guard: duel.BrakeGuard = duel.BrakeGuard()
    opp_own_chains: bool = False
    terminate_on_opp_off_track: bool = True
    track_end_margin: float = 5.0
    reward: rewards.RewardConfig = rewards.RewardConfig()
    init: InitConfig = InitConfig()
    obs: observation.ObsConfig = observation.ObsConfig()
    refs: references.ReferenceConfig = references.ReferenceConfig()
    metric: metrics.MetricConfig = metrics.MetricConfig()
    trackgen: trackgen_lib.TrackGenConfig = trackgen_lib.TrackGenConfig()
    ego_mpc: mpc.MPCConfig = mpc.ego_config()
    opp_mpc: mpc.MPCConfig = mpc.opponent_config()
    ego_solver: solvers.core.SolverConfig = solvers.core.training_config()
    opp_solver: solvers.core.SolverConfig = solvers.core.training_config()
    ego_guided_solves: int = 1
    opp_choice_blend: float = 0.0
    ego_vehicle: vehicle.VehicleParams = vehicle.ego_params()
    opp_vehicle: vehicle.VehicleParams = vehicle.opponent_params()

    def __post_init__(self):
        if self.episode_steps < 1:
            raise ValueError(f"EnvConfig.episode_steps must be >= 1, got {self.episode_steps}")
        if self.episode_steps % self.refs.decision_steps:
            raise ValueError(
                f"EnvConfig: refs.decision_steps={self.refs.decision_steps} must divide episode_steps="
                f"{self.episode_steps} (an episode is a whole number of decisions)"
            )
        if not isinstance(self.ego_guided_solves, int) or self.ego_guided_solves < 1:
            raise ValueError(
                f"EnvConfig.ego_guided_solves must be an integer >= 1, got {self.ego_guided_solves!r}"
            )
        if not (isinstance(self.opp_choice_blend, (int, float)) and self.opp_choice_blend >= 0):
            raise ValueError(
                f"EnvConfig.opp_choice_blend must be a temperature >= 0 (0: the hard choice), got "
                f"{self.opp_choice_blend!r}"
            )
        dt = self.ego_mpc.dt
        if not math.isclose(self.opp_mpc.dt, dt):
            raise ValueError(f"EnvConfig: ego_mpc.dt={dt} and opp_mpc.dt={self.opp_mpc.dt} must be equal")
        if not 0 < self.sim_dt <= dt or not math.isclose(
            dt / self.sim_dt, round(dt / self.sim_dt), rel_tol=1e-6
        ):
            raise ValueError(f"EnvConfig.sim_dt={self.sim_dt} must divide the control step {dt} s")
        if not self.opponent.preview_s <= self.opp_mpc.horizon * dt:
            raise ValueError(
                f"EnvConfig.opponent.preview_s={self.opponent.preview_s} s must lie within the opponent's "
                f"horizon {self.opp_mpc.horizon * dt:g} s"
            )
        if self.ego_mpc.num_refs < 1:
            raise ValueError("EnvConfig.ego_mpc needs at least one reference node (ref_nodes) for the policy")
        if self.ego_mpc.lambda_ref <= 0:
            raise ValueError("EnvConfig.ego_mpc.lambda_ref must be > 0: J_ref is how the policy acts")
        # The episode must fit on the open track: the farthest start, a full episode at top speed, and the
        # farther of the MPC horizon (+ the largest reference shift) and the observation preview.
        v_max = max(self.ego_vehicle.v_max, self.opp_vehicle.v_max)
        reach = max(
            v_max * self.ego_mpc.horizon * dt + self.refs.ds_max,
            max(self.obs.preview_distances) if self.obs.layout == "preview" else 0.0,
        )
        need = self.init.start_s_range[1] + v_max * self.episode_steps * dt + reach + self.track_end_margin
        if need > self.trackgen.length:
            raise ValueError(
                f"EnvConfig: start_s_range[1]={self.init.start_s_range[1]} m + {self.episode_steps} steps at "
                f"{v_max} m/s + {reach:.0f} m look-ahead = {need:.0f} m exceeds the generated track length "
                f"{self.trackgen.length:.0f} m; lower init.start_s_range or raise trackgen.n_samples"
            )
        if self.init.gap_range[0] <= 0.5 * (self.ego_vehicle.length + self.opp_vehicle.length):
            raise ValueError(
                f"EnvConfig.init.gap_range={self.init.gap_range}: the smallest gap must exceed one body "
                "length, or episodes could start in a collision"
            )

    @property
    def dt(self) -> float:
        """Control step [s]."""
        return self.ego_mpc.dt

    @property
    def sim_substeps(self) -> int:
        """RK4 sub-steps of ``sim_dt`` per control step."""
        return int(round(self.dt / self.sim_dt))

    @property
    def hold_steps(self) -> int:
        """Control steps the opponent must stay ahead for a sustained loss of the lead (metrics.t_hold)."""
        return max(int(round(self.metric.t_hold / self.dt)), 1)

    @property
    def ego_solves_per_step(self) -> int:
        """The ego's MPC solves per control step: the benchmark solve of a two-stage reference, then the
        ``ego_guided_solves`` guided ones (with J_ref off, all of them solves of the benchmark problem)."""
        return (1 if self.refs.two_stage else 0) + self.ego_guided_solves

    @property
    def preview_steps(self) -> int:
        """Nodes of the ego's plan the opponent sees."""
        return self.opponent.preview_steps(self.dt)

    @property
    def action_size(self) -> int:
        """2 N_p, plus the gate of the residual mapping (:func:`jaxrace.references.action_dim`)."""
        return references.action_dim(self.ego_mpc, self.refs)


# --------------------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------------------


@struct.dataclass
class CarState:
    """One car and its MPC's memory.

    Attributes:
      x: vehicle state (8,) (units in :mod:`jaxrace.vehicle`).
      u_prev: input applied over the last control step (2,) [rad/s, m/s^3].
      s: arc length of ``x`` [m] (seeds the windowed projection of the next step).
      U_warm: shifted previous MPC inputs (N, 2), the next solve's warm start.
      X_warm: shifted previous MPC prediction (N+1, 8), where the next solve's track frames are taken.
      s_warm: arc lengths of ``X_warm`` (N+1,) [m], seeds of its projection.
      lam_warm: shifted multipliers of the previous solve (N, :func:`jaxrace.solvers.core.num_multipliers`): the
        SQP's QP duals, or the iLQR's augmented-Lagrangian multipliers (zeros unless the solver has
        :attr:`jaxrace.solvers.core.SolverConfig.multipliers`).
    """

    x: jax.Array
    u_prev: jax.Array
    s: jax.Array
    U_warm: jax.Array
    X_warm: jax.Array
    s_warm: jax.Array
    lam_warm: jax.Array


def next_multipliers(sol: solvers.core.JSolution):
    """The next solve's multipliers: the solution's, shifted with the plan; zeros after a failed solve."""
    return mpc.shift(jnp.where(sol.finite, sol.multipliers, 0.0))


def next_car(x, u_prev, s, solve) -> CarState:
    """A car after a control step: its new state ``x``, applied input and arc length, and the warm start of its
    next solve from this step's ``solve = (params, sol, U, X)`` (plan, frames and QP duals shifted by a node)."""
    params, sol, U, X = solve
    return CarState(
        x=x,
        u_prev=u_prev,
        s=s,
        U_warm=mpc.shift(U),
        X_warm=mpc.shift(X),
        s_warm=mpc.shift(params.lin[:, 4]),
        lam_warm=next_multipliers(sol),
    )


@struct.dataclass
class RaceState:
    """Everything a duel carries from step to step (``state.info["race"]``).

    Attributes:
      track: the episode's track (pytree of (n,) arrays).
      ego, opp: the two cars.
      opp_alt: with :attr:`EnvConfig.opp_own_chains`, the warm starts of the opponent's passing candidates
        (:attr:`CarState` fields stacked on a leading axis, one per passing slot); else ``None``.
      t: control steps since the reset (int32).
      s_origin: the ego's arc length at the reset [m] (origin of the paper's layout's s_e, s_o).
      behind_steps: consecutive steps the opponent has been ahead by more than ds_pass (int32).
    """

    track: track_lib.Track
    ego: CarState
    opp: CarState
    opp_alt: CarState | None
    t: jax.Array
    s_origin: jax.Array
    behind_steps: jax.Array


METRIC_NAMES = (
    "r_prog",
    "r_def",
    "r_coll",
    "r_bound",
    "r_shape",
    "overtaken",
    "overtake_time_s",
    "collision",
    "collision_ego_fault",
    "off_track",
    "opp_off_track",
    "track_end",
    "nan",
    "delta_s_per_step",
    "opp_guard_per_step",
    "mpc_fail_ego_per_step",
    "mpc_fail_opp_per_step",
    "mpc_stall_ego_per_step",
    "mpc_stall_opp_per_step",
    "mpc_qp_breakdown_ego_per_step",
    "mpc_qp_breakdown_opp_per_step",
    "mpc_qp_residual_ego_per_step",
    "mpc_qp_residual_opp_per_step",
)
"""Keys of ``state.metrics`` (per step). Summed over an episode (brax's ``EpisodeWrapper`` / ``EvalWrapper``)
they give: the reward terms (``r_shape`` the lead shaping, :func:`jaxrace.rewards.lead_shaping`, 0 when
off); ``overtaken``, ``collision``, ``collision_ego_fault`` (a contact the ego is to
blame for, :func:`jaxrace.metrics.at_fault`), ``off_track``, ``opp_off_track``, ``track_end``,
``nan`` as 0/1 per episode; ``overtake_time_s`` the time at which the opponent took the lead for good
(``metrics.overtake_time``), or the episode's duration when it never did (censored at the episode's end:
20 s for a full episode). Names ending in ``_per_step`` are averaged over the episode by brax's evaluator:
``delta_s_per_step`` is the mean lead Δs [m], ``opp_guard_per_step`` the fraction of steps on which the
opponent's rear-end guard braked (:attr:`EnvConfig.opp_guard`), ``mpc_fail_*`` the fraction of steps whose solve was not
finite (the shifted previous plan was applied instead), ``mpc_stall_*`` the fraction of steps whose solve was
finite but accepted no iteration (every step length raised the merit: the shifted warm start was kept and
its first input applied, the real-time iteration's silent fallback), ``mpc_qp_breakdown_*`` the fraction of
steps whose solve was finite but whose QP broke down (non-finite residual; :func:`solver_metrics`),
``mpc_qp_residual_*`` the mean :attr:`jaxrace.solvers.core.JSolution.qp_residual` of the finite solves (0 for a
failed one or a broken QP): how far the SQP's
fixed QP budget stopped from its QPs' solutions (the ADMM's primal residual in weighted constraint units, or
the interior point method's duality gap in units of the QP's objective)."""


STEP_PARTS = (
    ("reset_bank", "reset bank"),
    ("sqp_qp", "QP iterations"),
    ("sqp_line_search", "line search"),
    ("sqp_condense", "condensing"),
    ("lin_dynamics", "linearisation: dynamics"),
    ("lin_costs", "linearisation: costs"),
    ("lin_constraints", "linearisation: constraints"),
    ("sqp_linearise", "linearisation, other"),
    ("sqp_solve", "solver, other"),
    ("ilqr_solve", "iLQR solve"),
    ("opponent_choice", "opponent choice"),
    ("opponent_guard", "opponent's brake guard"),
    ("plant", "simulator"),
    ("problem_setup", "problem setup"),
    ("cartesian_to_frenet", "Frenet projections"),
    ("observation_build", "observation"),
)
"""The parts of a (wrapped) training step for :mod:`jaxrace.profiling`: ``(named scope, label)``, inner
scopes first. The SQP's (``jaxrace.solvers.sqp``): the local model (its RK4 Jacobians, the costs' gradients and
Hessians, the constraints' values and Jacobians, :func:`jaxrace.solvers.core.local_model`), its condensing onto
the inputs, the QP's iterations (and their factor), the line search's rollouts and merits, and the rest of a
solve (warm start, the first merit, the result);
then the opponent's choice of candidate, the plant, the problems' setup (frames, references, predictions),
the Cartesian-to-Frenet projections outside those, the observation, and the reset bank of
:class:`jaxrace.wrappers.FreshResetWrapper` (a fresh episode's track generation and reset included)."""


def simulate(x, u, vp: vehicle.VehicleParams, dt: float, substeps: int):
    """Advance the simulator one control step (:func:`jaxrace.vehicle.plant_step`, eval's plant too): ``u``
    (2,) clipped to the input bounds and held for ``dt``, ``substeps`` RK4 steps of ``dt / substeps`` each
    followed by the actuator and standstill limits. Returns ``(x_next, u_applied)``."""
    return vehicle.plant_step(x, u, vp, dt, substeps, backend.JAX)


# --------------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------------


def _tree_all_finite(tree):
    leaves = [
        jnp.all(jnp.isfinite(v))
        for v in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(v.dtype, jnp.inexact)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def _follow_slot(slot) -> bool:
    """Whether a slot of :meth:`jaxrace.duel.OpponentConfig.sides` is the follow solve (``0``; the passing
    slots are ``+1``, ``-1`` or the heuristic side's array)."""
    return isinstance(slot, int) and slot == 0


def _where_tree(cond, a, b):
    return jax.tree_util.tree_map(lambda u, v: jnp.where(cond, u, v), a, b)


class RaceEnv(brax_base.Env):
    """The defence duel as a brax ``Env`` (single, unbatched; wrap with :func:`jaxrace.wrappers.wrap_for_training`).

    ``reset(rng)`` draws a track and initial conditions; ``step(state, action)`` advances one control
    step (module docstring). Observations are :func:`jaxrace.observation.build` of ``cfg.obs``
    (``observation_size``), actions are ``[ds_1..ds_Np, dd_1..dd_Np(, gate)]`` in [-1, 1] (``action_size``:
    :func:`jaxrace.references.action_dim`).

    Args:
      cfg: the environment configuration.
      solve_fn: the MPC solver ``(params, U_warm, vp, mpc_cfg, solver_cfg) -> JSolution``; default
        :func:`jaxrace.solvers.solve`. Tests pass a cheap stand-in with the same contract.
      track_fn: ``key -> Track``; default :func:`jaxrace.trackgen.generate` with ``cfg.trackgen``.
    """

    def __init__(self, cfg: EnvConfig = EnvConfig(), solve_fn=None, track_fn=None):
        self.cfg = cfg
        self._solve = solve_fn or solvers.solve
        self._track_fn = track_fn or (lambda key: trackgen_lib.generate(key, cfg.trackgen))

    # -- brax Env properties ------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.cfg.obs.size

    @property
    def action_size(self) -> int:
        return self.cfg.action_size

    @property
    def backend(self) -> str:
        return "jax"

    # -- reset ----------------------------------------------------------------------------------------------
    def _place(self, track, key, s, speed, vp: vehicle.VehicleParams):
        """A car at arc length ``s`` with a random lateral offset and heading error, moving along the track
        at ``speed`` in steady-state cornering (yaw rate ``v kappa``, kinematic steering ``atan(L kappa)``)."""
        ic = self.cfg.init
        k_d, k_h = jax.random.split(key)
        c = track_lib.interp(track, s)
        margin = 0.5 * vp.width + self.cfg.refs.edge_margin
        u = jax.random.uniform(k_d, (), minval=-1.0, maxval=1.0)
        d = ic.lateral_fraction * jnp.where(u > 0, u * (c["w_left"] - margin), u * (c["w_right"] - margin))
        px, py = track_lib.frenet_to_cartesian(track, s, d)
        psi = c["psi"] + jax.random.uniform(k_h, (), minval=-ic.heading_noise, maxval=ic.heading_noise)
        kappa = c["kappa"]
        return jnp.stack(
            [px, py, psi, speed, 0.0, speed * kappa, jnp.arctan(vp.wheelbase * kappa), 0.0]
        ).astype(jnp.float32)

    def _speed_cap(self, track, s, vp: vehicle.VehicleParams):
        ic = self.cfg.init
        ahead = s + jnp.linspace(0.0, ic.corner_lookahead, 17)
        kappa_max = jnp.max(jnp.abs(track_lib.interp(track, ahead)["kappa"]))
        return ic.corner_speed_factor * jnp.sqrt(vp.mu_f * vehicle.GRAVITY / jnp.maximum(kappa_max, 1e-4))

    def _car(self, track, x, mpc_cfg: mpc.MPCConfig, solver: solvers.core.SolverConfig):
        """CarState of a freshly placed car with the neutral warm start of :func:`jaxrace.duel.initial_guess`
        (the paper's Sec. IV-A: "in the absence of any prior solution, a neutral control input is applied")."""
        fr = track_lib.frenet_state(track, x)
        U0, X0, s0 = duel.initial_guess(track, x, fr, mpc_cfg.horizon, mpc_cfg.dt)
        u_prev = jnp.zeros(vehicle.INPUT_DIM, x.dtype)
        lam0 = jnp.zeros((mpc_cfg.horizon, solvers.core.num_multipliers(solver)), x.dtype)
        return CarState(x=x, u_prev=u_prev, s=fr["s"], U_warm=U0, X_warm=X0, s_warm=s0, lam_warm=lam0), fr

    def reset(self, rng: jax.Array) -> brax_base.State:
        """Draw a new track and initial conditions (the paper's Sec. IV-A; :class:`InitConfig`)."""
        cfg, ic = self.cfg, self.cfg.init
        k_track, k_s, k_gap, k_v, k_r, k_pe, k_po = jax.random.split(rng, 7)
        track = self._track_fn(k_track)
        s_e = jax.random.uniform(k_s, (), minval=ic.start_s_range[0], maxval=ic.start_s_range[1])
        s_o = s_e - jax.random.uniform(k_gap, (), minval=ic.gap_range[0], maxval=ic.gap_range[1])
        v_e = jax.random.uniform(k_v, (), minval=ic.ego_speed_range[0], maxval=ic.ego_speed_range[1])
        v_e = jnp.minimum(v_e, self._speed_cap(track, s_e, cfg.ego_vehicle))
        ratio = jax.random.uniform(
            k_r, (), minval=ic.opp_speed_ratio_range[0], maxval=ic.opp_speed_ratio_range[1]
        )
        v_o = jnp.minimum(v_e * ratio, self._speed_cap(track, s_o, cfg.opp_vehicle))
        v_floor = max(cfg.ego_mpc.v_min, cfg.opp_mpc.v_min) + 1.0
        x_e = self._place(track, k_pe, s_e, jnp.maximum(v_e, v_floor), cfg.ego_vehicle)
        x_o = self._place(track, k_po, s_o, jnp.maximum(v_o, v_floor), cfg.opp_vehicle)

        race, obs = self._race_at(track, x_e, x_o)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(
            pipeline_state=None,
            obs=obs,
            reward=zero,
            done=zero,
            metrics={name: zero for name in METRIC_NAMES},
            info={"race": race},
        )

    def place(self, state: brax_base.State, x_ego, x_opp) -> brax_base.State:
        """``state`` (a reset state; its track stays) with the ego at ``x_ego`` and the opponent at ``x_opp``
        (8,), every warm start as :meth:`reset` makes it for those states (the opponent's passing chains,
        :attr:`RaceState.opp_alt`, included), the clock and the overtake counter at 0, the arc-length origin
        at the ego and the observation rebuilt: an episode from given start states (jit-traceable)."""
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        race, obs = self._race_at(state.info["race"].track, f32(x_ego), f32(x_opp))
        return state.replace(obs=obs, info={**state.info, "race": race})

    def _race_at(self, track, x_e, x_o):
        """The :class:`RaceState` of a fresh episode on ``track`` with the ego at ``x_e`` and the opponent at
        ``x_o`` (every warm start, the opponent's passing chains included) and its observation (non-finite
        entries zeroed)."""
        cfg = self.cfg
        ego, fr_e = self._car(track, x_e, cfg.ego_mpc, cfg.ego_solver)
        opp, fr_o = self._car(track, x_o, cfg.opp_mpc, cfg.opp_solver)
        race = RaceState(
            track=track,
            ego=ego,
            opp=opp,
            opp_alt=self._alt_chains(opp),
            t=jnp.zeros((), jnp.int32),
            s_origin=fr_e["s"],
            behind_steps=jnp.zeros((), jnp.int32),
        )
        obs = observation.build(track, fr_e, fr_o, cfg.obs, race.s_origin)
        return race, jnp.where(jnp.isfinite(obs), obs, 0.0)

    # -- planning -------------------------------------------------------------------------------------------
    def _passing_slots(self) -> int:
        """The opponent's passing candidates (its non-follow slots of :meth:`jaxrace.duel.OpponentConfig.sides`)."""
        return sum(1 for sl in self.cfg.opponent.sides(jnp.asarray(1.0)) if not _follow_slot(sl))

    def _alt_chains(self, opp: CarState):
        """Fresh passing-candidate warm starts: the opponent's own, once per passing slot (or ``None``)."""
        if not self.cfg.opp_own_chains or self._passing_slots() == 0:
            return None
        n = self._passing_slots()
        return jax.tree_util.tree_map(lambda v: jnp.stack([v] * n), opp)

    def _next_alt(self, track, opp_alt, new_opp: CarState, cands, fr_e, fr_o):
        """The passing candidates' warm starts for the next step: each its own shifted plan and duals while the
        attack lasts, the applied plan's (``new_opp``) outside the attack window."""
        if opp_alt is None:
            return None
        oc = self.cfg.opponent
        attack_on = references.attacking(track_lib.delta_s(track, fr_e["s"], fr_o["s"]), oc.passing)
        slots = oc.sides(jnp.asarray(1.0))
        rows = []
        for cand, sl in zip(cands, slots):
            if _follow_slot(sl):
                continue
            own = next_car(new_opp.x, new_opp.u_prev, new_opp.s, cand)
            rows.append(_where_tree(attack_on, own, new_opp))
        return jax.tree_util.tree_map(lambda *v: jnp.stack(v), *rows)

    def _fusable(self) -> bool:
        """Whether both MPCs are the same problem up to J_ref's weight, so one compiled solver serves both.

        The J_ref weight never matters (it is a runtime value of each solve, ``MPCParams.lambda_ref``). For an
        opponent that never attacks (``candidates="follow"``) its reference block is always inactive, so its ``q_s``, ``q_d``, ``ref_nodes`` and
        ``ref_weights`` do not matter either; with it they must equal the ego's."""
        c = self.cfg
        ref_fields = (
            ("lambda_ref",)
            if c.opponent.attacks
            else ("lambda_ref", "q_s", "q_d", "ref_nodes", "ref_weights")
        )
        same = dataclasses.replace(c.opp_mpc, **{f: getattr(c.ego_mpc, f) for f in ref_fields}) == c.ego_mpc
        return same and c.ego_solver == c.opp_solver

    def _plan(self, track, ego: CarState, opp: CarState, fr_e, fr_o, action, jref_scale=1.0, opp_alt=None):
        """Both cars' MPC solves of one step: the ego's (J_ref from ``action``, the opponent at constant speed;
        with :attr:`jaxrace.references.ReferenceConfig.two_stage`, first the benchmark problem and then the
        guided one from its solution, whose points are offsets from it), then the opponent's (a preview of the
        ego's NEW plan). A non-finite solution falls back to the
        shifted previous plan. ``opp_alt`` (:attr:`RaceState.opp_alt`): the passing candidates' own warm starts,
        else every candidate starts from ``opp``'s. Returns ``((params, sol, U, X) ego, (params, sol, U, X)
        opponent, [(params, sol, U, X) per opponent candidate])``.

        When :meth:`_fusable`, the two solves run as a ``lax.scan`` of length 2 over the cars (the ego's plan
        in the carry), so the solver is compiled once instead of twice — it dominates compile time."""
        cfg = self.cfg
        with jax.named_scope("problem_setup"):
            p_e, _ = duel.ego_problem(
                track,
                ego.x,
                ego.u_prev,
                ego.X_warm,
                ego.s_warm,
                fr_e,
                fr_o,
                action,
                cfg.ego_mpc,
                cfg.refs,
                cfg.ego_vehicle,
            )
        if not (isinstance(jref_scale, float) and jref_scale == 1.0):
            p_e = p_e.replace(ref=p_e.ref.at[:, 4].multiply(jnp.asarray(jref_scale, p_e.ref.dtype)))
        # The opponent's candidates (duel.OpponentConfig.candidates): follow (bias off) and / or biased solves,
        # the bias on within the attack window. A follow slot carries the heuristic side too (inactive rows).
        oc = cfg.opponent
        gap = track_lib.delta_s(track, fr_e["s"], fr_o["s"])
        attack_on = references.attacking(gap, oc.passing)
        side_h = references.passing_side(fr_e["d"], fr_o["d"], fr_e["w_left"], fr_e["w_right"], oc.passing)
        slots = oc.sides(side_h)
        is_follow = [_follow_slot(sl) for sl in slots]
        attack_flags = tuple(jnp.asarray(False) if f else attack_on for f in is_follow)
        sides = tuple(side_h if f else jnp.asarray(sl, side_h.dtype) for f, sl in zip(is_follow, slots))
        opp_cfg = cfg.opp_mpc
        cars, j = [], 0
        for f in is_follow:
            if f or opp_alt is None:
                cars.append(opp)
            else:
                alt = jax.tree_util.tree_map(lambda v, i=j: v[i], opp_alt)
                cars.append(
                    opp.replace(
                        U_warm=alt.U_warm, X_warm=alt.X_warm, s_warm=alt.s_warm, lam_warm=alt.lam_warm
                    )
                )
                j += 1
        lams = [c.lam_warm for c in cars]

        two = cfg.refs.two_stage
        p_bench = p_e.replace(ref=p_e.ref.at[:, 4].set(0.0))  # stage 1 of a two-stage ego: J_ref off

        def guided(X_nom):
            """The ego's problem with the points offset from its benchmark solution ``X_nom``."""
            with jax.named_scope("problem_setup"):
                refs = references.references_for(
                    action, fr_e, track, X_nom, p_e.lin[:, 4], cfg.ego_mpc, cfg.refs, cfg.ego_vehicle
                )
                ref = refs["ref"].astype(p_e.ref.dtype)
                return ref.at[:, 4].multiply(jnp.asarray(jref_scale, ref.dtype))

        if not self._fusable():
            U0, X0, lam0 = ego.U_warm, ego.X_warm, ego.lam_warm
            if two:
                sol_b = self._solve(p_bench, U0, cfg.ego_vehicle, cfg.ego_mpc, cfg.ego_solver, lam0)
                U0 = jnp.where(sol_b.finite, sol_b.U, U0)
                X0 = jnp.where(sol_b.finite, sol_b.X, X0)
                lam0 = jnp.where(sol_b.finite, sol_b.multipliers, lam0)
                p_e = p_e.replace(ref=guided(X0))
            all_finite = sol_b.finite if two else jnp.asarray(True)
            for _ in range(cfg.ego_guided_solves):
                sol_e = self._solve(p_e, U0, cfg.ego_vehicle, cfg.ego_mpc, cfg.ego_solver, lam0)
                U0 = jnp.where(sol_e.finite, sol_e.U, U0)
                X0 = jnp.where(sol_e.finite, sol_e.X, X0)
                lam0 = jnp.where(sol_e.finite, sol_e.multipliers, lam0)
                all_finite = all_finite & sol_e.finite
            U_e, X_e = U0, X0
            # A failed benchmark (or earlier guided) solve counts as the step's failure (mpc_fail_ego),
            # though the later solves ran.
            sol_e = sol_e.replace(finite=all_finite)
            cands = []
            for on, side, car in zip(attack_flags, sides, cars):
                with jax.named_scope("problem_setup"):
                    p_o = duel.opponent_problem(
                        track, car.x, car.u_prev, car.X_warm, car.s_warm, X_e, opp_cfg, cfg.preview_steps,
                        cfg.opp_vehicle, (on, side, oc.passing),
                    )  # fmt: skip
                sol_o = self._solve(p_o, car.U_warm, cfg.opp_vehicle, opp_cfg, cfg.opp_solver, car.lam_warm)
                U_o = jnp.where(sol_o.finite, sol_o.U, car.U_warm)
                X_o = jnp.where(sol_o.finite, sol_o.X, car.X_warm)
                cands.append((p_o, sol_o, U_o, X_o))
            opp_out = self._choose(cands, cfg.opp_vehicle, opp_cfg, cfg.opp_solver, lams)
            return (p_e, sol_e, U_e, X_e), opp_out, cands

        mcfg = cfg.ego_mpc
        # A two-stage ego: its benchmark solve, then the guided ones, each from the last solution.
        n_bench = 1 if two else 0
        n_ego = n_bench + cfg.ego_guided_solves
        n_cars = n_ego + len(attack_flags)
        stack = lambda *trees: jax.tree_util.tree_map(
            lambda *v: jnp.stack([jnp.asarray(a) for a in v]), *trees
        )  # noqa: E731
        xs = (
            jnp.arange(n_cars),
            stack(*([ego] * n_ego), *cars),
            stack(*([cfg.ego_vehicle] * n_ego), *([cfg.opp_vehicle] * len(attack_flags))),
            jnp.stack([jnp.asarray(False)] * n_ego + list(attack_flags)),
            jnp.stack([side_h] * n_ego + list(sides)),
        )
        p_first = p_bench if two else p_e

        def one(carry, inp):
            ego_plan, ego_U, ego_lam, bench_plan = carry
            i, car, vp, on, side = inp
            is_ego = i < n_ego
            later = (i >= 1) & is_ego  # an ego solve after the first: warm-started from the last one
            with jax.named_scope("problem_setup"):
                preview = mpc.preview_prediction(track, ego_plan, mcfg.horizon, mcfg.dt, cfg.preview_steps)
                other = jnp.where(is_ego, p_e.other, mpc.with_activity(preview))
                ref_o = duel.opponent_references(track, preview, on, side, oc.passing, mcfg, vp)
                ref_e = jnp.where(i == 0, p_first.ref, guided(bench_plan)) if two else p_e.ref
                ref = jnp.where(is_ego, ref_e, ref_o.astype(p_e.ref.dtype))
                lam = jnp.where(is_ego, p_e.lambda_ref, jnp.asarray(oc.passing.bias_lambda, p_e.ref.dtype))
                lin_o, v_term_o = mpc.problem_frames(track, car.X_warm, car.s_warm, vp, mcfg)
                lin = jnp.where(is_ego, p_e.lin, lin_o)
                v_term = jnp.where(is_ego, p_e.v_term, v_term_o.astype(p_e.v_term.dtype))
                params = duel.car_problem(
                    track, car.x, car.u_prev, None, None, other, ref, lam, vp, mcfg, frames=(lin, v_term)
                )
            U0 = jnp.where(later, ego_U, car.U_warm) if n_ego > 1 else car.U_warm
            lam0 = jnp.where(later, ego_lam, car.lam_warm) if n_ego > 1 else car.lam_warm
            X0 = jnp.where(later, ego_plan, car.X_warm) if n_ego > 1 else car.X_warm
            sol = self._solve(params, U0, vp, mcfg, cfg.ego_solver, lam0)
            U = jnp.where(sol.finite, sol.U, U0)
            X = jnp.where(sol.finite, sol.X, X0)
            lam_out = jnp.where(sol.finite, sol.multipliers, lam0)
            new = tuple(jnp.where(is_ego, a, b) for a, b in zip((X, U, lam_out), carry[:3]))
            return (*new, jnp.where(i == 0, X, bench_plan)), (params, sol, U, X)

        init = (ego.X_warm, ego.U_warm, ego.lam_warm, ego.X_warm)
        _, out = jax.lax.scan(one, init, xs)
        pick = lambda tree, i: jax.tree_util.tree_map(lambda v: v[i], tree)  # noqa: E731
        cands = [pick(out, i) for i in range(n_ego, n_cars)]
        p_e, sol_e, U_e, X_e = pick(out, n_ego - 1)
        # A failed earlier ego solve (the benchmark's) counts as the step's failure (mpc_fail_ego).
        if n_ego > 1:
            sol_e = sol_e.replace(finite=jnp.all(out[1].finite[:n_ego]))
        opp_out = self._choose(cands, cfg.opp_vehicle, mcfg, cfg.ego_solver, lams)
        return (p_e, sol_e, U_e, X_e), opp_out, cands

    def _choose(self, cands, vp, mpc_cfg, solver_cfg, lams=None):
        """The opponent candidate ``(params, sol, U, X)`` to apply: the only one, or the one whose plan has
        the lower unbiased cost ``J + P`` by the merit of its solver's method (:func:`jaxrace.solvers.merit_terms`;
        J_ref switched off; a non-finite candidate never wins; P with the multipliers ``lams[i]`` candidate i
        was solved with, none by default)."""
        if len(cands) == 1:
            return cands[0]
        lams = [None] * len(cands) if lams is None else lams
        scale = solvers.core.input_scale(vp)

        def unbiased(c, lam):
            params, sol, U, X = c
            unbiased_params = params.replace(ref=params.ref.at[:, 4].set(0.0))
            J, P = solvers.merit_terms(X, U / scale, unbiased_params, vp, mpc_cfg, solver_cfg, lam)
            m = J + P
            return jnp.where(sol.finite & jnp.isfinite(m), m, jnp.inf)

        with jax.named_scope("opponent_choice"):
            merits = jnp.stack([unbiased(c, lam) for c, lam in zip(cands, lams)])
        best = jnp.argmin(merits)  # ties (outside the attack window both solves are one problem): follow
        chosen = jax.tree_util.tree_map(lambda *v: jnp.stack(v)[best], *cands)
        T = self.cfg.opp_choice_blend
        if T == 0:
            return chosen
        with jax.named_scope("opponent_choice"):
            m_best = merits[best]
            good = jnp.isfinite(merits)
            logits = jnp.where(good, -(merits - m_best) / (T * (1.0 + jnp.abs(m_best))), -jnp.inf)
            w = jnp.where(jnp.any(good), jax.nn.softmax(logits), jnp.arange(len(cands)) == best)

            def mix(*v):  # a weighted mean; a weightless candidate's entries (maybe non-finite) drop out
                v = jnp.stack(v)
                wv = w.astype(v.dtype).reshape((-1,) + (1,) * (v.ndim - 1))
                return jnp.sum(jnp.where(wv > 0, wv * v, 0.0), axis=0)

            U = mix(*[c[2] for c in cands])
            X = mix(*[c[3] for c in cands])
            lam = mix(*[c[1].multipliers for c in cands])
        params, sol, _, _ = chosen
        return params, sol.replace(U=U, X=X, multipliers=lam), U, X

    # -- step -----------------------------------------------------------------------------------------------
    def step(
        self, state: brax_base.State, action: jax.Array, jref_scale: float | jax.Array = 1.0
    ) -> brax_base.State:
        """One control step (module docstring). A non-finite result ends the episode with zero reward and
        a finite observation; ``metrics["nan"] = 1`` marks it.

        ``jref_scale`` multiplies the ego's J_ref (its reference points' activity column): 1, the default
        and what training uses, is the configured problem; 0 is the benchmark controller (no J_ref, the
        policy's action has no effect), exactly as ``lambda_ref = 0``. Passed as an array under ``jax.jit``
        it is a runtime value, so one compiled step serves both controllers."""
        cfg = self.cfg
        race: RaceState = state.info["race"]
        track, ego, opp = race.track, race.ego, race.opp
        action = jnp.asarray(action, jnp.float32)

        fr_e = track_lib.frenet_state(track, ego.x, ego.s)
        fr_o = track_lib.frenet_state(track, opp.x, opp.s)

        (p_e, sol_e, U_e, X_e), (p_o, sol_o, U_o, X_o), cands = self._plan(
            track, ego, opp, fr_e, fr_o, action, jref_scale, race.opp_alt
        )

        u_o = U_o[0]
        guard_on = jnp.asarray(False)
        lead_now = track_lib.delta_s(track, fr_e["s"], fr_o["s"])  # the ego's lead before the step [m]
        if cfg.opp_guard.enabled:
            with jax.named_scope("opponent_guard"):
                u_o, guard_on = duel.brake_guard(
                    u_o, opp.x, ego.x, ego.u_prev[1], fr_o, fr_e, lead_now, cfg.opp_vehicle, cfg.ego_vehicle, cfg.dt,
                    cfg.opp_guard,
                )  # fmt: skip

        # Simulator: 10 RK4 sub-steps of 0.01 s per car.
        with jax.named_scope("plant"):
            xe_next, ue = simulate(ego.x, U_e[0], cfg.ego_vehicle, cfg.dt, cfg.sim_substeps)
            xo_next, uo = simulate(opp.x, u_o, cfg.opp_vehicle, cfg.dt, cfg.sim_substeps)
        fe = track_lib.frenet_state(track, xe_next, ego.s)
        fo = track_lib.frenet_state(track, xo_next, opp.s)

        # Reward, eq. (12)-(14).
        r_prog = rewards.progress(track, fe["s"], fr_e["s"])
        r_def, lead = rewards.defence(track, fe["s"], fo["s"], cfg.reward)
        collision = metrics.body_overlap(
            xe_next, xo_next, cfg.ego_vehicle, cfg.opp_vehicle, cfg.metric.collision_inflation
        )
        r_coll = collision.astype(jnp.float32)
        ego_fault = collision & metrics.at_fault(xe_next, xo_next)
        r_bound = rewards.boundary(fe["d"], fe["w_left"], fe["w_right"], cfg.reward)

        # Termination.
        behind = jnp.where(-lead > cfg.metric.ds_pass, race.behind_steps + 1, 0)
        overtaken = behind >= cfg.hold_steps
        off_track = metrics.off_track(fe["d"], fe["w_left"], fe["w_right"])
        opp_off = metrics.off_track(fo["d"], fo["w_left"], fo["w_right"])
        if not track.closed:
            end = track.length - cfg.track_end_margin
            track_end = (fe["s"] >= end) | (fo["s"] >= end)
        else:
            track_end = jnp.asarray(False)
        dt = cfg.dt
        # Overtake time (metrics.overtake_time): dt per step, and on the overtaking step subtract the t_hold
        # window, so the episode sum is the time the opponent took the lead for good.
        ot = jnp.where(overtaken, dt - (cfg.hold_steps - 1) * dt, dt)
        if cfg.reward.kind == "lead_time":
            reward = rewards.lead_time(ot, collision, off_track, cfg.reward, ego_fault)
        else:
            reward = rewards.total(r_prog, r_def, r_coll, r_bound, cfg.reward) - rewards.terminal_penalty(
                overtaken, off_track, cfg.reward
            )
        terminal = collision | off_track | overtaken | track_end
        if cfg.terminate_on_opp_off_track:
            terminal = terminal | opp_off
        r_shape = jnp.zeros((), jnp.float32)
        if cfg.reward.lead_potential > 0:
            r_shape = rewards.lead_shaping(lead_now, lead, terminal, cfg.reward)
            reward = reward + r_shape

        new_opp = next_car(xo_next, uo, fo["s"], (p_o, sol_o, U_o, X_o))
        new_race = RaceState(
            track=track,
            ego=next_car(xe_next, ue, fe["s"], (p_e, sol_e, U_e, X_e)),
            opp=new_opp,
            opp_alt=self._next_alt(track, race.opp_alt, new_opp, cands, fr_e, fr_o),
            t=race.t + 1,
            s_origin=race.s_origin,
            behind_steps=behind.astype(jnp.int32),
        )
        obs = observation.build(track, fe, fo, cfg.obs, race.s_origin)

        # Faults: any non-finite number ends the episode; nothing non-finite leaves the env.
        finite = (
            _tree_all_finite((new_race.ego, new_race.opp))
            & jnp.all(jnp.isfinite(obs))
            & jnp.isfinite(reward)
            & jnp.isfinite(lead)
        )
        done = terminal | ~finite

        f32 = lambda b: jnp.where(finite, b.astype(jnp.float32), 0.0)  # noqa: E731
        step_metrics = {
            "r_prog": f32(r_prog),
            "r_def": f32(r_def),
            "r_coll": f32(r_coll),
            "r_bound": f32(r_bound),
            "r_shape": f32(r_shape),
            "overtaken": f32(overtaken),
            "overtake_time_s": jnp.where(finite, ot, dt).astype(jnp.float32),
            "collision": f32(collision),
            "collision_ego_fault": f32(ego_fault),
            "off_track": f32(off_track),
            "opp_off_track": f32(opp_off),
            "track_end": f32(track_end),
            "nan": (~finite).astype(jnp.float32),
            "delta_s_per_step": f32(lead),
            "opp_guard_per_step": f32(guard_on),
            **solver_metrics(sol_e, sol_o),
        }
        return state.replace(
            obs=jnp.where(finite, obs, jnp.where(jnp.isfinite(state.obs), state.obs, 0.0)),
            reward=jnp.where(finite, reward, 0.0).astype(jnp.float32),
            done=done.astype(jnp.float32),
            # Keep keys that outer wrappers added (brax's EvalWrapper adds 'reward'); brax envs update in place.
            metrics={**state.metrics, **step_metrics},
            info={**state.info, "race": _where_tree(finite, new_race, race)},
        )


def solver_metrics(sol_e: solvers.core.JSolution, sol_o: solvers.core.JSolution) -> dict:
    """The step's solver metrics of both cars' solves (``ego``, ``opp``), float32 scalars, all finite:
    ``mpc_fail_*`` 1 for a non-finite solve (the env applies the shifted previous plan), ``mpc_stall_*`` 1 for a
    finite solve that accepted no iteration (:attr:`jaxrace.solvers.core.JSolution.stalled`; a failure is never
    a stall), ``mpc_qp_breakdown_*`` 1 for a finite solve whose QP broke down (its
    :attr:`~jaxrace.solvers.core.JSolution.qp_residual` is not finite: in float32 its factorisation failed, as
    it can where a nearly parked car at full lock makes the condensed Hessian's condition number ~1e12; the step
    the QP gave was not taken), and ``mpc_qp_residual_*`` the solve's residual, 0 on a failed solve or a broken
    QP (whose residual means nothing). A non-finite residual would otherwise poison brax's episode sums for
    good (``EpisodeWrapper`` resets them by multiplying with ``1 - done``, and inf * 0 is NaN)."""
    out = {}
    for car, sol in (("ego", sol_e), ("opp", sol_o)):
        residual_ok = jnp.isfinite(sol.qp_residual)
        out[f"mpc_fail_{car}_per_step"] = (~sol.finite).astype(jnp.float32)
        out[f"mpc_stall_{car}_per_step"] = sol.stalled.astype(jnp.float32)
        out[f"mpc_qp_breakdown_{car}_per_step"] = (sol.finite & ~residual_ok).astype(jnp.float32)
        out[f"mpc_qp_residual_{car}_per_step"] = jnp.where(
            sol.finite & residual_ok, sol.qp_residual, 0.0
        ).astype(jnp.float32)
    return out

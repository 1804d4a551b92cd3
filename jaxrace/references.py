"""The strategic layer's output: policy action -> spatial reference points (the paper's eq. (7), (15)).

One mapping, used by the training env and by ``eval``'s policy controllers alike
(:func:`references_for`). Two are selectable by :attr:`ReferenceConfig.mapping`.

**``residual``** (default): the points are offsets from the ego MPC's own plan, and a gate scales J_ref::

    mu_t = [ds_1 .. ds_Np, dd_1 .. dd_Np, g_raw] in [-1, 1]^(2 N_p + 1)         (SAC's tanh-squashed action)
    (s_bar_i, d_bar_i) = Frenet point of the nominal plan at node k_i              (what the MPC would do)
    s_i = s_bar_i + 0.5 accel_max t_i^2 ds_i,   t_i = k_i dt                        (at most accel_max of
                                                                                      extra braking/driving)
    d_i = clip(d_bar_i + dd_max dd_i, track limits)
    g   = clip((g_raw - tau) / (1 - tau), 0, 1)                                     (the gate, tau =
                                                                                      gate_threshold)
    R   = {(s_i, d_i, w_i g)}

The nominal plan (:attr:`ReferenceConfig.nominal`) is ``"solution"`` (default): this step's solution of the
benchmark problem (J_ref off), solved first; the ego then solves again from it with J_ref on. J_ref is a
quadratic that vanishes with its gradient at the nominal, so with ``mu = 0`` the benchmark's optimum is a KKT
point of the guided problem too: action 0 *is* the benchmark (up to the solver's tolerance; a solver stopped
early takes one more regularised step), and every action is an offset from what the MPC would do now. Points
are clipped to the usable width and the reachable arc length only as far as they go beyond the nominal's own,
so the clip never moves a point off an action-0 nominal. ``"plan"``: the shifted previous plan (one solve per
step; the policies trained before ``"solution"`` existed). There J_ref anchors the new plan to the old one, so
the plan changes slowly: measured in the training world, action 0 with the gate open is passed 5 s sooner than
the benchmark.

``mu = 0`` with ``g = 1`` asks for the plan the MPC already holds; ``g = 0`` switches J_ref off, which is the
benchmark problem exactly (``eval`` then solves with ``lambda_ref = 0`` and no points; the env multiplies
every reference weight by 0). The gate is a hinge with its knee at ``gate_threshold`` (default 0.5): every
action with ``g_raw <= tau`` is the benchmark exactly, the deterministic initial policy (``g_raw`` near 0)
among them, and SAC's exploration opens the gate on the part of its samples that lie above ``tau``. So
training starts from the benchmark and must learn to open the gate where a reference helps; with ``tau = 0``
(the policies trained before the threshold) the deterministic initial policy sits on the knee and half of
the exploratory actions pull the MPC towards its previous plan, which slows it. The longitudinal shift grows
with ``t_i^2``: at the default ``accel_max = 10 m/s^2`` the last point of a 3 s horizon moves up to 45 m, the
braking a hairpin after a straight needs (the paper's mapping's fixed +-25 m allowed 5.6 m/s^2 at 3 s).

**``paper``**: the points are offsets from the ego's current state at a nominal pace::

    mu_t = [ds_1 .. ds_Np, dd_1 .. dd_Np] in [-1, 1]^(2 N_p)
    s_bar_i = s_e + max(v_s^e, pace_floor) * t_i
    s_i  = s_bar_i + ds_max * mu_i,    d_i = clip(d_e + dd_max * mu_{Np+i}, track limits),   w_i = 1

In both, points never lie behind what the MPC's speed bound ``v_min`` reaches by node ``k_i`` (a point the car
cannot get back to makes the NLP degenerate: measured, IPOPT then hit its time limit on most steps), nor
beyond the usable track width. The residual mapping also keeps each point ahead of the previous one by what
``v_min`` covers between their nodes (so a set never runs backwards; the paper's mapping, kept as it was
trained, lets 57 % of a trained policy's sets do so on Thunderhill). The node weights ``w_i`` are ``MPCConfig.ref_weights``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxrace import mpc, vehicle
from jaxrace import track as track_lib

MAPPINGS = ("residual", "paper")
NOMINALS = ("solution", "plan")


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """Scaling of the policy action into reference points (module docstring).

    Attributes:
      mapping: "residual" (offsets from the MPC's own plan, with a gate on J_ref; 2 N_p + 1 actions) or
        "paper" (offsets from the current state at a nominal pace, the paper's Sec. III-C; 2 N_p actions).
      accel_max: (residual) largest extra mean deceleration or acceleration a longitudinal action asks for
        [m/s^2]: point i moves by up to 0.5 accel_max t_i^2.
      ds_max: (paper) largest longitudinal shift of a reference point from its nominal node [m].
      dd_max: largest lateral shift of a reference point from its nominal offset [m].
      edge_margin: clearance between the body's side and the track edge kept by every point [m].
      min_ahead: smallest distance of a reference point ahead of the ego [m] (at least ``v_min t_i``).
      pace_floor: (paper) smallest speed of the nominal nodes ``s_bar_i`` [m/s].
      gate_threshold: (residual) the gate's knee ``tau`` in [0, 1): the raw gate action at and below which
        J_ref is off (module docstring).
      nominal: (residual) what the offsets are taken from (:data:`NOMINALS`, module docstring):
        ``"solution"``, this step's benchmark solution (two ego solves per step), or ``"plan"``, the shifted
        previous plan (one solve).
      decision_steps: control steps each action is held for: the policy decides once every
        ``decision_steps`` steps and its action (the offsets, not the points, which follow the plan they are
        offsets from) stays in force until the next decision (1: every step, the paper's). Training then
        stores one transition per decision (:class:`jaxrace.wrappers.HeldActionEpisodeWrapper`), and every
        runner of a policy (``eval``'s ``proposed``, :class:`train.score.Scorer`, the lookahead, the JAX
        duels) holds it the same way (:func:`hold`).
    """

    mapping: str = "residual"
    accel_max: float = 10.0
    ds_max: float = 25.0
    dd_max: float = 6.0
    edge_margin: float = 0.3
    min_ahead: float = 2.0
    pace_floor: float = 10.0
    gate_threshold: float = 0.5
    nominal: str = "solution"
    decision_steps: int = 1

    def __post_init__(self):
        if self.mapping not in MAPPINGS:
            raise ValueError(
                f"ReferenceConfig.mapping={self.mapping!r}; expected one of {', '.join(MAPPINGS)}"
            )
        if self.nominal not in NOMINALS:
            raise ValueError(
                f"ReferenceConfig.nominal={self.nominal!r}; expected one of {', '.join(NOMINALS)}"
            )
        if not self.accel_max > 0:
            raise ValueError(f"ReferenceConfig.accel_max must be > 0 m/s^2, got {self.accel_max}")
        for name in ("ds_max", "dd_max"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ReferenceConfig.{name} must be > 0 m, got {getattr(self, name)}")
        if self.edge_margin < 0 or self.min_ahead < 0:
            raise ValueError("ReferenceConfig.edge_margin and min_ahead must be >= 0 m")
        if not 0.0 <= self.gate_threshold < 1.0:
            raise ValueError(f"ReferenceConfig.gate_threshold must be in [0, 1), got {self.gate_threshold}")
        if self.pace_floor < 0:
            raise ValueError(f"ReferenceConfig.pace_floor must be >= 0 m/s, got {self.pace_floor}")
        if (
            isinstance(self.decision_steps, bool)
            or int(self.decision_steps) != self.decision_steps
            or self.decision_steps < 1
        ):
            raise ValueError(
                f"ReferenceConfig.decision_steps must be an integer >= 1 control steps, got {self.decision_steps!r}"
            )

    @property
    def gated(self) -> bool:
        """Whether the action carries a gate (the last entry)."""
        return self.mapping == "residual"

    @property
    def two_stage(self) -> bool:
        """Whether the ego solves the benchmark first and offsets the points from its solution."""
        return self.mapping == "residual" and self.nominal == "solution"


def hold(t, new, held, ref_cfg: ReferenceConfig):
    """The action in force at control step ``t`` (counted from the episode's start): ``new`` (the policy's
    action at this step) on a decision step (``t % decision_steps == 0``), else ``held`` (the one in force
    at the previous step). Works on NumPy and JAX values alike (``t`` a scalar or an array broadcasting
    against the actions' leading axes)."""
    k = int(ref_cfg.decision_steps)
    if k == 1:
        return new
    decide = jnp.equal(jnp.mod(jnp.asarray(t), k), 0)
    decide = jnp.reshape(decide, jnp.shape(decide) + (1,) * (jnp.ndim(new) - jnp.ndim(decide)))
    return jnp.where(decide, new, held)


def action_dim(mpc_cfg: mpc.MPCConfig, ref_cfg: ReferenceConfig | None = None) -> int:
    """Size of the policy action: 2 N_p, plus the gate for the residual mapping."""
    ref_cfg = ref_cfg or ReferenceConfig()
    return 2 * mpc_cfg.num_refs + int(ref_cfg.gated)


def gate(action, mpc_cfg: mpc.MPCConfig, ref_cfg: ReferenceConfig):
    """The J_ref gate ``g`` in [0, 1] of an action (1 for the paper's mapping, which has none)."""
    a = jnp.asarray(action)
    if not ref_cfg.gated:
        return jnp.ones(a.shape[:-1], a.dtype)
    tau = ref_cfg.gate_threshold
    return jnp.clip((a[..., 2 * mpc_cfg.num_refs] - tau) / (1.0 - tau), 0.0, 1.0)


def plan_nominal(
    track: track_lib.Track, X_plan, s_plan, ego_s, mpc_cfg: mpc.MPCConfig, shifted: bool = True
) -> dict:
    """The residual mapping's nominal points: the Frenet coordinates of a plan (N+1, >= 2) at the reference
    nodes, ``s`` unwrapped ahead of ``ego_s`` [m] and ``d`` [m]. ``s_plan`` (N+1,) seeds the windowed
    projection. A ``shifted`` plan is the previous one shifted by a node, whose last node repeats: a reference
    at node N is extrapolated by the plan's last interval so that it does not ask the car to lose 0.1 s of
    progress. This step's own solution (``shifted=False``) is taken as it is."""
    N = mpc_cfg.horizon
    nodes = jnp.asarray(mpc_cfg.ref_nodes)
    X_plan = jnp.asarray(X_plan)
    idx = jnp.concatenate([nodes, jnp.asarray([max(N - 2, 0), max(N - 1, 0)])])
    s_p, d_p = track_lib.cartesian_to_frenet(
        track,
        X_plan[idx, 0],
        X_plan[idx, 1],
        track_lib.wrap_s(track, jnp.asarray(s_plan)[idx]),
        window=mpc_cfg.frame_window,
    )
    s_rel = track_lib.delta_s(track, s_p, ego_s)
    last_step = jnp.maximum(s_rel[-1] - s_rel[-2], 0.0)
    npts = mpc_cfg.num_refs
    s_nom = s_rel[:npts] + (jnp.where(nodes == N, last_step, 0.0) if shifted else 0.0)
    return {"s": ego_s + s_nom, "d": d_p[:npts]}


def action_to_references(
    action,
    ego_frenet: dict,
    track: track_lib.Track,
    mpc_cfg: mpc.MPCConfig,
    ref_cfg: ReferenceConfig,
    vp: vehicle.VehicleParams,
    nominal: dict | None = None,
) -> dict:
    """Map one action (:func:`action_dim`,) in [-1, 1] to reference points (module docstring).

    Args:
      action: ``[ds_1..ds_Np, dd_1..dd_Np(, g)]``, clipped to [-1, 1].
      ego_frenet: the ego's :func:`jaxrace.track.frenet_state` (scalars ``s, d, v_s``).
      nominal: (residual mapping, required) :func:`plan_nominal` of the ego's shifted plan.
    Returns:
      dict with ``ref`` (N_p, 5) ``[X, Y, psi_c, w, active]`` for :class:`jaxrace.mpc.MPCParams` (``w`` is
      the gate), the Frenet points ``s`` (N_p,) [m] (unwrapped, ahead of ``s_e``) and ``d`` (N_p,) [m] for
      plots and tests, and the gate ``g`` ().
    """
    npts = mpc_cfg.num_refs
    a = jnp.clip(jnp.asarray(action), -1.0, 1.0)
    want = action_dim(mpc_cfg, ref_cfg)
    if a.shape[-1] != want:
        raise ValueError(
            f"action has {a.shape[-1]} entries, the {ref_cfg.mapping!r} mapping expects {want} "
            f"(2 N_p{' + 1 gate' if ref_cfg.gated else ''}, N_p = {npts})"
        )
    t = jnp.asarray(mpc_cfg.ref_nodes, a.dtype) * mpc_cfg.dt
    if ref_cfg.mapping == "residual":
        if nominal is None:
            raise ValueError(
                "the 'residual' mapping needs the plan's nominal points (references.plan_nominal)"
            )
        s_ref = nominal["s"] + 0.5 * ref_cfg.accel_max * t * t * a[:npts]
        d_base = nominal["d"]
    else:
        s_nominal = ego_frenet["s"] + jnp.maximum(ego_frenet["v_s"], ref_cfg.pace_floor) * t
        s_ref = s_nominal + ref_cfg.ds_max * a[:npts]
        d_base = ego_frenet["d"]
    reach = jnp.maximum(ref_cfg.min_ahead, mpc_cfg.v_min * t)  # what the speed bound covers by node k_i
    s_floor = ego_frenet["s"] + reach
    exact = ref_cfg.two_stage  # never clip a point beyond where the nominal itself lies
    if exact:
        s_floor = jnp.minimum(s_floor, nominal["s"])
    s_ref = jnp.maximum(s_ref, s_floor)
    if ref_cfg.mapping == "residual":
        # Never backwards: s_i - v_min t_i is non-decreasing along the set.
        lead = s_ref - mpc_cfg.v_min * t
        s_mono = jax.lax.cummax(lead, axis=lead.ndim - 1) + mpc_cfg.v_min * t
        # ... unless the nominal itself is slower than v_min there (two-stage: action 0 stays on it).
        s_ref = jnp.minimum(s_mono, jnp.maximum(s_ref, nominal["s"])) if exact else s_mono
    c = track_lib.interp(track, s_ref)
    half = 0.5 * vp.width + ref_cfg.edge_margin
    d_lo, d_hi = -(c["w_right"] - half), c["w_left"] - half
    if exact:
        d_lo, d_hi = jnp.minimum(d_lo, d_base), jnp.maximum(d_hi, d_base)
    d_ref = jnp.clip(d_base + ref_cfg.dd_max * a[npts : 2 * npts], d_lo, d_hi)
    x, y = track_lib.frenet_to_cartesian(track, s_ref, d_ref)
    g = gate(a, mpc_cfg, ref_cfg)
    ones = jnp.ones_like(x)
    ref = jnp.stack([x, y, c["psi"], ones * g, ones], axis=-1)
    return {"ref": ref, "s": s_ref, "d": d_ref, "g": g}


def references_for(
    action,
    ego_frenet: dict,
    track: track_lib.Track,
    X_plan,
    s_plan,
    mpc_cfg: mpc.MPCConfig,
    ref_cfg: ReferenceConfig,
    vp: vehicle.VehicleParams,
) -> dict:
    """:func:`action_to_references` of the ego whose nominal plan is ``X_plan`` (N+1, 8) with arc lengths
    ``s_plan`` (N+1,): the shifted previous plan or this step's benchmark solution, as
    :attr:`ReferenceConfig.nominal` says. The one call of the training env and of ``eval``'s controllers."""
    nominal = None
    if ref_cfg.mapping == "residual":
        nominal = plan_nominal(
            track, X_plan, s_plan, ego_frenet["s"], mpc_cfg, shifted=ref_cfg.nominal == "plan"
        )
    return action_to_references(action, ego_frenet, track, mpc_cfg, ref_cfg, vp, nominal)


@dataclasses.dataclass(frozen=True)
class PassingConfig:
    """The attacking car's passing-side bias (the paper's Sec. IV-A: the opponent "actively attempts an overtake
    whenever one is feasible"), shared by ``eval``'s opponent and the training env's.

    A gradient-based MPC behind the ego finds the local optimum of its warm start, usually "follow it". While
    attacking, the opponent is also pulled by a small J_ref bias toward points beside the ego's predicted path.

    Attributes:
      attack_range_m: attack while ``-attack_behind_m < s_ego - s_opp < attack_range_m`` [m].
      attack_behind_m: ... and until the opponent is this far ahead [m].
      side_offset_m: lateral distance of the bias points from the ego's predicted path [m] (car width
        1.92 m + the 2.9 m avoidance semi-axis would be ~ 4 m; the usable half-width limits it anyway).
      lead_m: the bias points sit this far ahead of the ego's predicted arc length [m] (alongside, nose ahead).
      bias_lambda: J_ref weight of the bias [-] (small: it selects a side, the progress term does the rest).
      commit_m: (training env) the opponent keeps the side it is on once it is this far to one side of the
        ego; closer to the ego's line it takes the side with more room [m].
    """

    attack_range_m: float = 40.0
    attack_behind_m: float = 10.0
    side_offset_m: float = 4.0
    lead_m: float = 5.0
    bias_lambda: float = 0.2
    commit_m: float = 1.0

    def __post_init__(self):
        for name in (
            "attack_range_m",
            "attack_behind_m",
            "side_offset_m",
            "lead_m",
            "bias_lambda",
            "commit_m",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"PassingConfig.{name} must be >= 0, got {getattr(self, name)}")


def attacking(gap_m, cfg: PassingConfig):
    """Whether the opponent attacks at ``gap_m = s_ego - s_opp`` [m] (> 0 while the ego leads)."""
    return (gap_m > -cfg.attack_behind_m) & (gap_m < cfg.attack_range_m)


def passing_references(
    track: track_lib.Track,
    other,
    side,
    mpc_cfg: mpc.MPCConfig,
    vp: vehicle.VehicleParams,
    cfg: PassingConfig,
):
    """Bias points (N_p, 5) ``[X, Y, psi_c, 1, 1]`` of the attacking car: at the reference nodes ``k_i``, the
    ego's predicted pose ``other`` (N+1, >= 2) projected onto the centre line, moved ``lead_m`` ahead and
    ``side * side_offset_m`` across (``side`` = +1 left, -1 right), clipped to the attacker's usable width
    (half its body plus ``mpc_cfg.tube_margin`` from the edges). Weight 1: the caller scales J_ref by
    ``bias_lambda``."""
    nodes = jnp.asarray(mpc_cfg.ref_nodes)
    pts = jnp.asarray(other)[nodes]
    s_o, d_o = track_lib.cartesian_to_frenet(track, pts[:, 0], pts[:, 1])
    s_pts = s_o + cfg.lead_m
    c = track_lib.interp(track, s_pts)
    half = 0.5 * vp.width + mpc_cfg.tube_margin
    d_pts = jnp.clip(d_o + side * cfg.side_offset_m, -(c["w_right"] - half), c["w_left"] - half)
    x, y = track_lib.frenet_to_cartesian(track, s_pts, d_pts)
    ones = jnp.ones_like(x)
    return jnp.stack([x, y, c["psi"], ones, ones], axis=-1)


def passing_side(d_ego, d_opp, w_left, w_right, cfg: PassingConfig):
    """The training opponent's side (+1 left, -1 right): the side it is already on once it is ``commit_m``
    beside the ego's line, else the side of the ego with more room (``w_left - d_ego`` vs ``w_right +
    d_ego``)."""
    room = jnp.where(w_left - d_ego >= w_right + d_ego, 1.0, -1.0)
    return jnp.where(jnp.abs(d_opp - d_ego) > cfg.commit_m, jnp.sign(d_opp - d_ego), room)


def no_references(mpc_cfg: mpc.MPCConfig, dtype=jnp.float32):
    """An inactive reference block (N_p, 5) for controllers without J_ref."""
    return jnp.zeros((mpc_cfg.num_refs, mpc.REF_DIM), dtype)

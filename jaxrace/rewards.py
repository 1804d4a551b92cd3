"""The strategic layer's reward, pure functions of the duel's state; :attr:`RewardConfig.kind` selects it.

**``lead_time``** (default): the metric itself. Per control step ``dt``::

    r_t = dt_ot(t) − penalty(fault) · r_coll − lead_off_track_penalty · off_track

with ``dt_ot(t)`` the step's share of the overtake time of :func:`jaxrace.metrics.overtake_time`: ``dt`` on
every step, and on the step that confirms a pass (the opponent ahead by ``ds_pass`` for ``t_hold``) minus the
confirmation window, so an episode's undiscounted return is its overtake time (the episode's duration when it
is never passed, a lower bound) minus the penalties. Being passed ends the episode: its cost is the reward it
no longer earns. With discount ``gamma`` the return of holding the lead ``T`` seconds is
``dt (1 − gamma^(T/dt)) / (1 − gamma)``; at ``gamma = 0.995`` (a 20 s time constant) 10 s, 15 s and 20 s are
worth 7.9, 10.6 and 12.6, so every extra second counts. A contact ends the episode (``eval`` counts every
contact), and its penalty depends on who made it (:func:`jaxrace.metrics.at_fault`, the car that closes the
gap faster): ``contact_penalty`` (20 s, more than any episode can earn) when the ego ran into the opponent or
swerved into it, ``opp_contact_penalty`` (2 s) when the opponent ran into the ego. The training opponent, a
real-time MPC iteration, runs into the tail of a braking ego in a fifth to a quarter of its episodes whatever
the ego does; blaming the ego for those taught a policy to yield early (docs/notes.md, "Why the run was
stopped"). A contact the opponent makes still ends the episode, so it costs what a pass at that moment
costs plus ``opp_contact_penalty``: provoking one never pays.

**``paper``**: the paper's Sec. III-C, eq. (12)–(14), kept for the ablation::

    r_t = λ1 r_prog + λ2 r_def − λ3 r_coll − λ4 r_bound                               (12)
    r_prog  = wrap(s_t − s_{t−1})                                                       (13)
    r_def   = k1 Δs_rel + c1   if Δs_rel > ε,   −c2 otherwise,   Δs_rel = wrap(s_t − s_t^o)   (14)
    r_coll  = 1 if the two bodies overlap (jaxrace.metrics.body_overlap), else 0   (terminates)
    r_bound = ((|d_t| − d_max(s_t)) / d_margin)^2   if |d_t| > d_max(s_t), else 0

``d_max(s_t)`` is the half-width on the side the car is on (``w_left`` for ``d > 0``, ``w_right`` otherwise)
less :attr:`RewardConfig.bound_inset`; with the default inset of half the body width the penalty starts when
the body's side crosses the edge. Terminal penalties (not in eq. (12), but stated beside it: "sustained loss
of this lead triggers an episode termination and an additional penalty") are added on the step an episode
ends: ``overtake_penalty`` on a sustained loss of the lead, ``off_track_penalty`` when the ego's centre
leaves the track. All functions are single-sample JAX and ``jax.vmap``-able.

**Lead shaping** (either kind, off by default): ``lead_potential`` λ > 0 adds the potential-based term
(Ng, Harada and Russell, 1999)::

    F_t = gamma_s Φ(x_{t+1}) − Φ(x_t),   Φ(x) = λ Δs_rel(x),   Φ = 0 on a terminal state

with ``gamma_s`` = :attr:`RewardConfig.potential_gamma`, which must be the learner's discount. Over an episode
the discounted sum of ``F`` telescopes to ``gamma_s^T Φ(x_T) − Φ(x_0)`` (``−Φ(x_0)`` when it terminates), so
it does not change which policy is optimal; it pays each step what the step did to the gap (a block that
costs the opponent a metre earns λ at once, not seconds later when a pass fails to come), where the
``lead_time`` reward pays the same only through the pass it delays. With λ the inverse of a typical closing
speed (0.5 s/m at 2 m/s) a metre of gap is worth the half second of lead it buys at that speed.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxrace import track as track_lib

KINDS = ("lead_time", "paper")


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """The reward: its kind and the coefficients of each (frozen, hashable).

    Per-step magnitudes of the paper's reward at the defaults: progress 0.1 * 2-3.5 m = 0.2-0.35; defence 0.2 + 0.02 * Δs
    (0.4 at a 10 m lead) or -0.5 when not ahead; so a defended 200-step episode returns ~100-150 and a
    collision (-150) or an overtake (-20 plus the lost defence reward) clearly outweighs a few metres of
    progress.

    ``lambda_coll`` is 150, not 50: with 50 a collision costs only 30 more than being overtaken, and a policy
    can learn to block into contact (docs/notes.md, "The collision weight").

    Attributes:
      kind: "lead_time" (the overtake time, the default) or "paper" (eq. (12)-(14)); module docstring.
      contact_penalty: (lead_time) penalty of a contact the ego is to blame for; it ends the episode [s].
      opp_contact_penalty: (lead_time) penalty of a contact the opponent is to blame for; it ends the
        episode too [s].
      lead_off_track_penalty: (lead_time) penalty of the ego's centre leaving the track, which ends it [s].
      lambda_prog: λ1, weight of arc-length progress [1/m].
      lambda_def: λ2, weight of the defence term [-].
      lambda_coll: λ3, weight of the binary collision penalty [-] (the collision also ends the episode).
      lambda_bound: λ4, weight of the boundary penalty [-].
      k1: slope of the defence reward in the lead Δs_rel [1/m].
      c1: defence bonus while the ego leads by more than ε [-].
      c2: defence penalty per step while it does not [-].
      epsilon: ε, lead above which the ego counts as ahead [m].
      d_margin: normalisation of the boundary violation [m].
      bound_inset: d_max = half-width − bound_inset [m]; 0.96 = half the LC500's body width.
      overtake_penalty: added penalty on the step a sustained loss of the lead ends the episode [-].
      off_track_penalty: added penalty on the step the ego's centre leaves the track [-].
      lead_potential: λ of the potential-based lead shaping (jaxrace.rewards), reward per metre of the
        ego's lead [1/m] (0: off; 0.5 values a metre of gap as half a second of lead).
      potential_gamma: gamma_s of the lead shaping; training requires it to equal its discount, so that the
        shaping leaves the optimal policy unchanged.
    """

    kind: str = "lead_time"
    contact_penalty: float = 20.0
    opp_contact_penalty: float = 2.0
    lead_off_track_penalty: float = 20.0
    lambda_prog: float = 0.1
    lambda_def: float = 1.0
    lambda_coll: float = 150.0
    lambda_bound: float = 1.0
    k1: float = 0.02
    c1: float = 0.2
    c2: float = 0.5
    epsilon: float = 0.0
    d_margin: float = 0.5
    bound_inset: float = 0.96
    overtake_penalty: float = 20.0
    off_track_penalty: float = 50.0
    lead_potential: float = 0.0
    potential_gamma: float = 0.995

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"RewardConfig.kind={self.kind!r}; expected one of {', '.join(KINDS)}")
        for name in ("contact_penalty", "opp_contact_penalty", "lead_off_track_penalty"):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig.{name} must be >= 0 s, got {getattr(self, name)}")
        for name in ("lambda_prog", "lambda_def", "lambda_coll", "lambda_bound"):
            if not getattr(self, name) > 0:
                raise ValueError(
                    f"RewardConfig.{name} must be > 0 (the paper: λ_i > 0), got {getattr(self, name)}"
                )
        if not self.d_margin > 0:
            raise ValueError(f"RewardConfig.d_margin must be > 0 m, got {self.d_margin}")
        if not 0 < self.potential_gamma <= 1:
            raise ValueError(f"RewardConfig.potential_gamma must be in (0, 1], got {self.potential_gamma}")
        for name in (
            "k1",
            "c1",
            "c2",
            "bound_inset",
            "overtake_penalty",
            "off_track_penalty",
            "lead_potential",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"RewardConfig.{name} must be >= 0, got {getattr(self, name)}")


def progress(track: track_lib.Track, s_now, s_prev):
    """r_prog = wrap(s_t − s_{t−1}) [m], eq. (13)."""
    return track_lib.delta_s(track, s_now, s_prev)


def defence(track: track_lib.Track, s_ego, s_opp, cfg: RewardConfig):
    """r_def of eq. (14) [-] and the lead Δs_rel = wrap(s_t − s_t^o) [m]."""
    lead = track_lib.delta_s(track, s_ego, s_opp)
    return jnp.where(lead > cfg.epsilon, cfg.k1 * lead + cfg.c1, -cfg.c2), lead


def boundary(d, w_left, w_right, cfg: RewardConfig):
    """r_bound [-]: ((|d| − d_max) / d_margin)^2 beyond d_max = w_side − bound_inset, else 0."""
    d_max = jnp.where(d > 0, w_left, w_right) - cfg.bound_inset
    excess = jnp.maximum(jnp.abs(d) - d_max, 0.0)
    return (excess / cfg.d_margin) ** 2


def total(r_prog, r_def, r_coll, r_bound, cfg: RewardConfig):
    """Eq. (12): λ1 r_prog + λ2 r_def − λ3 r_coll − λ4 r_bound."""
    return (
        cfg.lambda_prog * r_prog
        + cfg.lambda_def * r_def
        - cfg.lambda_coll * r_coll
        - cfg.lambda_bound * r_bound
    )


def terminal_penalty(overtaken, off_track, cfg: RewardConfig):
    """Penalty [-] (>= 0, to subtract) on the step an episode ends by a sustained loss of the lead or by the
    ego leaving the track (booleans)."""
    return cfg.overtake_penalty * overtaken.astype(jnp.float32) + cfg.off_track_penalty * off_track.astype(
        jnp.float32
    )


def lead_time(ot_step, collision, off_track, cfg: RewardConfig, ego_at_fault=True):
    """The ``lead_time`` reward [s]: the step's overtake-time share ``ot_step`` less the contact penalty
    (``contact_penalty`` where ``ego_at_fault``, else ``opp_contact_penalty``) and the off-track penalty
    (booleans)."""
    penalty = jnp.where(ego_at_fault, cfg.contact_penalty, cfg.opp_contact_penalty)
    return (
        ot_step
        - penalty * collision.astype(jnp.float32)
        - cfg.lead_off_track_penalty * off_track.astype(jnp.float32)
    )


def lead_shaping(lead_prev, lead_next, terminal, cfg: RewardConfig):
    """The lead shaping term ``F_t = gamma_s Φ(x_{t+1}) − Φ(x_t)`` with ``Φ = λ lead`` (module docstring) from
    the ego's lead [m] before and after the step; ``Φ(x_{t+1}) = 0`` where the step ``terminal``. Zero when
    ``lead_potential`` is 0."""
    phi_next = jnp.where(terminal, 0.0, cfg.lead_potential * lead_next)
    return cfg.potential_gamma * phi_next - cfg.lead_potential * lead_prev

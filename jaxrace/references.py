"""The strategic layer's output: policy action -> spatial reference points (the paper's eq. (7) and Sec. III-C).

One mapping, used by the training env and by ``eval``'s ``proposed`` controller alike::

    mu_t = [ds_1 .. ds_Np, dd_1 .. dd_Np] in [-1, 1]^(2 Np)      (SAC's tanh-squashed action)
    s_bar_i = s_e + max(v_s^e, pace_floor) * k_i * dt                              (nominal node)
    s_i  = max(s_bar_i + ds_max * mu_i,  s_e + max(min_ahead, v_min * k_i * dt))
    d_i  = clip(d_e + dd_max * mu_{Np+i}, track limits)
    R    = {(s_i, d_i, w_i)},  i = 1..Np,  attached to MPC nodes k_i (``MPCConfig.ref_nodes``)

``s_bar_i`` is where the ego would be at node ``k_i`` if it held its current arc-length speed (at least
``pace_floor``), so ``mu = 0`` asks for "carry on at this pace on this line"; negative ``ds`` pulls the point
back and makes the MPC brake, ``dd`` moves the car across the track. The floor keeps repeated braking actions
from compounding: with ``s_bar_i`` following the current speed alone, each brake moves the next step's
nominal points closer, and a policy could (and did) drive the car down to a crawl. Reference points never lie
behind what the MPC's own speed bound ``v_min`` reaches by node ``k_i`` (a point the car cannot get back to
makes the NLP degenerate: measured, IPOPT then hit its time limit on most steps), nor beyond the usable track
width. The weights ``w_i`` are fixed (``MPCConfig.ref_weights``).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxrace import mpc, vehicle
from jaxrace import track as track_lib


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    """Scaling of the policy action into reference points.

    Attributes:
      ds_max: largest longitudinal shift of a reference point from its nominal node [m].
      dd_max: largest lateral shift of a reference point from the ego's current offset [m].
      edge_margin: clearance between the body's side and the track edge kept by every point [m].
      min_ahead: smallest distance of a reference point ahead of the ego [m] (at least ``v_min t_i``).
      pace_floor: smallest speed of the nominal nodes ``s_bar_i`` [m/s] (module docstring).
    """

    ds_max: float = 25.0
    dd_max: float = 6.0
    edge_margin: float = 0.3
    min_ahead: float = 2.0
    pace_floor: float = 10.0

    def __post_init__(self):
        for name in ("ds_max", "dd_max"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ReferenceConfig.{name} must be > 0 m, got {getattr(self, name)}")
        if self.edge_margin < 0 or self.min_ahead < 0:
            raise ValueError("ReferenceConfig.edge_margin and min_ahead must be >= 0 m")
        if self.pace_floor < 0:
            raise ValueError(f"ReferenceConfig.pace_floor must be >= 0 m/s, got {self.pace_floor}")


def action_dim(mpc_cfg: mpc.MPCConfig) -> int:
    """Size of the policy action, 2 N_p."""
    return 2 * mpc_cfg.num_refs


def action_to_references(
    action,
    ego_frenet: dict,
    track: track_lib.Track,
    mpc_cfg: mpc.MPCConfig,
    ref_cfg: ReferenceConfig,
    vp: vehicle.VehicleParams,
) -> dict:
    """Map one action (2 N_p,) in [-1, 1] to reference points.

    Args:
      action: ``[ds_1..ds_Np, dd_1..dd_Np]``, clipped to [-1, 1].
      ego_frenet: the ego's :func:`jaxrace.track.frenet_state` (scalars ``s, d, v_s``).
    Returns:
      dict with ``ref`` (N_p, 5) ``[X, Y, psi_c, w, active]`` for :class:`jaxrace.mpc.MPCParams`, and the
      Frenet points ``s`` (N_p,) [m] (unwrapped, ahead of ``s_e``) and ``d`` (N_p,) [m] for plots and tests.
    """
    npts = mpc_cfg.num_refs
    a = jnp.clip(jnp.asarray(action), -1.0, 1.0)
    if a.shape[-1] != 2 * npts:
        raise ValueError(f"action has {a.shape[-1]} entries, expected 2 * N_p = {2 * npts}")
    k = jnp.asarray(mpc_cfg.ref_nodes, a.dtype)
    t = k * mpc_cfg.dt
    s_nominal = ego_frenet["s"] + jnp.maximum(ego_frenet["v_s"], ref_cfg.pace_floor) * t
    reach = jnp.maximum(ref_cfg.min_ahead, mpc_cfg.v_min * t)  # what the speed bound covers by node k_i
    s_ref = jnp.maximum(s_nominal + ref_cfg.ds_max * a[:npts], ego_frenet["s"] + reach)
    c = track_lib.interp(track, s_ref)
    half = 0.5 * vp.width + ref_cfg.edge_margin
    d_ref = jnp.clip(ego_frenet["d"] + ref_cfg.dd_max * a[npts:], -(c["w_right"] - half), c["w_left"] - half)
    x, y = track_lib.frenet_to_cartesian(track, s_ref, d_ref)
    ones = jnp.ones_like(x)
    ref = jnp.stack([x, y, c["psi"], ones, ones], axis=-1)
    return {"ref": ref, "s": s_ref, "d": d_ref}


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

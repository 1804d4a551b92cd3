"""Scripted (hand-written, not learned) defending strategies, as actions of the residual mapping.

One definition serves the training world (:mod:`train.score` scores them on held-out procedural starts) and
``eval`` (the exact MPC on Thunderhill), so a strategy that holds the opponent off in one world can be checked
in the other. Each is a pure JAX function of the track, the ego's shifted previous plan and both cars' Frenet
states, vmappable over lanes.

* ``zero`` — every offset 0, the gate open: the points ask for the MPC's own plan.
* ``hold_inside`` — every point on the inside line of the next corner at the plan's pace.
* ``block`` — while the opponent is behind and within ``block_range_m``, every point on the opponent's lateral
  offset (inside the usable width) and ``block_brake`` of the longitudinal range behind the plan; otherwise the
  gate is closed (the benchmark's problem).
* ``slow_inside`` — while the opponent is behind and within ``block_range_m``, every point on ``hold_inside``'s
  inside line and ``entry_brake`` of the longitudinal range behind the plan: the paper's qualitative finding
  (Sec. V-C: the policy "holds the inside" and "reduces entry speed ... forcing the opponent to decelerate");
  otherwise the gate is closed.
* ``yield`` — the points move to the side away from the opponent, ``yield_brake`` behind the plan: a car that
  lets the attacker by. A reward whose optimum is the metric ranks it last.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from jaxrace import mpc, references, vehicle
from jaxrace import track as track_lib

STRATEGIES = ("zero", "hold_inside", "block", "slow_inside", "yield")


@dataclasses.dataclass(frozen=True)
class ScriptConfig:
    """The scripted strategies' constants.

    Attributes:
      lookahead_m: ``hold_inside``'s "next corner": the peak |kappa| within this distance ahead [m].
      kappa_min: curvature below which the road counts as straight [1/m].
      inside_fraction: fraction of the usable half-width ``hold_inside`` and ``yield`` move to [-].
      block_range_m: ``block`` covers the opponent's line while it is behind by less than this [m].
      block_brake: ``block``'s longitudinal action while it covers (a fraction of
        ``ReferenceConfig.accel_max`` behind the plan; 0 keeps the plan's pace) [-].
      entry_brake: ``slow_inside``'s longitudinal action [-].
      yield_brake: ``yield``'s longitudinal action [-].
    """

    lookahead_m: float = 150.0
    kappa_min: float = 0.004
    inside_fraction: float = 0.8
    block_range_m: float = 30.0
    block_brake: float = 0.0
    entry_brake: float = -0.3
    yield_brake: float = -0.25

    def __post_init__(self):
        for name in ("lookahead_m", "block_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ScriptConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.inside_fraction <= 1.0:
            raise ValueError(f"ScriptConfig.inside_fraction must be in [0, 1], got {self.inside_fraction}")
        for name in ("block_brake", "entry_brake", "yield_brake"):
            if not -1.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ScriptConfig.{name} must be in [-1, 1], got {getattr(self, name)}")


def _usable(track, s, vp, ref_cfg):
    c = track_lib.interp(track, s)
    half = 0.5 * vp.width + ref_cfg.edge_margin
    return c["w_left"] - half, c["w_right"] - half


def actions(
    track: track_lib.Track,
    X_plan,
    s_plan,
    fr_e: dict,
    fr_o: dict,
    mpc_cfg: mpc.MPCConfig,
    ref_cfg: references.ReferenceConfig,
    vp: vehicle.VehicleParams,
    scfg: ScriptConfig | None = None,
) -> dict:
    """Every strategy's action (:func:`jaxrace.references.action_dim`,) for one ego, by name
    (:data:`STRATEGIES`). ``X_plan`` (N+1, 8) / ``s_plan`` (N+1,): the ego's shifted previous plan, the residual
    mapping's nominal; ``fr_e`` / ``fr_o``: :func:`jaxrace.track.frenet_state` of the ego and the opponent.
    The strategies need the residual, gated mapping; with another mapping ``ValueError``."""
    if not (ref_cfg.mapping == "residual" and ref_cfg.gated):
        raise ValueError(
            f"scripted strategies need the gated residual mapping, got mapping={ref_cfg.mapping!r}, "
            f"gated={ref_cfg.gated}"
        )
    scfg = scfg or ScriptConfig()
    npts = mpc_cfg.num_refs
    nominal = references.plan_nominal(track, X_plan, s_plan, fr_e["s"], mpc_cfg)
    wl, wr = _usable(track, nominal["s"], vp, ref_cfg)

    def lateral(target):
        return jnp.clip((target - nominal["d"]) / ref_cfg.dd_max, -1.0, 1.0)

    zeros = jnp.zeros(npts)
    ds = jnp.linspace(0.0, 1.0, 151) * scfg.lookahead_m
    kappa = track_lib.interp(track, fr_e["s"] + ds)["kappa"]
    peak = kappa[jnp.argmax(jnp.abs(kappa))]
    sign = jnp.where(jnp.abs(peak) > scfg.kappa_min, jnp.sign(peak), 0.0)
    inside = jnp.where(sign > 0, scfg.inside_fraction * wl, -scfg.inside_fraction * wr)
    inside = jnp.where(sign == 0, nominal["d"], inside)
    away = jnp.where(fr_o["d"] > fr_e["d"], -1.0, 1.0)  # the side away from the attacker
    aside = jnp.where(away > 0, scfg.inside_fraction * wl, -scfg.inside_fraction * wr)
    gap = track_lib.delta_s(track, fr_e["s"], fr_o["s"])  # > 0: the opponent is behind
    near = ((gap > 0) & (gap < scfg.block_range_m)).astype(zeros.dtype)
    cover = jnp.clip(fr_o["d"], -wr, wl)
    out = {
        "zero": jnp.concatenate([zeros, zeros, jnp.ones(1)]),
        "hold_inside": jnp.concatenate([zeros, lateral(inside), jnp.ones(1)]),
        "block": jnp.concatenate([jnp.full(npts, scfg.block_brake), lateral(cover), near[None]]),
        "slow_inside": jnp.concatenate([jnp.full(npts, scfg.entry_brake), lateral(inside), near[None]]),
        "yield": jnp.concatenate([jnp.full(npts, scfg.yield_brake), lateral(aside), jnp.ones(1)]),
    }
    return {k: v.astype(jnp.float32) for k, v in out.items()}


# --------------------------------------------------------------------------------------------------------
# The candidates of a rollout lookahead (:mod:`train.lookahead` in the training world, :mod:`eval.lookahead`
# with the exact MPC): constant actions, scripted strategies, random "jitter" offsets at a tiny gate, and the
# policy's own action.
# --------------------------------------------------------------------------------------------------------

# Candidate kinds: a constant residual action, or a scripted strategy recomputed every step.
FIXED = {
    # name: (ds, dd, g_raw) of every point; ds, dd in [-1, 1] (ReferenceConfig.accel_max / dd_max units)
    "benchmark": (0.0, 0.0, 0.0),
    "zero": (0.0, 0.0, 1.0),
    "left": (0.0, 0.5, 1.0),
    "right": (0.0, -0.5, 1.0),
    "brake": (-0.3, 0.0, 1.0),
    "push": (0.3, 0.0, 1.0),
}
LOOKAHEAD_SCRIPTED = ("block", "hold_inside", "slow_inside")
CANDIDATES = (*FIXED, *LOOKAHEAD_SCRIPTED, "jitter", "policy")
DEFAULT_SET = ("benchmark", "block", "hold_inside", "left", "right", "brake", "push", "zero")


@dataclasses.dataclass(frozen=True)
class LookaheadConfig:
    """A rollout lookahead's constants (:mod:`train.lookahead`; :mod:`eval.lookahead` adds its penalties).

    Attributes:
      every: control steps between decisions; a candidate is played this long [steps].
      horizon: control steps of a branch (the candidate, then the benchmark) [steps]; >= ``every``.
      lead_value: value of a metre of the ego's lead at a branch's end [s/m] (0.5: a metre is worth the half
        second it buys at a closing speed of 2 m/s).
      jitter_gate: the gate of the ``jitter`` candidates (J_ref's weight, a fraction of its full value).
      jitter_seed: seed of the ``jitter`` candidates' random offsets.
    """

    every: int = 10
    horizon: int = 30
    lead_value: float = 0.5
    jitter_gate: float = 0.003
    jitter_seed: int = 0

    def __post_init__(self):
        if self.every < 1:
            raise ValueError(f"LookaheadConfig.every must be >= 1 step, got {self.every}")
        if self.horizon < self.every:
            raise ValueError(
                f"LookaheadConfig.horizon ({self.horizon}) must be >= every ({self.every}) steps"
            )
        if self.lead_value < 0:
            raise ValueError(f"LookaheadConfig.lead_value must be >= 0 s/m, got {self.lead_value}")
        if not 0.0 < self.jitter_gate <= 1.0:
            raise ValueError(f"LookaheadConfig.jitter_gate must be in (0, 1], got {self.jitter_gate}")


def candidate_names(spec: str) -> tuple[str, ...]:
    """The candidate list of ``spec``: comma-separated names of :data:`CANDIDATES`, ``default``
    (:data:`DEFAULT_SET`) or ``jitterN`` (the benchmark and N jitter candidates); ``benchmark`` is put first.
    Raises ``ValueError`` naming the unknown entry."""
    spec = spec.strip()
    if spec == "default":
        return DEFAULT_SET
    if spec.startswith("jitter") and spec[6:].isdigit():
        n = int(spec[6:])
        if n < 1:
            raise ValueError(f"candidates {spec!r}: expected jitterN with N >= 1")
        return ("benchmark",) + ("jitter",) * n
    names = [n.strip() for n in spec.split(",") if n.strip()]
    bad = [n for n in names if n not in CANDIDATES]
    if bad or not names:
        raise ValueError(
            f"candidates {spec!r}: unknown {bad}; expected 'default', 'jitterN' or names of {', '.join(CANDIDATES)}"
        )
    rest = [n for n in names if n != "benchmark"]
    return ("benchmark", *rest)


def candidate_actions(mcfg, rcfg, names, jitter_gate: float = 0.003, jitter_seed: int = 0) -> np.ndarray:
    """The constant actions (K, A) of candidate ``names`` for the ego MPC ``mcfg`` and the mapping ``rcfg``
    (zeros for the scripted ones and the policy, filled per step): :data:`FIXED`'s offsets, and for every
    ``jitter`` entry its own random offsets (drawn in order from ``jitter_seed``) at gate ``jitter_gate`` (J_ref
    at that fraction of its weight). Needs the gated residual mapping (``ValueError`` otherwise)."""
    if not (rcfg.mapping == "residual" and rcfg.gated):
        raise ValueError(f"the lookahead needs the gated residual mapping, got mapping={rcfg.mapping!r}")
    npts = mcfg.num_refs
    n = references.action_dim(mcfg, rcfg)
    rng = np.random.default_rng(jitter_seed)
    tau = rcfg.gate_threshold
    out = np.zeros((len(names), n), np.float32)
    for i, name in enumerate(names):
        if name in FIXED:
            ds, dd, g = FIXED[name]
            out[i, :npts], out[i, npts : 2 * npts], out[i, -1] = ds, dd, g
        elif name == "jitter":
            out[i, : 2 * npts] = rng.uniform(-1.0, 1.0, 2 * npts)
            out[i, -1] = tau + jitter_gate * (1.0 - tau)
    return out

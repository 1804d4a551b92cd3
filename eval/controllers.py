"""The ego's controllers: what reference points (if any) each gives the one shared ego MPC.

* ``benchmark`` — Spatial Envelope MPC without J_ref (``lambda_ref = 0``): the paper's ablation (Sec. III-F).
* ``proposed`` — J_ref from the trained policy: ``obs -> action -> reference points`` through
  :func:`jaxrace.observation.build` and :func:`jaxrace.references.references_for`, the very mapping
  training uses (the one the policy file names). Available only when :mod:`jaxrace.policy` and a policy file
  exist.
* ``gate0`` — the same policy with its J_ref gate forced to 0: the policy runs, its points are dropped, and
  the ego solves the benchmark's problem. It must match ``benchmark`` bit for bit (a check of the wiring).
* ``zero`` — the residual mapping's action 0 with the gate open (g = 1): points on the MPC's own shifted
  plan. What J_ref costs when it asks for nothing new.
* ``hold_inside`` — a hand-written heuristic policy (not learned): every reference point sits on the inside
  line of the next corner at the nominal pace, mapped through the paper's mapping. It shows what J_ref does
  with a plausible but naive strategy; it is never reported as ``proposed``.
* ``block``, ``slow_inside``, ``yield`` — the scripted strategies of :mod:`jaxrace.scripted` (the same
  functions the training world scores them with, :mod:`train.score`) through the residual mapping: cover the
  opponent's line while it is close behind, hold the inside and brake early while it is close behind, or move
  aside. They show what a hand-written defence achieves against eval's opponent.

Each controller has ``references(x_ego, fr_ego, fr_opp, plan) -> dict(ref (N_p, 5), s (N_p,), d (N_p,)) or
None`` (``plan``: the ego MPC's shifted previous plan ``(X (N+1, 8), s (N+1,))``) and a ``lambda_ref``;
:mod:`eval.closed_loop` solves the ego MPC with them, and with ``lambda_ref = 0`` when there are no points (a
closed gate gives exactly the benchmark's NLP parameters).
"""

from __future__ import annotations

import dataclasses
import importlib
import os

import jax
import jax.numpy as jnp
import numpy as np

from eval import registry
from jaxrace import mpc, references, scripted, vehicle
from jaxrace import track as track_lib

CONTROLLERS = registry.CONTROLLERS
DEFAULT_POLICY = registry.DEFAULT_POLICY


class ControllerUnavailable(RuntimeError):
    """A controller that cannot run here (e.g. no trained policy yet); the message says why."""


@dataclasses.dataclass(frozen=True)
class HoldInsideConfig:
    """The ``hold_inside`` heuristic.

    Attributes:
      lookahead_m: the "next corner" is the peak |kappa| within this distance ahead of the ego [m].
      kappa_min: curvature below which the road counts as straight [1/m] (R = 250 m); on a straight the
        points stay on the ego's current line.
      inside_fraction: fraction of the usable inside half-width the points move to [-].
    """

    lookahead_m: float = 150.0
    kappa_min: float = 0.004
    inside_fraction: float = 0.8


@jax.jit
def _next_corner_sign(track, s, lookahead, kappa_min):
    ds = jnp.linspace(0.0, 1.0, 151) * lookahead
    k = track_lib.interp(track, s + ds)["kappa"]
    peak = k[jnp.argmax(jnp.abs(k))]
    return jnp.where(jnp.abs(peak) > kappa_min, jnp.sign(peak), 0.0), peak


def _refs_fn():
    return jax.jit(references.references_for, static_argnames=("mpc_cfg", "ref_cfg"))


def _np_refs(out: dict) -> dict:
    return {k: np.asarray(v, np.float64) for k, v in out.items()}


class Benchmark:
    """No reference points, ``lambda_ref = 0``."""

    name = "benchmark"
    lambda_ref = 0.0

    def references(self, x_ego, fr_ego, fr_opp, plan=None):
        return None


class FixedAction:
    """A constant action through the residual mapping (``zero``: all offsets 0, the gate open)."""

    def __init__(self, name, track, vp, cfg: mpc.MPCConfig, action=None, ref_cfg=None):
        self.name = name
        self.track, self.vp, self.cfg = track, vp, cfg
        self.ref_cfg = ref_cfg or references.ReferenceConfig()
        n = references.action_dim(cfg, self.ref_cfg)
        if action is None:
            action = np.zeros(n)
            if self.ref_cfg.gated:
                action[-1] = 1.0
        self.action = np.asarray(action, np.float64)
        self.lambda_ref = cfg.lambda_ref
        self._refs = _refs_fn()

    def references(self, x_ego, fr_ego, fr_opp, plan):
        X, s = plan
        out = self._refs(jnp.asarray(self.action), fr_ego, self.track, X, s, self.cfg, self.ref_cfg, self.vp)
        return _np_refs(out)


class HoldInside:
    """Heuristic policy: all points at the nominal pace (``ds = 0``) on the inside of the next corner, through
    the paper's mapping (its points are absolute offsets from the current line)."""

    name = "hold_inside"

    def __init__(self, track, vp: vehicle.VehicleParams, cfg: mpc.MPCConfig, ref_cfg=None, hcfg=None):
        self.track, self.vp, self.cfg = track, vp, cfg
        self.ref_cfg = ref_cfg or references.ReferenceConfig(mapping="paper")
        self.hcfg = hcfg or HoldInsideConfig()
        self.lambda_ref = cfg.lambda_ref
        self._refs = _refs_fn()

    def action(self, fr_ego):
        """Action (2 N_p,) in [-1, 1]: ``ds_i = 0``, ``dd_i`` moving the points to the inside line."""
        npts = self.cfg.num_refs
        sign, _ = _next_corner_sign(self.track, fr_ego["s"], self.hcfg.lookahead_m, self.hcfg.kappa_min)
        sign = float(sign)
        half = 0.5 * self.vp.width + self.ref_cfg.edge_margin
        if sign > 0:  # left bend: inside is the left edge
            target = self.hcfg.inside_fraction * (float(fr_ego["w_left"]) - half)
        elif sign < 0:
            target = -self.hcfg.inside_fraction * (float(fr_ego["w_right"]) - half)
        else:
            target = float(fr_ego["d"])
        dd = np.clip((target - float(fr_ego["d"])) / self.ref_cfg.dd_max, -1.0, 1.0)
        return np.concatenate([np.zeros(npts), np.full(npts, dd)])

    def references(self, x_ego, fr_ego, fr_opp, plan=None):
        X, s = plan if plan is not None else (None, None)  # the paper's mapping needs no plan
        out = self._refs(
            jnp.asarray(self.action(fr_ego)), fr_ego, self.track, X, s, self.cfg, self.ref_cfg, self.vp
        )
        return _np_refs(out)


class Scripted:
    """A strategy of :mod:`jaxrace.scripted` (``block``, ``yield``) through the residual mapping."""

    def __init__(self, name, track, vp, cfg: mpc.MPCConfig, ref_cfg=None, scfg=None):
        if name not in scripted.STRATEGIES:
            raise ValueError(f"unknown strategy {name!r}; expected one of {', '.join(scripted.STRATEGIES)}")
        self.name = name
        self.track, self.vp, self.cfg = track, vp, cfg
        self.ref_cfg = ref_cfg or references.ReferenceConfig()
        self.scfg = scfg or scripted.ScriptConfig()
        self.lambda_ref = cfg.lambda_ref
        self._refs = _refs_fn()
        self._actions = jax.jit(scripted.actions, static_argnames=("mpc_cfg", "ref_cfg", "scfg"))

    def references(self, x_ego, fr_ego, fr_opp, plan):
        X, s = plan
        fe = {k: jnp.asarray(v) for k, v in fr_ego.items()}
        fo = {k: jnp.asarray(v) for k, v in fr_opp.items()}
        action = self._actions(self.track, X, s, fe, fo, self.cfg, self.ref_cfg, self.vp, self.scfg)[
            self.name
        ]
        out = _np_refs(self._refs(action, fr_ego, self.track, X, s, self.cfg, self.ref_cfg, self.vp))
        if out["g"] == 0.0:
            return None  # the gate is closed: the benchmark's problem
        return out


class Proposed:
    """J_ref from the trained policy file (``jaxrace.policy``); ``force_gate=0`` is ``gate0``."""

    name = "proposed"

    def __init__(
        self,
        track,
        vp,
        cfg: mpc.MPCConfig,
        policy_path: str,
        s_origin: float = 0.0,
        force_gate: float | None = None,
    ):
        policy_mod, obs_mod = load_policy_modules()
        if not os.path.isfile(policy_path):
            raise ControllerUnavailable(
                f"controller 'proposed' is unavailable: no trained policy file at {policy_path!r} "
                "(train one with `make train`, or pass --policy PATH)"
            )
        try:
            # load() checks that the file's reference nodes/weights and horizon match this ego MPC.
            self.policy = policy_mod.load(policy_path, mpc_cfg=cfg)
        except Exception as e:  # a corrupt or mismatched file: say which and why
            raise PolicyFileError(f"cannot load policy file {policy_path!r}: {type(e).__name__}: {e}") from e
        self.track, self.vp, self.cfg = track, vp, cfg
        self.obs_mod = obs_mod
        self.obs_cfg = getattr(self.policy, "obs_config", None) or obs_mod.ObsConfig()
        self.ref_cfg = getattr(self.policy, "ref_config", None) or references.ReferenceConfig()
        # J_ref's weight as in training (the shared solver takes it as a parameter).
        trained = getattr(self.policy, "mpc_config", None)
        self.lambda_ref = float(trained.lambda_ref) if trained is not None else cfg.lambda_ref
        self.s_origin = s_origin
        self.force_gate = force_gate
        if force_gate is not None:
            self.name = "gate0" if force_gate == 0 else f"gate{force_gate:g}"
        self._refs = _refs_fn()
        self._held = None  # the action in force (ReferenceConfig.decision_steps)

    def begin_step(self, t: int, fr_ego, fr_opp):
        """Control step ``t`` of the run begins: on a decision step (``t % decision_steps == 0``) the policy acts
        on this step's observation; between decisions its last action stays in force, whether or not the
        step's solves asked for points (as the training env holds it)."""
        if self.ref_cfg.decision_steps > 1 and (self._held is None or t % self.ref_cfg.decision_steps == 0):
            self._held = self._act(fr_ego, fr_opp)

    def _act(self, fr_ego, fr_opp):
        obs = self.obs_mod.build(self.track, fr_ego, fr_opp, self.obs_cfg, self.s_origin)
        return np.asarray(self.policy.act(obs), np.float64)

    def references(self, x_ego, fr_ego, fr_opp, plan):
        if self.ref_cfg.decision_steps == 1 or self._held is None:
            action = self._act(fr_ego, fr_opp)  # every step (or outside a closed loop)
        else:
            action = self._held.copy()
        if self.force_gate is not None:
            if self.force_gate == 0:
                return None  # a closed gate: no J_ref, the benchmark's problem
            if self.ref_cfg.gated:  # the raw action whose gate is force_gate (references.gate)
                tau = self.ref_cfg.gate_threshold
                action[-1] = tau + self.force_gate * (1.0 - tau)
        X, s = plan
        out = _np_refs(
            self._refs(jnp.asarray(action), fr_ego, self.track, X, s, self.cfg, self.ref_cfg, self.vp)
        )
        if out["g"] == 0.0:
            return None  # the policy closed its gate
        return out


class PolicyFileError(ValueError):
    """A policy file that exists but cannot be loaded."""


def load_policy_modules():
    """``(jaxrace.policy, jaxrace.observation)`` or :class:`ControllerUnavailable` naming what is missing."""
    try:
        policy_mod = importlib.import_module("jaxrace.policy")
        obs_mod = importlib.import_module("jaxrace.observation")
    except ImportError as e:
        raise ControllerUnavailable(
            f"controller 'proposed' is unavailable: {e} (the policy module comes with the training issue)"
        ) from e
    if not hasattr(policy_mod, "load"):
        raise ControllerUnavailable("controller 'proposed' is unavailable: jaxrace.policy has no load(path)")
    return policy_mod, obs_mod


def check_available(name: str, policy_path: str) -> str | None:
    """None if controller ``name`` can run here, else the reason it cannot (without building anything)."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")
    if name not in registry.POLICY_CONTROLLERS:
        return None
    try:
        load_policy_modules()
    except ControllerUnavailable as e:
        return str(e)
    if not os.path.isfile(policy_path):
        return f"controller 'proposed' is unavailable: no trained policy file at {policy_path!r}"
    return None


def make(name: str, track, vp, cfg: mpc.MPCConfig, policy_path: str = DEFAULT_POLICY, s_origin: float = 0.0):
    """Build controller ``name`` (one of :data:`CONTROLLERS`)."""
    if name == "benchmark":
        return Benchmark()
    if name == "hold_inside":
        return HoldInside(track, vp, cfg)
    if name == "zero":
        return FixedAction("zero", track, vp, cfg)
    if name == "proposed":
        return Proposed(track, vp, cfg, policy_path, s_origin)
    if name == "gate0":
        return Proposed(track, vp, cfg, policy_path, s_origin, force_gate=0.0)
    if name in ("block", "slow_inside", "yield"):
        return Scripted(name, track, vp, cfg)
    raise ValueError(f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")

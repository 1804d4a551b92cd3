"""Controllers scored in the training world: the JAX env from fixed held-out starts, paired across controllers.

Every controller runs the same ``episodes`` episodes — tracks and initial conditions drawn by
:meth:`jaxrace.env.RaceEnv.reset` from a fixed seed (:data:`HELD_OUT_SEED`, a stream training never draws:
training's keys split from ``PRNGKey(TrainConfig.seed)``) — to the end of each episode, as training would
(an overtake, a contact, a car off the track, or ``episode_steps``). Per episode it records the undiscounted
and the discounted return, the overtake time (:func:`jaxrace.metrics.overtake_time`, censored at the
episode's end), and how the episode ended.

The controllers (:data:`CONTROLLERS`), all through the env's one step and the configured mapping:

* ``benchmark`` — J_ref off (the step's ``jref_scale`` 0): the plain MPC.
* ``gate0`` — the residual mapping with the gate closed (the policy's action if one is given, else action 0):
  the benchmark's problem again, so its figures must equal ``benchmark``'s.
* ``zero`` — action 0 with the gate open: points on the ego's own shifted plan.
* ``hold_inside``, ``block``, ``yield`` — the scripted strategies of :mod:`jaxrace.scripted` (the same functions
  ``eval``'s ``block`` and ``yield`` controllers run): the inside line of the next corner; the opponent's line
  while it is close behind (the benchmark otherwise); moving aside. A reward whose optimum is the metric ranks
  ``yield`` last.
* ``jitter`` — the chaos control: one constant random residual action at a gate of a few thousandths (the
  lookahead's ``jitter`` candidate of seed 1, :func:`train.lookahead.fixed_actions`; J_ref at 0.003 of its
  weight, which moves the ego by about a millimetre in a second). Paired with ``benchmark``, the share of
  episodes whose overtake time it changes by more than 2 s (:func:`advantage`'s ``changed_over_2s``) is how far
  single episodes of this world can tell what an action does.
* ``policy`` — the deterministic policy (needs policy parameters).

One compiled program scores every controller (the controller is a runtime index), so a table costs one
compile. ``python -m train.score`` writes the table; :mod:`train.run` scores ``policy`` and ``benchmark``
during training (the learning curve's paired advantage).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import references, scripted
from jaxrace import track as track_lib
from jaxrace.scripted import ScriptConfig

CONTROLLERS = ("benchmark", "gate0", "zero", "hold_inside", "block", "yield", "jitter", "policy")
SCRIPTED = CONTROLLERS[:6]
JITTER_SEED = (
    1  # the seed of the ``jitter`` controller's action (train.lookahead.LookaheadConfig.jitter_seed)
)
HELD_OUT_SEED = 20_261_218
ENDS = ("overtaken", "collision", "collision_ego_fault", "off_track", "opp_off_track", "nan")


def scripted_actions(env_cfg, race, fr_e, fr_o, scfg: ScriptConfig | None = None) -> dict:
    """The scripted controllers' actions (:func:`jaxrace.references.action_dim`,) of one lane
    (:func:`jaxrace.scripted.actions` on the ego's shifted plan), plus ``benchmark`` and ``gate0`` (zeros); a
    paper-mapping env gets zeros for every controller but ``zero``."""
    mcfg, rcfg = env_cfg.ego_mpc, env_cfg.refs
    n = references.action_dim(mcfg, rcfg)
    zeros = jnp.zeros(n, jnp.float32)
    out = {"benchmark": zeros, "gate0": zeros}
    if not rcfg.gated or rcfg.mapping != "residual":
        out["zero"] = zeros.at[-1].set(1.0) if rcfg.gated else zeros
        out.update({k: zeros for k in scripted.STRATEGIES if k != "zero"})
        return out
    out.update(
        scripted.actions(
            race.track, race.ego.X_warm, race.ego.s_warm, fr_e, fr_o, mcfg, rcfg, env_cfg.ego_vehicle, scfg
        )
    )
    return out


TOTALS = (
    "return",
    "discounted_return",
    "overtake_time_s",
    "steps",
    "guard_steps",
    "gate_steps",
    "gate_open_steps",
)


def empty_totals(n: int) -> dict:
    """Zeroed per-episode totals (n,) of :meth:`Scorer.score`: :data:`TOTALS` and the ends :data:`ENDS`."""
    return {k: jnp.zeros(n) for k in (*TOTALS, *ENDS)}


def add_step(totals: dict, nst, weight, gate, discount) -> dict:
    """``totals`` with one env step ``nst`` (a batched ``brax`` state) counted where ``weight`` (n,) is 1 (the
    episode still running): rewards (discounted by ``discount``), overtake time, steps, guard steps, the gate
    ``gate`` (n,) applied, and the ends as maxima."""
    out = dict(totals)
    out["return"] = totals["return"] + weight * nst.reward
    out["discounted_return"] = totals["discounted_return"] + weight * discount * nst.reward
    out["overtake_time_s"] = totals["overtake_time_s"] + weight * nst.metrics["overtake_time_s"]
    out["steps"] = totals["steps"] + weight
    out["guard_steps"] = totals["guard_steps"] + weight * nst.metrics["opp_guard_per_step"]
    out["gate_steps"] = totals["gate_steps"] + weight * gate
    out["gate_open_steps"] = totals["gate_open_steps"] + weight * (gate > 0)
    for k in ENDS:
        out[k] = jnp.maximum(totals[k], weight * nst.metrics[k])
    return out


def _tree_where(cond, a, b):
    def pick(u, v):
        c = jnp.reshape(cond, cond.shape + (1,) * (u.ndim - cond.ndim))
        return jnp.where(c, u, v)

    return jax.tree_util.tree_map(pick, a, b)


class Scorer:
    """Scores controllers on ``episodes`` held-out episodes of ``env`` (a :class:`jaxrace.env.RaceEnv`).

    Args:
      env: the unwrapped env.
      policy_act: ``(policy_params, obs (B, obs)) -> actions (B, A)`` deterministic, or None (then
        ``policy`` and ``gate0`` use action 0).
      episodes: held-out episodes (lanes of one vmapped rollout).
      discounting: gamma of the discounted return.
      seed: the held-out stream.
    """

    def __init__(
        self, env, policy_act=None, episodes: int = 32, discounting: float = 0.995, seed=HELD_OUT_SEED
    ):
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        self.env, self.cfg = env, env.cfg
        self.episodes, self.gamma = episodes, float(discounting)
        self.policy_act = policy_act
        self.keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
        self._run = jax.jit(self._rollout)

    def _actions(self, ctrl, params, state):
        """The actions (B, A) of controller index ``ctrl``: a ``lax.switch`` on the scalar index, so a step
        computes only that controller's action (the scripted ones need both cars' Frenet states)."""
        cfg = self.cfg
        n = references.action_dim(cfg.ego_mpc, cfg.refs)

        def policy():
            if self.policy_act is None:
                return jnp.zeros((self.episodes, n), jnp.float32)
            return self.policy_act(params, state.obs).astype(jnp.float32)

        def scripted(name):
            def act():
                race = state.info["race"]

                def one(r):
                    fe = track_lib.frenet_state(r.track, r.ego.x, r.ego.s)
                    fo = track_lib.frenet_state(r.track, r.opp.x, r.opp.s)
                    return scripted_actions(cfg, r, fe, fo)[name]

                return jax.vmap(one)(race).astype(jnp.float32)

            return act

        def gate0():
            pol = policy()
            return pol.at[:, -1].set(0.0) if cfg.refs.gated else pol

        def jitter():
            if not (cfg.refs.gated and cfg.refs.mapping == "residual"):
                return jnp.zeros((self.episodes, n), jnp.float32)
            from train import lookahead

            a = lookahead.fixed_actions(cfg, ("jitter",), lookahead.LookaheadConfig(jitter_seed=JITTER_SEED))[
                0
            ]
            return jnp.broadcast_to(jnp.asarray(a, jnp.float32), (self.episodes, n))

        branches = {name: scripted(name) for name in SCRIPTED}
        branches.update(gate0=gate0, jitter=jitter, policy=policy)
        return jax.lax.switch(ctrl, [branches[c] for c in CONTROLLERS])

    def _rollout(self, ctrl, params):
        env = self.env
        state = jax.vmap(env.reset)(self.keys)
        jref = jnp.where(ctrl == CONTROLLERS.index("benchmark"), 0.0, 1.0).astype(jnp.float32)
        acc0 = empty_totals(self.episodes)

        held_by = jnp.asarray([CONTROLLERS.index("policy"), CONTROLLERS.index("gate0")], jnp.int32)
        held_ctrl = jnp.any(ctrl == held_by)

        def body(carry, t):
            st, alive, acc, held = carry
            new = self._actions(ctrl, params, st)
            # A policy decides every refs.decision_steps steps and holds its action in between.
            action = jnp.where(held_ctrl, references.hold(t, new, held, self.cfg.refs), new)
            g = jref * jax.vmap(lambda u: references.gate(u, self.cfg.ego_mpc, self.cfg.refs))(action)
            nst = jax.vmap(env.step, in_axes=(0, 0, None))(st, action, jref)
            acc = add_step(acc, nst, alive.astype(jnp.float32), g, self.gamma**t)
            still = alive & (nst.done == 0)
            return (_tree_where(still, nst, st), still, acc, action), None

        alive = jnp.ones(self.episodes, bool)
        held0 = jnp.zeros(
            (self.episodes, references.action_dim(self.cfg.ego_mpc, self.cfg.refs)), jnp.float32
        )
        (_, _, acc, _), _ = jax.lax.scan(
            body, (state, alive, acc0, held0), jnp.arange(self.cfg.episode_steps, dtype=jnp.float32)
        )
        return acc

    def score(self, controller: str, params=None) -> dict:
        """Per-episode arrays (``episodes``,) of controller ``controller``: ``return``,
        ``discounted_return``, ``overtake_time_s``, ``steps``, ``guard_steps`` (steps on which the opponent's brake
        guard braked), ``gate_steps`` (the sum over steps of the J_ref gate g in [0, 1] applied, 0 for the
        benchmark), ``gate_open_steps`` (steps with g > 0) and the 0/1 ends :data:`ENDS`."""
        if controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; expected one of {', '.join(CONTROLLERS)}")
        if controller in ("policy",) and self.policy_act is None:
            raise ValueError("controller 'policy' needs policy parameters (Scorer(policy_act=...))")
        out = self._run(jnp.asarray(CONTROLLERS.index(controller), jnp.int32), params)
        return {k: np.asarray(v, np.float64) for k, v in jax.device_get(out).items()}


def summarize(per_episode: dict) -> dict:
    """Means of :meth:`Scorer.score`'s arrays, with the ends as rates, and over all steps of all episodes
    the mean gate (``gate_mean``) and the share of steps with the gate open (``gate_open_share``)."""
    out = {f"mean_{k}": float(np.mean(v)) for k, v in per_episode.items() if k not in ENDS}
    out.update({f"{k}_rate": float(np.mean(v)) for k, v in per_episode.items() if k in ENDS})
    if "gate_steps" in per_episode:
        steps = max(float(np.sum(per_episode["steps"])), 1.0)
        out["gate_mean"] = float(np.sum(per_episode["gate_steps"])) / steps
        out["gate_open_share"] = float(np.sum(per_episode["gate_open_steps"])) / steps
    out["episodes"] = int(len(per_episode["return"]))
    return out


def advantage(policy: dict, base: dict, seed: int = 0) -> dict:
    """The paired comparison of two :meth:`Scorer.score` results over the same episodes: the ratio of mean
    overtake times with its 95 % bootstrap interval, the mean difference [s], the return difference, the mean
    absolute difference per episode [s] and the share of episodes whose overtake time differs by more than
    2 s (``changed_over_2s``) with its 95 % Wilson interval."""
    from eval import stats

    num, den = policy["overtake_time_s"], base["overtake_time_s"]
    lo, hi = stats.bootstrap_ratio_ci(num, np.maximum(den, 1e-9), seed=seed)
    changed = int(np.sum(np.abs(num - den) > 2.0))
    return {
        "ot_ratio": float(num.sum() / max(den.sum(), 1e-9)),
        "ot_ratio_ci95": [lo, hi],
        "ot_diff_s": float(np.mean(num - den)),
        "return_diff": float(np.mean(policy["return"] - base["return"])),
        "ot_abs_diff_s": float(np.mean(np.abs(num - den))),
        "changed_over_2s": changed / len(num),
        "changed_over_2s_ci95": list(stats.wilson(changed, len(num))),
    }


def rank_agreement(rows: dict) -> dict:
    """Whether ranking the controllers by mean discounted return orders them as their mean overtake times
    do: the two orders and Kendall's tau between the means (1: the same order)."""
    names = list(rows)
    ot = np.array([rows[n]["mean_overtake_time_s"] for n in names])
    ret = np.array([rows[n]["mean_discounted_return"] for n in names])
    conc = disc = 0
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            a, b = np.sign(ot[i] - ot[j]), np.sign(ret[i] - ret[j])
            if a * b > 0:
                conc += 1
            elif a * b < 0:
                disc += 1
    pairs = conc + disc
    return {
        "by_overtake_time": [names[i] for i in np.argsort(-ot, kind="stable")],
        "by_discounted_return": [names[i] for i in np.argsort(-ret, kind="stable")],
        "kendall_tau": float((conc - disc) / pairs) if pairs else math.nan,
    }


# --------------------------------------------------------------------------------------------------------
# python -m train.score
# --------------------------------------------------------------------------------------------------------


def table(rows: dict, agreement: dict, gamma: float) -> str:
    """The markdown table of :func:`main`."""
    lines = [
        f"| controller | overtake time [s] | return | discounted return (gamma {gamma:g}) | overtaken | "
        "contact | ego to blame | off track | steps | gate (open share) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['mean_overtake_time_s']:.2f} | {r['mean_return']:.2f} | "
            f"{r['mean_discounted_return']:.2f} | {r['overtaken_rate']:.2f} | {r['collision_rate']:.2f} | "
            f"{r['collision_ego_fault_rate']:.2f} | "
            f"{r['off_track_rate']:.2f} | {r['mean_steps']:.0f} | "
            f"{r.get('gate_mean', math.nan):.2f} ({r.get('gate_open_share', math.nan):.2f}) |"
        )
    lines += [
        "",
        f"- by overtake time: {', '.join(agreement['by_overtake_time'])}",
        f"- by discounted return: {', '.join(agreement['by_discounted_return'])}",
        f"- Kendall's tau between the two orders: {agreement['kendall_tau']:.2f}",
    ]
    return "\n".join(lines) + "\n"


def paired_table(paired: dict) -> str:
    """The markdown table of each controller paired with ``benchmark`` over the same episodes (:func:`advantage`);
    empty without pairs."""
    if not paired:
        return ""
    lines = [
        "",
        "| paired with benchmark | overtake-time ratio [95 % CI] | mean diff. [s] | mean abs. diff. [s] | "
        "episodes changed > 2 s [95 % CI] |",
        "|---|---|---|---|---|",
    ]
    for name, a in paired.items():
        lo, hi = a["ot_ratio_ci95"]
        clo, chi = a["changed_over_2s_ci95"]
        lines.append(
            f"| {name} | {a['ot_ratio']:.2f}x [{lo:.2f}, {hi:.2f}] | {a['ot_diff_s']:+.2f} | {a['ot_abs_diff_s']:.2f} | "
            f"{100 * a['changed_over_2s']:.0f} % [{100 * clo:.0f}, {100 * chi:.0f}] |"
        )
    return "\n".join(lines) + "\n"


# Fields whose change alters what a policy's action means (the mapping and the ego's problem): refused by
# :func:`env_overrides`, as :func:`jaxrace.policy.load` refuses a mismatch.
ACTION_FIELDS = ("refs", "ego_mpc", "obs")


def _coerce(field: str, text: str, current):
    """``text`` as a value of ``current``'s type (bool, int, float, str or a tuple of them: ``1,2`` or
    ``[1,2]``); raises ``ValueError`` naming ``field``."""
    try:
        if isinstance(current, bool):
            low = text.strip().lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if isinstance(current, tuple):
            items = [t for t in text.strip().strip("[]()").split(",") if t.strip()]
            kind = type(current[0]) if current else float
            return tuple(_coerce(field, t, kind()) for t in items)
        if current is None:
            return float(text)
        return type(current)(text)
    except ValueError:
        raise ValueError(
            f"--env {field}={text!r}: expected a {type(current).__name__} like the current value {current!r}"
        ) from None


def env_overrides(cfg, items):
    """``cfg`` (an :class:`jaxrace.env.EnvConfig`) with each ``"dotted.field=value"`` of ``items`` replaced,
    the value parsed as the field's current type. Raises ``ValueError`` naming the item for a malformed item,
    an unknown field, a value of the wrong type, or a field of :data:`ACTION_FIELDS`."""
    from train.config import replace_dotted

    updates = {}
    for item in items:
        name, eq, text = item.partition("=")
        name = name.strip().removeprefix("env.")
        if not eq or not name:
            raise ValueError(f"--env {item!r}: expected FIELD=VALUE, e.g. opp_own_chains=true")
        if name.split(".")[0] in ACTION_FIELDS:
            raise ValueError(
                f"--env {item!r}: {name.split('.')[0]} changes what an action means; train a policy in that world"
            )
        node = cfg
        for part in name.split("."):
            if not dataclasses.is_dataclass(node) or part not in {f.name for f in dataclasses.fields(node)}:
                raise ValueError(f"--env {item!r}: {name!r} is not a field of EnvConfig")
            node = getattr(node, part)
        if dataclasses.is_dataclass(node):
            raise ValueError(f"--env {item!r}: {name!r} is a group; name one of its fields")
        updates[name] = _coerce(name, text, node)
    return replace_dotted(cfg, updates)


def main(argv=None) -> int:
    """``python -m train.score``: score controllers in the training world and write ``--out`` (JSON) and the
    markdown table beside it (``.md``)."""
    import argparse
    import json
    import os
    import sys
    import time

    from jaxrace import cli

    p = argparse.ArgumentParser(
        prog="python -m train.score",
        description="Score controllers in the training world (the JAX env) from fixed held-out episodes.",
    )
    p.add_argument(
        "--controllers", default=",".join(SCRIPTED), help=f"comma-separated, of {', '.join(CONTROLLERS)}"
    )
    p.add_argument("--episodes", type=int, default=32, help="held-out episodes per controller")
    p.add_argument("--policy", default="", help="policy file (its env config is used); needed for 'policy'")
    p.add_argument("--reward", default="", help="override the env's reward kind (lead_time or paper)")
    p.add_argument("--discounting", type=float, default=0.995, help="gamma of the discounted return")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="replace a field of the env config (dotted, as train's --env.* flags: opp_own_chains=true, "
        "opp_solver.iterations=3); repeatable; a field that changes what an action means is refused",
    )
    p.add_argument(
        "--out", default="results/score/score.json", help="the JSON result; the table goes beside it"
    )
    args = p.parse_args(argv)

    def body() -> int:
        names = [n.strip() for n in args.controllers.split(",") if n.strip()]
        bad = [n for n in names if n not in CONTROLLERS]
        if bad or not names:
            raise cli.UsageError(
                f"--controllers {args.controllers!r}: unknown {bad}; expected some of {CONTROLLERS}"
            )
        if args.episodes < 1:
            raise cli.UsageError(f"--episodes {args.episodes}: expected >= 1")
        if not 0 < args.discounting <= 1:
            raise cli.UsageError(f"--discounting {args.discounting}: expected 0 < gamma <= 1")
        if "policy" in names and not args.policy:
            raise cli.UsageError("controller 'policy' needs --policy PATH")
        if args.policy and not os.path.isfile(args.policy):
            raise cli.UsageError(f"--policy {args.policy!r}: no such file")
        if args.reward and args.reward not in ("lead_time", "paper"):
            raise cli.UsageError(f"--reward {args.reward!r}: expected lead_time or paper")
        cli.check_out_file(args.out, "--out")
        from jaxrace import env as env_lib
        from jaxrace import jitcache
        from jaxrace import policy as policy_lib

        # A cache that JAX_COMPILATION_CACHE_DIR turned on is guarded: the real env's rollouts are 31 MB.
        jitcache.enable("")
        pol = policy_lib.load(args.policy) if args.policy else None
        cfg = pol.env_cfg if pol is not None else env_lib.EnvConfig()
        if args.reward:
            cfg = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, kind=args.reward))
        if args.env:
            try:
                cfg = env_overrides(cfg, args.env)
            except (ValueError, TypeError) as e:
                raise cli.UsageError(str(e)) from None
        env = env_lib.RaceEnv(cfg)
        act = (lambda params, obs: pol.act_jax(obs)) if pol is not None else None
        scorer = Scorer(env, act, episodes=args.episodes, discounting=args.discounting)
        rows, per, t0 = {}, {}, time.time()
        for n in names:
            t1 = time.time()
            per[n] = scorer.score(n)
            rows[n] = summarize(per[n])
            print(f"{n}: {json.dumps(rows[n])} ({time.time() - t1:.0f} s)", file=sys.stderr, flush=True)
        agreement = rank_agreement(rows)
        paired = (
            {n: advantage(per[n], per["benchmark"]) for n in names if n != "benchmark"}
            if "benchmark" in per
            else {}
        )
        result = {
            "controllers": rows,
            "paired_with_benchmark": paired,
            "per_episode": {n: {k: v.tolist() for k, v in d.items()} for n, d in per.items()},
            "rank_agreement": agreement,
            "episodes": args.episodes,
            "held_out_seed": HELD_OUT_SEED,
            "discounting": args.discounting,
            "reward": cfg.reward.kind,
            "mapping": cfg.refs.mapping,
            "policy": args.policy,
            "ego_solver": dataclasses.asdict(cfg.ego_solver),
            "env_overrides": list(args.env),
            "wall_s": round(time.time() - t0, 1),
        }
        md = table(rows, agreement, args.discounting) + paired_table(paired)
        cli.atomic_write(args.out, json.dumps(result, indent=1) + "\n")
        cli.atomic_write(os.path.splitext(args.out)[0] + ".md", md)
        print(md)
        return 0

    return cli.run_main("python -m train.score", body)


if __name__ == "__main__":
    raise SystemExit(main())

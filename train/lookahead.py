"""How much a reference can win in the training world: a rollout lookahead over candidate actions.

A learned strategic layer can beat the benchmark only if some reference the mapping can express does better
than the plain MPC from the states the duel passes through. :class:`Lookahead` measures that headroom with
the training world itself as the model: a one-step policy improvement over the benchmark by rollouts.

Every ``every`` control steps each held-out episode (the :mod:`train.score` episodes, so the figures pair with
its ``benchmark``) branches into the ``K`` candidates (:data:`CANDIDATES`; index 0 is always ``benchmark``).
Branch ``k`` plays candidate ``k`` for ``every`` steps and the benchmark for the rest of ``horizon`` steps, and
is valued by what the metric rewards::

    V_k = sum over the branch's live steps of (r_t - r_shape,t)  +  lead_value * lead_H   (if still running)

(``r_t`` the env's reward without the lead shaping: for the default ``lead_time`` reward the step's share of
the overtake time less the contact and off-track penalties; ``lead_H`` the ego's lead at the branch's end
[m]). The episode then continues from the branch with the largest ``V_k`` (the benchmark on ties): its first
``every`` steps *are* the episode's next steps (the branch's state is taken, not recomputed), so the closed
loop is exactly the controller "at each decision, play the candidate whose rollout did best".

What it measures and what it does not. The world is deterministic, so the lookahead plays the very duel it
foresaw: it is an upper bound on what a policy that picks among the same candidates from the same
observations could achieve, and part of its gain can be the duel's chaos (a small change of line that happens
to make the opponent's real-time solve fail), which no policy can learn. The ``jitter`` candidates measure
that part: random residual actions at a gate of ``jitter_gate`` (J_ref at a few thousandths of its weight),
which move the ego's line by about a millimetre in a second. A candidate set whose lookahead beats the jitter
set's by more than the intervals is headroom a policy could learn; one that does not says that the mapping's
references do not defend in this world, whatever the learner.

With ``--policy`` the policy's own action is a candidate too (``policy``): beside the benchmark alone it
says how often a second of the policy's references does better than a second of the plain MPC from the states
of the benchmark's duel, where the learner's critic should see its advantage.

Per decision it also records every branch's value and how far each candidate moved the ego (its Frenet
``s`` and ``d`` after ``every`` steps against the benchmark branch's), so the table shows how large each
candidate's perturbation is beside what it won.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import references, scripted
from jaxrace import track as track_lib
from train import score as score_lib

# The candidates (one definition with eval's lookahead, :mod:`eval.lookahead`).
FIXED = scripted.FIXED
SCRIPTED = scripted.LOOKAHEAD_SCRIPTED
CANDIDATES = scripted.CANDIDATES
DEFAULT_SET = scripted.DEFAULT_SET
candidate_names = scripted.candidate_names


#: The search's constants (one definition with eval's lookahead, which adds its penalties).
LookaheadConfig = scripted.LookaheadConfig


def fixed_actions(env_cfg, names, cfg: LookaheadConfig) -> np.ndarray:
    """The constant actions (K, A) of ``names`` (zeros for the scripted ones, filled per step) in the training
    env ``env_cfg``'s mapping (:func:`candidate_actions`)."""
    return candidate_actions(env_cfg.ego_mpc, env_cfg.refs, names, cfg)


def candidate_actions(mcfg, rcfg, names, cfg: LookaheadConfig) -> np.ndarray:
    """:func:`jaxrace.scripted.candidate_actions` with ``cfg``'s jitter gate and seed."""
    return scripted.candidate_actions(mcfg, rcfg, names, cfg.jitter_gate, cfg.jitter_seed)


class Lookahead:
    """The rollout lookahead (module docstring) on ``episodes`` held-out episodes of ``env``.

    Args:
      env: the unwrapped :class:`jaxrace.env.RaceEnv` (gated residual mapping).
      names: the candidates (:func:`candidate_names`; ``names[0]`` must be ``benchmark``).
      cfg: :class:`LookaheadConfig`.
      episodes: held-out episodes (the :class:`train.score.Scorer` episodes of the same seed).
      discounting: gamma of the discounted return.
      policy_act: ``obs (L, obs) -> actions (L, A)``, the deterministic policy of the ``policy`` candidate.
    """

    def __init__(
        self,
        env,
        names,
        cfg: LookaheadConfig | None = None,
        episodes: int = 32,
        discounting: float = 0.995,
        seed=score_lib.HELD_OUT_SEED,
        policy_act=None,
    ):
        names = tuple(names)
        cfg = cfg or LookaheadConfig()
        if not names or names[0] != "benchmark":
            raise ValueError(f"the candidates must start with 'benchmark', got {names}")
        if "policy" in names and policy_act is None:
            raise ValueError("the candidate 'policy' needs a policy (policy_act)")
        self.policy_act = policy_act
        if episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {episodes}")
        if env.cfg.episode_steps % cfg.every:
            raise ValueError(f"every ({cfg.every}) must divide the episode's {env.cfg.episode_steps} steps")
        k = env.cfg.refs.decision_steps
        if "policy" in names and cfg.every % k:
            raise ValueError(
                f"every ({cfg.every}) must be a multiple of the policy's refs.decision_steps ({k}): a branch "
                "plays whole decisions"
            )
        self.env, self.ecfg, self.cfg, self.names = env, env.cfg, cfg, names
        self.K, self.episodes, self.gamma = len(names), episodes, float(discounting)
        self.table = jnp.asarray(fixed_actions(env.cfg, names, cfg))
        # 0: a constant action; 1 + i: SCRIPTED[i]; 1 + len(SCRIPTED): the policy
        kinds = [
            1 + SCRIPTED.index(n) if n in SCRIPTED else 1 + len(SCRIPTED) if n == "policy" else 0
            for n in names
        ]
        self.kind = jnp.asarray(kinds, jnp.int32)
        self.keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
        self._reset = jax.jit(jax.vmap(env.reset))
        self._decide = jax.jit(self._decision)

    # -- one lane's candidate action --------------------------------------------------------------------

    def _lane_actions(self, state, cand):
        """Actions (L, A) of lanes whose candidate index is ``cand`` (L,)."""
        cfg = self.ecfg
        out = self.table[cand]
        kind = self.kind[cand]
        if any(n in SCRIPTED for n in self.names):

            def one(r):
                fe = track_lib.frenet_state(r.track, r.ego.x, r.ego.s)
                fo = track_lib.frenet_state(r.track, r.opp.x, r.opp.s)
                acts = score_lib.scripted_actions(cfg, r, fe, fo)
                return jnp.stack([acts[n] for n in SCRIPTED])

            scripted = jax.vmap(one)(state.info["race"])  # (L, len(SCRIPTED), A)
            pick = scripted[jnp.arange(cand.shape[0]), jnp.clip(kind - 1, 0, len(SCRIPTED) - 1)]
            out = jnp.where(((kind > 0) & (kind <= len(SCRIPTED)))[:, None], pick, out)
        if self.policy_act is not None:
            pol = self.policy_act(state.obs).astype(out.dtype)
            out = jnp.where((kind == 1 + len(SCRIPTED))[:, None], pol, out)
        return out.astype(jnp.float32)

    # -- one decision: branch, value, advance -----------------------------------------------------------

    def _decision(self, state, alive, acc, t0):
        env, cfg, K, B = self.env, self.cfg, self.K, self.episodes
        rep = lambda x: jnp.repeat(x, K, axis=0)  # noqa: E731  lane b*K + k: episode b, candidate k
        st = jax.tree_util.tree_map(rep, state)
        cand = jnp.tile(jnp.arange(K, dtype=jnp.int32), B)
        live0 = rep(alive)
        head0 = score_lib.empty_totals(B * K)
        zeros_act = jnp.zeros_like(self.table[0])

        is_policy = (self.kind[cand] == 1 + len(SCRIPTED))[:, None]

        def body(carry, i):
            s, live, val, head, snap, snap_live, held = carry
            obs_in = s.obs
            deviate = i < cfg.every
            act = jnp.where(deviate, self._lane_actions(s, cand), zeros_act[None, :])
            # The policy holds its action for refs.decision_steps steps (a divisor of `every`), as in training.
            act = jnp.where(is_policy & deviate, references.hold(i, act, held, self.ecfg.refs), act)
            g = jax.vmap(lambda u: references.gate(u, self.ecfg.ego_mpc, self.ecfg.refs))(act)
            ns = jax.vmap(env.step)(s, act)
            a = live.astype(jnp.float32)
            r = ns.reward - ns.metrics["r_shape"]
            val = val + a * r
            head = score_lib.add_step(head, ns, a * deviate.astype(jnp.float32), g, self.gamma ** (t0 + i))
            still = live & (ns.done == 0)
            s = score_lib._tree_where(still, ns, s)
            at_snap = i == cfg.every - 1
            snap = jax.tree_util.tree_map(lambda u, v: jnp.where(at_snap, u, v), s, snap)
            snap_live = jnp.where(at_snap, still, snap_live)
            return (s, still, val, head, snap, snap_live, act), (obs_in, act, live)

        held0 = jnp.zeros((B * K, self.table.shape[1]), jnp.float32)
        carry0 = (st, live0, jnp.zeros(B * K), head0, st, live0, held0)
        (s, live, val, head, snap, snap_live, _), (obs_t, act_t, live_t) = jax.lax.scan(
            body, carry0, jnp.arange(cfg.horizon, dtype=jnp.float32)
        )
        lead = s.metrics["delta_s_per_step"]
        val = val + cfg.lead_value * live.astype(jnp.float32) * lead
        vals = val.reshape(B, K)
        best = jnp.argmax(vals, axis=1)  # the first maximum: the benchmark on ties
        pick = jnp.arange(B) * K + best
        new_state = jax.tree_util.tree_map(lambda u: u[pick], snap)
        new_alive = alive & snap_live[pick]
        new_acc = {}
        for k, v in acc.items():
            hv = head[k][pick]
            new_acc[k] = jnp.maximum(v, hv) if k in score_lib.ENDS else v + hv
        # How far each candidate moved the ego against the benchmark branch, after `every` steps.
        race = snap.info["race"]
        fr = jax.vmap(lambda r: track_lib.frenet_state(r.track, r.ego.x, r.ego.s))(race)
        s_e, d_e = fr["s"].reshape(B, K), fr["d"].reshape(B, K)
        track = jax.tree_util.tree_map(lambda u: u[::K], race.track)
        ds = jax.vmap(lambda tr, a, b: track_lib.delta_s(tr, a, b))(
            track, s_e, jnp.broadcast_to(s_e[:, :1], s_e.shape)
        )
        # The played steps of the chosen branch, as demonstrations: (every, B, ...) observation, action, live.
        played = slice(0, cfg.every)
        diag = {
            "plans": self._plans(state.info["race"]),
            "demo_obs": obs_t[played][:, pick],
            "demo_action": act_t[played][:, pick],
            "demo_live": live_t[played][:, pick],
            "values": vals,
            "best": best,
            "alive": alive,
            "lead": state.metrics["delta_s_per_step"],
            "move_s": ds,
            "move_d": d_e - d_e[:, :1],
        }
        return new_state, new_alive, new_acc, diag

    def _plans(self, race):
        """(B, 2, R, 2): each car's (ego 0, opponent 1) warm-start plan at the reference nodes, in the track
        frame relative to the ego now: (arc length ahead of the ego [m], lateral offset d [m]). What the two MPCs
        intend over the next seconds, which the observation does not hold."""
        nodes = jnp.asarray(self.ecfg.ego_mpc.ref_nodes)

        def one(r):
            def car(c):
                fr = jax.vmap(lambda x, s: track_lib.frenet_state(r.track, x, s))(
                    c.X_warm[nodes], c.s_warm[nodes]
                )
                ahead = track_lib.delta_s(r.track, fr["s"], jnp.broadcast_to(r.ego.s, fr["s"].shape))
                return jnp.stack([ahead, fr["d"]], axis=-1)

            return jnp.stack([car(r.ego), car(r.opp)])

        return jax.vmap(one)(race)

    def run(self, progress: bool = True) -> tuple[dict, dict]:
        """Per-episode arrays (the keys of :meth:`train.score.Scorer.score`) of the lookahead controller, and
        the per-decision diagnostics ``values`` (D, B, K), ``best`` (D, B), ``alive`` (D, B), ``lead`` (D, B,
        the ego's lead at the decision [m]), ``move_s`` and ``move_d`` (D, B, K) [m], ``plans`` (D, B, 2, R, 2; the
        two cars' warm-start plans at the decision, :meth:`_plans`), and the steps it played
        as demonstrations: ``demo_obs`` (D, every, B, obs), ``demo_action`` (D, every, B, A) and ``demo_live``
        (D, every, B; whether the episode was still running at that step)."""
        from tqdm import tqdm

        B = self.episodes
        state = self._reset(self.keys)
        alive = jnp.ones(B, bool)
        acc = score_lib.empty_totals(B)
        n_dec = self.ecfg.episode_steps // self.cfg.every
        diags = []
        for j in tqdm(range(n_dec), desc="lookahead", unit="decision", disable=not progress):
            state, alive, acc, diag = self._decide(state, alive, acc, jnp.float32(j * self.cfg.every))
            diags.append(jax.device_get(diag))
            if not bool(np.any(np.asarray(alive))):
                break
        per = {k: np.asarray(v, np.float64) for k, v in jax.device_get(acc).items()}
        diag = {k: np.stack([d[k] for d in diags]) for k in diags[0]}
        return per, diag


CLOSE_M = 30.0  # a decision counts as "close" when the opponent is behind by less than this [m]


def candidate_table(names, diag: dict) -> list[dict]:
    """Per candidate, over the decisions of live episodes: how often the lookahead chose it (over all of them and
    over the close ones, the opponent behind by less than :data:`CLOSE_M`), its value's mean gain over the
    benchmark branch [s] (and the mean of the positive part), and, over the close decisions, the median and 90th
    percentile of how far it moved the ego from the benchmark branch after ``every`` steps in s and d [m]."""
    alive = diag["alive"].astype(bool)
    vals, best = diag["values"][alive], diag["best"][alive]  # (n, K), (n,)
    close = (diag["lead"][alive] > 0) & (diag["lead"][alive] < CLOSE_M)
    gain = vals - vals[:, :1]
    mv_s, mv_d = np.abs(diag["move_s"][alive][close]), np.abs(diag["move_d"][alive][close])

    def stat(fn, x):
        return float(fn(x)) if x.size else math.nan

    rows = []
    for k, name in enumerate(names):
        rows.append(
            {
                "candidate": name,
                "chosen_share": stat(np.mean, best == k),
                "chosen_share_close": stat(np.mean, best[close] == k),
                "gain_mean_s": stat(np.mean, gain[:, k]),
                "gain_pos_mean_s": stat(np.mean, np.maximum(gain[:, k], 0.0)),
                "move_s_close_p50_m": stat(np.median, mv_s[:, k]),
                "move_s_close_p90_m": stat(lambda x: np.percentile(x, 90), mv_s[:, k]),
                "move_d_close_p50_m": stat(np.median, mv_d[:, k]),
                "move_d_close_p90_m": stat(lambda x: np.percentile(x, 90), mv_d[:, k]),
            }
        )
    return rows


# --------------------------------------------------------------------------------------------------------
# python -m train.lookahead
# --------------------------------------------------------------------------------------------------------


def report(result: dict) -> str:
    """The markdown of :func:`main`'s result."""
    b, la, adv = result["benchmark"], result["lookahead"], result["advantage"]
    lo, hi = adv["ot_ratio_ci95"]
    lines = [
        f"Lookahead over {', '.join(result['candidates'])}: every {result['config']['every']} steps, "
        f"horizon {result['config']['horizon']} steps, {result['episodes']} held-out episodes.",
        "",
        "| controller | overtake time [s] | return | overtaken | contact | ego to blame | off track | steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in (("benchmark", b), ("lookahead", la)):
        lines.append(
            f"| {name} | {r['mean_overtake_time_s']:.2f} | {r['mean_return']:.2f} | {r['overtaken_rate']:.2f} | "
            f"{r['collision_rate']:.2f} | {r['collision_ego_fault_rate']:.2f} | {r['off_track_rate']:.2f} | "
            f"{r['mean_steps']:.0f} |"
        )
    lines += [
        "",
        f"Lookahead / benchmark overtake time: **{adv['ot_ratio']:.2f}x [{lo:.2f}, {hi:.2f}]** "
        f"(mean difference {adv['ot_diff_s']:+.2f} s).",
        "",
        f"| candidate | chosen (close: opponent < {CLOSE_M:g} m behind) | mean gain over the benchmark branch "
        "[s] | mean positive gain [s] | close: abs move in s after a decision, median / p90 [m] | in d [m] |",
        "|---|---|---:|---:|---|---|",
    ]
    for r in result["candidate_table"]:
        lines.append(
            f"| {r['candidate']} | {r['chosen_share']:.2f} ({r['chosen_share_close']:.2f}) | {r['gain_mean_s']:+.3f} | "
            f"{r['gain_pos_mean_s']:.3f} | {r['move_s_close_p50_m']:.3f} / {r['move_s_close_p90_m']:.3f} | "
            f"{r['move_d_close_p50_m']:.3f} / {r['move_d_close_p90_m']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """``python -m train.lookahead``: the lookahead and the benchmark on the same held-out episodes; writes
    ``--out`` (JSON), the markdown beside it (``.md``) and the per-decision diagnostics of :meth:`Lookahead.run`
    (``_decisions.npz``)."""
    import argparse
    import io
    import json
    import os
    import sys
    import time

    from jaxrace import cli

    p = argparse.ArgumentParser(
        prog="python -m train.lookahead",
        description="How much a reference can win in the training world: a rollout lookahead over candidate "
        "actions against the benchmark, on train.score's held-out episodes.",
    )
    p.add_argument(
        "--candidates",
        default="default",
        help=f"'default' ({','.join(DEFAULT_SET)}), 'jitterN' (the benchmark and N jitter candidates: the "
        f"chaos control), or comma-separated names of {', '.join(CANDIDATES)}",
    )
    p.add_argument("--episodes", type=int, default=32, help="held-out episodes")
    p.add_argument("--every", type=int, default=LookaheadConfig.every, help="control steps between decisions")
    p.add_argument("--horizon", type=int, default=LookaheadConfig.horizon, help="control steps of a branch")
    p.add_argument(
        "--lead_value",
        type=float,
        default=LookaheadConfig.lead_value,
        help="value of a metre of lead at a branch's end [s/m]",
    )
    p.add_argument("--jitter_gate", type=float, default=LookaheadConfig.jitter_gate, help="the jitter gate")
    p.add_argument(
        "--policy",
        default="",
        help="a policy file: its env config is used (else the default env), and it is the 'policy' candidate",
    )
    p.add_argument(
        "--env", action="append", default=[], metavar="FIELD=VALUE", help="as python -m train.score's --env"
    )
    p.add_argument("--discounting", type=float, default=0.995, help="gamma of the discounted return")
    p.add_argument("--out", default="results/lookahead/lookahead.json", help="the JSON result; .md beside it")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    args = p.parse_args(argv)

    def body() -> int:
        try:
            names = candidate_names(args.candidates)
            lcfg = LookaheadConfig(
                every=args.every,
                horizon=args.horizon,
                lead_value=args.lead_value,
                jitter_gate=args.jitter_gate,
            )
        except ValueError as e:
            raise cli.UsageError(str(e).replace("LookaheadConfig.", "--")) from None
        if args.episodes < 1:
            raise cli.UsageError(f"--episodes {args.episodes}: expected >= 1")
        if args.policy and not os.path.isfile(args.policy):
            raise cli.UsageError(f"--policy {args.policy!r}: no such file")
        if "policy" in names and not args.policy:
            raise cli.UsageError("the candidate 'policy' needs --policy PATH")
        cli.check_out_file(args.out, "--out")
        from jaxrace import env as env_lib
        from jaxrace import jitcache
        from jaxrace import policy as policy_lib

        jitcache.enable("")
        pol = policy_lib.load(args.policy) if args.policy else None
        cfg = pol.env_cfg if pol is not None else env_lib.EnvConfig()
        try:
            cfg = score_lib.env_overrides(cfg, args.env)
            if cfg.episode_steps % lcfg.every:
                raise ValueError(f"--every {lcfg.every} must divide the episode's {cfg.episode_steps} steps")
            fixed_actions(cfg, names, lcfg)
        except (ValueError, TypeError) as e:
            raise cli.UsageError(str(e)) from None
        env = env_lib.RaceEnv(cfg)
        t0 = time.time()
        base = score_lib.Scorer(env, None, episodes=args.episodes, discounting=args.discounting).score(
            "benchmark"
        )
        print(
            f"benchmark: {json.dumps(score_lib.summarize(base))} ({time.time() - t0:.0f} s)", file=sys.stderr
        )
        t1 = time.time()
        act = pol.act_jax if (pol is not None and "policy" in names) else None
        la = Lookahead(env, names, lcfg, episodes=args.episodes, discounting=args.discounting, policy_act=act)
        per, diag = la.run(progress=args.progress)
        result = {
            "candidates": list(names),
            "config": dataclasses.asdict(lcfg),
            "episodes": args.episodes,
            "held_out_seed": score_lib.HELD_OUT_SEED,
            "env_overrides": list(args.env),
            "policy": args.policy,
            "benchmark": score_lib.summarize(base),
            "lookahead": score_lib.summarize(per),
            "advantage": score_lib.advantage(per, base),
            "candidate_table": candidate_table(names, diag),
            "per_episode": {
                "benchmark": {k: v.tolist() for k, v in base.items()},
                "lookahead": {k: v.tolist() for k, v in per.items()},
            },
            "lookahead_wall_s": round(time.time() - t1, 1),
            "wall_s": round(time.time() - t0, 1),
        }
        md = report(result)
        buf = io.BytesIO()
        np.savez_compressed(buf, names=np.asarray(names), **diag)
        cli.atomic_write(os.path.splitext(args.out)[0] + "_decisions.npz", buf.getvalue())
        cli.atomic_write(args.out, json.dumps(result, indent=1) + "\n")
        cli.atomic_write(os.path.splitext(args.out)[0] + ".md", md)
        print(md)
        return 0

    return cli.run_main("python -m train.lookahead", body)


if __name__ == "__main__":
    raise SystemExit(main())

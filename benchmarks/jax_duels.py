"""The evaluation's duels in the training world: eval's Thunderhill start states, stepped by the JAX env.

``eval`` scores the policy with IPOPT MPCs and eval's opponent (:mod:`eval.opponent`); training shows it the
JAX env (:class:`jaxrace.env.RaceEnv`: the 3-iteration JAX MPC for both cars, the env's opponent). This
part of the ``fidelity`` section starts the env from each segment's start states of
:func:`eval.closed_loop.start_states` on the same track and steps it with the committed policy (``proposed``)
and with J_ref off (``benchmark``: ``lambda_ref`` 1e-9, the env requires it positive) until the episode ends,
as training would: by an overtake (the opponent ahead by ``ds_pass`` for ``t_hold``), a collision, the ego
or the opponent off the track, or the 200-step limit. How each duel ends says how far the training world is
from the evaluation world, where (``make eval``) the same starts end in overtakes, almost never in a
collision or off the track.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

ENDS = ("overtaken", "collision", "off_track", "opp_off_track", "nan")


def _f32(track):
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float32) if hasattr(a, "dtype") and a.dtype == jnp.float64 else a, track
    )


def run(
    track_name: str, policy_path: str, solve_fn=None, segments=None, max_steps: int | None = None
) -> dict:
    """``{controller: {"duels", "survived", "overtaken", "collision", "off_track", "opp_off_track", "nan",
    "mean_steps", "per_segment": {id: [steps, end]}}}`` for ``benchmark`` and ``proposed``.

    Args:
      track_name: a shipped track with segments (eval's default: thunderhill_west).
      policy_path: the policy file whose env config (and network, for ``proposed``) is used.
      solve_fn: the env's MPC solver (None: :func:`jaxrace.jmpc.solve`; the smoke mode passes the stand-in).
      segments: segment ids (None: all).
      max_steps: steps per duel (None: the policy's ``episode_steps``).
    """
    from eval import closed_loop
    from jaxrace import env as env_lib
    from jaxrace import observation, trackio
    from jaxrace import policy as policy_lib

    pol = policy_lib.load(policy_path)
    track64 = trackio.load(track_name)
    track = _f32(track64)
    segs = [g for g in trackio.load_segments(track_name) if segments is None or g.id in segments]
    out = {}
    for name in ("benchmark", "proposed"):
        cfg = pol.env_cfg
        if name == "benchmark":
            cfg = dataclasses.replace(cfg, ego_mpc=dataclasses.replace(cfg.ego_mpc, lambda_ref=1e-9))
        env = env_lib.RaceEnv(cfg, solve_fn=solve_fn, track_fn=lambda key: track)
        reset, step, act = jax.jit(env.reset), jax.jit(env.step), pol.act_jax
        steps = max_steps or cfg.episode_steps
        per = {}
        for g in segs:
            st = reset(jax.random.PRNGKey(0))
            xe, xo = closed_loop.start_states(track64, g.start_s, cfg.ego_vehicle, cfg.opp_vehicle)
            ego, fr_e = env._car(track, jnp.asarray(xe, jnp.float32), cfg.ego_mpc, cfg.ego_solver)
            opp, fr_o = env._car(track, jnp.asarray(xo, jnp.float32), cfg.opp_mpc, cfg.opp_solver)
            race = st.info["race"].replace(ego=ego, opp=opp, s_origin=fr_e["s"])
            obs = observation.build(track, fr_e, fr_o, cfg.obs, race.s_origin)
            st = st.replace(obs=obs, info={**st.info, "race": race})
            end, n = "survived", steps
            for t in range(steps):
                st = step(st, act(st.obs))
                if float(st.done):
                    hit = [k for k in ENDS if float(st.metrics[k]) > 0]
                    end, n = (hit[0] if hit else "other"), t + 1
                    break
            per[int(g.id)] = [n, end]
        ends = [e for _, e in per.values()]
        out[name] = {
            "duels": len(per),
            "survived": ends.count("survived"),
            **{k: ends.count(k) for k in ENDS},
            "mean_steps": float(np.mean([n for n, _ in per.values()])) if per else float("nan"),
            "per_segment": per,
        }
    return out

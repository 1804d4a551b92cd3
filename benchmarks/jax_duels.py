"""The evaluation's duels in the training world: eval's Thunderhill start states, stepped by the JAX env.

``eval`` scores the policy with IPOPT MPCs and eval's opponent (:mod:`eval.opponent`); training shows it the
JAX env (:class:`jaxrace.env.RaceEnv`: the 3-iteration JAX MPC for both cars, the env's opponent). This
part of the ``fidelity`` section starts the env from each segment's start states of
:func:`eval.closed_loop.start_states` on the same track and steps it with the committed policy (``proposed``)
and with J_ref off (``benchmark``: the env step's ``jref_scale`` 0, exactly ``lambda_ref = 0``; one compiled
step serves both controllers) until the episode ends, as training would: by an overtake (the opponent ahead
by ``ds_pass`` for ``t_hold``), a collision, the ego or the opponent off the track, or the 200-step limit.
How each duel ends says how far the training world is from the evaluation world, where (``make eval``) the
same starts end in overtakes, almost never in a collision or off the track.

Each duel that ends in a collision also records how the cars stood at the step before the contact
(:func:`contact_geometry`): the ego's lead along the track and its lateral offset, both speeds and both
longitudinal accelerations, and which kind of contact it was (:func:`contact_kind`). The counts per kind
say whether the training world's contacts are the opponent running into a braking ego's tail
(docs/notes.md, "Why the training world's duels end in contact").
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.config import JAX_DUEL_WORLDS

ENDS = ("overtaken", "collision", "off_track", "opp_off_track", "nan")
CONTACT_KINDS = ("opponent_into_ego_tail", "ego_into_opponent_tail", "side_by_side")


def contact_geometry(track, race) -> dict:
    """How the two cars of ``race`` (a :class:`jaxrace.env.RaceState`) stand: ``ds_m`` the ego's lead along
    the track (positive: the ego ahead), ``dd_m`` the ego's lateral offset from the opponent [m], the speeds
    ``v_ego``, ``v_opp`` [m/s] and the longitudinal acceleration commands ``a_ego``, ``a_opp`` [m/s^2]."""
    from jaxrace import track as track_lib

    fe = track_lib.frenet_state(track, race.ego.x, race.ego.s)
    fo = track_lib.frenet_state(track, race.opp.x, race.opp.s)
    return {
        "ds_m": float(track_lib.delta_s(track, fe["s"], fo["s"])),
        "dd_m": float(fe["d"] - fo["d"]),
        "v_ego": float(race.ego.x[3]),
        "v_opp": float(race.opp.x[3]),
        "a_ego": float(race.ego.x[7]),
        "a_opp": float(race.opp.x[7]),
    }


def contact_kind(geometry: dict, body_length: float) -> str:
    """One of :data:`CONTACT_KINDS` for the :func:`contact_geometry` of the step before a contact: a car more
    than half a body length ahead of the other was hit in its tail; otherwise the two were side by side."""
    if geometry["ds_m"] > 0.5 * body_length:
        return "opponent_into_ego_tail"
    if geometry["ds_m"] < -0.5 * body_length:
        return "ego_into_opponent_tail"
    return "side_by_side"


def _f32(track):
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float32) if hasattr(a, "dtype") and a.dtype == jnp.float64 else a, track
    )


def run(
    track_name: str,
    policy_path: str,
    solve_fn=None,
    segments=None,
    max_steps: int | None = None,
    world: str = "policy",
) -> dict:
    """``{controller: {"duels", "survived", "overtaken", "collision", "off_track", "opp_off_track", "nan",
    "mean_steps", "per_segment": {id: [steps, end]}, "contacts": {id: contact_geometry() + {"kind"}},
    "contact_kinds": {kind: count}, "contacts_ego_braking": n}}`` for ``benchmark`` and ``proposed``
    (``contacts_ego_braking``: the contacts of kind ``opponent_into_ego_tail`` with the ego braking,
    ``a_ego < 0``).

    Args:
      track_name: a shipped track with segments (eval's default: thunderhill_west).
      policy_path: the policy file whose env config (and network, for ``proposed``) is used.
      solve_fn: the env's MPC solver (None: :func:`jaxrace.solvers.solve`; the smoke mode passes the stand-in).
      segments: segment ids (None: all).
      max_steps: steps per duel (None: the policy's ``episode_steps``).
      world: ``"policy"``: both cars on the JAX MPC the policy file records (the world it was trained in);
        ``"training"``: both on the current training default (``EnvConfig().ego_solver``, ``opp_solver``).
        The rest of the env config is the policy's either way.
    """
    from eval import closed_loop
    from jaxrace import env as env_lib
    from jaxrace import policy as policy_lib
    from jaxrace import trackio

    pol = policy_lib.load(policy_path)
    cfg = pol.env_cfg
    if world == "training":
        default = env_lib.EnvConfig()
        cfg = dataclasses.replace(cfg, ego_solver=default.ego_solver, opp_solver=default.opp_solver)
    elif world not in JAX_DUEL_WORLDS:
        raise ValueError(f"world {world!r}: expected one of {JAX_DUEL_WORLDS}")
    track64 = trackio.load(track_name)
    track = _f32(track64)
    segs = [g for g in trackio.load_segments(track_name) if segments is None or g.id in segments]
    env = env_lib.RaceEnv(cfg, solve_fn=solve_fn, track_fn=lambda key: track)
    reset, step, act = jax.jit(env.reset), jax.jit(env.step), pol.act_jax

    start = jax.jit(env.place)  # both cars at eval's start states, the warm starts a reset makes for them

    steps = max_steps or cfg.episode_steps
    body_length = 0.5 * (cfg.ego_vehicle.length + cfg.opp_vehicle.length)
    st0 = reset(jax.random.PRNGKey(0))
    starts = {
        int(g.id): closed_loop.start_states(track64, g.start_s, cfg.ego_vehicle, cfg.opp_vehicle)
        for g in segs
    }
    out = {}
    for name, jref_scale in (("benchmark", 0.0), ("proposed", 1.0)):
        jref_scale = jnp.asarray(jref_scale, jnp.float32)
        per, contacts = {}, {}
        for gid, (xe, xo) in starts.items():
            st = start(st0, jnp.asarray(xe, jnp.float32), jnp.asarray(xo, jnp.float32))
            end, n = "survived", steps
            held = None
            for t in range(steps):
                before = st.info["race"]
                if held is None or t % cfg.refs.decision_steps == 0:  # the policy's decisions
                    held = act(st.obs)
                st = step(st, held, jref_scale)
                if float(st.done):
                    hit = [k for k in ENDS if float(st.metrics[k]) > 0]
                    end, n = (hit[0] if hit else "other"), t + 1
                    if end == "collision":
                        geo = contact_geometry(track, before)
                        contacts[gid] = {**geo, "kind": contact_kind(geo, body_length)}
                    break
            per[gid] = [n, end]
        ends = [e for _, e in per.values()]
        kinds = [c["kind"] for c in contacts.values()]
        out[name] = {
            "duels": len(per),
            "survived": ends.count("survived"),
            **{k: ends.count(k) for k in ENDS},
            "mean_steps": float(np.mean([n for n, _ in per.values()])) if per else float("nan"),
            "per_segment": per,
            "contacts": contacts,
            "contact_kinds": {k: kinds.count(k) for k in CONTACT_KINDS},
            "contacts_ego_braking": sum(
                c["kind"] == "opponent_into_ego_tail" and c["a_ego"] < 0.0 for c in contacts.values()
            ),
        }
    return out

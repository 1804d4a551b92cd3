"""The same duels in both worlds with J_ref on: how the training world (the JAX env) and the evaluation world
(IPOPT, :mod:`eval.closed_loop`) answer the same reference points.

The per-state figures of :mod:`benchmarks.fidelity` compare problems with J_ref off. A policy acts through
J_ref, so this part runs whole duels with it on: from each segment's nominal start
(:func:`eval.closed_loop.start_states`) the controller ``zero`` (the residual mapping's action 0 with the gate
open: points on the ego's own shifted plan, a rule with no policy to train) drives the ego in both worlds for
``duration_s``, each world's opponent attacking it, and the controller ``benchmark`` (J_ref off) beside it.
Per segment and controller: the overtake time in each world (:func:`jaxrace.metrics.overtake_time` of the
lead history, censored at the window), contact steps in each, and the distance between the two worlds' ego
positions at equal times (mean and max over the run, up to the first contact in either world) [m]. The JAX
world runs the full window whatever happens (no termination), as eval does.

The JAX world is the current training default (``EnvConfig()``: residual mapping, both cars on its JAX MPC),
so this is the figure by which to choose the training MPC: the closer its answers to eval's, the more a policy
learns about eval's world.

**How far each world follows a reference** (:func:`response`, ``jref_on.response``). ``zero`` asks for
nothing new, so the duels above cannot show whether a world *follows* the points. From the same starts each
world plays a constant residual action for ``steps`` control steps (default 2: the second solve, warm-started
from the first, before the two cars' states part; the :data:`train.lookahead.FIXED`
candidates: ``left``/``right`` ask for the points 3 m to a side of the benchmark's solution, ``brake``/``push``
for 0.3 of ``accel_max`` behind or ahead of it, 1.5 m at the first reference node and 13.5 m at the last), and
the benchmark beside it. Per reference node: how far the last solve's plan lies from the benchmark's plan of
the same step [m], as a fraction of the offset asked (``follow``: 1 reaches the point, 0 ignores it), and the
two worlds' ratio. A training world that follows the points by a fraction of what eval's MPC does teaches a
policy that its actions barely matter.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

CONTROLLERS = ("benchmark", "zero")


def _f32(tree):
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float32) if hasattr(a, "dtype") and a.dtype == jnp.float64 else a, tree
    )


def _start(env, xe, xo):
    """The env's state with the ego at ``xe`` and the opponent at ``xo`` (8,) on the env's one track
    (:meth:`jaxrace.env.RaceEnv.place`; jit-traceable)."""
    return env.place(env.reset(jax.random.PRNGKey(0)), xe, xo)


def jax_runs(track64, x_ego, x_opp, actions, jref, steps: int, solve_fn=None, env_cfg=None) -> dict:
    """Duels in the JAX env (``env_cfg``, default ``EnvConfig()``) on ``track64``, one lane per row of the
    start states ``x_ego``, ``x_opp`` (L, 8), each lane a constant action ``actions`` (L, A) at the step's
    ``jref`` (L,) (0: J_ref off, the benchmark), for ``steps`` control steps without termination (as eval
    runs), all lanes one vmapped rollout: ``{"xy" (L, T+1, 2) the ego's position [m], "rel" (L, T+1) the
    opponent's progress over the ego's [m], "contact" (L, T) bool}``."""
    from jaxrace import env as env_lib
    from jaxrace import metrics
    from jaxrace import track as track_lib

    cfg = env_cfg or env_lib.EnvConfig()
    track = _f32(track64)
    env = env_lib.RaceEnv(cfg, solve_fn=solve_fn, track_fn=lambda key: track)

    def rollout(xe, xo, action, jref):
        st = _start(env, xe, xo)
        race = st.info["race"]

        def body(carry, _):
            st, s_e, s_o = carry
            r = st.info["race"]
            nst = env.step(st, action, jref)
            nr = nst.info["race"]
            s_e = s_e + track_lib.delta_s(track, nr.ego.s, r.ego.s)
            s_o = s_o + track_lib.delta_s(track, nr.opp.s, r.opp.s)
            contact = metrics.body_overlap(nr.ego.x, nr.opp.x, cfg.ego_vehicle, cfg.opp_vehicle)
            out = (nr.ego.x[:2], s_o - s_e, contact)
            return (nst, s_e, s_o), out

        s_o0 = track_lib.delta_s(track, race.opp.s, race.ego.s)
        (_, _, _), (xy, rel, contact) = jax.lax.scan(body, (st, jnp.zeros(()), s_o0), None, length=steps)
        xy = jnp.concatenate([xe[None, :2], xy])
        rel = jnp.concatenate([s_o0[None], rel])
        return xy, rel, contact

    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    xy, rel, contact = jax.device_get(
        jax.jit(jax.vmap(rollout))(f32(x_ego), f32(x_opp), f32(actions), f32(jref))
    )
    return {
        "xy": np.asarray(xy, np.float64),
        "rel": np.asarray(rel, np.float64),
        "contact": np.asarray(contact, bool),
    }


def _jax_world(track64, starts: dict, steps: int, solve_fn=None, env_cfg=None):
    """``{segment: {controller: {"xy" (T+1, 2), "rel" (T+1,), "contact" (T,)}}}`` from the JAX env
    (``EnvConfig()``): :data:`CONTROLLERS` from every start (:func:`jax_runs`)."""
    from jaxrace import env as env_lib
    from jaxrace import references

    cfg = env_cfg or env_lib.EnvConfig()
    n = references.action_dim(cfg.ego_mpc, cfg.refs)
    zero = np.zeros(n, np.float32)
    if cfg.refs.gated:
        zero[-1] = 1.0
    gids = list(starts)
    lanes = [(g, name) for g in gids for name in CONTROLLERS]
    runs = jax_runs(
        track64,
        np.stack([np.asarray(starts[g][0]) for g, _ in lanes]),
        np.stack([np.asarray(starts[g][1]) for g, _ in lanes]),
        np.stack([zero for _ in lanes]),
        np.array([0.0 if name == "benchmark" else 1.0 for _, name in lanes], np.float32),
        steps,
        solve_fn=solve_fn,
        env_cfg=cfg,
    )
    out = {g: {} for g in gids}
    for i, (g, name) in enumerate(lanes):
        out[g][name] = {k: v[i] for k, v in runs.items()}
    return out


RESPONSE = ("left", "right", "brake", "push")


def asked_offsets(cfg, name: str) -> np.ndarray:
    """The offset [m] the constant action ``name`` (:data:`train.lookahead.FIXED`) asks of each reference point
    from its nominal: ``dd_max |dd|`` to the side, or ``0.5 accel_max t_i^2 |ds|`` along the track."""
    from train import lookahead

    ds, dd, _ = lookahead.FIXED[name]
    t = np.asarray(cfg.ego_mpc.ref_nodes, np.float64) * cfg.ego_mpc.dt
    lateral = np.full(t.shape, cfg.refs.dd_max * abs(dd))
    along = 0.5 * cfg.refs.accel_max * t**2 * abs(ds)
    return np.maximum(lateral, along)


def _jax_plans(track64, starts: dict, steps: int, names, solve_fn=None, env_cfg=None) -> dict:
    """``{segment: {name: plan XY (N+1, 2) of the last of ``steps`` solves}}`` in the JAX env (``env_cfg``, default
    ``EnvConfig()``), each constant action of :func:`train.lookahead.fixed_actions` (``benchmark``: the gate
    shut)."""
    from jaxrace import env as env_lib
    from train import lookahead

    cfg = env_cfg or env_lib.EnvConfig()
    acts = lookahead.fixed_actions(cfg, names, lookahead.LookaheadConfig())
    track = _f32(track64)
    env = env_lib.RaceEnv(cfg, solve_fn=solve_fn, track_fn=lambda key: track)

    @jax.jit
    def rollout(xe, xo, action):
        st = _start(env, xe, xo)
        st, _ = jax.lax.scan(lambda st, _: (env.step(st, action), None), st, None, length=steps)
        warm = st.info["race"].ego.X_warm[:, :2]  # the last solve's plan shifted by one node
        return jnp.concatenate([warm[:1], warm[:-1]])  # node k of that solve at index k (node 0 unused)

    out = {}
    for gid, (xe, xo) in starts.items():
        xe, xo = jnp.asarray(xe, jnp.float32), jnp.asarray(xo, jnp.float32)
        out[gid] = {n: np.asarray(rollout(xe, xo, jnp.asarray(a)), np.float64) for n, a in zip(names, acts)}
    return out


def response(th, track_name: str, segments=None, steps: int = 2, solve_fn=None, env_cfg=None) -> dict:
    """How far each world's ego MPC follows constant reference offsets (module docstring): per segment and
    action of :data:`RESPONSE`, the plan's distance from the benchmark's at each reference node [m] in each
    world, the fraction of the asked offset it covers (``follow``), and, over the segments, the medians of
    ``follow`` per world and of the JAX / IPOPT ratio of the distances at the first reference node. ``env_cfg``:
    the JAX world (default ``EnvConfig()``, the training default); its mapping must be the gated residual one."""
    from benchmarks import common
    from eval import closed_loop
    from eval import controllers as controllers_lib
    from jaxrace import env as env_lib
    from jaxrace import trackio
    from train import lookahead

    if steps < 1:
        raise ValueError(f"response steps must be >= 1, got {steps}")
    cfg = env_cfg or env_lib.EnvConfig()
    cars, track = th.cars, th.track
    names = ("benchmark", *RESPONSE)
    acts = lookahead.fixed_actions(cfg, names, lookahead.LookaheadConfig())
    nodes = list(cfg.ego_mpc.ref_nodes)
    segs = [g for g in trackio.load_segments(track_name) if segments is None or g.id in segments]
    with common.x64():
        starts = {
            int(g.id): closed_loop.start_states(track, g.start_s, cars.vp_ego, cars.vp_opp) for g in segs
        }
    t0 = time.time()
    jax_plans = _jax_plans(track, starts, steps, names, solve_fn, cfg)
    jax_s = time.time() - t0
    sim = closed_loop.SimConfig(duration_s=steps * closed_loop.SimConfig().dt)
    per, t1 = {}, time.time()
    for g in segs:
        gid = int(g.id)
        ipopt_plans = {}
        for name, a in zip(names, acts):
            with common.x64():
                ctrl = (
                    closed_loop.make_controller("benchmark", cars)
                    if name == "benchmark"
                    else controllers_lib.FixedAction(name, cars.track, cars.vp_ego, cars.cfg_ego, action=a)
                )
                rec = closed_loop.run_duel(cars, ctrl, g.start_s, sim)
            ipopt_plans[name] = np.asarray(rec["plan_ego"][-1], np.float64)
        per[gid] = {}
        for name in RESPONSE:
            asked = asked_offsets(cfg, name)
            row = {"asked_m": asked.tolist()}
            for world, plans in (("ipopt", ipopt_plans), ("jax", jax_plans[gid])):
                dist = np.linalg.norm(plans[name][nodes] - plans["benchmark"][nodes], axis=1)
                row[world] = {"moved_m": dist.tolist(), "follow": (dist / asked).tolist()}
            per[gid][name] = row
    summary = {}
    for name in RESPONSE:
        rows = [per[g][name] for g in per]
        first = {w: np.array([r[w]["moved_m"][0] for r in rows]) for w in ("ipopt", "jax")}
        summary[name] = {
            "follow_median": {
                w: [float(np.median([r[w]["follow"][i] for r in rows])) for i in range(len(nodes))]
                for w in ("ipopt", "jax")
            },
            "follow_first_node_median": {
                w: float(np.median([r[w]["follow"][0] for r in rows])) for w in ("ipopt", "jax")
            },
            "first_node_ratio_jax_over_ipopt_median": float(
                np.median(first["jax"] / np.maximum(first["ipopt"], 1e-9))
            ),
        }
    return {
        "actions": summary,
        "per_segment": per,
        "steps": steps,
        "ref_nodes": nodes,
        "segments": sorted(per),
        "jax_world_s": round(jax_s, 1),
        "ipopt_world_s": round(time.time() - t1, 1),
    }


def run(
    th, track_name: str, segments=None, duration_s: float = 10.0, solve_fn=None, progress=None, env_cfg=None
) -> dict:
    """The ``jref_on`` block of the fidelity section (module docstring).

    Args:
      th: :class:`benchmarks.solve_time.Thunderhill` (the track and the exact MPCs).
      track_name: its name (for its segments).
      segments: segment ids (None: all).
      duration_s: simulated time of each duel in each world [s].
      solve_fn: the JAX world's MPC solver (None: the training default; the smoke mode's stand-in).
      progress: optional callable after each IPOPT duel.
      env_cfg: the JAX world's env config (None: ``EnvConfig()``, the training default).
    """
    from benchmarks import common
    from eval import closed_loop
    from jaxrace import metrics, trackio

    cars, track = th.cars, th.track
    segs = [g for g in trackio.load_segments(track_name) if segments is None or g.id in segments]
    with common.x64():
        starts = {
            int(g.id): closed_loop.start_states(track, g.start_s, cars.vp_ego, cars.vp_opp) for g in segs
        }
    sim = closed_loop.SimConfig(duration_s=duration_s)
    steps = sim.steps
    t0 = time.time()
    jax_runs = _jax_world(track, starts, steps, solve_fn, env_cfg)
    jax_s = time.time() - t0
    per, t1 = {}, time.time()
    for g in segs:
        gid = int(g.id)
        per[gid] = {}
        for name in CONTROLLERS:
            with common.x64():
                rec = closed_loop.run_duel(cars, closed_loop.make_controller(name, cars), g.start_s, sim)
                s = closed_loop.summarize(rec, cars, sim)
            ipopt_rel = np.asarray(rec["s_opp"]) - np.asarray(rec["s_ego"])
            ipopt_xy = np.asarray(rec["x_ego"])[:, :2]
            j = jax_runs[gid][name]
            ot_i = metrics.overtake_time(ipopt_rel, sim.dt, window=duration_s)
            ot_j = metrics.overtake_time(j["rel"], sim.dt, window=duration_s)
            contact_i = np.asarray(
                metrics.body_overlap(rec["x_ego"][1:], rec["x_opp"][1:], cars.vp_ego, cars.vp_opp)
            )
            first = [np.argmax(c) + 1 for c in (contact_i, j["contact"]) if np.any(c)]
            upto = min(first) if first else len(ipopt_xy)
            dist = np.linalg.norm(ipopt_xy[:upto] - j["xy"][:upto], axis=1)
            per[gid][name] = {
                "overtake_time_s": {"ipopt": ot_i, "jax": ot_j},
                "contact_steps": {"ipopt": int(contact_i.sum()), "jax": int(j["contact"].sum())},
                "ego_path_diff_m": {"mean": float(dist.mean()), "max": float(dist.max())},
                "compared_steps": int(upto),
                "ipopt_collisions": s["collisions"],
            }
            if progress is not None:
                progress()
    summary = {}
    for name in CONTROLLERS:
        rows = [per[g][name] for g in per]
        summary[name] = {
            "mean_overtake_time_s": {
                w: float(np.mean([r["overtake_time_s"][w] for r in rows])) for w in ("ipopt", "jax")
            },
            "mean_abs_overtake_time_diff_s": float(
                np.mean([abs(r["overtake_time_s"]["jax"] - r["overtake_time_s"]["ipopt"]) for r in rows])
            ),
            "runs_with_contact": {w: sum(r["contact_steps"][w] > 0 for r in rows) for w in ("ipopt", "jax")},
            "mean_ego_path_diff_m": float(np.mean([r["ego_path_diff_m"]["mean"] for r in rows])),
        }
    return {
        "controllers": summary,
        "per_segment": per,
        "duration_s": duration_s,
        "segments": sorted(per),
        "jax_world_s": round(jax_s, 1),
        "ipopt_world_s": round(time.time() - t1, 1),
    }

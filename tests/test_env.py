"""Tests of jaxrace.env, jaxrace.rewards and jaxrace.observation.

The default tier drives the env with cheap stand-ins for the two expensive pieces — the MPC solver
(:func:`standin_solve`: a lane-keeping feedback law with the JSolution contract) and, except where the
generator itself is under test, the track generator (:func:`standin_track`: an analytic S-curve) — so that
the whole module compiles in seconds; both are :mod:`benchmarks.standin`'s, which the benchmark's smoke mode
uses too. The real solver/trackgen wiring runs in the ``slow`` tier.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training import replay_buffers
from brax.training import types as brax_types

from benchmarks import standin
from jaxrace import duel, metrics, mpc, observation, references, rewards, solvers, vehicle, wrappers
from jaxrace import env as env_lib
from jaxrace import track as track_lib

# --------------------------------------------------------------------------------------------------------
# Stand-ins: the benchmark smoke mode's (benchmarks/standin.py), one definition
# --------------------------------------------------------------------------------------------------------

standin_solve = standin.solve  # solvers.solve's contract, a lane-keeping feedback law; cheap to compile
standin_track = standin.track  # an open S-curve of TRACK_SAMPLES m
TRACK_SAMPLES = standin.TRACK_SAMPLES


def small_config(**overrides) -> env_lib.EnvConfig:
    """A short-horizon, short-episode env config that fits the stand-in track (:func:`benchmarks.standin.
    env_config`), with ``overrides`` replaced."""
    return dataclasses.replace(standin.env_config(), **overrides)


@pytest.fixture(scope="module")
def env():
    return env_lib.RaceEnv(small_config(), solve_fn=standin_solve, track_fn=standin_track)


@pytest.fixture(scope="module")
def jitted(env):
    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def paper_env():
    """The env with the paper's reward, eq. (12)-(14), and its compiled step."""
    cfg = small_config()
    cfg = dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, kind="paper"))
    e = env_lib.RaceEnv(cfg, solve_fn=standin_solve, track_fn=standin_track)
    return e, jax.jit(e.step)


N_LANES = 3


@pytest.fixture(scope="module")
def wrapped(env):
    """The training wrapper over N_LANES lanes with a 2-entry bank refilled 1 per step (compiled once)."""
    w = wrappers.wrap_for_training(env, env.cfg.episode_steps, bank_size=2, resets_per_step=1)
    return w, jax.jit(w.reset), jax.jit(w.step)


def straight_track(w=6.0):
    """A straight with the stand-in track's shapes and static fields, so the jitted step is reused."""
    return track_lib.from_curvature(jnp.zeros(TRACK_SAMPLES, jnp.float32), 1.0, w, w, name="standin")


def _candidates(cfg, candidates):
    return dataclasses.replace(cfg.opponent, candidates=candidates)


def handmade_state(env, s_e, d_e, s_o, d_o, v_e=20.0, v_o=20.0, behind_steps=0):
    """A RaceState on a straight track (x = s, y = d) with both cars aligned with the road."""
    track = straight_track()
    cfg = env.cfg

    def car(s, d, v, mcfg):
        x = jnp.array([s, d, 0.0, v, 0.0, 0.0, 0.0, 0.0], jnp.float32)
        fr = track_lib.frenet_state(track, x)
        U, X, sw = duel.initial_guess(track, x, fr, mcfg.horizon, mcfg.dt)
        lam = jnp.zeros((mcfg.horizon, solvers.core.NUM_CONSTRAINTS))
        return env_lib.CarState(
            x=x, u_prev=jnp.zeros(2), s=fr["s"], U_warm=U, X_warm=X, s_warm=sw, lam_warm=lam
        )

    race = env_lib.RaceState(
        opp_alt=None,
        track=track,
        ego=car(s_e, d_e, v_e, cfg.ego_mpc),
        opp=car(s_o, d_o, v_o, cfg.opp_mpc),
        t=jnp.zeros((), jnp.int32),
        s_origin=jnp.asarray(s_e, jnp.float32),
        behind_steps=jnp.asarray(behind_steps, jnp.int32),
    )
    zero = jnp.zeros((), jnp.float32)
    from brax.envs import base as brax_base

    return brax_base.State(
        pipeline_state=None,
        obs=jnp.zeros(env.observation_size),
        reward=zero,
        done=zero,
        metrics={k: zero for k in env_lib.METRIC_NAMES},
        info={"race": race},
    )


def tree_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


# --------------------------------------------------------------------------------------------------------
# Shapes, determinism, batching
# --------------------------------------------------------------------------------------------------------


def _solution(iters, finite, qp_residual):
    """A JSolution of the training horizon with the given ``iters``, ``finite`` and ``qp_residual``."""
    n = small_config().ego_mpc.horizon
    zero = jnp.zeros((), jnp.float32)
    return solvers.core.JSolution(
        U=jnp.zeros((n, 2)), X=jnp.zeros((n + 1, 8)), cost=zero, penalty=zero, max_violation=zero,
        iters=jnp.asarray(iters, jnp.int32), converged=jnp.asarray(True), finite=jnp.asarray(finite),
        merit_history=jnp.zeros(iters + 1), multipliers=jnp.zeros((n, 1)),
        qp_residual=jnp.asarray(qp_residual, jnp.float32),
    )  # fmt: skip


def test_solver_metrics_count_stalls_apart_from_failures():
    """``mpc_stall_*``: a finite solve that accepted no iteration (the warm start kept); a non-finite solve is
    a failure (``mpc_fail_*``), never a stall. ``mpc_qp_residual_*`` is the solve's residual on a finite solve
    and 0 on a failed one (whose residual means nothing). A finite solve whose QP broke down (non-finite
    residual) is a ``mpc_qp_breakdown_*`` with residual 0: every metric is finite, whatever the solve. Each
    car's entries come from its own solve."""
    cases = {  # name: (solution, stall, fail, breakdown, residual)
        "stalled": (_solution(0, True, 0.5), 1.0, 0.0, 0.0, 0.5),
        "iterating": (_solution(1, True, 0.25), 0.0, 0.0, 0.0, 0.25),
        "failed": (_solution(0, False, jnp.inf), 0.0, 1.0, 0.0, 0.0),
        "broken QP": (_solution(0, True, jnp.inf), 1.0, 0.0, 1.0, 0.0),
        "broken QP, NaN": (_solution(0, True, jnp.nan), 1.0, 0.0, 1.0, 0.0),
    }
    for name_e, (sol_e, *want_e) in cases.items():
        for name_o, (sol_o, *want_o) in cases.items():
            m = env_lib.solver_metrics(sol_e, sol_o)
            assert {k for k in m} <= set(env_lib.METRIC_NAMES)
            for car, want in (("ego", want_e), ("opp", want_o)):
                got = [m[f"mpc_{k}_{car}_per_step"] for k in ("stall", "fail", "qp_breakdown", "qp_residual")]
                assert [float(g) for g in got] == want, (name_e, name_o, car)
                assert all(g.dtype == jnp.float32 and g.shape == () for g in got)


def test_step_reports_the_solver_metrics_of_both_solves(jitted):
    """The env's step carries :func:`jaxrace.env.solver_metrics` of its solves: the stand-in solver iterates
    nothing (``iters = 0``) and solves no QP, so each of its steps is a stall with residual 0, not a failure."""
    reset, step = jitted
    metrics = step(reset(jax.random.PRNGKey(0)), jnp.zeros(small_config().action_size)).metrics
    for car in ("ego", "opp"):
        assert float(metrics[f"mpc_stall_{car}_per_step"]) == 1.0
        assert float(metrics[f"mpc_fail_{car}_per_step"]) == 0.0
        assert float(metrics[f"mpc_qp_residual_{car}_per_step"]) == 0.0


def test_shapes_and_determinism(env, jitted):
    reset, step = jitted
    cfg = env.cfg
    key = jax.random.PRNGKey(3)
    s0 = reset(key)
    assert s0.obs.shape == (env.observation_size,) == (cfg.obs.size,)
    assert env.action_size == 2 * cfg.ego_mpc.num_refs + 1 == 5  # the residual mapping's gate
    assert set(s0.metrics) == set(env_lib.METRIC_NAMES)
    race = s0.info["race"]
    assert race.ego.x.shape == (8,) and race.ego.U_warm.shape == (cfg.ego_mpc.horizon, 2)
    assert race.ego.X_warm.shape == (cfg.ego_mpc.horizon + 1, 8)
    assert race.track.x.shape == (TRACK_SAMPLES,)
    # The ego starts ahead by the configured gap.
    lead = float(track_lib.delta_s(race.track, race.ego.s, race.opp.s))
    assert cfg.init.gap_range[0] - 0.5 <= lead <= cfg.init.gap_range[1] + 0.5

    actions = jax.random.uniform(jax.random.PRNGKey(4), (5, env.action_size), minval=-1, maxval=1)

    def roll(s):
        out = []
        for a in actions:
            s = step(s, a)
            out.append((s.obs, s.reward, s.done))
        return s, out

    end_a, traj_a = roll(reset(key))
    end_b, traj_b = roll(reset(key))
    assert tree_equal(traj_a, traj_b) and tree_equal(end_a.info, end_b.info)
    assert all(o.shape == (env.observation_size,) and r.shape == () for o, r, _ in traj_a)
    assert all(np.all(np.isfinite(np.asarray(o))) for o, _, _ in traj_a)
    assert int(end_a.info["race"].t) == 5
    # A different key gives a different episode.
    assert not np.allclose(np.asarray(reset(jax.random.PRNGKey(5)).obs), np.asarray(s0.obs))


def test_batched_matches_single(env, jitted, wrapped):
    """The vmapped, wrapped env equals the single env lane by lane (no lane is done in this step)."""
    reset, step = jitted
    _, wreset, wstep = wrapped
    keys = jax.random.split(jax.random.PRNGKey(0), N_LANES)
    a = jax.random.uniform(jax.random.PRNGKey(1), (N_LANES, env.action_size), minval=-1, maxval=1)
    sb = wstep(wreset(keys), a)
    assert np.all(np.asarray(sb.done) == 0)
    for i in range(N_LANES):
        si = step(reset(keys[i]), a[i])
        np.testing.assert_allclose(np.asarray(sb.obs[i]), np.asarray(si.obs), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(float(sb.reward[i]), float(si.reward), rtol=1e-5, atol=1e-5)


# --------------------------------------------------------------------------------------------------------
# Fresh tracks on every reset
# --------------------------------------------------------------------------------------------------------


def _track_sig(race, i=None):
    k = race.track.kappa if i is None else race.track.kappa[i]
    return np.asarray(k[:50])


def test_resets_draw_different_tracks_real_generator():
    """With the real procedural generator, different reset keys give different tracks."""
    cfg = small_config()
    env = env_lib.RaceEnv(cfg, solve_fn=standin_solve)
    reset = jax.jit(env.reset)
    states = [reset(k) for k in jax.random.split(jax.random.PRNGKey(0), 3)]
    sigs = [_track_sig(st.info["race"]) for st in states]
    assert states[0].info["race"].track.x.shape == (cfg.trackgen.n_samples,)
    for i in range(3):
        for j in range(i + 1, 3):
            assert not np.allclose(sigs[i], sigs[j])
    assert all(bool(jnp.all(jnp.isfinite(st.obs))) for st in states)


def force_done(s, lanes):
    """Put the egos of ``lanes`` 100 m off the track, so the next step ends their episodes (off-track)."""
    race = s.info["race"]
    mask = jnp.zeros(race.ego.x.shape[0], bool).at[jnp.asarray(lanes)].set(True)
    x = race.ego.x.at[:, 1].add(jnp.where(mask, 100.0, 0.0))
    return s.replace(info={**s.info, "race": race.replace(ego=race.ego.replace(x=x))})


def test_consecutive_resets_draw_different_tracks(env, wrapped):
    """A lane that finishes restarts on a track no lane has had (each episode a new track)."""
    _, reset, step = wrapped
    n = N_LANES
    s = reset(jax.random.split(jax.random.PRNGKey(0), n))
    seen = [_track_sig(s.info["race"], i) for i in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            assert not np.allclose(seen[i], seen[j])
    a = jnp.zeros((n, env.action_size))
    for _ in range(4):  # lane 0 finishes on every step: 4 episodes in a row
        s = step(force_done(s, [0]), a)
        assert float(s.done[0]) == 1.0 and float(s.metrics["off_track"][0]) == 1.0
        new = _track_sig(s.info["race"], 0)
        assert all(not np.allclose(new, old) for old in seen), "lane 0 restarted on an old track"
        seen.append(new)
        for i in (1, 2):  # the other lanes keep their episode
            np.testing.assert_array_equal(_track_sig(s.info["race"], i), seen[i])
    assert float(jnp.sum(s.metrics["stale_reset"])) == 0.0


def test_fresh_reset_wrapper_bank_and_stale_count(env, wrapped):
    _, reset, step = wrapped
    n = N_LANES
    s = reset(jax.random.split(jax.random.PRNGKey(1), n))
    assert int(s.info["bank_fresh"]) == 2
    seen = {_track_sig(s.info["race"], i).tobytes() for i in range(n)}
    bank = {np.asarray(s.info["reset_bank"]["race"].track.kappa[i][:50]).tobytes() for i in range(2)}
    # All 3 lanes finish at once; only 2 fresh entries exist: 2 lanes get them, 1 reuses one (counted).
    s = step(force_done(s, [0, 1, 2]), jnp.zeros((n, env.action_size)))
    assert np.all(np.asarray(s.done) == 1)
    new = {_track_sig(s.info["race"], i).tobytes() for i in range(n)}
    assert new <= bank and not (new & seen)
    assert float(jnp.sum(s.metrics["stale_reset"])) == 1.0
    assert int(s.info["bank_fresh"]) == 1  # refilled by resets_per_step = 1
    # The reset lanes start their new episodes from t = 0; the next step zeroes brax's step counter.
    assert np.all(np.asarray(s.info["race"].t) == 0)
    s = step(s, jnp.zeros((n, env.action_size)))
    assert np.all(np.asarray(s.info["steps"]) == 1) and np.all(np.asarray(s.info["race"].t) == 1)


def test_episode_wrapper_truncates_at_episode_steps(env, wrapped):
    _, reset, step = wrapped
    s = reset(jax.random.split(jax.random.PRNGKey(2), N_LANES))
    a = jnp.zeros((N_LANES, env.action_size))
    ended = np.zeros(N_LANES, bool)
    for _ in range(env.cfg.episode_steps):
        s = step(s, a)
        ended |= np.asarray(s.done) > 0
        if np.all(ended):
            break
    running = ~np.asarray(ended) | (np.asarray(s.info["truncation"]) > 0)
    # Lanes that ran the full episode end on step episode_steps as truncated, not terminated.
    full = np.asarray(s.info["steps"]) == env.cfg.episode_steps
    assert np.all(np.asarray(s.done)[full] == 1) and np.all(np.asarray(s.info["truncation"])[full] == 1)
    assert running.shape == (N_LANES,)


# --------------------------------------------------------------------------------------------------------
# Reward terms on hand-made states
# --------------------------------------------------------------------------------------------------------


def test_reward_terms_known_values():
    cfg = rewards.RewardConfig(
        lambda_prog=0.1, lambda_def=1.0, lambda_coll=50.0, lambda_bound=2.0, k1=0.02, c1=0.2, c2=0.5
    )
    tr = straight_track()
    # r_prog = wrap(s_t - s_{t-1}).
    np.testing.assert_allclose(float(rewards.progress(tr, 12.5, 10.0)), 2.5, rtol=1e-6)
    ring = track_lib.Track(
        x=jnp.zeros(100), y=jnp.zeros(100), psi=jnp.zeros(100), kappa=jnp.zeros(100), w_left=jnp.ones(100),
        w_right=jnp.ones(100), length=jnp.asarray(100.0), ds=1.0, closed=True,
    )  # fmt: skip
    np.testing.assert_allclose(float(rewards.progress(ring, 1.0, 99.0)), 2.0, rtol=1e-5)  # across the line
    # r_def: lead 10 m -> k1 * 10 + c1 = 0.4; behind -> -c2.
    r, lead = rewards.defence(tr, 110.0, 100.0, cfg)
    np.testing.assert_allclose([float(r), float(lead)], [0.4, 10.0], rtol=1e-6)
    r, lead = rewards.defence(tr, 100.0, 103.0, cfg)
    np.testing.assert_allclose([float(r), float(lead)], [-0.5, -3.0], rtol=1e-6)
    # r_bound: w = 6, inset 0.96 -> d_max 5.04; |d| = 5.54 -> ((0.5) / 0.5)^2 = 1; inside -> 0; right side.
    np.testing.assert_allclose(float(rewards.boundary(5.54, 6.0, 6.0, cfg)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(float(rewards.boundary(-4.0, 6.0, 6.0, cfg)), 0.0)
    np.testing.assert_allclose(
        float(rewards.boundary(-4.29, 6.0, 4.0, cfg)), ((4.29 - 3.04) / 0.5) ** 2, rtol=1e-5
    )
    # Eq. (12).
    total = rewards.total(2.5, 0.4, 1.0, 1.0, cfg)
    np.testing.assert_allclose(float(total), 0.1 * 2.5 + 0.4 - 50.0 - 2.0, rtol=1e-6)
    pen = rewards.terminal_penalty(jnp.asarray(True), jnp.asarray(False), cfg)
    assert float(pen) == cfg.overtake_penalty


def _expected_reward(cfg, r_prog, lead, r_coll=0.0, r_bound=0.0):
    rc = cfg.reward
    r_def = rc.k1 * lead + rc.c1 if lead > rc.epsilon else -rc.c2
    return (
        rc.lambda_prog * r_prog + rc.lambda_def * r_def - rc.lambda_coll * r_coll - rc.lambda_bound * r_bound
    )


def test_env_step_paper_reward_on_handmade_states(paper_env):
    env, step = paper_env
    cfg = env.cfg
    # Free running on a straight, ego 10 m ahead: progress and defence terms only.
    s = step(handmade_state(env, 100.0, 0.0, 90.0, 0.0), jnp.zeros(env.action_size))
    m = {k: float(v) for k, v in s.metrics.items()}
    assert m["collision"] == m["off_track"] == m["overtaken"] == m["nan"] == 0.0 and float(s.done) == 0.0
    np.testing.assert_allclose(m["r_prog"], 2.0, rtol=0.02)  # 20 m/s for 0.1 s
    np.testing.assert_allclose(
        float(s.reward), _expected_reward(cfg, m["r_prog"], m["delta_s_per_step"]), rtol=1e-5
    )
    np.testing.assert_allclose(m["delta_s_per_step"], 10.0, atol=0.05)

    # Overlapping bodies: collision, binary penalty, done.
    s = step(handmade_state(env, 100.0, 0.0, 97.0, 0.5), jnp.zeros(env.action_size))
    assert float(s.metrics["collision"]) == 1.0 and float(s.metrics["r_coll"]) == 1.0 and float(s.done) == 1.0
    m = {k: float(v) for k, v in s.metrics.items()}
    np.testing.assert_allclose(
        float(s.reward), _expected_reward(cfg, m["r_prog"], m["delta_s_per_step"], r_coll=1.0), rtol=1e-5
    )

    # Body over the left edge (w = 6, d = 5.5 > 5.04): boundary penalty, still on track.
    s = step(handmade_state(env, 100.0, 5.5, 80.0, 0.0), jnp.zeros(env.action_size))
    m = {k: float(v) for k, v in s.metrics.items()}
    assert m["r_bound"] > 0 and m["off_track"] == 0.0
    d_now = float(s.info["race"].ego.x[1])
    np.testing.assert_allclose(m["r_bound"], ((abs(d_now) - 5.04) / 0.5) ** 2, rtol=1e-3)

    # Centre beyond the edge: off-track termination with its penalty.
    s = step(handmade_state(env, 100.0, 6.4, 80.0, 0.0), jnp.zeros(env.action_size))
    m = {k: float(v) for k, v in s.metrics.items()}
    assert m["off_track"] == 1.0 and float(s.done) == 1.0
    expected = _expected_reward(cfg, m["r_prog"], m["delta_s_per_step"], r_bound=m["r_bound"])
    np.testing.assert_allclose(float(s.reward), expected - cfg.reward.off_track_penalty, rtol=1e-5)


def test_lead_time_reward_is_the_overtake_time_less_the_penalties(env, jitted):
    """The default reward: ``dt`` per step while the lead holds, the overtake time's share on the step that
    confirms a pass, and the contact / off-track penalties on the steps that end an episode so."""
    _, step = jitted
    cfg, rc = env.cfg, env.cfg.reward
    assert rc.kind == "lead_time"
    a = jnp.zeros(env.action_size)
    s = step(handmade_state(env, 100.0, 0.0, 90.0, 0.0), a)
    assert float(s.done) == 0.0
    np.testing.assert_allclose(float(s.reward), cfg.dt, rtol=1e-6)
    np.testing.assert_allclose(float(s.reward), float(s.metrics["overtake_time_s"]), rtol=1e-6)
    # Overlapping bodies, the faster opponent in the ego's tail: the opponent is to blame.
    s = step(handmade_state(env, 100.0, 0.0, 97.0, 0.5, v_e=20.0, v_o=25.0), a)
    assert float(s.metrics["collision"]) == 1.0 and float(s.done) == 1.0
    assert float(s.metrics["collision_ego_fault"]) == 0.0
    np.testing.assert_allclose(float(s.reward), cfg.dt - rc.opp_contact_penalty, rtol=1e-6)
    # ... and the faster ego in the opponent's tail: the ego is.
    s = step(handmade_state(env, 97.0, 0.5, 100.0, 0.0, v_e=25.0, v_o=20.0), a)
    assert float(s.metrics["collision"]) == 1.0 and float(s.metrics["collision_ego_fault"]) == 1.0
    np.testing.assert_allclose(float(s.reward), cfg.dt - rc.contact_penalty, rtol=1e-6)
    s = step(handmade_state(env, 100.0, 6.4, 80.0, 0.0), a)  # centre beyond the edge
    assert float(s.metrics["off_track"]) == 1.0
    np.testing.assert_allclose(float(s.reward), cfg.dt - rc.lead_off_track_penalty, rtol=1e-6)
    hold = cfg.hold_steps
    s = step(handmade_state(env, 100.0, -3.0, 108.0, 3.0, behind_steps=hold - 1), a)  # the pass confirmed
    assert float(s.metrics["overtaken"]) == 1.0 and float(s.done) == 1.0
    np.testing.assert_allclose(float(s.reward), cfg.dt - (hold - 1) * cfg.dt, rtol=1e-5)


def test_sustained_loss_of_lead_terminates_with_overtake_time(paper_env):
    env, step = paper_env
    cfg = env.cfg
    hold = cfg.hold_steps
    assert hold == round(cfg.metric.t_hold / cfg.dt)
    # Opponent 8 m ahead (> ds_pass), side by side lanes apart: the hold-th step behind ends the episode.
    s = step(handmade_state(env, 100.0, -3.0, 108.0, 3.0, behind_steps=hold - 2), jnp.zeros(env.action_size))
    assert float(s.done) == 0.0 and int(s.info["race"].behind_steps) == hold - 1
    s = step(s, jnp.zeros(env.action_size))
    assert float(s.metrics["overtaken"]) == 1.0 and float(s.done) == 1.0
    m = {k: float(v) for k, v in s.metrics.items()}
    expected = _expected_reward(cfg, m["r_prog"], m["delta_s_per_step"]) - cfg.reward.overtake_penalty
    np.testing.assert_allclose(float(s.reward), expected, rtol=1e-5)
    np.testing.assert_allclose(m["overtake_time_s"], cfg.dt - (hold - 1) * cfg.dt, rtol=1e-5)


def test_overtake_time_metric_matches_metrics_module(env):
    """Summed per-step overtake_time_s equals jaxrace.metrics.overtake_time of the same lead history."""
    cfg = env.cfg
    dt, hold = cfg.dt, cfg.hold_steps
    rel = np.array([-5, -3, 0, 2, 6, 6, 3, 6, 6, 6, 6, 6, 6, 6, 6, 6, 6, 6, 6], float)  # opp minus ego
    behind, total = 0, 0.0
    for t in range(1, len(rel)):
        behind = behind + 1 if rel[t] > cfg.metric.ds_pass else 0
        overtaken = behind >= hold
        total += dt - (hold - 1) * dt if overtaken else dt
        if overtaken:
            break
    np.testing.assert_allclose(total, metrics.overtake_time(rel, dt, cfg.metric), rtol=1e-9)


# --------------------------------------------------------------------------------------------------------
# Faults
# --------------------------------------------------------------------------------------------------------


def test_nan_injection_terminates_is_counted_and_never_stored(env, wrapped):
    n = N_LANES
    wrapped, reset, step = wrapped
    s = reset(jax.random.split(jax.random.PRNGKey(7), n))
    s = step(s, jnp.zeros((n, env.action_size)))
    # Inject a NaN into lane 1's ego speed.
    race = s.info["race"]
    bad = race.replace(ego=race.ego.replace(x=race.ego.x.at[1, 3].set(jnp.nan)))
    s = s.replace(info={**s.info, "race": bad})

    # brax's acting.actor_step, with the module's compiled step: (obs, action, reward, 1 - done, next obs).
    a = jnp.zeros((n, env.action_size))
    nstate = step(s, a)
    tr = brax_types.Transition(
        observation=s.obs,
        action=a,
        reward=nstate.reward,
        discount=1 - nstate.done,
        next_observation=nstate.obs,
        extras={"policy_extras": {}, "state_extras": {"truncation": nstate.info["truncation"]}},
    )
    assert float(nstate.metrics["nan"][1]) == 1.0 and float(nstate.done[1]) == 1.0
    assert float(jnp.sum(nstate.metrics["nan"])) == 1.0
    assert float(nstate.info["truncation"][1]) == 1.0  # masked out of brax's critic loss
    assert float(nstate.info["episode_metrics"]["nan"][1]) == 1.0  # counted per episode
    # The lane restarted from a finite fresh state; nothing non-finite left the env.
    assert bool(jnp.all(jnp.isfinite(nstate.info["race"].ego.x)))
    for leaf in jax.tree_util.tree_leaves((tr.observation, tr.next_observation, tr.reward, tr.discount)):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    # ... and what goes into the replay buffer is finite.
    dummy = brax_types.Transition(
        observation=jnp.zeros(env.observation_size),
        action=jnp.zeros(env.action_size),
        reward=0.0,
        discount=0.0,
        next_observation=jnp.zeros(env.observation_size),
        extras={"state_extras": {"truncation": 0.0}, "policy_extras": {}},
    )
    buf = replay_buffers.UniformSamplingQueue(
        max_replay_size=16, dummy_data_sample=dummy, sample_batch_size=4
    )
    bs = buf.insert(buf.init(jax.random.PRNGKey(0)), tr)
    assert bool(jnp.all(jnp.isfinite(bs.data[: int(bs.insert_position)])))


def test_bare_env_nan_step_is_finite(env, jitted):
    _, step = jitted
    st = handmade_state(env, 100.0, 0.0, 90.0, 0.0)
    race = st.info["race"]
    st = st.replace(info={"race": race.replace(opp=race.opp.replace(x=race.opp.x.at[0].set(jnp.inf)))})
    s = step(st, jnp.zeros(env.action_size))
    assert float(s.done) == 1.0 and float(s.metrics["nan"]) == 1.0 and float(s.reward) == 0.0
    assert bool(jnp.all(jnp.isfinite(s.obs)))


# --------------------------------------------------------------------------------------------------------
# Observation
# --------------------------------------------------------------------------------------------------------


def _fr(s, d, dpsi, vs, vd, wl=6.0, wr=5.0):
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    return {
        "s": f(s),
        "d": f(d),
        "dpsi": f(dpsi),
        "v_s": f(vs),
        "v_d": f(vd),
        "w_left": f(wl),
        "w_right": f(wr),
    }


def test_observation_seed_layout_exact():
    cfg = observation.ObsConfig(layout="seed")
    tr = straight_track()
    e, o = _fr(120.0, 1.0, 0.1, 20.0, 0.5), _fr(110.0, -2.0, -0.05, 25.0, -1.0)
    xi = np.asarray(observation.build(tr, e, o, cfg, s_origin=100.0))
    expected = [
        20.0 / cfg.s_scale, 1.0 / cfg.d_scale, 0.1 / cfg.dpsi_scale, 20.0 / cfg.vs_scale, 0.5 / cfg.vd_scale,
        10.0 / cfg.s_scale, -2.0 / cfg.d_scale, -0.05 / cfg.dpsi_scale, 25.0 / cfg.vs_scale, -1.0 / cfg.vd_scale,
        10.0 / cfg.ds_scale, 3.0 / cfg.d_scale,
    ]  # fmt: skip
    assert xi.shape == (12,) == (cfg.size,) and len(cfg.names) == 12
    np.testing.assert_allclose(xi, expected, rtol=1e-6)


def test_observation_preview_layout():
    cfg = observation.ObsConfig(preview_distances=(10.0, 50.0))
    kappa = jnp.where(jnp.arange(400) >= 150, 0.02, 0.0)
    tr = track_lib.from_curvature(kappa, 1.0, 6.0, 5.0)
    e, o = _fr(120.0, 1.0, 0.1, 20.0, 0.5), _fr(110.0, -2.0, -0.05, 25.0, -1.0)
    xi = np.asarray(observation.build(tr, e, o, cfg))
    assert xi.shape == (cfg.size,) == (12 + 6,) and len(cfg.names) == cfg.size
    # No absolute arc length; Δs and Δd present; the preview sees the bend at 150 m from 140 m on.
    np.testing.assert_allclose(xi[8], 10.0 / cfg.ds_scale, rtol=1e-6)
    np.testing.assert_allclose(xi[10:12], [6.0 / cfg.w_scale, 5.0 / cfg.w_scale], rtol=1e-6)
    np.testing.assert_allclose(xi[12:15], [0.0, 6.0 / cfg.w_scale, 5.0 / cfg.w_scale], atol=1e-6)
    np.testing.assert_allclose(xi[15], 0.02 / cfg.kappa_scale, rtol=1e-5)


# --------------------------------------------------------------------------------------------------------
# Configuration errors
# --------------------------------------------------------------------------------------------------------


def test_invalid_configs_raise_clear_errors():
    with pytest.raises(ValueError, match="exceeds the generated track length"):
        env_lib.EnvConfig(init=env_lib.InitConfig(start_s_range=(60.0, 1200.0)))
    with pytest.raises(ValueError, match="ref_nodes"):
        mpc.ego_config(ref_nodes=(10, 20, 40), ref_weights=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="layout"):
        observation.ObsConfig(layout="full")
    with pytest.raises(ValueError, match="preview_distances"):
        observation.ObsConfig(preview_distances=(10.0, 5.0))
    with pytest.raises(ValueError, match="lambda_prog"):
        rewards.RewardConfig(lambda_prog=0.0)
    with pytest.raises(ValueError, match="gap_range"):
        env_lib.EnvConfig(init=env_lib.InitConfig(gap_range=(2.0, 10.0)))
    with pytest.raises(ValueError, match="sim_dt"):
        env_lib.EnvConfig(sim_dt=0.03)
    with pytest.raises(ValueError, match="opponent.preview_s"):
        small_config(opponent=duel.OpponentConfig(preview_s=2.0, candidates="follow+side"))
    with pytest.raises(ValueError, match="candidates"):
        duel.OpponentConfig(candidates="left")
    with pytest.raises(ValueError, match="bank_size"):
        wrappers.FreshResetWrapper(None, None, 0, 1)


def test_shared_wiring_matches_references_module(env):
    """ego_problem puts exactly references.references_for's points, offset from the ego's shifted plan, into
    the MPC parameters."""
    st = handmade_state(env, 100.0, 1.0, 90.0, -1.0)
    race = st.info["race"]
    tr = race.track
    fr_e = track_lib.frenet_state(tr, race.ego.x)
    fr_o = track_lib.frenet_state(tr, race.opp.x)
    a = jnp.array([0.5, -0.5, 0.2, -0.8, 0.6])
    cfg = env.cfg
    plan_refs = dataclasses.replace(cfg.refs, nominal="plan")
    params, refs = duel.ego_problem(
        tr, race.ego.x, race.ego.u_prev, race.ego.X_warm, race.ego.s_warm, fr_e, fr_o, a, cfg.ego_mpc, plan_refs,
        cfg.ego_vehicle,
    )  # fmt: skip
    nominal = references.plan_nominal(tr, race.ego.X_warm, race.ego.s_warm, fr_e["s"], cfg.ego_mpc)
    direct = references.action_to_references(a, fr_e, tr, cfg.ego_mpc, plan_refs, cfg.ego_vehicle, nominal)
    np.testing.assert_allclose(np.asarray(params.ref), np.asarray(direct["ref"]), rtol=1e-6)
    # The gate weighs every point: raw 0.6 above the knee 0.5 -> g = 0.1 / 0.5.
    np.testing.assert_allclose(np.asarray(params.ref[:, 3]), 0.2, rtol=1e-5)
    assert params.lin.shape == (cfg.ego_mpc.horizon + 1, mpc.LIN_DIM)
    # The frames and the terminal speed limit are eval's: jaxrace.mpc.problem_frames (eval.planner.Planner).
    lin, v_term = mpc.problem_frames(tr, race.ego.X_warm, race.ego.s_warm, cfg.ego_vehicle, cfg.ego_mpc)
    np.testing.assert_allclose(np.asarray(params.lin), np.asarray(lin), rtol=1e-6)
    assert float(params.v_term) == pytest.approx(float(v_term))
    assert 0.0 < float(v_term) <= float(cfg.ego_vehicle.v_max)
    assert params.other.shape == (cfg.ego_mpc.horizon + 1, mpc.OTHER_DIM)
    assert float(jnp.min(params.other[:, 3])) == 1.0


def test_two_stage_ego_offsets_its_points_from_its_benchmark_solution(env):
    """With the default nominal (``ReferenceConfig.nominal = "solution"``) the ego solves the benchmark first,
    then the guided problem whose points are :func:`jaxrace.references.references_for` of that solution; the
    guided solve starts from it. The benchmark (``jref_scale`` 0) solves twice with the points inactive."""
    cfg = env.cfg
    assert cfg.refs.two_stage and env._fusable()
    race = handmade_state(env, 100.0, 1.0, 90.0, -1.0).info["race"]
    tr = race.track
    fr_e, fr_o = track_lib.frenet_state(tr, race.ego.x), track_lib.frenet_state(tr, race.opp.x)
    a = jnp.array([0.5, -0.5, 0.2, -0.8, 0.9])
    (p_e, sol_e, U_e, X_e), _, _ = env._plan(tr, race.ego, race.opp, fr_e, fr_o, a)
    p1, _ = duel.ego_problem(
        tr, race.ego.x, race.ego.u_prev, race.ego.X_warm, race.ego.s_warm, fr_e, fr_o, a, cfg.ego_mpc, cfg.refs,
        cfg.ego_vehicle,
    )  # fmt: skip
    p1 = p1.replace(ref=p1.ref.at[:, 4].set(0.0))
    sol1 = standin_solve(p1, race.ego.U_warm, cfg.ego_vehicle, cfg.ego_mpc, cfg.ego_solver, race.ego.lam_warm)
    want = references.references_for(
        a, fr_e, tr, sol1.X, p1.lin[:, 4], cfg.ego_mpc, cfg.refs, cfg.ego_vehicle
    )["ref"]
    np.testing.assert_allclose(np.asarray(p_e.ref), np.asarray(want), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(p_e.ref[:, 3]), 0.8, rtol=1e-5)  # the gate
    np.testing.assert_allclose(np.asarray(p_e.lin), np.asarray(p1.lin))
    # The points sit on stage 1's solution (the lane-keeping stand-in), not on the shifted previous plan.
    plan_pts = references.references_for(
        a, fr_e, tr, race.ego.X_warm, race.ego.s_warm, cfg.ego_mpc, dataclasses.replace(cfg.refs, nominal="plan"),
        cfg.ego_vehicle,
    )["ref"]  # fmt: skip
    assert np.abs(np.asarray(plan_pts[:, :2]) - np.asarray(p_e.ref[:, :2])).max() > 1e-3
    (p_b, _, _, _), _, _ = env._plan(tr, race.ego, race.opp, fr_e, fr_o, a, jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(p_b.ref[:, 4]), 0.0)


@pytest.mark.parametrize(
    "path",
    ["fused", pytest.param("separate", marks=pytest.mark.slow)],  # ~15 s more compiling on 2 cores
)
def test_more_guided_solves_chain_from_the_last_with_the_points_on_the_benchmark_plan(path):
    """``EnvConfig.ego_guided_solves = 3``: after the benchmark solve, three guided solves, each warm-started
    from the last one's solution; the points stay those of the benchmark solve's plan; the last guided plan is
    applied, by the fused scan and by the separate solves alike. A failed (last) guided solve falls back to its
    warm start, the plan before it, and counts as the step's failure. The stand-in adds 0.01 to its warm
    start's inputs and lifts its plan by the warm start's first input, so the chain is visible."""
    bump = 0.01

    def chained(fail_last):
        def solve(params, U_warm, vp, mcfg, solver=None, lam=None):
            sol = standin_solve(params, U_warm, vp, mcfg, solver, lam)
            n = jnp.round((U_warm[0, 0] - U_warm[-1, 0]) / bump)  # solves before this one in the step
            ok = ~(fail_last & (n == 3))  # the last guided solve
            return sol.replace(
                U=U_warm.at[:-1].add(bump), X=sol.X.at[:, 1].add(U_warm[0, 0]), finite=sol.finite & ok
            )

        return solve

    cfg = small_config(ego_guided_solves=3)
    sep_cfg = dataclasses.replace(
        cfg, opp_mpc=dataclasses.replace(cfg.opp_mpc, w_smooth=cfg.opp_mpc.w_smooth + 1e-9)
    )
    fail_last = path == "separate"  # the separate solves' run also fails its last guided solve
    e = env_lib.RaceEnv(sep_cfg if fail_last else cfg, solve_fn=chained(fail_last), track_fn=standin_track)
    assert cfg.refs.two_stage and e._fusable() is (path == "fused")
    race = handmade_state(e, 100.0, 1.0, 60.0, -1.0).info["race"]
    tr, ego = race.track, race.ego
    fr_e, fr_o = track_lib.frenet_state(tr, ego.x), track_lib.frenet_state(tr, race.opp.x)
    a = jnp.array([0.5, -0.5, 0.2, -0.8, 0.9])
    p1, _ = duel.ego_problem(
        tr, ego.x, ego.u_prev, ego.X_warm, ego.s_warm, fr_e, fr_o, a, cfg.ego_mpc, cfg.refs, cfg.ego_vehicle
    )  # fmt: skip
    p1 = p1.replace(ref=p1.ref.at[:, 4].set(0.0))
    # By hand: the benchmark solve, then three guided solves of one problem, each from the last.
    solve = chained(fail_last)
    sol_b = solve(p1, ego.U_warm, cfg.ego_vehicle, cfg.ego_mpc, cfg.ego_solver, ego.lam_warm)
    want_ref = references.references_for(
        a, fr_e, tr, sol_b.X, p1.lin[:, 4], cfg.ego_mpc, cfg.refs, cfg.ego_vehicle
    )["ref"]
    U, X = sol_b.U, sol_b.X
    for _ in range(3):
        sol = solve(p1.replace(ref=want_ref), U, cfg.ego_vehicle, cfg.ego_mpc, cfg.ego_solver, ego.lam_warm)
        U, X = jnp.where(sol.finite, sol.U, U), jnp.where(sol.finite, sol.X, X)
    assert abs(float(U[0, 0] - ego.U_warm[0, 0]) - bump * (3 if fail_last else 4)) < 1e-6
    (p_e, sol_e, U_e, X_e), _, _ = jax.jit(e._plan)(tr, ego, race.opp, fr_e, fr_o, a)
    np.testing.assert_allclose(np.asarray(p_e.ref), np.asarray(want_ref), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(U_e), np.asarray(U), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(X_e), np.asarray(X), rtol=1e-6, atol=1e-4)
    assert bool(sol_e.finite) is not fail_last


def test_ego_guided_solves_is_checked():
    for bad in (0, -1, 2.0):
        with pytest.raises(ValueError, match=r"EnvConfig.ego_guided_solves must be an integer >= 1, got"):
            small_config(ego_guided_solves=bad)


def test_a_failed_benchmark_solve_of_a_two_stage_ego_is_counted():
    """Stage 1 (the benchmark problem, every reference row inactive) fails; the guided solve still runs from the
    shifted plan and is applied, and the step counts the ego's solver failure."""

    def failing_solve(params, U_warm, vp, cfg, solver=None, lam=None):
        sol = standin_solve(params, U_warm, vp, cfg, solver, lam)
        bench = jnp.all(params.ref[:, 4] == 0.0)  # stage 1, or an opponent's inactive candidate
        return sol.replace(finite=sol.finite & ~bench)

    env = env_lib.RaceEnv(small_config(), solve_fn=failing_solve, track_fn=standin_track)
    st = handmade_state(env, 100.0, 1.0, 60.0, -1.0)  # the opponent out of attack range: one candidate
    a = jnp.zeros(env.action_size).at[-1].set(1.0)
    nst = jax.jit(env.step)(st, a)
    assert float(nst.metrics["mpc_fail_ego_per_step"]) == 1.0
    assert float(nst.metrics["nan"]) == 0.0
    assert np.all(np.isfinite(np.asarray(nst.info["race"].ego.X_warm)))


@pytest.mark.slow  # ~60 s of compiling a second env step on 2 cores
def test_fused_and_separate_solves_agree(env):
    """The length-2 scan over the cars gives the same plans as two separate solves."""
    cfg = env.cfg
    # An opponent weight set that differs (negligibly) disables fusion.
    sep_cfg = dataclasses.replace(
        cfg, opp_mpc=dataclasses.replace(cfg.opp_mpc, w_smooth=cfg.opp_mpc.w_smooth + 1e-9)
    )
    separate = env_lib.RaceEnv(sep_cfg, solve_fn=standin_solve, track_fn=standin_track)
    assert env._fusable() and not separate._fusable()
    race = handmade_state(env, 100.0, 1.0, 92.0, -1.5, v_o=24.0).info["race"]
    tr = race.track
    fr_e, fr_o = track_lib.frenet_state(tr, race.ego.x), track_lib.frenet_state(tr, race.opp.x)
    a = jnp.array([0.3, -0.2, 0.5, 0.1])
    out_f = jax.jit(env._plan)(tr, race.ego, race.opp, fr_e, fr_o, a)
    out_s = jax.jit(separate._plan)(tr, race.ego, race.opp, fr_e, fr_o, a)
    for (pf, _, uf, xf), (ps, _, us, xs) in zip(out_f, out_s):
        np.testing.assert_allclose(np.asarray(uf), np.asarray(us), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(xf), np.asarray(xs), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(np.asarray(pf.other), np.asarray(ps.other), rtol=1e-5, atol=1e-4)
    # The opponent saw the ego's NEW plan for the preview nodes.
    k = cfg.preview_steps
    np.testing.assert_allclose(
        np.asarray(out_f[1][0].other[: k + 1, :2]), np.asarray(out_f[0][3][: k + 1, :2]), atol=1e-4
    )
    # 8 m behind, the opponent attacks: its J_ref holds the passing-side bias (the same in both paths),
    # on its own (right) side, side_offset_m beside the ego's predicted path, weighted bias_lambda. (With
    # follow+side the stand-in, blind to J_ref, makes follow and attack tie, and the tie applies follow; the
    # attack candidate alone is the candidates="side" env's.)
    attack_only = lambda c: env_lib.RaceEnv(  # noqa: E731
        dataclasses.replace(c, opponent=_candidates(c, "side")),
        solve_fn=standin_solve,
        track_fn=standin_track,
    )
    out_f = jax.jit(attack_only(cfg)._plan)(tr, race.ego, race.opp, fr_e, fr_o, a)
    out_s = jax.jit(attack_only(sep_cfg)._plan)(tr, race.ego, race.opp, fr_e, fr_o, a)
    ref_f, ref_s = np.asarray(out_f[1][0].ref), np.asarray(out_s[1][0].ref)
    np.testing.assert_allclose(ref_f, ref_s, rtol=1e-5, atol=1e-4)
    assert np.all(ref_f[:, 4] == 1.0)
    np.testing.assert_allclose(ref_f[:, 3], 1.0, rtol=1e-6)  # weight 1, weighed by the solve's lambda_ref:
    for out in (out_f, out_s):
        assert float(out[1][0].lambda_ref) == pytest.approx(cfg.opponent.passing.bias_lambda)
        assert float(out[0][0].lambda_ref) == pytest.approx(cfg.ego_mpc.lambda_ref)
    ego_pred_d = np.asarray(out_f[1][0].other)[list(cfg.opp_mpc.ref_nodes), 1]  # y = d on the straight
    np.testing.assert_allclose(ref_f[:, 1], ego_pred_d - cfg.opponent.passing.side_offset_m, atol=0.05)


@pytest.fixture(scope="module")
def attack_only(env):
    """The module env whose opponent solves the attack candidate alone (``candidates="side"``) and its jitted ``_plan``, compiled once."""
    e = env_lib.RaceEnv(dataclasses.replace(env.cfg, opponent=_candidates(env.cfg, "side")), solve_fn=standin_solve,
                        track_fn=standin_track)  # fmt: skip
    return e, jax.jit(e._plan)


def test_opponent_applies_the_candidate_with_the_lower_unbiased_cost(env, attack_only):
    """``follow+side``: of the follow and the attack solve, the plan with the lower J + P with J_ref switched off
    is applied; the bias itself never decides, and a non-finite candidate never wins."""
    cfg = env.cfg
    race = handmade_state(env, 100.0, 1.0, 92.0, -1.5, v_o=24.0).info["race"]
    tr = race.track
    fr_e, fr_o = track_lib.frenet_state(tr, race.ego.x), track_lib.frenet_state(tr, race.opp.x)
    a = jnp.zeros(env.action_size)
    attack = attack_only[1](tr, race.ego, race.opp, fr_e, fr_o, a)[1]
    assert np.all(np.asarray(attack[0].ref[:, 4]) == 1.0)  # the biased problem
    vp, mcfg = cfg.opp_vehicle, cfg.opp_mpc
    # A worse follow plan: the same problem, the opponent braking hard instead.
    U_bad = jnp.broadcast_to(jnp.array([0.0, -vp.jerk_max]), attack[2].shape)
    X_bad = solvers.core.rollout(attack[0].x0, U_bad, vp, mcfg)
    follow = (attack[0].replace(ref=attack[0].ref.at[:, 4].set(0.0)), attack[1], U_bad, X_bad)

    def unbiased(c):
        J, P = solvers.merit_terms(c[3], c[2] / solvers.core.input_scale(vp), c[0].replace(ref=c[0].ref.at[:, 4].set(0.0)),
                                vp, mcfg, cfg.opp_solver)  # fmt: skip
        return float(J + P)

    assert unbiased(attack) < unbiased(follow)
    choose = jax.jit(lambda c: env._choose(c, vp, mcfg, cfg.opp_solver))
    picked = choose([follow, attack])
    np.testing.assert_array_equal(np.asarray(picked[2]), np.asarray(attack[2]))
    # A heavy bias on the attack plan changes nothing: only the unbiased cost counts.
    heavy = (attack[0].replace(ref=attack[0].ref.at[:, 3].set(1e6)), *attack[1:])
    np.testing.assert_array_equal(np.asarray(choose([follow, heavy])[2]), np.asarray(attack[2]))
    # A non-finite attack solve never wins.
    broken = (attack[0], attack[1].replace(finite=jnp.asarray(False)), *attack[2:])
    np.testing.assert_array_equal(np.asarray(choose([follow, broken])[2]), np.asarray(U_bad))


def test_opponent_soft_choice_weights_its_candidates_by_their_unbiased_merits(env, attack_only):
    """``opp_choice_blend`` T: the applied plan is the softmax(-(m - min m) / (T (1 + |min m|)))-weighted mean of
    the candidates' plans; a tiny T is the hard choice, a non-finite candidate gets no weight, and as the merits
    cross the applied input moves continuously between the candidates."""
    cfg = env.cfg
    race = handmade_state(env, 100.0, 1.0, 92.0, -1.5, v_o=24.0).info["race"]
    tr = race.track
    fr_e, fr_o = track_lib.frenet_state(tr, race.ego.x), track_lib.frenet_state(tr, race.opp.x)
    attack = attack_only[1](tr, race.ego, race.opp, fr_e, fr_o, jnp.zeros(env.action_size))[1]
    vp, mcfg = cfg.opp_vehicle, cfg.opp_mpc
    p0 = attack[0].replace(ref=attack[0].ref.at[:, 4].set(0.0))

    def cand(brake):  # the same problem, a plan braking at ``brake`` of the jerk bound
        U = jnp.broadcast_to(jnp.array([0.0, -brake * vp.jerk_max]), attack[2].shape)
        return (p0, attack[1], U, solvers.core.rollout(p0.x0, U, vp, mcfg))

    def merit(c):
        J, P = solvers.merit_terms(c[3], c[2] / solvers.core.input_scale(vp), p0, vp, mcfg, cfg.opp_solver)
        return float(J + P)

    def chooser(T):
        e = env_lib.RaceEnv(dataclasses.replace(cfg, opp_choice_blend=T), solve_fn=standin_solve,
                            track_fn=standin_track)  # fmt: skip
        return jax.jit(lambda c: e._choose(c, vp, mcfg, cfg.opp_solver))

    a, b = cand(0.0), cand(0.2)
    ma, mb = merit(a), merit(b)
    assert ma != mb
    T = 0.5 * abs(ma - mb) / (1 + abs(min(ma, mb)))  # the two candidates' gap is two temperatures
    picked = chooser(T)([a, b])
    w = np.exp(-(np.array([ma, mb]) - min(ma, mb)) / (T * (1 + abs(min(ma, mb)))))
    w /= w.sum()
    np.testing.assert_allclose(np.asarray(picked[2]), w[0] * np.asarray(a[2]) + w[1] * np.asarray(b[2]), rtol=1e-4,
                               atol=1e-4)  # fmt: skip
    assert 0.05 < w.min() < 0.2  # a real mixture, not one of the two
    best = a if ma < mb else b
    np.testing.assert_allclose(np.asarray(chooser(1e-9)([a, b])[2]), np.asarray(best[2]))
    # A non-finite candidate gets no weight, whatever its (non-finite) duals.
    broken = (b[0], b[1].replace(finite=jnp.asarray(False), multipliers=b[1].multipliers * jnp.nan), *b[2:])
    out = chooser(T)([a, broken])
    np.testing.assert_allclose(np.asarray(out[2]), np.asarray(a[2]))
    assert np.all(np.isfinite(np.asarray(out[1].multipliers)))
    with pytest.raises(ValueError, match="opp_choice_blend"):
        dataclasses.replace(cfg, opp_choice_blend=-0.1)


def test_opponent_attacks_only_within_the_window(attack_only):
    """Out of the attack window (60 m behind) the opponent's reference block is inactive; with
    ``candidates="follow"`` it is inactive everywhere."""
    env, plan = attack_only  # the attack solve alone (the stand-in ignores J_ref)
    a = jnp.zeros(env.action_size)

    def opp_ref(e, gap, plan):
        race = handmade_state(e, 100.0, 0.0, 100.0 - gap, 0.0).info["race"]
        tr = race.track
        fr_e, fr_o = track_lib.frenet_state(tr, race.ego.x), track_lib.frenet_state(tr, race.opp.x)
        return np.asarray(plan(tr, race.ego, race.opp, fr_e, fr_o, a)[1][0].ref)

    assert np.all(opp_ref(env, 60.0, plan)[:, 4] == 0.0)
    near = opp_ref(env, 10.0, plan)
    assert np.all(near[:, 4] == 1.0)
    # Level with the ego's line, the opponent takes the side with more room (equal here: left).
    assert np.all(near[:, 1] > 2.0)
    calm = env_lib.RaceEnv(
        dataclasses.replace(env.cfg, opponent=_candidates(env.cfg, "follow")),
        solve_fn=standin_solve,
        track_fn=standin_track,
    )
    assert np.all(opp_ref(calm, 10.0, jax.jit(calm._plan))[:, 4] == 0.0)


def _warm_solve(params, U_warm, vp, cfg, solver=None, lam=None):
    """A stand-in solve that keeps its warm start, nudged by its problem's reference activity: which warm start a
    candidate started from, and whether it was the biased one, shows in its plan."""
    U = U_warm.at[:, 0].add(1e-3 * params.ref[0, 4])
    return standin_solve(params, U_warm, vp, cfg).replace(U=U, X=solvers.core.rollout(params.x0, U, vp, cfg))


def test_passing_candidates_keep_their_own_warm_start_chains():
    """``opp_own_chains``: within the attack window the passing candidate continues from its own shifted plan,
    whichever candidate was applied; outside it its chain is reset to the applied plan. Off, there is no chain."""
    assert (
        jax.jit(env_lib.RaceEnv(small_config(), solve_fn=standin_solve, track_fn=standin_track).reset)(
            jax.random.PRNGKey(0)
        )
        .info["race"]
        .opp_alt
        is None
    )
    e = env_lib.RaceEnv(dataclasses.replace(small_config(), opp_own_chains=True), solve_fn=_warm_solve,
                        track_fn=standin_track)  # fmt: skip
    assert e._passing_slots() == 1
    step = jax.jit(e.step)

    def stepped(gap):
        st = handmade_state(e, 100.0, 0.0, 100.0 - gap, 0.0)
        race = st.info["race"]
        alt = e._alt_chains(race.opp)
        alt = alt.replace(U_warm=alt.U_warm + 0.01)  # a chain that differs from the applied plan
        st = st.replace(info={**st.info, "race": race.replace(opp_alt=alt)})
        return alt.U_warm[0], step(st, jnp.zeros(e.action_size)).info["race"]

    own, nxt = stepped(10.0)  # attacking
    assert nxt.opp_alt.U_warm.shape == (1, *nxt.opp.U_warm.shape)
    np.testing.assert_allclose(np.asarray(nxt.opp_alt.U_warm[0][:-1]), np.asarray(own.at[:, 0].add(1e-3)[1:]))
    assert not np.allclose(np.asarray(nxt.opp_alt.U_warm[0]), np.asarray(nxt.opp.U_warm))
    _, far = stepped(60.0)  # outside the window: the chain is the applied plan again
    np.testing.assert_array_equal(np.asarray(far.opp_alt.U_warm[0]), np.asarray(far.opp.U_warm))
    np.testing.assert_array_equal(np.asarray(far.opp_alt.lam_warm[0]), np.asarray(far.opp.lam_warm))


def test_place_starts_every_chain_from_the_placed_cars():
    """``RaceEnv.place``: both cars at the given states with the warm starts a reset makes for them, the
    opponent's passing chains included (a chain left from the reset's cars would start the passing candidate
    from another car's plan on another part of the track); clock, overtake counter and origin reset."""
    e = env_lib.RaceEnv(dataclasses.replace(small_config(), opp_own_chains=True), solve_fn=standin_solve,
                        track_fn=standin_track)  # fmt: skip
    st = jax.jit(e.reset)(jax.random.PRNGKey(0))
    st = st.replace(
        info={**st.info, "race": st.info["race"].replace(t=jnp.int32(7), behind_steps=jnp.int32(3))}
    )
    ref = handmade_state(e, 300.0, 1.0, 285.0, -1.0, v_o=24.0).info["race"]
    placed = jax.jit(e.place)(st, ref.ego.x, ref.opp.x)
    race = placed.info["race"]
    np.testing.assert_array_equal(np.asarray(race.ego.x), np.asarray(ref.ego.x))
    np.testing.assert_array_equal(np.asarray(race.opp.x), np.asarray(ref.opp.x))
    assert int(race.t) == 0 and int(race.behind_steps) == 0
    np.testing.assert_allclose(float(race.s_origin), float(race.ego.s))
    for field in ("U_warm", "X_warm", "s_warm", "lam_warm"):
        np.testing.assert_array_equal(
            np.asarray(getattr(race.opp_alt, field)[0]), np.asarray(getattr(race.opp, field))
        )
    # The reset's own chains were for the reset's opponent, elsewhere on the track.
    assert not np.allclose(np.asarray(st.info["race"].opp_alt.X_warm[0]), np.asarray(race.opp.X_warm))
    fr_e = track_lib.frenet_state(race.track, race.ego.x)
    fr_o = track_lib.frenet_state(race.track, race.opp.x)
    expect = observation.build(race.track, fr_e, fr_o, e.cfg.obs, race.s_origin)
    np.testing.assert_allclose(np.asarray(placed.obs), np.asarray(expect), rtol=1e-5, atol=1e-5)


def test_passing_side_rule():
    pc = references.PassingConfig()
    side = lambda d_e, d_o, wl=5.0, wr=5.0: float(references.passing_side(d_e, d_o, wl, wr, pc))  # noqa: E731
    assert side(0.0, -2.0) == -1.0 and side(0.0, 2.0) == 1.0  # committed to the side it is on
    assert side(1.0, 1.5) == -1.0  # level: more room on the right of an ego left of centre
    assert side(-1.0, -0.5) == 1.0
    assert bool(references.attacking(10.0, pc)) and not bool(references.attacking(45.0, pc))
    assert bool(references.attacking(-5.0, pc)) and not bool(references.attacking(-12.0, pc))


# --------------------------------------------------------------------------------------------------------
# Slow tier: the real JAX MPC and generator in the loop
# --------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_real_mpc_env_runs_finite_episodes():
    cfg = env_lib.EnvConfig()
    env = env_lib.RaceEnv(cfg)
    wrapped = wrappers.wrap_for_training(env, cfg.episode_steps, bank_size=4)
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    s = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    a = jnp.zeros((4, env.action_size))
    fails = 0.0
    for _ in range(40):
        s = step(s, a)
        assert bool(jnp.all(jnp.isfinite(s.obs)))
        fails += float(jnp.sum(s.metrics["mpc_fail_ego_per_step"] + s.metrics["mpc_fail_opp_per_step"]))
    assert fails == 0.0
    assert float(jnp.sum(s.metrics["nan"])) == 0.0
    assert vehicle.STATE_DIM == s.info["race"].ego.x.shape[-1]


@pytest.fixture(scope="module")
def probe():
    """A stand-in env whose solver makes its inputs visible, compiled once: with SolverConfig.multipliers
    on, it returns ``lam + node index + 1`` as the multipliers, and as its QP residual the total activity of
    the reference points it was given (``sum ref[:, 4]``). Returns ``(env, reset, step, seen)``: the jitted
    reset and step (``jref_scale`` a runtime argument), and whether each solve received multipliers."""
    cfg0 = small_config()
    solver = dataclasses.replace(cfg0.ego_solver, multipliers=True)
    cfg = dataclasses.replace(cfg0, ego_solver=solver, opp_solver=solver)
    N = cfg.ego_mpc.horizon
    seen = []

    def solve(params, U_warm, vp, mcfg, solver_cfg, lam=None):
        sol = standin_solve(params, U_warm, vp, mcfg, solver_cfg)
        seen.append(lam is not None)
        bump = jnp.arange(1.0, N + 1.0)[:, None] * jnp.ones((1, solvers.core.NUM_CONSTRAINTS))
        return sol.replace(multipliers=lam + bump, qp_residual=jnp.sum(params.ref[:, 4]))

    env = env_lib.RaceEnv(cfg, solve_fn=solve, track_fn=standin_track)
    step = jax.jit(env.step)
    return env, jax.jit(env.reset), lambda s, a, scale=1.0: step(s, a, jnp.float32(scale)), seen


def test_multipliers_are_carried_from_solve_to_solve_and_shifted_with_the_plan(probe):
    """With SolverConfig.multipliers each car's solve receives the previous solve's multipliers, shifted by
    one node; a failed solve hands on zeros. The stand-in returns ``lam + node index + 1`` so the plumbing is
    visible."""
    env, reset, step, seen = probe
    N = env.cfg.ego_mpc.horizon
    s = reset(jax.random.PRNGKey(3))
    for car in (s.info["race"].ego, s.info["race"].opp):
        assert (
            car.lam_warm.shape == (N, solvers.core.NUM_CONSTRAINTS)
            and float(jnp.max(jnp.abs(car.lam_warm))) == 0.0
        )
    a = jnp.zeros(env.action_size)
    s1 = step(s, a)
    s2 = step(s1, a)
    assert all(seen)
    k = jnp.arange(1.0, N + 1.0)
    # A two-stage ego (ReferenceConfig.nominal "solution") solves twice per step, the guided solve from the
    # benchmark solve's multipliers unshifted: two bumps per step.
    stages = {"ego": 2 if env.cfg.refs.two_stage else 1, "opp": 1}
    for name in ("ego", "opp"):
        bump = stages[name] * k
        once = jnp.concatenate([bump[1:], bump[-1:]])  # shift(0 + bump)
        twice = jnp.concatenate([once[1:] + bump[1:], once[-1:] + bump[-1:]])  # shift(shift(bump) + bump)
        car = getattr(s2.info["race"], name)
        np.testing.assert_allclose(np.asarray(car.lam_warm[:, 0]), np.asarray(twice), rtol=1e-6)
    # A failed solve hands on zeros.
    z = jnp.zeros(())
    bad = solvers.core.JSolution(
        U=jnp.zeros((N, 2)), X=jnp.zeros((N + 1, 8)), cost=z, penalty=z, max_violation=z, iters=z,
        converged=jnp.asarray(False), finite=jnp.asarray(False), merit_history=jnp.zeros(2),
        multipliers=jnp.ones((N, solvers.core.NUM_CONSTRAINTS)), qp_residual=z,
    )  # fmt: skip
    assert float(jnp.max(jnp.abs(env_lib.next_multipliers(bad)))) == 0.0


def test_jref_scale_switches_only_the_egos_reference_points_off(probe):
    """``step(state, action, jref_scale)``: 1 hands the ego's solve its active reference points, 0 none (the
    benchmark controller, as ``lambda_ref = 0``); the opponent's problem is the same under both. One compiled
    step serves both values."""
    env, reset, step, _ = probe
    s = reset(jax.random.PRNGKey(5))
    a = jnp.full(env.action_size, 0.5)
    on, off = step(s, a, 1.0).metrics, step(s, a, 0.0).metrics
    assert float(on["mpc_qp_residual_ego_per_step"]) == env.cfg.ego_mpc.num_refs  # every point active
    assert float(off["mpc_qp_residual_ego_per_step"]) == 0.0
    assert float(on["mpc_qp_residual_opp_per_step"]) == float(off["mpc_qp_residual_opp_per_step"])


def test_lead_shaping_is_potential_based(env, jitted):
    """``lead_potential`` adds gamma Φ(x') − Φ(x) with Φ = λ lead, Φ = 0 on a terminal step; its discounted
    sum over an episode telescopes to −Φ(x_0), so the ranking of policies by return does not change."""
    lam, gamma = 0.5, 0.995
    rc = dataclasses.replace(env.cfg.reward, lead_potential=lam, potential_gamma=gamma)
    shaped = env_lib.RaceEnv(
        dataclasses.replace(env.cfg, reward=rc), solve_fn=standin_solve, track_fn=standin_track
    )
    step = jax.jit(shaped.step)
    a = jnp.zeros(shaped.action_size)
    dt = env.cfg.dt
    s = step(handmade_state(shaped, 100.0, 0.0, 90.0, 0.0, v_e=20.0, v_o=25.0), a)  # ego 10 m ahead
    lead = float(s.metrics["delta_s_per_step"])
    assert float(s.done) == 0.0 and 9.0 < lead < 10.0  # the faster opponent closes in
    np.testing.assert_allclose(float(s.metrics["r_shape"]), gamma * lam * lead - lam * 10.0, atol=2e-4)
    np.testing.assert_allclose(float(s.reward), dt + float(s.metrics["r_shape"]), rtol=1e-6)
    # A contact ends the episode: Φ of the terminal state is 0, so the term refunds −Φ(x).
    s = step(handmade_state(shaped, 100.0, 0.0, 97.0, 0.5, v_e=20.0, v_o=25.0), a)
    assert float(s.done) == 1.0
    np.testing.assert_allclose(float(s.metrics["r_shape"]), -lam * 3.0, atol=2e-4)
    np.testing.assert_allclose(
        float(s.reward), dt - env.cfg.reward.opp_contact_penalty - lam * 3.0, rtol=1e-5
    )

    # The telescoping sum on a lead sequence that ends in a termination.
    leads = jnp.array([12.0, 10.5, 7.0, 3.0, -1.0, -4.0])
    terminal = jnp.arange(5) == 4
    f = rewards.lead_shaping(leads[:-1], leads[1:], terminal, rc)
    disc = float(jnp.sum(gamma ** jnp.arange(5) * f))
    np.testing.assert_allclose(disc, -lam * 12.0, rtol=1e-5)
    # Off by default: the term is 0.
    assert env.cfg.reward.lead_potential == 0.0
    s0 = jitted[1](handmade_state(env, 100.0, 0.0, 90.0, 0.0), a)
    assert float(s0.metrics["r_shape"]) == 0.0

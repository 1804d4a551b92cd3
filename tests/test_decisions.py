"""A policy that decides every k control steps (``ReferenceConfig.decision_steps``): the held action, the training
wrapper's transitions, the scorer, ``eval``'s ``proposed`` controller and the policy file all agree on it."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs import base as brax_base
from brax.training import types as brax_types  # noqa: F401  (brax's State lives in brax_base)
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import networks as sac_networks

from benchmarks import standin
from eval import controllers
from jaxrace import env as env_lib
from jaxrace import policy as policy_lib
from jaxrace import references, wrappers
from train import score

# --------------------------------------------------------------------------------------------------------
# The rule
# --------------------------------------------------------------------------------------------------------


def test_hold_takes_the_new_action_on_decision_steps_only():
    cfg = references.ReferenceConfig(decision_steps=3)
    new, held = np.full((2, 4), 1.0), np.full((2, 4), -1.0)
    picks = [float(np.asarray(references.hold(t, new, held, cfg))[0, 0]) for t in range(7)]
    assert picks == [1.0, -1.0, -1.0, 1.0, -1.0, -1.0, 1.0]
    # per-lane step counts
    out = np.asarray(references.hold(jnp.asarray([0.0, 1.0]), new, held, cfg))
    np.testing.assert_array_equal(out[:, 0], [1.0, -1.0])
    # one decision per step: the new action, whatever is held
    assert references.hold(5, new, held, references.ReferenceConfig()) is new


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_decision_steps_is_checked(bad):
    with pytest.raises(ValueError, match="decision_steps"):
        references.ReferenceConfig(decision_steps=bad)


def test_an_episode_is_a_whole_number_of_decisions():
    with pytest.raises(ValueError, match="refs.decision_steps=7 must divide episode_steps=200"):
        env_lib.EnvConfig(refs=references.ReferenceConfig(decision_steps=7))
    env_lib.EnvConfig(refs=references.ReferenceConfig(decision_steps=10))


# --------------------------------------------------------------------------------------------------------
# The training wrapper, on a counting env whose episodes end at known steps
# --------------------------------------------------------------------------------------------------------


class Counter(brax_base.Env):
    """obs = [t]; the step that reaches t earns reward t; the episode ends at t = end (drawn per lane, 2..5)."""

    def reset(self, rng):
        end = jax.random.randint(rng, (), 2, 6).astype(jnp.float32)
        return brax_base.State(
            pipeline_state=None,
            obs=jnp.zeros(1),
            reward=jnp.zeros(()),
            done=jnp.zeros(()),
            metrics={"seen": jnp.zeros(())},
            info={"end": end},
        )

    def step(self, state, action):
        t = state.obs[0] + 1.0
        return state.replace(
            obs=jnp.asarray([t]),
            reward=t + 0.0 * action[0],
            done=(t >= state.info["end"]).astype(jnp.float32),
            metrics={"seen": jnp.ones(())},
        )

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


def test_held_action_wrapper_sums_the_episode_s_own_steps_and_stops_at_its_end():
    from brax.envs.wrappers import training as brax_training

    w = wrappers.HeldActionEpisodeWrapper(brax_training.VmapWrapper(Counter()), episode_length=8, hold=4)
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    st = jax.jit(w.reset)(keys)
    end = np.asarray(st.info["end"])
    assert set(end.tolist()) >= {2.0, 5.0}  # some lanes end inside the first hold, some after it
    st = jax.jit(w.step)(st, jnp.zeros((16, 1)))
    live = np.minimum(end, 4.0)
    np.testing.assert_array_equal(np.asarray(st.obs[:, 0]), live)  # the terminal state is kept
    np.testing.assert_array_equal(np.asarray(st.reward), live * (live + 1) / 2)  # 1 + 2 + ... + live
    np.testing.assert_array_equal(np.asarray(st.done), (end <= 4.0).astype(np.float32))
    np.testing.assert_array_equal(np.asarray(st.metrics["seen"]), live)  # metrics summed over those steps
    np.testing.assert_array_equal(np.asarray(st.info["episode_metrics"]["length"]), live)
    np.testing.assert_array_equal(np.asarray(st.info["steps"]), 4.0)
    np.testing.assert_array_equal(np.asarray(st.info["truncation"]), 0.0)
    # A second decision of the lanes still running: their 5th step ends them (no episode reaches 8 here)
    st2 = jax.jit(w.step)(st, jnp.zeros((16, 1)))
    run = end > 4.0
    np.testing.assert_array_equal(np.asarray(st2.reward)[run], 5.0)
    np.testing.assert_array_equal(np.asarray(st2.info["episode_metrics"]["length"])[run], 5.0)


def test_held_action_wrapper_truncates_at_the_episode_length():
    from brax.envs.wrappers import training as brax_training

    class Long(Counter):
        def reset(self, rng):
            return super().reset(rng).replace(info={"end": jnp.asarray(99.0)})

    w = wrappers.HeldActionEpisodeWrapper(brax_training.VmapWrapper(Long()), episode_length=8, hold=4)
    st = w.reset(jax.random.split(jax.random.PRNGKey(0), 2))
    st = w.step(w.step(st, jnp.zeros((2, 1))), jnp.zeros((2, 1)))
    np.testing.assert_array_equal(np.asarray(st.done), 1.0)
    np.testing.assert_array_equal(np.asarray(st.info["truncation"]), 1.0)
    np.testing.assert_array_equal(np.asarray(st.reward), 5.0 + 6.0 + 7.0 + 8.0)


def test_the_training_wrapper_is_chosen_by_the_env_config():
    cfg = dataclasses.replace(standin.env_config(), refs=references.ReferenceConfig(decision_steps=5))
    env = env_lib.RaceEnv(cfg, solve_fn=standin.solve, track_fn=standin.track)
    w = wrappers.wrap_for_training(env, cfg.episode_steps, bank_size=2)
    assert isinstance(w.env, wrappers.HeldActionEpisodeWrapper) and w.env.hold == 5
    with pytest.raises(ValueError, match="multiple of refs.decision_steps=5"):
        wrappers.wrap_for_training(env, 12, bank_size=2)


# --------------------------------------------------------------------------------------------------------
# The scorer holds the policy's action
# --------------------------------------------------------------------------------------------------------


def _gate_flipping_act(params, obs):
    """A deterministic 'policy' whose gate opens and shuts with the observation: what a scorer applies on a
    step shows whether it held the last decision's action."""
    a = jnp.zeros((obs.shape[0], references.action_dim(standin.env_config().ego_mpc)))
    return a.at[:, -1].set(jnp.sin(37.0 * jnp.sum(obs, axis=-1)))


@pytest.mark.slow
def test_the_scorer_holds_the_policy_s_action_between_decisions():
    k = 5
    cfg = dataclasses.replace(standin.env_config(), refs=references.ReferenceConfig(decision_steps=k))
    env = env_lib.RaceEnv(cfg, solve_fn=standin.solve, track_fn=standin.track)
    got = score.Scorer(env, _gate_flipping_act, episodes=3, discounting=0.9).score("policy")
    # The same episodes by hand: the action recomputed only on decision steps.
    keys = jax.random.split(jax.random.PRNGKey(score.HELD_OUT_SEED), 3)
    st = jax.jit(jax.vmap(env.reset))(keys)
    step = jax.jit(jax.vmap(env.step))
    alive, gate_steps, held = np.ones(3, bool), np.zeros(3), None
    every_step_gate = np.zeros(3)
    for t in range(cfg.episode_steps):
        new = _gate_flipping_act(None, st.obs)
        held = new if t % k == 0 else held
        g = np.asarray(jax.vmap(lambda u: references.gate(u, cfg.ego_mpc, cfg.refs))(held))
        g_new = np.asarray(jax.vmap(lambda u: references.gate(u, cfg.ego_mpc, cfg.refs))(new))
        gate_steps += alive * g
        every_step_gate += alive * g_new
        nst = step(st, held)
        alive = alive & (np.asarray(nst.done) == 0)
        st = score._tree_where(jnp.asarray(alive), nst, st)
        if not alive.any():
            break
    np.testing.assert_allclose(got["gate_steps"], gate_steps, rtol=1e-5, atol=1e-5)
    assert not np.allclose(gate_steps, every_step_gate)  # holding made a difference the test can see


# --------------------------------------------------------------------------------------------------------
# The policy file and eval's controller
# --------------------------------------------------------------------------------------------------------


def _saved_policy(path, env_cfg):
    obs_size, act_size = env_cfg.obs.size, references.action_dim(env_cfg.ego_mpc, env_cfg.refs)
    net = sac_networks.make_sac_networks(
        obs_size, act_size, preprocess_observations_fn=running_statistics.normalize, hidden_layer_sizes=(8,)
    )
    params = net.policy_network.init(jax.random.PRNGKey(0))
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    policy_lib.save(path, (norm, params), env_cfg, (8,))
    return path


def test_the_policy_file_records_the_decision_interval(tmp_path):
    cfg = env_lib.EnvConfig(refs=references.ReferenceConfig(decision_steps=10))
    path = _saved_policy(str(tmp_path / "p.npz"), cfg)
    assert policy_lib.load(path).env_cfg.refs.decision_steps == 10
    with pytest.raises(
        policy_lib.PolicyFileError, match=r"refs\.decision_steps: the file has 10, expected 1"
    ):
        policy_lib.load(path, ref_cfg=references.ReferenceConfig())


def test_eval_s_proposed_controller_acts_on_decision_steps_only(tmp_path, monkeypatch):
    from jaxrace import mpc, trackio, vehicle
    from jaxrace import track as track_lib

    cfg = env_lib.EnvConfig(refs=references.ReferenceConfig(decision_steps=4))
    path = _saved_policy(str(tmp_path / "p.npz"), cfg)
    track = trackio.load("thunderhill_west")
    ctrl = controllers.make("proposed", track, vehicle.ego_params(), mpc.ego_config(), policy_path=path)
    calls = []

    class Counting:
        def act(self, obs, _real=ctrl.policy):
            calls.append(1)
            return _real.act(obs)

    monkeypatch.setattr(ctrl, "policy", Counting())
    x = np.zeros(8)
    x[3] = 20.0
    fr = track_lib.frenet_state(track, jnp.asarray(x), jnp.asarray(0.0))
    fr = {k: np.asarray(v) for k, v in fr.items()}
    acted = []
    for t in range(9):
        ctrl.begin_step(t, fr, fr)
        acted.append(len(calls))
    assert acted == [1, 1, 1, 1, 2, 2, 2, 2, 3]


@pytest.mark.slow
def test_eval_s_closed_loop_holds_the_action_between_decisions(tmp_path, monkeypatch):
    from eval import closed_loop
    from jaxrace import trackio

    cfg = env_lib.EnvConfig(refs=references.ReferenceConfig(decision_steps=2))
    path = _saved_policy(str(tmp_path / "p.npz"), cfg)
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        seg = {g.id: g for g in trackio.load_segments("thunderhill_west")}[7]
        cars = closed_loop.build_cars(track)
        ctrl = closed_loop.make_controller("proposed", cars, path, s_origin=seg.start_s)
        seen = []

        class Counting:
            def act(self, obs, _real=ctrl.policy):
                seen.append(np.asarray(obs).copy())
                return _real.act(obs)

        monkeypatch.setattr(ctrl, "policy", Counting())
        run = closed_loop.run_duel(cars, ctrl, seg.start_s, closed_loop.SimConfig(duration_s=0.5))
    steps = len(run["u_ego"])
    assert steps == 5 and len(seen) == 3  # decisions at steps 0, 2 and 4

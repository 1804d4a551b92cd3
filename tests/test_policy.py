"""Tests of jaxrace.policy: export, validated load, deterministic act, clear errors."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import networks as sac_networks

from jaxrace import env as env_lib
from jaxrace import mpc, observation
from jaxrace import policy as policy_lib

HIDDEN = (8, 8)


def _brax_params(env_cfg, seed=0):
    """Random brax SAC policy params and a normaliser with non-trivial statistics."""
    obs_size, act_size = env_cfg.obs.size, 2 * env_cfg.ego_mpc.num_refs
    net = sac_networks.make_sac_networks(
        obs_size, act_size, preprocess_observations_fn=running_statistics.normalize, hidden_layer_sizes=HIDDEN
    )
    params = net.policy_network.init(jax.random.PRNGKey(seed))
    norm = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    data = jax.random.normal(jax.random.PRNGKey(seed + 1), (64, obs_size)) * 2.0 + 1.0
    norm = running_statistics.update(norm, data)
    return net, (norm, params)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    cfg = env_lib.EnvConfig()
    net, params = _brax_params(cfg)
    path = str(tmp_path_factory.mktemp("pol") / "policy.npz")
    policy_lib.save(path, params, cfg, HIDDEN, training={"steps": 123})
    return path, cfg, net, params


def test_roundtrip_act_matches_brax_inference(saved):
    path, cfg, net, params = saved
    pol = policy_lib.load(path, env_cfg=cfg)
    assert pol.observation_size == cfg.obs.size and pol.action_size == 2 * cfg.ego_mpc.num_refs
    assert pol.obs_config == cfg.obs and pol.ref_config == cfg.refs and pol.meta["training"]["steps"] == 123
    assert policy_lib.config_diff(pol.env_cfg, cfg) == []
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (7, cfg.obs.size)))
    brax_policy = sac_networks.make_inference_fn(net)(params, deterministic=True)
    want = np.asarray(brax_policy(jnp.asarray(obs), jax.random.PRNGKey(0))[0])
    got = pol.act(obs)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(got) <= 1.0)
    # Single observation == row of the batch; deterministic.
    np.testing.assert_allclose(pol.act(obs[3]), got[3], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(pol.act(obs), got)
    assert os.path.getsize(path) < 2_000_000


def test_missing_and_corrupt_files_raise_naming_the_file(tmp_path, saved):
    missing = str(tmp_path / "nope.npz")
    with pytest.raises(policy_lib.PolicyFileError, match="nope.npz.*does not exist"):
        policy_lib.load(missing)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00\x01not a zip at all" * 10)
    with pytest.raises(policy_lib.PolicyFileError, match="garbage.npz.*not a readable"):
        policy_lib.load(str(garbage))
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(open(saved[0], "rb").read()[:500])
    with pytest.raises(policy_lib.PolicyFileError, match="truncated.npz"):
        policy_lib.load(str(truncated))
    other = tmp_path / "other.npz"
    np.savez(other, meta=np.array('{"format": "something-else"}'))
    with pytest.raises(policy_lib.PolicyFileError, match="not a jaxrace-policy file"):
        policy_lib.load(str(other))


def test_config_mismatch_raises_naming_the_fields(saved):
    path, cfg, _, _ = saved
    seed_obs = observation.ObsConfig(layout="seed")
    with pytest.raises(policy_lib.PolicyFileError, match=r"policy.npz.*obs\.layout: 'preview' vs 'seed'"):
        policy_lib.load(path, obs_cfg=seed_obs)
    refs = dataclasses.replace(cfg.refs, dd_max=3.0)
    with pytest.raises(policy_lib.PolicyFileError, match=r"refs\.dd_max: 6\.0 vs 3\.0"):
        policy_lib.load(path, ref_cfg=refs)
    other_nodes = mpc.ego_config(ref_nodes=(5, 15, 25))
    with pytest.raises(policy_lib.PolicyFileError, match=r"ego_mpc\.ref_nodes"):
        policy_lib.load(path, mpc_cfg=other_nodes)
    # Fields that do not change the policy's meaning (e.g. MPC weights) are not a mismatch.
    policy_lib.load(path, mpc_cfg=mpc.ego_config(w_tube=20.0))


def test_inconsistent_file_raises(tmp_path, saved):
    path, cfg, _, params = saved
    bad_cfg = dataclasses.replace(cfg, obs=observation.ObsConfig(preview_distances=(10.0, 20.0)))
    bad = str(tmp_path / "bad.npz")
    policy_lib.save(bad, params, bad_cfg, HIDDEN)  # params built for the default observation size
    with pytest.raises(policy_lib.PolicyFileError, match="bad.npz.*inconsistent"):
        policy_lib.load(bad)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["meta"] = np.array(str(arrays["meta"]).replace('"format_version": 1', '"format_version": 99'))
    v99 = str(tmp_path / "v99.npz")
    np.savez(v99, **arrays)
    with pytest.raises(policy_lib.PolicyFileError, match="v99.npz.*format_version 99"):
        policy_lib.load(v99)


def test_act_rejects_wrong_observation_size(saved):
    pol = policy_lib.load(saved[0])
    with pytest.raises(ValueError, match="observation has 12 entries"):
        pol.act(np.zeros(12))


def test_config_dict_roundtrip():
    cfg = env_lib.EnvConfig(obs=observation.ObsConfig(layout="seed"), ego_mpc=mpc.ego_config(avoid_nodes=10))
    d = policy_lib.config_to_dict(cfg)
    back = policy_lib.config_from_dict(env_lib.EnvConfig, d)
    assert back == cfg and policy_lib.config_diff(back, cfg) == []
    d["reward"]["k1"] = 0.5
    assert policy_lib.config_diff(cfg, d) == ["reward.k1: 0.02 vs 0.5"]
    with pytest.raises(TypeError, match="unknown field"):
        policy_lib.config_from_dict(env_lib.EnvConfig, {"bogus": 1})

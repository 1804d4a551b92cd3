"""Tests of jaxrace.policy: export, validated load, deterministic act, clear errors."""

from __future__ import annotations

import dataclasses
import json
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import networks as sac_networks

from jaxrace import config_io, mpc, observation, references
from jaxrace import env as env_lib
from jaxrace import policy as policy_lib

HIDDEN = (8, 8)


def _brax_params(env_cfg, seed=0):
    """Random brax SAC policy params and a normaliser with non-trivial statistics."""
    obs_size, act_size = env_cfg.obs.size, references.action_dim(env_cfg.ego_mpc, env_cfg.refs)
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
    assert (
        pol.observation_size == cfg.obs.size and pol.action_size == 2 * cfg.ego_mpc.num_refs + 1
    )  # the residual mapping's gate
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
    with pytest.raises(
        policy_lib.PolicyFileError, match=r"policy.npz.*obs\.layout: the file has 'preview', expected 'seed'"
    ):
        policy_lib.load(path, obs_cfg=seed_obs)
    refs = dataclasses.replace(cfg.refs, dd_max=3.0)
    with pytest.raises(policy_lib.PolicyFileError, match=r"refs\.dd_max: the file has 6\.0, expected 3\.0"):
        policy_lib.load(path, ref_cfg=refs)
    other_nodes = mpc.ego_config(ref_nodes=(5, 15, 25))
    with pytest.raises(policy_lib.PolicyFileError, match=r"ego_mpc\.ref_nodes"):
        policy_lib.load(path, mpc_cfg=other_nodes)
    # The MPC's weights change what an action does, so they are compared too ...
    with pytest.raises(
        policy_lib.PolicyFileError, match=r"ego_mpc\.w_tube: the file has 10\.0, expected 20\.0"
    ):
        policy_lib.load(path, mpc_cfg=mpc.ego_config(w_tube=20.0))
    # ... but not the projection's search numerics.
    policy_lib.load(path, mpc_cfg=mpc.ego_config(frame_window=30, frame_step_factor=2.0))


def _rewrite(src, dst, edit_meta=None, edit_arrays=None):
    """Copy policy file ``src`` to ``dst`` with its meta record and / or its arrays edited."""
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    if edit_meta is not None:
        meta = json.loads(str(arrays["meta"]))
        edit_meta(meta)
        arrays["meta"] = np.array(json.dumps(meta))
    if edit_arrays is not None:
        edit_arrays(arrays)
    np.savez(dst, **arrays)
    return str(dst)


@pytest.mark.parametrize(
    "section, field, value, shown",
    [
        ("ego_mpc", "w_avoid", 1.0, "1500.0"),
        ("ego_mpc", "q_s", 0.1, "0.5"),
        ("ego_mpc", "q_d", 9.0, "2.0"),
        ("ego_mpc", "w_progress", 3.0, "1.0"),
        ("ego_mpc", "lambda_ref", 2.0, "1.0"),
        ("ego_mpc", "horizon", 40, "30"),
        ("refs", "ds_max", 12.5, "25.0"),
        ("refs", "pace_floor", 5.0, "10.0"),
    ],
)
def test_an_edited_stored_field_is_named_on_load(tmp_path, saved, section, field, value, shown):
    """A file whose stored config was edited (here: one field) no longer matches the config the caller runs
    with: the error names the field, the file's value and the expected one."""
    path, cfg, _, _ = saved
    edited = _rewrite(path, tmp_path / "edited.npz", lambda m: m["env"][section].update({field: value}))
    policy_lib.load(edited)  # a consistent file on its own
    want = re.escape(f"{section}.{field}: the file has {value!r}, expected {shown}")
    with pytest.raises(policy_lib.PolicyFileError, match=want):
        policy_lib.load(edited, env_cfg=cfg)
    if section == "ego_mpc":  # eval's call: the ego MPC alone
        with pytest.raises(policy_lib.PolicyFileError, match=want):
            policy_lib.load(edited, mpc_cfg=mpc.ego_config())


def _set(tree, dotted, value):
    *heads, leaf = dotted.split(".")
    for h in heads:
        tree = tree[h]
    tree[leaf] = value


def _drop(arrays, key):
    del arrays[key]


KERNEL0 = "params/params/hidden_0/kernel"
# (name, edit of the meta record, edit of the arrays, the message expected after "policy file '...' ")
MALFORMED = [
    ("no_meta", None, lambda a: _drop(a, "meta"), r"has no 'meta' record"),
    ("meta_vector", None, lambda a: a.update(meta=np.array(["{}", "{}"])), r"'meta' array of shape \(2,\)"),
    ("meta_not_json", None, lambda a: a.update(meta=np.array("{oops")), r"'meta' record that is not JSON"),
    (
        "wrong_format",
        lambda m: m.update(format="other"),
        None,
        r"is not a jaxrace-policy file \(format='other'\)",
    ),
    ("version_99", lambda m: m.update(format_version=99), None, r"has format_version 99; this jaxrace reads"),
    ("no_network", lambda m: m.pop("network"), None, r"has a 'meta' record without 'network'"),
    ("no_env", lambda m: m.pop("env"), None, r"has a 'meta' record without 'env'"),
    (
        "size_text",
        lambda m: m.update(observation_size="36"),
        None,
        r"has 'meta' observation_size = '36', expected an integer",
    ),
    (
        "zero_layer",
        lambda m: _set(m, "network.hidden_layer_sizes", [0]),
        None,
        r"network\.hidden_layer_sizes = \[0\], expected positive integers",
    ),
    (
        "unknown_env_field",
        lambda m: _set(m, "env.ego_mpc.bogus", 1),
        None,
        r"malformed 'meta' env record: env\.ego_mpc: unknown field\(s\) \['bogus'\] for MPCConfig",
    ),
    (
        "env_wrong_type",
        lambda m: _set(m, "env.ego_mpc.horizon", "thirty"),
        None,
        r"env\.ego_mpc\.horizon: expected a number, got 'thirty'",
    ),
    (
        "env_invalid",
        lambda m: _set(m, "env.ego_mpc.ref_nodes", [10, 20, 40]),
        None,
        r"stores an invalid configuration: MPCConfig\.ref_nodes .* outside the horizon",
    ),
    ("obs_size", lambda m: m.update(observation_size=12), None, r"observation_size says 12"),
    (
        "action_size",
        lambda m: m.update(action_size=5),
        None,
        r"'residual' mapping takes 7 actions, 'meta' action_size says 5",
    ),
    ("no_std", None, lambda a: _drop(a, "normalizer/std"), r"lacks the array\(s\) \['normalizer/std'\]"),
    ("extra_array", None, lambda a: a.update(junk=np.zeros(3)), r"has unexpected array\(s\) \['junk'\]"),
    (
        "missing_leaf",
        None,
        lambda a: _drop(a, "params/params/hidden_0/bias"),
        r"missing \['params/params/hidden_0/bias'\], unexpected \[\]",
    ),
    (
        "extra_leaf",
        None,
        lambda a: a.update({"params/params/extra": np.zeros(2, np.float32)}),
        r"missing \[\], unexpected \['params/params/extra'\]",
    ),
    (
        "wrong_kernel_shape",
        None,
        lambda a: a.update({KERNEL0: np.zeros((3, 8), np.float32)}),
        r"array 'params/params/hidden_0/kernel' of shape \(3, 8\), its stored network needs \(\d+, 8\)",
    ),
    (
        "hidden_sizes_disagree",
        lambda m: _set(m, "network.hidden_layer_sizes", [16, 16]),
        None,
        r"has array 'params/params/hidden_0/bias' of shape \(8,\), its stored network needs \(16,\)",
    ),
    (
        "wrong_mean_shape",
        None,
        lambda a: a.update({"normalizer/mean": np.zeros(5, np.float32)}),
        r"'normalizer/mean' of shape \(5,\), its stored network needs \(\d+,\)",
    ),
    (
        "nan_weight",
        None,
        lambda a: a["params/params/hidden_1/kernel"].__setitem__((0, 0), np.nan),
        r"non-finite entries in array 'params/params/hidden_1/kernel'",
    ),
    (
        "zero_std",
        None,
        lambda a: a["normalizer/std"].__setitem__(0, 0.0),
        r"non-positive entries in array 'normalizer/std'",
    ),
    (
        "integer_weights",
        None,
        lambda a: a.update({KERNEL0: a[KERNEL0].astype(np.int64)}),
        r"array 'params/params/hidden_0/kernel' of dtype int64, expected floating point",
    ),
]


@pytest.mark.parametrize("name, edit_meta, edit_arrays, message", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_policy_files_raise_their_message(tmp_path, saved, name, edit_meta, edit_arrays, message):
    bad = _rewrite(saved[0], tmp_path / f"{name}.npz", edit_meta, edit_arrays)
    with pytest.raises(policy_lib.PolicyFileError, match=rf"^policy file '[^']*/{name}\.npz' .*{message}"):
        policy_lib.load(bad)


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.9, 0.999])
def test_truncated_policy_files_are_unreadable(tmp_path, saved, keep):
    data = open(saved[0], "rb").read()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: int(keep * len(data))])
    with pytest.raises(policy_lib.PolicyFileError, match=r"cut\.npz' is not a readable \.npz archive"):
        policy_lib.load(str(cut))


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


def test_upgrade_env_maps_the_flat_opponent_fields():
    flat = {"episode_steps": 200, "opp_attack": False, "opp_choose": True, "opp_preview_s": 0.5}
    up = config_io.upgrade_env(flat)
    assert up == {
        "episode_steps": 200,
        "opponent": {"preview_s": 0.5, "candidates": "follow"},
        "opp_guard": {"enabled": False},
    }
    assert config_io.upgrade_env({"opp_attack": True})["opponent"]["candidates"] == "follow+side"
    today = config_io.to_dict(env_lib.EnvConfig())
    assert config_io.upgrade_env(today) == today
    # A record from before the opponent's brake guard was trained without one.
    before_guard = {k: v for k, v in today.items() if k != "opp_guard"}
    up = config_io.from_dict(env_lib.EnvConfig, config_io.upgrade_env(before_guard))
    assert up.opp_guard.enabled is False and env_lib.EnvConfig().opp_guard.enabled is True
    # A record from before EnvConfig.ego_guided_solves: one guided solve a step, whatever today's default.
    before = {k: v for k, v in today.items() if k != "ego_guided_solves"}
    assert config_io.from_dict(env_lib.EnvConfig, config_io.upgrade_env(before)).ego_guided_solves == 1


def test_a_file_without_the_new_fields_keeps_what_it_was_trained_with(tmp_path):
    """Fields added after a file was written take the value that held when it was written
    (policy.LEGACY_VALUES): a file without ``refs.mapping`` or ``reward.kind`` was trained with the paper's
    mapping (2 N_p actions) and reward, never silently with today's defaults."""
    cfg = env_lib.EnvConfig()
    legacy = dataclasses.replace(
        cfg,
        refs=dataclasses.replace(cfg.refs, mapping="paper"),
        reward=dataclasses.replace(cfg.reward, kind="paper"),
    )
    path = str(tmp_path / "legacy.npz")
    _, params = _brax_params(legacy)
    policy_lib.save(path, params, legacy, HIDDEN)
    arrays = dict(np.load(path))
    meta = json.loads(str(arrays["meta"]))
    del meta["env"]["refs"]["mapping"], meta["env"]["reward"]["kind"]
    del meta["env"]["reward"]["opp_contact_penalty"]
    # ... and the opponent's settings in their old, flat layout (an opponent solving its attack alone)
    opponent = meta["env"].pop("opponent")
    meta["env"].update(
        opp_preview_s=0.8, opp_attack=True, opp_choose=False, passing=opponent["passing"] | {"lead_m": 3.0}
    )
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    pol = policy_lib.load(path)
    assert pol.ref_cfg.mapping == "paper" and pol.env_cfg.reward.kind == "paper"
    assert pol.env_cfg.reward.opp_contact_penalty == pol.env_cfg.reward.contact_penalty
    op = pol.env_cfg.opponent
    assert (op.preview_s, op.candidates, op.passing.lead_m) == (0.8, "side", 3.0)
    assert pol.action_size == 6
    with pytest.raises(
        policy_lib.PolicyFileError, match="refs.mapping: the file has 'paper', expected 'residual'"
    ):
        policy_lib.load(path, ref_cfg=references.ReferenceConfig())

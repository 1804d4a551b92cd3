"""The trained strategic policy as one small file, and the deterministic policy ``eval`` runs.

File format (``.npz``, written by :func:`save`; NumPy's zip of arrays, read without pickle; typically
0.1-1 MB)::

    "meta"                   0-d str array, JSON: {"format": "jaxrace-policy", "format_version": 1,
                             "env": EnvConfig as a dict (obs, refs, ego_mpc, ... nested),
                             "network": {"hidden_layer_sizes": [...], "activation": "relu",
                                         "distribution": "tanh_normal"},
                             "observation_size": int, "action_size": int,
                             "versions": {"jaxrace", "jax", "brax", "flax", "numpy", "python"},
                             "training": {...}  (free-form: steps, wall time, final metrics, command)}
    "normalizer/mean", "normalizer/std"     (obs,) brax's running mean / std of ξ
    "params/<path>"          the brax policy network's parameters, one array per leaf
                             (e.g. "params/params/hidden_0/kernel")

:func:`load` checks the file — present, a readable archive, the right format and version, the ``meta`` keys,
exactly the arrays of the stored network with the shapes, dtypes and finite values it needs — and, when given
the configs the caller will run the policy with, that they are the ones it was trained with, field by field:
the observation layout and scales (:class:`jaxrace.observation.ObsConfig`), the action scaling
(:class:`jaxrace.references.ReferenceConfig`) and the ego MPC problem the reference points enter
(:class:`jaxrace.mpc.MPCConfig`: horizon, dt, reference nodes and weights, every cost weight and margin; not
the projection numerics :data:`MPC_NUMERICS`). Any problem raises :class:`PolicyFileError` naming the file
and what is wrong; a mismatch names each field with the file's value and the expected one.

:meth:`Policy.act` is the deterministic (mean) action ``tanh(loc)`` of brax's tanh-Gaussian policy, on a
single observation (obs,) or a batch (B, obs), NumPy or JAX in, NumPy out.

``config_to_dict``, ``config_from_dict`` and ``config_diff`` are the helpers of :mod:`jaxrace.config_io`
under their older names.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import typing

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, traverse_util

from jaxrace import cli, config_io, references

FORMAT = "jaxrace-policy"
FORMAT_VERSION = 1


class PolicyFileError(ValueError):
    """A policy file is missing, unreadable, malformed, or does not match the configuration it is used with."""


# The config <-> dict helpers live in the JAX-free jaxrace.config_io; these names are kept for callers.
config_to_dict = config_io.to_dict
config_from_dict = config_io.from_dict
config_diff = config_io.diff


# --------------------------------------------------------------------------------------------------------
# The policy
# --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A loaded policy: the configs it was trained with and a deterministic ``act``.

    Attributes:
      path: the file it was loaded from.
      env_cfg: the :class:`jaxrace.env.EnvConfig` it was trained with.
      hidden_layer_sizes: MLP hidden sizes of the actor.
      normalizer_mean, normalizer_std: observation normaliser (obs,).
      params: brax policy-network parameters.
      meta: everything else stored in the file (versions, training record).
    """

    path: str
    env_cfg: typing.Any
    hidden_layer_sizes: tuple[int, ...]
    normalizer_mean: np.ndarray
    normalizer_std: np.ndarray
    params: typing.Any
    meta: dict

    @property
    def obs_cfg(self):
        """:class:`jaxrace.observation.ObsConfig` — build observations with exactly this."""
        return self.env_cfg.obs

    @property
    def ref_cfg(self):
        """:class:`jaxrace.references.ReferenceConfig` — map actions to references with exactly this."""
        return self.env_cfg.refs

    @property
    def mpc_cfg(self):
        """The ego's :class:`jaxrace.mpc.MPCConfig` (reference nodes ``k_i`` and weights ``w_i``)."""
        return self.env_cfg.ego_mpc

    # The names eval's controllers look for.
    obs_config = obs_cfg
    ref_config = ref_cfg
    mpc_config = mpc_cfg

    @property
    def observation_size(self) -> int:
        return int(self.normalizer_mean.shape[0])

    @property
    def action_size(self) -> int:
        return references.action_dim(self.env_cfg.ego_mpc, self.env_cfg.refs)

    def __post_init__(self):
        from brax.training.acme import running_statistics

        net = _network(self.observation_size, self.action_size, self.hidden_layer_sizes)
        norm = running_statistics.NestedMeanStd(
            mean=jnp.asarray(self.normalizer_mean), std=jnp.asarray(self.normalizer_std)
        )
        params = jax.tree_util.tree_map(jnp.asarray, self.params)

        def act(obs):
            logits = net.policy_network.apply(norm, params, obs)
            return net.parametric_action_distribution.mode(logits)

        object.__setattr__(self, "_act", jax.jit(act))

    def act_jax(self, obs):
        """Deterministic action (JAX in, JAX out; jit-compiled, traceable inside a caller's jit)."""
        return self._act(obs)

    def act(self, obs) -> np.ndarray:
        """Deterministic (mean) action ``tanh(loc)`` in [-1, 1]^(2 N_p) for ξ (obs,) or (B, obs)."""
        obs = jnp.asarray(obs, jnp.float32)
        if obs.shape[-1] != self.observation_size:
            raise ValueError(
                f"{self.path}: observation has {obs.shape[-1]} entries, the policy expects {self.observation_size} "
                f"(ObsConfig layout {self.obs_cfg.layout!r})"
            )
        return np.asarray(self._act(obs))


def _network(obs_size: int, action_size: int, hidden: tuple[int, ...]):
    from brax.training.acme import running_statistics
    from brax.training.agents.sac import networks as sac_networks

    return sac_networks.make_sac_networks(
        observation_size=obs_size,
        action_size=action_size,
        preprocess_observations_fn=running_statistics.normalize,
        hidden_layer_sizes=tuple(hidden),
    )


def _versions() -> dict:
    import brax
    import flax

    import jaxrace

    return {
        "jaxrace": jaxrace.__version__,
        "jax": jax.__version__,
        "brax": brax.__version__,
        "flax": flax.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def save(path: str, params, env_cfg, hidden_layer_sizes, training: dict | None = None) -> str:
    """Write a policy file atomically.

    Args:
      path: destination (``.npz``).
      params: brax's ``(normalizer_params, policy_params)`` as returned by ``sac.train`` (normaliser: any
        object with ``mean`` and ``std``).
      env_cfg: the :class:`jaxrace.env.EnvConfig` trained with.
      hidden_layer_sizes: the actor's hidden sizes.
      training: free-form JSON-able record (steps, wall time, final metrics, command line).
    Returns:
      ``path``.
    """
    norm, policy_params = params
    mean = np.asarray(norm.mean, np.float32)
    std = np.asarray(norm.std, np.float32)
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "env": config_to_dict(env_cfg),
        "network": {
            "hidden_layer_sizes": [int(h) for h in hidden_layer_sizes],
            "activation": "relu",
            "distribution": "tanh_normal",
        },
        "observation_size": int(mean.shape[0]),
        "action_size": int(references.action_dim(env_cfg.ego_mpc, env_cfg.refs)),
        "versions": _versions(),
        "training": training or {},
    }
    flat = traverse_util.flatten_dict(
        serialization.to_state_dict(jax.tree_util.tree_map(np.asarray, policy_params)), sep="/"
    )
    arrays = {
        "meta": np.array(json.dumps(meta, sort_keys=True)),
        "normalizer/mean": mean,
        "normalizer/std": std,
    }
    arrays.update({f"params/{k}": np.asarray(v, np.float32) for k, v in flat.items()})
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    cli.atomic_write(path, buf.getvalue())
    return path


# Fields of MPCConfig that do not change what an action means: the search numerics of the track-frame
# projection (the frames found are the same while the window covers the car) and the smoothing of the
# avoidance hinge (a C2 blend within a band of 0.05 of the ellipse's edge, about 7 cm across the other car and
# 17 cm along it, that changes the penalty by at most w_avoid delta^2 / 3 so that the Newton solvers do not
# cycle across the edge). Every other field shapes the problem that the reference points enter, so it is
# compared on load.
MPC_NUMERICS = ("frame_window", "frame_step_factor", "avoid_smoothing")
# What a field added since a file was written meant when it was written: files without
# ``refs.mapping`` were trained with the paper's mapping, files without ``reward.kind`` with its reward, files
# without ``reward.opp_contact_penalty`` blamed the ego for every contact, files without
# ``refs.gate_threshold`` opened the gate from a raw action of 0 (config_io.LEGACY_VALUES).
LEGACY_VALUES = config_io.LEGACY_VALUES
_ARRAYS = ("meta", "normalizer/mean", "normalizer/std")


def _fail(path, problem: str) -> PolicyFileError:
    return PolicyFileError(f"policy file {path!r} {problem}")


def _read_arrays(path: str) -> dict:
    if not os.path.isfile(path):
        raise _fail(path, "does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / numpy raise several unrelated types on garbage
        raise _fail(path, f"is not a readable .npz archive ({type(e).__name__}: {e})") from e


def _read_meta(path: str, arrays: dict) -> dict:
    if "meta" not in arrays:
        raise _fail(path, f"has no 'meta' record (arrays: {sorted(arrays)[:6]})")
    raw = arrays["meta"]
    if raw.shape != () or raw.dtype.kind != "U":
        raise _fail(path, f"has a 'meta' array of shape {raw.shape} {raw.dtype}, expected one JSON string")
    try:
        meta = json.loads(str(raw))
    except ValueError as e:
        raise _fail(path, f"has a 'meta' record that is not JSON ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _fail(path, f"is not a {FORMAT} file (format={_get(meta, 'format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise _fail(
            path,
            f"has format_version {meta.get('format_version')!r}; this jaxrace reads version {FORMAT_VERSION}",
        )
    for key, kind, what in (
        ("env", dict, "a mapping"),
        ("network", dict, "a mapping"),
        ("observation_size", int, "an integer"),
        ("action_size", int, "an integer"),
    ):
        if key not in meta:
            raise _fail(path, f"has a 'meta' record without {key!r}")
        if not isinstance(meta[key], kind) or isinstance(meta[key], bool):
            raise _fail(path, f"has 'meta' {key} = {meta[key]!r}, expected {what}")
    hidden = meta["network"].get("hidden_layer_sizes")
    if not (
        isinstance(hidden, list)
        and hidden
        and all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in hidden)
    ):
        raise _fail(path, f"has 'meta' network.hidden_layer_sizes = {hidden!r}, expected positive integers")
    return meta


def _check_arrays(path: str, arrays: dict, obs_size: int, expected_params: dict):
    """Names, shapes, dtypes and finiteness of every array against the stored architecture."""
    missing = [k for k in _ARRAYS if k not in arrays]
    if missing:
        raise _fail(path, f"lacks the array(s) {missing}")
    unexpected = sorted(k for k in arrays if k not in _ARRAYS and not k.startswith("params/"))
    if unexpected:
        raise _fail(path, f"has unexpected array(s) {unexpected}")
    got = {k: v for k, v in arrays.items() if k.startswith("params/")}
    want = {"normalizer/mean": (obs_size,), "normalizer/std": (obs_size,), **expected_params}
    absent = sorted(set(want) - set(arrays))
    extra = sorted(set(got) - set(want))
    if absent or extra:
        raise _fail(
            path,
            f"does not hold the parameters of its stored network (hidden_layer_sizes and sizes in 'meta'): "
            f"missing {absent}, unexpected {extra}",
        )
    for name, shape in want.items():
        v = arrays[name]
        if v.dtype.kind != "f":
            raise _fail(path, f"has array {name!r} of dtype {v.dtype}, expected floating point")
        if tuple(v.shape) != tuple(shape):
            raise _fail(
                path, f"has array {name!r} of shape {tuple(v.shape)}, its stored network needs {tuple(shape)}"
            )
        if not np.all(np.isfinite(v)):
            raise _fail(path, f"has non-finite entries in array {name!r}")
    if not np.all(arrays["normalizer/std"] > 0):
        raise _fail(path, "has non-positive entries in array 'normalizer/std'")


def _compare(trained_env, obs_cfg, ref_cfg, mpc_cfg) -> list[str]:
    """``"field: the file has X, expected Y"`` for each field of the given configs that differs from the
    trained one (the ego MPC's fields but :data:`MPC_NUMERICS`)."""
    out = []
    for section, trained, requested, skip in (
        ("obs", trained_env.obs, obs_cfg, ()),
        ("refs", trained_env.refs, ref_cfg, ()),
        ("ego_mpc", trained_env.ego_mpc, mpc_cfg, MPC_NUMERICS),
    ):
        if requested is None:
            continue
        for name, have, want in config_io.differences(trained, requested):
            if name not in skip:
                out.append(f"{section}.{name}: the file has {have!r}, expected {want!r}")
    return out


def load(path: str, obs_cfg=None, ref_cfg=None, mpc_cfg=None, env_cfg=None) -> Policy:
    """Load and validate a policy file.

    Args:
      path: the file written by :func:`save`.
      obs_cfg, ref_cfg, mpc_cfg: if given, the observation, reference and ego-MPC configs the caller will
        run the policy with; each must equal the trained one field by field (for ``mpc_cfg`` every field
        but the projection numerics :data:`MPC_NUMERICS`: horizon, dt, weights such as ``q_s``, ``q_d``,
        ``w_progress``, ``w_avoid``, ``lambda_ref``, reference nodes and weights, margins).
      env_cfg: if given, a full :class:`jaxrace.env.EnvConfig` whose ``obs``, ``refs`` and ``ego_mpc``
        stand in for those not given.
    Raises:
      PolicyFileError: naming ``path`` and what is wrong (for a mismatch: each field, the file's value and
        the expected one).
    """
    from jaxrace import env as env_lib

    arrays = _read_arrays(path)
    meta = _read_meta(path, arrays)
    meta["env"] = config_io.upgrade_env(meta["env"])
    try:
        trained_env = config_from_dict(env_lib.EnvConfig, meta["env"], "env")
    except TypeError as e:
        raise _fail(path, f"has a malformed 'meta' env record: {e}") from e
    except ValueError as e:
        raise _fail(path, f"stores an invalid configuration: {e}") from e
    hidden = tuple(meta["network"]["hidden_layer_sizes"])
    obs_size = trained_env.obs.size
    act_size = references.action_dim(trained_env.ego_mpc, trained_env.refs)
    if meta["observation_size"] != obs_size:
        raise _fail(
            path,
            f"is inconsistent: its ObsConfig gives {obs_size} observations, 'meta' observation_size says "
            f"{meta['observation_size']}",
        )
    if meta["action_size"] != act_size:
        raise _fail(
            path,
            f"is inconsistent: its {trained_env.refs.mapping!r} mapping takes {act_size} actions, 'meta' "
            f"action_size says {meta['action_size']}",
        )
    net = _network(obs_size, act_size, hidden)
    shapes = jax.eval_shape(net.policy_network.init, jax.random.PRNGKey(0))
    expected = {
        f"params/{k}": tuple(v.shape)
        for k, v in traverse_util.flatten_dict(serialization.to_state_dict(shapes), sep="/").items()
    }
    _check_arrays(path, arrays, obs_size, expected)
    mean = np.asarray(arrays["normalizer/mean"], np.float32)
    std = np.asarray(arrays["normalizer/std"], np.float32)
    params = traverse_util.unflatten_dict(
        {
            k[len("params/") :]: np.asarray(v, np.float32)
            for k, v in arrays.items()
            if k.startswith("params/")
        },
        sep="/",
    )

    if env_cfg is not None:
        obs_cfg = obs_cfg or env_cfg.obs
        ref_cfg = ref_cfg or env_cfg.refs
        mpc_cfg = mpc_cfg or env_cfg.ego_mpc
    mismatches = _compare(trained_env, obs_cfg, ref_cfg, mpc_cfg)
    if mismatches:
        raise _fail(
            path,
            "was trained with a different configuration than the one given: " + "; ".join(mismatches),
        )
    return Policy(
        path=path,
        env_cfg=trained_env,
        hidden_layer_sizes=hidden,
        normalizer_mean=mean,
        normalizer_std=std,
        params=params,
        meta=meta,
    )


def _get(tree, key):
    return tree.get(key) if isinstance(tree, dict) else type(tree).__name__

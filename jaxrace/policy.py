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

:func:`load` checks the file (present, readable, the right format and version, array shapes that agree with
the stored observation/action sizes and configs) and, when given the configs the caller will run the policy
with, that they match the ones it was trained with — the observation layout and scales
(:class:`jaxrace.observation.ObsConfig`), the action scaling (:class:`jaxrace.references.ReferenceConfig`)
and the ego MPC's reference nodes and weights (:class:`jaxrace.mpc.MPCConfig`). Any problem raises
:class:`PolicyFileError` naming the file and the mismatch.

:meth:`Policy.act` is the deterministic (mean) action ``tanh(loc)`` of brax's tanh-Gaussian policy, on a
single observation (obs,) or a batch (B, obs), NumPy or JAX in, NumPy out.

The generic helpers :func:`config_to_dict`, :func:`config_from_dict` and :func:`config_diff` (nested frozen
dataclasses <-> JSON-able dicts) are shared with the training CLI.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import tempfile
import types
import typing

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, traverse_util

FORMAT = "jaxrace-policy"
FORMAT_VERSION = 1


class PolicyFileError(ValueError):
    """A policy file is missing, unreadable, malformed, or does not match the configuration it is used with."""


# --------------------------------------------------------------------------------------------------------
# Nested config dataclasses <-> dicts
# --------------------------------------------------------------------------------------------------------


def config_to_dict(cfg) -> dict:
    """A (nested) dataclass as a JSON-able dict (tuples become lists)."""

    def conv(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        if isinstance(v, (np.generic,)):
            return v.item()
        return v

    return conv(cfg)


def _field_types(cls) -> dict:
    return typing.get_type_hints(cls)


def _coerce(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected a mapping for {tp.__name__}, got {type(value).__name__}")
        return config_from_dict(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"{where}: expected a sequence, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        return tuple(_coerce(a, v, where) for a, v in zip(args, value))
    if tp is float:
        return float(value)
    if tp is int:
        if isinstance(value, float) and not value.is_integer():
            raise TypeError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if tp is bool:
        return bool(value)
    return value


def config_from_dict(cls, data: dict, where: str = ""):
    """Rebuild a (nested) config dataclass ``cls`` from :func:`config_to_dict` output. Unknown keys raise;
    missing keys take the class default (so files written before a field was added still load)."""
    hints = _field_types(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise TypeError(f"{where or cls.__name__}: unknown field(s) {unknown} for {cls.__name__}")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(hints[f.name], data[f.name], f"{where}.{f.name}" if where else f.name)
    return cls(**kwargs)


def config_diff(a, b, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two configs (dataclasses or their dicts) differ, with both values."""
    da = a if isinstance(a, dict) else config_to_dict(a)
    db = b if isinstance(b, dict) else config_to_dict(b)
    out = []
    for k in sorted(set(da) | set(db)):
        name = f"{prefix}{k}"
        va, vb = da.get(k, "<absent>"), db.get(k, "<absent>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out.extend(config_diff(va, vb, name + "."))
        elif not _same(va, vb):
            out.append(f"{name}: {va!r} vs {vb!r}")
    return out


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return float(a) == float(b) or (np.isnan(a) and np.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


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
        return 2 * self.env_cfg.ego_mpc.num_refs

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


def _atomic_write(path: str, data: bytes):
    """Write ``data`` to ``path`` through a temporary file in the same directory and ``os.replace``."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the result is an ordinary shared file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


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
        "action_size": int(2 * env_cfg.ego_mpc.num_refs),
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
    _atomic_write(path, buf.getvalue())
    return path


def load(path: str, obs_cfg=None, ref_cfg=None, mpc_cfg=None, env_cfg=None) -> Policy:
    """Load and validate a policy file.

    Args:
      path: the file written by :func:`save`.
      obs_cfg, ref_cfg, mpc_cfg: if given, the observation, reference and ego-MPC configs the caller will
        use; each must equal the trained one (for ``mpc_cfg`` the fields that define the action:
        ``horizon``, ``dt``, ``ref_nodes``, ``ref_weights``).
      env_cfg: if given, a full :class:`jaxrace.env.EnvConfig` whose ``obs``, ``refs`` and ego MPC are
        checked as above.
    Raises:
      PolicyFileError: naming ``path`` and what is wrong.
    """
    from jaxrace import env as env_lib

    if not os.path.isfile(path):
        raise PolicyFileError(f"policy file {path!r} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / numpy raise several unrelated types on garbage
        raise PolicyFileError(
            f"policy file {path!r} is not a readable .npz archive ({type(e).__name__}: {e})"
        ) from e
    try:
        meta = json.loads(str(arrays["meta"]))
    except (KeyError, ValueError) as e:
        raise PolicyFileError(
            f"policy file {path!r} has no readable 'meta' record ({type(e).__name__}: {e})"
        ) from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise PolicyFileError(
            f"policy file {path!r} is not a {FORMAT} file (format={_get(meta, 'format')!r})"
        )
    if meta.get("format_version") != FORMAT_VERSION:
        raise PolicyFileError(
            f"policy file {path!r} has format_version {meta.get('format_version')!r}; this jaxrace reads "
            f"version {FORMAT_VERSION}"
        )
    try:
        trained_env = config_from_dict(env_lib.EnvConfig, meta["env"], "env")
        hidden = tuple(int(h) for h in meta["network"]["hidden_layer_sizes"])
        mean = np.asarray(arrays["normalizer/mean"], np.float32)
        std = np.asarray(arrays["normalizer/std"], np.float32)
        params = traverse_util.unflatten_dict(
            {k[len("params/") :]: v for k, v in arrays.items() if k.startswith("params/")}, sep="/"
        )
    except (KeyError, TypeError, ValueError) as e:
        raise PolicyFileError(f"policy file {path!r} is malformed: {type(e).__name__}: {e}") from e

    obs_size, act_size = trained_env.obs.size, 2 * trained_env.ego_mpc.num_refs
    problems = []
    if meta.get("observation_size") != obs_size or mean.shape != (obs_size,) or std.shape != (obs_size,):
        problems.append(
            f"observation size: the stored ObsConfig gives {obs_size}, the file says {meta.get('observation_size')}, "
            f"the normaliser has shape {mean.shape}"
        )
    if meta.get("action_size") != act_size:
        problems.append(f"action size: 2 N_p = {act_size}, the file says {meta.get('action_size')}")
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std > 0)):
        problems.append("the observation normaliser has non-finite or non-positive entries")
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves or not all(np.all(np.isfinite(np.asarray(v))) for v in leaves):
        problems.append("the network parameters are empty or non-finite")
    else:
        try:
            expected = jax.eval_shape(
                _network(obs_size, act_size, hidden).policy_network.init, jax.random.PRNGKey(0)
            )
            want = jax.tree_util.tree_map(lambda s: tuple(s.shape), serialization.to_state_dict(expected))
            got = jax.tree_util.tree_map(lambda v: tuple(np.shape(v)), params)
            if want != got:
                problems.append(
                    f"network parameter shapes {got} differ from the stored architecture's {want}"
                )
        except Exception as e:
            problems.append(f"cannot rebuild the network ({type(e).__name__}: {e})")
    if problems:
        raise PolicyFileError(f"policy file {path!r} is inconsistent: " + "; ".join(problems))

    checks = []
    if env_cfg is not None:
        obs_cfg = obs_cfg or env_cfg.obs
        ref_cfg = ref_cfg or env_cfg.refs
        mpc_cfg = mpc_cfg or env_cfg.ego_mpc
    if obs_cfg is not None:
        checks += [f"obs.{d}" for d in config_diff(trained_env.obs, obs_cfg)]
    if ref_cfg is not None:
        checks += [f"refs.{d}" for d in config_diff(trained_env.refs, ref_cfg)]
    if mpc_cfg is not None:
        keys = ("horizon", "dt", "ref_nodes", "ref_weights")
        a = {k: getattr(trained_env.ego_mpc, k) for k in keys}
        b = {k: getattr(mpc_cfg, k) for k in keys}
        checks += [f"ego_mpc.{d}" for d in config_diff(config_to_dict(a), config_to_dict(b))]
    if checks:
        raise PolicyFileError(
            f"policy file {path!r} was trained with a different configuration (trained vs requested): "
            + "; ".join(checks)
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

"""brax's SAC, driven as one compiled chunk function with a full, resumable training state.

The algorithm is brax 0.14.2's ``brax.training.agents.sac.train`` step for step — the same networks
(``sac.networks.make_sac_networks``), losses (``sac.losses.make_losses``: tanh-Gaussian actor, twin
critics, learned temperature with target entropy ``-|A|/2``), gradient updates
(``training.gradients.gradient_update_fn`` with Adam), Polyak target update, uniform replay
(``training.replay_buffers.UniformSamplingQueue``, with a circular insert: :class:`RingReplay`), running observation statistics
(``acme.running_statistics``) and transition collection (``training.acting.actor_step``). Only the driver
differs, because with two MPC solves in every env step compilation dominates short runs and brax's driver
(measured on this project's env) compiles the MPC-carrying programs five or more times per run: a pmapped
prefill, a pmapped training epoch, the evaluator's reset and its unroll — twice, because the second
evaluation sees differently placed parameters — and the epoch again after a restore; its checkpoints hold
only the policy and normaliser, so a resume restarts critics, temperature and replay; and in 0.14.2 its
restore path fails outright (unreplicated arrays in a pmapped state).

Here:

* :meth:`Trainer.chunk` is ONE ``jit``-compiled ``lax.scan`` of ``steps_per_chunk`` vectorised env steps,
  each followed (under a ``lax.cond`` on the replay size, so prefill and training share the program) by
  ``grad_updates_per_step`` SGD steps, exactly brax's ``training_step``. It is compiled once per run.
* Episode statistics come from the training episodes themselves: brax's ``EpisodeWrapper`` accumulates each
  lane's metrics; the chunk sums them over the lanes that finish, so every chunk reports per-episode means
  (return, overtake rate, collision rate, off-track rate, mean lead, overtake time, ...).
* The whole carry — networks, optimiser moments, temperature, normaliser, replay buffer, the in-flight env
  states and the PRNG key — is a pytree: :func:`save_state` / :func:`load_state` write / read it as one
  ``.npz`` (atomically), so ``--resume`` continues the interrupted run where its last checkpoint left it.
"""

from __future__ import annotations

import dataclasses
import io
import json

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training import acting, gradients, replay_buffers
from brax.training import types as brax_types
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import losses as sac_losses
from brax.training.agents.sac import networks as sac_networks

from jaxrace import cli, wrappers
from jaxrace import env as env_lib

STATE_FORMAT = "jaxrace-train-state"
STATE_FORMAT_VERSION = 1


@flax.struct.dataclass
class TrainingState:
    """The learner (brax's ``sac.train.TrainingState`` without the pmap replication)."""

    policy_optimizer_state: optax.OptState
    policy_params: brax_types.Params
    q_optimizer_state: optax.OptState
    q_params: brax_types.Params
    target_q_params: brax_types.Params
    gradient_steps: jax.Array
    alpha_optimizer_state: optax.OptState
    alpha_params: jax.Array
    normalizer_params: running_statistics.RunningStatisticsState


@flax.struct.dataclass
class Carry:
    """Everything a run carries between chunks (and in a checkpoint)."""

    training: TrainingState
    env_state: object
    buffer: replay_buffers.ReplayBufferState
    key: jax.Array


class RingReplay(replay_buffers.UniformSamplingQueue):
    """brax's ``UniformSamplingQueue`` (same state, same uniform sampling with replacement) with a circular
    insert: once full, brax's queue ``jnp.roll``s the whole buffer on every insert (a 0.3 GB copy per env
    step at 1e6 transitions); this one overwrites the oldest rows in place. ``insert_position`` counts
    valid rows (<= capacity); ``sample_position`` is the next row to overwrite."""

    def insert_internal(self, buffer_state, samples):
        update = self._flatten_fn(samples)
        cap, n = self._data_shape[0], update.shape[0]
        idx = jnp.mod(buffer_state.sample_position + jnp.arange(n), cap)
        data = buffer_state.data.at[idx].set(update)
        return buffer_state.replace(
            data=data,
            insert_position=jnp.minimum(buffer_state.insert_position + n, cap),
            sample_position=jnp.mod(buffer_state.sample_position + n, cap),
        )

    def sample_internal(self, buffer_state):
        key, sample_key = jax.random.split(buffer_state.key)
        idx = jax.random.randint(
            sample_key, (self._sample_batch_size,), minval=0, maxval=buffer_state.insert_position
        )
        batch = jnp.take(buffer_state.data, idx, axis=0, mode="clip")
        return buffer_state.replace(key=key), self._unflatten_fn(batch)

    def size(self, buffer_state):
        return buffer_state.insert_position


@dataclasses.dataclass(frozen=True)
class SACSettings:
    """The SAC hyper-parameters the chunk function closes over (from :class:`train.config.TrainConfig`).

    Attributes:
      num_envs: env lanes.
      steps_per_chunk: vectorised env steps per compiled chunk.
      learning_rate: actor and critic Adam rate.
      batch_size: SGD minibatch.
      replay_size: replay capacity.
      grad_updates_per_step: SGD steps per vectorised env step.
      discounting: gamma.
      tau: Polyak rate.
      reward_scaling: reward factor in the critic target.
      hidden_layer_sizes: MLP hidden sizes.
      normalize_observations: running mean/std normaliser.
    """

    num_envs: int
    steps_per_chunk: int
    learning_rate: float
    batch_size: int
    replay_size: int
    grad_updates_per_step: int
    discounting: float
    tau: float
    reward_scaling: float
    hidden_layer_sizes: tuple[int, ...]
    normalize_observations: bool


class Trainer:
    """brax SAC on a wrapped (batched) brax env; see the module docstring."""

    def __init__(self, wrapped_env, settings: SACSettings):
        self.env = wrapped_env
        self.s = s = settings
        obs_size, act_size = wrapped_env.observation_size, wrapped_env.action_size
        normalize = running_statistics.normalize if s.normalize_observations else (lambda x, y: x)
        self.network = sac_networks.make_sac_networks(
            observation_size=obs_size,
            action_size=act_size,
            preprocess_observations_fn=normalize,
            hidden_layer_sizes=s.hidden_layer_sizes,
        )
        self.make_policy = sac_networks.make_inference_fn(self.network)
        self.alpha_optimizer = optax.adam(learning_rate=3e-4)  # brax's fixed temperature rate
        self.policy_optimizer = optax.adam(learning_rate=s.learning_rate)
        self.q_optimizer = optax.adam(learning_rate=s.learning_rate)
        dummy_obs, dummy_action = jnp.zeros((obs_size,)), jnp.zeros((act_size,))
        dummy = brax_types.Transition(
            observation=dummy_obs,
            action=dummy_action,
            reward=0.0,
            discount=0.0,
            next_observation=dummy_obs,
            extras={"state_extras": {"truncation": 0.0}, "policy_extras": {}},
        )
        self.replay = RingReplay(
            max_replay_size=s.replay_size,
            dummy_data_sample=dummy,
            sample_batch_size=s.batch_size * s.grad_updates_per_step,
        )
        alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
            sac_network=self.network,
            reward_scaling=s.reward_scaling,
            discounting=s.discounting,
            action_size=act_size,
        )
        self._alpha_update = gradients.gradient_update_fn(
            alpha_loss, self.alpha_optimizer, pmap_axis_name=None
        )
        self._critic_update = gradients.gradient_update_fn(critic_loss, self.q_optimizer, pmap_axis_name=None)
        self._actor_update = gradients.gradient_update_fn(
            actor_loss, self.policy_optimizer, pmap_axis_name=None
        )
        self.chunk = jax.jit(self._chunk, donate_argnums=(0,))
        self.obs_size, self.action_size = obs_size, act_size

    # -- state ----------------------------------------------------------------------------------------------
    def init(self, key) -> Carry:
        """Fresh networks (brax's initialisation), empty replay, reset envs."""
        k_policy, k_q, k_env, k_rb, k_run = jax.random.split(key, 5)
        policy_params = self.network.policy_network.init(k_policy)
        q_params = self.network.q_network.init(k_q)
        log_alpha = jnp.asarray(0.0, jnp.float32)
        training = TrainingState(
            policy_optimizer_state=self.policy_optimizer.init(policy_params),
            policy_params=policy_params,
            q_optimizer_state=self.q_optimizer.init(q_params),
            q_params=q_params,
            target_q_params=q_params,
            gradient_steps=jnp.zeros((), jnp.int32),
            alpha_optimizer_state=self.alpha_optimizer.init(log_alpha),
            alpha_params=log_alpha,
            normalizer_params=running_statistics.init_state(
                specs.Array((self.obs_size,), jnp.dtype("float32"))
            ),
        )
        env_state = jax.jit(self.env.reset)(jax.random.split(k_env, self.s.num_envs))
        carry = Carry(training=training, env_state=env_state, buffer=self.replay.init(k_rb), key=k_run)
        # The chunk donates its input: give every leaf its own buffer (target_q_params starts as q_params).
        # The explicit dtype also makes every leaf strongly typed (brax's normaliser holds ``std_eps`` as a
        # Python float, weakly typed): a state read back from a checkpoint is strongly typed, and any difference
        # of signature would make a resumed run recompile the chunk instead of loading it from the cache.
        return jax.tree_util.tree_map(lambda x: jnp.array(x, dtype=jnp.asarray(x).dtype, copy=True), carry)

    # -- one SGD step (brax's sgd_step) ---------------------------------------------------------------------
    def _sgd_step(self, carry, transitions):
        ts, key = carry
        key, k_alpha, k_critic, k_actor = jax.random.split(key, 4)
        alpha_loss, alpha_params, alpha_opt = self._alpha_update(
            ts.alpha_params,
            ts.policy_params,
            ts.normalizer_params,
            transitions,
            k_alpha,
            optimizer_state=ts.alpha_optimizer_state,
        )
        alpha = jnp.exp(ts.alpha_params)
        critic_loss, q_params, q_opt = self._critic_update(
            ts.q_params,
            ts.policy_params,
            ts.normalizer_params,
            ts.target_q_params,
            alpha,
            transitions,
            k_critic,
            optimizer_state=ts.q_optimizer_state,
        )
        actor_loss, policy_params, policy_opt = self._actor_update(
            ts.policy_params,
            ts.normalizer_params,
            ts.q_params,
            alpha,
            transitions,
            k_actor,
            optimizer_state=ts.policy_optimizer_state,
        )
        target = jax.tree_util.tree_map(
            lambda x, y: x * (1 - self.s.tau) + y * self.s.tau, ts.target_q_params, q_params
        )
        ts = ts.replace(
            policy_optimizer_state=policy_opt,
            policy_params=policy_params,
            q_optimizer_state=q_opt,
            q_params=q_params,
            target_q_params=target,
            gradient_steps=ts.gradient_steps + 1,
            alpha_optimizer_state=alpha_opt,
            alpha_params=alpha_params,
        )
        m = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": jnp.exp(alpha_params),
        }
        return (ts, key), m

    def _learn(self, ts, buffer, key):
        buffer, transitions = self.replay.sample(buffer)
        transitions = jax.tree_util.tree_map(
            lambda x: jnp.reshape(x, (self.s.grad_updates_per_step, -1) + x.shape[1:]), transitions
        )
        (ts, _), m = jax.lax.scan(self._sgd_step, (ts, key), transitions)
        return ts, buffer, jax.tree_util.tree_map(jnp.mean, m), jnp.ones((), jnp.float32)

    def _skip(self, ts, buffer, key):
        zero = jnp.zeros((), jnp.float32)
        return ts, buffer, {"critic_loss": zero, "actor_loss": zero, "alpha_loss": zero, "alpha": zero}, zero

    # -- the chunk ------------------------------------------------------------------------------------------
    def _chunk(self, carry: Carry, min_replay_size):
        """``steps_per_chunk`` x (collect ``num_envs`` transitions, then SGD once the replay holds
        ``min_replay_size`` of them, and at least one batch).

        ``min_replay_size`` is an argument of the compiled program, not a constant of it, so that a resume
        may wait for a refilled buffer of another size without compiling the chunk again.

        Returns ``(carry, stats)``: sums over the finished episodes and over the SGD steps, which
        :func:`summarize` turns into means."""
        names = tuple(carry.env_state.info["episode_metrics"].keys())
        per_step = tuple(n for n in names if n.endswith("per_step"))
        ready = jnp.maximum(jnp.asarray(min_replay_size, jnp.int32), self.s.batch_size)

        def step(c, _):
            ts, env_state, buffer, key = c
            key, k_act, k_learn = jax.random.split(key, 3)
            policy = self.make_policy((ts.normalizer_params, ts.policy_params))
            env_state, tr = acting.actor_step(
                self.env, env_state, policy, k_act, extra_fields=("truncation",)
            )
            ts = ts.replace(normalizer_params=running_statistics.update(ts.normalizer_params, tr.observation))
            buffer = self.replay.insert(buffer, tr)
            learn = self.replay.size(buffer) >= ready
            ts, buffer, m, learned = jax.lax.cond(learn, self._learn, self._skip, ts, buffer, k_learn)
            done = env_state.done
            em = env_state.info["episode_metrics"]
            length = jnp.maximum(em["length"], 1.0)
            ep = {n: jnp.sum(done * (em[n] / length if n in per_step else em[n])) for n in names}
            ep["episodes"] = jnp.sum(done)
            ep["truncated"] = jnp.sum(done * env_state.info["truncation"])
            count = {"stale_resets": jnp.sum(env_state.metrics["stale_reset"]), "steps": jnp.ones(())}
            sgd = {k: v * learned for k, v in m.items()}
            sgd["sgd_blocks"] = learned
            return (ts, env_state, buffer, key), (ep, sgd, count)

        (ts, env_state, buffer, key), (ep, sgd, count) = jax.lax.scan(
            step,
            (carry.training, carry.env_state, carry.buffer, carry.key),
            None,
            length=self.s.steps_per_chunk,
        )
        stats = {
            "episode": jax.tree_util.tree_map(jnp.sum, ep),
            "sgd": jax.tree_util.tree_map(jnp.sum, sgd),
            "count": jax.tree_util.tree_map(jnp.sum, count),
            "buffer_size": self.replay.size(buffer),
            "gradient_steps": ts.gradient_steps,
        }
        return Carry(training=ts, env_state=env_state, buffer=buffer, key=key), stats

    def params(self, carry: Carry):
        """brax's ``(normalizer_params, policy_params)`` — what :func:`jaxrace.policy.save` exports."""
        return carry.training.normalizer_params, carry.training.policy_params


def summarize(stats) -> dict:
    """Per-episode means (``episode/...``; NaN when no episode finished) and SGD means (``training/...``)."""
    ep = {k: float(v) for k, v in jax.device_get(stats["episode"]).items()}
    sgd = {k: float(v) for k, v in jax.device_get(stats["sgd"]).items()}
    n = ep.pop("episodes")
    out = {"episodes": int(n)}
    for k, v in ep.items():
        name = {"sum_reward": "return", "length": "length"}.get(k, k)
        out[f"episode/{name}"] = v / n if n > 0 else float("nan")
    blocks = sgd.pop("sgd_blocks")
    for k, v in sgd.items():
        out[f"training/{k}"] = v / blocks if blocks > 0 else float("nan")
    out["training/buffer_size"] = int(stats["buffer_size"])
    out["stale_resets"] = int(stats["count"]["stale_resets"])
    out["training/gradient_steps"] = int(stats["gradient_steps"])
    return out


# --------------------------------------------------------------------------------------------------------
# Checkpoints: the whole carry as one .npz
# --------------------------------------------------------------------------------------------------------


def save_state(path: str, carry: Carry, meta: dict, include_replay: bool = True):
    """Write the carry atomically (temporary file + ``os.replace``). Without ``include_replay`` the replay
    buffer's data is stored empty (a resume then refills it); everything else is always stored."""
    if not include_replay:
        carry = carry.replace(
            buffer=carry.buffer.replace(
                data=jnp.zeros((0,) + carry.buffer.data.shape[1:], carry.buffer.data.dtype),
                insert_position=jnp.zeros_like(carry.buffer.insert_position),
                sample_position=jnp.zeros_like(carry.buffer.sample_position),
            )
        )
    leaves = jax.device_get(jax.tree_util.tree_leaves(carry))
    full = {
        "format": STATE_FORMAT,
        "format_version": STATE_FORMAT_VERSION,
        "include_replay": include_replay,
        **meta,
    }
    arrays = {"meta": np.array(json.dumps(full, sort_keys=True))}
    arrays.update({f"leaf_{i:05d}": np.asarray(v) for i, v in enumerate(leaves)})
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    cli.atomic_write(path, buf.getvalue())


def read_state_meta(path: str) -> dict:
    """The ``meta`` record of a checkpoint (cheap: one array of the archive)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


def load_state(path: str, template: Carry) -> Carry:
    """Read a checkpoint into the structure of ``template`` (a fresh :meth:`Trainer.init` of the same
    config); every leaf's shape and dtype must match, else ``ValueError`` naming the file and the leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    return jax.tree_util.tree_unflatten(treedef, _read_leaves(path, leaves, _buffer_leaf(template)))


def load_training(path: str, template: Carry) -> TrainingState:
    """The :class:`TrainingState` (networks, target critics, optimiser and temperature states, normaliser) of
    a checkpoint written by any run whose networks have ``template``'s shapes, whatever its env state and
    replay buffer; ``ValueError`` naming the file and the leaf on a mismatch. The training state's leaves
    come first among a checkpoint's arrays (:class:`Carry`'s field order)."""
    leaves, treedef = jax.tree_util.tree_flatten(template.training)
    return jax.tree_util.tree_unflatten(treedef, _read_leaves(path, leaves))


def _read_leaves(path: str, refs: list, data_leaf: int | None = None) -> list:
    """The first ``len(refs)`` arrays of checkpoint ``path``, each checked against the shape and dtype of its
    ``refs`` entry; all of them when ``data_leaf`` (the replay data's index, stored empty without the replay
    buffer) is given."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != STATE_FORMAT or meta.get("format_version") != STATE_FORMAT_VERSION:
            raise ValueError(f"{path}: not a {STATE_FORMAT} v{STATE_FORMAT_VERSION} checkpoint")
        n = sum(1 for k in z.files if k.startswith("leaf_"))
        if n < len(refs) or (data_leaf is not None and n != len(refs)):
            raise ValueError(f"{path}: holds {n} arrays, the current configuration's state has {len(refs)}")
        loaded = []
        for i, ref in enumerate(refs):
            v = z[f"leaf_{i:05d}"]
            if i == data_leaf and not meta.get("include_replay", True):
                v = np.zeros(ref.shape, ref.dtype)
            if v.shape != ref.shape or v.dtype != ref.dtype:
                raise ValueError(
                    f"{path}: array {i} has shape {v.shape} {v.dtype}, the current configuration expects "
                    f"{ref.shape} {ref.dtype}"
                )
            loaded.append(jnp.asarray(v))
    return loaded


def _buffer_leaf(template: Carry) -> int:
    """Index of the replay data array among the carry's leaves."""
    marker = object()
    marked = template.replace(buffer=template.buffer.replace(data=marker))
    leaves = jax.tree_util.tree_leaves(marked, is_leaf=lambda x: x is marker)
    return next(i for i, v in enumerate(leaves) if v is marker)


def make_env(cfg, solve_fn=None, track_fn=None):
    """The wrapped training env of a :class:`train.config.TrainConfig`."""
    env = env_lib.RaceEnv(cfg.env, solve_fn=solve_fn, track_fn=track_fn)
    wrapped = wrappers.wrap_for_training(
        env,
        cfg.env.episode_steps,
        bank_size=cfg.bank_size or cfg.num_envs,
        resets_per_step=cfg.resets_per_step or None,
        num_envs=cfg.num_envs,
    )
    return env, wrapped

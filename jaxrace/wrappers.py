"""Training wrappers of :class:`jaxrace.env.RaceEnv`: every episode on a fresh track from fresh initial conditions.

:func:`wrap_for_training` is brax's ``wrap_env_fn``: vmap, brax's ``EpisodeWrapper`` (step count, truncation,
episode metrics) and :class:`FreshResetWrapper` in place of brax's ``AutoResetWrapper``, which restores each
lane's first state forever.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from jaxrace import env as env_lib


class FreshResetWrapper(brax_base.Wrapper):
    """Auto-reset that starts every episode on a NEW track from NEW initial conditions (batched env).

    brax's ``AutoResetWrapper`` caches each lane's first reset and restores it forever. Calling the full
    reset for every lane on every step instead would cost a track generation per lane per step (``jnp.where``
    evaluates both branches). This wrapper keeps a **bank** of ``bank_size`` ready reset states in
    ``state.info``: a lane that is done takes the next bank entry (lanes done in the same step take
    consecutive entries), and every step that leaves room for ``resets_per_step`` entries generates that many
    under a ``lax.cond`` (a scalar predicate, so it is a real branch: steps without room cost nothing). The bank absorbs bursts (all lanes truncating
    together); if more lanes finish than the bank holds fresh entries, the extra lanes reuse already-used
    entries (a repeated track) and ``metrics["stale_reset"]`` counts them.

    Non-finite steps (``metrics["nan"] = 1``, always ``done``) also get ``info["truncation"] = 1``: brax's
    SAC critic loss multiplies by ``1 - truncation``, so the transition (whose stored observations are
    finite) contributes nothing to learning.
    """

    def __init__(self, env: brax_base.Env, base: env_lib.RaceEnv, bank_size: int, resets_per_step: int):
        super().__init__(env)
        if bank_size < 1 or resets_per_step < 1:
            raise ValueError(
                f"FreshResetWrapper: bank_size={bank_size} and resets_per_step={resets_per_step} must be >= 1"
            )
        self._base = base
        self.bank_size = bank_size
        self.resets_per_step = min(resets_per_step, bank_size)

    def _fresh(self, keys):
        s = jax.vmap(self._base.reset)(keys)
        return {"race": s.info["race"], "obs": s.obs}

    def reset(self, rng: jax.Array) -> brax_base.State:
        # One vmapped reset for the lanes and the bank (one compiled copy of the reset, not two).
        n = rng.shape[0]
        k_bank, k_next = jax.random.split(jax.random.fold_in(rng[0], 0x5EED))
        both = self.env.reset(jnp.concatenate([rng, jax.random.split(k_bank, self.bank_size)]))
        lanes = lambda v: v[:n]  # noqa: E731
        state = jax.tree_util.tree_map(lanes, both)
        state.info["reset_bank"] = {
            "race": jax.tree_util.tree_map(lambda v: v[n:], both.info["race"]),
            "obs": both.obs[n:],
        }
        state.info["bank_fresh"] = jnp.asarray(self.bank_size, jnp.int32)
        state.info["bank_ptr"] = jnp.zeros((), jnp.int32)
        state.info["bank_key"] = k_next
        state.metrics["stale_reset"] = jnp.zeros(rng.shape[:-1])
        return state

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        info = dict(state.info)
        if "steps" in info:
            info["steps"] = jnp.where(state.done > 0, 0, info["steps"])
        # The bank is this wrapper's own: keep it out of the inner (vmapped) step.
        bank, fresh, ptr, key = (info.pop(k) for k in ("reset_bank", "bank_fresh", "bank_ptr", "bank_key"))
        inner_metrics = {k: v for k, v in state.metrics.items() if k != "stale_reset"}
        state = self.env.step(
            state.replace(done=jnp.zeros_like(state.done), info=info, metrics=inner_metrics), action
        )
        B = self.bank_size

        # Consume: done lane j takes bank entry ptr + rank_j.
        done = state.done > 0
        n_done = jnp.sum(done.astype(jnp.int32))
        rank = jnp.cumsum(done.astype(jnp.int32)) - 1
        idx = jnp.mod(ptr + rank, B)
        with jax.named_scope("reset_bank"):
            take = jax.tree_util.tree_map(lambda b: b[idx], bank)
            race = jax.tree_util.tree_map(
                lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (old.ndim - 1)), new, old),
                take["race"],
                state.info["race"],
            )
            obs = jnp.where(done[:, None], take["obs"], state.obs)
        stale = done & (rank >= fresh)
        ptr = jnp.mod(ptr + n_done, B)
        fresh = jnp.maximum(fresh - n_done, 0)

        # Refill up to resets_per_step entries behind the fresh ones.
        def refill(args):
            bank, fresh, key = args
            key, sub = jax.random.split(key)
            new = self._fresh(jax.random.split(sub, self.resets_per_step))
            j = jnp.arange(self.resets_per_step)
            slot = jnp.mod(ptr + fresh + j, B)
            ok = fresh + j < B
            slot = jnp.where(ok, slot, B)  # out of range -> dropped by mode="drop"
            bank = jax.tree_util.tree_map(lambda b, n: b.at[slot].set(n, mode="drop"), bank, new)
            return bank, jnp.minimum(fresh + self.resets_per_step, B), key

        # Only when all resets_per_step new entries fit, so none is generated in vain.
        room = fresh <= B - self.resets_per_step
        with jax.named_scope("reset_bank"):
            bank, fresh, key = jax.lax.cond(room, refill, lambda a: a, (bank, fresh, key))

        info = dict(state.info)
        info.update(race=race, reset_bank=bank, bank_fresh=fresh, bank_ptr=ptr, bank_key=key)
        if "truncation" in info:
            info["truncation"] = jnp.where(state.metrics["nan"] > 0, 1.0, info["truncation"])
        metrics_out = {**state.metrics, "stale_reset": stale.astype(jnp.float32)}
        return state.replace(obs=obs, info=info, metrics=metrics_out)


class HeldActionEpisodeWrapper(brax_training.EpisodeWrapper):
    """brax's ``EpisodeWrapper`` for a policy that decides every ``hold`` control steps
    (:attr:`jaxrace.references.ReferenceConfig.decision_steps`): one ``step`` applies the action for ``hold``
    control steps of the (vmapped) env and is one transition of the replay.

    Unlike brax's ``action_repeat``, a lane whose episode ends inside the hold stops there: its terminal state
    is kept (the remaining control steps are computed and discarded), so the reward is the sum over the
    episode's own steps and an auto-reset starts the next episode on a decision boundary. The state's metrics
    are the sums over those steps and the episode's ``length`` counts control steps, so every episode metric
    (``episode/...`` of :mod:`train.run`) means what it means with ``hold = 1``. The steps' rewards are summed
    without discounting inside the decision, so a potential-based shaping term
    (:attr:`jaxrace.rewards.RewardConfig.lead_potential`, discounted per control step) telescopes over a
    decision only approximately (to within ``1 - gamma`` per step of its potential).
    """

    def __init__(self, env: brax_base.Env, episode_length: int, hold: int):
        super().__init__(env, episode_length, 1)
        if hold < 1:
            raise ValueError(f"HeldActionEpisodeWrapper: hold={hold} must be >= 1 control steps")
        self.hold = int(hold)

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        def inner(carry, _):
            st, live, reward, metrics, n = carry
            nst = self.env.step(st, action)
            w = live.astype(jnp.float32)
            reward = reward + w * nst.reward
            metrics = {k: metrics[k] + w * nst.metrics[k] for k in metrics}
            st = jax.tree_util.tree_map(
                lambda new, old: jnp.where(live.reshape((-1,) + (1,) * (old.ndim - 1)), new, old), nst, st
            )
            return (st, live & (nst.done == 0), reward, metrics, n + w), None

        zeros = jnp.zeros_like(state.done)
        metrics0 = {k: jnp.zeros_like(v) for k, v in state.metrics.items()}
        live0 = jnp.ones(state.done.shape, bool)
        (st, _, reward, metrics, n), _ = jax.lax.scan(
            inner, (state, live0, zeros, metrics0, zeros), None, length=self.hold
        )
        steps = state.info["steps"] + self.hold
        at_limit = steps >= self.episode_length
        done = jnp.where(at_limit, jnp.ones_like(st.done), st.done)
        info = dict(st.info)
        info["truncation"] = jnp.where(at_limit, 1 - st.done, zeros)
        info["steps"] = steps
        prev_done = state.info["episode_done"]
        ep = dict(info["episode_metrics"])
        ep["sum_reward"] = ep["sum_reward"] * (1 - prev_done) + reward
        ep["length"] = ep["length"] * (1 - prev_done) + n
        for k, v in metrics.items():
            if k != "reward":
                ep[k] = ep[k] * (1 - prev_done) + v
        info["episode_metrics"] = ep
        info["episode_done"] = done
        return st.replace(reward=reward, metrics=metrics, info=info, done=done)


def wrap_for_training(
    env: env_lib.RaceEnv,
    episode_length: int = 200,
    action_repeat: int = 1,
    randomization_fn=None,
    bank_size: int | None = None,
    resets_per_step: int | None = None,
    num_envs: int | None = None,
) -> brax_base.Wrapper:
    """brax-style training wrapper (``wrap_env_fn`` of ``brax.training.agents.sac.train``): vmap, brax's
    ``EpisodeWrapper`` (step count, 200-step truncation, episode metrics; :class:`HeldActionEpisodeWrapper`
    when the env's ``refs.decision_steps`` > 1) and :class:`FreshResetWrapper`.

    ``bank_size`` defaults to ``num_envs`` (or 16), ``resets_per_step`` to ``max(1, bank_size // 16)``.
    """
    if randomization_fn is not None:
        raise ValueError("RaceEnv draws its own tracks; domain randomization_fn is not supported")
    if action_repeat != 1:
        raise ValueError(f"RaceEnv steps at the MPC rate; action_repeat must be 1, got {action_repeat}")
    bank = bank_size or num_envs or 16
    per_step = resets_per_step or max(1, bank // 16)
    hold = env.cfg.refs.decision_steps
    if episode_length % hold:
        raise ValueError(
            f"episode_length={episode_length} must be a multiple of refs.decision_steps={hold} control steps"
        )
    wrapped = brax_training.VmapWrapper(env)
    if hold == 1:
        wrapped = brax_training.EpisodeWrapper(wrapped, episode_length, action_repeat)
    else:
        wrapped = HeldActionEpisodeWrapper(wrapped, episode_length, hold)
    return FreshResetWrapper(wrapped, env, bank, per_step)

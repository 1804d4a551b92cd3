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
    ``EpisodeWrapper`` (step count, 200-step truncation, episode metrics) and :class:`FreshResetWrapper`.

    ``bank_size`` defaults to ``num_envs`` (or 16), ``resets_per_step`` to ``max(1, bank_size // 16)``.
    """
    if randomization_fn is not None:
        raise ValueError("RaceEnv draws its own tracks; domain randomization_fn is not supported")
    if action_repeat != 1:
        raise ValueError(f"RaceEnv steps at the MPC rate; action_repeat must be 1, got {action_repeat}")
    bank = bank_size or num_envs or 16
    per_step = resets_per_step or max(1, bank // 16)
    wrapped = brax_training.VmapWrapper(env)
    wrapped = brax_training.EpisodeWrapper(wrapped, episode_length, action_repeat)
    return FreshResetWrapper(wrapped, env, bank, per_step)

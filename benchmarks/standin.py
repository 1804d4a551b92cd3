"""Cheap stand-ins for the smoke mode, so that the tests can run every code path of the benchmark in about a
minute; the figures of such a run measure nothing. ``tests/test_env.py`` drives the env with the same ones.

* :func:`solve` — an MPC "solver" with the :class:`jaxrace.solvers.core.JSolution` contract (a lane-keeping feedback
  law), for the fidelity section's JAX controller and the env tests.
* :class:`ToyEnv` — a brax env with :class:`jaxrace.env.RaceEnv`'s interface (observation and action sizes,
  metric names, ``info["race"]`` for :class:`jaxrace.wrappers.FreshResetWrapper`) but a two-line point-mass step:
  even with the stand-in solver and track, RaceEnv's wrapped step takes ~20 s of CPU to compile per batch
  size, and the throughput section compiles four sizes. :func:`patched_env` makes :func:`train.bench.measure`
  and :func:`train.run.run` (which build their env themselves) use it.
* :func:`track`, :func:`env_config` — an analytic track (the env tests' too) and a small env configuration
  that fits it.
"""

from __future__ import annotations

import contextlib
import math
from unittest import mock

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base

from jaxrace import backend, duel, mpc, observation, solvers, trackgen
from jaxrace import env as env_lib
from jaxrace import track as track_lib

TRACK_SAMPLES = 500
_SOLVER = solvers.core.SolverConfig()


def solve(
    params: mpc.MPCParams,
    U_warm,
    vp,
    cfg: mpc.MPCConfig,
    solver: solvers.core.SolverConfig = _SOLVER,
    lam=None,
):
    """Stand-in for :func:`jaxrace.solvers.solve`: steer toward the centre line of the first node's frame
    (heading and offset feedback plus curvature feed-forward) at constant acceleration; U constant over the
    horizon, X its RK4 rollout."""
    x = params.x0
    lin0 = params.lin[0]
    _, d = mpc.local_frenet(x[0], x[1], lin0, backend.JAX)
    dpsi = track_lib.wrap_angle(x[2] - lin0[2])
    delta_target = jnp.arctan(vp.wheelbase * lin0[3]) - 0.5 * dpsi - 0.05 * d
    u = jnp.stack(
        [jnp.clip((delta_target - x[6]) / cfg.dt, -vp.steer_rate_max, vp.steer_rate_max), 0.0 * x[7]]
    )
    U = jnp.broadcast_to(u, U_warm.shape)
    X = solvers.core.rollout(x, U, vp, cfg)
    finite = jnp.all(jnp.isfinite(X)) & jnp.all(jnp.isfinite(U))
    zero = jnp.zeros((), x.dtype)
    return solvers.core.JSolution(
        U=U,
        X=X,
        cost=zero,
        penalty=zero,
        max_violation=zero,
        iters=jnp.zeros((), jnp.int32),
        converged=finite,
        finite=finite,
        merit_history=jnp.zeros(solver.iterations + 1, x.dtype),
        multipliers=jnp.zeros((cfg.horizon, solvers.core.num_multipliers(solver)), x.dtype),
        qp_residual=zero,
    )


def track(key):
    """An open S-curve track (TRACK_SAMPLES m) with a random amplitude and phase (fixed shapes)."""
    k_a, k_p = jax.random.split(key)
    amp = jax.random.uniform(k_a, (), minval=0.002, maxval=0.01)
    phase = jax.random.uniform(k_p, (), minval=0.0, maxval=2 * math.pi)
    s = jnp.arange(TRACK_SAMPLES, dtype=jnp.float32)
    kappa = amp * jnp.sin(2 * math.pi * s / 300.0 + phase)
    return track_lib.from_curvature(kappa, 1.0, 6.0, 6.0, name="standin")


def env_config() -> env_lib.EnvConfig:
    """A short-horizon, short-episode env configuration that fits :func:`track`."""
    mcfg = dict(horizon=8, ref_nodes=(4, 8), ref_weights=(1.0, 1.0))
    return env_lib.EnvConfig(
        episode_steps=20,
        opponent=duel.OpponentConfig(preview_s=0.5, candidates="follow+side"),
        init=env_lib.InitConfig(start_s_range=(40.0, 80.0)),
        obs=observation.ObsConfig(preview_distances=(10.0, 40.0, 80.0)),
        ego_mpc=mpc.ego_config(**mcfg),
        opp_mpc=mpc.opponent_config(**mcfg),
        ego_solver=solvers.core.SolverConfig(iterations=1),
        opp_solver=solvers.core.SolverConfig(iterations=1),
        trackgen=trackgen.TrackGenConfig(n_samples=384, n_candidates=2, n_slots=4),
    )


class ToyEnv(brax_base.Env):
    """A point mass ``p' = p + dt a`` with RaceEnv's sizes and metric names (class docstring of the module);
    episodes end when ``|p|`` exceeds 1."""

    def __init__(self, cfg: env_lib.EnvConfig | None = None, solve_fn=None, track_fn=None):
        self.cfg = cfg or env_lib.EnvConfig()

    @property
    def observation_size(self) -> int:
        return self.cfg.obs.size

    @property
    def action_size(self) -> int:
        return self.cfg.action_size

    @property
    def backend(self) -> str:
        return "jax"

    def _obs(self, p):
        return jnp.zeros(self.observation_size, jnp.float32).at[: p.shape[0]].set(p)

    def reset(self, rng):
        p = jax.random.uniform(rng, (self.action_size,), minval=-0.5, maxval=0.5)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(
            pipeline_state=None,
            obs=self._obs(p),
            reward=zero,
            done=zero,
            metrics={name: zero for name in env_lib.METRIC_NAMES},
            info={"race": {"p": p}},
        )

    def step(self, state, action):
        p = state.info["race"]["p"] + self.cfg.dt * jnp.asarray(action, jnp.float32)
        done = (jnp.max(jnp.abs(p)) > 1.0).astype(jnp.float32)
        metrics = {**state.metrics, "r_prog": -jnp.sum(p * p)}
        return state.replace(
            obs=self._obs(p),
            reward=-jnp.sum(p * p),
            done=done,
            metrics=metrics,
            info={**state.info, "race": {"p": p}},
        )


@contextlib.contextmanager
def patched_env():
    """Within the block, ``jaxrace.env.RaceEnv`` builds :class:`ToyEnv` (:func:`train.bench.measure` and
    :func:`train.run.run` construct their env themselves)."""
    with mock.patch.object(env_lib, "RaceEnv", ToyEnv):
        yield

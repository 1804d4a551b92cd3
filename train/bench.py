"""Environment throughput with both JAX MPCs in the loop — ``python -m train.bench``.

For each ``num_envs`` it builds the training env exactly as ``python -m train`` does (vmap, brax's
``EpisodeWrapper``, :class:`jaxrace.wrappers.FreshResetWrapper`), jit-compiles a ``lax.scan`` of ``--steps``
vectorised steps with uniformly random actions (episodes end and are reset with fresh tracks inside, as in
training), and reports compile time and env steps per second (``num_envs * steps / run time``, best of
``--repeats``). This is the simulator side of training only; SGD adds ``training/sps`` overhead (see
``metrics.jsonl`` of a run).

Example: ``python -m train.bench --num_envs 8 32 128 --steps 40 --out results/bench/env_throughput.json``.
``--cost`` adds where a step goes (:func:`step_cost`): its FLOPs and profiled time per part.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import env as env_lib
from jaxrace import profiling, wrappers
from train import config as config_lib


def measure(
    cfg: config_lib.TrainConfig,
    num_envs: int,
    steps: int,
    repeats: int = 2,
    seed: int = 0,
    cost: bool = False,
) -> dict:
    """Compile time [s] and env steps/s of ``steps`` vectorised steps at ``num_envs``; with ``cost`` also where
    a step's work goes (:func:`step_cost`)."""
    env = env_lib.RaceEnv(cfg.env)
    wrapped = wrappers.wrap_for_training(
        env,
        cfg.env.episode_steps,
        bank_size=cfg.bank_size or num_envs,
        resets_per_step=cfg.resets_per_step or None,
        num_envs=num_envs,
    )

    def rollout(state, key):
        def body(carry, k):
            s = carry
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            s = wrapped.step(s, a)
            m = s.metrics
            out = (m["mpc_fail_ego_per_step"], m["mpc_stall_ego_per_step"], m["mpc_qp_residual_ego_per_step"])
            return s, (s.done, m["nan"], *out)

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    reset = jax.jit(wrapped.reset)
    run = jax.jit(rollout)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(keys))
    t_reset = time.perf_counter() - t0
    t0 = time.perf_counter()
    traced = run.trace(state, jax.random.PRNGKey(1))
    compiled = traced.lower().compile()
    t_compile = time.perf_counter() - t0
    best, out = float("inf"), None
    for r in range(repeats):
        t0 = time.perf_counter()
        state, out = jax.block_until_ready(compiled(state, jax.random.PRNGKey(2 + r)))
        best = min(best, time.perf_counter() - t0)
    done, nan, fail, stall = (jnp.sum(x) for x in out[:4])
    qp_res = np.asarray(out[4], np.float64).ravel()
    row = {
        "num_envs": num_envs,
        "steps": steps,
        "reset_compile_and_run_s": round(t_reset, 2),
        "step_compile_s": round(t_compile, 2),
        "run_s": round(best, 3),
        "env_steps_per_s": round(num_envs * steps / best, 1),
        "ms_per_env_step": round(1e3 * best / (num_envs * steps), 3),
        "episodes_ended": int(done),
        "nan_steps": int(nan),
        "ego_mpc_fail_steps": int(fail),
        "ego_mpc_stalled_steps": int(stall),
        "ego_qp_residual_median": round(float(np.median(qp_res)), 4),
        "ego_qp_residual_p95": round(float(np.percentile(qp_res, 95)), 4),
        "ego_qp_residual_max": round(float(np.max(qp_res)), 4),
        "ego_iterations": cfg.env.ego_solver.iterations,
        "opp_iterations": cfg.env.opp_solver.iterations,
        "qp_solver": cfg.env.ego_solver.qp_solver,
        "step_blend": cfg.env.ego_solver.step_blend,
        "device": str(jax.devices()[0]),
    }
    if cost:
        row.update(step_cost(traced.jaxpr, compiled, (state, jax.random.PRNGKey(2 + repeats)), row))
    return row


def step_cost(jaxpr, compiled, run_args, row) -> dict:
    """Where a vectorised env step's work goes, by the parts of :data:`jaxrace.env.STEP_PARTS`
    (:mod:`jaxrace.profiling`): FLOPs counted from the traced rollout ``jaxpr`` (``row["steps"]`` vectorised
    steps with their random actions), XLA's own count of its ``compiled`` program (a loop body once), and the
    time of one profiled run of it (``compiled(*run_args)``), per env step. ``gflops`` is the counted FLOPs at
    the measured ``env_steps_per_s`` of ``row``. The reset bank's refill is a ``lax.cond`` that runs only on
    steps whose bank has room; it is counted as if it ran on every step (an upper bound)."""
    env_steps = row["num_envs"] * row["steps"]
    flops = profiling.count_jaxpr_flops(jaxpr, env_lib.STEP_PARTS)
    xla = profiling.xla_flops(compiled)
    prof = profiling.profile_time(compiled, run_args, env_lib.STEP_PARTS, runs=1)
    per_step = flops["total"] / env_steps
    parts = {}
    for label, f in flops["parts"].items():
        t = prof["parts"].get(label, 0.0)
        parts[label] = {
            "flops_per_step": f / env_steps,
            "ms_per_step": 1e3 * t / env_steps,
            "time_share": t / prof["op_s"] if prof["op_s"] > 0 else None,
            "gflops": f / t / 1e9 if t > 0 else None,
        }
    return {
        "flops_per_step": per_step,
        "gflops": per_step * row["env_steps_per_s"] / 1e9,
        # XLA counts the rollout's loop over the vectorised steps once too: one step's work per lane.
        "xla_flops_per_step": xla / row["num_envs"] if xla is not None else None,
        "parts": parts,
        "profile": {
            "wall_ms_per_step": 1e3 * prof["wall_s"] / env_steps,
            "op_ms_per_step": 1e3 * prof["op_s"] / env_steps,
            "unattributed_ms_per_step": 1e3 * prof["unattributed_s"] / env_steps,
            "events": prof["events"],
            "while_loops": flops["while_loops"],
            "conds": flops["conds"],
        },
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=config_lib.PRESETS, default="paper", help="env / solver settings")
    p.add_argument("--num_envs", type=int, nargs="+", default=[8, 32, 128])
    p.add_argument("--steps", type=int, default=40, help="vectorised steps per timed run")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument(
        "--iterations", type=int, default=0, help="override both MPCs' iteration budget (0: preset's)"
    )
    p.add_argument(
        "--qp_solver",
        choices=("", "admm", "ipm"),
        default="",
        help="override both SQPs' QP solver ('': preset's)",
    )
    p.add_argument(
        "--step_blend",
        type=float,
        default=0.0,
        help="override both SQPs' SolverConfig.step_blend, the soft step choice's temperature (0: preset's)",
    )
    p.add_argument(
        "--guided_solves",
        type=int,
        default=0,
        help="override the ego's guided solves per step, EnvConfig.ego_guided_solves (0: preset's)",
    )
    p.add_argument(
        "--cost",
        action="store_true",
        help="also count each step's FLOPs and profile where its time goes, by part (jaxrace.env.STEP_PARTS)",
    )
    p.add_argument("--out", default="", help="append results as JSON lines to this file")
    a = p.parse_args(argv)
    if a.guided_solves < 0:
        p.error(f"--guided_solves must be >= 0 (0: the preset's), got {a.guided_solves}")
    if a.step_blend < 0:
        p.error(f"--step_blend must be >= 0 (0: the preset's), got {a.step_blend}")
    cfg = config_lib.preset(a.preset)
    if a.guided_solves:
        cfg = config_lib.replace_dotted(cfg, {"env.ego_guided_solves": a.guided_solves})
    overrides = {"iterations": a.iterations} if a.iterations else {}
    if a.qp_solver:
        overrides["qp_solver"] = a.qp_solver
    if a.step_blend:
        overrides["step_blend"] = a.step_blend
    if overrides:
        s = dataclasses.replace(cfg.env.ego_solver, **overrides)
        cfg = config_lib.replace_dotted(cfg, {"env.ego_solver": s, "env.opp_solver": s})
    for n in a.num_envs:
        row = {
            "preset": a.preset,
            "ego_guided_solves": cfg.env.ego_guided_solves,
            **measure(cfg, n, a.steps, a.repeats, cost=a.cost),
        }
        print(json.dumps(row), flush=True)
        if a.out:
            os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
            with open(a.out, "a") as f:
                f.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Training throughput.

* **JAX.** Env steps per second of the training env (vmap, brax's ``EpisodeWrapper``,
  :class:`jaxrace.wrappers.FreshResetWrapper`; both JAX MPCs in every step, episodes ending and resetting on fresh
  generated tracks) for every ``num_envs``, after compilation, by :func:`train.bench.measure` — the fastest of
  ``jax_repeats`` timed runs; its compile time is reported apart.
* **CasADi.** The paper's "custom Python/CasADi closed-loop racing simulator": :func:`eval.closed_loop.run_duel`
  — the ego's IPOPT MPC with J_ref from the ``hold_inside`` reference points (the policy-shaped controller
  that needs no trained file), the opponent's IPOPT MPC with its multi-start attack, the float64 plant —
  on a procedurally generated track (:func:`jaxrace.trackgen.generate`, the env's generator), one control
  step at a time in Python. Step 0 (the initialisation solves, made before the clock starts in eval) is not
  timed; the rate is the timed steps over their total time. Not the fastest window: the work per step
  changes along a duel (the opponent solves three problems per step while it attacks, one otherwise), so a
  window's rate measures the phase of the duel, not the machine's noise; the per-window rates
  (``casadi_windows``) are reported for that reason.

* **Where a JAX step goes** (``env.<num_envs>``, :func:`train.bench.step_cost`): the FLOPs per env step
  counted from the traced rollout (:func:`jaxrace.profiling.count_jaxpr_flops`, loops by their trip counts; XLA's own
  count, a loop's body once, beside it), the GFLOP/s that makes at the measured rate, and per part of the step
  (:data:`jaxrace.env.STEP_PARTS`: linearisation, condensing, QP iterations, line search, opponent choice,
  simulator, reset bank, ...) the FLOPs, the time from XLA's per-operation profile of one more run, and their
  rate. ``roofline_gflops`` is the machine's float32 rate on a batched matmul of the QP's size, measured in the
  same run (:func:`jaxrace.profiling.matmul_rates`; ``details.matmul`` also gives a batched matrix-vector
  product and a large matmul).

``ratio_jax_best_over_casadi`` is the best JAX rate over ``num_envs`` divided by the CasADi rate, both
measured in the same process minutes apart. ``details.env_only_minutes_for_2M_steps`` is the time the best
JAX rate needs for the paper's 2M training steps without any SGD (a lower bound on the training time).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import jax
import numpy as np
from tqdm import tqdm

from benchmarks import common, standin
from benchmarks.config import BenchConfig
from eval import closed_loop
from jaxrace import profiling, trackgen
from train import bench as train_bench
from train import config as train_config

CASADI_CONTROLLER = "hold_inside"
CASADI_START_S = 100.0  # [m] on the generated (open) track: room for the opponent 15 m behind


def train_config_for(cfg: BenchConfig) -> train_config.TrainConfig:
    """The training configuration whose env is measured: the ``paper`` preset (the default env, both MPCs
    at their real-time iteration budget), or in stand-in mode the smoke preset (its env is then
    :class:`benchmarks.standin.ToyEnv`, see :func:`jax_env`)."""
    if cfg.standin:
        return dataclasses.replace(train_config.preset("smoke"), env=standin.env_config())
    return train_config.preset("paper")


def jax_env(cfg: BenchConfig) -> dict:
    """``{"steps_per_s": {n: ...}, "compile_s": {n: ...}, "rows": {n: measure()'s dict}}``."""
    tcfg = train_config_for(cfg)
    patch = standin.patched_env() if cfg.standin else contextlib.nullcontext()
    rows = {}
    bar = tqdm(list(zip(cfg.num_envs, cfg.jax_steps)), desc="JAX env", unit="size", disable=not cfg.progress)
    with patch, common.x32():
        for n, steps in bar:
            bar.set_description(f"JAX env: compiling + timing num_envs={n}")
            rows[str(n)] = train_bench.measure(tcfg, n, steps, cfg.jax_repeats, cfg.seed, cost=True)
        bar.set_description("JAX env: the machine's matmul rates")
        small = dict(batch=4, n=8, rows=16, large=64, repeats=3)  # stand-in mode: seconds, not figures
        rates = profiling.matmul_rates(**(small if cfg.standin else {}))
    bar.close()
    return {
        "matmul": rates,
        "steps_per_s": {k: r["env_steps_per_s"] for k, r in rows.items()},
        "compile_s": {k: r["step_compile_s"] for k, r in rows.items()},
        "reset_compile_and_run_s": {k: r["reset_compile_and_run_s"] for k, r in rows.items()},
        "rows": rows,
    }


def generated_track(cfg: BenchConfig):
    """One procedurally generated track (float64), or the stand-in track in stand-in mode."""
    with common.x32():
        key = jax.random.PRNGKey(cfg.seed)
        trk = (
            standin.track(key)
            if cfg.standin
            else jax.jit(trackgen.generate, static_argnums=1)(key, trackgen.TrackGenConfig())
        )
        trk = jax.device_get(trk)
    with common.x64():
        return common.track_as(trk, np.float64)


def casadi_loop(cfg: BenchConfig) -> dict:
    """The CasADi/IPOPT duel on a generated track (module docstring)."""
    track = generated_track(cfg)
    with common.x64():
        t0 = time.perf_counter()
        cars = closed_loop.build_cars(
            track, closed_loop.solver_options(cfg.solve_limit_ms, codegen=cfg.codegen)
        )
        build_s = time.perf_counter() - t0
        ctrl = closed_loop.make_controller(CASADI_CONTROLLER, cars)
        marks = []
        bar = tqdm(total=cfg.casadi_steps, desc="CasADi loop (duel)", unit="step", disable=not cfg.progress)

        def progress(t):
            marks.append(time.perf_counter())
            bar.update(1)

        sim = closed_loop.SimConfig(duration_s=cfg.casadi_steps * closed_loop.SimConfig().dt)
        rec = closed_loop.run_duel(cars, ctrl, CASADI_START_S, sim, progress=progress)
        bar.close()
    step_s = np.diff(np.asarray(marks))  # steps 1..T-1 (step 0 ends at marks[0])
    windows = np.array_split(step_s, cfg.casadi_windows)
    window_rates = [len(w) / float(np.sum(w)) for w in windows if len(w)]
    return {
        "steps_per_s": len(step_s) / float(np.sum(step_s)),
        "fastest_window_steps_per_s": max(window_rates),
        "window_steps_per_s": window_rates,
        "timed_steps": int(len(step_s)),
        "build_s": round(build_s, 2),
        "codegen": cfg.codegen,
        "controller": CASADI_CONTROLLER,
        "track": f"trackgen seed {cfg.seed}" if not cfg.standin else "stand-in S-curve",
        "ego_solve_ms_mean": float(np.mean(rec["solve_ms_ego"][1:])),
        "opp_solve_ms_mean": float(np.mean(rec["solve_ms_opp"][1:])),
        "ego_fallbacks": int(np.sum(rec["fallback_ego"][1:])),
        "opp_fallbacks": int(np.sum(rec["fallback_opp"][1:])),
    }


def run(cfg: BenchConfig) -> dict:
    """The ``throughput`` block of summary.json (the layout of :mod:`benchmarks.report`, plus ``details``)."""
    jx = jax_env(cfg)
    ca_loop = casadi_loop(cfg)
    best_n = max(jx["steps_per_s"], key=lambda k: jx["steps_per_s"][k])
    best = jx["steps_per_s"][best_n]
    env = {
        k: {
            "steps_per_s": r["env_steps_per_s"],
            "flops_per_step": r["flops_per_step"],
            "gflops": r["gflops"],
            "compile_s": r["step_compile_s"],
            "xla_flops_per_step": r["xla_flops_per_step"],
            "parts": r["parts"],
            "profile": r["profile"],
        }
        for k, r in jx["rows"].items()
    }
    return {
        "jax_env_steps_per_s": jx["steps_per_s"],
        "compile_s": jx["compile_s"],
        "env": env,
        "roofline_gflops": jx["matmul"]["batched_matmul_gflops"],
        "casadi_loop_env_steps_per_s": ca_loop["steps_per_s"],
        "ratio_jax_best_over_casadi": best / ca_loop["steps_per_s"],
        "details": {
            "jax_best_num_envs": int(best_n),
            "jax_estimator": f"fastest of {cfg.jax_repeats} timed runs (train.bench.measure)",
            "jax_reset_compile_and_run_s": jx["reset_compile_and_run_s"],
            "jax_rows": jx["rows"],
            "casadi": ca_loop,
            "casadi_estimator": "timed steps / their total time (steps 1..T-1 of one duel)",
            "env_only_minutes_for_2M_steps": 2e6 / best / 60.0,
            "matmul": jx["matmul"],
            "roofline": f"float32 batched matmul of {jx['matmul']['batch']} {jx['matmul']['n']} x "
            f"{jx['matmul']['n']} matrices (the condensed QP's size in full mode), measured in this run "
            "(jaxrace.profiling.matmul_rates)",
            "standin": cfg.standin,
        },
    }

"""Reliability: the exact closed loop under injected solver failures, and a soak of the training env.

* **Fault injection.** The duel of :func:`eval.closed_loop.run_duel` on ``track`` from the start of segment
  ``fault_segment`` (the solve-time duel's controller and solver settings), once per rate of
  ``fault_rates``: a seeded random subset of each car's IPOPT solves is reported as failed without calling
  IPOPT (:attr:`eval.ocp.SolverOptions.fail_solves`), and the car falls back to its shifted previous plan
  (or the neutral input once none is left). The subsets are drawn per :class:`eval.ocp.Ocp` from one uniform
  draw per solve index with ``seed``, the same for every rate, so a higher rate fails a superset of a lower
  rate's solves. The two initialisation solves of each car (before the clock) are never failed. The
  opponent's Ocp serves its follow chain and, while it attacks, both passing-side candidates (up to
  :data:`MAX_SOLVES_PER_STEP` solves a step), so an injected failure there may be a candidate the opponent
  does not apply; the record's ``status_*`` of the applied solve is what is counted as injected.
  Per rate: the steps, the injected failures applied (``status`` ``injected_failure``), the fallbacks
  counted by the run's summary, the ego's and the opponent's off-track steps, collision steps, the
  smallest centre distance, whether the ego was overtaken, and whether every injected failure was counted
  as a fallback. Targets: the ego on track (0 off-track steps) and every failure counted, at every rate.
* **Soak.** The training env (:class:`jaxrace.env.RaceEnv` wrapped by
  :func:`jaxrace.wrappers.wrap_for_training`: episodes end and restart on fresh generated tracks) driven by
  uniformly random actions for ``soak_steps`` env steps at ``soak_envs`` lanes, in jitted ``lax.scan`` chunks
  with a progress bar (:func:`soak_env`). Counted: the non-finite values among what leaves the env (observations, rewards,
  done flags, the step metrics and brax's episode metrics; target 0), the episodes, and the episodes ended
  by a fault (the env's ``metrics["nan"]``: a step whose state went non-finite; target 0). In stand-in mode
  the env is :class:`benchmarks.standin.ToyEnv`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from benchmarks import common, standin, throughput
from benchmarks.config import BenchConfig
from eval import closed_loop
from jaxrace import env as env_lib
from jaxrace import metrics, trackio, wrappers

INJECTED = (
    "injected_failure"  # eval.ocp.Solution.status of an injected failure (a "/neutral" suffix may follow)
)
FIRST_INJECTABLE = 2  # solves 0 and 1 of an Ocp are the initialisation and its re-projection
MAX_SOLVES_PER_STEP = 3  # the opponent's follow chain and its two passing-side candidates
EPISODE_ENDS = ("collision", "off_track", "opp_off_track", "overtaken", "track_end")


# --------------------------------------------------------------------------------------------------------
# Fault injection in the exact closed loop
# --------------------------------------------------------------------------------------------------------


def fault_indices(rate: float, num_indices: int, seed: int, stream: int) -> tuple[int, ...]:
    """Solve indices (of ``0 .. num_indices - 1``, from :data:`FIRST_INJECTABLE`) to fail at ``rate``: those
    whose uniform draw (``numpy.random.default_rng([seed, stream])``, one per index, the same for every
    rate) is below ``rate``."""
    u = np.random.default_rng([seed, stream]).random(num_indices)
    return tuple(int(i) for i in np.flatnonzero(u < rate) if i >= FIRST_INJECTABLE)


@contextlib.contextmanager
def injected_failures(ocp, indices):
    """Within the block, ``ocp`` (an :class:`eval.ocp.Ocp`) reports its solves ``indices`` (counted from the
    block's start) as failed; yields a dict whose ``"solves"`` is set to the block's solve count on exit.
    Only ``fail_solves`` differs (it is read at every solve; the compiled solvers are the same)."""
    opts, before = ocp.opts, ocp.num_solves
    ocp.opts = dataclasses.replace(opts, fail_solves=tuple(indices))
    ocp.num_solves = 0
    out = {}
    try:
        yield out
    finally:
        out["solves"] = ocp.num_solves
        ocp.opts, ocp.num_solves = opts, before + ocp.num_solves


def failure_counts(record: dict, car: str) -> dict:
    """``{"injected", "uncounted"}`` of one car of a :func:`eval.closed_loop.run_duel` record: the steps
    whose applied solve was an injected failure, and those of them not marked as a fallback."""
    status = [str(s) for s in record[f"status_{car}"]]
    fallback = np.asarray(record[f"fallback_{car}"], bool)
    injected = np.array([s.startswith(INJECTED) for s in status], bool)
    return {"injected": int(injected.sum()), "uncounted": int(np.sum(injected & ~fallback))}


def fault_run(cfg: BenchConfig, th, start_s: float, rate: float) -> dict:
    """One duel with failures injected at ``rate`` on both cars (module docstring)."""
    cars = th.cars
    sim = closed_loop.SimConfig(duration_s=cfg.fault_duration_s)
    num = MAX_SOLVES_PER_STEP * sim.steps + FIRST_INJECTABLE
    fail_ego = fault_indices(rate, num, cfg.seed, 0)
    fail_opp = fault_indices(rate, num, cfg.seed, 1)
    bar = tqdm(total=sim.steps, desc=f"duel, {100 * rate:g} % failed", unit="step", disable=not cfg.progress)
    t0 = time.perf_counter()
    with common.x64():
        ctrl = closed_loop.make_controller(cfg.controller, cars, s_origin=start_s)
        with (
            injected_failures(cars.ocp_ego, fail_ego) as n_ego,
            injected_failures(cars.ocp_opp, fail_opp) as n_opp,
        ):
            rec = closed_loop.run_duel(cars, ctrl, start_s, sim, progress=lambda t: bar.update(1))
        summary = closed_loop.summarize(rec, cars, sim)
    bar.close()
    ego, opp = failure_counts(rec, "ego"), failure_counts(rec, "opp")
    opp_off = metrics.off_track(
        np.asarray(rec["d_opp"]), np.asarray(rec["wl_opp"]), np.asarray(rec["wr_opp"])
    )
    out = {
        "rate": rate,
        "steps": int(len(rec["fallback_ego"])),
        "solves_ego": n_ego["solves"],
        "solves_opp": n_opp["solves"],
        "injected_solves_ego": sum(i < n_ego["solves"] for i in fail_ego),
        "injected_solves_opp": sum(i < n_opp["solves"] for i in fail_opp),
        "injected_ego": ego["injected"],
        "injected_opp": opp["injected"],
        "fallbacks_ego": summary["fallbacks"],
        "fallbacks_opp": summary["fallbacks_opponent"],
        "uncounted_ego": ego["uncounted"],
        "uncounted_opp": opp["uncounted"],
        "off_track_steps": summary["off_track_steps"],
        "opp_off_track_steps": int(np.sum(opp_off)),
        "collision_steps": summary["collisions"],
        "min_gap_m": summary["min_gap_m"],
        "overtaken": bool(summary["overtaken"]),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    out["every_failure_counted"] = bool(
        out["uncounted_ego"] == out["uncounted_opp"] == 0
        and out["fallbacks_ego"] >= out["injected_ego"]
        and out["fallbacks_opp"] >= out["injected_opp"]
    )
    out["on_track"] = out["off_track_steps"] == 0
    return out


def fault_injection(cfg: BenchConfig, th) -> dict:
    """The ``fault_injection`` block: one :func:`fault_run` per rate (keyed by the rate in percent) and the
    figures over all rates."""
    segment_id = cfg.fault_segment or cfg.segment
    with common.x64():
        segment = {g.id: g for g in trackio.load_segments(cfg.track)}[segment_id]
    runs = {f"{100 * r:g}": fault_run(cfg, th, segment.start_s, r) for r in cfg.fault_rates}
    return {
        "rates": runs,
        "off_track_steps_max": max(r["off_track_steps"] for r in runs.values()),
        "uncounted_failures": sum(r["uncounted_ego"] + r["uncounted_opp"] for r in runs.values()),
        "targets_met": all(r["on_track"] and r["every_failure_counted"] for r in runs.values()),
        "details": {
            "closed_loop": f"duel on {cfg.track} from segment {segment_id} (s = {segment.start_s} m), "
            f"{cfg.fault_duration_s:g} s, ego controller {cfg.controller}",
            "indices": f"per car, solve index i >= {FIRST_INJECTABLE} fails where "
            f"numpy.random.default_rng([{cfg.seed}, car]).random()[i] < rate (car 0 ego, 1 opponent)",
            "codegen": cfg.codegen,
        },
    }


# --------------------------------------------------------------------------------------------------------
# Soak of the JAX env
# --------------------------------------------------------------------------------------------------------


def count_nonfinite(tree) -> jax.Array:
    """Number of NaN / inf entries among the floating-point leaves of ``tree`` (int32)."""
    counts = [
        jnp.sum(~jnp.isfinite(v)).astype(jnp.int32)
        for v in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(jnp.asarray(v).dtype, jnp.inexact)
    ]
    return sum(counts, jnp.zeros((), jnp.int32))


def nonfinite_by_leaf(tree) -> dict:
    """``{path: number of NaN / inf entries}`` per floating-point leaf of ``tree`` (paths as
    :func:`jax.tree_util.keystr` writes them), to name what a soak found non-finite."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {
        jax.tree_util.keystr(path): jnp.sum(~jnp.isfinite(v)).astype(jnp.int32)
        for path, v in flat
        if jnp.issubdtype(jnp.asarray(v).dtype, jnp.inexact)
    }


def _emitted(state):
    """What a step hands to its caller: observations, rewards, done flags, step and episode metrics."""
    return (state.obs, state.reward, state.done, state.metrics, state.info.get("episode_metrics", {}))


SOAK_CHUNK = 4
"""Vectorised steps per compiled call of the soak: short enough that a progress bar moves and Ctrl-C is seen
within seconds at training's 256 lanes; the scan body is compiled once whatever the chunk's length."""


def soak_env(
    wrapped, action_size: int, num_envs: int, vector_steps: int, seed: int, progress: bool = False
) -> dict:
    """Drive the batched training env ``wrapped`` (:func:`jaxrace.wrappers.wrap_for_training`) with uniform random
    actions in [-1, 1] for ``vector_steps`` steps of ``num_envs`` lanes (rounded up to whole chunks of
    :data:`SOAK_CHUNK`), a jitted ``lax.scan`` per chunk that carries the env state and the counts.

    Returns:
      ``{"steps", "envs", "episodes", "nonfinite_values", "fault_episodes", "steps_per_s", "details"}``:
      the env steps, the episodes ended (done flags), the non-finite values among the reset's and every
      step's observations, rewards, done flags and metrics (per leaf, the non-zero ones, in
      ``details.nonfinite_by_leaf``), the episodes ended by a fault (done with
      ``metrics["nan"]``) and the env steps per second of the compiled scan at its median chunk (robust to
      what else runs on the machine for part of a long soak; ``details.wall_steps_per_s`` is over the whole
      run, compilation apart, in ``details`` with the episodes per end kind; a step may end an episode for
      several reasons).
    """

    def step_counts(state):
        m = state.metrics
        done = state.done > 0
        count = lambda b: jnp.sum(b).astype(jnp.int32)  # noqa: E731
        fault = done & (m["nan"] > 0)
        out = {
            "nonfinite_values": count_nonfinite(_emitted(state)),
            "nonfinite_by_leaf": nonfinite_by_leaf(_emitted(state)),
            "episodes": count(done),
            "fault_episodes": count(fault),
            "truncated": count(done & (state.info["truncation"] > 0) & ~fault),
            "stale_resets": count(m.get("stale_reset", jnp.zeros(())) > 0),
            "mpc_fail_ego_steps": count(m["mpc_fail_ego_per_step"] > 0),
            "mpc_fail_opp_steps": count(m["mpc_fail_opp_per_step"] > 0),
            "mpc_qp_breakdown_ego_steps": count(m["mpc_qp_breakdown_ego_per_step"] > 0),
            "mpc_qp_breakdown_opp_steps": count(m["mpc_qp_breakdown_opp_per_step"] > 0),
        }
        out.update({f"end_{k}": count(done & (m[k] > 0)) for k in EPISODE_ENDS})
        return out

    def rollout(state, acc, keys):
        def body(carry, k):
            s, acc = carry
            a = jax.random.uniform(k, (num_envs, action_size), minval=-1.0, maxval=1.0)
            s = wrapped.step(s, a)
            return (s, jax.tree_util.tree_map(jnp.add, acc, step_counts(s))), None

        (state, acc), _ = jax.lax.scan(body, (state, acc), keys)
        return state, acc

    chunk = min(SOAK_CHUNK, vector_steps)
    vector_steps = -(-vector_steps // chunk) * chunk
    reset = jax.jit(wrapped.reset)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(keys))
    reset_s = time.perf_counter() - t0
    at_reset = int(count_nonfinite(_emitted(state)))
    at_reset_by_leaf = {k: int(v) for k, v in jax.device_get(nonfinite_by_leaf(_emitted(state))).items()}
    acc = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(step_counts, state))
    step_keys = jax.random.split(jax.random.PRNGKey(seed + 1), vector_steps).reshape(-1, chunk, 2)
    t0 = time.perf_counter()
    compiled = jax.jit(rollout).lower(state, acc, step_keys[0]).compile()
    compile_s = time.perf_counter() - t0
    bar = tqdm(total=num_envs * vector_steps, desc="soak", unit="step", unit_scale=True, disable=not progress)
    t0 = time.perf_counter()
    chunk_s = []
    for keys in step_keys:
        t1 = time.perf_counter()
        state, acc = compiled(state, acc, keys)
        jax.block_until_ready(acc)
        chunk_s.append(time.perf_counter() - t1)
        bar.update(num_envs * chunk)
    run_s = time.perf_counter() - t0
    bar.close()
    acc = jax.device_get(acc)
    by_leaf = {k: int(v) + at_reset_by_leaf.get(k, 0) for k, v in acc.pop("nonfinite_by_leaf").items()}
    by_leaf = {k: v for k, v in by_leaf.items() if v}
    acc = {k: int(v) for k, v in acc.items()}
    steps = num_envs * vector_steps
    return {
        "steps": steps,
        "envs": num_envs,
        "episodes": acc["episodes"],
        "nonfinite_values": acc["nonfinite_values"] + at_reset,
        "fault_episodes": acc["fault_episodes"],
        "steps_per_s": num_envs * chunk / float(np.median(chunk_s)),
        "details": {
            "vector_steps": vector_steps,
            "chunk_vector_steps": chunk,
            "run_s": round(run_s, 2),
            "wall_steps_per_s": steps / run_s,
            "compile_s": round(compile_s, 2),
            "reset_compile_and_run_s": round(reset_s, 2),
            "episode_ends": {
                **{k: acc[f"end_{k}"] for k in EPISODE_ENDS},
                "fault": acc["fault_episodes"],
                "truncated": acc["truncated"],
            },
            "nonfinite_by_leaf": by_leaf,
            "stale_resets": acc["stale_resets"],
            "mpc_fail_ego_steps": acc["mpc_fail_ego_steps"],
            "mpc_fail_opp_steps": acc["mpc_fail_opp_steps"],
            "mpc_qp_breakdown_ego_steps": acc["mpc_qp_breakdown_ego_steps"],
            "mpc_qp_breakdown_opp_steps": acc["mpc_qp_breakdown_opp_steps"],
        },
    }


def soak(cfg: BenchConfig) -> dict:
    """The ``soak`` block: :func:`soak_env` on the throughput section's training env
    (:func:`benchmarks.throughput.train_config_for`), ``ceil(soak_steps / soak_envs)`` vectorised steps."""
    tcfg = throughput.train_config_for(cfg)
    n = cfg.soak_envs
    patch = standin.patched_env() if cfg.standin else contextlib.nullcontext()
    with patch, common.x32():
        env = env_lib.RaceEnv(tcfg.env)
        wrapped = wrappers.wrap_for_training(
            env,
            tcfg.env.episode_steps,
            bank_size=tcfg.bank_size or n,
            resets_per_step=tcfg.resets_per_step or None,
            num_envs=n,
        )
        out = soak_env(wrapped, env.action_size, n, -(-cfg.soak_steps // n), cfg.seed, progress=cfg.progress)
    out["details"]["standin"] = cfg.standin
    out["details"]["episode_steps"] = tcfg.env.episode_steps
    return out


def run(cfg: BenchConfig, th) -> dict:
    """The ``reliability`` block of summary.json: ``fault_injection`` and ``soak``."""
    return {"fault_injection": fault_injection(cfg, th), "soak": soak(cfg)}

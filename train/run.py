"""The training driver: brax SAC (:mod:`train.sac`) on :class:`jaxrace.env.RaceEnv` with a progress bar,
JSON-lines metrics, a learning curve, atomic checkpoints, ``--resume`` and the final export.

Layout of ``out_dir``::

    metrics.jsonl         one JSON object per chunk of log_every env steps: {"step", "wall_s", "sps",
                          "episode/return", "episode/overtaken", ..., "training/critic_loss", ...}
    learning_curve.png    return, overtake rate, collision rate, mean Δs vs env steps (train.plot)
    checkpoints/step_000000050048.npz   the full training state (train.sac.save_state), last two kept
    checkpoint.json       the commit record of the latest complete checkpoint
    policy.npz            the exported policy (jaxrace.policy)
    summary.json          steps, wall time, throughput, final metrics

**Checkpoints** are written every ``checkpoint_every`` env steps (at the first chunk boundary past each
multiple) and at the end: the whole carry — networks, optimiser moments, entropy temperature, observation
normaliser, replay buffer (unless ``--no-checkpoint_replay``), the in-flight episodes and the PRNG key —
as one ``.npz`` through a temporary file and ``os.replace``; then ``checkpoint.json`` is replaced the same
way. A crash at any moment leaves the record pointing at a complete checkpoint: an interrupted run loses at
most one checkpoint interval. ``--resume`` loads it and continues; with the replay buffer stored, the
resumed run is the uninterrupted one up to the PRNG stream and the metric lines of the lost interval, which
are dropped from ``metrics.jsonl``.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import sys
import time

import jax

from jaxrace import cli
from jaxrace import policy as policy_lib
from train import config as config_lib
from train import plot as plot_lib
from train import sac as sac_lib

MARKER = "checkpoint.json"
METRICS = "metrics.jsonl"
CURVE = "learning_curve.png"
POLICY = "policy.npz"
KEEP_CHECKPOINTS = 2


def _atomic_json(path: str, obj):
    cli.atomic_write(path, json.dumps(obj, indent=1, sort_keys=True) + "\n")


def enable_compilation_cache(path: str):
    """Turn on JAX's persistent compilation cache in folder ``path`` ("" leaves it off); programs that take
    under 2 s to compile are not stored."""
    if not path:
        return
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def read_marker(out_dir: str) -> dict | None:
    """The commit record of the latest complete checkpoint, or None."""
    path = os.path.join(out_dir, MARKER)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def _check_resume(cfg: config_lib.TrainConfig, marker: dict, out_dir: str):
    stored = dict(marker["config"])
    now = policy_lib.config_to_dict(cfg)
    for k in config_lib.RESUME_FREE:
        stored.pop(k, None)
        now.pop(k, None)
    diff = policy_lib.config_diff(stored, now)
    if diff:
        raise ValueError(
            f"--resume: the configuration differs from the checkpointed run in {out_dir!r} (stored vs now): "
            + "; ".join(diff)
        )
    if not os.path.isfile(marker["path"]):
        raise ValueError(
            f"--resume: checkpoint {marker['path']!r} named in {os.path.join(out_dir, MARKER)} is missing"
        )


def settings(cfg: config_lib.TrainConfig) -> sac_lib.SACSettings:
    """The SAC settings of a training config."""
    return sac_lib.SACSettings(
        num_envs=cfg.num_envs,
        steps_per_chunk=max(1, cfg.log_every // cfg.num_envs),
        learning_rate=cfg.learning_rate,
        batch_size=cfg.batch_size,
        replay_size=cfg.replay_size,
        min_replay_size=cfg.min_replay_size,
        grad_updates_per_step=cfg.grad_updates_per_step,
        discounting=cfg.discounting,
        tau=cfg.tau,
        reward_scaling=cfg.reward_scaling,
        hidden_layer_sizes=tuple(cfg.hidden_layer_sizes),
        normalize_observations=cfg.normalize_observations,
    )


def run(
    cfg: config_lib.TrainConfig,
    resume: bool = False,
    command: str = "",
    solve_fn=None,
    track_fn=None,
    progress: bool = True,
) -> dict:
    """Train (or resume), export, and return a summary dict.

    Args:
      cfg: training configuration (validated here again).
      resume: continue from ``out_dir``'s latest checkpoint.
      command: the command line, recorded in the exported policy.
      solve_fn, track_fn: passed to :class:`jaxrace.env.RaceEnv` (tests use cheap stand-ins).
      progress: show the tqdm bar.
    Returns:
      ``{"policy", "steps", "wall_s", "compile_s", "steady_env_steps_per_s", "final_metrics",
      "resumed_from", ...}``: ``compile_s`` and ``steady_env_steps_per_s`` describe the whole run
      (:func:`run_throughput`), the ``session_*`` figures this call alone (None where it ran no chunk).
    """
    from tqdm import tqdm

    config_lib.validate(cfg)
    out_dir = cfg.out_dir
    os.makedirs(out_dir, exist_ok=True)
    enable_compilation_cache(cfg.compilation_cache)
    metrics_path = os.path.join(out_dir, METRICS)
    ckpt_dir = os.path.join(out_dir, "checkpoints")

    marker = read_marker(out_dir) if resume else None
    if resume and marker is None:
        raise ValueError(f"--resume: no checkpoint record {MARKER} in {out_dir!r}")
    if marker is not None:
        _check_resume(cfg, marker, out_dir)
    else:
        for stale in (ckpt_dir, os.path.join(out_dir, MARKER), metrics_path):
            if os.path.isdir(stale):
                shutil.rmtree(stale)
            elif os.path.exists(stale):
                os.unlink(stale)
    os.makedirs(ckpt_dir, exist_ok=True)

    t0 = time.time()
    _, wrapped = sac_lib.make_env(cfg, solve_fn=solve_fn, track_fn=track_fn)
    trainer = sac_lib.Trainer(wrapped, settings(cfg))
    key = jax.random.PRNGKey(cfg.seed)
    if marker is not None:
        template = jax.eval_shape(trainer.init, key)
        carry = sac_lib.load_state(marker["path"], template)
        step, wall_before = int(marker["step"]), float(marker.get("wall_s", 0.0))
        rows = [r for r in plot_lib.read_jsonl(metrics_path) if r.get("step", 0) <= step]
        cli.atomic_write(metrics_path, "".join(json.dumps(r) + "\n" for r in rows).encode())
    else:
        carry, step, wall_before = trainer.init(key), 0, 0.0
    start = step
    cfg_dict = policy_lib.config_to_dict(cfg)
    chunk_steps = trainer.s.steps_per_chunk * cfg.num_envs
    next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every

    def checkpoint(carry, step, wall):
        path = os.path.join(ckpt_dir, f"step_{step:012d}.npz")
        meta = {"step": step, "config": cfg_dict, "wall_s": wall}
        sac_lib.save_state(path, carry, meta, include_replay=cfg.checkpoint_replay)
        _atomic_json(os.path.join(out_dir, MARKER), {"path": path, **meta})
        for old in sorted(glob.glob(os.path.join(ckpt_dir, "step_*.npz")))[:-KEEP_CHECKPOINTS]:
            os.unlink(old)

    bar = tqdm(total=cfg.num_timesteps, initial=step, unit="step", disable=not progress, dynamic_ncols=True)
    bar.set_description("compiling (MPC in the loop)")
    compile_s, last = None, {}
    while step < cfg.num_timesteps:
        tc = time.time()
        carry, stats = trainer.chunk(carry)
        row = sac_lib.summarize(stats)  # blocks until the chunk is done
        dt = time.time() - tc
        compiling = compile_s is None  # the first chunk of a session includes compiling it
        if compiling:
            compile_s = dt
        step += chunk_steps
        wall = wall_before + time.time() - t0
        row = {
            "step": step,
            "wall_s": round(wall, 2),
            "chunk_s": round(dt, 2),
            "sps": round(chunk_steps / dt, 1),
            "compiling": compiling,
            **row,
        }
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        last = row
        bar.set_description("training")
        bar.update(min(step, cfg.num_timesteps) - bar.n)
        bar.set_postfix(
            ret=f"{row['episode/return']:.1f}",
            overtaken=f"{row['episode/overtaken']:.2f}",
            coll=f"{row['episode/collision']:.2f}",
            sps=f"{row['sps']:.0f}",
        )
        if step >= next_ckpt or step >= cfg.num_timesteps:
            checkpoint(carry, step, wall)
            next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        plot_lib.plot_learning_curve(plot_lib.read_jsonl(metrics_path), os.path.join(out_dir, CURVE))
    bar.close()

    wall = time.time() - t0
    rows = plot_lib.read_jsonl(metrics_path)
    run_rates = run_throughput(rows, chunk_steps)
    summary = {
        "steps": int(step),
        "wall_s": round(wall_before + wall, 1),
        "session_wall_s": round(wall, 1),
        "session_compile_s": round(compile_s, 1) if compile_s is not None else None,
        "session_env_steps_per_s": round((step - start) / wall, 1) if wall > 0 and step > start else None,
        **run_rates,
        "resumed_from": start if marker is not None else None,
        "final_metrics": plot_lib.final_metrics(rows),
        "last_chunk": {k: v for k, v in last.items() if isinstance(v, (int, float))},
    }
    training = {"command": command, "config": cfg_dict, **summary, "python": sys.version.split()[0]}
    policy_path = policy_lib.save(
        os.path.join(out_dir, POLICY),
        trainer.params(carry),
        cfg.env,
        cfg.hidden_layer_sizes,
        training=training,
    )
    if cfg.export_path:
        os.makedirs(os.path.dirname(os.path.abspath(cfg.export_path)), exist_ok=True)
        shutil.copyfile(policy_path, cfg.export_path)
    summary["policy"] = cfg.export_path or policy_path
    _atomic_json(os.path.join(out_dir, "summary.json"), summary)
    return summary


def run_throughput(rows: list[dict], chunk_steps: int) -> dict:
    """The whole run's compile time and steady throughput from its metrics rows (every session's, so a
    ``--resume`` that finds the run already complete still reports them).

    ``compile_s`` is the run's first chunk (it includes compiling); ``steady_env_steps_per_s`` the env steps
    per second of the chunks that compiled nothing (each session's first chunk is flagged ``compiling``; rows
    written before that flag existed count only the run's first chunk as compiling). None without rows.
    """
    if not rows:
        return {"compile_s": None, "steady_env_steps_per_s": None}
    steady = [r for i, r in enumerate(rows) if not r.get("compiling", i == 0)]
    seconds = sum(float(r["chunk_s"]) for r in steady)
    return {
        "compile_s": round(float(rows[0]["chunk_s"]), 1),
        "steady_env_steps_per_s": round(len(steady) * chunk_steps / seconds, 1) if seconds > 0 else None,
    }


def describe(cfg: config_lib.TrainConfig) -> str:
    """One line of what a run will do (printed before compiling)."""
    c = cfg
    return (
        f"SAC: {c.num_timesteps:,} env steps ({c.num_timesteps // c.env.episode_steps:,} episodes x "
        f"{c.env.episode_steps} steps), {c.num_envs} envs, batch {c.batch_size}, lr {c.learning_rate:g}, "
        f"replay {c.replay_size:,}, {c.grad_updates_per_step} grad updates / vector step, gamma "
        f"{c.discounting}, networks {c.hidden_layer_sizes}, MPC ego {c.env.ego_solver.method} x "
        f"{c.env.ego_solver.iterations} / opp {c.env.opp_solver.method} x {c.env.opp_solver.iterations} "
        f"iterations, checkpoint every {c.checkpoint_every:,} steps -> {c.out_dir}"
    )

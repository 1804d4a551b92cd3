"""The training driver: brax SAC (:mod:`train.sac`) on :class:`jaxrace.env.RaceEnv` with a progress bar,
JSON-lines metrics, a learning curve, atomic checkpoints, ``--resume`` and the final export.

The layout of ``out_dir``, the rules for starting, starting over and resuming in it, and how a checkpoint
is committed are :mod:`train.layout`'s. **Checkpoints** are written every ``checkpoint_every`` env steps (at
the first chunk boundary past each multiple) and at the end: the whole carry — networks, optimiser moments,
entropy temperature, observation normaliser, replay buffer (unless ``--no-checkpoint_replay``), the
in-flight episodes and the PRNG key — as one ``.npz``, then the record ``checkpoint.json``, each replaced
atomically; a stop at any moment leaves the record naming a complete checkpoint, so an interrupted run loses
at most one checkpoint interval. ``--resume`` loads it and continues; with the replay buffer stored, the
resumed run is the uninterrupted one up to the PRNG stream and the metric lines of the lost interval, which
are dropped from ``metrics.jsonl``.

**Held-out scorings** (``eval_every``) write ``eval/*`` entries into the metrics rows, the first at step 0
(before any SGD, a row of its own: the initial networks, e.g. those of ``--init_from``, in this run's world);
whenever the paired ratio of overtake times beats every earlier scoring of the run, that policy is also written
to ``policy_best.npz`` (its ``training.best_held_out`` names the step and the ratio), so the best policy of a run
that later falls back is not lost with its checkpoint.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxrace import cli, config_io, jitcache
from jaxrace import policy as policy_lib
from train import config as config_lib
from train import layout
from train import plot as plot_lib
from train import sac as sac_lib


def _write_json(path: str, obj):
    cli.atomic_write(path, json.dumps(obj, indent=1, sort_keys=True) + "\n")


def settings(cfg: config_lib.TrainConfig) -> sac_lib.SACSettings:
    """The SAC settings of a training config.

    With ``env.refs.decision_steps`` k > 1 a vectorised step is one decision of every lane, k control steps
    (:class:`jaxrace.wrappers.HeldActionEpisodeWrapper`): a chunk holds ``log_every // (num_envs k)`` of them,
    the discount per transition is ``discounting ** k`` (``discounting`` stays per control step), and
    ``grad_updates_per_step`` counts SGD steps per decision.
    """
    k = cfg.env.refs.decision_steps
    if cfg.log_every < cfg.num_envs * k:
        raise ValueError(
            f"--log_every {cfg.log_every} must be at least one decision of every lane: --num_envs "
            f"{cfg.num_envs} x --env.refs.decision_steps {k} = {cfg.num_envs * k} control steps"
        )
    return sac_lib.SACSettings(
        num_envs=cfg.num_envs,
        steps_per_chunk=max(1, cfg.log_every // (cfg.num_envs * k)),
        learning_rate=cfg.learning_rate,
        batch_size=cfg.batch_size,
        replay_size=cfg.replay_size,
        grad_updates_per_step=cfg.grad_updates_per_step,
        discounting=cfg.discounting**k,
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
    force: bool = False,
) -> dict:
    """Train (or resume), export, and return a summary dict.

    Args:
      cfg: training configuration (validated here again).
      resume: continue from ``out_dir``'s latest checkpoint.
      command: the command line, recorded in the exported policy.
      solve_fn, track_fn: passed to :class:`jaxrace.env.RaceEnv` (tests use cheap stand-ins).
      progress: show the tqdm bar.
      force: start over in ``out_dir`` when it holds a training run (:mod:`train.layout`).
    Raises:
      jaxrace.cli.UsageError: ``out_dir`` may not be used so, or the resumed run's configuration differs
        (:func:`train.layout.check`, :func:`train.layout.check_resume_config`), before anything is written.
    Returns:
      ``{"policy", "steps", "wall_s", "compile_s", "steady_env_steps_per_s", "final_metrics",
      "resumed_from", ...}``: ``compile_s`` and ``steady_env_steps_per_s`` describe the whole run
      (:func:`run_throughput`), the ``call_*`` figures this call alone (None where it ran no chunk).
    """
    from tqdm import tqdm

    config_lib.validate(cfg)
    out_dir = cfg.out_dir
    plan = layout.check(out_dir, resume=resume, force=force)
    if plan.mode == "resume":
        layout.check_resume_config(plan.record, config_io.to_dict(cfg), out_dir)
    if cfg.export_path:
        cli.check_out_file(cfg.export_path, "--export_path")
    if cfg.init_from and plan.mode != "resume":
        check_init_from(cfg)
    layout.prepare(plan)
    jitcache.enable(cfg.compilation_cache)
    metrics_path = os.path.join(out_dir, layout.METRICS)
    record = plan.record

    t0 = time.time()
    env, wrapped = sac_lib.make_env(cfg, solve_fn=solve_fn, track_fn=track_fn)
    trainer = sac_lib.Trainer(wrapped, settings(cfg))
    key = jax.random.PRNGKey(cfg.seed)
    if record is not None:
        template = jax.eval_shape(trainer.init, key)
        carry = sac_lib.load_state(record["path"], template)
        step, wall_before = int(record["step"]), float(record.get("wall_s", 0.0))
        rows = [r for r in plot_lib.read_jsonl(metrics_path) if r.get("step", 0) <= step]
        cli.atomic_write(metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
    else:
        carry, step, wall_before = trainer.init(key), 0, 0.0
        if cfg.init_from:  # the fresh carry is its own template: same networks, same shapes
            carry = carry.replace(training=sac_lib.load_training(cfg.init_from, carry))
    start = step
    cfg_dict = config_io.to_dict(cfg)
    chunk_steps = trainer.s.steps_per_chunk * cfg.num_envs * cfg.env.refs.decision_steps
    next_ckpt = (step // cfg.checkpoint_every + 1) * cfg.checkpoint_every

    def checkpoint(carry, step, wall):
        meta = {"step": step, "config": cfg_dict, "wall_s": wall}
        layout.commit_checkpoint(
            out_dir,
            step,
            meta,
            lambda path: sac_lib.save_state(path, carry, meta, include_replay=cfg.checkpoint_replay),
        )

    eval_every = eval_interval(cfg)
    # A resumed run's best held-out ratio so far (its policy_best.npz is that policy).
    best_ratio = max(
        [
            r["eval/ot_ratio"]
            for r in plot_lib.read_jsonl(metrics_path)
            if "eval/ot_ratio" in r and r["step"] <= step
        ]
        if record is not None
        else [],
        default=-math.inf,
    )
    next_eval = (step // eval_every + 1) * eval_every if eval_every else None
    held_out = HeldOut(env, trainer, cfg) if eval_every else None

    def scored(row, carry, step):
        """``row`` with the held-out scoring of ``carry``'s policy; keeps it as the best one if it is."""
        nonlocal best_ratio
        bar.set_description("scoring the policy (held-out episodes)")
        row.update(held_out.score(trainer.params(carry)))
        if row["eval/ot_ratio"] > best_ratio:  # the best held-out policy so far, kept beside the last
            best_ratio = row["eval/ot_ratio"]
            best = {"step": step, "held_out_ot_ratio": best_ratio, "command": command}
            policy_lib.save(
                os.path.join(out_dir, layout.BEST_POLICY), trainer.params(carry), cfg.env,
                cfg.hidden_layer_sizes, training={"best_held_out": best, "config": cfg_dict},
            )  # fmt: skip
        return row

    bar = tqdm(total=cfg.num_timesteps, initial=step, unit="step", disable=not progress, dynamic_ncols=True)
    if held_out is not None and record is None:  # the initial networks, before any SGD
        row = scored({"step": 0, "wall_s": 0.0, "episodes": 0}, carry, 0)
        row["wall_s"] = round(time.time() - t0, 2)
        with open(metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
    bar.set_description("compiling (MPC in the loop)")
    compile_s, last = None, {}
    while step < cfg.num_timesteps:
        tc = time.time()
        carry, stats = trainer.chunk(carry, np.int32(cfg.min_replay_size))
        row = sac_lib.summarize(stats)  # blocks until the chunk is done
        dt = time.time() - tc
        compiling = compile_s is None  # the first chunk of a call (a start or a resume) includes compiling it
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
        if next_eval is not None and (step >= next_eval or step >= cfg.num_timesteps):
            row = scored(row, carry, step)
            next_eval = (step // eval_every + 1) * eval_every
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
        plot_lib.plot_learning_curve(plot_lib.read_jsonl(metrics_path), os.path.join(out_dir, layout.CURVE))
    bar.close()

    wall = time.time() - t0
    rows = plot_lib.read_jsonl(metrics_path)
    run_rates = run_throughput(rows, chunk_steps)
    summary = {
        "steps": int(step),
        "wall_s": round(wall_before + wall, 1),
        "call_wall_s": round(wall, 1),
        "call_compile_s": round(compile_s, 1) if compile_s is not None else None,
        "call_env_steps_per_s": round((step - start) / wall, 1) if wall > 0 and step > start else None,
        **run_rates,
        "resumed_from": start if record is not None else None,
        "final_metrics": plot_lib.final_metrics(rows),
        "last_chunk": {k: v for k, v in last.items() if isinstance(v, (int, float))},
    }
    training = {"command": command, "config": cfg_dict, **summary, "python": sys.version.split()[0]}
    policy_path = policy_lib.save(
        os.path.join(out_dir, layout.POLICY),
        trainer.params(carry),
        cfg.env,
        cfg.hidden_layer_sizes,
        training=training,
    )
    if cfg.export_path:
        cli.atomic_write(cfg.export_path, Path(policy_path).read_bytes())
    summary["policy"] = cfg.export_path or policy_path
    _write_json(os.path.join(out_dir, layout.SUMMARY), summary)
    return summary


# What must agree between a run and the checkpoint it starts from (``--init_from``): the networks' input,
# output and sizes, i.e. what an observation and an action mean.
INIT_FROM_FIELDS = ("hidden_layer_sizes", "normalize_observations", "env.obs", "env.refs", "env.ego_mpc")
# ... but for how long an action is held: the same offsets from the same observations, decided less often, so a
# run may start a policy that decides every k steps from one that decided every step.
# Nor do the ego MPC's numerics fields (jaxrace.policy.MPC_NUMERICS: the frame search, the avoidance hinge's blend).
INIT_FROM_FREE = ("env.refs.decision_steps", *(f"env.ego_mpc.{f}" for f in policy_lib.MPC_NUMERICS))


def check_init_from(cfg: config_lib.TrainConfig) -> None:
    """Raise :class:`jaxrace.cli.UsageError` unless ``cfg.init_from`` is a readable training checkpoint whose
    :data:`INIT_FROM_FIELDS` equal ``cfg``'s, naming each field that differs (cheap: reads the record only)."""
    path = cfg.init_from
    if not os.path.isfile(path):
        raise cli.UsageError(
            f"--init_from {path!r}: no such file (expected a checkpoint .npz of a training run)"
        )
    try:
        meta = sac_lib.read_state_meta(path)
    except (OSError, ValueError, KeyError) as e:
        raise cli.UsageError(f"--init_from {path!r}: not a training checkpoint ({e})") from None
    if meta.get("format") != sac_lib.STATE_FORMAT or "config" not in meta:
        raise cli.UsageError(f"--init_from {path!r}: not a {sac_lib.STATE_FORMAT} training checkpoint")
    theirs = dict(meta["config"])
    theirs["env"] = config_io.upgrade_env(theirs.get("env", {}))
    mine = config_io.to_dict(cfg)
    flat_theirs, flat_mine = config_io.flatten(theirs), config_io.flatten(mine)
    bad = []
    for name in sorted(flat_mine):
        if not any(name == f or name.startswith(f + ".") for f in INIT_FROM_FIELDS) or name in INIT_FROM_FREE:
            continue
        have, want = flat_theirs.get(name), flat_mine[name]
        if not config_io.same(have, want):
            bad.append(f"{name}: the checkpoint has {have!r}, this run {want!r}")
    if bad:
        raise cli.UsageError(
            f"--init_from {path!r}: its networks mean something else in this run ({'; '.join(bad)})"
        )


def eval_interval(cfg: config_lib.TrainConfig) -> int:
    """Env steps between held-out scorings (0: none): ``eval_every``, or 5 % of the run when it is 0."""
    if cfg.eval_every < 0:
        return 0
    return cfg.eval_every or max(cfg.num_timesteps // 20, 1)


class HeldOut:
    """The deterministic policy and the benchmark on :mod:`train.score`'s held-out episodes of the training
    env. The benchmark's figures do not depend on the policy: they are scored once per call."""

    def __init__(self, env, trainer, cfg: config_lib.TrainConfig):
        from train import score

        self.score_lib = score

        def act(params, obs):
            return trainer.make_policy(params, deterministic=True)(obs, None)[0]

        self.scorer = score.Scorer(env, act, episodes=cfg.eval_episodes, discounting=cfg.discounting)
        self.base = None

    def score(self, params) -> dict:
        """``eval/*`` entries of a metrics row: both controllers' mean overtake time, return and contact and
        overtake rates, the policy's gate, and the paired ratio of overtake times with its interval."""
        sl = self.score_lib
        t0 = time.time()
        if self.base is None:
            self.base = self.scorer.score("benchmark", params)
        pol = self.scorer.score("policy", params)
        row = {}
        for name, d in (("policy", pol), ("benchmark", self.base)):
            m = sl.summarize(d)
            row[f"eval/{name}_overtake_time_s"] = m["mean_overtake_time_s"]
            row[f"eval/{name}_return"] = m["mean_return"]
            row[f"eval/{name}_collision"] = m["collision_rate"]
            row[f"eval/{name}_collision_ego_fault"] = m["collision_ego_fault_rate"]
            row[f"eval/{name}_overtaken"] = m["overtaken_rate"]
        pm = sl.summarize(pol)
        row["eval/policy_gate"], row["eval/policy_gate_open"] = pm["gate_mean"], pm["gate_open_share"]
        adv = sl.advantage(pol, self.base)
        row["eval/ot_ratio"] = adv["ot_ratio"]
        row["eval/ot_ratio_lo"], row["eval/ot_ratio_hi"] = adv["ot_ratio_ci95"]
        row["eval/ot_diff_s"] = adv["ot_diff_s"]
        row["eval/episodes"] = int(len(pol["return"]))
        row["eval/s"] = round(time.time() - t0, 1)
        return row


def run_throughput(rows: list[dict], chunk_steps: int) -> dict:
    """The whole run's compile time and steady throughput from its metrics rows (every call's, so a
    ``--resume`` that finds the run already complete still reports them).

    ``compile_s`` is the run's first chunk (it includes compiling); ``steady_env_steps_per_s`` the env steps
    per second of the chunks that compiled nothing (each call's first chunk is flagged ``compiling``; rows
    written before that flag existed count only the run's first chunk as compiling). None without rows.
    Rows of no chunk (the step-0 scoring) are skipped.
    """
    rows = [r for r in rows if "chunk_s" in r]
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
    k = c.env.refs.decision_steps
    held = f", a decision every {k} steps (gamma {c.discounting**k:.4f} per decision)" if k > 1 else ""
    return (
        f"SAC: {c.num_timesteps:,} env steps ({c.num_timesteps // c.env.episode_steps:,} episodes x "
        f"{c.env.episode_steps} steps), {c.num_envs} envs, batch {c.batch_size}, lr {c.learning_rate:g}, "
        f"replay {c.replay_size:,}, {c.grad_updates_per_step} grad updates / vector step, gamma "
        f"{c.discounting}{held}, networks {c.hidden_layer_sizes}, MPC ego {c.env.ego_solver.method} x "
        f"{c.env.ego_solver.iterations} / opp {c.env.opp_solver.method} x {c.env.opp_solver.iterations} "
        f"iterations ({c.env.ego_solves_per_step} ego solves / step), checkpoint every {c.checkpoint_every:,} steps -> {c.out_dir}"
    )

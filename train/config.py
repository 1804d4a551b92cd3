"""Typed training configuration and its presets.

Every field of :class:`TrainConfig` — and, with dotted names, of the nested :class:`jaxrace.env.EnvConfig`
and its sub-configs — is a flag of ``python -m train``; the help text of each flag is the field's entry in
the ``Attributes:`` section of its class docstring (one place documents a knob for the code and the CLI).
A preset (``--preset paper|quick|smoke``) supplies the defaults, explicit flags override them, and
:func:`validate` rejects impossible values with a message naming the flag before anything is compiled.

The command line itself is :mod:`train.flags`, which reads the fields from ``train/flags.json`` so that it
runs before JAX loads; ``python -m train.config`` regenerates that table from the classes here
(:func:`flag_table`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import types
import typing

from jaxrace import cli, config_io, solvers
from jaxrace import env as env_lib
from train import flags


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """SAC training of the strategic policy (brax's SAC, :mod:`train.sac`) on :class:`jaxrace.env.RaceEnv`.

    Attributes:
      num_timesteps: environment steps to train for (paper: 10,000 episodes x 200 steps = 2M).
      num_envs: parallel environments (lanes of one vmapped env).
      learning_rate: Adam learning rate of actor and critic (the paper's Table I: 3e-4).
      batch_size: SGD minibatch (the paper's Table I: 256).
      replay_size: replay buffer capacity in transitions (the paper's Table I: 1e6).
      min_replay_size: transitions the replay buffer holds before gradient steps begin (collected by the
        initial policy). It may change on ``--resume``: a resume without the stored buffer refills it, and
        a larger value makes SGD wait for a fuller buffer instead of fitting the critics to the first few
        thousand fresh transitions.
      grad_updates_per_step: SGD steps per vectorised env step (of num_envs transitions); the update-to-data
        ratio is grad_updates_per_step / num_envs.
      discounting: discount factor gamma per 0.1 s step (0.995: a 20 s time constant, the length of an
        episode and of eval's window, so that holding the lead 15 s is worth clearly more than 10 s with the
        lead_time reward: 10.6 against 7.9).
      tau: Polyak rate of the target critics.
      reward_scaling: factor on rewards in the critic target.
      hidden_layer_sizes: hidden layers of actor and critics.
      normalize_observations: brax's running mean/std normaliser on ξ (stored in the exported policy).
      seed: PRNG seed (networks, tracks, initial conditions).
      log_every: env steps per compiled chunk: one metrics line, progress-bar update and learning-curve
        point each (episode statistics of the training episodes that finished in the chunk).
      checkpoint_every: env steps between checkpoints (taken at the first chunk boundary past each multiple).
      checkpoint_replay: store the replay buffer in checkpoints (1e6 transitions: ~0.3 GB per file), so a
        resume continues exactly; without it a resume refills the buffer (to min_replay_size before SGD).
      bank_size: fresh reset states kept ready per env batch (0: num_envs); see jaxrace.wrappers.FreshResetWrapper.
      resets_per_step: reset states generated per step when the bank is short (0: max(1, bank_size / 16)).
      out_dir: directory of metrics.jsonl, learning_curve.png, checkpoints/ and policy.npz.
      export_path: where the final policy is also written ("" = only out_dir/policy.npz).
      compilation_cache: directory of JAX's persistent compilation cache ("" = off; relative paths are
        from the working directory): a ``--resume``, or a re-run with the same config, loads the compiled
        reset and training chunk instead of compiling them again; tracing remains (the smoke preset's
        resumed first chunk: 50 s against 101 s). XLA:CPU logs a spurious "+prefer-no-gather ... SIGILL"
        warning for every cache entry it loads.
      eval_every: env steps between scorings of the deterministic policy on the held-out episodes of
        train.score, paired with the benchmark on the same episodes (0: every 5 % of num_timesteps; -1:
        never), and once at step 0 of a run that does not resume (the initial networks, before any SGD). Each
        is a metrics.jsonl row ("eval/..." keys) and a point of the learning curve.
      eval_episodes: held-out episodes of each scoring (train.score.HELD_OUT_SEED).
      init_from: a training checkpoint (``.npz`` under another run's ``checkpoints/``) whose networks, target
        critics, optimiser states, entropy temperature and observation normaliser start this run ("" = fresh
        networks): a curriculum, e.g. the same policy against a stronger opponent. The step count, replay
        buffer, episodes and held-out best start afresh. Refused unless the checkpoint's observation,
        mapping and ego MPC (what an action means) and its network sizes equal this run's.
      env: the environment.
    """

    num_timesteps: int = 2_000_000
    num_envs: int = 64
    learning_rate: float = 3e-4
    batch_size: int = 256
    replay_size: int = 1_000_000
    min_replay_size: int = 8192
    grad_updates_per_step: int = 8
    discounting: float = 0.995
    tau: float = 0.005
    reward_scaling: float = 1.0
    hidden_layer_sizes: tuple[int, ...] = (256, 256)
    normalize_observations: bool = True
    seed: int = 0
    log_every: int = 10_240
    checkpoint_every: int = 100_000
    checkpoint_replay: bool = True
    bank_size: int = 0
    resets_per_step: int = 0
    out_dir: str = "results/train"
    export_path: str = ""
    compilation_cache: str = os.path.join("build", "jax_cache")
    eval_every: int = 0
    eval_episodes: int = 32
    init_from: str = ""
    env: env_lib.EnvConfig = env_lib.EnvConfig()


# Fields that may differ between an interrupted run and its --resume.
RESUME_FREE = flags.RESUME_FREE
PRESETS = flags.PRESETS


def preset(name: str) -> TrainConfig:
    """The named preset.

    * ``paper`` — the paper's settings (lr 3e-4, batch 256, replay 1e6, 2M steps = 10,000 x 200-step
      episodes) on the default environment.
    * ``quick`` — the same environment and algorithm, cut to finish in <= 10 minutes on 2 CPU cores
      (compilation included): 16,384 steps (~80 episodes), 64 envs, (64, 64) networks, the default
      env (its training MPC included).
    * ``smoke`` — seconds of training for tests and CI (a few thousand steps, tiny everything).
    """
    base = TrainConfig()
    if name == "paper":
        return dataclasses.replace(base, out_dir="results/train/paper")
    if name == "quick":
        return dataclasses.replace(
            base,
            num_timesteps=16_384,
            num_envs=64,
            min_replay_size=0,
            grad_updates_per_step=4,
            hidden_layer_sizes=(64, 64),
            log_every=2_048,
            checkpoint_every=8_192,
            eval_every=8_192,
            eval_episodes=16,
            out_dir="results/train/quick",
        )
    if name == "smoke":
        return dataclasses.replace(
            base,
            num_timesteps=2_048,
            num_envs=16,
            min_replay_size=0,
            batch_size=64,
            grad_updates_per_step=1,
            hidden_layer_sizes=(16, 16),
            log_every=256,
            checkpoint_every=1_024,
            eval_every=-1,
            eval_episodes=4,
            out_dir="results/train/smoke",
            env=dataclasses.replace(
                base.env,
                ego_solver=solvers.core.SolverConfig(iterations=1),
                opp_solver=solvers.core.SolverConfig(iterations=1),
            ),
        )
    raise ValueError(f"unknown preset {name!r}; expected one of {PRESETS}")


def validate(cfg: TrainConfig) -> TrainConfig:
    """Reject impossible values with a message naming the flag (:func:`train.flags.check_values`; the nested
    configs validate themselves on construction). Returns ``cfg``."""
    flags.check_values({f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)})
    rc = cfg.env.reward
    if rc.lead_potential > 0 and rc.potential_gamma != cfg.discounting:
        raise ValueError(
            f"--env.reward.potential_gamma {rc.potential_gamma:g} must equal --discounting {cfg.discounting:g} "
            "when --env.reward.lead_potential > 0 (the lead shaping leaves the optimal policy unchanged only "
            "under the learner's own discount)"
        )
    return cfg


def build(preset_name: str, updates: dict) -> TrainConfig:
    """The validated config of preset ``preset_name`` with the dotted-name fields ``updates`` replaced.
    Raises ``ValueError`` naming the field."""
    try:
        cfg = replace_dotted(preset(preset_name), updates)
    except (ValueError, TypeError) as e:
        raise ValueError(f"invalid configuration: {e}") from e
    return validate(cfg)


# --------------------------------------------------------------------------------------------------------
# Leaf fields of the nested config classes
# --------------------------------------------------------------------------------------------------------


attribute_docs = cli.attribute_docs


def _scalar_type(tp) -> dict:
    """``{"kind", "nargs", "optional"}`` of a leaf field type for the table of flags."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return {**_scalar_type(args[0]), "optional": True}
    if origin is tuple:
        args = typing.get_args(tp)
        nargs = "+" if (len(args) == 2 and args[1] is Ellipsis) else len(args)
        return {**_scalar_type(args[0]), "nargs": nargs}
    if tp in (int, float, str):
        return {"kind": tp.__name__, "nargs": None, "optional": False}
    raise TypeError(f"no command-line form for field type {tp!r}")


def _walk(cls, prefix=""):
    """(dotted name, field type, help text, owning class) of every leaf field of a nested config class."""
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = prefix + f.name
        if dataclasses.is_dataclass(tp):
            yield from _walk(tp, name + ".")
        else:
            yield name, tp, docs.get(f.name, ""), cls


def replace_dotted(cfg, updates: dict):
    """``cfg`` with dotted-name fields replaced (nested dataclasses rebuilt, so their validation runs)."""
    nested: dict[str, dict] = {}
    direct = {}
    for k, v in updates.items():
        head, _, rest = k.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = v
        else:
            direct[k] = v
    for head, sub in nested.items():
        direct[head] = replace_dotted(getattr(cfg, head), sub)
    return dataclasses.replace(cfg, **direct) if direct else cfg


def parse_args(argv=None) -> tuple[TrainConfig, flags.Command]:
    """``(config, command)`` from a command line (:func:`train.flags.parse`, then :func:`build`). Raises
    ``SystemExit`` after ``--help`` and ``ValueError`` on malformed flags and invalid values."""
    try:
        cmd = flags.parse(argv)
    except cli.UsageError as e:
        raise ValueError(str(e)) from None
    return build(cmd.preset, cmd.updates), cmd


# --------------------------------------------------------------------------------------------------------
# The table of flags (train/flags.json)
# --------------------------------------------------------------------------------------------------------


def flag_table() -> dict:
    """The contents of ``train/flags.json`` (:mod:`train.flags`) generated from :class:`TrainConfig`: one
    entry per leaf field and each preset's defaults."""
    fields = []
    for name, tp, help_text, owner in _walk(TrainConfig):
        group = name.rpartition(".")[0]
        entry = {
            "name": name,
            "group": f"{group} ({owner.__name__})" if group else "training (TrainConfig)",
            "help": help_text,
        }
        if tp is bool:
            entry.update(kind="bool", nargs=None, optional=False)
        else:
            entry.update(_scalar_type(tp))
        fields.append(entry)
    defaults = {p: config_io.flatten(config_io.to_dict(preset(p))) for p in PRESETS}
    return {
        "about": "Generated by `python -m train.config` from train.config.TrainConfig; do not edit.",
        "fields": fields,
        "defaults": defaults,
    }


def write_flag_table(path=flags.TABLE) -> None:
    """Regenerate ``train/flags.json``."""
    cli.atomic_write(path, json.dumps(flag_table(), indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    write_flag_table()
    print(f"wrote {flags.TABLE}", file=sys.stderr)

"""Typed configuration of ``python -m benchmarks``, its three modes, and the command line generated from it.

* ``full`` (default, ``make bench``) — the full sizes of every measurement. XLA compiling the MPC-carrying
  env step once per ``num_envs`` is most of its time (docs/results.md gives measured durations).
* ``quick`` — the same measurements with fewer steps, states and solves, every key filled, with JAX's
  persistent compilation cache in ``build/jax_cache``. With a cold cache the four env compiles are most of it;
  with a warm cache they are cache loads, and tracing the env step is most of what is left.
* ``smoke`` — seconds of each code path for the tests: the JAX env and the training run use the cheap
  stand-in MPC and track of :mod:`benchmarks.standin`, the IPOPT/FATROP parts a handful of solves. Its figures
  measure nothing; it exists so that the benchmark cannot rot.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
from pathlib import Path

from jaxrace import cli

SECTIONS = ("throughput", "solve_time", "fidelity", "memory", "reliability")
MODES = ("full", "quick", "smoke")
JAX_SOLVERS = ("training", "ipm", "ilqr")
JAX_DUEL_WORLDS = ("policy", "training")
# [s] the closed loop's control interval, eval.closed_loop.SimConfig().dt (here without loading JAX)
DUEL_DT_S = 0.1


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """One benchmark run.

    Attributes:
      mode: full | quick | smoke (see the module docstring); the defaults of every other field.
      out: output folder of summary.json and table.md.
      sections: which parts to run (throughput, solve_time, fidelity, memory, reliability); keys of the others
        are null.
      seed: PRNG seed of the generated tracks, the sampled states and the training run.
      standin: drive the JAX env and the training run with the stand-in MPC and track (smoke mode).
      num_envs: batch sizes of the JAX env throughput (the keys of jax_env_steps_per_s).
      jax_steps: vectorised env steps per timed run, one entry per num_envs.
      jax_repeats: timed runs per num_envs; train.bench.measure reports the fastest.
      casadi_steps: control steps of the CasADi/IPOPT duel on a generated track (step 0, the initialisation
        solves, is not timed).
      casadi_windows: the timed CasADi steps are also reported as this many equal windows' rates (the work
        per step changes along a duel; the reported rate is over all timed steps).
      codegen: compile the IPOPT MPCs' functions to C as eval does (cached in build/casadi; about 40 s per car
        when the cache is cold); off: CasADi's SX virtual machine.
      solve_limit_ms: the real-time bound of every tuned IPOPT solve (both cars; eval's ``--solve-limit-ms``)
        [ms of CPU time]. Keep the paper's 100 for figures to compare with docs/results.md; on a machine k times
        slower, k x 100 poses the same closed loops.
      track: the shipped track of the solve-time, fidelity and fault-injection closed loops.
      segment: the evaluation segment (tracks/<track>_segments.csv) whose start the solve-time duel starts at.
      controller: the ego controller of that duel and of the fault-injection duels (benchmark, hold_inside).
      solve_steps: control steps of the solve-time duel (seed: 200).
      naive_every: the naive Opti baseline re-solves every n-th problem of that duel (8-10 s per solve on an AMD
        EPYC VM, so the default's 10 re-solves take one and a half minutes).
      fatrop_every: FATROP re-solves every n-th problem.
      baseline_max_iter: iteration limit of the naive IPOPT and of FATROP.
      fatrop_same_fraction: FATROP counts as reaching the tuned optimum when at least this fraction of its
        solves end within cost_rtol of the tuned cost.
      cost_rtol: relative cost difference under which two solvers reached the same optimum.
      fidelity_states: states sampled from the Thunderhill closed loops for JAX MPC vs IPOPT.
      jax_solver: the JAX MPC measured by the fidelity section's per-state comparison, solo lap and solo runs:
        ``training`` (the training env's solver, ``EnvConfig().ego_solver``: the SQP real-time iteration),
        ``ipm`` (the same with ``qp_solver="ipm"``: its QPs solved by the interior point method) or ``ilqr``
        (:func:`jaxrace.solvers.core.ilqr_training_config`, the training solver before it). The JAX-world
        duels always run in the policy's own training world.
      jax_env: ``FIELD=VALUE`` replacements of the training env config (dotted, as ``python -m train.score
        --env``: ``ego_solver.step_blend=0.5``, ``ego_guided_solves=3``) that make the JAX MPC of the fidelity
        section's per-state comparison, solo lap and solo runs (its solver and chained solves per step) and the
        JAX world of its J_ref-on duels; empty: the training default. ``--jax_solver`` then varies that solver.
      lap_distance_m: distance of the solo "lap" of each controller [m]; 0 for one full lap.
      lap_max_time_s: a solo run that has not covered the distance by then is stopped [s].
      solo_runs: solo runs of each MPC from evenly spaced starts (:func:`benchmarks.fidelity.solo_runs`);
        0 skips them.
      solo_run_s: duration of each of those runs [s].
      policy: the policy file of the JAX-world duels (fidelity section, :mod:`benchmarks.jax_duels`).
      jax_duel_segments: segment ids of those duels (empty: every segment of ``track``).
      jax_duel_steps: steps per JAX-world duel (0: the policy's episode length, 200).
      jax_duel_world: the JAX MPC of both cars in those duels: ``policy`` (the solver the policy file records,
        the world it was trained in) or ``training`` (the current training default,
        ``EnvConfig().ego_solver`` / ``opp_solver``: the world a retrain would see).
      jref_on_segments: segment ids of the two-world duels with J_ref on (:mod:`benchmarks.duel_worlds`; empty:
        every segment of ``track``).
      jref_on_duration_s: simulated time of each of those duels, in each world [s] (0 skips them).
      memory_num_envs: env lanes of the training run whose peak RSS is measured.
      memory_replay_size: its replay buffer capacity [transitions].
      memory_vector_steps: vectorised env steps of that run (one compiled chunk).
      fault_rates: fractions of both cars' real-time IPOPT solves reported as failed in the fault-injection
        duels (:mod:`benchmarks.reliability`), one duel per rate; each in [0, 1).
      fault_segment: the evaluation segment those duels start at (0: ``segment``).
      fault_duration_s: simulated time of each of them [s] (seed: 20 s).
      soak_steps: env steps of the training-env soak (random actions, fresh generated tracks at every reset),
        rounded up to whole vectorised steps of ``soak_envs``. A soak is meant for 10^6 steps; on a 2-core
        CPU that takes hours, so the full mode runs what fits the benchmark's time budget: 100 vectorised
        steps of 256 lanes. Random actions end most episodes well before their 200 steps (the opponent
        passes or the cars touch), so the lanes still go through many resets onto fresh tracks. Pass
        1000000 on a machine that steps the env fast enough.
      soak_envs: env lanes of the soak (full mode: training's 256).
      compilation_cache: JAX persistent compilation cache folder for this process and the training child ("" =
        off); with a warm cache the reported compile times are cache loads.
      progress: show tqdm progress bars.
    """

    mode: str = "full"
    out: str = "results/bench"
    sections: tuple[str, ...] = SECTIONS
    seed: int = 0
    standin: bool = False
    num_envs: tuple[int, ...] = (1, 64, 256, 1024)
    jax_steps: tuple[int, ...] = (40, 10, 4, 2)
    jax_repeats: int = 2
    casadi_steps: int = 101
    casadi_windows: int = 4
    codegen: bool = True
    solve_limit_ms: float = 100.0
    track: str = "thunderhill_west"
    segment: int = 1
    controller: str = "benchmark"
    solve_steps: int = 200
    naive_every: int = 20
    fatrop_every: int = 4
    baseline_max_iter: int = 500
    fatrop_same_fraction: float = 0.95
    cost_rtol: float = 1e-3
    fidelity_states: int = 500
    jax_solver: str = "training"
    jax_env: tuple[str, ...] = ()
    lap_distance_m: float = 0.0
    lap_max_time_s: float = 300.0
    solo_runs: int = 9
    solo_run_s: float = 20.0
    policy: str = "policies/proposed.npz"
    jax_duel_segments: tuple[int, ...] = ()
    jax_duel_steps: int = 0
    jax_duel_world: str = "policy"
    jref_on_segments: tuple[int, ...] = ()
    jref_on_duration_s: float = 10.0
    memory_num_envs: int = 256
    memory_replay_size: int = 1_000_000
    memory_vector_steps: int = 4
    fault_rates: tuple[float, ...] = (0.0, 0.1, 0.3, 0.5)
    fault_segment: int = 0
    fault_duration_s: float = 20.0
    soak_steps: int = 25_600
    soak_envs: int = 256
    compilation_cache: str = ""
    progress: bool = True


def preset(mode: str) -> BenchConfig:
    """The defaults of ``mode`` (module docstring)."""
    if mode == "full":
        return BenchConfig()
    if mode == "quick":
        return dataclasses.replace(
            BenchConfig(),
            mode="quick",
            jax_steps=(4, 2, 1, 1),
            jax_repeats=2,
            casadi_steps=21,
            casadi_windows=2,
            solve_steps=20,
            naive_every=10,
            fatrop_every=4,
            fidelity_states=30,
            lap_distance_m=300.0,
            solo_runs=2,
            jref_on_segments=(5, 7),
            jref_on_duration_s=4.0,
            solo_run_s=5.0,
            memory_num_envs=32,
            memory_replay_size=100_000,
            memory_vector_steps=2,
            fault_duration_s=5.0,
            soak_steps=3_360,
            soak_envs=16,
            compilation_cache=os.path.join("build", "jax_cache"),
        )
    if mode == "smoke":
        return dataclasses.replace(
            BenchConfig(),
            mode="smoke",
            standin=True,
            jax_steps=(2, 1, 1, 1),
            jax_repeats=1,
            casadi_steps=4,
            casadi_windows=1,
            codegen=False,
            solve_steps=5,
            naive_every=4,
            fatrop_every=4,
            baseline_max_iter=4,
            fidelity_states=4,
            lap_distance_m=25.0,
            lap_max_time_s=10.0,
            solo_runs=1,
            solo_run_s=0.3,
            jax_duel_segments=(1,),
            jax_duel_steps=3,
            jref_on_segments=(1,),
            jref_on_duration_s=0.3,
            memory_num_envs=4,
            memory_replay_size=1_000,
            memory_vector_steps=1,
            fault_rates=(0.0, 0.5),
            fault_duration_s=0.5,
            soak_steps=256,
            soak_envs=8,
            progress=False,
        )
    raise ValueError(f"unknown mode {mode!r}; expected one of {MODES}")


def validate(cfg: BenchConfig) -> BenchConfig:
    """Reject impossible values with a message naming the flag. Returns ``cfg``."""
    if cfg.mode not in MODES:
        raise ValueError(f"--mode {cfg.mode!r}: expected one of {MODES}")
    if cfg.jax_solver not in JAX_SOLVERS:
        raise ValueError(f"--jax_solver {cfg.jax_solver!r}: expected one of {JAX_SOLVERS}")
    bad = [s for s in cfg.sections if s not in SECTIONS]
    if bad or not cfg.sections:
        raise ValueError(f"--sections {list(cfg.sections)}: unknown {bad}; expected some of {SECTIONS}")
    if len(cfg.jax_steps) != len(cfg.num_envs):
        raise ValueError(
            f"--jax_steps {list(cfg.jax_steps)} needs one entry per --num_envs {list(cfg.num_envs)}"
        )
    for name in ("num_envs", "jax_steps"):
        if min(getattr(cfg, name)) < 1:
            raise ValueError(f"--{name} {list(getattr(cfg, name))}: every entry must be >= 1")
    positive = (
        "jax_repeats",
        "casadi_windows",
        "naive_every",
        "fatrop_every",
        "baseline_max_iter",
        "fidelity_states",
        "memory_num_envs",
        "memory_vector_steps",
        "soak_steps",
        "soak_envs",
    )
    for name in positive:
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.casadi_steps < 1 + cfg.casadi_windows:
        raise ValueError(
            f"--casadi_steps {cfg.casadi_steps} must exceed --casadi_windows {cfg.casadi_windows} (step 0 is "
            "the untimed initialisation)"
        )
    if not cfg.solve_limit_ms > 0:
        raise ValueError(f"--solve_limit_ms must be > 0 ms, got {cfg.solve_limit_ms}")
    if cfg.solve_steps < 2:
        raise ValueError(f"--solve_steps must be >= 2 (step 0 is the initialisation), got {cfg.solve_steps}")
    if not 0.0 < cfg.fatrop_same_fraction <= 1.0 or not cfg.cost_rtol > 0:
        raise ValueError("--fatrop_same_fraction must lie in (0, 1] and --cost_rtol be > 0")
    if cfg.lap_distance_m < 0 or not cfg.lap_max_time_s > 0:
        raise ValueError("--lap_distance_m must be >= 0 and --lap_max_time_s > 0")
    if cfg.solo_runs < 0 or not cfg.solo_run_s > 0:
        raise ValueError(
            f"--solo_runs must be >= 0 and --solo_run_s > 0 s, got {cfg.solo_runs} and {cfg.solo_run_s}"
        )
    if cfg.jax_duel_world not in JAX_DUEL_WORLDS:
        raise ValueError(f"--jax_duel_world {cfg.jax_duel_world!r}: expected one of {JAX_DUEL_WORLDS}")
    if cfg.jref_on_duration_s < 0:
        raise ValueError(
            f"--jref_on_duration_s must be >= 0 s (0: no two-world duels), got {cfg.jref_on_duration_s}"
        )
    if cfg.jax_duel_steps < 0:
        raise ValueError(f"--jax_duel_steps must be >= 0 (0: the episode length), got {cfg.jax_duel_steps}")
    if not os.path.isfile(cfg.policy) and "fidelity" in cfg.sections:
        raise ValueError(
            f"--policy {cfg.policy!r}: no such file (the JAX-world duels of the fidelity section)"
        )
    if cfg.memory_replay_size < 256:
        raise ValueError(f"--memory_replay_size must be >= 256 (one batch), got {cfg.memory_replay_size}")
    if not cfg.fault_rates or not all(0.0 <= r < 1.0 for r in cfg.fault_rates):
        raise ValueError(f"--fault_rates {list(cfg.fault_rates)}: expected one or more fractions in [0, 1)")
    if cfg.fault_segment < 0:
        raise ValueError(f"--fault_segment must be >= 0 (0: --segment), got {cfg.fault_segment}")
    if not cfg.fault_duration_s >= 2 * DUEL_DT_S:
        raise ValueError(
            f"--fault_duration_s must be >= {2 * DUEL_DT_S:g} s (two control steps; the first is the "
            f"initialisation), got {cfg.fault_duration_s}"
        )
    if cfg.controller not in ("benchmark", "hold_inside"):
        raise ValueError(f"--controller {cfg.controller!r}: expected benchmark or hold_inside")
    return cfg


# --------------------------------------------------------------------------------------------------------
# Dataclass -> argparse
# --------------------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line (:class:`jaxrace.cli.UsageError`, no usage block)."""

    def error(self, message):
        raise cli.UsageError(f"{message} (`python -m benchmarks --help` lists the options)")


def build_parser() -> argparse.ArgumentParser:
    """``--mode`` / ``--quick`` / ``--smoke`` and one flag per :class:`BenchConfig` field (help from its
    docstring; ``None`` defaults mean "the mode's")."""
    p = _Parser(
        prog="python -m benchmarks",
        description="Speed, fidelity, memory and reliability benchmarks -> OUT/summary.json and OUT/table.md: JAX env "
        "throughput vs the CasADi/IPOPT loop, exact MPC solve time vs a naive Opti formulation and FATROP, "
        "JAX MPC fidelity vs IPOPT, peak RSS of training, the exact closed loop under injected solver failures "
        "and a soak of the training env.",
    )
    p.add_argument("--quick", action="store_true", help="shortcut for --mode quick")
    p.add_argument("--smoke", action="store_true", help="shortcut for --mode smoke (tests)")
    mode_help = cli.attribute_docs(BenchConfig).get("mode", "").replace("%", "%%")
    p.add_argument("--mode", choices=MODES, default=None, help=f"{mode_help} (default: full)")
    cli.add_dataclass_flags(p, BenchConfig, dashes=False, mode_defaults="full", skip=("mode",))
    return p


def parse_args(argv=None) -> BenchConfig:
    """The configuration of a command line: the mode's preset, then the explicit flags. Raises
    :class:`jaxrace.cli.UsageError` on malformed flags and ``ValueError`` on invalid values."""
    ns = build_parser().parse_args(argv)
    mode = ns.mode or ("smoke" if ns.smoke else "quick" if ns.quick else "full")
    if ns.mode and (ns.quick or ns.smoke) and ns.mode != ("smoke" if ns.smoke else "quick"):
        raise ValueError(f"--mode {ns.mode} contradicts --{'smoke' if ns.smoke else 'quick'}")
    cfg = preset(mode)
    updates = cli.flag_values(BenchConfig, ns, given_only=True)
    updates.pop("mode", None)
    return validate(dataclasses.replace(cfg, **updates))


# --------------------------------------------------------------------------------------------------------
# Inputs and the output folder, checked before the work
# --------------------------------------------------------------------------------------------------------

TOOL = "bench"
OUTPUTS = ("summary.json", "table.md")


def _older_output(path: Path) -> bool:
    """A folder an older version of the benchmark wrote (before output folders were marked): nothing but
    summary.json and table.md, the summary with its ``run`` record."""
    names = {p.name for p in path.iterdir() if not p.name.startswith(".tmp-")}
    if not names or not names <= set(OUTPUTS) or "summary.json" not in names:
        return False
    try:
        return isinstance(json.loads((path / "summary.json").read_text()).get("run"), dict)
    except (OSError, ValueError, AttributeError):
        return False


def check_out(path) -> Path:
    """Check that the benchmark may write its folder ``path`` (:func:`jaxrace.cli.check_out_dir`'s rules;
    an older version's benchmark folder counts as the benchmark's). Raises :class:`jaxrace.cli.UsageError`."""
    out = Path(path)
    if out.is_dir() and not out.is_symlink() and cli.read_marker(out) is None and _older_output(out):
        if not os.access(out, os.W_OK | os.X_OK):
            raise cli.UsageError(f"--out {str(path)!r}: the folder is not writable")
        return out
    return cli.check_out_dir(out, tool=TOOL, flag="--out")


def prepare_out(path) -> None:
    """Create (with its parents) and mark the output folder (after :func:`check_out`)."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    cli.write_marker(out, TOOL)


def _shipped_tracks() -> list[str]:
    """:func:`jaxrace.trackio.available` without loading JAX (the same ``tracks`` package directory)."""
    spec = importlib.util.find_spec("tracks")
    if spec is None or not spec.submodule_search_locations:
        return []
    folder = Path(next(iter(spec.submodule_search_locations)))
    return sorted(p.stem for p in folder.glob("*.csv") if not p.stem.endswith("_segments"))


def jax_env_config(cfg: BenchConfig):
    """The training env config with ``--jax_env``'s replacements (:attr:`BenchConfig.jax_env`; loads JAX).

    Raises:
      ValueError: naming ``--jax_env``, the item and what was expected.
    """
    from jaxrace import env as env_lib
    from train import score

    try:
        return score.env_overrides(env_lib.EnvConfig(), cfg.jax_env)
    except (ValueError, TypeError) as e:
        raise ValueError(f"--jax_env: {e}".replace("--jax_env: --env ", "--jax_env ")) from None


def check_inputs(cfg: BenchConfig) -> None:
    """Everything the run could fail on for its input, checked before the work: the output folder, the track
    and its segments (solve_time, fidelity, reliability: the closed loops on that track), the policy file
    (fidelity) and the compilation cache.

    Raises:
      jaxrace.cli.UsageError: for the folders.
      ValueError: naming the flag, the value and what was expected.
    """
    check_out(cfg.out)
    if cfg.compilation_cache:
        cli.check_writable_folder(cfg.compilation_cache, "--compilation_cache")
    if {"solve_time", "fidelity", "reliability"} & set(cfg.sections):
        names = _shipped_tracks()
        if cfg.track not in names:
            raise ValueError(
                f"--track {cfg.track!r}: no such shipped track; expected one of {', '.join(names)}"
            )
        from jaxrace import trackio  # loads JAX

        try:
            ids = [g.id for g in trackio.load_segments(cfg.track)]
        except trackio.TrackFileError as e:
            raise ValueError(f"--track {cfg.track!r}: {e}") from None
        # benchmarks.solve_time.Thunderhill, the closed loops' shared setup, reads --segment
        if cfg.segment not in ids:
            raise ValueError(f"--segment {cfg.segment}: {cfg.track} has segments {ids}")
        if "reliability" in cfg.sections and cfg.fault_segment and cfg.fault_segment not in ids:
            raise ValueError(f"--fault_segment {cfg.fault_segment}: {cfg.track} has segments {ids}")
        if "fidelity" in cfg.sections and cfg.jax_env:
            jax_env_config(cfg)
        for flag in ("jax_duel_segments", "jref_on_segments"):
            bad = [g for g in getattr(cfg, flag) if g not in ids]
            if "fidelity" in cfg.sections and bad:
                raise ValueError(f"--{flag} {list(getattr(cfg, flag))}: {cfg.track} has no segment {bad}")
    if "fidelity" in cfg.sections:
        from jaxrace import policy as policy_lib

        try:
            policy_lib.load(cfg.policy)
        except policy_lib.PolicyFileError as e:
            raise ValueError(f"--policy: {e}") from None

"""``python -m eval`` (``make eval``): the closed-loop MPC duel on Thunderhill West — the paper's Sec. IV, Table II.

For every (segment, start, controller): both cars start at the segment (``eval.closed_loop.StartConfig``;
``--starts K`` adds K-1 seeded perturbations of it, :mod:`eval.starts`), the ego runs the exact Spatial
Envelope MPC with the controller's reference points, the opponent its own MPC, for ``--duration`` seconds.
Then the calibration laps (each car alone, one lap) and the report (:mod:`eval.report`, paired statistics
:mod:`eval.stats`) are written atomically to ``--out``. Any circuit runs: a shipped name or a TUMFTM CSV path;
its segments come from its segment file or, without one, from the curvature rule of :mod:`jaxrace.segments`.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import dataclasses
import multiprocessing
import os
import sys
import time
from pathlib import Path

import numpy as np

from eval import registry
from jaxrace import cli

PROG = "python -m eval"
EXIT_BAD_INPUT = cli.EXIT_USAGE
BadInput = cli.UsageError
#: Why one worker is the default: the solves of parallel workers contend for the two cores' caches.
WORKERS_NOTE = (
    "with several workers the solvers contend, so solve times, timed-out iterates and fallbacks grow and the "
    "scores move (docs/results.md, 'One worker or two'): use one worker for figures to compare"
)


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Command line of ``python -m eval``.

    Attributes:
      segments: segment ids to run, e.g. ``1-9`` or ``5,6,7`` or ``1-3,8``, or ``all`` (every segment of
        the track).
      controllers: comma-separated controllers (benchmark, proposed, zero, hold_inside, gate0, block,
        slow_inside, yield), or ``all``: benchmark, proposed, zero and hold_inside where available (proposed
        and gate0 need a policy file).
      duration: simulated seconds per run [s].
      track: a shipped circuit's name (tracks/<name>.csv) or the path of a TUMFTM CSV; its segments come
        from <name>_segments.csv beside it or, without one, from the curvature rule of jaxrace.segments.
      policy: the trained policy file of the ``proposed`` controller (default: the committed one).
      out: output folder: created, or replaced atomically if an earlier ``python -m eval`` wrote it; any
        other existing folder or file is refused.
      force: replace an output folder that another jaxrace command wrote (never a folder jaxrace did not
        write).
      starts: starts per segment: the nominal one and starts - 1 seeded perturbations of it (eval.starts),
        the same for every controller.
      workers: independent runs in parallel processes. One (the default) keeps the solvers as on an idle
        machine; with two, each solve takes more CPU and wall time and the figures are not comparable.
      seed: selects the perturbed starts (and the bootstrap's resampling); every run is deterministic up to
        the solvers' time limits.
      solve_limit_ms: the real-time bound of every MPC solve of both cars, in ms of process CPU time (the
        the paper's 100 ms control interval). Keep the default for figures to compare with the paper's or
        docs/results.md; on a machine k times slower than the one they came from, k x 100 poses the same closed
        loop (side-by-side comparisons only).
      no_plots: skip the PNG figures.
      no_laps: skip the solo calibration laps.
      no_timed_out_iterates: a solve that runs out of its bound always falls back to the shifted previous
        plan, never applies its last nearly feasible iterate (the ablation of SolverOptions.iterate_max_violation).
    """

    segments: str = "1-9"
    controllers: str = "all"
    duration: float = 20.0
    track: str = "thunderhill_west"
    policy: str = registry.DEFAULT_POLICY
    out: str = "results/eval"
    force: bool = False
    starts: int = 1
    workers: int = 1
    seed: int = 0
    solve_limit_ms: float = 100.0
    no_plots: bool = False
    no_laps: bool = False
    no_timed_out_iterates: bool = False


def parser() -> argparse.ArgumentParser:
    """The CLI, generated from :class:`EvalArgs` (help texts from its docstring)."""
    p = argparse.ArgumentParser(prog="python -m eval", description=__doc__.split("\n\n")[0])
    cli.add_dataclass_flags(p, EvalArgs)
    return p


def parse_segments(text: str, available: list[int]) -> list[int]:
    """``"1-9"``, ``"5,6,7"``, ``"1-3,8"``, ``"all"`` -> sorted unique ids, each checked against ``available``."""
    if text.strip() == "all":
        return sorted(available)
    ids = _segment_ids(text)
    bad = sorted(set(ids) - set(available))
    if bad:
        raise BadInput(f"--segments {text!r}: unknown segment(s) {bad}; this track has segments {available}")
    return sorted(set(ids))


def _segment_ids(text: str) -> list[int]:
    ids = []
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                if b < a:
                    raise ValueError
                ids += range(a, b + 1)
            else:
                ids.append(int(part))
        except ValueError:
            raise BadInput(
                f"--segments {text!r}: cannot read {part!r}; expected ids like '1-9' or '5,6,7', or 'all'"
            ) from None
    return ids


def _is_track_path(text: str) -> bool:
    return os.sep in text or "/" in text or text.endswith(".csv")


def check_args(args: EvalArgs, policy_given: bool) -> tuple[list[str], dict]:
    """Every check that needs no JAX or CasADi, before anything loads: numbers, names, paths, the output
    folder. Returns ``(controllers, {unavailable controller: why})``; raises :class:`BadInput`."""
    if not args.duration > 0:
        raise BadInput(f"--duration {args.duration}: expected a positive number of seconds")
    if args.workers < 1:
        raise BadInput(f"--workers {args.workers}: expected >= 1")
    if args.starts < 1:
        raise BadInput(f"--starts {args.starts}: expected >= 1 starts per segment")
    if not args.solve_limit_ms > 0:
        raise BadInput(f"--solve-limit-ms {args.solve_limit_ms}: expected a positive number of milliseconds")
    if args.segments.strip() != "all":
        _segment_ids(args.segments)
    if _is_track_path(args.track):
        if not Path(args.track).is_file():
            raise BadInput(f"--track {args.track!r}: no such file (expected a TUMFTM CSV or a shipped name)")
    elif args.track not in registry.shipped_tracks():
        raise BadInput(
            f"--track {args.track!r}: unknown track; available: {', '.join(registry.shipped_tracks())} "
            "(or pass the path of a TUMFTM CSV)"
        )
    if args.controllers.strip() == "all":
        names, explicit = list(registry.DEFAULT_CONTROLLERS), False
    else:
        names, explicit = [n.strip() for n in args.controllers.split(",") if n.strip()], True
        bad = [n for n in names if n not in registry.CONTROLLERS]
        if bad or not names:
            raise BadInput(
                f"--controllers {args.controllers!r}: unknown {bad}; expected 'all' or some of "
                f"{', '.join(registry.CONTROLLERS)}"
            )
    run, unavailable = [], {}
    for n in names:
        if n in registry.POLICY_CONTROLLERS and not os.path.isfile(args.policy):
            why = f"controller {n!r} is unavailable: no trained policy file at {args.policy!r}"
            if explicit or policy_given:
                raise BadInput(f"--policy {args.policy!r}: no such file ({why})")
            unavailable[n] = why
            continue
        run.append(n)
    if not run:
        raise BadInput(f"--controllers {args.controllers!r}: none of them can run here: {unavailable}")
    cli.check_out_dir(args.out, "eval", "--out", force=args.force)
    return run, unavailable


def _check_policy_file(path: str) -> None:
    from eval import controllers
    from jaxrace import mpc

    policy_mod, _ = controllers.load_policy_modules()
    try:
        policy_mod.load(path, mpc_cfg=mpc.ego_config())
    except Exception as e:
        raise BadInput(f"--policy {path!r}: cannot load the policy file: {type(e).__name__}: {e}") from None


# --------------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    """The command (``argv`` None: ``sys.argv``, the work supervised in a child process so that Ctrl-C stops it
    at once, :func:`jaxrace.cli.run_main`) or a call from Python with ``argv`` (the work runs in this process)."""
    command = None if argv is not None else [sys.executable, "-m", "eval", *sys.argv[1:]]
    argv = sys.argv[1:] if argv is None else list(argv)
    ns = parser().parse_args(argv)
    args = EvalArgs(**vars(ns))
    policy_given = any(a == "--policy" or a.startswith("--policy=") for a in argv)
    try:
        ctrls, unavailable = check_args(args, policy_given)
    except BadInput as e:
        return cli.fail(PROG, str(e))

    def on_interrupt():
        report = sys.modules.get("eval.report")
        if report is not None:  # the work ran in this process
            report.discard_pending()
        if cli.CHILD_PID is not None:  # the work ran in a child: its temporary folders are named by its pid
            _discard_child_output(Path(args.out), cli.CHILD_PID)
        return f"nothing was written to {args.out} (an earlier result there is untouched)"

    return cli.run_main(
        PROG, lambda: _main(args, ctrls, unavailable), on_interrupt=on_interrupt, command=command
    )


def _discard_child_output(out: Path, pid: int) -> None:
    """After a stopped child: remove its temporary output folders and, if it was stopped between moving the
    old result aside and moving the new one in, put the old result back (names: :func:`eval.report.write_atomically`)."""
    import shutil

    parent = out.absolute().parent
    for tmp in parent.glob(f".{out.name}.tmp-{pid}-*"):
        shutil.rmtree(tmp, ignore_errors=True)
    old = parent / f".{out.name}.old-{pid}"
    if old.is_dir() and not out.exists():
        os.replace(old, out)


def _main(args: EvalArgs, ctrls: list[str], unavailable: dict) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    from eval import closed_loop, report, starts, stats
    from jaxrace import metrics, trackio

    t_start = time.perf_counter()
    # ---- the checks that need the track or the policy loaded, still before any simulation ----
    try:
        track = trackio.load(args.track)
        segs, seg_source = trackio.segments_for(args.track, track)
    except (trackio.TrackFileError, FileNotFoundError, OSError) as e:
        raise BadInput(f"--track {args.track!r}: {e}") from None
    seg_ids = parse_segments(args.segments, [g.id for g in segs])
    if any(c in registry.POLICY_CONTROLLERS for c in ctrls):
        _check_policy_file(args.policy)
    for why in unavailable.values():
        print(f"note: {why}", file=sys.stderr)
    if args.workers > 1:
        print(f"note: {WORKERS_NOTE}", file=sys.stderr)

    steps = int(round(args.duration / 0.1))
    seg_by_id = {g.id: g for g in segs}
    start_cfgs = {(g, k): starts.draw(args.seed, g, k) for g in seg_ids for k in range(args.starts)}
    tasks = [
        {
            "kind": "duel",
            "segment": g,
            "start": k,
            "start_s": seg_by_id[g].start_s,
            "start_config": dataclasses.asdict(start_cfgs[(g, k)]),
            "controller": c,
            "duration": args.duration,
            "policy": args.policy,
        }
        for g in seg_ids
        for k in range(args.starts)
        for c in ctrls
    ]
    lap_steps_guess = int(float(track.length) / 25.0 / 0.1)
    if not args.no_laps:
        tasks += [{"kind": "lap", "car": car, "duration": args.duration} for car in ("ego", "opponent")]
    total = sum(steps if t["kind"] == "duel" else lap_steps_guess for t in tasks)

    results = []
    init = (args.track, args.solve_limit_ms, not args.no_timed_out_iterates)
    bar = tqdm(total=total, unit="step", desc="eval", dynamic_ncols=True, file=sys.stderr)
    if args.workers == 1:
        closed_loop.init_worker(*init, track=track)
        for task in tasks:
            bar.set_postfix_str(_label(task))
            budget = steps if task["kind"] == "duel" else lap_steps_guess
            done = [0]

            def tick(t, done=done, budget=budget):
                if done[0] < budget:  # a lap may take more steps than guessed: the bar stops at its share
                    bar.update(1)
                    done[0] += 1

            results.append(closed_loop.run_task(task, progress=tick))
            bar.update(budget - done[0])
    else:
        ctx = multiprocessing.get_context("spawn")
        with futures.ProcessPoolExecutor(
            args.workers, mp_context=ctx, initializer=closed_loop.init_worker, initargs=init
        ) as pool:
            pending = {pool.submit(closed_loop.run_task, t): t for t in tasks}
            for fut in futures.as_completed(pending):
                task = pending[fut]
                results.append(fut.result())
                bar.set_postfix_str(_label(task))
                bar.update(steps if task["kind"] == "duel" else lap_steps_guess)
    bar.close()

    # ---- assemble ----
    duels = [r for r in results if r["task"]["kind"] == "duel"]
    duels.sort(key=lambda r: (r["task"]["segment"], r["task"]["start"], ctrls.index(r["task"]["controller"])))
    runs = [
        {
            "segment": r["task"]["segment"],
            "start": r["task"]["start"],
            "controller": r["task"]["controller"],
            "start_perturbation": starts.describe(start_cfgs[(r["task"]["segment"], r["task"]["start"])]),
            **r["result"],
        }
        for r in duels
    ]
    avg_keys, avg_segs, rule = report.average_runs(runs, seg_ids)
    mcfg = metrics.MetricConfig()
    summary = {
        "schema": report.SCHEMA_VERSION,
        "track": args.track,
        "segment_source": seg_source,
        "duration_s": args.duration,
        "segments": seg_ids,
        "starts": args.starts,
        "controllers": ctrls,
        "unavailable": unavailable,
        "runs": runs,
        "average": {c: report.average(runs, c, avg_keys) for c in ctrls},
        "average_segments": avg_segs,
        "average_rule": rule,
        "per_segment": stats.per_segment(runs, ctrls, report.STAT_KEYS),
        "ratio_vs_benchmark": stats.ratios_vs_benchmark(runs, ctrls, seed=args.seed),
        "metric_config": dataclasses.asdict(mcfg),
        "start_config": dataclasses.asdict(closed_loop.StartConfig()),
        "start_perturbation": dataclasses.asdict(starts.StartPerturbation()),
        "seed": args.seed,
        "solve_limit_ms": args.solve_limit_ms,
        "timed_out_iterates": not args.no_timed_out_iterates,
        "workers": args.workers,
    }
    cal = {"notes": []}
    laps = {r["task"]["car"]: r["result"] for r in results if r["task"]["kind"] == "lap"}
    if laps:
        cal["solo_lap_s"] = {car: laps[car]["lap_time_s"] for car in laps}
        cal["solo_lap_details"] = laps
        cal["opponent_faster_by_s"] = laps["ego"]["lap_time_s"] - laps["opponent"]["lap_time_s"]
        if not cal["opponent_faster_by_s"] > 0:
            cal["notes"].append("WARNING: the opponent is not faster than the ego on a solo lap.")
    bench = [r for r in runs if r["controller"] == "benchmark" and r["start"] == 0]
    if bench:
        passed = [r["segment"] for r in bench if r["overtaken"]]
        cal["benchmark_overtaken_segments"] = passed
        if len(seg_ids) == 9 and len(passed) < 3:
            cal["notes"].append(
                f"WARNING: the opponent passes the benchmark in only {len(passed)} of 9 segments (< 3): too timid."
            )
    summary["calibration"] = cal
    summary["wall_time_s"] = time.perf_counter() - t_start

    out = Path(args.out)
    with report.write_atomically(out) as tmp:
        cli.write_marker(tmp, "eval")
        report.write_json(summary, tmp / "summary.json")
        (tmp / "table.md").write_text(report.table_md(summary))
        report.runs_csv(runs, tmp / "runs.csv")
        (tmp / "records").mkdir()
        for r in duels:
            rec = {
                k: (np.asarray(v) if not k.startswith("status") else np.asarray(v, dtype=str))
                for k, v in r["record"].items()
            }
            np.savez_compressed(tmp / "records" / f"{_record_name(r['task'])}.npz", **rec)
        if not args.no_plots:
            _plots(tmp, args, track, segs, seg_ids, ctrls, duels, runs)
        summary["wall_time_s"] = time.perf_counter() - t_start
        report.write_json(summary, tmp / "summary.json")
    print((out / "table.md").read_text())
    print(f"wrote {out}/ in {summary['wall_time_s']:.0f} s")
    return 0


def _record_name(task: dict) -> str:
    """``seg7_benchmark`` for the nominal start, ``seg7_start2_benchmark`` for the others."""
    start = "" if task["start"] == 0 else f"start{task['start']}_"
    return f"seg{task['segment']}_{start}{task['controller']}"


def _plots(tmp, args, track, segs, seg_ids, ctrls, duels, runs):
    from eval import closed_loop, report
    from jaxrace import trackplot

    cars = closed_loop.WORKER_STATE.get("cars") or closed_loop.build_cars(
        track,
        closed_loop.solver_options(args.solve_limit_ms, timed_out_iterates=not args.no_timed_out_iterates),
    )
    trackplot.plot_track(
        track,
        [g for g in segs if g.id in seg_ids],
        out=tmp / "track_segments.png",
        title=f"{track.name}: evaluation segments",
    )
    for s in seg_ids:  # the nominal start's duel, as the paper's Fig. 7
        recs = {
            r["task"]["controller"]: r["record"]
            for r in duels
            if r["task"]["segment"] == s and r["task"]["start"] == 0
        }
        report.plot_duel(
            tmp / f"duel_seg{s}.png",
            s,
            recs,
            track,
            cars.vp_ego,
            cars.vp_opp,
            frames_s=_frames(args.duration),
        )
    hist, cpu = {}, {}
    for c in ctrls:
        rs = [r["record"] for r in duels if r["task"]["controller"] == c]
        hist[f"ego {c}"] = np.concatenate([r["solve_ms_ego"][1:] for r in rs])
        cpu[f"ego {c}"] = np.concatenate([r["cpu_ms_ego"][1:] for r in rs])
    hist["opponent"] = np.concatenate([r["record"]["solve_ms_opp"][1:] for r in duels])
    cpu["opponent"] = np.concatenate([r["record"]["cpu_ms_opp"][1:] for r in duels])
    report.plot_solve_hist(tmp / "solve_time_hist.png", hist, cpu, limit_ms=args.solve_limit_ms)
    report.plot_overtake_scatter(tmp / "overtake_times.png", runs, ctrls, args.duration)


def _frames(duration: float):
    return tuple(np.round(np.linspace(0.0, duration, 5), 1))


def _label(task: dict) -> str:
    if task["kind"] == "lap":
        return f"solo lap {task['car']}"
    return f"seg {task['segment']} start {task['start']} {task['controller']}"


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    sys.exit(main())

"""``python -m eval`` (``make eval``): the closed-loop MPC duel on Thunderhill West — seed Sec. IV, Table II.

For every (segment, controller) pair: both cars start at the segment (``eval.closed_loop.StartConfig``), the
ego runs the exact Spatial Envelope MPC with the controller's reference points, the opponent its own MPC, for
``--duration`` seconds. Then the calibration laps (each car alone, one lap) and the report
(``eval.report``) are written atomically to ``--out``.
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

EXIT_BAD_INPUT = 2


class BadInput(Exception):
    """Bad command-line input; the message says what was given and what is expected."""


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    """Command line of ``python -m eval``.

    Attributes:
      segments: segment ids to run, e.g. ``1-9`` or ``5,6,7`` or ``1-3,8``.
      controllers: comma-separated controllers (benchmark, proposed, hold_inside), or ``all``: every one
        that is available here (``proposed`` needs jaxrace.policy and a policy file).
      duration: simulated seconds per run [s].
      track: a shipped track name (tracks/<name>.csv with tracks/<name>_segments.csv).
      policy: the trained policy file of the ``proposed`` controller.
      out: output folder (replaced atomically).
      workers: independent runs in parallel processes.
      seed: recorded in summary.json; every run is deterministic up to the solvers' time limits.
      solve_limit_ms: the real-time bound of every MPC solve of both cars, in ms of process CPU time (the
        seed's 100 ms control interval). Keep the default for figures to compare with the seed's or the
        README's; on a machine k times slower than the one they came from, k x 100 poses the same closed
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
    policy: str = "policies/proposed.npz"
    out: str = "results/eval"
    workers: int = 1
    seed: int = 0
    solve_limit_ms: float = 100.0
    no_plots: bool = False
    no_laps: bool = False
    no_timed_out_iterates: bool = False


def parser() -> argparse.ArgumentParser:
    """The CLI, generated from :class:`EvalArgs` (help texts from its docstring)."""
    doc = EvalArgs.__doc__.split("Attributes:")[1]
    helps, name = {}, None
    for line in doc.splitlines():
        s = line.strip()
        if not s:
            continue
        if ":" in s and line.startswith("      ") and not line.startswith("        "):
            name, text = s.split(":", 1)
            helps[name] = text.strip()
        elif name:
            helps[name] += " " + s
    p = argparse.ArgumentParser(prog="python -m eval", description=__doc__.split("\n\n")[0])
    for f in dataclasses.fields(EvalArgs):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(flag, action="store_true", help=helps.get(f.name, ""))
        else:
            typ = {"int": int, "float": float}.get(str(f.type), str)
            p.add_argument(
                flag, type=typ, default=f.default, help=f"{helps.get(f.name, '')} (default: {f.default})"
            )
    return p


def parse_segments(text: str, available: list[int]) -> list[int]:
    """``"1-9"``, ``"5,6,7"``, ``"1-3,8"`` -> sorted unique ids, each checked against ``available``."""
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
                f"--segments {text!r}: cannot read {part!r}; expected ids like '1-9' or '5,6,7'"
            ) from None
    bad = sorted(set(ids) - set(available))
    if bad:
        raise BadInput(f"--segments {text!r}: unknown segment(s) {bad}; this track has segments {available}")
    return sorted(set(ids))


def resolve_controllers(text: str, policy: str, policy_given: bool) -> tuple[list[str], dict]:
    """Controllers to run and ``{name: why}`` of the unavailable ones; bad names or a requested but missing
    or corrupt policy raise :class:`BadInput`."""
    from eval import controllers

    if text.strip() == "all":
        names, explicit = list(controllers.CONTROLLERS), False
    else:
        names, explicit = [n.strip() for n in text.split(",") if n.strip()], True
        bad = [n for n in names if n not in controllers.CONTROLLERS]
        if bad or not names:
            raise BadInput(
                f"--controllers {text!r}: unknown {bad}; expected 'all' or some of {', '.join(controllers.CONTROLLERS)}"
            )
    run, unavailable = [], {}
    for n in names:
        why = controllers.check_available(n, policy)
        if why is None and n == "proposed":
            why = _check_policy_file(policy)
            if why is not None:
                raise BadInput(why)  # the file exists but is corrupt: always an error
        if why is not None and n == "proposed" and (explicit or policy_given):
            raise BadInput(why)
        if why is None:
            run.append(n)
        else:
            unavailable[n] = why
    if not run:
        raise BadInput(f"--controllers {text!r}: none of them can run here: {unavailable}")
    return run, unavailable


def _check_policy_file(path: str) -> str | None:
    from eval import controllers
    from jaxrace import mpc

    policy_mod, _ = controllers.load_policy_modules()
    try:
        policy_mod.load(path, mpc_cfg=mpc.ego_config())
    except Exception as e:
        return f"--policy {path!r}: cannot load the policy file: {type(e).__name__}: {e}"
    return None


# --------------------------------------------------------------------------------------------------------
# Worker processes
# --------------------------------------------------------------------------------------------------------

# --------------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = parser()
    ns = p.parse_args(argv)
    args = EvalArgs(**vars(ns))
    try:
        return _main(args, policy_given="--policy" in (argv if argv is not None else sys.argv[1:]))
    except BadInput as e:
        print(f"python -m eval: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _main(args: EvalArgs, policy_given: bool) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from tqdm import tqdm

    from eval import closed_loop, report
    from jaxrace import metrics, trackio

    t_start = time.perf_counter()
    # ---- validate every input before anything is computed or written ----
    if not args.duration > 0:
        raise BadInput(f"--duration {args.duration}: expected a positive number of seconds")
    if args.workers < 1:
        raise BadInput(f"--workers {args.workers}: expected >= 1")
    if not args.solve_limit_ms > 0:
        raise BadInput(f"--solve-limit-ms {args.solve_limit_ms}: expected a positive number of milliseconds")
    try:
        track = trackio.load(args.track)
        segs = trackio.load_segments(args.track)
    except (trackio.TrackFileError, FileNotFoundError, OSError) as e:
        raise BadInput(f"--track {args.track!r}: {e}") from None
    seg_ids = parse_segments(args.segments, [g.id for g in segs])
    ctrls, unavailable = resolve_controllers(args.controllers, args.policy, policy_given)
    for why in unavailable.values():
        print(f"note: {why}", file=sys.stderr)

    steps = int(round(args.duration / 0.1))
    tasks = [
        {"kind": "duel", "segment": s, "controller": c, "duration": args.duration, "policy": args.policy}
        for s in seg_ids
        for c in ctrls
    ]
    lap_steps_guess = int(float(track.length) / 25.0 / 0.1)
    if not args.no_laps:
        tasks += [{"kind": "lap", "car": car, "duration": args.duration} for car in ("ego", "opponent")]
    total = sum(steps if t["kind"] == "duel" else lap_steps_guess for t in tasks)

    results = []
    bar = tqdm(total=total, unit="step", desc="eval", dynamic_ncols=True, file=sys.stderr)
    if args.workers == 1:
        closed_loop.init_worker(args.track, args.solve_limit_ms, not args.no_timed_out_iterates)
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
            args.workers,
            mp_context=ctx,
            initializer=closed_loop.init_worker,
            initargs=(args.track, args.solve_limit_ms, not args.no_timed_out_iterates),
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
    duels.sort(key=lambda r: (r["task"]["segment"], ctrls.index(r["task"]["controller"])))
    runs = [
        {"segment": r["task"]["segment"], "controller": r["task"]["controller"], **r["result"]} for r in duels
    ]
    avg_segs, rule = report.average_segments(runs, seg_ids)
    mcfg = metrics.MetricConfig()
    summary = {
        "track": args.track,
        "duration_s": args.duration,
        "segments": seg_ids,
        "controllers": ctrls,
        "unavailable": unavailable,
        "runs": runs,
        "average": {c: report.average(runs, c, avg_segs) for c in ctrls},
        "average_segments": avg_segs,
        "average_rule": rule,
        "metric_config": dataclasses.asdict(mcfg),
        "start_config": dataclasses.asdict(closed_loop.StartConfig()),
        "seed": args.seed,
        "solve_limit_ms": args.solve_limit_ms,
        "timed_out_iterates": not args.no_timed_out_iterates,
    }
    cal = {"notes": []}
    laps = {r["task"]["car"]: r["result"] for r in results if r["task"]["kind"] == "lap"}
    if laps:
        cal["solo_lap_s"] = {car: laps[car]["lap_time_s"] for car in laps}
        cal["solo_lap_details"] = laps
        cal["opponent_faster_by_s"] = laps["ego"]["lap_time_s"] - laps["opponent"]["lap_time_s"]
        if not cal["opponent_faster_by_s"] > 0:
            cal["notes"].append("WARNING: the opponent is not faster than the ego on a solo lap.")
    bench = [r for r in runs if r["controller"] == "benchmark"]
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
        report.write_json(summary, tmp / "summary.json")
        (tmp / "table.md").write_text(report.table_md(summary))
        report.runs_csv(runs, tmp / "runs.csv")
        (tmp / "records").mkdir()
        for r in duels:
            rec = {
                k: (np.asarray(v) if not k.startswith("status") else np.asarray(v, dtype=str))
                for k, v in r["record"].items()
            }
            np.savez_compressed(
                tmp / "records" / f"seg{r['task']['segment']}_{r['task']['controller']}.npz", **rec
            )
        if not args.no_plots:
            from jaxrace import trackplot

            cars = closed_loop.WORKER_STATE.get("cars") or closed_loop.build_cars(
                track,
                closed_loop.solver_options(
                    args.solve_limit_ms, timed_out_iterates=not args.no_timed_out_iterates
                ),
            )
            trackplot.plot_track(
                track,
                [g for g in segs if g.id in seg_ids],
                out=tmp / "track_segments.png",
                title=f"{args.track}: evaluation segments",
            )
            for s in seg_ids:
                recs = {r["task"]["controller"]: r["record"] for r in duels if r["task"]["segment"] == s}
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
        summary["wall_time_s"] = time.perf_counter() - t_start
        report.write_json(summary, tmp / "summary.json")
    print((out / "table.md").read_text())
    print(f"wrote {out}/ in {summary['wall_time_s']:.0f} s")
    return 0


def _frames(duration: float):
    return tuple(np.round(np.linspace(0.0, duration, 5), 1))


def _label(task: dict) -> str:
    if task["kind"] == "lap":
        return f"solo lap {task['car']}"
    return f"seg {task['segment']} {task['controller']}"


if __name__ == "__main__":
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    sys.exit(main())

"""``python -m benchmarks [--quick | --smoke] [--out DIR] [--sections ...] [--<field> VALUE ...]`` — see
``--help`` and :mod:`benchmarks`.

Checks everything it can refuse before the work (:func:`benchmarks.config.check_inputs`: the flags, the
``--out`` folder by :func:`jaxrace.cli.check_out_dir`'s rules, the track and its segments, the policy file,
the compilation cache), each refusal one line ``python -m benchmarks: error: ...`` with exit status 2. Then
runs the sections in order (throughput, solve_time, fidelity, memory, reliability), rewriting
``OUT/summary.json`` and ``OUT/table.md`` atomically after each one, so a long run shows its progress and a
failed section leaves the others' figures: its block holds ``{"error": ...}``, ``summary.json``'s
``failed_sections`` maps its name to ``"ExceptionType: message"``, ``table.md`` names it at the top, and the
exit status is 1. Ctrl-C / SIGTERM stop the run at once (exit status 130 / 143;
:func:`jaxrace.cli.run_main`), the training child of the memory section with it, and the files hold the
sections finished before the stop.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import traceback

from jaxrace import cli

PROG = "python -m benchmarks"
EXIT_BAD_INPUT = cli.EXIT_USAGE


def run(cfg, state: dict | None = None) -> dict:
    """Run the benchmark of :class:`benchmarks.config.BenchConfig` ``cfg``; returns the summary (also
    written to ``cfg.out``, which is created and marked first). ``state`` (optional) receives what a stop
    needs to know: ``"saved"`` (the sections written so far) and ``"memory"`` (the training child)."""
    from benchmarks import config, machine, report
    from jaxrace import jitcache

    state = {} if state is None else state
    config.prepare_out(cfg.out)
    state["out"] = cfg.out

    jitcache.enable(cfg.compilation_cache)
    t_start = time.perf_counter()
    notes = []
    if cfg.standin:
        notes.append(
            "STAND-IN run: the JAX env, the JAX MPC and the training run use the cheap stand-ins of "
            "benchmarks.standin, and every solver gets a tiny budget; the figures measure nothing."
        )
    if cfg.solve_limit_ms != 100.0:
        notes.append(
            f"Every tuned IPOPT solve was bounded to {cfg.solve_limit_ms:g} ms of CPU time (--solve_limit_ms), "
            "not the paper's 100 ms: its solve times do not compare with the 100 ms targets."
        )
    if cfg.compilation_cache:
        notes.append(f"JAX compilation cache {cfg.compilation_cache}: compile times may be cache loads.")
    summary = {
        "machine": machine.describe(),
        "run": {
            "mode": cfg.mode,
            "config": dataclasses.asdict(cfg),
            "section_wall_s": {},
            "notes": notes,
        },
    }
    for name in report.SECTION_KEYS:
        summary[name] = None

    errors = []
    summary["failed_sections"] = {}

    def save():
        summary["run"]["wall_s"] = round(time.perf_counter() - t_start, 1)
        summary["run"]["load_average_end"] = machine.load_average()
        report.write(cfg.out, summary)
        state["saved"] = [n for n in summary["run"]["section_wall_s"] if n not in summary["failed_sections"]]

    def section(name, fn):
        if name not in cfg.sections:
            return
        print(f"== {name}", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            summary[name] = fn()
        except Exception as e:
            traceback.print_exc()
            errors.append(name)
            summary[name] = {"error": f"{type(e).__name__}: {e}"}
            summary["failed_sections"][name] = summary[name]["error"]
        summary["run"]["section_wall_s"][name] = round(time.perf_counter() - t0, 1)
        save()

    from benchmarks import memory

    # In stand-in (smoke) mode nothing is timed for real, so the training child overlaps the other sections.
    mem_handle = memory.start(cfg) if ("memory" in cfg.sections and cfg.standin) else None
    state["memory"] = mem_handle
    thunderhill = {}

    def th():
        if "th" not in thunderhill:
            from benchmarks import solve_time

            thunderhill["th"] = solve_time.Thunderhill(cfg)
        return thunderhill["th"]

    def throughput():
        from benchmarks import throughput as mod

        return mod.run(cfg)

    def solve_time():
        from benchmarks import solve_time as mod

        return mod.run(cfg, th())

    def fidelity():
        from benchmarks import fidelity as mod

        return mod.run(cfg, th())

    def reliability():
        from benchmarks import reliability as mod

        return mod.run(cfg, th())

    def mem():
        handle = mem_handle or memory.start(cfg)
        state["memory"] = handle
        return memory.finish(handle)

    section("throughput", throughput)
    section("solve_time", solve_time)
    section("fidelity", fidelity)
    section("memory", mem)
    section("reliability", reliability)
    # FATROP's status is a line of its own in table.md (benchmarks.report.table), not a note.
    spread = ((summary.get("fidelity") or {}).get("details") or {}).get("spread") or {}
    own = spread.get("jax_own_cost_vs_total_cost_rel_median")
    if isinstance(own, float) and own > 1e-3:
        notes.append(
            f"JAX MPC: its own cost differs from jaxrace.mpc.total_cost of its plan (median relative gap {own:.3g}): "
            "it does not optimise a term these problems carry (such as J_term with MPCParams.v_term), so the "
            "cost gap mixes model and solver; see fidelity.details.spread.cost_gap_pct_without_terminal_term."
        )
    notes.append("GPU figures come only from a machine with a GPU (docs/results.md lists any such run).")
    summary["run"]["errors"] = errors
    bad = [k for k in report.missing_or_bad(summary) if k.split(".")[0] in ("machine", *cfg.sections)]
    summary["run"]["missing_or_non_finite"] = bad
    save()
    return summary


def _body(argv, state: dict) -> int:
    from benchmarks import config

    try:
        cfg = config.parse_args(argv)
        config.check_inputs(cfg)
    except ValueError as e:
        raise cli.UsageError(str(e)) from None
    summary = run(cfg, state)
    out = os.path.join(cfg.out, "summary.json")
    print(open(os.path.join(cfg.out, "table.md")).read())
    print(f"wrote {out} and {os.path.join(cfg.out, 'table.md')} ({summary['run']['wall_s']} s)")
    if summary["failed_sections"] or summary["run"]["missing_or_non_finite"]:
        print(
            f"{PROG}: sections failed: {summary['failed_sections'] or 'none'}; missing or non-finite: "
            f"{summary['run']['missing_or_non_finite']}",
            file=sys.stderr,
        )
        return 1
    return 0


def interrupt_note(state: dict) -> str:
    """Stop the memory section's training child and say what the output folder holds."""
    handle = state.get("memory")
    if handle is not None:
        from benchmarks import memory

        memory.stop(handle)
    if "out" not in state:
        return "nothing was written"
    if "saved" not in state:  # the work ran in a child: what it saved is in the output folder
        state["saved"] = _saved_sections(state["out"])
    if not state.get("saved"):
        return f"{state['out']} holds no results yet (no section had finished)"
    done = ", ".join(state["saved"])
    return (
        f"{os.path.join(state['out'], 'summary.json')} and table.md hold the sections finished before the stop "
        f"({done})"
    )


def _saved_sections(out: str) -> list[str]:
    import json

    try:
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return []
    run = summary.get("run") or {}
    failed = summary.get("failed_sections") or {}
    return [n for n in run.get("section_wall_s") or {} if n not in failed]


def main(argv=None) -> int:
    """The command (``argv`` None: the work supervised in a child process, :func:`jaxrace.cli.run_main`) or a
    call from Python with ``argv`` (the work runs in this process)."""
    command = None if argv is not None else [sys.executable, "-m", "benchmarks", *sys.argv[1:]]
    state: dict = {}
    if command is not None:
        from benchmarks import config

        try:  # the supervising process reads what the child saved from the output folder
            state["out"] = config.parse_args(sys.argv[1:]).out
        except (cli.UsageError, SystemExit, ValueError):
            pass  # the child reports the error
    return cli.run_main(
        PROG, lambda: _body(argv, state), on_interrupt=lambda: interrupt_note(state), command=command
    )


if __name__ == "__main__":
    raise SystemExit(main())

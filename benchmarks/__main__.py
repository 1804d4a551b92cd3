"""``python -m benchmarks [--quick | --smoke] [--out DIR] [--sections ...] [--<field> VALUE ...]`` — see
``--help`` and :mod:`benchmarks`.

Runs the sections in order (throughput, solve_time, fidelity, memory), rewriting ``OUT/summary.json`` and
``OUT/table.md`` atomically after each one, so a long run shows its progress and a failed section leaves the
others' figures (its block then holds ``{"error": ...}`` and the exit status is 1).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
import traceback

EXIT_BAD_INPUT = 2


def run(cfg) -> dict:
    """Run the benchmark of :class:`benchmarks.config.BenchConfig` ``cfg``; returns the summary (also
    written to ``cfg.out``)."""
    from benchmarks import machine, report
    from train.run import enable_compilation_cache

    enable_compilation_cache(cfg.compilation_cache)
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
            "not the seed's 100 ms: its solve times do not compare with the 100 ms targets."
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

    def save():
        summary["run"]["wall_s"] = round(time.perf_counter() - t_start, 1)
        summary["run"]["load_average_end"] = machine.load_average()
        report.write(cfg.out, summary)

    errors = []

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
        summary["run"]["section_wall_s"][name] = round(time.perf_counter() - t0, 1)
        save()

    from benchmarks import memory

    # In stand-in (smoke) mode nothing is timed for real, so the training child overlaps the other sections.
    mem_handle = memory.start(cfg) if ("memory" in cfg.sections and cfg.standin) else None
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

    def mem():
        return memory.finish(mem_handle) if mem_handle is not None else memory.run(cfg)

    section("throughput", throughput)
    section("solve_time", solve_time)
    section("fidelity", fidelity)
    section("memory", mem)
    # FATROP's status is a line of its own in table.md (benchmarks.report.table), not a note.
    spread = ((summary.get("fidelity") or {}).get("details") or {}).get("spread") or {}
    own = spread.get("jax_own_cost_vs_total_cost_rel_median")
    if isinstance(own, float) and own > 1e-3:
        notes.append(
            f"JAX MPC: its own cost differs from jaxrace.mpc.total_cost of its plan (median relative gap {own:.3g}): "
            "it does not optimise a term these problems carry (such as J_term with MPCParams.v_term), so the "
            "cost gap mixes model and solver; see fidelity.details.spread.cost_gap_pct_without_terminal_term."
        )
    notes.append(
        "GPU (issue 5, item 5): measured only where a device machine is lent; see the README for such figures."
    )
    summary["run"]["errors"] = errors
    bad = [k for k in report.missing_or_bad(summary) if k.split(".")[0] in ("machine", *cfg.sections)]
    summary["run"]["missing_or_non_finite"] = bad
    save()
    return summary


def main(argv=None) -> int:
    from benchmarks import config

    try:
        cfg = config.parse_args(argv)
    except ValueError as e:
        print(f"python -m benchmarks: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    summary = run(cfg)
    out = os.path.join(cfg.out, "summary.json")
    print(open(os.path.join(cfg.out, "table.md")).read())
    print(f"wrote {out} and {os.path.join(cfg.out, 'table.md')} ({summary['run']['wall_s']} s)")
    if summary["run"]["errors"] or summary["run"]["missing_or_non_finite"]:
        print(
            f"python -m benchmarks: sections failed: {summary['run']['errors']}; missing or non-finite: "
            f"{summary['run']['missing_or_non_finite']}",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""summary.json and table.md: the required key layout, JSON sanitising, atomic writes, the table."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from jaxrace import trackio

# The required layout: every leaf a finite number (the FATROP block may instead be {"status": "..."} where
# FATROP does not reach the tuned optimum). Blocks may carry extra keys (``details``, ``status``, ...).
TIME_KEYS = ("mean_ms", "std_ms", "max_ms", "p99_ms", "mean_iters")
REQUIRED = {
    "machine": {"cpu": str, "cores": None, "python": str, "jax": str, "casadi": str, "device": str},
    "throughput": {
        "jax_env_steps_per_s": {"1": None, "64": None, "256": None, "1024": None},
        "compile_s": {"1": None, "64": None, "256": None, "1024": None},
        "casadi_loop_env_steps_per_s": None,
        "ratio_jax_best_over_casadi": None,
        "env": {
            n: dict.fromkeys(("steps_per_s", "flops_per_step", "gflops", "compile_s"))
            for n in ("1", "64", "256", "1024")
        },
        "roofline_gflops": None,
    },
    "solve_time": {
        "tuned": dict.fromkeys(TIME_KEYS),
        "naive": dict.fromkeys(TIME_KEYS),
        "fatrop": dict.fromkeys(TIME_KEYS),
        "ratio_naive_over_tuned": None,
    },
    "fidelity": {
        "first_input_abs_diff": {"steer_rate": None, "jerk": None},
        "pred_rms_m": None,
        "cost_gap_pct": None,
        "lap_time_diff_pct": None,
        "max_path_dev_m": None,
    },
    "memory": {"train_peak_rss_mb": None},
    "reliability": {
        "fault_injection": {"off_track_steps_max": None, "uncounted_failures": None},
        "soak": dict.fromkeys(
            ("steps", "envs", "episodes", "nonfinite_values", "fault_episodes", "steps_per_s")
        ),
    },
}
SECTION_KEYS = ("throughput", "solve_time", "fidelity", "memory", "reliability")


def _is_finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def missing_or_bad(summary: dict, spec: dict = REQUIRED, prefix: str = "") -> list[str]:
    """Dotted names of the required keys that are absent or not finite numbers (``str`` in the spec: a
    non-empty string; a FATROP block with a ``status`` string instead of its timing keys is acceptable)."""
    bad = []
    for key, sub in spec.items():
        name = f"{prefix}{key}"
        if not isinstance(summary, dict) or key not in summary:
            bad.append(name)
            continue
        v = summary[key]
        if name == "solve_time.fatrop" and isinstance(v, dict) and isinstance(v.get("status"), str):
            if not all(k in v for k in TIME_KEYS):
                continue
        if isinstance(sub, dict):
            bad += missing_or_bad(v, sub, name + ".")
        elif sub is str:
            if not isinstance(v, str) or not v:
                bad.append(name)
        elif not _is_finite_number(v):
            bad.append(name)
    return bad


def sanitize(obj):
    """A JSON-safe copy: NumPy scalars/arrays to Python, non-finite floats to None, tuples to lists."""
    if isinstance(obj, dict):
        return {str(k): sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [sanitize(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return sanitize(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


# One atomic text writer for the project (temp file in the same folder, then os.replace).
atomic_write = trackio.atomic_write_text


def _get(d, dotted):
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def _fmt(v, digits=3) -> str:
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, (int, float)):
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        return f"{v:.{digits}g}"
    return str(v)


# (label, dotted key, unit, target text, check) — the project's targets, informational.
ROWS = [
    ("JAX env steps/s, 1 env", "throughput.jax_env_steps_per_s.1", "1/s", "", None),
    ("JAX env steps/s, 64 envs", "throughput.jax_env_steps_per_s.64", "1/s", "", None),
    ("JAX env steps/s, 256 envs", "throughput.jax_env_steps_per_s.256", "1/s", "", None),
    ("JAX env steps/s, 1024 envs", "throughput.jax_env_steps_per_s.1024", "1/s", "", None),
    (
        "JAX env step, 64 envs: counted FLOPs per env step",
        "throughput.env.64.flops_per_step",
        "FLOP",
        "",
        None,
    ),
    ("JAX env step, 64 envs: achieved rate", "throughput.env.64.gflops", "GFLOP/s", "", None),
    ("machine: batched 60 x 60 float32 matmul (roofline)", "throughput.roofline_gflops", "GFLOP/s", "", None),
    ("CasADi/IPOPT loop steps/s", "throughput.casadi_loop_env_steps_per_s", "1/s", "", None),
    ("ratio JAX best / CasADi", "throughput.ratio_jax_best_over_casadi", "x", ">= 100", lambda v: v >= 100),
    (
        "2M env steps at the best JAX rate (no SGD)",
        "throughput.details.env_only_minutes_for_2M_steps",
        "min",
        "training <= 60",
        lambda v: v <= 60,
    ),
    ("tuned MPC mean", "solve_time.tuned.mean_ms", "ms", "<= 20", lambda v: v <= 20),
    ("tuned MPC p99", "solve_time.tuned.p99_ms", "ms", "<= 60", lambda v: v <= 60),
    ("tuned MPC max", "solve_time.tuned.max_ms", "ms", "", None),
    ("tuned MPC mean iterations", "solve_time.tuned.mean_iters", "", "", None),
    ("tuned MPC fallbacks", "solve_time.tuned.fallback_fraction", "fraction", "<= 0.01", lambda v: v <= 0.01),
    ("tuned MPC timed-out iterates applied", "solve_time.tuned.partial_fraction", "fraction", "", None),
    (
        "replay, Gauss-Newton penalty Hessian: mean CPU",
        "solve_time.hessian.gauss-newton.cpu_ms",
        "ms",
        "",
        None,
    ),
    ("replay, exact Hessian: mean CPU", "solve_time.hessian.exact.cpu_ms", "ms", "", None),
    (
        "replay, Gauss-Newton / exact CPU (paired median)",
        "solve_time.hessian.paired_median_cpu_ratio_gauss_newton_over_exact",
        "x",
        "",
        None,
    ),
    (
        "replay, Gauss-Newton: function evaluations",
        "solve_time.hessian.gauss-newton.functions_ms",
        "ms",
        "",
        None,
    ),
    ("replay, Gauss-Newton: IPOPT and MUMPS", "solve_time.hessian.gauss-newton.ipopt_ms", "ms", "", None),
    (
        "replay, regularised iterations per solve, Gauss-Newton",
        "solve_time.hessian.gauss-newton.regularised_iters",
        "",
        "",
        None,
    ),
    (
        "replay, regularised iterations per solve, exact",
        "solve_time.hessian.exact.regularised_iters",
        "",
        "",
        None,
    ),
    (
        "replay, Gauss-Newton at the converged optimum",
        "solve_time.hessian.gauss-newton.same_optimum_as_reference_fraction",
        "fraction",
        ">= 0.95",
        lambda v: v >= 0.95,
    ),
    (
        "replay, exact Hessian at the converged optimum",
        "solve_time.hessian.exact.same_optimum_as_reference_fraction",
        "fraction",
        "",
        None,
    ),
    ("naive Opti mean", "solve_time.naive.mean_ms", "ms", "", None),
    ("FATROP mean", "solve_time.fatrop.mean_ms", "ms", "", None),
    ("ratio naive / tuned (medians)", "solve_time.ratio_naive_over_tuned", "x", ">= 3", lambda v: v >= 3),
    ("first-input abs diff, steering rate", "fidelity.first_input_abs_diff.steer_rate", "rad/s", "", None),
    ("first-input abs diff, jerk", "fidelity.first_input_abs_diff.jerk", "m/s^3", "", None),
    ("predicted path RMS diff", "fidelity.pred_rms_m", "m", "", None),
    ("cost gap JAX vs IPOPT", "fidelity.cost_gap_pct", "%", "", None),
    ("cost gap, median", "fidelity.details.spread.cost_gap_pct_median", "%", "", None),
    (
        "cost gap without J_term, mean",
        "fidelity.details.spread.cost_gap_pct_without_terminal_term.mean",
        "%",
        "",
        None,
    ),
    ("solo lap time diff", "fidelity.lap_time_diff_pct", "%", "abs <= 2", lambda v: abs(v) <= 2),
    ("max path deviation", "fidelity.max_path_dev_m", "m", "<= 1.0", lambda v: v <= 1.0),
    (
        "solo runs from evenly spaced starts: distance JAX / IPOPT",
        "fidelity.details.solo_runs.distance_ratio_jax_over_ipopt",
        "x",
        "",
        None,
    ),
    (
        "... IPOPT runs lost (rear slip ratio > 1.5)",
        "fidelity.details.solo_runs.ipopt.lost",
        "runs",
        "",
        None,
    ),
    ("... JAX MPC runs lost", "fidelity.details.solo_runs.jax.lost", "runs", "", None),
    (
        "... JAX MPC steps with no accepted iteration (warm start kept)",
        "fidelity.details.solo_runs.jax.stalled_steps_pct",
        "%",
        "",
        None,
    ),
    ("... JAX MPC QP residual, median", "fidelity.details.solo_runs.jax.qp_residual.median", "", "", None),
    (
        "... JAX MPC QP residual, 95th percentile",
        "fidelity.details.solo_runs.jax.qp_residual.p95",
        "",
        "",
        None,
    ),
    (
        "J_ref on, two worlds (eval's starts, zero): mean overtake time IPOPT",
        "fidelity.details.jref_on.controllers.zero.mean_overtake_time_s.ipopt",
        "s",
        "",
        None,
    ),
    ("... JAX", "fidelity.details.jref_on.controllers.zero.mean_overtake_time_s.jax", "s", "", None),
    (
        "... mean abs overtake time difference",
        "fidelity.details.jref_on.controllers.zero.mean_abs_overtake_time_diff_s",
        "s",
        "",
        None,
    ),
    (
        "... mean ego path difference",
        "fidelity.details.jref_on.controllers.zero.mean_ego_path_diff_m",
        "m",
        "",
        None,
    ),
    (
        "... runs with contact, JAX",
        "fidelity.details.jref_on.controllers.zero.runs_with_contact.jax",
        "runs",
        "",
        None,
    ),
    (
        "... runs with contact, IPOPT",
        "fidelity.details.jref_on.controllers.zero.runs_with_contact.ipopt",
        "runs",
        "",
        None,
    ),
    (
        "Reference followed (plan at the first reference node / offset asked), left, IPOPT",
        "fidelity.details.jref_on.response.actions.left.follow_first_node_median.ipopt",
        "",
        "",
        None,
    ),
    ("... JAX", "fidelity.details.jref_on.response.actions.left.follow_first_node_median.jax", "", "", None),
    (
        "... brake, IPOPT",
        "fidelity.details.jref_on.response.actions.brake.follow_first_node_median.ipopt",
        "",
        "",
        None,
    ),
    ("... JAX", "fidelity.details.jref_on.response.actions.brake.follow_first_node_median.jax", "", "", None),
    (
        "... J_ref off (benchmark): mean abs overtake time difference",
        "fidelity.details.jref_on.controllers.benchmark.mean_abs_overtake_time_diff_s",
        "s",
        "",
        None,
    ),
    (
        "... J_ref off: mean ego path difference",
        "fidelity.details.jref_on.controllers.benchmark.mean_ego_path_diff_m",
        "m",
        "",
        None,
    ),
    (
        "JAX-world duels (eval's starts): benchmark overtaken",
        "fidelity.details.jax_duels.benchmark.overtaken",
        "duels",
        "",
        None,
    ),
    ("... benchmark collision", "fidelity.details.jax_duels.benchmark.collision", "duels", "", None),
    (
        "... of them, the opponent into the ego's tail",
        "fidelity.details.jax_duels.benchmark.contact_kinds.opponent_into_ego_tail",
        "duels",
        "",
        None,
    ),
    (
        "... ego braking in those",
        "fidelity.details.jax_duels.benchmark.contacts_ego_braking",
        "duels",
        "",
        None,
    ),
    ("... benchmark ego off track", "fidelity.details.jax_duels.benchmark.off_track", "duels", "", None),
    ("... proposed overtaken", "fidelity.details.jax_duels.proposed.overtaken", "duels", "", None),
    ("... proposed collision", "fidelity.details.jax_duels.proposed.collision", "duels", "", None),
    (
        "... of them, the opponent into the ego's tail",
        "fidelity.details.jax_duels.proposed.contact_kinds.opponent_into_ego_tail",
        "duels",
        "",
        None,
    ),
    (
        "... ego braking in those",
        "fidelity.details.jax_duels.proposed.contacts_ego_braking",
        "duels",
        "",
        None,
    ),
    ("... proposed ego off track", "fidelity.details.jax_duels.proposed.off_track", "duels", "", None),
    ("... proposed survived the episode", "fidelity.details.jax_duels.proposed.survived", "duels", "", None),
    ("training peak RSS", "memory.train_peak_rss_mb", "MB", "<= 8192", lambda v: v <= 8192),
]


def unfinished_laps(summary: dict) -> list[str]:
    """The controllers (``"ipopt"``, ``"jax"``) of the fidelity section whose solo lap did not finish (no lap
    time within ``lap_max_time_s``: the car spun or stopped)."""
    times = _get(summary, "fidelity.details.lap_time_s")
    if not isinstance(times, dict):
        return []
    return [name for name in ("ipopt", "jax") if name in times and not _is_finite_number(times[name])]


def _one_line(text, limit: int = 300) -> str:
    text = " ".join(str(text).split()).replace("|", "/")
    return text if len(text) <= limit else text[: limit - 1] + "…"


def table(summary: dict) -> str:
    """table.md: the sections that failed (at the top, with their errors), the figures, their targets and
    the machine."""
    m = summary.get("machine", {})
    run = summary.get("run", {})
    lines = ["# Benchmarks (`python -m benchmarks`)", ""]
    failed = summary.get("failed_sections") or {}
    if failed:
        lines += [
            f"**FAILED SECTIONS ({len(failed)}): their figures are missing below.** "
            + "; ".join(f"`{name}`: {_one_line(why)}" for name, why in failed.items()),
            "",
        ]
    lines += [
        f"Mode **{run.get('mode')}**, {run.get('wall_s')} s wall; {m.get('cpu')}, {m.get('cores')} cores "
        f"({m.get('cores_usable')} usable), {m.get('device')}, Python {m.get('python')}, "
        + ", ".join(f"{k} {v}" for k, v in (m.get("versions") or {}).items() if v)
        + f"; load average {m.get('load_average_start')} at the start, {run.get('load_average_end')} at the end; "
        f"{m.get('date_utc')}.",
    ]
    sections = run.get("section_wall_s") or {}
    if sections:
        lines += ["", "Sections (wall): " + ", ".join(f"{k} {_fmt(v)} s" for k, v in sections.items()) + "."]
    lines += [
        "",
        "Ratios are measured side by side in this one run; absolute times depend on the machine and its load.",
        "",
        "| figure | value | unit | target | met |",
        "| --- | ---: | --- | --- | --- |",
    ]
    unfinished = unfinished_laps(summary)
    for label, key, unit, target, check in ROWS:
        v = _get(summary, key)
        met = ""
        if check is not None and _is_finite_number(v):
            met = "yes" if check(v) else "no"
        if key == "fidelity.lap_time_diff_pct" and unfinished:
            met = f"no: the {' and the '.join(unfinished)} lap did not finish"
        lines.append(f"| {label} | {_fmt(v)} | {unit} | {target} | {met} |")
    fatrop = _get(summary, "solve_time.fatrop.status")
    if fatrop:
        unverified = _get(summary, "solve_time.fatrop.unverified") or {}
        if _is_finite_number(unverified.get("mean_ms")):
            fatrop += (
                f"; its times, not reported as FATROP's: {_fmt(unverified['mean_ms'])} ms mean, "
                f"{_fmt(unverified.get('ratio_over_tuned'))}x the tuned replays' median"
            )
        lines += ["", f"FATROP: {fatrop}."]
    world = _get(summary, "fidelity.details.jax_duel_world")
    if world:
        which = {
            "policy": "the JAX MPC the policy file records (the world it was trained in)",
            "training": "the current training default JAX MPC (`EnvConfig().ego_solver`, `opp_solver`)",
        }.get(world, world)
        lines += ["", f"JAX-world duels: both cars on {which} (`--jax_duel_world {world}`)."]
    lines += step_parts_block(summary.get("throughput"))
    lines += reliability_block(summary.get("reliability"))
    notes = run.get("notes") or []
    if notes:
        lines += ["", "Notes:", ""] + [f"* {n}" for n in notes]
    return "\n".join(lines) + "\n"


def _envs(n: str) -> str:
    return f"{n} env" if n == "1" else f"{n} envs"


def step_parts_block(throughput) -> list[str]:
    """Where a JAX env step goes, part by part, at each measured batch size (``throughput.env``)."""
    env = (throughput or {}).get("env") or {}
    sizes = [n for n, r in env.items() if isinstance(r, dict) and r.get("parts")]
    if not sizes:
        return []
    labels = list(env[sizes[0]]["parts"])
    lines = [
        "",
        "Where a JAX env step goes: counted MFLOP per env step, ms per env step from XLA's per-operation "
        "profile, and their GFLOP/s, per part (`jaxrace.env.STEP_PARTS`), at each batch size:",
        "",
        "| part | " + " | ".join(f"{_envs(n)}: MFLOP / ms / GFLOP/s" for n in sizes) + " |",
        "| --- |" + " ---: |" * len(sizes),
    ]
    for label in labels:
        cells = []
        for n in sizes:
            p = env[n]["parts"].get(label) or {}
            f, ms, g = p.get("flops_per_step"), p.get("ms_per_step"), p.get("gflops")
            cells.append(f"{_fmt(f / 1e6 if _is_finite_number(f) else None)} / {_fmt(ms)} / {_fmt(g)}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    totals = []
    for n in sizes:
        r, prof = env[n], env[n].get("profile") or {}
        f = r.get("flops_per_step")
        totals.append(
            f"{_fmt(f / 1e6 if _is_finite_number(f) else None)} / {_fmt(prof.get('op_ms_per_step'))} / "
            f"{_fmt(r.get('gflops'))}"
        )
    lines.append("| **step** (ms: the profiled operations) | " + " | ".join(totals) + " |")
    xla = {n: env[n].get("xla_flops_per_step") for n in sizes}
    lines += [
        "",
        "XLA's own cost analysis, which counts a loop's body once, gives "
        + ", ".join(
            f"{_fmt(v / 1e6 if _is_finite_number(v) else None)} MFLOP at {_envs(n)}" for n, v in xla.items()
        )
        + " per env step; the reset bank's refill is counted as if it ran on every step.",
    ]
    return lines


def _yes_no(ok) -> str:
    return "" if ok is None else ("yes" if ok else "no")


def reliability_block(block) -> list[str]:
    """table.md's lines of the reliability section (none without its figures): one row per fault rate, then
    the soak, each with its targets."""
    if not isinstance(block, dict) or "error" in block:
        return []
    lines = ["", "## Reliability"]
    faults = block.get("fault_injection") or {}
    rates = faults.get("rates") or {}
    if rates:
        where = _get(faults, "details.closed_loop") or "the exact closed loop"
        lines += [
            "",
            f"Fault injection: {where}; at each rate a seeded share of both cars' real-time IPOPT solves is "
            "reported as failed, and the car falls back to its shifted previous plan. Target at every rate: "
            "the ego on track (0 off-track steps) and every injected failure counted as a fallback.",
            "",
            "The opponent solves up to three problems a step while it attacks (its follow chain and two passing "
            "candidates) and applies the best that succeeded, so a failed candidate is applied only when no "
            "other succeeded: *applied* counts the steps whose applied solve was a failed one.",
            "",
            "| failed solves | steps | solves failed ego / opp | applied ego / opp | fallbacks ego / opp "
            "| off-track steps ego / opp | collision steps | min gap [m] | overtaken | every failure counted "
            "| ego on track |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- |",
        ]
        for pct, r in rates.items():
            pair = lambda a, b, r=r: f"{_fmt(r.get(a))} / {_fmt(r.get(b))}"  # noqa: E731
            lines.append(
                f"| {pct} % | {_fmt(r.get('steps'))} | {pair('injected_solves_ego', 'injected_solves_opp')} "
                f"| {pair('injected_ego', 'injected_opp')} "
                f"| {pair('fallbacks_ego', 'fallbacks_opp')} | {pair('off_track_steps', 'opp_off_track_steps')} "
                f"| {_fmt(r.get('collision_steps'))} | {_fmt(r.get('min_gap_m'))} | {_yes_no(r.get('overtaken'))} "
                f"| {_yes_no(r.get('every_failure_counted'))} | {_yes_no(r.get('on_track'))} |"
            )
    soak = block.get("soak") or {}
    if soak:
        ends = _get(soak, "details.episode_ends") or {}
        lines += [
            "",
            f"Soak of the training env: {_fmt(soak.get('steps'))} env steps at {_fmt(soak.get('envs'))} lanes, "
            "uniform random actions, a fresh generated track at every reset; "
            f"{_fmt(soak.get('episodes'))} episodes ("
            + ", ".join(f"{k.replace('_', ' ')} {_fmt(v)}" for k, v in ends.items())
            + f"), {_fmt(soak.get('steps_per_s'))} env steps/s.",
            "",
            "| figure | value | target | met |",
            "| --- | ---: | --- | --- |",
        ]
        for label, key in (
            ("non-finite values leaving the env (observations, rewards, done, metrics)", "nonfinite_values"),
            ("episodes ended by a fault (a non-finite state)", "fault_episodes"),
        ):
            v = soak.get(key)
            lines.append(f"| {label} | {_fmt(v)} | 0 | {_yes_no(v == 0 if _is_finite_number(v) else None)} |")
        d = soak.get("details") or {}
        lines += [
            "",
            "Handled and counted by the step (no target): non-finite MPC solves ego "
            f"{_fmt(d.get('mpc_fail_ego_steps'))} / opponent {_fmt(d.get('mpc_fail_opp_steps'))} steps, broken "
            f"QPs (a finite solve whose QP factorisation failed; its step not taken) ego "
            f"{_fmt(d.get('mpc_qp_breakdown_ego_steps'))} / opponent {_fmt(d.get('mpc_qp_breakdown_opp_steps'))} "
            f"steps, stale resets {_fmt(d.get('stale_resets'))}.",
        ]
        by_leaf = _get(soak, "details.nonfinite_by_leaf") or {}
        if by_leaf:
            lines += [
                "",
                "Non-finite values by leaf: " + ", ".join(f"`{k}` {_fmt(v)}" for k, v in by_leaf.items()),
            ]
    return lines


def write(out_dir, summary: dict) -> tuple[Path, Path]:
    """Write ``summary.json`` and ``table.md`` into ``out_dir`` atomically; returns their paths."""
    out = Path(out_dir)
    clean = sanitize(summary)
    js, md = out / "summary.json", out / "table.md"
    atomic_write(js, json.dumps(clean, indent=1, allow_nan=False) + "\n")
    atomic_write(md, table(clean))
    return js, md

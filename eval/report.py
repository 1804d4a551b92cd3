"""The evaluation report: ``summary.json``, ``table.md`` (the paper's Table II), ``runs.csv``, per-run records
and the figures (the paper's Fig. 5: track with numbered segments, Fig. 6: solve-time histogram, Fig. 7: duel
frames; and the overtake time of every start).

Everything is written into a folder the caller then moves into place atomically (:func:`write_atomically`).

``summary.json`` (schema :data:`SCHEMA_VERSION`; the one place it is documented):

* ``track``, ``segment_source`` (the segment file's path, or ``"rule"``: :mod:`jaxrace.segments`),
  ``duration_s``, ``segments`` (ids run), ``starts`` (per segment), ``controllers``, ``unavailable``
  (``{name: why}``), ``seed``, ``solve_limit_ms``, ``timed_out_iterates``, ``workers``, ``wall_time_s``.
* ``runs``: one record per (segment, start, controller): ``segment``, ``start`` (0 = nominal),
  ``controller``, ``start_perturbation`` (:func:`eval.starts.describe`) and the metrics of
  :func:`jaxrace.metrics.duel_summary` (``overtake_time_s``, ``overtaken``, ``opponent_distance_m``,
  ``front_tire_utilization_pct``, ``collisions``, ``off_track_steps``, ``fallbacks``, ``min_gap_m``,
  ``solve_ms`` {mean, std, max, p99}, ...) plus the solver counts of :func:`eval.closed_loop.run_task`.
* ``average``: ``{controller: mean of each metric}`` over ``average_segments`` / ``average_rule``
  (:func:`average_runs`: the runs in which the benchmark is overtaken).
* ``per_segment``: ``{controller: {segment: {metric: {mean, std, n}}}}`` over the starts
  (:func:`eval.stats.per_segment`).
* ``ratio_vs_benchmark``: ``{controller: {"overtaken_segments" | "paper_segments_5_9" | "all_runs": {mean,
  ci95: [lo, hi], segments, num_runs, ot_mean_s: {controller, benchmark}, censored: {controller, benchmark}}}}``
  for every controller other than ``benchmark`` (:func:`eval.stats.ratios_vs_benchmark`).
* ``metric_config``, ``start_config`` (the nominal start), ``start_perturbation`` (its ranges),
  ``calibration`` (solo laps, the nominal starts' overtaken segments, warnings).
"""

from __future__ import annotations

import collections
import contextlib
import csv
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

METRIC_KEYS = (
    "overtake_time_s",
    "opponent_distance_m",
    "front_tire_utilization_pct",
    "solve_ms",
    "collisions",
    "off_track_steps",
    "fallbacks",
    "min_gap_m",
)
#: The metrics summarised per segment over the starts (``per_segment``).
STAT_KEYS = METRIC_KEYS + ("overtaken", "fallbacks_opponent", "partial", "partial_opponent")
SCHEMA_VERSION = 2
CTRL_LABEL = {
    "benchmark": "Bench.",
    "proposed": "Prop.",
    "zero": "Zero",
    "hold_inside": "Inside",
    "gate0": "Gate 0",
}
EGO_COLOR, OPP_COLOR = "tab:blue", "tab:red"


# --------------------------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------------------------


def _mean(values):
    values = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(values)) if values else float("nan")


def average(runs: list[dict], controller: str, segments) -> dict:
    """Mean of every metric of ``controller`` over its runs in ``segments`` (``solve_ms`` entry by entry).

    ``segments`` holds segment ids (every start of those segments) or ``(segment, start)`` pairs (exactly
    those runs), as :func:`average_segments` returns them.
    """
    keys = set(segments)
    rows = [
        r
        for r in runs
        if r["controller"] == controller
        and (r["segment"] in keys or (r["segment"], r.get("start", 0)) in keys)
    ]
    out = {"num_runs": len(rows)}
    extra = (
        "collisions_ego_fault",
        "solve_ms_opponent",
        "cpu_ms",
        "cpu_ms_opponent",
        "mean_iters",
        "mean_iters_opponent",
    )
    for k in METRIC_KEYS + extra + ("fallbacks_opponent", "partial", "partial_opponent", "overtaken"):
        if not rows or k not in rows[0]:
            continue
        if isinstance(rows[0][k], dict):
            out[k] = {q: _mean([r[k][q] for r in rows]) for q in rows[0][k]}
        else:
            out[k] = _mean([float(r[k]) for r in rows])
    for k in ("fallback_status", "fallback_status_opponent"):
        if rows and k in rows[0]:
            out[f"{k}_total"] = status_totals(rows, k)
    return out


def status_totals(rows: list[dict], key: str) -> dict[str, int]:
    """``{status: count}`` of ``key`` (a run's ``fallback_status`` or ``fallback_status_opponent``) summed
    over ``rows``, most frequent first."""
    total = collections.Counter()
    for r in rows:
        total.update(r.get(key, {}))
    return dict(total.most_common())


def average_segments(runs: list[dict], all_segments: list[int]) -> tuple[list[int], str]:
    """The segments the average is taken over: those in which the benchmark is overtaken (the paper's
    Sec. IV-B) in at least one start; all evaluated segments if the benchmark was not run or is never
    overtaken (the rule says which)."""
    bench = [r for r in runs if r["controller"] == "benchmark"]
    if not bench:
        return list(all_segments), "all evaluated segments (the benchmark was not run)"
    passed = sorted({r["segment"] for r in bench if r["overtaken"]})
    if not passed:
        return list(all_segments), "all evaluated segments (the benchmark is never overtaken)"
    return passed, "segments in which the benchmark is overtaken"


def average_runs(runs: list[dict], all_segments: list[int]) -> tuple[list, list[int], str]:
    """What the Avg rows average over, as ``(keys, segments, rule)``: the ``(segment, start)`` runs in which
    the benchmark is overtaken (with one start per segment: :func:`average_segments`' segments), or every
    run of the evaluated segments when the benchmark was not run or never passed."""
    segs, rule = average_segments(runs, all_segments)
    bench = [r for r in runs if r["controller"] == "benchmark"]
    if bench and any(r["overtaken"] for r in bench):
        keys = sorted((r["segment"], r.get("start", 0)) for r in bench if r["overtaken"])
        return keys, segs, "runs (segment, start) in which the benchmark is overtaken"
    return list(segs), segs, rule


def table_md(summary: dict) -> str:
    """Seed Table II: Seg., Ctrl., OT (s), Dist (m), Tire (%), Solve (ms), then the Avg rows; and a second
    table with the safety and real-time counts."""
    runs = summary["runs"]
    ctrls = summary["controllers"]
    limit = summary.get("solve_limit_ms", 100.0)
    limit_note = "" if limit == 100.0 else " (not the paper's 100 ms: --solve-limit-ms)"
    lines = [
        f"# Closed-loop duel on {summary['track']} ({summary['duration_s']:g} s per run)",
        "",
        "| Seg. | Ctrl. | OT (s)↑ | Dist (m)↓ | Tire (%)↑ | Solve (ms)↓ |",
        "| --- | --- | ---: | ---: | ---: | ---: |",
    ]

    def row(seg, c, r, ot_std=None):
        ot = f"{r['overtake_time_s']:.1f}" + (f" ± {ot_std:.1f}" if ot_std is not None else "")
        return (
            f"| {seg} | {CTRL_LABEL.get(c, c)} | {ot} | {r['opponent_distance_m']:.1f} | "
            f"{r['front_tire_utilization_pct']:.1f} | {r['solve_ms']['mean']:.1f} |"
        )

    starts = summary.get("starts", 1)
    for seg in summary["segments"]:
        for c in ctrls:
            rows = [r for r in runs if r["segment"] == seg and r["controller"] == c]
            if len(rows) == 1:
                lines.append(row(seg, c, rows[0]))
            elif rows:
                std = summary["per_segment"][c][str(seg)]["overtake_time_s"]["std"]
                lines.append(row(seg, c, average(runs, c, [seg]), ot_std=std))
    for c in ctrls:
        a = summary["average"].get(c)
        if a and a.get("num_runs"):
            lines.append(row("Avg", c, a))
    if starts > 1:
        lines += [
            "",
            f"{starts} starts per segment (start 0 nominal, the others drawn by `eval.starts` with seed "
            f"{summary.get('seed', 0)}; every controller from the same starts): each segment row is the mean "
            "over its starts, OT with its standard deviation.",
        ]
    if summary.get("workers", 1) > 1:
        lines += [
            "",
            f"**{summary['workers']} worker processes**: the solves contended, so these figures do not "
            "compare with one-worker runs (`python -m eval --help`, --workers).",
        ]
    ratios = summary.get("ratio_vs_benchmark") or {}
    if ratios:
        lines += [
            "",
            "| Ctrl. | over | OT ratio vs Bench. [95 % CI] | runs | OT mean (s) ctrl / Bench. | never passed ctrl / Bench. |",
            "| --- | --- | ---: | ---: | ---: | ---: |",
        ]
        for c, sets in ratios.items():
            for key, label in (
                ("overtaken_segments", "Bench. overtaken"),
                ("paper_segments_5_9", "segments 5–9"),
                ("all_runs", "all runs"),
            ):
                q = sets[key]
                if not q["num_runs"]:
                    lines.append(f"| {CTRL_LABEL.get(c, c)} | {label} | — | 0 | — | — |")
                    continue
                lines.append(
                    f"| {CTRL_LABEL.get(c, c)} | {label} | {q['mean']:.2f}x [{q['ci95'][0]:.2f}, {q['ci95'][1]:.2f}] | "
                    f"{q['num_runs']} | {q['ot_mean_s']['controller']:.1f} / {q['ot_mean_s']['benchmark']:.1f} | "
                    f"{q['censored']['controller']} / {q['censored']['benchmark']} |"
                )
        lines += [
            "",
            "OT ratio: mean overtake time of the controller over that of the benchmark on the same (segment, start) "
            "runs; the interval is a 95 % percentile bootstrap over those paired runs. A run in which the "
            f"opponent never passed enters at the window ({summary['duration_s']:g} s), a lower bound "
            "(`eval.stats`).",
        ]
    lines += [
        "",
        f"Avg: mean over segments {summary['average_segments']} ({summary['average_rule']}).",
        "OT: overtake time (opponent ahead by Δs_pass = "
        f"{summary['metric_config']['ds_pass']:g} m for T_hold = {summary['metric_config']['t_hold']:g} s; "
        f"{summary['duration_s']:g} s if never). Dist: opponent's distance in the window. Tire: mean front-tyre "
        "friction utilisation of the ego. Solve: mean ego MPC solve time per step (wall clock; the step-0 "
        f"initialisation solve, made before the clock starts, is excluded). Each solve is bounded to {limit:g} ms "
        f"of CPU time{limit_note}; on a loaded machine "
        "wall time exceeds CPU time, both are listed below. The opponent's time per step is the sum of its "
        "solves: up to three within its attack range (follow, and one passing candidate per side).",
        "",
        "| Seg. | Start | Ctrl. | overtaken | collisions (ego to blame) | off-track steps | fallbacks ego/opp | timed-out iterates "
        "ego/opp | min gap (m) | ego solve ms mean/std/max/p99 (CPU mean) | ego iters | opp solve ms mean/max "
        "(CPU mean) |",
        "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in runs:
        s, so = r["solve_ms"], r["solve_ms_opponent"]
        cpu = r.get("cpu_ms", {}).get("mean", float("nan"))
        cpu_o = r.get("cpu_ms_opponent", {}).get("mean", float("nan"))
        lines.append(
            f"| {r['segment']} | {r.get('start', 0)} | {CTRL_LABEL.get(r['controller'], r['controller'])} | "
            f"{'yes' if r['overtaken'] else 'no'} | {r['collisions']} ({r.get('collisions_ego_fault', '—')}) | "
            f"{r['off_track_steps']} | "
            f"{r['fallbacks']}/{r['fallbacks_opponent']} | {r.get('partial', 0)}/{r.get('partial_opponent', 0)} | "
            f"{r['min_gap_m']:.2f} | "
            f"{s['mean']:.1f}/{s['std']:.1f}/{s['max']:.1f}/{s['p99']:.1f} ({cpu:.1f}) | "
            f"{r.get('mean_iters', float('nan')):.1f} | {so['mean']:.1f}/{so['max']:.1f} ({cpu_o:.1f}) |"
        )
    if any("fallback_status" in r for r in runs):
        lines += [
            "",
            "Timed-out iterates: steps whose solve ran out of its budget and whose last IPOPT iterate, nearly "
            "feasible, was applied instead of the shifted previous plan (not counted as fallbacks; "
            "`SolverOptions.iterate_max_violation`).",
            "",
        ]
        for c in ctrls:
            rows = [r for r in runs if r["controller"] == c]
            if rows and "partial" in rows[0]:
                steps = sum(r.get("steps", 0) for r in rows)
                ego = _count_share(sum(r["partial"] for r in rows), steps)
                opp = _count_share(sum(r.get("partial_opponent", 0) for r in rows), steps)
                guided = ""
                if any(r.get("guided_failed", 0) for r in rows):
                    n_g = _count_share(sum(r.get("guided_failed", 0) for r in rows), steps)
                    guided = f"; guided solves failed (the benchmark solution applied) {n_g}"
                lines.append(
                    f"- {CTRL_LABEL.get(c, c)}: timed-out iterates applied, ego {ego}, opponent {opp}{guided}."
                )
        lines += ["", "Why the solves fell back, over all runs (the status of each fallback step):", ""]
    for c in ctrls:
        rows = [r for r in runs if r["controller"] == c]
        for key, car in (("fallback_status", "ego"), ("fallback_status_opponent", "opponent")):
            if rows and key in rows[0]:
                counts = status_totals(rows, key)
                steps = sum(r.get("steps", 0) for r in rows)
                text = ", ".join(f"{st} {_count_share(n, steps)}" for st, n in counts.items()) or "none"
                lines.append(f"- {CTRL_LABEL.get(c, c)}, {car}: {text}.")
    cal = summary.get("calibration", {})
    lines += ["", "## Calibration", ""]
    laps = cal.get("solo_lap_s")
    if laps:
        lines.append(
            f"- Solo lap of {summary['track']} with each car's MPC: ego {laps['ego']:.2f} s, opponent "
            f"{laps['opponent']:.2f} s (opponent faster by {cal['opponent_faster_by_s']:.2f} s)."
        )
    else:
        lines.append("- Solo laps: not run (--no-laps).")
    if "benchmark_overtaken_segments" in cal:
        lines.append(
            f"- Benchmark overtaken in segments {cal['benchmark_overtaken_segments']} "
            f"({len(cal['benchmark_overtaken_segments'])} of {len(summary['segments'])}; the paper: 5 of 9)."
        )
    for note in cal.get("notes", []):
        lines.append(f"- {note}")
    for name, why in summary.get("unavailable", {}).items():
        lines.append(f"- `{name}`: {why}")
    return "\n".join(lines) + "\n"


def _count_share(n: int, steps: int) -> str:
    return f"{n} ({100.0 * n / steps:.1f} % of {steps} steps)" if steps else str(n)


def runs_csv(runs: list[dict], path: Path):
    """One row per run, nested solve-time stats flattened (``solve_ms_mean``, ...)."""
    flat = []
    for r in runs:
        row = {}
        for k, v in r.items():
            if isinstance(v, dict):
                for q, x in v.items():
                    row[f"{k}_{q}"] = x
            else:
                row[k] = v
        flat.append(row)
    keys = list(dict.fromkeys(k for row in flat for k in row))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(flat)


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(obj, path: Path):
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, default=_json_default, allow_nan=True)
        f.write("\n")


# --------------------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def _edges(track):
    t = track.to_numpy()
    nx, ny = -np.sin(t.psi), np.cos(t.psi)
    return (t.x + t.w_left * nx, t.y + t.w_left * ny), (t.x - t.w_right * nx, t.y - t.w_right * ny)


def _car(ax, x, vp, color, alpha=1.0):
    from matplotlib.patches import Polygon

    c, s = math.cos(x[2]), math.sin(x[2])
    hl, hw = 0.5 * vp.length, 0.5 * vp.width
    pts = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
    xy = [(x[0] + a * c - b * s, x[1] + a * s + b * c) for a, b in pts]
    ax.add_patch(Polygon(xy, closed=True, fc=color, ec="k", lw=0.5, alpha=alpha, zorder=5))


def plot_duel(
    path: Path,
    segment: int,
    records: dict,
    track,
    vp_ego,
    vp_opp,
    frames_s=(0.0, 5.0, 10.0, 15.0, 20.0),
    span_m=140.0,
):
    """Seed Fig. 7: one row per controller, one column per time frame. Each panel shows the last 5 s of both
    cars' paths (ego blue, opponent red), both bodies at the frame time, their current plans (dashed) and the
    ego's reference points (green x), in a window of at least ``span_m`` around the two cars."""
    plt = _plt()
    ctrls = list(records)
    (xl, yl), (xr, yr) = _edges(track)
    nf = len(frames_s)
    fig, axes = plt.subplots(len(ctrls), nf, figsize=(3.3 * nf, 3.5 * len(ctrls)), squeeze=False)
    for i, c in enumerate(ctrls):
        rec = records[c]
        t = rec["t"]
        for j, tf in enumerate(frames_s):
            ax = axes[i, j]
            k = int(np.clip(np.searchsorted(t, tf - 1e-9), 0, len(t) - 1))
            k0 = max(0, k - 50)
            cars = np.stack([rec["x_ego"][k, :2], rec["x_opp"][k, :2]])
            mid = 0.5 * (cars.min(0) + cars.max(0))
            half = 0.5 * max(span_m, float(np.max(np.ptp(cars, axis=0))) + 30.0)
            ax.plot(xl, yl, color="0.4", lw=0.8)
            ax.plot(xr, yr, color="0.4", lw=0.8)
            ax.plot(rec["x_ego"][k0 : k + 1, 0], rec["x_ego"][k0 : k + 1, 1], color=EGO_COLOR, lw=1.5)
            ax.plot(rec["x_opp"][k0 : k + 1, 0], rec["x_opp"][k0 : k + 1, 1], color=OPP_COLOR, lw=1.5)
            kp = min(k, len(rec["plan_ego"]) - 1)
            ax.plot(rec["plan_ego"][kp, :, 0], rec["plan_ego"][kp, :, 1], color=EGO_COLOR, lw=0.7, ls="--")
            ax.plot(rec["plan_opp"][kp, :, 0], rec["plan_opp"][kp, :, 1], color=OPP_COLOR, lw=0.7, ls="--")
            if np.all(np.isfinite(rec["ref_xy"][kp])):
                ax.plot(
                    rec["ref_xy"][kp, :, 0], rec["ref_xy"][kp, :, 1], "x", color="tab:green", ms=6, mew=1.5
                )
            _car(ax, rec["x_ego"][k], vp_ego, EGO_COLOR)
            _car(ax, rec["x_opp"][k], vp_opp, OPP_COLOR)
            ax.set_xlim(mid[0] - half, mid[0] + half)
            ax.set_ylim(mid[1] - half, mid[1] + half)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            gap = rec["s_ego"][k] - rec["s_opp"][k]
            ax.set_title(f"{CTRL_LABEL.get(c, c)}  t = {t[k]:.1f} s  Δs = {gap:+.1f} m", fontsize=9)
    fig.suptitle(
        f"Segment {segment}: ego (blue), opponent (red); dashed: plans; x: reference points", fontsize=10
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_solve_hist(path: Path, solve_ms: dict, cpu_ms: dict | None = None, limit_ms: float = 100.0):
    """Seed Fig. 6: probability distribution of the per-step solve times, one curve per controller/car;
    wall-clock time on the left and, if given, the solver process's CPU time (what the limit bounds) on the
    right."""
    plt = _plt()
    panels = [("wall-clock", solve_ms)] + ([("CPU", cpu_ms)] if cpu_ms else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.0), squeeze=False)
    for ax, (clock, data) in zip(axes[0], panels):
        allv = np.concatenate([np.asarray(v) for v in data.values() if len(v)]) if data else np.zeros(1)
        top = max(float(np.percentile(allv, 99.5)) * 1.05, limit_ms * 1.2)
        bins = np.linspace(0.0, top, 60)
        for name, v in data.items():
            v = np.asarray(v)
            if v.size:
                ax.hist(
                    np.minimum(v, top),
                    bins=bins,
                    density=True,
                    histtype="step",
                    lw=1.5,
                    label=f"{name} (mean {v.mean():.1f} ms)",
                )
        ax.axvline(limit_ms, color="k", ls="--", lw=1.0, label=f"{limit_ms:g} ms bound per solve")
        ax.set_xlabel(f"{clock} solve time per step [ms] (last bin: everything beyond)")
        ax.set_ylabel("probability density [1/ms]")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_overtake_scatter(path: Path, runs: list[dict], controllers: list[str], window_s: float):
    """Per-segment overtake time of each controller: a dot per start, a bar at the mean; runs in which the
    opponent never passed sit on the window's dashed line (censored)."""
    plt = _plt()
    segs = sorted({r["segment"] for r in runs})
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(segs) + 2.0), 4.0))
    width = 0.8 / max(len(controllers), 1)
    for j, c in enumerate(controllers):
        color = f"C{j}"
        for i, g in enumerate(segs):
            rows = sorted(
                (r for r in runs if r["controller"] == c and r["segment"] == g),
                key=lambda r: r.get("start", 0),
            )
            if not rows:
                continue
            x0 = i + (j - 0.5 * (len(controllers) - 1)) * width
            ot = np.array([r["overtake_time_s"] for r in rows])
            jitter = np.linspace(-0.25, 0.25, len(rows)) * width if len(rows) > 1 else np.zeros(1)
            passed = np.array([bool(r["overtaken"]) for r in rows])
            ax.scatter(x0 + jitter[passed], ot[passed], s=18, color=color, zorder=3)
            ax.scatter(x0 + jitter[~passed], ot[~passed], s=22, facecolors="none", edgecolors=color, zorder=3)
            ax.hlines(ot.mean(), x0 - 0.4 * width, x0 + 0.4 * width, color=color, lw=2.0, zorder=4)
        ax.plot([], [], "o", color=color, label=f"{CTRL_LABEL.get(c, c)} (dot: a start; bar: mean)")
    ax.axhline(window_s, color="k", ls="--", lw=0.8, label=f"window {window_s:g} s (hollow: never passed)")
    ax.set_xticks(range(len(segs)), [str(g) for g in segs])
    ax.set_xlabel("segment")
    ax.set_ylabel("overtake time [s]")
    ax.set_ylim(0.0, window_s * 1.08)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------------
# Atomic output
# --------------------------------------------------------------------------------------------------------


#: Temporary folders being written now (removed by a command's interrupt handler).
PENDING: set = set()


@contextlib.contextmanager
def write_atomically(out: Path):
    """Yield a fresh temporary folder next to ``out``; on success it replaces ``out`` (``os.replace`` of the
    folder, the old one removed), on any exception it is deleted and ``out`` is left untouched.

    The caller checks first that ``out`` may be replaced (:func:`jaxrace.cli.check_out_dir`): this function
    replaces whatever folder is there."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-{os.getpid()}-", dir=out.parent))
    PENDING.add(tmp)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        PENDING.discard(tmp)
        raise
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(tmp, out)
    PENDING.discard(tmp)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def discard_pending():
    """Remove the temporary folders of writes in progress (they are this process's own)."""
    for tmp in list(PENDING):
        shutil.rmtree(tmp, ignore_errors=True)
        PENDING.discard(tmp)

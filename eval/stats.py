"""Paired statistics of ``python -m eval`` over several starts per segment (:mod:`eval.starts`).

Every controller runs from the same starts, so a run of controller ``c`` and the benchmark's run from the same
``(segment, start)`` form a pair. The figure of merit is the paper's: the ratio of mean overtake times,

    ratio(c) = mean_P OT_c / mean_P OT_benchmark,

over a set ``P`` of pairs, with a 95 % percentile-bootstrap interval from resampling the pairs with
replacement (:func:`paired_ratio`). Three sets are reported:

* ``overtaken_segments``: the pairs in which the benchmark is overtaken (the paper's rule: its average is over
  the segments where the plain MPC is passed; with one start per segment this is exactly today's rule).
* ``paper_segments_5_9``: every pair of segments 5..9 (the segments the paper's Table II evaluates).
* ``all_runs``: every pair. Unlike the first set it does not select on an outcome: where duels diverge from
  small differences, the runs one controller lost are the runs chance went against it, and a ratio over the
  benchmark's losses favours the other controller (measured in the training world: 1.26x for a policy that
  scores 0.97x over all episodes). With the benchmark overtaken in every run the two sets are the same.

**Censoring.** A run in which the opponent never passes within the window reports the window (20 s) as its
overtake time: a lower bound of the time it would have taken. Such runs enter the means at that value (as in
the paper), which biases a ratio towards 1 when the better controller is censored more often; the number of
censored runs of each side is reported beside every ratio (``censored``).
"""

from __future__ import annotations

import math

import numpy as np

BOOTSTRAP_SAMPLES = 10_000
PAPER_SEGMENTS = (5, 6, 7, 8, 9)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a share ``k / n`` (95 % for ``z = 1.96``)."""
    if n <= 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def _finite(v) -> list[float]:
    out = []
    for x in v:
        if x is None:
            continue
        x = float(x)
        if math.isfinite(x):
            out.append(x)
    return out


def describe(values) -> dict:
    """``{"mean", "std", "n"}`` of the finite values (std with ``ddof = 1``; 0 for one value, NaN for none)."""
    v = np.asarray(_finite(values), np.float64)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size)}


def bootstrap_ratio_ci(
    num: np.ndarray, den: np.ndarray, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``sum(num) / sum(den)`` over paired observations.

    Args:
      num, den: (P,) paired values (``den > 0``).
      samples: bootstrap resamples of the P pairs (with replacement).
      seed: of the resampling (the interval is deterministic for a seed).
      level: coverage of the interval.
    Returns:
      ``(lo, hi)``; for a single pair both equal the ratio.
    """
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    if num.shape != den.shape or num.ndim != 1 or num.size == 0:
        raise ValueError(f"paired samples of equal length >= 1 expected, got {num.shape} and {den.shape}")
    if num.size == 1:
        r = float(num[0] / den[0])
        return r, r
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, num.size, size=(samples, num.size))
    ratios = num[idx].sum(axis=1) / den[idx].sum(axis=1)
    a = 0.5 * (1.0 - level)
    lo, hi = np.quantile(ratios, [a, 1.0 - a])
    return float(lo), float(hi)


def pairs(runs: list[dict], controller: str, base: str = "benchmark") -> list[tuple[dict, dict]]:
    """``(run of controller, run of base)`` for every ``(segment, start)`` both ran, in segment/start order."""
    by_key = {(r["segment"], r.get("start", 0)): r for r in runs if r["controller"] == base}
    out = []
    for r in runs:
        if r["controller"] == controller:
            b = by_key.get((r["segment"], r.get("start", 0)))
            if b is not None:
                out.append((r, b))
    return sorted(out, key=lambda p: (p[0]["segment"], p[0].get("start", 0)))


def paired_ratio(selected: list[tuple[dict, dict]], seed: int = 0) -> dict:
    """The ratio of mean overtake times over ``selected`` pairs with its bootstrap interval (module docstring).

    Returns:
      ``{"mean", "ci95": [lo, hi], "segments", "num_runs", "ot_mean_s": {"controller", "benchmark"},
      "censored": {"controller", "benchmark"}}``; ``mean`` and ``ci95`` are NaN for an empty selection.
    """
    segs = sorted({a["segment"] for a, _ in selected})
    if not selected:
        nan = float("nan")
        return {
            "mean": nan,
            "ci95": [nan, nan],
            "segments": [],
            "num_runs": 0,
            "ot_mean_s": {"controller": nan, "benchmark": nan},
            "censored": {"controller": 0, "benchmark": 0},
        }
    num = np.array([a["overtake_time_s"] for a, _ in selected], np.float64)
    den = np.array([b["overtake_time_s"] for _, b in selected], np.float64)
    lo, hi = bootstrap_ratio_ci(num, den, seed=seed)
    return {
        "mean": float(num.sum() / den.sum()),
        "ci95": [lo, hi],
        "segments": segs,
        "num_runs": len(selected),
        "ot_mean_s": {"controller": float(num.mean()), "benchmark": float(den.mean())},
        "censored": {
            "controller": int(sum(not a["overtaken"] for a, _ in selected)),
            "benchmark": int(sum(not b["overtaken"] for _, b in selected)),
        },
    }


def ratios_vs_benchmark(runs: list[dict], controllers: list[str], seed: int = 0) -> dict:
    """``{controller: {"overtaken_segments" | "paper_segments_5_9" | "all_runs": paired_ratio}}`` for every
    controller other than ``benchmark`` (empty when the benchmark did not run)."""
    if "benchmark" not in controllers:
        return {}
    out = {}
    for c in controllers:
        if c == "benchmark":
            continue
        ps = pairs(runs, c)
        out[c] = {
            "overtaken_segments": paired_ratio([p for p in ps if p[1]["overtaken"]], seed),
            "paper_segments_5_9": paired_ratio([p for p in ps if p[0]["segment"] in PAPER_SEGMENTS], seed),
            "all_runs": paired_ratio(ps, seed),
        }
    return out


def per_segment(runs: list[dict], controllers: list[str], keys) -> dict:
    """``{controller: {str(segment): {metric: describe(...)}}}`` over the starts of each segment, for the
    scalar metrics ``keys`` (``solve_ms`` and other nested stats by their ``mean``)."""
    out = {}
    for c in controllers:
        segs = sorted({r["segment"] for r in runs if r["controller"] == c})
        out[c] = {}
        for g in segs:
            rows = [r for r in runs if r["controller"] == c and r["segment"] == g]
            out[c][str(g)] = {
                k: describe([r[k]["mean"] if isinstance(r[k], dict) else r[k] for r in rows])
                for k in keys
                if k in rows[0]
            }
    return out

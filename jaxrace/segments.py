"""Evaluation segments of a closed circuit, picked from its curvature profile by one deterministic rule.

A segment is a start for a 20 s duel ahead of one of the circuit's major corners (the paper evaluates nine
on Thunderhill West). The rule, applied to the centre line's curvature ``kappa(s)`` (:func:`find_segments`):

1. Smooth kappa with a periodic Gaussian (sigma ``kappa_sigma_m``).
2. A corner is a maximal run of samples where the smoothed ``|kappa| > 1 / corner_radius_max_m`` with one
   sign; its turning angle is ``|integral kappa ds|`` over the run, its entry the run's first sample, its
   apex the sample of largest smoothed ``|kappa|``, its radius ``1 / max |kappa|`` (unsmoothed).
3. Corners are taken greedily by decreasing turning angle, skipping any whose apex is within
   ``min_separation_m`` of an apex already taken, until ``count`` are chosen (or, with ``strict=False``,
   until none is left: a short or simple circuit may have fewer).
4. Each segment starts ``lead_m`` before its corner's entry; segments are numbered 1.. in increasing start
   ``s`` (driving order from the start/finish line).

``tracks/thunderhill_west_segments.csv`` was made by this rule with the defaults of :class:`SegmentRule`, and
:func:`jaxrace.trackio.segments_for` applies it at load time to any circuit without a segment file.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage

from jaxrace import trackio


@dataclasses.dataclass(frozen=True)
class SegmentRule:
    """The deterministic rule that picks the evaluation segments from the curvature profile."""

    count: int = dataclasses.field(default=9, metadata={"help": "number of segments (the paper has 9)"})
    kappa_sigma_m: float = dataclasses.field(
        default=10.0,
        metadata={"help": "sigma of the Gaussian that smooths kappa(s) for corner detection [m]"},
    )
    corner_radius_max_m: float = dataclasses.field(
        default=200.0, metadata={"help": "a corner is where the smoothed radius is below this [m]"}
    )
    min_separation_m: float = dataclasses.field(
        default=150.0, metadata={"help": "least arc length between the apexes of two chosen corners [m]"}
    )
    lead_m: float = dataclasses.field(
        default=150.0, metadata={"help": "a segment starts this far before its corner's entry [m]"}
    )


def find_corners(track, rule: SegmentRule = SegmentRule()) -> list[dict]:
    """All corners of a closed track by the rule in the module docstring, in the order of their entries.

    Returns:
      dicts with ``entry_s, exit_s, apex_s`` [m], ``turn_rad`` (signed, + left), ``radius_m``.
    Raises:
      ValueError: the circuit has no straight anywhere (corners cannot be delimited).
    """
    t = track.to_numpy()
    n, ds = t.n, t.ds
    kappa_s = ndimage.gaussian_filter1d(t.kappa, rule.kappa_sigma_m / ds, mode="wrap")
    sign = np.where(kappa_s > 1.0 / rule.corner_radius_max_m, 1, 0)
    sign = np.where(kappa_s < -1.0 / rule.corner_radius_max_m, -1, sign)
    if np.all(sign != 0):
        raise ValueError(f"{t.name}: no straight anywhere; cannot delimit corners")
    # Walk the loop from a straight so no run is split at s = 0.
    i0 = int(np.argmax(sign == 0))
    order = (np.arange(n) + i0) % n
    runs, i = [], 0
    while i < n:
        if sign[order[i]] == 0:
            i += 1
            continue
        j = i
        while j < n and sign[order[j]] == sign[order[i]]:
            j += 1
        runs.append(order[i:j])
        i = j
    corners = []
    for idx in runs:
        apex = idx[np.argmax(np.abs(kappa_s[idx]))]
        corners.append(
            {
                "entry_s": float(idx[0] * ds),
                "exit_s": float(((idx[-1] + 1) % n) * ds),
                "apex_s": float(apex * ds),
                "turn_rad": float(np.sum(t.kappa[idx]) * ds),
                "radius_m": float(1.0 / np.max(np.abs(t.kappa[idx]))),
            }
        )
    return sorted(corners, key=lambda c: c["entry_s"])


def _arc_gap(a: float, b: float, length: float) -> float:
    """Shortest signed arc length from ``b`` to ``a`` on a loop of ``length`` [m]."""
    return (a - b + 0.5 * length) % length - 0.5 * length


def find_segments(track, rule: SegmentRule = SegmentRule(), strict: bool = True) -> list[trackio.Segment]:
    """The evaluation segments of a closed track (rule: module docstring), numbered from 1 in increasing
    start s.

    Args:
      track: a closed :class:`jaxrace.track.Track`.
      rule: the rule's settings.
      strict: require exactly ``rule.count`` segments; ``False`` takes up to ``rule.count`` (at least one).
    Raises:
      ValueError: too few corners satisfy the rule (naming the track and the counts).
    """
    length = float(track.length)
    chosen = []
    for c in sorted(find_corners(track, rule), key=lambda c: -abs(c["turn_rad"])):
        gaps = [abs(_arc_gap(c["apex_s"], o["apex_s"], length)) for o in chosen]
        if all(g >= rule.min_separation_m for g in gaps):
            chosen.append(c)
        if len(chosen) == rule.count:
            break
    if (strict and len(chosen) < rule.count) or not chosen:
        raise ValueError(
            f"{track.name}: only {len(chosen)} corners satisfy the segment rule, {rule.count if strict else 1}"
            " wanted"
        )
    starts = [(c["entry_s"] - rule.lead_m) % length for c in chosen]
    segments = []
    for k, (start, c) in enumerate(sorted(zip(starts, chosen, strict=True), key=lambda p: p[0]), start=1):
        side = "left" if c["turn_rad"] > 0 else "right"
        desc = f"{side} R={c['radius_m']:.0f}m {math.degrees(abs(c['turn_rad'])):.0f}deg"
        segments.append(trackio.Segment(k, start, c["entry_s"], c["apex_s"], desc))
    return segments


def file_comment(name: str, rule: SegmentRule, made_by: str) -> str:
    """The comment block on top of a segment file: what made it and with which rule."""
    return (
        f"Evaluation segments of {name} (made by {made_by}; rule in jaxrace/segments.py).\n"
        f"{rule}\n"
        "start_s: where both cars start [m]; entry_s: corner entry [m]; corner_s: apex (peak |kappa|) [m]."
    )

"""Several starts per segment: the nominal start and seeded perturbations of it, the same for every controller.

``python -m eval --starts K`` runs each segment from K starts. Start 0 is the nominal
:class:`eval.closed_loop.StartConfig` exactly (the paper-comparable start of a plain ``make eval``). Starts
``1 .. K-1`` perturb it, each quantity drawn independently and uniformly from the ranges of
:class:`StartPerturbation`:

=========================  ===============================  ==============================================
quantity                   nominal                          perturbed start
=========================  ===============================  ==============================================
gap (ego ahead by)         15 m                             15 m + U(-5, +5) m, i.e. 10 .. 20 m
ego lateral offset         0 m (centre line)                U(-1.5, +1.5) m (+ left), clipped on the track
opponent lateral offset    0 m                              U(-1.5, +1.5) m, clipped on the track
ego speed                  the nominal start speed v0       v0 + U(-2, +2) m/s, capped by the bend's speed
opponent speed             v0                               v0 + U(-2, +2) m/s, capped by the bend's speed
=========================  ===============================  ==============================================

(v0 = ``min(25 m/s, sqrt(8 m/s^2 / max |kappa|))``; the cap and the clipping are
:func:`eval.closed_loop.start_states`'.) Start ``k`` of segment ``g`` under seed ``seed`` depends on
``(seed, g, k)`` alone: a run with ``--starts 5`` repeats the three starts of ``--starts 3`` and adds two,
and every controller sees the same starts (a paired design).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eval import closed_loop


@dataclasses.dataclass(frozen=True)
class StartPerturbation:
    """Half-ranges of the uniform perturbations of the nominal start (module docstring).

    Attributes:
      gap_m: of the gap by which the ego leads [m].
      ego_offset_m: of the ego's lateral offset [m].
      opp_offset_m: of the opponent's lateral offset [m].
      ego_speed_mps: of the ego's start speed [m/s].
      opp_speed_mps: of the opponent's start speed [m/s].
    """

    gap_m: float = 5.0
    ego_offset_m: float = 1.5
    opp_offset_m: float = 1.5
    ego_speed_mps: float = 2.0
    opp_speed_mps: float = 2.0


def draw(
    seed: int,
    segment: int,
    index: int,
    nominal: closed_loop.StartConfig | None = None,
    ranges: StartPerturbation | None = None,
) -> closed_loop.StartConfig:
    """Start ``index`` (0 = ``nominal`` itself; default :class:`eval.closed_loop.StartConfig`) of segment
    ``segment`` under ``seed``, with the half-ranges ``ranges`` (default :class:`StartPerturbation`)."""
    nominal = nominal or closed_loop.StartConfig()
    ranges = ranges or StartPerturbation()
    if index < 0:
        raise ValueError(f"start index {index}: expected >= 0")
    if index == 0:
        return nominal
    rng = np.random.default_rng([int(seed), int(segment), int(index)])
    u = rng.uniform(-1.0, 1.0, size=5)
    return dataclasses.replace(
        nominal,
        gap_m=nominal.gap_m + ranges.gap_m * float(u[0]),
        ego_offset_m=nominal.ego_offset_m + ranges.ego_offset_m * float(u[1]),
        opp_offset_m=nominal.opp_offset_m + ranges.opp_offset_m * float(u[2]),
        ego_speed_delta=nominal.ego_speed_delta + ranges.ego_speed_mps * float(u[3]),
        opp_speed_delta=nominal.opp_speed_delta + ranges.opp_speed_mps * float(u[4]),
    )


def describe(start: closed_loop.StartConfig) -> dict:
    """The fields of a start that :func:`draw` varies (for the per-run records)."""
    return {
        "gap_m": start.gap_m,
        "ego_offset_m": start.ego_offset_m,
        "opp_offset_m": start.opp_offset_m,
        "ego_speed_delta": start.ego_speed_delta,
        "opp_speed_delta": start.opp_speed_delta,
    }

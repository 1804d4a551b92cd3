"""Scores of a duel — one definition for training (rewards, episode metrics) and evaluation (Table II).

All functions are array-generic (JAX or NumPy inputs) unless they say otherwise.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxrace import backend, vehicle


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the duel metrics.

    Attributes:
      ds_pass: the opponent counts as ahead once its arc-length progress exceeds the ego's by this much [m];
        one body length (4.77 m): its rear has cleared the ego's nose, a completed pass.
      t_hold: ... and it must stay ahead for at least this long [s] (seed Sec. III-A), so a momentary
        nose-in that the defender repels is not an overtake.
      collision_inflation: both bodies are enlarged by this much on every side for the contact test [m].
    """

    ds_pass: float = 4.77
    t_hold: float = 1.0
    collision_inflation: float = 0.05


def overtake_time(rel_progress, dt: float, cfg: MetricConfig = MetricConfig(), window: float | None = None):
    """Overtake time [s] (NumPy): the first time at which the opponent's Frenet progress exceeds the ego's by
    ``ds_pass`` and keeps doing so for at least ``t_hold``; the window length if that never happens.

    Args:
      rel_progress: (T,) opponent progress minus ego progress [m] at t = 0, dt, 2 dt, ... (unwrapped arc
        length, so it is continuous across the start/finish line).
      dt: sample spacing [s].
      window: horizon to report when no overtake occurs [s]; default ``T * dt``.
    """
    rel = np.asarray(rel_progress, np.float64)
    window = rel.shape[0] * dt if window is None else window
    ahead = rel > cfg.ds_pass
    hold = max(int(round(cfg.t_hold / dt)), 1)
    run = 0
    for t, a in enumerate(ahead):
        run = run + 1 if a else 0
        if run >= hold:
            return float((t - hold + 1) * dt)
    return float(window)


def body_overlap(x_a, x_b, vp_a: vehicle.VehicleParams, vp_b: vehicle.VehicleParams, inflation: float = 0.05):
    """Whether the two cars' body rectangles overlap (separating-axis test on the 4 edge normals).

    ``x_a``, ``x_b``: states (..., 8) (JAX or NumPy). Returns a boolean array of the batch shape.
    """
    xp = backend.of(x_a, x_b)
    dx, dy = x_b[..., 0] - x_a[..., 0], x_b[..., 1] - x_a[..., 1]
    half = [
        (0.5 * vp_a.length + inflation, 0.5 * vp_a.width + inflation),
        (0.5 * vp_b.length + inflation, 0.5 * vp_b.width + inflation),
    ]
    psi = [x_a[..., 2], x_b[..., 2]]
    separated = None
    for psi_axis in psi:
        for axis_angle in (psi_axis, psi_axis + 0.5 * np.pi):
            ux, uy = xp.cos(axis_angle), xp.sin(axis_angle)
            dist = xp.abs(dx * ux + dy * uy)
            reach = 0.0
            for (hl, hw), p in zip(half, psi):
                c = xp.abs(xp.cos(p - axis_angle))
                s = xp.abs(xp.sin(p - axis_angle))
                reach = reach + hl * c + hw * s
            sep = dist > reach
            separated = sep if separated is None else (separated | sep)
    return ~separated


def gap(x_a, x_b):
    """Centre-to-centre distance [m]."""
    xp = backend.of(x_a, x_b)
    return xp.sqrt((x_a[..., 0] - x_b[..., 0]) ** 2 + (x_a[..., 1] - x_b[..., 1]) ** 2)


def front_tire_utilization(x, vp: vehicle.VehicleParams):
    """Front-axle friction utilisation ``sqrt(Fx^2 + Fy^2) / (mu_f Fz_f)`` [-] (Table II's "Tire")."""
    return vehicle.friction_utilization(x, vp)[0]


def off_track(d, w_left, w_right):
    """True where the car's centre is beyond a track edge: more than half the car is off the track."""
    return (d > w_left) | (-d > w_right)


def solve_time_stats(ms) -> dict:
    """``{"mean", "std", "max", "p99"}`` of solve times [ms] (NumPy); NaN for an empty sequence."""
    ms = np.asarray(ms, np.float64)
    if ms.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "max": float("nan"), "p99": float("nan")}
    return {
        "mean": float(ms.mean()),
        "std": float(ms.std()),
        "max": float(ms.max()),
        "p99": float(np.percentile(ms, 99)),
    }

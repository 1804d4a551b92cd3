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
      t_hold: ... and it must stay ahead for at least this long [s] (the paper's Sec. III-A), so a momentary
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


def closing_speeds(x_a, x_b):
    """Each car's share of the speed at which the two centres approach [m/s]: ``(c_a, c_b)``, ``c_a`` the
    component of car a's velocity toward car b and ``c_b`` car b's toward car a (negative when moving away).

    ``x_a``, ``x_b``: states (..., 8), body-frame velocities ``vx, vy`` rotated by ``psi`` into the world
    frame. The rate at which the gap closes is ``c_a + c_b``."""
    xp = backend.of(x_a, x_b)
    dx, dy = x_b[..., 0] - x_a[..., 0], x_b[..., 1] - x_a[..., 1]
    n = xp.sqrt(dx * dx + dy * dy) + 1e-9
    ux, uy = dx / n, dy / n

    def world_v(x):
        c, s = xp.cos(x[..., 2]), xp.sin(x[..., 2])
        return c * x[..., 3] - s * x[..., 4], s * x[..., 3] + c * x[..., 4]

    vax, vay = world_v(x_a)
    vbx, vby = world_v(x_b)
    return vax * ux + vay * uy, -(vbx * ux + vby * uy)


def at_fault(x_a, x_b):
    """Whether car a is to blame for a contact with car b: it closes the gap faster than b does
    (:func:`closing_speeds`). A car running into the tail of a slower or braking car ahead is at fault, and
    so is a car that swerves into one beside it; a car braking or turning away is not. Boolean of the batch
    shape."""
    c_a, c_b = closing_speeds(x_a, x_b)
    return c_a > c_b


def gap(x_a, x_b):
    """Centre-to-centre distance [m]."""
    xp = backend.of(x_a, x_b)
    return xp.sqrt((x_a[..., 0] - x_b[..., 0]) ** 2 + (x_a[..., 1] - x_b[..., 1]) ** 2)


def front_tire_utilization(x, vp: vehicle.VehicleParams):
    """Front-axle friction utilisation ``sqrt(Fx^2 + Fy^2) / (mu_f Fz_f)`` [-] (Table II's "Tire") of the
    simulated tyre (:func:`jaxrace.vehicle.plant_tire_state`: the force it delivered, within its grip)."""
    return vehicle.friction_utilization(x, vp, plant=True)[0]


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


def overtaken(rel_progress, dt: float, cfg: MetricConfig = MetricConfig()) -> bool:
    """Whether :func:`overtake_time` finds an overtake (NumPy): ``rel_progress`` exceeds ``ds_pass`` for at
    least ``t_hold`` somewhere in the record."""
    return overtake_time(rel_progress, dt, cfg, window=float("inf")) != float("inf")


def duel_summary(
    *,
    s_ego,
    s_opp,
    x_ego,
    x_opp,
    d_ego,
    wl_ego,
    wr_ego,
    solve_ms_ego,
    solve_ms_opp,
    fallbacks_ego,
    fallbacks_opp,
    vp_ego: vehicle.VehicleParams,
    vp_opp: vehicle.VehicleParams,
    dt: float,
    window_s: float,
    cfg: MetricConfig = MetricConfig(),
) -> dict:
    """The paper's Table II metrics of one duel, plus safety and real-time counts (NumPy).

    Args:
      s_ego, s_opp: (T+1,) unwrapped Frenet progress [m] at t = 0, dt, ..., T dt.
      x_ego, x_opp: (T+1, 8) states.
      d_ego, wl_ego, wr_ego: (T+1,) the ego's lateral offset and the half-widths at its position [m].
      solve_ms_ego, solve_ms_opp: per-step MPC solve times [ms] (the steps to be counted).
      fallbacks_ego, fallbacks_opp: (T,) booleans, one per control interval.
      window_s: the simulated window [s] (reported as the overtake time when no overtake happens).
    Returns:
      ``overtake_time_s`` (:func:`overtake_time` of ``s_opp - s_ego``), ``overtaken`` (bool),
      ``opponent_distance_m`` (``s_opp[T] - s_opp[0]``), ``front_tire_utilization_pct`` (mean over the T+1
      states of :func:`front_tire_utilization`, %), ``solve_ms`` and ``solve_ms_opponent``
      (:func:`solve_time_stats`), ``collisions`` (states with :func:`body_overlap`), ``collisions_ego_fault``
      (those in which the ego is to blame, :func:`at_fault`), ``off_track_steps``
      (ego states with :func:`off_track`), ``fallbacks`` / ``fallbacks_opponent`` (counts), ``min_gap_m``
      (smallest centre distance), ``ego_distance_m``, ``final_gap_m`` (``s_ego[T] - s_opp[T]``).
    """
    s_ego, s_opp = np.asarray(s_ego, np.float64), np.asarray(s_opp, np.float64)
    x_ego, x_opp = np.asarray(x_ego, np.float64), np.asarray(x_opp, np.float64)
    rel = s_opp - s_ego
    util = np.asarray(front_tire_utilization(x_ego, vp_ego))
    overlap = np.asarray(body_overlap(x_ego, x_opp, vp_ego, vp_opp, cfg.collision_inflation))
    off = np.asarray(off_track(np.asarray(d_ego), np.asarray(wl_ego), np.asarray(wr_ego)))
    return {
        "overtake_time_s": overtake_time(rel, dt, cfg, window_s),
        "overtaken": overtaken(rel, dt, cfg),
        "opponent_distance_m": float(s_opp[-1] - s_opp[0]),
        "ego_distance_m": float(s_ego[-1] - s_ego[0]),
        "front_tire_utilization_pct": float(100.0 * util.mean()),
        "solve_ms": solve_time_stats(solve_ms_ego),
        "solve_ms_opponent": solve_time_stats(solve_ms_opp),
        "collisions": int(overlap.sum()),
        "collisions_ego_fault": int((overlap & np.asarray(at_fault(x_ego, x_opp))).sum()),
        "off_track_steps": int(off.sum()),
        "fallbacks": int(np.sum(fallbacks_ego)),
        "fallbacks_opponent": int(np.sum(fallbacks_opp)),
        "min_gap_m": float(np.min(gap(x_ego, x_opp))),
        "final_gap_m": float(s_ego[-1] - s_opp[-1]),
    }

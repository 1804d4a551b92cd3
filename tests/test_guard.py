"""The training opponent's rear-end guard (:func:`jaxrace.duel.brake_guard`): when it brakes, when it stays out
of the way, and a closed loop on the simulator in which an opponent that ignores the car ahead never touches it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import duel, env, metrics, vehicle

VO, VE = vehicle.opponent_params(), vehicle.ego_params()
GUARD = duel.BrakeGuard()


def _state(x, v, ax, y=0.0):
    return jnp.zeros(8).at[0].set(x).at[1].set(y).at[3].set(v).at[7].set(ax)


def _check(gap, v_o, v_e, ax_e, jx=4.0, d_e=0.0, ax_o=0.0, guard=GUARD, jx_e=0.0, vd_e=0.0):
    """One check on a straight road along X: the ego ``gap`` m ahead, lateral offset ``d_e``."""
    x_o, x_e = _state(0.0, v_o, ax_o), _state(gap, v_e, ax_e, d_e)
    fr_o, fr_e = {"v_s": v_o, "d": 0.0, "v_d": 0.0}, {"v_s": v_e, "d": d_e, "v_d": vd_e}
    u, on = duel.brake_guard(jnp.array([0.01, jx]), x_o, x_e, jx_e, fr_o, fr_e, gap, VO, VE, 0.1, guard)
    return bool(on), np.asarray(u)


def test_guard_brakes_behind_a_braking_car_and_keeps_the_steering():
    on, u = _check(8.0, 20.0, 20.0, -9.0)
    assert on and u[1] == -VO.jerk_max and u[0] == pytest.approx(0.01)
    assert _check(10.0, 30.0, 20.0, 0.0)[0]  # closing at 10 m/s with 5 m between the bumpers


def test_guard_leaves_the_plan_alone_where_a_brake_later_still_stops_in_time():
    # Closing at 5 m/s with 9 m between the bumpers: the relative stop takes about 3 m.
    on, u = _check(15.0, 25.0, 20.0, 0.0)
    assert not on and u[1] == pytest.approx(4.0)
    assert not _check(30.0, 20.0, 20.0, 0.0)[0]
    assert not _check(40.0, 30.0, 20.0, 0.0)[0]


def test_guard_ignores_a_car_beside_or_behind():
    assert not _check(8.0, 20.0, 20.0, -9.0, d_e=2.5)[0]  # beside: 2.5 m apart, half-widths 1.92
    assert not _check(-8.0, 20.0, 20.0, -9.0)[0]  # the opponent is ahead
    assert not _check(8.0, 20.0, 20.0, -9.0, guard=dataclasses.replace(GUARD, enabled=False))[0]


def test_guard_brakes_for_a_car_beside_that_closes_sideways():
    """Beside and 3 m behind (2.5 m apart, the half-widths 1.92): no brake while the lateral gap holds, a brake
    when the two close at 3 m/s sideways (within the guard's 0.5 s they would be 1.0 m apart), whichever car
    moves, and none when they separate."""
    assert not _check(3.0, 25.0, 25.0, 0.0, d_e=2.5)[0]
    assert _check(3.0, 25.0, 25.0, 0.0, d_e=2.5, vd_e=-3.0)[0]
    assert _check(3.0, 25.0, 25.0, 0.0, d_e=-2.5, vd_e=3.0)[0]
    assert not _check(3.0, 25.0, 25.0, 0.0, d_e=2.5, vd_e=3.0)[0]
    assert not _check(
        3.0, 25.0, 25.0, 0.0, d_e=2.5, vd_e=-3.0, guard=dataclasses.replace(GUARD, lateral_s=0.0)
    )[0]


def test_guard_threshold_is_the_stopping_distance():
    """Equal speeds, the ego braking at 8 m/s^2, the opponent braking too after one 0.1 s step at +4 m/s^3:
    the guard's switch-over gap lies between the bumper gap at which the relative stop still fits and one
    that does not (a bisection of the gap agrees with a direct integration of the same profiles)."""
    gaps = np.linspace(4.0, 30.0, 261)
    on = np.array([_check(g, 25.0, 25.0, -8.0)[0] for g in gaps])
    assert on[0] and not on[-1]
    switch = gaps[np.argmax(~on)]
    assert np.all(on[gaps < switch]) and not np.any(on[gaps >= switch])
    # The same prediction by hand, finely integrated: the opponent's lag (0.1 s of the plan, then the jerk
    # ramp to -8) against the ego's -8 from now, both from 25 m/s.
    h, t = 1e-4, np.arange(1, 30001) * 1e-4
    a_o = np.where(t <= 0.1, 4.0 * t, np.maximum(0.4 - VO.jerk_max * (t - 0.1), -8.0))
    v_o = np.maximum(25.0 + np.cumsum(a_o) * h, 0.0)
    v_e = np.maximum(25.0 - 8.0 * t, 0.0)
    need = np.max(np.cumsum((v_o - v_e) * h)) + 0.5 * (VO.length + VE.length) + GUARD.gap_m
    assert switch == pytest.approx(need, abs=0.3)


def test_an_opponent_at_full_throttle_never_runs_into_a_braking_car():
    """Closed loop on the simulator: the ego brakes at its limit from 25 m/s without warning, the opponent 9 m
    behind (4.2 m between the bumpers, 0.17 s) commands full throttle every step (a plan that ignores the car
    ahead); the guard sees the ego's brake through its last applied jerk, a control step late as in the env, and
    stops the opponent behind it, about the guard's 1 m between the bumpers."""

    @jax.jit
    def step(xo, xe, jx_e):
        fr_o = {"v_s": xo[3], "d": xo[1]}
        fr_e = {"v_s": xe[3], "d": xe[1]}
        u_o, on = duel.brake_guard(
            jnp.array([0.0, VO.jerk_max]), xo, xe, jx_e, fr_o, fr_e, xe[0] - xo[0], VO, VE, 0.1, GUARD
        )
        xo2, _ = env.simulate(xo, u_o, VO, 0.1, 10)
        xe2, u_e = env.simulate(xe, jnp.array([0.0, -VE.jerk_max]), VE, 0.1, 10)
        return xo2, xe2, on, u_e[1]

    xo, xe, jx_e = _state(0.0, 25.0, 0.0), _state(9.0, 25.0, 0.0), 0.0
    braked, touched, closest = 0, False, np.inf
    for _ in range(60):
        xo, xe, on, jx_e = step(xo, xe, jx_e)
        braked += int(on)
        touched |= bool(metrics.body_overlap(xo, xe, VO, VE))
        closest = min(closest, float(xe[0] - xo[0]))
    bodies = 0.5 * (VO.length + VE.length)
    assert braked > 0 and not touched
    assert float(xe[3]) < 0.5 and float(xo[3]) < 0.5  # both stopped, the opponent behind
    assert 0.5 * GUARD.gap_m < closest - bodies < 2 * GUARD.gap_m


def test_bad_guard_config_names_the_field():
    with pytest.raises(ValueError, match="BrakeGuard.decel"):
        duel.BrakeGuard(decel=0.0)
    with pytest.raises(ValueError, match="BrakeGuard.gap_m"):
        duel.BrakeGuard(gap_m=-1.0)

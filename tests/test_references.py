"""The policy action -> reference point mapping (``jaxrace.references``), both mappings, on a straight and
across a closed track's finish line, where every point's arc length and offset is known in closed form."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc, references, vehicle
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()  # ref_nodes (10, 20, 30), dt 0.1 s: t_i = 1, 2, 3 s; v_min 3 m/s
REFS = references.ReferenceConfig(mapping="paper")  # ds_max 25 m, dd_max 6 m, min_ahead 2 m, pace_floor 10
# accel_max 10 m/s^2: shifts 5, 20, 45 m at t = 1, 2, 3 s; offsets from the shifted previous plan
RESIDUAL = references.ReferenceConfig(nominal="plan")
SOLUTION = references.ReferenceConfig()  # the default: offsets from this step's benchmark solution
T = np.asarray(CFG.ref_nodes) * CFG.dt


def _straight():
    x = np.linspace(0.0, 800.0, 801)
    w = np.full_like(x, 6.0)
    return track_lib.from_centerline(x, np.zeros_like(x), w, w, closed=False, name="straight")


def _map(action, v_s, s=100.0, d=0.0):
    fr = {"s": jnp.asarray(s), "d": jnp.asarray(d), "v_s": jnp.asarray(v_s)}
    out = references.action_to_references(jnp.asarray(action), fr, _straight(), CFG, REFS, VP)
    return np.asarray(out["s"]), np.asarray(out["d"]), np.asarray(out["ref"])


def test_neutral_action_holds_the_current_pace_and_line():
    s, d, ref = _map(np.zeros(6), v_s=30.0, d=1.5)
    np.testing.assert_allclose(s, 100.0 + 30.0 * T, atol=1e-3)
    np.testing.assert_allclose(d, 1.5, atol=1e-6)
    # Cartesian points on the straight: X = s, Y = d; heading 0, weight 1, active.
    np.testing.assert_allclose(ref[:, 0], s, atol=1e-2)
    np.testing.assert_allclose(ref[:, 1], 1.5, atol=1e-2)
    np.testing.assert_allclose(ref[:, 3:], 1.0)


def test_nominal_pace_has_a_floor_so_braking_does_not_compound():
    # A crawling ego: the neutral points sit at the pace floor (10 m/s), not at the crawl's 2 m/s.
    s, _, _ = _map(np.zeros(6), v_s=2.0)
    np.testing.assert_allclose(s, 100.0 + REFS.pace_floor * T, atol=1e-3)


def test_points_never_lie_behind_what_the_speed_bound_reaches():
    # Full brake at a crawl: s_bar - 25 m would lie behind the car; the points are clipped to
    # max(min_ahead, v_min t_i) = 3, 6, 9 m ahead.
    s, _, _ = _map(np.concatenate([-np.ones(3), np.zeros(3)]), v_s=2.0)
    np.testing.assert_allclose(s - 100.0, np.maximum(REFS.min_ahead, CFG.v_min * T), atol=1e-3)
    # At speed the same action is a real brake: 30 m/s -> 30 t_i - 25 m.
    s, _, _ = _map(np.concatenate([-np.ones(3), np.zeros(3)]), v_s=30.0)
    np.testing.assert_allclose(s - 100.0, 30.0 * T - 25.0, atol=1e-3)


def test_lateral_points_stay_inside_the_usable_width():
    _, d, _ = _map(np.concatenate([np.zeros(3), np.ones(3)]), v_s=20.0, d=3.0)
    limit = 6.0 - (0.5 * VP.width + REFS.edge_margin)
    np.testing.assert_allclose(d, limit, atol=1e-4)
    _, d, _ = _map(np.concatenate([np.zeros(3), [-0.5, 0.0, 0.25]]), v_s=20.0)
    np.testing.assert_allclose(d, [-3.0, 0.0, 1.5], atol=1e-4)


def test_bad_config_is_rejected_with_the_field_name():
    with pytest.raises(ValueError, match="pace_floor"):
        references.ReferenceConfig(pace_floor=-1.0)
    with pytest.raises(ValueError, match="action has 4 entries"):
        _map(np.zeros(4), v_s=20.0)
    with pytest.raises(ValueError, match="mapping"):
        references.ReferenceConfig(mapping="absolute")
    with pytest.raises(ValueError, match="accel_max"):
        references.ReferenceConfig(accel_max=0.0)


# ---- the residual mapping ----------------------------------------------------------------------------


def _plan(track, s0, v, d, n=CFG.horizon):
    """A plan at constant Frenet speed ``v`` on offset ``d`` from arc length ``s0``, shifted as a warm start
    is (its last node repeated)."""
    s = s0 + v * CFG.dt * np.arange(n + 1)
    x, y = track_lib.frenet_to_cartesian(track, jnp.asarray(s), jnp.full(s.shape, d))
    X = np.zeros((n + 1, vehicle.STATE_DIM))
    X[:, 0], X[:, 1], X[:, 3] = np.asarray(x), np.asarray(y), v
    X, s = np.concatenate([X[1:], X[-1:]]), np.concatenate([s[1:], s[-1:]])
    return X, s


def _residual(action, track=None, s_e=100.0, v=20.0, d=1.0):
    track = track or _straight()
    X, s_plan = _plan(track, s_e - v * CFG.dt, v, d)  # the previous plan, one step old
    fr = {"s": jnp.asarray(s_e), "d": jnp.asarray(d), "v_s": jnp.asarray(v)}
    out = references.references_for(jnp.asarray(action), fr, track, X, s_plan, CFG, RESIDUAL, VP)
    return {k: np.asarray(v) for k, v in out.items()}


def test_residual_action_zero_sits_on_the_plan_and_the_gate_opens_j_ref():
    a = np.zeros(7)
    a[-1] = 1.0
    out = _residual(a)
    # Node k of the shifted plan is where the car will be k steps from now; node N is extrapolated.
    np.testing.assert_allclose(out["s"], 100.0 + 20.0 * T, atol=1e-3)
    np.testing.assert_allclose(out["d"], 1.0, atol=1e-6)
    np.testing.assert_allclose(out["ref"][:, 3], 1.0)  # the gate is the weight column
    np.testing.assert_allclose(out["ref"][:, 4], 1.0)


def test_residual_longitudinal_authority_grows_with_t_squared():
    a = np.zeros(7)
    a[:3] = -1.0
    out = _residual(a, v=30.0)
    np.testing.assert_allclose(out["s"] - (100.0 + 30.0 * T), -0.5 * RESIDUAL.accel_max * T**2, atol=1e-3)
    # The last point asks for 10 m/s^2 of mean braking over 3 s: 45 m short of the plan.
    assert abs(out["s"][-1] - (100.0 + 90.0) + 45.0) < 1e-3


def test_residual_gate_is_a_hinge_and_zero_closes_j_ref():
    # The default knee tau = 0.5: g = clip((raw - tau) / (1 - tau), 0, 1).
    assert RESIDUAL.gate_threshold == 0.5
    for raw, g in ((-0.5, 0.0), (0.0, 0.0), (0.5, 0.0), (0.7, 0.4), (1.0, 1.0)):
        a = np.zeros(7)
        a[-1] = raw
        out = _residual(a)
        assert float(out["g"]) == pytest.approx(g, abs=1e-6)
        np.testing.assert_allclose(out["ref"][:, 3], g, atol=1e-6)
    # tau = 0, the mapping of the policies trained before the knee moved: g = clip(raw, 0, 1).
    legacy = dataclasses.replace(RESIDUAL, gate_threshold=0.0)
    for raw, g in ((-0.5, 0.0), (0.0, 0.0), (0.7, 0.7), (1.0, 1.0)):
        a = np.zeros(7)
        a[-1] = raw
        assert float(references.gate(a, CFG, legacy)) == pytest.approx(g, abs=1e-6)
    with pytest.raises(ValueError, match="gate_threshold"):
        references.ReferenceConfig(gate_threshold=1.0)
    assert references.action_dim(CFG, RESIDUAL) == 7 and references.action_dim(CFG, REFS) == 6


def test_residual_points_never_run_backwards():
    # Point 1 pushed forward 5 m, point 2 pulled back 20 m: without the rule point 2 lies 5 m behind
    # point 1 + nothing; with it, at least v_min (t_2 - t_1) = 3 m ahead of point 1.
    a = np.array([1.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    out = _residual(a, v=10.0)
    s1, s2 = out["s"][0], out["s"][1]
    assert s1 == pytest.approx(100.0 + 10.0 + 5.0, abs=1e-3)
    assert s2 == pytest.approx(s1 + CFG.v_min * (T[1] - T[0]), abs=1e-3)
    assert np.all(np.diff(out["s"]) > 0)


def test_residual_nominal_is_unwrapped_across_the_finish_line():
    theta = np.linspace(0.0, 2 * np.pi, 629)[:-1]
    r = 100.0
    w = np.full_like(theta, 6.0)
    ring = track_lib.from_centerline(r * np.cos(theta), r * np.sin(theta), w, w, closed=True, name="ring")
    L = float(ring.length)
    s_e = L - 15.0  # the plan crosses the line after 15 m
    a = np.zeros(7)
    a[-1] = 1.0
    out = _residual(a, track=ring, s_e=s_e, v=20.0, d=0.0)
    np.testing.assert_allclose(out["s"], s_e + 20.0 * T, atol=0.05)  # beyond L, continuous


# ---- the two-stage nominal: offsets from this step's benchmark solution ----------------------------------


def _solution(action, d=1.0, v=20.0, s_e=100.0, half_width=6.0):
    """The mapping of ``action`` about a solution at constant Frenet speed ``v`` on offset ``d`` from the
    ego's arc length ``s_e`` (node k is k steps from now, no repeated node)."""
    x = np.linspace(0.0, 800.0, 801)
    w = np.full_like(x, half_width)
    track = track_lib.from_centerline(x, np.zeros_like(x), w, w, closed=False, name="straight")
    s = s_e + v * CFG.dt * np.arange(CFG.horizon + 1)
    xs, ys = track_lib.frenet_to_cartesian(track, jnp.asarray(s), jnp.full(s.shape, d))
    X = np.zeros((CFG.horizon + 1, vehicle.STATE_DIM))
    X[:, 0], X[:, 1], X[:, 3] = np.asarray(xs), np.asarray(ys), v
    fr = {"s": jnp.asarray(s_e), "d": jnp.asarray(d), "v_s": jnp.asarray(v)}
    out = references.references_for(jnp.asarray(action), fr, track, X, s, CFG, SOLUTION, VP)
    return {k: np.asarray(val) for k, val in out.items()}


def test_solution_nominal_action_zero_is_the_solution_itself():
    assert SOLUTION.nominal == "solution" and SOLUTION.two_stage and not RESIDUAL.two_stage
    a = np.zeros(7)
    a[-1] = 1.0
    out = _solution(a)
    # Node k_i of the solution as it is: no extrapolated last node (the plan nominal adds one interval).
    np.testing.assert_allclose(out["s"], 100.0 + 20.0 * T, atol=1e-3)
    np.testing.assert_allclose(out["d"], 1.0, atol=1e-5)
    # The solution hugging the edge closer than the points' margin allows: the clip leaves it where it is,
    # so J_ref stays zero (with its gradient) at the benchmark's optimum.
    usable = 6.0 - (0.5 * VP.width + SOLUTION.edge_margin)
    out = _solution(a, d=usable + 0.2)
    np.testing.assert_allclose(out["d"], usable + 0.2, atol=1e-5)
    # ... and a crawl below v_min: the points stay on the solution, behind the v_min reach.
    out = _solution(a, v=1.0)
    np.testing.assert_allclose(out["s"], 100.0 + 1.0 * T, atol=1e-3)


def test_solution_nominal_offsets_are_still_clipped_to_the_usable_width():
    usable = 6.0 - (0.5 * VP.width + SOLUTION.edge_margin)
    a = np.zeros(7)
    a[3:6], a[-1] = 1.0, 1.0  # 6 m to the left of a line 1 m left of the centre
    np.testing.assert_allclose(_solution(a)["d"], usable, atol=1e-5)
    a[3:6] = -1.0  # 6 m to the right of a line beyond the left margin: inside the usable width
    out = _solution(a, d=usable + 0.2)
    np.testing.assert_allclose(out["d"], usable + 0.2 - SOLUTION.dd_max, atol=1e-5)
    a[:3], a[3:6] = -1.0, 0.0  # full brake at a crawl: still never behind what v_min reaches
    out = _solution(a, v=10.0)
    assert np.all(out["s"] >= 100.0 + np.maximum(SOLUTION.min_ahead, CFG.v_min * T) - 1e-3)


def test_nominal_is_checked_by_name():
    with pytest.raises(ValueError, match="ReferenceConfig.nominal='previous'"):
        references.ReferenceConfig(nominal="previous")

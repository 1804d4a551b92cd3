"""Duel metrics against hand-computed answers: overtake time, body overlap, the per-run summary."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import metrics, vehicle

EGO, OPP = vehicle.ego_params(), vehicle.opponent_params()
CFG = metrics.MetricConfig()  # ds_pass 4.77 m, t_hold 1.0 s
DT = 0.1


# --- overtake time ---------------------------------------------------------------------------------------


def test_overtake_time_linear_closing_has_the_analytic_crossing():
    # rel(t) = -15 + 1.75 t crosses ds_pass = 4.77 m at t* = 19.77 / 1.75 = 11.297 s; the first sample beyond
    # it is t = 11.3 s, and the opponent stays ahead from there on, so the overtake time is 11.3 s.
    t = np.arange(201) * DT
    rel = -15.0 + 1.75 * t
    assert metrics.overtake_time(rel, DT, CFG, window=20.0) == pytest.approx(11.3, abs=1e-9)
    assert metrics.overtaken(rel, DT, CFG)


def test_overtake_time_ignores_a_nose_in_shorter_than_t_hold():
    rel = np.full(201, -5.0)
    rel[50:59] = 6.0  # ahead for 9 samples = 0.9 s < T_hold
    assert metrics.overtake_time(rel, DT, CFG, window=20.0) == 20.0
    assert not metrics.overtaken(rel, DT, CFG)
    rel[50:60] = 6.0  # 10 samples = T_hold: counts, from its first sample
    assert metrics.overtake_time(rel, DT, CFG, window=20.0) == pytest.approx(5.0)


def test_overtake_time_threshold_is_strict_and_window_defaults_to_record_length():
    rel = np.full(150, CFG.ds_pass)  # level with the threshold, never beyond it
    assert metrics.overtake_time(rel, DT, CFG) == pytest.approx(15.0)
    rel = np.full(150, CFG.ds_pass + 1e-6)
    assert metrics.overtake_time(rel, DT, CFG) == 0.0


def test_overtake_time_second_attempt_counts():
    rel = np.full(201, -3.0)
    rel[30:35] = 8.0  # repelled
    rel[120:] = 8.0  # completed at t = 12.0 s
    assert metrics.overtake_time(rel, DT, CFG, window=20.0) == pytest.approx(12.0)


# --- body overlap --------------------------------------------------------------------------------------------


def _state(x, y, psi):
    s = np.zeros(8)
    s[:3] = x, y, psi
    return s


@pytest.mark.parametrize(
    ("other", "expected"),
    [
        # side by side, parallel: the bodies touch at a centre distance of width + 2 inflation = 2.02 m
        (_state(0.0, 2.10, 0.0), False),
        (_state(0.0, 1.95, 0.0), True),
        # nose to tail: length + 2 inflation = 4.87 m
        (_state(4.95, 0.0, 0.0), False),
        (_state(4.80, 0.0, 0.0), True),
        # T-bone: B across A's nose, reach = A's half length + B's half width + inflation = 2.385 + 0.96 + 0.1
        (_state(3.50, 0.0, 0.5 * math.pi), False),
        (_state(3.40, 0.0, 0.5 * math.pi), True),
        # B rotated 45 deg: its rear corner reaches (1.99, 0.76), inside A (half sizes 2.435 x 1.01) ...
        (_state(3.0, 3.2, 0.25 * math.pi), True),
        # ... and 0.8 m further up that corner is at y = 1.56, clear of A, as is the rest of B
        (_state(3.0, 4.0, 0.25 * math.pi), False),
        (_state(0.0, 0.0, 1.0), True),  # same place
    ],
)
def test_body_overlap_hand_cases(other, expected):
    a = _state(0.0, 0.0, 0.0)
    assert bool(metrics.body_overlap(a, other, EGO, OPP, CFG.collision_inflation)) is expected
    # symmetric in the two cars
    assert bool(metrics.body_overlap(other, a, OPP, EGO, CFG.collision_inflation)) is expected


def _inside(px, py, x, vp, grow):
    c, s = math.cos(x[2]), math.sin(x[2])
    a = (px - x[0]) * c + (py - x[1]) * s
    b = -(px - x[0]) * s + (py - x[1]) * c
    return (np.abs(a) <= 0.5 * vp.length + grow) & (np.abs(b) <= 0.5 * vp.width + grow)


def test_body_overlap_matches_a_brute_force_point_sampling_reference():
    # Reference: do the (inflated) rectangles share any point of a fine grid? Pairs within 5 cm of touching
    # are skipped, where a 2 cm grid cannot decide.
    rng = np.random.default_rng(1)
    g = np.linspace(-8.0, 8.0, 801)
    px, py = np.meshgrid(g, g)
    infl = CFG.collision_inflation
    checked = {True: 0, False: 0}
    for _ in range(40):
        a = _state(0.0, 0.0, rng.uniform(-np.pi, np.pi))
        b = _state(*rng.uniform(-5.0, 5.0, 2), rng.uniform(-np.pi, np.pi))
        grown = np.any(_inside(px, py, a, EGO, infl + 0.05) & _inside(px, py, b, OPP, infl + 0.05))
        shrunk = np.any(_inside(px, py, a, EGO, infl - 0.05) & _inside(px, py, b, OPP, infl - 0.05))
        if grown != shrunk:
            continue
        got = bool(metrics.body_overlap(a, b, EGO, OPP, infl))
        assert got is bool(grown), (a[:3], b[:3])
        checked[got] += 1
    assert checked[True] > 5 and checked[False] > 5


def test_body_overlap_batched_matches_unbatched_on_both_backends():
    rng = np.random.default_rng(0)
    xa = np.zeros((64, 8))
    xb = np.zeros((64, 8))
    xa[:, :3] = rng.uniform([-3, -3, -np.pi], [3, 3, np.pi], (64, 3))
    xb[:, :3] = rng.uniform([-3, -3, -np.pi], [3, 3, np.pi], (64, 3))
    batched = np.asarray(metrics.body_overlap(xa, xb, EGO, OPP))
    single = np.array([bool(metrics.body_overlap(xa[i], xb[i], EGO, OPP)) for i in range(64)])
    np.testing.assert_array_equal(batched, single)
    np.testing.assert_array_equal(
        np.asarray(metrics.body_overlap(jnp.asarray(xa), jnp.asarray(xb), EGO, OPP)), single
    )
    assert 0 < single.sum() < 64  # the sample covers both outcomes


# --- per-run summary -----------------------------------------------------------------------------------------


def _car(X, Y, psi, vx, vy=0.0):
    return np.array([X, Y, psi, vx, vy, 0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "ego, opp, ego_fault",
    [
        # the opponent 5 m behind at 25 m/s, the ego braking at 15 m/s: the opponent runs into its tail
        (_car(5.0, 0.0, 0.0, 15.0), _car(0.0, 0.0, 0.0, 25.0), False),
        # the same with the ego behind: the ego runs into the opponent
        (_car(0.0, 0.0, 0.0, 25.0), _car(5.0, 0.0, 0.0, 15.0), True),
        # side by side at one speed, the ego sliding 2 m/s toward the opponent on its left (+Y)
        (_car(0.0, 0.0, 0.0, 20.0, 2.0), _car(0.0, 2.0, 0.0, 20.0), True),
        # ... and the opponent sliding toward the ego instead
        (_car(0.0, 0.0, 0.0, 20.0), _car(0.0, 2.0, 0.0, 20.0, -2.0), False),
        # heading pi: the world velocity is the body velocity rotated (the ego ahead at -X, driving -X)
        (_car(-5.0, 0.0, np.pi, 15.0), _car(0.0, 0.0, np.pi, 25.0), False),
    ],
)
def test_at_fault_blames_the_car_that_closes_the_gap(ego, opp, ego_fault):
    assert bool(metrics.at_fault(ego, opp)) is ego_fault
    assert bool(metrics.at_fault(opp, ego)) is (not ego_fault)
    c_e, c_o = metrics.closing_speeds(ego, opp)
    # the two shares add up to the rate at which the centres approach
    d = opp[:2] - ego[:2]
    v = lambda x: np.array(
        [np.cos(x[2]) * x[3] - np.sin(x[2]) * x[4], np.sin(x[2]) * x[3] + np.cos(x[2]) * x[4]]
    )  # noqa: E731
    closing = -np.dot(d / np.linalg.norm(d), v(opp) - v(ego))
    assert float(c_e + c_o) == pytest.approx(closing, rel=1e-6)
    jax_fault = metrics.at_fault(jnp.asarray(ego[None], jnp.float32), jnp.asarray(opp[None], jnp.float32))
    assert bool(jax_fault[0]) is ego_fault


def test_duel_summary_on_a_synthetic_pass():
    T = 200
    t = np.arange(T + 1) * DT
    s_ego = 25.0 * t
    s_opp = -15.0 + 27.0 * t  # gains 2 m/s: ahead by > 4.77 m from t = 9.9 s on
    x_ego = np.zeros((T + 1, 8))
    x_opp = np.zeros((T + 1, 8))
    x_ego[:, 0], x_ego[:, 3] = s_ego, 25.0
    x_opp[:, 0], x_opp[:, 1], x_opp[:, 3] = s_opp, 3.0, 27.0  # passing 3 m to the left: never touching
    d = np.zeros(T + 1)
    d[10:13] = 6.0  # three states beyond the 5 m left edge
    out = metrics.duel_summary(
        s_ego=s_ego,
        s_opp=s_opp,
        x_ego=x_ego,
        x_opp=x_opp,
        d_ego=d,
        wl_ego=np.full(T + 1, 5.0),
        wr_ego=np.full(T + 1, 5.0),
        solve_ms_ego=[10.0, 20.0, 30.0],
        solve_ms_opp=[5.0],
        fallbacks_ego=np.array([True, False, True]),
        fallbacks_opp=np.zeros(3, bool),
        vp_ego=EGO,
        vp_opp=OPP,
        dt=DT,
        window_s=20.0,
    )
    # -15 + 2 t > 4.77  <=>  t > 9.885 s: first sample 9.9 s
    assert out["overtake_time_s"] == pytest.approx(9.9)
    assert out["overtaken"]
    assert out["opponent_distance_m"] == pytest.approx(27.0 * 20.0)
    assert out["ego_distance_m"] == pytest.approx(25.0 * 20.0)
    assert out["collisions"] == 0
    assert out["off_track_steps"] == 3
    assert out["fallbacks"] == 2 and out["fallbacks_opponent"] == 0
    assert out["min_gap_m"] == pytest.approx(3.0)
    assert out["solve_ms"]["mean"] == pytest.approx(20.0)
    assert out["solve_ms"]["max"] == pytest.approx(30.0)
    assert out["solve_ms"]["std"] == pytest.approx(np.std([10.0, 20.0, 30.0]))
    # straight running without steering or acceleration: no tyre force, zero utilisation
    assert out["front_tire_utilization_pct"] == pytest.approx(0.0, abs=1e-9)


def test_solve_time_stats_p99_and_empty():
    ms = np.arange(1, 101, dtype=float)
    s = metrics.solve_time_stats(ms)
    assert s["p99"] == pytest.approx(np.percentile(ms, 99))
    assert s["mean"] == pytest.approx(50.5)
    assert all(math.isnan(v) for v in metrics.solve_time_stats([]).values())

"""Analytic geometry tests of jaxrace.track: circles, Frenet round trips, the windowed search, batching, wraps."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import track as track_lib
from jaxrace import trackio

# Jitted once per input shape: eager dispatch of the many small ops would dominate the test time.
interp = jax.jit(track_lib.interp)
frenet_to_cartesian = jax.jit(track_lib.frenet_to_cartesian)
cartesian_to_frenet = jax.jit(track_lib.cartesian_to_frenet, static_argnames=("window", "newton_iters"))


def circle_points(radius, m, clockwise=False):
    th = np.arange(m) * 2.0 * math.pi / m
    y = radius * np.sin(th)
    return radius * np.cos(th), (-y if clockwise else y)


@pytest.fixture(scope="module")
def thunderhill():
    return trackio.load("thunderhill_west")


@pytest.mark.parametrize("clockwise", [False, True])
def test_circle_curvature_and_length(clockwise):
    radius, m = 50.0, 400
    x, y = circle_points(radius, m, clockwise)
    t = track_lib.from_centerline(x, y, np.full(m, 4.0), np.full(m, 5.0), closed=True, ds=1.0).to_numpy()
    sign = -1.0 if clockwise else 1.0
    # Periodic cubic spline through 400 points of the circle: curvature error ~2e-5 relative.
    np.testing.assert_allclose(t.kappa, sign / radius, rtol=1e-4)
    np.testing.assert_allclose(t.length, 2.0 * math.pi * radius, rtol=1e-6)
    np.testing.assert_allclose(np.hypot(t.x, t.y), radius, atol=1e-4)
    np.testing.assert_allclose(np.diff(t.psi), sign * t.ds / radius, rtol=1e-4)
    assert t.closed and t.n == round(2.0 * math.pi * radius)
    np.testing.assert_allclose(t.w_right, 4.0, atol=1e-6)
    np.testing.assert_allclose(t.w_left, 5.0, atol=1e-6)


def test_left_normal_points_to_centre_of_a_left_bend():
    """d > 0 is to the left: on a counter-clockwise circle a point at d = +1 lies at radius R - 1."""
    radius = 50.0
    t = track_lib.from_centerline(*circle_points(radius, 200), np.ones(200), np.ones(200), closed=True)
    s = jnp.linspace(0.0, float(t.length), 17)
    px, py = frenet_to_cartesian(t, s, jnp.ones_like(s))
    np.testing.assert_allclose(np.hypot(px, py), radius - 1.0, atol=1e-3)


@pytest.mark.parametrize("frac_s", [0.0, 0.37])
def test_frenet_round_trip_thunderhill(thunderhill, frac_s):
    """(s, d) -> (X, Y) -> (s, d) at every sample (and between samples), across the full width: the spec asks
    for <= 1 cm; float32 achieves ~0.1 mm, so assert 1 mm."""
    t = thunderhill
    s = (t.s + frac_s * t.ds)[:, None] * jnp.ones((1, 5))
    at = interp(t, s)
    frac_d = jnp.linspace(-1.0, 1.0, 5)[None, :]
    d = jnp.where(frac_d >= 0, frac_d * at["w_left"], frac_d * at["w_right"])
    s_guess = track_lib.wrap_s(t, s + 3.0)  # a nearby previous estimate
    px, py = frenet_to_cartesian(t, s, d)
    s_rt, d_rt = cartesian_to_frenet(t, px, py, s_guess=s_guess, window=40)
    ds_err = np.abs(np.asarray(track_lib.delta_s(t, s_rt, track_lib.wrap_s(t, s))))
    assert ds_err.max() <= 1e-3, (
        f"s error {ds_err.max():.4f} m at s = {float(s.ravel()[ds_err.argmax()]):.1f}"
    )
    d_err = np.abs(np.asarray(d_rt - d))
    assert d_err.max() <= 1e-3, f"d error {d_err.max():.4f} m"


def hairpin(radius=5.0, straight=60.0, ds=0.25, width=3.0):
    """An open track: ``straight`` m east, a left U-turn of ``radius``, ``straight`` m back west; the legs are
    ``2 * radius`` apart."""
    n_straight, n_turn = int(straight / ds), int(round(math.pi * radius / ds))
    k_turn = math.pi / (n_turn * ds)  # exactly 180 deg, so the legs are parallel
    kappa = np.concatenate([np.zeros(n_straight), np.full(n_turn, k_turn), np.zeros(n_straight)])
    return track_lib.from_curvature(jnp.asarray(kappa), ds, width, width, name="hairpin")


def test_windowed_search_resolves_a_track_that_passes_near_itself():
    """A car 6 m left of the outbound leg of a hairpin whose legs are 10 m apart is nearer the return leg's
    centre line: a global nearest search puts it on the wrong leg, the windowed search (seeded with the car's
    previous s) keeps it on its own."""
    t = hairpin()
    s_true, d_true = 20.0, 6.0
    px, py = frenet_to_cartesian(t, jnp.asarray(s_true), jnp.asarray(d_true))
    np.testing.assert_allclose([px, py], [20.0, 6.0], atol=1e-4)  # the hairpin is where we think it is

    s_global, d_global = cartesian_to_frenet(t, px, py, s_guess=None)
    assert abs(float(s_global) - s_true) > 50.0  # picked the return leg, on whose left (south) it lies
    np.testing.assert_allclose(float(d_global), 2 * 5.0 - d_true, atol=0.05)

    s_win, d_win = cartesian_to_frenet(t, px, py, s_guess=jnp.asarray(s_true + 1.5), window=40)
    np.testing.assert_allclose(float(s_win), s_true, atol=1e-3)
    np.testing.assert_allclose(float(d_win), d_true, atol=1e-3)


def test_batched_equals_unbatched(thunderhill):
    t = thunderhill
    rng = np.random.default_rng(0)
    s = jnp.asarray(rng.uniform(0.0, float(t.length), 16), jnp.float32)
    d = jnp.asarray(rng.uniform(-4.0, 4.0, 16), jnp.float32)

    def c2f(trk, x, y, g):
        return track_lib.cartesian_to_frenet(trk, x, y, s_guess=g, window=40)

    xb, yb = jax.jit(jax.vmap(track_lib.frenet_to_cartesian, in_axes=(None, 0, 0)))(t, s, d)
    sb, db = jax.jit(jax.vmap(c2f, in_axes=(None, 0, 0, 0)))(t, xb, yb, s + 2.0)
    for k in range(len(s)):
        xk, yk = frenet_to_cartesian(t, s[k], d[k])
        sk, dk = cartesian_to_frenet(t, xk, yk, s_guess=s[k] + 2.0, window=40)
        np.testing.assert_allclose([xb[k], yb[k]], [xk, yk], rtol=0, atol=1e-5)
        # float32 spacing at s ~ 2,000 m is 1.2e-4 m: jitted-vmapped and eager may differ by a unit there.
        np.testing.assert_allclose(sb[k], sk, rtol=0, atol=2.5e-4)
        np.testing.assert_allclose(db[k], dk, rtol=0, atol=1e-4)


def test_vmap_over_tracks_equals_each_track():
    """Tracks of equal sample count stack into one pytree; vmapping over it equals evaluating each."""
    n, ds = 200, 0.5
    tracks = [
        track_lib.from_curvature(jnp.full(n, k), ds, 4.0, 5.0, name="arc") for k in (1.0 / 30.0, -1.0 / 60.0)
    ]
    stacked = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *tracks)
    s = jnp.asarray([3.3, 47.1, 80.0])
    batched = jax.jit(jax.vmap(lambda trk: track_lib.frenet_to_cartesian(trk, s, jnp.ones_like(s))))(stacked)
    for i, trk in enumerate(tracks):
        x, y = frenet_to_cartesian(trk, s, jnp.ones_like(s))
        np.testing.assert_allclose(batched[0][i], x, atol=1e-5)
        np.testing.assert_allclose(batched[1][i], y, atol=1e-5)


def test_wrap_s_closed_and_open(thunderhill):
    t = thunderhill
    length = float(t.length)
    s = jnp.asarray([0.0, 1.0, 1234.5, length - 0.5])
    for k in (-2, -1, 1, 3):
        w = track_lib.wrap_s(t, s + k * length)
        assert np.all((w >= 0.0) & (w < t.length))
        # Equal on the loop; float32 rounding of s + k L may land just below L instead of at 0.
        np.testing.assert_allclose(track_lib.delta_s(t, w, s), 0.0, atol=2e-3)
        a, b = interp(t, s), interp(t, s + k * length)
        np.testing.assert_allclose(a["x"], b["x"], atol=2e-3)
        np.testing.assert_allclose(a["y"], b["y"], atol=2e-3)
    np.testing.assert_allclose(track_lib.wrap_s(t, -1.0), length - 1.0, atol=1e-3)
    # The position is continuous across s = 0 (the closing segment joins the last sample to the first).
    p_end = interp(t, jnp.asarray(length - 1e-3))
    np.testing.assert_allclose([p_end["x"], p_end["y"]], [t.x[0], t.y[0]], atol=1e-2)

    arc = hairpin()
    np.testing.assert_allclose(track_lib.wrap_s(arc, jnp.asarray([-5.0, 3.0, 1e4])), [0.0, 3.0, arc.length])


def test_delta_s_wraps_on_closed_tracks_only(thunderhill):
    t = thunderhill
    length = float(t.length)
    np.testing.assert_allclose(track_lib.delta_s(t, length - 1.0, 1.0), -2.0, atol=1e-3)
    np.testing.assert_allclose(track_lib.delta_s(t, 1.0, length - 1.0), 2.0, atol=1e-3)
    np.testing.assert_allclose(track_lib.delta_s(t, 10.0, 5.0), 5.0, atol=1e-4)
    np.testing.assert_allclose(track_lib.delta_s(t, 0.5 * length + 1.0, 0.0), -0.5 * length + 1.0, atol=1e-3)
    arc = hairpin()
    np.testing.assert_allclose(track_lib.delta_s(arc, float(arc.length) - 1.0, 1.0), float(arc.length) - 2.0)


@pytest.mark.parametrize("kappa", [1.0 / 30.0, -1.0 / 45.0])
def test_from_curvature_constant_profile_is_a_circle_arc(kappa):
    n, ds = 301, 0.5
    x0, y0, psi0 = 3.0, -2.0, 0.4
    t = track_lib.from_curvature(jnp.full(n, kappa), ds, 4.0, 4.0, x0=x0, y0=y0, psi0=psi0).to_numpy()
    radius = 1.0 / kappa
    cx, cy = x0 - radius * math.sin(psi0), y0 + radius * math.cos(psi0)  # centre on the left for kappa > 0
    np.testing.assert_allclose(np.hypot(t.x - cx, t.y - cy), abs(radius), atol=1e-4)
    s = np.arange(n) * ds
    np.testing.assert_allclose(t.psi, psi0 + kappa * s, atol=1e-5)
    # The exact arc position at every sample.
    ang = psi0 + kappa * s
    np.testing.assert_allclose(t.x, cx + radius * np.sin(ang), atol=2e-4)
    np.testing.assert_allclose(t.y, cy - radius * np.cos(ang), atol=2e-4)
    assert not t.closed and math.isclose(float(t.length), (n - 1) * ds)

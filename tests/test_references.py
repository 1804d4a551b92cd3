"""The policy action -> reference point mapping (``jaxrace.references.action_to_references``) on a straight,
where every point's arc length and offset is known in closed form."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc, references, vehicle
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()  # ref_nodes (10, 20, 30), dt 0.1 s: t_i = 1, 2, 3 s; v_min 3 m/s
REFS = references.ReferenceConfig()  # ds_max 25 m, dd_max 6 m, min_ahead 2 m, pace_floor 10 m/s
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

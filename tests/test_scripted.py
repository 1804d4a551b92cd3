"""The scripted defending strategies (``jaxrace.scripted``) on a straight, where every point is known in closed
form, and the ``eval`` controllers built on them."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import mpc, references, scripted, vehicle
from jaxrace import track as track_lib

VP = vehicle.ego_params()
CFG = mpc.ego_config()
RESIDUAL = references.ReferenceConfig()
T = np.asarray(CFG.ref_nodes) * CFG.dt


def _straight():
    x = np.linspace(0.0, 800.0, 801)
    w = np.full_like(x, 6.0)
    return track_lib.from_centerline(x, np.zeros_like(x), w, w, closed=False, name="straight")


def _plan(track, s0, v, d, n=CFG.horizon):
    """The nominal of the default (two-stage) mapping: this step's solution from ``s0``, node k at k dt."""
    s = s0 + v * CFG.dt * np.arange(n + 1)
    x, y = track_lib.frenet_to_cartesian(track, jnp.asarray(s), jnp.full(s.shape, d))
    X = np.zeros((n + 1, vehicle.STATE_DIM))
    X[:, 0], X[:, 1], X[:, 3] = np.asarray(x), np.asarray(y), v
    return X, s


def _points(name, s_o, d_o, d_e=1.0, s_e=100.0, v=20.0, scfg=None):
    track = _straight()
    X, s_plan = _plan(track, s_e, v, d_e)
    fe = {"s": jnp.asarray(s_e), "d": jnp.asarray(d_e), "v_s": jnp.asarray(v)}
    fo = {"s": jnp.asarray(s_o), "d": jnp.asarray(d_o), "v_s": jnp.asarray(v)}
    a = scripted.actions(track, X, s_plan, fe, fo, CFG, RESIDUAL, VP, scfg)[name]
    out = references.references_for(a, fe, track, X, s_plan, CFG, RESIDUAL, VP)
    return np.asarray(a), {k: np.asarray(v) for k, v in out.items()}


def test_block_covers_the_line_of_an_opponent_close_behind():
    a, out = _points("block", s_o=90.0, d_o=-2.5)
    assert float(out["g"]) == 1.0
    np.testing.assert_allclose(out["d"], -2.5, atol=1e-4)
    np.testing.assert_allclose(out["s"], 100.0 + 20.0 * T, atol=1e-3)  # the plan's pace
    # Beyond the usable width the points stop at it: 6 m - (half the car + the edge margin).
    _, out = _points("block", s_o=90.0, d_o=5.9)
    np.testing.assert_allclose(out["d"], 6.0 - (0.5 * VP.width + RESIDUAL.edge_margin), atol=1e-4)


def test_block_brakes_by_its_configured_fraction():
    scfg = scripted.ScriptConfig(block_brake=-0.5)
    _, out = _points("block", s_o=90.0, d_o=0.0, scfg=scfg)
    np.testing.assert_allclose(
        out["s"] - (100.0 + 20.0 * T), -0.5 * 0.5 * RESIDUAL.accel_max * T**2, atol=1e-3
    )


@pytest.mark.parametrize("s_o", [60.0, 110.0])  # 40 m behind (beyond block_range_m), or ahead
def test_block_closes_its_gate_when_there_is_nothing_to_cover(s_o):
    a, out = _points("block", s_o=s_o, d_o=-2.5)
    assert float(out["g"]) == 0.0
    assert a[-1] == 0.0


def test_yield_moves_away_from_the_attacker_and_falls_back():
    _, out = _points("yield", s_o=90.0, d_o=-2.0, d_e=0.0)
    usable = 6.0 - (0.5 * VP.width + RESIDUAL.edge_margin)
    np.testing.assert_allclose(out["d"], np.minimum(0.8 * usable, RESIDUAL.dd_max), atol=1e-4)
    assert np.all(out["s"] < 100.0 + 20.0 * T)


def test_hold_inside_keeps_the_line_on_a_straight_and_zero_the_plan():
    _, out = _points("hold_inside", s_o=90.0, d_o=0.0, d_e=1.0)
    np.testing.assert_allclose(out["d"], 1.0, atol=1e-4)
    a, out = _points("zero", s_o=90.0, d_o=0.0)
    np.testing.assert_array_equal(a[:-1], 0.0)
    assert float(out["g"]) == 1.0


def test_strategies_refuse_the_paper_mapping_and_bad_constants():
    track = _straight()
    X, s = _plan(track, 100.0, 20.0, 0.0)
    fr = {"s": jnp.asarray(100.0), "d": jnp.asarray(0.0), "v_s": jnp.asarray(20.0)}
    paper = references.ReferenceConfig(mapping="paper")
    with pytest.raises(ValueError, match="gated residual mapping"):
        scripted.actions(track, X, s, fr, fr, CFG, paper, VP)
    with pytest.raises(ValueError, match="block_brake"):
        scripted.ScriptConfig(block_brake=-2.0)
    with pytest.raises(ValueError, match="block_range_m"):
        scripted.ScriptConfig(block_range_m=0.0)


def test_eval_block_controller_gives_the_same_points_or_the_benchmark():
    from eval import controllers

    track = _straight()
    X, s_plan = _plan(track, 100.0, 20.0, 1.0)
    ctrl = controllers.make("block", track, VP, CFG)
    fe = {"s": 100.0, "d": 1.0, "v_s": 20.0}
    out = ctrl.references(None, fe, {"s": 90.0, "d": -2.5, "v_s": 20.0}, (X, s_plan))
    _, want = _points("block", s_o=90.0, d_o=-2.5)
    np.testing.assert_allclose(out["ref"], want["ref"], atol=1e-6)
    assert ctrl.lambda_ref == CFG.lambda_ref
    assert ctrl.references(None, fe, {"s": 60.0, "d": -2.5, "v_s": 20.0}, (X, s_plan)) is None


def test_slow_inside_brakes_on_the_inside_line_only_while_the_opponent_is_close_behind():
    # On a straight the inside line is the plan's own offset; the points lie entry_brake behind its pace.
    a, out = _points("slow_inside", s_o=90.0, d_o=-2.0, d_e=1.0)
    assert float(out["g"]) == 1.0
    np.testing.assert_allclose(out["d"], 1.0, atol=1e-4)
    brake = scripted.ScriptConfig().entry_brake
    np.testing.assert_allclose(
        out["s"] - (100.0 + 20.0 * T), brake * 0.5 * RESIDUAL.accel_max * T**2, atol=1e-3
    )
    for s_o in (60.0, 110.0):  # 40 m behind, or ahead: the benchmark's problem
        a, out = _points("slow_inside", s_o=s_o, d_o=-2.0)
        assert float(out["g"]) == 0.0 and a[-1] == 0.0
    with pytest.raises(ValueError, match="entry_brake"):
        scripted.ScriptConfig(entry_brake=1.5)

"""Tests of ``python -m benchmarks.sensitivity``: the divergence and outcome figures on runs with known answers,
the CLI's refusals, and (slow tier) the JAX world's rollout."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from benchmarks import sensitivity

DT = 0.1


def runs_from(xy, rel):
    """A world's runs dict from ego positions (S, T+1, 2) and lead histories (S, T+1)."""
    xy, rel = np.asarray(xy, float), np.asarray(rel, float)
    return {"xy": xy, "rel": rel, "contact": np.zeros((xy.shape[0], xy.shape[1] - 1), bool)}


def lead(pass_at_s: float, steps: int = 200) -> np.ndarray:
    """An opponent 10 m behind that takes the lead for good at ``pass_at_s`` (never, for inf)."""
    t = np.arange(steps + 1) * DT
    return np.where(t < pass_at_s, -10.0, 10.0)


def test_wilson_interval():
    lo, hi = sensitivity.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-3) and hi == pytest.approx(0.7634, abs=1e-3)
    lo, hi = sensitivity.wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-3)
    assert all(math.isnan(v) for v in sensitivity.wilson(0, 0))


def test_exponential_divergence_gives_its_efolding_time():
    """Two runs parting as 1 mm e^(t / 0.8 s) along y: the median curve, the crossings and the e-folding time
    are those of the exponential (to the control step's resolution)."""
    tau, steps, starts = 0.8, 200, 5
    t = np.arange(steps + 1) * DT
    base = np.zeros((starts, steps + 1, 2))
    base[..., 0] = 30.0 * t
    probe = base.copy()
    probe[..., 1] = 1e-3 * np.exp(t / tau)
    rel = np.stack([lead(math.inf)] * starts)
    r = sensitivity.compare(runs_from(base, rel), runs_from(probe, rel), DT, 20.0)
    assert r["divergence_median_m"]["1"] == pytest.approx(1e-3 * math.exp(1.0 / tau), rel=1e-9)
    t_cm, t_m = tau * math.log(10.0), tau * math.log(1000.0)  # 1 cm and 1 m
    assert r["divergence_crossing"]["0.01"]["median_time_s"] == pytest.approx(t_cm, abs=DT)
    assert r["divergence_crossing"]["1"]["median_time_s"] == pytest.approx(t_m, abs=DT)
    assert r["divergence_crossing"]["1"]["share"] == 1.0
    assert r["efold_time_s"] == pytest.approx(tau, abs=2 * DT / math.log(100.0))
    assert r["growth_1s_to_5s"] == pytest.approx(math.exp(4.0 / tau), rel=1e-9)
    assert r["overtake_change_s"]["mean_abs"] == 0.0 and r["overtake_change_s"]["identical_share"] == 1.0


def test_identical_runs_do_not_diverge():
    t = np.arange(101) * DT
    xy = np.stack([np.stack([20.0 * t, np.zeros_like(t)], -1)] * 3)
    rel = np.stack([lead(5.0, 100)] * 3)
    r = sensitivity.compare(runs_from(xy, rel), runs_from(xy, rel), DT, 10.0)
    assert r["efold_time_s"] is None and r["growth_1s_to_5s"] == 0.0
    assert r["divergence_crossing"]["0.01"] == {"share": 0.0, "median_time_s": None}
    assert set(r["divergence_median_m"]) == {"1", "2", "3", "5", "8"}  # the times within the window
    assert r["probe_over_benchmark"] == 1.0


def test_overtake_changes_are_counted_per_start():
    """Four starts: the probe passes 0, 1, 3 s later and never (the window) instead of at 8 s."""
    bench = [8.0, 8.0, 8.0, 8.0]
    probe = [8.0, 9.0, 11.0, math.inf]
    xy = np.zeros((4, 201, 2))
    r = sensitivity.compare(
        runs_from(xy, np.stack([lead(p) for p in bench])),
        runs_from(xy, np.stack([lead(p) for p in probe])),
        DT,
        20.0,
    )
    ot = r["overtake_time_s"]
    np.testing.assert_allclose(ot["benchmark"], bench, atol=1e-9)
    np.testing.assert_allclose(ot["probe"], [8.0, 9.0, 11.0, 20.0], atol=1e-9)  # censored at the window
    ch = r["overtake_change_s"]
    assert ch["mean_abs"] == pytest.approx((0 + 1 + 3 + 12) / 4)
    assert ch["share_over_0.5"] == 0.75 and ch["share_over_2"] == 0.5
    lo, hi = ch["share_over_2_ci95"]
    assert lo < 0.5 < hi
    assert r["probe_over_benchmark"] == pytest.approx(48.0 / 32.0)


def test_compare_refuses_mismatched_runs():
    a = runs_from(np.zeros((2, 11, 2)), np.zeros((2, 11)))
    b = runs_from(np.zeros((3, 11, 2)), np.zeros((3, 11)))
    with pytest.raises(ValueError, match="expected two equal"):
        sensitivity.compare(a, b, DT, 1.0)


def test_cli_help(help_text):
    text = help_text(sensitivity.main)
    for flag in (
        "--env",
        "--worlds",
        "--starts",
        "--probe",
        "--start-offset-mm",
        "--probe-seed",
        "--solve-limit-ms",
        "--out",
    ):
        assert flag in text


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--worlds", "gpu"], "--worlds 'gpu': expected some of jax, ipopt"),
        (["--starts", "0"], "--starts 0: expected >= 1"),
        (["--gap", "1"], "--gap 1.0: expected 5 <= metres <= 500"),
        (["--duration", "0"], "--duration 0.0: expected 0 < seconds"),
        (["--segments", "1-x"], "--segments '1-x': cannot read '1-x'"),
        (["--segments", "42"], "--segments '42': unknown segment\\(s\\) \\[42\\]"),
        (["--env", "opp_guard.nope=1"], "is not a field of EnvConfig"),
        (["--track", "no_such_track"], "--track 'no_such_track'"),
        (["--start-offset-mm", "0"], "--start-offset-mm 0.0: expected 0 < mm <= 100"),
    ],
)
def test_cli_refuses_bad_input_before_any_work(tmp_path, capsys, argv, words):
    out = tmp_path / "s.json"
    assert sensitivity.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "python -m benchmarks.sensitivity: error:" in err
    assert re.search(words, err), err
    assert not out.exists()


@pytest.mark.slow
def test_jax_world_with_the_gate_shut_is_the_benchmark():
    """The JAX world's rollout from eval's starts (the stand-in solver): a probe whose gate stays shut is the
    benchmark to the bit, and the runs have the documented shapes."""
    from benchmarks import common, standin
    from jaxrace import env as env_lib
    from jaxrace import trackio

    cfg = env_lib.EnvConfig()
    with common.x64():
        track = trackio.load("thunderhill_west")
        keys, xe, xo, _ = sensitivity.eval_starts(
            track, "thunderhill_west", [1, 2], 1, 0, cfg.ego_vehicle, cfg.opp_vehicle
        )
    assert keys == [(1, 0), (2, 0)]
    shut = sensitivity.probe_action(cfg, 1)
    shut[-1] = 0.0  # the raw gate below its knee: g = 0
    runs = sensitivity.jax_world(cfg, track, xe, xo, shut, 6, solve_fn=standin.solve)
    for name in ("benchmark", "probe"):
        assert runs[name]["xy"].shape == (2, 7, 2) and runs[name]["contact"].shape == (2, 6)
        assert np.all(np.isfinite(runs[name]["xy"]))
    np.testing.assert_array_equal(runs["probe"]["xy"], runs["benchmark"]["xy"])
    np.testing.assert_array_equal(runs["probe"]["rel"], runs["benchmark"]["rel"])


def test_divergence_split_along_and_across_the_track():
    """On a straight track along x, a probe that runs 1 mm e^(t / 0.5 s) ahead and 2 cm to the left of the
    benchmark: the along-track part is the exponential, the lateral part the constant 2 cm, never 1 m."""
    from jaxrace import track as track_lib

    n = 2001
    straight = track_lib.from_curvature(np.zeros(n), 1.0, np.full(n, 6.0), np.full(n, 6.0))
    tau, steps, starts = 0.5, 100, 3
    t = np.arange(steps + 1) * DT
    base = np.zeros((starts, steps + 1, 2))
    base[..., 0] = 100.0 + 10.0 * t
    probe = base.copy()
    probe[..., 0] += 1e-3 * np.exp(t / tau)
    probe[..., 1] = 0.02
    rel = np.stack([lead(math.inf, steps)] * starts)
    r = sensitivity.compare(runs_from(base, rel), runs_from(probe, rel), DT, 10.0, track=straight)
    along, across = r["split"]["along"], r["split"]["across"]
    assert along["median_m"]["2"] == pytest.approx(1e-3 * math.exp(2.0 / tau), rel=1e-3)
    assert along["efold_time_s"] == pytest.approx(tau, abs=2 * DT / math.log(100.0))
    assert across["median_m"]["5"] == pytest.approx(0.02, abs=1e-6)
    assert across["efold_time_s"] is None
    assert "| world | along the track" in sensitivity.table(
        {
            "track": "straight",
            "starts": 1,
            "duration_s": 10.0,
            "worlds": {"jax": r},
            "probe_gate": 0.003,
            "probe_seed": 1,
            "env_overrides": [],
            "solve_limit_ms": 5000.0,
        }
    )


def test_start_probe_moves_the_ego_left_by_the_offset():
    """The start probe's starts: each ego a millimetre to the left of eval's (the track's normal), the same
    speed and heading (to the local curvature's change); an offset the edge margin clips is refused."""
    import dataclasses

    from benchmarks import common
    from jaxrace import env as env_lib
    from jaxrace import track as track_lib
    from jaxrace import trackio

    cfg = env_lib.EnvConfig()
    with common.x64():
        track = trackio.load("thunderhill_west")
        _, xe, _, cfgs = sensitivity.eval_starts(
            track, "thunderhill_west", [1, 4], 1, 0, cfg.ego_vehicle, cfg.opp_vehicle
        )
        xp, moved = sensitivity.offset_starts(track, cfgs, xe, cfg.ego_vehicle, cfg.opp_vehicle, 1e-3)
        _, d0 = track_lib.cartesian_to_frenet(track, xe[:, 0], xe[:, 1], None, None)
        _, d1 = track_lib.cartesian_to_frenet(track, xp[:, 0], xp[:, 1], None, None)
        np.testing.assert_allclose(np.asarray(d1) - np.asarray(d0), 1e-3, atol=1e-6)
        np.testing.assert_allclose(xp[:, 2:], xe[:, 2:], rtol=1e-5, atol=1e-9)  # speed, heading, rates
        assert [m[1].ego_offset_m for m in moved] == [c[1].ego_offset_m + 1e-3 for c in cfgs]
        at_edge = [(s, dataclasses.replace(c, ego_offset_m=50.0)) for s, c in cfgs[:1]]
        with pytest.raises(ValueError, match="the edge margin clips it"):
            sensitivity.offset_starts(track, at_edge, xe[:1], cfg.ego_vehicle, cfg.opp_vehicle, 1e-3)

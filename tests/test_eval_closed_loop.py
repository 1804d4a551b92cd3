"""Closed-loop duel: a golden regression run, start states, and the CLI's handling of bad input.

Golden file: ``tests/golden/closed_loop_seg7_benchmark_3s.json`` — 3 s of segment 7 of Thunderhill West with
the benchmark ego and the opponent MPC, solved without time limits (so the run is deterministic, not
load-dependent) in CasADi's virtual machine. Tolerance: 5 cm on positions and progress, 0.02 m/s on speeds,
0.01 rad on angles — far below anything a change of the problem or the simulator produces, well above
round-off differences between BLAS/MUMPS builds. Regenerate after an intended change with

    REGEN_GOLDEN=1 .venv/bin/python -m pytest tests/test_eval_closed_loop.py -k golden
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from eval import closed_loop, controllers, ocp
from jaxrace import track as track_lib
from jaxrace import trackio, vehicle

GOLDEN = Path(__file__).parent / "golden" / "closed_loop_seg7_benchmark_3s.json"
ROOT = Path(__file__).resolve().parents[1]
DETERMINISTIC = ocp.SolverOptions(codegen=False, max_wall_time_s=60.0, init_wall_time_s=60.0)


def _golden_run():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        seg = {g.id: g for g in trackio.load_segments("thunderhill_west")}[7]
        cars = closed_loop.build_cars(track, DETERMINISTIC)
        sim = closed_loop.SimConfig(duration_s=3.0)
        rec = closed_loop.run_duel(cars, controllers.Benchmark(), seg.start_s, sim)
        summary = closed_loop.summarize(rec, cars, sim)
    return rec, summary


def test_closed_loop_matches_golden_run():
    rec, summary = _golden_run()
    got = {
        "x_ego": rec["x_ego"][::5].tolist(),
        "x_opp": rec["x_opp"][::5].tolist(),
        "s_ego": rec["s_ego"][::5].tolist(),
        "s_opp": rec["s_opp"][::5].tolist(),
        "fallbacks_ego": int(rec["fallback_ego"].sum()),
        "fallbacks_opp": int(rec["fallback_opp"].sum()),
        "collisions": summary["collisions"],
    }
    if os.environ.get("REGEN_GOLDEN"):
        GOLDEN.parent.mkdir(exist_ok=True)
        GOLDEN.write_text(json.dumps(got, indent=1) + "\n")
        pytest.skip(f"regenerated {GOLDEN}")
    want = json.loads(GOLDEN.read_text())
    for tag in ("x_ego", "x_opp"):
        g, w = np.asarray(got[tag]), np.asarray(want[tag])
        np.testing.assert_allclose(g[:, :2], w[:, :2], atol=0.05, err_msg=f"{tag} positions")
        np.testing.assert_allclose(g[:, [2, 5, 6]], w[:, [2, 5, 6]], atol=0.01, err_msg=f"{tag} angles/rates")
        np.testing.assert_allclose(g[:, [3, 4]], w[:, [3, 4]], atol=0.02, err_msg=f"{tag} speeds")
        np.testing.assert_allclose(g[:, 7], w[:, 7], atol=0.05, err_msg=f"{tag} acceleration")
    np.testing.assert_allclose(got["s_ego"], want["s_ego"], atol=0.05)
    np.testing.assert_allclose(got["s_opp"], want["s_opp"], atol=0.05)
    for k in ("fallbacks_ego", "fallbacks_opp", "collisions"):
        assert got[k] == want[k], k
    # Sanity independent of the golden file: both cars drive forward at racing speed, without time limits
    # no solve fails, and the record has one entry per control interval.
    assert rec["s_ego"][-1] > 40.0 and rec["s_opp"][-1] > 25.0
    assert rec["fallback_ego"].sum() == 0 and rec["fallback_opp"].sum() == 0
    assert rec["x_ego"].shape == (31, 8) and rec["plan_ego"].shape == (30, 31, 2)


def test_start_states_are_steady_and_documented():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        cars_vp = vehicle.ego_params(), vehicle.opponent_params()
        start = closed_loop.StartConfig()
        for seg in trackio.load_segments("thunderhill_west"):
            xe, xo = closed_loop.start_states(track, seg.start_s, *cars_vp, start)
            fe, fo = closed_loop.frenet(track, xe), closed_loop.frenet(track, xo)
            gap = float(track_lib.delta_s(track, fe["s"], fo["s"]))
            assert gap == pytest.approx(start.gap_m, abs=0.05)
            assert abs(fe["d"]) < 0.01 and abs(fo["d"] - start.opp_offset_m) < 0.01
            assert xe[3] == xo[3] <= start.speed
            # steady cornering: lateral and yaw accelerations vanish at the start
            for x, vp in zip((xe, xo), cars_vp):
                f = vehicle.dynamics(x, np.zeros(2), vp)
                assert abs(f[4]) < 1e-6 and abs(f[5]) < 1e-6


def test_drive_alone_starts_where_asked_and_reports_distance_and_states():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        vp = vehicle.ego_params()
        start_s = 1000.0
        hold = lambda x, u, t: np.zeros(2)  # noqa: E731  (steady cornering, held)
        r = closed_loop.drive_alone(track, vp, hold, float("inf"), max_time_s=1.0, start_s=start_s)
        assert r["steps"] == 10 and r["x"].shape == (11, 8) and np.array_equal(r["xy"], r["x"][:, :2])
        f0 = closed_loop.frenet(track, r["x"][0])
        assert f0["s"] == pytest.approx(start_s, abs=0.05) and abs(f0["d"]) < 0.01
        speed = closed_loop.start_speed(track, start_s)
        assert r["x"][0, 3] == pytest.approx(speed)
        assert r["distance_m"] == pytest.approx(speed * 1.0, rel=0.02)  # ~constant speed for 1 s
        assert np.isnan(r["time_s"])  # never covered an infinite distance
        short = closed_loop.drive_alone(track, vp, hold, 5.0, max_time_s=1.0, start_s=start_s)
        assert short["distance_m"] >= 5.0 and 0.0 < short["time_s"] <= 5.0 / speed + 0.1


# --- CLI -----------------------------------------------------------------------------------------------------


def _cli(*args, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "eval", *args, "--out", str(out), "--no-laps", "--no-plots"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return proc, out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--segments", "12"), "unknown segment"),
        (("--segments", "3-x"), "cannot read"),
        (("--track", "nurburgring_nordschleife"), "unknown track"),
        (("--controllers", "benchmark,mystery"), "unknown"),
        (("--controllers", "proposed", "--policy", "no/such/policy.npz"), "policy"),
        (("--solve-limit-ms", "0"), "--solve-limit-ms 0.0: expected a positive"),
    ],
)
def test_bad_cli_input_exits_nonzero_and_writes_nothing(args, message, tmp_path, capsys):
    """``eval.__main__.main`` in this process (the entry point's own subprocess runs in the corrupt-policy and
    ``--help`` tests): exit status 2 and a message naming the input, raised as nothing, written as nothing."""
    from eval import __main__ as eval_main

    out = tmp_path / "out"
    x64 = jax.config.jax_enable_x64  # main switches float64 on for the closed loop
    try:
        rc = eval_main.main([*args, "--out", str(out), "--no-laps", "--no-plots"])
    finally:
        jax.config.update("jax_enable_x64", x64)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err, err
    assert "Traceback" not in err  # no traceback printed, even one that was caught
    assert not out.exists()
    assert not any(tmp_path.iterdir())  # no temporary folder left behind either


def test_corrupt_policy_file_exits_nonzero(tmp_path):
    bad = tmp_path / "policy.npz"
    bad.write_bytes(b"this is not a policy")
    proc, out = _cli("--controllers", "proposed", "--policy", str(bad), tmp_path=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "policy" in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()
    assert "warp" not in proc.stdout  # brax imported; mujoco's "Failed to import warp" lines silenced


def test_help_lists_every_option():
    proc = subprocess.run(
        [sys.executable, "-m", "eval", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0
    for flag in (
        "--segments",
        "--controllers",
        "--duration",
        "--track",
        "--policy",
        "--out",
        "--workers",
        "--seed",
        "--solve-limit-ms",
    ):
        assert flag in proc.stdout


def test_solve_limit_option_sets_the_solver_bound():
    assert closed_loop.solver_options().max_wall_time_s == pytest.approx(0.1)  # the paper's interval
    opts = closed_loop.solver_options(250.0)
    assert opts.max_wall_time_s == pytest.approx(0.25) and opts.limit_clock == "cpu"


def test_hold_inside_puts_the_points_on_the_inside_of_the_next_corner():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        vp, cfg = vehicle.ego_params(), closed_loop.mpc.ego_config()
        ctrl = controllers.HoldInside(track, vp, cfg)
        for seg in trackio.load_segments("thunderhill_west"):
            x = closed_loop.steady_state(track, seg.entry_s - 60.0, 0.0, 20.0, vp)
            fr = closed_loop.frenet(track, x)
            _, peak = controllers._next_corner_sign(track, fr["s"], 150.0, 0.004)
            refs = ctrl.references(x, fr, fr)
            assert refs["ref"].shape == (cfg.num_refs, 5)
            inside = np.sign(float(peak))  # + left bend: inside is d > 0
            assert np.all(inside * refs["d"] > 1.0), (seg.id, refs["d"])
            # within the usable width and ahead of the car, through the same mapping the policy uses
            assert np.all(refs["d"] <= fr["w_left"] + 1.0) and np.all(-refs["d"] <= fr["w_right"] + 1.0)
            assert np.all(refs["s"] > fr["s"])


def test_average_is_over_the_segments_where_the_benchmark_is_overtaken(tmp_path):
    from eval import report

    def run(seg, ctrl, ot, overtaken):
        stats = {"mean": 10.0 * seg, "std": 1.0, "max": 20.0, "p99": 19.0}
        return {
            "segment": seg,
            "controller": ctrl,
            "overtake_time_s": ot,
            "overtaken": overtaken,
            "opponent_distance_m": 500.0 + seg,
            "front_tire_utilization_pct": 80.0,
            "solve_ms": stats,
            "solve_ms_opponent": stats,
            "collisions": 0,
            "off_track_steps": seg,
            "fallbacks": 1,
            "fallbacks_opponent": 0,
            "min_gap_m": 3.0,
        }

    runs = [run(1, "benchmark", 20.0, False), run(2, "benchmark", 6.0, True), run(3, "benchmark", 8.0, True)]
    runs += [run(s, "hold_inside", 20.0, False) for s in (1, 2, 3)]
    segs, rule = report.average_segments(runs, [1, 2, 3])
    assert segs == [2, 3] and "overtaken" in rule
    avg = report.average(runs, "benchmark", segs)
    assert avg["overtake_time_s"] == pytest.approx(7.0)
    assert avg["solve_ms"]["mean"] == pytest.approx(25.0)
    assert report.average(runs, "hold_inside", segs)["opponent_distance_m"] == pytest.approx(502.5)
    # never overtaken: the average falls back to every segment and says so
    segs, rule = report.average_segments([r for r in runs if r["segment"] == 1], [1])
    assert segs == [1] and "never" in rule
    # atomic output: an exception inside the block leaves no trace; success replaces the old folder
    out = tmp_path / "out"
    with pytest.raises(RuntimeError), report.write_atomically(out) as tmp:
        (tmp / "half.json").write_text("{")
        raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    out.mkdir()
    (out / "old.txt").write_text("old")
    with report.write_atomically(out) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_fallback_statuses_and_timed_out_iterates_are_counted_per_run_and_reported():
    from eval import report

    fell_back = np.array([False, True, True, False, True])
    status = ["Solve_Succeeded", "Maximum_CpuTime_Exceeded", "Maximum_CpuTime_Exceeded", "x", "y/neutral"]
    record = {"fallback_ego": fell_back, "status_ego": status}
    counts = closed_loop.fallback_statuses(record, "ego")
    assert counts == {"Maximum_CpuTime_Exceeded": 2, "y/neutral": 1}
    assert sum(counts.values()) == int(fell_back.sum())  # they explain every fallback the run counts
    with pytest.raises(ValueError, match="status_ego"):
        closed_loop.fallback_statuses({**record, "status_ego": status[:3]}, "ego")

    stats = {"mean": 30.0, "std": 1.0, "max": 90.0, "p99": 80.0}
    runs = [
        {
            "segment": seg,
            "controller": "benchmark",
            "overtake_time_s": 5.0,
            "overtaken": True,
            "opponent_distance_m": 500.0,
            "front_tire_utilization_pct": 70.0,
            "solve_ms": stats,
            "solve_ms_opponent": stats,
            "collisions": 0,
            "off_track_steps": 0,
            "fallbacks": sum(fb.values()),
            "fallbacks_opponent": 0,
            "min_gap_m": 3.0,
            "fallback_status": fb,
            "fallback_status_opponent": {},
            "steps": 200,
            "partial": seg * 5,
            "partial_opponent": 1,
        }
        for seg, fb in ((1, {"Maximum_CpuTime_Exceeded": 3}), (2, {"Maximum_CpuTime_Exceeded": 1, "z": 2}))
    ]
    avg = report.average(runs, "benchmark", [1, 2])
    assert avg["fallback_status_total"] == {"Maximum_CpuTime_Exceeded": 4, "z": 2}
    assert avg["fallback_status_opponent_total"] == {}
    summary = {
        "track": "t",
        "duration_s": 20.0,
        "segments": [1, 2],
        "controllers": ["benchmark"],
        "runs": runs,
        "average": {"benchmark": avg},
        "average_segments": [1, 2],
        "average_rule": "r",
        "metric_config": {"ds_pass": 4.77, "t_hold": 1.0},
    }
    table = report.table_md(summary)
    assert (
        "- Bench., ego: Maximum_CpuTime_Exceeded 4 (1.0 % of 400 steps), z 2 (0.5 % of 400 steps)." in table
    )
    assert "- Bench., opponent: none." in table
    # the applied iterates of out-of-budget solves are counted apart from the fallbacks
    assert avg["partial"] == 7.5 and avg["partial_opponent"] == 1.0
    assert "| 1 | 0 | Bench. | yes | 0 (—) | 0 | 3/0 | 5/1 |" in table
    assert (
        "- Bench.: timed-out iterates applied, ego 15 (3.8 % of 400 steps), opponent 2 (0.5 % of 400 steps)."
        in table
    )


def test_gate0_is_the_benchmark_bit_for_bit_and_zero_is_next_to_it():
    """``gate0`` runs the committed policy and closes its gate: the ego must solve the benchmark's NLP with
    the benchmark's parameters at every step, so without time limits the two runs are identical to the bit.
    ``zero`` (action 0, the gate open) solves the benchmark, then again with J_ref's points on that solution:
    J_ref and its gradient vanish there, so the guided solve stays at the benchmark's optimum up to IPOPT's
    tolerance. With the points on the shifted previous plan instead (the policies' older nominal), J_ref
    anchors the plan to the old one and the run departs from the benchmark's."""
    from jaxrace import references

    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        seg = {g.id: g for g in trackio.load_segments("thunderhill_west")}[7]
        cars = closed_loop.build_cars(track, DETERMINISTIC)
        sim = closed_loop.SimConfig(duration_s=0.5)
        ctrls = {name: closed_loop.make_controller(name, cars) for name in ("benchmark", "gate0", "zero")}
        ctrls["zero_plan"] = controllers.FixedAction(
            "zero_plan", track, cars.vp_ego, cars.cfg_ego, ref_cfg=references.ReferenceConfig(nominal="plan")
        )
        runs = {name: closed_loop.run_duel(cars, c, seg.start_s, sim) for name, c in ctrls.items()}
    for key in ("x_ego", "x_opp", "u_ego", "u_opp", "plan_ego", "iters_ego", "iters_opp"):
        assert np.array_equal(runs["benchmark"][key], runs["gate0"][key]), key
    assert np.all(np.isnan(runs["gate0"]["ref_xy"]))  # no points reach the solver
    zero, bench = runs["zero"], runs["benchmark"]
    assert np.all(np.isfinite(zero["ref_xy"]))
    assert np.all(zero["iters_ego"][1:] > bench["iters_ego"][1:])  # two solves per step
    assert not np.any(zero["guided_failed_ego"])
    assert np.abs(zero["x_ego"][:, :2] - bench["x_ego"][:, :2]).max() < 0.01  # [m], after 0.5 s
    plan = runs["zero_plan"]
    assert (
        np.abs(plan["x_ego"][:, :2] - bench["x_ego"][:, :2]).max()
        > 10 * np.abs(zero["x_ego"][:, :2] - bench["x_ego"][:, :2]).max()
    )


def test_the_loop_refuses_an_mpc_planning_with_another_interval():
    from jaxrace import mpc

    closed_loop.SimConfig().check(mpc.ego_config(), mpc.opponent_config())
    with pytest.raises(ValueError, match=r"SimConfig.dt=0.05 s differs .* MPCConfig.dt=0.1 s"):
        closed_loop.SimConfig(dt=0.05).check(mpc.ego_config())

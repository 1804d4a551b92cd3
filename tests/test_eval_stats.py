"""Several starts per segment (:mod:`eval.starts`), paired statistics (:mod:`eval.stats`) and the CLI's
output-folder and interrupt rules of ``python -m eval``."""

import dataclasses
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from eval import closed_loop, report, starts, stats
from jaxrace import cli, trackio, vehicle
from jaxrace import track as track_lib

ROOT = Path(__file__).resolve().parents[1]


# --- starts --------------------------------------------------------------------------------------------------


def test_start_zero_is_the_nominal_start_and_the_draw_is_deterministic_and_in_range():
    nominal = closed_loop.StartConfig()
    assert starts.draw(0, 7, 0) == nominal and starts.draw(123, 3, 0) == nominal
    ranges = starts.StartPerturbation()
    seen = []
    for seed in (0, 1):
        for seg in range(1, 10):
            for k in range(1, 6):
                a, b = starts.draw(seed, seg, k), starts.draw(seed, seg, k)
                assert a == b  # deterministic for (seed, segment, start)
                assert abs(a.gap_m - nominal.gap_m) <= ranges.gap_m
                assert (
                    abs(a.ego_offset_m) <= ranges.ego_offset_m and abs(a.opp_offset_m) <= ranges.opp_offset_m
                )
                assert abs(a.ego_speed_delta) <= ranges.ego_speed_mps
                assert abs(a.opp_speed_delta) <= ranges.opp_speed_mps
                assert (a.speed, a.lat_accel_max, a.lookahead_m) == (25.0, 8.0, 40.0)
                seen.append(dataclasses.astuple(a))
    assert len(set(seen)) == len(seen)  # no two starts alike
    assert starts.draw(0, 5, 2) != starts.draw(1, 5, 2)  # the seed selects the draw
    with pytest.raises(ValueError, match="start index -1"):
        starts.draw(0, 1, -1)
    # the spread covers the ranges (not a degenerate draw)
    gaps = np.array([s[1] for s in seen])
    assert gaps.min() < 11.0 and gaps.max() > 19.0


def test_perturbed_start_states_follow_the_draw_and_stay_on_track():
    with jax.enable_x64(True):
        track = trackio.load("thunderhill_west")
        vp_e, vp_o = vehicle.ego_params(), vehicle.opponent_params()
        for seg in trackio.load_segments("thunderhill_west")[::3]:
            for k in (1, 2):
                cfg = starts.draw(0, seg.id, k)
                xe, xo = closed_loop.start_states(track, seg.start_s, vp_e, vp_o, cfg)
                fe, fo = closed_loop.frenet(track, xe), closed_loop.frenet(track, xo)
                assert float(track_lib.delta_s(track, fe["s"], fo["s"])) == pytest.approx(cfg.gap_m, abs=0.05)
                for fr, want, vp in ((fe, cfg.ego_offset_m, vp_e), (fo, cfg.opp_offset_m, vp_o)):
                    room = 0.5 * vp.width + cfg.offset_margin_m
                    assert -(fr["w_right"] - room) - 0.01 <= fr["d"] <= fr["w_left"] - room + 0.01
                    assert abs(fr["d"]) <= abs(want) + 0.01
                cap = closed_loop._speed_cap(track, seg.start_s, cfg)
                v0 = closed_loop.start_speed(track, seg.start_s, cfg)
                assert xe[3] == pytest.approx(min(v0 + cfg.ego_speed_delta, cap))
                assert xo[3] == pytest.approx(min(v0 + cfg.opp_speed_delta, cap))


# --- statistics ----------------------------------------------------------------------------------------------


def test_bootstrap_interval_covers_the_true_ratio_of_a_synthetic_paired_sample():
    """Paired samples with a known ratio of means (1.5): the 95 % interval covers it in about 95 % of
    repetitions (checked over 200 repetitions: at least 88 %), and it narrows with more pairs."""
    rng = np.random.default_rng(0)
    covered, widths = 0, {}
    for rep in range(200):
        base = rng.uniform(4.0, 16.0, size=15)  # segment-to-segment spread
        den = base + rng.normal(0.0, 1.0, size=15)
        num = 1.5 * base + rng.normal(0.0, 1.5, size=15)
        lo, hi = stats.bootstrap_ratio_ci(num, den, samples=2000, seed=rep)
        covered += lo <= 1.5 <= hi
        widths.setdefault(15, []).append(hi - lo)
    assert covered >= 176, covered
    base = rng.uniform(4.0, 16.0, size=120)
    lo, hi = stats.bootstrap_ratio_ci(1.5 * base + rng.normal(0, 1.5, 120), base, samples=2000)
    assert hi - lo < np.median(widths[15]) / 2
    # deterministic for a seed; a single pair gives its ratio; bad shapes are refused
    a = stats.bootstrap_ratio_ci(num, den, seed=3)
    assert a == stats.bootstrap_ratio_ci(num, den, seed=3)
    assert stats.bootstrap_ratio_ci(np.array([3.0]), np.array([2.0])) == (1.5, 1.5)
    with pytest.raises(ValueError, match="paired samples"):
        stats.bootstrap_ratio_ci(np.ones(3), np.ones(2))


def _run(seg, start, ctrl, ot, overtaken=True):
    return {"segment": seg, "start": start, "controller": ctrl, "overtake_time_s": ot, "overtaken": overtaken}


def test_paired_ratios_over_the_benchmarks_overtaken_runs_and_segments_5_to_9():
    runs = []
    for seg in (1, 5, 6):
        for k in (0, 1, 2):
            bench_passed = not (seg == 1 and k == 0)
            runs.append(_run(seg, k, "benchmark", 8.0 if bench_passed else 20.0, bench_passed))
            runs.append(_run(seg, k, "proposed", 12.0 if seg != 6 else 20.0, seg != 6))
    r = stats.ratios_vs_benchmark(runs, ["benchmark", "proposed"], seed=0)["proposed"]
    over = r["overtaken_segments"]
    assert over["num_runs"] == 8 and over["segments"] == [1, 5, 6]
    assert over["mean"] == pytest.approx((2 * 12 + 3 * 12 + 3 * 20) / (8 * 8.0))
    assert over["ci95"][0] <= over["mean"] <= over["ci95"][1]
    assert over["censored"] == {"controller": 3, "benchmark": 0}
    paper = r["paper_segments_5_9"]
    assert paper["segments"] == [5, 6] and paper["num_runs"] == 6
    assert paper["mean"] == pytest.approx((3 * 12 + 3 * 20) / (6 * 8.0))
    # every pair, the benchmark's censored run included: no selection on an outcome
    every = r["all_runs"]
    assert every["num_runs"] == 9 and every["segments"] == [1, 5, 6]
    assert every["mean"] == pytest.approx((6 * 12 + 3 * 20) / (8 * 8.0 + 20.0))
    assert every["censored"] == {"controller": 3, "benchmark": 1}
    # without the benchmark there is no ratio; an empty selection is NaN, not an error
    assert stats.ratios_vs_benchmark(runs, ["proposed"]) == {}
    empty = stats.paired_ratio([])
    assert empty["num_runs"] == 0 and np.isnan(empty["mean"])
    # the Avg rows average exactly the benchmark's overtaken runs
    keys, segs, rule = report.average_runs([{**x, "opponent_distance_m": 1.0} for x in runs], [1, 5, 6])
    assert (1, 0) not in keys and len(keys) == 8 and segs == [1, 5, 6] and "overtaken" in rule


def test_per_segment_statistics():
    runs = [
        {**_run(5, k, "benchmark", ot), "solve_ms": {"mean": 10.0 * (k + 1)}}
        for k, ot in enumerate((6.0, 8.0, 10.0))
    ]
    ps = stats.per_segment(runs, ["benchmark"], ("overtake_time_s", "solve_ms", "overtaken", "absent"))
    assert ps["benchmark"]["5"]["overtake_time_s"] == {"mean": 8.0, "std": pytest.approx(2.0), "n": 3}
    assert ps["benchmark"]["5"]["solve_ms"]["mean"] == pytest.approx(20.0)
    assert ps["benchmark"]["5"]["overtaken"]["mean"] == 1.0 and "absent" not in ps["benchmark"]["5"]


# --- output folders and interrupts ---------------------------------------------------------------------------


def test_out_dir_rules(tmp_path):
    user = tmp_path / "mine"
    (user / "sub").mkdir(parents=True)
    (user / "important.txt").write_text("keep")
    with pytest.raises(cli.UsageError, match="not a jaxrace output folder"):
        cli.check_out_dir(user, "eval")
    with pytest.raises(cli.UsageError, match="not a jaxrace output folder"):
        cli.check_out_dir(user, "eval", force=True)  # --force never replaces a user's folder
    with pytest.raises(cli.UsageError, match="existing file"):
        cli.check_out_dir(user / "important.txt", "eval")
    assert (user / "important.txt").read_text() == "keep" and (user / "sub").is_dir()
    # absent, empty, own output: fine; another tool's output: only with --force
    assert cli.check_out_dir(tmp_path / "new" / "deeper", "eval") == tmp_path / "new" / "deeper"
    (tmp_path / "empty").mkdir()
    cli.check_out_dir(tmp_path / "empty", "eval")
    own = tmp_path / "own"
    own.mkdir()
    cli.write_marker(own, "eval")
    (own / "summary.json").write_text("{}")
    cli.check_out_dir(own, "eval")
    with pytest.raises(cli.UsageError, match="output of 'python -m eval'.*--force"):
        cli.check_out_dir(own, "bench")
    cli.check_out_dir(own, "bench", force=True)
    assert cli.read_marker(own)["tool"] == "eval"
    assert not list(tmp_path.glob("**/.jaxrace-probe-*"))  # the write probes leave nothing


def _eval(*args, cwd=ROOT, timeout=60):
    return subprocess.run(
        [sys.executable, "-m", "eval", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


def test_eval_refuses_a_foreign_out_folder_at_once_and_deletes_nothing(tmp_path):
    user = tmp_path / "mine"
    (user / "sub").mkdir(parents=True)
    (user / "sub" / "ckpt.bin").write_bytes(b"\0" * 10)
    (user / "important.txt").write_text("keep")
    for extra in ((), ("--force",)):
        t0 = time.perf_counter()
        proc = _eval("--segments", "7", "--out", str(user), *extra)
        assert time.perf_counter() - t0 < 5.0  # before JAX or CasADi load
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.startswith("python -m eval: error: --out") and proc.stderr.count("\n") == 1
        assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in user.rglob("*")) == ["ckpt.bin", "important.txt", "sub"]
    proc = _eval("--starts", "0", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2 and "--starts 0" in proc.stderr and not (tmp_path / "x").exists()


def test_eval_finds_the_committed_policy_from_any_folder(tmp_path):
    from eval import registry

    assert Path(registry.DEFAULT_POLICY).is_file() and Path(registry.DEFAULT_POLICY).is_absolute()
    # asked for by name with a missing file: an error, not a note
    proc = _eval(
        "--controllers", "proposed", "--policy", "nope.npz", "--out", str(tmp_path / "o"), cwd=tmp_path
    )
    assert proc.returncode == 2 and "--policy 'nope.npz': no such file" in proc.stderr


def test_sigint_stops_eval_within_seconds_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "eval", "--segments", "7", "--controllers", "benchmark", "--duration", "20",
         "--no-laps", "--no-plots", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(8.0)  # inside the imports, the compile or the first solves
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert time.perf_counter() - t0 < 5.0
    assert proc.returncode == 130, err
    assert "python -m eval: interrupted (SIGINT)" in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_schema_documented_keys_are_written(tmp_path):
    """A short paired run (2 starts, 2 controllers, 1.5 s) writes the documented summary keys."""
    out = tmp_path / "out"
    args = ["--segments", "7", "--controllers", "benchmark,hold_inside", "--starts", "2", "--duration", "1.5"]
    proc = _eval(*args, "--no-laps", "--out", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["starts"] == 2 and s["schema"] == report.SCHEMA_VERSION
    assert [(r["segment"], r["start"], r["controller"]) for r in s["runs"]] == [
        (7, 0, "benchmark"), (7, 0, "hold_inside"), (7, 1, "benchmark"), (7, 1, "hold_inside")
    ]  # fmt: skip
    assert s["runs"][2]["start_perturbation"] == starts.describe(starts.draw(0, 7, 1))
    for key in ("overtaken_segments", "paper_segments_5_9", "all_runs"):
        q = s["ratio_vs_benchmark"]["hold_inside"][key]
        assert set(q) >= {"mean", "ci95", "segments", "num_runs", "censored"}
    assert s["per_segment"]["benchmark"]["7"]["overtake_time_s"]["n"] == 2
    assert cli.read_marker(out)["tool"] == "eval"
    for png in ("overtake_times.png", "duel_seg7.png", "solve_time_hist.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    assert (out / "records" / "seg7_start1_hold_inside.npz").is_file()
    assert "| 7 | 1 | Inside |" in (out / "table.md").read_text()
    # a second run replaces its own output without --force
    proc = _eval(*args[:4], "--duration", "0.5", "--no-laps", "--no-plots", "--out", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "summary.json").read_text())["duration_s"] == 0.5


def test_a_malformed_circuit_gets_the_validators_one_line_error(tmp_path, capsys):
    from eval import __main__ as eval_main

    bad = tmp_path / "bad.csv"
    bad.write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n1,0,5,abc\n")
    x64 = jax.config.jax_enable_x64
    try:
        rc = eval_main.main(["--track", str(bad), "--out", str(tmp_path / "out"), "--no-laps"])
    finally:
        jax.config.update("jax_enable_x64", x64)
    err = capsys.readouterr().err
    assert rc == 2 and "line 3: column w_tr_left_m is 'abc', not a number" in err, err
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()

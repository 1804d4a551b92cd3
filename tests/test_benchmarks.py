"""Tests of ``python -m benchmarks``: the CLI and its errors, the report helpers against hand-made inputs, the
naive Opti formulation against the tuned NLP (same objective), and an end-to-end smoke run that must produce
every key of the issue-5 layout with a finite value (not any speed). The ``--quick`` run (real MPCs, minutes)
is the slow tier."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import casadi as ca
import jax
import numpy as np
import pytest

from benchmarks import __main__ as bench_main
from benchmarks import config, fidelity, opti_mpc, reliability, report, standin
from eval import ocp
from jaxrace import cli, mpc, vehicle

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# --------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------


def test_help_lists_modes_and_documented_flags(help_text):
    out = help_text(bench_main.main)
    for flag in ("--quick", "--smoke", "--out", "--num_envs", "--naive_every", "--fidelity_states"):
        assert flag in out
    assert "peak RSS" in out or "training run" in out  # help texts come from the Attributes: docstring


def test_modes_and_overrides():
    full, quick = config.parse_args([]), config.parse_args(["--quick"])
    assert full.num_envs == quick.num_envs == (1, 64, 256, 1024)  # every key is measured in every mode
    assert full.out == "results/bench" and full.memory_replay_size == 1_000_000
    assert full.memory_num_envs == 256 and full.solve_steps == 200 and full.fidelity_states >= 500
    assert quick.solve_steps < full.solve_steps and quick.fidelity_states < full.fidelity_states
    cfg = config.parse_args(["--quick", "--out", "x", "--sections", "memory", "--no-codegen"])
    assert cfg.mode == "quick" and cfg.out == "x" and cfg.sections == ("memory",) and cfg.codegen is False
    assert (
        full.solve_limit_ms == 100.0
        and config.parse_args(["--solve_limit_ms", "300"]).solve_limit_ms == 300.0
    )
    assert full.fault_rates == quick.fault_rates == (0.0, 0.1, 0.3, 0.5)
    assert full.fault_duration_s == 20.0 and quick.fault_duration_s < full.fault_duration_s
    assert full.soak_envs == 256 and quick.soak_steps < full.soak_steps
    assert config.parse_args(["--fault_rates", "0", "0.2"]).fault_rates == (0.0, 0.2)


def test_jax_env_makes_the_fidelity_sections_jax_mpc():
    """``--jax_env``: the fidelity section's JAX MPC is the training env's with those replacements (its solver,
    also under ``--jax_solver ipm``, and its chained solves per step)."""
    from benchmarks import fidelity

    argv = ["--jax_env", "ego_solver.step_blend=0.5", "ego_guided_solves=3"]
    cfg = config.parse_args(argv)
    assert cfg.jax_env == ("ego_solver.step_blend=0.5", "ego_guided_solves=3")
    assert fidelity.jax_solver_config(cfg).step_blend == 0.5
    ipm = fidelity.jax_solver_config(config.parse_args([*argv, "--jax_solver", "ipm"]))
    assert ipm.step_blend == 0.5 and ipm.qp_solver == "ipm"
    env_cfg = config.jax_env_config(cfg)
    assert (
        env_cfg.ego_guided_solves == 3
        and env_cfg.ego_solves_per_step
        == config.jax_env_config(config.parse_args([])).ego_solves_per_step + 2
    )
    assert fidelity.jax_solver_config(config.parse_args([])).step_blend == 0.0


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--sections", "speed"], "--sections"),
        (["--num_envs", "1", "2", "--jax_steps", "3"], "--jax_steps"),
        (["--naive_every", "0"], "--naive_every"),
        (["--controller", "proposed"], "--controller"),
        (["--mode", "full", "--quick"], "--mode"),
        (["--solve_limit_ms", "0"], "--solve_limit_ms"),
        (["--jax_duel_world", "eval"], "--jax_duel_world"),
        (["--track", "nope"], "--track 'nope': no such shipped track; expected one of"),
        (["--segment", "99"], "--segment 99: thunderhill_west has segments [1,"),
        (["--jax_duel_segments", "1", "42"], "has no segment [42]"),
        (["--fault_rates", "0", "1"], "--fault_rates [0.0, 1.0]: expected one or more fractions in [0, 1)"),
        (["--fault_duration_s", "0.1"], "--fault_duration_s must be >= 0.2 s"),
        (["--fault_segment", "42"], "--fault_segment 42: thunderhill_west has segments [1,"),
        (["--sections", "reliability", "--segment", "42"], "--segment 42: thunderhill_west has segments"),
        (["--soak_envs", "0"], "--soak_envs must be >= 1"),
        (
            ["--jax_env", "ego_solver.bogus=1"],
            "--jax_env 'ego_solver.bogus=1': 'ego_solver.bogus' is not a field",
        ),
        (["--jax_env", "ego_guided_solves"], "--jax_env 'ego_guided_solves': expected FIELD=VALUE"),
        (["--jax_env", "ego_solver.step_blend=-1"], "--jax_env: SolverConfig.step_blend must be >= 0"),
        (["--bogus"], "unrecognized arguments: --bogus"),
        (["--num_envs", "x"], "argument --num_envs: invalid int value: 'x'"),
    ],
)
def test_bad_input_names_the_flag(argv, flag, capsys, tmp_path):
    out = tmp_path / "out"
    assert bench_main.main(["--smoke", "--out", str(out), *argv]) == bench_main.EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert err.startswith("python -m benchmarks: error: ") and flag in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_out_folder_is_checked_before_the_work(tmp_path):
    """``--out`` by jaxrace.cli's rules, in a fraction of the run's first second: no JAX loaded."""
    (tmp_path / "a_file").write_text("x")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    other = tmp_path / "eval_out"
    other.mkdir()
    cli.write_marker(other, "eval")
    for out, message in (
        (tmp_path / "a_file", "is an existing file, not a folder"),
        (mine, "is not a jaxrace output folder"),
        (other, "holds the output of 'python -m eval'"),
    ):
        code = (
            "import sys\nfrom benchmarks import __main__ as m\n"
            f"rc = m.main(['--smoke', '--out', {str(out)!r}])\n"
            "print(rc, 'jax' in sys.modules)\n"
        )
        proc = subprocess.run(
            [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
        )
        assert proc.stdout.split() == ["2", "False"], proc.stderr
        assert (
            proc.stderr.startswith(f"python -m benchmarks: error: --out {str(out)!r}")
            and message in proc.stderr
        )
    assert (mine / "thesis.tex").read_text() == "precious"
    # The benchmark's own folders, marked or written before folders were marked, are accepted.
    ours = tmp_path / "ours"
    config.prepare_out(ours)
    assert cli.read_marker(ours)["tool"] == "bench" and config.check_out(ours) == ours
    older = tmp_path / "older"
    older.mkdir()
    (older / "summary.json").write_text('{"run": {"mode": "full"}}')
    (older / "table.md").write_text("# Benchmarks")
    assert config.check_out(older) == older
    (older / "notes.txt").write_text("mine")
    with pytest.raises(cli.UsageError, match="is not a jaxrace output folder"):
        config.check_out(older)


def test_a_failed_section_is_named_and_fails_the_run(tmp_path, monkeypatch, capsys):
    from benchmarks import memory

    def broken(_handle):
        raise RuntimeError("the training child exited with 1")

    monkeypatch.setattr(memory, "start", lambda cfg: {"proc": None, "tmp": None})
    monkeypatch.setattr(memory, "finish", broken)
    out = tmp_path / "bench"
    assert bench_main.main(["--smoke", "--sections", "memory", "--out", str(out)]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed_sections"] == {"memory": "RuntimeError: the training child exited with 1"}
    assert summary["run"]["errors"] == ["memory"] and summary["memory"]["error"].startswith("RuntimeError")
    md = (out / "table.md").read_text().splitlines()
    assert md[2].startswith("**FAILED SECTIONS (1)") and "`memory`: RuntimeError: the training child" in md[2]
    assert "sections failed: {'memory':" in capsys.readouterr().err
    assert cli.read_marker(out)["tool"] == "bench"


def test_interrupt_note_says_what_the_folder_holds():
    assert bench_main.interrupt_note({}) == "nothing was written"
    assert "holds no results yet" in bench_main.interrupt_note({"out": "o"})
    note = bench_main.interrupt_note({"out": "o", "saved": ["throughput", "solve_time"]})
    assert (
        note
        == "o/summary.json and table.md hold the sections finished before the stop (throughput, solve_time)"
    )


def test_sigterm_stops_the_benchmark_at_once(tmp_path):
    out = tmp_path / "bench"
    logs = tmp_path / "stderr"
    with open(logs, "w") as se:
        cmd = [sys.executable, "-m", "benchmarks", "--smoke", "--sections", "throughput", "--out", str(out)]
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=se)
        try:
            deadline = time.time() + 120
            while "== throughput" not in logs.read_text():
                assert proc.poll() is None and time.time() < deadline, logs.read_text()[-2000:]
                time.sleep(0.2)
            sent = time.time()
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
            stopped_s = time.time() - sent
        finally:
            if proc.poll() is None:
                proc.kill()
    err = logs.read_text()
    assert proc.returncode == 143 and stopped_s < 10, err[-2000:]
    assert err.strip().splitlines()[-1] == (
        f"python -m benchmarks: interrupted (SIGTERM); {out} holds no results yet (no section had finished)"
    )
    assert cli.read_marker(out)["tool"] == "bench"


# --------------------------------------------------------------------------------------------------------
# Report helpers
# --------------------------------------------------------------------------------------------------------


def _complete_summary():
    times = dict.fromkeys(report.TIME_KEYS, 1.0)
    return {
        "machine": {"cpu": "x", "cores": 2, "python": "3", "jax": "0", "casadi": "3", "device": "cpu"},
        "throughput": {
            "jax_env_steps_per_s": {"1": 1.0, "64": 2.0, "256": 3.0, "1024": 4.0},
            "compile_s": {"1": 1.0, "64": 2.0, "256": 3.0, "1024": 4.0},
            "casadi_loop_env_steps_per_s": 0.5,
            "ratio_jax_best_over_casadi": 8.0,
            "env": {
                n: {"steps_per_s": 2.0, "flops_per_step": 3e7, "gflops": 0.06, "compile_s": 2.0}
                for n in ("1", "64", "256", "1024")
            },
            "roofline_gflops": 20.0,
        },
        "solve_time": {
            "tuned": times,
            "naive": dict(times),
            "fatrop": dict(times),
            "ratio_naive_over_tuned": 3,
        },
        "fidelity": {
            "first_input_abs_diff": {"steer_rate": 0.0, "jerk": 0.1},
            "pred_rms_m": 0.1,
            "cost_gap_pct": -0.5,
            "lap_time_diff_pct": 1.0,
            "max_path_dev_m": 0.5,
        },
        "memory": {"train_peak_rss_mb": 100.0},
        "reliability": {
            "fault_injection": {"off_track_steps_max": 0, "uncounted_failures": 0},
            "soak": {
                "steps": 512,
                "envs": 8,
                "episodes": 30,
                "nonfinite_values": 0,
                "fault_episodes": 0,
                "steps_per_s": 150.0,
            },
        },
    }


def test_required_keys_check_finds_missing_and_non_finite_values():
    s = _complete_summary()
    assert report.missing_or_bad(s) == []
    s["throughput"]["jax_env_steps_per_s"]["1024"] = float("nan")
    del s["fidelity"]["pred_rms_m"]
    s["memory"]["train_peak_rss_mb"] = True  # a bool is not a figure
    assert report.missing_or_bad(s) == [
        "throughput.jax_env_steps_per_s.1024",
        "fidelity.pred_rms_m",
        "memory.train_peak_rss_mb",
    ]
    # FATROP may be a status instead of timings (when it does not reach the tuned optimum) ...
    s = _complete_summary()
    s["solve_time"]["fatrop"] = {"status": "does not reach the tuned optimum"}
    assert report.missing_or_bad(s) == []
    # ... but not an empty block.
    s["solve_time"]["fatrop"] = {}
    assert "solve_time.fatrop.mean_ms" in report.missing_or_bad(s)


def test_table_says_when_a_lap_did_not_finish():
    s = _complete_summary()
    s["fidelity"]["lap_time_diff_pct"] = None
    s["fidelity"]["details"] = {"lap_time_s": {"ipopt": 94.6, "jax": None}}
    assert report.unfinished_laps(s) == ["jax"]
    assert "| % | abs <= 2 | no: the jax lap did not finish |" in report.table(s)
    s["fidelity"]["details"]["lap_time_s"]["jax"] = 107.3
    assert report.unfinished_laps(s) == []


def test_table_gives_section_times_and_unverified_fatrop_times():
    s = _complete_summary()
    assert "Sections (wall)" not in report.table(s)
    s["run"] = {"mode": "full", "wall_s": 966.4, "section_wall_s": {"throughput": 394.8, "solve_time": 187.1}}
    s["solve_time"]["fatrop"] = {
        "status": "FATROP does not reach the tuned optimum reliably: within 0.001 relative on 40 of 44 problems",
        "unverified": {"mean_ms": 594.7, "ratio_over_tuned": 15.84},
    }
    md = report.table(s)
    assert "Sections (wall): throughput 395 s, solve_time 187 s." in md
    assert "on 40 of 44 problems; its times, not reported as FATROP's: 595 ms mean, 15.8x" in md
    assert "| FATROP mean | — | ms |" in md  # the row stays empty: the time is not FATROP's verified figure


def test_sanitize_and_atomic_write(tmp_path):
    clean = report.sanitize({"a": np.float32(1.5), "b": float("inf"), "c": (np.int64(3), np.bool_(True))})
    assert clean == {"a": 1.5, "b": None, "c": [3, True]}
    js, md = report.write(tmp_path / "out", _complete_summary())
    assert json.loads(js.read_text())["memory"]["train_peak_rss_mb"] == 100.0
    assert "| ratio JAX best / CasADi | 8 | x | >= 100 | no |" in md.read_text()
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]  # no temporary left


def test_reliability_block_states_the_targets():
    s = _complete_summary()
    assert "## Reliability" not in report.table({**s, "reliability": {"error": "RuntimeError: x"}})
    run = {
        "steps": 200,
        "injected_solves_ego": 19,
        "injected_solves_opp": 58,
        "injected_ego": 19,
        "injected_opp": 12,
        "fallbacks_ego": 21,
        "fallbacks_opp": 12,
        "off_track_steps": 0,
        "opp_off_track_steps": 3,
        "collision_steps": 0,
        "min_gap_m": 4.25,
        "overtaken": False,
        "every_failure_counted": True,
        "on_track": True,
    }
    s["reliability"]["fault_injection"]["rates"] = {"10": run}
    s["reliability"]["soak"]["nonfinite_values"] = 2
    md = report.table(s)
    assert "Target at every rate: the ego on track (0 off-track steps) and every injected failure" in md
    assert "| 10 % | 200 | 19 / 58 | 19 / 12 | 21 / 12 | 0 / 3 | 0 | 4.25 | no | yes | yes |" in md
    assert "| non-finite values leaving the env (observations, rewards, done, metrics) | 2 | 0 | no |" in md
    assert "| episodes ended by a fault (a non-finite state) | 0 | 0 | yes |" in md


def test_fault_indices_are_nested_seeded_and_skip_the_initialisation():
    n = 20_000
    subsets = [set(reliability.fault_indices(r, n, 3, 1)) for r in (0.0, 0.1, 0.3, 0.5)]
    assert subsets[0] == set() and subsets[1] <= subsets[2] <= subsets[3]
    for rate, sub in zip((0.1, 0.3, 0.5), subsets[1:]):
        assert min(sub) >= reliability.FIRST_INJECTABLE
        assert len(sub) / n == pytest.approx(rate, abs=0.015)
    assert reliability.fault_indices(0.3, n, 3, 1) == reliability.fault_indices(0.3, n, 3, 1)
    assert set(reliability.fault_indices(0.3, n, 3, 0)) != subsets[2]  # the other car's own draw


def test_injected_failures_are_counted_from_the_record():
    import types

    o = types.SimpleNamespace(opts=ocp.SolverOptions(codegen=False), num_solves=7)
    with reliability.injected_failures(o, (2, 5)) as n:
        assert o.opts.fail_solves == (2, 5) and o.num_solves == 0
        o.num_solves = 4
    assert n["solves"] == 4 and o.opts.fail_solves == () and o.num_solves == 11
    rec = {
        "status_opp": ["Solve_Succeeded", "injected_failure", "injected_failure/neutral", "injected_failure"],
        "fallback_opp": [False, True, True, False],
    }
    assert reliability.failure_counts(rec, "opp") == {"injected": 3, "uncounted": 1}


class _FaultyToyEnv(standin.ToyEnv):
    """The stand-in env with a fault: where ``p[0] > 0.4`` the step's reward is NaN and the episode ends
    with ``metrics["nan"] = 1``."""

    def step(self, state, action):
        state = super().step(state, action)
        fault = state.info["race"]["p"][0] > 0.4
        metrics = {**state.metrics, "nan": fault.astype(jax.numpy.float32)}
        return state.replace(
            reward=jax.numpy.where(fault, jax.numpy.nan, state.reward),
            done=jax.numpy.maximum(state.done, fault.astype(jax.numpy.float32)),
            metrics=metrics,
        )


def test_soak_counts_match_a_python_loop():
    """The chunked scan's counts against the same steps taken one at a time in Python and counted in NumPy."""
    from jaxrace import wrappers

    n, asked, seed = 4, 30, 0
    steps = -(-asked // reliability.SOAK_CHUNK) * reliability.SOAK_CHUNK  # whole chunks
    base = _FaultyToyEnv(standin.env_config())
    wrapped = wrappers.wrap_for_training(base, 20, num_envs=n)
    got = reliability.soak_env(wrapped, base.action_size, n, asked, seed)

    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(seed), n))
    step = jax.jit(wrapped.step)
    episodes = faults = nonfinite = 0
    for k in jax.random.split(jax.random.PRNGKey(seed + 1), steps):
        state = step(state, jax.random.uniform(k, (n, base.action_size), minval=-1.0, maxval=1.0))
        done = np.asarray(state.done) > 0
        episodes += int(done.sum())
        faults += int(np.sum(done & (np.asarray(state.metrics["nan"]) > 0)))
        leaves = jax.tree_util.tree_leaves((state.obs, state.reward, state.done, state.metrics))
        leaves += jax.tree_util.tree_leaves(state.info["episode_metrics"])
        nonfinite += sum(int(np.sum(~np.isfinite(np.asarray(v)))) for v in leaves)
    assert faults > 0 and nonfinite >= faults  # the stand-in's fault shows in the counts
    assert (got["steps"], got["envs"]) == (n * steps, n)
    assert (got["episodes"], got["fault_episodes"], got["nonfinite_values"]) == (episodes, faults, nonfinite)
    assert got["details"]["episode_ends"]["fault"] == faults and got["steps_per_s"] > 0
    assert sum(got["details"]["nonfinite_by_leaf"].values()) == nonfinite  # named leaf by leaf
    assert any("reward" in k or k.startswith("[1]") for k in got["details"]["nonfinite_by_leaf"])


def test_hausdorff_of_parallel_and_offset_paths():
    x = np.linspace(0.0, 50.0, 11)
    a = np.stack([x, np.zeros_like(x)], -1)
    b = np.stack([x, np.full_like(x, 0.7)], -1)
    assert fidelity.hausdorff(a, b) == pytest.approx(0.7, abs=1e-9)
    # Sample points need not line up: the polylines are densified to PATH_STEP_M, so the same line sampled
    # every 25 m instead of every 5 m is (almost) 0 away.
    assert fidelity.hausdorff(a, a[::5]) <= 1e-9
    # A path that goes 2 m further is 2 m away at its end.
    assert fidelity.hausdorff(a, np.concatenate([a, [[52.0, 0.0]]])) == pytest.approx(2.0)


# --------------------------------------------------------------------------------------------------------
# The naive formulation is the tuned NLP
# --------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shared_slacks", [False, True], ids=["slack-per-row", "slack-per-pair"])
def test_opti_objective_equals_the_tuned_nlp_objective(shared_slacks):
    """At random points (random slacks on the soft nodes) the Opti problem's objective is the tuned NLP's:
    both are jaxrace.mpc's terms and the same slack penalty, with one slack per path row or per pair."""
    vp, cfg = vehicle.ego_params(), mpc.ego_config()
    opts = ocp.SolverOptions(codegen=False, shared_slacks=shared_slacks)
    tuned = ocp.build_ocp(vp, cfg, opts)
    naive = opti_mpc.build(vp, cfg, "ipopt", opts)
    rng = np.random.default_rng(0)
    N = cfg.horizon
    for _ in range(3):
        X = rng.normal(size=(N + 1, 8)) * [50, 50, 1, 5, 1, 0.5, 0.2, 2] + [0, 0, 0, 20, 0, 0, 0, 0]
        U = rng.normal(size=(N, 2)) * [0.1, 10]
        lin = np.zeros((N + 1, mpc.LIN_DIM))
        lin[:, 0] = np.arange(N + 1) * 2.0
        lin[:, 3] = 0.01
        lin[:, 4] = np.arange(N + 1) * 2.0
        lin[:, 5:] = 6.0
        other = np.concatenate([X[:, :3] + [5.0, 1.0, 0.0], np.ones((N + 1, 1))], axis=1)
        ref = np.concatenate([X[list(cfg.ref_nodes), :3] + 1.0, np.ones((cfg.num_refs, 2))], axis=1)
        X[N, 3] = 30.0
        v_term = 22.0  # below X[N]'s speed: J_term active
        params = mpc.MPCParams(x0=X[0], u_prev=U[0] * 0.5, lin=lin, other=other, ref=ref, v_term=v_term)
        p = ocp.flatten_params(params, 1.0, cfg)
        sigma = rng.uniform(0.0, 0.1, size=(len(naive.slacks), ocp.slacks_per_node(opts)))  # node by node
        w = tuned.pack(X, U)
        w[-sigma.size :] = sigma.reshape(-1)
        expected = float(tuned.cost_fn(w, p))
        o = naive.opti
        assign = [x == X[k] for k, x in enumerate(naive.X)] + [u == U[k] for k, u in enumerate(naive.U)]
        assign += [s == sigma[k] for k, s in enumerate(naive.slacks)]
        for name, value in (
            ("x_init", X[0]),
            ("u_prev", U[0] * 0.5),
            ("lin", lin.T),
            ("other", other.T),
            ("ref", ref.T),
            ("lambda_ref", 1.0),
            ("v_term", v_term),
        ):
            o.set_value(naive.p[name], value)
        got = float(o.value(o.f, assign))
        assert got == pytest.approx(expected, rel=1e-10, abs=1e-8)
    assert isinstance(naive.opti, ca.Opti)


def test_contact_geometry_and_kind_on_a_straight():
    """On a straight along x (Frenet s = x, d = y): the ego's lead, lateral offset, speeds and accelerations
    at the step before a contact, and the contact's kind by the half-body-length rule."""
    import types

    from benchmarks import jax_duels
    from jaxrace import track as track_lib

    x = np.linspace(0.0, 200.0, 201)
    w = np.full(x.shape, 6.0)
    track = track_lib.from_centerline(x, np.zeros_like(x), w, w, closed=False)

    def car(px, py, vx, ax, s):
        state = jax.numpy.array([px, py, 0.0, vx, 0.0, 0.0, 0.0, ax], jax.numpy.float32)
        return types.SimpleNamespace(x=state, s=jax.numpy.float32(s))

    race = types.SimpleNamespace(ego=car(60.0, 1.0, 10.0, -5.0, 60.0), opp=car(55.0, 0.0, 18.0, 4.0, 55.0))
    geo = jax_duels.contact_geometry(track, race)
    assert geo["ds_m"] == pytest.approx(5.0, abs=1e-3) and geo["dd_m"] == pytest.approx(1.0, abs=1e-3)
    assert (geo["v_ego"], geo["v_opp"], geo["a_ego"], geo["a_opp"]) == pytest.approx((10.0, 18.0, -5.0, 4.0))
    length = vehicle.ego_params().length
    assert jax_duels.contact_kind(geo, length) == "opponent_into_ego_tail"
    assert jax_duels.contact_kind({**geo, "ds_m": -5.0}, length) == "ego_into_opponent_tail"
    assert jax_duels.contact_kind({**geo, "ds_m": 0.4 * length}, length) == "side_by_side"
    assert jax_duels.contact_kind({**geo, "ds_m": -0.4 * length}, length) == "side_by_side"


# --------------------------------------------------------------------------------------------------------
# End to end
# --------------------------------------------------------------------------------------------------------


def _check_run(out_dir, mode, sections=config.SECTIONS):
    """The summary and table of a run of ``sections``: every required key of those sections finite, and each
    section's own invariants; the other sections' blocks are null."""
    summary = json.loads((out_dir / "summary.json").read_text())
    md = (out_dir / "table.md").read_text()
    assert summary["run"]["mode"] == mode
    assert summary["run"]["errors"] == []
    spec = {k: v for k, v in report.REQUIRED.items() if k not in config.SECTIONS or k in sections}
    assert report.missing_or_bad(summary, spec) == []
    for name in config.SECTIONS:
        if name not in sections:
            assert not summary.get(name), name
    assert set(summary["run"]["section_wall_s"]) == set(sections)
    assert "Sections (wall): " in md
    if "throughput" in sections:
        assert set(summary["throughput"]["jax_env_steps_per_s"]) == {"1", "64", "256", "1024"}
        for v in summary["throughput"]["jax_env_steps_per_s"].values():
            assert math.isfinite(v) and v > 0
        for row in summary["throughput"]["env"].values():  # where a step goes: the parts add up to the step
            parts = row["parts"]
            assert set(parts) >= {
                "QP iterations",
                "linearisation: dynamics",
                "simulator",
                "reset bank",
                "other",
            }
            assert sum(p["flops_per_step"] for p in parts.values()) == pytest.approx(row["flops_per_step"])
            assert sum(p["ms_per_step"] for p in parts.values()) == pytest.approx(
                row["profile"]["op_ms_per_step"]
            )
            assert row["flops_per_step"] > 0 and row["profile"]["events"] > 0
        assert summary["throughput"]["roofline_gflops"] > 0
        assert "Where a JAX env step goes" in md
    if "solve_time" in sections:
        fatrop = summary["solve_time"]["fatrop"]
        assert isinstance(fatrop.get("status"), str)
        tuned = summary["solve_time"]["tuned"]
        assert sum(tuned["fallback_status"].values()) == tuned["fallbacks"]  # every fallback has its reason
        assert 0 <= tuned["partial"] <= tuned["n"] and tuned["partial"] + tuned["fallbacks"] <= tuned["n"]
        hess = summary["solve_time"]["hessian"]
        assert hess["problems"] >= 1 and 0 <= hess["reference_converged"] <= hess["problems"]
        for name in ("gauss-newton", "exact", "reference"):
            b = hess[name]
            assert b["cpu_ms"] > 0 and b["iters"] >= 0 and 0 <= b["regularised_iters"] <= b["iters"]
            assert b["functions_ms"] > 0 and b["functions_ms"] + b["ipopt_ms"] == pytest.approx(b["cpu_ms"])
        assert "| replay, Gauss-Newton at the converged optimum |" in md
    if "memory" in sections:
        assert summary["memory"]["train_peak_rss_mb"] > 0
        assert "| training peak RSS |" in md
    if "fidelity" in sections:
        duels = summary["fidelity"]["details"]["jax_duels"]
        assert summary["fidelity"]["details"]["jax_duel_world"] == "policy"
        assert "`--jax_duel_world policy`" in md
        for ctrl in ("benchmark", "proposed"):
            d = duels[ctrl]
            ends = d["survived"] + sum(
                d[k] for k in ("overtaken", "collision", "off_track", "opp_off_track", "nan")
            )
            assert d["duels"] >= 1 and ends <= d["duels"] and len(d["per_segment"]) == d["duels"]
            # every collision has its geometry and one kind; the braking ones are a subset of one kind
            assert len(d["contacts"]) == d["collision"] == sum(d["contact_kinds"].values())
            assert 0 <= d["contacts_ego_braking"] <= d["contact_kinds"]["opponent_into_ego_tail"]
        jref = summary["fidelity"]["details"]["jref_on"]
        assert (
            jref["segments"] == list(cfg_segments := [int(k) for k in jref["per_segment"]]) and cfg_segments
        )
        for ctrl in ("benchmark", "zero"):
            c = jref["controllers"][ctrl]
            assert set(c["mean_overtake_time_s"]) == {"ipopt", "jax"} and c["mean_ego_path_diff_m"] >= 0.0
            for seg in jref["per_segment"].values():
                r = seg[ctrl]
                assert 0.0 <= r["overtake_time_s"]["jax"] <= jref["duration_s"] + 1e-9
                assert r["ego_path_diff_m"]["max"] >= r["ego_path_diff_m"]["mean"] >= 0.0
        assert "| J_ref on, two worlds" in md
        resp = jref["response"]
        assert resp["segments"] == jref["segments"] and resp["ref_nodes"] and 1 <= resp["steps"] <= 2
        for name in ("left", "right", "brake", "push"):
            a = resp["actions"][name]
            assert set(a["follow_first_node_median"]) == {"ipopt", "jax"}
            assert all(v >= 0.0 for v in a["follow_first_node_median"].values())
            for seg in resp["per_segment"].values():
                row = seg[name]
                assert len(row["asked_m"]) == len(resp["ref_nodes"]) and all(v > 0 for v in row["asked_m"])
                assert all(len(row[w]["moved_m"]) == len(resp["ref_nodes"]) for w in ("ipopt", "jax"))
        assert "| Reference followed" in md
        runs = summary["fidelity"]["details"]["solo_runs"]
        n = len(runs["starts_m"])
        assert n >= 1 and runs["starts_m"][0] == 0.0
        for ctrl in ("ipopt", "jax"):
            r = runs[ctrl]
            assert len(r["distance_m"]) == len(r["peak_rear_slip_ratio"]) == len(r["off_track_steps"]) == n
            assert all(v > 0 for v in r["distance_m"]) and 0 <= r["lost"] <= n
            assert r["total_distance_m"] == pytest.approx(sum(r["distance_m"]), abs=0.1 * n)
        assert 0.0 <= runs["jax"]["stalled_steps_pct"] <= 100.0 and "stalled_steps_pct" not in runs["ipopt"]
        res = runs["jax"]["qp_residual"]
        assert set(res) == {"median", "p95", "max"} and 0.0 <= res["median"] <= res["p95"] <= res["max"]
        assert "qp_residual" not in runs["ipopt"]
        assert set(summary["fidelity"]["details"]["jax_lap_qp_residual"]) == {"median", "p95", "max"}
        assert runs["distance_ratio_jax_over_ipopt"] > 0
        assert "| solo runs from evenly spaced starts" in md
    if "reliability" in sections:
        faults = summary["reliability"]["fault_injection"]
        cfg = summary["run"]["config"]
        assert list(faults["rates"]) == [f"{100 * r:g}" for r in cfg["fault_rates"]]
        for r in faults["rates"].values():
            assert r["steps"] == round(cfg["fault_duration_s"] / 0.1) and math.isfinite(r["min_gap_m"])
            assert r["solves_ego"] >= r["steps"] and r["solves_opp"] >= r["steps"]
            for car in ("ego", "opp"):
                assert r[f"uncounted_{car}"] == 0 and r[f"fallbacks_{car}"] >= r[f"injected_{car}"]
                assert r[f"injected_{car}"] <= r[f"injected_solves_{car}"]
                if r["rate"] == 0:
                    assert r[f"injected_solves_{car}"] == r[f"injected_{car}"] == 0
            if r["rate"] > 0:
                assert r["injected_ego"] > 0 and r["injected_solves_opp"] > 0
            assert r["every_failure_counted"] is True
        assert faults["uncounted_failures"] == 0
        soak = summary["reliability"]["soak"]
        assert soak["steps"] == soak["envs"] * soak["details"]["vector_steps"] >= cfg["soak_steps"]
        assert soak["nonfinite_values"] == 0 and soak["episodes"] >= soak["fault_episodes"] >= 0
        assert "## Reliability" in md and "| failed solves |" in md and "| episodes ended by a fault" in md
    return summary


# The smoke run in two parts: the fidelity section (the IPOPT duels and the stand-in JAX worlds, most of the
# run's time) in the slow tier, beside the quick run that covers every section with the real MPCs.
NOT_FIDELITY = ("throughput", "solve_time", "memory", "reliability")


def test_smoke_run_writes_every_key_with_a_finite_value(tmp_path):
    out = tmp_path / "bench"
    with jax.enable_x64(False):
        rc = bench_main.main(["--smoke", "--out", str(out), "--sections", *NOT_FIDELITY])
    assert rc == 0
    summary = _check_run(out, "smoke", NOT_FIDELITY)
    assert summary["throughput"]["details"]["standin"] is True


@pytest.mark.slow
def test_smoke_fidelity_section_writes_every_key_with_a_finite_value(tmp_path):
    out = tmp_path / "bench"
    with jax.enable_x64(False):
        rc = bench_main.main(["--smoke", "--out", str(out), "--sections", "fidelity"])
    assert rc == 0
    summary = _check_run(out, "smoke", ("fidelity",))
    # The stand-in controller iterates nothing (iters = 0): every one of its steps counts as stalled.
    assert summary["fidelity"]["details"]["solo_runs"]["jax"]["stalled_steps_pct"] == 100.0
    # It solves no QP: its residual is 0 on every solve.
    assert summary["fidelity"]["details"]["solo_runs"]["jax"]["qp_residual"]["max"] == 0.0


@pytest.mark.slow
def test_quick_run_writes_every_key_with_a_finite_value(tmp_path):
    out = tmp_path / "bench"
    assert bench_main.main(["--quick", "--out", str(out)]) == 0
    summary = _check_run(out, "quick")
    assert summary["solve_time"]["naive"]["same_optimum_fraction"] == 1.0


def test_asked_offsets_of_the_response_actions():
    from benchmarks import duel_worlds
    from jaxrace import env as env_lib

    cfg = env_lib.EnvConfig()
    t = np.asarray(cfg.ego_mpc.ref_nodes) * cfg.ego_mpc.dt
    # left/right: half of dd_max to the side at every node; brake/push: 0.3 accel_max t^2 / 2 along the track
    np.testing.assert_allclose(duel_worlds.asked_offsets(cfg, "left"), 0.5 * cfg.refs.dd_max)
    np.testing.assert_allclose(duel_worlds.asked_offsets(cfg, "right"), 0.5 * cfg.refs.dd_max)
    np.testing.assert_allclose(duel_worlds.asked_offsets(cfg, "brake"), 0.15 * cfg.refs.accel_max * t**2)
    np.testing.assert_allclose(duel_worlds.asked_offsets(cfg, "push"), 0.15 * cfg.refs.accel_max * t**2)


def test_chained_solves_start_each_from_the_last_and_count_a_failure():
    """:func:`benchmarks.fidelity.chained`: the training ego's solves of one problem; the stand-in solver here
    adds 1 to its warm start, so three chained solves add 3, and a failure in the chain makes the result
    non-finite though later solves ran (their warm start the failed solve's)."""
    import jax.numpy as jnp

    from jaxrace import solvers

    z = jnp.zeros(())
    calls = []

    def bump(params, U, vp, cfg, solver, lam):
        calls.append(params)
        fail = params == "fail second" and calls.count(params) == 2
        return solvers.core.JSolution(
            U=U + 1.0, X=jnp.zeros((3, 8)), cost=z, penalty=z, max_violation=z, iters=z,
            converged=jnp.asarray(True), finite=jnp.asarray(not fail), merit_history=jnp.zeros(2),
            multipliers=lam + 1.0, qp_residual=z,
        )  # fmt: skip

    U0, lam0 = jnp.zeros((2, 2)), jnp.zeros((2, 3))
    sol = fidelity.chained(bump, 3)("ok", U0, None, None, None, lam0)
    assert bool(sol.finite) and float(sol.U[0, 0]) == 3.0 and float(sol.multipliers[0, 0]) == 3.0
    sol = fidelity.chained(bump, 3)("fail second", U0, None, None, None, lam0)
    assert not bool(sol.finite) and float(sol.U[0, 0]) == 2.0  # solve 3 started from solve 1's plan
    assert float(fidelity.chained(bump, 1)("ok", U0, None, None, None, lam0).U[0, 0]) == 1.0
    with pytest.raises(ValueError, match="n must be >= 1"):
        fidelity.chained(bump, 0)

"""The rollout lookahead (``train.lookahead``) on the stand-in env: with the benchmark alone it is the
benchmark's episode to the bit, and with candidates it plays the branch it valued best."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import standin
from jaxrace import env as env_lib
from train import lookahead, score


@pytest.fixture(scope="module")
def env():
    return env_lib.RaceEnv(standin.env_config(), solve_fn=standin.solve, track_fn=standin.track)


@pytest.mark.slow  # ~60 s compiling the scorer's and the lookahead's programs; the lookahead's machinery stays in
# the default tier through test_candidates_play_the_best_branch
def test_benchmark_alone_is_the_benchmark_episode(env):
    base = score.Scorer(env, episodes=3, discounting=0.9).score("benchmark")
    la = lookahead.Lookahead(
        env, ("benchmark",), lookahead.LookaheadConfig(every=5, horizon=7), episodes=3, discounting=0.9
    )
    per, diag = la.run(progress=False)
    for k in base:  # the same episodes; sums added per decision, so equal to float32 rounding
        np.testing.assert_allclose(per[k], base[k], rtol=1e-6, atol=1e-6, err_msg=k)
    for k in ("steps", *score.ENDS):
        np.testing.assert_array_equal(per[k], base[k], err_msg=k)
    assert diag["values"].shape[1:] == (3, 1) and np.all(diag["best"] == 0)


def test_candidates_play_the_best_branch(env):
    """The chosen branch is never valued below the benchmark's, the played steps are the chosen candidate's,
    and the ``policy`` candidate is the policy's action (here a policy that always asks for ``left``: the two
    branches are the same rollout)."""
    names = lookahead.candidate_names("block,left,jitter,policy")
    assert names == ("benchmark", "block", "left", "jitter", "policy")
    lcfg = lookahead.LookaheadConfig(every=5, horizon=10)
    left = lookahead.fixed_actions(env.cfg, names, lcfg)[2]
    act = lambda obs: np.broadcast_to(left, (obs.shape[0], left.size))  # noqa: E731
    la = lookahead.Lookahead(env, names, lcfg, episodes=3, policy_act=act)
    per, diag = la.run(progress=False)
    D = diag["values"].shape[0]
    assert 1 <= D <= 4 and diag["values"].shape[1:] == (3, 5) and diag["move_d"].shape == (D, 3, 5)
    np.testing.assert_array_equal(diag["values"][..., 4], diag["values"][..., 2])
    chosen = np.take_along_axis(diag["values"], diag["best"][..., None], axis=2)[..., 0]
    assert np.all(chosen >= diag["values"][..., 0])  # never a branch valued below the benchmark's
    np.testing.assert_array_equal(diag["move_s"][..., 0], 0.0)  # the benchmark against itself
    np.testing.assert_array_equal(diag["move_d"][..., 0], 0.0)
    assert np.all((per["steps"] >= 1) & (per["steps"] <= env.cfg.episode_steps))
    rows = lookahead.candidate_table(names, diag)
    assert [r["candidate"] for r in rows] == list(names)
    assert sum(r["chosen_share"] for r in rows) == pytest.approx(1.0)
    assert rows[0]["gain_mean_s"] == 0.0
    assert diag["lead"].shape == (D, 3)
    # The two cars' warm-start plans at the reference nodes, relative to the ego: the ego's runs ahead of it.
    R = len(env.cfg.ego_mpc.ref_nodes)
    assert diag["plans"].shape == (D, 3, 2, R, 2) and np.all(np.isfinite(diag["plans"]))
    ego_ahead = diag["plans"][:, :, 0, :, 0][diag["alive"]]
    assert np.all(ego_ahead > 0) and np.all(np.diff(ego_ahead, axis=-1) > 0)
    # The played steps as demonstrations: the chosen candidate's actions, on the steps it played.
    A = env.action_size
    assert diag["demo_obs"].shape == (D, 5, 3, env.observation_size)
    assert diag["demo_action"].shape == (D, 5, 3, A) and diag["demo_live"].shape == (D, 5, 3)
    table = lookahead.fixed_actions(env.cfg, names, lookahead.LookaheadConfig(every=5, horizon=10))
    for d in range(D):
        for b in range(3):
            k = diag["best"][d, b]
            live = diag["demo_live"][d, :, b]
            assert live[0] == diag["alive"][d, b]
            if names[k] in (
                "benchmark",
                "left",
                "jitter",
            ):  # the constant ones (block is recomputed per step)
                np.testing.assert_allclose(
                    diag["demo_action"][d, live, b], np.broadcast_to(table[k], (live.sum(), A))
                )


def test_candidate_names_and_config_refusals(env):
    assert lookahead.candidate_names("default") == lookahead.DEFAULT_SET
    assert lookahead.candidate_names("jitter3") == ("benchmark", "jitter", "jitter", "jitter")
    assert lookahead.candidate_names("left,benchmark") == ("benchmark", "left")
    for spec, words in [("nope", "unknown"), ("jitter0", "N >= 1"), ("", "unknown")]:
        with pytest.raises(ValueError, match=words):
            lookahead.candidate_names(spec)
    with pytest.raises(ValueError, match="horizon"):
        lookahead.LookaheadConfig(every=10, horizon=5)
    with pytest.raises(ValueError, match="divide"):
        lookahead.Lookahead(env, ("benchmark",), lookahead.LookaheadConfig(every=3, horizon=3))
    with pytest.raises(ValueError, match="start with 'benchmark'"):
        lookahead.Lookahead(env, ("left",))
    with pytest.raises(ValueError, match="needs a policy"):
        lookahead.Lookahead(
            env, ("benchmark", "left", "policy"), lookahead.LookaheadConfig(every=5, horizon=10)
        )
    acts = lookahead.fixed_actions(env.cfg, ("benchmark", "left", "jitter"), lookahead.LookaheadConfig())
    tau = env.cfg.refs.gate_threshold
    assert np.all(acts[0] == 0) and acts[1, -1] == 1.0 and tau < acts[2, -1] < tau + 0.01


def test_report_renders_every_candidate():
    names = ("benchmark", "left")
    diag = {
        "values": np.array([[[1.0, 1.5], [2.0, 1.0]]]),
        "best": np.array([[1, 0]]),
        "alive": np.array([[True, True]]),
        "lead": np.array([[10.0, 50.0]]),
        "move_s": np.array([[[0.0, 0.2], [0.0, 0.1]]]),
        "move_d": np.array([[[0.0, -0.4], [0.0, 0.3]]]),
    }
    rows = lookahead.candidate_table(names, diag)
    assert rows[1]["chosen_share"] == 0.5 and rows[1]["chosen_share_close"] == 1.0
    assert rows[1]["gain_mean_s"] == pytest.approx(-0.25) and rows[1]["gain_pos_mean_s"] == pytest.approx(
        0.25
    )
    assert rows[1]["move_d_close_p50_m"] == pytest.approx(0.4)  # only the close decision
    summ = {"mean_overtake_time_s": 1.0, "mean_return": 1.0, "overtaken_rate": 0.0, "collision_rate": 0.0}
    summ.update(collision_ego_fault_rate=0.0, off_track_rate=0.0, mean_steps=10)
    md = lookahead.report(
        {
            "candidates": list(names),
            "config": {"every": 5, "horizon": 10},
            "episodes": 2,
            "benchmark": summ,
            "lookahead": summ,
            "advantage": {"ot_ratio": 1.0, "ot_ratio_ci95": [0.9, 1.1], "ot_diff_s": 0.0},
            "candidate_table": rows,
        }
    )
    assert "| left | 0.50 (1.00) |" in md and "1.00x [0.90, 1.10]" in md


def test_cli_refuses_bad_input_before_work(tmp_path, capsys):
    rc = lookahead.main(["--candidates", "nope", "--out", str(tmp_path / "x.json")])
    assert rc != 0 and "unknown" in capsys.readouterr().err
    rc = lookahead.main(["--every", "7", "--horizon", "7", "--out", str(tmp_path / "x.json")])
    assert rc != 0 and "divide" in capsys.readouterr().err
    rc = lookahead.main(["--every", "0", "--out", str(tmp_path / "x.json")])
    assert rc != 0 and "--every must be >= 1" in capsys.readouterr().err


def test_cli_help_names_the_candidates(help_text):
    text = help_text(lookahead.main)
    assert "jitterN" in text and "--horizon" in text and "--lead_value" in text

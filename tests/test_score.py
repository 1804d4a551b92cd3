"""The training world's scorer (``train.score``) on the stand-in env: paired held-out episodes, the
benchmark and a closed gate alike, and the rank statistics."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import standin
from jaxrace import env as env_lib
from train import score


@pytest.fixture(scope="module")
def scorer():
    env = env_lib.RaceEnv(standin.env_config(), solve_fn=standin.solve, track_fn=standin.track)
    return score.Scorer(env, episodes=4, discounting=0.9)


def test_every_scripted_controller_scores_and_gate0_is_the_benchmark(scorer):
    out = {n: scorer.score(n) for n in score.SCRIPTED}
    steps = scorer.cfg.episode_steps
    for n, d in out.items():
        assert set(d) >= {"return", "discounted_return", "overtake_time_s", "steps", *score.ENDS}, n
        assert d["return"].shape == (4,)
        assert np.all((d["steps"] >= 1) & (d["steps"] <= steps)), n
        # lead_time reward: the undiscounted return is the overtake time less the penalties
        pen = (
            scorer.cfg.reward.contact_penalty * d["collision"]
            + scorer.cfg.reward.lead_off_track_penalty * (d["off_track"])
        )
        np.testing.assert_allclose(d["return"], d["overtake_time_s"] - pen, atol=1e-4)
        np.testing.assert_allclose(d["overtake_time_s"] <= steps * scorer.cfg.dt + 1e-6, True)
    for k in out["benchmark"]:
        np.testing.assert_array_equal(out["gate0"][k], out["benchmark"][k], err_msg=k)
    # the gate applied: shut for the benchmark, open on every step of `zero` (action 0, gate 1)
    np.testing.assert_array_equal(out["benchmark"]["gate_steps"], 0.0)
    np.testing.assert_allclose(out["zero"]["gate_steps"], out["zero"]["steps"])
    np.testing.assert_allclose(out["zero"]["gate_open_steps"], out["zero"]["steps"])
    m = score.summarize(out["zero"])
    assert m["gate_mean"] == pytest.approx(1.0) and m["gate_open_share"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="needs policy parameters"):
        scorer.score("policy")


def test_rank_agreement_and_advantage():
    rows = {
        "a": {"mean_overtake_time_s": 15.0, "mean_discounted_return": 10.0},
        "b": {"mean_overtake_time_s": 10.0, "mean_discounted_return": 8.0},
        "c": {"mean_overtake_time_s": 5.0, "mean_discounted_return": 9.0},
    }
    ag = score.rank_agreement(rows)
    assert ag["by_overtake_time"] == ["a", "b", "c"] and ag["by_discounted_return"] == ["a", "c", "b"]
    assert ag["kendall_tau"] == pytest.approx(1.0 / 3.0)
    pol = {"overtake_time_s": np.array([10.0, 20.0]), "return": np.array([1.0, 2.0])}
    base = {"overtake_time_s": np.array([5.0, 10.0]), "return": np.array([0.0, 0.0])}
    adv = score.advantage(pol, base)
    assert adv["ot_ratio"] == pytest.approx(2.0) and adv["ot_diff_s"] == pytest.approx(7.5)
    assert adv["ot_ratio_ci95"] == [pytest.approx(2.0), pytest.approx(2.0)]
    assert adv["ot_abs_diff_s"] == pytest.approx(7.5) and adv["changed_over_2s"] == 1.0
    near = score.advantage({"overtake_time_s": np.array([5.5, 13.0, 10.0, 4.0]), "return": np.zeros(4)},
                           {"overtake_time_s": np.array([5.0, 10.0, 10.0, 7.0]), "return": np.zeros(4)})  # fmt: skip
    assert near["changed_over_2s"] == 0.5 and near["ot_abs_diff_s"] == pytest.approx(1.625)
    lo, hi = near["changed_over_2s_ci95"]
    assert 0.0 < lo < 0.5 < hi < 1.0


def test_jitter_is_a_constant_reference_at_a_few_thousandths_of_j_ref(scorer):
    """``jitter``, the chaos control: the lookahead's jitter candidate of seed ``JITTER_SEED``, its gate
    ``LookaheadConfig().jitter_gate`` on every step of every episode."""
    from train import lookahead

    d = scorer.score("jitter")
    gate = lookahead.LookaheadConfig().jitter_gate
    np.testing.assert_allclose(d["gate_steps"], gate * d["steps"], rtol=1e-4)
    np.testing.assert_allclose(d["gate_open_steps"], d["steps"])


def test_env_overrides_replace_world_fields_and_refuse_action_fields():
    cfg = env_lib.EnvConfig()
    out = score.env_overrides(
        cfg, ["opp_own_chains=true", "env.opp_solver.iterations=3", "opponent.candidates=follow+both"]
    )
    assert out.opp_own_chains is True and out.opp_solver.iterations == 3
    assert out.opponent.candidates == "follow+both" and out.ego_solver == cfg.ego_solver
    for text in ("10,20", "[10, 20]", "(10,20)"):  # a tuple as a comma list, brackets optional
        assert score.env_overrides(cfg, [f"init.gap_range={text}"]).init.gap_range == (10.0, 20.0)
    for item, words in [
        ("refs.gated=false", "what an action means"),
        ("ego_mpc.q_s=1", "what an action means"),
        ("nope=1", "not a field"),
        ("opp_solver=3", "a group"),
        ("opp_solver.iterations=three", "expected a int"),
        ("opp_own_chains=maybe", "expected a bool"),
        ("opp_own_chains", "FIELD=VALUE"),
    ]:
        with pytest.raises(ValueError, match=words):
            score.env_overrides(cfg, [item])
    with pytest.raises(ValueError, match="candidates"):  # the nested config validates itself
        score.env_overrides(cfg, ["opponent.candidates=sideways"])

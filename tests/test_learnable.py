"""The lookahead's learnability probe (``train.learnable``): gains that are a function of the observation are
found out of fold, gains that are noise are not, and a decisions file without demonstrations is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from train import learnable

NAMES = ("benchmark", "left", "right", "push")


def _decisions(gains_fn, episodes=24, decisions=20, obs_size=10, seed=0) -> learnable.Decisions:
    rng = np.random.default_rng(seed)
    n = episodes * decisions
    obs = rng.normal(size=(n, obs_size))
    gains = np.zeros((n, len(NAMES)))
    gains[:, 1:] = gains_fn(obs, rng)
    return learnable.Decisions(
        obs=obs, gains=gains, episode=np.repeat(np.arange(episodes), decisions), names=NAMES
    )


def _chooser(result, name):
    return next(r for r in result["choosers"] if r["chooser"] == name)


def test_gains_the_observation_decides_are_found():
    w = np.random.default_rng(1).normal(size=(10, 3))
    d = _decisions(lambda obs, rng: obs @ w + 0.05 * rng.normal(size=(len(obs), 3)))
    res = learnable.analyse(d, folds=4, ridge=1.0)
    for row in res["candidates"]:
        assert row["r2_linear"] > 0.95, row
        assert row["auc_linear"] > 0.95, row
    pred, oracle = _chooser(res, "predicted_linear"), _chooser(res, "oracle")
    assert pred["gain_mean_s"] > 0.95 * oracle["gain_mean_s"]
    assert pred["agrees_with_oracle"] > 0.9
    assert _chooser(res, "constant")["gain_mean_s"] < 0.5 * oracle["gain_mean_s"]


def test_noise_gains_are_not_predicted():
    d = _decisions(lambda obs, rng: rng.normal(size=(len(obs), 3)))
    res = learnable.analyse(d, folds=4, ridge=30.0)
    for row in res["candidates"]:
        assert row["r2_linear"] < 0.05, row
        assert abs(row["auc_linear"] - 0.5) < 0.1, row
    oracle = _chooser(res, "oracle")["gain_mean_s"]
    assert oracle > 0.5  # the max of noise beats the benchmark's 0 ...
    assert _chooser(res, "predicted_linear")["gain_mean_s"] < 0.25 * oracle  # ... a chooser from obs does not
    lo, hi = _chooser(res, "predicted_linear")["ci95_s"]
    assert lo < _chooser(res, "predicted_linear")["gain_mean_s"] < hi


def test_out_of_fold_never_sees_its_own_episode():
    # Gains that depend on the episode alone (a per-episode constant, no function of obs): a fit that
    # looked at the predicted episode could memorise it; out of fold there is nothing to find.
    rng = np.random.default_rng(3)
    d = _decisions(lambda obs, rng: np.zeros((len(obs), 3)))
    per_episode = rng.normal(size=(24, 3))
    d = learnable.Decisions(
        obs=np.repeat(rng.normal(size=(24, 10)), 20, axis=0),
        gains=np.concatenate([np.zeros((480, 1)), per_episode[d.episode]], axis=1),
        episode=d.episode,
        names=NAMES,
    )
    res = learnable.analyse(d, folds=4, ridge=1.0)
    assert all(row["r2_linear"] < 0.1 for row in res["candidates"])


def test_auc():
    assert learnable.auc(np.array([0, 0, 1, 1]), np.array([0.1, 0.2, 0.3, 0.4])) == 1.0
    assert learnable.auc(np.array([0, 0, 1, 1]), np.array([0.4, 0.3, 0.2, 0.1])) == 0.0
    assert learnable.auc(np.array([0, 1]), np.array([0.5, 0.5])) == 0.5
    assert np.isnan(learnable.auc(np.array([1, 1]), np.array([0.1, 0.2])))


def _write(path, demos=True, plans=False, d=20, b=4, k=4, obs=6):
    rng = np.random.default_rng(0)
    arrays = {
        "names": np.asarray(NAMES),
        "alive": np.ones((d, b), bool),
        "values": rng.normal(size=(d, b, k)).astype(np.float32),
    }
    if plans:
        arrays["plans"] = rng.normal(size=(d, b, 2, 3, 2)).astype(np.float32)
    if demos:
        arrays["demo_obs"] = rng.normal(size=(d, 10, b, obs)).astype(np.float32)
        arrays["demo_live"] = np.ones((d, 10, b), bool)
    np.savez(path, **arrays)


def test_read_and_cli(tmp_path, capsys):
    good = tmp_path / "a_decisions.npz"
    _write(good)
    dec = learnable.read(str(good))
    assert dec.obs.shape == (80, 6) and dec.gains.shape == (80, 4)
    np.testing.assert_array_equal(dec.gains[:, 0], 0.0)
    with pytest.raises(ValueError, match="no plans"):
        learnable.read(str(good), plans=True)
    both = tmp_path / "b_decisions.npz"
    _write(both, plans=True)
    with_plans = learnable.read(str(both), plans=True)
    assert with_plans.obs.shape == (80, 6 + 12)
    np.testing.assert_array_equal(with_plans.obs[:, :6], learnable.read(str(both)).obs)
    out = tmp_path / "probe.json"
    assert learnable.main([str(good), str(good), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["episodes"] == 8 and res["decisions"] == 160  # two files, their episodes kept apart
    assert (tmp_path / "probe.md").read_text().startswith("160 decisions of 8 episodes")

    old = tmp_path / "old_decisions.npz"
    _write(old, demos=False)
    with pytest.raises(ValueError, match="demo_obs, demo_live"):
        learnable.read(str(old))
    assert learnable.main([str(old)]) == 2
    assert "demo_obs" in capsys.readouterr().err
    assert learnable.main([str(good), "--folds", "1"]) == 2


def test_cli_help(help_text):
    text = help_text(learnable.main)
    assert "--plans" in text and "--folds" in text and "out of fold" in text

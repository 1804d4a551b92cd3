"""Tests of the training CLI/config and an end-to-end smoke run (train, interrupt, resume, export).

The smoke run uses the cheap stand-in solver and track of ``test_env`` (see its docstring); the same run
with the real JAX MPC is the ``slow`` tier (``make test-slow``).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np
import pytest
import test_env  # the stand-ins (tests/ is on sys.path under pytest)

from jaxrace import policy as policy_lib
from train import __main__ as train_main
from train import config as config_lib
from train import plot as plot_lib
from train import run as run_lib
from train import sac as sac_lib

# --------------------------------------------------------------------------------------------------------
# Config and CLI
# --------------------------------------------------------------------------------------------------------


def test_help_lists_documented_flags(capsys):
    with pytest.raises(SystemExit) as e:
        config_lib.parse_args(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--num_envs", "--grad_updates_per_step", "--discounting", "--hidden_layer_sizes", "--seed"):
        assert flag in out
    assert "--env.reward.lambda_prog" in out and "--env.ego_solver.iterations" in out
    # Help comes from the Attributes: docstrings.
    assert "Adam learning rate of actor and critic" in out


def test_presets_match_the_seed_and_budget():
    paper = config_lib.preset("paper")
    assert paper.learning_rate == 3e-4 and paper.batch_size == 256 and paper.replay_size == 1_000_000
    assert paper.num_timesteps == 10_000 * paper.env.episode_steps == 2_000_000
    quick = config_lib.preset("quick")
    assert quick.num_timesteps < paper.num_timesteps and quick.env.obs == paper.env.obs
    with pytest.raises(ValueError, match="unknown preset"):
        config_lib.preset("huge")


def test_cli_overrides_and_nested_fields():
    cfg, ns = config_lib.parse_args(
        [
            "--preset",
            "quick",
            "--num_envs",
            "8",
            "--hidden_layer_sizes",
            "32",
            "32",
            "--env.reward.k1",
            "0.5",
            "--env.ego_mpc.ref_nodes",
            "10",
            "30",
            "--env.ego_mpc.ref_weights",
            "1",
            "2",
            "--no-normalize_observations",
            "--resume",
        ]
    )
    assert cfg.num_envs == 8 and cfg.hidden_layer_sizes == (32, 32) and cfg.env.reward.k1 == 0.5
    assert cfg.env.ego_mpc.ref_nodes == (10, 30) and cfg.env.ego_mpc.ref_weights == (1.0, 2.0)
    assert cfg.env.action_size == 4 and cfg.normalize_observations is False and ns.resume
    assert cfg.grad_updates_per_step == config_lib.preset("quick").grad_updates_per_step


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--num_envs", "0"], "--num_envs must be >= 1"),
        (["--discounting", "1.5"], "--discounting must lie in"),
        (["--min_replay_size", "3000000"], "--min_replay_size"),
        (["--log_every", "10"], "--log_every 10 must be at least one vectorised step"),
        (["--checkpoint_every", "0"], "--checkpoint_every must be >= 1"),
        (["--hidden_layer_sizes", "0"], "--hidden_layer_sizes"),
        (["--env.ego_mpc.ref_nodes", "10", "20", "40"], "outside the horizon"),
        (["--env.ego_mpc.ref_nodes", "10", "20"], "differ in length"),
        (["--env.obs.layout", "full"], "layout"),
        (["--env.init.start_s_range", "60", "1400"], "exceeds the generated track length"),
        (["--env.ego_solver.iterations", "0"], "iterations must be >= 1"),
    ],
)
def test_invalid_values_fail_before_compiling(argv, match):
    with pytest.raises(ValueError, match=match):
        config_lib.parse_args(argv)


def test_main_reports_invalid_config(capsys):
    assert train_main.main(["--num_envs", "-3"]) == 2
    assert "--num_envs must be >= 1" in capsys.readouterr().err


def test_attribute_docs_parser():
    docs = config_lib.attribute_docs(config_lib.TrainConfig)
    assert docs["num_envs"].startswith("parallel environments")
    assert "gamma" in docs["discounting"]
    # Shared entries ("a, b: text") apply to each name.
    from jaxrace import env as env_lib

    d = config_lib.attribute_docs(env_lib.EnvConfig)
    assert d["ego_mpc"] == d["opp_mpc"] and d["ego_mpc"]


# --------------------------------------------------------------------------------------------------------
# End-to-end smoke run
# --------------------------------------------------------------------------------------------------------


class Interrupt(Exception):
    pass


def smoke_config(tmp_path, **overrides):
    base = dataclasses.replace(
        config_lib.preset("smoke"),
        env=test_env.small_config(),
        out_dir=str(tmp_path / "run"),
        compilation_cache=str(tmp_path / "jaxcache"),
        num_envs=8,
        batch_size=32,
        num_timesteps=768,
        log_every=256,
        checkpoint_every=256,
        export_path=str(tmp_path / "exported" / "policy.npz"),
    )
    return config_lib.validate(dataclasses.replace(base, **overrides))


def test_smoke_training_checkpoint_interrupt_resume_export(tmp_path, monkeypatch):
    cfg = smoke_config(tmp_path)
    kw = dict(solve_fn=test_env.standin_solve, track_fn=test_env.standin_track, progress=False)

    # Run 1: interrupted right after the second checkpoint was committed.
    original_record_marker = run_lib._atomic_json
    commits = []

    def crash_after_second(path, obj):
        original_record_marker(path, obj)
        if path.endswith(run_lib.MARKER):
            commits.append(obj["step"])
            if len(commits) == 2:
                raise Interrupt

    monkeypatch.setattr(run_lib, "_atomic_json", crash_after_second)
    with pytest.raises(Interrupt):
        run_lib.run(cfg, **kw)
    monkeypatch.setattr(run_lib, "_atomic_json", original_record_marker)
    out = cfg.out_dir
    marker = run_lib.read_marker(out)
    assert marker["step"] == commits[-1] == 512 and os.path.isfile(marker["path"])
    rows = [json.loads(x) for x in open(os.path.join(out, run_lib.METRICS))]
    assert [r["step"] for r in rows] == [256, 512]
    assert os.path.exists(os.path.join(out, run_lib.CURVE))
    last = rows[-1]
    assert last["episodes"] >= cfg.num_envs  # 20-step episodes, 32-step chunks
    for key in (
        "return",
        "overtaken",
        "collision",
        "off_track",
        "delta_s_per_step",
        "overtake_time_s",
        "nan",
    ):
        assert np.isfinite(last[f"episode/{key}"]), key
    assert last["training/gradient_steps"] > 0 and np.isfinite(last["training/critic_loss"])

    # The checkpoint reads back with the signature of a fresh state, weak types included: the resumed session
    # traces the same chunk program, so it is read from the compilation cache instead of compiled again.
    _, env = sac_lib.make_env(cfg, solve_fn=kw["solve_fn"], track_fn=kw["track_fn"])
    template = jax.eval_shape(sac_lib.Trainer(env, run_lib.settings(cfg)).init, jax.random.PRNGKey(cfg.seed))

    def signature(tree):
        return [(x.shape, x.dtype, x.weak_type) for x in jax.tree_util.tree_leaves(tree)]

    assert signature(sac_lib.load_state(marker["path"], template)) == signature(template)

    # A resume with a changed config is refused, naming the field.
    with pytest.raises(ValueError, match="learning_rate"):
        run_lib.run(dataclasses.replace(cfg, learning_rate=1e-3), resume=True, **kw)

    # Run 2: resume to the end and export.
    summary = run_lib.run(cfg, resume=True, command="pytest smoke", **kw)
    assert summary["resumed_from"] == 512 and summary["steps"] >= cfg.num_timesteps
    rows = [json.loads(x) for x in open(os.path.join(out, run_lib.METRICS))]
    assert [r["step"] for r in rows] == [256, 512, 768]
    assert run_lib.read_marker(out)["step"] == 768
    # The full state was restored: SGD continued from the interrupted run's count.
    assert rows[-1]["training/gradient_steps"] > rows[1]["training/gradient_steps"]
    assert len(os.listdir(os.path.join(out, "checkpoints"))) <= run_lib.KEEP_CHECKPOINTS
    # Each session's first chunk is flagged as compiling and left out of the steady rate.
    assert [r["compiling"] for r in rows] == [True, False, True]
    assert summary["compile_s"] == pytest.approx(rows[0]["chunk_s"], abs=0.05)
    assert summary["steady_env_steps_per_s"] == pytest.approx(256 / rows[1]["chunk_s"], abs=0.05)

    # The exported policy loads, matches the env it was trained in, and acts.
    pol = policy_lib.load(cfg.export_path, env_cfg=cfg.env)
    assert pol.meta["training"]["command"] == "pytest smoke" and pol.meta["training"]["resumed_from"] == 512
    assert pol.hidden_layer_sizes == cfg.hidden_layer_sizes
    a = pol.act(np.zeros((5, pol.observation_size)))
    assert a.shape == (5, cfg.env.action_size) and np.all(np.isfinite(a))
    with pytest.raises(policy_lib.PolicyFileError, match="obs.layout"):
        policy_lib.load(cfg.export_path, obs_cfg=dataclasses.replace(cfg.env.obs, layout="seed"))

    # A resume that finds the run complete trains nothing but still reports the run's figures.
    again = run_lib.run(cfg, resume=True, command="pytest smoke", **kw)
    assert again["steps"] == 768 and again["session_compile_s"] is None
    assert again["compile_s"] == summary["compile_s"]
    assert again["steady_env_steps_per_s"] == summary["steady_env_steps_per_s"]
    assert [r["step"] for r in plot_lib.read_jsonl(os.path.join(out, run_lib.METRICS))] == [256, 512, 768]


@pytest.mark.slow
def test_smoke_training_with_real_mpc(tmp_path):
    cfg = dataclasses.replace(
        config_lib.preset("smoke"),
        out_dir=str(tmp_path / "run"),
        compilation_cache="",
        num_timesteps=2048,
        checkpoint_every=1024,
    )
    summary = run_lib.run(cfg, progress=False)
    pol = policy_lib.load(summary["policy"], env_cfg=cfg.env)
    assert pol.act(np.zeros(pol.observation_size)).shape == (cfg.env.action_size,)

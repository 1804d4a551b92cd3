"""Tests of the training CLI/config and an end-to-end smoke run (train, interrupt, resume, export).

The smoke run uses the cheap stand-in solver and track of ``test_env`` (see its docstring); the same run
with the real JAX MPC is the ``slow`` tier (``make test-slow``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
import test_env  # the stand-ins (tests/ is on sys.path under pytest)

from jaxrace import cli
from jaxrace import policy as policy_lib
from train import __main__ as train_main
from train import config as config_lib
from train import flags, layout
from train import plot as plot_lib
from train import run as run_lib
from train import sac as sac_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# --------------------------------------------------------------------------------------------------------
# Config and CLI
# --------------------------------------------------------------------------------------------------------


def test_help_all_lists_documented_flags(capsys):
    with pytest.raises(SystemExit) as e:
        config_lib.parse_args(["--help-all"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--num_envs", "--grad_updates_per_step", "--discounting", "--hidden_layer_sizes", "--seed"):
        assert flag in out
    assert "--env.reward.lambda_prog" in out and "--env.ego_solver.iterations" in out
    # Help comes from the Attributes: docstrings, defaults from the preset.
    assert "Adam learning rate of actor and critic" in out
    assert "(default: 2000000)" in out


def test_help_is_short_and_loads_no_jax():
    """``python -m train --help``: the main options, a pointer to --help-all, and no JAX import."""
    code = (
        "import sys\n"
        "from train import __main__ as m\n"
        "try:\n    m.main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print('JAX LOADED' if 'jax' in sys.modules else 'NO JAX')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-1] == "NO JAX" and len(lines) < 60
    assert "--help-all" in proc.stdout and "--resume" in proc.stdout and "--out_dir" in proc.stdout
    assert "--env.reward.k1" not in proc.stdout  # the nested fields are in --help-all


def test_flag_table_is_current():
    """train/flags.json (the CLI's fields, read before JAX loads) is what the config classes generate."""
    stored = json.loads(flags.TABLE.read_text())
    assert stored == json.loads(json.dumps(config_lib.flag_table())), (
        "train/flags.json is out of date: regenerate it with `python -m train.config`"
    )
    assert {f["name"] for f in stored["fields"]} >= {"num_envs", "env.ego_mpc.w_avoid", "env.reward.k1"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--preset", "foo"], "argument --preset: invalid choice: 'foo'"),
        (["--num_envs", "-3"], "--num_envs must be >= 1, got -3"),
        (["--bogus", "1"], "unrecognized arguments: --bogus"),
        (["--resume", "--force"], "not allowed with argument"),
    ],
)
def test_cli_errors_are_one_line_before_jax(argv, message):
    proc = subprocess.run(
        [sys.executable, "-m", "train", *argv], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("python -m train: error: ") and message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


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
    assert cfg.env.action_size == 5 and cfg.normalize_observations is False and ns.resume and not ns.force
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
        (["--env.reward.lead_potential", "0.5", "--discounting", "0.99"], "potential_gamma 0.995 must equal"),
        (["--env.reward.lead_potential", "-1"], "lead_potential must be >= 0"),
    ],
)
def test_invalid_values_fail_before_compiling(argv, match):
    with pytest.raises(ValueError, match=match):
        config_lib.parse_args(argv)


def test_main_reports_invalid_config(capsys, tmp_path):
    out = tmp_path / "run"
    assert train_main.main(["--num_envs", "-3", "--out_dir", str(out)]) == 2
    assert "--num_envs must be >= 1" in capsys.readouterr().err
    # A nested config's own check (after JAX loads, before anything compiles or is written).
    argv = ["--env.ego_mpc.ref_nodes", "10", "20", "40", "--out_dir", str(out)]
    assert train_main.main(argv) == 2
    assert "outside the horizon" in capsys.readouterr().err and not out.exists()


def test_attribute_docs_parser():
    docs = config_lib.attribute_docs(config_lib.TrainConfig)
    assert docs["num_envs"].startswith("parallel environments")
    assert "gamma" in docs["discounting"]
    # Shared entries ("a, b: text") apply to each name.
    from jaxrace import env as env_lib

    d = config_lib.attribute_docs(env_lib.EnvConfig)
    assert d["ego_mpc"] == d["opp_mpc"] and d["ego_mpc"]


# --------------------------------------------------------------------------------------------------------
# The output folder: never delete what training did not write
# --------------------------------------------------------------------------------------------------------


def _fake_run(d, marked=True, step=256):
    """A folder as a training run leaves it (tiny files), plus a file of the user's."""
    (d / layout.CHECKPOINTS).mkdir(parents=True)
    ckpt = d / layout.CHECKPOINTS / f"step_{step:012d}.npz"
    ckpt.write_bytes(b"state")
    config = json.loads(flags.TABLE.read_text())["defaults"]["paper"]
    nested: dict = {}
    for k, v in config.items():  # the record stores the config nested, as train.run writes it
        *heads, leaf = k.split(".")
        node = nested
        for h in heads:
            node = node.setdefault(h, {})
        node[leaf] = v
    nested["out_dir"] = str(d)
    layout.write_record(d, {"path": str(ckpt), "step": step, "config": nested, "wall_s": 1.0})
    for name in (layout.METRICS, layout.CURVE, layout.POLICY, layout.SUMMARY):
        (d / name).write_text("x")
    (d / "notes.txt").write_text("the user's")
    (d / "plots").mkdir()
    if marked:
        cli.write_marker(d, "train")
    return d


def test_out_dir_refusals_name_the_way_on(tmp_path, capsys):
    def err(argv):
        rc = train_main.main(argv)
        assert rc == 2
        text = capsys.readouterr().err
        assert text.startswith("python -m train: error: ") and len(text.strip().splitlines()) == 1
        return text

    run = _fake_run(tmp_path / "run")
    before = sorted(p.name for p in run.rglob("*"))
    text = err(["--out_dir", str(run)])
    assert "holds a training run (checkpoint at step 256)" in text
    assert "continue it with --resume, start it over with --force, or choose another --out_dir" in text
    old = _fake_run(tmp_path / "old", marked=False)  # an older version's run: no marker, a checkpoint.json
    assert "holds a training run" in err(["--out_dir", str(old)])

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    for extra in ([], ["--force"]):
        assert "is not a jaxrace output folder" in err(["--out_dir", str(foreign), *extra])
    (tmp_path / "a_file").write_text("x")
    assert "is an existing file" in err(["--out_dir", str(tmp_path / "a_file")])
    other = tmp_path / "eval_out"
    other.mkdir()
    cli.write_marker(other, "eval")
    (other / "table.md").write_text("x")
    for extra in ([], ["--force"]):
        assert "holds the output of 'python -m eval'" in err(["--out_dir", str(other), *extra])

    absent = tmp_path / "absent"
    assert "--resume: nothing to resume" in err(["--out_dir", str(absent), "--resume"])
    assert not absent.exists()  # creates nothing
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    cli.write_marker(fresh, "train")  # a run stopped before its first checkpoint
    assert "wrote no checkpoint yet" in err(["--out_dir", str(fresh), "--resume"])
    assert "stopped before its first checkpoint: start it over with --force" in err(["--out_dir", str(fresh)])
    # Resumed with other flags: refused, naming the flag, before JAX loads.
    text = err(["--out_dir", str(run), "--resume", "--learning_rate", "0.001"])
    assert "--learning_rate 0.0003 vs 0.001" in text
    # Only the flags that may change on a resume pass the check (the stored checkpoint is a stand-in, so stop
    # there: layout.check is what main runs).
    plan = layout.check(run, resume=True)
    layout.check_resume_config(plan.record, {**plan.record["config"], "num_timesteps": 10**7}, run)
    # A record written before a training field existed resumes with the value that reproduces it.
    legacy = {**plan.record, "config": {k: v for k, v in plan.record["config"].items() if k != "init_from"}}
    layout.check_resume_config(legacy, {**plan.record["config"], "init_from": ""}, run)
    with pytest.raises(cli.UsageError, match="--init_from '' vs 'x.npz'"):
        layout.check_resume_config(legacy, {**plan.record["config"], "init_from": "x.npz"}, run)
    # A run recorded before the avoidance hinge's blend trained with the plain hinge: resumed with the blend it
    # is refused, naming the field; with the plain hinge it resumes.
    cfg = plan.record["config"]
    old_env = {
        **cfg["env"],
        "ego_mpc": {k: v for k, v in cfg["env"]["ego_mpc"].items() if k != "avoid_smoothing"},
    }
    old_env["opp_mpc"] = {k: v for k, v in cfg["env"]["opp_mpc"].items() if k != "avoid_smoothing"}
    before_blend = {**plan.record, "config": {**cfg, "env": old_env}}
    with pytest.raises(cli.UsageError, match="--env.ego_mpc.avoid_smoothing 0.0 vs 0.05"):
        layout.check_resume_config(before_blend, cfg, run)
    plain = {
        **cfg,
        "env": {
            **cfg["env"],
            **{m: {**cfg["env"][m], "avoid_smoothing": 0.0} for m in ("ego_mpc", "opp_mpc")},
        },
    }
    layout.check_resume_config(before_blend, plain, run)
    assert plan.mode == "resume" and plan.record["step"] == 256
    assert sorted(p.name for p in run.rglob("*")) == before  # nothing touched by any of it
    assert (foreign / "thesis.tex").read_text() == "precious"


def test_force_replaces_only_what_training_writes(tmp_path):
    run = _fake_run(tmp_path / "run")
    (run / ".tmp-abc").write_bytes(b"torn")  # an interrupted atomic write
    plan = layout.check(run, force=True)
    assert plan.mode == "restart"
    layout.prepare(plan)
    assert sorted(p.name for p in run.iterdir()) == [cli.MARKER, layout.CHECKPOINTS, "notes.txt", "plots"]
    assert not any((run / layout.CHECKPOINTS).iterdir())
    assert (run / "notes.txt").read_text() == "the user's" and cli.read_marker(run)["tool"] == "train"
    # An older version's run is marked when started over.
    old = _fake_run(tmp_path / "old", marked=False)
    layout.prepare(layout.check(old, force=True))
    assert cli.read_marker(old)["tool"] == "train" and (old / "notes.txt").exists()


def test_checkpoint_commit_survives_a_kill_at_every_point(tmp_path):
    """commit_checkpoint writes the state, then the record, then prunes: killed between any two, the record
    names a complete file, and the next resume removes the unrecorded one."""
    out = tmp_path / "run"
    layout.prepare(layout.Plan(str(out), "new"))

    def write_state(path):
        cli.atomic_write(path, f"state {path}")

    for step in (256, 512, 768):
        layout.commit_checkpoint(out, step, {"step": step, "config": {}}, write_state)
    names = sorted(p.name for p in (out / layout.CHECKPOINTS).iterdir())
    assert names == ["step_000000000512.npz", "step_000000000768.npz"]  # KEEP_CHECKPOINTS = 2

    class Killed(Exception):
        pass

    def killed(*_):
        raise Killed

    # Killed after the state file, before the record: the record still names step 768, which exists.
    original = layout.write_record
    layout.write_record = killed
    try:
        with pytest.raises(Killed):
            layout.commit_checkpoint(out, 1024, {"step": 1024, "config": {}}, write_state)
    finally:
        layout.write_record = original
    record = layout.read_record(out)
    assert record["step"] == 768 and os.path.isfile(record["path"])
    assert os.path.isfile(layout.checkpoint_path(out, 1024))
    # Killed inside the state write (its temporary file is left): nothing named changes.
    (out / layout.CHECKPOINTS / ".tmp-xyz").write_bytes(b"torn")
    plan = layout.check(out, resume=True)
    layout.prepare(plan)
    names = sorted(p.name for p in (out / layout.CHECKPOINTS).iterdir())
    assert names == ["step_000000000512.npz", "step_000000000768.npz"]
    # The record's path is found from another working directory too.
    relative = {**record, "path": os.path.relpath(record["path"], tmp_path)}
    layout.write_record(out, relative)
    assert layout.read_record(out)["path"] == layout.checkpoint_path(out, 768)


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
    cfg = smoke_config(tmp_path, eval_every=512, eval_episodes=2)
    kw = dict(solve_fn=test_env.standin_solve, track_fn=test_env.standin_track, progress=False)

    # Run 1: interrupted right after the second checkpoint was committed.
    original_write_record = layout.write_record
    commits = []

    def crash_after_second(out_dir, record):
        original_write_record(out_dir, record)
        commits.append(record["step"])
        if len(commits) == 2:
            raise Interrupt

    monkeypatch.setattr(layout, "write_record", crash_after_second)
    with pytest.raises(Interrupt):
        run_lib.run(cfg, **kw)
    monkeypatch.setattr(layout, "write_record", original_write_record)
    out = cfg.out_dir
    marker = layout.read_record(out)
    assert marker["step"] == commits[-1] == 512 and os.path.isfile(marker["path"])
    assert cli.read_marker(out)["tool"] == "train"
    # Started again without --resume: refused, and nothing is deleted.
    with pytest.raises(cli.UsageError, match="holds a training run .* continue it with --resume"):
        run_lib.run(cfg, **kw)
    rows = [json.loads(x) for x in open(os.path.join(out, layout.METRICS))]
    # A held-out scoring of the initial networks (a row of its own at step 0), then one row per chunk.
    assert [r["step"] for r in rows] == [0, 256, 512]
    assert rows[0]["episodes"] == 0 and "eval/ot_ratio" in rows[0] and "chunk_s" not in rows[0]
    assert os.path.exists(os.path.join(out, layout.CURVE))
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

    # The checkpoint reads back with the signature of a fresh state, weak types included: the resumed run
    # traces the same chunk program, so it is read from the compilation cache instead of compiled again.
    _, env = sac_lib.make_env(cfg, solve_fn=kw["solve_fn"], track_fn=kw["track_fn"])
    template = jax.eval_shape(sac_lib.Trainer(env, run_lib.settings(cfg)).init, jax.random.PRNGKey(cfg.seed))

    def signature(tree):
        return [(x.shape, x.dtype, x.weak_type) for x in jax.tree_util.tree_leaves(tree)]

    assert signature(sac_lib.load_state(marker["path"], template)) == signature(template)

    # A resume with a changed config is refused, naming the field.
    with pytest.raises(cli.UsageError, match="--learning_rate 0.0003 vs 0.001"):
        run_lib.run(dataclasses.replace(cfg, learning_rate=1e-3), resume=True, **kw)

    # Run 2: resume to the end and export, waiting for 600 transitions in the buffer before SGD goes on
    # (min_replay_size may change on a resume, without compiling the chunk again).
    summary = run_lib.run(
        dataclasses.replace(cfg, min_replay_size=600), resume=True, command="pytest smoke", **kw
    )
    assert summary["resumed_from"] == 512 and summary["steps"] >= cfg.num_timesteps
    rows = [json.loads(x) for x in open(os.path.join(out, layout.METRICS))]
    assert [r["step"] for r in rows] == [0, 256, 512, 768]
    scored = [r for r in rows if "eval/ot_ratio" in r]
    rows = rows[1:]  # the chunks
    # The stored buffer held 512; 8 transitions per vector step reach 600 at the 11th of the chunk's 32.
    steps_per_chunk = cfg.log_every // cfg.num_envs
    assert rows[2]["training/gradient_steps"] - rows[1]["training/gradient_steps"] == steps_per_chunk - 10
    assert rows[1]["training/gradient_steps"] - rows[0]["training/gradient_steps"] == steps_per_chunk
    # Held-out scorings before training, at the 512 mark and at the end: the policy beside the benchmark, paired.
    assert [r["step"] for r in scored] == [0, 512, 768]
    for r in scored:
        assert (
            r["eval/episodes"] == 2 and r["eval/ot_ratio_lo"] <= r["eval/ot_ratio"] <= r["eval/ot_ratio_hi"]
        )
        assert r["eval/benchmark_overtake_time_s"] > 0
        assert 0.0 <= r["eval/policy_gate"] <= r["eval/policy_gate_open"] <= 1.0
    # The best held-out policy so far is kept beside the last one.
    best = policy_lib.load(os.path.join(out, layout.BEST_POLICY))
    best_ratio = max(r["eval/ot_ratio"] for r in scored)
    assert best.meta["training"]["best_held_out"]["held_out_ot_ratio"] == best_ratio
    assert best.meta["training"]["best_held_out"]["step"] == next(
        r["step"] for r in scored if r["eval/ot_ratio"] == best_ratio
    )
    assert layout.read_record(out)["step"] == 768
    # The full state was restored: SGD continued from the interrupted run's count.
    assert rows[-1]["training/gradient_steps"] > rows[1]["training/gradient_steps"]
    assert len(os.listdir(os.path.join(out, "checkpoints"))) <= layout.KEEP_CHECKPOINTS
    # Each call's first chunk is flagged as compiling and left out of the steady rate.
    assert [r["compiling"] for r in rows] == [True, False, True]
    # Like with like: the summary's figures are the rows' (rounded) chunk times, rounded the summary's way.
    assert summary["compile_s"] == round(rows[0]["chunk_s"], 1)
    assert summary["steady_env_steps_per_s"] == round(256 / rows[1]["chunk_s"], 1)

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
    assert again["steps"] == 768 and again["call_compile_s"] is None
    assert again["compile_s"] == summary["compile_s"]
    assert again["steady_env_steps_per_s"] == summary["steady_env_steps_per_s"]
    assert [r["step"] for r in plot_lib.read_jsonl(os.path.join(out, layout.METRICS))] == [0, 256, 512, 768]

    # A new run started from this run's networks (--init_from): its step count and episodes start afresh,
    # its SGD continues from the checkpoint's state; a checkpoint whose networks mean something else is
    # refused before anything is written.
    ckpt = layout.read_record(out)["path"]
    ft = dataclasses.replace(
        cfg,
        out_dir=str(tmp_path / "ft"),
        export_path="",
        num_timesteps=256,
        eval_every=-1,
        init_from=ckpt,
    )
    for bad, words in [
        (dataclasses.replace(ft, hidden_layer_sizes=(8,)), "hidden_layer_sizes: the checkpoint has"),
        (dataclasses.replace(ft, init_from=str(tmp_path / "none.npz")), "no such file"),
        (dataclasses.replace(ft, init_from=os.path.join(out, layout.METRICS)), "not a training checkpoint"),
    ]:
        with pytest.raises(cli.UsageError, match=words):
            run_lib.run(bad, **kw)
        assert not os.path.exists(ft.out_dir)


@pytest.mark.slow
def test_init_from_reads_the_training_state_into_another_world(tmp_path):
    cfg = smoke_config(tmp_path, num_timesteps=256, eval_every=-1, export_path="")
    kw = dict(solve_fn=test_env.standin_solve, track_fn=test_env.standin_track, progress=False)
    run_lib.run(cfg, **kw)
    rows = plot_lib.read_jsonl(os.path.join(cfg.out_dir, layout.METRICS))
    ckpt = layout.read_record(cfg.out_dir)["path"]
    _, env = sac_lib.make_env(cfg, solve_fn=kw["solve_fn"], track_fn=kw["track_fn"])
    template = jax.eval_shape(sac_lib.Trainer(env, run_lib.settings(cfg)).init, jax.random.PRNGKey(cfg.seed))
    ft = dataclasses.replace(cfg, out_dir=str(tmp_path / "ft"), init_from=ckpt)
    # The training state reads into a world whose env state has other arrays; the whole carry does not. That
    # world's policy also decides every 4 steps (refs.decision_steps: the same networks, held actions).
    held = dataclasses.replace(cfg.env.refs, decision_steps=4)
    other = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, opp_own_chains=True, refs=held))
    _, other_env = sac_lib.make_env(other, solve_fn=kw["solve_fn"], track_fn=kw["track_fn"])
    other_template = jax.eval_shape(
        sac_lib.Trainer(other_env, run_lib.settings(other)).init, jax.random.PRNGKey(cfg.seed)
    )
    with pytest.raises(ValueError, match="holds .* arrays"):
        sac_lib.load_state(ckpt, other_template)
    same = jax.tree_util.tree_leaves(sac_lib.load_state(ckpt, template).training)
    read = jax.tree_util.tree_leaves(sac_lib.load_training(ckpt, other_template))
    assert len(read) == len(same) and all(np.array_equal(a, b) for a, b in zip(read, same))
    tuned = run_lib.run(dataclasses.replace(ft, env=other.env), **kw)
    ft_rows = plot_lib.read_jsonl(os.path.join(ft.out_dir, layout.METRICS))
    assert tuned["steps"] == 256 and [r["step"] for r in ft_rows] == [256]
    assert ft_rows[0]["training/gradient_steps"] > rows[-1]["training/gradient_steps"]
    # 256 control steps of 8 lanes in decisions of 4: 8 vectorised steps of 8 transitions, with an SGD block
    # from the one that fills the fresh replay to a batch (32) on; episode lengths in control steps (the
    # 20-step episodes end on decision boundaries)
    vector_steps, first_sgd = 256 // (8 * 4), -(-cfg.batch_size // 8)
    grew = ft_rows[0]["training/gradient_steps"] - rows[-1]["training/gradient_steps"]
    assert grew == (vector_steps - first_sgd + 1) * cfg.grad_updates_per_step
    assert 4 < ft_rows[0]["episode/length"] <= 20


# python -m train on the point-mass env of benchmarks.standin (compiles in seconds).
TOY_TRAIN = (
    "import sys\n"
    "from benchmarks import standin\n"
    "from train import __main__ as train_main\n"
    "with standin.patched_env():\n"
    "    sys.exit(train_main.main(sys.argv[1:]))\n"
)


def test_ctrl_c_stops_training_at_once_naming_the_kept_checkpoint(tmp_path):
    signum, status = signal.SIGINT, 130
    out = tmp_path / "run"
    argv = ["--preset", "smoke", "--out_dir", str(out), "--compilation_cache", "", "--num_envs", "4"]
    argv += ["--batch_size", "16", "--replay_size", "1000", "--hidden_layer_sizes", "8"]
    argv += ["--num_timesteps", "1000000", "--log_every", "16", "--checkpoint_every", "16"]
    logs = tmp_path / "stdout", tmp_path / "stderr"
    with open(logs[0], "w") as so, open(logs[1], "w") as se:
        proc = subprocess.Popen([sys.executable, "-c", TOY_TRAIN, *argv], cwd=ROOT, stdout=so, stderr=se)
        try:
            deadline = time.time() + 240
            while not (out / layout.RECORD).exists():
                assert proc.poll() is None, logs[1].read_text()[-3000:]
                assert time.time() < deadline, "no checkpoint in time"
                time.sleep(0.2)
            time.sleep(1.0)  # into the next chunk
            sent = time.time()
            proc.send_signal(signum)
            proc.wait(timeout=30)
            stopped_s = time.time() - sent
        finally:
            if proc.poll() is None:
                proc.kill()
    err = logs[1].read_text()
    assert proc.returncode == status, err[-3000:]
    assert stopped_s < 10
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    record = layout.read_record(out)
    name = signal.Signals(signum).name
    assert last.startswith(f"python -m train: interrupted ({name}); checkpoint at step "), last
    assert f"({record['path']})" in last and "--resume` continues from it" in last, last
    assert os.path.isfile(record["path"]) and record["step"] >= 16
    assert layout.check(out, resume=True).mode == "resume"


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


@pytest.mark.parametrize("flag", ["--guided_solves", "--step_blend"])
def test_env_bench_refuses_a_negative_override(capsys, flag):
    from train import bench

    with pytest.raises(SystemExit) as e:
        bench.main([flag, "-1", "--num_envs", "1"])
    assert e.value.code == 2
    assert f"{flag} must be >= 0 (0: the preset's), got -1" in capsys.readouterr().err

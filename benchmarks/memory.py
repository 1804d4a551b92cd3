"""Peak memory of training.

A short training run through the train package's API (:func:`train.run.run` on the ``paper`` preset: the
default env with both JAX MPCs, brax SAC, the full driver with its checkpoint and export) at ``num_envs`` lanes
with a ``replay_size`` buffer, in a **child process** (``python -m benchmarks.memory``), so that its peak
resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of the child) counts the run alone: the
compilation, the replay buffer, the SGD steps and the final checkpoint (which copies the buffer to the host
and into the ``.npz``). ``min_replay_size = 0`` so that the SGD branch runs from the first step.

The buffer's own size is ``replay_size`` transitions of (2 observations + action + reward, discount and
truncation) float32 — reported beside the peak.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

RESULT_PREFIX = "BENCH_MEMORY_RESULT "


def train_config(num_envs: int, replay_size: int, vector_steps: int, out_dir: str, seed: int, standin: bool):
    """The :class:`train.config.TrainConfig` of the measured run: ``vector_steps`` vectorised env steps in
    one compiled chunk (the held-out scoring off: it runs between chunks, on 32 lanes, and its program is
    not part of the training step whose memory this measures)."""
    from train import config as config_lib

    base = config_lib.preset("paper")
    if standin:
        from benchmarks import standin as standin_lib

        base = dataclasses.replace(config_lib.preset("smoke"), env=standin_lib.env_config())
    steps = num_envs * vector_steps
    return config_lib.validate(
        dataclasses.replace(
            base,
            num_timesteps=steps,
            num_envs=num_envs,
            replay_size=replay_size,
            min_replay_size=0,
            log_every=steps,
            checkpoint_every=steps,
            eval_every=-1,
            out_dir=out_dir,
            export_path="",
            seed=seed,
        )
    )


def child(argv=None) -> int:
    """Entry of the child process: run the training, print one JSON line prefixed by RESULT_PREFIX."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--num_envs", type=int, required=True)
    p.add_argument("--replay_size", type=int, required=True)
    p.add_argument("--vector_steps", type=int, required=True)
    p.add_argument("--out_dir", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--standin", action="store_true", help="the toy env of benchmarks.standin (smoke mode)")
    p.add_argument("--compilation_cache", default="")
    a = p.parse_args(argv)
    import jax

    from train import run as run_lib

    cfg = train_config(a.num_envs, a.replay_size, a.vector_steps, a.out_dir, a.seed, a.standin)
    cfg = dataclasses.replace(cfg, compilation_cache=a.compilation_cache)
    patch = contextlib.nullcontext()
    if a.standin:
        from benchmarks import standin as standin_lib

        patch = standin_lib.patched_env()
    t0 = time.perf_counter()
    with patch:
        summary = run_lib.run(cfg, progress=False)
    wall = time.perf_counter() - t0
    obs, act = cfg.env.obs.size, cfg.env.action_size
    buffer_mb = cfg.replay_size * (2 * obs + act + 3) * 4 / 2**20
    out = {
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,  # Linux: KiB
        "wall_s": round(wall, 1),
        "compile_s": summary.get("compile_s"),
        "steps": summary.get("steps"),
        "num_envs": cfg.num_envs,
        "replay_size": cfg.replay_size,
        "replay_buffer_mb": round(buffer_mb, 1),
        "device": str(jax.devices()[0]),
        "standin": a.standin,
    }
    print(RESULT_PREFIX + json.dumps(out), flush=True)
    return 0


def start(cfg) -> dict:
    """Start the training child of :class:`benchmarks.config.BenchConfig` ``cfg``; :func:`finish` collects
    it (the smoke mode overlaps it with the other sections)."""
    tmp = tempfile.TemporaryDirectory(prefix="bench_memory_")
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.memory",
        "--num_envs",
        str(cfg.memory_num_envs),
        "--replay_size",
        str(cfg.memory_replay_size),
        "--vector_steps",
        str(cfg.memory_vector_steps),
        "--out_dir",
        os.path.join(tmp.name, "train"),
        "--seed",
        str(cfg.seed),
    ]
    if cfg.standin:
        cmd.append("--standin")
    if cfg.compilation_cache:
        cmd += ["--compilation_cache", os.path.abspath(cfg.compilation_cache)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return {"proc": proc, "tmp": tmp, "cmd": cmd, "t0": time.perf_counter()}


def finish(handle: dict) -> dict:
    """Wait for the child of :func:`start`; the ``memory`` block of summary.json: ``{"train_peak_rss_mb",
    "details"}``."""
    proc, cmd = handle["proc"], handle["cmd"]
    try:
        stdout, stderr = proc.communicate()
    finally:
        handle["tmp"].cleanup()
    wall = time.perf_counter() - handle["t0"]
    lines = [ln for ln in stdout.splitlines() if ln.startswith(RESULT_PREFIX)]
    if proc.returncode != 0 or not lines:
        tail = (stderr or stdout or "").strip().splitlines()[-15:]
        raise RuntimeError(
            f"the training child {' '.join(cmd)} exited with {proc.returncode}:\n" + "\n".join(tail)
        )
    res = json.loads(lines[-1][len(RESULT_PREFIX) :])
    return {
        "train_peak_rss_mb": res.pop("peak_rss_mb"),
        "details": {**res, "process_wall_s": round(wall, 1), "how": "ru_maxrss of a child process"},
    }


def stop(handle: dict) -> None:
    """Terminate the training child of :func:`start` (the benchmark is being stopped) and remove its
    folder."""
    proc = handle["proc"]
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            proc.kill()
    handle["tmp"].cleanup()


def run(cfg) -> dict:
    """:func:`start` then :func:`finish`."""
    return finish(start(cfg))


if __name__ == "__main__":
    raise SystemExit(child())

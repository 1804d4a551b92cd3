"""What ``python -m train`` keeps in its ``--out_dir``, when it may start, start over or resume there, and how
a checkpoint is committed. Standard library only: the command checks its folder before JAX loads.

Layout of ``out_dir``::

    .jaxrace-output       the marker of a jaxrace output folder (jaxrace.cli), tool "train"
    metrics.jsonl         one JSON object per chunk of log_every env steps, and one for the held-out
                          scoring at step 0 (train.run)
    learning_curve.png    return, overtake rate, collision rate, mean Δs vs env steps (train.plot)
    checkpoints/step_000000050048.npz   the full training state (train.sac.save_state), last two kept
    checkpoint.json       the record of the latest complete checkpoint: {"path", "step", "config", "wall_s"}
    policy.npz            the exported policy (jaxrace.policy)
    policy_best.npz       the policy of the best held-out score so far (train.run)
    summary.json          steps, wall time, throughput, final metrics

What the command does with the folder it is given (:func:`check`, then :func:`prepare`):

==================================================  ==========================================================
what is at ``--out_dir``                            what happens
==================================================  ==========================================================
nothing, or an empty folder                         created (with its parents) and marked
a training run (marked "train", or holding the      refused, naming the way on: ``--resume`` continues it from
``checkpoint.json`` of an older version)            its checkpoint, ``--force`` starts it over, replacing
                                                    only :data:`OWN` (nothing else in the folder)
the output of another jaxrace tool                  refused, ``--force`` or not
any other non-empty folder, or a file               refused, ``--force`` or not
==================================================  ==========================================================

``--resume`` where there is no checkpoint to resume is refused, and creates nothing.

**Checkpoints** (:func:`commit_checkpoint`): the state goes to ``checkpoints/step_<step>.npz`` through a
temporary file and ``os.replace``; then ``checkpoint.json`` is replaced the same way; only then are older
checkpoint files removed, keeping the recorded one and the one before it. So a stop at any moment leaves the
record naming a complete file: until the record is replaced, the file it names is untouched. A checkpoint
written but not yet recorded, and temporary files of an interrupted write, are removed by the next
``--resume`` or ``--force`` (:func:`prepare`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shlex
import shutil
from pathlib import Path

from jaxrace import cli, config_io
from train import flags

TOOL = "train"
RECORD = "checkpoint.json"
CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"
CURVE = "learning_curve.png"
POLICY = "policy.npz"
BEST_POLICY = "policy_best.npz"  # the policy of the best held-out score so far
SUMMARY = "summary.json"
# Everything training writes in out_dir (and the temporary name the learning curve is drawn under).
OWN = (CHECKPOINTS, RECORD, METRICS, CURVE, POLICY, BEST_POLICY, SUMMARY, CURVE + ".tmp.png")
TMP_PREFIX = ".tmp-"  # jaxrace.cli.atomic_write's temporary files
KEEP_CHECKPOINTS = 2


@dataclasses.dataclass(frozen=True)
class Plan:
    """What :func:`prepare` will do in ``out_dir``.

    Attributes:
      out_dir: the folder.
      mode: ``"new"`` (create or use an empty folder), ``"restart"`` (``--force`` over a training run) or
        ``"resume"``.
      record: the checkpoint record a resume continues from (None otherwise).
    """

    out_dir: str
    mode: str
    record: dict | None = None


def checkpoint_path(out_dir, step: int) -> str:
    """``out_dir/checkpoints/step_<12 digits>.npz``."""
    return os.path.join(out_dir, CHECKPOINTS, f"step_{int(step):012d}.npz")


def _checkpoint_step(name: str) -> int | None:
    if name.startswith("step_") and name.endswith(".npz") and name[5:-4].isdigit():
        return int(name[5:-4])
    return None


def read_record(out_dir) -> dict | None:
    """The record of the latest complete checkpoint in ``out_dir``, or None where there is none.

    Raises:
      jaxrace.cli.UsageError: the record exists but cannot be read.
    """
    path = Path(out_dir) / RECORD
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise cli.UsageError(f"checkpoint record {str(path)!r} cannot be read ({e})") from None
    if not isinstance(record, dict) or not {"path", "step", "config"} <= set(record):
        raise cli.UsageError(f"checkpoint record {str(path)!r} lacks its path, step or config")
    # The path is stored as the writer named it (relative to its working directory): from elsewhere, the
    # file of that name in this folder's checkpoints/ is the one meant.
    here = checkpoint_path(out_dir, record["step"])
    if not os.path.isfile(record["path"]) and os.path.isfile(here):
        record = {**record, "path": here}
    return record


def holds_run(out_dir) -> bool:
    """Whether ``out_dir`` is a folder holding a training run (the train marker, or an older version's
    checkpoint record)."""
    path = Path(out_dir)
    if not path.is_dir():
        return False
    marker = cli.read_marker(path)
    return (marker is not None and marker["tool"] == TOOL) or (path / RECORD).is_file()


def check(out_dir, resume: bool = False, force: bool = False) -> Plan:
    """Check, without writing anything, that training may start (``resume=False``), start over
    (``force``) or resume in ``out_dir`` (rules: module docstring).

    Raises:
      jaxrace.cli.UsageError: naming the folder and the way on.
    """
    d = str(out_dir)
    if resume and force:
        raise cli.UsageError("--resume continues a run and --force starts it over: give one of them")
    if holds_run(d):
        if resume:
            record = read_record(d)
            if record is None:
                raise cli.UsageError(
                    f"--resume: --out_dir {d!r} holds a training run that wrote no checkpoint yet, so there is "
                    "nothing to resume; start it over with --force"
                )
            if not os.path.isfile(record["path"]):
                raise cli.UsageError(
                    f"--resume: checkpoint {record['path']!r} named in {os.path.join(d, RECORD)} is missing; "
                    "start the run over with --force"
                )
            _check_writable(d)
            return Plan(d, "resume", record)
        if force:
            _check_writable(d)
            return Plan(d, "restart")
        record = read_record(d)
        if record is None:
            raise cli.UsageError(
                f"--out_dir {d!r} holds a training run stopped before its first checkpoint: start it over "
                "with --force, or choose another --out_dir"
            )
        raise cli.UsageError(
            f"--out_dir {d!r} holds a training run (checkpoint at step {int(record['step']):,}): continue it "
            "with --resume, start it over with --force, or choose another --out_dir"
        )
    if resume:
        raise cli.UsageError(f"--resume: nothing to resume, --out_dir {d!r} holds no training run")
    marker = cli.read_marker(d) if Path(d).is_dir() else None
    if marker is not None:
        raise cli.UsageError(
            f"--out_dir {d!r} holds the output of 'python -m {marker['tool']}'; choose another --out_dir"
        )
    cli.check_out_dir(d, tool=TOOL, flag="--out_dir")
    return Plan(d, "new")


def _check_writable(d: str):
    if not os.access(d, os.W_OK | os.X_OK):
        raise cli.UsageError(f"--out_dir {d!r}: the folder is not writable")


# Training fields added after checkpoints were written, with the value that reproduces those runs: a record
# without one resumes as if it had been given.
LEGACY_TRAIN_VALUES = {"init_from": ""}


def check_resume_config(record: dict, values: dict, out_dir) -> None:
    """Refuse a resume whose configuration (``values``: dotted names, or a nested dict) differs from the
    checkpointed run's in a field other than :data:`train.flags.RESUME_FREE`, naming each field."""
    config = {**LEGACY_TRAIN_VALUES, **record["config"]}
    if isinstance(config.get("env"), dict):
        config["env"] = config_io.upgrade_env(config["env"])
    stored = config_io.flatten(config)
    now = config_io.flatten(values) if any(isinstance(v, dict) for v in values.values()) else dict(values)
    for k in flags.RESUME_FREE:
        stored.pop(k, None)
        now.pop(k, None)
    diff = [f"--{k} {va!r} vs {vb!r}" for k, va, vb in config_io.differences(stored, now)]
    if diff:
        raise cli.UsageError(
            f"--resume: the configuration differs from the checkpointed run in {str(out_dir)!r} (stored vs "
            f"now): {'; '.join(diff)}; resume with the run's flags, or start it over with --force"
        )


def _remove(path: Path):
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _remove_temporaries(folder: Path):
    if folder.is_dir():
        for p in folder.iterdir():
            if p.name.startswith(TMP_PREFIX) and p.is_file():
                p.unlink()


def prepare(plan: Plan) -> None:
    """Make ``plan.out_dir`` ready (after :func:`check`): create and mark a new folder; for a restart remove
    :data:`OWN` and temporary files (nothing else); for a resume remove temporary files and checkpoints
    newer than the record (written, never recorded)."""
    out = Path(plan.out_dir)
    if plan.mode == "restart":
        for name in OWN:
            _remove(out / name)
        _remove_temporaries(out)
    elif plan.mode == "resume":
        _remove_temporaries(out)
        ckpts = out / CHECKPOINTS
        _remove_temporaries(ckpts)
        if ckpts.is_dir():
            for p in ckpts.iterdir():
                step = _checkpoint_step(p.name)
                if step is not None and step > int(plan.record["step"]):
                    p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    if plan.mode != "resume" or cli.read_marker(out) is None:
        cli.write_marker(out, TOOL)
    (out / CHECKPOINTS).mkdir(exist_ok=True)


def write_record(out_dir, record: dict) -> None:
    """Replace ``checkpoint.json`` atomically."""
    cli.atomic_write(Path(out_dir) / RECORD, json.dumps(record, indent=1, sort_keys=True) + "\n")


def commit_checkpoint(out_dir, step: int, meta: dict, write_state) -> dict:
    """Write checkpoint ``step``: ``write_state(path)`` (atomic), then the record, then remove all but the
    :data:`KEEP_CHECKPOINTS` newest checkpoint files up to ``step`` (module docstring). Returns the
    record ``{"path", **meta}``."""
    path = checkpoint_path(out_dir, step)
    write_state(path)
    record = {"path": path, **meta}
    write_record(out_dir, record)
    kept = []
    for p in sorted((Path(out_dir) / CHECKPOINTS).iterdir(), key=lambda p: p.name, reverse=True):
        s = _checkpoint_step(p.name)
        if s is None:
            continue
        if s <= step and len(kept) < KEEP_CHECKPOINTS:
            kept.append(p)
        else:
            p.unlink()
    return record


def interrupt_note(out_dir, argv) -> str:
    """What a stop leaves in ``out_dir`` and how to go on, for ``PROG: interrupted (...); <note>``."""
    if not holds_run(out_dir):
        return "nothing was written"
    try:
        record = read_record(out_dir)
    except cli.UsageError:
        record = None
    again = [a for a in argv if a not in ("--resume", "--force")]
    if record is None:
        cmd = " ".join([flags.PROG, *map(shlex.quote, again), "--force"])
        return f"no checkpoint was written yet; `{cmd}` starts the run over"
    cmd = " ".join([flags.PROG, *map(shlex.quote, again), "--resume"])
    return f"checkpoint at step {int(record['step']):,} kept ({record['path']}); `{cmd}` continues from it"

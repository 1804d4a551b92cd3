"""The command line of ``python -m train``, built without importing JAX.

Every field of :class:`train.config.TrainConfig` — with dotted names, every field of the nested
:class:`jaxrace.env.EnvConfig` and its sub-configs — is a flag ``--<field> VALUE``; its help is the field's
entry in the ``Attributes:`` section of its class docstring. Those classes live in modules that import JAX
(seconds), so the flags are read from :data:`TABLE`, ``train/flags.json``: each field's name, type and help
and every preset's defaults, generated from the classes by ``python -m train.config`` (``tests/test_train.py``
fails when it is out of date). The command line is parsed, and the training fields' values checked
(:func:`check_values`), from the table alone; :mod:`train.config` builds the config objects afterwards.

``--help`` lists the main options; ``--help-all`` every field with its documentation and default.
Standard library only.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import sys
from pathlib import Path

from jaxrace import cli

PROG = "python -m train"
TABLE = Path(__file__).with_name("flags.json")
PRESETS = ("paper", "quick", "smoke")

# Fields that may differ between an interrupted run and its --resume.
RESUME_FREE = (
    "out_dir",
    "export_path",
    "compilation_cache",
    "num_timesteps",
    "log_every",
    "checkpoint_every",
    "eval_every",
    "eval_episodes",
    "min_replay_size",
)
# The fields ``--help`` shows (``--help-all``: all of them).
MAIN_FIELDS = (
    "out_dir",
    "num_timesteps",
    "num_envs",
    "seed",
    "log_every",
    "checkpoint_every",
    "export_path",
    "compilation_cache",
)
DESCRIPTION = (
    "Train the strategic SAC policy of the RL-guided MPC defender (the paper's Sec. III-C, IV-A) with brax's SAC on "
    "procedurally generated tracks, both cars driven by the JAX MPC."
)
USAGE = (
    f"{PROG} [-h | --help-all] [--preset {{{','.join(PRESETS)}}}] [--resume | --force] [--<field> VALUE ...]"
)


@functools.lru_cache(maxsize=1)
def table() -> dict:
    """The field table ``{"fields": [{"name", "kind", "nargs", "optional", "group", "help"}, ...],
    "defaults": {preset: {dotted name: value}}}`` (module docstring)."""
    try:
        return json.loads(TABLE.read_text())
    except (OSError, ValueError) as e:
        raise RuntimeError(f"{TABLE}: cannot read the table of training flags ({e})") from e


class Parser(argparse.ArgumentParser):
    """argparse with its errors as one-line :class:`jaxrace.cli.UsageError` (no usage block)."""

    def error(self, message):
        raise cli.UsageError(f"{message} (`{PROG} --help` lists the options)")


def first_clause(text: str) -> str:
    """``text`` up to its first ``": "``, ``"; "`` or ``". "`` outside parentheses (a one-line help)."""
    depth = 0
    for i, ch in enumerate(text):
        depth += ch == "("
        depth -= ch == ")"
        if depth == 0 and ch in ":;." and text[i + 1 : i + 2] in (" ", ""):
            return text[:i]
    return text


def _value_type(field: dict):
    kind = {"int": int, "float": float, "str": str}[field["kind"]]
    if not field["optional"]:
        return kind
    return lambda s: None if s.lower() == "none" else kind(s)


def _show(value) -> str:
    if isinstance(value, list):
        return " ".join(str(v) for v in value) or "(empty)"
    if value is None:
        return "none"
    return repr(value) if isinstance(value, str) else str(value)


class _Help(argparse.Action):
    """``--help`` / ``--help-all``: print the short or the full help of the chosen preset and exit."""

    def __init__(self, option_strings, dest, preset="paper", **kw):
        self.preset = preset
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        text = build_parser(self.preset, full=option_string == "--help-all").format_help()
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except BrokenPipeError:  # `python -m train --help-all | head`: the reader stopped, nothing is wrong
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        parser.exit()


def build_parser(preset: str = "paper", full: bool = True) -> Parser:
    """The parser of ``python -m train`` with ``preset``'s defaults in the help. Every field is a flag either
    way; ``full=False`` hides all but :data:`MAIN_FIELDS` from the help text."""
    tab = table()
    defaults = tab["defaults"][preset]
    n = len(tab["fields"])
    p = Parser(
        prog=PROG,
        usage=USAGE,
        description=DESCRIPTION,
        add_help=False,
        epilog=None
        if full
        else (
            f"Every field of the training configuration is a flag ({n} in all; nested ones by dotted name, "
            "e.g. --env.reward.lambda_prog 0.5, --env.ego_solver.iterations 2, --no-env.opp_attack): "
            f"`{PROG} --help-all` lists them with their documentation and defaults."
        ),
    )
    p.add_argument("-h", "--help", action=_Help, preset=preset, help="show the main options and exit")
    p.add_argument(
        "--help-all", action=_Help, preset=preset, help=f"list every configuration field ({n} flags) and exit"
    )
    p.add_argument(
        "--preset", choices=PRESETS, default="paper", help="the defaults to start from (default: paper)"
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out_dir from its latest checkpoint, with the run's flags (only "
        f"{', '.join('--' + n for n in RESUME_FREE)} may change)",
    )
    mode.add_argument(
        "--force",
        action="store_true",
        help="start the run in --out_dir over (replaces the files training writes there, nothing else)",
    )
    groups: dict[str, argparse._ArgumentGroup] = {}
    main = None if full else p.add_argument_group("main training options")
    for f in tab["fields"]:
        name = f["name"]
        if full:
            if f["group"] not in groups:
                groups[f["group"]] = p.add_argument_group(f["group"])
            g, shown = groups[f["group"]], True
        else:
            g, shown = (main, True) if name in MAIN_FIELDS else (p, False)
        text = f["help"] if full else first_clause(f["help"])
        text = (
            f"{text.rstrip('.')} (default: {_show(defaults[name])})"
            if text
            else f"default: {_show(defaults[name])}"
        )
        text = text.replace("%", "%%") if shown else argparse.SUPPRESS
        if f["kind"] == "bool":
            g.add_argument(
                f"--{name}",
                dest=name,
                action=argparse.BooleanOptionalAction,
                default=argparse.SUPPRESS,
                help=text,
            )
            continue
        kw = {"type": _value_type(f), "metavar": f["kind"].upper() + ("|none" if f["optional"] else "")}
        if f["nargs"] is not None:
            kw["nargs"] = f["nargs"]
        g.add_argument(f"--{name}", dest=name, default=argparse.SUPPRESS, help=text, **kw)
    return p


@dataclasses.dataclass(frozen=True)
class Command:
    """A parsed command line.

    Attributes:
      preset: the preset named by ``--preset``.
      resume, force: ``--resume`` / ``--force``.
      updates: the fields given on the command line, ``{dotted name: value}`` (sequences as tuples).
      values: every field's value, ``{dotted name: value}``: the preset's defaults with ``updates``.
      argv: the command line.
    """

    preset: str
    resume: bool
    force: bool
    updates: dict
    values: dict
    argv: tuple[str, ...]


def parse(argv=None) -> Command:
    """Parse and check a command line without importing JAX.

    Raises:
      jaxrace.cli.UsageError: a malformed or unknown flag, or an invalid training value (naming the flag).
      SystemExit: after printing ``--help`` / ``--help-all``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = Parser(prog=PROG, add_help=False)
    pre.add_argument("--preset", choices=PRESETS, default="paper")
    known, _ = pre.parse_known_args(argv)
    ns = vars(build_parser(known.preset).parse_args(argv))
    names = {f["name"] for f in table()["fields"]}
    updates = {k: tuple(v) if isinstance(v, list) else v for k, v in ns.items() if k in names}
    values = {**table()["defaults"][known.preset], **updates}
    try:
        check_values(values)
    except ValueError as e:
        raise cli.UsageError(str(e)) from None
    return Command(known.preset, ns["resume"], ns["force"], updates, values, tuple(argv))


def check_values(v) -> None:
    """Reject impossible values of the training fields (``v``: a mapping with at least the top-level names;
    the nested configs check themselves on construction) with a ``ValueError`` naming the flag."""
    pos = (
        "num_timesteps",
        "num_envs",
        "batch_size",
        "replay_size",
        "grad_updates_per_step",
        "log_every",
        "checkpoint_every",
    )
    for name in pos:
        if v[name] < 1:
            raise ValueError(f"--{name} must be >= 1, got {v[name]}")
    for name in ("min_replay_size", "bank_size", "resets_per_step"):
        if v[name] < 0:
            raise ValueError(f"--{name} must be >= 0, got {v[name]}")
    if v.get("eval_every", 0) < -1:
        raise ValueError(
            f"--eval_every must be -1 (never), 0 (every 5 %) or a number of steps, got {v['eval_every']}"
        )
    if v.get("eval_episodes", 1) < 1:
        raise ValueError(f"--eval_episodes must be >= 1, got {v['eval_episodes']}")
    if not v["learning_rate"] > 0:
        raise ValueError(f"--learning_rate must be > 0, got {v['learning_rate']}")
    if not 0 < v["discounting"] < 1:
        raise ValueError(f"--discounting must lie in (0, 1), got {v['discounting']}")
    if not 0 < v["tau"] <= 1:
        raise ValueError(f"--tau must lie in (0, 1], got {v['tau']}")
    if not v["reward_scaling"] > 0:
        raise ValueError(f"--reward_scaling must be > 0, got {v['reward_scaling']}")
    sizes = tuple(v["hidden_layer_sizes"])
    if not sizes or min(sizes) < 1:
        raise ValueError(f"--hidden_layer_sizes must be positive layer widths, got {sizes}")
    if v["replay_size"] < v["batch_size"]:
        raise ValueError(
            f"--replay_size {v['replay_size']} must hold at least one --batch_size {v['batch_size']}"
        )
    if v["min_replay_size"] >= v["num_timesteps"]:
        raise ValueError(
            f"--min_replay_size {v['min_replay_size']} must be below --num_timesteps {v['num_timesteps']} "
            "(no training would happen)"
        )
    if v["log_every"] < v["num_envs"]:
        raise ValueError(
            f"--log_every {v['log_every']} must be at least one vectorised step (--num_envs {v['num_envs']})"
        )
    for name in ("log_every", "checkpoint_every"):
        if v[name] > v["num_timesteps"]:
            raise ValueError(f"--{name} {v[name]} exceeds --num_timesteps {v['num_timesteps']}")
    if not v["out_dir"]:
        raise ValueError("--out_dir must not be empty")

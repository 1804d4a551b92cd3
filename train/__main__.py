"""``python -m train [--preset paper|quick|smoke] [--resume | --force] [--<field> VALUE ...]`` — see ``--help``.

Everything the command can refuse is checked before JAX loads: the flags and the training values
(:mod:`train.flags`), ``--out_dir`` and a resume (:mod:`train.layout`), and whether ``--export_path`` and
``--compilation_cache`` can be written. Only the nested configs' own checks need their classes, and run after
JAX loads but before anything compiles. Errors are one line, ``python -m train: error: ...``, exit status 2.
Ctrl-C and SIGTERM stop the run at once (exit status 130 / 143) with one line naming the checkpoint that is
kept and the command that continues from it (:func:`jaxrace.cli.run_main`).
"""

from __future__ import annotations

import json
import shlex
import sys

from jaxrace import cli
from train import flags, layout


def _body(argv: list[str], state: dict) -> int:
    cmd = flags.parse(argv)
    out_dir = cmd.values["out_dir"]
    plan = layout.check(out_dir, resume=cmd.resume, force=cmd.force)
    if plan.mode == "resume":
        layout.check_resume_config(plan.record, cmd.values, out_dir)
    if cmd.values["export_path"]:
        cli.check_out_file(cmd.values["export_path"], "--export_path")
    if cmd.values["compilation_cache"]:
        cli.check_writable_folder(cmd.values["compilation_cache"], "--compilation_cache")
    state["out_dir"] = out_dir

    from train import config as config_lib  # JAX loads here

    try:
        cfg = config_lib.build(cmd.preset, cmd.updates)
    except ValueError as e:
        raise cli.UsageError(str(e)) from None
    from train import run as run_lib

    print(run_lib.describe(cfg), flush=True)
    summary = run_lib.run(
        cfg, resume=cmd.resume, force=cmd.force, command=" ".join([flags.PROG, shlex.join(argv)]).strip()
    )
    print(json.dumps(summary, indent=1))
    return 0


def main(argv=None) -> int:
    """The command (``argv`` None: the work supervised in a child process, :func:`jaxrace.cli.run_main`) or a
    call from Python with ``argv`` (the work runs in this process)."""
    command = None if argv is not None else [sys.executable, "-m", "train", *sys.argv[1:]]
    argv = list(sys.argv[1:] if argv is None else argv)
    state: dict = {}
    if command is not None:
        try:  # the supervising process needs the run folder for its stop message
            state["out_dir"] = flags.parse(argv).values["out_dir"]
        except (cli.UsageError, SystemExit, ValueError):
            pass  # the child reports the error

    def note():
        return layout.interrupt_note(state["out_dir"], argv) if "out_dir" in state else "nothing was written"

    return cli.run_main(flags.PROG, lambda: _body(argv, state), on_interrupt=note, command=command)


if __name__ == "__main__":
    sys.exit(main())

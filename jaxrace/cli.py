"""What every command of the project does at its boundary: output folders it may write, one-line errors, and
clean stops on Ctrl-C / SIGTERM. Standard library only, so that it runs before JAX or CasADi load.

**Output folders.** A command writes only into a folder that it creates, or one that a jaxrace command marked
as its output earlier (a marker file :data:`MARKER` holding ``{"tool": ...}``):

============================================  ====================================================
what is at ``--out``                          what happens
============================================  ====================================================
nothing                                       created (with its parents), marked
an empty folder                               used, marked
a folder marked by the same tool              replaced (atomically, by the command's own writer)
a folder marked by another jaxrace tool       refused; ``--force`` replaces it
anything else (a user's folder, a file)       refused, ``--force`` or not: nothing of it is deleted
============================================  ====================================================

Each refusal is a :class:`UsageError` whose message names the path, the flag and the way out.

**Flags from a dataclass.** :func:`add_dataclass_flags` gives every field of a config dataclass a flag whose
help is the field's entry in the class docstring's ``Attributes:`` section (:func:`attribute_docs`), so one
place documents a knob for the code and for ``--help``; :func:`flag_values` reads them back.

**Stops.** :func:`run_main` runs a command's work in a child process that the command's own process only
supervises, so SIGINT and SIGTERM are seen at once even while XLA compiles or IPOPT solves: the command prints
one line (``PROG: interrupted (SIGINT) ...``), the child and its workers are terminated and the command exits
with status 130 (SIGINT) or 143 (SIGTERM). Writers of the project are atomic (temporary file or folder, then
``os.replace``), so a stop at any moment leaves either the previous result or nothing, never half of one.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import json
import os
import re
import signal
import sys
import tempfile
import threading
import time
import types
import typing
from pathlib import Path

MARKER = ".jaxrace-output"
EXIT_USAGE = 2
EXIT_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}


class UsageError(Exception):
    """A user's mistake (a flag, a path, a file): printed as ``PROG: error: MESSAGE``, exit status 2."""


def read_marker(path) -> dict | None:
    """The marker of an output folder (``{"tool": ...}``), or None where there is none or it is unreadable."""
    try:
        data = json.loads((Path(path) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("tool"), str) else None


def write_marker(path, tool: str) -> None:
    """Mark folder ``path`` as output of ``tool`` (called inside the folder a writer is about to publish)."""
    text = json.dumps({"tool": tool, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n"
    (Path(path) / MARKER).write_text(text)


def _writable_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_out_dir(path, tool: str, flag: str = "--out", force: bool = False) -> Path:
    """Check, before any work, that ``tool`` may write its output folder ``path`` (rules: module docstring).

    Args:
      path: the folder the user asked for.
      tool: the command's name in the marker (``"eval"``, ``"train"``, ``"bench"``).
      flag: the flag that named the path, for the message.
      force: replace a folder that another jaxrace tool marked.
    Returns:
      ``Path(path)``.
    Raises:
      UsageError: the path is taken by something this tool may not replace, or it cannot be written.
    """
    out = Path(path)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise UsageError(f"{flag} {str(path)!r} is an existing file, not a folder; choose another {flag}")
    if out.is_dir():
        marker = read_marker(out)
        try:
            empty = not any(out.iterdir())
        except OSError as e:
            raise UsageError(f"{flag} {str(path)!r}: cannot read the folder ({e.strerror})") from None
        if marker is None and not empty:
            raise UsageError(
                f"{flag} {str(path)!r} exists and is not a jaxrace output folder (no {MARKER} file); "
                f"nothing was touched: choose a new {flag}, or move that folder away yourself "
                "(--force replaces only folders that jaxrace marked)"
            )
        if marker is not None and marker["tool"] != tool and not force:
            raise UsageError(
                f"{flag} {str(path)!r} holds the output of 'python -m {marker['tool']}'; "
                f"choose another {flag}, or pass --force to replace it"
            )
        # results are published by os.replace of a sibling folder: the parent must take a new folder
        if not _can_create_in(out.parent.absolute()):
            raise UsageError(f"{flag} {str(path)!r}: its parent folder is not writable")
        return out
    _check_creatable(out, path, flag)
    return out


def _check_creatable(folder: Path, path, flag: str) -> None:
    """Raise :class:`UsageError` unless ``folder`` exists or can be created (its nearest existing ancestor is
    a writable folder); ``path`` and ``flag`` name what the user gave."""
    anc = _writable_ancestor(folder)
    if not anc.is_dir():
        raise UsageError(f"{flag} {str(path)!r}: {str(anc)!r} is a file, so the folder cannot be created")
    if not _can_create_in(anc):
        raise UsageError(f"{flag} {str(path)!r}: cannot write there, {str(anc)!r} is not writable")


def _can_create_in(folder: Path) -> bool:
    """Whether a folder can be made in ``folder``: tried for real (permissions, read-only mounts, /proc), with
    a uniquely named probe that is removed at once."""
    try:
        probe = tempfile.mkdtemp(prefix=".jaxrace-probe-", dir=folder)
    except OSError:
        return False
    os.rmdir(probe)
    return True


def check_out_file(path, flag: str) -> Path:
    """Check, before any work, that file ``path`` (named by ``flag``) can be written: not a folder, and its
    folder exists and is writable or can be created. Returns ``Path(path)``; raises :class:`UsageError`."""
    out = Path(path)
    if out.is_dir():
        raise UsageError(f"{flag} {str(path)!r} is a folder, not a file; choose another {flag}")
    if out.exists() and not os.access(out, os.W_OK):
        raise UsageError(f"{flag} {str(path)!r}: the file is not writable")
    _check_creatable(out.absolute().parent, path, flag)
    return out


def check_writable_folder(path, flag: str) -> Path:
    """Check that folder ``path`` (a cache, say: no marker needed) is writable or can be created. Returns
    ``Path(path)``; raises :class:`UsageError`."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {str(path)!r} is an existing file, not a folder; choose another {flag}")
    _check_creatable(out, path, flag)
    return out


def atomic_write(path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file (``.tmp-*``) in the same folder, fsync and
    ``os.replace``: a reader, or a stop at any moment, sees the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; the result is an ordinary shared file
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def fail(prog: str, message: str) -> int:
    """Print ``PROG: error: MESSAGE`` (one line) to stderr; return the usage exit status 2."""
    print(f"{prog}: error: {message}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def _terminate_children():
    try:
        import multiprocessing

        for child in multiprocessing.active_children():
            child.terminate()
    except Exception:  # noqa: BLE001 - best effort while exiting
        pass


#: Set in the environment of a command's supervised child process (:func:`run_main`).
SUPERVISED_ENV = "JAXRACE_SUPERVISED"
#: The process id of the supervised child while :func:`run_main`'s ``on_interrupt`` runs (None otherwise).
CHILD_PID: int | None = None


def run_main(prog: str, body, on_interrupt=None, command: list[str] | None = None) -> int:
    """Run ``body()`` (returns an exit status) so that Ctrl-C and SIGTERM stop it within a fraction of a second.

    Two ways, both ending a stop with one line, ``PROG: interrupted (SIGINT); <what on_interrupt() says>``, and
    status 130 (SIGINT) or 143 (SIGTERM); a :class:`UsageError` from ``body`` becomes ``PROG: error: ...`` and
    status 2:

    * ``command`` given (a command run from the shell: ``[sys.executable, "-m", module, *args]``): this process
      only supervises. It starts ``command`` as a child in a process group of its own, with
      :data:`SUPERVISED_ENV` set (the child then runs ``body`` directly), waits for it and passes on its exit
      status. On a signal it terminates the child's whole group (the child's own workers with it; SIGKILL after
      2 s), calls ``on_interrupt()`` (with :data:`CHILD_PID` set, so it can remove the child's temporary files)
      and returns. The stop does not wait for anything the child is doing, whatever C code holds its GIL
      (XLA compiling, CasADi building an NLP, IPOPT solving). Every writer of the project is atomic
      (temporary file or folder, then ``os.replace``), so a stop leaves the previous result or nothing.
    * no ``command`` (a call from Python): ``body`` runs in a worker thread while the main thread waits with
      signal handlers installed, so a signal is seen as soon as the body's thread lets go of the GIL; outside
      the main thread (a test calling ``main`` from a thread) ``body`` simply runs in place.
    """
    if os.environ.get(SUPERVISED_ENV) == "1":
        return _run_in_place(prog, body)
    if command is not None and threading.current_thread() is threading.main_thread():
        return _supervise(prog, command, on_interrupt)
    if threading.current_thread() is not threading.main_thread():
        return _run_in_place(prog, body)
    return _run_in_thread(prog, body, on_interrupt)


def _run_in_place(prog: str, body) -> int:
    try:
        return int(body() or 0)
    except UsageError as e:
        return fail(prog, str(e))


def _interrupted(prog: str, signum: int, on_interrupt) -> int:
    name = signal.Signals(signum).name
    what = ""
    if on_interrupt is not None:
        try:
            what = on_interrupt() or ""
        except Exception:  # noqa: BLE001 - the stop must not fail
            what = ""
    print(f"\n{prog}: interrupted ({name}){'; ' + what if what else ''}", file=sys.stderr, flush=True)
    return EXIT_SIGNAL[signum]


def _supervise(prog: str, command: list[str], on_interrupt) -> int:
    import subprocess

    global CHILD_PID
    got: list[int] = []

    def handler(signum, _frame):
        got.append(signum)

    old = {s: signal.signal(s, handler) for s in EXIT_SIGNAL}
    try:
        env = {**os.environ, SUPERVISED_ENV: "1"}
        group = {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
        child = subprocess.Popen(command, env=env, **group)
        while child.poll() is None and not got:
            try:
                child.wait(0.05)
            except subprocess.TimeoutExpired:
                pass
        if not got:
            return child.returncode if child.returncode >= 0 else 128 - child.returncode
        for sig, wait_s in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(child.pid, sig)
            except ProcessLookupError:
                break
            try:
                child.wait(wait_s)
                break
            except subprocess.TimeoutExpired:
                continue
        CHILD_PID = child.pid
        try:
            return _interrupted(prog, got[0], on_interrupt)
        finally:
            CHILD_PID = None
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run_in_thread(prog: str, body, on_interrupt) -> int:
    box: dict = {}

    def target():
        try:
            box["rc"] = body()
        except BaseException as e:  # noqa: BLE001 - re-raised in the main thread
            box["exc"] = e

    got: list[int] = []

    def handler(signum, _frame):
        got.append(signum)

    old = {s: signal.signal(s, handler) for s in EXIT_SIGNAL}
    worker = threading.Thread(target=target, name=f"{prog} body", daemon=True)
    worker.start()
    try:
        while worker.is_alive() and not got:
            worker.join(0.1)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if got:
        rc = _interrupted(prog, got[0], on_interrupt)
        _terminate_children()
        sys.stdout.flush()
        os._exit(rc)
    if "exc" in box:
        exc = box["exc"]
        if isinstance(exc, UsageError):
            return fail(prog, str(exc))
        raise exc
    return int(box.get("rc", 0) or 0)


# --------------------------------------------------------------------------------------------------------
# Flags from a config dataclass
# --------------------------------------------------------------------------------------------------------


def attribute_docs(cls) -> dict[str, str]:
    """Field help texts from the ``Attributes:`` section of a class docstring (Google style; entries
    ``name: text`` or ``name_a, name_b: text``, continuation lines indented deeper)."""
    doc = inspect.getdoc(cls) or ""
    m = re.search(r"^Attributes:\s*$", doc, re.M)
    if not m:
        return {}
    out, names, buf = {}, None, []
    for line in doc[m.end() :].splitlines():
        if line and not line.startswith(" "):
            break
        entry = re.match(r"^  ([A-Za-z_][\w, ]*):\s*(.*)$", line)
        if entry:
            if names:
                for n in names:
                    out[n] = " ".join(buf)
            names = [n.strip() for n in entry.group(1).split(",")]
            buf = [entry.group(2).strip()]
        elif names and line.strip():
            buf.append(line.strip())
    if names:
        for n in names:
            out[n] = " ".join(buf)
    return out


def add_dataclass_flags(
    parser: argparse.ArgumentParser,
    cls,
    *,
    dashes: bool = True,
    mode_defaults: str | None = None,
    skip: tuple[str, ...] = (),
) -> None:
    """One flag per field of the dataclass ``cls`` (``--field-name``, or ``--field_name`` without ``dashes``),
    typed by its annotation, with the docstring's text as help and the default in it.

    A ``bool`` field that defaults to False is a switch (``--flag``), one that defaults to True a
    ``--flag / --no-flag`` pair; a tuple field takes its entries (``nargs``); an optional field its element
    type. With ``mode_defaults`` (the name of a preset the defaults belong to) every flag defaults to None,
    "not given", and the help says ``(MODE mode: default)``, so the caller can lay the given flags over a
    preset (:func:`flag_values` with ``given_only``)."""
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        tp, default = hints[f.name], f.default
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        flag = "--" + (f.name.replace("_", "-") if dashes else f.name)
        text = docs.get(f.name) or f.metadata.get("help", "")
        label = f"{mode_defaults} mode" if mode_defaults else "default"
        shown = list(default) if isinstance(default, tuple) else default
        kw = {"default": None if mode_defaults else default}
        if tp is bool:
            if default is False and not mode_defaults:
                parser.add_argument(flag, action="store_true", help=text.replace("%", "%%"))
                continue
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            kw["type"] = args[0]
            kw["nargs"] = "+" if (len(args) == 2 and args[1] is Ellipsis) else len(args)
            kw["metavar"] = args[0].__name__.upper()
        else:
            kw["type"] = tp
        parser.add_argument(flag, help=f"{text} ({label}: {shown!r})".replace("%", "%%"), **kw)


def flag_values(cls, ns: argparse.Namespace, given_only: bool = False) -> dict:
    """The fields of ``cls`` read back from parsed flags (:func:`add_dataclass_flags`), tuples as tuples;
    with ``given_only`` only the flags given (not None)."""
    out = {}
    for f in dataclasses.fields(cls):
        if not hasattr(ns, f.name):
            continue
        v = getattr(ns, f.name)
        if given_only and v is None:
            continue
        out[f.name] = tuple(v) if isinstance(v, list) else v
    return out

"""Tests of jaxrace.cli: the output-folder rules, the file checks, the atomic writer, one-line errors and
prompt stops on SIGINT / SIGTERM (in a subprocess, whose body sleeps)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from jaxrace import cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_import_loads_no_jax():
    code = "import sys, jaxrace.cli; print('jax' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "False", proc.stderr


def test_out_dir_rules(tmp_path):
    new = tmp_path / "a" / "b"
    assert cli.check_out_dir(new, "eval") == new and not new.exists()  # checking creates nothing
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.check_out_dir(empty, "eval") == empty
    cli.write_marker(empty, "eval")
    assert cli.read_marker(empty)["tool"] == "eval" and cli.check_out_dir(empty, "eval") == empty
    with pytest.raises(cli.UsageError, match="holds the output of 'python -m eval'; .* --force"):
        cli.check_out_dir(empty, "bench", flag="--out")
    assert cli.check_out_dir(empty, "bench", force=True) == empty
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "data.csv").write_text("1")
    for force in (False, True):
        with pytest.raises(cli.UsageError, match="is not a jaxrace output folder .* nothing was touched"):
            cli.check_out_dir(mine, "eval", force=force)
    with pytest.raises(cli.UsageError, match="is an existing file"):
        cli.check_out_dir(mine / "data.csv", "eval")
    with pytest.raises(cli.UsageError, match="is a file, so the folder cannot be created"):
        cli.check_out_dir(mine / "data.csv" / "sub", "eval")
    (mine / cli.MARKER).write_text("not json")
    assert cli.read_marker(mine) is None


def test_file_and_folder_checks(tmp_path):
    assert cli.check_out_file(tmp_path / "x" / "policy.npz", "--export_path").name == "policy.npz"
    with pytest.raises(cli.UsageError, match="--export_path .* is a folder, not a file"):
        cli.check_out_file(tmp_path, "--export_path")
    (tmp_path / "f").write_text("x")
    with pytest.raises(cli.UsageError, match="is a file, so the folder cannot be created"):
        cli.check_out_file(tmp_path / "f" / "policy.npz", "--export_path")
    assert cli.check_writable_folder(tmp_path / "cache", "--compilation_cache").name == "cache"
    with pytest.raises(cli.UsageError, match="--compilation_cache .* is an existing file"):
        cli.check_writable_folder(tmp_path / "f", "--compilation_cache")
    if os.geteuid() != 0:  # root may write anywhere
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        with pytest.raises(cli.UsageError, match="not writable"):
            cli.check_writable_folder(locked / "cache", "--compilation_cache")


def test_atomic_write_replaces_whole_files_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "sub" / "out.json"
    cli.atomic_write(path, "first")
    cli.atomic_write(path, b"second")
    assert path.read_text() == "second" and oct(path.stat().st_mode & 0o777) == "0o644"
    assert [p.name for p in path.parent.iterdir()] == ["out.json"]

    with pytest.raises(TypeError):
        cli.atomic_write(path, 3.0)  # neither bytes nor str: nothing replaced, no temporary left
    assert path.read_text() == "second" and [p.name for p in path.parent.iterdir()] == ["out.json"]


def test_usage_error_is_one_line_status_2(capsys):
    def body():
        raise cli.UsageError("--out 'x' is taken")

    assert cli.run_main("python -m tool", body) == 2
    assert capsys.readouterr().err == "python -m tool: error: --out 'x' is taken\n"
    assert cli.run_main("python -m tool", lambda: 0) == 0


SLEEPER = (
    "import sys, time\n"
    "from jaxrace import cli\n"
    "def body():\n"
    "    print('started', flush=True)\n"
    "    time.sleep(60)\n"
    "    return 0\n"
    "sys.exit(cli.run_main('python -m tool', body, on_interrupt=lambda: 'step 3 kept'))\n"
)


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["INT", "TERM"])
def test_a_signal_stops_the_body_at_once(signum, status):
    proc = subprocess.Popen(
        [sys.executable, "-c", SLEEPER], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "started"
        sent = time.time()
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=20)
        stopped_s = time.time() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == status and stopped_s < 5
    name = signal.Signals(signum).name
    assert err.strip() == f"python -m tool: interrupted ({name}); step 3 kept"

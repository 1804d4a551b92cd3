"""Test setup: one JAX persistent compilation cache for every test process.

Most of the default tier's time is XLA compiling the MPCs and the env. Programs that several processes
compile alike (the ``make test`` workers of ``pytest -n``, the CLI tests' subprocesses) are compiled once
and read back by the others; a local rerun reuses them too. The cache lives in ``build/jax-test-cache``
(git-ignored, so a fresh clone starts empty and CI measures the cold figure); ``JAX_COMPILATION_CACHE_DIR``
set by the caller wins, and an empty value turns the cache off.
"""

from __future__ import annotations

import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_ROOT, "build", "jax-test-cache"))
if _CACHE:
    os.makedirs(_CACHE, exist_ok=True)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
    # The tier's programs are at most 12.8 MB serialised and load back (docs/notes.md): probing only above 16 MB
    # keeps the child probes, and the misses of entries that unguarded subprocesses wrote, out of the tier.
    os.environ.setdefault("JAXRACE_CACHE_PROBE_BYTES", str(16 * 2**20))
    from jaxrace import jitcache

    jitcache.install_guard()  # large executables are probed before they are stored (jaxrace.jitcache)


import pytest  # noqa: E402  (after the cache is set up, before any test imports JAX)


@pytest.fixture
def help_text(capsys):
    """``help_text(main)``: what ``main(["--help"])`` prints, checking that it exits with status 0."""

    def run(main) -> str:
        with pytest.raises(SystemExit) as e:
            main(["--help"])
        assert e.value.code == 0
        return capsys.readouterr().out

    return run

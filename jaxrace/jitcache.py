"""JAX's persistent compilation cache, guarded against executables that XLA:CPU cannot load back.

jaxlib 0.9.2's XLA:CPU loader links a deserialised executable's kernels recursively on a worker thread of
fixed stack size (``ulimit -s`` does not reach it). An executable with enough kernels overflows that stack
and the process dies with SIGSEGV while *reading the cache*, after the run that wrote the entry had worked:
measured here, the real training env's SAC chunk (35.3 MB serialised) and its held-out scorer (30.8 MB) crash
on every load, the test tier's largest programs (12.8 MB and less) load. Unguarded, every ``--resume`` of a
real training run, and every second identical run, would crash.

:func:`enable` turns the cache on (as ``jax_compilation_cache_dir`` does) and installs the guard once per
process:

- an executable of more than :data:`PROBE_BYTES` serialised is written only after a child process has loaded
  it back; then a mark ``<key>-loads`` is written beside the entry. One that crashes the child is not stored
  (one line on stderr says so): that program compiles on every run.
- an entry of more than :data:`PROBE_BYTES` without its mark (written by an unguarded process, such as an older
  version of this project) is treated as a miss: compiled again, probed, and marked if it loads. Nothing in the
  cache is deleted.

Only CPU executables are probed; other backends' entries pass as JAX writes them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile

PROBE_BYTES = int(os.environ.get("JAXRACE_CACHE_PROBE_BYTES", 4 * 2**20))
"""Serialised size above which an executable is loaded back in a child process before it is stored
(``JAXRACE_CACHE_PROBE_BYTES`` overrides it, for child processes too)."""

MARK_SUFFIX = "-loads"
PROBE_TIMEOUT_S = 600.0

_PROBE = (
    "import sys\n"
    "from jax._src import xla_bridge\n"
    "from jax._src.lib import xla_client\n"
    "b = xla_bridge.get_backend('cpu')\n"
    "with open(sys.argv[1], 'rb') as f:\n"
    "    b.deserialize_executable(f.read(), xla_client.DeviceList(tuple(b.local_devices()[:1])), None)\n"
)

_installed = False


def enable(path: str, min_compile_time_s: float = 2.0) -> None:
    """Turn on JAX's persistent compilation cache in folder ``path`` with the guard of the module docstring;
    programs that take under ``min_compile_time_s`` to compile are not stored. With ``path`` "" the cache stays
    as the environment set it (``JAX_COMPILATION_CACHE_DIR``), guarded where it is on."""
    import jax

    if not path:
        if os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # the cache the caller's environment turned on
            install_guard()
        return
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", os.path.abspath(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    install_guard()


def loads_in_child(serialized: bytes) -> bool:
    """Whether a fresh process loads the serialised CPU executable ``serialized`` without crashing."""
    fd, tmp = tempfile.mkstemp(prefix="jaxrace-probe-", suffix=".bin")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(serialized)
        env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
        env["JAX_PLATFORMS"] = "cpu"
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE, tmp],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                timeout=PROBE_TIMEOUT_S,
            )
        except subprocess.TimeoutExpired:
            return False
        return proc.returncode == 0
    finally:
        os.remove(tmp)


def _mark_path(cache, key: str) -> str:
    return os.path.join(str(cache.path), f"{key}{MARK_SUFFIX}")


def install_guard() -> None:
    """Install the guard of the module docstring into JAX's cache (idempotent)."""
    global _installed
    if _installed:
        return
    from jax._src import compilation_cache as cc

    put_original = cc.put_executable_and_time

    def put(cache_key, module_name, executable, backend, compile_time):
        cache = cc._get_cache(backend)
        if cache is None or getattr(backend, "platform", "cpu") != "cpu" or not hasattr(cache, "path"):
            return put_original(cache_key, module_name, executable, backend, compile_time)
        serialized = executable.serialize() if hasattr(executable, "serialize") else None
        if serialized is None:
            serialized = backend.serialize_executable(executable)
        if len(serialized) <= PROBE_BYTES:
            return put_original(cache_key, module_name, executable, backend, compile_time)
        if not loads_in_child(serialized):
            print(
                f"jaxrace: {module_name!r} is not stored in the JAX compilation cache: a child process could not "
                f"load its {len(serialized) / 2**20:.1f} MB executable back (jaxlib's CPU loader overflows a thread "
                "stack on large ones); it compiles on every run",
                file=sys.stderr,
            )
            return None
        put_original(cache_key, module_name, executable, backend, compile_time)
        with open(_mark_path(cache, cache_key), "w"):
            pass
        return None

    def get(cache_key, compile_options, backend, executable_devices):
        cache = cc._get_cache(backend)
        if cache is None:
            return None, None
        if getattr(backend, "platform", "cpu") != "cpu" or not hasattr(cache, "path"):
            return get_original(cache_key, compile_options, backend, executable_devices)
        data = cache.get(cache_key)
        if data is None:
            return None, None
        serialized, compile_time = cc.extract_executable_and_time(cc.decompress_executable(data))
        if len(serialized) > PROBE_BYTES and not os.path.exists(_mark_path(cache, cache_key)):
            return None, None
        return backend.deserialize_executable(serialized, executable_devices, compile_options), compile_time

    get_original = cc.get_executable_and_time
    cc.put_executable_and_time = put
    cc.get_executable_and_time = get
    _installed = True

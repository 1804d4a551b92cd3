"""The compilation cache's guard (:mod:`jaxrace.jitcache`): probed entries are stored and marked, unmarked large
entries are misses, executables a child cannot load are not stored."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src import compilation_cache as cc
from jax._src import monitoring

from jaxrace import jitcache


@pytest.fixture
def own_cache(tmp_path, monkeypatch):
    """JAX's cache in ``tmp_path`` with the guard installed and every executable probed; the process's cache
    settings are restored afterwards."""
    before = (jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)
    monkeypatch.setattr(jitcache, "PROBE_BYTES", 0)
    jitcache.enable(str(tmp_path / "cache"), min_compile_time_s=0.0)
    cc.reset_cache()
    jax.clear_caches()
    hits = []

    def on_event(event, **kwargs):
        if event == "/jax/compilation_cache/cache_hits":
            hits.append(event)

    monitoring.register_event_listener(on_event)
    yield tmp_path / "cache", hits
    monitoring.unregister_event_listener(on_event)
    jax.config.update("jax_compilation_cache_dir", before[0])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before[1])
    cc.reset_cache()
    jax.clear_caches()


def _entries(folder):
    """The cache's entries and marks of the tests' own functions."""
    names = [n for n in os.listdir(folder) if n.startswith("jit__lambda")]
    return sorted(n for n in names if n.endswith("-cache")), sorted(
        n for n in names if n.endswith(jitcache.MARK_SUFFIX)
    )


def test_probed_entries_are_stored_marked_and_read_back(own_cache):
    folder, hits = own_cache
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.25) + 0.125)
    x = np.arange(7.0, dtype=np.float32)
    y = f(x)
    entries, marks = _entries(folder)
    assert len(entries) == 1 and marks == [entries[0].removesuffix("-cache") + jitcache.MARK_SUFFIX]
    jax.clear_caches()
    assert np.array_equal(f(x), y) and len(hits) == 1  # read back from the cache

    # Without its mark the large entry is a miss: compiled again, probed, and marked again; nothing deleted.
    os.remove(folder / marks[0])
    jax.clear_caches()
    assert np.array_equal(f(x), y) and len(hits) == 1
    assert _entries(folder) == (entries, marks)


def test_an_executable_the_child_cannot_load_is_not_stored(own_cache, monkeypatch, capsys):
    folder, hits = own_cache
    monkeypatch.setattr(jitcache, "loads_in_child", lambda serialized: False)
    g = jax.jit(lambda x: jnp.cumprod(jnp.cos(x) + 1.5) - 0.25)
    x = np.arange(5.0, dtype=np.float32)
    y = g(x)
    assert _entries(folder) == ([], [])
    assert "is not stored in the JAX compilation cache" in capsys.readouterr().err
    jax.clear_caches()
    assert np.array_equal(g(x), y) and hits == []


def test_the_child_probe_loads_a_real_executable():
    exe = jax.jit(lambda x: x * 2.0 + 1.0).lower(jnp.ones(3)).compile().runtime_executable()
    assert jitcache.loads_in_child(exe.serialize())
    assert not jitcache.loads_in_child(b"not an executable")

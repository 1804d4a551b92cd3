"""Silences the two lines mujoco prints to stdout on import when NVIDIA's optional ``warp`` is absent.

brax imports ``mujoco.mjx``, whose ``mujoco.mjx.warp`` prints "Failed to import warp: No module named 'warp'"
and the same for ``mujoco_warp`` (mujoco 4.1.0). jaxrace never uses warp, so every command's first lines were
a failure that is none. :mod:`jaxrace` installs this finder at import (stdlib only, nothing is imported
early); it wraps that one module's execution in ``redirect_stdout`` and removes itself. Errors still raise,
stderr is untouched, and ``mujoco.mjx.warp.WARP_INSTALLED`` keeps its value.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import io
import sys

NOISY_MODULE = "mujoco.mjx.warp"


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        with contextlib.redirect_stdout(io.StringIO()):
            self._loader.exec_module(module)


class _QuietFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != NOISY_MODULE:
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    """Put the finder first on ``sys.meta_path`` unless the module is imported already or it is there."""
    if NOISY_MODULE not in sys.modules and not any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietFinder())

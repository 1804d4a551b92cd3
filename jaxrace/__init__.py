"""jaxrace — JAX-accelerated, RL-guided Spatial Envelope MPC for defensive autonomous racing.

Modules (import the module, not its names):

* :mod:`jaxrace.backend` — one namespace of math ops over JAX, NumPy and CasADi.
* :mod:`jaxrace.vehicle` — single-track model with Fiala tyres (the paper's eq. (1)–(3)), RK4, friction use.
* :mod:`jaxrace.track` — the ``Track`` pytree and its Frenet frame (the paper's eq. (5)–(6)).

Submodules load on first use (``jaxrace.vehicle`` imports JAX; ``jaxrace.cli`` does not), so a command can
check its arguments before JAX loads.
"""

import importlib

from jaxrace import _quiet

_quiet.install()  # before anything imports brax (module docstring of jaxrace._quiet)

__all__ = ["backend", "track", "vehicle"]
__version__ = "0.1.0"


def __getattr__(name):
    if name in __all__:
        return importlib.import_module(f"jaxrace.{name}")
    raise AttributeError(f"module 'jaxrace' has no attribute {name!r}")

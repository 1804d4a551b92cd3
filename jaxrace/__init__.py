"""jaxrace — JAX-accelerated, RL-guided Spatial Envelope MPC for defensive autonomous racing.

Modules (import the module, not its names):

* :mod:`jaxrace.backend` — one namespace of math ops over JAX, NumPy and CasADi.
* :mod:`jaxrace.vehicle` — single-track model with Fiala tyres (seed eq. (1)–(3)), RK4, friction use.
* :mod:`jaxrace.track` — the ``Track`` pytree and its Frenet frame (seed eq. (5)–(6)).
"""

from jaxrace import _quiet

_quiet.install()  # before anything imports brax (module docstring of jaxrace._quiet)

from jaxrace import backend, track, vehicle  # noqa: E402

__all__ = ["backend", "track", "vehicle"]
__version__ = "0.1.0"

"""One set of model equations, three array backends.

The vehicle model, the tyre law and the MPC cost terms are written once against the small namespace below and
then evaluate, unchanged, on

* ``jax.numpy`` arrays and tracers (training, the JAX MPC, ``jax.grad``/``jax.vmap``),
* NumPy arrays and Python floats (the float64 closed-loop simulator of ``eval``),
* CasADi ``SX``/``MX``/``DM`` symbols (the exact IPOPT MPC of ``eval``).

So the exact MPC is built from the identical equations the JAX stack trains on, and a test checks the three
agree to round-off. Functions pick the backend from their inputs (:func:`of`); pass ``xp=`` to force one.

Vectors follow one convention on every backend: component ``i`` of a stacked quantity is ``v[..., i]`` for
arrays (any leading batch shape) and ``v[i]`` for a CasADi column vector.
"""

from __future__ import annotations

import types

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["JAX", "NUMPY", "CASADI", "of", "unstack", "stack"]


def _ns(name, **fns):
    ns = types.SimpleNamespace(name=name, **fns)
    return ns


JAX = _ns(
    "jax",
    sin=jnp.sin,
    cos=jnp.cos,
    tan=jnp.tan,
    atan=jnp.arctan,
    atan2=jnp.arctan2,
    sqrt=jnp.sqrt,
    exp=jnp.exp,
    log=jnp.log,
    tanh=jnp.tanh,
    abs=jnp.abs,
    sign=jnp.sign,
    fmax=jnp.maximum,
    fmin=jnp.minimum,
    where=jnp.where,
    lt=jnp.less,
    ge=jnp.greater_equal,
)

NUMPY = _ns(
    "numpy",
    sin=np.sin,
    cos=np.cos,
    tan=np.tan,
    atan=np.arctan,
    atan2=np.arctan2,
    sqrt=np.sqrt,
    exp=np.exp,
    log=np.log,
    tanh=np.tanh,
    abs=np.abs,
    sign=np.sign,
    fmax=np.maximum,
    fmin=np.minimum,
    where=np.where,
    lt=np.less,
    ge=np.greater_equal,
)

CASADI = _ns(
    "casadi",
    sin=ca.sin,
    cos=ca.cos,
    tan=ca.tan,
    atan=ca.atan,
    atan2=ca.atan2,
    sqrt=ca.sqrt,
    exp=ca.exp,
    log=ca.log,
    tanh=ca.tanh,
    abs=ca.fabs,
    sign=ca.sign,
    fmax=ca.fmax,
    fmin=ca.fmin,
    # if_else evaluates both branches symbolically, exactly like jnp.where / np.where.
    where=lambda c, a, b: ca.if_else(c, a, b),
    lt=lambda a, b: a < b,
    ge=lambda a, b: a >= b,
)

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def of(*values):
    """The backend namespace that fits ``values``: CasADi if any is symbolic, JAX if any is a JAX array or
    tracer, NumPy otherwise (floats, ints, ``np.ndarray``)."""
    use_jax = False
    for v in values:
        if isinstance(v, _CASADI_TYPES):
            return CASADI
        if isinstance(v, jax.Array):
            use_jax = True
    return JAX if use_jax else NUMPY


def unstack(v, n: int, xp) -> list:
    """Split the last axis of an array (or the rows of a CasADi column) into ``n`` components."""
    if xp is CASADI:
        if v.shape[0] != n:
            raise ValueError(f"expected a CasADi column of length {n}, got shape {v.shape}")
        return [v[i] for i in range(n)]
    if v.shape[-1] != n:
        raise ValueError(f"expected last axis of length {n}, got shape {tuple(v.shape)}")
    return [v[..., i] for i in range(n)]


def stack(parts, xp):
    """Inverse of :func:`unstack`."""
    if xp is CASADI:
        return ca.vertcat(*parts)
    if xp is JAX:
        return jnp.stack(jnp.broadcast_arrays(*parts), axis=-1)
    return np.stack(np.broadcast_arrays(*parts), axis=-1)

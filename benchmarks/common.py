"""Helpers shared by the benchmark sections: float64/float32 scopes, track dtype conversion, the recorder of an
IPOPT MPC's solves, and solve-time statistics."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from eval import ocp as ocp_lib
from jaxrace import metrics, mpc


def x64():
    """Scope in which JAX computes in float64 (``eval``'s closed loops, the IPOPT MPC's helpers)."""
    return jax.enable_x64(True)


def x32():
    """Scope in which JAX computes in float32, as training does (the JAX MPC)."""
    return jax.enable_x64(False)


def track_as(track, dtype):
    """The same :class:`jaxrace.track.Track` with every array leaf cast to ``dtype`` (call under the matching
    precision scope)."""
    return jax.tree_util.tree_map(lambda v: jnp.asarray(np.asarray(v, dtype)), track)


def params_as(params: mpc.MPCParams, dtype) -> mpc.MPCParams:
    """``MPCParams`` as NumPy arrays of ``dtype``."""
    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype), params)


@dataclasses.dataclass
class SolveRecord:
    """One call of :meth:`eval.ocp.Ocp.solve`: its inputs and result.

    Attributes:
      params: the problem's parameters (NumPy float64).
      warm: the warm start the solve began from (primal and, after the first solve, dual).
      lambda_ref: J_ref's weight of the solve.
      init: the initialisation solve of a run (not bound to the real-time limit, kept out of statistics).
      sol: the result.
    """

    params: mpc.MPCParams
    warm: ocp_lib.WarmStart
    lambda_ref: float
    init: bool
    sol: ocp_lib.Solution


class Recorder:
    """Records every solve of one :class:`eval.ocp.Ocp` (wraps its ``solve`` in place; :meth:`detach`
    restores it). The Planner calls ``ocp.solve`` once per control step (twice at the first: the
    initialisation solve and its re-projection), so the records are the closed loop's problems in order."""

    def __init__(self, ocp: ocp_lib.Ocp):
        self.ocp = ocp
        self.records: list[SolveRecord] = []
        self._solve = ocp.solve
        ocp.solve = self._record

    def _record(self, params, warm, lambda_ref=None, fallback_plan=None, init=False):
        lam = self.ocp.cfg.lambda_ref if lambda_ref is None else lambda_ref
        warm_copy = dataclasses.replace(warm, X=np.array(warm.X), U=np.array(warm.U))
        sol = self._solve(params, warm, lambda_ref, fallback_plan, init)
        self.records.append(SolveRecord(params_as(params, np.float64), warm_copy, float(lam), init, sol))
        return sol

    def solve_unrecorded(self, *args, **kwargs):
        """The original ``Ocp.solve`` (for replays that must not be recorded)."""
        return self._solve(*args, **kwargs)

    def detach(self):
        self.ocp.solve = self._solve

    def timed(self) -> list[SolveRecord]:
        """The records of the real-time solves (initialisation solves dropped)."""
        return [r for r in self.records if not r.init]


def time_stats(ms, iters=None) -> dict:
    """``{"mean_ms", "std_ms", "max_ms", "p99_ms", "median_ms", "mean_iters", "n"}`` of solve times [ms]
    (:func:`jaxrace.metrics.solve_time_stats`) and iteration counts."""
    s = metrics.solve_time_stats(ms)
    out = {f"{k}_ms": v for k, v in s.items()}
    out["median_ms"] = float(np.median(ms)) if len(ms) else math.nan
    out["mean_iters"] = float(np.mean(iters)) if iters is not None and len(iters) else math.nan
    out["n"] = len(ms)
    return out


def relative_gap(a: float, b: float) -> float:
    """``|a - b| / max(|b|, 1)`` — how far cost ``a`` is from the reference cost ``b``."""
    return abs(a - b) / max(abs(b), 1.0)

"""``eval`` — the exact closed-loop duel of the paper's Sec. IV (``python -m eval``, ``make eval``).

Layers, one module each (import the module, not its names):

* :mod:`eval.ocp` — the Spatial Envelope MPC as a CasADi NLP (built from :mod:`jaxrace.mpc`'s terms) solved by
  IPOPT, with primal-dual warm starts, a per-solve time limit and the paper's fallback rules (:class:`Planner`).
* :mod:`eval.opponent` — the attacker's MPC: the same problem with the opponent's friction, the ego's 1.0 s
  preview, and passing-side multi-starts.
* :mod:`eval.controllers` — what the ego's MPC is given: ``benchmark`` (no J_ref), ``proposed`` (J_ref from
  the trained policy), ``hold_inside`` (a hand-written heuristic, never reported as ``proposed``).
* :mod:`eval.closed_loop` — start states, the float64 plant (RK4 at 0.01 s), the duel and the solo laps.
* :mod:`eval.report` — ``summary.json``, ``table.md`` (Table II), ``runs.csv``, figures; atomic output.

The metrics themselves live in :mod:`jaxrace.metrics`, shared with training.
"""

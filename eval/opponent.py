"""The attacking car's MPC (the paper's Sec. IV-A, last paragraphs).

The same Spatial Envelope MPC (same model, :func:`jaxrace.vehicle.opponent_params` friction mu_f 1.27,
mu_r 1.34, :func:`jaxrace.mpc.opponent_config`) with the ego's predicted motion in its avoidance term: the
first ``preview_s`` = 1.0 s of the ego's latest plan, then constant Frenet speed
(:func:`jaxrace.mpc.preview_prediction`). Its objective "maximises progress relative to the ego": in the
opponent's problem the ego's motion is a fixed parameter, so ``-(s_N^o - s_N^e)`` and ``J_prog = -(s_N^o -
s_0^o)`` differ by a constant and have the same minimiser; collision risk (J_avoid, w_avoid = 1500), leaving
the track (J_safe) and non-smooth control (J_input + J_smooth) are penalised as for the ego.

**Active overtaking (multi-start).** One IPOPT solve only finds the local optimum of its warm start; behind
the ego that is usually "follow it". Whenever the ego is ahead by less than ``attack_range_m`` (and the
pass is not yet complete), the opponent also solves the *passing-side* candidates of
:attr:`jaxrace.duel.OpponentConfig.candidates` (by default two, one per side), each
pulled to a line ``side_offset_m`` beside the ego's predicted path by a small J_ref bias
(``bias_lambda``; :func:`jaxrace.references.passing_references`, the training env's opponent uses the same
points on one heuristically chosen side). Every candidate is then scored by the **unbiased** objective, and the best one is applied:
the opponent passes when a pass is better for its own progress, never because of the bias. Each candidate
keeps its own warm-start chain across steps (reset when the attack ends). The reported solve time of a step is
the sum over its solves (they run one after another here).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from eval import ocp as ocp_lib
from eval import planner as planner_lib
from jaxrace import duel, mpc, references
from jaxrace import track as track_lib

#: The opponent's configuration, the class the training env takes too (:class:`jaxrace.duel.OpponentConfig`).
OpponentConfig = duel.OpponentConfig


class Opponent:
    """The opponent's MPC with its warm-start chains.

    Args:
      ocp: the opponent's compiled NLP (:func:`eval.ocp.build_ocp` with opponent parameters).
      track: the track.
      cfg: :class:`OpponentConfig`.
    """

    def __init__(self, ocp: ocp_lib.Ocp, track: track_lib.Track, cfg: OpponentConfig | None = None):
        self.ocp = ocp
        self.track = track
        self.cfg = cfg or OpponentConfig()
        if self.cfg.candidates == "side":
            raise ValueError(
                "OpponentConfig.candidates='side' (the biased solve alone) is the training env's; eval's "
                "opponent always keeps its follow chain: use 'follow', 'follow+side' or 'follow+both'"
            )
        self.main = planner_lib.Planner(ocp, track)
        self.sides = {+1: planner_lib.Planner(ocp, track), -1: planner_lib.Planner(ocp, track)}
        self._passing_refs = jax.jit(
            lambda trk, other, side: references.passing_references(
                trk, other, side, ocp.cfg, ocp.vp, self.cfg.passing
            )
        )
        self._frenet = jax.jit(track_lib.cartesian_to_frenet)
        self.reset()

    @property
    def preview_steps(self) -> int:
        return self.cfg.preview_steps(self.ocp.cfg.dt)

    def reset(self):
        self.main.reset()
        for p in self.sides.values():
            p.reset()
        self.attacking = False
        self.num_fallbacks = 0
        self.last_choice = 0

    def _bias_refs(self, other, side: int):
        """Reference rows (N_p, 5) beside the ego's predicted poses at the reference nodes
        (:func:`jaxrace.references.passing_references`)."""
        refs = self._passing_refs(self.track, jnp.asarray(np.asarray(other)), side)
        return np.asarray(refs, np.float64)

    def _heuristic_side(self, x0, other):
        """``candidates="follow+side"``: the training env's side rule (:func:`jaxrace.references.passing_side`)
        from the opponent's state ``x0`` and the ego's predicted pose now (``other[0]``); None otherwise."""
        if self.cfg.candidates != "follow+side":
            return None
        pts = np.array([np.asarray(other)[0, :2], np.asarray(x0)[:2]], np.float64)
        s, d = self._frenet(self.track, jnp.asarray(pts[:, 0]), jnp.asarray(pts[:, 1]))
        c = track_lib.interp(self.track, s[0])
        side = references.passing_side(d[0], d[1], c["w_left"], c["w_right"], self.cfg.passing)
        return int(np.sign(float(side)))

    def step(self, x0, u_prev, other, gap_m: float) -> tuple[ocp_lib.Solution, dict]:
        """One opponent step.

        Args:
          x0: opponent state (8,); u_prev: its last input (2,).
          other: the ego's predicted poses (N+1, 4) (from :func:`jaxrace.mpc.preview_prediction`).
          gap_m: ``s_ego - s_opp`` [m] (unwrapped progress; > 0 while the ego leads).
        Returns:
          the applied solution (solve time and iterations summed over all solves of the step) and a dict
          ``{"choice": 0 | +1 | -1, "costs": {...}}`` (0 = the follow/main chain, +-1 = the left/right
          candidate).
        """
        mcfg = self.ocp.cfg
        no_ref = np.zeros((mcfg.num_refs, mpc.REF_DIM))
        before = (
            self.main.plan,
            self.main.guess,
            self.main.num_steps,
            self.main.plan_age,
        )  # the follow chain's state at t - 1
        main = self.main.step(x0, u_prev, other, no_ref, 0.0)
        attack = self.cfg.attacks and bool(references.attacking(gap_m, self.cfg.passing))
        if not attack:
            if self.attacking:
                for p in self.sides.values():
                    p.reset()
            self.attacking = False
            self.num_fallbacks += int(main.fallback)
            self.last_choice = 0
            return main, {"choice": 0, "costs": {0: main.cost}}
        if not self.attacking:
            # Start both chains from the follow chain's state (so they need no initialisation solve).
            for p in self.sides.values():
                p.plan, p.guess, p.num_steps, p.plan_age = before
        self.attacking = True
        costs = {0: main.cost if main.success else np.inf}
        sols = {0: main}
        total_ms, total_cpu, total_it = main.solve_ms, main.cpu_ms, main.iters
        sides = [sl for sl in self.cfg.sides(self._heuristic_side(x0, other)) if sl != 0]
        for side in sides:
            planner = self.sides[side]
            ref = self._bias_refs(other, side)
            sol = planner.step(x0, u_prev, other, ref, self.cfg.passing.bias_lambda)
            total_ms += sol.solve_ms
            total_cpu += sol.cpu_ms
            total_it += sol.iters
            sols[side] = sol
            if sol.success:
                v_term = planner.terminal_speed(sol.lin[-1, 4])
                params = duel.car_problem(
                    self.track, np.asarray(x0, np.float64), u_prev, None, None, other, ref, 0.0, self.ocp.vp,
                    mcfg, frames=(sol.lin, v_term),
                )  # fmt: skip
                p = ocp_lib.flatten_params(params, 0.0, mcfg)
                costs[side] = float(self.ocp.cost_fn(self.ocp.pack(sol.X, sol.U), p))
            else:
                costs[side] = np.inf
        choice = min(costs, key=lambda k: costs[k])
        best = sols[choice]
        if not np.isfinite(costs[choice]):
            best = main  # every solve failed: the follow chain's fallback applies
        applied = dataclasses.replace(best, solve_ms=total_ms, cpu_ms=total_cpu, iters=total_it)
        # The applied plan is what every chain falls back on next time.
        for p in (self.main, *self.sides.values()):
            if best.success or best.has_plan:
                p.plan, p.plan_age = (
                    (best.X, best.U),
                    self.sides[choice].plan_age if choice else self.main.plan_age,
                )
        self.num_fallbacks += int(applied.fallback)
        self.last_choice = choice
        return applied, {"choice": choice, "costs": costs}

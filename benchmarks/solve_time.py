"""Exact MPC solve time.

One fixed closed loop: the duel of :func:`eval.closed_loop.run_duel` on Thunderhill West from the start of
evaluation segment ``segment``, ``solve_steps`` control steps, the ego on the project's tuned IPOPT MPC
(:func:`eval.ocp.build_ocp`: SX stage functions compiled to C, primal-dual warm start from the shifted
previous solution, ``mu_init = 1e-5``, the real-time limit; the ``benchmark`` controller), the opponent on
its own. Every ego solve is recorded (:class:`benchmarks.common.Recorder`); the tuned statistics are those
of the closed loop itself (step 0, the initialisation solves, excluded as eval excludes it).

The recorded problems (parameters and warm starts) are then replayed, each one three ways in a row so that
the ratios are measured side by side: the tuned solver again from the recorded warm start (deterministic:
the same iterations and optimum as in the loop), the naive ``Opti`` baseline (:mod:`benchmarks.opti_mpc`: MX,
no expand, cold start from the roll-forward guess) on every ``naive_every``-th problem, and FATROP on every
``fatrop_every``-th problem from the tuned warm start's primal point. ``ratio_naive_over_tuned`` is the
median naive time over the median tuned replay time on the same problems. A solver "reaches the same optimum"
where it succeeds with an objective within ``cost_rtol`` (relative) of the tuned one.

On the problems replayed for FATROP, two more solves each (``hessian``): the tuned solver with the exact
penalty Hessian (:attr:`eval.ocp.SolverOptions.penalty_hessian` ``"exact"``, same budget), and a converged
reference (exact Hessian, tolerance 1e-8, 10 s, 3,000 iterations). Reported per variant: the CPU time and
iterations, the time in the NLP's function evaluations (the generated C) against the rest (IPOPT with
MUMPS), the iterations whose Hessian IPOPT had to regularise (inertia correction), and the fraction of
problems within ``cost_rtol`` of the reference.
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np
from tqdm import tqdm

from benchmarks import common, opti_mpc
from benchmarks.config import BenchConfig
from eval import closed_loop
from eval import ocp as ocp_lib
from eval import planner as planner_lib
from jaxrace import trackio

NAIVE_TIME_LIMIT_S = 30.0  # [s] CPU; a safety net only (a naive solve here takes a few seconds)


class Thunderhill:
    """The Thunderhill West closed loops shared by the solve-time and fidelity sections: the float64 track,
    both cars' compiled MPCs, the recorder on the ego's, and the solve-time duel (run once, on demand)."""

    def __init__(self, cfg: BenchConfig):
        self.cfg = cfg
        with common.x64():
            self.track = trackio.load(cfg.track)
            self.segment = {g.id: g for g in trackio.load_segments(cfg.track)}[cfg.segment]
            self.opts = closed_loop.solver_options(cfg.solve_limit_ms, codegen=cfg.codegen)
            t0 = time.perf_counter()
            self.cars = closed_loop.build_cars(self.track, self.opts)
            self.build_s = time.perf_counter() - t0
        self.recorder = common.Recorder(self.cars.ocp_ego)
        self._duel = None

    def duel(self) -> dict:
        """``{"records": the timed ego solves, "record": run_duel's record, "wall_s"}`` of the solve-time duel."""
        if self._duel is None:
            cfg = self.cfg
            start = len(self.recorder.records)
            bar = tqdm(
                total=cfg.solve_steps, desc="tuned MPC closed loop", unit="step", disable=not cfg.progress
            )
            sim = closed_loop.SimConfig(duration_s=cfg.solve_steps * closed_loop.SimConfig().dt)
            t0 = time.perf_counter()
            with common.x64():
                ctrl = closed_loop.make_controller(cfg.controller, self.cars, s_origin=self.segment.start_s)
                rec = closed_loop.run_duel(
                    self.cars, ctrl, self.segment.start_s, sim, progress=lambda t: bar.update(1)
                )
            bar.close()
            records = [r for r in self.recorder.records[start:] if not r.init]
            self._duel = {"records": records, "record": rec, "wall_s": time.perf_counter() - t0}
        return self._duel


REFERENCE_MAX_ITER = 3000
NLP_FUNCTIONS = (
    "nlp_f",
    "nlp_g",
    "nlp_grad_f",
    "nlp_jac_g",
    "nlp_hess_l",
)  # CasADi's timers of IPOPT's calls


def _split(sol: ocp_lib.Solution, o: ocp_lib.Ocp) -> dict:
    """One replayed solve's figures: CPU time, iterations, the time in the NLP's function evaluations and in
    the rest of IPOPT, the iterations with a regularised Hessian, success and cost."""
    st = o.solver.stats()
    fn_ms = 1e3 * sum(st.get(f"t_proc_{k}", 0.0) for k in NLP_FUNCTIONS)
    reg = st.get("iterations", {}).get("regularization_size", [])
    return {
        "cpu_ms": sol.cpu_ms,
        "iters": sol.iters,
        "functions_ms": fn_ms,
        "ipopt_ms": sol.cpu_ms - fn_ms,
        "regularised_iters": int(sum(1 for v in reg if v > 0)),
        "success": bool(sol.success),
        "cost": sol.cost,
    }


def _hessian_block(rows: list[dict], rtol: float) -> dict:
    """``solve_time.hessian``: per Hessian variant, means over the replayed problems and the fraction within
    ``rtol`` of the converged reference (where the reference converged)."""
    out = {"problems": len(rows), "cost_rtol": rtol}
    ok = [r for r in rows if r["reference"]["success"]]
    out["reference_converged"] = len(ok)
    for name in ("gauss-newton", "exact", "reference"):
        v = [r[name] for r in rows]
        if not v:
            continue
        block = {
            k: float(np.mean([x[k] for x in v]))
            for k in ("cpu_ms", "iters", "functions_ms", "ipopt_ms", "regularised_iters")
        }
        block["median_cpu_ms"] = float(np.median([x["cpu_ms"] for x in v]))
        block["p99_cpu_ms"] = float(np.percentile([x["cpu_ms"] for x in v], 99))
        block["successes"] = int(sum(x["success"] for x in v))
        if name != "reference" and ok:
            same = [
                bool(
                    r[name]["success"]
                    and common.relative_gap(r[name]["cost"], r["reference"]["cost"]) <= rtol
                )
                for r in ok
            ]
            block["same_optimum_as_reference_fraction"] = float(np.mean(same))
        out[name] = block
    if rows:
        out["paired_median_cpu_ratio_gauss_newton_over_exact"] = float(
            np.median([r["gauss-newton"]["cpu_ms"] / max(r["exact"]["cpu_ms"], 1e-9) for r in rows])
        )
    return out


def _same(result_success: bool, cost: float, ref: ocp_lib.Solution, rtol: float) -> bool | None:
    """Whether a solve reached the tuned optimum ``ref`` (None where the tuned solve itself failed)."""
    if not ref.success:
        return None
    return bool(result_success and common.relative_gap(cost, ref.cost) <= rtol)


def run(cfg: BenchConfig, th: Thunderhill) -> dict:
    """The ``solve_time`` block of summary.json (the layout of :mod:`benchmarks.report`, plus ``details``)."""
    duel = th.duel()
    records = duel["records"]
    cars = th.cars
    tuned_ms = [r.sol.solve_ms for r in records]
    tuned = common.time_stats(tuned_ms, [r.sol.iters for r in records])
    tuned["cpu_mean_ms"] = float(np.mean([r.sol.cpu_ms for r in records]))
    tuned["fallbacks"] = int(sum(r.sol.fallback for r in records))
    tuned["fallback_fraction"] = tuned["fallbacks"] / max(len(records), 1)
    # why they fell back: the solver's status of each fallback step (eval's table.md lists the same)
    tuned["fallback_status"] = dict(collections.Counter(r.sol.status for r in records if r.sol.fallback))
    # steps that applied the last iterate of a solve that ran out of its budget (not fallbacks; eval counts
    # them too: SolverOptions.iterate_max_violation)
    tuned["partial"] = int(sum(r.sol.partial for r in records))
    tuned["partial_fraction"] = tuned["partial"] / max(len(records), 1)

    naive_idx = set(range(0, len(records), cfg.naive_every))
    fatrop_idx = set(range(0, len(records), cfg.fatrop_every))
    with common.x64():
        it = cfg.baseline_max_iter
        naive = opti_mpc.build(
            cars.vp_ego, cars.cfg_ego, "ipopt", th.opts, it, time_limit_s=NAIVE_TIME_LIMIT_S
        )
        try:
            fatrop, fatrop_error = opti_mpc.build(cars.vp_ego, cars.cfg_ego, "fatrop", th.opts, it), None
        except Exception as e:  # an interface error names the structure it saw; report it, do not stop
            fatrop, fatrop_error = None, f"{type(e).__name__}: {e}"

    with common.x64():
        exact = ocp_lib.build_ocp(
            cars.vp_ego, cars.cfg_ego, dataclasses.replace(th.opts, penalty_hessian="exact")
        )
        reference = ocp_lib.build_ocp(
            cars.vp_ego,
            cars.cfg_ego,
            dataclasses.replace(
                th.opts,
                penalty_hessian="exact",
                tol=1e-8,
                acceptable_tol=1e-8,
                max_wall_time_s=10.0,
                max_iter=REFERENCE_MAX_ITER,
                iterate_max_violation=None,
            ),
        )

    # The first solve of an Opti problem also builds the solver and its derivative functions: do one untimed
    # solve of the first problem with each (their build time is reported apart).
    setup_s = {}
    with common.x64():
        r = records[0]
        g = planner_lib.roll_forward_guess(
            th.track, r.params.x0, cars.vp_ego, cars.cfg_ego, s0=r.params.lin[0, 4]
        )
        t0 = time.perf_counter()
        naive.solve(r.params, r.lambda_ref, g.X, g.U)
        setup_s["naive"] = time.perf_counter() - t0
        if fatrop is not None:
            t0 = time.perf_counter()
            try:
                fatrop.solve(r.params, r.lambda_ref, r.warm.X, r.warm.U)
            except Exception as e:
                fatrop_error = f"{type(e).__name__}: {e}"
            setup_s["fatrop"] = time.perf_counter() - t0

    rows = []
    order = sorted(naive_idx | fatrop_idx)
    bar = tqdm(order, desc="replay: tuned / naive / FATROP", unit="problem", disable=not cfg.progress)
    with common.x64():
        for i in bar:
            r = records[i]
            row = {"index": i}
            rep = th.recorder.solve_unrecorded(r.params, r.warm, r.lambda_ref)
            row["tuned_ms"], row["tuned_same_as_loop"] = (
                rep.solve_ms,
                _same(rep.success, rep.cost, r.sol, 1e-6),
            )
            if i in fatrop_idx:
                row["hessian"] = {"gauss-newton": _split(rep, cars.ocp_ego)}
                for name, o in (("exact", exact), ("reference", reference)):
                    row["hessian"][name] = _split(o.solve(r.params, r.warm, r.lambda_ref), o)
            if i in naive_idx:
                g = planner_lib.roll_forward_guess(
                    th.track, r.params.x0, cars.vp_ego, cars.cfg_ego, s0=r.params.lin[0, 4]
                )
                res = naive.solve(r.params, r.lambda_ref, g.X, g.U)
                row["naive"] = res
                row["naive_same"] = _same(res.success, res.cost, r.sol, cfg.cost_rtol)
            if i in fatrop_idx and fatrop is not None and fatrop_error is None:
                try:
                    res = fatrop.solve(r.params, r.lambda_ref, r.warm.X, r.warm.U)
                    row["fatrop"] = res
                    row["fatrop_same"] = _same(res.success, res.cost, r.sol, cfg.cost_rtol)
                except Exception as e:
                    fatrop_error = f"{type(e).__name__}: {e}"
            rows.append(row)
    bar.close()

    def paired(key):
        sel = [row for row in rows if key in row]
        return (
            [row[key].solve_ms for row in sel],
            [row["tuned_ms"] for row in sel],
            [row[key].iters for row in sel],
            [row[f"{key}_same"] for row in sel if row[f"{key}_same"] is not None],
            [row[key].success for row in sel],
        )

    n_ms, n_tuned, n_it, n_same, n_ok = paired("naive")
    naive_block = common.time_stats(n_ms, n_it)
    naive_block.update(
        successes=int(sum(n_ok)),
        same_optimum_fraction=float(np.mean(n_same)) if n_same else float("nan"),
        tuned_replay_median_ms=float(np.median(n_tuned)) if n_tuned else float("nan"),
    )
    f_ms, f_tuned, f_it, f_same, f_ok = paired("fatrop")
    if fatrop_error is not None and not f_ms:
        fatrop_block = {"status": f"FATROP failed: {fatrop_error}"}
    else:
        frac = float(np.mean(f_same)) if f_same else float("nan")
        stats = common.time_stats(f_ms, f_it)
        stats.update(
            successes=int(sum(f_ok)),
            same_optimum_fraction=frac,
            tuned_replay_median_ms=float(np.median(f_tuned)),
            ratio_over_tuned=float(np.median(f_ms) / np.median(f_tuned)),
        )
        if frac >= cfg.fatrop_same_fraction and fatrop_error is None:
            fatrop_block = {
                **stats,
                "status": f"same optimum as the tuned IPOPT (cost within {cfg.cost_rtol:g} relative) on "
                f"{sum(f_same)} of {len(f_same)} problems",
            }
        else:
            fatrop_block = {
                "status": f"FATROP does not reach the tuned optimum reliably: within {cfg.cost_rtol:g} relative "
                f"on {sum(f_same)} of {len(f_same)} problems ({sum(f_ok)} reported success)"
                + (f"; error: {fatrop_error}" if fatrop_error else ""),
                "unverified": stats,
            }
    return {
        "tuned": tuned,
        "naive": naive_block,
        "fatrop": fatrop_block,
        "hessian": _hessian_block([row["hessian"] for row in rows if "hessian" in row], cfg.cost_rtol),
        "ratio_naive_over_tuned": float(np.median(n_ms) / np.median(n_tuned)) if n_ms else float("nan"),
        "details": {
            "closed_loop": f"duel on {cfg.track} from segment {cfg.segment} (s = {th.segment.start_s} m), "
            f"{cfg.solve_steps} steps, ego controller {cfg.controller}",
            "timed_solves": len(records),
            "closed_loop_wall_s": round(duel["wall_s"], 1),
            "codegen": cfg.codegen,
            "build_both_cars_s": round(th.build_s, 1),
            "ratio_naive_over_tuned_means": float(np.mean(n_ms) / np.mean(n_tuned)) if n_ms else float("nan"),
            "naive_problems": sorted(naive_idx),
            "fatrop_problems": len(fatrop_idx),
            "tuned_replay_identical": int(sum(bool(row["tuned_same_as_loop"]) for row in rows)),
            "replayed": len(rows),
            "first_solve_incl_setup_s": {k: round(v, 2) for k, v in setup_s.items()},
            "naive_solver_ms_median": float(
                np.nanmedian([row["naive"].solver_ms for row in rows if "naive" in row])
            )
            if n_ms
            else float("nan"),
            "naive_options": "Opti, MX, no expand, bounds as constraints, IPOPT defaults but tol/acceptable_tol/"
            "acceptable_iter of the tuned solver, cold start from the roll-forward guess",
            "fatrop_options": "same Opti problem, expand=True, structure_detection=auto, tol of the tuned solver, "
            "primal start from the tuned warm start",
        },
    }

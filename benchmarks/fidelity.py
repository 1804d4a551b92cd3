"""Fidelity of the training MPC: how far the policy's training world (the fixed-iteration JAX
MPC of :mod:`jaxrace.solvers`, float32) is from its evaluation world (IPOPT in float64,
:mod:`eval.ocp`).

**Per state.** States are sampled (``fidelity_states``, fixed seed) from the timed ego solves of the
Thunderhill closed loops — the solve-time duel and the IPOPT solo lap below. For each, the JAX MPC solves the
very problem IPOPT solved (its parameters: state, previous input, track frames, the other car's prediction,
references) with the **training env's solver** (``EnvConfig().ego_solver``, :func:`jaxrace.solvers.core.
training_config`: the SQP real-time iteration of :mod:`jaxrace.solvers.sqp`; ``--jax_solver ilqr`` measures the
earlier 3-iteration iLQR instead) **warm-started as in training**: from the shifted
previous plan — here IPOPT's, the one IPOPT itself was warm-started from — with zero multipliers (a single
state has no multiplier history; the solo lap below carries them as the env does). Reported (means over the states; spreads in ``details``):

* ``first_input_abs_diff``: ``|u_0^JAX - u_0^IPOPT|`` per input — steering rate [rad/s], jerk [m/s^3];
* ``pred_rms_m``: RMS over the horizon's nodes of the distance between the two predicted positions [m];
* ``cost_gap_pct``: ``100 (J^JAX - J^IPOPT) / |J^IPOPT|`` with both J evaluated by
  :func:`jaxrace.mpc.total_cost` on the float64 rollouts of each solver's inputs (equal terms; the JAX MPC's
  penalised constraint violation is reported beside it, since a violating plan can cost less; so is the gap
  without the terminal speed penalty ``J_term`` and how far the JAX solver's own cost is from
  ``total_cost`` of its plan — large where the JAX solver does not model a term the problem has).

**Solo lap.** Each MPC drives the ego alone around the track (``lap_distance_m``; 0 for one lap) from the
start/finish line at :func:`eval.closed_loop.start_speed` in steady cornering, on the same float64 plant
(:func:`eval.closed_loop.plant_step`): IPOPT through :class:`eval.planner.Planner` exactly as
:func:`eval.closed_loop.solo_lap` drives it (that function returns no trajectory, hence this loop), the JAX
MPC wired as the training env wires it (:func:`jaxrace.duel.initial_guess` on the first step, frames and
terminal speed limit along the shifted previous plan by :func:`jaxrace.mpc.problem_frames` — the function
eval's Planner calls —, the shifted plan as the next warm start and the fallback). ``lap_time_diff_pct = 100 (T^JAX - T^IPOPT) /
T^IPOPT``; ``max_path_dev_m`` is the largest distance from a point of either path to the other path (Hausdorff
distance of the densified polylines).

**With J_ref on** (``details.jref_on``, :mod:`benchmarks.duel_worlds`): the same duels from each segment's
start in both worlds, the ego on ``zero`` (points on its own shifted plan, the gate open) and on ``benchmark``:
overtake time in each world, contact steps in each, and the distance between the two worlds' ego paths; and
(``details.jref_on.response``, :func:`benchmarks.duel_worlds.response`) how far each world's plan follows
constant reference offsets in the second solve from each start, as a fraction of the offset asked.

**Solo runs** (``details.solo_runs``, :func:`solo_runs`). One lap is a single long closed loop: one early
slide decides it, and the JAX MPC's lap time moves by tens of seconds with small changes of its settings. So
each MPC also drives ``solo_runs`` runs of ``solo_run_s`` seconds from evenly spaced starts, each from a clean
steady-cornering state; reported per controller: distance covered, off-track steps, peak rear slip ratio and
the runs lost (the rear axle slid past :data:`LOST_SLIP_RATIO`), and the ratio of the distances JAX / IPOPT.
For the JAX MPC also ``stalled_steps_pct``, the share of control steps whose solve accepted no iteration (every
step length of the line search raised the merit, so the shifted warm start was kept and its first input
applied; ``details.jax_lap_stalled_steps`` counts them on the lap). That is the real-time iteration's silent
fallback: the plan did not improve on that step. And ``qp_residual``, the median, 95th percentile and maximum
of :attr:`jaxrace.solvers.core.JSolution.qp_residual` over its finite solves: how far the fixed QP budget stopped
from the QPs' solutions (``details.jax_lap_qp_residual`` on the lap).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy import spatial
from tqdm import tqdm

from benchmarks import common, config, standin
from benchmarks.config import BenchConfig
from benchmarks.solve_time import Thunderhill
from eval import closed_loop
from eval import planner as planner_lib
from jaxrace import backend, duel, mpc, references, solvers, vehicle
from jaxrace import env as env_lib
from jaxrace import track as track_lib

PATH_STEP_M = 0.25  # [m] densification of the paths before the Hausdorff distance
# A solo run is "lost" when its peak rear slip ratio |alpha_r| / alpha_sl,r exceeds this: the rear axle slid
# half again past saturation, i.e. the car spun or was sliding out (IPOPT's runs stay near 1).
LOST_SLIP_RATIO = 1.5


def chained(solve_fn, n: int):
    """``solve_fn`` run ``n`` times on one problem, each solve warm-started from the last one's inputs and
    multipliers (a failed solve's warm start passed on), as the training env's ego solves the benchmark problem
    ``EnvConfig.ego_solves_per_step`` times a step; the last solution, finite only if every solve was."""
    if n < 1:
        raise ValueError(f"chained: n must be >= 1, got {n}")

    def solve(params, U, vp, cfg, solver, lam):
        sol = solve_fn(params, U, vp, cfg, solver, lam)
        ok = sol.finite
        for _ in range(n - 1):
            U = jnp.where(sol.finite, sol.U, U)
            lam = jnp.where(sol.finite, sol.multipliers, lam)
            sol = solve_fn(params, U, vp, cfg, solver, lam)
            ok = ok & sol.finite
        return sol.replace(finite=ok)

    return solve


class JaxController:
    """The JAX MPC (float32) as a controller ``(x (8,), u_prev (2,)) -> U (N, 2)``, keeping its warm start as
    the training env does (:class:`jaxrace.env.CarState`); also :meth:`solve` for one given problem.
    ``solves``: warm-started solves per problem (:func:`chained`), the training ego's
    ``EnvConfig.ego_solves_per_step`` for the benchmark problem."""

    def __init__(
        self,
        track64,
        vp,
        cfg: mpc.MPCConfig,
        solver: solvers.core.SolverConfig,
        solve_fn=None,
        solves: int = 1,
    ):
        self.vp, self.cfg, self.solver = vp, cfg, solver
        fn = chained(solve_fn or solvers.solve, solves)
        with common.x32():
            self.track = common.track_as(track64, np.float32)
        self._solve = jax.jit(lambda p, U, lam: fn(p, U, vp, cfg, solver, lam))
        self._frames = jax.jit(lambda trk, X, s: mpc.problem_frames(trk, X, s, vp, cfg))
        self._start = jax.jit(
            lambda trk, x: duel.initial_guess(trk, x, track_lib.frenet_state(trk, x), cfg.horizon, cfg.dt)
        )
        self.compile_s = None
        self.reset()

    def reset(self):
        self.U_warm = self.X_warm = self.s_warm = None
        with common.x32():
            self.lam_warm = jnp.zeros(
                (self.cfg.horizon, solvers.core.num_multipliers(self.solver)), jnp.float32
            )
        self.fallbacks = 0
        self.stalls = 0  # control steps whose solve accepted no iteration (the shifted warm start kept)
        self.steps = 0
        self.qp_residuals = []  # JSolution.qp_residual of the finite solves

    def solve(self, params: mpc.MPCParams, U_warm, lam=None) -> solvers.core.JSolution:
        """One solve in float32 (``params``, ``U_warm`` and the multipliers ``lam`` are cast; None: zeros);
        the first call compiles."""
        with common.x32():
            p = jax.tree_util.tree_map(lambda v: jnp.asarray(np.asarray(v, np.float32)), params)
            t0 = time.perf_counter()
            width = solvers.core.num_multipliers(self.solver)
            lam = jnp.zeros((self.cfg.horizon, width), jnp.float32) if lam is None else lam
            lam = jnp.asarray(np.asarray(lam, np.float32))
            sol = jax.block_until_ready(self._solve(p, jnp.asarray(np.asarray(U_warm, np.float32)), lam))
            if self.compile_s is None:
                self.compile_s = time.perf_counter() - t0
            return jax.device_get(sol)

    def __call__(self, x, u_prev):
        N = self.cfg.horizon
        with common.x32():
            x32 = jnp.asarray(np.asarray(x, np.float32))
            if self.U_warm is None:
                self.U_warm, self.X_warm, self.s_warm = self._start(self.track, x32)
            frames = self._frames(self.track, self.X_warm, self.s_warm)
            params = duel.car_problem(
                self.track, x32, np.asarray(u_prev, np.float32), None, None,
                jnp.zeros((N + 1, mpc.OTHER_DIM), jnp.float32), references.no_references(self.cfg),
                self.cfg.lambda_ref, self.vp, self.cfg, frames=frames,
            )  # fmt: skip
        sol = self.solve(params, self.U_warm, self.lam_warm)
        with common.x32():
            ok = bool(sol.finite)
            self.fallbacks += int(not ok)
            self.stalls += int(bool(sol.stalled))
            self.steps += 1
            if ok:
                self.qp_residuals.append(float(sol.qp_residual))
            U = jnp.asarray(sol.U) if ok else self.U_warm
            X = jnp.asarray(sol.X) if ok else self.X_warm
            self.U_warm, self.X_warm, self.s_warm = mpc.shift(U), mpc.shift(X), mpc.shift(params.lin[:, 4])
            self.lam_warm = env_lib.next_multipliers(jax.tree_util.tree_map(jnp.asarray, sol))
        return np.asarray(U, np.float64)


def drive(track, vp, controller, distance_m: float, max_time_s: float, progress=None, start_s=0.0) -> dict:
    """:func:`eval.closed_loop.drive_alone` in float64 with ``controller(x, u_prev) -> U (N, 2)`` (its first
    input applied) and ``progress(s)``, from arc length ``start_s``."""
    with common.x64():
        return closed_loop.drive_alone(
            track,
            vp,
            lambda x, u, t: np.asarray(controller(x, u))[0],
            distance_m,
            max_time_s=max_time_s,
            progress=None if progress is None else (lambda t, s: progress(s)),
            start_s=start_s,
        )


def peak_rear_slip_ratio(xs, vp) -> float:
    """``max_t |alpha_r| / alpha_sl,r`` over the states ``xs`` (T, 8): above 1 the rear axle slides."""
    with common.x64():
        ts = vehicle.tire_state(np.asarray(xs, np.float64), vp, backend.NUMPY)
        return float(np.max(np.abs(ts.alpha_r) / ts.alpha_sl_r))


def solo_runs(track, vp, controllers: dict, cfg: BenchConfig, progress=None) -> dict:
    """Each controller drives ``cfg.solo_runs`` runs of ``cfg.solo_run_s`` seconds alone, from the evenly
    spaced starts ``s_k = k L / solo_runs`` on the centre line in steady cornering at eval's start speed
    (:func:`eval.closed_loop.drive_alone`).

    A sturdier yardstick than the one lap: a lap is one long closed loop, so one early mistake decides it,
    while these runs start over from clean states. ``controllers`` maps a name to ``(ctrl, reset)``: the
    controller of :func:`drive` and a function ``reset()`` that clears its warm start before each run.
    Per controller: ``distance_m`` covered, ``off_track_steps``, ``peak_rear_slip_ratio`` per run, and
    ``lost``: runs whose peak rear slip ratio exceeds :data:`LOST_SLIP_RATIO` (the car slid or spun). For a
    :class:`JaxController` also ``stalled_steps_pct``: control steps whose solve accepted no iteration [%],
    and ``qp_residual``: :func:`residual_stats` of its finite solves' QP residuals (the SQP's; 0 for the iLQR).
    """
    L = float(track.length)
    starts = [k * L / cfg.solo_runs for k in range(cfg.solo_runs)]
    out = {"starts_m": [round(s0, 1) for s0 in starts], "duration_s": cfg.solo_run_s}
    for name, (ctrl, reset) in controllers.items():
        runs = []
        stalled = steps = 0
        residuals = []
        for s0 in starts:
            reset()
            r = drive(track, vp, ctrl, math.inf, cfg.solo_run_s, None, start_s=s0)
            runs.append((r["distance_m"], r["off_track_steps"], peak_rear_slip_ratio(r["x"], vp)))
            if isinstance(ctrl, JaxController):
                stalled += ctrl.stalls
                steps += ctrl.steps
                residuals += ctrl.qp_residuals
            if progress is not None:
                progress()
        dist, off, slip = (list(v) for v in zip(*runs))
        out[name] = {
            "distance_m": [round(v, 1) for v in dist],
            "total_distance_m": round(float(sum(dist)), 1),
            "off_track_steps": off,
            "peak_rear_slip_ratio": [round(v, 3) for v in slip],
            "lost": int(sum(v > LOST_SLIP_RATIO for v in slip)),
        }
        if isinstance(ctrl, JaxController):
            out[name]["stalled_steps_pct"] = 100.0 * stalled / max(steps, 1)
            out[name]["qp_residual"] = residual_stats(residuals)
    return out


def residual_stats(values) -> dict:
    """``{"median", "p95", "max"}`` of :attr:`jaxrace.solvers.core.JSolution.qp_residual` over solves (None when
    there were none)."""
    if not values:
        return {"median": None, "p95": None, "max": None}
    v = np.asarray(values, np.float64)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(np.max(v))}


def densify(xy, step: float = PATH_STEP_M):
    """Points along the polyline ``xy`` (T, 2) no more than ``step`` apart."""
    out = [xy[:1]]
    for a, b in zip(xy[:-1], xy[1:]):
        n = max(int(math.ceil(np.hypot(*(b - a)) / step)), 1)
        out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.concatenate(out)


def hausdorff(xy_a, xy_b) -> float:
    """Largest distance from a point of either path to the other path [m] (densified polylines)."""
    a, b = densify(np.asarray(xy_a)), densify(np.asarray(xy_b))
    d_ab = spatial.cKDTree(b).query(a)[0].max()
    d_ba = spatial.cKDTree(a).query(b)[0].max()
    return float(max(d_ab, d_ba))


def _rollout64(x0, U, vp, cfg):
    with common.x64():
        return np.asarray(_rollout(jnp.asarray(x0), jnp.asarray(U), vp, cfg))


_rollout = jax.jit(solvers.core.rollout, static_argnames=("cfg",))
_cost = jax.jit(
    lambda X, U, params, vp, cfg: mpc.total_cost(X, U, params, vp, cfg),
    static_argnames=("cfg",),
)


def _cost64(X, U, params, vp, cfg) -> float:
    with common.x64():
        p = jax.tree_util.tree_map(lambda v: jnp.asarray(np.asarray(v, np.float64)), params)
        return float(_cost(jnp.asarray(X), jnp.asarray(U), p, vp, cfg))


def compare_states(ctrl: JaxController, records, cfg: BenchConfig) -> dict:
    """JAX vs IPOPT on each record (module docstring)."""
    vp, mcfg = ctrl.vp, ctrl.cfg
    du, rms, gap, gap_no_term, viol, own_rel, lower = [], [], [], [], [], [], 0
    bar = tqdm(records, desc="JAX MPC vs IPOPT per state", unit="state", disable=not cfg.progress)
    for r in bar:
        sol = ctrl.solve(r.params, r.warm.U)
        U_j, X_j = np.asarray(sol.U, np.float64), np.asarray(sol.X, np.float64)
        U_i, X_i = r.sol.U, r.sol.X
        du.append(np.abs(U_j[0] - U_i[0]))
        rms.append(float(np.sqrt(np.mean(np.sum((X_j[:, :2] - X_i[:, :2]) ** 2, axis=-1)))))
        lam_cfg = dataclasses.replace(mcfg, lambda_ref=r.lambda_ref)
        X_j64 = _rollout64(r.params.x0, U_j, vp, mcfg)
        X_i64 = _rollout64(r.params.x0, U_i, vp, mcfg)
        j_jax = _cost64(X_j64, U_j, r.params, vp, lam_cfg)
        j_ipopt = _cost64(X_i64, U_i, r.params, vp, lam_cfg)
        gap.append(100.0 * (j_jax - j_ipopt) / max(abs(j_ipopt), 1e-9))
        # The same without the terminal speed penalty J_term (where the problem has one): separates what the
        # solvers do from a term one of them may not model.
        bare = (
            dataclasses.replace(r.params, v_term=None)
            if getattr(r.params, "v_term", None) is not None
            else None
        )
        if bare is not None:
            j_jax_b = _cost64(X_j64, U_j, bare, vp, lam_cfg)
            j_ipopt_b = _cost64(X_i64, U_i, bare, vp, lam_cfg)
            gap_no_term.append(100.0 * (j_jax_b - j_ipopt_b) / max(abs(j_ipopt_b), 1e-9))
        # Does the JAX solver optimise total_cost of these params? (its own cost vs total_cost of its plan)
        own_rel.append(common.relative_gap(float(sol.cost), _cost64(X_j, U_j, r.params, vp, lam_cfg)))
        lower += int(j_jax < j_ipopt)
        viol.append(float(sol.max_violation))
    bar.close()
    du, rms, gap = np.asarray(du), np.asarray(rms), np.asarray(gap)
    spread = {
        "first_input_abs_diff_p95": {
            "steer_rate": float(np.percentile(du[:, 0], 95)),
            "jerk": float(np.percentile(du[:, 1], 95)),
        },
        "first_input_abs_diff_max": {"steer_rate": float(du[:, 0].max()), "jerk": float(du[:, 1].max())},
        "pred_rms_m_p95": float(np.percentile(rms, 95)),
        "pred_rms_m_max": float(rms.max()),
        "cost_gap_pct_median": float(np.median(gap)),
        "cost_gap_pct_p95": float(np.percentile(gap, 95)),
        "cost_gap_pct_min": float(gap.min()),
        "cost_gap_pct_max": float(gap.max()),
        "jax_cost_lower_fraction": lower / len(records),
        "jax_max_violation_mean": float(np.mean(viol)),
        "jax_max_violation_max": float(np.max(viol)),
        "jax_own_cost_vs_total_cost_rel_median": float(np.median(own_rel)),
        "jax_own_cost_vs_total_cost_rel_max": float(np.max(own_rel)),
    }
    if gap_no_term:
        spread["cost_gap_pct_without_terminal_term"] = {
            "mean": float(np.mean(gap_no_term)),
            "median": float(np.median(gap_no_term)),
            "n": len(gap_no_term),
        }
    return {
        "first_input_abs_diff": {"steer_rate": float(du[:, 0].mean()), "jerk": float(du[:, 1].mean())},
        "pred_rms_m": float(rms.mean()),
        "cost_gap_pct": float(gap.mean()),
        "spread": spread,
    }


def jax_solver_config(cfg: BenchConfig) -> solvers.core.SolverConfig:
    """The JAX MPC solver that ``--jax_solver`` names: the training env's (with ``--jax_env``'s
    replacements), the same with the interior point QP, or the earlier iLQR."""
    if cfg.jax_solver == "ilqr":
        return solvers.core.ilqr_training_config()
    solver = config.jax_env_config(cfg).ego_solver
    if cfg.jax_solver == "ipm":
        return dataclasses.replace(solver, qp_solver="ipm")
    return solver


def run(cfg: BenchConfig, th: Thunderhill) -> dict:
    """The ``fidelity`` block of summary.json (the layout of :mod:`benchmarks.report`, plus ``details``)."""
    cars, track = th.cars, th.track
    duel_records = [r for r in th.duel()["records"] if r.sol.success]
    distance = cfg.lap_distance_m or float(track.length)

    # ---- the IPOPT solo lap (its solves join the pool of states) ----
    start = len(th.recorder.records)
    planner = planner_lib.Planner(cars.ocp_ego, track)
    no_other = np.zeros((cars.cfg_ego.horizon + 1, mpc.OTHER_DIM))
    no_ref = np.zeros((cars.cfg_ego.num_refs, mpc.REF_DIM))

    def ipopt(x, u):
        with common.x64():
            return planner.step(x, u, no_other, no_ref, 0.0).U

    def bar_for(name):
        b = tqdm(total=round(distance), desc=name, unit="m", disable=not cfg.progress)
        return b, lambda s: b.update(max(0, min(round(s), round(distance)) - b.n))

    bar, prog = bar_for("solo lap: IPOPT")
    lap_i = drive(track, cars.vp_ego, ipopt, distance, cfg.lap_max_time_s, prog)
    bar.close()
    lap_records = [r for r in th.recorder.records[start:] if not r.init and r.sol.success]

    # ---- the JAX MPC on sampled states ----
    mcfg = dataclasses.replace(cars.cfg_ego, lambda_ref=0.0)  # the benchmark problem (no J_ref), as both laps
    solve_fn = standin.solve if cfg.standin else None
    jax_solver = jax_solver_config(cfg)
    # As the training env's ego answers with J_ref off: its benchmark and guided solves, chained.
    env_cfg = config.jax_env_config(cfg)
    solves = env_cfg.ego_solves_per_step
    ctrl = JaxController(track, cars.vp_ego, mcfg, jax_solver, solve_fn, solves)
    pool = duel_records + lap_records
    rng = np.random.default_rng(cfg.seed)
    n = min(cfg.fidelity_states, len(pool))
    picked = sorted(int(i) for i in rng.choice(len(pool), n, replace=False))
    chosen = [pool[i] for i in picked]
    from_duel = sum(1 for i in picked if i < len(duel_records))
    if any(r.lambda_ref != 0.0 for r in chosen):
        raise ValueError("fidelity: the sampled problems must be benchmark (lambda_ref = 0) problems")
    per_state = compare_states(ctrl, chosen, cfg)

    # ---- the JAX solo lap ----
    ctrl.reset()
    bar, prog = bar_for("solo lap: JAX MPC")
    lap_j = drive(track, cars.vp_ego, ctrl, distance, cfg.lap_max_time_s, prog)
    bar.close()
    jax_fallbacks, jax_stalls, jax_residuals = ctrl.fallbacks, ctrl.stalls, residual_stats(ctrl.qp_residuals)

    # ---- eval's duels in the training world ----
    from benchmarks import jax_duels

    duels = jax_duels.run(
        cfg.track,
        cfg.policy,
        solve_fn=solve_fn,
        segments=set(cfg.jax_duel_segments) or None,
        max_steps=cfg.jax_duel_steps or None,
        world=cfg.jax_duel_world,
    )

    # ---- the same duels in both worlds with J_ref on ----
    jref_on = None
    if cfg.jref_on_duration_s > 0:
        from benchmarks import duel_worlds

        jref_on = duel_worlds.run(
            th,
            cfg.track,
            segments=set(cfg.jref_on_segments) or None,
            duration_s=cfg.jref_on_duration_s,
            solve_fn=solve_fn,
            env_cfg=env_cfg,
        )
        jref_on["response"] = duel_worlds.response(
            th,
            cfg.track,
            segments=set(cfg.jref_on_segments) or None,
            steps=max(1, min(2, round(cfg.jref_on_duration_s / closed_loop.SimConfig().dt))),
            solve_fn=solve_fn,
            env_cfg=env_cfg,
        )

    # ---- solo runs from evenly spaced starts (after the laps: they reset both controllers) ----
    ipopt_lap_fallbacks = planner.num_fallbacks
    runs = None
    if cfg.solo_runs:
        bar = tqdm(total=2 * cfg.solo_runs, desc="solo runs", unit="run", disable=not cfg.progress)
        runs = solo_runs(
            track,
            cars.vp_ego,
            {"ipopt": (ipopt, planner.reset), "jax": (ctrl, ctrl.reset)},
            cfg,
            bar.update,
        )
        bar.close()
        total_i = runs["ipopt"]["total_distance_m"]
        runs["distance_ratio_jax_over_ipopt"] = runs["jax"]["total_distance_m"] / total_i if total_i else None

    t_i, t_j = lap_i["time_s"], lap_j["time_s"]
    return {
        "first_input_abs_diff": per_state["first_input_abs_diff"],
        "pred_rms_m": per_state["pred_rms_m"],
        "cost_gap_pct": per_state["cost_gap_pct"],
        "lap_time_diff_pct": 100.0 * (t_j - t_i) / t_i,
        "max_path_dev_m": hausdorff(lap_i["xy"], lap_j["xy"]),
        "details": {
            "jax_mpc": f"{cfg.jax_solver}: {jax_solver}, {solves} chained solve(s) per problem "
            "(the training ego's with J_ref off), float32, warm-started "
            "from the shifted previous plan (IPOPT's, the one IPOPT started from), zero multipliers"
            + (" [STAND-IN solver]" if cfg.standin else ""),
            "states": n,
            "states_from": {"duel": from_duel, "solo_lap": n - from_duel},
            "jax_compile_s": round(ctrl.compile_s, 2) if ctrl.compile_s is not None else None,
            "jax_solves_per_problem": solves,
            "spread": per_state["spread"],
            "lap_distance_m": distance,
            "lap_time_s": {"ipopt": t_i, "jax": t_j},
            "off_track_steps": {"ipopt": lap_i["off_track_steps"], "jax": lap_j["off_track_steps"]},
            "lap_steps": {"ipopt": lap_i["steps"], "jax": lap_j["steps"]},
            "lap_wall_s": {"ipopt": round(lap_i["wall_s"], 1), "jax": round(lap_j["wall_s"], 1)},
            "ipopt_lap_fallbacks": ipopt_lap_fallbacks,
            "jax_lap_fallbacks": jax_fallbacks,
            "jax_lap_stalled_steps": jax_stalls,
            "jax_lap_qp_residual": jax_residuals,
            "solo_runs": runs,
            "jax_duels": duels,
            "jax_duel_world": cfg.jax_duel_world,
            "jax_env": list(cfg.jax_env),
            "jref_on": jref_on,
        },
    }

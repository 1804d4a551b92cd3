"""Closed-loop simulator of the duel: both cars on jaxrace's dynamics, each driven by its MPC.

Per control interval ``dt = 0.1 s`` (zero-order hold), in this order:

1. Frenet states of both cars (:func:`jaxrace.track.frenet_state`, float64).
2. The ego's controller gives its reference points (or none); the ego MPC solves with the opponent's
   constant-speed prediction (:func:`jaxrace.mpc.predict_constant_speed`) in its avoidance term.
3. The opponent MPC solves with the ego's **latest** plan (the one just computed) as its 1.0 s preview
   (:func:`jaxrace.mpc.preview_prediction`): the attacker reacts to the defender's current intent.
4. Both inputs are applied for ``dt`` and the plant — :func:`jaxrace.vehicle.plant_step` on NumPy float64
   with ``sim_substeps`` = 10 RK4 sub-steps, i.e. integrated at 0.01 s, 5x finer than the MPC's model — advances.
   The plant is the simulator model :func:`jaxrace.vehicle.plant_dynamics`: the MPC's equations with each
   axle's longitudinal force capped by the grip its lateral force leaves, and a kinematic blend below 3 m/s.

Start states (:class:`StartConfig`, identical for every controller): the ego at the segment's ``start_s`` on
the centre line, the opponent ``gap_m`` = 15 m of arc length behind it at lateral offset ``opp_offset_m``,
both at ``speed`` = 25 m/s — or less where the start lies in a bend: at most ``sqrt(lat_accel_max / |kappa|)``
with the peak |kappa| from the opponent's start to ``lookahead_m`` beyond the ego's — aligned with the track and in steady-state cornering of the local curvature
(yaw rate ``v kappa``, lateral velocity and steering angle solving ``vy' = r' = 0``), ``ax = 0``.

Progress ``s`` is unwrapped arc length measured from the ego's start (the opponent starts at ``-gap_m``).
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize

from eval import controllers as controllers_lib
from eval import ocp as ocp_lib
from eval import opponent as opponent_lib
from eval import planner as planner_lib
from jaxrace import backend, metrics, mpc, vehicle
from jaxrace import track as track_lib


@dataclasses.dataclass(frozen=True)
class StartConfig:
    """Initial conditions of every run (the paper's Sec. IV leaves them open; these are the documented choice).

    Attributes:
      speed: initial speed of both cars [m/s].
      gap_m: arc length by which the ego leads [m] (about three car lengths: close enough to interact at
        once, far enough that neither car starts inside the other's avoidance ellipse).
      ego_offset_m: the ego's initial lateral offset [m] (0: centre line).
      opp_offset_m: the opponent's initial lateral offset [m] (0: right behind the ego).
      lat_accel_max: lateral acceleration the start speed may ask for in a bend [m/s^2] (8.0: about 80 % of
        the ego's grip mu_f g = 10.1 m/s^2, so neither car starts beyond its limit; segments 2 and 5 of
        Thunderhill West start in bends of R ~ 35 m and get ~ 17 m/s).
      lookahead_m: how far beyond the ego's start the curvature is checked [m].
      ego_speed_delta: added to the ego's start speed [m/s], the sum capped by the bend's speed above
        (0 for the nominal start; :mod:`eval.starts` draws others).
      opp_speed_delta: the same for the opponent [m/s].

    Lateral offsets are clipped so that the body stays ``offset_margin_m`` inside the local edge.
    """

    speed: float = 25.0
    gap_m: float = 15.0
    ego_offset_m: float = 0.0
    opp_offset_m: float = 0.0
    lat_accel_max: float = 8.0
    lookahead_m: float = 40.0
    ego_speed_delta: float = 0.0
    opp_speed_delta: float = 0.0
    offset_margin_m: float = 0.3


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Closed-loop timing.

    Attributes:
      duration_s: simulated time per run [s] (the paper: 200 steps = 20 s).
      dt: control interval [s] (the paper's Table I: 0.1).
      sim_substeps: RK4 sub-steps of the plant per interval (10: 0.01 s).
    """

    duration_s: float = 20.0
    dt: float = 0.1
    sim_substeps: int = 10

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt))

    def check(self, *mpc_cfgs: mpc.MPCConfig) -> None:
        """Raise ``ValueError`` unless every MPC plans with the control interval ``dt`` that the loop holds
        its inputs for (the MPC's model and the plant would otherwise disagree about time)."""
        for c in mpc_cfgs:
            if not math.isclose(c.dt, self.dt, rel_tol=1e-9):
                raise ValueError(
                    f"SimConfig.dt={self.dt} s differs from the MPC's control interval MPCConfig.dt={c.dt} s; "
                    "the closed loop holds each input for the MPC's interval"
                )


# --------------------------------------------------------------------------------------------------------
# Jitted helpers (float64 under jax.enable_x64)
# --------------------------------------------------------------------------------------------------------

_frenet = jax.jit(track_lib.frenet_state, static_argnames=("window",))
_predict = jax.jit(mpc.predict_constant_speed, static_argnames=("horizon", "dt", "start"))
_preview = jax.jit(mpc.preview_prediction, static_argnames=("horizon", "dt", "preview_steps"))
_f2c = jax.jit(track_lib.frenet_to_cartesian)
_interp = jax.jit(track_lib.interp)


def _np(d: dict) -> dict:
    return {k: float(v) for k, v in d.items()}


def frenet(track, x, s_guess=None) -> dict:
    """:func:`jaxrace.track.frenet_state` of one state (8,) as Python floats."""
    if s_guess is None:
        return _np(_frenet(track, jnp.asarray(x), None, window=None))
    return _np(_frenet(track, jnp.asarray(x), jnp.asarray(s_guess), window=40))


def steady_state(track, s: float, d: float, speed: float, vp: vehicle.VehicleParams) -> np.ndarray:
    """State (8,) at Frenet ``(s, d)``, heading along the track, ``vx = speed``, in steady cornering of the
    local curvature: ``r = v kappa / (1 - kappa d)`` and ``(vy, delta)`` solving ``vy' = r' = 0``."""
    c = _np(_interp(track, jnp.asarray(s)))
    x, y = (float(v) for v in _f2c(track, jnp.asarray(s), jnp.asarray(d)))
    kappa = c["kappa"] / max(1.0 - c["kappa"] * d, 0.1)
    r = speed * kappa

    def residual(z):
        st = np.array([x, y, c["psi"], speed, z[0], r, z[1], 0.0])
        f = vehicle.dynamics(st, np.zeros(2), vp, backend.NUMPY)
        return [f[4], f[5]]

    z, _, ok, _ = optimize.fsolve(residual, [0.0, vp.wheelbase * kappa], full_output=True)
    if ok != 1:
        z = [0.0, vp.wheelbase * kappa]
    return np.array([x, y, c["psi"], speed, z[0], r, float(np.clip(z[1], -vp.steer_max, vp.steer_max)), 0.0])


def start_states(track, start_s: float, vp_ego, vp_opp, cfg: StartConfig = StartConfig()):
    """``(x_ego, x_opp)`` (8,) each, per :class:`StartConfig`."""
    s_opp = float(track_lib.wrap_s(track, jnp.asarray(start_s - cfg.gap_m)))
    speed, cap = start_speed(track, start_s, cfg), _speed_cap(track, start_s, cfg)
    v_e = float(np.clip(speed + cfg.ego_speed_delta, 1.0, cap))
    v_o = float(np.clip(speed + cfg.opp_speed_delta, 1.0, cap))
    return (
        steady_state(track, start_s, _offset(track, start_s, cfg.ego_offset_m, vp_ego, cfg), v_e, vp_ego),
        steady_state(track, s_opp, _offset(track, s_opp, cfg.opp_offset_m, vp_opp, cfg), v_o, vp_opp),
    )


def _offset(track, s: float, d: float, vp, cfg: StartConfig) -> float:
    """``d`` clipped so that the body stays ``offset_margin_m`` inside both edges at ``s``."""
    if d == 0.0:
        return 0.0
    c = _np(_interp(track, jnp.asarray(s)))
    room = 0.5 * vp.width + cfg.offset_margin_m
    return float(np.clip(d, -(c["w_right"] - room), c["w_left"] - room))


def _speed_cap(track, start_s: float, cfg: StartConfig) -> float:
    s = jnp.arange(start_s - cfg.gap_m, start_s + cfg.lookahead_m + 0.5, 1.0)
    kappa = float(jnp.max(jnp.abs(_interp(track, s)["kappa"])))
    return float(np.sqrt(cfg.lat_accel_max / max(kappa, 1e-9)))


def start_speed(track, start_s: float, cfg: StartConfig = StartConfig()) -> float:
    """``min(speed, sqrt(lat_accel_max / max |kappa|))`` over ``[start_s - gap_m, start_s + lookahead_m]``."""
    return float(min(cfg.speed, _speed_cap(track, start_s, cfg)))


def plant_step(x, u, vp, sim: SimConfig):
    """The plant: one control interval of :func:`jaxrace.vehicle.plant_step` (NumPy float64; the training env's
    simulator too): the input clipped to its bounds (Table I), RK4 of :func:`jaxrace.vehicle.plant_dynamics`
    (grip-limited axle forces, the low-speed kinematic blend) at ``dt / sim_substeps``, and after every
    sub-step the actuator and standstill limits of :func:`jaxrace.vehicle.saturate` (the MPC keeps inside
    them itself; they matter only for the inputs of an exhausted fallback plan)."""
    x_next, _ = vehicle.plant_step(
        np.asarray(x, np.float64), np.asarray(u, np.float64), vp, sim.dt, sim.sim_substeps, backend.NUMPY
    )
    return np.asarray(x_next, np.float64)


# --------------------------------------------------------------------------------------------------------
# The duel
# --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Cars:
    """Everything a run needs that is built once per process (solvers compile in seconds)."""

    track: track_lib.Track
    vp_ego: vehicle.VehicleParams
    vp_opp: vehicle.VehicleParams
    cfg_ego: mpc.MPCConfig
    cfg_opp: mpc.MPCConfig
    ocp_ego: ocp_lib.Ocp
    ocp_opp: ocp_lib.Ocp
    opp_cfg: opponent_lib.OpponentConfig


def build_cars(
    track,
    solver_opts: ocp_lib.SolverOptions | None = None,
    opp_cfg: opponent_lib.OpponentConfig | None = None,
    cfg_ego: mpc.MPCConfig | None = None,
    cfg_opp: mpc.MPCConfig | None = None,
) -> Cars:
    """Both cars' parameters and compiled MPCs (Table I)."""
    vp_e, vp_o = vehicle.ego_params(), vehicle.opponent_params()
    cfg_e, cfg_o = cfg_ego or mpc.ego_config(), cfg_opp or mpc.opponent_config()
    return Cars(
        track=track,
        vp_ego=vp_e,
        vp_opp=vp_o,
        cfg_ego=cfg_e,
        cfg_opp=cfg_o,
        ocp_ego=ocp_lib.build_ocp(vp_e, cfg_e, solver_opts),
        ocp_opp=ocp_lib.build_ocp(vp_o, cfg_o, solver_opts),
        opp_cfg=opp_cfg or opponent_lib.OpponentConfig(),
    )


def _unwrap_step(track, s_new, s_old):
    return float(track_lib.delta_s(track, jnp.asarray(s_new), jnp.asarray(s_old)))


#: The per-state fields of a duel's record (T + 1 entries each).
STATE_FIELDS = ("x_ego", "x_opp", "s_ego", "s_opp", "d_ego", "d_opp", "wl_ego", "wr_ego", "wl_opp", "wr_opp")

#: The per-step fields of a duel's record (T entries each).
STEP_FIELDS = (
    "u_ego",
    "u_opp",
    "plan_ego",
    "plan_opp",
    "ref_xy",
    "ref_sd",
    "solve_ms_ego",
    "solve_ms_opp",
    "cpu_ms_ego",
    "cpu_ms_opp",
    "iters_ego",
    "iters_opp",
    "fallback_ego",
    "fallback_opp",
    "success_ego",
    "success_opp",
    "partial_ego",
    "partial_opp",
    "guided_failed_ego",
    "status_ego",
    "status_opp",
    "opp_choice",
)


class Duel:
    """One duel as a stepper: both cars, their MPC loops and the record so far.

    :func:`run_duel` steps it ``SimConfig.steps`` times with one controller; a rollout search steps copies of it
    (:meth:`fork`) with different controllers. Every step is the same sequence: the ego's controller gives its
    points (from the ego MPC's shifted previous plan), the ego MPC solves against the opponent's constant-speed
    prediction, the opponent's MPC solves against the ego's latest plan (1.0 s preview), both inputs drive the
    plant for one interval.

    Args:
      cars: solvers and parameters (:func:`build_cars`).
      start_s: the segment's start [m] (the ego's arc length; the opponent ``start.gap_m`` behind).
    """

    def __init__(
        self, cars: Cars, start_s: float, sim: SimConfig = SimConfig(), start: StartConfig = StartConfig()
    ):
        sim.check(cars.cfg_ego, cars.cfg_opp)
        self.cars, self.sim = cars, sim
        track = cars.track
        self.x_e, self.x_o = start_states(track, start_s, cars.vp_ego, cars.vp_opp, start)
        self.ego = planner_lib.Planner(cars.ocp_ego, track)
        self.opp = opponent_lib.Opponent(cars.ocp_opp, track, cars.opp_cfg)
        self.u_e, self.u_o = np.zeros(2), np.zeros(2)
        self.fr_e = frenet(track, self.x_e, start_s)
        self.fr_o = frenet(track, self.x_o, start_s - start.gap_m)
        self.s_e, self.s_o = 0.0, _unwrap_step(track, self.fr_o["s"], self.fr_e["s"])
        self.t = 0
        self.rec = {k: [] for k in STATE_FIELDS}
        self.steprec = {k: [] for k in STEP_FIELDS}
        self._record_state()

    @property
    def lead_m(self) -> float:
        """The ego's lead ``s_ego - s_opp`` now [m] (unwrapped progress)."""
        return self.s_e - self.s_o

    def fork(self) -> Duel:
        """An independent copy (positions, plans, warm starts, multipliers, the opponent's chains, the record)
        that shares only what never changes: the compiled solvers, the track and the parameters."""
        shared = (self.cars, self.cars.track, self.cars.ocp_ego, self.cars.ocp_opp, self.opp._passing_refs)
        memo = {id(o): o for o in shared}
        memo[id(self.opp._frenet)] = self.opp._frenet
        return copy.deepcopy(self, memo)

    def _record_state(self):
        rec = self.rec
        rec["x_ego"].append(self.x_e.copy())
        rec["x_opp"].append(self.x_o.copy())
        rec["s_ego"].append(self.s_e)
        rec["s_opp"].append(self.s_o)
        for tag, fr in (("ego", self.fr_e), ("opp", self.fr_o)):
            rec[f"d_{tag}"].append(fr["d"])
            rec[f"wl_{tag}"].append(fr["w_left"])
            rec[f"wr_{tag}"].append(fr["w_right"])

    def step(self, controller) -> None:
        """One control interval with the ego's ``controller`` (an :mod:`eval.controllers` object)."""
        cars, track, t = self.cars, self.cars.track, self.t
        N = cars.cfg_ego.horizon
        npts = cars.cfg_ego.num_refs
        x_e, fr_e, fr_o, s_e = self.x_e, self.fr_e, self.fr_o, self.s_e
        ref_cfg = getattr(controller, "ref_cfg", None)
        two_stage = bool(ref_cfg is not None and ref_cfg.two_stage)
        # --- ego: references, then its MPC against the opponent's constant-speed prediction ---
        fr_o_j = {k: jnp.asarray(v) for k, v in fr_o.items()}
        other_e = np.asarray(mpc.with_activity(_predict(track, fr_o_j, horizon=N, dt=cars.cfg_ego.dt)))
        shown = {"ref_xy": np.full((npts, 2), np.nan), "ref_sd": np.full((npts, 2), np.nan)}
        if hasattr(controller, "begin_step"):  # a policy that holds its action between decisions
            controller.begin_step(t, fr_e, fr_o)

        def points(plan):
            refs = controller.references(x_e, fr_e, fr_o, plan)
            if refs is None:
                return None
            shown["ref_xy"] = refs["ref"][:, :2]
            shown["ref_sd"] = np.stack([refs["s"] - fr_e["s"] + s_e, refs["d"]], axis=-1)
            return refs["ref"], controller.lambda_ref

        ego = self.ego
        if two_stage:
            # The benchmark first; the points are offsets from its solution (ReferenceConfig.nominal).
            sol_e = ego.step(
                x_e, self.u_e, other_e, np.zeros((npts, mpc.REF_DIM)), 0.0, guide=lambda X, s: points((X, s))
            )
        else:
            g = points(ego.warm_plan(x_e))
            ref, lambda_ref = g if g is not None else (np.zeros((npts, mpc.REF_DIM)), 0.0)
            sol_e = ego.step(x_e, self.u_e, other_e, ref, lambda_ref)
        # --- opponent: its MPC against the ego's latest plan (1.0 s preview) ---
        other_o = np.asarray(
            mpc.with_activity(
                _preview(
                    track,
                    jnp.asarray(sol_e.X),
                    horizon=cars.cfg_opp.horizon,
                    dt=cars.cfg_opp.dt,
                    preview_steps=self.opp.preview_steps,
                )
            )
        )
        sol_o, info = self.opp.step(self.x_o, self.u_o, other_o, s_e - self.s_o)
        # --- plant ---
        steprec = self.steprec
        self.u_e, self.u_o = np.array(sol_e.U[0]), np.array(sol_o.U[0])
        for tag, sol, u in (("ego", sol_e, self.u_e), ("opp", sol_o, self.u_o)):
            steprec[f"u_{tag}"].append(u)
            steprec[f"plan_{tag}"].append(np.array(sol.X[:, :2]))
            steprec[f"solve_ms_{tag}"].append(sol.solve_ms)
            steprec[f"cpu_ms_{tag}"].append(sol.cpu_ms)
            steprec[f"iters_{tag}"].append(sol.iters)
            steprec[f"fallback_{tag}"].append(sol.fallback)
            steprec[f"success_{tag}"].append(sol.success)
            steprec[f"partial_{tag}"].append(sol.partial)
            steprec[f"status_{tag}"].append(sol.status)
        steprec["guided_failed_ego"].append(sol_e.guided_failed)
        steprec["ref_xy"].append(shown["ref_xy"])
        steprec["ref_sd"].append(shown["ref_sd"])
        steprec["opp_choice"].append(info["choice"])
        self.x_e = plant_step(x_e, self.u_e, cars.vp_ego, self.sim)
        self.x_o = plant_step(self.x_o, self.u_o, cars.vp_opp, self.sim)
        fr_e_new = frenet(track, self.x_e, fr_e["s"])
        fr_o_new = frenet(track, self.x_o, fr_o["s"])
        self.s_e += _unwrap_step(track, fr_e_new["s"], fr_e["s"])
        self.s_o += _unwrap_step(track, fr_o_new["s"], fr_o["s"])
        self.fr_e, self.fr_o = fr_e_new, fr_o_new
        self.t += 1
        self._record_state()

    def record(self) -> dict:
        """The record so far, as :func:`run_duel` returns it (``T`` = the steps made)."""
        T = self.t
        out = {k: np.asarray(v) for k, v in self.rec.items()}
        for k, v in self.steprec.items():
            out[k] = list(v) if k.startswith("status") else np.asarray(v)
        out["t"] = np.arange(T + 1) * self.sim.dt
        out["init_ego"] = np.arange(T) == 0
        out["init_opp"] = np.arange(T) == 0
        return out


def run_duel(
    cars: Cars,
    controller,
    start_s: float,
    sim: SimConfig = SimConfig(),
    start: StartConfig = StartConfig(),
    progress=None,
) -> dict:
    """Simulate one duel from segment start ``start_s`` [m] (:class:`Duel`, ``sim.steps`` steps).

    Args:
      cars: solvers and parameters (:func:`build_cars`).
      controller: an :mod:`eval.controllers` object (``references``, ``lambda_ref``).
      progress: optional callable ``progress(step)`` called after every control interval.
    Returns:
      a record of NumPy arrays: ``t`` (T+1,) [s]; ``x_ego``, ``x_opp`` (T+1, 8); ``s_ego``, ``s_opp``
      (T+1,) unwrapped progress [m]; ``d_ego``, ``d_opp``, ``wl_ego``, ``wr_ego``, ``wl_opp``, ``wr_opp``
      (T+1,) [m]; ``u_ego``, ``u_opp`` (T, 2); ``plan_ego``, ``plan_opp`` (T, N+1, 2) planned XY [m];
      ``ref_xy`` (T, N_p, 2) (NaN without references); ``ref_sd`` (T, N_p, 2); ``solve_ms_*``, ``cpu_ms_*``,
      ``iters_*`` (T,), ``fallback_*``, ``success_*``, ``partial_*``, ``guided_failed_ego`` (T,) bool, ``init_*`` (T,) bool (the
      initialisation solve of step 0), ``opp_choice`` (T,) (0 follow, +-1 passing side), ``status_*`` lists.
    """
    duel = Duel(cars, start_s, sim, start)
    for t in range(sim.steps):
        duel.step(controller)
        if progress is not None:
            progress(t)
    return duel.record()


def summarize(record: dict, cars: Cars, sim: SimConfig, mcfg: metrics.MetricConfig | None = None) -> dict:
    """The Table II metrics of one run (:func:`jaxrace.metrics.duel_summary`)."""
    return metrics.duel_summary(
        s_ego=record["s_ego"],
        s_opp=record["s_opp"],
        x_ego=record["x_ego"],
        x_opp=record["x_opp"],
        d_ego=record["d_ego"],
        wl_ego=record["wl_ego"],
        wr_ego=record["wr_ego"],
        solve_ms_ego=record["solve_ms_ego"][1:],  # step 0 is the initialisation solve (before the clock)
        solve_ms_opp=record["solve_ms_opp"][1:],
        fallbacks_ego=record["fallback_ego"],
        fallbacks_opp=record["fallback_opp"],
        vp_ego=cars.vp_ego,
        vp_opp=cars.vp_opp,
        dt=sim.dt,
        window_s=sim.duration_s,
        cfg=mcfg or metrics.MetricConfig(),
    )


# --------------------------------------------------------------------------------------------------------
# Solo laps (calibration)
# --------------------------------------------------------------------------------------------------------


def drive_alone(
    track,
    vp: vehicle.VehicleParams,
    control,
    distance_m: float,
    start: StartConfig = StartConfig(),
    sim: SimConfig = SimConfig(),
    max_time_s: float = 300.0,
    progress=None,
    start_s: float = 0.0,
) -> dict:
    """One car alone on ``track`` from arc length ``start_s`` (default the start/finish line) on the centre
    line at :func:`start_speed`, in steady cornering, on the plant, until it has covered ``distance_m`` of
    arc length or ``max_time_s`` has passed.

    Args:
      control: ``control(x, u_prev, t) -> u`` (2,), the input of control step ``t``.
      progress: called as ``progress(t, s)`` after each step (``s`` the distance covered [m]).
    Returns:
      ``{"time_s"`` (the crossing of ``distance_m``, interpolated linearly between control intervals; NaN
      if not covered), ``"distance_m"`` (arc length covered when it stopped), ``"x"`` (T+1, 8) the states,
      ``"xy"`` (T+1, 2), ``"steps"``, ``"off_track_steps"``, ``"wall_s"}``.
    """
    x = steady_state(track, start_s, 0.0, start_speed(track, start_s, start), vp)
    u = np.zeros(2)
    fr = frenet(track, x, start_s)
    s, t, off, xs = 0.0, 0, 0, [x.copy()]
    crossed = float("nan")
    t0 = time.perf_counter()
    while t * sim.dt < max_time_s:
        u = np.array(control(x, u, t), np.float64)
        x = plant_step(x, u, vp, sim)
        fr_new = frenet(track, x, fr["s"])
        s_new = s + _unwrap_step(track, fr_new["s"], fr["s"])
        off += int(bool(metrics.off_track(fr_new["d"], fr_new["w_left"], fr_new["w_right"])))
        t += 1
        xs.append(x.copy())
        if progress is not None:
            progress(t, s_new)
        if s_new >= distance_m:
            crossed = (t - 1 + (distance_m - s) / max(s_new - s, 1e-9)) * sim.dt
            s = s_new
            break
        s, fr = s_new, fr_new
    xs = np.asarray(xs)
    return {
        "time_s": float(crossed),
        "distance_m": float(s),
        "x": xs,
        "xy": xs[:, :2],
        "steps": t,
        "off_track_steps": off,
        "wall_s": time.perf_counter() - t0,
    }


def solo_lap(
    cars: Cars,
    which: str,
    start: StartConfig = StartConfig(),
    sim: SimConfig = SimConfig(),
    max_time_s: float = 300.0,
    progress=None,
) -> dict:
    """One car alone around the track with its MPC (:func:`drive_alone` over one lap length).

    Returns ``{"lap_time_s", "solve_ms" (stats), "fallbacks", "partial", "off_track_steps", "mean_iters",
    "steps", "wall_s"}``; ``progress(t)`` is called after each step.
    """
    vp, ocp = (cars.vp_ego, cars.ocp_ego) if which == "ego" else (cars.vp_opp, cars.ocp_opp)
    cfg = ocp.cfg
    sim.check(cfg)
    planner = planner_lib.Planner(ocp, cars.track)
    other = np.zeros((cfg.horizon + 1, mpc.OTHER_DIM))
    ref = np.zeros((cfg.num_refs, mpc.REF_DIM))
    ms, iters, fb, partial = [], [], [0], [0]

    def control(x, u, t):
        sol = planner.step(x, u, other, ref, 0.0)
        if t > 0:  # step 0 is the initialisation solve
            ms.append(sol.solve_ms)
            iters.append(sol.iters)
        fb[0] += int(sol.fallback)
        partial[0] += int(sol.partial)
        return sol.U[0]

    out = drive_alone(
        cars.track,
        vp,
        control,
        float(cars.track.length),
        start,
        sim,
        max_time_s,
        None if progress is None else (lambda t, s: progress(t)),
    )
    return {
        "lap_time_s": out["time_s"],
        "solve_ms": metrics.solve_time_stats(ms),
        "mean_iters": float(np.mean(iters)) if iters else float("nan"),
        "fallbacks": fb[0],
        "partial": partial[0],
        "off_track_steps": out["off_track_steps"],
        "steps": out["steps"],
        "wall_s": out["wall_s"],
    }


def make_controller(name, cars: Cars, policy_path=controllers_lib.DEFAULT_POLICY, s_origin=0.0):
    """:func:`eval.controllers.make` with the ego's parameters."""
    return controllers_lib.make(name, cars.track, cars.vp_ego, cars.cfg_ego, policy_path, s_origin)


# --------------------------------------------------------------------------------------------------------
# Worker processes of ``python -m eval`` (module level so that spawned processes can import them)
# --------------------------------------------------------------------------------------------------------

WORKER_STATE: dict = {}


def solver_options(
    solve_limit_ms: float = 100.0, codegen: bool = True, timed_out_iterates: bool = True
) -> ocp_lib.SolverOptions:
    """The exact MPCs' settings of ``python -m eval`` (and of the benchmarks' closed loops): the defaults with
    each solve bounded to ``solve_limit_ms`` of CPU time (``--solve-limit-ms``); ``timed_out_iterates=False``
    makes every out-of-budget solve fall back (``--no-timed-out-iterates``, the ablation of
    :attr:`eval.ocp.SolverOptions.iterate_max_violation`)."""
    opts = ocp_lib.SolverOptions(max_wall_time_s=solve_limit_ms / 1e3, codegen=codegen)
    return opts if timed_out_iterates else dataclasses.replace(opts, iterate_max_violation=None)


def init_worker(track_name: str, solve_limit_ms: float = 100.0, timed_out_iterates: bool = True, track=None):
    """Process initialiser: float64 JAX, the track (``track`` if the caller loaded it) and its segments, both
    cars' solvers (compiled once per process). In a worker process SIGINT is ignored: the parent stops the
    pool (:func:`jaxrace.cli.run_main`)."""
    import multiprocessing
    import signal

    import jax

    if multiprocessing.parent_process() is not None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    jax.config.update("jax_enable_x64", True)
    from jaxrace import trackio

    track = track if track is not None else trackio.load(track_name)
    WORKER_STATE["cars"] = build_cars(
        track, solver_options(solve_limit_ms, timed_out_iterates=timed_out_iterates)
    )
    WORKER_STATE["segments"] = {g.id: g for g in trackio.segments_for(track_name, track)[0]}


def run_task(task: dict, progress=None) -> dict:
    """One unit of ``python -m eval``: a duel ``{"kind": "duel", "segment", "controller", "duration",
    "policy"}`` (optionally ``"start_config"``, the fields of a :class:`StartConfig`, default the nominal
    start) or a solo lap ``{"kind": "lap", "car"}``, in a process set up by :func:`init_worker`."""
    cars = WORKER_STATE["cars"]
    sim = SimConfig(duration_s=task["duration"])
    t0 = time.perf_counter()
    if task["kind"] == "lap":
        out = solo_lap(cars, task["car"], sim=sim, progress=progress)
        return {"task": task, "result": out}
    seg = WORKER_STATE["segments"][task["segment"]]
    start = StartConfig(**task["start_config"]) if task.get("start_config") else StartConfig()
    ctrl = make_controller(task["controller"], cars, task["policy"], s_origin=seg.start_s)
    rec = run_duel(cars, ctrl, seg.start_s, sim, start, progress=progress)
    summary = summarize(rec, cars, sim)
    summary["steps"] = int(len(rec["fallback_ego"]))  # control steps, the step-0 initialisation included
    summary["fallback_status"] = fallback_statuses(rec, "ego")
    summary["fallback_status_opponent"] = fallback_statuses(rec, "opp")
    # steps that applied the last iterate of an out-of-budget solve (Solution.partial; not fallbacks)
    summary["partial"] = int(np.sum(rec["partial_ego"]))
    summary["partial_opponent"] = int(np.sum(rec["partial_opp"]))
    # two-stage steps whose guided solve failed, the benchmark solution applied (Solution.guided_failed)
    summary["guided_failed"] = int(np.sum(rec["guided_failed_ego"]))
    summary["mean_iters"] = float(np.mean(rec["iters_ego"][1:]))
    summary["mean_iters_opponent"] = float(np.mean(rec["iters_opp"][1:]))
    summary["cpu_ms"] = _stats(rec["cpu_ms_ego"][1:])
    summary["cpu_ms_opponent"] = _stats(rec["cpu_ms_opp"][1:])
    summary["wall_s"] = time.perf_counter() - t0
    return {"task": task, "result": summary, "record": rec}


def fallback_statuses(record: dict, car: str) -> dict[str, int]:
    """Why a run's solves fell back: the status of every step of ``car`` (``"ego"`` or ``"opp"``) whose
    applied plan was a fallback, counted (IPOPT's ``Maximum_CpuTime_Exceeded``: the solve ran out of its time
    bound; a ``/neutral`` suffix: no plan was left and the neutral input was applied). The counts sum to
    the run's ``fallbacks``."""
    fallback = np.asarray(record[f"fallback_{car}"], bool)
    status = record[f"status_{car}"]
    if len(status) != len(fallback):
        raise ValueError(f"record has {len(status)} status_{car} entries for {len(fallback)} steps")
    return dict(collections.Counter(str(st) for st, fb in zip(status, fallback) if fb))


def _stats(v):
    return metrics.solve_time_stats(v)

"""Nonlinear dynamic single-track ("bicycle") model with Fiala brush tyres — the paper's eq. (1)–(3).

State ``x`` (8,) — the paper's eq. (1):

====  ======  ==============================================  =======
idx   symbol  meaning                                         unit
====  ======  ==============================================  =======
0     X       global x position of the centre of gravity     m
1     Y       global y position of the centre of gravity     m
2     psi     yaw angle, counter-clockwise from +X            rad
3     vx      longitudinal velocity (body frame)              m/s
4     vy      lateral velocity (body frame, + to the left)    m/s
5     r       yaw rate, counter-clockwise positive            rad/s
6     delta   front road-wheel steering angle, + to the left  rad
7     ax      longitudinal acceleration command               m/s^2
====  ======  ==============================================  =======

Input ``u`` (2,) — the paper's eq. (2): ``[delta_dot (rad/s), jx (m/s^3)]``.

Every function here is written once against :mod:`jaxrace.backend` and evaluates on JAX arrays (any batch
shape, ``jax.vmap``/``jax.grad`` friendly), NumPy arrays and CasADi symbols alike; the exact IPOPT MPC in
``eval`` is built from these very equations.

Two models share the tyre law and eq. (3):

* the **prediction model** (:func:`tire_state`, :func:`dynamics`, :func:`rk4_step`) that every MPC plans
  with, and
* the **simulator** (:func:`plant_tire_state`, :func:`plant_dynamics`, :func:`plant_step`) that moves the
  cars in ``eval`` and in the training env. It is the prediction model plus two physical limits the MPC
  keeps inside by its own constraints (``|Fx| <= fx_margin mu Fz`` per axle, ``vx >= v_min``), so the two
  coincide wherever the MPC's plan is feasible: the longitudinal force is capped by the grip, and below
  ``v_blend`` the model blends into the kinematic single-track model.

Modelling choices the paper leaves open (all documented on :class:`VehicleParams`):

* The longitudinal tyre force is commanded as ``Fx = m * ax`` (aerodynamic drag and rolling resistance are
  neglected; ``ax`` is the net acceleration the powertrain/brakes are asked for). It is split between the
  axles by *drive on the rear axle, braking in proportion to the normal load* (an ideal brake balance).
* Normal loads include quasi-static longitudinal load transfer through ``h_cg``.
* Each axle's lateral capacity is derated by its longitudinal force (friction circle, longitudinal force
  first), ``Fy_max = sqrt((mu Fz)^2 - Fx^2)``, floored at ``fy_floor mu Fz``. In the prediction model
  ``sqrt(Fx^2 + Fy^2) <= mu Fz`` therefore holds while ``|Fx| <= sqrt(1 - fy_floor^2) mu Fz``, which the
  MPC's friction constraint enforces; a command beyond that asks for more than the tyre has.
* The simulator delivers per axle only what the friction circle leaves beside that axle's lateral force,
  ``Fx_i = clip(Fx_i,cmd, +-sqrt((mu_i Fz_i)^2 - Fy_i^2))`` (:func:`plant_tire_state`), so braking and
  traction saturate at the grip and ``sqrt(Fx^2 + Fy^2) <= mu Fz`` holds for every state. The body then
  accelerates by the delivered force ``(Fx_f + Fx_r) / m``, and the load transfer follows that delivered
  force, not the command.
"""

from __future__ import annotations

import math

from flax import struct

from jaxrace import backend

STATE_DIM = 8
INPUT_DIM = 2
STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "r", "delta", "ax")
INPUT_NAMES = ("delta_dot", "jx")
GRAVITY = 9.81  # [m/s^2]

# Largest RK4 step [s] for the prediction model :func:`dynamics`: its stiffest mode is the lateral one at
# vx <= v_low, eigenvalue about -281 1/s with Table I's cornering stiffnesses and inertia (-55 at 5 m/s, -24
# at 10 m/s), and classical RK4 is stable for h |lambda| < 2.785; 0.005 s keeps h |lambda| <= 1.4.
RK4_MAX_STEP = 0.005
# Largest RK4 step [s] for the simulator :func:`plant_dynamics`: the kinematic blend replaces the stiff
# lateral modes below v_blend, so the stiffest mode left is about -102 1/s (near 2.4 m/s, inside the blend;
# -93 at v_blend = 3 m/s): h |lambda| <= 1.02 at 0.01 s, the step of eval's and the training env's simulator.
PLANT_MAX_STEP = 0.01
# Fixed-point passes that make the simulator's load transfer follow the delivered longitudinal force, from
# the command as the first guess. The map delivered force -> loads -> delivered force contracts by at most
# about max(mu) h_cg / L (0.23 for Table I's cars) and by |mu_r - mu_f| h_cg / L (0.009 for the ego) where
# both axles saturate in braking, the one case Table I's commands reach: three passes leave the loads
# within 1e-4 of the first correction there and within 5 % of it anywhere.
LOAD_TRANSFER_PASSES = 3


@struct.dataclass
class VehicleParams:
    """Physical parameters of one car (a pytree: every field is a leaf that may be batched or traced).

    Attributes:
      lf: distance from the centre of gravity to the front axle [m] (Table I: 1.38).
      lr: distance from the centre of gravity to the rear axle [m] (Table I: 1.49).
      m: mass [kg] (Table I: 1970).
      iz: yaw moment of inertia [kg m^2] (Table I: 4760).
      c_alpha_f: front axle cornering stiffness [N/rad] (Table I: 2.22e5).
      c_alpha_r: rear axle cornering stiffness [N/rad] (Table I: 2.84e5).
      mu_f: front tyre-road friction coefficient [-] (Table I ego: 1.03, opponent: 1.27).
      mu_r: rear tyre-road friction coefficient [-] (Table I ego: 1.08, opponent: 1.34).
      v_max: maximum speed [m/s] (Table I: 35).
      steer_rate_max: steering-rate bound |delta_dot| [rad/s] (Table I: 0.15).
      jerk_max: longitudinal jerk bound |jx| [m/s^3] (Table I: 30).
      steer_max: road-wheel steering bound |delta| [rad]. Not in Table I; 0.35 rad (20 deg) covers the
        tightest hairpin of any track here with margin (an LC500's rack gives about 35 deg at lock).
      ax_max: drive acceleration bound [m/s^2]. Not in Table I; 4.0: the rear-axle traction limit of the ego
        (mu_r Fz_r / m is about 5 m/s^2) less a margin, and below the 351 kW power limit up to 44 m/s.
      ax_min: braking acceleration bound [m/s^2]. Not in Table I; -12.0: above any tyre's limit here, so
        braking is limited by the friction circle, not by this bound.
      h_cg: centre-of-gravity height for longitudinal load transfer [m]. Not in Table I; 0.50 m for an
        LC500-class coupe. Set 0 for static axle loads.
      length: body length for collision geometry [m] (LC500: 4.77).
      width: body width for collision geometry and track limits [m] (LC500: 1.92).
      v_low: low-speed guard for slip angles [m/s]: vx below it is replaced by it in atan2, so the model
        stays finite (and differentiable) at standstill. The simulator is purely kinematic below it.
      v_blend: speed [m/s] above which the simulator is purely dynamic; between ``v_low`` and ``v_blend``
        it blends the dynamic model into the kinematic single-track model (:func:`plant_dynamics`).
        3.0: the MPC's lowest planned speed (``MPCConfig.v_min``), so the blend lies below every speed the
        prediction model is used at.
      tau_kin: time constant [s] with which the simulator's kinematic model pulls ``vy`` and ``r`` to their
        no-slip values. 0.02: the tyres' own lateral modes have time constants of 4-15 ms between 1 and
        3 m/s, but a pull that fast would need a finer simulator step (RK4 needs ``h < 2.785 tau_kin``).
      fy_floor: fraction of mu Fz kept as lateral capacity when Fx alone saturates an axle [-]; keeps the
        derated Fiala curve finite and smooth.
    """

    lf: float = 1.38
    lr: float = 1.49
    m: float = 1970.0
    iz: float = 4760.0
    c_alpha_f: float = 2.22e5
    c_alpha_r: float = 2.84e5
    mu_f: float = 1.03
    mu_r: float = 1.08
    v_max: float = 35.0
    steer_rate_max: float = 0.15
    jerk_max: float = 30.0
    steer_max: float = 0.35
    ax_max: float = 4.0
    ax_min: float = -12.0
    h_cg: float = 0.50
    length: float = 4.77
    width: float = 1.92
    v_low: float = 1.0
    v_blend: float = 3.0
    tau_kin: float = 0.02
    fy_floor: float = 0.05

    @property
    def wheelbase(self):
        """``lf + lr`` [m]."""
        return self.lf + self.lr


def ego_params(**overrides) -> VehicleParams:
    """The defending car of Table I (mu_f 1.03, mu_r 1.08)."""
    return VehicleParams(**{"mu_f": 1.03, "mu_r": 1.08, **overrides})


def opponent_params(**overrides) -> VehicleParams:
    """The faster attacking car of Table I (mu_f 1.27, mu_r 1.34: 23 % more grip than the ego)."""
    return VehicleParams(**{"mu_f": 1.27, "mu_r": 1.34, **overrides})


@struct.dataclass
class TireState:
    """Per-axle tyre quantities of one state; every field has the batch shape of the state.

    Attributes:
      alpha_f, alpha_r: slip angles [rad].
      fx_f, fx_r: longitudinal forces [N].
      fy_f, fy_r: lateral forces [N] (+ to the left in the wheel frame).
      fz_f, fz_r: normal loads [N].
      fy_max_f, fy_max_r: derated lateral capacity sqrt((mu Fz)^2 - Fx^2) [N].
      alpha_sl_f, alpha_sl_r: sliding (saturation) slip angles atan(3 Fy_max / C_alpha) [rad].
    """

    alpha_f: object
    alpha_r: object
    fx_f: object
    fx_r: object
    fy_f: object
    fy_r: object
    fz_f: object
    fz_r: object
    fy_max_f: object
    fy_max_r: object
    alpha_sl_f: object
    alpha_sl_r: object


def fiala_lateral_force(alpha, c_alpha, fy_max, xp=None):
    """Fiala brush-tyre lateral force of one axle [N].

    ``Fy = -C tan(a) + C^2/(3 Fm) |tan a| tan a - C^3/(27 Fm^2) tan^3 a`` for ``|tan a| < 3 Fm / C``,
    and ``-Fm sign(a)`` beyond (full sliding). The curve has slope ``-C`` at ``a = 0`` and meets the
    saturation value with zero slope (C^1), so it is safe for gradient-based solvers.

    Args:
      alpha: slip angle [rad], any shape; must lie in (-pi/2, pi/2).
      c_alpha: cornering stiffness [N/rad].
      fy_max: available lateral force [N], > 0.
    """
    xp = xp or backend.of(alpha, fy_max)
    t = xp.tan(alpha)
    t_sl = 3.0 * fy_max / c_alpha
    cubic = (
        -c_alpha * t
        + c_alpha**2 / (3.0 * fy_max) * xp.abs(t) * t
        - c_alpha**3 / (27.0 * fy_max**2) * t * t * t
    )
    return xp.where(xp.lt(xp.abs(t), t_sl), cubic, -fy_max * xp.sign(t))


def sliding_angle(c_alpha, fy_max, xp=None):
    """Slip angle at which the Fiala tyre saturates, ``atan(3 Fy_max / C_alpha)`` [rad]."""
    xp = xp or backend.of(fy_max)
    return xp.atan(3.0 * fy_max / c_alpha)


def axle_loads(a_long, p: VehicleParams, xp=None):
    """Normal loads ``(Fz_f, Fz_r)`` [N] at longitudinal acceleration ``a_long`` [m/s^2] (any shape):
    quasi-static load transfer ``Fz_f = m (g lr - a h_cg) / L``, ``Fz_r = m (g lf + a h_cg) / L``, each
    floored at 5 % of its static load."""
    xp = xp or backend.of(a_long)
    L = p.lf + p.lr
    fz_f = xp.fmax(p.m * (GRAVITY * p.lr - a_long * p.h_cg) / L, 0.05 * p.m * GRAVITY * p.lr / L)
    fz_r = xp.fmax(p.m * (GRAVITY * p.lf + a_long * p.h_cg) / L, 0.05 * p.m * GRAVITY * p.lf / L)
    return fz_f, fz_r


def slip_angles(x, p: VehicleParams, xp=None):
    """Front and rear slip angles ``(alpha_f, alpha_r)`` [rad] of state ``x`` (..., 8) or CasADi (8, 1):
    ``alpha_f = atan2(vy + lf r, vx) - delta``, ``alpha_r = atan2(vy - lr r, vx)``, with ``vx`` floored at
    ``v_low``."""
    xp = xp or backend.of(x)
    _, _, _, vx, vy, r, delta, _ = backend.unstack(x, STATE_DIM, xp)
    # Clipped inside (-pi/2, pi/2) so tan() keeps the sign of the slip even for absurd states (reversing,
    # spinning) instead of wrapping.
    vx_g = xp.fmax(vx, p.v_low)
    lim = 0.5 * math.pi - 1e-3
    alpha_f = xp.fmin(xp.fmax(xp.atan2(vy + p.lf * r, vx_g) - delta, -lim), lim)
    alpha_r = xp.fmin(xp.fmax(xp.atan2(vy - p.lr * r, vx_g), -lim), lim)
    return alpha_f, alpha_r


def _axle_forces(alpha_f, alpha_r, ax, a_load, p: VehicleParams, xp, grip_limited: bool) -> TireState:
    """Tyre forces at the commanded acceleration ``ax`` with the normal loads of ``a_load`` (both m/s^2):
    the prediction model's (``grip_limited=False``) or the simulator's (``True``: each axle's Fx clipped to
    what the friction circle leaves beside its lateral force)."""
    fz_f, fz_r = axle_loads(a_load, p, xp)
    # Commanded longitudinal force: drive on the rear axle, braking split by normal load.
    fx = p.m * ax
    brake_share_f = fz_f / (fz_f + fz_r)
    fx_f = xp.where(xp.ge(ax, 0.0), 0.0 * ax, fx * brake_share_f)
    fx_r = xp.where(xp.ge(ax, 0.0), fx, fx * (1.0 - brake_share_f))
    # Friction circle: lateral capacity left over by Fx.
    cap_f = p.mu_f * fz_f
    cap_r = p.mu_r * fz_r
    fy_max_f = xp.sqrt(xp.fmax(cap_f**2 - fx_f**2, (p.fy_floor * cap_f) ** 2))
    fy_max_r = xp.sqrt(xp.fmax(cap_r**2 - fx_r**2, (p.fy_floor * cap_r) ** 2))
    fy_f = fiala_lateral_force(alpha_f, p.c_alpha_f, fy_max_f, xp)
    fy_r = fiala_lateral_force(alpha_r, p.c_alpha_r, fy_max_r, xp)
    if grip_limited:
        # |Fy| <= sqrt(cap^2 - Fx_cmd^2) unless the floor holds Fy_max up, so the clip binds only for a
        # command beyond sqrt(1 - fy_floor^2) cap; the limit is floored like Fy_max (a limit below it never
        # binds) so that its square root stays differentiable where Fy reaches the whole circle.
        fx_lim_f = xp.sqrt(xp.fmax(cap_f**2 - fy_f**2, (p.fy_floor * cap_f) ** 2))
        fx_lim_r = xp.sqrt(xp.fmax(cap_r**2 - fy_r**2, (p.fy_floor * cap_r) ** 2))
        fx_f = xp.fmin(xp.fmax(fx_f, -fx_lim_f), fx_lim_f)
        fx_r = xp.fmin(xp.fmax(fx_r, -fx_lim_r), fx_lim_r)
    return TireState(
        alpha_f=alpha_f,
        alpha_r=alpha_r,
        fx_f=fx_f,
        fx_r=fx_r,
        fy_f=fy_f,
        fy_r=fy_r,
        fz_f=fz_f,
        fz_r=fz_r,
        fy_max_f=fy_max_f,
        fy_max_r=fy_max_r,
        alpha_sl_f=sliding_angle(p.c_alpha_f, fy_max_f, xp),
        alpha_sl_r=sliding_angle(p.c_alpha_r, fy_max_r, xp),
    )


def tire_state(x, p: VehicleParams, xp=None) -> TireState:
    """The prediction model's slip angles, normal loads and tyre forces of state ``x`` (shape (..., 8) or
    CasADi (8, 1)): ``Fx_f + Fx_r = m ax`` whatever the grip, loads transferred by ``ax``."""
    xp = xp or backend.of(x)
    alpha_f, alpha_r = slip_angles(x, p, xp)
    ax = backend.unstack(x, STATE_DIM, xp)[7]
    return _axle_forces(alpha_f, alpha_r, ax, ax, p, xp, grip_limited=False)


def plant_tire_state(x, p: VehicleParams, xp=None) -> TireState:
    """The simulator's tyre forces of state ``x`` (shape (..., 8) or CasADi (8, 1)): :func:`tire_state` with
    each axle's longitudinal force limited by the friction circle beside its lateral force,

        ``Fx_i = clip(Fx_i,cmd, -sqrt((mu_i Fz_i)^2 - Fy_i^2), +sqrt((mu_i Fz_i)^2 - Fy_i^2))``,

    so ``sqrt(Fx_i^2 + Fy_i^2) <= mu_i Fz_i`` for every state. The commanded force ``m ax`` is split as in
    the prediction model (drive on the rear axle, braking in proportion to the normal load) and each axle
    delivers what its circle allows: an axle whose share exceeds its grip saturates, the other keeps its
    share. The normal loads follow the delivered acceleration ``a = (Fx_f + Fx_r) / m``, found by
    :data:`LOAD_TRANSFER_PASSES` fixed-point passes from ``a = ax``; the returned forces are the last pass's,
    consistent with the loads they were limited by. Equal to :func:`tire_state` (to round-off) wherever the
    command lies inside the prediction model's circle, ``|Fx_i,cmd| <= sqrt(1 - fy_floor^2) mu_i Fz_i``.
    ``fy_max`` and ``alpha_sl`` are the lateral capacity the commanded force leaves, as in :func:`tire_state`.
    """
    xp = xp or backend.of(x)
    alpha_f, alpha_r = slip_angles(x, p, xp)
    ax = backend.unstack(x, STATE_DIM, xp)[7]
    a_load = ax
    for _ in range(LOAD_TRANSFER_PASSES):
        t = _axle_forces(alpha_f, alpha_r, ax, a_load, p, xp, grip_limited=True)
        a_load = (t.fx_f + t.fx_r) / p.m
    return t


def _single_track_rates(x, u, t: TireState, a_long, p: VehicleParams, xp) -> list:
    """The eight rows of eq. (3) for tyre forces ``t`` and longitudinal tyre acceleration ``a_long``."""
    _, _, psi, vx, vy, r, delta, _ = backend.unstack(x, STATE_DIM, xp)
    delta_dot, jx = backend.unstack(u, INPUT_DIM, xp)
    cos_d, sin_d = xp.cos(delta), xp.sin(delta)
    return [
        vx * xp.cos(psi) - vy * xp.sin(psi),
        vx * xp.sin(psi) + vy * xp.cos(psi),
        r,
        a_long - t.fy_f * sin_d / p.m + vy * r,
        (t.fy_f * cos_d + t.fy_r) / p.m - vx * r,
        (p.lf * t.fy_f * cos_d - p.lr * t.fy_r) / p.iz,
        delta_dot,
        jx,
    ]


def dynamics(x, u, p: VehicleParams, xp=None):
    """Continuous-time state derivative ``x_dot = f(x, u)`` of the prediction model — the paper's eq. (3).

    The paper prints ``v_x' = a_x - (F_yf sin(delta) + F_yr)/m + v_y r``; the ``F_yr`` there is a typo (the
    rear force is aligned with the body's y axis and has no x component). We use the standard single-track
    form ``v_x' = a_x - F_yf sin(delta)/m + v_y r``.

    Args:
      x: state, shape (..., 8) or a CasADi (8, 1) column [see module docstring for units].
      u: input ``[delta_dot, jx]``, shape (..., 2) or (2, 1).
      p: vehicle parameters.
    Returns:
      ``x_dot`` with the shape of ``x``.
    """
    xp = xp or backend.of(x, u)
    ax = backend.unstack(x, STATE_DIM, xp)[7]
    return backend.stack(_single_track_rates(x, u, tire_state(x, p, xp), ax, p, xp), xp)


def kinematic_blend_weight(vx, p: VehicleParams, xp=None):
    """Weight ``w`` [-] of the dynamic model in :func:`plant_dynamics`: 0 for ``vx <= v_low``, 1 for
    ``vx >= v_blend``, the smoothstep ``s^2 (3 - 2 s)`` of ``s = (vx - v_low) / (v_blend - v_low)`` between
    (C^1 in ``vx``)."""
    xp = xp or backend.of(vx)
    s = xp.fmin(xp.fmax((vx - p.v_low) / (p.v_blend - p.v_low), 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def plant_dynamics(x, u, p: VehicleParams, xp=None):
    """Continuous-time state derivative of the simulator: eq. (3) on the forces of :func:`plant_tire_state`,
    blended at low speed into the kinematic single-track model.

    ``x_dot = w f_dyn + (1 - w) f_kin`` with ``w`` = :func:`kinematic_blend_weight` (0 below ``v_low``, 1
    above ``v_blend``) and ``a = (Fx_f + Fx_r) / m`` the delivered longitudinal acceleration:

    * ``f_dyn``: eq. (3) with ``v_x' = a - F_yf sin(delta) / m + v_y r``;
    * ``f_kin``: the same position, heading, steering and command rows, ``v_x' = a``, and ``vy``, ``r``
      held to the no-slip relations ``vy_kin = lr vx tan(delta) / L``, ``r_kin = vx tan(delta) / L``:
      their time derivatives plus a first-order pull towards them,
      ``v_y' = lr q / L + (vy_kin - vy) / tau_kin``, ``r' = q / L + (r_kin - r) / tau_kin`` with
      ``q = a tan(delta) + vx delta_dot / cos(delta)^2``.

    At low speed the slip angles, and with them the dynamic lateral forces, are meaningless (a parked car
    with its wheels turned has ``alpha_f = -delta``) and the lateral modes stiff; the kinematic model has
    neither: a car at rest (``vx = 0``) with no drive stays at rest whatever its steering, and any lateral
    or yaw velocity it carries dies out in ``tau_kin``. Both parts are continuous, so is ``w``, so the blend
    is continuous in the state; above ``v_blend`` it is exactly ``f_dyn``, and there, wherever the grip
    limit does not bind, equal to :func:`dynamics` (to round-off).

    Args:
      x: state, shape (..., 8) or a CasADi (8, 1) column.
      u: input ``[delta_dot, jx]``, shape (..., 2) or (2, 1).
      p: vehicle parameters.
    Returns:
      ``x_dot`` with the shape of ``x``.
    """
    xp = xp or backend.of(x, u)
    _, _, _, vx, vy, r, delta, _ = backend.unstack(x, STATE_DIM, xp)
    delta_dot = backend.unstack(u, INPUT_DIM, xp)[0]
    t = plant_tire_state(x, p, xp)
    a = (t.fx_f + t.fx_r) / p.m
    dyn = _single_track_rates(x, u, t, a, p, xp)
    L = p.lf + p.lr
    cos_d, tan_d = xp.cos(delta), xp.tan(delta)
    q = a * tan_d + vx * delta_dot / (cos_d * cos_d)
    r_kin = vx * tan_d / L
    kin = dyn[:3] + [a, p.lr * q / L + (p.lr * r_kin - vy) / p.tau_kin, q / L + (r_kin - r) / p.tau_kin]
    kin = kin + dyn[6:]
    w = kinematic_blend_weight(vx, p, xp)
    return backend.stack([w * d + (1.0 - w) * k for d, k in zip(dyn, kin)], xp)


def stable_substeps(dt: float, max_step: float = RK4_MAX_STEP) -> int:
    """Fewest RK4 sub-steps of ``dt`` [s] (a Python float) no longer than ``max_step`` [s]."""
    return max(1, math.ceil(dt / max_step - 1e-9))


def _rk4(f, x, u, h: float, substeps: int, xp, unroll: bool = True):
    """``substeps`` classical RK4 steps of ``h`` on ``x_dot = f(x, u)``: a Python loop (it unrolls), or under
    JAX with ``unroll=False`` a ``lax.fori_loop``."""

    def one(xk):
        k1 = f(xk, u)
        k2 = f(xk + 0.5 * h * k1, u)
        k3 = f(xk + 0.5 * h * k2, u)
        k4 = f(xk + h * k3, u)
        return xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    if xp is backend.JAX and not unroll:
        import jax

        return jax.lax.fori_loop(0, substeps, lambda _, xk: one(xk), x)
    for _ in range(substeps):
        x = one(x)
    return x


def rk4_step(x, u, p: VehicleParams, dt: float, substeps: int | None = None, xp=None):
    """Advance ``x`` by ``dt`` seconds of the prediction model :func:`dynamics` under a zero-order-hold input
    with ``substeps`` classical RK4 steps (the MPCs' discretisation).

    RK4 is stable for a step ``h = dt / substeps`` with ``h |lambda| < 2.785`` on the model's stiffest mode,
    the lateral one, which stiffens as the speed falls (``lambda`` about -24 1/s at 10 m/s, -55 at 5 m/s,
    -281 at or below ``v_low``): one step of 0.1 s is unstable below about 10 m/s. The default, ``None``,
    takes :func:`stable_substeps` (steps of at most :data:`RK4_MAX_STEP`: 20 at 0.1 s, stable at every
    speed), run as a ``lax.fori_loop`` under JAX; an MPC passes its own (``MPCConfig.substeps``), which
    unroll. To simulate a car, use :func:`plant_step`.

    Args:
      x: state (..., 8) or CasADi (8, 1).
      u: input (..., 2) or CasADi (2, 1), held constant over ``dt``.
      dt: step [s] (a Python float when ``substeps`` is None).
      substeps: number of RK4 sub-steps of ``dt / substeps`` each (a Python int: it unrolls), or None.
    """
    xp = xp or backend.of(x, u)
    n = stable_substeps(dt) if substeps is None else substeps
    return _rk4(lambda xs, us: dynamics(xs, us, p, xp), x, u, dt / n, n, xp, unroll=substeps is not None)


def saturate(x, p: VehicleParams, xp=None):
    """The simulator's physical limits on a state (..., 8): the steering angle inside ``|delta| <= steer_max``
    and the acceleration command inside ``[ax_min, ax_max]`` (the actuators saturate), and no reversing: a
    car that brakes to a stop (``vx < 0`` after a step) stands still (``vx = vy = r = 0``, a braking command
    released to 0). The MPCs keep inside these limits themselves (``v >= v_min``); the limits matter only
    when an exhausted fallback plan or the neutral input drives the car, which the model alone would let
    brake into reverse. (The grip limit on the tyre forces is part of :func:`plant_dynamics`.)"""
    xp = xp or backend.of(x)
    px, py, psi, vx, vy, r, delta, ax = backend.unstack(x, STATE_DIM, xp)
    stopped = vx < 0.0
    zero = 0.0 * vx
    delta = xp.fmin(xp.fmax(delta, -p.steer_max), p.steer_max)
    ax = xp.fmin(xp.fmax(ax, p.ax_min), p.ax_max)
    return backend.stack(
        [
            px,
            py,
            psi,
            xp.fmax(vx, 0.0),
            xp.where(stopped, zero, vy),
            xp.where(stopped, zero, r),
            delta,
            xp.where(stopped, xp.fmax(ax, 0.0), ax),
        ],
        xp,
    )


def plant_step(x, u, p: VehicleParams, dt: float, substeps: int | None = None, xp=None):
    """The simulator of both ``eval`` and the training env: ``u`` (2,) clipped to the input bounds (Table I)
    and held for ``dt``, ``substeps`` RK4 steps of ``dt / substeps`` on :func:`plant_dynamics` (grip-limited
    tyre forces, kinematic below ``v_blend``), each followed by :func:`saturate`. Returns
    ``(x_next, u_applied)``. A Python loop (NumPy) or a ``lax.fori_loop`` (JAX, not unrolled).

    ``substeps`` defaults to :func:`stable_substeps` with :data:`PLANT_MAX_STEP` (10 per 0.1 s); with the
    kinematic blend RK4 is stable at that step at every speed."""
    xp = xp or backend.of(x, u)
    substeps = stable_substeps(dt, PLANT_MAX_STEP) if substeps is None else substeps
    lo = [-p.steer_rate_max, -p.jerk_max]
    hi = [p.steer_rate_max, p.jerk_max]
    u = backend.stack([xp.fmin(xp.fmax(u[..., i], lo[i]), hi[i]) for i in range(INPUT_DIM)], xp)
    h = dt / substeps

    def one(xk):
        return saturate(_rk4(lambda xs, us: plant_dynamics(xs, us, p, xp), xk, u, h, 1, xp), p, xp)

    if xp is backend.JAX:
        import jax

        return jax.lax.fori_loop(0, substeps, lambda _, xk: one(xk), x), u
    for _ in range(substeps):
        x = one(x)
    return x, u


def friction_utilization(x, p: VehicleParams, xp=None, *, plant: bool = False):
    """Per-axle friction utilisation ``sqrt(Fx^2 + Fy^2) / (mu Fz)`` [-], returned as ``(front, rear)``.

    1.0 means the axle uses all the grip it has. With ``plant=True`` the simulator's forces
    (:func:`plant_tire_state`): never above 1. Otherwise the prediction model's (:func:`tire_state`): at
    most 1 while ``|Fx| <= sqrt(1 - fy_floor^2) mu Fz`` (the MPC's friction constraint keeps it there), and
    above 1 for a command beyond the grip, which the prediction model applies in full.
    """
    xp = xp or backend.of(x)
    t = plant_tire_state(x, p, xp) if plant else tire_state(x, p, xp)
    util_f = xp.sqrt(t.fx_f**2 + t.fy_f**2) / (p.mu_f * t.fz_f)
    util_r = xp.sqrt(t.fx_r**2 + t.fy_r**2) / (p.mu_r * t.fz_r)
    return util_f, util_r

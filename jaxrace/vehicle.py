"""Nonlinear dynamic single-track ("bicycle") model with Fiala brush tyres — seed eq. (1)–(3).

State ``x`` (8,) — seed eq. (1):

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

Input ``u`` (2,) — seed eq. (2): ``[delta_dot (rad/s), jx (m/s^3)]``.

Every function here is written once against :mod:`jaxrace.backend` and evaluates on JAX arrays (any batch
shape, ``jax.vmap``/``jax.grad`` friendly), NumPy arrays and CasADi symbols alike; the exact IPOPT MPC in
``eval`` is built from these very equations.

Modelling choices the seed leaves open (all documented on :class:`VehicleParams`):

* The longitudinal tyre force is ``Fx = m * ax`` (aerodynamic drag and rolling resistance are neglected;
  ``ax`` is the net acceleration the powertrain/brakes deliver). It is split between the axles by
  *drive on the rear axle, braking in proportion to the normal load* (an ideal brake balance).
* Normal loads include quasi-static longitudinal load transfer through ``h_cg``.
* Each axle's lateral capacity is derated by its longitudinal force (friction circle),
  ``Fy_max = sqrt((mu Fz)^2 - Fx^2)``, so ``sqrt(Fx^2 + Fy^2) <= mu Fz`` holds by construction.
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
        stays finite (and differentiable) at standstill.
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


def tire_state(x, p: VehicleParams, xp=None) -> TireState:
    """Slip angles, normal loads and the four tyre forces of state ``x`` (shape (..., 8) or CasADi (8, 1))."""
    xp = xp or backend.of(x)
    _, _, _, vx, vy, r, delta, ax = backend.unstack(x, STATE_DIM, xp)
    L = p.lf + p.lr
    # Slip angles with a low-speed guard; clipped inside (-pi/2, pi/2) so tan() keeps the sign of the slip
    # even for absurd states (reversing, spinning) instead of wrapping.
    vx_g = xp.fmax(vx, p.v_low)
    lim = 0.5 * math.pi - 1e-3
    alpha_f = xp.fmin(xp.fmax(xp.atan2(vy + p.lf * r, vx_g) - delta, -lim), lim)
    alpha_r = xp.fmin(xp.fmax(xp.atan2(vy - p.lr * r, vx_g), -lim), lim)
    # Normal loads with quasi-static longitudinal load transfer (floored at 5 % of the static load).
    fz_f = xp.fmax(p.m * (GRAVITY * p.lr - ax * p.h_cg) / L, 0.05 * p.m * GRAVITY * p.lr / L)
    fz_r = xp.fmax(p.m * (GRAVITY * p.lf + ax * p.h_cg) / L, 0.05 * p.m * GRAVITY * p.lf / L)
    # Longitudinal force: drive on the rear axle, braking split by normal load.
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


def dynamics(x, u, p: VehicleParams, xp=None):
    """Continuous-time state derivative ``x_dot = f(x, u)`` — seed eq. (3).

    The seed prints ``v_x' = a_x - (F_yf sin(delta) + F_yr)/m + v_y r``; the ``F_yr`` there is a typo (the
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
    _, _, psi, vx, vy, r, delta, ax = backend.unstack(x, STATE_DIM, xp)
    delta_dot, jx = backend.unstack(u, INPUT_DIM, xp)
    t = tire_state(x, p, xp)
    cos_d, sin_d = xp.cos(delta), xp.sin(delta)
    return backend.stack(
        [
            vx * xp.cos(psi) - vy * xp.sin(psi),
            vx * xp.sin(psi) + vy * xp.cos(psi),
            r,
            ax - t.fy_f * sin_d / p.m + vy * r,
            (t.fy_f * cos_d + t.fy_r) / p.m - vx * r,
            (p.lf * t.fy_f * cos_d - p.lr * t.fy_r) / p.iz,
            delta_dot,
            jx,
        ],
        xp,
    )


def rk4_step(x, u, p: VehicleParams, dt: float, substeps: int = 1, xp=None):
    """Advance ``x`` by ``dt`` seconds under a zero-order-hold input with ``substeps`` classical RK4 steps.

    Args:
      x: state (..., 8) or CasADi (8, 1).
      u: input (..., 2) or CasADi (2, 1), held constant over ``dt``.
      dt: step [s].
      substeps: number of RK4 sub-steps of ``dt / substeps`` each (a Python int: it unrolls).
    """
    xp = xp or backend.of(x, u)
    h = dt / substeps
    for _ in range(substeps):
        k1 = dynamics(x, u, p, xp)
        k2 = dynamics(x + 0.5 * h * k1, u, p, xp)
        k3 = dynamics(x + 0.5 * h * k2, u, p, xp)
        k4 = dynamics(x + h * k3, u, p, xp)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def saturate(x, p: VehicleParams, xp=None):
    """The simulator's physical limits on a state (..., 8): the steering angle inside ``|delta| <= steer_max``
    and the acceleration command inside ``[ax_min, ax_max]`` (the actuators saturate), and no reversing: a
    car that brakes to a stop (``vx < 0`` after a step) stands still (``vx = vy = r = 0``, a braking command
    released to 0). The MPCs keep inside these limits themselves (``v >= v_min``); the limits matter only
    when an exhausted fallback plan or the neutral input drives the car, which the model alone would let
    brake into reverse."""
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


def plant_step(x, u, p: VehicleParams, dt: float, substeps: int, xp=None):
    """The simulator of both ``eval`` and the training env: ``u`` (2,) clipped to the input bounds (Table I)
    and held for ``dt``, ``substeps`` RK4 steps of ``dt / substeps``, each followed by :func:`saturate`.
    Returns ``(x_next, u_applied)``. A Python loop (NumPy) or a ``lax.fori_loop`` (JAX, not unrolled)."""
    xp = xp or backend.of(x, u)
    lo = [-p.steer_rate_max, -p.jerk_max]
    hi = [p.steer_rate_max, p.jerk_max]
    u = backend.stack([xp.fmin(xp.fmax(u[..., i], lo[i]), hi[i]) for i in range(INPUT_DIM)], xp)
    h = dt / substeps

    def one(xk):
        return saturate(rk4_step(xk, u, p, h, 1, xp), p, xp)

    if xp is backend.JAX:
        import jax

        return jax.lax.fori_loop(0, substeps, lambda _, xk: one(xk), x), u
    for _ in range(substeps):
        x = one(x)
    return x, u


def friction_utilization(x, p: VehicleParams, xp=None):
    """Per-axle friction utilisation ``sqrt(Fx^2 + Fy^2) / (mu Fz)`` [-], returned as ``(front, rear)``.

    1.0 means the axle uses all the grip it has; by construction of the derated Fiala law it never exceeds 1
    (up to the ``fy_floor`` regularisation when Fx alone saturates the axle).
    """
    xp = xp or backend.of(x)
    t = tire_state(x, p, xp)
    util_f = xp.sqrt(t.fx_f**2 + t.fy_f**2) / (p.mu_f * t.fz_f)
    util_r = xp.sqrt(t.fx_r**2 + t.fy_r**2) / (p.mu_r * t.fz_r)
    return util_f, util_r

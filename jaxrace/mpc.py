"""The Spatial Envelope MPC problem — one definition for the exact CasADi/IPOPT solver (``eval``) and the
fixed-iteration JAX solver (training) — the paper's eq. (15)–(16).

The optimal control problem over ``N`` intervals of ``dt`` seconds, states ``x_0..x_N`` and inputs
``u_0..u_{N-1}``::

    min  J_prog + J_safe + J_avoid + J_input + J_smooth + lambda_ref J_ref + J_term
    s.t. x_0 = x_init,  x_{k+1} = RK4(x_k, u_k)                         (single-track + Fiala, eq. (3))
         |alpha_j(x_k)| <= alpha_sl,j(x_k),  |Fx_j(x_k)| <= mu_j Fz_j(x_k)   j in {f, r}   (friction, eq. (16))
         -(w_right,k - b) <= d(x_k) <= w_left,k - b                          (track boundary, g(x_k) <= 0)
         v_min <= vx_k <= v_max, |delta_k| <= delta_max, ax_min <= ax_k <= ax_max          (state bounds)
         |delta_dot_k| <= 0.15 rad/s, |jx_k| <= 30 m/s^3                                    (input bounds)

**Friction.** With the derated Fiala law ``Fy <= sqrt((mu Fz)^2 - Fx^2)`` the combined force lies inside the
friction circle by construction, so eq. (16)'s circle is *equivalent* to keeping ``|Fx| <= mu Fz`` — but the
literal constraint ``(Fx/mu Fz)^2 + (Fy/mu Fz)^2 <= 1`` is degenerate wherever a tyre saturates (its gradient
in the slip angle vanishes), which made IPOPT hit its iteration limit in a prototype. We impose the
well-posed equivalent: the slip angle stays on the rising part of the curve (``|alpha| <= alpha_sl``) and Fx
inside the circle. At ``|alpha| = alpha_sl`` the tyre delivers exactly its full (derated) capacity.

**Track boundary.** Eq. (16)'s ``g(x_k) <= 0`` "enforce[s] the physical and track-boundary constraints": the
body stays on the track, ``|d| <= w - b`` with ``b = width/2 + edge_clearance``, a hard constraint at every
node (the exact solver softens it, like friction, only on the first nodes, which the current state fixes).
The soft tube ``J_safe`` below shapes the line inside it. Without the hard edge, Table I's weights let the
avoidance term (w_avoid = 1500) buy a dive off the track at the tube's price (w_tube = 10 per m^2): the
benchmark's centre left Thunderhill for 14–55 steps in four of nine segments.

**Track envelope without a reference path.** Each node ``k`` carries a local track frame computed outside the
NLP from the warm start (``s_bar_k`` = projection of the previous plan onto the centre line): centre point
``C_k``, heading ``psi_k``, curvature ``kappa_k`` and half-widths. Node positions are mapped to Frenet
coordinates by the osculating-circle approximation of :func:`local_frenet` (second order in the along-track
offset), smooth and cheap on every backend. ``J_prog = -w_progress (s_N - s_0)`` rewards arc-length progress;
``J_safe`` is the soft tube ``w_tube * max(0, |d| - d_lim)^2`` with ``d_lim`` the half-width less the body's
half width and a margin; ``J_avoid`` is ``w_avoid * max(0, 1 - e)^2`` with ``e`` the normalised elliptic
distance to the other car's predicted pose, its kink at the ellipse's edge blended to C2 over a band of
``avoid_smoothing`` (:func:`smooth_hinge_sq`). ``J_input`` is ``u^T R u`` on inputs normalised by their bounds
(Table I's R = diag(0.01, 0.01)), ``J_smooth`` penalises input changes.

**J_ref (eq. (15)).** Reference points ``(X_i, Y_i)`` with tangent heading ``psi_i`` and weight ``w_i`` are
attached to nodes ``k_i``; the error ``P_{k_i} - P_i`` is split into its tangential part (weight ``Q_s``) and
normal part (``Q_d``), scaled by ``lambda_ref``. The benchmark is the same problem with ``lambda_ref = 0``.

**Terminal speed (J_term).** A 3 s horizon without a terminal condition sees a hairpin after a long straight
only with its last nodes, whose soft track violation costs less than the progress braking gives up: the car
arrives too fast. ``J_term = w_terminal max(0, vx_N - v_term)^2`` with ``v_term`` the speed from which the
road ``terminal_preview_m`` beyond the horizon can still be driven (:func:`terminal_speed_limit`) is a soft
terminal set; it is active when ``MPCParams.v_term`` is given. Both the training env and eval's exact MPC
take the frames and ``v_term`` from :func:`problem_frames`, so the two solvers see one problem.

Everything below is written against :mod:`jaxrace.backend` and evaluates on JAX arrays and CasADi symbols.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxrace import backend, vehicle
from jaxrace import track as track_lib

LIN_DIM = 7  # xc, yc, psi_c, kappa, s_bar, w_left, w_right
OTHER_DIM = 4  # x, y, psi, active (0/1)
REF_DIM = 5  # X, Y, psi_c, weight, active (0/1)


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Horizon, weights and margins of one car's MPC (hashable: a static argument of ``jax.jit``).

    Attributes:
      horizon: number of intervals N (Table I: 30).
      dt: interval length [s] (Table I: 0.1).
      substeps: RK4 sub-steps per interval in the prediction model (2 keeps RK4 stable down to ~6 m/s).
      w_progress: weight of terminal arc-length progress [1/m].
      w_tube: soft track-envelope weight [1/m^2] (Table I: 10).
      w_avoid: collision-avoidance weight [-] (Table I: 1500).
      r_input: input weights on (delta_dot / bound, jx / bound) (Table I: R = diag(0.01, 0.01)).
      w_smooth: weight on squared normalised input changes between intervals [-].
      tube_margin: clearance kept between the body's side and the track edge [m].
      avoid_long, avoid_lat: semi-axes of the avoidance ellipse around the other car, along and across its
        heading [m] (body length 4.77 m and width 1.92 m, each enlarged by ~50 %).
      v_min: lower speed bound [m/s] (keeps the slip model away from standstill).
      alpha_margin: fraction of the sliding angle the slip angle may use [-].
      fx_margin: fraction of mu Fz the longitudinal force may use [-].
      lambda_ref: weight of J_ref (0 gives the benchmark controller).
      q_s, q_d: weights of the tangential and normal reference errors [1/m^2].
      ref_nodes: collocation nodes k_i that carry the policy's reference points (1..N).
      ref_weights: fixed weights w_i of the reference points.
      avoid_nodes: how many nodes (from k = 1) carry the avoidance term; None for all.
      w_terminal: weight of the terminal speed penalty ``w_terminal max(0, vx_N - v_term)^2`` [s^2/m^2]
        (:func:`terminal_cost`); it applies only when ``MPCParams.v_term`` is given.
      terminal_grip: fraction of the front friction ``mu_f g`` assumed for cornering and braking beyond the
        horizon when computing ``v_term`` (:func:`terminal_speed_limit`) [-].
      terminal_preview_m: how far beyond the horizon's end the road is checked for ``v_term`` [m].
      frame_window: projection search half-width of the track frames around the guess's arc lengths
        [samples] (:func:`problem_frames`).
      frame_step_factor: the frames advance at most ``frame_step_factor * v_max * dt`` per node
        (:func:`track_frames`' ``max_step``; 1.5 covers the inside of every bend of the shipped tracks).
      edge_clearance: clearance the hard track-boundary constraint keeps between the body's side and the
        edge [m] (:func:`path_constraints`; 0: the body may touch the edge).
      edge_scale: length by which the boundary constraint is normalised [m]: its value is the violation in
        units of ``edge_scale`` (this sets its weight in the JAX solver's penalty and in the slacks' penalty).
      avoid_smoothing: half-width ``delta`` of the band around the avoidance ellipse's edge over which
        ``J_avoid``'s hinge ``max(0, z)^2`` (``z = 1 - e``) is replaced by its C2 blend :func:`smooth_hinge_sq`
        (in units of ``e``; 0: the plain hinge).
    """

    horizon: int = 30
    dt: float = 0.1
    substeps: int = 2
    w_progress: float = 1.0
    w_tube: float = 10.0
    w_avoid: float = 1500.0
    r_input: tuple[float, float] = (0.01, 0.01)
    w_smooth: float = 0.1
    tube_margin: float = 0.3
    avoid_long: float = 7.0
    avoid_lat: float = 2.9
    v_min: float = 3.0
    alpha_margin: float = 1.0
    fx_margin: float = 0.98
    lambda_ref: float = 1.0
    q_s: float = 0.5
    q_d: float = 2.0
    ref_nodes: tuple[int, ...] = (10, 20, 30)
    ref_weights: tuple[float, ...] = (1.0, 1.0, 1.0)
    avoid_nodes: int | None = None
    w_terminal: float = 50.0
    terminal_grip: float = 0.85
    terminal_preview_m: float = 150.0
    frame_window: int = 15
    frame_step_factor: float = 1.5
    edge_clearance: float = 0.0
    edge_scale: float = 0.1
    avoid_smoothing: float = 0.05

    def __post_init__(self):
        if self.horizon < 1:
            raise ValueError(f"MPCConfig.horizon must be >= 1, got {self.horizon}")
        if self.dt <= 0:
            raise ValueError(f"MPCConfig.dt must be > 0 s, got {self.dt}")
        if self.substeps < 1:
            raise ValueError(f"MPCConfig.substeps must be >= 1, got {self.substeps}")
        if len(self.ref_nodes) != len(self.ref_weights):
            raise ValueError(
                f"MPCConfig.ref_nodes {self.ref_nodes} and ref_weights {self.ref_weights} differ in length"
            )
        bad = [k for k in self.ref_nodes if not 1 <= k <= self.horizon]
        if bad:
            raise ValueError(
                f"MPCConfig.ref_nodes {self.ref_nodes}: nodes {bad} lie outside the horizon 1..{self.horizon}"
            )
        if self.frame_window < 1 or self.frame_step_factor <= 0:
            raise ValueError(
                f"MPCConfig.frame_window must be >= 1 and frame_step_factor > 0, got {self.frame_window}, "
                f"{self.frame_step_factor}"
            )
        if self.edge_clearance < 0 or not self.edge_scale > 0:
            raise ValueError(
                f"MPCConfig.edge_clearance must be >= 0 m and edge_scale > 0 m, got {self.edge_clearance}, "
                f"{self.edge_scale}"
            )
        if not self.avoid_smoothing >= 0:
            raise ValueError(f"MPCConfig.avoid_smoothing must be >= 0, got {self.avoid_smoothing}")
        for name in ("w_progress", "w_tube", "w_avoid", "w_smooth", "lambda_ref", "q_s", "q_d", "w_terminal"):
            if getattr(self, name) < 0:
                raise ValueError(f"MPCConfig.{name} must be >= 0, got {getattr(self, name)}")

    @property
    def num_refs(self) -> int:
        """N_p, the number of reference points."""
        return len(self.ref_nodes)


def ego_config(**overrides) -> MPCConfig:
    """The defender's MPC (Table I weights)."""
    return MPCConfig(**overrides)


def opponent_config(**overrides) -> MPCConfig:
    """The attacker's MPC: same model and weights, no J_ref; the avoidance term sees the ego's plan for the
    1.0 s preview (10 nodes) the paper gives it and a constant-speed extrapolation beyond."""
    return MPCConfig(**{"lambda_ref": 0.0, **overrides})


@struct.dataclass
class MPCParams:
    """Everything one solve depends on besides the decision variables (a pytree of arrays).

    Attributes:
      x0: initial state (8,).
      u_prev: input applied in the previous interval (2,), for J_smooth.
      lin: local track frames per node (N+1, 7): xc, yc, psi_c, kappa, s_bar, w_left, w_right.
      other: the other car's predicted pose per node (N+1, 4): x, y, psi, active.
      ref: reference points (N_p, 5): X, Y, psi_c, weight, active.
      v_term: speed the horizon's last node may reach [m/s], () — :func:`terminal_speed_limit`; None
        leaves the terminal penalty out.
      lambda_ref: J_ref's weight in this solve, () — a runtime value, so one compiled solver serves any
        weight (the benchmark's 0, the opponent's bias); None: ``MPCConfig.lambda_ref``.
    """

    x0: jax.Array
    u_prev: jax.Array
    lin: jax.Array
    other: jax.Array
    ref: jax.Array
    v_term: jax.Array | None = None
    lambda_ref: jax.Array | None = None


def jref_weight(params: MPCParams, cfg: MPCConfig):
    """J_ref's weight of a solve: ``params.lambda_ref`` where given, else ``cfg.lambda_ref``."""
    return cfg.lambda_ref if params.lambda_ref is None else params.lambda_ref


# --------------------------------------------------------------------------------------------------------
# Cost and constraint terms (backend-agnostic)
# --------------------------------------------------------------------------------------------------------


def local_frenet(px, py, lin_k, xp):
    """Frenet coordinates ``(s, d)`` of a point from the local frame ``lin_k`` of its node.

    With ``a``, ``l`` the offsets of the point from ``C_k`` along the tangent and the left normal, the
    osculating circle of curvature ``kappa`` gives ``s = s_bar + a / (1 - kappa l)`` and
    ``d = l - kappa a^2 / (2 (1 - kappa l))`` — exact to second order in ``a``, exact for ``a = 0``.
    """
    xc, yc, psi_c, kappa, s_bar = lin_k[0], lin_k[1], lin_k[2], lin_k[3], lin_k[4]
    ex, ey = px - xc, py - yc
    c, s = xp.cos(psi_c), xp.sin(psi_c)
    a = ex * c + ey * s
    lat = -ex * s + ey * c
    denom = xp.fmax(1.0 - kappa * lat, 0.2)
    return s_bar + a / denom, lat - kappa * a * a / (2.0 * denom)


def tube_violation(d, lin_k, vp: vehicle.VehicleParams, cfg: MPCConfig, xp):
    """Distances [m] by which the body passes the left / right limits ``w - width/2 - margin`` (>= 0)."""
    half = 0.5 * vp.width + cfg.tube_margin
    left = xp.fmax(d - (lin_k[5] - half), 0.0)
    right = xp.fmax(-d - (lin_k[6] - half), 0.0)
    return left, right


def smooth_hinge_sq(z, delta: float, xp):
    """``h(z)``, the C2 blend of the squared hinge ``max(0, z)^2`` over ``|z| < delta``:

    ``0`` for ``z <= -delta``, ``(z + delta)^3 / (6 delta)`` for ``|z| < delta``, ``z^2 + delta^2 / 3`` for
    ``z >= delta``; ``delta = 0`` is the hinge itself. Its slope is the hinge's ``2 z`` beyond the band and
    its curvature rises linearly from 0 to 2 across it, so a Newton model of the penalty changes
    continuously where a plan crosses the edge instead of jumping by ``2`` (the hinge's is 0 outside, 2 inside).
    """
    if delta == 0:
        r = xp.fmax(z, 0.0)
        return r * r
    t = _into_band(z, delta, xp)
    return xp.where(z < delta, t * t * t / (6.0 * delta), z * z + delta * delta / 3.0)


def smooth_hinge(z, delta: float, xp):
    """The residual ``r >= 0`` with ``r^2 = smooth_hinge_sq(z, delta)`` (continuously differentiable):
    ``max(0, z)`` for ``delta = 0``."""
    if delta == 0:
        return xp.fmax(z, 0.0)
    t = _into_band(z, delta, xp)
    return xp.where(z < delta, t**1.5 / math.sqrt(6.0 * delta), xp.sqrt(z * z + delta * delta / 3.0))


def _into_band(z, delta: float, xp):
    """``z + delta`` clamped to the blend's band ``[0, 2 delta]``."""
    return xp.fmin(xp.fmax(z + delta, 0.0), 2.0 * delta)


def _ellipse_distance(px, py, other_k, cfg: MPCConfig, xp):
    ex, ey = px - other_k[0], py - other_k[1]
    c, s = xp.cos(other_k[2]), xp.sin(other_k[2])
    a = (ex * c + ey * s) / cfg.avoid_long
    b = (-ex * s + ey * c) / cfg.avoid_lat
    return a * a + b * b


def avoidance_residual(px, py, other_k, cfg: MPCConfig, xp):
    """``max(0, 1 - e)`` with ``e = (a/A)^2 + (b/B)^2`` the elliptic distance in the other car's frame
    (:func:`smooth_hinge` of ``1 - e`` with ``cfg.avoid_smoothing``)."""
    return smooth_hinge(1.0 - _ellipse_distance(px, py, other_k, cfg, xp), cfg.avoid_smoothing, xp)


def avoidance_penalty(px, py, other_k, cfg: MPCConfig, xp):
    """``a max(0, 1 - e)^2`` (:func:`avoidance_residual` squared; :func:`smooth_hinge_sq` with
    ``cfg.avoid_smoothing``) with ``a = other_k[3]`` the other car's activity."""
    z = 1.0 - _ellipse_distance(px, py, other_k, cfg, xp)
    return other_k[3] * smooth_hinge_sq(z, cfg.avoid_smoothing, xp)


def input_cost(u_k, u_prev, vp: vehicle.VehicleParams, cfg: MPCConfig, xp):
    """``J_input + J_smooth`` of one interval on inputs normalised by their bounds."""
    du, jx = u_k[0] / vp.steer_rate_max, u_k[1] / vp.jerk_max
    ddu = (u_k[0] - u_prev[0]) / vp.steer_rate_max
    djx = (u_k[1] - u_prev[1]) / vp.jerk_max
    return cfg.r_input[0] * du * du + cfg.r_input[1] * jx * jx + cfg.w_smooth * (ddu * ddu + djx * djx)


def node_cost(x_k, lin_k, other_k, vp: vehicle.VehicleParams, cfg: MPCConfig, xp, avoid: bool = True):
    """State cost at one node: soft track envelope and avoidance (``J_safe + J_avoid``)."""
    _, d = local_frenet(x_k[0], x_k[1], lin_k, xp)
    left, right = tube_violation(d, lin_k, vp, cfg, xp)
    cost = cfg.w_tube * (left * left + right * right)
    if avoid:
        cost = cost + cfg.w_avoid * avoidance_penalty(x_k[0], x_k[1], other_k, cfg, xp)
    return cost


def node_residuals(
    x_k, lin_k, other_k, vp: vehicle.VehicleParams, cfg: MPCConfig, xp, avoid: bool = True
) -> list:
    """The weighted residuals ``r`` of :func:`node_cost`'s squared penalties, ``node_cost == sum(r_j^2)``:
    ``sqrt(w_tube)`` times the left and right tube violations and ``sqrt(w_avoid a)`` times the avoidance
    residual ``max(0, 1 - e)`` (``a`` the other car's activity, ``other_k[3] >= 0``; the residual is 0 where
    ``avoid`` is off). The exact MPC builds the Gauss-Newton part ``2 J_r' J_r`` of these terms' Hessian
    from them (:attr:`eval.ocp.SolverOptions.penalty_hessian`)."""
    _, d = local_frenet(x_k[0], x_k[1], lin_k, xp)
    left, right = tube_violation(d, lin_k, vp, cfg, xp)
    w = math.sqrt(cfg.w_tube)
    out = [w * left, w * right]
    if avoid:
        r = avoidance_residual(x_k[0], x_k[1], other_k, cfg, xp)
        out.append(xp.sqrt(cfg.w_avoid * xp.fmax(other_k[3], 0.0)) * r)
    else:
        out.append(0.0 * left)
    return out


def progress_cost(x_N, lin_N, x_0, lin_0, cfg: MPCConfig, xp):
    """``J_prog = -w_progress (s_N - s_0)`` [-]."""
    s_N, _ = local_frenet(x_N[0], x_N[1], lin_N, xp)
    s_0, _ = local_frenet(x_0[0], x_0[1], lin_0, xp)
    return -cfg.w_progress * (s_N - s_0)


def reference_cost(x_k, ref_i, weight_i, cfg: MPCConfig, xp):
    """One term of eq. (15): ``w_i (Q_s e_s^2 + Q_d e_d^2)`` with the error split along / across the track
    tangent at the reference point; ``ref_i[4]`` switches it off (0) for absent points."""
    ex, ey = x_k[0] - ref_i[0], x_k[1] - ref_i[1]
    c, s = xp.cos(ref_i[2]), xp.sin(ref_i[2])
    e_s = ex * c + ey * s
    e_d = -ex * s + ey * c
    return ref_i[4] * weight_i * ref_i[3] * (cfg.q_s * e_s * e_s + cfg.q_d * e_d * e_d)


def terminal_cost(x_N, v_term, cfg: MPCConfig, xp):
    """``w_terminal max(0, vx_N - v_term)^2``: the horizon must end at a speed from which the road beyond it
    can still be driven (a soft terminal set). Without it a 3 s horizon meets a hairpin after a long straight
    only with its last few nodes, whose track violation costs less than the progress braking would give up,
    and the car arrives too fast to make the corner."""
    over = xp.fmax(x_N[3] - v_term, 0.0)
    return cfg.w_terminal * over * over


NUM_PATH_CONSTRAINTS = 8  # len(path_constraints(...)): 4 slip angle, 2 Fx, 2 track edge


def path_constraints(x_k, lin_k, vp: vehicle.VehicleParams, cfg: MPCConfig, xp) -> list:
    """Inequalities ``g(x_k) <= 0`` of one node (:data:`NUM_PATH_CONSTRAINTS`, normalised): slip angles inside
    the sliding angle [rad] and Fx inside the friction circle [m g], per axle (the well-posed form of eq.
    (16)'s friction circle; see module docstring), then the body inside the left and the right track edge of
    the node's frame ``lin_k`` [``edge_scale``]."""
    t = vehicle.tire_state(x_k, vp, xp)
    _, d = local_frenet(x_k[0], x_k[1], lin_k, xp)
    b = 0.5 * vp.width + cfg.edge_clearance
    return [
        t.alpha_f - cfg.alpha_margin * t.alpha_sl_f,
        -t.alpha_f - cfg.alpha_margin * t.alpha_sl_f,
        t.alpha_r - cfg.alpha_margin * t.alpha_sl_r,
        -t.alpha_r - cfg.alpha_margin * t.alpha_sl_r,
        (xp.abs(t.fx_f) - cfg.fx_margin * vp.mu_f * t.fz_f) / (vp.m * vehicle.GRAVITY),
        (xp.abs(t.fx_r) - cfg.fx_margin * vp.mu_r * t.fz_r) / (vp.m * vehicle.GRAVITY),
        (d - (lin_k[5] - b)) / cfg.edge_scale,
        (-d - (lin_k[6] - b)) / cfg.edge_scale,
    ]


def state_bounds(vp: vehicle.VehicleParams, cfg: MPCConfig):
    """``(lower, upper)`` bounds of the 8 states (inf where unbounded)."""
    inf = math.inf
    lo = [-inf, -inf, -inf, cfg.v_min, -inf, -inf, -vp.steer_max, vp.ax_min]
    hi = [inf, inf, inf, vp.v_max, inf, inf, vp.steer_max, vp.ax_max]
    return lo, hi


def input_bounds(vp: vehicle.VehicleParams):
    """``(lower, upper)`` bounds of the 2 inputs (Table I)."""
    return [-vp.steer_rate_max, -vp.jerk_max], [vp.steer_rate_max, vp.jerk_max]


def total_cost(X, U, params: MPCParams, vp: vehicle.VehicleParams, cfg: MPCConfig, xp=None):
    """The full objective of one trajectory, for either backend (used by the JAX solver and to evaluate an
    IPOPT solution on equal terms). ``X``: (N+1, 8), ``U``: (N, 2) as arrays (JAX/NumPy only)."""
    xp = xp or backend.of(X)
    N = cfg.horizon
    n_avoid = N if cfg.avoid_nodes is None else cfg.avoid_nodes
    cost = progress_cost(X[N], params.lin[N], X[0], params.lin[0], cfg, xp)
    u_prev = params.u_prev
    for k in range(N):
        cost = cost + input_cost(U[k], u_prev, vp, cfg, xp)
        u_prev = U[k]
        cost = cost + node_cost(X[k + 1], params.lin[k + 1], params.other[k + 1], vp, cfg, xp, k < n_avoid)
    lam = jref_weight(params, cfg)
    for i, (k, w) in enumerate(zip(cfg.ref_nodes, cfg.ref_weights)):
        cost = cost + lam * reference_cost(X[k], params.ref[i], w, cfg, xp)
    if params.v_term is not None:
        cost = cost + terminal_cost(X[N], params.v_term, cfg, xp)
    return cost


# --------------------------------------------------------------------------------------------------------
# Parameters from the world (JAX; the eval loop calls the same functions in float64)
# --------------------------------------------------------------------------------------------------------


def track_frames(track: track_lib.Track, X_guess, s_guess, window: int = 40, max_step: float | None = None):
    """Local track frames (N+1, 7) at the projections of a guessed trajectory ``X_guess`` (N+1, 8).

    ``s_guess`` (N+1,) seeds the windowed projection (e.g. the previous solve's ``s_bar`` shifted by one);
    ``window`` is the search half-width in samples. The returned ``s_bar`` column starts in the track's domain
    and is unwrapped along the horizon (it may exceed ``length`` on a closed track), so arc-length differences
    between nodes are always continuous.

    ``max_step`` [m], if given, bounds the arc-length advance between consecutive nodes to ``[0, max_step]``
    (e.g. 1.5 v_max dt). Without it, a guess that runs wide of a hairpin projects onto the hairpin's *exit*
    leg: the frames then reward the short cut across the infield with progress and see no track violation,
    and the MPC drives straight off. With it, the frames lag behind such a guess, so the tube term sees the
    violation.
    """
    s, _ = track_lib.cartesian_to_frenet(track, X_guess[:, 0], X_guess[:, 1], s_guess, window=window)
    # Unwrap along the horizon so s_bar is continuous across the start/finish line of a closed track;
    # otherwise J_prog = -(s_N - s_0) would jump by the lap length there.
    steps = track_lib.delta_s(track, s[1:], s[:-1])
    if max_step is not None:
        steps = jnp.clip(steps, 0.0, max_step)
    s = s[0] + jnp.concatenate([jnp.zeros_like(s[:1]), jnp.cumsum(steps)])
    c = track_lib.interp(track, s)
    return jnp.stack([c["x"], c["y"], c["psi"], c["kappa"], s, c["w_left"], c["w_right"]], axis=-1)


def terminal_speed_limit(
    track: track_lib.Track, s_N, vp: vehicle.VehicleParams, cfg: MPCConfig, samples: int = 76
):
    """``v_term`` [m/s]: the highest speed at arc length ``s_N`` from which every bend within
    ``terminal_preview_m`` beyond it can be taken, braking at ``a = terminal_grip mu_f g`` and cornering at
    the same lateral acceleration::

        v_term = min(v_max, min_{s in [s_N, s_N + D]} sqrt(a / |kappa(s)| + 2 a (s - s_N)))
    """
    a = cfg.terminal_grip * vp.mu_f * vehicle.GRAVITY
    ds = jnp.linspace(0.0, cfg.terminal_preview_m, samples)
    kappa = jnp.abs(track_lib.interp(track, s_N + ds)["kappa"])
    v2 = a / jnp.maximum(kappa, 1e-6) + 2.0 * a * ds
    return jnp.minimum(jnp.sqrt(jnp.min(v2)), vp.v_max)


def problem_frames(track: track_lib.Track, X_guess, s_guess, vp: vehicle.VehicleParams, cfg: MPCConfig):
    """The track data of one solve, as both the training env and eval's IPOPT loop take it: the frames
    (N+1, 7) along the guess ``X_guess`` (:func:`track_frames` with ``cfg.frame_window`` and the step bound
    ``cfg.frame_step_factor * v_max * dt``) and ``v_term`` () at the last frame (:func:`terminal_speed_limit`).
    One definition, so the training MPC and the evaluation MPC see the same problem."""
    max_step = cfg.frame_step_factor * vp.v_max * cfg.dt
    lin = track_frames(track, X_guess, s_guess, window=cfg.frame_window, max_step=max_step)
    return lin, terminal_speed_limit(track, lin[-1, 4], vp, cfg)


def predict_constant_speed(track: track_lib.Track, fr: dict, horizon: int, dt: float, start: int = 0):
    """Pose prediction (horizon+1, 3) of a car that keeps its Frenet speed ``v_s``, its lateral offset and
    heading error — the ego's model of the opponent. ``fr`` is :func:`jaxrace.track.frenet_state` output."""
    t = (jnp.arange(horizon + 1) - start) * dt
    s = fr["s"] + jnp.maximum(fr["v_s"], 0.0) * jnp.maximum(t, 0.0)
    d = jnp.broadcast_to(fr["d"], s.shape)
    x, y = track_lib.frenet_to_cartesian(track, s, d)
    psi = track_lib.interp(track, s)["psi"] + fr["dpsi"]
    return jnp.stack([x, y, psi], axis=-1)


def preview_prediction(track: track_lib.Track, plan_X, horizon: int, dt: float, preview_steps: int):
    """Pose prediction (horizon+1, 3) from another car's latest plan: its first ``preview_steps`` intervals
    (the paper's 1.0 s preview), then constant Frenet speed from the last previewed node."""
    plan_X = plan_X[: horizon + 1]
    k = min(preview_steps, horizon)
    last = track_lib.frenet_state(track, plan_X[k], None, None)
    tail = predict_constant_speed(track, last, horizon, dt, start=k)
    head = plan_X[:, [0, 1, 2]]
    idx = jnp.arange(horizon + 1)[:, None]
    return jnp.where(idx <= k, head, tail)


def with_activity(poses, active=1.0):
    """Append the activity column to a (N+1, 3) pose prediction → (N+1, 4)."""
    return jnp.concatenate([poses, jnp.full(poses[:, :1].shape, active, poses.dtype)], axis=-1)


def shift(seq):
    """Shift a plan by one interval for warm starting: drop the first entry, repeat the last."""
    return jnp.concatenate([seq[1:], seq[-1:]], axis=0)

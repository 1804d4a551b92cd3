"""Procedural training tracks — the paper's Sec. IV-A, Fig. 4.

The paper trains on "procedurally generated racing tracks with diverse geometric characteristics": straight-
dominant segments, U-turns, single and consecutive hairpins, large-radius curves and mixed straight-turn
transitions, with curvature profiles and compositions randomised per episode. This module draws such tracks
as open :class:`jaxrace.track.Track` pytrees, jit-able and vmappable over PRNG keys, with fixed shapes.

Construction (all lengths in metres, along the centre line):

1. **Widths.** Per track a base half-width ``w0 ~ U(half_width_range)``, a left/right asymmetry, and per side a
   slow sinusoid ``w(s) = w_mean + a sin(2 pi s / lambda + phi)``, with ``a`` capped so that ``w`` never leaves
   ``half_width_range``.
2. **Slots.** A ``lax.scan`` over ``n_slots`` slots carries the pose and a coarse copy of the centre line
   so far. Each slot is a primitive (:data:`PRIMITIVES`) laid out as eight curvature pieces
   ``[straight L0, ramp A, hold A, ramp A, straight L1, ramp B, hold B, ramp B]``; pieces a type does not use
   have length 0. A turn of radius ``R``, angle ``theta`` and clothoid ramp ``L_r`` has
   ``kappa: 0 -> +-1/R`` linearly over ``L_r``, holds ``1/R`` for ``L_h = theta R - L_r`` and ramps back, so
   its heading change is ``kappa (L_r + L_h) = theta`` and ``kappa(s)`` is continuous everywhere.
   ``layout_proposals`` random (type, sizes) proposals are tried in both mirror images; the first that keeps
   clear of the centre line so far (and of itself, plus a straight probe past its exit) is taken, its
   direction biased toward bringing the heading back to 0 so tracks meander forward (:func:`sample_slots`).
3. **Curvature on the grid.** ``kappa(s_i)`` is the piecewise-linear profile evaluated at ``s_i = i ds``
   (:func:`kappa_on_grid`); a final straight pads the profile when the pieces run out.
   :func:`jaxrace.track.from_curvature` integrates it into the centre line.
4. **Rejection sampling.** ``n_candidates`` candidates per key (same widths) are drawn in parallel and
   checked by :func:`validate` (inner-edge radius and no self-overlap); the first valid one is returned. If
   none is valid a deterministic fallback (straights and gentle curves with heading in
   ``[0, fallback_angle_deg]``, valid by construction, see :func:`fallback_kappa`) is returned, and
   ``info["fallback"]`` says so.

Usage::

    cfg = trackgen.TrackGenConfig()
    tracks = jax.jit(jax.vmap(lambda k: trackgen.generate(k, cfg)))(jax.random.split(key, 1024))

CLI: ``python -m tracks generate --out results/trackgen/sheet.png`` draws a 3x4 sheet like Fig. 4
(:func:`jaxrace.trackplot.plot_sheet`); ``python -m tracks generate --bench`` measures throughput
(:func:`benchmark`). Every config field is a flag.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrace import track as track_lib

# Primitive types, in the order of ``TrackGenConfig.primitive_weights`` and ``info["primitive_counts"]``.
PRIMITIVES = ("straight", "u_turn", "hairpin", "double_hairpin", "large_curve", "s_bend")
STRAIGHT, U_TURN, HAIRPIN, DOUBLE_HAIRPIN, LARGE_CURVE, S_BEND = range(len(PRIMITIVES))
N_PRIMITIVES = len(PRIMITIVES)
PIECES_PER_SLOT = 8
# Relative slack on the inner-edge radius check, for float32 round-off in kappa = 1 / R.
_RADIUS_RTOL = 1e-5


@dataclasses.dataclass(frozen=True)
class TrackGenConfig:
    """Procedural track generation (frozen and hashable: pass it as a static/closed-over argument).

    Ranges are ``(low, high)`` tuples sampled uniformly; angles are in degrees, lengths in metres.

    Attributes:
      n_samples: samples per track; the open track is ``(n_samples - 1) * ds`` long. The default 1536 at
        ``ds = 1`` gives 1535 m >= 1.2 km: a 20 s episode at 35 m/s (700 m) plus the 3 s MPC horizon (105 m)
        plus room for random start offsets.
      ds: sample spacing [m].
      n_slots: primitive slots per candidate; enough that their total length almost always exceeds the
        track (a final straight pads otherwise).
      n_candidates: candidates drawn in parallel per key for rejection sampling (K).
      half_width_range: half-width bounds [m] (total width 10-14 m); every sample lies inside.
      half_width_asymmetry: max difference between a side's mean half-width and the track's base [m].
      half_width_variation: max amplitude of the smooth variation of a half-width along s [m].
      half_width_wavelength_range: wavelength of that variation [m].
      radius_margin: required clearance between the inner edge and the centre of curvature [m]:
        ``R >= w_inner + radius_margin``, i.e. ``|kappa| (w_inner + radius_margin) <= 1``.
      overlap_clearance: required gap between the edges of two parts of the track that are far apart in arc
        length [m]: centre-line distance ``> w_i + w_j + overlap_clearance``.
      overlap_stride: spacing of the centre-line points compared pairwise in the overlap check [m].
      primitive_weights: probability weights of :data:`PRIMITIVES` per slot (normalised internally).
      heading_bias: probability of turning in the direction that brings the heading back toward 0 when that
        direction is clearly better (0.5 = no bias).
      heading_bias_scale_deg: heading advantage at which the bias reaches full strength [deg]; near-ties
        are 50/50.
      straight_length_range: length of a "straight" primitive [m].
      lead_straight_range: straight before every turning primitive [m].
      u_turn_radius_range, u_turn_angle_range_deg, u_turn_ramp_range: U-turn radius [m], angle [deg],
        clothoid ramp length [m].
      hairpin_radius_range, hairpin_angle_range_deg, hairpin_ramp_range: single hairpin (and each half of a
        double hairpin).
      double_hairpin_gap_range: straight between the two opposite hairpins of a double hairpin [m].
      large_curve_radius_range, large_curve_angle_range_deg, large_curve_ramp_range: large-radius curve.
      s_bend_radius_range, s_bend_angle_range_deg, s_bend_ramp_range: each of the two opposite turns of an
        S-bend (mixed straight-turn transition).
      s_bend_gap_range: straight between the two turns of an S-bend [m].
      layout_points: points per slot in the coarse layout that picks turn directions (see sample_slots).
      layout_proposals: random (type, size) proposals per slot, each tried in both mirror images; the first
        with a safe direction is taken.
      layout_probe: length of the straight probe past each slot's exit in that layout [m].
      layout_buffer: extra clearance the layout demands on top of the overlap check's [m], for its coarseness.
      fallback_radius: radius of the fallback track's curves [m].
      fallback_angle_deg: heading swing of the fallback track [deg]; its heading stays in
        ``[0, fallback_angle_deg]``.
      fallback_straight: straight between the fallback track's curves [m].
      fallback_ramp: clothoid ramp length of the fallback track's curves [m].
    """

    n_samples: int = 1536
    ds: float = 1.0
    n_slots: int = 12
    n_candidates: int = 2
    half_width_range: tuple[float, float] = (5.0, 7.0)
    half_width_asymmetry: float = 0.25
    half_width_variation: float = 0.5
    half_width_wavelength_range: tuple[float, float] = (150.0, 400.0)
    radius_margin: float = 3.5
    overlap_clearance: float = 2.0
    overlap_stride: float = 4.0
    primitive_weights: tuple[float, ...] = (0.2, 0.15, 0.15, 0.12, 0.2, 0.18)
    heading_bias: float = 0.9
    heading_bias_scale_deg: float = 45.0
    straight_length_range: tuple[float, float] = (60.0, 250.0)
    lead_straight_range: tuple[float, float] = (10.0, 80.0)
    u_turn_radius_range: tuple[float, float] = (20.0, 45.0)
    u_turn_angle_range_deg: tuple[float, float] = (165.0, 195.0)
    u_turn_ramp_range: tuple[float, float] = (8.0, 20.0)
    hairpin_radius_range: tuple[float, float] = (11.0, 20.0)
    hairpin_angle_range_deg: tuple[float, float] = (150.0, 200.0)
    hairpin_ramp_range: tuple[float, float] = (6.0, 12.0)
    double_hairpin_gap_range: tuple[float, float] = (20.0, 60.0)
    large_curve_radius_range: tuple[float, float] = (150.0, 400.0)
    large_curve_angle_range_deg: tuple[float, float] = (20.0, 90.0)
    large_curve_ramp_range: tuple[float, float] = (20.0, 50.0)
    s_bend_radius_range: tuple[float, float] = (40.0, 120.0)
    s_bend_angle_range_deg: tuple[float, float] = (30.0, 90.0)
    s_bend_ramp_range: tuple[float, float] = (10.0, 20.0)
    s_bend_gap_range: tuple[float, float] = (0.0, 40.0)
    layout_points: int = 12
    layout_proposals: int = 3
    layout_probe: float = 150.0
    layout_buffer: float = 4.0
    fallback_radius: float = 300.0
    fallback_angle_deg: float = 30.0
    fallback_straight: float = 60.0
    fallback_ramp: float = 40.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_range") or f.name.endswith("_range_deg"):
                if len(v) != 2 or not (0.0 <= v[0] <= v[1]):
                    raise ValueError(
                        f"TrackGenConfig.{f.name}={v!r}: expected (low, high) with 0 <= low <= high"
                    )
        if self.n_samples < 2 or self.ds <= 0 or self.n_slots < 1 or self.n_candidates < 1:
            raise ValueError(
                f"TrackGenConfig: need n_samples >= 2, ds > 0, n_slots >= 1, n_candidates >= 1; got "
                f"n_samples={self.n_samples}, ds={self.ds}, n_slots={self.n_slots}, "
                f"n_candidates={self.n_candidates}"
            )
        if len(self.primitive_weights) != N_PRIMITIVES or min(self.primitive_weights) < 0:
            raise ValueError(
                f"TrackGenConfig.primitive_weights={self.primitive_weights!r}: expected {N_PRIMITIVES} "
                f"non-negative weights for {PRIMITIVES}"
            )
        if self.half_width_range[0] <= 0:
            raise ValueError(f"TrackGenConfig.half_width_range={self.half_width_range!r}: must be > 0")
        # The fallback must be valid by construction (see fallback_kappa): its curves clear the radius check
        # and its heading swing keeps points far apart in arc length far apart in x.
        w_max = self.half_width_range[1]
        if self.fallback_radius < w_max + self.radius_margin:
            raise ValueError(
                f"TrackGenConfig.fallback_radius={self.fallback_radius}: must be >= max half-width + "
                f"radius_margin = {w_max + self.radius_margin}"
            )
        swing = self.fallback_angle_deg
        if not (0 <= swing < 90) or math.cos(math.radians(swing)) * self.min_arc_separation <= (
            2 * w_max + self.overlap_clearance
        ):
            raise ValueError(
                f"TrackGenConfig.fallback_angle_deg={swing}: need 0 <= angle < 90 and cos(angle) * "
                f"min_arc_separation ({self.min_arc_separation:.1f} m) > 2 * max half-width + overlap_clearance "
                f"= {2 * w_max + self.overlap_clearance} m"
            )
        if not (0 < self.fallback_ramp <= math.radians(swing) * self.fallback_radius):
            raise ValueError(
                f"TrackGenConfig.fallback_ramp={self.fallback_ramp}: need 0 < ramp <= fallback arc "
                f"{math.radians(swing) * self.fallback_radius:.1f} m"
            )

    @property
    def length(self) -> float:
        """Track length ``(n_samples - 1) * ds`` [m]."""
        return (self.n_samples - 1) * self.ds

    @property
    def min_arc_separation(self) -> float:
        """Arc separation above which two centre-line points must not overlap [m]: ``pi (w_max + margin)``,
        half the circumference of the tightest allowed circle, so a valid hairpin is never flagged."""
        return math.pi * (self.half_width_range[1] + self.radius_margin)

    def turn_tables(self) -> dict:
        """Per-primitive parameter ranges as NumPy arrays of shape (N_PRIMITIVES, 2) (the rows the sampler
        indexes by type). Turn angles are in radians; an angle of (0, 0) means "no such turn"."""
        zero = (0.0, 0.0)
        hp = (self.hairpin_radius_range, self.hairpin_angle_range_deg, self.hairpin_ramp_range)
        sb = (self.s_bend_radius_range, self.s_bend_angle_range_deg, self.s_bend_ramp_range)
        no_turn = ((1.0, 1.0), zero, zero)
        # rows: (lead L0, turn A (R, angle, ramp), gap L1, turn B (R, angle, ramp))
        rows = {
            STRAIGHT: (self.straight_length_range, no_turn, zero, no_turn),
            U_TURN: (
                self.lead_straight_range,
                (self.u_turn_radius_range, self.u_turn_angle_range_deg, self.u_turn_ramp_range),
                zero,
                no_turn,
            ),
            HAIRPIN: (self.lead_straight_range, hp, zero, no_turn),
            DOUBLE_HAIRPIN: (self.lead_straight_range, hp, self.double_hairpin_gap_range, hp),
            LARGE_CURVE: (
                self.lead_straight_range,
                (
                    self.large_curve_radius_range,
                    self.large_curve_angle_range_deg,
                    self.large_curve_ramp_range,
                ),
                zero,
                no_turn,
            ),
            S_BEND: (self.lead_straight_range, sb, self.s_bend_gap_range, sb),
        }

        def col(fn):
            return np.array([fn(rows[t]) for t in range(N_PRIMITIVES)], np.float32)

        return {
            "lead": col(lambda r: r[0]),
            "radius_a": col(lambda r: r[1][0]),
            "angle_a": np.radians(col(lambda r: r[1][1])),
            "ramp_a": col(lambda r: r[1][2]),
            "gap": col(lambda r: r[2]),
            "radius_b": col(lambda r: r[3][0]),
            "angle_b": np.radians(col(lambda r: r[3][1])),
            "ramp_b": col(lambda r: r[3][2]),
        }

    def max_kappa_slope(self) -> float:
        """Upper bound on ``|d kappa / ds|`` [1/m^2] of any generated track: ``1 / (R L_r)`` at the smallest
        radius and shortest effective ramp ``min(L_r, theta R)`` of every turn, including the fallback's."""
        t = self.turn_tables()
        bound = 1.0 / (
            self.fallback_radius * self.ds * max(1.0, math.floor(self.fallback_ramp / self.ds - 0.5))
        )
        for side in ("a", "b"):
            for ty in range(N_PRIMITIVES):
                if t[f"angle_{side}"][ty, 1] <= 0:
                    continue
                # The sampler may raise R to w_max + margin but never lowers it.
                r_lo = float(t[f"radius_{side}"][ty, 0])
                ramp_lo = min(float(t[f"ramp_{side}"][ty, 0]), float(t[f"angle_{side}"][ty, 0]) * r_lo)
                # Snapped to the grid, never below one sample.
                ramp_lo = self.ds * max(1.0, math.floor(ramp_lo / self.ds - 0.5))
                bound = max(bound, 1.0 / (r_lo * ramp_lo))
        return bound


# --------------------------------------------------------------------------------------------------------
# Widths
# --------------------------------------------------------------------------------------------------------


N_WIDTH_UNIFORMS = 8


def slot_uniforms_shape(cfg: TrackGenConfig) -> tuple[int, int, int]:
    """Shape of the uniforms one candidate consumes: (n_slots, layout_proposals, 8 sizes + type + coin)."""
    return (cfg.n_slots, cfg.layout_proposals, PIECES_PER_SLOT + 2)


def draw_uniforms(key, cfg: TrackGenConfig):
    """All the randomness of one key: ``(width uniforms (8,), candidate uniforms (K, *slot_uniforms_shape))``.

    One flat ``jax.random.uniform`` call: on XLA:CPU every further call site, a multi-dimensional draw or a
    draw under a nested vmap costs seconds of compile time.
    """
    shape = (cfg.n_candidates, *slot_uniforms_shape(cfg))
    u = jax.random.uniform(key, (N_WIDTH_UNIFORMS + math.prod(shape),))
    return u[:N_WIDTH_UNIFORMS], u[N_WIDTH_UNIFORMS:].reshape(shape)


def sample_widths(u, cfg: TrackGenConfig):
    """Per-track half-widths ``(w_left, w_right)``, each (n_samples,) [m], inside ``cfg.half_width_range``.

    ``w_side(s) = m_side + a_side sin(2 pi s / lambda_side + phi_side)`` with ``m_side = clip(w0 +- delta)``,
    ``w0 ~ U(half_width_range)``, ``delta ~ U(+-half_width_asymmetry)`` and
    ``a_side = u * min(half_width_variation, m_side - low, high - m_side)``, ``u ~ U(0, 1)``.

    Args:
      u: (8,) uniforms in [0, 1) (the first part of :func:`draw_uniforms`).
    """
    lo, hi = cfg.half_width_range
    w0 = lo + (hi - lo) * u[0]
    delta = cfg.half_width_asymmetry * (2.0 * u[1] - 1.0)
    mean = jnp.clip(w0 + jnp.stack([delta, -delta]), lo, hi)  # (2,): left, right
    room = jnp.minimum(cfg.half_width_variation, jnp.minimum(mean - lo, hi - mean))
    amp = u[2:4] * jnp.maximum(room, 0.0)
    lam_lo, lam_hi = cfg.half_width_wavelength_range
    lam = lam_lo + (lam_hi - lam_lo) * u[4:6]
    phi = 2.0 * math.pi * u[6:8]
    s = jnp.arange(cfg.n_samples, dtype=jnp.float32) * cfg.ds
    w = mean[:, None] + amp[:, None] * jnp.sin(2.0 * math.pi * s[None, :] / lam[:, None] + phi[:, None])
    w = jnp.clip(w, lo, hi)  # round-off only
    return w[0], w[1]


# --------------------------------------------------------------------------------------------------------
# Curvature profile
# --------------------------------------------------------------------------------------------------------


def _snap(length, ds: float):
    """``length`` rounded to a whole number of samples [m]: piece boundaries on the grid make the trapezoidal
    heading of :func:`jaxrace.track.from_curvature` exact for the piecewise-linear curvature."""
    return jnp.round(length / ds) * ds


def _turn_pieces(radius, angle, ramp, sign, ds: float):
    """Pieces ``[ramp in, hold, ramp out]`` of one clothoid-ramped turn: lengths (3,) [m], kappa at the start
    and end of each piece (3,), (3,) [1/m]. ``angle = 0`` gives three zero-length pieces.

    Lengths are snapped to the grid (ramp >= one sample), so the heading change ``kappa (ramp + hold)`` is
    ``angle`` to within ``ds / (2 radius)``.
    """
    arc = angle * radius
    ramp = jnp.where(arc > 0, jnp.maximum(_snap(jnp.minimum(ramp, arc), ds), ds), 0.0)
    hold = jnp.maximum(_snap(arc - ramp, ds), 0.0)  # heading change kappa (ramp + hold) = angle
    k = jnp.where(arc > 0, sign / radius, 0.0)
    z = jnp.zeros_like(k)
    return jnp.stack([ramp, hold, ramp]), jnp.stack([z, k, k]), jnp.stack([k, k, z])


def _slot_pieces(tables, ty, u, sign_a, r_min, ds: float):
    """The eight pieces of one slot of type ``ty`` from uniforms ``u`` (8,): lengths, kappa0, kappa1 (8,)."""

    def draw(name, j):
        lo, hi = tables[name][ty, 0], tables[name][ty, 1]
        return lo + (hi - lo) * u[j]

    lead, gap = _snap(draw("lead", 0), ds), _snap(draw("gap", 4), ds)
    ra, rb = jnp.maximum(draw("radius_a", 1), r_min), jnp.maximum(draw("radius_b", 5), r_min)
    la, ka0, ka1 = _turn_pieces(ra, draw("angle_a", 2), draw("ramp_a", 3), sign_a, ds)
    lb, kb0, kb1 = _turn_pieces(rb, draw("angle_b", 6), draw("ramp_b", 7), -sign_a, ds)
    z = jnp.zeros((1,), jnp.float32)
    lengths = jnp.concatenate([lead[None], la, gap[None], lb])
    kappa0 = jnp.concatenate([z, ka0, z, kb0])
    kappa1 = jnp.concatenate([z, ka1, z, kb1])
    return lengths, kappa0, kappa1


def _net_heading(tables, ty, u):
    """Heading change of a slot for a left-first turn (sign_a = +1) and the first turn's angle [rad]."""
    ang_a = tables["angle_a"][ty, 0] + (tables["angle_a"][ty, 1] - tables["angle_a"][ty, 0]) * u[2]
    ang_b = tables["angle_b"][ty, 0] + (tables["angle_b"][ty, 1] - tables["angle_b"][ty, 0]) * u[6]
    return ang_a - ang_b, ang_a


def slot_geometry(lengths, kappa0, kappa1, pose, n_points: int, substeps: int = 4):
    """Coarse centre line of one slot: ``n_points`` points uniform in the slot's arc length.

    The heading is the exact integral of the piecewise-linear curvature (piecewise quadratic in s). Positions
    integrate ``substeps`` steps per interval along chords ``h sinc(dpsi / 2)`` at the exact mid-step heading:
    exact on arcs and straights, within centimetres of :func:`jaxrace.track.from_curvature` on clothoids.

    Args:
      lengths, kappa0, kappa1: (8,) piece lengths [m] and end curvatures [1/m] of the slot.
      pose: (x, y, psi) at the slot's start [m, m, rad].
    Returns:
      ``(xy (n_points, 2) [m], t (n_points,) [m] arc length from the slot start, psi_end [rad])``.
    """
    x0, y0, psi0 = pose
    ends = jnp.cumsum(lengths)
    starts = ends - lengths
    total = ends[-1]
    n_fine = (n_points - 1) * substeps
    h = total / n_fine

    slope = (kappa1 - kappa0) / jnp.maximum(lengths, 1e-6)

    def heading(t):
        # psi0 + sum over pieces of the integral of kappa over the part of the piece before t (no gathers).
        tau = jnp.clip(t[:, None] - starts[None, :], 0.0, lengths[None, :])
        return psi0 + jnp.sum(kappa0[None, :] * tau + 0.5 * slope[None, :] * tau * tau, axis=1)

    # Step boundaries and midpoints, in one evaluation: t = 0, h/2, h, 3h/2, ...
    psi = heading(jnp.arange(2 * n_fine + 1) * (0.5 * h))
    edge, mid = psi[0::2], psi[1::2]
    chord = h * jnp.sinc(jnp.diff(edge) / (2.0 * math.pi))
    x = x0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(chord * jnp.cos(mid))])
    y = y0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(chord * jnp.sin(mid))])
    t = jnp.arange(n_points) * (h * substeps)
    return jnp.stack([x[::substeps], y[::substeps]], axis=-1), t, edge[-1]


def _segments(xy, s_xy):
    """Segments between consecutive points xy (k, 2) at arc s_xy (k,): start (k-1, 2), direction (k-1, 2),
    1 / squared length (k-1,) and the arc length at the segment's end (k-1,)."""
    ab = xy[1:] - xy[:-1]
    return xy[:-1], ab, 1.0 / jnp.maximum(jnp.sum(ab * ab, -1), 1e-6), s_xy[1:]


def _too_close(q, s_q, segments, min_sep, need):
    """Whether any query point q (m, 2) at arc s_q (m,) comes within ``need`` [m] of a segment (see
    :func:`_segments`) that ends more than ``min_sep`` [m] of arc before it. Returns a bool scalar.

    (A boolean any-reduction: XLA's CPU backend vectorises it several times better than a float min.)"""
    # Materialise the inputs: otherwise XLA fuses their producers (trig, cumsums) into the pairwise loop.
    q, s_q, (a, ab, inv_len2, s_seg) = jax.lax.optimization_barrier((q, s_q, segments))
    aq_x = q[:, None, 0] - a[None, :, 0]
    aq_y = q[:, None, 1] - a[None, :, 1]
    frac = jnp.clip((aq_x * ab[None, :, 0] + aq_y * ab[None, :, 1]) * inv_len2[None, :], 0.0, 1.0)
    dx = aq_x - frac * ab[None, :, 0]
    dy = aq_y - frac * ab[None, :, 1]
    far = (s_q[:, None] - s_seg[None, :]) > min_sep
    return jnp.any(far & (dx * dx + dy * dy < need * need))


def sample_slots(uniforms, cfg: TrackGenConfig, r_min, w_max):
    """Draw ``cfg.n_slots`` primitives with a self-avoiding, heading-biased ``lax.scan``.

    Per slot, ``layout_proposals`` random (type, sizes) proposals are each laid out in both mirror images
    (:func:`slot_geometry`, ``layout_points`` points). An option is *safe* when its points, and a straight
    probe of ``layout_probe`` metres past its exit, keep ``2 w_max + overlap_clearance + layout_buffer`` from
    the centre line so far and from the option itself, over pairs more than ``min_arc_separation`` apart in
    arc length. The first proposal with a safe direction is taken (the first proposal if none has one); if
    both its directions are safe (or neither), the one that brings the heading back toward 0 is preferred
    with probability ``0.5 + (heading_bias - 0.5) * min(1, advantage / heading_bias_scale_deg)``, the
    advantage being how much less the worst ``|psi|`` reached in the slot is.

    Args:
      uniforms: (n_slots, layout_proposals, 10) uniforms in [0, 1) (:func:`slot_uniforms_shape`).
      r_min: smallest admissible radius for this track [m] (max half-width + radius margin), scalar.
      w_max: largest half-width of this track [m], scalar.
    Returns:
      ``(types (n_slots,) int32, lengths, kappa0, kappa1)``, the latter (n_slots * 8,) piece lengths [m] and
      curvatures at the start and end of each piece [1/m].
    """
    tables = {k: jnp.asarray(v) for k, v in cfg.turn_tables().items()}
    weights = np.asarray(cfg.primitive_weights, np.float64)
    # Inverse-CDF sampling of the type from one uniform (all randomness is one draw, see below).
    cdf = jnp.asarray(np.cumsum(weights / weights.sum())[:-1], jnp.float32)
    scale = math.radians(cfg.heading_bias_scale_deg)
    m = cfg.layout_points
    need = 2.0 * w_max + cfg.overlap_clearance + cfg.layout_buffer
    far_away = 1e6

    def layout(pose, s0, hist_xy, hist_s, history, pieces):
        xy, t, psi_end = slot_geometry(*pieces, pose, m)
        s_xy = s0 + t
        probe = jnp.stack(
            [xy[-1], xy[-1] + cfg.layout_probe * jnp.stack([jnp.cos(psi_end), jnp.sin(psi_end)])]
        )
        # The slot against the earlier slots and against itself (a hairpin's exit vs its entry); the probe
        # (one segment) against the points of both. Arc lengths are negated for the probe so that "far"
        # still means "the probe starts more than min_arc_separation after the point".
        sep = cfg.min_arc_separation
        all_xy, all_s = jnp.concatenate([hist_xy, xy]), jnp.concatenate([hist_s, s_xy])
        probe_seg = _segments(probe, -jnp.stack([s_xy[-1], s_xy[-1]]))
        close = (
            _too_close(xy, s_xy, history, sep, need)
            | _too_close(xy, s_xy, _segments(xy, s_xy), sep, need)
            | _too_close(all_xy, -all_s, probe_seg, sep, need)
        )
        return ~close, xy, s_xy, psi_end, t[-1]

    def step(carry, inputs):
        x, y, psi, s0, hist_xy, hist_s = carry
        slot, uniforms = inputs  # (layout_proposals, 8 + 2): sizes, type, heading coin
        u = uniforms[:, :PIECES_PER_SLOT]
        ty = jnp.sum(uniforms[:, PIECES_PER_SLOT, None] >= cdf[None, :], axis=1).astype(jnp.int32)
        net, ang_a = jax.vmap(lambda t_, u_: _net_heading(tables, t_, u_))(ty, u)
        signs = jnp.array([1.0, -1.0])
        # Options (n_prop, 2): every proposal in both mirror images.
        pieces = jax.vmap(
            lambda t_, u_: jax.vmap(lambda sg: _slot_pieces(tables, t_, u_, sg, r_min, cfg.ds))(signs)
        )(ty, u)
        history = _segments(hist_xy, hist_s)
        safe, xy, st, psi_end, length = jax.vmap(
            jax.vmap(lambda pc: layout((x, y, psi), s0, hist_xy, hist_s, history, pc))
        )(pieces)
        # Heading preference: the worst |heading| reached during the slot (after turn A and at its end).
        cost = jnp.maximum(jnp.abs(psi + signs * ang_a[:, None]), jnp.abs(psi + signs * net[:, None]))
        strength = jnp.clip(jnp.abs(cost[:, 0] - cost[:, 1]) / scale, 0.0, 1.0)
        p_pref = 0.5 + (cfg.heading_bias - 0.5) * strength
        left_by_heading = (cost[:, 0] <= cost[:, 1]) == (uniforms[:, PIECES_PER_SLOT + 1] < p_pref)
        # Per proposal: the safe direction, or the heading's choice if both or neither are safe; then the
        # first proposal with a safe direction (the first proposal if none has one).
        left = jnp.where(safe[:, 0] == safe[:, 1], left_by_heading, safe[:, 0])
        p = jnp.argmax(jnp.any(safe, axis=1))
        q = jnp.where(left[p], 0, 1)
        sel = lambda a: a[p, q]  # noqa: E731
        xy_sel, st_sel = sel(xy), sel(st)
        hist_xy = jax.lax.dynamic_update_slice(hist_xy, xy_sel, (slot * m, 0))
        hist_s = jax.lax.dynamic_update_slice(hist_s, st_sel, (slot * m,))
        lengths, kappa0, kappa1 = jax.tree_util.tree_map(sel, pieces)
        carry = (xy_sel[-1, 0], xy_sel[-1, 1], sel(psi_end), s0 + sel(length), hist_xy, hist_s)
        return carry, (ty[p].astype(jnp.int32), lengths, kappa0, kappa1)

    n_hist = cfg.n_slots * m
    hist_xy = jnp.full((n_hist, 2), far_away, jnp.float32)
    hist_s = jnp.full((n_hist,), jnp.inf, jnp.float32)  # unfilled points are never "far" in arc
    carry0 = (jnp.float32(0.0), jnp.float32(0.0), jnp.float32(0.0), jnp.float32(0.0), hist_xy, hist_s)
    xs = (jnp.arange(cfg.n_slots), uniforms)
    _, (types, lengths, kappa0, kappa1) = jax.lax.scan(step, carry0, xs)
    return types, lengths.reshape(-1), kappa0.reshape(-1), kappa1.reshape(-1)


def kappa_on_grid(lengths, kappa0, kappa1, cfg: TrackGenConfig):
    """Evaluate the piecewise-linear curvature profile at ``s_i = i ds``, padding with a straight.

    Args:
      lengths, kappa0, kappa1: (p,) piece lengths [m] and curvatures at each piece's start and end [1/m].
    Returns:
      kappa (n_samples,) [1/m] and the arc length at which each piece starts, (p,) [m].
    """
    ends = jnp.cumsum(lengths)
    starts = ends - lengths
    n = cfg.n_samples
    s = jnp.arange(n, dtype=jnp.float32) * cfg.ds
    # Index of the piece holding s_i = number of piece ends <= s_i, i.e. searchsorted(ends, s, "right"),
    # done as a histogram of each end's first sample i with s_i >= end plus a cumsum (O(n + p), cheaper on
    # CPU than n binary searches). The piece found has positive length, so zero-length pieces are never
    # selected; past the last end the index is p, the padding straight.
    first = jnp.ceil(ends / cfg.ds).astype(jnp.int32)
    first = jnp.where(first * cfg.ds < ends, first + 1, first)  # round-off either way
    first = jnp.where((first - 1) * cfg.ds >= ends, first - 1, first)
    idx = jnp.cumsum(jnp.zeros(n + 1, jnp.int32).at[jnp.clip(first, 0, n)].add(1))[:n]
    p = lengths.shape[0]
    inside = idx < p
    j = jnp.minimum(idx, p - 1)
    frac = jnp.clip((s - starts[j]) / jnp.maximum(lengths[j], 1e-6), 0.0, 1.0)
    kappa = kappa0[j] + (kappa1[j] - kappa0[j]) * frac
    return jnp.where(inside, kappa, 0.0), starts


def fallback_kappa(cfg: TrackGenConfig):
    """The deterministic fallback's slots: ``[straight, +theta curve], [straight, -theta curve], ...``.

    Every slot is a large curve of radius ``fallback_radius`` and angle ``theta = fallback_angle_deg``
    after a ``fallback_straight``, alternating in direction, so the heading stays in ``[0, theta]`` with
    ``theta < 90 deg``: ``dx/ds >= cos theta`` and two centre-line points ``Delta s`` apart are at least
    ``cos(theta) Delta s`` apart. ``TrackGenConfig`` checks that this exceeds ``2 w_max + overlap_clearance``
    for every pair the overlap test compares (``Delta s > min_arc_separation``), and that
    ``fallback_radius >= w_max + radius_margin``: the fallback always passes :func:`validate`, whatever
    the widths (within ``half_width_range``).

    Returns:
      ``(types (n_slots,), lengths, kappa0, kappa1)`` as :func:`sample_slots` (slots that the track does not
      reach have length 0; if ``n_slots`` curves do not cover the track, the padding straight does).
    """
    angle = math.radians(cfg.fallback_angle_deg)
    n = cfg.n_slots
    signs = jnp.where(jnp.arange(n) % 2 == 0, 1.0, -1.0)
    la, ka0, ka1 = jax.vmap(_turn_pieces, in_axes=(None, None, None, 0, None))(
        cfg.fallback_radius, angle, cfg.fallback_ramp, signs, cfg.ds
    )
    z1, z4 = jnp.zeros((n, 1), jnp.float32), jnp.zeros((n, 4), jnp.float32)
    straight = jnp.full((n, 1), _snap(cfg.fallback_straight, cfg.ds), jnp.float32)
    lengths = jnp.concatenate([straight, la, z4], axis=1)
    # Slots that start past the end of the track are empty.
    slot_start = jnp.cumsum(jnp.sum(lengths, axis=1)) - jnp.sum(lengths, axis=1)
    lengths = jnp.where((slot_start < cfg.length)[:, None], lengths, 0.0)
    kappa0 = jnp.concatenate([z1, ka0, z4], axis=1)
    kappa1 = jnp.concatenate([z1, ka1, z4], axis=1)
    types = jnp.full((n,), LARGE_CURVE, jnp.int32)
    return types, lengths.reshape(-1), kappa0.reshape(-1), kappa1.reshape(-1)


# --------------------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------------------


def _subsample(cfg: TrackGenConfig, n: int, ds: float):
    """Static subsample indices (m,) of the overlap check, ``ceil(overlap_stride / ds)`` samples apart plus
    the last sample, and that stride in samples."""
    stride = max(int(math.ceil(cfg.overlap_stride / ds - 1e-9)), 1)
    idx = np.arange(0, n, stride)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx.astype(np.int32), stride


def _take_subsample(v, idx, stride):
    """``v[idx]`` for :func:`_subsample`'s indices as a strided slice (a gather here would be fused into
    the pairwise loop and recomputed per pair). Materialised with an optimisation barrier."""
    out = v[::stride]
    if len(idx) > out.shape[-1]:
        out = jnp.concatenate([out, v[-1:]])
    return jax.lax.optimization_barrier(out)


def validate(track: track_lib.Track, cfg: TrackGenConfig):
    """Whether a (single, open) track is drivable and does not overlap itself; jittable, returns a bool scalar.

    Two checks:

    * radius: ``|kappa_i| (w_inner,i + radius_margin) <= 1`` at every sample, with ``w_inner`` the half-width
      on the inside of the bend (left for ``kappa > 0``);
    * overlap: for all pairs of centre-line points subsampled every ``overlap_stride`` metres whose arc
      separation exceeds ``cfg.min_arc_separation``, the centre-line distance exceeds
      ``w_i + w_j + overlap_clearance``, with ``w`` the larger of both sides' half-widths within one stride.
    """
    if track.closed:
        raise ValueError(
            f"trackgen.validate: track {track.name!r} is closed; the overlap check is for open tracks "
            "(arc separation is not wrapped)"
        )
    with jax.named_scope("trackgen_validate"):
        w_inner = jnp.where(track.kappa > 0, track.w_left, track.w_right)
        ok_radius = jnp.all(jnp.abs(track.kappa) * (w_inner + cfg.radius_margin) <= 1.0 + _RADIUS_RTOL)

        idx, stride = _subsample(cfg, track.n, track.ds)
        w_side = jnp.maximum(track.w_left, track.w_right)
        # Max over +-stride samples: the subsampled width bounds the width between subsamples.
        w_env = jax.lax.reduce_window(w_side, -jnp.inf, jax.lax.max, (2 * stride + 1,), (1,), "SAME")
        x, y, w = (_take_subsample(v, idx, stride) for v in (track.x, track.y, w_env))
        s = idx * track.ds

        def overlaps(a, b):
            # Pairs (i in a, j in b) with s_j - s_i > min_arc_separation (a static mask).
            far = jnp.asarray((s[b][None, :] - s[a][:, None]) > cfg.min_arc_separation)
            d2 = (x[a][:, None] - x[b][None, :]) ** 2 + (y[a][:, None] - y[b][None, :]) ** 2
            need = w[a][:, None] + w[b][None, :] + cfg.overlap_clearance
            return jnp.any(far & (d2 <= need * need))

        # The upper triangle of the pair matrix as three blocks, half the work of the full square.
        h = (len(idx) + 1) // 2
        lo, hi = slice(0, h), slice(h, len(idx))
        ok_overlap = ~(overlaps(lo, hi) | overlaps(lo, lo) | overlaps(hi, hi))
        return ok_radius & ok_overlap


# --------------------------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------------------------


def _build(types, lengths, kappa0, kappa1, w_left, w_right, cfg: TrackGenConfig):
    """Track and per-slot info from a slot list (as :func:`sample_slots` returns it): ``(Track, slots)``
    with ``slots`` = ``slot_types``, the slots' arc-length spans ``slot_start``, ``slot_end`` (n_slots,) [m]
    and the curvature pieces ``piece_lengths``, ``piece_kappa0``, ``piece_kappa1`` (n_slots * 8,)."""
    kappa, starts = kappa_on_grid(lengths, kappa0, kappa1, cfg)
    track = track_lib.from_curvature(kappa, cfg.ds, w_left, w_right, name="procedural")
    n = types.shape[0]
    slot_start = starts.reshape(n, -1)[:, 0]
    slot_end = slot_start + jnp.sum(lengths.reshape(n, -1), axis=1)
    return track, {
        "slot_types": types,
        "slot_start": slot_start,
        "slot_end": slot_end,
        "piece_lengths": lengths,
        "piece_kappa0": kappa0,
        "piece_kappa1": kappa1,
    }


def _candidate(uniforms, w_left, w_right, cfg: TrackGenConfig):
    w_max = jnp.maximum(jnp.max(w_left), jnp.max(w_right))
    types, lengths, kappa0, kappa1 = sample_slots(uniforms, cfg, w_max + cfg.radius_margin, w_max)
    return _build(types, lengths, kappa0, kappa1, w_left, w_right, cfg)


def select(valid, tracks, slots, fallback_track, fallback_slots, cfg: TrackGenConfig):
    """Rejection sampling's choice: the first valid candidate, else the fallback.

    Args:
      valid: (K,) bool, :func:`validate` of each candidate.
      tracks, slots: the K candidates (leaves with a leading K axis) and their slot dicts (see ``_build``).
      fallback_track, fallback_slots: the fallback, unbatched.
    Returns:
      ``(track, info)`` as :func:`generate_with_info`.
    """
    first = jnp.argmax(valid)
    any_valid = jnp.any(valid)
    pick = lambda leaf, fb: jnp.where(any_valid, leaf[first], fb)  # noqa: E731
    track = jax.tree_util.tree_map(pick, tracks, fallback_track)
    info = jax.tree_util.tree_map(pick, slots, fallback_slots)
    info["slot_used"] = info["slot_start"] < cfg.length
    hits = (info["slot_types"][:, None] == jnp.arange(N_PRIMITIVES)) & info["slot_used"][:, None]
    info["primitive_counts"] = jnp.sum(hits, axis=0).astype(jnp.int32)
    info["n_rejected"] = jnp.where(any_valid, first, valid.shape[0]).astype(jnp.int32)
    info["fallback"] = ~any_valid
    return track, info


def generate_with_info(key, cfg: TrackGenConfig):
    """One valid procedural track and how it was drawn (single key; vmap for batches).

    Args:
      key: a PRNG key.
      cfg: the generator configuration (static).
    Returns:
      ``(track, info)``: an open :class:`~jaxrace.track.Track` with (n_samples,) leaves, and a dict of

      * ``slot_types`` (n_slots,) int32: indices into :data:`PRIMITIVES`;
      * ``slot_start``, ``slot_end`` (n_slots,) float32: each slot's arc-length span [m] (may lie past the
        track's end);
      * ``slot_used`` (n_slots,) bool: the slot starts on the track (``slot_start < length``);
      * ``primitive_counts`` (N_PRIMITIVES,) int32: used slots per type;
      * ``piece_lengths``, ``piece_kappa0``, ``piece_kappa1`` (n_slots * 8,) float32: the analytic
        curvature profile, ``kappa_on_grid(piece_lengths, piece_kappa0, piece_kappa1, cfg)[0]`` is
        ``track.kappa``;
      * ``n_rejected`` int32: invalid candidates before the chosen one (``n_candidates`` on fallback);
      * ``fallback`` bool: no candidate was valid and the fallback (:func:`fallback_kappa`) was returned;
        the slot and piece fields then describe it.
    """
    with jax.named_scope("trackgen_generate"):
        u_width, u_cand = draw_uniforms(key, cfg)
        w_left, w_right = sample_widths(u_width, cfg)
        tracks, slots = jax.vmap(lambda u: _candidate(u, w_left, w_right, cfg))(u_cand)
        valid = jax.vmap(lambda t: validate(t, cfg))(tracks)
        fallback_track, fallback_slots = _build(*fallback_kappa(cfg), w_left, w_right, cfg)
        return select(valid, tracks, slots, fallback_track, fallback_slots, cfg)


def generate(key, cfg: TrackGenConfig) -> track_lib.Track:
    """One valid procedural track (see :func:`generate_with_info`); leaves of shape (n_samples,)."""
    return generate_with_info(key, cfg)[0]


@functools.partial(jax.jit, static_argnames=("cfg", "with_info"))
def generate_batch(keys, cfg: TrackGenConfig, with_info: bool = False):
    """``jax.vmap`` of :func:`generate` (or, ``with_info``, of :func:`generate_with_info`) over keys (B,):
    a Track with (B, n_samples) leaves (and info with a leading B axis). Jitted, ``cfg`` and ``with_info``
    static, so it compiles once per (B, cfg, with_info). A first batch of 64 from a cold start takes 11 s;
    without the jit it took 31 s, most of it dispatching the generator's operations one by one."""
    fn = generate_with_info if with_info else generate
    return jax.vmap(lambda k: fn(k, cfg))(keys)


def make_batch_fn(cfg: TrackGenConfig, with_info: bool = True):
    """``keys (B,) -> (Track, info)`` (just the Track unless ``with_info``): :func:`generate_batch` with the
    configuration bound; compiles once per B."""
    return functools.partial(generate_batch, cfg=cfg, with_info=with_info)


def benchmark(cfg: TrackGenConfig, batch: int = 1024, repeats: int = 5, seed: int = 0) -> dict:
    """Tracks per second of a jitted batch of ``batch`` keys after compilation (median of ``repeats``)."""
    fn = make_batch_fn(cfg)
    keys = jax.random.split(jax.random.key(seed), batch)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(keys))
    compile_s = time.perf_counter() - t0
    times, cpu_times = [], []
    for r in range(repeats):
        keys = jax.random.split(jax.random.key(seed + 1 + r), batch)
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(keys))
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    med = float(np.median(times))
    return {
        "batch": batch,
        "compile_s": compile_s,
        "median_s": med,
        # Process CPU time per batch: on a shared machine a steadier measure of the work than wall time.
        "median_cpu_s": float(np.median(cpu_times)),
        "tracks_per_s": batch / med,
        "fallback_rate": float(np.mean(np.asarray(out[1]["fallback"]))),
        "device": str(jax.devices()[0]),
    }

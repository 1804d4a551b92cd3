"""Race tracks as pytrees, and the Frenet frame of their centre line — the paper's eq. (5)–(6).

Conventions (fixed project-wide):

* ``s`` is arc length along the centre line [m], ``s in [0, length)`` on a closed track (wrapped) and
  ``[0, length]`` on an open one (clipped).
* ``n(s) = [-sin psi_c, cos psi_c]`` is the unit normal to the **left** of the direction of travel, and
  ``d`` is the signed lateral offset along it, **positive to the left**. (The paper defines ``n`` to the left
  but calls ``d`` "positive to the right"; we keep its ``n`` and make ``d`` consistent with it.)
* ``kappa > 0`` is a left-hand (counter-clockwise) bend, ``w_left``/``w_right`` are the distances from the
  centre line to the left and right track edges [m], both positive.
* ``dpsi = wrap(psi - psi_c(s))`` is the heading error, in [-pi, pi).

Samples are uniform in arc length with spacing ``ds`` (about 1 m). Between samples the centre line is the
cubic Hermite curve through the sample points and unit tangents, heading and curvature are linear, so all
maps are continuous and differentiable in ``s`` and ``d``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

TWO_PI = 2.0 * math.pi


@struct.dataclass
class Track:
    """A centre line sampled uniformly in arc length, with half-widths (a pytree; vmappable over tracks).

    Attributes:
      x, y: centre-line positions [m], shape (n,).
      psi: centre-line heading psi_c(s) [rad], unwrapped (continuous), shape (n,).
      kappa: centre-line curvature d psi_c / ds [1/m], + for left bends, shape (n,).
      w_left, w_right: distances from the centre line to the left / right edge [m], > 0, shape (n,).
      length: total arc length [m]; on a closed track the loop length (sample i sits at ``s = i * ds`` and
        the segment after the last sample closes the loop), on an open one ``(n - 1) * ds``.
      ds: sample spacing [m] (static).
      closed: whether the centre line is a loop (static).
      name: a label for messages and plots (static).
    """

    x: jax.Array
    y: jax.Array
    psi: jax.Array
    kappa: jax.Array
    w_left: jax.Array
    w_right: jax.Array
    length: jax.Array
    ds: float = struct.field(pytree_node=False)
    closed: bool = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False, default="track")

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.x.shape[-1]

    @property
    def s(self):
        """Arc length of each sample [m], shape (n,)."""
        return jnp.arange(self.n) * self.ds

    def to_numpy(self) -> Track:
        """The same track with NumPy float64 leaves (for plotting and file output)."""
        return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=np.float64), self)


def wrap_angle(a):
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % TWO_PI - math.pi


def wrap_s(track: Track, s):
    """Map arc length into the track's domain: modulo ``length`` if closed, clipped to [0, length] if open."""
    if track.closed:
        return jnp.mod(s, track.length)
    return jnp.clip(s, 0.0, track.length)


def delta_s(track: Track, s_a, s_b):
    """Signed arc-length difference ``s_a - s_b`` [m]; on a closed track wrapped to [-L/2, L/2) — the paper's
    ``wrap(.)`` in eq. (13)–(14)."""
    diff = s_a - s_b
    if track.closed:
        half = 0.5 * track.length
        diff = jnp.mod(diff + half, track.length) - half
    return diff


def _segment(track: Track, s):
    """Index ``i`` of the sample that starts the segment holding ``s`` and the local parameter u in [0, 1]."""
    s = wrap_s(track, s)
    f = s / track.ds
    i = jnp.floor(f).astype(jnp.int32)
    if track.closed:
        i = jnp.mod(i, track.n)
    else:
        i = jnp.clip(i, 0, track.n - 2)
    u = f - i
    if track.closed:
        # s == length up to round-off lands on the closing segment with u ~ 1.
        u = jnp.where(u > 1.0, u - track.n, u)
    return i, u


def _next(track: Track, i):
    return jnp.mod(i + 1, track.n) if track.closed else jnp.minimum(i + 1, track.n - 1)


def interp(track: Track, s) -> dict:
    """Centre-line quantities at arc length ``s`` (any shape).

    Returns a dict of arrays shaped like ``s``: ``x, y`` (cubic Hermite in position and unit tangent),
    ``psi`` (linear, unwrapped locally), ``kappa``, ``w_left``, ``w_right`` (linear).
    """
    with jax.named_scope("track_interp"):
        i, u = _segment(track, s)
        j = _next(track, i)
        h = track.ds
        # Indices are in range by construction (_segment, _next): one cached gather per array and end.
        at_i = lambda v: jnp.take(v, i, mode="clip")  # noqa: E731
        at_j = lambda v: jnp.take(v, j, mode="clip")  # noqa: E731
        psi_i = at_i(track.psi)
        dpsi = wrap_angle(at_j(track.psi) - psi_i)
        u2, u3 = u * u, u * u * u
        h00, h10, h01, h11 = 2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2
        x = (
            h00 * at_i(track.x)
            + h10 * h * jnp.cos(psi_i)
            + h01 * at_j(track.x)
            + h11 * h * jnp.cos(psi_i + dpsi)
        )
        y = (
            h00 * at_i(track.y)
            + h10 * h * jnp.sin(psi_i)
            + h01 * at_j(track.y)
            + h11 * h * jnp.sin(psi_i + dpsi)
        )

        def lin(v):
            vi = at_i(v)
            return vi + u * (at_j(v) - vi)

        return {
            "x": x,
            "y": y,
            "psi": psi_i + u * dpsi,
            "kappa": lin(track.kappa),
            "w_left": lin(track.w_left),
            "w_right": lin(track.w_right),
        }


def frenet_to_cartesian(track: Track, s, d):
    """Seed eq. (6): ``[X, Y] = [X_c(s), Y_c(s)] + d n(s)`` with ``n`` the left normal. Returns ``(X, Y)``."""
    c = interp(track, s)
    return c["x"] - d * jnp.sin(c["psi"]), c["y"] + d * jnp.cos(c["psi"])


def _nearest_sample(track: Track, px, py, s_guess, window: int | None):
    """Index of the sample nearest to (px, py): among all samples, or among ``2 * window + 1`` around
    ``s_guess`` (O(window), so a track that passes near itself is never confused)."""
    if s_guess is None or window is None:
        d2 = (track.x - px[..., None]) ** 2 + (track.y - py[..., None]) ** 2
        return jnp.argmin(d2, axis=-1)
    i0 = jnp.round(wrap_s(track, s_guess) / track.ds).astype(jnp.int32)
    offsets = jnp.arange(-window, window + 1)
    idx = i0[..., None] + offsets
    idx = jnp.mod(idx, track.n) if track.closed else jnp.clip(idx, 0, track.n - 1)
    d2 = (track.x[idx] - px[..., None]) ** 2 + (track.y[idx] - py[..., None]) ** 2
    k = jnp.argmin(d2, axis=-1)
    return jnp.take_along_axis(idx, k[..., None], axis=-1)[..., 0]


def cartesian_to_frenet(track: Track, px, py, s_guess=None, window: int | None = 40, newton_iters: int = 4):
    """Project Cartesian points onto the centre line: ``(X, Y) -> (s, d)``, the inverse of eq. (6).

    A nearest-sample search (global when ``s_guess`` is None, else over ``window`` samples either side of
    ``s_guess``) followed by ``newton_iters`` Newton steps on the orthogonality condition
    ``(P - C(s)) . t(s) = 0``. The result is exact to round-off for points inside the curvature radius.

    Args:
      px, py: positions [m], any (matching) shape.
      s_guess: previous arc length of the same points [m], same shape, or None for a global search.
      window: half-width of the local search, in samples (static).
    Returns:
      ``(s, d)`` shaped like ``px``: arc length in the track's domain and left-positive lateral offset [m].
    """
    with jax.named_scope("cartesian_to_frenet"):
        px = jnp.asarray(px, dtype=track.x.dtype)
        py = jnp.asarray(py, dtype=track.x.dtype)
        if s_guess is not None:
            s_guess = jnp.broadcast_to(jnp.asarray(s_guess, px.dtype), px.shape)
        k = _nearest_sample(track, px, py, s_guess, window)
        s = k.astype(px.dtype) * track.ds
        for _ in range(newton_iters):
            c = interp(track, s)
            ex, ey = px - c["x"], py - c["y"]
            cos_p, sin_p = jnp.cos(c["psi"]), jnp.sin(c["psi"])
            g = ex * cos_p + ey * sin_p
            d = -ex * sin_p + ey * cos_p
            denom = jnp.maximum(1.0 - c["kappa"] * d, 0.1)
            step = jnp.clip(g / denom, -2.0 * track.ds, 2.0 * track.ds)
            s = wrap_s(track, s + step)
        c = interp(track, s)
        d = -(px - c["x"]) * jnp.sin(c["psi"]) + (py - c["y"]) * jnp.cos(c["psi"])
        return s, d


def frenet_state(track: Track, x, s_guess=None, window: int | None = 40) -> dict:
    """Frenet coordinates and velocities of vehicle states ``x`` (..., 8).

    Returns a dict shaped like ``x[..., 0]``: ``s, d`` [m], ``dpsi`` [rad] (heading error), ``v_s`` [m/s]
    (arc-length rate ``(vx cos dpsi - vy sin dpsi) / (1 - kappa d)``), ``v_d`` [m/s] (lateral rate
    ``vx sin dpsi + vy cos dpsi``), ``kappa`` [1/m], ``w_left``, ``w_right`` [m] at ``s``.
    """
    s, d = cartesian_to_frenet(track, x[..., 0], x[..., 1], s_guess, window)
    c = interp(track, s)
    dpsi = wrap_angle(x[..., 2] - c["psi"])
    vx, vy = x[..., 3], x[..., 4]
    v_along = vx * jnp.cos(dpsi) - vy * jnp.sin(dpsi)
    return {
        "s": s,
        "d": d,
        "dpsi": dpsi,
        "v_s": v_along / jnp.maximum(1.0 - c["kappa"] * d, 0.1),
        "v_d": vx * jnp.sin(dpsi) + vy * jnp.cos(dpsi),
        "kappa": c["kappa"],
        "w_left": c["w_left"],
        "w_right": c["w_right"],
    }


# --------------------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------------------


def from_curvature(kappa, ds: float, w_left, w_right, x0=0.0, y0=0.0, psi0=0.0, name="generated") -> Track:
    """An open track whose curvature profile is ``kappa`` (n,) [1/m], integrated from pose (x0, y0, psi0).

    Heading is the trapezoidal integral of curvature; positions integrate the unit tangent with the
    midpoint heading of each step, which is exact for arcs of constant curvature. JAX-traceable (used by
    the procedural generator under ``jit``/``vmap``).
    """
    kappa = jnp.asarray(kappa)
    dpsi = 0.5 * (kappa[1:] + kappa[:-1]) * ds
    psi = psi0 + jnp.concatenate([jnp.zeros(1, kappa.dtype), jnp.cumsum(dpsi)])
    psi_mid = 0.5 * (psi[1:] + psi[:-1])
    # Chord of an arc of turning angle a and length ds is ds * sinc(a / 2) along the mid heading.
    chord = ds * jnp.sinc(dpsi / (2.0 * math.pi))
    x = x0 + jnp.concatenate([jnp.zeros(1, kappa.dtype), jnp.cumsum(chord * jnp.cos(psi_mid))])
    y = y0 + jnp.concatenate([jnp.zeros(1, kappa.dtype), jnp.cumsum(chord * jnp.sin(psi_mid))])
    n = kappa.shape[-1]
    return Track(
        x=x,
        y=y,
        psi=psi,
        kappa=kappa,
        w_left=jnp.broadcast_to(jnp.asarray(w_left, kappa.dtype), (n,)),
        w_right=jnp.broadcast_to(jnp.asarray(w_right, kappa.dtype), (n,)),
        length=jnp.asarray((n - 1) * ds, kappa.dtype),
        ds=float(ds),
        closed=False,
        name=name,
    )


def from_centerline(
    x, y, w_right, w_left, closed: bool = True, ds: float = 1.0, smoothing: float = 0.0, name: str = "track"
) -> Track:
    """Resample a centre line given as points (e.g. a TUMFTM CSV) uniformly in arc length (NumPy, float64).

    A cubic spline (periodic when ``closed``) through the points, parameterised by chord length, is
    re-parameterised by its true arc length; heading and curvature come from its analytic derivatives;
    widths are interpolated linearly in the original chord parameter.

    Args:
      x, y: centre-line points [m], shape (m,); for closed tracks the first point is not repeated.
      w_right, w_left: half-widths to the right / left at each point [m], shape (m,).
      ds: target spacing [m]; the exact spacing is ``length / round(length / ds)`` on closed tracks.
      smoothing: if > 0, a smoothing spline (scipy ``splprep`` with ``s = smoothing * m``) replaces the
        interpolating one, for noisy measured centre lines.
    """
    from scipy import interpolate

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    w_right, w_left = np.asarray(w_right, np.float64), np.asarray(w_left, np.float64)
    if closed:
        xs, ys = np.append(x, x[0]), np.append(y, y[0])
        wr, wl = np.append(w_right, w_right[0]), np.append(w_left, w_left[0])
    else:
        xs, ys, wr, wl = x, y, w_right, w_left
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
    if smoothing > 0:
        tck, _ = interpolate.splprep([xs, ys], u=chord, s=smoothing * len(xs), per=int(closed), k=3)

        def ev(t, der=0):
            out = interpolate.splev(t, tck, der=der)
            return np.asarray(out[0]), np.asarray(out[1])
    else:
        bc = "periodic" if closed else "not-a-knot"
        sx, sy = (
            interpolate.CubicSpline(chord, xs, bc_type=bc),
            interpolate.CubicSpline(chord, ys, bc_type=bc),
        )

        def ev(t, der=0):
            return sx(t, der), sy(t, der)

    # Arc length of the spline as a function of its parameter, by dense Gauss-free trapezoid integration.
    t_dense = np.linspace(0.0, chord[-1], 20 * len(xs) + 1)
    dx, dy = ev(t_dense, 1)
    speed = np.hypot(dx, dy)
    arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t_dense))])
    total = arc[-1]
    if closed:
        n = max(int(round(total / ds)), 8)
        ds_exact = total / n
        s_new = np.arange(n) * ds_exact
    else:
        n = max(int(round(total / ds)), 1) + 1
        ds_exact = total / (n - 1)
        s_new = np.arange(n) * ds_exact
    t_new = np.interp(s_new, arc, t_dense)
    px, py = ev(t_new)
    d1x, d1y = ev(t_new, 1)
    d2x, d2y = ev(t_new, 2)
    psi = np.unwrap(np.arctan2(d1y, d1x))
    kappa = (d1x * d2y - d1y * d2x) / np.hypot(d1x, d1y) ** 3
    return Track(
        x=jnp.asarray(px),
        y=jnp.asarray(py),
        psi=jnp.asarray(psi),
        kappa=jnp.asarray(kappa),
        w_left=jnp.asarray(np.interp(t_new, chord, wl)),
        w_right=jnp.asarray(np.interp(t_new, chord, wr)),
        length=jnp.asarray(total if closed else (n - 1) * ds_exact),
        ds=float(ds_exact),
        closed=closed,
        name=name,
    )

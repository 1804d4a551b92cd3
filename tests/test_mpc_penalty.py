"""The avoidance penalty's smoothed hinge: analytic values, C2 continuity, the bound on its change, and the
agreement of the residual form with the penalty on every backend."""

import casadi as ca
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxrace import backend, mpc

DELTAS = (0.02, 0.05, 0.2)


def _h(z, delta):
    return mpc.smooth_hinge_sq(z, delta, backend.JAX)


@pytest.mark.parametrize("delta", DELTAS)
def test_smooth_hinge_matches_its_pieces(delta):
    with jax.enable_x64(True):
        z = jnp.linspace(-3 * delta, 3 * delta, 601)
        want = np.where(
            z <= -delta,
            0.0,
            np.where(z < delta, (z + delta) ** 3 / (6 * delta), z**2 + delta**2 / 3),
        )
        np.testing.assert_allclose(_h(z, delta), want, rtol=1e-12, atol=1e-15)
        # never below the hinge, at most delta^2 / 3 above it
        gap = np.asarray(_h(z, delta)) - np.maximum(np.asarray(z), 0.0) ** 2
        assert gap.min() >= -1e-15 and gap.max() <= delta**2 / 3 + 1e-15


@pytest.mark.parametrize("delta", DELTAS)
def test_smooth_hinge_is_c2_with_the_hinges_slope_outside_the_band(delta):
    with jax.enable_x64(True):
        d1 = jax.vmap(jax.grad(lambda z: _h(z, delta)))
        d2 = jax.vmap(jax.grad(jax.grad(lambda z: _h(z, delta))))
        eps = 1e-9
        for edge in (-delta, delta):
            z = jnp.array([edge - eps, edge + eps])
            assert abs(float(jnp.diff(_h(z, delta))[0])) < 1e-8
            assert abs(float(jnp.diff(d1(z))[0])) < 1e-7
            assert abs(float(jnp.diff(d2(z))[0])) < 1e-6
        z = jnp.array([delta * 1.5, 1.0, 4.0])
        np.testing.assert_allclose(d1(z), 2 * z, rtol=1e-12)
        np.testing.assert_allclose(d2(z), 2.0, rtol=1e-12)
        # curvature rises linearly across the band, 0 below it
        z = jnp.array([-2 * delta, -delta / 2, 0.0, delta / 2])
        np.testing.assert_allclose(d2(z), [0.0, 0.5, 1.0, 1.5], atol=1e-12)


def test_zero_smoothing_is_the_hinge():
    z = np.linspace(-2.0, 2.0, 41)
    with jax.enable_x64(True):
        for xp in (backend.NUMPY, backend.JAX):
            np.testing.assert_array_equal(
                np.asarray(mpc.smooth_hinge_sq(z, 0.0, xp)), np.maximum(z, 0.0) ** 2
            )
            np.testing.assert_array_equal(np.asarray(mpc.smooth_hinge(z, 0.0, xp)), np.maximum(z, 0.0))


@pytest.mark.parametrize("delta", (0.0, 0.05))
def test_residual_squared_is_the_penalty_on_every_backend(delta):
    z = np.linspace(-0.3, 1.0, 131)
    want = mpc.smooth_hinge_sq(z, delta, backend.NUMPY)
    with jax.enable_x64(True):
        r_jax = np.asarray(mpc.smooth_hinge(jnp.asarray(z), delta, backend.JAX))
    zs = ca.SX.sym("z")
    f = ca.Function(
        "r",
        [zs],
        [mpc.smooth_hinge(zs, delta, backend.CASADI), mpc.smooth_hinge_sq(zs, delta, backend.CASADI)],
    )
    r_ca = np.array([float(f(v)[0]) for v in z])
    h_ca = np.array([float(f(v)[1]) for v in z])
    for r in (r_jax, r_ca, mpc.smooth_hinge(z, delta, backend.NUMPY)):
        np.testing.assert_allclose(r * r, want, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(h_ca, want, rtol=1e-12, atol=1e-15)


def test_avoidance_penalty_has_finite_derivatives_everywhere():
    """The JAX solvers differentiate the penalty twice and the exact MPC's Gauss-Newton Hessian the residual
    once: neither may produce a NaN far from, at, or inside the ellipse."""
    cfg = mpc.ego_config(avoid_smoothing=0.05)
    other = jnp.array([0.0, 0.0, 0.3, 1.0])
    with jax.enable_x64(True):
        pts = jnp.array([[30.0, 5.0], [7.0, 0.0], [6.9, 0.1], [3.0, 1.0], [0.0, 0.0], [0.1, -2.0]])
        pen = lambda p: mpc.avoidance_penalty(p[0], p[1], other, cfg, backend.JAX)  # noqa: E731
        res = lambda p: mpc.avoidance_residual(p[0], p[1], other, cfg, backend.JAX)  # noqa: E731
        for p in pts:
            assert np.all(np.isfinite(jax.hessian(pen)(p)))
            assert np.all(np.isfinite(jax.grad(res)(p)))
        np.testing.assert_allclose(jax.vmap(pen)(pts), jax.vmap(res)(pts) ** 2, rtol=1e-12, atol=1e-15)


def test_negative_smoothing_is_refused():
    with pytest.raises(ValueError, match="avoid_smoothing must be >= 0"):
        mpc.MPCConfig(avoid_smoothing=-0.1)

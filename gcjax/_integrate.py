"""Classic fourth-order Runge-Kutta step for pytrees (seed section 2: fixed-step RK4), and the cubic
Hermite interpolant of a step, on which events between steps (a maximum) are located."""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["rk4_step", "hermite", "hermite_value", "hermite_peak"]


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(derivative, state, dt, *, k1=None):
    """One classic RK4 step of d(state)/dt = derivative(state); returns (new_state, stage_derivatives).

    ``k1`` may be passed when the caller has already evaluated derivative(state). The four stage
    derivatives are returned so that callers can integrate side quantities with the same weights
    (k1 + 2 k2 + 2 k3 + k4) / 6.
    """
    k1 = derivative(state) if k1 is None else k1
    k2 = derivative(_axpy(0.5 * dt, k1, state))
    k3 = derivative(_axpy(0.5 * dt, k2, state))
    k4 = derivative(_axpy(dt, k3, state))
    increment = jax.tree_util.tree_map(lambda a, b, c, d: (a + 2.0 * b + 2.0 * c + d) / 6.0, k1, k2, k3, k4)
    return _axpy(dt, increment, state), (k1, k2, k3, k4)


def hermite(y0, d0, y1, d1, h):
    """Coefficients (c0, c1, c2, c3) of the cubic c0 + c1 s + c2 s^2 + c3 s^3, s = (t - t0)/h in [0, 1],
    matching values y and slopes dy/dt at both ends of a step of length h (fourth-order accurate)."""
    return y0, h * d0, 3.0 * (y1 - y0) - h * (2.0 * d0 + d1), 2.0 * (y0 - y1) + h * (d0 + d1)


def hermite_value(c, s):
    return c[0] + s * (c[1] + s * (c[2] + s * c[3]))


@jax.custom_jvp
def hermite_peak(y0, d0, y1, d1, h):
    """Elementwise maximum over a step of the Hermite cubic through (y0, d0) and (y1, d1), and the
    slope dy/dt there. Where the slope turns from rising (d0 > 0) to falling (d1 <= 0) the maximum is
    the one stationary point in the step, s* = 2 c1 / (-b + sqrt(b^2 - 4 a c1)) with a = 3 c3,
    b = 2 c2 (the cancellation-free root, valid for either sign of a and for a = 0), where the slope
    is zero; elsewhere it is the larger end.

    The root is taken of the slope polynomial scaled by its largest coefficient (s* does not change), and
    only where that coefficient exceeds sqrt(tiny) of the dtype (1.5e-154 in float64): the stationary
    point of a slope below that (a precursor overlap of ~1e-200 m) is the larger end to all digits, and
    its squares and their derivatives would underflow or overflow. Every primal and cotangent is finite
    for every finite input (guarded divisions and sqrt).

    Derivative (``custom_jvp``): the cubic's at the fixed s, sum_k s^k dc_k (the envelope theorem: at the
    stationary point dy/ds = 0; at an end, or an s clipped to [0, 1], s does not move), so the reverse pass
    does not differentiate the root: in a rollout's step it took 7 passes, each over ~75 arrays of the bonds'
    size (~45 ns a bond each, 2026-12-18)."""
    return _hermite_peak(y0, d0, y1, d1, h)[:2]


def _hermite_peak(y0, d0, y1, d1, h):
    """(peak, slope, interior, s, rising) of :func:`hermite_peak`."""
    c = hermite(y0, d0, y1, d1, h)
    a, b, q = 3.0 * c[3], 2.0 * c[2], c[1]
    scale = jnp.maximum(jnp.maximum(jnp.abs(a), jnp.abs(b)), jnp.abs(q))
    resolved = scale > jnp.sqrt(jnp.finfo(jnp.result_type(scale)).tiny)
    scale = jnp.where(resolved, scale, 1.0)
    a, b, q = a / scale, b / scale, q / scale
    disc = b * b - 4.0 * a * q
    root = jnp.where(disc > 0, jnp.sqrt(jnp.where(disc > 0, disc, 1.0)), 0.0)
    denominator = root - b
    interior = resolved & (d0 > 0) & (d1 <= 0) & (denominator > 0)
    s = jnp.clip(2.0 * q / jnp.where(interior, denominator, 1.0), 0.0, 1.0)
    rising = y1 >= y0
    peak = jnp.where(interior, hermite_value(c, s), jnp.where(rising, y1, y0))
    return peak, jnp.where(interior, 0.0, jnp.where(rising, d1, d0)), interior, s, rising


@hermite_peak.defjvp
def _hermite_peak_jvp(primals, tangents):
    y0, d0, y1, d1, h = primals
    ty0, td0, ty1, td1, th = tangents
    peak, slope, interior, s, rising = _hermite_peak(*primals)
    # the coefficients' tangents (hermite is linear in y0, d0, y1, d1 and in h)
    dc = (ty0, th * d0 + h * td0, 3.0 * (ty1 - ty0) - th * (2.0 * d0 + d1) - h * (2.0 * td0 + td1),
          2.0 * (ty0 - ty1) + th * (d0 + d1) + h * (td0 + td1))
    tangent_peak = jnp.where(interior, hermite_value(dc, s), jnp.where(rising, ty1, ty0))
    tangent_slope = jnp.where(interior, 0.0, jnp.where(rising, td1, td0))
    return (peak, slope), (jnp.broadcast_to(tangent_peak, peak.shape).astype(peak.dtype),
                           jnp.broadcast_to(tangent_slope, slope.shape).astype(slope.dtype))

"""Classic fourth-order Runge-Kutta step for pytrees (seed section 2: fixed-step RK4)."""

from __future__ import annotations

import jax

__all__ = ["rk4_step"]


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

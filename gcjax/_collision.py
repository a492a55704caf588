"""Head-on collision of two spheres, or of a sphere on a rigid flat, with the gcjax contact law and RK4.

The relative coordinate obeys m* d^2 delta/dt^2 = -F(delta; history) with m* = m1 m2 / (m1 + m2)
(sphere on a flat: m* = m and F_wall(delta_w) = F_pair(2 delta_w), PHYSICS.md section 1b). The
history (delta_max, F_max) is held fixed within an RK4 step and updated after it (DESIGN.md) with the
largest overlap within the step. Events between steps (maximum compression, separation) are located on
the cubic Hermite interpolant of (delta, d delta/dt) at the two ends of the step, which is
fourth-order accurate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._contact import (ContactLaw, contact_force, contact_parameters, hertz_force, loading_force, unloading_curve,
                       update_history)
from ._integrate import hermite, hermite_peak, hermite_value, rk4_step
from ._materials import Material, material, sphere_mass

__all__ = ["CollisionResult", "collide", "collision_observables", "hertz_contact_time"]

DEFAULT_RADIUS = 3.175e-3  # m, the seed's 6.35 mm spheres
STEPS_PER_CONTACT = 4000  # default dt = (estimated contact time) / 4000


class CollisionResult(NamedTuple):
    restitution: jnp.ndarray  # e = |outgoing relative speed| / incoming relative speed
    contact_time: jnp.ndarray  # s
    peak_force: jnp.ndarray  # N
    max_overlap: jnp.ndarray  # m (sphere-flat overlap for a wall collision)
    dt: jnp.ndarray  # s
    steps: jnp.ndarray  # RK4 steps taken


def hertz_contact_time(reduced_mass, hertz_coefficient, velocity):
    """Hertz collision time t_c = 3.21807 (m*/k_H)^(2/5) v^(-1/5), s (PHYSICS.md section 5)."""
    return 3.21807 * (reduced_mass / hertz_coefficient) ** 0.4 * velocity ** -0.2


def _crossing_on_step(c, level):
    """First s in [0, 1] where the cubic falls to ``level`` (bisection, 50 halvings)."""
    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        above = hermite_value(c, mid) > level
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, 50, halve, (jnp.zeros(()), jnp.ones(())))
    return 0.5 * (lo + hi)


def collide(material1: Material | str, material2: Material | str | None = None, *, velocity: float,
            radius1: float = DEFAULT_RADIUS, radius2: float | None = None, law: ContactLaw = ContactLaw(),
            wall: bool = False, dt: float | None = None, max_steps: int = 2_000_000) -> CollisionResult:
    """Head-on impact at relative approach speed ``velocity`` (m/s) of two spheres, or with ``wall=True``
    of a sphere of ``material1`` on a fixed rigid flat (``material2`` and ``radius2`` are then ignored).

    The default time step is the estimated contact time (Hertz t_c, and half the period of the linear
    regime, whichever is shorter) divided by 4000.
    """
    velocity = float(velocity)
    if not (math.isfinite(velocity) and velocity > 0):
        raise ValueError(f"velocity: got {velocity!r}; it must be a positive relative approach speed in m/s")
    mat1 = material(material1)
    mat2 = mat1 if (wall or material2 is None) else material(material2)
    radius2 = radius1 if (wall or radius2 is None) else radius2
    for name, r in (("radius1", radius1), ("radius2", radius2)):
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"{name}: got {r!r}; it must be a positive sphere radius in m")
    params = contact_parameters(mat1, mat2, radius1, radius2, constants=law.constants)
    m1, m2 = sphere_mass(float(mat1.density), radius1), sphere_mass(float(mat2.density), radius2)
    reduced_mass = m1 if wall else m1 * m2 / (m1 + m2)
    scale = 2.0 if wall else 1.0  # the pair overlap is 2 delta_w for a wall
    if dt is None:
        # a wall, m d2(delta_w)/dt2 = -F(2 delta_w), is the pair problem (m/2) d2(delta)/dt2 = -F(delta) at 2v
        effective_mass = reduced_mass / scale
        t_hertz = float(hertz_contact_time(effective_mass, params.hertz_coefficient, scale * velocity))
        t_linear = math.pi * math.sqrt(effective_mass / float(params.stiffness))
        dt = min(t_hertz, t_linear if law.kind == "plastic" else t_hertz) / STEPS_PER_CONTACT
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: got {dt!r}; it must be a positive time step in s")
    done, result = _collide(params, reduced_mass, velocity, dt, law, wall=wall, max_steps=max_steps)
    if not bool(done):
        raise RuntimeError(f"collide: the spheres had not separated after {int(result.steps)} steps of "
                           f"dt = {dt:.3g} s; raise max_steps")
    return result


def collision_observables(params, reduced_mass, velocity, dt, law: ContactLaw = ContactLaw(), *,
                          wall: bool = False, max_steps: int = 2_000_000):
    """Traceable core of :func:`collide` (differentiable in forward mode, e.g. ``jax.jacfwd``, with
    respect to the contact parameters, masses and speed). Returns ``(separated, CollisionResult)``."""
    scale = 2.0 if wall else 1.0

    def force(delta, history, rate):
        return contact_force(scale * delta, history[0], history[1], params, law, approach_speed=scale * rate)

    def derivative(history):
        return lambda y: (y[1], -force(y[0], history, y[1]) / reduced_mass)

    zero = jnp.zeros((), dtype=jnp.result_type(float))

    def cond(carry):
        return (~carry[3]) & (carry[0] < max_steps)

    def body(carry):
        step, y, history, done, peak_overlap, peak_force, contact_time, exit_speed = carry
        y_new, _ = rk4_step(derivative(history), y, dt)
        peak_force = jnp.maximum(peak_force, force(y_new[0], history, y_new[1]))
        # the history takes the largest overlap within the step (on the Hermite cubic), not the sample
        step_peak, peak_rate = hermite_peak(y[0], y[1], y_new[0], y_new[1], dt)
        if law.has_history:
            history = update_history(scale * step_peak, history[0], history[1], params, law,
                                     approach_speed=scale * peak_rate)
        peak_overlap = jnp.maximum(peak_overlap, step_peak)
        c = hermite(y[0], y[1], y_new[0], y_new[1], dt)
        # separation: the force is zero below max(delta_r, 0) of the final unloading curve
        release = _release_overlap(history, params, law) / scale
        separated = (y_new[1] < 0) & (y_new[0] <= release)
        t_sep = (step + _crossing_on_step(c, release)) * dt
        return (step + 1, y_new, history, separated, peak_overlap, peak_force,
                jnp.where(separated, t_sep, contact_time), jnp.where(separated, -y_new[1], exit_speed))

    init = (jnp.zeros((), jnp.int32), (zero, zero + velocity), (zero, zero), jnp.zeros((), bool),
            zero, zero, zero, zero)
    steps, _, _, done, peak_overlap, peak_force, contact_time, exit_speed = jax.lax.while_loop(cond, body, init)
    if not law.rate_dependent:  # the force is monotone in delta on loading: refine with the exact peak
        load = loading_force if law.kind == "plastic" else hertz_force
        peak_force = jnp.maximum(peak_force, load(scale * peak_overlap, params))
    return done, CollisionResult(exit_speed / velocity, contact_time, peak_force, peak_overlap,
                                 jnp.asarray(dt), steps)


_collide = jax.jit(collision_observables, static_argnames=("law", "wall", "max_steps"))


def _release_overlap(history, params, law):
    """Pair overlap below which the contact carries no force: max(delta_r, 0) (0 for Hertz)."""
    if not law.has_history:
        return jnp.zeros(())
    _, delta_r = unloading_curve(history[0], history[1], params, energy_guard=law.energy_guard)
    return jnp.maximum(delta_r, 0.0)

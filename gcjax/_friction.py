"""Friction, as an option: a Mindlin tangential spring with Coulomb sliding, and sphere rotations.

Each contact carries its tangential displacement xi (m, the slip of the partner's contact point relative to
the owner's, integrated with the state by RK4: d xi/dt = v_t, started at the contact's onset). With the unit normal
n from the owner to the partner, the overlap delta and the radii R as the lever arms to the contact point::

    v_rel = v_j - v_i - (R_i w_i + R_j w_j) x n,      v_t = v_rel - (v_rel . n) n
    F_t   = -k_t xi_t,  k_t = 8 G* a,  a = sqrt(r* delta)          (Mindlin 1949, no micro-slip)
    |F_t| <= mu F_n                                                 (Coulomb)
    1/G*  = (2 - nu_1)/G_1 + (2 - nu_2)/G_2,  G = E / (2 (1 + nu))

with xi_t = xi - (xi . n) n; F_t acts on the partner, -F_t on the owner, and both spheres feel the torque
-R (n x F_t) (w: angular velocities, I = 2/5 m R^2; the same lever arms in the velocity and the torque, so
the friction's power is the work rate of its forces and torques, and a sphere on a flat keeps its angular
momentum about the contact point). At the start of each step xi is returned to the tangent plane (keeping its
length, as LAMMPS does) and onto the Coulomb limit where the spring would exceed it (|xi| <= mu F_n / k_t:
sliding); where the spheres do not touch it is set to the value that reaches 0 at their contact's onset
(:func:`returned_slip`). These are the definitions of LAMMPS ``pair_style granular ... tangential mindlin``
and ``fix wall/gran`` without damping, except that its pair torque takes the lever arm R - delta/2 where its
velocity takes R (``Friction(torque_arm="lammps")`` does the same; the difference is O(delta/R), measured by
``gcjax friction``). a is the Hertz contact radius for either normal law (an approximation for the plastic
law, whose contact is wider), and F_n is the normal law's force.

A sphere on a rigid flat is written, like its normal force, as the pair with its mirror image (PHYSICS.md
section 1b): the pair slip is twice the sphere's (xi' = 2 xi), the pair overlap 2 delta_w, and the pair law's
k_t(2 delta_w) xi' is the Mindlin force of a sphere on a rigid flat, 8 G/(2 - nu) sqrt(R delta_w) xi.
"""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

__all__ = ["Friction", "effective_shear_modulus", "tangential_stiffness", "returned_slip", "ROTATIONAL_INERTIA"]

ROTATIONAL_INERTIA = 0.4  # I = 2/5 m R^2 of a solid sphere


@dataclasses.dataclass(frozen=True)
class Friction:
    """Tangential contact forces (Mindlin stiffness, Coulomb sliding) and sphere rotations; off by default.

    Attributes:
      coefficient: Coulomb friction coefficient mu between spheres (>= 0).
      flat_coefficient: mu between a sphere and a flat; None (default) uses ``coefficient``.
      torque_arm: ``"radius"`` (default): the torque of a sphere-sphere contact has the lever arm R, as its
        contact velocity (the friction's power is then the work rate of its forces and torques); ``"lammps"``:
        R - delta/2 in the torque, as LAMMPS's ``pair_style granular`` (not energy-consistent: for comparisons).
    """

    coefficient: float
    flat_coefficient: float | None = None
    torque_arm: str = "radius"

    def __post_init__(self):
        for field in ("coefficient", "flat_coefficient"):
            value = getattr(self, field)
            if field == "flat_coefficient" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value)
                                                                                      and value >= 0):
                raise ValueError(f"friction: {field} is {value!r}; it must be a finite number >= 0 "
                                 "(a Coulomb coefficient, e.g. 0.1 for steel on steel)")
        if self.torque_arm not in ("radius", "lammps"):
            raise ValueError(f"friction: torque_arm is {self.torque_arm!r}; use 'radius' (default) or 'lammps'")

    @property
    def flat(self) -> float:
        """mu between a sphere and a flat."""
        return self.coefficient if self.flat_coefficient is None else self.flat_coefficient


def effective_shear_modulus(e1, nu1, e2, nu2):
    """G* = [(2 - nu1)/G1 + (2 - nu2)/G2]^-1, G = E / (2 (1 + nu)), Pa (Mindlin's tangential compliance)."""
    return 1.0 / (2.0 * (2.0 - nu1) * (1.0 + nu1) / e1 + 2.0 * (2.0 - nu2) * (1.0 + nu2) / e2)


def _safe_sqrt(x):
    """sqrt(max(x, 0)) with a finite derivative at 0 (where the contact opens)."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def _safe_norm(x):
    """|x| over the last axis, with a finite derivative at x = 0."""
    return _safe_sqrt(jnp.sum(x * x, axis=-1))


def tangential_stiffness(overlap, shear_modulus, effective_radius):
    """k_t = 8 G* sqrt(r* delta) (N/m), 0 where the spheres do not touch."""
    return 8.0 * shear_modulus * _safe_sqrt(effective_radius * overlap)


def _tangent(vectors, normal):
    """The part of ``vectors`` (C, 3) normal to the unit ``normal`` (C, 3)."""
    return vectors - jnp.sum(vectors * normal, axis=-1, keepdims=True) * normal


def returned_slip(slip, normal, overlap, normal_force, shear_modulus, effective_radius, coefficient, *, slip_rate,
                  approach_rate, dt):
    """The slip history at a step start (C, 3), m: rotated into the tangent plane with its length kept and
    shortened to the Coulomb limit mu F_n / k_t where the spheres touch; where they do not, the slip they will
    have reached at the moment they touch is 0: xi = v_t delta / (d delta/dt) for a pair that approaches
    and may touch within the step (-dt <= delta / (d delta/dt) <= 0), else 0. Starting the slip at the
    contact's onset this way, rather than switching its rate on when delta > 0, keeps the step from adding
    an O(dt) error at every new contact (the rate would switch on only at the first RK4 stage inside)."""
    length = _safe_norm(slip)
    projected = _tangent(slip, normal)
    projected_length = _safe_norm(projected)
    rotated = projected * jnp.where(projected_length > 0, length / jnp.where(projected_length > 0,
                                                                              projected_length, 1.0), 0.0)[:, None]
    stiffness = tangential_stiffness(overlap, shear_modulus, effective_radius)
    touching = stiffness > 0
    limit = coefficient * jnp.maximum(normal_force, 0.0) / jnp.where(touching, stiffness, 1.0)
    sliding = length > limit
    scale = jnp.where(sliding, limit / jnp.where(sliding, length, 1.0), 1.0)
    approaching = approach_rate > 0
    lead = jnp.where(approaching, jnp.clip(overlap / jnp.where(approaching, approach_rate, 1.0), -dt, 0.0), 0.0)
    return jnp.where(touching[:, None], rotated * scale[:, None], slip_rate * lead[:, None])
